// Per-cell heuristic targets for one query (map, start, goal): the admissible oracle and the
// seed paper's expert labels (DESIGN.md section 3), built from two exact passes over the grid.
#pragma once

#include <span>
#include <vector>

#include "engine/heuristics.h"
#include "engine/risk_map.h"
#include "engine/search.h"

namespace riskstar {

// Relative slack on the safety threshold where a target decides feasibility: the planner
// multiplies safeties from the start, the backward pass from the goal, and the two products may
// differ in the last bits. Deciding with eps * (1 - slack) can only make a target more optimistic,
// so the oracle stays admissible.
inline constexpr double kSafetySlack = 1e-12;

// One point of a cell's Pareto front: a path from the cell to the goal of `moves` moves whose
// cells after the first, goal included, multiply to `safety`.
struct FrontEntry {
  int moves;
  double safety;
};

// The backward Pareto search from one goal: per cell, every non-dominated (moves, safety) of its
// paths to the goal. Moves are unit, so the search runs level by level (level k holds the paths
// of k moves) and a cell's front grows with both moves and safety strictly increasing. One
// search serves every start with this goal. Reuse an object across goals: it keeps its buffers.
class GoalFronts {
 public:
  // Entries whose safety times `initial_safety` is below min_safety (minus the slack) are
  // dropped: no start can complete them.
  void compute(const RiskMap& map, int goal, double min_safety, double initial_safety = 1.0);

  int goal() const { return goal_; }
  double min_safety() const { return min_safety_; }
  // Moves and safety both strictly increasing; empty when the goal cannot be reached feasibly.
  std::span<const FrontEntry> front(int cell) const { return fronts_[cell]; }
  // The largest safety of any path from `cell` to the goal (the last entry; 0 if none).
  double best_safety_to_goal(int cell) const {
    return fronts_[cell].empty() ? 0.0 : fronts_[cell].back().safety;
  }
  // Fewest moves from `cell` to the goal for a label standing on `cell` with `arriving_safety`
  // (threshold with kSafetySlack); -1 when no path keeps the label feasible.
  int fewest_moves(int cell, double arriving_safety) const;

 private:
  int goal_ = -1;
  double min_safety_ = 0.0;
  GridNeighbours neighbours_;
  std::vector<std::vector<FrontEntry>> fronts_;
  std::vector<int> frontier_, next_frontier_;
  std::vector<double> pending_;  // per cell: best safety found at the level being built
};

// best[v] = sigma0 times the largest product of S over the cells after the start up to and
// including v, over all paths (the start holds sigma0; 0 where v cannot be reached). Values below
// `floor` are not propagated (they are useless to a query with that threshold). Max-product
// Dijkstra, multiplying in path order as the planner does.
void best_safety_from_start(const RiskMap& map, int start, double initial_safety, double floor,
                            std::vector<double>& best);

// The oracle (DESIGN.md section 3): h(v) = fewest moves from v to the goal for a label arriving
// at v with the best safety reachable from the start, +inf where none. `fronts` must be computed
// for the query's goal and threshold, `best_from_start` by best_safety_from_start for its start.
// The table marks +inf unreachable, rounds up (the values are integers) and is not consistent.
void oracle_table(const GoalFronts& fronts, std::span<const double> best_from_start,
                  HeuristicTable& table);

// Convenience for one query: both passes and the table.
HeuristicTable oracle_table(const RiskMap& map, int start, int goal, double min_safety,
                            double initial_safety = 1.0);

// The seed paper's expert labels. The seed code lowers the optimal path to 0 or 0.5 and marks
// cells that cannot reach the goal with -1 or 100; both values are parameters.
struct ExpertLabelOptions {
  float path_value = 0.0f;         // cells of the optimal path (the goal keeps 0)
  float unreachable_value = 100.0f;  // cells through which no feasible start-goal path passes
};

// True where a feasible start-goal path can pass through v: best_from_start[v] times the best
// safety from v to the goal reaches eps (threshold with kSafetySlack).
bool can_reach_goal(const GoalFronts& fronts, std::span<const double> best_from_start, int cell);

// Manhattan distance to the goal where can_reach_goal, `unreachable_value` elsewhere, then
// `path_value` on the cells of `optimal_path` (start first, goal last) and 0 at the goal.
void expert_labels(const RiskMap& map, const GoalFronts& fronts,
                   std::span<const double> best_from_start, std::span<const int> optimal_path,
                   const ExpertLabelOptions& options, std::vector<float>& labels);

}  // namespace riskstar
