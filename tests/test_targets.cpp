// The oracle table and the paper's expert labels: hand examples, brute force on small grids, and
// the properties the planner relies on (exact at the start, admissible, optimal search) on the
// seed maps.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <limits>

#include "engine/cases.h"
#include "engine/random_maps.h"
#include "engine/search.h"
#include "engine/targets.h"
#include "oracles/brute_force.h"
#include "tests/test_support.h"

namespace riskstar {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();

using test_support::make_map;

// The paper's worked 2 x 2 example: g00 = 0, g01 = 0.1, g10 = 0.05, g11 (goal) = 0.05, eps 0.9.
// Flat index x * 2 + y: g00 = 0, g01 = 1, g10 = 2, g11 = 3.
RiskMap paper_example() { return make_map(2, 2, {0.0, 0.1, 0.05, 0.05}); }

TEST(Oracle, PaperExampleByHand) {
  const HeuristicTable table = oracle_table(paper_example(), 0, 3, 0.9);
  // g01 is reached with 0.9 at best and 0.9 * 0.95 < 0.9: no feasible path passes through it.
  EXPECT_EQ(table.values[0], 2.0f);
  EXPECT_EQ(table.values[1], kInf);
  EXPECT_EQ(table.values[2], 1.0f);
  EXPECT_EQ(table.values[3], 0.0f);
  EXPECT_FALSE(table.consistent);
}

TEST(Oracle, FrontsHoldTheTradeOff) {
  // A 1 x 5 strip cannot trade, so use a ring: from (1,0) to (1,2) around a building at (1,1),
  // over the top row (risky) or the bottom row (safe), both 4 moves; plus a longer safe detour.
  const RiskMap map = make_map(3, 3, {0.0, 0.05, 0.0,  //
                                      0.0, 1.0, 0.0,   //
                                      0.0, 0.0, 0.0});
  GoalFronts fronts;
  fronts.compute(map, 5, 0.5);
  const auto front = fronts.front(3);
  ASSERT_EQ(front.size(), 1u);  // both 4-move routes exist; the safe one dominates
  EXPECT_EQ(front[0].moves, 4);
  EXPECT_DOUBLE_EQ(front[0].safety, 1.0);
  // From (0,0): 3 moves through the risky (0,1), or 5 moves around the bottom at safety 1.
  const auto corner = fronts.front(0);
  ASSERT_EQ(corner.size(), 2u);
  EXPECT_EQ(corner[0].moves, 3);
  EXPECT_DOUBLE_EQ(corner[0].safety, 0.95);
  EXPECT_EQ(corner[1].moves, 5);
  EXPECT_DOUBLE_EQ(corner[1].safety, 1.0);
  EXPECT_EQ(fronts.fewest_moves(0, 0.96), 3);   // 0.96 * 0.95 >= 0.5
  fronts.compute(map, 5, 0.96);
  EXPECT_EQ(fronts.fewest_moves(0, 1.0), 5);    // 0.95 < 0.96: the detour is the only way
  EXPECT_EQ(fronts.fewest_moves(0, 0.9), -1);
}

// Reference for best_safety_from_start: relax every edge until nothing changes (Bellman-Ford).
std::vector<double> best_safety_by_relaxation(const RiskMap& map, int start, double sigma0) {
  std::vector<double> best(map.cells(), 0.0);
  best[start] = sigma0;
  for (bool changed = true; changed;) {
    changed = false;
    for (int v = 0; v < map.cells(); ++v) {
      for (int u = 0; u < map.cells(); ++u) {
        const int d = std::abs(map.x_of(u) - map.x_of(v)) + std::abs(map.y_of(u) - map.y_of(v));
        if (d != 1 || !map.passable(u) || best[v] * map.safety(u) <= best[u]) continue;
        best[u] = best[v] * map.safety(u);
        changed = true;
      }
    }
  }
  return best;
}

TEST(Oracle, MatchesBruteForceOnEverySmallQuery) {
  // 4 x 4 maps with risks up to 0.15 and eps 0.75: the constraint binds often.
  RandomMapOptions options;
  options.rows = 4;
  options.cols = 4;
  options.free_fraction = 0.25;
  options.risky_fraction = 0.6;
  options.building_fraction = 0.15;
  options.max_risk = 0.15;
  const double eps = 0.75;
  int binding = 0;  // cells where the oracle exceeds the plain hop distance
  for (const RiskMap& map : generate_random_maps(options, 25, 2024)) {
    for (int goal = 0; goal < map.cells(); ++goal) {
      if (!map.passable(goal)) continue;
      GoalFronts fronts;
      fronts.compute(map, goal, eps);
      for (int start = 0; start < map.cells(); ++start) {
        if (!map.passable(start)) continue;
        std::vector<double> best;
        best_safety_from_start(map, start, 1.0, 0.0, best);
        const std::vector<double> reference = best_safety_by_relaxation(map, start, 1.0);
        for (int v = 0; v < map.cells(); ++v) ASSERT_DOUBLE_EQ(best[v], reference[v]);
        HeuristicTable table;
        oracle_table(fronts, best, table);
        for (int v = 0; v < map.cells(); ++v) {
          const auto answer = oracle::brute_force_shortest(map, v, goal, eps, best[v]);
          const float expected = answer.feasible ? static_cast<float>(answer.moves) : kInf;
          ASSERT_EQ(table.values[v], expected) << "start " << start << " goal " << goal << " cell " << v;
          const auto unconstrained = oracle::brute_force_shortest(map, v, goal, 1e-9, 1.0);
          if (answer.feasible && answer.moves > unconstrained.moves) ++binding;
        }
      }
    }
  }
  EXPECT_GT(binding, 100);  // the test exercises the safety trade-off, not just hop distance
}

struct SeedCase {
  const char* file;
  double eps;
};

class OracleOnSeedMaps : public ::testing::TestWithParam<SeedCase> {};

TEST_P(OracleOnSeedMaps, ExactAtStartAdmissibleAndOptimalInSearch) {
  const std::string path = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/" + GetParam().file;
  const double eps = GetParam().eps;
  const std::vector<RiskMap> all = load_maps(path);
  const std::vector<int> test = split_indices(path, "test", static_cast<int>(all.size()));
  std::vector<RiskMap> maps;
  for (int i = 0; i < 6; ++i) maps.push_back(all[test[i]]);
  CaseFilter filter;
  filter.min_safety = eps;
  std::vector<Case> cases = select_cases(maps, filter, 1);
  sample_cases(cases, 300, 17);
  ASSERT_EQ(cases.size(), 300u);
  Planner planner;
  SearchOptions exact;
  exact.min_safety = eps;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  SearchOptions plain = exact;
  plain.heuristic = HeuristicKind::zero;
  plain.prune = false;
  SearchOptions manhattan = plain;
  manhattan.heuristic = HeuristicKind::manhattan;
  double oracle_expanded = 0, manhattan_expanded = 0;
  for (const Case& c : cases) {
    const RiskMap& map = maps[c.map];
    const SearchResult truth = planner.plan(map, c.start, c.goal, exact);
    ASSERT_TRUE(truth.found());
    ASSERT_EQ(truth.moves, c.optimal_moves);
    const HeuristicTable table = oracle_table(map, c.start, c.goal, eps);
    EXPECT_EQ(table.values[c.start], static_cast<float>(truth.moves));
    // Admissible along the optimal path: never above the moves that remain.
    for (std::size_t i = 0; i < truth.path.size(); ++i) {
      EXPECT_LE(table.values[truth.path[i]], static_cast<float>(truth.moves - static_cast<int>(i)));
    }
    const SearchResult guided = planner.plan(map, c.start, c.goal, plain, table);
    ASSERT_TRUE(guided.found());
    EXPECT_EQ(guided.moves, truth.moves);
    EXPECT_TRUE(path_is_valid(map, guided.path, c.start, c.goal));
    EXPECT_GE(path_safety(map, guided.path, 1.0), eps);
    oracle_expanded += static_cast<double>(guided.expanded);
    manhattan_expanded += static_cast<double>(planner.plan(map, c.start, c.goal, manhattan).expanded);
  }
  // The tightest table guides far better than the paper's baseline. (Against bfs + pruning it is
  // close either way on these maps: ties in f decide, so no order is asserted there.)
  EXPECT_LT(oracle_expanded, 0.5 * manhattan_expanded);
}

TEST_P(OracleOnSeedMaps, TightAtEveryCellAgainstThePlanner) {
  // h(v) is exactly the planner's answer for a query from v that starts with v's best safety.
  const std::string path = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/" + GetParam().file;
  const double eps = GetParam().eps;
  const RiskMap map = load_map(path, split_indices(path, "test", static_cast<int>(load_maps(path).size()))[0]);
  CaseFilter filter;
  filter.min_safety = eps;
  std::vector<Case> cases = select_cases(map, 0, filter);
  sample_cases(cases, 5, 3);
  Planner planner;
  for (const Case& c : cases) {
    GoalFronts fronts;
    fronts.compute(map, c.goal, eps);
    std::vector<double> best;
    best_safety_from_start(map, c.start, 1.0, 0.0, best);
    HeuristicTable table;
    oracle_table(fronts, best, table);
    for (int v = 0; v < map.cells(); ++v) {
      if (!map.passable(v) || best[v] < eps) {
        EXPECT_EQ(table.values[v], kInf);
        continue;
      }
      SearchOptions from_v;
      from_v.min_safety = eps;
      from_v.initial_safety = best[v];
      from_v.heuristic = HeuristicKind::bfs;
      from_v.prune = true;
      const SearchResult result = planner.plan(map, v, c.goal, from_v);
      EXPECT_EQ(table.values[v], result.found() ? static_cast<float>(result.moves) : kInf)
          << "cell " << v << " goal " << c.goal;
    }
  }
}

INSTANTIATE_TEST_SUITE_P(SeedMaps, OracleOnSeedMaps,
                         ::testing::Values(SeedCase{"random.npy", 0.9}, SeedCase{"wind.npy", 0.8}),
                         [](const auto& info) { return std::string(info.param.eps == 0.9 ? "random" : "wind"); });

TEST(ExpertLabels, PaperExampleByHand) {
  const RiskMap map = paper_example();
  GoalFronts fronts;
  fronts.compute(map, 3, 0.9);
  std::vector<double> best;
  best_safety_from_start(map, 0, 1.0, 0.0, best);
  std::vector<float> labels;
  const std::vector<int> path = {0, 2, 3};
  expert_labels(map, fronts, best, path, ExpertLabelOptions{0.0f, 100.0f}, labels);
  EXPECT_EQ(labels, (std::vector<float>{0.0f, 100.0f, 0.0f, 0.0f}));
  expert_labels(map, fronts, best, path, ExpertLabelOptions{0.5f, -1.0f}, labels);
  EXPECT_EQ(labels, (std::vector<float>{0.5f, -1.0f, 0.5f, 0.0f}));  // the goal keeps 0
  expert_labels(map, fronts, best, {}, ExpertLabelOptions{0.5f, -1.0f}, labels);
  EXPECT_EQ(labels, (std::vector<float>{2.0f, -1.0f, 1.0f, 0.0f}));  // Manhattan elsewhere
}

TEST(ExpertLabels, RulesOnSeedWindMap) {
  const std::string path = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";
  const RiskMap map = load_map(path, 0);
  CaseFilter filter;
  filter.min_safety = 0.8;
  std::vector<Case> cases = select_cases(map, 0, filter);
  ASSERT_FALSE(cases.empty());
  sample_cases(cases, 20, 5);
  Planner planner;
  SearchOptions exact;
  exact.min_safety = 0.8;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  int unreachable = 0;
  for (const Case& c : cases) {
    const SearchResult truth = planner.plan(map, c.start, c.goal, exact);
    GoalFronts fronts;
    fronts.compute(map, c.goal, 0.8);
    std::vector<double> best;
    best_safety_from_start(map, c.start, 1.0, 0.0, best);
    std::vector<float> labels;
    expert_labels(map, fronts, best, truth.path, ExpertLabelOptions{0.5f, 100.0f}, labels);
    std::vector<char> on_path(map.cells(), 0);
    for (int v : truth.path) on_path[v] = 1;
    const HeuristicTable oracle = [&] { HeuristicTable t; oracle_table(fronts, best, t); return t; }();
    for (int v = 0; v < map.cells(); ++v) {
      const int manhattan = std::abs(map.x_of(v) - map.x_of(c.goal)) + std::abs(map.y_of(v) - map.y_of(c.goal));
      if (v == c.goal) {
        EXPECT_EQ(labels[v], 0.0f);
      } else if (on_path[v]) {
        EXPECT_EQ(labels[v], 0.5f);
      } else if (labels[v] == 100.0f) {
        ++unreachable;
        // Marked cells are exactly those the oracle finds no feasible continuation for.
        EXPECT_EQ(oracle.values[v], kInf) << "cell " << v;
        EXPECT_LT(best[v] * fronts.best_safety_to_goal(v), 0.8);
      } else {
        EXPECT_EQ(labels[v], static_cast<float>(manhattan));
        EXPECT_LT(oracle.values[v], kInf) << "cell " << v;
      }
    }
  }
  EXPECT_GT(unreachable, 0);  // buildings at least
}

}  // namespace
}  // namespace riskstar
