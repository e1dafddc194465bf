// Reading and writing safetensors files (8-byte header length, JSON header, raw little-endian
// tensors): every tensor comes back as a float32 host array, whatever its stored dtype.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace riskstar {

// The stored element types this project reads. Anything else is rejected with a message.
enum class TensorDtype { f32, bf16 };

// "F32" or "BF16", the header's spelling.
const char* dtype_name(TensorDtype dtype);

// A tensor as the loaders hand it out: row-major float32 values, whatever the file stored.
struct HostTensor {
  std::vector<std::size_t> shape;
  std::vector<float> values;   // product(shape) values, C order
  TensorDtype stored_dtype = TensorDtype::f32;  // what the file held (BF16 is widened exactly)

  std::size_t elements() const;
};

// A whole file: the tensors by name and the string map of `__metadata__` (empty if absent).
struct SafetensorsFile {
  std::map<std::string, HostTensor> tensors;
  std::map<std::string, std::string> metadata;
};

// Reads `path`. Throws InputError naming the file (and the tensor, where one is at fault) when:
// the file is shorter than 8 bytes; the header length runs past the end of the file; the header
// is not a JSON object, names a key twice in one object or nests past kMaxJsonDepth; an entry
// lacks dtype/shape/data_offsets or has the wrong JSON types; a dtype is not F32 or BF16;
// data_offsets are reversed, out of the data section, do not match product(shape) *
// sizeof(dtype), overlap another tensor, or do not cover the data section exactly (the reference
// rule: in offset order from 0, each tensor begins where the previous one ended, and the last ends
// at the end of the file; a gap, trailing bytes or a header length off by one is refused);
// `__metadata__` is not a string map. Values are not checked (NaN passes).
SafetensorsFile read_safetensors(const std::string& path);

// Formats a shape as "[96, 32]" for messages.
std::string shape_string(const std::vector<std::size_t>& shape);

// Writes `tensors` (in name order) with `metadata` as `__metadata__`. F32 stores the values as
// they are; BF16 rounds each to nearest-even (tests and tools use it; training exports its own).
// Throws InputError when the file cannot be written.
void write_safetensors(const std::string& path, const std::map<std::string, HostTensor>& tensors,
                       const std::map<std::string, std::string>& metadata,
                       TensorDtype dtype = TensorDtype::f32);

// bfloat16 <-> float32 (round to nearest even; NaN stays NaN).
float bf16_to_float(std::uint16_t bits);
std::uint16_t float_to_bf16(float value);

}  // namespace riskstar
