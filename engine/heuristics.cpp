// Heuristic and pruning tables for ASD A*.
#include "engine/heuristics.h"

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <functional>

#if defined(__AVX__)
#include <immintrin.h>
#endif

#include "engine/errors.h"

namespace riskstar {

void GridNeighbours::reset(int rows, int cols) {
  if (rows == rows_ && cols == cols_) return;
  rows_ = rows;
  cols_ = cols;
  const int cells = rows * cols;
  ordered_.resize(static_cast<std::size_t>(cells));
  paper_.resize(static_cast<std::size_t>(cells));
  sentinel_.resize(static_cast<std::size_t>(cells));
  xs_.resize(static_cast<std::size_t>(cells));
  ys_.resize(static_cast<std::size_t>(cells));
  const std::size_t words = (static_cast<std::size_t>(cells) + 63) / 64;
  not_first_column_.assign(words, 0);
  not_last_column_.assign(words, 0);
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
      const std::uint64_t bit = std::uint64_t{1} << (cell & 63);
      if (y > 0) not_first_column_[cell >> 6] |= bit;
      if (y + 1 < cols) not_last_column_[cell >> 6] |= bit;
      paper_[cell] = {up, left, right, down};
      sentinel_[cell] = ordered_[cell];
      for (int& next : sentinel_[cell]) next = next < 0 ? cells : next;
    }
  }
}

HeuristicKind parse_heuristic(const std::string& name, const std::string& also_accepted) {
  if (name == "zero") return HeuristicKind::zero;
  if (name == "manhattan") return HeuristicKind::manhattan;
  if (name == "bfs") return HeuristicKind::bfs;
  throw InputError("unknown heuristic '" + name + "'; use zero, manhattan" +
                   (also_accepted.empty() ? " or bfs" : ", bfs or " + also_accepted));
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

namespace {

// The passable cells (risk < 1) of `risk` as bits, 64 cells a word. Each word is built in a
// register: or-ing bits into memory one cell at a time cost more than the search it serves.
// With AVX (the default -march=native build on this project's machines) one compare yields 4
// bits; g++ does not vectorise the scalar loop.
void passable_bits(const double* risk, int cells, std::uint64_t* bits) {
  for (int base = 0; base < cells; base += 64) {
    const int count = std::min(64, cells - base);
    std::uint64_t word = 0;
    int j = 0;
#if defined(__AVX__)
    const __m256d one = _mm256_set1_pd(1.0);
    for (; j + 4 <= count; j += 4) {
      const int below = _mm256_movemask_pd(_mm256_cmp_pd(_mm256_loadu_pd(risk + base + j), one, _CMP_LT_OQ));
      word |= static_cast<std::uint64_t>(below) << j;
    }
#endif
    for (; j < count; ++j) word |= static_cast<std::uint64_t>(risk[base + j] < 1.0) << j;
    bits[base >> 6] = word;
  }
}

// Breadth-first search with whole frontiers as bitsets: each level is a few shifts and masks per
// 64 cells, with no data-dependent branches. Levels can number up to the cell count, so this pays
// only on small grids (the caller picks it for up to 1,024 cells: at most 16 words). The frontier
// sits between zero words, as many as a shift by `cols` can reach past either end, so every shift
// reads its two source words without a bounds test; `(x >> 1) >> (63 - r)` is x >> (64 - r) for
// r = 1..63 and 0 for r = 0, where x >> 64 would be undefined.
constexpr int kBfsMaxWords = 16;
void bit_parallel_bfs(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                      std::vector<int>& distance) {
  const int cells = map.cells();
  const int words = (cells + 63) / 64;
  const int cols = map.cols;
  const int q = cols >> 6;  // whole words in a shift by cols (at most 16: cols <= 1,024)
  const int r = cols & 63;
  constexpr int kPad = kBfsMaxWords + 1;
  std::uint64_t passable[kBfsMaxWords];
  std::uint64_t visited[kBfsMaxWords] = {};
  std::uint64_t padded[kPad + kBfsMaxWords + kPad] = {};
  std::uint64_t* frontier = padded + kPad;
  passable_bits(map.risk.data(), cells, passable);
  const std::uint64_t* not_first = neighbours.not_first_column().data();
  const std::uint64_t* not_last = neighbours.not_last_column().data();
  distance.assign(static_cast<std::size_t>(cells), kUnreachable);
  distance[goal] = 0;
  frontier[goal >> 6] = visited[goal >> 6] = std::uint64_t{1} << (goal & 63);
  int* out = distance.data();
  for (int level = 1;; ++level) {
    std::uint64_t next[kBfsMaxWords];
    std::uint64_t any = 0;
    for (int w = 0; w < words; ++w) {
      const std::uint64_t up_1 = (frontier[w] << 1) | (frontier[w - 1] >> 63);
      const std::uint64_t down_1 = (frontier[w] >> 1) | (frontier[w + 1] << 63);
      const std::uint64_t up_cols = (frontier[w - q] << r) | ((frontier[w - q - 1] >> 1) >> (63 - r));
      const std::uint64_t down_cols = (frontier[w + q] >> r) | ((frontier[w + q + 1] << 1) << (63 - r));
      next[w] = ((up_1 & not_first[w]) | (down_1 & not_last[w]) | up_cols | down_cols) & passable[w] &
                ~visited[w];
      any |= next[w];
    }
    if (any == 0) return;
    for (int w = 0; w < words; ++w) {
      visited[w] |= next[w];
      frontier[w] = next[w];
      for (std::uint64_t word = next[w]; word != 0; word &= word - 1) {
        out[(w << 6) + std::countr_zero(word)] = level;
      }
    }
  }
}

}  // namespace

void bfs_distance_to_goal(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                          HeuristicWorkspace& workspace, std::vector<int>& distance) {
  const int cells = map.cells();
  if (cells <= kBfsMaxWords * 64) {
    bit_parallel_bfs(map, goal, neighbours, distance);
    return;
  }
  // Buildings and the off-grid slot one past the grid (of_or_sentinel) start as visited
  // (kBlocked), so a neighbour is new on one test instead of three. On maps with many buildings
  // that test is what mispredicts, and one is cheaper than three.
  constexpr int kBlocked = -1;
  distance.resize(static_cast<std::size_t>(cells) + 1);
  const double* risk = map.risk.data();
  for (int cell = 0; cell < cells; ++cell) distance[cell] = risk[cell] < 1.0 ? kUnreachable : kBlocked;
  distance[cells] = kBlocked;
  auto& queue = workspace.queue;
  queue.resize(static_cast<std::size_t>(cells));
  int* at = distance.data();
  int* fifo = queue.data();
  int head = 0;
  int tail = 0;
  at[goal] = 0;
  fifo[tail++] = goal;
  while (head < tail) {
    const int cell = fifo[head++];
    const int d = at[cell] + 1;
    for (int next : neighbours.of_or_sentinel(cell)) {
      if (at[next] != kUnreachable) continue;
      at[next] = d;
      fifo[tail++] = next;
    }
  }
  distance.resize(static_cast<std::size_t>(cells));
  for (int& value : distance) value = value == kBlocked ? kUnreachable : value;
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
  if (cells > kPruningPassMaxCells) {
    // A random 300 x 300 map needs 13 to 20 FIFO pops a cell, and Dijkstra is 2x faster there;
    // at 100 x 80 (4 to 6 pops a cell) FIFO still is. With the radix heap the two meet at about
    // 112 x 112 on the random generator's maps (floor 0 or 0.3; FIFO stays ahead at floor 0.8).
    max_safety_to_goal_dijkstra(map, goal, neighbours, workspace, reach, floor);
    return;
  }
  const double* risk = map.risk.data();
  // Label correcting with a FIFO queue (Bellman-Ford-Moore): breadth-first from the goal, a cell is
  // queued again whenever its value improves. Hop order is close to safety order on risk maps, so
  // cells are rarely revisited, and there is no heap to maintain (3x fewer instructions than an
  // indexed-heap Dijkstra on the seed maps). The result is exact: it stops only when nothing improves.
  // The relaxations are branch-free (whether a neighbour improves is data, and mispredicting it
  // cost more than the work: 2.4x on random maps, 1.5x on wind maps): off-grid neighbours land in
  // a sentinel slot at index `cells`, buildings multiply their candidate by 0, and a neighbour is
  // queued by advancing the tail only when it improved and was not waiting already.
  auto& passable = workspace.passable;
  passable.resize(static_cast<std::size_t>(cells) + 1);
  for (int cell = 0; cell < cells; ++cell) passable[cell] = risk[cell] < 1.0 ? 1.0 : 0.0;
  passable[cells] = 0.0;
  reach.assign(static_cast<std::size_t>(cells) + 1, 0.0);
  // The queue is a plain array, long enough for every push the pop budget allows (each pop pushes
  // at most 4, but a cell is pushed only while it is not waiting, so at most `cells` wait at once
  // and pushes <= pops + cells): no wrap-around test on the tail's dependency chain.
  const std::int64_t pop_budget = static_cast<std::int64_t>(kPruningPassRevisits) * cells + 64;
  auto& queue = workspace.queue;
  queue.resize(static_cast<std::size_t>(pop_budget + cells + 4));
  auto& queued = workspace.heap_position;  // 1 while a cell waits in the queue (always for the sentinel)
  queued.assign(static_cast<std::size_t>(cells) + 1, 0);
  queued[cells] = 1;
  double* value = reach.data();
  value[goal] = 1.0;
  int* fifo = queue.data();
  fifo[0] = goal;
  queued[goal] = 1;
  std::int64_t head = 0;
  std::int64_t tail = 1;
  // No goal of the 16 x 16 seed maps needs more than 7.6 pops a cell (wind; median 1.8); a
  // corridor of 3 x 200 cells can need more, and then Dijkstra starts over.
  while (head != tail) {
    if (head == pop_budget) {
      max_safety_to_goal_dijkstra(map, goal, neighbours, workspace, reach, floor);
      return;
    }
    const int cell = fifo[head++];
    queued[cell] = 0;
    // Entering `cell` from a neighbour multiplies by S(cell) (the goal's own S included).
    const double through = value[cell] * (1.0 - risk[cell]);
    if (through < floor) continue;  // no label can use it: values below the floor may stay low
    // The four neighbours are distinct cells (or the sentinel, which never improves), so their
    // tests are independent: all four first, then the pushes, whose only chain is the tail's adds.
    const std::array<int, 4>& prev = neighbours.of_or_sentinel(cell);
    int enqueue[4];
    for (int k = 0; k < 4; ++k) {
      const double candidate = through * passable[prev[k]];
      const bool improves = candidate > value[prev[k]];
      value[prev[k]] = improves ? candidate : value[prev[k]];
      enqueue[k] = improves & !queued[prev[k]];
      queued[prev[k]] |= enqueue[k];
    }
    for (int k = 0; k < 4; ++k) {
      fifo[tail] = prev[k];  // written always, kept only if the tail moves past it
      tail += enqueue[k];
    }
  }
  reach.resize(static_cast<std::size_t>(cells));
}

void max_safety_to_goal_dijkstra(const RiskMap& map, int goal, const GridNeighbours& neighbours,
                                 HeuristicWorkspace& workspace, std::vector<double>& reach, double floor) {
  const int cells = map.cells();
  // One slot past the grid for off-grid neighbours (of_or_sentinel), and buildings, like it,
  // marked settled from the start: a neighbour is then taken on one test, whose outcome is data.
  reach.assign(static_cast<std::size_t>(cells) + 1, 0.0);
  auto& settled = workspace.heap_position;
  settled.resize(static_cast<std::size_t>(cells) + 1);
  for (int c = 0; c < cells; ++c) settled[c] = map.risk[c] >= 1.0;
  settled[cells] = 1;
  // The largest value first, as the smallest key: the bits of a non-negative double grow with it,
  // so 1.0's bits minus a value's are a key that falls as the value rises. Values only fall along
  // a path (factors in [0, 1]), so keys never fall below the last one popped, as the heap needs.
  const auto key_of = [](double value) {
    return std::bit_cast<std::uint64_t>(1.0) - std::bit_cast<std::uint64_t>(value);
  };
  auto& heap = workspace.heap;  // stale entries (a cell improved after it was pushed) are skipped
  heap.clear();
  reach[goal] = 1.0;
  heap.push(key_of(1.0), goal);
  while (!heap.empty()) {
    const int cell = heap.pop().second;
    if (settled[cell]) continue;
    settled[cell] = 1;
    // The first pop of a cell carries its largest value, which is final.
    const double through = reach[cell] * (1.0 - map.risk[cell]);
    if (through < floor) continue;  // as in the label-correcting pass: values below floor may stay low
    for (int prev : neighbours.of_or_sentinel(cell)) {
      if ((through > reach[prev]) & !settled[prev]) {
        reach[prev] = through;
        heap.push(key_of(through), prev);
      }
    }
  }
  reach.resize(static_cast<std::size_t>(cells));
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
