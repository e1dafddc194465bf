// Shared option handling for plan and solve.
#include "tools/cli_options.h"

#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <limits>

#include "engine/errors.h"
#include "kernels/learned_heuristic.h"

namespace riskstar {

void add_search_flags(CLI::App* command, SearchFlags& flags, bool per_query_safety) {
  command->add_option("--heuristic", flags.heuristic, "zero, manhattan, bfs or learned (needs --weights)")
      ->capture_default_str();
  command->add_option("--weights", flags.weights, "learned heuristic: exported model (.safetensors)");
  command->add_option("--device", flags.device, "learned heuristic: cpu, cuda or auto")->capture_default_str();
  add_precision_flag(command, flags.precision);
  command->add_flag("--prove", flags.prove,
                    "learned heuristic: prove the path optimal with a bounded bfs + pruning search, or find it");
  add_learned_table_flags(command, flags.learned_table);
  command->add_flag("--prune", flags.prune, "resource pruning: drop labels that cannot reach the goal safely");
  command->add_flag("--paper-mode", flags.paper_mode, "the seed implementation's rules (3-decimal safety, FIFO ties)");
  add_grid_order_flag(command, flags.grid_order);
  command->add_option("--label-budget", flags.label_budget, "give up after this many labels (0: no limit)")
      ->capture_default_str()
      ->check(non_negative_integer("--label-budget", std::numeric_limits<std::int64_t>::max()));
  if (!per_query_safety) {
    command->add_option("--min-safety", flags.min_safety, "minimal safety eps in (0, 1]")->required();
    command->add_option("--initial-safety", flags.initial_safety, "safety sigma0 at the start")
        ->capture_default_str();
  }
}

CLI::Option* add_threads_option(CLI::App* command, int& threads, const std::string& description) {
  return command->add_option("--threads", threads, description)
      ->capture_default_str()
      ->check(CLI::Range(0, kMaxThreads));
}

std::function<std::string(const std::string&)> finite_number(const std::string& option,
                                                             bool non_negative) {
  return [option, non_negative](const std::string& text) -> std::string {
    char* end = nullptr;
    const double value = std::strtod(text.c_str(), &end);
    // The options it checks are float32: 1e39 would become inf.
    if (end == text.c_str() || *end != '\0' || !(std::abs(value) <= std::numeric_limits<float>::max()))
      return option + " " + text + " must be a finite number (float32: |x| < 3.4e38)";
    if (non_negative && value < 0.0) return option + " " + text + " must be >= 0";
    return {};
  };
}

std::function<std::string(const std::string&)> non_negative_integer(const std::string& option,
                                                                    unsigned long long largest) {
  return [option, largest](const std::string& text) -> std::string {
    const bool digits = !text.empty() && text.find_first_not_of("0123456789") == std::string::npos;
    if (!digits) return option + " " + text + " must be a whole number >= 0";
    errno = 0;
    const unsigned long long value = std::strtoull(text.c_str(), nullptr, 10);
    if (errno == ERANGE || value > largest) {
      const std::string limit = largest == ~0ull ? "2^64 - 1" : std::to_string(largest);
      return option + " " + text + " is past " + limit + ", the most it takes";
    }
    return {};
  };
}

CLI::Option* add_batch_option(CLI::App* command, int& batch, const std::string& description) {
  return command->add_option("--batch", batch, description)
      ->capture_default_str()
      ->check(CLI::Range(1, std::numeric_limits<int>::max()));
}

void add_grid_order_flag(CLI::App* command, bool& grid_order) {
  command->add_flag("--grid-order", grid_order,
                    "push the children of an expansion in the grid's order instead of best first among "
                    "equal f (same answers; the order before session 5, for comparisons)");
}

void add_precision_flag(CLI::App* command, std::string& precision) {
  command->add_option("--precision", precision,
                      "learned heuristic on CUDA: float32 (the CPU's tables) or bf16 (faster, tables "
                      "within bf16 rounding)")
      ->capture_default_str();
}

void LearnedTableFlags::apply_to(LearnedHeuristic& model) const {
  if (offset) model.set_table_offset(*offset);
  if (floor) model.set_table_floor(parse_table_floor(*floor, "--learned-floor"));
}

void add_learned_table_flags(CLI::App* command, LearnedTableFlags& flags) {
  command->add_option("--learned-floor", flags.floor,
                      "learned heuristic: none, or bfs to raise each value to the cell's hop distance to "
                      "the goal (never an overestimate; default: the model's table_floor)")
      ->check([](const std::string& text) -> std::string {
        if (text == "none" || text == "bfs") return {};
        return "--learned-floor " + text + " must be none or bfs";
      });
  command->add_option("--learned-offset", flags.offset,
                      "learned heuristic: moves subtracted from the outputs before rounding "
                      "(default: the model's table_offset, see its model card)")
      ->check([](const std::string& text) -> std::string {
        // CLI::Range lets NaN through (every comparison with it is false).
        char* end = nullptr;
        const double value = std::strtod(text.c_str(), &end);
        if (end == text.c_str() || *end != '\0' || !(std::abs(value) <= 8.0))
          return "--learned-offset " + text + " must be a number of moves in [-8, 8]";
        return {};
      });
}

void add_case_filter_flags(CLI::App* command, CaseFilter& filter) {
  command->add_option("--max-endpoint-risk", filter.max_endpoint_risk, "Start and goal risk at most this")
      ->capture_default_str();
  command->add_option("--min-manhattan", filter.min_manhattan, "Start-goal Manhattan distance at least this")
      ->capture_default_str();
  command->add_option("--min-moves", filter.min_moves,
                      "Optimal path of at least this many moves (the seed: more than 16)")
      ->capture_default_str();
}

SearchOptions search_options(const SearchFlags& flags) {
  SearchOptions options;
  if (uses_learned(flags)) {
    if (flags.weights.empty()) {
      throw InputError("--heuristic learned needs --weights FILE.safetensors (see weights/ for shipped models)");
    }
    if (flags.paper_mode) {
      throw InputError("--paper-mode reruns the seed's Manhattan baseline; drop it for --heuristic learned");
    }
    parse_inference_precision(flags.precision);  // a bad name fails here, before any map is read
    options.heuristic = HeuristicKind::table;
  } else {
    // First: a mistyped name is the thing to fix, not the learned-only options given with it.
    options.heuristic = parse_heuristic(flags.heuristic, "learned (with --weights)");
    if (!flags.weights.empty()) {
      throw InputError("--weights is only used with --heuristic learned");
    }
    if (flags.prove) throw InputError("--prove checks a learned heuristic's path; add --heuristic learned");
    if (flags.learned_table.offset) throw InputError("--learned-offset is only used with --heuristic learned");
    if (flags.learned_table.floor) throw InputError("--learned-floor is only used with --heuristic learned");
    if (flags.precision != "float32")
      throw InputError("--precision is only used with --heuristic learned");
    if (flags.device != "auto")
      throw InputError("--device is only used with --heuristic learned (the search runs on the CPU)");
  }
  options.min_safety = flags.min_safety;
  options.initial_safety = flags.initial_safety;
  options.prune = flags.prune;
  options.paper_mode = flags.paper_mode;
  options.rank_children = !flags.grid_order;
  options.label_budget = flags.label_budget;
  return options;
}

bool parse_long(const std::string& text, long& value) {
  char* end = nullptr;
  value = std::strtol(text.c_str(), &end, 10);  // out of range: LONG_MIN or LONG_MAX, which callers refuse
  // The end of the text, not the first NUL: a byte 0 inside a field is not the end of a number.
  return !text.empty() && end == text.c_str() + text.size();
}

int parse_cell(const std::string& text, const RiskMap& map, const std::string& what,
               const std::string& map_path) {
  const auto comma = text.find(',');
  auto fail = [&]() -> int {
    throw InputError(what + " '" + text + "' is not X,Y; give two integers such as --" + what + " 0,3");
  };
  if (comma == std::string::npos) return fail();
  // Spaces around either number are dropped, as solve's CSV fields drop them: ' 3 , 4' is 3,4.
  const auto trimmed = [](std::string part) {
    part.erase(0, part.find_first_not_of(' '));
    part.erase(part.find_last_not_of(' ') + 1);
    return part;
  };
  const std::string xs = trimmed(text.substr(0, comma));
  const std::string ys = trimmed(text.substr(comma + 1));
  long x = 0, y = 0;
  if (!parse_long(xs, x) || !parse_long(ys, y)) return fail();
  // A value past int would wrap in the cast (4294967296 onto 0): only an int-sized one can be on the grid.
  const bool int_sized = x == static_cast<int>(x) && y == static_cast<int>(y);
  if (!int_sized || !map.contains(static_cast<int>(x), static_cast<int>(y))) {
    throw InputError(map_path + ": " + what + " (" + xs + ", " + ys + ") is off the " + std::to_string(map.rows) + " x " +
                     std::to_string(map.cols) + " grid; use 0 <= X < " + std::to_string(map.rows) +
                     " and 0 <= Y < " + std::to_string(map.cols));
  }
  return map.index(static_cast<int>(x), static_cast<int>(y));
}

}  // namespace riskstar
