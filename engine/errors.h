// One exception type for bad user input: its message names the file, the position and the fix.
#pragma once

#include <stdexcept>
#include <string>

namespace riskstar {

// Thrown for malformed files, out-of-range values and impossible queries. The command line prints
// what() on one line and exits with status 2; nothing else is caught.
class InputError : public std::runtime_error {
 public:
  explicit InputError(const std::string& message) : std::runtime_error(message) {}
};

}  // namespace riskstar
