// Query selection per the seed code: which (start, goal) pairs of a map become test or training
// cases, each threshold a parameter, plus seeded sampling and a thread pool over maps.
#pragma once

#include <cstdint>
#include <functional>
#include <thread>
#include <vector>

#include "engine/risk_map.h"

namespace riskstar {

// The seed code's rules; a pair qualifies iff all hold.
struct CaseFilter {
  double min_safety = 0.9;        // eps of every case
  double initial_safety = 1.0;    // sigma0
  double max_endpoint_risk = 0.1;  // start and goal both have R <= this
  int min_manhattan = 10;         // |dx| + |dy| between start and goal >= this
  int min_moves = 17;             // the exact optimal path has >= this many moves (seed: > 16)
};

// Throws InputError for a threshold outside its range (eps in (0, 1], sigma0 in [0, 1], ...).
void validate_case_filter(const CaseFilter& filter);

struct Case {
  int map = 0;     // index into the list of maps the cases were drawn from
  int start = 0;   // flat cell index
  int goal = 0;
  int optimal_moves = 0;  // the exact answer (feasible by construction)
};

// Every ordered pair of `map` that passes `filter`, ordered by goal, then start; each carries
// `map_index`. Feasibility and optimal moves come from one backward Pareto search per goal
// (GoalFronts), so a 16 x 16 map costs at most 256 searches instead of 65,280; the rare pair
// whose best safety lies within 1e-9 of eps is settled by the exact planner instead.
std::vector<Case> select_cases(const RiskMap& map, int map_index, const CaseFilter& filter);

// The same over several maps, `threads` at a time (<= 0: one per hardware thread); map i of
// `maps` gets map index i. The result is in map order whatever the thread count.
std::vector<Case> select_cases(const std::vector<RiskMap>& maps, const CaseFilter& filter,
                               int threads);

// Keeps a seeded uniform sample of `count` cases (all when count >= size), in their original
// order. The same seed and input give the same sample on every platform.
void sample_cases(std::vector<Case>& cases, std::size_t count, std::uint64_t seed);

// select_cases then sample_cases (count 0: every case), with the same result, in bounded memory:
// the full list is kept only while it holds at most `budget_cases` cases (16 bytes each). Past
// that the maps are searched twice, once to count their cases and once to keep the sampled ones,
// so sampling a 128 x 128 map (up to 268 million pairs) needs memory for the sample only (every
// case, where all are asked for, still takes 16 bytes each). *qualifying gets the number of cases
// before sampling.
std::vector<Case> select_sampled_cases(const std::vector<RiskMap>& maps, const CaseFilter& filter,
                                       int threads, std::size_t count, std::uint64_t seed,
                                       std::size_t* qualifying,
                                       std::size_t budget_cases = std::size_t{1} << 26);

// Runs body(item, worker) for item = 0..count-1 on `threads` std::threads (<= 0: hardware
// threads, capped at count), items handed out in order; worker is in [0, threads). The first
// exception thrown by a body is rethrown after all threads stop.
void parallel_for(int count, int threads, const std::function<void(int item, int worker)>& body);

// The worker count parallel_for will use for `threads` and `count`.
int resolve_threads(int threads, int count);

// Appends `workers` threads running body(worker) to `pool`. When the system refuses one (too
// many asked for), it calls stop() so that the running ones finish early, joins them and throws
// InputError saying how many started.
void start_threads(std::vector<std::thread>& pool, int workers, const std::function<void(int worker)>& body,
                   const std::function<void()>& stop);

}  // namespace riskstar
