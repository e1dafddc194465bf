// Heuristic and pruning tables for ASD A*.
#include "engine/heuristics.h"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <functional>

#include "engine/errors.h"

namespace riskstar {

void GridNeighbours::reset(int rows, int cols) {
  if (rows == rows_ && cols == cols_) return;
  rows_ = rows;
  cols_ = cols;
  const int cells = rows * cols;
  ordered_.resize(static_cast<std::size_t>(cells));
  paper_.resize(static_cast<std::size_t>(cells));
  xs_.resize(static_cast<std::size_t>(cells));
  ys_.resize(static_cast<std::size_t>(cells));
  for (int x = 0; x < rows; ++x) {
    for (int y = 0; y < cols; ++y) {
      const int cell = x * cols + y;
      const int up = y + 1 < cols ? cell + 1 : -1;
      const int right = x + 1 < rows ? cell + cols : -1;
      const int left = x > 0 ? cell - cols : -1;
      const int down = y > 0 ? cell - 1 : -1;
      ordered_[cell] = {up, right, left, down};
      xs_[cell] = x;
      ys_[cell] = y;
      paper_[cell] = {up, left, right, down};
    }
  }
}

HeuristicKind parse_heuristic(const std::string& name) {
  if (name == "zero") return HeuristicKind::zero;
  if (name == "manhattan") return HeuristicKind::manhattan;
  if (name == "bfs") return HeuristicKind::bfs;
  throw InputError("unknown heuristic '" + name + "'; use zero, manhattan or bfs");
}

const char* heuristic_name(HeuristicKind kind) {
  switch (kind) {
    case HeuristicKind::zero: return "zero";
    case HeuristicKind::manhattan: return "manhattan";
    case HeuristicKind::bfs: return "bfs";
    case HeuristicKind::table: return "table";
  }
  return "unknown";
}

void bfs_distance_to_goal(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                          HeuristicWorkspace& workspace, std::vector<int>& distance) {
  const int cells = map.cells();
  distance.assign(static_cast<std::size_t>(cells), kUnreachable);
  auto& queue = workspace.queue;
  queue.resize(static_cast<std::size_t>(cells));
  int head = 0;
  int tail = 0;
  distance[goal] = 0;
  queue[tail++] = goal;
  while (head < tail) {
    const int cell = queue[head++];
    const int d = distance[cell] + 1;
    for (int next : neighbours.of(cell)) {
      if (next < 0 || distance[next] != kUnreachable || !map.passable(next)) continue;
      distance[next] = d;
      queue[tail++] = next;
    }
  }
}

void fill_heuristic(const RiskMap& map, int goal, HeuristicKind kind, const GridNeighbours& neighbours,
                    HeuristicWorkspace& workspace, std::vector<int>& h) {
  const int cells = map.cells();
  switch (kind) {
    case HeuristicKind::zero:
      h.assign(static_cast<std::size_t>(cells), 0);
      return;
    case HeuristicKind::manhattan: {
      h.resize(static_cast<std::size_t>(cells));
      const int gx = map.x_of(goal);
      const int gy = map.y_of(goal);
      for (int x = 0; x < map.rows; ++x) {
        const int dx = std::abs(x - gx);
        int* row = h.data() + x * map.cols;
        for (int y = 0; y < map.cols; ++y) row[y] = dx + std::abs(y - gy);
      }
      return;
    }
    case HeuristicKind::bfs:
      bfs_distance_to_goal(map, goal, neighbours, workspace, h);
      return;
    case HeuristicKind::table:
      throw InputError("the table heuristic needs a table: call Planner::plan with a HeuristicTable");
  }
}

void max_safety_to_goal(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                        HeuristicWorkspace& workspace, std::vector<double>& reach, double floor) {
  const int cells = map.cells();
  reach.assign(static_cast<std::size_t>(cells), 0.0);
  // Dijkstra on -log S as a max-product search, with an indexed binary heap: every cell sits in the
  // heap at most once and improves in place, which costs far less than lazy duplicate entries.
  auto& heap = workspace.heap;
  auto& slot = workspace.heap_position;
  heap.clear();
  slot.assign(static_cast<std::size_t>(cells), -1);
  auto place = [&](int at, int cell) {
    heap[at] = cell;
    slot[cell] = at;
  };
  auto sift_up = [&](int at) {
    const int cell = heap[at];
    const double value = reach[cell];
    while (at > 0) {
      const int parent = (at - 1) / 2;
      if (reach[heap[parent]] >= value) break;
      place(at, heap[parent]);
      at = parent;
    }
    place(at, cell);
  };
  auto pop_top = [&] {
    const int top = heap[0];
    slot[top] = -2;  // settled
    const int last = heap.back();
    heap.pop_back();
    const int size = static_cast<int>(heap.size());
    if (size == 0) return top;
    const double value = reach[last];
    int at = 0;
    while (true) {
      int child = 2 * at + 1;
      if (child >= size) break;
      if (child + 1 < size && reach[heap[child + 1]] > reach[heap[child]]) ++child;
      if (reach[heap[child]] <= value) break;
      place(at, heap[child]);
      at = child;
    }
    place(at, last);
    return top;
  };
  reach[goal] = 1.0;
  heap.push_back(goal);
  slot[goal] = 0;
  while (!heap.empty()) {
    const int cell = pop_top();
    const double value = reach[cell];
    if (value < floor) break;  // popped in decreasing order: everything left is below the floor
    // Entering `cell` from a neighbour multiplies by S(cell) (the goal's own S included).
    const double through = value * map.safety(cell);
    if (through <= 0.0) continue;
    for (int prev : neighbours.of(cell)) {
      if (prev < 0 || through <= reach[prev] || slot[prev] == -2 || !map.passable(prev)) continue;
      reach[prev] = through;
      if (slot[prev] < 0) {
        heap.push_back(prev);
        slot[prev] = static_cast<int>(heap.size()) - 1;
      }
      sift_up(slot[prev]);
    }
  }
}

int integer_heuristic(float value, float unreachable, bool round_up) {
  if (std::isnan(value) || value >= unreachable || std::isinf(value)) return kUnreachable;
  if (value <= 0.0f) return 0;
  // A tolerance keeps an exact integer stored with float noise (7.0000005) from rounding up.
  const double v = value;
  const double rounded = round_up ? std::ceil(v - 1e-4) : std::floor(v + 0.5);
  return static_cast<int>(std::min(rounded, static_cast<double>(kUnreachable - 1)));
}

}  // namespace riskstar
