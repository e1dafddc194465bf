// City layouts for the wind simulator: building heights per map cell, generated or loaded.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <vector>

namespace riskstar {

// Building height in metres per map cell, indexed [x][y] like RiskMap (flat index x * cols + y).
// 0 is open ground; +infinity is an obstacle taller than any assessment height (MovingAI walls).
struct CityLayout {
  int rows = 0;
  int cols = 0;
  std::vector<double> height;  // (rows, cols), C order, metres

  int cells() const { return rows * cols; }
  int index(int x, int y) const { return x * cols + y; }
  double at(int x, int y) const { return height[index(x, y)]; }
  // A cell blocks the flow in a horizontal slice at `assessment_height` when its roof reaches it.
  bool solid_at(int cell, double assessment_height) const { return height[cell] >= assessment_height; }
  double tallest() const;
};

inline constexpr double kUnboundedHeight = std::numeric_limits<double>::infinity();

// The seeded random city: rectangular building footprints placed without overlap until they cover
// `footprint_coverage` of the cells, one log-normal height per building. The defaults are tuned so
// that at a 30 m assessment height about 4.6% of the cells are solid, as in the seed's wind maps.
struct CityOptions {
  double footprint_coverage = 0.18;  // fraction of cells under a roof of any height
  int min_side = 1;                  // footprint sides in cells, drawn uniformly in [min, max]
  int max_side = 3;
  double median_height = 20.0;       // metres
  double height_log_sd = 0.6;        // standard deviation of ln(height)
  double min_height = 3.0;           // one storey
  int max_attempts = 10000;          // placement tries before giving up on the coverage
};

// Same seed and options give the same city on every platform (the generator does its own
// integer-to-real mapping instead of the implementation-defined std:: distributions).
CityLayout generate_city(std::uint64_t seed, int rows, int cols, const CityOptions& options = {});

// Heights assigned to the characters of a MovingAI .map file, which carries no heights itself.
struct LayoutFileOptions {
  double pgm_metres_per_level = 1.0;  // image gray level g is a roof at g * this (0 = ground)
  double tree_height = 15.0;          // MovingAI 'T'; '@' and 'O' are unbounded, '.', 'G', 'S', 'W' open
};

// Loads a layout by content: a MovingAI .map (first line "type ..."), a PGM image (P2 or P5, gray =
// height), otherwise a text grid of heights in metres (line x holds the n values for y = 0..n-1;
// commas, semicolons, tabs or spaces separate; '#' starts a comment line).
// Throws InputError naming the file, the line or position, and what is expected.
CityLayout load_city_layout(const std::string& path, const LayoutFileOptions& options = {});

// InputError unless --pgm-scale is finite and > 0 and --tree-height finite and >= 0
// (load_city_layout calls it; wind calls it up front, so a bad value is refused even for a
// random city that does not use it).
void validate_layout_file_options(const LayoutFileOptions& options);

// Writes the heights as a text grid that load_city_layout reads back ("inf" for unbounded).
void save_city_layout(const std::string& path, const CityLayout& layout);

}  // namespace riskstar
