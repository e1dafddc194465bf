// The wind risk simulator's invariances: empty city, monotone in wind, mirror symmetry, low roofs, rotation.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <vector>

#include "engine/city_layout.h"
#include "engine/errors.h"
#include "engine/wind_simulator.h"

namespace riskstar {
namespace {

CityLayout empty_city(int rows, int cols) {
  CityLayout city;
  city.rows = rows;
  city.cols = cols;
  city.height.assign(static_cast<std::size_t>(rows) * cols, 0.0);
  return city;
}

void add_building(CityLayout& city, int x0, int y0, int sx, int sy, double height) {
  for (int x = x0; x < x0 + sx; ++x)
    for (int y = y0; y < y0 + sy; ++y) city.height[city.index(x, y)] = height;
}

// Small, fast settings: 8 x 8 maps take a fraction of a second each.
WindOptions small_options() {
  WindOptions options;
  options.speed = 6.0;
  options.assessment_height = 30.0;
  return options;
}

TEST(WindSimulator, NoBuildingsGivesUniformLowRisk) {
  const WindStatistics stats = simulate_wind(empty_city(8, 8), small_options());
  const auto [low, high] = std::minmax_element(stats.risk.risk.begin(), stats.risk.risk.end());
  EXPECT_LT(*high, 0.05);
  EXPECT_LT(*high - *low, 1e-3);
  for (double speed : stats.mean_speed) EXPECT_NEAR(speed, stats.inflow_speed, 0.01 * stats.inflow_speed);
  for (double k : stats.tke) EXPECT_LT(k, 1e-4 * stats.inflow_speed * stats.inflow_speed);
}

TEST(WindSimulator, BuildingsAreRiskOneAndOpenCellsStayBelowOne) {
  CityLayout city = empty_city(8, 8);
  add_building(city, 3, 2, 2, 2, 50.0);
  WindOptions options = small_options();
  options.speed = 60.0;  // a storm: open cells saturate but must stay distinguishable from buildings
  const WindStatistics stats = simulate_wind(city, options);
  for (int cell = 0; cell < city.cells(); ++cell) {
    const double r = stats.risk.risk[cell];
    if (city.solid_at(cell, options.assessment_height)) {
      EXPECT_EQ(r, 1.0);
    } else {
      EXPECT_GE(r, 0.0);
      EXPECT_LE(r, options.risk.max_open_risk);
    }
  }
}

TEST(WindSimulator, RiskNeverFallsAsWindRises) {
  CityLayout city = empty_city(8, 8);
  add_building(city, 2, 2, 2, 2, 40.0);
  add_building(city, 5, 4, 1, 2, 35.0);
  std::vector<double> previous(city.cells(), 0.0);
  for (double speed : {1.0, 3.0, 6.0, 12.0}) {
    WindOptions options = small_options();
    options.speed = speed;
    const WindStatistics stats = simulate_wind(city, options);
    for (int cell = 0; cell < city.cells(); ++cell) {
      EXPECT_GE(stats.risk.risk[cell], previous[cell]) << "cell " << cell << " at " << speed << " m/s";
      previous[cell] = stats.risk.risk[cell];
    }
  }
  // And the wakes matter: some open cell is clearly riskier than the free stream at the last speed.
  const double free_stream = simulate_wind(empty_city(8, 8), small_options()).risk.risk[0];
  EXPECT_GT(*std::max_element(previous.begin(), previous.end() - 1), free_stream + 0.05);
}

TEST(WindSimulator, RiskFormulaIsMonotoneInEveryInput) {
  const RiskThresholds thresholds;
  for (double speed = 0.0; speed < 30.0; speed += 1.5) {
    for (double sigma = 0.0; sigma < 6.0; sigma += 0.5) {
      const double k = sigma * sigma;
      const double r = wind_risk(speed, k, sigma, thresholds);
      EXPECT_GE(r, 0.0);
      EXPECT_LE(r, thresholds.max_open_risk);
      EXPECT_GE(wind_risk(speed + 1.5, k, sigma, thresholds), r);
      EXPECT_GE(wind_risk(speed, (sigma + 0.5) * (sigma + 0.5), sigma + 0.5, thresholds), r);
    }
  }
  EXPECT_EQ(wind_risk(0.0, 0.0, 0.0, thresholds), 0.0);
}

TEST(WindSimulator, MirrorSymmetricLayoutGivesMirrorSymmetricMeanField) {
  // Symmetric about the line x = 3.5, which the flow (towards +y) runs along.
  CityLayout city = empty_city(8, 10);
  add_building(city, 3, 2, 2, 2, 40.0);
  add_building(city, 0, 6, 2, 1, 40.0);
  add_building(city, 6, 6, 2, 1, 40.0);
  WindOptions options = small_options();
  options.vertical_exchange = 0.0;  // the wakes shed: the symmetry must survive unsteady flow
  options.averaging_passes = 8.0;   // enough shedding cycles for the mean to converge
  const WindStatistics stats = simulate_wind(city, options);
  double worst = 0.0;
  for (int x = 0; x < city.rows; ++x) {
    for (int y = 0; y < city.cols; ++y) {
      const int here = city.index(x, y), mirror = city.index(city.rows - 1 - x, y);
      worst = std::max(worst, std::abs(stats.mean_speed[here] - stats.mean_speed[mirror]));
      // The spanwise mean velocity changes sign under the mirror.
      worst = std::max(worst, std::abs(stats.mean_velocity_x[here] + stats.mean_velocity_x[mirror]));
    }
  }
  std::printf("mirror asymmetry of the mean field: %.6f of the inflow speed\n", worst / stats.inflow_speed);
  EXPECT_LT(worst, 0.05 * stats.inflow_speed);
}

TEST(WindSimulator, HeightAboveAllRoofsGivesNoWakes) {
  CityLayout city = empty_city(8, 8);
  add_building(city, 2, 2, 3, 2, 25.0);
  add_building(city, 5, 5, 2, 2, 18.0);
  WindOptions options = small_options();
  options.assessment_height = 26.0;  // above every roof
  const WindStatistics above = simulate_wind(city, options);
  const WindStatistics empty = simulate_wind(empty_city(8, 8), options);
  EXPECT_EQ(above.risk.risk, empty.risk.risk);
  options.assessment_height = 20.0;  // now the taller block stands in the slice and sheds a wake
  const WindStatistics below = simulate_wind(city, options);
  EXPECT_EQ(below.risk.risk[city.index(2, 2)], 1.0);
  EXPECT_GT(*std::max_element(below.tke.begin(), below.tke.end()), 100.0 * *std::max_element(above.tke.begin(), above.tke.end()) + 1e-3);
}

TEST(WindSimulator, DirectionNinetyIsTheRotatedLayout) {
  // Flow towards +x over layout L equals flow towards +y over L rotated: L'(x', y') = L(y', n - 1 - x').
  CityLayout city = empty_city(6, 9);
  add_building(city, 1, 2, 2, 1, 40.0);
  add_building(city, 3, 6, 1, 2, 40.0);
  CityLayout rotated = empty_city(city.cols, city.rows);
  for (int x = 0; x < rotated.rows; ++x)
    for (int y = 0; y < rotated.cols; ++y) rotated.height[rotated.index(x, y)] = city.at(y, city.cols - 1 - x);
  WindOptions options = small_options();
  options.direction_degrees = 90.0;
  const WindStatistics turned = simulate_wind(city, options);
  options.direction_degrees = 0.0;
  const WindStatistics straight = simulate_wind(rotated, options);
  for (int x = 0; x < city.rows; ++x)
    for (int y = 0; y < city.cols; ++y)
      EXPECT_EQ(turned.risk.risk[city.index(x, y)], straight.risk.risk[rotated.index(city.cols - 1 - y, x)]);
}

TEST(WindSimulator, ObliqueDirectionRunsAndKeepsBuildings) {
  CityLayout city = empty_city(6, 6);
  add_building(city, 2, 2, 2, 2, 40.0);
  WindOptions options = small_options();
  options.direction_degrees = 30.0;
  const WindStatistics stats = simulate_wind(city, options);
  EXPECT_EQ(stats.risk.risk[city.index(2, 2)], 1.0);
  for (int cell = 0; cell < city.cells(); ++cell) EXPECT_GT(stats.mean_speed[cell] + (stats.risk.risk[cell] == 1.0), 0.0);
}

TEST(WindSimulator, ThreadCountDoesNotChangeTheMaps) {
  WindOptions options = small_options();
  auto layout_of = [](int k) { return generate_city(100 + k, 6, 6); };
  const auto one = simulate_wind_maps(3, layout_of, options, 1);
  const auto two = simulate_wind_maps(3, layout_of, options, 2);
  ASSERT_EQ(one.size(), 3u);
  for (int k = 0; k < 3; ++k) EXPECT_EQ(one[k].risk.risk, two[k].risk.risk);
}

TEST(WindSimulator, LogLawAndBadOptions) {
  EXPECT_DOUBLE_EQ(log_law_speed(5.0, 10.0, 10.0, 1.0), 5.0);
  EXPECT_NEAR(log_law_speed(5.0, 10.0, 100.0, 1.0), 10.0, 1e-12);
  EXPECT_THROW(log_law_speed(5.0, 10.0, 0.5, 1.0), InputError);
  WindOptions options = small_options();
  options.speed = -1.0;
  EXPECT_THROW(simulate_wind(empty_city(4, 4), options), InputError);
  options = small_options();
  options.nodes_per_cell = 1;
  EXPECT_THROW(simulate_wind(empty_city(4, 4), options), InputError);
}

}  // namespace
}  // namespace riskstar
