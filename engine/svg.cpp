// Paper-style SVG figures: grayscale risk, coloured start/goal/path, blue expansion counts.
#include "engine/svg.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <sstream>

#include "engine/errors.h"
#include "engine/files.h"

namespace riskstar {

std::string render_svg(const RiskMap& map, int start, int goal, const SearchResult& result) {
  const int cell_px = std::max(12, std::min(40, 640 / std::max(map.rows, map.cols)));
  const int width = map.rows * cell_px;
  const int height = map.cols * cell_px;
  std::ostringstream svg;
  svg << "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << width << "\" height=\"" << height
      << "\" viewBox=\"0 0 " << width << ' ' << height << "\">\n";
  auto left = [&](int cell) { return map.x_of(cell) * cell_px; };
  auto top = [&](int cell) { return (map.cols - 1 - map.y_of(cell)) * cell_px; };
  for (int cell = 0; cell < map.cells(); ++cell) {
    const int level = static_cast<int>(std::lround(255.0 * (1.0 - map.risk[cell])));
    svg << "<rect x=\"" << left(cell) << "\" y=\"" << top(cell) << "\" width=\"" << cell_px << "\" height=\""
        << cell_px << "\" fill=\"rgb(" << level << ',' << level << ',' << level << ")\"/>\n";
  }
  auto outline = [&](int cell, const char* colour, double stroke) {
    const double inset = stroke / 2.0;
    svg << "<rect x=\"" << left(cell) + inset << "\" y=\"" << top(cell) + inset << "\" width=\""
        << cell_px - stroke << "\" height=\"" << cell_px - stroke << "\" fill=\"none\" stroke=\"" << colour
        << "\" stroke-width=\"" << stroke << "\"/>\n";
  };
  for (int cell : result.path) outline(cell, "red", 2.0);
  if (start >= 0) outline(start, "yellow", 3.0);
  if (goal >= 0) outline(goal, "limegreen", 3.0);
  if (!result.expansions_per_cell.empty()) {
    const int font = std::max(7, cell_px / 3);
    for (int cell = 0; cell < map.cells(); ++cell) {
      const int count = result.expansions_per_cell[cell];
      if (count == 0) continue;
      svg << "<text x=\"" << left(cell) + cell_px / 2 << "\" y=\"" << top(cell) + cell_px / 2 + font / 3
          << "\" font-family=\"sans-serif\" font-size=\"" << font
          << "\" text-anchor=\"middle\" fill=\"blue\">" << count << "</text>\n";
    }
  }
  svg << "</svg>\n";
  return svg.str();
}

void write_svg(const std::string& path, const RiskMap& map, int start, int goal, const SearchResult& result) {
  std::ofstream out(path);
  if (!out) throw InputError(path + ": cannot open for writing; check that the folder exists");
  out << render_svg(map, start, goal, result);
  close_output_file(out, path);
}

}  // namespace riskstar
