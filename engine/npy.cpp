// NumPy .npy reader and writer: parses the header dict by hand (descr, fortran_order, shape).
#include "engine/npy.h"

#include <bit>
#include <cstring>
#include <limits>
#include <fstream>
#include <sstream>

#include "engine/errors.h"
#include "engine/files.h"

namespace riskstar {
namespace {

std::string header_value(const std::string& header, const std::string& key, const std::string& path) {
  const auto at = header.find("'" + key + "'");
  if (at == std::string::npos) {
    throw InputError(path + ": .npy header has no '" + key + "' entry; re-save the array with numpy.save");
  }
  const auto colon = header.find(':', at);
  if (colon == std::string::npos) throw InputError(path + ": malformed .npy header near '" + key + "'");
  std::size_t begin = colon + 1;
  while (begin < header.size() && header[begin] == ' ') ++begin;
  std::size_t end = begin;
  if (begin < header.size() && header[begin] == '(') {
    end = header.find(')', begin);
    if (end == std::string::npos) throw InputError(path + ": malformed shape in .npy header");
    return header.substr(begin, end - begin + 1);
  }
  if (begin < header.size() && header[begin] == '\'') {
    end = header.find('\'', begin + 1);
    if (end == std::string::npos) throw InputError(path + ": malformed '" + key + "' in .npy header");
    return header.substr(begin + 1, end - begin - 1);
  }
  while (end < header.size() && header[end] != ',' && header[end] != '}') ++end;
  return header.substr(begin, end - begin);
}

std::vector<std::size_t> parse_shape(const std::string& text, const std::string& path) {
  std::vector<std::size_t> shape;
  std::string inner = text.substr(1, text.size() - 2);
  std::stringstream stream(inner);
  std::string item;
  while (std::getline(stream, item, ',')) {
    const auto first = item.find_first_not_of(' ');
    if (first == std::string::npos) continue;
    try {
      std::size_t used = 0;
      const long long value = std::stoll(item.substr(first), &used);
      if (value < 0) throw std::invalid_argument("negative");
      shape.push_back(static_cast<std::size_t>(value));
    } catch (const std::exception&) {
      throw InputError(path + ": bad dimension '" + item + "' in .npy shape " + text);
    }
  }
  return shape;
}

template <typename T>
T load_le(const char* bytes) {
  T value;
  std::memcpy(&value, bytes, sizeof(T));
  return value;
}

template <typename T>
void write_array(const std::string& path, const std::vector<std::size_t>& shape, const T* data,
                 const char* descr) {
  static_assert(std::endian::native == std::endian::little, "the .npy writer assumes little-endian");
  std::ofstream out(path, std::ios::binary);
  if (!out) throw InputError(path + ": cannot open for writing; check that the folder exists");
  const std::string header = npy_header(descr, shape);
  out.write(header.data(), static_cast<std::streamsize>(header.size()));
  std::size_t count = 1;
  for (std::size_t d : shape) count *= d;
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(count * sizeof(T)));
  if (!out) throw InputError(path + ": write failed (disk full?)");
}

}  // namespace

std::string npy_header(const std::string& descr, const std::vector<std::size_t>& shape) {
  // Python's tuple repr: "(7,)" for one dimension, "(7, 256)" for more.
  std::string dims;
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (i > 0) dims += ", ";
    dims += std::to_string(shape[i]);
  }
  if (shape.size() == 1) dims += ",";
  std::string dict = "{'descr': '" + descr + "', 'fortran_order': False, 'shape': (" + dims + "), }";
  const std::size_t unpadded = 10 + dict.size() + 1;
  dict.append((64 - unpadded % 64) % 64, ' ');
  dict.push_back('\n');
  std::string header = std::string("\x93NUMPY\x01\x00", 8);
  header.push_back(static_cast<char>(dict.size() & 0xff));
  header.push_back(static_cast<char>(dict.size() >> 8));
  return header + dict;
}

NpyArray read_npy(const std::string& path) {
  std::ifstream in = open_input_file(path, path + ": cannot open; check the path", std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (bytes.size() < 10 || bytes.compare(0, 6, "\x93NUMPY") != 0) {
    throw InputError(path + ": not a .npy file (bad magic); save maps with numpy.save");
  }
  const int major = static_cast<unsigned char>(bytes[6]);
  std::size_t header_length = 0;
  std::size_t header_start = 0;
  if (major == 1) {
    header_length = static_cast<unsigned char>(bytes[8]) | (static_cast<unsigned char>(bytes[9]) << 8);
    header_start = 10;
  } else if (major == 2 || major == 3) {
    if (bytes.size() < 12) throw InputError(path + ": truncated .npy header");
    header_length = load_le<std::uint32_t>(bytes.data() + 8);
    header_start = 12;
  } else {
    throw InputError(path + ": unsupported .npy format version " + std::to_string(major));
  }
  if (header_start + header_length > bytes.size()) {
    throw InputError(path + ": truncated .npy header (file is " + std::to_string(bytes.size()) + " bytes)");
  }
  const std::string header = bytes.substr(header_start, header_length);
  const std::string descr = header_value(header, "descr", path);
  const std::string fortran = header_value(header, "fortran_order", path);
  NpyArray array;
  array.shape = parse_shape(header_value(header, "shape", path), path);
  // The element count, or a clear error where the shape's product would not fit in memory at
  // all (a damaged header can claim any shape).
  std::size_t count = 1;
  for (std::size_t d : array.shape) {
    if (d != 0 && count > (std::numeric_limits<std::size_t>::max() / 8) / d) {
      throw InputError(path + ": .npy shape " + header_value(header, "shape", path) +
                       " is too large for any file; the header is damaged or the array is not a map stack");
    }
    count *= d;
  }

  std::size_t item = 0;
  if (descr == "<f8" || descr == "<i8" || descr == "<u8") item = 8;
  else if (descr == "<f4" || descr == "<i4" || descr == "<u4") item = 4;
  else if (descr == "|u1" || descr == "|b1" || descr == "|i1") item = 1;
  else {
    throw InputError(path + ": unsupported dtype '" + descr +
                     "'; use float32 or float64 (little-endian), e.g. array.astype('float32')");
  }
  const std::size_t payload = header_start + header_length;
  if (bytes.size() - payload < count * item) {
    throw InputError(path + ": truncated data: shape needs " + std::to_string(count * item) +
                     " bytes, file has " + std::to_string(bytes.size() - payload));
  }
  std::vector<double> raw(count);
  const char* data = bytes.data() + payload;
  for (std::size_t i = 0; i < count; ++i) {
    const char* p = data + i * item;
    if (descr == "<f8") raw[i] = load_le<double>(p);
    else if (descr == "<f4") raw[i] = load_le<float>(p);
    else if (descr == "<i8") raw[i] = static_cast<double>(load_le<std::int64_t>(p));
    else if (descr == "<u8") raw[i] = static_cast<double>(load_le<std::uint64_t>(p));
    else if (descr == "<i4") raw[i] = load_le<std::int32_t>(p);
    else if (descr == "<u4") raw[i] = load_le<std::uint32_t>(p);
    else if (descr == "|i1") raw[i] = static_cast<signed char>(*p);
    else raw[i] = static_cast<unsigned char>(*p);
  }
  if (fortran.find("True") != std::string::npos && array.shape.size() > 1) {
    // Fortran order: the first index varies fastest. Reorder into C order.
    const std::size_t rank = array.shape.size();
    array.values.resize(count);
    std::vector<std::size_t> index(rank, 0);
    for (std::size_t f = 0; f < count; ++f) {
      std::size_t c = 0;
      for (std::size_t d = 0; d < rank; ++d) c = c * array.shape[d] + index[d];
      array.values[c] = raw[f];
      for (std::size_t d = 0; d < rank; ++d) {
        if (++index[d] < array.shape[d]) break;
        index[d] = 0;
      }
    }
  } else {
    array.values = std::move(raw);
  }
  return array;
}

void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const float* data) {
  write_array(path, shape, data, "<f4");
}

void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const std::int32_t* data) {
  write_array(path, shape, data, "<i4");
}

}  // namespace riskstar
