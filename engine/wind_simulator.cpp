// City wind-flow risk maps: lattice set-up from a layout, spin-up, time statistics, risk per cell.
#include "engine/wind_simulator.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <exception>
#include <limits>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include "engine/cases.h"
#include "engine/errors.h"
#include "engine/wind_lbm.h"

namespace riskstar {

double log_law_speed(double reference_speed, double reference_height, double height, double roughness_length) {
  if (!(roughness_length > 0.0)) {
    throw InputError("wind: roughness length " + exact_number(roughness_length) + " m must be > 0");
  }
  if (!(height > roughness_length) || !(reference_height > roughness_length)) {
    throw InputError("wind: the log law needs heights above the roughness length z0 = " +
                     exact_number(roughness_length) + " m (got height " + exact_number(height) +
                     " m, reference " + exact_number(reference_height) + " m)");
  }
  return reference_speed * std::log(height / roughness_length) / std::log(reference_height / roughness_length);
}

double wind_risk(double mean_speed, double turbulent_kinetic_energy, double speed_std, const RiskThresholds& risk) {
  const double gust = mean_speed + risk.gust_peak_factor * speed_std;
  const double gust_ratio = gust / (risk.gust_ratio_scale * risk.max_airspeed);
  const double fluctuation = std::sqrt(std::max(0.0, turbulent_kinetic_energy));
  const double turbulence_ratio = fluctuation / (risk.turbulence_ratio_scale * risk.max_airspeed);
  // Survival of the two hazards multiplies: staying in control despite the gusts and the buffeting.
  const double survive_gust = std::exp(-std::pow(gust_ratio, risk.gust_exponent));
  const double survive_turbulence = std::exp(-std::pow(turbulence_ratio, risk.turbulence_exponent));
  const double r = 1.0 - survive_gust * survive_turbulence;
  return std::clamp(r, 0.0, risk.max_open_risk);
}

void validate_wind_options(const WindOptions& o) {
  auto require = [](bool ok, const std::string& message) {
    if (!ok) throw InputError("wind: " + message);
  };
  require(std::isfinite(o.speed) && o.speed >= 0.0, "--speed must be a wind speed >= 0 m/s");
  require(std::isfinite(o.assessment_height) && o.assessment_height > 0.0, "--height must be > 0 m");
  require(std::abs(o.direction_degrees) <= 360.0,
          "--direction must be an angle in [-360, 360] degrees (0 blows towards +y, 90 towards +x)");
  require(std::isfinite(o.reference_height) && o.reference_height > 0.0,
          "--reference-height " + exact_number(o.reference_height) + " must be a height > 0 m");
  require(std::isfinite(o.roughness_length) && o.roughness_length > 0.0,
          "--roughness " + exact_number(o.roughness_length) + " must be a length > 0 m");
  log_law_speed(1.0, o.reference_height, o.assessment_height, o.roughness_length);  // throws if z <= z0
  require(std::isfinite(o.risk.max_airspeed) && o.risk.max_airspeed > 0.0,
          "--max-airspeed must be the drone's maximum airspeed, finite and > 0 m/s");
  require(o.risk.gust_ratio_scale > 0.0 && o.risk.turbulence_ratio_scale > 0.0, "risk scales must be > 0");
  require(o.risk.gust_exponent > 0.0 && o.risk.turbulence_exponent > 0.0, "risk exponents must be > 0");
  require(o.risk.gust_peak_factor >= 0.0, "the gust peak factor must be >= 0");
  require(o.risk.max_open_risk > 0.0 && o.risk.max_open_risk < 1.0, "max open-cell risk must be in (0, 1)");
  require(o.nodes_per_cell >= 2 && o.nodes_per_cell <= 64, "--nodes-per-cell must be in [2, 64]");
  require(o.lattice_speed > 0.0 && o.lattice_speed <= 0.2, "the lattice speed must be in (0, 0.2] (Mach < 0.35)");
  require(std::isfinite(o.cell_reynolds) && o.cell_reynolds > 0.0,
          "--cell-reynolds " + exact_number(o.cell_reynolds) + " must be finite and > 0");
  require(o.vertical_exchange >= 0.0 && o.vertical_exchange <= 2.0, "the vertical exchange rate must be in [0, 2]");
  require(o.smagorinsky >= 0.0 && o.smagorinsky <= 0.5, "the Smagorinsky constant must be in [0, 0.5]");
  require(o.pad_upstream >= 1 && o.pad_downstream >= 2 && o.pad_sides >= 0, "padding: upstream >= 1, downstream >= 2, sides >= 0 cells");
  require(o.spinup_passes >= 0.0 && o.averaging_passes > 0.0, "spin-up passes >= 0 and averaging passes > 0");
  require(o.sample_interval >= 1, "the sample interval must be >= 1 step");
}

namespace {

// Where each lattice node lies on the map: the simulation frame has the flow along +i, so the layout
// is rotated into it. Node centres sit half a node inside the cells, so at multiples of 90 degrees
// every cell holds exactly nodes_per_cell^2 nodes and mirror images map to mirror images.
struct Domain {
  int nx = 0, ny = 0;
  double flow_x = 0, flow_y = 0, span_x = 0, span_y = 0;  // unit vectors f (along i) and e (along j), map axes
  std::vector<int> cell_of_node;                         // -1 outside the map
};

double snap(double v) { return std::abs(v) < 1e-12 ? 0.0 : v; }

Domain build_domain(const CityLayout& layout, const WindOptions& o) {
  Domain d;
  const double angle = o.direction_degrees * 3.141592653589793 / 180.0;
  d.flow_x = snap(std::sin(angle));
  d.flow_y = snap(std::cos(angle));
  d.span_x = d.flow_y;
  d.span_y = -d.flow_x;
  double s_min = 1e300, s_max = -1e300, p_min = 1e300, p_max = -1e300;
  for (double cx : {0.0, static_cast<double>(layout.rows)}) {
    for (double cy : {0.0, static_cast<double>(layout.cols)}) {
      const double s = cx * d.flow_x + cy * d.flow_y, p = cx * d.span_x + cy * d.span_y;
      s_min = std::min(s_min, s);
      s_max = std::max(s_max, s);
      p_min = std::min(p_min, p);
      p_max = std::max(p_max, p);
    }
  }
  const int npc = o.nodes_per_cell;
  const double nx = std::ceil((s_max - s_min + o.pad_upstream + o.pad_downstream) * npc - 1e-9);
  const double ny = std::ceil((p_max - p_min + 2.0 * o.pad_sides) * npc - 1e-9);
  // Two copies of 9 float populations, the velocity and the node's cell and flags: about 90 bytes
  // a node. Every worker thread runs its own lattice, so one stays within a few GB.
  constexpr double kBytesPerNode = 90.0, kMaxLatticeBytes = 4e9;
  if (nx * ny * kBytesPerNode > kMaxLatticeBytes) {
    throw InputError("wind: a " + std::to_string(layout.rows) + " x " + std::to_string(layout.cols) +
                     " map at " + std::to_string(npc) + " nodes per cell needs " +
                     std::to_string(static_cast<long long>(nx * ny)) + " lattice nodes (about " +
                     std::to_string(static_cast<int>(std::ceil(nx * ny * kBytesPerNode / 1e9))) +
                     " GB; one simulation may take 4 GB): use a smaller --size or --nodes-per-cell");
  }
  d.nx = static_cast<int>(nx);
  d.ny = static_cast<int>(ny);
  const double s0 = s_min - o.pad_upstream, p0 = p_min - o.pad_sides;
  d.cell_of_node.assign(static_cast<std::size_t>(d.nx) * d.ny, -1);
  for (int i = 0; i < d.nx; ++i) {
    const double s = s0 + (i + 0.5) / npc;
    for (int j = 0; j < d.ny; ++j) {
      const double p = p0 + (j + 0.5) / npc;
      const double map_x = s * d.flow_x + p * d.span_x, map_y = s * d.flow_y + p * d.span_y;
      const int x = static_cast<int>(std::floor(map_x)), y = static_cast<int>(std::floor(map_y));
      if (x >= 0 && x < layout.rows && y >= 0 && y < layout.cols) {
        d.cell_of_node[static_cast<std::size_t>(i) * d.ny + j] = layout.index(x, y);
      }
    }
  }
  return d;
}

}  // namespace

namespace {

// One simulation at o.lattice_speed; empty when the flow goes unstable (checked as it runs, so a
// failed attempt costs little).
std::optional<WindStatistics> simulate_once(const CityLayout& layout, const Domain& domain, const WindOptions& o) {
  const int npc = o.nodes_per_cell;
  LatticeSetup setup;
  setup.nx = domain.nx;
  setup.ny = domain.ny;
  setup.solid.assign(domain.cell_of_node.size(), 0);
  for (std::size_t n = 0; n < domain.cell_of_node.size(); ++n) {
    const int cell = domain.cell_of_node[n];
    setup.solid[n] = cell >= 0 && layout.solid_at(cell, o.assessment_height) ? 1 : 0;
  }
  setup.viscosity = o.lattice_speed * npc / o.cell_reynolds;
  setup.smagorinsky = o.smagorinsky;
  setup.regularized = true;
  setup.relaxation_rate = o.vertical_exchange * o.lattice_speed / npc;
  setup.relaxation_velocity = o.lattice_speed;
  setup.inflow_velocity = o.lattice_speed;
  setup.sponge_nodes = std::min(3, o.pad_downstream) * npc;
  setup.sponge_viscosity = std::max(0.1, setup.viscosity);
  // Step counts in double first: --spinup-passes 1e7 or --lattice-speed 1e-9 wrapped the int count
  // around and ran a few steps without a word (inf too), so counts past int are refused.
  const double map_length = (domain.nx / static_cast<double>(npc)) - o.pad_upstream - o.pad_downstream;
  const auto step_count = [&](double passes, double length, const char* option) {
    const double steps = std::ceil(passes * length * npc / o.lattice_speed);
    if (!(steps <= static_cast<double>(std::numeric_limits<int>::max()))) {
      throw InputError("wind: " + std::string(option) + " " + exact_number(passes) + " at lattice speed " +
                       exact_number(o.lattice_speed) + " is " + exact_number(steps) +
                       " lattice steps, more than 2^31 - 1 (about " +
                       std::to_string(std::numeric_limits<int>::max() / 1000000) +
                       " million); ask for fewer passes or a faster lattice (--lattice-speed)");
    }
    return static_cast<int>(steps);
  };
  const int spinup_steps = step_count(o.spinup_passes, o.pad_upstream + map_length, "--spinup-passes");
  const int averaging_steps =
      std::max(o.sample_interval, step_count(o.averaging_passes, map_length, "--averaging-passes"));
  LatticeBoltzmann2D lattice(setup);
  lattice.initialise(o.lattice_speed, 0.0);
  constexpr int kCheckEvery = 512;  // steps between stability checks
  for (int done = 0; done < spinup_steps; done += kCheckEvery) {
    lattice.advance(std::min(kCheckEvery, spinup_steps - done));
    if (!lattice.finite()) return std::nullopt;
  }

  // Per-node running sums of u, v, u^2, v^2, |u|, |u|^2 (simulation frame, lattice units).
  const std::size_t nodes = domain.cell_of_node.size();
  std::vector<double> sum_u(nodes, 0.0), sum_v(nodes, 0.0), sum_uu(nodes, 0.0), sum_vv(nodes, 0.0);
  std::vector<double> sum_s(nodes, 0.0), sum_ss(nodes, 0.0);
  int samples = 0;
  for (int step = 0; step < averaging_steps; step += o.sample_interval) {
    lattice.advance(o.sample_interval - 1);
    lattice.advance_recording_velocity();
    const auto& ux = lattice.velocity_x();
    const auto& uy = lattice.velocity_y();
    for (std::size_t n = 0; n < nodes; ++n) {
      if (domain.cell_of_node[n] < 0) continue;  // only the map's cells are reported
      const double u = ux[n], v = uy[n];
      const double speed_sq = u * u + v * v;
      sum_u[n] += u;
      sum_v[n] += v;
      sum_uu[n] += u * u;
      sum_vv[n] += v * v;
      sum_s[n] += std::sqrt(speed_sq);
      sum_ss[n] += speed_sq;
    }
    ++samples;
    if (samples % (kCheckEvery / o.sample_interval + 1) == 0 && !lattice.finite()) return std::nullopt;
  }
  if (!lattice.finite()) return std::nullopt;

  WindStatistics stats;
  stats.rows = layout.rows;
  stats.cols = layout.cols;
  const std::size_t cells = layout.cells();
  stats.inflow_speed = log_law_speed(o.speed, o.reference_height, o.assessment_height, o.roughness_length);
  const double to_physical = stats.inflow_speed / o.lattice_speed;  // Reynolds-number independent scaling
  std::vector<double> node_count(cells, 0.0), mean_s(cells, 0.0), var_s(cells, 0.0), tke(cells, 0.0);
  std::vector<double> mean_u(cells, 0.0), mean_v(cells, 0.0);
  for (std::size_t n = 0; n < nodes; ++n) {
    const int cell = domain.cell_of_node[n];
    if (cell < 0 || setup.solid[n]) continue;
    const double mu = sum_u[n] / samples, mv = sum_v[n] / samples, ms = sum_s[n] / samples;
    node_count[cell] += 1.0;
    mean_u[cell] += mu;
    mean_v[cell] += mv;
    mean_s[cell] += ms;
    tke[cell] += 0.5 * (std::max(0.0, sum_uu[n] / samples - mu * mu) + std::max(0.0, sum_vv[n] / samples - mv * mv));
    var_s[cell] += std::max(0.0, sum_ss[n] / samples - ms * ms);
  }
  stats.mean_speed.assign(cells, 0.0);
  stats.speed_std.assign(cells, 0.0);
  stats.tke.assign(cells, 0.0);
  stats.gust_speed.assign(cells, 0.0);
  stats.mean_velocity_x.assign(cells, 0.0);
  stats.mean_velocity_y.assign(cells, 0.0);
  stats.risk.rows = layout.rows;
  stats.risk.cols = layout.cols;
  stats.risk.risk.assign(cells, 1.0);
  for (std::size_t c = 0; c < cells; ++c) {
    if (node_count[c] == 0.0) continue;  // a building (or, rotated, a cell no node centre fell in)
    const double count = node_count[c];
    const double u = mean_u[c] / count, v = mean_v[c] / count;
    stats.mean_velocity_x[c] = to_physical * (u * domain.flow_x + v * domain.span_x);
    stats.mean_velocity_y[c] = to_physical * (u * domain.flow_y + v * domain.span_y);
    stats.mean_speed[c] = to_physical * mean_s[c] / count;
    stats.speed_std[c] = to_physical * std::sqrt(var_s[c] / count);
    stats.tke[c] = to_physical * to_physical * tke[c] / count;
    stats.gust_speed[c] = stats.mean_speed[c] + o.risk.gust_peak_factor * stats.speed_std[c];
    stats.risk.risk[c] = wind_risk(stats.mean_speed[c], stats.tke[c], stats.speed_std[c], o.risk);
  }
  // A cell with no node centre inside it can only occur at oblique angles and tiny nodes_per_cell.
  for (std::size_t c = 0; c < cells; ++c) {
    if (node_count[c] == 0.0 && !layout.solid_at(static_cast<int>(c), o.assessment_height)) {
      throw InputError("wind: map cell " + std::to_string(c) + " received no lattice node; raise --nodes-per-cell");
    }
  }
  stats.lattice_nodes = static_cast<long>(nodes);
  stats.time_steps = lattice.steps_done();
  return stats;
}

}  // namespace

WindStatistics simulate_wind(const CityLayout& layout, const WindOptions& options) {
  validate_wind_options(options);
  if (layout.rows < 1 || layout.cols < 1 || layout.height.size() != static_cast<std::size_t>(layout.cells())) {
    throw InputError("wind: the layout is empty or its heights do not match its size");
  }
  const Domain domain = build_domain(layout, options);
  // The flow in lattice units does not depend on the wind speed (Reynolds-number independence of
  // sharp-edged bluff bodies), so an unstable run is repeated at half the lattice speed: the same
  // physics, less compressible, twice the steps.
  WindOptions attempt = options;
  for (int tries = 0; tries < 3; ++tries) {
    if (std::optional<WindStatistics> stats = simulate_once(layout, domain, attempt)) return *std::move(stats);
    attempt.lattice_speed *= 0.5;
  }
  throw InputError("wind: the flow simulation stayed unstable down to lattice speed " +
                   std::to_string(attempt.lattice_speed * 2) +
                   "; lower the cell Reynolds number or raise the Smagorinsky constant");
}

std::vector<WindStatistics> simulate_wind_maps(int count, const std::function<CityLayout(int)>& layout_of,
                                        const WindOptions& options, int threads,
                                        const std::function<void(int, int)>& progress) {
  validate_wind_options(options);
  if (count < 0) throw InputError("wind: the map count must be >= 0");
  threads = resolve_threads(threads, count);
  std::vector<WindStatistics> maps(count);
  std::atomic<int> next{0};
  std::atomic<bool> failed{false};
  std::mutex lock;
  int done = 0;
  std::exception_ptr first_error;
  auto worker = [&] {
    for (;;) {
      const int k = next.fetch_add(1);
      if (k >= count || failed.load()) return;
      try {
        maps[k] = simulate_wind(layout_of(k), options);
      } catch (...) {
        std::lock_guard<std::mutex> guard(lock);
        if (!first_error) first_error = std::current_exception();
        failed = true;
        return;
      }
      std::lock_guard<std::mutex> guard(lock);
      ++done;
      if (progress) progress(done, count);
    }
  };
  std::vector<std::thread> pool;
  start_threads(pool, threads - 1, [&](int) { worker(); }, [&] { failed = true; });
  worker();
  for (auto& thread : pool) thread.join();
  if (first_error) std::rethrow_exception(first_error);
  return maps;
}

}  // namespace riskstar
