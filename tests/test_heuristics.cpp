// Heuristic tables against plain reference implementations, on shapes that stress the bitset BFS
// (rows that straddle 64-bit words, widths of 64 and more, single rows and columns).
#include <gtest/gtest.h>

#include <deque>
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
                                        {7, 9}, {16, 16}, {33, 31}, {32, 32}, {40, 40}, {3, 500}};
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

}  // namespace
}  // namespace riskstar
