// `riskstar eval` as a library: one seeded sample of cases, every heuristic run on it, and the
// paper's table (DESIGN.md section 7) plus what the paper lacks (optimal rate, both win rates).
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "engine/batch_solve.h"
#include "engine/cases.h"
#include "engine/dataset.h"
#include "engine/search.h"
#include "engine/targets.h"

namespace riskstar {

// A heuristic as eval runs it: a built-in kind of the planner, or per-case tables from a
// TableProvider (engine/batch_solve.h), the interface the learned heuristic implements too.
struct HeuristicSpec {
  std::string name;
  HeuristicKind kind = HeuristicKind::manhattan;
  bool prune = false;
  // kind == table: makes one provider per worker thread (a provider may keep scratch space and is
  // called by one thread at a time).
  std::function<TableProvider()> make_provider;
  // Queries per provider call. Each case is charged its batch's provider time divided by the
  // batch size, so 1 times every table on its own (oracle, paper-expert); a GPU model wants more.
  int batch_size = 1;
};

struct EvalOptions {
  CaseFilter filter;            // min_safety is eps of every case
  std::size_t max_cases = 0;    // 0: every qualifying case; else a seeded sample
  std::uint64_t seed = 0;
  bool paper_mode = false;      // run every heuristic with the seed's rules
  bool grid_order = false;      // children in the grid's order (SearchOptions::rank_children off)
  int threads = 1;              // workers over cases (1 keeps timings clean)
  float expert_path_value = 0.0f;  // paper-expert: value of the optimal path's cells
  bool progress = false;
};

// Maps a heuristic name to its spec: zero, manhattan, bfs, bfs+prune, paper-expert, oracle,
// oracle+prune.
// Other names (e.g. "learned") are resolved by `extra` when given (it returns false for names it
// does not know). Throws InputError naming the unknown heuristic and the valid ones.
using HeuristicResolver = std::function<bool(const std::string& name, HeuristicSpec& spec)>;
HeuristicSpec resolve_heuristic(const std::string& name, const EvalOptions& options,
                                const HeuristicResolver& extra = {});

// Splits "a,b,c" (spaces ignored); throws InputError for an empty list or a repeated name.
std::vector<std::string> parse_heuristic_list(const std::string& list);

struct HeuristicRow {
  std::string heuristic;
  bool paper_mode = false;
  std::size_t cases = 0;
  std::size_t no_path = 0;        // cases where the heuristic returned no path
  double mean_expanded = 0.0;
  double mean_generated = 0.0;
  double mean_heuristic_us = 0.0;  // tables (paper-expert, oracle, learned) included
  double mean_search_us = 0.0;
  double mean_time_us = 0.0;       // heuristic + search per path
  double mean_moves = 0.0;         // over the paths found
  double optimal_rate = 0.0;       // paths with the exact optimal moves, over all cases
  // Against manhattan in the same run and mode; NaN for manhattan itself.
  double win_rate_time = 0.0;      // the paper's text: less time and a path no longer
  double win_rate_expanded = 0.0;  // the seed code: path no longer and fewer expansions
  double mean_seed_length = 0.0;   // moves - 1: the seed's len(actionList)
  std::size_t constraint_breaks = 0;  // found paths whose exact safety is below eps
};

struct EvalReport {
  std::string maps;
  std::string split;
  double min_safety = 0.0;
  std::size_t qualifying_cases = 0;
  std::size_t cases = 0;
  double mean_optimal_moves = 0.0;
  std::vector<HeuristicRow> rows;
};

// Runs every heuristic of `names` on the cases of `set`. Each case is answered exactly first
// (ASD A* with bfs and pruning); manhattan runs too when not listed, as the win-rate baseline.
// Searches run case by case, all heuristics interleaved, so load changes hit them alike; tables
// are made per chunk of cases (at least 256, at least one batch) just before its searches.
EvalReport evaluate(const MapSet& set, const std::vector<std::string>& names,
                    const EvalOptions& options, const HeuristicResolver& extra = {});

// The Markdown table: one header and one row per heuristic.
std::string format_markdown(const EvalReport& report);
// The --json list: objects with heuristic, paper_mode, cases, mean_expanded, mean_heuristic_us,
// mean_search_us, mean_moves, optimal_rate, win_rate_time, win_rate_expanded (null for
// manhattan), plus no_path, mean_time_us, and in paper mode mean_seed_length, constraint_breaks.
std::string format_json(const EvalReport& report);
// The --csv table: a header, then one row per heuristic with the JSON keys as columns (and the
// paper-mode ones empty outside paper mode; NaN rates empty), strings quoted where RFC 4180 asks.
std::string format_csv(const EvalReport& report);

}  // namespace riskstar
