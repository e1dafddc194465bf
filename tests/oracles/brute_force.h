// Test oracle: the fewest-moves feasible path found by enumerating every simple path (grids <= 16 cells).
#pragma once

#include <stdexcept>
#include <string>
#include <vector>

#include "engine/risk_map.h"

namespace riskstar::oracle {

// Enumeration is exponential in the cell count; 4 x 4 still takes well under a millisecond.
inline constexpr int brute_force_max_cells = 16;

struct BruteForceAnswer {
  bool feasible = false;
  int moves = -1;         // fewest moves of a feasible path (feasible only)
  double safety = 0.0;    // the safest of the feasible paths with that many moves
  std::vector<int> path;  // one such path, start first (feasible only)
};

namespace detail {

struct BruteForceSearch {
  const RiskMap& map;
  int goal;
  double min_safety;
  std::vector<char> on_path;
  std::vector<int> path;
  BruteForceAnswer best;

  // Depth-first over simple paths. A feasible shortest path is always simple (cutting a cycle
  // loses moves and gains safety), so nothing else needs enumerating. Safety only falls along a
  // path, so a prefix below eps can be cut; a prefix as long as the best answer cannot improve it.
  void extend(int cell, double safety) {
    const int moves = static_cast<int>(path.size()) - 1;
    if (cell == goal) {
      if (!best.feasible || moves < best.moves || (moves == best.moves && safety > best.safety)) {
        best.feasible = true;
        best.moves = moves;
        best.safety = safety;
        best.path = path;
      }
      return;  // a simple path ends at its goal
    }
    if (best.feasible && moves >= best.moves) return;
    const int x = map.x_of(cell);
    const int y = map.y_of(cell);
    const int dx[4] = {0, 1, -1, 0};
    const int dy[4] = {1, 0, 0, -1};
    for (int k = 0; k < 4; ++k) {
      const int nx = x + dx[k];
      const int ny = y + dy[k];
      if (!map.contains(nx, ny)) continue;
      const int next = map.index(nx, ny);
      if (on_path[next]) continue;
      const double cell_safety = 1.0 - map.risk[next];
      if (!(cell_safety > 0.0)) continue;  // a building
      // The same product, in the same order, as the safety definition: sigma0 * S(v1) * ... .
      const double next_safety = safety * cell_safety;
      if (!(next_safety >= min_safety)) continue;
      on_path[next] = 1;
      path.push_back(next);
      extend(next, next_safety);
      path.pop_back();
      on_path[next] = 0;
    }
  }
};

}  // namespace detail

// Fewest moves from start to goal over paths whose safety sigma0 * S(v1) * ... * S(vk), multiplied
// in path order, is >= eps and whose every cell has S > 0 (DESIGN.md section 1). The start's own
// risk is not charged. start == goal is the empty path with safety sigma0.
inline BruteForceAnswer brute_force_shortest(const RiskMap& map, int start, int goal,
                                             double min_safety, double initial_safety) {
  if (map.cells() > brute_force_max_cells) {
    throw std::invalid_argument("brute_force_shortest: " + std::to_string(map.rows) + " x " +
                                std::to_string(map.cols) + " has more than " +
                                std::to_string(brute_force_max_cells) +
                                " cells; use the Boost oracle for larger grids");
  }
  if (start < 0 || start >= map.cells() || goal < 0 || goal >= map.cells()) {
    throw std::invalid_argument("brute_force_shortest: start or goal is off the grid");
  }
  detail::BruteForceSearch search{map, goal, min_safety, std::vector<char>(map.cells(), 0), {}, {}};
  if (!(1.0 - map.risk[start] > 0.0) || !(initial_safety >= min_safety)) return search.best;
  search.on_path[start] = 1;
  search.path.push_back(start);
  search.extend(start, initial_safety);
  return search.best;
}

}  // namespace riskstar::oracle
