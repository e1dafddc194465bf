// `riskstar render`: a risk map as an SVG in the style of the paper's figures, with an optional
// start, goal and path (a `solve` output's path field), so that generated maps and solved queries
// can be looked at without planning again.
#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <memory>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/svg.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct RenderArgs {
  std::string map_path;
  int index = 0;
  std::string start;
  std::string goal;
  std::string path;
  std::string out;
};

std::string describe(const RiskMap& map, int cell) {
  return "(" + std::to_string(map.x_of(cell)) + ", " + std::to_string(map.y_of(cell)) + ")";
}

// "x:y;x:y;..." (solve's path column) into cells: each on the grid and off the buildings, each
// one move from the one before.
std::vector<int> parse_path(const std::string& text, const RiskMap& map, const std::string& map_path) {
  std::vector<int> cells;
  std::size_t begin = 0;
  while (begin <= text.size()) {
    const std::size_t end = std::min(text.find(';', begin), text.size());
    const std::string step = text.substr(begin, end - begin);
    const std::string what = "--path cell " + std::to_string(cells.size());
    const auto colon = step.find(':');
    long x = 0, y = 0;
    if (colon == std::string::npos || !parse_long(step.substr(0, colon), x) ||
        !parse_long(step.substr(colon + 1), y)) {
      throw InputError(what + " '" + step + "' is not X:Y; give the path as solve writes it, e.g. "
                       "--path '0:0;0:1;1:1'");
    }
    if (x != static_cast<int>(x) || y != static_cast<int>(y) ||
        !map.contains(static_cast<int>(x), static_cast<int>(y))) {
      throw InputError(map_path + ": " + what + " (" + step.substr(0, colon) + ", " + step.substr(colon + 1) + ") is off the " +
                       std::to_string(map.rows) + " x " + std::to_string(map.cols) + " grid");
    }
    const int cell = map.index(static_cast<int>(x), static_cast<int>(y));
    if (!map.passable(cell)) {
      throw InputError(map_path + ": " + what + " " + describe(map, cell) +
                       " is on a building (risk 1); a path cannot cross one");
    }
    if (!cells.empty()) {
      const int dx = std::abs(map.x_of(cell) - map.x_of(cells.back()));
      const int dy = std::abs(map.y_of(cell) - map.y_of(cells.back()));
      if (dx + dy != 1) {
        throw InputError(map_path + ": " + what + " " + describe(map, cell) + " is not one move from " +
                         describe(map, cells.back()) + "; a path steps to a 4-neighbour each move");
      }
    }
    cells.push_back(cell);
    begin = end + 1;
  }
  return cells;
}

int parse_endpoint(const std::string& text, const RiskMap& map, const char* what,
                   const std::string& map_path) {
  const int cell = parse_cell(text, map, what, map_path);
  if (!map.passable(cell)) {
    throw InputError(map_path + ": " + what + " " + describe(map, cell) +
                     " is on a building (risk 1); choose a cell with risk < 1");
  }
  return cell;
}

void run_render(const RenderArgs& args) {
  check_output_file(args.out);
  check_not_same_file(args.out, args.map_path, "the input");
  const RiskMap map = load_map(args.map_path, args.index);
  SearchResult drawn;
  if (!args.path.empty()) drawn.path = parse_path(args.path, map, args.map_path);
  // The path's ends stand for start and goal unless those are given.
  int start = drawn.path.empty() ? -1 : drawn.path.front();
  int goal = drawn.path.empty() ? -1 : drawn.path.back();
  if (!args.start.empty()) start = parse_endpoint(args.start, map, "start", args.map_path);
  if (!args.goal.empty()) goal = parse_endpoint(args.goal, map, "goal", args.map_path);
  write_svg(args.out, map, start, goal, drawn);
  std::printf("wrote %s (%d x %d map", args.out.c_str(), map.rows, map.cols);
  if (!drawn.path.empty())
    std::printf(", a path of %zu moves", drawn.path.size() - 1);
  std::printf(")\n");
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<RenderArgs>();
  CLI::App* command = root.add_subcommand(
      "render", "Draw a risk map as SVG (the paper's style), with an optional start, goal and path");
  command->add_option("--map", args->map_path, "risk map: .npy (m, n) or (k, m, n), or a text grid")
      ->required();
  command->add_option("--index", args->index, "which map of a stack")->capture_default_str();
  command->add_option("--start", args->start, "mark this cell X,Y as the start (yellow)");
  command->add_option("--goal", args->goal, "mark this cell X,Y as the goal (green)");
  command->add_option("--path", args->path,
                      "draw this path in red, as solve writes it: x:y;x:y;... (its ends mark the "
                      "start and goal unless --start or --goal are given)");
  command->add_option("--out", args->out, "the SVG file to write")->required();
  command->callback([args] { run_render(*args); });
});

}  // namespace
}  // namespace riskstar
