// City layouts: the seeded random city generator and the MovingAI / PGM / text-grid loaders.
#include "engine/city_layout.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <sstream>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/risk_map.h"

namespace riskstar {

double CityLayout::tallest() const {
  double top = 0.0;
  for (double h : height) top = std::max(top, h);
  return top;
}

namespace {

// splitmix64: a tiny, well-mixed generator whose output is the same everywhere.
class SplitMix64 {
 public:
  explicit SplitMix64(std::uint64_t seed) : state_(seed) {}
  std::uint64_t next() {
    std::uint64_t z = (state_ += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
  }
  // Uniform in [0, 1) with 53 random bits.
  double uniform() { return static_cast<double>(next() >> 11) * 0x1.0p-53; }
  // Uniform integer in [lo, hi]; the modulo bias is below 2^-50 for the ranges used here.
  int between(int lo, int hi) {
    return lo + static_cast<int>(next() % static_cast<std::uint64_t>(hi - lo + 1));
  }
  double normal() {
    const double u1 = 1.0 - uniform();  // (0, 1]: log is finite
    const double u2 = uniform();
    return std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2);
  }

 private:
  std::uint64_t state_;
};

}  // namespace

CityLayout generate_city(std::uint64_t seed, int rows, int cols, const CityOptions& options) {
  if (rows < 1 || cols < 1) {
    throw InputError("random city: size " + std::to_string(rows) + "," + std::to_string(cols) +
                     " must be at least 1,1");
  }
  if (options.min_side < 1 || options.max_side < options.min_side) {
    throw InputError("random city: building sides must satisfy 1 <= min_side <= max_side");
  }
  if (!(options.footprint_coverage >= 0.0 && options.footprint_coverage < 1.0)) {
    throw InputError("random city: footprint coverage must be in [0, 1)");
  }
  // A median of 0, below 0 or NaN would put every building at min_height without a word.
  if (!(options.median_height > 0.0 && std::isfinite(options.median_height))) {
    throw InputError("random city: the median building height must be a finite number of metres > 0 "
                     "(the default is 20)");
  }
  CityLayout city;
  city.rows = rows;
  city.cols = cols;
  city.height.assign(static_cast<std::size_t>(rows) * cols, 0.0);
  SplitMix64 rng(seed * 0x2545F4914F6CDD1DULL + 0x1234567ULL);
  const int wanted = static_cast<int>(std::lround(options.footprint_coverage * rows * cols));
  int covered = 0;
  for (int attempt = 0; attempt < options.max_attempts && covered < wanted; ++attempt) {
    const int sx = std::min(rows, rng.between(options.min_side, options.max_side));
    const int sy = std::min(cols, rng.between(options.min_side, options.max_side));
    const int x0 = rng.between(0, rows - sx);
    const int y0 = rng.between(0, cols - sy);
    const double height =
        std::max(options.min_height, options.median_height * std::exp(options.height_log_sd * rng.normal()));
    if (covered + sx * sy > wanted + 1) continue;  // would overshoot: try a smaller one
    bool free = true;
    for (int x = x0; x < x0 + sx && free; ++x)
      for (int y = y0; y < y0 + sy; ++y)
        if (city.at(x, y) > 0.0) { free = false; break; }
    if (!free) continue;
    for (int x = x0; x < x0 + sx; ++x)
      for (int y = y0; y < y0 + sy; ++y) city.height[city.index(x, y)] = height;
    covered += sx * sy;
  }
  return city;
}

namespace {

std::string read_whole_file(const std::string& path) {
  return read_input_file(path, path + ": cannot open the layout file (check the path)",
                         std::uintmax_t{1} << 30, "a layout of at most 2^24 cells");
}

bool starts_with(const std::string& text, const std::string& prefix) {
  return text.size() >= prefix.size() && text.compare(0, prefix.size(), prefix) == 0;
}

// MovingAI benchmark format: "type octile", "height H", "width W", "map", then H lines of W chars.
CityLayout parse_movingai(const std::string& path, const std::string& text, const LayoutFileOptions& options) {
  std::istringstream in(text);
  std::string line;
  int height = -1, width = -1, line_number = 0;
  bool map_started = false;
  while (!map_started && std::getline(in, line)) {
    ++line_number;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    std::istringstream words(line);
    std::string key;
    words >> key;
    if (key == "type") continue;
    if (key == "height" || key == "width") {
      int value = -1;
      std::string rest;  // "height 3.5" was read as 3, "width 8x" as 8
      if (!(words >> value) || value < 1 || (words >> rest)) {
        throw InputError(path + ": line " + std::to_string(line_number) + ": '" + line +
                         "' needs a positive integer after '" + key + "'");
      }
      (key == "height" ? height : width) = value;
    } else if (key == "map") {
      map_started = true;
    } else if (!key.empty()) {
      throw InputError(path + ": line " + std::to_string(line_number) + ": unexpected header '" + line +
                       "' (a MovingAI map has type, height, width, map)");
    }
  }
  if (!map_started || height < 1 || width < 1) {
    throw InputError(path + ": MovingAI header incomplete: need 'height H', 'width W' and 'map' lines");
  }
  check_map_size(height, width, 1, path + " (MovingAI header)");  // before allocating its cells
  CityLayout city;
  city.rows = height;
  city.cols = width;
  city.height.assign(static_cast<std::size_t>(height) * width, 0.0);
  for (int x = 0; x < height; ++x) {
    if (!std::getline(in, line)) {
      throw InputError(path + ": the map has " + std::to_string(x) + " rows, the header says " +
                       std::to_string(height));
    }
    ++line_number;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (static_cast<int>(line.size()) != width) {
      throw InputError(path + ": line " + std::to_string(line_number) + " has " + std::to_string(line.size()) +
                       " characters, the header says width " + std::to_string(width));
    }
    for (int y = 0; y < width; ++y) {
      double h = 0.0;
      switch (line[y]) {
        case '.': case 'G': case 'S': case 'W': h = 0.0; break;
        case '@': case 'O': h = kUnboundedHeight; break;
        case 'T': h = options.tree_height; break;
        default:
          throw InputError(path + ": line " + std::to_string(line_number) + ", column " + std::to_string(y + 1) +
                           ": unknown terrain '" + std::string(1, line[y]) + "' (expected . G S W T @ O)");
      }
      city.height[city.index(x, y)] = h;
    }
  }
  // Rows past the header's height were dropped without a word: the header or the grid is wrong.
  while (std::getline(in, line)) {
    ++line_number;
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    throw InputError(path + ": line " + std::to_string(line_number) + " is a map row past the " +
                     std::to_string(height) + " the header's 'height " + std::to_string(height) +
                     "' announces; fix the height or remove the extra rows");
  }
  return city;
}

// PGM: "P2" (ASCII) or "P5" (binary, 8- or 16-bit big-endian), '#' comments in the header.
CityLayout parse_pgm(const std::string& path, const std::string& text, const LayoutFileOptions& options) {
  const bool binary = text[1] == '5';
  std::size_t pos = 2;
  std::size_t number_start = pos;  // where next_number's digits began
  auto next_number = [&](const char* what) {
    while (pos < text.size()) {
      if (text[pos] == '#') {
        while (pos < text.size() && text[pos] != '\n') ++pos;
      } else if (std::isspace(static_cast<unsigned char>(text[pos]))) {
        ++pos;
      } else {
        break;
      }
    }
    std::size_t start = pos;
    number_start = start;
    while (pos < text.size() && std::isdigit(static_cast<unsigned char>(text[pos]))) ++pos;
    if (start == pos) throw InputError(path + ": PGM header: expected the " + std::string(what));
    if (pos - start > 9) {  // past any size the planner takes, and past what stol may hold
      throw InputError(path + ": PGM header: the " + std::string(what) + " " +
                       text.substr(start, pos - start) + " is too large");
    }
    return std::stol(text.substr(start, pos - start));
  };
  // A header number must end at white space or a comment: "2x" was read as 2, and the next value
  // then blamed for the 'x'.
  const auto header_number = [&](const char* what) {
    const long value = next_number(what);
    if (pos < text.size() && !std::isspace(static_cast<unsigned char>(text[pos])) && text[pos] != '#') {
      const std::size_t end = std::min(text.find_first_of(" \t\r\n", pos), number_start + 24);
      throw InputError(path + ": PGM header: the " + std::string(what) + " '" +
                       text.substr(number_start, end - number_start) +
                       "' is not a whole number; the header is P2 or P5, then width, height and maximum "
                       "gray value, separated by spaces");
    }
    return value;
  };
  const long width = header_number("width");
  const long height = header_number("height");
  const long maxval = header_number("maximum gray value");
  if (width < 1 || height < 1 || maxval < 1 || maxval > 65535) {
    throw InputError(path + ": PGM header: width, height must be >= 1 and maxval in [1, 65535]");
  }
  check_map_size(height, width, 1, path + " (PGM header)");  // before allocating its cells
  CityLayout city;
  city.rows = static_cast<int>(height);
  city.cols = static_cast<int>(width);
  city.height.assign(static_cast<std::size_t>(height * width), 0.0);
  const std::size_t count = city.height.size();
  if (binary) {
    ++pos;  // exactly one whitespace byte separates the header from the raster
    const std::size_t bytes_per = maxval > 255 ? 2 : 1;
    if (text.size() < pos + count * bytes_per) {
      throw InputError(path + ": PGM raster truncated: need " + std::to_string(count * bytes_per) + " bytes, have " +
                       std::to_string(text.size() > pos ? text.size() - pos : 0));
    }
    for (std::size_t i = 0; i < count; ++i) {
      const auto* p = reinterpret_cast<const unsigned char*>(text.data() + pos + i * bytes_per);
      const unsigned value = bytes_per == 2 ? (p[0] << 8u) | p[1] : p[0];
      city.height[i] = value * options.pgm_metres_per_level;
    }
  } else {
    for (std::size_t i = 0; i < count; ++i) {
      // Something other than a number where value i belongs, quoted from `from`.
      const auto refuse_value = [&](std::size_t from) {
        const std::size_t end = std::min(text.find_first_of(" \t\r\n", from), from + 20);
        throw InputError(path + ": PGM value " + std::to_string(i) + " (row " + std::to_string(i / width) +
                         ", column " + std::to_string(i % width) + ") is '" + text.substr(from, end - from) +
                         "', not a gray level; a P2 raster holds whole numbers 0.." + std::to_string(maxval));
      };
      long value = 0;
      try {
        value = next_number("gray value");
      } catch (const InputError&) {
        const bool junk = pos < text.size() && !std::isdigit(static_cast<unsigned char>(text[pos])) &&
                          !std::isspace(static_cast<unsigned char>(text[pos]));
        if (!junk && pos < text.size()) throw;  // a number too large: its own message
        if (junk) refuse_value(pos);
        throw InputError(path + ": PGM raster has " + std::to_string(i) + " values, expected " + std::to_string(count));
      }
      // "1.5" or "12abc" is value i, not a 1 followed by a bad value i + 1 (or, last, an extra value).
      if (pos < text.size() && !std::isspace(static_cast<unsigned char>(text[pos])) && text[pos] != '#') {
        refuse_value(number_start);
      }
      if (value > maxval) {
        throw InputError(path + ": PGM value " + std::to_string(value) + " at (" + std::to_string(i / width) + ", " +
                         std::to_string(i % width) + ") exceeds maxval " + std::to_string(maxval));
      }
      city.height[i] = static_cast<double>(value) * options.pgm_metres_per_level;
    }
    // A plain PGM holds one image: values past width x height were dropped without a word.
    while (pos < text.size() && (std::isspace(static_cast<unsigned char>(text[pos])) || text[pos] == '#')) {
      if (text[pos] == '#') pos = std::min(text.find('\n', pos), text.size());
      else ++pos;
    }
    if (pos < text.size()) {
      throw InputError(path + ": PGM raster has more than the " + std::to_string(count) +
                       " values its header announces (width " + std::to_string(width) + ", height " +
                       std::to_string(height) + "; the first extra at byte " + std::to_string(pos) +
                       "); fix the size or remove the extra values");
    }
  }
  return city;
}

CityLayout parse_text_grid(const std::string& path, const std::string& text) {
  std::istringstream in(text);
  std::string line;
  CityLayout city;  // heights appended row by row: no per-row vectors for a file of one-value lines
  int line_number = 0;
  while (std::getline(in, line)) {
    ++line_number;
    std::size_t first = line.find_first_not_of(" \t\r");
    if (first == std::string::npos || line[first] == '#') continue;
    // As in text risk maps: "0,,40" is a missing height, not a row one cell shorter.
    int field = 1;
    bool empty_field = true;
    const auto refuse_empty_field = [&] {
      throw InputError(path + ": line " + std::to_string(line_number) + ", field " + std::to_string(field) +
                       " is empty; every cell needs a height in metres");
    };
    for (char& c : line) {
      if (c == ',' || c == ';') {
        if (empty_field) refuse_empty_field();
        ++field;
        empty_field = true;
        c = ' ';
      } else if (c == ' ' || c == '\t' || c == '\r') {
        c = ' ';
      } else {
        empty_field = false;
      }
    }
    if (empty_field && field > 1) refuse_empty_field();
    std::istringstream words(line);
    std::string word;
    int count = 0;
    while (words >> word) {
      char* end = nullptr;
      const double value = std::strtod(word.c_str(), &end);
      const auto where = [&] {
        return path + ": line " + std::to_string(line_number) + " (x = " + std::to_string(city.rows) +
               ", y = " + std::to_string(count) + ")";
      };
      if (end != word.c_str() + word.size()) {  // the whole word, not up to a NUL byte
        throw InputError(where() + ": '" + word + "' is not a number (heights in metres, 'inf' for unbounded)");
      }
      if (std::isnan(value) || value < 0.0) {
        throw InputError(where() + ": height " + word + " must be >= 0 metres");
      }
      city.height.push_back(value);
      ++count;
      // A gigabyte of "0\n" lines took 30 GB before the size check further on refused it.
      if (city.height.size() > static_cast<std::size_t>(kMaxMapCells)) {
        throw InputError(path + ": more than " + std::to_string(kMaxMapCells) +
                         " heights; a layout has at most that many cells (4096 x 4096), split it into tiles");
      }
    }
    if (city.rows > 0 && count != city.cols) {
      throw InputError(path + ": line " + std::to_string(line_number) + " has " + std::to_string(count) +
                       " values, the first row has " + std::to_string(city.cols));
    }
    if (city.rows == 0) city.cols = count;
    ++city.rows;
  }
  if (city.rows == 0 || city.cols == 0) throw InputError(path + ": the layout grid is empty");
  return city;
}

}  // namespace

void validate_layout_file_options(const LayoutFileOptions& options) {
  // A negative or NaN scale made every roof open ground without a word.
  if (!(std::isfinite(options.pgm_metres_per_level) && options.pgm_metres_per_level > 0.0)) {
    throw InputError("--pgm-scale " + exact_number(options.pgm_metres_per_level) +
                     " must be a height in metres per gray level > 0 (default 1)");
  }
  if (!(std::isfinite(options.tree_height) && options.tree_height >= 0.0)) {
    throw InputError("--tree-height " + exact_number(options.tree_height) +
                     " must be a height in metres >= 0 (default 15)");
  }
}

CityLayout load_city_layout(const std::string& path, const LayoutFileOptions& options) {
  validate_layout_file_options(options);
  std::string text = read_whole_file(path);
  refuse_utf16_text(text, path);
  if (starts_with(text, "\xef\xbb\xbf")) text.erase(0, 3);  // a UTF-8 BOM (Notepad), as text maps allow
  if (text.empty()) throw InputError(path + ": the layout file is empty");
  if (starts_with(text, "type ")) return parse_movingai(path, text, options);
  if (starts_with(text, "height ") || starts_with(text, "width ")) {
    throw InputError(path + ": a MovingAI map starts with its 'type octile' line, then height, width "
                     "and map; add the type line");
  }
  if (text.size() >= 2 && text[0] == 'P' && (text[1] == '2' || text[1] == '5')) return parse_pgm(path, text, options);
  if (text.size() >= 2 && text[0] == 'P' && std::isdigit(static_cast<unsigned char>(text[1]))) {
    throw InputError(path + ": only gray PGM images (P2, P5) are layouts; convert colour images to PGM first");
  }
  return parse_text_grid(path, text);
}

void save_city_layout(const std::string& path, const CityLayout& layout) {
  std::ofstream out(path);
  if (!out) throw InputError(path + ": cannot write the layout file (check the folder exists)");
  out << "# building heights in metres, line x holds y = 0.." << layout.cols - 1 << "\n";
  for (int x = 0; x < layout.rows; ++x) {
    for (int y = 0; y < layout.cols; ++y) {
      if (y) out << ' ';
      const double h = layout.at(x, y);
      if (std::isinf(h)) out << "inf"; else out << h;
    }
    out << '\n';
  }
  close_output_file(out, path);
}

}  // namespace riskstar
