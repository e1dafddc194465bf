// One exception type for bad user input: its message names the file, the position and the fix.
#pragma once

#include <charconv>
#include <cmath>
#include <concepts>
#include <cstdio>
#include <stdexcept>
#include <string>
#include <string_view>

namespace riskstar {

// `text` with every byte that would garble a one-line terminal message written as \xNN: control
// characters (newlines included) and bytes outside well-formed UTF-8. Messages quote bytes read
// from damaged files (a .npy header, a safetensors JSON header), which may be anything.
inline std::string printable_text(std::string_view text) {
  std::string out;
  out.reserve(text.size());
  const auto escape = [&out](unsigned char byte) {
    char hex[5];
    std::snprintf(hex, sizeof hex, "\\x%02x", byte);
    out += hex;
  };
  for (std::size_t i = 0; i < text.size();) {
    const auto byte = static_cast<unsigned char>(text[i]);
    if (byte < 0x80) {
      if (byte < 0x20 || byte == 0x7f) escape(byte);
      else out += static_cast<char>(byte);
      ++i;
      continue;
    }
    // A well-formed UTF-8 sequence (no overlongs, surrogates or code points past U+10FFFF) stays.
    const int length = byte >= 0xc2 && byte <= 0xdf ? 2 : byte >= 0xe0 && byte <= 0xef ? 3
                       : byte >= 0xf0 && byte <= 0xf4 ? 4 : 0;
    bool well_formed = length > 0 && i + length <= text.size();
    for (int k = 1; well_formed && k < length; ++k) {
      const auto next = static_cast<unsigned char>(text[i + k]);
      unsigned char low = 0x80, high = 0xbf;
      if (k == 1 && byte == 0xe0) low = 0xa0;
      if (k == 1 && byte == 0xed) high = 0x9f;
      if (k == 1 && byte == 0xf0) low = 0x90;
      if (k == 1 && byte == 0xf4) high = 0x8f;
      well_formed = next >= low && next <= high;
    }
    if (well_formed) {
      out.append(text.substr(i, length));
      i += length;
    } else {
      escape(byte);
      ++i;
    }
  }
  return out;
}

// The longest message, in bytes. Messages quote what they read (a JSON token, a CSV field, a
// tensor name), which a damaged file can make megabytes long: a 5 MB unterminated string in a
// weights header came back as a 5 MB line.
inline constexpr std::size_t kMaxMessageBytes = 2000;

// `text` (printable, as printable_text leaves it) cut to about kMaxMessageBytes by leaving out its
// middle, so that what a message names first (the file) and says last (the fix) both stay. The
// cuts fall between characters: never inside a UTF-8 sequence or an \xNN escape.
inline std::string shortened_text(std::string text) {
  if (text.size() <= kMaxMessageBytes) return text;
  const auto character_start = [&text](std::size_t at) {
    while (at > 0 && (static_cast<unsigned char>(text[at]) & 0xc0) == 0x80) --at;  // UTF-8 continuation
    for (std::size_t back = 1; back <= 3 && back <= at; ++back) {
      if (text[at - back] == '\\' && text[at - back + 1] == 'x') return at - back;  // inside \xNN
    }
    return at;
  };
  const std::size_t head = character_start(kMaxMessageBytes / 2);
  const std::size_t tail = character_start(text.size() - kMaxMessageBytes / 2);
  return text.substr(0, head) + " [... " + std::to_string(tail - head) + " bytes left out ...] " +
         text.substr(tail);
}

// `value` as the shortest text that reads back to it exactly (a float as a float: 1e-05, not
// 9.999999747378752e-06), for messages about a value read from the user: 1.0000001 (outside
// [0, 1]) must not print as "1", which %g would. NaN of either sign prints as NaN, as the map
// loader writes it; infinities as inf and -inf.
template <std::floating_point Number>
std::string exact_number(Number value) {
  if (std::isnan(value)) return "NaN";
  char text[64];
  return std::string(text, std::to_chars(text, text + sizeof text, value).ptr);
}

// Thrown for malformed files, out-of-range values and impossible queries. The command line prints
// what() on one line and exits with status 2; nothing else is caught.
class InputError : public std::runtime_error {
 public:
  explicit InputError(const std::string& message)
      : std::runtime_error(shortened_text(printable_text(message))) {}
};

}  // namespace riskstar
