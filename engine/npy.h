// Reading and writing NumPy .npy arrays (format versions 1-3), the project's exchange format.
#pragma once

#include <cstdint>
#include <functional>
#include <istream>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace riskstar {

// An array read from .npy, converted to float64, always in C (row-major) order.
struct NpyArray {
  std::vector<std::size_t> shape;
  std::vector<double> values;
  std::string descr;  // the stored dtype as the header names it: "<f8", "<i4", "|b1"
};

// Called with the header's shape and dtype (values still empty) before any of the payload is
// read: throws InputError to refuse the array by its header alone (a map stack past its cap).
using NpyHeaderCheck = std::function<void(const NpyArray& header)>;

// Where given, receives the values in C order, `count` of them from element `first` on, in
// order and without gaps, and NpyArray::values stays empty. A C-order array is then read and
// converted a chunk at a time (memory: one chunk, not the array); a Fortran-order one is
// reordered whole first and passed in one call.
using NpyChunkSink = std::function<void(std::size_t first, const double* values, std::size_t count)>;

// Reads a float (<f4, <f8), integer (<i4, <i8, <u4, <u8, |i1, |u1) or bool (|b1) array in either C
// or Fortran order, format version 1.0, 2.0 or 3.0 (what numpy reads). The header must be what
// numpy itself accepts: a dict literal with exactly the keys descr, fortran_order (True or False)
// and shape (a tuple of non-negative integers), each once. Throws InputError naming `path` for a
// bad magic, version, header, dtype or a truncated payload. A regular file of more than
// `max_bytes`, or a header whose array needs more, is refused before the payload is read, and so
// is a header that `check` refuses; of a device or pipe only the header's array is read.
NpyArray read_npy(const std::string& path, std::uintmax_t max_bytes = std::uintmax_t{1} << 34,
                  const NpyHeaderCheck& check = {}, const NpyChunkSink& sink = {});

// The same from a stream already open at the array's first byte, which messages call `path`;
// `size` is its length where known (a regular file, bytes in memory), checked against max_bytes.
NpyArray read_npy(std::istream& in, const std::string& path, std::optional<std::uintmax_t> size,
                  std::uintmax_t max_bytes, const NpyHeaderCheck& check = {},
                  const NpyChunkSink& sink = {});

// Whether `bytes` begin as a .npy file does ("\x93NUMPY").
bool starts_as_npy(std::string_view bytes);

// The .npy v1.0 header (magic, length, dict padded to 64 bytes as numpy writes it) of a C-order
// array with dtype `descr` ("<f4", "<i4") and `shape`: for writers that stream the payload.
std::string npy_header(const std::string& descr, const std::vector<std::size_t>& shape);

// Writers for the arrays the project exports (little-endian, C order, format version 1.0).
// `shown_as`, where given, is the name messages give the file instead of `path`: a file written
// under a temporary name and renamed later is the one the user asked for, not the temporary.
void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const float* data,
               const std::string& shown_as = "");
void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const std::int32_t* data,
               const std::string& shown_as = "");

}  // namespace riskstar
