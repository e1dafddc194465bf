// ASD A*: the exact label-setting search and the seed's own variant (paper mode).
#include "engine/search.h"

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <cmath>
#include <limits>
#include <queue>
#include <utility>

#include "engine/errors.h"
#include "engine/heuristics.h"

namespace riskstar {
namespace {

using Clock = std::chrono::steady_clock;

double microseconds_since(Clock::time_point start) {
  return std::chrono::duration<double, std::micro>(Clock::now() - start).count();
}

constexpr int kNone = -1;

// Python's round(x, 3) as the seed uses it: x * 1000 is exact in x87 long double (53 + 10 bits of
// mantissa fit in 64), so rounding it gives the correctly rounded decimal, ties to even.
double round_3_decimals(double x) {
  const long double scaled = static_cast<long double>(x) * 1000.0L;
  long double whole = std::floor(scaled);
  const long double fraction = scaled - whole;
  if (fraction > 0.5L || (fraction == 0.5L && std::fmod(whole, 2.0L) != 0.0L)) whole += 1.0L;
  return static_cast<double>(whole) / 1000.0;
}

// One search state. Labels live in one pool; `parent` indexes the pool, `next` links the bucket.
struct Label {
  double safety;
  int cell;
  int g;
  int parent;
  int next;
};

// Heuristic policies for run_exact: a precomputed table, or Manhattan distance on the fly. `real`
// gives the real-valued estimate behind the integer h where there is one (it ranks children).
struct TableLookup {
  const int* h;
  const float* real_values = nullptr;  // null: no fractions to rank by
  int operator()(int cell) const { return h[cell]; }
  float real(int cell) const { return real_values ? real_values[cell] : 0.0f; }
  bool has_real() const { return real_values != nullptr; }
  void of_neighbours(int cell, const std::array<int, 4>& around, int (&out)[4]) const {
    for (int k = 0; k < 4; ++k) out[k] = h[around[k] == kNone ? cell : around[k]];
  }
};
struct ManhattanTo {
  const int* xs;
  const int* ys;
  int goal_x;
  int goal_y;
  int operator()(int cell) const { return std::abs(xs[cell] - goal_x) + std::abs(ys[cell] - goal_y); }
  // h of the four neighbours in GridNeighbours::of order (up y + 1, right x + 1, left x - 1,
  // down y - 1) from the cell's own: each step changes one distance by one (off-grid slots get
  // a value too, which the caller drops).
  void of_neighbours(int cell, const std::array<int, 4>&, int (&h)[4]) const {
    const int x = xs[cell], y = ys[cell];
    const int own = std::abs(x - goal_x) + std::abs(y - goal_y);
    h[0] = own + (y >= goal_y ? 1 : -1);
    h[1] = own + (x >= goal_x ? 1 : -1);
    h[2] = own + (x <= goal_x ? 1 : -1);
    h[3] = own + (y <= goal_y ? 1 : -1);
  }
  float real(int) const { return 0.0f; }
  static constexpr bool has_real() { return false; }
};

// A child an expansion is about to push, with what ranks it among its siblings.
struct Child {
  int cell;
  int h;
  double safety;
  float real;    // the table's real value (0 without one)
  double slack;  // safety * reach (with pruning) or safety: the margin left over eps
};

// Children of one expansion share g, so those of equal h share f and land in one bucket; the order
// they are pushed in is the order they pop. Rank them best first: lower h, then the lower real
// value (the fraction that rounding drops), then the larger safety slack (a label closer to eps
// dead-ends sooner). `best_first` true returns best first, else best last.
void rank_children(Child* children, int count, bool best_first) {
  auto better = [](const Child& a, const Child& b) {
    if (a.h != b.h) return a.h < b.h;
    if (a.real != b.real) return a.real < b.real;
    return a.slack > b.slack;
  };
  for (int i = 1; i < count; ++i) {  // insertion sort of at most 4: stable, so ties keep grid order
    const Child moving = children[i];
    int j = i;
    for (; j > 0 && (best_first ? better(moving, children[j - 1]) : better(children[j - 1], moving)); --j) {
      children[j] = children[j - 1];
    }
    children[j] = moving;
  }
}

}  // namespace

const char* status_name(SearchStatus status) {
  switch (status) {
    case SearchStatus::found: return "found";
    case SearchStatus::no_path: return "no_path";
    case SearchStatus::budget_exceeded: return "budget_exceeded";
  }
  return "unknown";
}

void validate_query(const RiskMap& map, int start, int goal, const SearchOptions& options,
                    const std::string& source) {
  auto describe = [&](int cell) {
    return "(" + std::to_string(map.x_of(cell)) + ", " + std::to_string(map.y_of(cell)) + ")";
  };
  auto check_cell = [&](int cell, const char* role) {
    if (cell < 0 || cell >= map.cells()) {
      throw InputError(source + ": " + role + " is off the " + std::to_string(map.rows) + " x " +
                       std::to_string(map.cols) + " grid; use 0 <= x < " + std::to_string(map.rows) +
                       " and 0 <= y < " + std::to_string(map.cols));
    }
    if (!map.passable(cell)) {
      throw InputError(source + ": " + role + " " + describe(cell) +
                       " is on a building (risk 1); choose a cell with risk < 1");
    }
  };
  check_cell(start, "start");
  check_cell(goal, "goal");
  if (!(options.min_safety > 0.0 && options.min_safety <= 1.0)) {
    throw InputError(source + ": minimal safety " + exact_number(options.min_safety) +
                     " is outside (0, 1]; pass a threshold such as --min-safety 0.9");
  }
  // At 0 every path has safety 0, below any threshold: an answer known before the search.
  if (!(options.initial_safety > 0.0 && options.initial_safety <= 1.0)) {
    throw InputError(source + ": initial safety " + exact_number(options.initial_safety) +
                     " is outside (0, 1]; the default is 1");
  }
  if (options.label_budget < 0) {
    throw InputError("label budget " + std::to_string(options.label_budget) + " is negative; use 0 for none");
  }
}

struct Planner::Impl {
  std::vector<Label> labels;
  std::vector<int> bucket_head;   // per f: the label popped next
  std::vector<int> bucket_tail;   // per f: the newest label (FIFO ties only)
  std::size_t buckets_used = 0;   // the buckets the last exact search may have left labels in
  std::vector<int> heuristic;     // per cell: integer h, kUnreachable where the goal cannot be reached
  std::vector<int> floor;         // per cell: hop distance to the goal (HeuristicTable::floor_with_bfs)
  std::vector<float> floored_values;  // the table's real values raised to `floor`
  std::vector<double> reach;      // per cell: best safety factor still reachable to the goal (pruning)
  std::vector<double> best_expanded_safety;  // per cell: O(1) dominance for consistent h
  std::vector<std::vector<std::pair<int, double>>> fronts;  // per cell: (g, safety) Pareto front
  GridNeighbours neighbours;
  HeuristicWorkspace workspace;

  // What prepare_goal computed (reach and/or floor) and for which query; map == nullptr: nothing.
  struct PreparedGoal {
    const RiskMap* map = nullptr;
    int goal = -1;
    bool prune = false;
    double min_safety = 0.0;
    bool floor = false;
  } prepared;
  // Takes the prepared goal tables if they are this query's (else none), leaving nothing prepared.
  PreparedGoal take_prepared(const RiskMap& map, int goal, const SearchOptions& options) {
    PreparedGoal taken = std::exchange(prepared, PreparedGoal{});
    const bool matches = taken.map == &map && taken.goal == goal && taken.prune == options.prune &&
                         (!options.prune || taken.min_safety == options.min_safety);
    return matches ? taken : PreparedGoal{};
  }

  // reach_ready: the pruning pass already ran for this query (prepare_goal).
  template <bool kConsistent, typename Heuristic>
  SearchResult run_exact(const RiskMap& map, int start, int goal, const SearchOptions& options,
                         const Heuristic& heuristic_of, Clock::time_point heuristic_started,
                         bool reach_ready = false);
  SearchResult run_paper(const RiskMap& map, int start, int goal, const SearchOptions& options,
                         const std::vector<double>& real_heuristic, Clock::time_point heuristic_started);

  void prepare(const RiskMap& map) {
    neighbours.reset(map.rows, map.cols);
  }

  void compute_reach(const RiskMap& map, int goal, const SearchOptions& options) {
    max_safety_to_goal(map, goal, neighbours, workspace, reach, options.min_safety * (1.0 - 1e-12));
  }

  void finish_path(SearchResult& result, int goal_label) {
    const Label& last = labels[goal_label];
    result.status = SearchStatus::found;
    result.moves = last.g;
    result.safety = last.safety;
    result.path.resize(static_cast<std::size_t>(last.g) + 1);
    int at = goal_label;
    for (int i = last.g; i >= 0; --i) {
      result.path[i] = labels[at].cell;
      at = labels[at].parent;
    }
  }
};

template <bool kConsistent, typename Heuristic>
SearchResult Planner::Impl::run_exact(const RiskMap& map, int start, int goal, const SearchOptions& options,
                                      const Heuristic& heuristic_of, Clock::time_point heuristic_started,
                                      bool reach_ready) {
  constexpr bool consistent = kConsistent;
  const double* risk = map.risk.data();
  SearchResult result;
  const int cells = map.cells();
  if (options.prune && !reach_ready) compute_reach(map, goal, options);
  const auto search_started = Clock::now();  // also the end of the heuristic's share: one clock read
  result.heuristic_us = std::chrono::duration<double, std::micro>(search_started - heuristic_started).count();

  const double eps = options.min_safety;
  const bool prune = options.prune;
  // reach[] multiplies the same factors in another order than the labels do, so a path exactly at
  // the threshold could round to just below it there: prune only clearly hopeless labels.
  const double prune_below = eps * (1.0 - 1e-12);
  const std::int64_t budget = options.label_budget;
  if (options.record_expansions) result.expansions_per_cell.assign(static_cast<std::size_t>(cells), 0);
  if constexpr (consistent) {
    best_expanded_safety.assign(static_cast<std::size_t>(cells), -1.0);
  } else {
    if (fronts.size() < static_cast<std::size_t>(cells)) fronts.resize(static_cast<std::size_t>(cells));
    for (int cell = 0; cell < cells; ++cell) fronts[cell].clear();
  }
  auto dominated_by_front = [&](int cell, int g, double s) {
    for (const auto& [front_g, front_s] : fronts[cell]) {
      if (front_g <= g && front_s >= s) return true;
    }
    return false;
  };

  // Only the buckets the last search used can hold labels (all of them if it threw).
  std::fill(bucket_head.begin(), bucket_head.begin() + std::min(buckets_used, bucket_head.size()), kNone);
  buckets_used = bucket_head.size();
  const bool fifo = options.fifo_ties;
  int cursor = std::numeric_limits<int>::max();  // lowest bucket that may be non-empty
  int highest_f = -1;
  // The label pool keeps its size between searches; label_count is its part in use. An expansion
  // adds at most four labels, so room for four is made before each (grow_pool).
  int label_count = 0;
  if (labels.size() < 1024) labels.resize(1024);
  Label* pool = labels.data();
  auto grow_pool = [&] {
    if (label_count + 4 > static_cast<int>(labels.size())) {
      labels.resize(2 * labels.size());
      pool = labels.data();
    }
  };
  auto push = [&](int cell, int g, double s, int parent, int f) __attribute__((always_inline)) {
    if (f >= static_cast<int>(bucket_head.size())) {
      const auto size = static_cast<std::size_t>(std::max(f + 1, 2 * static_cast<int>(bucket_head.size())));
      bucket_head.resize(size, kNone);
      bucket_tail.resize(size, kNone);
    }
    const int index = label_count++;
    if (!fifo) {
      pool[index] = Label{s, cell, g, parent, bucket_head[f]};
      bucket_head[f] = index;
    } else {
      pool[index] = Label{s, cell, g, parent, kNone};
      if (bucket_head[f] == kNone) bucket_head[f] = index;
      else pool[bucket_tail[f]].next = index;
      bucket_tail[f] = index;
    }
    cursor = std::min(cursor, f);
    highest_f = std::max(highest_f, f);
  };

  const double sigma0 = options.initial_safety;
  const int f_limit = options.f_limit;
  const bool rank = options.rank_children;
  const int start_h = heuristic_of(start);
  const bool start_viable = sigma0 >= eps && start_h < kUnreachable && start_h < f_limit &&
                            (!prune || sigma0 * reach[start] >= prune_below);
  if (start_viable) {
    push(start, 0, sigma0, kNone, start_h);
    result.generated = 1;
  }
  // Consistent h without real values (manhattan, bfs): the four neighbours are tested without
  // branches on the map's data, and ranked by a sorting network over integer keys.
  const bool branch_free = consistent && !heuristic_of.has_real();
  // Sort keys from the slack's bits (see the expansion): for FIFO the bits flipped (descending
  // slack), without ranking none kept (grid order).
  constexpr std::uint64_t kSlackMask = (std::uint64_t{1} << 62) - 1;
  const std::uint64_t slack_flip = fifo ? kSlackMask : 0;
  const std::uint64_t slack_kept = rank ? kSlackMask : 0;
  while (true) {
    // Pop from the lowest non-empty bucket (its head: the newest label, or the oldest with FIFO).
    const int bucket_count = static_cast<int>(bucket_head.size());
    while (cursor < bucket_count && bucket_head[cursor] == kNone) ++cursor;
    if (cursor >= bucket_count) break;
    const int index = bucket_head[cursor];
    const Label label = pool[index];
    bucket_head[cursor] = label.next;
    if (label.cell == goal) {
      finish_path(result, index);
      break;
    }
    if constexpr (consistent) {
      // Labels of one cell pop in nondecreasing g, so an earlier expansion with at least this
      // safety dominates: the O(1) test of BOA*.
      if (label.safety <= best_expanded_safety[label.cell]) continue;
      best_expanded_safety[label.cell] = label.safety;
    } else {
      if (dominated_by_front(label.cell, label.g, label.safety)) continue;
      auto& front = fronts[label.cell];
      std::erase_if(front, [&](const auto& entry) {
        return entry.first >= label.g && entry.second <= label.safety;
      });
      front.emplace_back(label.g, label.safety);
    }
    ++result.expanded;
    if (options.record_expansions) ++result.expansions_per_cell[label.cell];
    const int g = label.g + 1;
    grow_pool();
    int child_count = 0;
    if (branch_free) {
      // A test that fails on the map's data costs a mispredicted branch, more than the work, so
      // each neighbour computes everything (an off-grid one reads the parent's cell instead) and
      // keeps it by a mask. Ranking: children of different h land in different buckets, so only
      // the order among equal h matters, and there the rank is the slack (rank_children without
      // real values). A key of the slack's bits (a double in [0, 1]: 62 bits, ordered as
      // integers) over the neighbour's slot gives the same order as that stable sort: ascending
      // slack for LIFO (best pushed last), descending for FIFO, ties in grid order.
      const std::array<int, 4>& around = neighbours.of(label.cell);
      Child candidates[4];
      std::uint64_t keys[4];
      int around_h[4];
      heuristic_of.of_neighbours(label.cell, around, around_h);
      for (int k = 0; k < 4; ++k) {
        const int next = around[k];
        const int at = next == kNone ? label.cell : next;
        const double s = label.safety * (1.0 - risk[at]);
        const double slack = prune ? s * reach[at] : s;
        const int h = around_h[k];
        const bool keep = (next != kNone) & (s >= eps) & (s > 0.0) & (s > best_expanded_safety[at]) &
                          (!prune | (slack >= prune_below)) & (h < kUnreachable) & (h < f_limit - g);
        candidates[k] = Child{at, h, s, 0.0f, slack};
        std::uint64_t slack_bits;
        std::memcpy(&slack_bits, &slack, sizeof slack_bits);
        const std::uint64_t rank_bits = ((slack_bits & kSlackMask) ^ slack_flip) & slack_kept;
        // A child not kept gets the largest key (all ones), so it sorts after every kept one.
        keys[k] = (rank_bits << 2 | static_cast<std::uint64_t>(k)) | (std::uint64_t{0} - !keep);
        child_count += keep;
      }
      // Compare-exchange by masks: the compiler turns std::min on these into a branch that the
      // data mispredict.
      const auto order = [&keys](int i, int j) {
        const std::uint64_t swap = (keys[i] ^ keys[j]) & (std::uint64_t{0} - (keys[j] < keys[i]));
        keys[i] ^= swap;
        keys[j] ^= swap;
      };
      order(0, 1);
      order(2, 3);
      order(0, 2);
      order(1, 3);
      order(1, 2);
      const auto push_sorted = [&](int i) __attribute__((always_inline)) {
        const Child& child = candidates[keys[i] & 3];
        push(child.cell, g, child.safety, index, g + child.h);
      };
      // One jump on the count rather than a loop whose exit the count mispredicts (wind maps
      // 4.37 -> 4.20 us a query, random 1.45 -> 1.43: bench_ab, three rounds).
      switch (child_count) {
        case 4: push_sorted(0); push_sorted(1); push_sorted(2); push_sorted(3); break;
        case 3: push_sorted(0); push_sorted(1); push_sorted(2); break;
        case 2: push_sorted(0); push_sorted(1); break;
        case 1: push_sorted(0); break;
        default: break;
      }
    } else {
      Child children[4];
      for (int next : neighbours.of(label.cell)) {
        if (next == kNone) continue;
        const double s = label.safety * (1.0 - risk[next]);
        if (!(s >= eps) || s <= 0.0) continue;
        if constexpr (consistent) {
          if (s <= best_expanded_safety[next]) continue;
        } else {
          if (dominated_by_front(next, g, s)) continue;
        }
        const double slack = prune ? s * reach[next] : s;
        if (prune && slack < prune_below) continue;
        const int h = heuristic_of(next);
        if (h >= kUnreachable || g + h >= f_limit) continue;
        children[child_count++] = Child{next, h, s, heuristic_of.real(next), slack};
      }
      // LIFO pops the last pushed first, FIFO the first.
      if (rank) rank_children(children, child_count, fifo);
      for (int i = 0; i < child_count; ++i) {
        push(children[i].cell, g, children[i].safety, index, g + children[i].h);
      }
    }
    result.generated += child_count;
    if (budget > 0 && result.generated > budget) {
      result.status = SearchStatus::budget_exceeded;
      break;
    }
  }
  buckets_used = static_cast<std::size_t>(highest_f + 1);
  result.search_us = microseconds_since(search_started);
  return result;
}

// The seed's published implementation, rule for rule: safety rounded to 3 decimals per step, strict
// feasibility, a sorted list with first-in first-out ties, neighbours up/left/right/down, and its
// per-cell dictionary keyed by rounded safety with its dominance loop (including its quirks: a label
// equal in safety to a stored one but with lower f keeps the verdict of the previous entry, and an
// accepted label replaces the stored label of equal safety while the old queue entry stays).
SearchResult Planner::Impl::run_paper(const RiskMap& map, int start, int goal, const SearchOptions& options,
                                      const std::vector<double>& real_heuristic,
                                      Clock::time_point heuristic_started) {
  SearchResult result;
  const int cells = map.cells();
  if (options.prune) max_safety_to_goal(map, goal, neighbours, workspace, reach);
  result.heuristic_us = microseconds_since(heuristic_started);
  const auto search_started = Clock::now();
  if (options.record_expansions) result.expansions_per_cell.assign(static_cast<std::size_t>(cells), 0);

  struct Stored {
    long key;    // round(safety * 1000): the seed's dictionary key
    int label;   // current label stored under that key
  };
  std::vector<std::vector<Stored>> stored(static_cast<std::size_t>(cells));  // insertion order
  std::vector<double> f_of;  // per label
  struct Entry {
    int cell;
    long key;
  };
  std::vector<Entry> queue;  // the seed's sorted list of (x, y, safety) tuples
  auto key_of = [](double s) { return std::lround(s * 1000.0); };
  auto lookup = [&](int cell, long key) {
    for (const Stored& entry : stored[cell]) {
      if (entry.key == key) return entry.label;
    }
    return kNone;
  };
  auto insert = [&](int label_index) {
    const Label& label = labels[label_index];
    const double f = f_of[label_index];
    const long key = key_of(label.safety);
    std::size_t at = queue.size();
    for (std::size_t i = 0; i < queue.size(); ++i) {
      if (f_of[lookup(queue[i].cell, queue[i].key)] > f) {
        at = i;
        break;
      }
    }
    queue.insert(queue.begin() + static_cast<std::ptrdiff_t>(at), Entry{label.cell, key});
    ++result.generated;
  };
  auto store = [&](int cell, long key, int label_index) {
    for (Stored& entry : stored[cell]) {
      if (entry.key == key) {
        entry.label = label_index;
        return;
      }
    }
    stored[cell].push_back(Stored{key, label_index});
  };
  auto new_label = [&](int cell, int g, double s, int parent, double f) {
    labels.push_back(Label{s, cell, g, parent, kNone});
    f_of.push_back(f);
    return static_cast<int>(labels.size()) - 1;
  };

  labels.clear();
  const double eps = options.min_safety;
  const double sigma0 = options.initial_safety;
  const int root = new_label(start, 0, sigma0, kNone, real_heuristic[start]);
  store(start, key_of(sigma0), root);
  insert(root);
  // The seed keys the start by its unrounded safety; keys here are rounded, which only matters
  // for a sigma0 with more than 3 decimals.
  while (!queue.empty()) {
    const Entry entry = queue.front();
    queue.erase(queue.begin());
    const int current = lookup(entry.cell, entry.key);
    if (entry.cell == goal) {
      finish_path(result, current);
      break;
    }
    ++result.expanded;
    if (options.record_expansions) ++result.expansions_per_cell[entry.cell];
    const Label parent = labels[current];
    const int g = parent.g + 1;
    for (int next : neighbours.of_paper_order(entry.cell)) {
      if (next == kNone) continue;
      const double s = round_3_decimals(parent.safety * (1.0 - map.risk[next]));
      if (!(s > eps)) continue;
      if (options.prune && !(s * reach[next] > eps)) continue;
      const double h = real_heuristic[next];
      if (!std::isfinite(h)) continue;
      const double f = g + h;
      const long key = key_of(s);
      bool approved = false;
      if (!stored[next].empty()) {
        for (const Stored& old : stored[next]) {
          const double old_f = f_of[old.label];
          if (f < old_f && old.key < key) {
            // Better in both: the seed removes the old entry from its queue.
            for (std::size_t i = 0; i < queue.size(); ++i) {
              if (queue[i].cell == next && queue[i].key == old.key) {
                queue.erase(queue.begin() + static_cast<std::ptrdiff_t>(i));
                break;
              }
            }
            approved = true;
          } else if (f >= old_f && old.key < key) {
            approved = true;
          } else if (f < old_f && old.key > key) {
            approved = true;
          } else if (f >= old_f && old.key >= key) {
            approved = false;
            break;
          }
        }
        if (!approved) continue;
      }
      const int child = new_label(next, g, s, current, f);
      store(next, key, child);
      insert(child);
      if (options.label_budget > 0 && result.generated > options.label_budget) {
        result.status = SearchStatus::budget_exceeded;
        result.search_us = microseconds_since(search_started);
        return result;
      }
    }
  }
  result.search_us = microseconds_since(search_started);
  return result;
}

Planner::Planner() : impl_(new Impl) {}
Planner::~Planner() { delete impl_; }
Planner::Planner(Planner&& other) noexcept : impl_(std::exchange(other.impl_, nullptr)) {}
Planner& Planner::operator=(Planner&& other) noexcept {
  if (this != &other) {
    delete impl_;
    impl_ = std::exchange(other.impl_, nullptr);
  }
  return *this;
}

SearchResult Planner::plan(const RiskMap& map, int start, int goal, const SearchOptions& options) {
  const auto started = Clock::now();
  impl_->prepare(map);
  impl_->prepared = {};
  if (options.paper_mode) {
    std::vector<double> real(static_cast<std::size_t>(map.cells()));
    fill_heuristic(map, goal, options.heuristic, impl_->neighbours, impl_->workspace, impl_->heuristic);
    for (int cell = 0; cell < map.cells(); ++cell) {
      real[cell] = impl_->heuristic[cell] >= kUnreachable ? std::numeric_limits<double>::infinity()
                                                          : impl_->heuristic[cell];
    }
    return impl_->run_paper(map, start, goal, options, real, started);
  }
  if (options.heuristic == HeuristicKind::manhattan) {
    // Computed where it is needed: a search touches far fewer cells than a table would fill.
    const ManhattanTo manhattan{impl_->neighbours.xs(), impl_->neighbours.ys(), map.x_of(goal), map.y_of(goal)};
    return impl_->run_exact<true>(map, start, goal, options, manhattan, started);
  }
  fill_heuristic(map, goal, options.heuristic, impl_->neighbours, impl_->workspace, impl_->heuristic);
  return impl_->run_exact<true>(map, start, goal, options, TableLookup{impl_->heuristic.data()}, started);
}

SearchResult Planner::plan(const RiskMap& map, int start, int goal, const SearchOptions& options,
                           const HeuristicTable& table) {
  const auto started = Clock::now();
  impl_->prepare(map);
  const Impl::PreparedGoal prepared = impl_->take_prepared(map, goal, options);
  const int cells = map.cells();
  if (table.values.size() != static_cast<std::size_t>(cells)) {
    throw InputError("heuristic table has " + std::to_string(table.values.size()) + " values for a " +
                     std::to_string(map.rows) + " x " + std::to_string(map.cols) + " map; it needs one per cell");
  }
  if (options.paper_mode) {
    std::vector<double> real(static_cast<std::size_t>(cells));
    for (int cell = 0; cell < cells; ++cell) {
      const float v = table.values[cell];
      real[cell] = (std::isnan(v) || v >= table.unreachable) ? std::numeric_limits<double>::infinity() : v;
    }
    return impl_->run_paper(map, start, goal, options, real, started);
  }
  impl_->heuristic.resize(static_cast<std::size_t>(cells));
  for (int cell = 0; cell < cells; ++cell) {
    impl_->heuristic[cell] = integer_heuristic(table.values[cell], table.unreachable, table.round_up);
  }
  TableLookup lookup{impl_->heuristic.data(), table.values.data()};
  if (table.floor_with_bfs) {
    std::vector<int>& hops = impl_->floor;
    if (!prepared.floor) bfs_distance_to_goal(map, goal, impl_->neighbours, impl_->workspace, hops);
    std::vector<float>& floored = impl_->floored_values;
    floored.resize(static_cast<std::size_t>(cells));
    for (int cell = 0; cell < cells; ++cell) {
      impl_->heuristic[cell] = std::max(impl_->heuristic[cell], hops[cell]);  // kUnreachable is the largest
      floored[cell] = std::max(table.values[cell], static_cast<float>(hops[cell]));
    }
    lookup.real_values = floored.data();
  }
  const bool reach_ready = prepared.map != nullptr && options.prune;
  if (table.consistent) return impl_->run_exact<true>(map, start, goal, options, lookup, started, reach_ready);
  return impl_->run_exact<false>(map, start, goal, options, lookup, started, reach_ready);
}

void Planner::prepare_goal(const RiskMap& map, int goal, const SearchOptions& options, bool floor_with_bfs) {
  impl_->prepare(map);
  if (options.prune) impl_->compute_reach(map, goal, options);
  if (floor_with_bfs) bfs_distance_to_goal(map, goal, impl_->neighbours, impl_->workspace, impl_->floor);
  impl_->prepared = {&map, goal, options.prune, options.min_safety, floor_with_bfs};
}

ProvenResult prove_optimal(Planner& planner, const RiskMap& map, int start, int goal, const SearchOptions& options,
                           const SearchResult& candidate) {
  SearchOptions proof = options;
  proof.heuristic = HeuristicKind::bfs;
  proof.prune = true;
  proof.paper_mode = false;
  proof.record_expansions = false;
  if (candidate.found()) proof.f_limit = candidate.moves;
  const SearchResult check = planner.plan(map, start, goal, proof);
  ProvenResult proven;
  proven.proof_expanded = check.expanded;
  proven.proof_us = check.heuristic_us + check.search_us;
  if (check.found()) {
    proven.result = check;  // shorter than the candidate (or the candidate had none)
    proven.result.expanded += candidate.expanded;
    proven.result.generated += candidate.generated;
    proven.result.heuristic_us = candidate.heuristic_us + check.heuristic_us;
    proven.result.search_us = candidate.search_us + check.search_us;
    proven.candidate_optimal = false;
  } else {
    proven.result = candidate;
    proven.result.expanded += check.expanded;
    proven.result.generated += check.generated;
    proven.result.heuristic_us += check.heuristic_us;
    proven.result.search_us += check.search_us;
    // An unbounded proof that finds nothing confirms "no path"; a budget stop confirms nothing.
    proven.candidate_optimal = check.status == SearchStatus::no_path;
  }
  return proven;
}

double path_safety(const RiskMap& map, const std::vector<int>& path, double initial_safety) {
  double s = initial_safety;
  for (std::size_t i = 1; i < path.size(); ++i) s *= map.safety(path[i]);
  return s;
}

bool path_is_valid(const RiskMap& map, const std::vector<int>& path, int start, int goal, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why) *why = reason;
    return false;
  };
  if (path.empty()) return fail("empty path");
  if (path.front() != start) return fail("does not begin at the start");
  if (path.back() != goal) return fail("does not end at the goal");
  for (std::size_t i = 0; i < path.size(); ++i) {
    const int cell = path[i];
    if (cell < 0 || cell >= map.cells()) return fail("cell off the grid at step " + std::to_string(i));
    if (!map.passable(cell)) return fail("building at step " + std::to_string(i));
    if (i > 0) {
      const int prev = path[i - 1];
      const int dx = std::abs(map.x_of(cell) - map.x_of(prev));
      const int dy = std::abs(map.y_of(cell) - map.y_of(prev));
      if (dx + dy != 1) return fail("not 4-connected at step " + std::to_string(i));
    }
  }
  return true;
}

}  // namespace riskstar
