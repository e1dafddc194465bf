// `riskstar solve`: many queries from a CSV over a stack of maps, multi-threaded, results as CSV.
#include <atomic>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <thread>

#include "engine/errors.h"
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

std::vector<std::string> split_csv_line(const std::string& line) {
  std::vector<std::string> fields;
  std::string field;
  std::istringstream stream(line);
  while (std::getline(stream, field, ',')) {
    while (!field.empty() && (field.back() == '\r' || field.back() == ' ')) field.pop_back();
    while (!field.empty() && field.front() == ' ') field.erase(field.begin());
    fields.push_back(field);
  }
  if (!line.empty() && line.back() == ',') fields.emplace_back();
  return fields;
}

std::vector<Query> read_queries(const std::string& path, const std::vector<RiskMap>& maps,
                                const std::string& maps_path) {
  std::ifstream in(path);
  if (!in) throw InputError(path + ": cannot open; check the path");
  std::string line;
  if (!std::getline(in, line)) throw InputError(path + ": empty file; the first line must be map,sx,sy,gx,gy,min_safety");
  const std::vector<std::string> header = split_csv_line(line);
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
  while (std::getline(in, line)) {
    ++line_number;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    const std::vector<std::string> fields = split_csv_line(line);
    auto where = [&](int c) {
      return path + ": line " + std::to_string(line_number) + ", column '" + header[c] + "'";
    };
    auto integer = [&](int c) {
      if (c >= static_cast<int>(fields.size())) throw InputError(where(c) + ": missing value");
      char* end = nullptr;
      const long v = std::strtol(fields[c].c_str(), &end, 10);
      if (fields[c].empty() || *end != '\0') throw InputError(where(c) + ": '" + fields[c] + "' is not an integer");
      return static_cast<int>(v);
    };
    auto real = [&](int c) {
      if (c >= static_cast<int>(fields.size())) throw InputError(where(c) + ": missing value");
      char* end = nullptr;
      const double v = std::strtod(fields[c].c_str(), &end);
      if (fields[c].empty() || *end != '\0') throw InputError(where(c) + ": '" + fields[c] + "' is not a number");
      return v;
    };
    Query q;
    q.map = integer(c_map);
    q.sx = integer(c_sx);
    q.sy = integer(c_sy);
    q.gx = integer(c_gx);
    q.gy = integer(c_gy);
    q.min_safety = real(c_eps);
    if (c_sigma >= 0) q.initial_safety = real(c_sigma);
    if (q.map < 0 || q.map >= static_cast<int>(maps.size())) {
      throw InputError(where(c_map) + ": map " + std::to_string(q.map) + " is not in " + maps_path + " (it holds " +
                       std::to_string(maps.size()) + " maps: 0.." + std::to_string(maps.size() - 1) + ")");
    }
    const RiskMap& map = maps[q.map];
    const std::string source = path + ": line " + std::to_string(line_number);
    if (!map.contains(q.sx, q.sy)) {
      throw InputError(source + ": start (" + std::to_string(q.sx) + ", " + std::to_string(q.sy) + ") is off the " +
                       std::to_string(map.rows) + " x " + std::to_string(map.cols) + " grid");
    }
    if (!map.contains(q.gx, q.gy)) {
      throw InputError(source + ": goal (" + std::to_string(q.gx) + ", " + std::to_string(q.gy) + ") is off the " +
                       std::to_string(map.rows) + " x " + std::to_string(map.cols) + " grid");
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
};

void run_solve(const SolveArgs& args) {
  const std::vector<RiskMap> maps = load_maps(args.maps_path);
  const std::vector<Query> queries = read_queries(args.queries_path, maps, args.maps_path);
  const SearchOptions base = search_options(args.flags);
  std::ofstream out(args.out_path);
  if (!out) throw InputError(args.out_path + ": cannot open for writing; check that the folder exists");

  std::vector<SearchResult> results(queries.size());
  const int threads = args.threads > 0 ? args.threads : std::max(1u, std::thread::hardware_concurrency());
  std::atomic<std::size_t> next{0};
  std::atomic<std::size_t> done{0};
  const auto started = std::chrono::steady_clock::now();
  auto worker = [&] {
    Planner planner;
    for (std::size_t i = next++; i < queries.size(); i = next++) {
      const Query& q = queries[i];
      const RiskMap& map = maps[q.map];
      SearchOptions options = base;
      options.min_safety = q.min_safety;
      options.initial_safety = q.initial_safety;
      results[i] = planner.plan(map, map.index(q.sx, q.sy), map.index(q.gx, q.gy), options);
      ++done;
    }
  };
  std::vector<std::thread> pool;
  for (int t = 0; t < threads; ++t) pool.emplace_back(worker);
  // Progress for long runs: one line on stderr, rewritten about once a second.
  bool printed = false;
  while (done.load() < queries.size()) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
    static double last = 0.0;
    if (seconds > 1.0 && seconds - last >= 1.0) {
      last = seconds;
      std::fprintf(stderr, "\rsolve: %zu / %zu queries, %.0f queries/s", done.load(), queries.size(),
                   static_cast<double>(done.load()) / seconds);
      printed = true;
    }
  }
  for (auto& thread : pool) thread.join();
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started).count();
  if (printed) std::fprintf(stderr, "\n");

  out << "map,sx,sy,gx,gy,min_safety,found,moves,safety,expanded,generated,heuristic_us,search_us,path\n";
  char buffer[256];
  std::size_t found = 0;
  for (std::size_t i = 0; i < queries.size(); ++i) {
    const Query& q = queries[i];
    const SearchResult& r = results[i];
    const RiskMap& map = maps[q.map];
    const char* found_text = r.status == SearchStatus::found ? "true"
                             : r.status == SearchStatus::no_path ? "false" : "budget_exceeded";
    found += r.found();
    std::snprintf(buffer, sizeof buffer, "%d,%d,%d,%d,%d,%.9g,%s,", q.map, q.sx, q.sy, q.gx, q.gy, q.min_safety,
                  found_text);
    out << buffer;
    if (r.found()) {
      std::snprintf(buffer, sizeof buffer, "%d,%.12g,", r.moves, r.safety);
      out << buffer;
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
  if (!out) throw InputError(args.out_path + ": write failed (disk full?)");
  std::fprintf(stderr, "solve: %zu queries (%zu found) in %.3f s on %d threads, %.0f queries/s; wrote %s\n",
               queries.size(), found, seconds, threads, static_cast<double>(queries.size()) / seconds,
               args.out_path.c_str());
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<SolveArgs>();
  CLI::App* command = root.add_subcommand("solve", "solve a CSV of queries over a stack of maps");
  command->add_option("--maps", args->maps_path, "maps .npy (k, m, n) or (m, n)")->required();
  command->add_option("--queries", args->queries_path,
                      "CSV with header map,sx,sy,gx,gy,min_safety (optional initial_safety; other columns ignored)")
      ->required();
  command->add_option("--out", args->out_path, "output CSV")->required();
  command->add_option("--threads", args->threads, "worker threads (0: all cores)")->capture_default_str();
  add_search_flags(command, args->flags, /*per_query_safety=*/true);
  command->callback([args] { run_solve(*args); });
});

}  // namespace
}  // namespace riskstar
