// The oracle and the expert labels: a backward Pareto search from the goal and a forward
// max-safety search from the start, combined per cell.
#include "engine/targets.h"

#include <cmath>
#include <cstdlib>
#include <limits>
#include <queue>

namespace riskstar {

void GoalFronts::compute(const RiskMap& map, int goal, double min_safety, double initial_safety) {
  const int cells = map.cells();
  goal_ = goal;
  min_safety_ = min_safety;
  neighbours_.reset(map.rows, map.cols);
  fronts_.resize(static_cast<std::size_t>(cells));
  for (auto& front : fronts_) front.clear();
  pending_.assign(static_cast<std::size_t>(cells), -1.0);
  const double threshold = min_safety * (1.0 - kSafetySlack);

  fronts_[goal].push_back({0, 1.0});
  frontier_.assign(1, goal);
  // Level k extends the entries of level k - 1 by one move backwards: a path u -> v -> ... -> goal
  // has safety S(v) times v's. An entry survives only if it beats every entry of fewer moves at
  // its cell (strictly safer), so each front is a strictly increasing staircase.
  for (int level = 1; !frontier_.empty(); ++level) {
    next_frontier_.clear();
    for (int v : frontier_) {
      const double safety = fronts_[v].back().safety * map.safety(v);
      if (initial_safety * safety < threshold) continue;
      for (int u : neighbours_.of(v)) {
        if (u < 0 || !map.passable(u)) continue;
        const double known = fronts_[u].empty() ? -1.0 : fronts_[u].back().safety;
        if (safety <= known || safety <= pending_[u]) continue;
        if (pending_[u] < 0.0) next_frontier_.push_back(u);
        pending_[u] = safety;
      }
    }
    for (int u : next_frontier_) {
      fronts_[u].push_back({level, pending_[u]});
      pending_[u] = -1.0;
    }
    frontier_.swap(next_frontier_);
  }
}

int GoalFronts::fewest_moves(int cell, double arriving_safety) const {
  const double threshold = min_safety_ * (1.0 - kSafetySlack);
  for (const FrontEntry& entry : fronts_[cell]) {
    if (arriving_safety * entry.safety >= threshold) return entry.moves;
  }
  return -1;
}

void best_safety_from_start(const RiskMap& map, int start, double initial_safety, double floor,
                            std::vector<double>& best) {
  const int cells = map.cells();
  best.assign(static_cast<std::size_t>(cells), 0.0);
  best[start] = initial_safety;
  // Max-heap on safety: every factor is <= 1, so a popped cell's safety is final (Dijkstra).
  std::priority_queue<std::pair<double, int>> heap;
  heap.emplace(initial_safety, start);
  const int rows = map.rows, cols = map.cols;
  while (!heap.empty()) {
    const auto [safety, v] = heap.top();
    heap.pop();
    if (safety < best[v]) continue;
    const int x = v / cols, y = v % cols;
    const int neighbour[4] = {y + 1 < cols ? v + 1 : -1, x + 1 < rows ? v + cols : -1,
                              x > 0 ? v - cols : -1, y > 0 ? v - 1 : -1};
    for (int u : neighbour) {
      if (u < 0 || !map.passable(u)) continue;
      const double reached = safety * map.safety(u);
      if (reached > best[u] && reached >= floor) {
        best[u] = reached;
        heap.emplace(reached, u);
      }
    }
  }
}

void oracle_table(const GoalFronts& fronts, std::span<const double> best_from_start,
                  HeuristicTable& table) {
  const std::size_t cells = best_from_start.size();
  table.values.resize(cells);
  for (std::size_t v = 0; v < cells; ++v) {
    const int moves = best_from_start[v] > 0.0
                          ? fronts.fewest_moves(static_cast<int>(v), best_from_start[v])
                          : -1;
    table.values[v] = moves >= 0 ? static_cast<float>(moves) : std::numeric_limits<float>::infinity();
  }
  table.unreachable = std::numeric_limits<float>::infinity();
  table.round_up = true;
  table.consistent = false;
}

HeuristicTable oracle_table(const RiskMap& map, int start, int goal, double min_safety,
                            double initial_safety) {
  GoalFronts fronts;
  fronts.compute(map, goal, min_safety, initial_safety);
  std::vector<double> best;
  best_safety_from_start(map, start, initial_safety, min_safety * (1.0 - kSafetySlack), best);
  HeuristicTable table;
  oracle_table(fronts, best, table);
  return table;
}

bool can_reach_goal(const GoalFronts& fronts, std::span<const double> best_from_start, int cell) {
  return best_from_start[cell] * fronts.best_safety_to_goal(cell) >=
         fronts.min_safety() * (1.0 - kSafetySlack);
}

void expert_labels(const RiskMap& map, const GoalFronts& fronts,
                   std::span<const double> best_from_start, std::span<const int> optimal_path,
                   const ExpertLabelOptions& options, std::vector<float>& labels) {
  const int cells = map.cells();
  const int goal = fronts.goal();
  const int goal_x = map.x_of(goal), goal_y = map.y_of(goal);
  labels.resize(static_cast<std::size_t>(cells));
  for (int v = 0; v < cells; ++v) {
    labels[v] = can_reach_goal(fronts, best_from_start, v)
                    ? static_cast<float>(std::abs(map.x_of(v) - goal_x) + std::abs(map.y_of(v) - goal_y))
                    : options.unreachable_value;
  }
  for (int v : optimal_path) labels[v] = options.path_value;
  labels[goal] = 0.0f;
}

}  // namespace riskstar
