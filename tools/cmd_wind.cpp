// `riskstar wind`: city wind-flow risk maps from a layout file or seeded random cities, as .npy.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "engine/city_layout.h"
#include "engine/errors.h"
#include "engine/files.h"
#include "engine/npy.h"
#include "engine/risk_map.h"
#include "engine/wind_simulator.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct WindArgs {
  std::string layout_path;
  std::uint64_t random_seed = 0;
  std::vector<int> size = {16, 16};
  int count = 1;
  int threads = 0;
  std::string out;
  std::string layouts_out;
  std::string statistics_out;
  bool quiet = false;
  WindOptions options;
  CityOptions city;
  LayoutFileOptions file;
};

void write_statistics(const std::string& path, const std::vector<WindStatistics>& stats) {
  // (k, 6, m, n): mean speed, speed std, TKE, gust speed, mean velocity x, mean velocity y.
  const std::size_t k = stats.size(), m = stats.front().rows, n = stats.front().cols;
  std::vector<float> data;
  data.reserve(k * 6 * m * n);
  for (const auto& s : stats) {
    for (const auto* field : {&s.mean_speed, &s.speed_std, &s.tke, &s.gust_speed, &s.mean_velocity_x,
                              &s.mean_velocity_y}) {
      for (double v : *field) data.push_back(static_cast<float>(v));
    }
  }
  write_npy(path, {k, 6, m, n}, data.data());
}

void write_layouts(const std::string& path, const std::vector<CityLayout>& layouts) {
  const std::size_t k = layouts.size(), m = layouts.front().rows, n = layouts.front().cols;
  std::vector<float> data;
  data.reserve(k * m * n);
  for (const auto& layout : layouts)
    for (double h : layout.height) data.push_back(static_cast<float>(h));
  write_npy(path, {k, m, n}, data.data());
}

void run_wind(const WindArgs& args, bool from_file, bool size_given) {
  check_output_file(args.out);
  if (!args.statistics_out.empty()) check_output_file(args.statistics_out);
  if (!args.layouts_out.empty()) check_output_file(args.layouts_out);
  for (const std::string* output : {&args.out, &args.statistics_out, &args.layouts_out})
    check_not_same_file(*output, args.layout_path, "the input");
  check_not_same_file(args.statistics_out, args.out, "the --out output");
  check_not_same_file(args.layouts_out, args.out, "the --out output");
  check_not_same_file(args.layouts_out, args.statistics_out, "the --stats-out output");
  if (args.count < 1) throw InputError("--count " + std::to_string(args.count) + ": give K >= 1 maps");
  if (args.size.size() != 2 || args.size[0] < 1 || args.size[1] < 1) {
    throw InputError("--size takes two positive numbers, rows and columns, e.g. --size 16,16");
  }
  check_map_size(args.size[0], args.size[1], args.count, "wind --size " + std::to_string(args.size[0]) +
                                                          "," + std::to_string(args.size[1]));
  validate_wind_options(args.options);
  validate_layout_file_options(args.file);
  std::vector<CityLayout> layouts;
  if (from_file) {
    if (args.count != 1) {
      throw InputError("--count " + std::to_string(args.count) +
                       " needs --random-city: a layout file gives one map per wind");
    }
    layouts.push_back(load_city_layout(args.layout_path, args.file));
    if (size_given && (layouts[0].rows != args.size[0] || layouts[0].cols != args.size[1])) {
      throw InputError(args.layout_path + ": the layout is " + std::to_string(layouts[0].rows) + " x " +
                       std::to_string(layouts[0].cols) + " but --size says " + std::to_string(args.size[0]) +
                       " x " + std::to_string(args.size[1]) + "; drop --size or fix it");
    }
  } else {
    for (int k = 0; k < args.count; ++k) {
      layouts.push_back(generate_city(args.random_seed + static_cast<std::uint64_t>(k), args.size[0],
                                      args.size[1], args.city));
    }
  }
  const auto start = std::chrono::steady_clock::now();
  auto last_report = start;
  auto seconds_since = [](std::chrono::steady_clock::time_point t) {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count();
  };
  auto progress = [&](int done, int total) {
    if (args.quiet) return;
    if (done != total && seconds_since(last_report) < 2.0) return;
    last_report = std::chrono::steady_clock::now();
    const double elapsed = seconds_since(start);
    std::fprintf(stderr, "wind: %d/%d maps, %.1f s, %.3f s/map, about %.0f s left\n", done, total, elapsed,
                 elapsed / done, elapsed / done * (total - done));
  };
  const std::vector<WindStatistics> stats = simulate_wind_maps(
      static_cast<int>(layouts.size()), [&](int k) { return layouts[k]; }, args.options, args.threads, progress);
  std::vector<RiskMap> maps;
  maps.reserve(stats.size());
  for (const auto& s : stats) maps.push_back(s.risk);
  save_maps(args.out, maps);
  if (!args.statistics_out.empty()) write_statistics(args.statistics_out, stats);
  if (!args.layouts_out.empty()) write_layouts(args.layouts_out, layouts);
  if (!args.quiet) {
    std::fprintf(stderr, "wind: wrote %zu %d x %d maps to %s (inflow %.2f m/s at %.1f m, %ld nodes, %ld steps each)\n",
                 maps.size(), maps[0].rows, maps[0].cols, args.out.c_str(), stats[0].inflow_speed,
                 args.options.assessment_height, stats[0].lattice_nodes, stats[0].time_steps);
  }
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<WindArgs>();
  CLI::App* wind = root.add_subcommand(
      "wind", "City wind-flow risk maps: a 2D lattice Boltzmann LES of the slice at the assessment height");
  CLI::Option* layout = wind->add_option("--layout", args->layout_path,
                                         "Layout: MovingAI .map, PGM (gray = height) or text grid of heights (m)");
  CLI::Option* random = wind->add_option("--random-city", args->random_seed,
                                         "Seed of the random city generator (map k uses seed + k)")
                                   ->check(non_negative_integer("--random-city"));
  layout->excludes(random);
  random->excludes(layout);
  CLI::Option* size = wind->add_option("--size", args->size, "Rows,columns of a random city")
                          ->delimiter(',')->expected(2)->capture_default_str();
  wind->add_option("--speed", args->options.speed, "Reference wind speed V (m/s) at --reference-height")
      ->required();
  wind->add_option("--height", args->options.assessment_height,
                   "Assessment height Z (m): roofs at or above it are solid")->required();
  wind->add_option("--direction", args->options.direction_degrees,
                   "Flow direction in degrees: 0 blows towards +y, 90 towards +x")->capture_default_str();
  wind->add_option("--count", args->count, "Number of random cities")->capture_default_str();
  wind->add_option("--out", args->out, "Output .npy, shape (count, rows, cols) float32")->required();
  add_threads_option(wind, args->threads, "Worker threads, one map each (0 = all cores)");
  wind->add_option("--roughness", args->options.roughness_length, "Roughness length z0 of the log law (m)")
      ->capture_default_str();
  wind->add_option("--reference-height", args->options.reference_height, "Height of the --speed (m)")
      ->capture_default_str();
  wind->add_option("--max-airspeed", args->options.risk.max_airspeed, "The drone's maximum airspeed (m/s)")
      ->capture_default_str();
  wind->add_option("--nodes-per-cell", args->options.nodes_per_cell, "Lattice nodes along one map cell")
      ->capture_default_str();
  wind->add_option("--cell-reynolds", args->options.cell_reynolds,
                   "Numerics: inflow speed x cell size / molecular viscosity")->capture_default_str();
  wind->add_option("--vertical-exchange", args->options.vertical_exchange,
                   "Model: relaxation towards the wind aloft per cell-passage time")->capture_default_str();
  wind->add_option("--smagorinsky", args->options.smagorinsky, "Numerics: Smagorinsky constant C_s")
      ->capture_default_str();
  wind->add_option("--lattice-speed", args->options.lattice_speed, "Numerics: inflow speed in lattice units")
      ->capture_default_str();
  wind->add_option("--spinup-passes", args->options.spinup_passes,
                   "Numerics: spin-up flow-throughs of upstream pad + map")->capture_default_str();
  wind->add_option("--averaging-passes", args->options.averaging_passes,
                   "Numerics: statistics over this many flow-throughs of the map")->capture_default_str();
  wind->add_option("--coverage", args->city.footprint_coverage, "Random city: fraction of cells under a roof")
      ->capture_default_str();
  wind->add_option("--median-height", args->city.median_height, "Random city: median building height (m)")
      ->capture_default_str();
  wind->add_option("--pgm-scale", args->file.pgm_metres_per_level, "PGM layouts: metres per gray level")
      ->capture_default_str();
  wind->add_option("--tree-height", args->file.tree_height, "MovingAI layouts: height of 'T' cells (m)")
      ->capture_default_str();
  wind->add_option("--stats-out", args->statistics_out,
                   "Also write (count, 6, rows, cols) float32: mean speed, speed std, TKE, gust, mean u_x, u_y");
  wind->add_option("--layouts-out", args->layouts_out, "Also write the building heights (count, rows, cols)");
  wind->add_flag("--quiet", args->quiet, "No progress on stderr");
  wind->callback([args, layout, random, size] {
    if (layout->count() == 0 && random->count() == 0) {
      throw InputError("wind: give --layout FILE or --random-city SEED");
    }
    run_wind(*args, layout->count() > 0, size->count() > 0);
  });
});

}  // namespace
}  // namespace riskstar
