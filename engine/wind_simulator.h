// City wind-flow risk maps: a 2D LBM large-eddy simulation of the slice at the assessment height,
// its time statistics per map cell, and the risk formula (docs/wind.md).
#pragma once

#include <cstdint>
#include <functional>
#include <vector>

#include "engine/city_layout.h"
#include "engine/risk_map.h"

namespace riskstar {

// Fixed thresholds of the risk formula (docs/wind.md). Nothing is rescaled per map, so a stronger
// wind can only raise the risk.
//   gust   U_g = mean speed + gust_peak_factor * (standard deviation of the speed)
//   R_gust = 1 - exp(-(U_g / (gust_ratio_scale * max_airspeed))^gust_exponent)
//   R_turb = 1 - exp(-(sqrt(k) / (turbulence_ratio_scale * max_airspeed))^turbulence_exponent)
//   R      = 1 - (1 - R_gust)(1 - R_turb), capped at max_open_risk; buildings R = 1.
struct RiskThresholds {
  double max_airspeed = 15.0;           // the drone's maximum airspeed, m/s
  double gust_peak_factor = 3.0;        // peak factor of a gust over the mean (wind-engineering ~3-3.5)
  double gust_ratio_scale = 1.0;        // gust / max airspeed where R_gust = 1 - 1/e
  double gust_exponent = 12.0;          // steepness of the gust hazard
  double turbulence_ratio_scale = 0.2;  // rms velocity fluctuation / max airspeed where R_turb = 1 - 1/e
  double turbulence_exponent = 2.0;
  double max_open_risk = 0.999;         // open cells stay below 1: R = 1 means a building
};

struct WindOptions {
  // Wind and site.
  double speed = 5.0;                // reference wind speed V at reference_height, m/s
  double reference_height = 10.0;    // m (the standard anemometer height)
  double assessment_height = 30.0;   // Z: the slice simulated; roofs >= Z are solid, m
  double roughness_length = 1.0;     // z0 of the log law (city centre ~1-2 m, suburbs ~0.3-0.5 m)
  double direction_degrees = 0.0;    // flow direction: 0 blows towards +y, 90 towards +x, ...
  RiskThresholds risk;
  // Numerics (lattice units unless said otherwise).
  int nodes_per_cell = 8;            // lattice nodes along one map cell
  double lattice_speed = 0.1;        // inflow speed in lattice units (Mach 0.17)
  double cell_reynolds = 400.0;      // inflow speed * cell size / molecular viscosity
  // Momentum exchange with the wind above the slice, which a 2D model lacks: every node relaxes
  // towards the inflow velocity at this rate per cell-passage time (cell size / inflow speed).
  // Without it 2D wakes and street jets grow far stronger than in a real, 3D city.
  double vertical_exchange = 0.1;
  double smagorinsky = 0.3;          // Smagorinsky constant C_s (docs/wind.md: why this high)
  int pad_upstream = 3;              // open cells added before the map, along the flow
  int pad_downstream = 5;            // after it (the outflow sponge lies in the last 3)
  int pad_sides = 2;                 // beside it, to keep the free-slip sides off the buildings
  double spinup_passes = 1.0;        // spin-up: flow-throughs of (upstream pad + map)
  double averaging_passes = 2.0;     // statistics: flow-throughs of the map
  int sample_interval = 4;           // steps between velocity samples
};

// The inflow speed at height z by the log law, u(z) = V ln(z / z0) / ln(z_ref / z0).
// Throws InputError unless z and z_ref exceed z0.
double log_law_speed(double reference_speed, double reference_height, double height, double roughness_length);

// Risk of one open cell from its statistics (m/s and m^2/s^2), by the formula above.
double wind_risk(double mean_speed, double turbulent_kinetic_energy, double speed_std, const RiskThresholds& risk);

// Per map cell, physical units; building cells hold 0 and R = 1.
struct WindStatistics {
  int rows = 0;
  int cols = 0;
  std::vector<double> mean_speed;   // time mean of |u|, m/s
  std::vector<double> speed_std;    // standard deviation of |u| in time, m/s
  std::vector<double> tke;          // k = (var u + var v) / 2, m^2/s^2
  std::vector<double> gust_speed;   // mean_speed + gust_peak_factor * speed_std, m/s
  std::vector<double> mean_velocity_x, mean_velocity_y;  // time-mean velocity, map axes, m/s
  RiskMap risk;
  double inflow_speed = 0.0;        // u(Z), m/s
  long lattice_nodes = 0;
  long time_steps = 0;
};

// Checks every option; throws InputError naming the option and its allowed range.
void validate_wind_options(const WindOptions& options);

// One map: simulates the layout's slice at options.assessment_height.
WindStatistics simulate_wind(const CityLayout& layout, const WindOptions& options);

// Many maps on `threads` worker threads (0 = all cores); `layout_of(k)` builds map k's layout in the
// worker, `progress(done, total)` is called under a lock after each map. Maps come back in order and
// each is computed on one thread only, so the result does not depend on the thread count.
std::vector<WindStatistics> simulate_wind_maps(int count, const std::function<CityLayout(int)>& layout_of,
                                        const WindOptions& options, int threads,
                                        const std::function<void(int, int)>& progress = {});

}  // namespace riskstar
