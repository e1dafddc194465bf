// ASD A* per heuristic and mode, and Boost's r_c_shortest_paths, on the same seed-map queries.
//
// Queries: the seed's case filter (DESIGN.md section 4) on the clean test split of the seed random
// maps (eps 0.9) and wind maps (eps 0.8): start and goal with R <= 0.1, Manhattan distance >= 10,
// feasible, optimal path longer than 16 moves. A seeded uniform sample of the qualifying ordered
// pairs (RISKSTAR_BENCH_CASES per map kind, default 2000). KIND random256: the same filter on four
// generated 256 x 256 maps (eps 0.3, a tenth as many cases), pruned modes only, where the goal's
// passes rather than the search are most of a query.
//
// One benchmark iteration plans every query once. Counters: cpu_us_per_query and wall_us_per_query
// (the timed loop's thread CPU time and wall time over the queries it planned; on a shared machine
// CPU time is the steadier one), queries_per_s (by CPU time), expanded and generated (means per
// query), median_cpu_us (the median single-query CPU time, from one untimed pass before the timed
// loop). Before timing, every exact mode and Boost are checked against the optimal lengths found at
// selection; a mismatch fails the benchmark. Rows: search/KIND/MODE (`:grid-order` = children
// pushed in grid order, SearchOptions::rank_children off, for the ratio in one run),
// prune_pass/KIND (the pruning pass alone, for each case's goal) and boost_rcsp/KIND.
//
//   build-*/bench/bench_search --benchmark_repetitions=5 --benchmark_report_aggregates_only=true

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <cstdio>
#include <ctime>
#include <memory>
#include <random>
#include <set>
#include <string>
#include <tuple>
#include <vector>

#include <benchmark/benchmark.h>

#include "engine/heuristics.h"
#include "engine/random_maps.h"
#include "engine/risk_map.h"
#include "engine/search.h"
#include "tests/oracles/boost_rcsp.h"

namespace riskstar {
namespace {

struct BenchCase {
  int map;  // index into CaseSet::maps
  int start;
  int goal;
  int optimal_moves;
};

struct CaseSet {
  std::string kind;
  double min_safety = 0.9;
  std::vector<RiskMap> maps;  // the test split only
  std::vector<BenchCase> cases;
};

// The seed's case filter on `maps`, with the exact optimum from bfs + pruning (checked against
// Boost below on the seed's maps).
CaseSet select_cases(const std::string& kind, std::vector<RiskMap> maps, double min_safety, int wanted,
                     std::uint64_t seed) {
  CaseSet set;
  set.kind = kind;
  set.min_safety = min_safety;
  set.maps = std::move(maps);

  SearchOptions options;
  options.min_safety = min_safety;
  options.heuristic = HeuristicKind::bfs;
  options.prune = true;
  Planner planner;
  std::mt19937_64 rng(seed);
  std::set<std::tuple<int, int, int>> tried;
  const int cells = set.maps[0].cells();
  // Uniform over (map, start, goal) with rejection: uniform over the qualifying pairs of all maps.
  long attempts = 0;
  while (static_cast<int>(set.cases.size()) < wanted && attempts < 200L * wanted + 1000000L) {
    ++attempts;
    const int map_index = static_cast<int>(rng() % set.maps.size());
    const int start = static_cast<int>(rng() % static_cast<unsigned>(cells));
    const int goal = static_cast<int>(rng() % static_cast<unsigned>(cells));
    if (!tried.emplace(map_index, start, goal).second) continue;
    const RiskMap& map = set.maps[map_index];
    if (map.risk[start] > 0.1 || map.risk[goal] > 0.1) continue;
    const int manhattan = std::abs(map.x_of(start) - map.x_of(goal)) + std::abs(map.y_of(start) - map.y_of(goal));
    if (manhattan < 10) continue;
    const SearchResult result = planner.plan(map, start, goal, options);
    if (!result.found() || result.moves <= 16) continue;
    set.cases.push_back({map_index, start, goal, result.moves});
  }
  return set;
}

int cases_per_kind() {
  const char* text = std::getenv("RISKSTAR_BENCH_CASES");
  return text != nullptr && std::atoi(text) > 0 ? std::atoi(text) : 2000;
}

// The test split of a seed map stack (tests/data/seed-maps/<kind>.npy).
std::vector<RiskMap> seed_test_maps(const std::string& kind) {
  const std::string path = std::string(RISKSTAR_SOURCE_DIR) + "/tests/data/seed-maps/" + kind + ".npy";
  const std::vector<RiskMap> all = load_maps(path);
  std::vector<RiskMap> maps;
  for (int index : split_indices(path, "test", static_cast<int>(all.size()))) maps.push_back(all[index]);
  if (maps.empty()) throw std::runtime_error(path + ": the test split is empty");
  return maps;
}

const CaseSet& random_cases() {
  static const CaseSet set = select_cases("random", seed_test_maps("random"), 0.9, cases_per_kind(), 1);
  return set;
}
const CaseSet& wind_cases() {
  static const CaseSet set = select_cases("wind", seed_test_maps("wind"), 0.8, cases_per_kind(), 2);
  return set;
}
// Large maps, where the goal's passes (the pruning pass and the BFS table) are most of a query:
// four 256 x 256 maps of the seed generator's mix (riskstar generate random --size 256,256
// --seed 2026), eps 0.3, a tenth as many cases.
const CaseSet& large_random_cases() {
  static const CaseSet set = [] {
    RandomMapOptions options;
    options.rows = options.cols = 256;
    return select_cases("random256", generate_random_maps(options, 4, 2026), 0.3,
                        std::max(1, cases_per_kind() / 10), 3);
  }();
  return set;
}

struct EngineMode {
  const char* name;
  HeuristicKind heuristic;
  bool prune;
  bool paper_mode;
  bool rank_children = true;  // false: the grid order of `--grid-order`, for the ratio in one run
};

double thread_cpu_us() {
  timespec now{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &now);
  return static_cast<double>(now.tv_sec) * 1e6 + static_cast<double>(now.tv_nsec) * 1e-3;
}

double wall_us() {
  return std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Times a whole pass of the benchmark's loop on both clocks.
struct LoopClock {
  double cpu_started = thread_cpu_us();
  double wall_started = wall_us();
};

void set_counters(benchmark::State& state, const LoopClock& clock, std::size_t queries, double expanded,
                  double generated, std::vector<double>& single_us) {
  const double planned = static_cast<double>(queries) * static_cast<double>(state.iterations());
  state.counters["cpu_us_per_query"] = (thread_cpu_us() - clock.cpu_started) / planned;
  state.counters["wall_us_per_query"] = (wall_us() - clock.wall_started) / planned;
  state.counters["queries_per_s"] =
      benchmark::Counter(static_cast<double>(queries), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["expanded"] = expanded / static_cast<double>(queries);
  state.counters["generated"] = generated / static_cast<double>(queries);
  std::nth_element(single_us.begin(), single_us.begin() + static_cast<std::ptrdiff_t>(single_us.size() / 2),
                   single_us.end());
  state.counters["median_cpu_us"] = single_us[single_us.size() / 2];
}

void bench_engine(benchmark::State& state, const CaseSet* set, EngineMode mode) {
  SearchOptions options;
  options.min_safety = set->min_safety;
  options.heuristic = mode.heuristic;
  options.prune = mode.prune;
  options.paper_mode = mode.paper_mode;
  options.rank_children = mode.rank_children;
  Planner planner;
  // Untimed pass: check the answers, count labels, time single queries for the median.
  double expanded = 0.0, generated = 0.0;
  std::vector<double> single_us;
  single_us.reserve(set->cases.size());
  for (const BenchCase& c : set->cases) {
    const double started = thread_cpu_us();
    const SearchResult result = planner.plan(set->maps[c.map], c.start, c.goal, options);
    single_us.push_back(thread_cpu_us() - started);
    expanded += static_cast<double>(result.expanded);
    generated += static_cast<double>(result.generated);
    if (!mode.paper_mode && (!result.found() || result.moves != c.optimal_moves)) {
      state.SkipWithError("an exact mode missed the optimum on a bench case");
      return;
    }
  }
  const LoopClock clock;
  for (auto _ : state) {
    for (const BenchCase& c : set->cases) {
      SearchResult result = planner.plan(set->maps[c.map], c.start, c.goal, options);
      benchmark::DoNotOptimize(result.moves);
    }
  }
  set_counters(state, clock, set->cases.size(), expanded, generated, single_us);
}

// The pruning pass alone (max_safety_to_goal for each case's goal, with the floor the search
// uses): the fixed cost that `+prune` adds to every query.
void bench_prune_pass(benchmark::State& state, const CaseSet* set) {
  GridNeighbours neighbours;
  neighbours.reset(set->maps[0].rows, set->maps[0].cols);
  HeuristicWorkspace workspace;
  std::vector<double> reach;
  const double floor = set->min_safety * (1.0 - 1e-12);
  std::vector<double> single_us;
  single_us.reserve(set->cases.size());
  for (const BenchCase& c : set->cases) {
    const double started = thread_cpu_us();
    max_safety_to_goal(set->maps[c.map], c.goal, neighbours, workspace, reach, floor);
    single_us.push_back(thread_cpu_us() - started);
  }
  const LoopClock clock;
  for (auto _ : state) {
    for (const BenchCase& c : set->cases) {
      max_safety_to_goal(set->maps[c.map], c.goal, neighbours, workspace, reach, floor);
      benchmark::DoNotOptimize(reach.data());
    }
  }
  set_counters(state, clock, set->cases.size(), 0.0, 0.0, single_us);
  state.counters.erase("expanded");
  state.counters.erase("generated");
}

void bench_boost(benchmark::State& state, const CaseSet* set) {
  // The graphs are built once per map, as the engine gets its map ready-made.
  std::vector<std::unique_ptr<oracle::RcspOracle>> oracles;
  for (const RiskMap& map : set->maps) oracles.push_back(std::make_unique<oracle::RcspOracle>(map));
  std::vector<double> single_us;
  single_us.reserve(set->cases.size());
  double labels = 0.0;
  for (const BenchCase& c : set->cases) {
    const double started = thread_cpu_us();
    const oracle::RcspAnswer answer = oracles[c.map]->solve(c.start, c.goal, set->min_safety, 1.0);
    single_us.push_back(thread_cpu_us() - started);
    labels += static_cast<double>(answer.pareto_labels);
    const bool agrees = answer.near_boundary()
                            ? answer.moves_loose <= c.optimal_moves &&
                                  (answer.moves_tight < 0 || c.optimal_moves <= answer.moves_tight)
                            : answer.moves == c.optimal_moves;
    if (!agrees) {
      state.SkipWithError("Boost disagrees with the engine on a bench case");
      return;
    }
  }
  const LoopClock clock;
  for (auto _ : state) {
    for (const BenchCase& c : set->cases) {
      oracle::RcspAnswer answer = oracles[c.map]->solve(c.start, c.goal, set->min_safety, 1.0);
      benchmark::DoNotOptimize(answer.moves);
    }
  }
  // Boost reports no expansion count; "expanded" is left out rather than faked.
  set_counters(state, clock, set->cases.size(), 0.0, 0.0, single_us);
  state.counters.erase("expanded");
  state.counters.erase("generated");
  state.counters["goal_pareto_labels"] = labels / static_cast<double>(set->cases.size());
}

void register_all() {
  const EngineMode modes[] = {
      {"manhattan", HeuristicKind::manhattan, false, false},
      {"manhattan+prune", HeuristicKind::manhattan, true, false},
      {"bfs", HeuristicKind::bfs, false, false},
      {"bfs+prune", HeuristicKind::bfs, true, false},
      {"paper:manhattan", HeuristicKind::manhattan, false, true},
      {"manhattan:grid-order", HeuristicKind::manhattan, false, false, false},
      {"bfs+prune:grid-order", HeuristicKind::bfs, true, false, false},
  };
  for (const CaseSet* set : {&random_cases(), &wind_cases()}) {
    std::fprintf(stderr, "%s: %zu cases from %zu test maps, eps %.2f\n", set->kind.c_str(), set->cases.size(),
                 set->maps.size(), set->min_safety);
    for (const EngineMode& mode : modes) {
      benchmark::RegisterBenchmark(("search/" + set->kind + "/" + mode.name).c_str(), bench_engine, set, mode)
          ->Unit(benchmark::kMillisecond);
    }
    benchmark::RegisterBenchmark(("prune_pass/" + set->kind).c_str(), bench_prune_pass, set)
        ->Unit(benchmark::kMillisecond);
    benchmark::RegisterBenchmark(("boost_rcsp/" + set->kind).c_str(), bench_boost, set)
        ->Unit(benchmark::kMillisecond);
  }
  // Without pruning a 256 x 256 query can take millions of labels: the pruned modes only.
  const CaseSet* large = &large_random_cases();
  std::fprintf(stderr, "%s: %zu cases from %zu generated maps, eps %.2f\n", large->kind.c_str(), large->cases.size(),
               large->maps.size(), large->min_safety);
  for (const EngineMode& mode : modes) {
    if (!mode.prune || mode.paper_mode || !mode.rank_children) continue;
    benchmark::RegisterBenchmark(("search/" + large->kind + "/" + mode.name).c_str(), bench_engine, large, mode)
        ->Unit(benchmark::kMillisecond);
  }
  benchmark::RegisterBenchmark(("prune_pass/" + large->kind).c_str(), bench_prune_pass, large)
      ->Unit(benchmark::kMillisecond);
}

}  // namespace
}  // namespace riskstar

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  riskstar::register_all();
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
