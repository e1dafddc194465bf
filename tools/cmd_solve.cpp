// `riskstar solve`: many queries from a CSV over a stack of maps, multi-threaded, results as CSV.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <string_view>
#include <thread>
#include <unordered_map>

#include "engine/batch_solve.h"
#include "engine/errors.h"
#include "engine/files.h"
#include "kernels/learned_heuristic.h"
#include "tools/learned_provider.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct Query {
  int map = 0;
  int sx = 0, sy = 0, gx = 0, gy = 0;
  double min_safety = 0.9;
  double initial_safety = 1.0;
};

// The lines of a text: each ends at \n, \r\n or a lone \r (the classic Mac line end, which some
// spreadsheets still write; read as one line, such a file once gave a header and no queries).
class LineReader {
 public:
  explicit LineReader(std::string_view text) : text_(text) {}
  // The next line, without its end; false after the last (a final line end starts no line).
  bool next(std::string_view& line) {
    if (at_ >= text_.size()) return false;
    const std::size_t end = std::min(text_.find_first_of("\r\n", at_), text_.size());
    line = text_.substr(at_, end - at_);
    at_ = end + (text_.compare(end, 2, "\r\n") == 0 ? 2 : 1);
    return true;
  }

 private:
  std::string_view text_;
  std::size_t at_ = 0;
};

// Columns a queries header may name (a spreadsheet's own limit is 16,384): a line of nothing but
// commas is a field each, and every one was kept, 32 bytes for each byte of the line.
constexpr std::size_t kMaxColumns = std::size_t{1} << 16;

// One CSV record (RFC 4180 without line breaks inside fields, as spreadsheets export it): a field
// may be wrapped in double quotes, with "" for a quote inside; spaces around a field are dropped.
struct CsvRecord {
  std::vector<std::string> fields;  // the first `kept` (split_csv_line's argument) fields
  std::size_t count = 0;            // all the fields of the line
};

// The record of `line`, keeping its first `kept` fields and counting the others. `where` names the
// line for the error an unclosed quote gets.
CsvRecord split_csv_line(std::string_view line, const std::string& where, std::size_t kept) {
  CsvRecord record;
  std::size_t i = 0;
  const std::size_t n = line.size();
  while (true) {
    while (i < n && line[i] == ' ') ++i;
    std::string field;
    const bool keep = record.count < kept;
    if (i < n && line[i] == '"') {
      const std::size_t opening = i++;
      while (true) {
        if (i >= n) {
          throw InputError(where + ": the quote opened at character " + std::to_string(opening + 1) +
                           " is never closed on this line; close it, or write \"\" for a quote inside a field (a field may not span lines)");
        }
        if (line[i] == '"' && i + 1 < n && line[i + 1] == '"') {
          if (keep) field.push_back('"');
          i += 2;
        } else if (line[i] == '"') {
          ++i;
          break;
        } else {
          if (keep) field.push_back(line[i]);
          ++i;
        }
      }
      while (i < n && line[i] == ' ') ++i;
      if (i < n && line[i] != ',') {
        throw InputError(where + ": text after the closing quote at character " + std::to_string(i + 1) +
                         "; put the whole field inside the quotes");
      }
    } else {
      const std::size_t end = std::min(line.find(',', i), n);
      if (keep) field.assign(line.substr(i, end - i));
      i = end;
      while (!field.empty() && field.back() == ' ') field.pop_back();
    }
    if (keep) record.fields.push_back(std::move(field));
    ++record.count;
    if (i >= n) break;
    ++i;  // the comma
  }
  return record;
}

std::vector<Query> read_queries(const std::string& path, const std::vector<RiskMap>& maps,
                                const std::string& maps_path) {
  const std::string text = read_input_file(path, path + ": cannot open; check the path",
                                           std::uintmax_t{1} << 32, "a queries file of at most 4 GiB");
  // Read as bytes, a UTF-16 header named no 'map'.
  refuse_utf16_text(text, path, "(a spreadsheet's \"CSV UTF-8\", or Out-File -Encoding utf8)");
  LineReader in(text);
  std::string_view line;
  if (!in.next(line)) throw InputError(path + ": empty file; the first line must be map,sx,sy,gx,gy,min_safety");
  if (line.starts_with("\xEF\xBB\xBF")) line.remove_prefix(3);  // a spreadsheet's UTF-8 byte-order mark
  const CsvRecord header_record = split_csv_line(line, path + ": line 1", kMaxColumns);
  if (header_record.count > kMaxColumns) {
    throw InputError(path + ": line 1: the header names " + std::to_string(header_record.count) +
                     " columns, more than the " + std::to_string(kMaxColumns) +
                     " a queries file may have; keep map,sx,sy,gx,gy,min_safety (and initial_safety) "
                     "and drop the others");
  }
  const std::vector<std::string>& header = header_record.fields;
  // A name twice would leave which of the two columns counts to the order of a lookup. (By a map:
  // comparing every pair took 20 s for 60,000 columns.)
  std::unordered_map<std::string_view, std::size_t> first_column;
  for (std::size_t i = 0; i < header.size(); ++i) {
    if (header[i].empty()) continue;
    const auto [seen, added] = first_column.emplace(header[i], i);
    if (!added) {
      throw InputError(path + ": line 1: the header names '" + header[i] + "' twice (columns " +
                       std::to_string(seen->second + 1) + " and " + std::to_string(i + 1) + "); keep one");
    }
  }
  auto column = [&](const std::string& name, bool required) {
    for (std::size_t i = 0; i < header.size(); ++i) {
      if (header[i] == name) return static_cast<int>(i);
    }
    if (required) {
      throw InputError(path + ": header has no '" + name + "' column; it must name map,sx,sy,gx,gy,min_safety");
    }
    return -1;
  };
  const int c_map = column("map", true), c_sx = column("sx", true), c_sy = column("sy", true);
  const int c_gx = column("gx", true), c_gy = column("gy", true), c_eps = column("min_safety", true);
  const int c_sigma = column("initial_safety", false);

  std::vector<Query> queries;
  int line_number = 1;
  while (in.next(line)) {
    ++line_number;
    if (line.find_first_not_of(" \t") == std::string::npos) continue;
    const CsvRecord record = split_csv_line(line, path + ": line " + std::to_string(line_number), header.size());
    const std::vector<std::string>& fields = record.fields;
    if (record.count > header.size()) {
      throw InputError(path + ": line " + std::to_string(line_number) + " has " +
                       std::to_string(record.count) + " fields but the header names " +
                       std::to_string(header.size()) +
                       " columns; remove the extra fields (a trailing comma makes one) or name "
                       "them in the header");
    }
    auto where = [&](int c) {
      return path + ": line " + std::to_string(line_number) + ", column '" + header[c] + "'";
    };
    auto missing = [&](int c) {
      return InputError(where(c) + ": missing value; give every row a value in each column the header names");
    };
    auto integer = [&](int c) {
      if (c >= static_cast<int>(fields.size())) throw missing(c);
      long v = 0;
      if (!parse_long(fields[c], v)) {
        throw InputError(where(c) + ": '" + fields[c] + "' is not an integer; give a whole number such as 3");
      }
      if (v != static_cast<int>(v)) {
        throw InputError(where(c) + ": " + fields[c] + " is too large for a map index or grid coordinate; "
                         "give one that fits the maps");
      }
      return static_cast<int>(v);
    };
    // A safety in (0, 1]: checked here, against the text as written (1e-400 reads as 0), with the
    // fix a CSV needs (validate_query's names the --min-safety option of plan).
    auto safety = [&](int c, const char* fix) {
      if (c >= static_cast<int>(fields.size())) throw missing(c);
      char* end = nullptr;
      const double v = std::strtod(fields[c].c_str(), &end);
      if (fields[c].empty() || end != fields[c].c_str() + fields[c].size()) {
        throw InputError(where(c) + ": '" + fields[c] + "' is not a number; " + fix);
      }
      if (!(v > 0.0 && v <= 1.0)) throw InputError(where(c) + ": " + fields[c] + " is outside (0, 1]; " + fix);
      return v;
    };
    Query q;
    q.map = integer(c_map);
    q.sx = integer(c_sx);
    q.sy = integer(c_sy);
    q.gx = integer(c_gx);
    q.gy = integer(c_gy);
    q.min_safety = safety(c_eps, "give the least safety a path may keep, such as 0.9");
    if (c_sigma >= 0) q.initial_safety = safety(c_sigma, "give the safety at the start, such as 1 (the default)");
    if (q.map < 0 || q.map >= static_cast<int>(maps.size())) {
      throw InputError(where(c_map) + ": map " + std::to_string(q.map) + " is not in " + maps_path + " (it holds " +
                       std::to_string(maps.size()) + " maps: use 0.." + std::to_string(maps.size() - 1) + ")");
    }
    const RiskMap& map = maps[q.map];
    const std::string source = path + ": line " + std::to_string(line_number);
    const std::string use = "; use 0 <= x < " + std::to_string(map.rows) + " and 0 <= y < " + std::to_string(map.cols);
    if (!map.contains(q.sx, q.sy)) {
      throw InputError(source + ": start (" + std::to_string(q.sx) + ", " + std::to_string(q.sy) + ") is off the " +
                       std::to_string(map.rows) + " x " + std::to_string(map.cols) + " grid" + use);
    }
    if (!map.contains(q.gx, q.gy)) {
      throw InputError(source + ": goal (" + std::to_string(q.gx) + ", " + std::to_string(q.gy) + ") is off the " +
                       std::to_string(map.rows) + " x " + std::to_string(map.cols) + " grid" + use);
    }
    SearchOptions check;
    check.min_safety = q.min_safety;
    check.initial_safety = q.initial_safety;
    validate_query(map, map.index(q.sx, q.sy), map.index(q.gx, q.gy), check, source);
    queries.push_back(q);
  }
  return queries;
}

struct SolveArgs {
  std::string maps_path;
  std::string queries_path;
  std::string out_path;
  SearchFlags flags;
  int threads = 0;
  int batch_size = 1024;
};

void run_solve(const SolveArgs& args) {
  check_output_file(args.out_path);
  check_not_same_file(args.out_path, args.queries_path, "the input");
  check_not_same_file(args.out_path, args.maps_path, "the input");
  check_not_same_file(args.out_path, args.flags.weights, "the --weights model");
  const std::vector<RiskMap> maps = load_maps(args.maps_path);
  const std::vector<Query> queries = read_queries(args.queries_path, maps, args.maps_path);
  const SearchOptions base = search_options(args.flags);

  std::vector<BatchQuery> batch(queries.size());
  for (std::size_t i = 0; i < queries.size(); ++i) {
    const Query& q = queries[i];
    const RiskMap& map = maps[q.map];
    batch[i] = BatchQuery{&map, map.index(q.sx, q.sy), map.index(q.gx, q.gy), base};
    batch[i].options.min_safety = q.min_safety;
    batch[i].options.initial_safety = q.initial_safety;
  }
  BatchOptions options;
  options.threads = args.threads;
  options.batch_size = args.batch_size;
  options.prove = args.flags.prove;
  options.progress = true;
  const int threads = args.threads > 0 ? args.threads : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  std::unique_ptr<LearnedHeuristic> model;
  TableProvider provider;
  if (uses_learned(args.flags)) {
    model = std::make_unique<LearnedHeuristic>(args.flags.weights, args.flags.device, threads,
                                               parse_inference_precision(args.flags.precision));
    args.flags.learned_table.apply_to(*model);
    for (std::size_t i = 0; i < maps.size(); ++i)
      check_map_fits_model(model->weights(), maps[i], "map " + std::to_string(i) + " of " + args.maps_path);
    provider = learned_table_provider(*model);
    std::fprintf(stderr, "solve: learned heuristic on %s\n", model->backend().description().c_str());
  }
  const BatchOutcome outcome = solve_batch(batch, options, model ? &provider : nullptr);

  // Opened only now: a bad weights file or a failed batch must leave an earlier output as it was.
  std::ofstream out(args.out_path);
  if (!out) throw InputError(args.out_path + ": cannot open for writing; check that the folder exists");
  out << "map,sx,sy,gx,gy,min_safety,found,moves,safety,expanded,generated,heuristic_us,search_us,path\n";
  char buffer[256];
  std::size_t found = 0;
  for (std::size_t i = 0; i < queries.size(); ++i) {
    const Query& q = queries[i];
    const SearchResult& r = outcome.results[i];
    const RiskMap& map = maps[q.map];
    const char* found_text = r.status == SearchStatus::found ? "true"
                             : r.status == SearchStatus::no_path ? "false" : "budget_exceeded";
    found += r.found();
    // Safeties in their shortest exact form, as plan --json prints them: rounded to 12 digits a
    // feasible path's safety could print below its own threshold.
    std::snprintf(buffer, sizeof buffer, "%d,%d,%d,%d,%d,", q.map, q.sx, q.sy, q.gx, q.gy);
    out << buffer << exact_number(q.min_safety) << ',' << found_text << ',';
    if (r.found()) {
      out << r.moves << ',' << exact_number(r.safety) << ',';
    } else {
      out << ",,";
    }
    std::snprintf(buffer, sizeof buffer, "%lld,%lld,%.3f,%.3f,", static_cast<long long>(r.expanded),
                  static_cast<long long>(r.generated), r.heuristic_us, r.search_us);
    out << buffer;
    for (std::size_t k = 0; k < r.path.size(); ++k) {
      out << (k ? ";" : "") << map.x_of(r.path[k]) << ':' << map.y_of(r.path[k]);
    }
    out << '\n';
  }
  close_output_file(out, args.out_path);
  std::fprintf(stderr, "solve: %zu queries (%zu found) in %.3f s on %d threads, %.0f queries/s; wrote %s\n",
               queries.size(), found, outcome.seconds, threads,
               static_cast<double>(queries.size()) / std::max(outcome.seconds, 1e-9), args.out_path.c_str());
  if (model) {
    std::size_t corrected = 0;
    for (std::uint8_t c : outcome.no_path_corrected) corrected += c;
    if (corrected > 0) {
      std::fprintf(stderr, "solve: the learned search found no path for %zu queries that have one; the exact "
                   "search found their paths, which are written\n", corrected);
    }
  }
  if (options.prove) {
    std::size_t already = 0;
    double proof_us = 0.0;
    for (std::size_t i = 0; i < queries.size(); ++i) {
      already += outcome.proven_optimal[i];
      proof_us += outcome.proof_us[i];
    }
    std::fprintf(stderr, "solve: --prove: %zu of %zu learned paths proven optimal as found, %zu corrected; "
                 "proof %.2f us per query on average\n", already, queries.size(), queries.size() - already,
                 proof_us / static_cast<double>(std::max<std::size_t>(1, queries.size())));
  }
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<SolveArgs>();
  CLI::App* command = root.add_subcommand("solve", "solve a CSV of queries over a stack of maps");
  command->add_option("--maps", args->maps_path, "maps .npy (k, m, n) or (m, n)")->required();
  command->add_option("--queries", args->queries_path,
                      "CSV with header map,sx,sy,gx,gy,min_safety (optional initial_safety; other columns ignored)")
      ->required();
  command->add_option("--out", args->out_path, "output CSV")->required();
  add_threads_option(command, args->threads, "worker threads (0: all cores)");
  add_batch_option(command, args->batch_size, "learned: queries per inference batch");
  add_search_flags(command, args->flags, /*per_query_safety=*/true);
  command->callback([args] { run_solve(*args); });
});

}  // namespace
}  // namespace riskstar
