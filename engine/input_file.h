// Opening a file named on the command line, with the InputError the user needs when it fails.
#pragma once

#include <filesystem>
#include <fstream>
#include <string>
#include <system_error>

#include "engine/errors.h"

namespace riskstar {

// `path` opened for reading, or InputError: `cannot_open` (which names the path and the fix) when
// it does not open, and its own message when it names a folder, which on Linux opens and then
// fails on the first read (or reports a size no buffer can take).
inline std::ifstream open_input_file(const std::string& path, const std::string& cannot_open,
                                     std::ios::openmode mode = std::ios::in) {
  std::error_code error;
  if (std::filesystem::is_directory(path, error)) {
    throw InputError(path + ": is a folder, not a file; name a file inside it");
  }
  std::ifstream in(path, mode);
  if (!in) throw InputError(cannot_open);
  return in;
}

}  // namespace riskstar
