// Heuristic tables against plain reference implementations, on shapes that stress the bitset BFS
// (rows that straddle 64-bit words, widths of 64 and more, single rows and columns).
#include <gtest/gtest.h>

#include <deque>
#include <functional>
#include <limits>
#include <queue>
#include <random>

#include "engine/heuristics.h"

namespace riskstar {
namespace {

std::vector<int> reference_bfs(const RiskMap& map, int goal) {
  std::vector<int> distance(map.cells(), kUnreachable);
  std::deque<int> queue{goal};
  distance[goal] = 0;
  while (!queue.empty()) {
    const int cell = queue.front();
    queue.pop_front();
    const int x = map.x_of(cell), y = map.y_of(cell);
    const int steps[4][2] = {{0, 1}, {1, 0}, {-1, 0}, {0, -1}};
    for (const auto& step : steps) {
      const int nx = x + step[0], ny = y + step[1];
      if (!map.contains(nx, ny)) continue;
      const int next = map.index(nx, ny);
      if (!map.passable(next) || distance[next] != kUnreachable) continue;
      distance[next] = distance[cell] + 1;
      queue.push_back(next);
    }
  }
  return distance;
}

TEST(Heuristics, BfsMatchesAPlainQueueOnManyShapes) {
  std::mt19937 rng(99);
  const std::pair<int, int> shapes[] = {{1, 1}, {1, 200}, {200, 1}, {5, 70}, {3, 300}, {2, 64}, {64, 2},
                                        {7, 9}, {16, 16}, {33, 31}, {32, 32}, {40, 40}, {3, 500},
                                        // the bit-parallel search's edges: shifts by whole words
                                        // (cols 64, 256, 1,024), a last word only partly used, 1,024 cells
                                        {1, 1024}, {1024, 1}, {4, 256}, {16, 64}, {3, 341}, {31, 33}};
  GridNeighbours neighbours;
  HeuristicWorkspace workspace;
  for (const auto& [rows, cols] : shapes) {
    for (int trial = 0; trial < 20; ++trial) {
      RiskMap map{rows, cols, std::vector<double>(static_cast<std::size_t>(rows * cols))};
      std::uniform_real_distribution<double> unit(0.0, 1.0);
      const double wall_share = 0.1 * (trial % 5);
      for (double& r : map.risk) r = unit(rng) < wall_share ? 1.0 : 0.01 * unit(rng);
      const int goal = static_cast<int>(rng() % map.cells());
      map.risk[goal] = 0.0;
      neighbours.reset(rows, cols);
      std::vector<int> distance;
      bfs_distance_to_goal(map, goal, neighbours, workspace, distance);
      ASSERT_EQ(distance, reference_bfs(map, goal)) << rows << " x " << cols << ", trial " << trial;
    }
  }
}

// The largest product of S over the cells after v up to the goal, by Bellman-Ford sweeps to the
// fixed point: slow, plainly right.
std::vector<double> reference_reach(const RiskMap& map, int goal) {
  std::vector<double> reach(map.cells(), 0.0);
  reach[goal] = 1.0;
  for (bool changed = true; changed;) {
    changed = false;
    for (int cell = 0; cell < map.cells(); ++cell) {
      if (!map.passable(cell) || cell == goal) continue;
      const int x = map.x_of(cell), y = map.y_of(cell);
      const int steps[4][2] = {{0, 1}, {1, 0}, {-1, 0}, {0, -1}};
      for (const auto& step : steps) {
        if (!map.contains(x + step[0], y + step[1])) continue;
        const int next = map.index(x + step[0], y + step[1]);
        const double through = reach[next] * map.safety(next);
        if (through > reach[cell]) {
          reach[cell] = through;
          changed = true;
        }
      }
    }
  }
  return reach;
}

// Both pruning passes give the exact values on maps where every value counts (floor 0), and the
// label-correcting one hands over to Dijkstra on large maps (the 300 x 300 ones) with the same result.
TEST(Heuristics, PruningPassesMatchBellmanFord) {
  std::mt19937 rng(7);
  const std::pair<int, int> shapes[] = {{1, 1}, {1, 50}, {50, 1}, {7, 9}, {16, 16}, {33, 31}, {40, 40}, {3, 200}};
  GridNeighbours neighbours;
  HeuristicWorkspace workspace;
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  for (const auto& [rows, cols] : shapes) {
    for (int trial = 0; trial < 10; ++trial) {
      RiskMap map{rows, cols, std::vector<double>(static_cast<std::size_t>(rows * cols))};
      const double wall_share = 0.1 * (trial % 4);
      for (double& r : map.risk) {
        const double u = unit(rng);
        r = u < wall_share ? 1.0 : u < 0.5 ? 0.0 : (trial % 2 ? 0.3 : 0.01) * unit(rng);
      }
      const int goal = static_cast<int>(rng() % map.cells());
      map.risk[goal] = 0.0;
      neighbours.reset(rows, cols);
      const std::vector<double> expected = reference_reach(map, goal);
      std::vector<double> fifo, dijkstra;
      max_safety_to_goal(map, goal, neighbours, workspace, fifo);
      max_safety_to_goal_dijkstra(map, goal, neighbours, workspace, dijkstra);
      ASSERT_EQ(fifo, expected) << rows << " x " << cols << ", trial " << trial;
      ASSERT_EQ(dijkstra, expected) << rows << " x " << cols << ", trial " << trial;
      // With a floor, values at or above it stay exact.
      const double floor = 0.9;
      max_safety_to_goal(map, goal, neighbours, workspace, fifo, floor);
      max_safety_to_goal_dijkstra(map, goal, neighbours, workspace, dijkstra, floor);
      for (int cell = 0; cell < map.cells(); ++cell) {
        if (expected[cell] >= floor) {
          ASSERT_EQ(fifo[cell], expected[cell]) << cell;
          ASSERT_EQ(dijkstra[cell], expected[cell]) << cell;
        } else {
          ASSERT_LT(fifo[cell], floor) << cell;
          ASSERT_LT(dijkstra[cell], floor) << cell;
        }
      }
    }
  }
  // A large map of the seed generator's mix: the pass is Dijkstra there (kPruningPassMaxCells).
  // (The 3 x 200 corridors above exceed kPruningPassRevisits and switch during the pass.)
  RiskMap big{300, 300, std::vector<double>(300 * 300)};
  for (double& r : big.risk) {
    const double u = unit(rng);
    r = u < 0.2 ? 0.0 : u < 0.8 ? 0.01 * unit(rng) : 1.0;
  }
  const int goal = big.index(299, 299);
  big.risk[goal] = 0.0;
  neighbours.reset(300, 300);
  std::vector<double> fifo, dijkstra;
  max_safety_to_goal(big, goal, neighbours, workspace, fifo, 0.3);
  max_safety_to_goal_dijkstra(big, goal, neighbours, workspace, dijkstra, 0.3);
  EXPECT_EQ(fifo, dijkstra);
}

// The radix heap behind the Dijkstra pass against std::priority_queue: random pushes (never below
// the last key popped, as Dijkstra's keys are) interleaved with pops, over narrow key ranges (many
// equal keys) and the whole 64-bit range.
TEST(Heuristics, RadixHeapPopsInKeyOrder) {
  std::mt19937_64 rng(11);
  for (const std::uint64_t span : {std::uint64_t{3}, std::uint64_t{1000}, std::numeric_limits<std::uint64_t>::max()}) {
    RadixHeap<int> heap;
    std::priority_queue<std::uint64_t, std::vector<std::uint64_t>, std::greater<>> reference;
    std::uint64_t last = 0;
    for (int step = 0; step < 20000; ++step) {
      if (reference.empty() || rng() % 3 != 0) {
        constexpr std::uint64_t kMax = std::numeric_limits<std::uint64_t>::max();
        const std::uint64_t widest = std::min(span, kMax - last);  // keys from last to last + widest
        const std::uint64_t key = last + (widest == kMax ? rng() : rng() % (widest + 1));
        heap.push(key, step);
        reference.push(key);
      } else {
        ASSERT_EQ(heap.size(), reference.size());
        last = heap.pop().first;
        ASSERT_EQ(last, reference.top()) << "step " << step << ", span " << span;
        reference.pop();
      }
    }
    while (!reference.empty()) {
      ASSERT_EQ(heap.pop().first, reference.top());
      reference.pop();
    }
    EXPECT_TRUE(heap.empty());
    heap.clear();  // and it starts over from key 0
    heap.push(0, 1);
    EXPECT_EQ(heap.pop(), (std::pair<std::uint64_t, int>{0, 1}));
  }
}

}  // namespace
}  // namespace riskstar
