// Evaluation: the exact answer of every case, each heuristic's run on the same cases, and the
// per-heuristic summary as Markdown and JSON.
#include "engine/evaluate.h"

#include <algorithm>
#include <atomic>
#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <memory>
#include <mutex>
#include <set>
#include <sstream>

#include <nlohmann/json.hpp>

#include "engine/errors.h"

namespace riskstar {
namespace {

using Clock = std::chrono::steady_clock;

double microseconds_since(Clock::time_point start) {
  return std::chrono::duration<double, std::micro>(Clock::now() - start).count();
}

constexpr const char* kBuiltinNames =
    "zero, manhattan, bfs, bfs+prune, paper-expert, oracle, oracle+prune";

SearchOptions exact_options(const CaseFilter& filter) {
  SearchOptions exact;
  exact.min_safety = filter.min_safety;
  exact.initial_safety = filter.initial_safety;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  return exact;
}

// One call per query of the batch: every table is independent.
TableProvider per_query_provider(
    std::function<void(const BatchQuery& query, HeuristicTable& table)> build) {
  return [build = std::move(build)](std::span<const BatchQuery> batch,
                                    std::vector<HeuristicTable>& tables) {
    tables.resize(batch.size());
    for (std::size_t i = 0; i < batch.size(); ++i) build(batch[i], tables[i]);
  };
}

TableProvider make_oracle_provider() {
  auto fronts = std::make_shared<GoalFronts>();
  auto best = std::make_shared<std::vector<double>>();
  return per_query_provider([fronts, best](const BatchQuery& query, HeuristicTable& table) {
    const SearchOptions& options = query.options;
    fronts->compute(*query.map, query.goal, options.min_safety, options.initial_safety);
    best_safety_from_start(*query.map, query.start, options.initial_safety,
                           options.min_safety * (1.0 - kSafetySlack), *best);
    oracle_table(*fronts, *best, table);
  });
}

// The seed's expert labels need the optimal path, so their time includes one exact search.
TableProvider make_expert_provider(float path_value) {
  auto fronts = std::make_shared<GoalFronts>();
  auto best = std::make_shared<std::vector<double>>();
  auto planner = std::make_shared<Planner>();
  return per_query_provider([=](const BatchQuery& query, HeuristicTable& table) {
    const SearchOptions& options = query.options;
    fronts->compute(*query.map, query.goal, options.min_safety, options.initial_safety);
    best_safety_from_start(*query.map, query.start, options.initial_safety,
                           options.min_safety * (1.0 - kSafetySlack), *best);
    SearchOptions exact = options;
    exact.heuristic = HeuristicKind::bfs;
    exact.prune = true;
    exact.paper_mode = false;
    const SearchResult optimal = planner->plan(*query.map, query.start, query.goal, exact);
    const float marker = std::numeric_limits<float>::infinity();  // "infeasible": never expanded
    expert_labels(*query.map, *fronts, *best, optimal.path, ExpertLabelOptions{path_value, marker},
                  table.values);
    table.unreachable = marker;
    table.round_up = false;
    table.consistent = false;
  });
}

struct Run {
  double expanded = 0.0, generated = 0.0, heuristic_us = 0.0, search_us = 0.0;
  int moves = -1;
  bool breaks_constraint = false;
};

std::string percent(double rate) {
  if (std::isnan(rate)) return "n/a";
  char text[32];
  std::snprintf(text, sizeof text, "%.1f%%", 100.0 * rate);
  return text;
}

}  // namespace

std::vector<std::string> parse_heuristic_list(const std::string& list) {
  std::vector<std::string> names;
  std::set<std::string> seen;
  std::vector<std::string> entries(1);
  for (char c : list) {
    if (c == ',') {
      entries.emplace_back();
    } else if (c != ' ' && c != '\t') {
      entries.back().push_back(c);
    }
  }
  const bool all_blank = std::all_of(entries.begin(), entries.end(),
                                     [](const std::string& entry) { return entry.empty(); });
  if (all_blank) {
    throw InputError(std::string("--heuristics is empty; list some of: ") + kBuiltinNames +
                     ", learned, learned+prune (with --weights)");
  }
  for (std::size_t i = 0; i < entries.size(); ++i) {
    const std::string& trimmed = entries[i];
    if (trimmed.empty()) {
      // A stray comma is more likely a name lost in editing than a wish to skip one.
      throw InputError("--heuristics '" + list + "': entry " + std::to_string(i + 1) + " of " +
                       std::to_string(entries.size()) +
                       " is empty; separate the names with single commas");
    }
    if (!seen.insert(trimmed).second) {
      throw InputError("heuristic '" + trimmed + "' is listed twice in --heuristics");
    }
    names.push_back(trimmed);
  }
  return names;
}

HeuristicSpec resolve_heuristic(const std::string& name, const EvalOptions& options,
                                const HeuristicResolver& extra) {
  HeuristicSpec spec;
  spec.name = name;
  if (name == "zero" || name == "manhattan" || name == "bfs") {
    spec.kind = parse_heuristic(name);
  } else if (name == "bfs+prune") {
    spec.kind = HeuristicKind::bfs;
    spec.prune = true;
  } else if (name == "oracle" || name == "oracle+prune") {
    // The oracle's h is for the best safety reachable at a cell; pruning also drops the labels
    // that arrive with too little safety to finish, which the table alone cannot tell apart.
    spec.kind = HeuristicKind::table;
    spec.prune = name == "oracle+prune";
    spec.make_provider = make_oracle_provider;
  } else if (name == "paper-expert") {
    spec.kind = HeuristicKind::table;
    const float path_value = options.expert_path_value;
    spec.make_provider = [path_value] { return make_expert_provider(path_value); };
  } else if (!(extra && extra(name, spec))) {
    throw InputError("unknown heuristic '" + name + "'; use " + kBuiltinNames +
                     (extra ? ", learned or learned+prune" : ""));
  }
  return spec;
}

EvalReport evaluate(const MapSet& set, const std::vector<std::string>& names,
                    const EvalOptions& options, const HeuristicResolver& extra) {
  validate_case_filter(options.filter);
  std::vector<HeuristicSpec> specs;
  for (const std::string& name : names) specs.push_back(resolve_heuristic(name, options, extra));
  int baseline = -1;
  for (std::size_t h = 0; h < specs.size(); ++h) {
    if (specs[h].name == "manhattan") baseline = static_cast<int>(h);
  }
  const bool baseline_listed = baseline >= 0;
  if (!baseline_listed) {
    specs.push_back(resolve_heuristic("manhattan", options));
    baseline = static_cast<int>(specs.size()) - 1;
  }

  EvalReport report;
  report.maps = set.path;
  report.split = set.split.empty() ? "all" : set.split;
  report.min_safety = options.filter.min_safety;
  std::vector<Case> cases = select_sampled_cases(set.maps, options.filter, options.threads,
                                                options.max_cases, options.seed,
                                                &report.qualifying_cases);
  report.cases = cases.size();
  if (cases.empty()) {
    throw InputError(set.path + ": no case of its " + std::to_string(set.maps.size()) +
                     " maps passes the filter; check --min-safety or loosen the filter");
  }
  if (options.progress) {
    std::fprintf(stderr, "eval: %zu maps, %zu qualifying cases, %zu evaluated\n", set.maps.size(),
                 report.qualifying_cases, cases.size());
  }

  const std::size_t count = cases.size();
  // Cases go to workers in chunks; a chunk holds at least one whole batch of every provider.
  std::size_t chunk_size = 256;
  for (const HeuristicSpec& spec : specs) {
    chunk_size = std::max(chunk_size, static_cast<std::size_t>(std::max(1, spec.batch_size)));
  }
  const int chunks = static_cast<int>((count + chunk_size - 1) / chunk_size);
  const int workers = resolve_threads(options.threads, chunks);
  std::vector<int> exact_moves(count, -1);
  std::vector<std::vector<Run>> runs(specs.size(), std::vector<Run>(count));
  // Providers and planners per worker, built before the clock matters.
  std::vector<std::vector<TableProvider>> providers(static_cast<std::size_t>(workers));
  std::vector<Planner> planners(static_cast<std::size_t>(workers));
  for (auto& per_worker : providers) {
    for (const HeuristicSpec& spec : specs) {
      per_worker.push_back(spec.kind == HeuristicKind::table ? spec.make_provider() : TableProvider{});
    }
  }
  const SearchOptions exact = exact_options(options.filter);
  std::atomic<std::size_t> done{0};
  auto last_report = Clock::now();
  std::mutex report_mutex;
  parallel_for(chunks, workers, [&](int chunk, int worker) {
    Planner& planner = planners[worker];
    const std::size_t begin = static_cast<std::size_t>(chunk) * chunk_size;
    const std::size_t end = std::min(count, begin + chunk_size);
    auto query_options = [&](const HeuristicSpec& spec) {
      SearchOptions query = exact;
      query.heuristic = spec.kind == HeuristicKind::table ? HeuristicKind::zero : spec.kind;
      query.prune = spec.prune;
      query.paper_mode = options.paper_mode;
      query.rank_children = !options.grid_order;
      return query;
    };
    // Tables first, batch by batch, each case charged its share of its batch's time.
    std::vector<std::vector<HeuristicTable>> tables(specs.size());
    std::vector<std::vector<double>> table_us(specs.size());
    std::vector<BatchQuery> batch;
    std::vector<HeuristicTable> batch_tables;
    for (std::size_t h = 0; h < specs.size(); ++h) {
      if (specs[h].kind != HeuristicKind::table) continue;
      tables[h].resize(end - begin);
      table_us[h].resize(end - begin);
      const std::size_t step = static_cast<std::size_t>(std::max(1, specs[h].batch_size));
      for (std::size_t first = begin; first < end; first += step) {
        const std::size_t last = std::min(end, first + step);
        batch.clear();
        for (std::size_t i = first; i < last; ++i) {
          batch.push_back({&set.maps[cases[i].map], cases[i].start, cases[i].goal, query_options(specs[h])});
        }
        const auto started = Clock::now();
        providers[worker][h](batch, batch_tables);
        const double share = microseconds_since(started) / static_cast<double>(last - first);
        for (std::size_t i = first; i < last; ++i) {
          tables[h][i - begin] = std::move(batch_tables[i - first]);
          table_us[h][i - begin] = share;
        }
      }
    }
    for (std::size_t i = begin; i < end; ++i) {
      const Case& c = cases[i];
      const RiskMap& map = set.maps[c.map];
      const SearchResult truth = planner.plan(map, c.start, c.goal, exact);
      exact_moves[i] = truth.found() ? truth.moves : -1;
      for (std::size_t h = 0; h < specs.size(); ++h) {
        const HeuristicSpec& spec = specs[h];
        const SearchOptions query = query_options(spec);
        const bool uses_table = spec.kind == HeuristicKind::table;
        const SearchResult result = uses_table
                                        ? planner.plan(map, c.start, c.goal, query, tables[h][i - begin])
                                        : planner.plan(map, c.start, c.goal, query);
        Run& run = runs[h][i];
        run.expanded = static_cast<double>(result.expanded);
        run.generated = static_cast<double>(result.generated);
        run.heuristic_us = (uses_table ? table_us[h][i - begin] : 0.0) + result.heuristic_us;
        run.search_us = result.search_us;
        if (result.found()) {
          run.moves = result.moves;
          run.breaks_constraint = path_safety(map, result.path, options.filter.initial_safety) <
                                  options.filter.min_safety;
        }
      }
    }
    const std::size_t finished = done += end - begin;
    if (options.progress) {
      std::lock_guard<std::mutex> lock(report_mutex);
      if (std::chrono::duration<double>(Clock::now() - last_report).count() >= 2.0 || finished == count) {
        last_report = Clock::now();
        std::fprintf(stderr, "eval: %zu / %zu cases\n", finished, count);
      }
    }
  });

  std::size_t mismatched = 0;
  double optimal_sum = 0.0;
  for (std::size_t i = 0; i < count; ++i) {
    if (exact_moves[i] != cases[i].optimal_moves) ++mismatched;
    optimal_sum += exact_moves[i];
  }
  if (mismatched > 0) {
    throw std::logic_error(std::to_string(mismatched) +
                           " cases: the exact search disagrees with case selection on optimal moves");
  }
  report.mean_optimal_moves = optimal_sum / static_cast<double>(count);

  const std::vector<Run>& reference = runs[baseline];
  for (std::size_t h = 0; h < specs.size(); ++h) {
    if (static_cast<int>(h) == baseline && !baseline_listed) continue;
    HeuristicRow row;
    row.heuristic = specs[h].name;
    row.paper_mode = options.paper_mode;
    row.cases = count;
    double moves_sum = 0.0;
    std::size_t optimal = 0, wins_time = 0, wins_expanded = 0;
    for (std::size_t i = 0; i < count; ++i) {
      const Run& run = runs[h][i];
      const Run& base = reference[i];
      row.mean_expanded += run.expanded;
      row.mean_generated += run.generated;
      row.mean_heuristic_us += run.heuristic_us;
      row.mean_search_us += run.search_us;
      if (run.moves < 0) {
        ++row.no_path;
        continue;
      }
      moves_sum += run.moves;
      if (run.moves == exact_moves[i]) ++optimal;
      if (run.breaks_constraint) ++row.constraint_breaks;
      // A heuristic that finds no path never wins; one against a baseline without a path wins
      // on the path rule alone (the seed code does not meet this case: manhattan is exact).
      const bool not_longer = base.moves < 0 || run.moves <= base.moves;
      if (not_longer && run.heuristic_us + run.search_us < base.heuristic_us + base.search_us) ++wins_time;
      if (not_longer && run.expanded < base.expanded) ++wins_expanded;
    }
    const double n = static_cast<double>(count);
    const std::size_t found = count - row.no_path;
    row.mean_expanded /= n;
    row.mean_generated /= n;
    row.mean_heuristic_us /= n;
    row.mean_search_us /= n;
    row.mean_time_us = row.mean_heuristic_us + row.mean_search_us;
    row.mean_moves = found > 0 ? moves_sum / static_cast<double>(found) : std::nan("");
    row.mean_seed_length = row.mean_moves - 1.0;
    row.optimal_rate = static_cast<double>(optimal) / n;
    const bool is_baseline = static_cast<int>(h) == baseline;
    row.win_rate_time = is_baseline ? std::nan("") : static_cast<double>(wins_time) / n;
    row.win_rate_expanded = is_baseline ? std::nan("") : static_cast<double>(wins_expanded) / n;
    report.rows.push_back(row);
  }
  return report;
}

std::string format_markdown(const EvalReport& report) {
  const bool paper = !report.rows.empty() && report.rows[0].paper_mode;
  std::ostringstream out;
  out << "| heuristic | cases | mean expanded | heuristic (us) | search (us) | time per path (us) "
         "| mean moves | optimal | wins by time | wins by expanded | no path |";
  if (paper) out << " seed length | eps broken |";
  out << "\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|";
  if (paper) out << "---:|---:|";
  out << "\n";
  char line[512];
  for (const HeuristicRow& row : report.rows) {
    std::snprintf(line, sizeof line, "| %s%s | %zu | %.1f | %.1f | %.1f | %.1f | %.2f | %s | %s | %s | %zu |",
                  row.heuristic.c_str(), row.paper_mode ? " (paper mode)" : "", row.cases,
                  row.mean_expanded, row.mean_heuristic_us, row.mean_search_us, row.mean_time_us,
                  row.mean_moves, percent(row.optimal_rate).c_str(),
                  percent(row.win_rate_time).c_str(), percent(row.win_rate_expanded).c_str(),
                  row.no_path);
    out << line;
    if (paper) {
      std::snprintf(line, sizeof line, " %.2f | %zu (%s) |", row.mean_seed_length,
                    row.constraint_breaks,
                    percent(static_cast<double>(row.constraint_breaks) / static_cast<double>(row.cases)).c_str());
      out << line;
    }
    out << "\n";
  }
  return out.str();
}

std::string format_json(const EvalReport& report) {
  auto number = [](double value) { return std::isnan(value) ? nlohmann::json(nullptr) : nlohmann::json(value); };
  nlohmann::json list = nlohmann::json::array();
  for (const HeuristicRow& row : report.rows) {
    nlohmann::json item = {
        {"heuristic", row.heuristic},
        {"paper_mode", row.paper_mode},
        {"cases", row.cases},
        {"mean_expanded", row.mean_expanded},
        {"mean_heuristic_us", row.mean_heuristic_us},
        {"mean_search_us", row.mean_search_us},
        {"mean_moves", number(row.mean_moves)},
        {"optimal_rate", row.optimal_rate},
        {"win_rate_time", number(row.win_rate_time)},
        {"win_rate_expanded", number(row.win_rate_expanded)},
        {"no_path", row.no_path},
        {"mean_time_us", row.mean_time_us},
        {"mean_generated", row.mean_generated},
        {"maps", report.maps},
        {"split", report.split},
        {"min_safety", report.min_safety},
    };
    if (row.paper_mode) {
      item["mean_seed_length"] = number(row.mean_seed_length);
      item["constraint_breaks"] = row.constraint_breaks;
    }
    list.push_back(item);
  }
  return list.dump(2) + "\n";
}

namespace {

// RFC 4180: a field with a comma, quote or line break is quoted, its quotes doubled.
std::string csv_field(const std::string& text) {
  if (text.find_first_of(",\"\r\n") == std::string::npos) return text;
  std::string quoted = "\"";
  for (char c : text) {
    if (c == '"') quoted += '"';
    quoted += c;
  }
  return quoted + "\"";
}

}  // namespace

std::string format_csv(const EvalReport& report) {
  auto number = [](double value) -> std::string {  // the shortest text that reads back exactly
    if (std::isnan(value)) return "";
    char text[32];
    const auto end = std::to_chars(text, text + sizeof text, value).ptr;
    return std::string(text, end);
  };
  std::string csv =
      "heuristic,paper_mode,cases,mean_expanded,mean_generated,mean_heuristic_us,mean_search_us,"
      "mean_time_us,mean_moves,optimal_rate,win_rate_time,win_rate_expanded,no_path,"
      "mean_seed_length,constraint_breaks,maps,split,min_safety\n";
  for (const HeuristicRow& row : report.rows) {
    const std::string fields[] = {
        csv_field(row.heuristic),
        row.paper_mode ? "true" : "false",
        std::to_string(row.cases),
        number(row.mean_expanded),
        number(row.mean_generated),
        number(row.mean_heuristic_us),
        number(row.mean_search_us),
        number(row.mean_time_us),
        number(row.mean_moves),
        number(row.optimal_rate),
        number(row.win_rate_time),
        number(row.win_rate_expanded),
        std::to_string(row.no_path),
        row.paper_mode ? number(row.mean_seed_length) : "",
        row.paper_mode ? std::to_string(row.constraint_breaks) : "",
        csv_field(report.maps),
        csv_field(report.split),
        number(report.min_safety),
    };
    for (std::size_t i = 0; i < std::size(fields); ++i) csv += (i ? "," : "") + fields[i];
    csv += "\n";
  }
  return csv;
}

}  // namespace riskstar
