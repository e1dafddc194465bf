// Options shared by the planning subcommands (plan, solve): parsing cells and search flags.
#pragma once

#include <functional>
#include <optional>
#include <string>

#include <CLI/CLI.hpp>

#include "engine/cases.h"
#include "engine/risk_map.h"
#include "engine/search.h"

namespace riskstar {

class LearnedHeuristic;

// --learned-offset and --learned-floor: how a learned model's outputs become the search's table,
// overriding the model's own table_offset and table_floor (see its model card).
struct LearnedTableFlags {
  std::optional<float> offset;
  std::optional<std::string> floor;  // none or bfs
  bool given() const { return offset || floor; }
  // Sets what was given on `model`; InputError for a floor other than none or bfs.
  void apply_to(LearnedHeuristic& model) const;
};

// What the user asked for on the command line, before it is checked against a map.
struct SearchFlags {
  std::string heuristic = "manhattan";  // zero, manhattan, bfs or learned
  std::string weights;                  // learned: the exported model (.safetensors)
  std::string device = "auto";          // learned: cpu, cuda or auto
  std::string precision = "float32";    // learned: float32 or bf16 (CUDA only)
  bool prove = false;                   // learned: prove the path optimal (or find the optimal one)
  LearnedTableFlags learned_table;       // learned: overrides the model's table_offset, table_floor
  double min_safety = 0.9;
  double initial_safety = 1.0;
  bool prune = false;
  bool paper_mode = false;
  bool grid_order = false;
  std::int64_t label_budget = 0;
};

// Adds --heuristic, --prune, --paper-mode, --label-budget (and --min-safety/--initial-safety when
// `per_query_safety` is false, i.e. for `plan`).
void add_search_flags(CLI::App* command, SearchFlags& flags, bool per_query_safety);

// Adds the seed's case-filter thresholds (--max-endpoint-risk, --min-manhattan, --min-moves),
// shared by dataset and eval.
void add_case_filter_flags(CLI::App* command, CaseFilter& filter);

// Builds SearchOptions; throws InputError for an unknown heuristic, for --weights without
// --heuristic learned and for learned without --weights.
SearchOptions search_options(const SearchFlags& flags);

inline bool uses_learned(const SearchFlags& flags) { return flags.heuristic == "learned"; }

// Adds --learned-offset (moves subtracted from the model's outputs before rounding; the model's
// table_offset when absent) and --learned-floor (none or bfs; the model's table_floor when
// absent), shared by plan, solve and eval.
void add_learned_table_flags(CLI::App* command, LearnedTableFlags& flags);

// Adds --threads (0: all cores; at most kMaxThreads, so a typo cannot ask the system for more
// threads than it starts), shared by every command that runs a pool.
constexpr int kMaxThreads = 1024;
CLI::Option* add_threads_option(CLI::App* command, int& threads, const std::string& description);

// A CLI11 check that the value is a finite float32 number, >= 0 where `non_negative` (CLI11's own
// checks let NaN and inf through, and 1e39 would become inf in a float).
std::function<std::string(const std::string&)> finite_number(const std::string& option,
                                                             bool non_negative = false);

// A CLI11 check for unsigned options (counts and seeds): CLI11 wraps "-1" to 2^64 - 1, which
// would run every case or a seed nobody typed, so a sign or anything but base-10 digits is refused,
// and so is a value past `largest` (CLI11 saturated 10^20 into a signed option without a word).
std::function<std::string(const std::string&)> non_negative_integer(
    const std::string& option, unsigned long long largest = ~0ull);

// Adds --batch (queries per inference call, at least 1), shared by solve and eval.
CLI::Option* add_batch_option(CLI::App* command, int& batch, const std::string& description);

// Adds --grid-order (children pushed in the grid's order instead of ranked; for comparisons).
void add_grid_order_flag(CLI::App* command, bool& grid_order);

// Adds --precision (float32 or bf16, the CUDA kernels' arithmetic), shared by plan, solve and eval.
void add_precision_flag(CLI::App* command, std::string& precision);

// A whole-string base-10 integer into `value`; false for empty text or trailing characters. Past
// the range of long it saturates (strtol), so a range check on the result catches overflow too.
bool parse_long(const std::string& text, long& value);

// Parses "X,Y" into a flat cell index of `map` (read from `map_path`); throws InputError naming
// the map file, `what` and the fix.
int parse_cell(const std::string& text, const RiskMap& map, const std::string& what,
               const std::string& map_path);

}  // namespace riskstar
