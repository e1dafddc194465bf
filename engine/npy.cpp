// NumPy .npy reader and writer: parses the header dict by hand, as strictly as numpy does.
#include "engine/npy.h"

#include <algorithm>
#include <bit>
#include <cctype>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <optional>
#include <string_view>
#include <utility>

#include "engine/errors.h"
#include "engine/files.h"

namespace riskstar {
namespace {

// Python's whitespace between tokens (a header is padded with spaces and ends in a newline).
bool is_space(char c) { return c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\f'; }

// The header dict, read as numpy reads it (a Python dict literal, then checked): exactly the keys
// descr (a dtype string), fortran_order (True or False) and shape (a tuple of non-negative
// integers), each once. Anything looser would let riskstar and numpy read one file differently.
struct NpyHeader {
  std::string descr;
  bool fortran_order = false;
  std::vector<std::size_t> shape;
  std::string shape_text;  // as written, for messages
};

class HeaderParser {
 public:
  // `offset`: where the dict starts in the file, so positions in messages are file offsets.
  // `long_suffix`: versions 1 and 2 may come from Python 2, whose integers can end in 'L' (numpy
  // strips it there too).
  HeaderParser(std::string_view text, std::size_t offset, bool long_suffix, const std::string& path)
      : text_(text), offset_(offset), long_suffix_(long_suffix), path_(path) {}

  NpyHeader parse() {
    NpyHeader header;
    bool seen_descr = false, seen_fortran = false, seen_shape = false;
    skip_space();
    if (!take('{')) fail("does not start with '{' (byte " + byte() + ")");
    skip_space();
    while (!take('}')) {
      const std::size_t key_at = at_;
      const std::string key = read_key();
      skip_space();
      if (!take(':')) fail("has no ':' after the key '" + key + "' (byte " + byte() + ")");
      skip_space();
      bool* seen = key == "descr" ? &seen_descr : key == "fortran_order" ? &seen_fortran
                   : key == "shape" ? &seen_shape : nullptr;
      if (!seen) {
        fail("has the unexpected key '" + key + "' (byte " + byte(key_at) +
             "); it holds exactly descr, fortran_order and shape");
      }
      if (*seen) {
        fail("repeats the key '" + key + "' (byte " + byte(key_at) +
             "), so readers disagree on its value (numpy takes the last)");
      }
      *seen = true;
      if (key == "descr") header.descr = read_descr();
      else if (key == "fortran_order") header.fortran_order = read_bool(key);
      else read_shape(header);
      skip_space();
      if (take(',')) {
        skip_space();
      } else if (at_ >= text_.size() || text_[at_] != '}') {
        fail("needs ',' or '}' after the value of '" + key + "' (byte " + byte() + ")");
      }
    }
    skip_space();
    if (at_ != text_.size()) fail("has text after its closing '}' (byte " + byte() + ")");
    if (!seen_descr) fail("has no 'descr' entry");
    if (!seen_fortran) fail("has no 'fortran_order' entry");
    if (!seen_shape) fail("has no 'shape' entry");
    return header;
  }

 private:
  [[noreturn]] void fail(const std::string& what) const {
    throw InputError(path_ + ": .npy header " + what + "; re-save the array with numpy.save");
  }
  std::string byte(std::size_t at) const { return std::to_string(offset_ + at); }
  std::string byte() const { return byte(at_); }

  void skip_space() {
    while (at_ < text_.size() && is_space(text_[at_])) ++at_;
  }
  bool take(char c) {
    if (at_ < text_.size() && text_[at_] == c) {
      ++at_;
      return true;
    }
    return false;
  }
  // Scans a value from `from`, skipping nested brackets and quoted strings: the index of the first
  // ',' or '}' outside them, or with `closing`, of the bracket that closes the one at `from`.
  std::size_t value_end(std::size_t from, bool closing = false) const {
    int depth = 0;
    char quote = 0;
    for (std::size_t end = from; end < text_.size(); ++end) {
      const char c = text_[end];
      if (quote) {
        if (c == quote) quote = 0;
      } else if (c == '\'' || c == '"') {
        quote = c;
      } else if (c == '(' || c == '[' || c == '{') {
        ++depth;
      } else if (c == ')' || c == ']' || c == '}') {
        if (depth == 0) return end;
        if (--depth == 0 && closing) return end;
      } else if (c == ',' && depth == 0) {
        return end;
      }
    }
    return text_.size();
  }
  // The value starting here as written (shortened), for messages.
  std::string value_text() const {
    if (at_ >= text_.size()) return "the end of the header";
    std::string value(text_.substr(at_, value_end(at_) - at_));
    while (!value.empty() && is_space(value.back())) value.pop_back();
    if (value.empty()) return std::string{'\'', text_[at_], '\''};
    if (value.size() > 40) value = value.substr(0, 40) + "...";
    return value;
  }
  // A quoted string ('...' or "..."), without escapes (no header needs one); false if none is here.
  bool read_string(std::string& out) {
    if (at_ >= text_.size() || (text_[at_] != '\'' && text_[at_] != '"')) return false;
    const char quote = text_[at_];
    const std::size_t end = text_.find(quote, at_ + 1);
    if (end == std::string_view::npos) fail("has an unterminated string (byte " + byte() + ")");
    out = std::string(text_.substr(at_ + 1, end - at_ - 1));
    if (out.find('\\') != std::string::npos) fail("has an escape in a string (byte " + byte() + ")");
    at_ = end + 1;
    return true;
  }
  std::string read_key() {
    std::string key;
    if (!read_string(key)) fail("needs a quoted key at byte " + byte() + ", not " + value_text());
    return key;
  }
  std::string read_descr() {
    std::string descr;
    if (!read_string(descr)) {
      fail("'descr' is " + value_text() +
           ", not a dtype string such as '<f4' (structured arrays are not maps)");
    }
    return descr;
  }
  bool read_bool(const std::string& key) {
    for (const bool value : {true, false}) {
      const std::string_view word = value ? "True" : "False";
      const std::size_t end = at_ + word.size();
      const bool word_ends =  // "Falsey" is a name, not False
          end >= text_.size() || !(std::isalnum(static_cast<unsigned char>(text_[end])) || text_[end] == '_');
      if (text_.substr(at_, word.size()) == word && word_ends) {
        at_ = end;
        return value;
      }
    }
    fail("'" + key + "' is " + value_text() + ", not True or False");
  }
  void read_shape(NpyHeader& header) {
    const std::size_t begin = at_;
    if (!take('(')) fail("'shape' is " + value_text() + ", not a tuple such as (16, 16)");
    const std::size_t close = value_end(begin, true);
    if (close >= text_.size() || text_[close] != ')') {
      fail("has an unterminated shape (byte " + byte(begin) + ")");
    }
    header.shape_text = std::string(text_.substr(begin, close - begin + 1));
    bool trailing_comma = false;
    skip_space();
    while (!take(')')) {
      std::size_t end = at_;
      while (end < close && text_[end] != ',') ++end;
      std::string item(text_.substr(at_, end - at_));
      while (!item.empty() && is_space(item.back())) item.pop_back();
      header.shape.push_back(parse_dimension(item, header.shape_text));
      at_ = end;
      trailing_comma = take(',');
      skip_space();
    }
    // "(16)" is the number 16 in Python, not a tuple: numpy refuses it.
    if (header.shape.size() == 1 && !trailing_comma) {
      fail("'shape' is " + header.shape_text + ", not a tuple (a one-dimensional shape is written (16,))");
    }
  }
  std::size_t parse_dimension(std::string item, const std::string& shape_text) const {
    if (long_suffix_ && item.size() > 1 && item.back() == 'L') item.pop_back();
    const bool digits =
        !item.empty() && std::all_of(item.begin(), item.end(), [](char c) { return c >= '0' && c <= '9'; });
    // Python reads "03" as a syntax error, not 3 (only zeros may lead: "00" is 0).
    const bool leading_zero =
        item.size() > 1 && item[0] == '0' && item.find_first_not_of('0') != std::string::npos;
    if (!digits || leading_zero) {
      throw InputError(path_ + ": bad dimension '" + item + "' in .npy shape " + shape_text +
                       "; dimensions are non-negative integers, re-save the array with numpy.save");
    }
    std::size_t value = 0;
    for (char c : item) {
      const auto digit = static_cast<std::size_t>(c - '0');
      if (value > (std::numeric_limits<std::size_t>::max() - digit) / 10) {
        throw InputError(path_ + ": .npy shape " + shape_text +
                         " is too large for any file; the header is damaged or the array is not a map stack");
      }
      value = value * 10 + digit;
    }
    return value;
  }

  std::string_view text_;
  std::size_t offset_;
  bool long_suffix_;
  const std::string& path_;
  std::size_t at_ = 0;
};

// What to do about a file that ends early: a copy or download cut short, or a save that died.
constexpr const char* kTruncatedFix = "; the file is cut short: copy it again or re-save the array with numpy.save";

template <typename T>
T load_le(const char* bytes) {
  T value;
  std::memcpy(&value, bytes, sizeof(T));
  return value;
}

// n little-endian elements of T at data, as float64. One loop per dtype, the dtype chosen once:
// comparing descr for every element was a third of the read of a 65 MB float32 stack (159 -> 101
// ms; wind.npy 2.6 -> 2.1 ms).
template <typename T>
void convert_le(const char* data, double* out, std::size_t n) {
  for (std::size_t i = 0; i < n; ++i) out[i] = static_cast<double>(load_le<T>(data + i * sizeof(T)));
}

using Converter = void (*)(const char*, double*, std::size_t);

Converter converter_for(const std::string& descr) {
  if (descr == "<f8") return convert_le<double>;
  if (descr == "<f4") return convert_le<float>;
  if (descr == "<i8") return convert_le<std::int64_t>;
  if (descr == "<u8") return convert_le<std::uint64_t>;
  if (descr == "<i4") return convert_le<std::int32_t>;
  if (descr == "<u4") return convert_le<std::uint32_t>;
  if (descr == "|i1") return convert_le<std::int8_t>;
  return convert_le<std::uint8_t>;  // |u1, and |b1 (0 or 1)
}

// Elements a streamed read converts at a time: 512 KB of float64.
constexpr std::size_t kStreamElements = std::size_t{1} << 16;

template <typename T>
void write_array(const std::string& path, const std::vector<std::size_t>& shape, const T* data,
                 const char* descr, const std::string& shown_as) {
  static_assert(std::endian::native == std::endian::little, "the .npy writer assumes little-endian");
  const std::string& shown = shown_as.empty() ? path : shown_as;
  std::ofstream out(path, std::ios::binary);
  if (!out) throw InputError(shown + ": cannot open for writing; check that the folder exists");
  const std::string header = npy_header(descr, shape);
  out.write(header.data(), static_cast<std::streamsize>(header.size()));
  std::size_t count = 1;
  for (std::size_t d : shape) count *= d;
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(count * sizeof(T)));
  close_output_file(out, shown);
}

}  // namespace

bool starts_as_npy(std::string_view bytes) { return bytes.substr(0, 6) == std::string_view("\x93NUMPY", 6); }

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

NpyArray read_npy(const std::string& path, std::uintmax_t max_bytes, const NpyHeaderCheck& check,
                  const NpyChunkSink& sink) {
  std::ifstream in = open_input_file(path, path + ": cannot open; check the path", std::ios::binary);
  // A regular file is refused by its size before any read; of a device or pipe only what the
  // header says is read, and that is checked against max_bytes first.
  std::error_code error;
  std::optional<std::uintmax_t> file_size;
  if (std::filesystem::is_regular_file(path, error)) {
    const std::uintmax_t size = std::filesystem::file_size(path, error);
    if (!error) file_size = size;
  }
  return read_npy(in, path, file_size, max_bytes, check, sink);
}

NpyArray read_npy(std::istream& in, const std::string& path, std::optional<std::uintmax_t> file_size,
                  std::uintmax_t max_bytes, const NpyHeaderCheck& check, const NpyChunkSink& sink) {
  const std::string limit_text =
      " this input may hold (an array of at most " + std::to_string(max_bytes) + " bytes); ";
  if (file_size && *file_size > max_bytes) {
    throw InputError(path + ": " + std::to_string(*file_size) + " bytes, more than the " +
                     std::to_string(max_bytes) + limit_text + "check the path");
  }
  // Reads up to `count` more bytes (fewer at the end of the input) onto `bytes`.
  std::string bytes;
  const auto read_more = [&](std::size_t count) {
    char chunk[1 << 16];
    while (count > 0) {
      in.read(chunk, static_cast<std::streamsize>(std::min(count, sizeof chunk)));
      const auto got = static_cast<std::size_t>(in.gcount());
      if (got == 0) return;
      bytes.append(chunk, got);
      count -= got;
    }
  };

  read_more(10);
  if (bytes.size() < 10 || bytes.compare(0, 6, "\x93NUMPY") != 0) {
    throw InputError(path + ": not a .npy file (bad magic); save maps with numpy.save");
  }
  // numpy reads versions 1.0, 2.0 and 3.0 and refuses every other (numpy.lib.format._check_version).
  const int major = static_cast<unsigned char>(bytes[6]);
  const int minor = static_cast<unsigned char>(bytes[7]);
  if (major < 1 || major > 3 || minor != 0) {
    throw InputError(path + ": unsupported .npy format version " + std::to_string(major) + "." +
                     std::to_string(minor) + " (numpy reads 1.0, 2.0 and 3.0); re-save the array with numpy.save");
  }
  // Version 1 has a 2-byte header length, versions 2 and 3 a 4-byte one; 3 differs from 2 only in
  // its header's encoding (UTF-8, not Latin-1), which no header a map can have tells apart.
  std::size_t header_length = 0;
  std::size_t header_start = 0;
  if (major == 1) {
    header_length = static_cast<unsigned char>(bytes[8]) | (static_cast<unsigned char>(bytes[9]) << 8);
    header_start = 10;
  } else {
    read_more(2);
    if (bytes.size() < 12) throw InputError(path + ": truncated .npy header" + kTruncatedFix);
    header_length = load_le<std::uint32_t>(bytes.data() + 8);
    header_start = 12;
  }
  if (header_start + header_length > max_bytes) {
    throw InputError(path + ": .npy header of " + std::to_string(header_length) + " bytes is more than the " +
                     std::to_string(max_bytes) + limit_text + "the header is damaged");
  }
  read_more(header_length);
  if (bytes.size() < header_start + header_length) {
    throw InputError(path + ": truncated .npy header (file is " + std::to_string(bytes.size()) + " bytes)" +
                     kTruncatedFix);
  }
  const std::string_view dict = std::string_view(bytes).substr(header_start, header_length);
  const NpyHeader header = HeaderParser(dict, header_start, major <= 2, path).parse();
  const std::string& descr = header.descr;
  NpyArray array;
  array.descr = descr;
  array.shape = header.shape;
  // The element count, or a clear error where the shape's product would not fit in memory at
  // all (a damaged header can claim any shape).
  std::size_t count = 1;
  for (std::size_t d : array.shape) {
    if (d != 0 && count > (std::numeric_limits<std::size_t>::max() / 8) / d) {
      throw InputError(path + ": .npy shape " + header.shape_text +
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
  // Everything the header decides is checked before the payload is read: a huge file is refused
  // at once, not after it was read whole.
  if (check) check(array);
  const std::size_t payload = header_start + header_length;
  if (count * item > max_bytes - payload) {  // payload <= max_bytes: checked with the header
    throw InputError(path + ": .npy shape " + header.shape_text + " of '" + descr + "' needs " +
                     std::to_string(count * item) + " bytes after the " + std::to_string(payload) +
                     " of the header, more than the " +
                     std::to_string(max_bytes) + limit_text + "the header is damaged or the array is too large");
  }
  const Converter convert = converter_for(descr);
  const auto refuse_truncated = [&](std::size_t got) {
    throw InputError(path + ": truncated data: shape needs " + std::to_string(count * item) +
                     " bytes, file has " + std::to_string(got) + kTruncatedFix);
  };
  const bool fortran = header.fortran_order && array.shape.size() > 1;
  if (sink && !fortran) {
    // Streamed: a chunk of the payload at a time, never the whole array in memory.
    std::vector<double> converted(std::min(count, kStreamElements));
    for (std::size_t done = 0; done < count;) {
      const std::size_t n = std::min(kStreamElements, count - done);
      bytes.clear();
      read_more(n * item);
      if (bytes.size() < n * item) refuse_truncated(done * item + bytes.size());
      convert(bytes.data(), converted.data(), n);
      sink(done, converted.data(), n);
      done += n;
    }
    return array;
  }
  // A file too short for its header's shape is refused below, once its bytes are read.
  if (file_size && *file_size >= payload + count * item) bytes.reserve(payload + count * item);
  read_more(count * item);  // numpy too ignores any bytes after the array
  if (bytes.size() - payload < count * item) refuse_truncated(bytes.size() - payload);
  std::vector<double> raw(count);
  convert(bytes.data() + payload, raw.data(), count);
  if (fortran) {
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
  if (sink) {
    sink(0, array.values.data(), count);
    array.values = {};
  }
  return array;
}

void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const float* data,
               const std::string& shown_as) {
  write_array(path, shape, data, "<f4", shown_as);
}

void write_npy(const std::string& path, const std::vector<std::size_t>& shape, const std::int32_t* data,
               const std::string& shown_as) {
  write_array(path, shape, data, "<i4", shown_as);
}

}  // namespace riskstar
