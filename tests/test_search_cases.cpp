// ASD A* on hand-made cases: the paper's 2 x 2 worked example, shapes from 1 x 1 to 32 x 32, the
// edges of the query space (start = goal, eps = 1, tiny eps, sigma0 < eps, no route) and the budget.

#include <cmath>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "engine/errors.h"
#include "engine/heuristics.h"
#include "engine/risk_map.h"
#include "engine/search.h"
#include "tests/oracles/boost_rcsp.h"
#include "tests/oracles/brute_force.h"
#include "tests/test_support.h"

namespace riskstar {
namespace {

using test_support::make_map;

SearchOptions options_for(double eps, HeuristicKind heuristic = HeuristicKind::manhattan,
                          double sigma0 = 1.0) {
  SearchOptions options;
  options.min_safety = eps;
  options.initial_safety = sigma0;
  options.heuristic = heuristic;
  return options;
}

struct ExactMode {
  HeuristicKind heuristic;
  bool prune;
};

const ExactMode kExactModes[] = {
    {HeuristicKind::zero, false}, {HeuristicKind::zero, true},      {HeuristicKind::manhattan, false},
    {HeuristicKind::manhattan, true}, {HeuristicKind::bfs, false}, {HeuristicKind::bfs, true},
};

std::string mode_name(const ExactMode& mode) {
  return std::string(heuristic_name(mode.heuristic)) + (mode.prune ? "+prune" : "");
}

// Every exact mode returns `expected_moves` (-1: no path) and, when found, a sound path.
void expect_all_modes(const RiskMap& map, int start, int goal, double eps, double sigma0,
                      int expected_moves) {
  Planner planner;
  for (const ExactMode& mode : kExactModes) {
    SearchOptions options = options_for(eps, mode.heuristic, sigma0);
    options.prune = mode.prune;
    const SearchResult result = planner.plan(map, start, goal, options);
    SCOPED_TRACE(mode_name(mode));
    if (expected_moves < 0) {
      EXPECT_EQ(result.status, SearchStatus::no_path);
      continue;
    }
    ASSERT_EQ(result.status, SearchStatus::found);
    EXPECT_EQ(result.moves, expected_moves);
    std::string why;
    EXPECT_TRUE(path_is_valid(map, result.path, start, goal, &why)) << why;
    EXPECT_EQ(static_cast<int>(result.path.size()), result.moves + 1);
    EXPECT_GE(path_safety(map, result.path, sigma0), eps);
  }
}

// Every exact mode agrees with Boost (away from the feasibility boundary).
void expect_all_modes_match_boost(const RiskMap& map, int start, int goal, double eps, double sigma0) {
  const oracle::RcspAnswer boost = oracle::rcsp_shortest(map, start, goal, eps, sigma0);
  ASSERT_FALSE(boost.near_boundary()) << "pick a query away from the feasibility boundary";
  expect_all_modes(map, start, goal, eps, sigma0, boost.moves);
}

// ---------------------------------------------------------------------------------------------
// The paper's worked example (section "Additional safe dimension A*"). The paper names cells g_xy
// with x horizontal and y vertical: g00 left-bottom, g01 left-top, g10 right-bottom, g11 right-top.
// Flat index x * cols + y: g00 = 0, g01 = 1, g10 = 2, g11 = 3.

RiskMap paper_example() { return make_map(2, 2, {0.0, 0.1, 0.05, 0.05}); }
constexpr int g00 = 0, g01 = 1, g10 = 2, g11 = 3;

TEST(SearchCases, PaperExampleFindsTheSaferRoute) {
  // The narrative's outcome: T1 = g00, g01, g11 has safety 0.9 * 0.95 = 0.855 < 0.9, infeasible;
  // T2 = g00, g10, g11 has 0.95 * 0.95 = 0.9025 and is the answer.
  const RiskMap map = paper_example();
  expect_all_modes(map, g00, g11, 0.9, 1.0, 2);
  Planner planner;
  const SearchResult result = planner.plan(map, g00, g11, options_for(0.9));
  ASSERT_TRUE(result.found());
  EXPECT_EQ(result.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_DOUBLE_EQ(result.safety, 0.9025);
}

TEST(SearchCases, PaperExampleLabelsWithManhattan) {
  // Labels (cell, g, safety), f = g + Manhattan:
  //   (g00, 0, 1) generated, expanded: up gives (g01, 1, 0.9) at f 2 (0.9 >= eps: kept, as in the
  //   paper), right gives (g10, 1, 0.95) at f 2. Among equal f the engine pops the newest label
  //   (LIFO), so (g10, 1, 0.95) is expanded next, where the paper, popping first-in first, expands
  //   (g01, 1, 0.9) first. Expanding (g10, 1, 0.95): up gives (g11, 2, 0.9025) at f 2, generated;
  //   left gives (g00, 2, 0.95), dominated by the expanded (g00, 0, 1): dropped. The goal label
  //   pops next. (g01, 1, 0.9) is never expanded, so its dead ends (g11, 0.855) below eps and
  //   (g00, 0.9) dominated are never looked at.
  const RiskMap map = paper_example();
  SearchOptions options = options_for(0.9);
  options.record_expansions = true;
  Planner planner;
  const SearchResult result = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(result.found());
  EXPECT_EQ(result.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_EQ(result.moves, 2);
  EXPECT_DOUBLE_EQ(result.safety, 0.9025);
  EXPECT_EQ(result.generated, 4);  // g00, g01, g10, g11
  EXPECT_EQ(result.expanded, 2);   // g00, g10 (the goal pop is not counted)
  EXPECT_EQ(result.expansions_per_cell, (std::vector<int>{1, 0, 1, 0}));

  // First-in first-out ties give the narrative step by step: (g01, 1, 0.9) is expanded first and
  // finds (g11, 0.855) below eps and (g00, 0.9) dominated; then (g10, 1, 0.95) is expanded,
  // queues (g11, 2, 0.9025) and drops (g00, 0.95); the goal label pops.
  options.fifo_ties = true;
  const SearchResult narrative = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(narrative.found());
  EXPECT_EQ(narrative.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_DOUBLE_EQ(narrative.safety, 0.9025);
  EXPECT_EQ(narrative.generated, 4);
  EXPECT_EQ(narrative.expanded, 3);
  EXPECT_EQ(narrative.expansions_per_cell, (std::vector<int>{1, 1, 1, 0}));
  options.fifo_ties = false;

  // With h = 0 the tie is broken the other way round by f itself: (g10) is expanded at f 1, the
  // goal label goes to f 2, and (g01, 1, 0.9) at f 1 is expanded before it, exactly as in the
  // paper: its neighbours (g11, 0.855) fall below eps and (g00, 0.9) is dominated.
  options.heuristic = HeuristicKind::zero;
  const SearchResult zero = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(zero.found());
  EXPECT_EQ(zero.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_EQ(zero.generated, 4);
  EXPECT_EQ(zero.expanded, 3);
  EXPECT_EQ(zero.expansions_per_cell, (std::vector<int>{1, 1, 1, 0}));

  // Pruning sees that g01 can reach g11 only with 0.9 * 0.95 < 0.9: (g01, 1, 0.9) is not generated.
  options.heuristic = HeuristicKind::manhattan;
  options.prune = true;
  const SearchResult pruned = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(pruned.found());
  EXPECT_EQ(pruned.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_EQ(pruned.generated, 3);
  EXPECT_EQ(pruned.expanded, 2);
}

TEST(SearchCases, PaperExampleInPaperMode) {
  // Paper mode pops first-in first-out and generates neighbours up, left, right, down, as the
  // narrative does, but its feasibility is strict (safety > eps, the paper's definition of a valid
  // flight plan). At eps 0.9 that drops (g01, 1, 0.9), which the narrative keeps.
  const RiskMap map = paper_example();
  SearchOptions options = options_for(0.9);
  options.paper_mode = true;
  options.record_expansions = true;
  Planner planner;
  const SearchResult strict = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(strict.found());
  EXPECT_EQ(strict.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_DOUBLE_EQ(path_safety(map, strict.path, 1.0), 0.9025);
  EXPECT_EQ(strict.generated, 3);  // g00, g10, g11
  EXPECT_EQ(strict.expanded, 2);

  // Just below 0.9 the narrative comes out step by step: (g00, 1) expanded; (g01, 0.9) then
  // (g10, 0.95) queued at f 2; (g01, 0.9) expanded first: (g11, 0.855) below eps, (g00, 0.9)
  // dominated; (g10, 0.95) expanded: (g11, 0.9025) queued, (g00, 0.95) dominated; goal popped.
  options.min_safety = 0.89;
  const SearchResult narrative = planner.plan(map, g00, g11, options);
  ASSERT_TRUE(narrative.found());
  EXPECT_EQ(narrative.path, (std::vector<int>{g00, g10, g11}));
  EXPECT_EQ(narrative.generated, 4);
  EXPECT_EQ(narrative.expanded, 3);
  EXPECT_EQ(narrative.expansions_per_cell, (std::vector<int>{1, 1, 1, 0}));
}

TEST(SearchCases, PaperExampleHasNoRouteAboveItsBestSafety) {
  const RiskMap map = paper_example();
  expect_all_modes(map, g00, g11, 0.95, 1.0, -1);
  expect_all_modes(map, g00, g11, 0.9, 0.99, -1);  // 0.99 * 0.9025 < 0.9
  expect_all_modes(map, g00, g11, 0.85, 1.0, 2);   // now T1 (0.855) is feasible too
}

// ---------------------------------------------------------------------------------------------
// Shapes

TEST(SearchCases, OneByOne) {
  const RiskMap map = make_map(1, 1, {0.3});
  // The start's own risk is not charged: the empty path has safety sigma0.
  expect_all_modes(map, 0, 0, 0.9, 1.0, 0);
  expect_all_modes(map, 0, 0, 0.9, 0.95, 0);
  expect_all_modes(map, 0, 0, 0.9, 0.5, -1);
  Planner planner;
  const SearchResult result = planner.plan(map, 0, 0, options_for(0.9, HeuristicKind::manhattan, 0.95));
  ASSERT_TRUE(result.found());
  EXPECT_EQ(result.path, (std::vector<int>{0}));
  EXPECT_DOUBLE_EQ(result.safety, 0.95);
  EXPECT_EQ(result.expanded, 0);
  EXPECT_EQ(result.generated, 1);
}

TEST(SearchCases, OneByN) {
  RiskMap map = make_map(1, 9, {0.0, 0.01, 0.02, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0});
  const double whole_row = 0.99 * 0.98 * 0.95;  // 0.92169
  expect_all_modes(map, 0, 8, 0.9, 1.0, 8);
  expect_all_modes(map, 8, 0, 0.9, 1.0, 8);  // the goal's risk counts, the start's does not
  expect_all_modes(map, 0, 8, whole_row * 1.001, 1.0, -1);
  expect_all_modes(map, 0, 8, whole_row * 0.999, 1.0, 8);
  expect_all_modes(map, 2, 6, 0.9, 1.0, 4);
  map.risk[4] = 1.0;  // a building cuts the row
  expect_all_modes(map, 0, 8, 1e-300, 1.0, -1);
  expect_all_modes(map, 0, 3, 0.9, 1.0, 3);
}

TEST(SearchCases, FiveByNineDetour) {
  // A wall of buildings at y = 4 with two gaps: (2, 4) on the straight line, risk 0.15, and
  // (4, 4), risk 0.05, four moves longer. Everything else is risk free.
  std::vector<double> risk(5 * 9, 0.0);
  for (int x = 0; x < 5; ++x) risk[x * 9 + 4] = 1.0;
  risk[2 * 9 + 4] = 0.15;
  risk[4 * 9 + 4] = 0.05;
  const RiskMap map = make_map(5, 9, risk);
  const int start = map.index(2, 0);
  const int goal = map.index(2, 8);
  expect_all_modes(map, start, goal, 0.8, 1.0, 8);     // straight through (2, 4)
  expect_all_modes(map, start, goal, 0.9, 1.0, 12);    // around through (4, 4)
  expect_all_modes(map, start, goal, 0.96, 1.0, -1);   // neither gap is safe enough
  expect_all_modes(map, start, goal, 0.9, 0.94, -1);   // 0.94 * 0.95 < 0.9
  expect_all_modes_match_boost(map, start, goal, 0.9, 1.0);
  expect_all_modes_match_boost(map, map.index(0, 0), map.index(4, 8), 0.9, 1.0);
}

TEST(SearchCases, ThirtyTwoByThirtyTwoOpenGrid) {
  const RiskMap map = make_map(32, 32, std::vector<double>(32 * 32, 0.0));
  expect_all_modes(map, 0, 32 * 32 - 1, 1.0, 1.0, 62);
  // A perfect heuristic and deepest-first ties: the search walks straight to the goal.
  Planner planner;
  for (HeuristicKind kind : {HeuristicKind::manhattan, HeuristicKind::bfs}) {
    const SearchResult result = planner.plan(map, 0, 32 * 32 - 1, options_for(1.0, kind));
    ASSERT_TRUE(result.found());
    EXPECT_EQ(result.expanded, 62) << heuristic_name(kind);
  }
}

TEST(SearchCases, ThirtyTwoByThirtyTwoRandomMatchesBoost) {
  std::mt19937_64 rng(32);
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  std::vector<double> risk(32 * 32);
  for (double& r : risk) {
    const double pick = unit(rng);
    r = pick < 0.2 ? 0.0 : pick < 0.8 ? unit(rng) * 0.01 : pick < 0.85 ? 0.05 + unit(rng) * 0.2 : 1.0;
  }
  const RiskMap map = make_map(32, 32, risk);
  int compared = 0;
  for (int trial = 0; trial < 40 && compared < 12; ++trial) {
    const int start = static_cast<int>(rng() % 1024);
    const int goal = static_cast<int>(rng() % 1024);
    if (!map.passable(start) || !map.passable(goal)) continue;
    const double eps = trial % 2 == 0 ? 0.9 : 0.8;
    const oracle::RcspAnswer boost = oracle::rcsp_shortest(map, start, goal, eps, 1.0);
    if (boost.near_boundary()) continue;
    expect_all_modes(map, start, goal, eps, 1.0, boost.moves);
    ++compared;
  }
  EXPECT_GE(compared, 10);
}

TEST(SearchCases, SeedMapsMatchBoost) {
  for (const auto& [file, eps] : {std::pair<const char*, double>{"random.npy", 0.9}, {"wind.npy", 0.8}}) {
    const std::vector<RiskMap> maps = load_maps(std::string(RISKSTAR_TEST_DATA) + "/seed-maps/" + file);
    ASSERT_FALSE(maps.empty());
    std::mt19937_64 rng(5);
    for (int trial = 0; trial < 6; ++trial) {
      const RiskMap& map = maps[rng() % maps.size()];
      int start, goal;
      do {
        start = static_cast<int>(rng() % static_cast<unsigned>(map.cells()));
        goal = static_cast<int>(rng() % static_cast<unsigned>(map.cells()));
      } while (!map.passable(start) || !map.passable(goal));
      SCOPED_TRACE(std::string(file) + " trial " + std::to_string(trial));
      expect_all_modes_match_boost(map, start, goal, eps, 1.0);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// The edges of the query space

TEST(SearchCases, StartEqualsGoal) {
  const RiskMap map = make_map(3, 3, {0.0, 0.1, 0.0, 0.2, 0.4, 0.0, 0.0, 1.0, 0.0});
  const int center = map.index(1, 1);
  expect_all_modes(map, center, center, 0.9, 1.0, 0);
  expect_all_modes(map, center, center, 0.9, 0.9, 0);
  expect_all_modes(map, center, center, 0.9, 0.89, -1);
  Planner planner;
  SearchOptions options = options_for(0.5, HeuristicKind::bfs, 0.7);
  const SearchResult result = planner.plan(map, center, center, options);
  ASSERT_TRUE(result.found());
  EXPECT_EQ(result.path, (std::vector<int>{center}));
  EXPECT_DOUBLE_EQ(result.safety, 0.7);
  EXPECT_EQ(result.expanded, 0);
}

TEST(SearchCases, InvalidQueriesThrowInputError) {
  const RiskMap map = make_map(2, 3, {0.0, 1.0, 0.2, 0.0, 0.0, 0.0});
  const SearchOptions ok = options_for(0.9);
  EXPECT_NO_THROW(validate_query(map, 0, 5, ok, "test.npy"));
  auto message_of = [&](int start, int goal, const SearchOptions& options) -> std::string {
    try {
      validate_query(map, start, goal, options, "test.npy");
    } catch (const InputError& error) {
      return error.what();
    }
    return "";
  };
  const std::string on_building = message_of(1, 5, ok);
  EXPECT_NE(on_building.find("test.npy"), std::string::npos) << on_building;
  EXPECT_NE(on_building.find("building"), std::string::npos) << on_building;
  EXPECT_NE(on_building.find("(0, 1)"), std::string::npos) << on_building;
  EXPECT_NE(message_of(0, 1, ok).find("building"), std::string::npos);  // goal on a building
  EXPECT_NE(message_of(-1, 5, ok), "");
  EXPECT_NE(message_of(0, 6, ok), "");
  for (double eps : {0.0, -0.1, 1.0000001, std::numeric_limits<double>::quiet_NaN()}) {
    EXPECT_NE(message_of(0, 5, options_for(eps)), "") << "eps " << eps;
  }
  // sigma0 0 leaves every path below any eps: refused like eps 0 (the search itself answers it).
  for (double sigma0 : {-0.01, 0.0, 1.01, std::numeric_limits<double>::quiet_NaN()}) {
    EXPECT_NE(message_of(0, 5, options_for(0.9, HeuristicKind::manhattan, sigma0)), "")
        << "sigma0 " << sigma0;
  }
  EXPECT_EQ(message_of(0, 5, options_for(1.0, HeuristicKind::manhattan, 1.0)), "");  // upper bounds in
  EXPECT_EQ(message_of(0, 5, options_for(1e-300, HeuristicKind::manhattan, 1e-300)), "");

  // A map of buildings only has no valid query at all.
  const RiskMap buildings = make_map(3, 3, std::vector<double>(9, 1.0));
  for (int cell = 0; cell < 9; ++cell) {
    EXPECT_THROW(validate_query(buildings, cell, cell, ok, "buildings.npy"), InputError);
  }
}

TEST(SearchCases, EpsOneAllowsOnlyRiskFreeRoutes) {
  // The direct route (0, 0) -> (0, 1) -> (0, 2) carries a risk of 1e-6; the detour is risk free.
  const RiskMap map = make_map(3, 3, {0.0, 1e-6, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0});
  expect_all_modes(map, map.index(0, 0), map.index(0, 2), 1.0, 1.0, 6);
  expect_all_modes(map, map.index(0, 0), map.index(0, 2), 0.999, 1.0, 2);
  expect_all_modes(map, map.index(0, 0), map.index(0, 2), 1.0, 0.999, -1);
  expect_all_modes_match_boost(map, map.index(0, 0), map.index(0, 2), 1.0, 1.0);
}

TEST(SearchCases, TinyEpsIsThePlainShortestPath) {
  std::mt19937_64 rng(3);
  for (int trial = 0; trial < 20; ++trial) {
    std::vector<double> risk(12 * 12);
    for (double& r : risk) r = rng() % 4 == 0 ? 1.0 : 0.5 + 0.4 * static_cast<double>(rng() % 1000) / 1000;
    const RiskMap map = make_map(12, 12, risk);
    int start, goal;
    do {
      start = static_cast<int>(rng() % 144);
      goal = static_cast<int>(rng() % 144);
    } while (!map.passable(start) || !map.passable(goal));
    // S >= 0.1 everywhere, so no simple path (<= 143 factors, safety >= 1e-143) falls below eps
    // 1e-300: the hop distance alone decides.
    const oracle::RcspAnswer plain = oracle::rcsp_shortest(map, start, goal, 1e-300, 1.0);
    SCOPED_TRACE("trial " + std::to_string(trial));
    expect_all_modes(map, start, goal, 1e-300, 1.0, plain.moves);
    // Boost's answer here is the BFS distance: check it independently.
    std::vector<int> hops(144, -1);
    std::vector<int> queue{goal};
    hops[goal] = 0;
    for (std::size_t head = 0; head < queue.size(); ++head) {
      const int cell = queue[head];
      const int x = map.x_of(cell), y = map.y_of(cell);
      const int nx[4] = {x, x + 1, x - 1, x}, ny[4] = {y + 1, y, y, y - 1};
      for (int k = 0; k < 4; ++k) {
        if (!map.contains(nx[k], ny[k])) continue;
        const int next = map.index(nx[k], ny[k]);
        if (hops[next] < 0 && map.passable(next)) {
          hops[next] = hops[cell] + 1;
          queue.push_back(next);
        }
      }
    }
    EXPECT_EQ(plain.moves, hops[start]);
  }
}

TEST(SearchCases, Sigma0BelowEpsHasNoPath) {
  const RiskMap map = make_map(3, 3, std::vector<double>(9, 0.0));
  for (int goal : {0, 8}) expect_all_modes(map, 0, goal, 0.9, 0.8, -1);
  expect_all_modes(map, 0, 8, 0.9, 0.0, -1);
  Planner planner;
  const SearchResult result = planner.plan(map, 0, 8, options_for(0.9, HeuristicKind::manhattan, 0.8));
  EXPECT_EQ(result.status, SearchStatus::no_path);
  EXPECT_EQ(result.expanded, 0);
}

TEST(SearchCases, NoPassableRoute) {
  // The goal (3, 3) is walled in by buildings; everything else is risk free.
  std::vector<double> risk(5 * 5, 0.0);
  for (int cell : {2 * 5 + 3, 4 * 5 + 3, 3 * 5 + 2, 3 * 5 + 4}) risk[cell] = 1.0;
  const RiskMap map = make_map(5, 5, risk);
  const int goal = map.index(3, 3);
  expect_all_modes(map, 0, goal, 1e-300, 1.0, -1);
  Planner planner;
  SearchOptions paper = options_for(1e-300);
  paper.paper_mode = true;
  EXPECT_EQ(planner.plan(map, 0, goal, paper).status, SearchStatus::no_path);
  // BFS knows the start cannot reach the goal: nothing is generated at all.
  const SearchResult bfs = planner.plan(map, 0, goal, options_for(1e-300, HeuristicKind::bfs));
  EXPECT_EQ(bfs.status, SearchStatus::no_path);
  EXPECT_EQ(bfs.generated, 0);
}

TEST(SearchCases, LabelBudgetNeverGivesAWrongNoPath) {
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  Planner planner;
  int exceeded = 0;
  int found_under_budget = 0;
  for (int trial = 0; trial < 30; ++trial) {
    std::vector<double> risk(16 * 16);
    for (double& r : risk) {
      const double pick = unit(rng);
      r = pick < 0.2 ? 0.0 : pick < 0.8 ? unit(rng) * 0.01 : pick < 0.9 ? unit(rng) * 0.1 : 1.0;
    }
    const RiskMap map = make_map(16, 16, risk);
    int start, goal;
    do {
      start = static_cast<int>(rng() % 256);
      goal = static_cast<int>(rng() % 256);
    } while (!map.passable(start) || !map.passable(goal));
    for (bool paper_mode : {false, true}) {
      for (HeuristicKind kind : {HeuristicKind::zero, HeuristicKind::manhattan}) {
        SearchOptions options = options_for(0.9, kind);
        options.paper_mode = paper_mode;
        const SearchResult full = planner.plan(map, start, goal, options);
        ASSERT_NE(full.status, SearchStatus::budget_exceeded);
        for (std::int64_t budget : {1, 2, 3, 5, 10, 30, 100, 300, 1000}) {
          options.label_budget = budget;
          const SearchResult limited = planner.plan(map, start, goal, options);
          SCOPED_TRACE("budget " + std::to_string(budget) + (paper_mode ? " paper" : ""));
          if (limited.status == SearchStatus::budget_exceeded) {
            ++exceeded;
            EXPECT_GT(limited.generated, budget);
            continue;
          }
          // Finishing under the budget must give the unlimited answer.
          EXPECT_EQ(limited.status, full.status);
          EXPECT_EQ(limited.moves, full.moves);
          EXPECT_LE(limited.generated, budget);
          if (limited.found()) ++found_under_budget;
        }
      }
    }
  }
  EXPECT_GT(exceeded, 100);
  EXPECT_GT(found_under_budget, 10);
}

TEST(SearchCases, OnePlannerServesMapsOfEveryShape) {
  // Buffers kept between queries must not leak one map's state into the next.
  std::mt19937_64 rng(21);
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  Planner shared;
  for (int trial = 0; trial < 200; ++trial) {
    const int rows = 1 + static_cast<int>(rng() % 12);
    const int cols = 1 + static_cast<int>(rng() % 12);
    std::vector<double> risk(static_cast<std::size_t>(rows * cols));
    for (double& r : risk) r = rng() % 5 == 0 ? 1.0 : unit(rng) * 0.05;
    const RiskMap map = make_map(rows, cols, risk);
    const int start = static_cast<int>(rng() % static_cast<unsigned>(map.cells()));
    const int goal = static_cast<int>(rng() % static_cast<unsigned>(map.cells()));
    if (!map.passable(start) || !map.passable(goal)) continue;
    for (const ExactMode& mode : kExactModes) {
      SearchOptions options = options_for(0.85, mode.heuristic);
      options.prune = mode.prune;
      Planner fresh;
      const SearchResult expected = fresh.plan(map, start, goal, options);
      const SearchResult got = shared.plan(map, start, goal, options);
      EXPECT_EQ(got.status, expected.status) << mode_name(mode) << " trial " << trial;
      EXPECT_EQ(got.moves, expected.moves) << mode_name(mode) << " trial " << trial;
      EXPECT_EQ(got.path, expected.path) << mode_name(mode) << " trial " << trial;
      EXPECT_EQ(got.expanded, expected.expanded) << mode_name(mode) << " trial " << trial;
    }
  }
}

TEST(SearchCases, PathChecksRejectBadPaths) {
  const RiskMap map = make_map(2, 3, {0.0, 1.0, 0.2, 0.0, 0.5, 0.0});
  // Cells: (0, 0) = 0, (0, 1) = 1 building, (0, 2) = 2, (1, 0) = 3, (1, 1) = 4, (1, 2) = 5.
  std::string why;
  EXPECT_TRUE(path_is_valid(map, {0, 3, 4, 5, 2}, 0, 2, &why)) << why;
  EXPECT_TRUE(path_is_valid(map, {4}, 4, 4, &why)) << why;
  EXPECT_FALSE(path_is_valid(map, {}, 0, 2, &why));
  EXPECT_FALSE(path_is_valid(map, {0, 1, 2}, 0, 2, &why));     // through the building
  EXPECT_FALSE(path_is_valid(map, {0, 4, 5, 2}, 0, 2, &why));  // a diagonal step
  EXPECT_FALSE(path_is_valid(map, {0, 3, 4, 5}, 0, 2, &why));  // ends elsewhere
  EXPECT_FALSE(path_is_valid(map, {3, 4, 5, 2}, 0, 2, &why));  // starts elsewhere
  EXPECT_FALSE(path_is_valid(map, {0, 3, 3, 4}, 0, 4, &why));  // standing still is no move
  EXPECT_FALSE(path_is_valid(map, {0, 3, 9}, 0, 9, &why));     // off the grid
  // The start is not charged; every later cell is, in path order.
  EXPECT_DOUBLE_EQ(path_safety(map, {0, 3, 4, 5, 2}, 1.0), 0.5 * 0.8);
  EXPECT_DOUBLE_EQ(path_safety(map, {4, 5}, 0.9), 0.9);
  EXPECT_DOUBLE_EQ(path_safety(map, {4}, 0.7), 0.7);
}

TEST(SearchCases, TableOfTheWrongSizeThrows) {
  const RiskMap map = paper_example();
  HeuristicTable table;
  table.values = {0.0f, 1.0f, 2.0f};
  Planner planner;
  EXPECT_THROW(planner.plan(map, g00, g11, options_for(0.9), table), InputError);
}

// floor_with_bfs raises every value to the hop distance (and marks cells that walls cut off from
// the goal unreachable), so a table of zeros, floored, is the hop-distance table: the search must
// be the same, label for label. A wall-enclosed pocket holds cells a table wrongly calls reachable.
TEST(SearchCases, FloorWithBfsTurnsAZeroTableIntoTheHopDistance) {
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> unit(0.0, 0.3);
  RiskMap map = make_map(9, 9, std::vector<double>(81, 0.0));
  for (double& r : map.risk) r = unit(rng);
  for (int y = 0; y < 3; ++y) map.risk[map.index(2, y)] = 1.0;  // the pocket (0..1, 0..2)
  map.risk[map.index(0, 3)] = map.risk[map.index(1, 3)] = 1.0;
  for (int x = 4; x < 8; ++x) map.risk[map.index(x, 5)] = 1.0;  // a wall to go around
  const int start = map.index(8, 8);
  const int goal = map.index(5, 2);
  SearchOptions options = options_for(0.1, HeuristicKind::bfs);
  options.prune = true;
  Planner planner;
  const SearchResult bfs = planner.plan(map, start, goal, options);
  ASSERT_TRUE(bfs.found());

  HeuristicTable zeros;
  zeros.values.assign(81, 0.0f);
  zeros.floor_with_bfs = true;
  options.heuristic = HeuristicKind::table;
  const SearchResult floored = planner.plan(map, start, goal, options, zeros);
  HeuristicTable hops;  // the same values, given explicitly
  hops.values.resize(81);
  const std::vector<int> hop_distance = [&] {
    std::vector<int> d(81, -1);
    std::vector<int> queue{goal};
    d[goal] = 0;
    for (std::size_t q = 0; q < queue.size(); ++q) {
      const int c = queue[q];
      const int dx[] = {1, -1, 0, 0}, dy[] = {0, 0, 1, -1};
      for (int k = 0; k < 4; ++k) {
        const int x = map.x_of(c) + dx[k], y = map.y_of(c) + dy[k];
        if (!map.contains(x, y) || !map.passable(map.index(x, y)) || d[map.index(x, y)] >= 0) continue;
        d[map.index(x, y)] = d[c] + 1;
        queue.push_back(map.index(x, y));
      }
    }
    return d;
  }();
  for (int c = 0; c < 81; ++c) {
    hops.values[c] = hop_distance[c] < 0 ? std::numeric_limits<float>::infinity() : static_cast<float>(hop_distance[c]);
  }
  EXPECT_EQ(hop_distance[map.index(0, 0)], -1);  // the pocket is cut off
  const SearchResult explicit_hops = planner.plan(map, start, goal, options, hops);
  EXPECT_EQ(floored.moves, bfs.moves);
  EXPECT_EQ(floored.path, explicit_hops.path);
  EXPECT_EQ(floored.expanded, explicit_hops.expanded);
  EXPECT_EQ(floored.generated, explicit_hops.generated);

  // Without the floor the zero table is plain Dijkstra over labels: same answer, more work.
  zeros.floor_with_bfs = false;
  const SearchResult unfloored = planner.plan(map, start, goal, options, zeros);
  EXPECT_EQ(unfloored.moves, bfs.moves);
  EXPECT_GT(unfloored.expanded, floored.expanded);

  // A start inside the pocket: the floor marks it unreachable, so nothing is generated.
  const SearchResult pocket = planner.plan(map, map.index(0, 0), goal, options, [&] {
    HeuristicTable t = zeros;
    t.floor_with_bfs = true;
    return t;
  }());
  EXPECT_EQ(pocket.status, SearchStatus::no_path);
  EXPECT_EQ(pocket.generated, 0);
}

// rank_children: among children of equal integer f, the lowest real value pops first. On an open
// grid every shortest path ties in f; the table's fractions decide the direction, and the search
// walks straight to the goal.
TEST(SearchCases, ChildrenOfEqualFPopInOrderOfTheRealValue) {
  const RiskMap map = make_map(5, 5, std::vector<double>(25, 0.0));
  const int start = map.index(0, 0);
  const int goal = map.index(4, 4);
  SearchOptions options = options_for(0.5, HeuristicKind::table);
  Planner planner;
  auto table_with = [&](double per_x, double per_y) {
    HeuristicTable table;
    for (int cell = 0; cell < 25; ++cell) {
      const int x = map.x_of(cell), y = map.y_of(cell);
      table.values.push_back(static_cast<float>((4 - x) + (4 - y) - per_x * x - per_y * y));
    }
    return table;
  };
  for (bool fifo : {false, true}) {
    options.fifo_ties = fifo;
    const SearchResult x_first = planner.plan(map, start, goal, options, table_with(0.1, 0.01));
    const SearchResult y_first = planner.plan(map, start, goal, options, table_with(0.01, 0.1));
    ASSERT_TRUE(x_first.found() && y_first.found());
    EXPECT_EQ(x_first.moves, 8);
    EXPECT_EQ(y_first.moves, 8);
    EXPECT_EQ(x_first.path[1], map.index(1, 0)) << "fifo " << fifo;
    EXPECT_EQ(y_first.path[1], map.index(0, 1)) << "fifo " << fifo;
    if (!fifo) {
      EXPECT_EQ(x_first.expanded, 8);  // straight to the goal: no tie explored
      EXPECT_EQ(y_first.expanded, 8);
    }
  }
  // Integer values on a risk-free grid: nothing to rank by (equal h, real value and safety), so
  // ranking keeps the grid's order and both settings give the same search.
  options.fifo_ties = false;
  const HeuristicTable integers = table_with(0.0, 0.0);
  const SearchResult ordered = planner.plan(map, start, goal, options, integers);
  options.rank_children = false;
  const SearchResult grid_order = planner.plan(map, start, goal, options, integers);
  EXPECT_EQ(ordered.path, grid_order.path);
  EXPECT_EQ(ordered.expanded, grid_order.expanded);
  EXPECT_EQ(ordered.generated, grid_order.generated);
}

// Between children of equal f and equal real value, the larger safety slack pops first: here the
// two first moves tie in h, and the one into the riskier cell would leave less safety.
TEST(SearchCases, ChildrenOfEqualFPopInOrderOfSafetySlack) {
  for (bool prune : {false, true}) {
    for (bool right_is_risky : {false, true}) {
      std::vector<double> risk(9, 0.0);
      risk[right_is_risky ? 3 : 1] = 0.05;  // (1, 0) or (0, 1)
      const RiskMap map = make_map(3, 3, risk);
      SearchOptions options = options_for(0.5, HeuristicKind::manhattan);
      options.prune = prune;
      Planner planner;
      const SearchResult result = planner.plan(map, map.index(0, 0), map.index(2, 2), options);
      ASSERT_TRUE(result.found());
      EXPECT_EQ(result.moves, 4);
      EXPECT_EQ(result.path[1], right_is_risky ? map.index(0, 1) : map.index(1, 0))
          << "prune " << prune << ", the risky cell " << (right_is_risky ? "(1, 0)" : "(0, 1)");
      EXPECT_EQ(result.expanded, 4);  // the safe corridor straight to the goal
    }
  }
}


// The consistent search without real values (manhattan, bfs) tests neighbours without branches
// and ranks them by a sorting network over keys (engine/search.cpp); a table of the same integers
// with real values takes the general loop (insertion sort). Both must make the same search: the
// same pops in the same order, so the same path, expansions and labels, in every tie mode.
TEST(SearchCases, BranchFreeExpansionMakesTheSameSearchAsTheGeneralLoop) {
  std::mt19937_64 rng(20261224);
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  Planner fast_planner, general_planner;
  int compared = 0;
  for (int trial = 0; trial < 300; ++trial) {
    const int rows = 2 + static_cast<int>(rng() % 15), cols = 2 + static_cast<int>(rng() % 15);
    std::vector<double> risk(static_cast<std::size_t>(rows * cols));
    for (double& r : risk) {
      const double u = uniform(rng);
      // Free cells, a few levels of risk (so that slacks tie), buildings.
      r = u < 0.45 ? 0.0 : u < 0.6 ? 0.02 : u < 0.75 ? 0.05 * uniform(rng) : u < 0.85 ? 0.2 : 1.0;
    }
    const RiskMap map = make_map(rows, cols, risk);
    const int start = static_cast<int>(rng() % risk.size()), goal = static_cast<int>(rng() % risk.size());
    if (!map.passable(start) || !map.passable(goal)) continue;
    for (HeuristicKind kind : {HeuristicKind::manhattan, HeuristicKind::bfs}) {
      SearchOptions options = options_for(0.5 + 0.45 * uniform(rng), kind, trial % 5 == 0 ? 0.97 : 1.0);
      // The same h as a table of integer values (their real values tie wherever h ties).
      std::vector<int> h;
      GridNeighbours neighbours;
      neighbours.reset(rows, cols);
      HeuristicWorkspace workspace;
      fill_heuristic(map, goal, kind, neighbours, workspace, h);
      HeuristicTable table;
      table.consistent = true;
      for (int value : h) table.values.push_back(value >= kUnreachable ? table.unreachable : static_cast<float>(value));
      for (int tie_mode = 0; tie_mode < 8; ++tie_mode) {
        options.fifo_ties = tie_mode & 1;
        options.rank_children = tie_mode & 2;
        options.prune = tie_mode & 4;
        const SearchResult fast = fast_planner.plan(map, start, goal, options);
        const SearchResult general = general_planner.plan(map, start, goal, options, table);
        ASSERT_EQ(fast.status, general.status) << "trial " << trial << ", mode " << tie_mode;
        EXPECT_EQ(fast.path, general.path) << "trial " << trial << ", mode " << tie_mode;
        EXPECT_EQ(fast.expanded, general.expanded) << "trial " << trial << ", mode " << tie_mode;
        EXPECT_EQ(fast.generated, general.generated) << "trial " << trial << ", mode " << tie_mode;
        ++compared;
      }
    }
  }
  EXPECT_GT(compared, 1000);
}

}  // namespace
}  // namespace riskstar
