// SVG rendering of a planned query in the style of the paper's figures.
#pragma once

#include <string>

#include "engine/risk_map.h"
#include "engine/search.h"

namespace riskstar {

// Risk in grayscale (white safe, black building), start yellow, goal green, path red, and the number
// of expansions of each cell in blue (needs result.expansions_per_cell). x runs left to right and
// y bottom to top, as in the paper's 2 x 2 example (g01 is the top-left cell). A start or goal of
// -1 is not marked (`riskstar render` of a bare map).
std::string render_svg(const RiskMap& map, int start, int goal, const SearchResult& result);

// Writes the SVG; throws InputError if the file cannot be written.
void write_svg(const std::string& path, const RiskMap& map, int start, int goal, const SearchResult& result);

}  // namespace riskstar
