// Speed of the wind simulator: one 16 x 16 random-city map per iteration, and the raw lattice update rate.
#include <benchmark/benchmark.h>

#include "engine/city_layout.h"
#include "engine/wind_lbm.h"
#include "engine/wind_simulator.h"

namespace riskstar {
namespace {

// Seconds per map at the defaults (reference condition of docs/wind.md); cities cycle through 8 seeds.
void BM_WindMap16x16(benchmark::State& state) {
  WindOptions options;
  options.speed = 5.0;
  options.assessment_height = 30.0;
  std::uint64_t seed = 1000;
  long nodes_times_steps = 0;
  for (auto _ : state) {
    const WindStatistics stats = simulate_wind(generate_city(seed++ % 8 + 1000, 16, 16), options);
    benchmark::DoNotOptimize(stats.risk.risk.data());
    nodes_times_steps += stats.lattice_nodes * stats.time_steps;
  }
  state.counters["MLUPS"] = benchmark::Counter(static_cast<double>(nodes_times_steps) / 1e6, benchmark::Counter::kIsRate);
}
BENCHMARK(BM_WindMap16x16)->Unit(benchmark::kMillisecond)->MeasureProcessCPUTime();

// Lattice updates per second on the 16 x 16 map's domain (192 x 160 nodes), by collision variant.
void BM_LatticeStep(benchmark::State& state) {
  LatticeSetup setup;
  setup.nx = 192;
  setup.ny = 160;
  setup.solid.assign(static_cast<std::size_t>(setup.nx) * setup.ny, 0);
  for (int i = 60; i < 76; ++i)
    for (int j = 70; j < 86; ++j) setup.solid[i * setup.ny + j] = 1;
  setup.viscosity = 0.002;
  setup.inflow_velocity = 0.1;
  setup.sponge_nodes = 24;
  setup.smagorinsky = state.range(0) ? 0.3 : 0.0;
  setup.regularized = state.range(0) != 0;
  setup.relaxation_rate = state.range(0) ? 0.00125 : 0.0;
  setup.relaxation_velocity = 0.1;
  LatticeBoltzmann2D lattice(setup);
  for (auto _ : state) lattice.advance(100);
  state.counters["MLUPS"] = benchmark::Counter(100.0 * setup.nx * setup.ny * state.iterations() / 1e6,
                                               benchmark::Counter::kIsRate);
}
BENCHMARK(BM_LatticeStep)->Arg(0)->Arg(1)->ArgName("city_model")->Unit(benchmark::kMillisecond)->MeasureProcessCPUTime();

}  // namespace
}  // namespace riskstar

BENCHMARK_MAIN();
