// ASD A*: A* over labels (cell, moves, safety) with Pareto dominance, for the shortest path whose
// safety sigma0 * S(v1) * ... * S(vk) stays >= eps (DESIGN.md section 2).
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "engine/risk_map.h"

namespace riskstar {

enum class HeuristicKind {
  zero,       // h = 0
  manhattan,  // |dx| + |dy| (the paper's baseline; consistent)
  bfs,        // hop distance to the goal over passable cells (consistent; unreachable cells pruned)
  table,      // a caller-supplied per-cell table (learned, oracle, expert): consistency not assumed
};

// Parses "zero", "manhattan", "bfs"; throws InputError otherwise, listing them and then
// `also_accepted`, the names the caller takes besides (plan's "learned").
HeuristicKind parse_heuristic(const std::string& name, const std::string& also_accepted = "");
const char* heuristic_name(HeuristicKind kind);

struct SearchOptions {
  double min_safety = 0.9;      // eps, in (0, 1]
  double initial_safety = 1.0;  // sigma0: safety of the agent standing on the start
  HeuristicKind heuristic = HeuristicKind::manhattan;
  bool prune = false;       // resource pruning: drop labels that cannot reach the goal with >= eps
  bool paper_mode = false;  // the seed implementation's rules (see DESIGN.md section 2)
  // Labels the search may generate before giving up with SearchStatus::budget_exceeded (0: none).
  std::int64_t label_budget = 0;
  // Among labels of equal f, pop the newest first (LIFO: deepest first, the default) or the oldest
  // (FIFO: the order of the paper's worked example and of the seed code).
  bool fifo_ties = false;
  // Labels with f >= f_limit are never generated (exact mode): used to prove a known path of
  // f_limit moves optimal, since any shorter path keeps f < f_limit with an admissible h.
  int f_limit = std::numeric_limits<int>::max();
  // Record how often each cell was expanded (for the SVG); costs a little time.
  bool record_expansions = false;
  // Children of one expansion that tie in f pop best first: lower real table value (the fraction a
  // learned table's rounding drops, floored with floor_with_bfs), then the larger safety slack
  // (safety * reach with pruning, else safety). Only the order among equal f changes, so every
  // exact mode stays exact; false keeps the grid's order (up, right, left, down).
  bool rank_children = true;
};

// A per-cell heuristic table for HeuristicKind::table. Values are moves-to-goal estimates; a value
// >= unreachable (or +inf, or NaN) marks the cell as unable to reach the goal (its labels are
// dropped). Real values become integer f by rounding to nearest (DESIGN.md section 5); a table that
// is admissible in reals should set round_up so that admissibility survives.
struct HeuristicTable {
  std::vector<float> values;  // (rows * cols)
  float unreachable = std::numeric_limits<float>::infinity();
  bool round_up = false;
  bool consistent = false;  // true only if the caller proves it: enables the O(1) dominance test
  // Raise every rounded value to the cell's hop distance to the goal (HeuristicKind::bfs), and mark
  // cells that obstacles cut off from the goal unreachable. The hop distance never exceeds the true
  // moves-to-goal, so the floor removes underestimates and never adds an overestimate.
  bool floor_with_bfs = false;
};

enum class SearchStatus { found, no_path, budget_exceeded };
const char* status_name(SearchStatus status);

struct SearchResult {
  SearchStatus status = SearchStatus::no_path;
  int moves = -1;             // path length in moves (found only)
  double safety = 0.0;        // sigma0 * product of S over the path (found only)
  std::vector<int> path;      // flat cell indices, start first, goal last (found only)
  std::int64_t expanded = 0;  // labels popped and expanded; the goal pop is not counted
  std::int64_t generated = 0; // labels pushed (the start label included)
  double heuristic_us = 0.0;  // building h (and the pruning table)
  double search_us = 0.0;     // the search itself
  std::vector<int> expansions_per_cell;  // filled only with record_expansions
  bool found() const { return status == SearchStatus::found; }
};

// Throws InputError when start or goal is off the grid or on a building, or when eps is outside
// (0, 1] or sigma0 outside [0, 1]. `source` names the map in the message.
void validate_query(const RiskMap& map, int start, int goal, const SearchOptions& options,
                    const std::string& source);

// A reusable planner: keeps its label pool and buffers between queries (one per thread).
class Planner {
 public:
  Planner();
  ~Planner();
  Planner(const Planner&) = delete;
  Planner& operator=(const Planner&) = delete;
  Planner(Planner&&) noexcept;
  Planner& operator=(Planner&&) noexcept;

  // Plans with options.heuristic (zero, manhattan or bfs). The query must be valid (see
  // validate_query); the planner does not re-check it on the hot path.
  SearchResult plan(const RiskMap& map, int start, int goal, const SearchOptions& options);

  // Plans with a caller's table (options.heuristic is ignored).
  SearchResult plan(const RiskMap& map, int start, int goal, const SearchOptions& options,
                    const HeuristicTable& table);

  // The goal's share of a table search, done ahead: the pruning pass (options.prune) and the hop
  // floor (floor_with_bfs). The next plan(map, start, goal, options, table) with this map object,
  // goal, prune and min_safety uses them instead of recomputing; any other plan call drops them.
  // A single query runs this while the GPU infers its table, so the CPU work hides behind the
  // forward pass. The map must not change in between. Its time is the caller's to count: that
  // plan's heuristic_us leaves it out.
  void prepare_goal(const RiskMap& map, int goal, const SearchOptions& options, bool floor_with_bfs);

 private:
  struct Impl;
  Impl* impl_;
};

// The --prove step: `candidate` came from a search that may not be optimal (a learned table). A
// second search with bfs + pruning that drops every label with f >= candidate.moves either proves
// that no shorter feasible path exists or finds the optimal one. Without a candidate path it runs
// unbounded, so a wrong "no path" is corrected too.
struct ProvenResult {
  SearchResult result;          // the candidate, or the shorter path the proof found
  bool candidate_optimal = false;
  std::int64_t proof_expanded = 0;
  double proof_us = 0.0;        // heuristic + search time of the proof
};
ProvenResult prove_optimal(Planner& planner, const RiskMap& map, int start, int goal, const SearchOptions& options,
                           const SearchResult& candidate);

// Safety of a path recomputed from the map (sigma0 times S of every cell after the first).
double path_safety(const RiskMap& map, const std::vector<int>& path, double initial_safety);

// True if `path` is 4-connected, passable, from start to goal; `why` gets the first defect.
bool path_is_valid(const RiskMap& map, const std::vector<int>& path, int start, int goal,
                   std::string* why = nullptr);

}  // namespace riskstar
