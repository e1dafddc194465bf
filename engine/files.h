// Files named on the command line: opening inputs and checking outputs, with the InputError the
// user needs when they fail.
#pragma once

#include <unistd.h>

#include <cstdint>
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

// The InputError for an input of `size` bytes (a number, or "at least N") past its `limit`.
inline InputError input_too_large(const std::string& path, const std::string& size, std::uintmax_t limit,
                                  const std::string& what) {
  return InputError(path + ": " + size + " bytes, more than the " + std::to_string(limit) +
                    " this input may hold (" + what + "); check the path");
}

// Bytes read at a time from an input.
inline constexpr std::size_t kInputChunkBytes = std::size_t{1} << 16;

// Appends the rest of `in` to `bytes`, or InputError once `bytes` passes `limit` (an endless
// /dev/zero once grew until memory ran out). For a device or pipe, reserve `limit` +
// kInputChunkBytes first: pages are taken only as bytes arrive, and growing never holds two copies.
inline void read_rest_of_input(std::istream& in, std::string& bytes, const std::string& path,
                               std::uintmax_t limit, const std::string& what) {
  char chunk[kInputChunkBytes];
  while (in.read(chunk, sizeof chunk) || in.gcount() > 0) {
    bytes.append(chunk, static_cast<std::size_t>(in.gcount()));
    if (bytes.size() > limit) throw input_too_large(path, "at least " + std::to_string(bytes.size()), limit, what);
  }
}

// The whole of `path` (opened as open_input_file does), or InputError when it holds more than
// `limit` bytes, `what` saying what the most is: a regular file is refused by its size before any
// read; a device or pipe (/dev/zero, an endless /dev/stdin) is read up to the limit and refused
// there.
inline std::string read_input_file(const std::string& path, const std::string& cannot_open,
                                   std::uintmax_t limit, const std::string& what) {
  std::ifstream in = open_input_file(path, cannot_open, std::ios::binary);
  std::error_code error;
  std::string bytes;
  if (std::filesystem::is_regular_file(path, error)) {
    const std::uintmax_t size = std::filesystem::file_size(path, error);
    if (!error && size > limit) throw input_too_large(path, std::to_string(size), limit, what);
    if (!error) bytes.reserve(static_cast<std::size_t>(size));
  } else {
    bytes.reserve(static_cast<std::size_t>(limit) + kInputChunkBytes);
  }
  read_rest_of_input(in, bytes, path, limit, what);
  return bytes;
}

// InputError when `text`, the bytes of the text input `path`, starts with a UTF-16 byte-order mark:
// Windows PowerShell's > and Out-File write UTF-16, whose every other byte, read as UTF-8, is a NUL.
// `how_to_save` names the ways to save it as UTF-8 that fit the file, in parentheses (by default
// those of a text file edited by hand).
inline void refuse_utf16_text(const std::string& text, const std::string& path,
                              const std::string& how_to_save =
                                  "(Out-File -Encoding utf8, or Notepad's Save As with Encoding UTF-8)") {
  if (text.starts_with("\xFF\xFE") || text.starts_with("\xFE\xFF")) {
    throw InputError(path + ": is UTF-16 text (it starts with a UTF-16 byte-order mark); save it as UTF-8 " +
                     how_to_save);
  }
}

// InputError unless `path` can be written: not a folder, in a folder that exists and takes new
// files, and writable where it already exists. Long commands (eval, wind) check their outputs
// before the work rather than after it.
inline void check_output_file(const std::string& path) {
  namespace fs = std::filesystem;
  std::error_code error;
  if (fs::is_directory(path, error)) throw InputError(path + ": is a folder; name the output file");
  const fs::path parent = fs::path(path).parent_path();
  const std::string folder = parent.empty() ? "." : parent.string();
  if (!fs::is_directory(folder, error)) {
    throw InputError(path + ": the folder " + folder + " does not exist; create it first");
  }
  if (fs::exists(path, error) ? ::access(path.c_str(), W_OK) != 0 : ::access(folder.c_str(), W_OK | X_OK) != 0) {
    throw InputError(path + ": cannot be written (permission denied); choose another path");
  }
}

// InputError unless `path` is a folder, or one that can be made (create_directories): the nearest
// part of it that exists must be a folder, writable where more has to be made inside it. Commands
// that create their output folder late (dataset, after the cases are drawn) check it first.
inline void check_output_folder(const std::string& path) {
  namespace fs = std::filesystem;
  std::error_code error;
  const fs::path wanted = fs::absolute(path, error).lexically_normal();
  for (fs::path at = wanted; !at.empty(); at = at.parent_path()) {
    if (!fs::exists(at, error)) {
      if (at == at.parent_path()) break;
      continue;
    }
    if (!fs::is_directory(at, error)) {
      throw InputError(path + ": " + (at == wanted ? std::string("is") : at.string() + " is") +
                       " a file, not a folder; the output is a folder, so choose another path");
    }
    if (at != wanted && ::access(at.c_str(), W_OK | X_OK) != 0) {
      throw InputError(path + ": the folder " + at.string() +
                       " cannot be written (permission denied); choose another path");
    }
    return;
  }
}

// InputError when `output` and `other` name one file (through links, "./" or ".."): writing the
// output would destroy `other` (an input the command reads, or another output). `other_role`
// says what it is: "the input", "the --csv output".
inline void check_not_same_file(const std::string& output, const std::string& other,
                                const std::string& other_role) {
  namespace fs = std::filesystem;
  if (output.empty() || other.empty()) return;
  std::error_code error;
  bool same = fs::equivalent(output, other, error);
  if (error) {  // one of them does not exist yet: compare where they would be
    std::error_code a, b;
    // absolute first: weakly_canonical leaves "s.npy" relative where nothing of it exists yet.
    const fs::path left = fs::weakly_canonical(fs::absolute(output), a).lexically_normal();
    const fs::path right = fs::weakly_canonical(fs::absolute(other), b).lexically_normal();
    same = !a && !b && left == right;
  }
  if (same) {
    throw InputError(output + ": is also " + other_role + " " + other +
                     "; writing there would overwrite it, so name another output");
  }
}

// Flushes and closes `out`, then InputError if any write to `path` failed: a full disk or a device
// that refuses writes shows only when the buffer is flushed, so the check before the close misses
// it for outputs smaller than the buffer.
inline void close_output_file(std::ofstream& out, const std::string& path) {
  out.close();
  if (!out) {
    throw InputError(path + ": write failed (disk full or a device that refuses writes); free "
                     "space or choose another path");
  }
}

}  // namespace riskstar
