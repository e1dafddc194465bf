// The batch pipeline and --prove: same answers as one-by-one search, with and without a provider,
// and a misleading table corrected by the proof.
#include <gtest/gtest.h>

#include <random>

#include "engine/batch_solve.h"
#include "engine/heuristics.h"

namespace riskstar {
namespace {

RiskMap random_map(std::mt19937& rng, int rows, int cols) {
  RiskMap map{rows, cols, std::vector<double>(static_cast<std::size_t>(rows * cols))};
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  for (double& r : map.risk) {
    const double u = unit(rng);
    r = u < 0.15 ? 1.0 : u < 0.4 ? 0.0 : 0.05 * unit(rng);
  }
  return map;
}

std::vector<BatchQuery> random_queries(std::mt19937& rng, const std::vector<RiskMap>& maps, int count) {
  std::vector<BatchQuery> queries;
  while (static_cast<int>(queries.size()) < count) {
    const RiskMap& map = maps[rng() % maps.size()];
    const int start = static_cast<int>(rng() % map.cells());
    const int goal = static_cast<int>(rng() % map.cells());
    if (!map.passable(start) || !map.passable(goal)) continue;
    BatchQuery q{&map, start, goal, {}};
    q.options.min_safety = 0.8;
    q.options.heuristic = HeuristicKind::manhattan;
    queries.push_back(q);
  }
  return queries;
}

// A deliberately misleading table: BFS distance plus noise, overestimating in places.
TableProvider noisy_bfs_provider(unsigned seed) {
  return [seed](std::span<const BatchQuery> batch, std::vector<HeuristicTable>& tables) {
    std::mt19937 rng(seed + static_cast<unsigned>(batch.front().start));
    GridNeighbours neighbours;
    HeuristicWorkspace workspace;
    tables.resize(batch.size());
    for (std::size_t i = 0; i < batch.size(); ++i) {
      const RiskMap& map = *batch[i].map;
      neighbours.reset(map.rows, map.cols);
      std::vector<int> distance;
      bfs_distance_to_goal(map, batch[i].goal, neighbours, workspace, distance);
      HeuristicTable& table = tables[i];
      table.values.resize(distance.size());
      for (std::size_t c = 0; c < distance.size(); ++c) {
        table.values[c] = distance[c] >= kUnreachable ? 1e9f : static_cast<float>(distance[c]) +
                                                                   static_cast<float>(rng() % 7) - 2.0f;
      }
      table.unreachable = 1e8f;
    }
  };
}

TEST(BatchSolve, WorkersMatchOneByOneSearch) {
  std::mt19937 rng(7);
  std::vector<RiskMap> maps;
  for (int k = 0; k < 5; ++k) maps.push_back(random_map(rng, 9, 11));
  const auto queries = random_queries(rng, maps, 400);
  BatchOptions options;
  options.threads = 3;
  const BatchOutcome outcome = solve_batch(queries, options);
  Planner planner;
  for (std::size_t i = 0; i < queries.size(); ++i) {
    const SearchResult alone = planner.plan(*queries[i].map, queries[i].start, queries[i].goal, queries[i].options);
    ASSERT_EQ(outcome.results[i].status, alone.status) << i;
    EXPECT_EQ(outcome.results[i].moves, alone.moves) << i;
    EXPECT_EQ(outcome.results[i].path, alone.path) << i;
    EXPECT_EQ(outcome.results[i].expanded, alone.expanded) << i;
  }
}

TEST(BatchSolve, ProviderTablesAreUsedAndProveRestoresOptimality) {
  std::mt19937 rng(11);
  std::vector<RiskMap> maps;
  for (int k = 0; k < 6; ++k) maps.push_back(random_map(rng, 10, 10));
  const auto queries = random_queries(rng, maps, 600);
  const TableProvider provider = noisy_bfs_provider(5);
  BatchOptions options;
  options.threads = 2;
  options.batch_size = 64;  // many batches: exercises the producer's look-ahead bound
  options.batches_ahead = 2;
  const BatchOutcome guided = solve_batch(queries, options, &provider);
  options.prove = true;
  const BatchOutcome proven = solve_batch(queries, options, &provider);

  Planner planner;
  int longer = 0;
  for (std::size_t i = 0; i < queries.size(); ++i) {
    SearchOptions exact = queries[i].options;
    exact.heuristic = HeuristicKind::bfs;
    exact.prune = true;
    const SearchResult truth = planner.plan(*queries[i].map, queries[i].start, queries[i].goal, exact);
    // The noisy table marks no reachable cell unreachable, so feasibility is never lost...
    ASSERT_EQ(guided.results[i].found(), truth.found()) << i;
    if (truth.found()) {
      EXPECT_GE(guided.results[i].moves, truth.moves) << i;
      longer += guided.results[i].moves > truth.moves;
      // ...and with --prove every path is the shortest, flagged as corrected where it was not.
      EXPECT_EQ(proven.results[i].moves, truth.moves) << i;
      EXPECT_EQ(proven.proven_optimal[i] != 0, guided.results[i].moves == truth.moves) << i;
      std::string why;
      EXPECT_TRUE(path_is_valid(*queries[i].map, proven.results[i].path, queries[i].start, queries[i].goal, &why))
          << why;
      EXPECT_GE(path_safety(*queries[i].map, proven.results[i].path, 1.0), 0.8);
    }
    EXPECT_GT(guided.results[i].heuristic_us, 0.0);
  }
  EXPECT_GT(longer, 0) << "the noisy table should mislead some searches, or this test proves nothing";
}

TEST(BatchSolve, ProviderFailureIsReportedNotHung) {
  std::mt19937 rng(3);
  std::vector<RiskMap> maps{random_map(rng, 6, 6)};
  const auto queries = random_queries(rng, maps, 50);
  const TableProvider failing = [](std::span<const BatchQuery>, std::vector<HeuristicTable>&) {
    throw std::runtime_error("inference failed");
  };
  BatchOptions options;
  options.batch_size = 8;
  EXPECT_THROW(solve_batch(queries, options, &failing), std::runtime_error);
}

// A table that marks every cell but the goal unreachable: the guided search finds no path unless
// the start is the goal.
TableProvider blind_provider() {
  return [](std::span<const BatchQuery> batch, std::vector<HeuristicTable>& tables) {
    tables.resize(batch.size());
    for (std::size_t i = 0; i < batch.size(); ++i) {
      HeuristicTable& table = tables[i];
      table.values.assign(static_cast<std::size_t>(batch[i].map->cells()), 1e9f);
      table.values[batch[i].goal] = 0.0f;
      table.unreachable = 1e8f;
    }
  };
}

TEST(BatchSolve, AGuidedNoPathIsCheckedByTheExactSearch) {
  std::mt19937 rng(17);
  std::vector<RiskMap> maps;
  for (int k = 0; k < 4; ++k) maps.push_back(random_map(rng, 8, 9));
  const auto queries = random_queries(rng, maps, 300);
  const TableProvider provider = blind_provider();
  BatchOptions options;
  options.threads = 2;
  options.batch_size = 50;
  for (const bool prove : {false, true}) {
    options.prove = prove;
    const BatchOutcome outcome = solve_batch(queries, options, &provider);
    Planner planner;
    int corrected = 0, infeasible = 0;
    for (std::size_t i = 0; i < queries.size(); ++i) {
      SearchOptions exact = queries[i].options;
      exact.heuristic = HeuristicKind::bfs;
      exact.prune = true;
      const SearchResult truth = planner.plan(*queries[i].map, queries[i].start, queries[i].goal, exact);
      ASSERT_EQ(outcome.results[i].status, truth.status) << i << (prove ? " with prove" : "");
      if (truth.found()) {
        EXPECT_EQ(outcome.results[i].moves, truth.moves) << i;
      }
      const bool guided_missed = truth.found() && truth.moves > 0;  // start == goal needs no table
      EXPECT_EQ(outcome.no_path_corrected[i] != 0, guided_missed) << i;
      corrected += outcome.no_path_corrected[i];
      infeasible += !truth.found();
    }
    EXPECT_GT(corrected, 100) << "the blind table should hide most paths";
    EXPECT_GT(infeasible, 0) << "some queries should have no path, to show that those stay no_path";
  }
  // A check stopped by the label budget makes no claim.
  options.prove = false;
  std::vector<BatchQuery> tight = queries;
  for (BatchQuery& q : tight) q.options.label_budget = 1;
  const BatchOutcome stopped = solve_batch(tight, options, &provider);
  Planner planner;
  int budget_stops = 0;
  for (std::size_t i = 0; i < tight.size(); ++i) {
    const SearchResult& r = stopped.results[i];
    if (r.status == SearchStatus::no_path) {  // only where the check finished inside the budget
      SearchOptions exact = queries[i].options;
      exact.heuristic = HeuristicKind::bfs;
      EXPECT_FALSE(planner.plan(*queries[i].map, queries[i].start, queries[i].goal, exact).found())
          << i << ": an unproven no_path";
    }
    budget_stops += r.status == SearchStatus::budget_exceeded;
  }
  EXPECT_GT(budget_stops, 100);
}

TEST(Prove, FindsTheShorterPathAndConfirmsOptimalOnes) {
  // A 1 x 7 corridor with a detour-free route: any admissible proof agrees with the optimal moves.
  RiskMap map{3, 5, {0, 0, 0, 0, 0,
                     0, 1, 1, 1, 0,
                     0, 0, 0, 0, 0}};
  Planner planner;
  SearchOptions options;
  options.min_safety = 0.5;
  const int start = map.index(1, 0);
  const int goal = map.index(1, 4);
  const SearchResult optimal = planner.plan(map, start, goal, options);
  ASSERT_TRUE(optimal.found());
  ProvenResult same = prove_optimal(planner, map, start, goal, options, optimal);
  EXPECT_TRUE(same.candidate_optimal);
  EXPECT_EQ(same.result.moves, optimal.moves);
  SearchResult worse = optimal;
  worse.moves = optimal.moves + 2;  // pretend a learned search returned a longer path
  ProvenResult fixed = prove_optimal(planner, map, start, goal, options, worse);
  EXPECT_FALSE(fixed.candidate_optimal);
  EXPECT_EQ(fixed.result.moves, optimal.moves);
  SearchResult missed;  // a learned table that wrongly marked the route unreachable
  ProvenResult found = prove_optimal(planner, map, start, goal, options, missed);
  EXPECT_FALSE(found.candidate_optimal);
  EXPECT_EQ(found.result.moves, optimal.moves);
}

}  // namespace
}  // namespace riskstar
