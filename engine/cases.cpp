// Case selection per the seed code, with feasibility and optimality from backward Pareto fronts.
#include "engine/cases.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <exception>
#include <mutex>
#include <sstream>
#include <string>
#include <system_error>
#include <thread>
#include <unordered_map>

#include "engine/errors.h"
#include "engine/random_maps.h"
#include "engine/search.h"
#include "engine/targets.h"

namespace riskstar {

void validate_case_filter(const CaseFilter& filter) {
  std::ostringstream why;
  if (!(filter.min_safety > 0.0 && filter.min_safety <= 1.0)) {
    why << "minimal safety " << exact_number(filter.min_safety) << " is outside (0, 1]; pass e.g. --min-safety 0.9";
  } else if (!(filter.initial_safety > 0.0 && filter.initial_safety <= 1.0)) {
    why << "--initial-safety " << exact_number(filter.initial_safety)
        << " is outside (0, 1]; give the start's safety sigma0, such as 1 (the default)";
  } else if (!(filter.max_endpoint_risk >= 0.0 && filter.max_endpoint_risk <= 1.0)) {
    why << "--max-endpoint-risk " << exact_number(filter.max_endpoint_risk)
        << " is outside [0, 1]; give the highest risk a start or goal may have, such as 0.1 (the default)";
  } else if (filter.min_manhattan < 0) {
    why << "--min-manhattan " << filter.min_manhattan << " is negative; give a distance of 0 or more";
  } else if (filter.min_moves < 0) {
    why << "--min-moves " << filter.min_moves << " is negative; give a number of moves of 0 or more";
  } else {
    return;
  }
  throw InputError(why.str());
}

namespace {

// The first front entry feasible for a start holding sigma0, exactly as the planner decides
// (product >= eps); `ambiguous` when some entry's product lies within 1e-9 of eps, where the
// backward product's rounding might disagree with the planner's forward one.
int optimal_moves_from_front(std::span<const FrontEntry> front, double initial_safety,
                             double min_safety, bool& ambiguous) {
  ambiguous = false;
  for (const FrontEntry& entry : front) {
    const double safety = initial_safety * entry.safety;
    if (std::abs(safety - min_safety) <= 1e-9 * min_safety) ambiguous = true;
    if (safety >= min_safety && !ambiguous) return entry.moves;
  }
  return -1;
}

}  // namespace

namespace {

// Calls visit(case) for each case of `map` that passes `filter`, in select_cases' order; stops
// early when visit returns false.
void for_each_case(const RiskMap& map, int map_index, const CaseFilter& filter,
                   const std::function<bool(const Case&)>& visit) {
  const int cells = map.cells();
  std::vector<int> endpoints;  // passable cells with R <= the bound: candidate starts and goals
  for (int cell = 0; cell < cells; ++cell) {
    if (map.passable(cell) && map.risk[cell] <= filter.max_endpoint_risk) endpoints.push_back(cell);
  }
  GoalFronts fronts;
  Planner planner;  // only for ambiguous pairs
  SearchOptions exact;
  exact.min_safety = filter.min_safety;
  exact.initial_safety = filter.initial_safety;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  for (int goal : endpoints) {
    const int gx = map.x_of(goal), gy = map.y_of(goal);
    bool computed = false;
    for (int start : endpoints) {
      const int manhattan = std::abs(map.x_of(start) - gx) + std::abs(map.y_of(start) - gy);
      if (start == goal || manhattan < filter.min_manhattan) continue;
      if (!computed) {  // skip the search for goals with no candidate start
        fronts.compute(map, goal, filter.min_safety, filter.initial_safety);
        computed = true;
      }
      bool ambiguous = false;
      int moves = optimal_moves_from_front(fronts.front(start), filter.initial_safety,
                                           filter.min_safety, ambiguous);
      if (ambiguous) {
        const SearchResult result = planner.plan(map, start, goal, exact);
        moves = result.found() ? result.moves : -1;
      }
      if (moves >= 0 && moves >= filter.min_moves && !visit({map_index, start, goal, moves})) return;
    }
  }
}

// The positions sample_cases keeps out of `total`, sorted: the same draws of its partial
// Fisher-Yates, with only the swapped positions stored (a map from position to its content).
std::vector<std::size_t> sampled_positions(std::size_t total, std::size_t count, std::uint64_t seed) {
  std::unordered_map<std::size_t, std::size_t> moved;
  const auto at = [&moved](std::size_t i) {
    const auto found = moved.find(i);
    return found == moved.end() ? i : found->second;
  };
  PortableRandom random(seed);
  std::vector<std::size_t> kept(count);
  for (std::size_t i = 0; i < count; ++i) {
    const std::size_t j = i + static_cast<std::size_t>(random.below(total - i));
    const std::size_t at_i = at(i), at_j = at(j);
    kept[i] = at_j;
    moved[j] = at_i;
    moved.erase(i);  // position i is never read again
  }
  std::sort(kept.begin(), kept.end());
  return kept;
}

}  // namespace

std::vector<Case> select_cases(const RiskMap& map, int map_index, const CaseFilter& filter) {
  validate_case_filter(filter);
  std::vector<Case> cases;
  for_each_case(map, map_index, filter, [&cases](const Case& c) {
    cases.push_back(c);
    return true;
  });
  return cases;
}

std::vector<Case> select_cases(const std::vector<RiskMap>& maps, const CaseFilter& filter,
                               int threads) {
  validate_case_filter(filter);
  std::vector<std::vector<Case>> per_map(maps.size());
  parallel_for(static_cast<int>(maps.size()), threads, [&](int item, int) {
    per_map[item] = select_cases(maps[item], item, filter);
  });
  std::size_t total = 0;
  for (const auto& cases : per_map) total += cases.size();
  std::vector<Case> all;
  all.reserve(total);
  for (const auto& cases : per_map) all.insert(all.end(), cases.begin(), cases.end());
  return all;
}

std::vector<Case> select_sampled_cases(const std::vector<RiskMap>& maps, const CaseFilter& filter,
                                       int threads, std::size_t count, std::uint64_t seed,
                                       std::size_t* qualifying, std::size_t budget_cases) {
  validate_case_filter(filter);
  // Pass 1: every map's cases, kept while all of them fit the budget; counted in any case.
  std::vector<std::vector<Case>> per_map(maps.size());
  std::vector<std::size_t> counts(maps.size(), 0);
  std::atomic<std::size_t> kept{0};
  std::atomic<bool> over_budget{false};
  parallel_for(static_cast<int>(maps.size()), threads, [&](int item, int) {
    std::vector<Case>& cases = per_map[item];
    for_each_case(maps[item], item, filter, [&](const Case& c) {
      ++counts[item];
      if (!over_budget.load(std::memory_order_relaxed)) {
        if (kept.fetch_add(1, std::memory_order_relaxed) < budget_cases) {
          cases.push_back(c);
        } else {
          over_budget = true;
        }
      }
      return true;
    });
    if (over_budget) std::vector<Case>().swap(cases);  // pass 2 keeps what it needs
  });
  std::size_t total = 0;
  for (std::size_t n : counts) total += n;
  if (qualifying != nullptr) *qualifying = total;
  if (!over_budget) {
    std::vector<Case> all;
    all.reserve(total);
    for (const auto& cases : per_map) all.insert(all.end(), cases.begin(), cases.end());
    if (count > 0) sample_cases(all, count, seed);
    return all;
  }
  if (count == 0 || count >= total) return select_cases(maps, filter, threads);  // all are wanted
  // Pass 2: each map keeps the cases at the sampled positions that fall inside its range.
  const std::vector<std::size_t> positions = sampled_positions(total, count, seed);
  std::vector<std::size_t> first_position(maps.size() + 1, 0);
  for (std::size_t m = 0; m < maps.size(); ++m) first_position[m + 1] = first_position[m] + counts[m];
  parallel_for(static_cast<int>(maps.size()), threads, [&](int item, int) {
    auto next = std::lower_bound(positions.begin(), positions.end(), first_position[item]);
    const auto end = std::lower_bound(next, positions.end(), first_position[item + 1]);
    if (next == end) return;
    std::size_t position = first_position[item];
    std::vector<Case>& cases = per_map[item];
    for_each_case(maps[item], item, filter, [&](const Case& c) {
      if (position++ == *next) {
        cases.push_back(c);
        if (++next == end) return false;
      }
      return true;
    });
  });
  std::vector<Case> sample;
  sample.reserve(count);
  for (const auto& cases : per_map) sample.insert(sample.end(), cases.begin(), cases.end());
  return sample;
}

void sample_cases(std::vector<Case>& cases, std::size_t count, std::uint64_t seed) {
  if (count >= cases.size()) return;
  // Partial Fisher-Yates on the positions, then the chosen positions sorted back into order.
  std::vector<std::size_t> position(cases.size());
  for (std::size_t i = 0; i < position.size(); ++i) position[i] = i;
  PortableRandom random(seed);
  for (std::size_t i = 0; i < count; ++i) {
    const std::size_t j = i + static_cast<std::size_t>(random.below(position.size() - i));
    std::swap(position[i], position[j]);
  }
  position.resize(count);
  std::sort(position.begin(), position.end());
  std::vector<Case> sample;
  sample.reserve(count);
  for (std::size_t p : position) sample.push_back(cases[p]);
  cases.swap(sample);
}

int resolve_threads(int threads, int count) {
  if (threads <= 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  return std::max(1, std::min(threads, count));
}

void start_threads(std::vector<std::thread>& pool, int workers, const std::function<void(int worker)>& body,
                   const std::function<void()>& stop) {
  const std::size_t started = pool.size();
  pool.reserve(started + static_cast<std::size_t>(std::max(0, workers)));
  for (int worker = 0; worker < workers; ++worker) {
    try {
      pool.emplace_back(body, worker);
    } catch (const std::system_error& error) {
      stop();
      for (std::size_t t = started; t < pool.size(); ++t) pool[t].join();
      pool.resize(started);
      throw InputError("the system started " + std::to_string(worker) + " of " +
                       std::to_string(workers) + " threads (" + error.what() +
                       "); ask for fewer with --threads");
    }
  }
}

void parallel_for(int count, int threads, const std::function<void(int item, int worker)>& body) {
  if (count <= 0) return;
  const int workers = resolve_threads(threads, count);
  if (workers == 1) {
    for (int item = 0; item < count; ++item) body(item, 0);
    return;
  }
  std::atomic<int> next{0};
  std::atomic<bool> failed{false};
  std::exception_ptr first_error;
  std::mutex error_mutex;
  std::vector<std::thread> pool;
  start_threads(
      pool, workers,
      [&](int worker) {
        for (int item = next++; item < count && !failed; item = next++) {
          try {
            body(item, worker);
          } catch (...) {
            std::lock_guard<std::mutex> lock(error_mutex);
            if (!first_error) first_error = std::current_exception();
            failed = true;
          }
        }
      },
      [&] { failed = true; });
  for (auto& thread : pool) thread.join();
  if (first_error) std::rethrow_exception(first_error);
}

}  // namespace riskstar
