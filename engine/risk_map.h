// Risk maps: an m x n grid of risk R in [0, 1] (safety S = 1 - R; R = 1 is a building).
#pragma once

#include <functional>
#include <string>
#include <vector>

namespace riskstar {

// Cell (x, y) with 0 <= x < rows, 0 <= y < cols has flat index x * cols + y (the seed's [x][y]).
struct RiskMap {
  int rows = 0;
  int cols = 0;
  std::vector<double> risk;  // (rows, cols), C order

  int cells() const { return rows * cols; }
  int index(int x, int y) const { return x * cols + y; }
  int x_of(int cell) const { return cell / cols; }
  int y_of(int cell) const { return cell % cols; }
  bool contains(int x, int y) const { return x >= 0 && x < rows && y >= 0 && y < cols; }
  double safety(int cell) const { return 1.0 - risk[cell]; }
  bool passable(int cell) const { return risk[cell] < 1.0; }
};

// The largest map the engine takes, and the most cells a stack of maps may hold in memory. Cells
// are indexed with int throughout (search, tables) and risks are held as doubles: 2^24 cells
// (4096 x 4096, 128 MB) keeps every index product in range; 2^28 cells is 2 GB of risks.
constexpr long long kMaxMapCells = 1LL << 24;
constexpr long long kMaxStackCells = 1LL << 28;

// InputError naming `where` when a rows x cols map (rows, cols >= 1) has more than kMaxMapCells
// cells, or `maps` of them more than kMaxStackCells.
void check_map_size(long long rows, long long cols, long long maps, const std::string& where);

// Loads every map in `path`: .npy of shape (m, n) or a stack (k, m, n), float32 or float64, C or
// Fortran order; otherwise a text/CSV grid (line x holds the n values for y = 0..n-1; commas,
// semicolons, tabs or spaces separate; lines starting with '#' are comments). A name ending in
// .npy is read as .npy; any other name by its content (the .npy magic first), so a renamed .npy,
// or one piped through /dev/stdin (read whole, at most 1 GiB), loads as well.
// Every value is validated: finite and inside [0, 1]. Throws InputError naming file and position.
// A C-order .npy is read a chunk at a time straight into the maps (8 bytes a cell in all).
//
// With `choose`, only the maps it picks are kept: it is called once with the file's map count,
// before any value is read, and returns the indices to keep in rising order (or throws
// InputError to refuse the count). The result holds those maps in that order. Every value of
// the file is still checked, so a bad one in a map not kept is reported as without `choose`.
using MapChooser = std::function<std::vector<int>(int map_count)>;
std::vector<RiskMap> load_maps(const std::string& path, const MapChooser& choose = {});

// Loads one map: `index` selects it from a stack (0 for a single map); the others are checked,
// not kept.
RiskMap load_map(const std::string& path, int index = 0);

// Keeps the maps whose line in `<stem>-split.txt` beside `path` (`<stem>.npy`) starts with `split`
// (train, val or test). Returns the kept maps' indices into the stack, in array order.
std::vector<int> split_indices(const std::string& path, const std::string& split, int map_count);

// The split file that --split reads beside the maps at `path`: <stem>-split.txt.
std::string split_file_of(const std::string& path);

// Checks shape and values; `source` names the file in the message.
void validate_map(const RiskMap& map, const std::string& source);

// Writes maps as a float32 .npy of shape (k, m, n); all maps must share one shape. `shown_as`, where
// given, is the name messages give the file instead of `path` (as write_npy's).
void save_maps(const std::string& path, const std::vector<RiskMap>& maps, const std::string& shown_as = "");

}  // namespace riskstar
