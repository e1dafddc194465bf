// Loading, validating and saving risk maps (.npy stacks and text grids).
#include "engine/risk_map.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string_view>
#include <utility>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/npy.h"

namespace riskstar {
namespace {

bool ends_with(const std::string& text, const std::string& suffix) {
  return text.size() >= suffix.size() && text.compare(text.size() - suffix.size(), suffix.size(), suffix) == 0;
}

bool is_risk(double r) { return r >= 0.0 && r <= 1.0; }  // false for NaN too

// The message for a value outside [0, 1] (NaN and infinities included) at cell (x, y).
[[noreturn]] void refuse_value(double r, const std::string& where, long long x, long long y) {
  // Streamed rather than "(" + to_string(x) ...: g++ 12 warns falsely (-Wrestrict) on that.
  std::ostringstream cell;
  cell << '(' << x << ", " << y << ')';
  const std::string position = cell.str();
  if (std::isnan(r)) {
    throw InputError(where + ": value NaN at " + position + "; every cell needs a risk in [0, 1]");
  }
  if (std::isinf(r)) {
    throw InputError(where + ": value " + exact_number(r) + " at " + position +
                     " is not finite; every cell needs a risk in [0, 1]");
  }
  throw InputError(where + ": value " + exact_number(r) + " at " + position +
                   " is outside [0, 1]; risk is 1 - safety (1 marks a building)");
}

void check_values(const RiskMap& map, const std::string& where) {
  for (int x = 0; x < map.rows; ++x) {
    for (int y = 0; y < map.cols; ++y) {
      const double r = map.risk[map.index(x, y)];
      if (!is_risk(r)) refuse_value(r, where, x, y);
    }
  }
}

// Map i of a file of `count` maps -> its place among the maps `choose` keeps, or -1 where it is
// not kept; every map, in order, without `choose`.
std::vector<int> kept_slots(const MapChooser& choose, std::size_t count) {
  std::vector<int> slot(count, -1);
  if (!choose) {
    for (std::size_t i = 0; i < count; ++i) slot[i] = static_cast<int>(i);
    return slot;
  }
  int kept = 0, previous = -1;
  for (int index : choose(static_cast<int>(count))) {
    if (index <= previous || index >= static_cast<int>(count)) {
      throw std::logic_error("a map chooser returned " + std::to_string(index) +
                             ": indices must rise and lie inside the stack");
    }
    previous = index;
    slot[static_cast<std::size_t>(index)] = kept++;
  }
  return slot;
}

// How messages name map i of a stack of k in `path`.
std::string map_name(const std::string& path, std::size_t i, std::size_t k) {
  return k > 1 ? path + ": map " + std::to_string(i) : path;
}

// numpy's name for a dtype read_npy reads but a map may not hold ("" for the map dtypes).
std::string non_map_dtype(const std::string& descr) {
  if (descr == "<f4" || descr == "<f8") return "";
  static const std::pair<const char*, const char*> names[] = {
      {"<i4", "int32"}, {"<i8", "int64"}, {"<u4", "uint32"}, {"<u8", "uint64"},
      {"|i1", "int8"},  {"|u1", "uint8"}, {"|b1", "bool"}};
  for (const auto& [stored, name] : names) {
    if (descr == stored) return name;
  }
  return descr;
}

// The maps of a .npy stack that `choose` picks (all of them without it); the others are checked
// and dropped as they stream past. Every value is checked either way, and the first bad one in
// array order is reported, so any choice gives the same message for the same file.
// bytes: the file's content where it was read already (a pipe read whole), else nullptr.
std::vector<RiskMap> maps_from_npy(const std::string& path, const MapChooser& choose = {},
                                   const std::string* bytes = nullptr) {
  // Stack count, rows and cols: derived once, by the header check, which read_npy runs before it returns.
  std::size_t k = 0, m = 0, n = 0;
  std::vector<RiskMap> maps;
  std::vector<int> slot;  // map i of the file -> its place in `maps`, or -1 where not kept
  // Checked on the header, before the payload is read: a file past the cap is refused at once.
  const auto check_header = [&](const NpyArray& header) {
    // Of whole numbers only 0 and 1 are risks: an integer or bool array is a mask or a count saved
    // by mistake far more often than a map, so it is refused rather than converted.
    if (const std::string name = non_map_dtype(header.descr); !name.empty()) {
      throw InputError(path + ": unsupported dtype '" + header.descr + "' (" + name + ") for a risk map; " +
                       "use float32 or float64 (little-endian), e.g. array.astype('float32')");
    }
    const std::vector<std::size_t>& shape = header.shape;
    if (shape.size() != 2 && shape.size() != 3) {
      std::string dims;
      for (auto d : shape) dims += (dims.empty() ? "" : ", ") + std::to_string(d);
      throw InputError(path + ": array has shape (" + dims +
                       "); expected one map (m, n) or a stack (k, m, n)");
    }
    k = shape.size() == 3 ? shape[0] : 1;
    m = shape[shape.size() - 2];
    n = shape[shape.size() - 1];
    if (k == 0 || m == 0 || n == 0) {
      throw InputError(path + ": the array is empty; a map needs at least one cell");
    }
    // Each dimension is at most the element count read_npy accepted, so it fits a long long.
    check_map_size(static_cast<long long>(m), static_cast<long long>(n), static_cast<long long>(k), path);
    slot = kept_slots(choose, k);
    const auto kept = std::count_if(slot.begin(), slot.end(), [](int place) { return place >= 0; });
    maps.resize(static_cast<std::size_t>(kept));
    for (RiskMap& map : maps) {
      map.rows = static_cast<int>(m);
      map.cols = static_cast<int>(n);
      map.risk.resize(m * n);
    }
  };
  // Each streamed chunk is checked and copied where it belongs: values and maps are never both
  // held whole (a 65 MB float32 stack once peaked at 16 bytes a cell, as float64 twice).
  const auto take = [&](std::size_t first, const double* values, std::size_t count) {
    const std::size_t cells = m * n;
    for (std::size_t done = 0; done < count;) {
      const std::size_t element = first + done;
      const std::size_t i = element / cells, offset = element % cells;
      const std::size_t run = std::min(count - done, cells - offset);  // within map i
      for (std::size_t j = 0; j < run; ++j) {
        if (!is_risk(values[done + j])) {
          const std::size_t cell = offset + j;
          refuse_value(values[done + j], map_name(path, i, k), static_cast<long long>(cell / n),
                       static_cast<long long>(cell % n));
        }
      }
      if (slot[i] >= 0) {
        std::copy(values + done, values + done + run,
                  maps[static_cast<std::size_t>(slot[i])].risk.begin() + static_cast<std::ptrdiff_t>(offset));
      }
      done += run;
    }
  };
  // A stack holds at most kMaxStackCells cells, 8 bytes each as float64, after a small header.
  const std::uintmax_t limit = static_cast<std::uintmax_t>(kMaxStackCells) * 8 + (1 << 20);
  if (bytes != nullptr) {
    std::istringstream in(*bytes);
    read_npy(in, path, bytes->size(), limit, check_header, take);
  } else {
    read_npy(path, limit, check_header, take);
  }
  return maps;
}

// One map of at most kMaxMapCells cells, each a number of a few dozen characters at most.
constexpr std::uintmax_t kMaxTextMapBytes = std::uintmax_t{1} << 30;

RiskMap map_from_text(const std::string& path, std::string text) {
  refuse_utf16_text(text, path);
  std::istringstream in(std::move(text));
  RiskMap map;
  std::string line;
  int line_number = 0;
  while (std::getline(in, line)) {
    ++line_number;
    if (line_number == 1 && line.rfind("\xef\xbb\xbf", 0) == 0) line.erase(0, 3);  // a UTF-8 BOM
    const auto first = line.find_first_not_of(" \t\r");
    if (first == std::string::npos || line[first] == '#') continue;
    // Between two commas or semicolons (or before the first, after the last) there must be a value:
    // "0,,1" is a missing cell, not two cells.
    int field_number = 1;
    bool empty_field = true;
    const auto refuse_empty_field = [&] {
      throw InputError(path + ": line " + std::to_string(line_number) + ", field " +
                       std::to_string(field_number) + " is empty; every cell needs a risk in [0, 1]");
    };
    for (char c : line) {
      if (c == ',' || c == ';') {
        if (empty_field) refuse_empty_field();
        ++field_number;
        empty_field = true;
      } else if (c != ' ' && c != '\t' && c != '\r') {
        empty_field = false;
      }
    }
    if (empty_field && field_number > 1) refuse_empty_field();
    for (char& c : line) {
      if (c == ',' || c == ';' || c == '\t' || c == '\r') c = ' ';
    }
    std::istringstream fields(line);
    std::string field;
    int count = 0;
    while (fields >> field) {
      char* end = nullptr;
      const double value = std::strtod(field.c_str(), &end);
      // The whole field, not up to a NUL byte: "0.5", NUL, "7" is damage, not 0.5.
      if (end != field.c_str() + field.size()) {
        throw InputError(path + ": line " + std::to_string(line_number) + ", column " +
                         std::to_string(count + 1) + ": '" + field +
                         "' is not a number; each line holds one row of risks in [0, 1]");
      }
      map.risk.push_back(value);
      ++count;
      if (map.risk.size() > static_cast<std::size_t>(kMaxMapCells)) {
        throw InputError(path + ": more than " + std::to_string(kMaxMapCells) +
                         " values; the planner takes maps of at most that many cells (4096 x 4096)");
      }
    }
    if (map.rows == 0) {
      map.cols = count;
    } else if (count != map.cols) {
      throw InputError(path + ": line " + std::to_string(line_number) + " has " + std::to_string(count) +
                       " values, the first row has " + std::to_string(map.cols) +
                       "; every row needs the same number of cells");
    }
    ++map.rows;
  }
  if (map.rows == 0 || map.cols == 0) {
    throw InputError(path + ": no values found; a text map holds one row of risks per line");
  }
  check_values(map, path);
  return map;
}

}  // namespace

void check_map_size(long long rows, long long cols, long long maps, const std::string& where) {
  const auto shape = [&] { return std::to_string(rows) + " x " + std::to_string(cols); };
  if (rows > kMaxMapCells || cols > kMaxMapCells || rows * cols > kMaxMapCells) {
    throw InputError(where + ": a " + shape() + " map is larger than the " +
                     std::to_string(kMaxMapCells) + " cells (4096 x 4096) the planner takes; split it into tiles");
  }
  if (maps > kMaxStackCells / (rows * cols)) {
    throw InputError(where + ": " + std::to_string(maps) + " maps of " + shape() + " are more than the " +
                     std::to_string(kMaxStackCells) + " cells one stack may hold; use fewer maps per file");
  }
}

void validate_map(const RiskMap& map, const std::string& source) {
  if (map.rows <= 0 || map.cols <= 0) {
    throw InputError(source + ": the map is empty; it needs at least one cell");
  }
  if (map.risk.size() != static_cast<std::size_t>(map.rows) * static_cast<std::size_t>(map.cols)) {
    throw InputError(source + ": map holds " + std::to_string(map.risk.size()) + " values for shape (" +
                     std::to_string(map.rows) + ", " + std::to_string(map.cols) + ")");
  }
  check_values(map, source);
}

std::vector<RiskMap> load_maps(const std::string& path, const MapChooser& choose) {
  if (ends_with(path, ".npy")) return maps_from_npy(path, choose);
  // Under any other name the content decides, so that a .npy renamed, or piped in through
  // /dev/stdin, still loads as one. A regular file is sniffed by its first bytes; a pipe or
  // device is read once, whole, as text would be.
  const std::string cannot_open = path + ": cannot open; check the path";
  const std::string what = "a text map of at most 2^24 cells (or a .npy piped in)";
  std::string text;
  std::error_code error;
  if (std::filesystem::is_regular_file(path, error)) {
    std::ifstream in = open_input_file(path, cannot_open, std::ios::binary);
    char head[6] = {};
    in.read(head, sizeof head);
    if (starts_as_npy(std::string_view(head, static_cast<std::size_t>(in.gcount()))))
      return maps_from_npy(path, choose);
    text = read_input_file(path, cannot_open, kMaxTextMapBytes, what);
  } else {
    text = read_input_file(path, cannot_open, kMaxTextMapBytes, what);
    if (starts_as_npy(text)) return maps_from_npy(path, choose, &text);
  }
  std::vector<RiskMap> maps = {map_from_text(path, std::move(text))};
  if (kept_slots(choose, 1)[0] < 0) maps.clear();
  return maps;
}

RiskMap load_map(const std::string& path, int index) {
  std::vector<RiskMap> maps = load_maps(path, [&](int count) {
    if (index < 0 || index >= count) {
      throw InputError(path + ": map index " + std::to_string(index) + " is out of range; the file holds " +
                       std::to_string(count) + " map(s), use --index 0.." + std::to_string(count - 1));
    }
    return std::vector<int>{index};
  });
  return std::move(maps[0]);
}

std::string split_file_of(const std::string& path) {
  std::string stem = path;
  if (ends_with(stem, ".npy")) stem.resize(stem.size() - 4);
  return stem + "-split.txt";
}

std::vector<int> split_indices(const std::string& path, const std::string& split, int map_count) {
  if (split != "train" && split != "val" && split != "test") {
    throw InputError("unknown split '" + split + "'; use train, val or test");
  }
  const std::string split_path = split_file_of(path);
  std::ifstream in = open_input_file(
      split_path, split_path + ": cannot open the split file for " + path +
                      "; --split needs <name>-split.txt beside <name>.npy (one line per map)");
  std::vector<int> kept;
  std::string line;
  int index = 0;
  bool first_line = true;
  while (std::getline(in, line)) {
    if (first_line) refuse_utf16_text(line, split_path);
    if (std::exchange(first_line, false) && line.rfind("\xef\xbb\xbf", 0) == 0) line.erase(0, 3);  // a UTF-8 BOM
    if (line.find_first_not_of(" \t\r") == std::string::npos) continue;
    std::istringstream fields(line);
    std::string word;
    fields >> word;
    if (word != "train" && word != "val" && word != "test") {
      throw InputError(split_path + ": line " + std::to_string(index + 1) + " starts with '" + word +
                       "'; each line must start with train, val or test");
    }
    if (word == split) kept.push_back(index);
    ++index;
  }
  if (index != map_count) {
    throw InputError(split_path + ": has " + std::to_string(index) + " lines but " + path + " holds " +
                     std::to_string(map_count) + " maps; the split file needs one line per map");
  }
  return kept;
}

void save_maps(const std::string& path, const std::vector<RiskMap>& maps, const std::string& shown_as) {
  const std::string& shown = shown_as.empty() ? path : shown_as;
  if (maps.empty()) throw InputError(shown + ": no maps to save");
  const RiskMap& first = maps.front();
  std::vector<float> values;
  values.reserve(maps.size() * first.risk.size());
  for (const RiskMap& map : maps) {
    if (map.rows != first.rows || map.cols != first.cols) {
      throw InputError(shown + ": maps of different shapes cannot share one stack");
    }
    for (double r : map.risk) values.push_back(static_cast<float>(r));
  }
  write_npy(path, {maps.size(), static_cast<std::size_t>(first.rows), static_cast<std::size_t>(first.cols)},
            values.data(), shown_as);
}

}  // namespace riskstar
