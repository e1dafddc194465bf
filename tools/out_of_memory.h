// The line `riskstar` prints when a command runs out of memory: a hint that fits the command.
#pragma once

#include <string>

namespace riskstar {

// What to change for `command` (plan, solve, eval, ...; the top-level name) after std::bad_alloc:
// a search's labels have no cap unless --label-budget gives one, and eval and dataset
// hold every qualifying case unless --cases samples them.
inline std::string out_of_memory_message(const std::string& command) {
  std::string message = "riskstar: out of memory; ";
  if (command == "plan") {
    message += "the search's labels have no cap: give --label-budget N to stop after N labels, "
               "or a smaller map or a higher --min-safety";
  } else if (command == "solve") {
    // solve's thresholds come from the queries, and each of its --threads holds one search.
    message += "the searches' labels have no cap: give --label-budget N to stop each after N "
               "labels, fewer --threads, or smaller maps or higher min_safety values in the queries";
  } else if (command == "eval" || command == "dataset") {
    message += "give this command smaller or fewer maps (eval and dataset without --cases keep every "
               "qualifying start-goal pair, 16 bytes each: a 128 x 128 map has up to 268 million; "
               "--cases N samples them in bounded memory)";
  } else {
    message += "give this command smaller or fewer maps";
  }
  return message + "\n";
}

}  // namespace riskstar
