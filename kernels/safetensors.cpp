// Reads and writes safetensors files, checking the header against the file before touching data.
#include "kernels/safetensors.h"

#include <algorithm>
#include <bit>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>

#include <nlohmann/json.hpp>

#include "engine/errors.h"
#include "engine/files.h"
#include "kernels/strict_json.h"

namespace riskstar {

static_assert(std::endian::native == std::endian::little,
              "safetensors data is little-endian; this reader copies it as is");

namespace {

// A header bigger than this is not a header (the format's own readers cap it at 100 MB).
constexpr std::uint64_t kMaxHeaderBytes = 100u << 20;

// What to do about a damaged weights file, after the message that says what is wrong with it.
constexpr const char* kCopyOrExport = "; copy the file again or re-export the model";

std::size_t dtype_bytes(TensorDtype dtype) { return dtype == TensorDtype::f32 ? 4 : 2; }

std::uint64_t read_le_u64(const char* bytes) {
  std::uint64_t value = 0;
  std::memcpy(&value, bytes, sizeof value);
  return value;
}

// The bytes of a weights file, at most 2 GiB (the paper's model is 444 MB as float32; 2 GiB is
// 500M parameters). A regular file is read whole, its size checked first. A device or pipe is read
// in steps, the header length, the header, then the rest, stopping where its first bytes cannot
// begin a safetensors file: /dev/zero (a header length of 0) was read to the limit, 2.2 GB and
// 2.3 s, before the message it now gets at once. The checks in read_safetensors then see the
// bytes read so far as the whole file.
std::string read_weights_bytes(const std::string& path) {
  constexpr std::uintmax_t kLimit = std::uintmax_t{1} << 31;
  const std::string what = "a weights file of at most 2 GiB";
  const std::string cannot_open = path + ": cannot open the weights file (check the path)";
  std::error_code error;
  if (std::filesystem::is_regular_file(path, error)) return read_input_file(path, cannot_open, kLimit, what);
  std::ifstream in = open_input_file(path, cannot_open, std::ios::binary);
  std::string bytes;
  const auto read_up_to = [&](std::size_t size) {  // false at the end of the input
    const std::size_t before = bytes.size();
    bytes.resize(size);
    in.read(bytes.data() + before, static_cast<std::streamsize>(size - before));
    bytes.resize(before + static_cast<std::size_t>(in.gcount()));
    return bytes.size() == size;
  };
  if (!read_up_to(8)) return bytes;
  const std::uint64_t header_size = read_le_u64(bytes.data());
  if (header_size < 2 || header_size > kMaxHeaderBytes) return bytes;
  if (!read_up_to(8 + header_size) || bytes[8] != '{') return bytes;
  bytes.reserve(static_cast<std::size_t>(kLimit) + kInputChunkBytes);
  read_rest_of_input(in, bytes, path, kLimit, what);
  return bytes;
}

// Header entry of one tensor, before its data is read.
struct TensorEntry {
  std::string name;
  TensorDtype dtype = TensorDtype::f32;
  std::vector<std::size_t> shape;
  std::uint64_t begin = 0;
  std::uint64_t end = 0;
};

TensorEntry parse_entry(const std::string& path, const std::string& name,
                        const nlohmann::json& entry) {
  const std::string where = path + ": tensor " + name;
  const std::string corrupted = std::string(": the header is corrupted") + kCopyOrExport;
  if (!entry.is_object()) throw InputError(where + ": header entry is not a JSON object" + corrupted);
  for (const char* key : {"dtype", "shape", "data_offsets"}) {
    if (!entry.contains(key)) throw InputError(where + ": header entry has no \"" + key + "\"" + corrupted);
  }
  TensorEntry parsed;
  parsed.name = name;
  const auto& dtype = entry["dtype"];
  if (!dtype.is_string()) throw InputError(where + ": \"dtype\" is not a string" + corrupted);
  const auto dtype_text = dtype.get<std::string>();
  if (dtype_text == "F32") {
    parsed.dtype = TensorDtype::f32;
  } else if (dtype_text == "BF16") {
    parsed.dtype = TensorDtype::bf16;
  } else {
    throw InputError(where + " has dtype " + dtype_text +
                     "; riskstar reads F32 or BF16: export the model as float32 or bfloat16");
  }
  const auto& shape = entry["shape"];
  if (!shape.is_array()) throw InputError(where + ": \"shape\" is not a list" + corrupted);
  for (const auto& extent : shape) {
    if (!extent.is_number_unsigned())
      throw InputError(where + ": \"shape\" " + shape.dump() + " holds a non-integer or negative extent" +
                       corrupted);
    parsed.shape.push_back(extent.get<std::size_t>());
  }
  const auto& offsets = entry["data_offsets"];
  if (!offsets.is_array() || offsets.size() != 2 || !offsets[0].is_number_unsigned() ||
      !offsets[1].is_number_unsigned())
    throw InputError(where + ": \"data_offsets\" " + offsets.dump() +
                     " is not a pair of non-negative integers [begin, end]" + corrupted);
  parsed.begin = offsets[0].get<std::uint64_t>();
  parsed.end = offsets[1].get<std::uint64_t>();
  return parsed;
}

}  // namespace

const char* dtype_name(TensorDtype dtype) { return dtype == TensorDtype::f32 ? "F32" : "BF16"; }

std::size_t HostTensor::elements() const {
  std::size_t count = 1;
  for (auto extent : shape) count *= extent;
  return count;
}

std::string shape_string(const std::vector<std::size_t>& shape) {
  std::string text = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (i) text += ", ";
    text += std::to_string(shape[i]);
  }
  return text + "]";
}

float bf16_to_float(std::uint16_t bits) {
  return std::bit_cast<float>(static_cast<std::uint32_t>(bits) << 16);
}

std::uint16_t float_to_bf16(float value) {
  const auto bits = std::bit_cast<std::uint32_t>(value);
  if ((bits & 0x7f800000u) == 0x7f800000u && (bits & 0x007fffffu) != 0)
    return static_cast<std::uint16_t>((bits >> 16) | 0x0040u);  // keep NaN a (quiet) NaN
  const std::uint32_t rounding = 0x7fffu + ((bits >> 16) & 1u);  // nearest, ties to even
  return static_cast<std::uint16_t>((bits + rounding) >> 16);
}

SafetensorsFile read_safetensors(const std::string& path) {
  const std::string bytes = read_weights_bytes(path);
  const std::uint64_t file_size = bytes.size();
  if (file_size < 8)
    throw InputError(path + ": file is " + std::to_string(file_size) +
                     " bytes, too short for a safetensors file (8-byte header length, then the "
                     "JSON header): it is truncated or not a safetensors file" + kCopyOrExport);
  const std::uint64_t header_size = read_le_u64(bytes.data());
  if (header_size > file_size - 8)
    throw InputError(path + ": header length " + std::to_string(header_size) +
                     " runs past the end of the file (" + std::to_string(file_size) +
                     " bytes): the file is truncated or not a safetensors file" + kCopyOrExport);
  if (header_size > kMaxHeaderBytes)
    throw InputError(path + ": header length " + std::to_string(header_size) + " is more than the " +
                     std::to_string(kMaxHeaderBytes) +
                     " bytes a safetensors header may have: the file is corrupted or not a safetensors file" +
                     kCopyOrExport);
  if (header_size < 2 || bytes[8] != '{')
    throw InputError(path + ": header does not start with '{': not a safetensors file" + std::string(kCopyOrExport));

  const nlohmann::json header =
      parse_strict_json(std::string_view(bytes).substr(8, header_size), path + ": header",
                        std::string(": the file is corrupted or not a safetensors file") + kCopyOrExport);
  if (!header.is_object())
    throw InputError(path + ": header is not a JSON object: not a safetensors file" + kCopyOrExport);

  const char* data = bytes.data() + 8 + header_size;
  const std::uint64_t data_size = file_size - 8 - header_size;

  SafetensorsFile file;
  std::vector<TensorEntry> entries;
  for (const auto& [name, value] : header.items()) {
    if (name == "__metadata__") {
      if (!value.is_object())
        throw InputError(path + ": __metadata__ is not a JSON object: the header is corrupted" + kCopyOrExport);
      for (const auto& [key, text] : value.items()) {
        if (!text.is_string())
          throw InputError(path + ": __metadata__ key \"" + key + "\" is not a string (safetensors "
                           "metadata maps strings to strings): the header is corrupted" + kCopyOrExport);
        file.metadata[key] = text.get<std::string>();
      }
      continue;
    }
    entries.push_back(parse_entry(path, name, value));
  }

  for (const auto& entry : entries) {
    const std::string where = path + ": tensor " + entry.name;
    if (entry.end < entry.begin)
      throw InputError(where + " has data_offsets [" + std::to_string(entry.begin) + ", " +
                       std::to_string(entry.end) + "] that end before they begin: the header is corrupted" +
                       kCopyOrExport);
    if (entry.end > data_size)
      throw InputError(where + " has data_offsets [" + std::to_string(entry.begin) + ", " +
                       std::to_string(entry.end) + "] past the end of the data (" +
                       std::to_string(data_size) + " bytes): the file is truncated" + kCopyOrExport);
    // Overflow-checked: a corrupted shape must not wrap around to a plausible size.
    std::uint64_t expected = dtype_bytes(entry.dtype);
    for (auto extent : entry.shape)
      if (__builtin_mul_overflow(expected, std::uint64_t(extent), &expected))
        throw InputError(where + " has shape " + shape_string(entry.shape) +
                         ", too large for any file: the header is corrupted" + kCopyOrExport);
    if (entry.end - entry.begin != expected)
      throw InputError(where + " has shape " + shape_string(entry.shape) + " of " +
                       dtype_name(entry.dtype) + " (" + std::to_string(expected) +
                       " bytes) but its data_offsets span " +
                       std::to_string(entry.end - entry.begin) + " bytes: the header is corrupted" +
                       kCopyOrExport);
  }
  // The reference format's rule: in offset order each tensor begins where the previous one ended,
  // the first at 0, and the last ends where the file does. A header length off by one still parses
  // (the JSON ends in padding spaces) but shifts every tensor by a byte; this is what catches it.
  std::vector<const TensorEntry*> by_offset;
  for (const auto& entry : entries) by_offset.push_back(&entry);
  std::sort(by_offset.begin(), by_offset.end(), [](const TensorEntry* a, const TensorEntry* b) {
    return a->begin != b->begin ? a->begin < b->begin : a->end < b->end;
  });
  const std::string data_start = std::to_string(8 + header_size);
  std::uint64_t covered = 0;  // tensors so far cover data bytes [0, covered)
  const TensorEntry* previous = nullptr;
  for (const TensorEntry* current : by_offset) {
    if (current->begin < covered)
      throw InputError(path + ": tensors " + previous->name + " and " + current->name +
                       " overlap in the data section: the header is corrupted" + kCopyOrExport);
    if (current->begin > covered)
      throw InputError(path + ": data bytes [" + std::to_string(covered) + ", " +
                       std::to_string(current->begin) + "), " +
                       (previous ? "between tensors " + previous->name + " and " + current->name
                                 : "before the first tensor, " + current->name) +
                       ", belong to no tensor (safetensors packs tensors back to back from data byte "
                       "0, which is file byte " + data_start + "): the header is corrupted; "
                       "re-export the model");
    covered = current->end;
    previous = current;
  }
  if (covered != data_size) {
    const std::string extra = std::to_string(data_size - covered);
    throw InputError(path + ": the data section (file byte " + data_start + " on) is " +
                     std::to_string(data_size) + " bytes long but the tensors end at data byte " +
                     std::to_string(covered) +
                     (previous ? " (the end of " + previous->name + ")" : std::string()) +
                     ", leaving " + extra + (extra == "1" ? " byte that belongs" : " bytes that belong") +
                     " to no tensor: the header length " +
                     std::to_string(header_size) + " is " + extra +
                     " too small (which shifts every tensor) or bytes were appended; the file is "
                     "corrupted: re-export the model");
  }

  for (const auto& entry : entries) {
    HostTensor tensor;
    tensor.shape = entry.shape;
    tensor.stored_dtype = entry.dtype;
    const std::size_t count = tensor.elements();
    tensor.values.resize(count);
    const char* source = data + entry.begin;
    if (entry.dtype == TensorDtype::f32) {
      if (count) std::memcpy(tensor.values.data(), source, count * sizeof(float));
    } else {
      for (std::size_t i = 0; i < count; ++i) {
        std::uint16_t bits = 0;
        std::memcpy(&bits, source + 2 * i, 2);
        tensor.values[i] = bf16_to_float(bits);
      }
    }
    file.tensors.emplace(entry.name, std::move(tensor));
  }
  return file;
}

void write_safetensors(const std::string& path, const std::map<std::string, HostTensor>& tensors,
                       const std::map<std::string, std::string>& metadata, TensorDtype dtype) {
  nlohmann::json header = nlohmann::json::object();
  if (!metadata.empty()) header["__metadata__"] = metadata;
  std::uint64_t offset = 0;
  for (const auto& [name, tensor] : tensors) {
    if (tensor.values.size() != tensor.elements())
      throw InputError(path + ": tensor " + name + " holds " + std::to_string(tensor.values.size()) +
                       " values but its shape " + shape_string(tensor.shape) + " needs " +
                       std::to_string(tensor.elements()));
    const std::uint64_t size = tensor.elements() * dtype_bytes(dtype);
    header[name] = {{"dtype", dtype_name(dtype)},
                    {"shape", tensor.shape},
                    {"data_offsets", {offset, offset + size}}};
    offset += size;
  }
  std::string header_text = header.dump();
  // Pad with spaces so the data starts 8-byte aligned, as the reference writer does.
  header_text.append((8 - header_text.size() % 8) % 8, ' ');

  std::ofstream file(path, std::ios::binary | std::ios::trunc);
  if (!file) throw InputError(path + ": cannot create the file (check the directory exists)");
  const std::uint64_t header_size = header_text.size();
  file.write(reinterpret_cast<const char*>(&header_size), sizeof header_size);
  file.write(header_text.data(), static_cast<std::streamsize>(header_text.size()));
  for (const auto& [name, tensor] : tensors) {
    if (dtype == TensorDtype::f32) {
      file.write(reinterpret_cast<const char*>(tensor.values.data()),
                 static_cast<std::streamsize>(tensor.values.size() * sizeof(float)));
    } else {
      std::vector<std::uint16_t> bits(tensor.values.size());
      for (std::size_t i = 0; i < bits.size(); ++i) bits[i] = float_to_bf16(tensor.values[i]);
      file.write(reinterpret_cast<const char*>(bits.data()),
                 static_cast<std::streamsize>(bits.size() * 2));
    }
  }
  close_output_file(file, path);
}

}  // namespace riskstar
