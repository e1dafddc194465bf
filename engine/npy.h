// Reading and writing NumPy .npy arrays (format versions 1-3), the project's exchange format.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace riskstar {

// An array read from .npy, converted to float64, always in C (row-major) order.
struct NpyArray {
  std::vector<std::size_t> shape;
  std::vector<double> values;
  std::string descr;  // the stored dtype as the header names it: "<f8", "<i4", "|b1"
};

// Reads a float (<f4, <f8), integer (<i4, <i8, <u4, <u8, |i1, |u1) or bool (|b1) array in either C
// or Fortran order. The header must be what numpy itself accepts: a dict literal with exactly the
// keys descr, fortran_order (True or False) and shape (a tuple of non-negative integers), each once.
// Throws InputError naming `path` for a bad magic, header, dtype or a truncated payload.
// A file of more than `max_bytes` (a device or pipe: more than it is read) is refused.
NpyArray read_npy(const std::string& path, std::uintmax_t max_bytes = std::uintmax_t{1} << 34);

// The .npy v1.0 header (magic, length, dict padded to 64 bytes as numpy writes it) of a C-order
// array with dtype `descr` ("<f4", "<i4") and `shape`: for writers that stream the payload.
std::string npy_header(const std::string& descr, const std::vector<std::size_t>& shape);

// Writers for the arrays the project exports (little-endian, C order, format version 1.0).
void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const float* data);
void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const std::int32_t* data);

}  // namespace riskstar
