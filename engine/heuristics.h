// Per-cell tables that guide or prune ASD A*: Manhattan, BFS hop distance, max-safety reach.
#pragma once

#include <array>
#include <cstdint>
#include <utility>
#include <vector>

#include "engine/radix_heap.h"
#include "engine/risk_map.h"
#include "engine/search.h"

namespace riskstar {

// h value of a cell from which the goal cannot be reached: its labels are never generated.
inline constexpr int kUnreachable = 1 << 29;

// The 4-neighbourhood of every cell of an m x n grid, -1 off the grid. Rebuilt only when the
// shape changes, so a planner reused over maps of one shape pays for it once.
class GridNeighbours {
 public:
  void reset(int rows, int cols);
  // Up (y+1), right (x+1), left (x-1), down (y-1): the project's order.
  const std::array<int, 4>& of(int cell) const { return ordered_[cell]; }
  // Up, left, right, down: the seed code's order (paper mode).
  const std::array<int, 4>& of_paper_order(int cell) const { return paper_[cell]; }
  // As of(), with off-grid neighbours given as the cell count: a sentinel slot one past the grid
  // that a pass can read and write without a bounds branch.
  const std::array<int, 4>& of_or_sentinel(int cell) const { return sentinel_[cell]; }
  // Coordinates of every cell (x = cell / cols, y = cell % cols) without a division.
  const int* xs() const { return xs_.data(); }
  const int* ys() const { return ys_.data(); }
  // Bit masks over the flat index (64 cells a word): cells with y > 0 and cells with y < cols - 1,
  // the legal targets of a +1 and a -1 step in a bit-parallel breadth-first search.
  const std::vector<std::uint64_t>& not_first_column() const { return not_first_column_; }
  const std::vector<std::uint64_t>& not_last_column() const { return not_last_column_; }

 private:
  int rows_ = -1;
  int cols_ = -1;
  std::vector<std::array<int, 4>> ordered_;
  std::vector<std::array<int, 4>> paper_;
  std::vector<std::array<int, 4>> sentinel_;
  std::vector<int> xs_;
  std::vector<int> ys_;
  std::vector<std::uint64_t> not_first_column_;
  std::vector<std::uint64_t> not_last_column_;
};

// Scratch space for the breadth-first and Dijkstra passes (reused between queries).
struct HeuristicWorkspace {
  std::vector<int> queue;
  std::vector<int> heap_position;  // per cell scratch (queued flags of the pruning pass)
  std::vector<double> passable;    // per cell 1 or 0 (buildings), and 0 for the sentinel slot
  RadixHeap<int> heap;  // cells by key_of(value), for the Dijkstra pruning pass
};

// Fills `h` (one int per cell) for zero, manhattan or bfs towards `goal`.
void fill_heuristic(const RiskMap& map, int goal, HeuristicKind kind, const GridNeighbours& neighbours,
                    HeuristicWorkspace& workspace, std::vector<int>& h);

// Hop distance to `goal` over passable cells; kUnreachable where none.
void bfs_distance_to_goal(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                          HeuristicWorkspace& workspace, std::vector<int>& distance);

// reach[v] = the largest product of S over the cells after v up to and including the goal, over
// all paths from v (1 at the goal, 0 where the goal cannot be reached): a label at v with safety s
// can still arrive with at least eps only if s * reach[v] >= eps. One backward max-product pass.
// With `floor` > 0, cells whose reach is below floor are not propagated further and may keep a
// value below their true one, still below floor (enough for pruning with eps = floor, since no
// label has safety above 1).
// A label-correcting pass, fastest on the maps of the paper's size. Where it revisits cells more
// than kPruningPassRevisits times each on average (long corridors), and on maps of more than
// kPruningPassMaxCells cells, max_safety_to_goal_dijkstra does the work instead: that bounds the
// cost at O(E log V) whatever the map.
void max_safety_to_goal(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                        HeuristicWorkspace& workspace, std::vector<double>& reach, double floor = 0.0);
inline constexpr int kPruningPassRevisits = 8;
inline constexpr int kPruningPassMaxCells = 16384;
// The same values by Dijkstra over max products: every cell settled once, in a radix heap on the
// values' bits (1.3-2.1x faster than a binary heap on 256 x 256 to 1000 x 1000 maps).
void max_safety_to_goal_dijkstra(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                                 HeuristicWorkspace& workspace, std::vector<double>& reach, double floor = 0.0);

// The integer h of one real table value: nearest (learned tables) or ceiling (admissible reals);
// NaN, +inf and values >= unreachable give kUnreachable; negatives give 0.
int integer_heuristic(float value, float unreachable, bool round_up);

}  // namespace riskstar
