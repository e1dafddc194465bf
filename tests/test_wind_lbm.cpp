// Validation of the lattice Boltzmann solver: Poiseuille channel flow and square-cylinder shedding.
#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <vector>

#include "engine/errors.h"
#include "engine/wind_lbm.h"

namespace riskstar {
namespace {

// A body-force-driven periodic channel between bounce-back walls; returns the worst deviation of the
// velocity from the analytic parabola, relative to its peak, and the viscosity fitted to the profile.
struct PoiseuilleResult {
  double worst_relative_error = 0.0;
  double fitted_viscosity = 0.0;
};

PoiseuilleResult run_poiseuille(int width, double viscosity, double peak_velocity, double smagorinsky) {
  LatticeSetup setup;
  setup.nx = 3;
  setup.ny = width + 2;  // a solid row on each side; the walls lie half a node inside them
  setup.solid.assign(static_cast<std::size_t>(setup.nx) * setup.ny, 0);
  for (int i = 0; i < setup.nx; ++i) {
    setup.solid[i * setup.ny] = 1;
    setup.solid[i * setup.ny + setup.ny - 1] = 1;
  }
  setup.viscosity = viscosity;
  setup.smagorinsky = smagorinsky;
  setup.periodic_streamwise = true;
  setup.body_force_x = 8.0 * viscosity * peak_velocity / (width * width);
  LatticeBoltzmann2D lattice(setup);
  lattice.initialise(0.0, 0.0);
  // Diffusive time scale width^2 / (pi^2 nu); 12 of them leave e^-12 of the start-up transient.
  const int steps = static_cast<int>(12.0 * width * width / (9.8696 * viscosity));
  lattice.advance(steps);
  lattice.advance_recording_velocity();
  PoiseuilleResult result;
  double sum_u = 0.0;
  for (int j = 1; j <= width; ++j) {
    const double y = j - 0.5;  // distance from the lower wall
    const double exact = setup.body_force_x / (2.0 * viscosity) * y * (width - y);
    const double u = lattice.velocity_x()[1 * setup.ny + j];
    result.worst_relative_error = std::max(result.worst_relative_error, std::abs(u - exact) / peak_velocity);
    sum_u += u;
  }
  // Mean velocity of the parabola is F H^2 / (12 nu): solve for nu.
  const double mean_u = sum_u / width;
  result.fitted_viscosity = setup.body_force_x * width * width / (12.0 * mean_u);
  return result;
}

TEST(WindLattice, PoiseuilleProfileWithinOnePercent) {
  for (double viscosity : {1.0 / 6.0, 0.05}) {
    const PoiseuilleResult result = run_poiseuille(32, viscosity, 0.05, 0.0);
    std::printf("Poiseuille, 32 nodes, nu = %.4f: worst error %.4f%% of the peak, fitted nu / nu = %.5f\n",
                viscosity, 100.0 * result.worst_relative_error, result.fitted_viscosity / viscosity);
    EXPECT_LT(result.worst_relative_error, 0.01) << "nu = " << viscosity;
    EXPECT_NEAR(result.fitted_viscosity / viscosity, 1.0, 0.01) << "nu = " << viscosity;
  }
}

TEST(WindLattice, SmagorinskyIsInactiveInLaminarShear) {
  // Weak uniform shear: the subgrid viscosity (Cs dx)^2 |S| is 1e-4 of nu, the profile unchanged.
  const PoiseuilleResult result = run_poiseuille(32, 0.1, 0.01, 0.1);
  EXPECT_LT(result.worst_relative_error, 0.01);
}

TEST(WindLattice, MassIsConservedInAClosedChannel) {
  LatticeSetup setup;
  setup.nx = 8;
  setup.ny = 12;
  setup.solid.assign(96, 0);
  setup.solid[4 * 12 + 6] = 1;
  setup.periodic_streamwise = true;
  setup.viscosity = 0.02;
  setup.smagorinsky = 0.15;
  LatticeBoltzmann2D lattice(setup);
  lattice.initialise(0.05, 0.0, 0.02);
  const double before = lattice.total_mass();
  lattice.advance(500);
  EXPECT_NEAR(lattice.total_mass() / before, 1.0, 1e-5);
  EXPECT_TRUE(lattice.finite());
}

// Flow past a square cylinder of side `side` nodes at Reynolds number 100 (nu = U D / Re),
// free-slip sides `width_in_sides` D apart, uniform inflow. Returns the Strouhal number f D / U from
// the upward zero crossings of the transverse velocity 3 D behind the cylinder.
// U = 0.05 (Mach 0.09): at U = 0.1 the same set-up gives St 0.159, compressibility shows at that Mach.
double measure_strouhal(int side, int width_in_sides, int periods_to_measure) {
  const double velocity = 0.05;
  const int upstream = 6 * side, downstream = 14 * side, width = width_in_sides * side;
  LatticeSetup setup;
  setup.nx = upstream + side + downstream;
  setup.ny = width;
  setup.solid.assign(static_cast<std::size_t>(setup.nx) * setup.ny, 0);
  const int j0 = (width - side) / 2;
  for (int i = upstream; i < upstream + side; ++i)
    for (int j = j0; j < j0 + side; ++j) setup.solid[i * setup.ny + j] = 1;
  setup.viscosity = velocity * side / 100.0;
  setup.inflow_velocity = velocity;
  setup.sponge_nodes = 3 * side;
  LatticeBoltzmann2D lattice(setup);
  lattice.initialise(velocity, 0.0, 0.02);  // the kick starts the shedding early
  const double period_guess = side / (0.14 * velocity);
  lattice.advance(static_cast<int>(8 * period_guess));  // establish the shedding
  const int probe = (upstream + side + 3 * side) * setup.ny + width / 2;
  std::vector<double> signal;
  const int steps = static_cast<int>((periods_to_measure + 1) * period_guess);
  for (int s = 0; s < steps; ++s) {
    lattice.advance_recording_velocity();
    signal.push_back(lattice.velocity_y()[probe]);
  }
  double mean = 0.0;
  for (double v : signal) mean += v;
  mean /= signal.size();
  std::vector<double> crossings;
  for (std::size_t t = 1; t < signal.size(); ++t) {
    const double a = signal[t - 1] - mean, b = signal[t] - mean;
    if (a < 0.0 && b >= 0.0) crossings.push_back(t - 1 + a / (a - b));
  }
  if (crossings.size() < 3 || !lattice.finite()) return 0.0;
  const double period = (crossings.back() - crossings.front()) / (crossings.size() - 1);
  return side / (period * velocity);
}

TEST(WindLattice, SquareCylinderStrouhalAtRe100ReducedResolution) {
  // 8 nodes across the cylinder, blockage 1/20 (as in Sohankar et al. 1998, St = 0.146 at Re = 100).
  // The full-resolution run (DISABLED_ below, 20 nodes) is in docs/wind.md.
  const double strouhal = measure_strouhal(8, 20, 4);
  std::printf("square cylinder, D = 8 nodes, blockage 1/20, Re = 100: St = %.4f\n", strouhal);
  EXPECT_NEAR(strouhal, 0.145, 0.012);
}

TEST(WindLattice, DISABLED_SquareCylinderStrouhalAtRe100FullResolution) {
  const auto start = std::chrono::steady_clock::now();
  const double strouhal = measure_strouhal(20, 20, 8);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::printf("square cylinder, D = 20 nodes, blockage 1/20, Re = 100: St = %.4f (%.1f s)\n", strouhal, seconds);
  EXPECT_NEAR(strouhal, 0.145, 0.01);
}

TEST(WindLattice, RejectsImpossibleSetups) {
  LatticeSetup setup;
  setup.nx = 2;
  setup.ny = 10;
  EXPECT_THROW(LatticeBoltzmann2D{setup}, InputError);
  setup.nx = 10;
  setup.inflow_velocity = 0.5;
  EXPECT_THROW(LatticeBoltzmann2D{setup}, InputError);
}

}  // namespace
}  // namespace riskstar
