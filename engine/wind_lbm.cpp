// D2Q9 lattice Boltzmann: fused pull-streaming and BGK-Smagorinsky collision, one row at a time.
#include "engine/wind_lbm.h"

#include <algorithm>
#include <bit>
#include <cstdint>
#include <cmath>
#include <cstring>
#include <string>
#include <utility>

#include "engine/errors.h"

namespace riskstar {
namespace {

constexpr int kQ = 9;
// Velocity set: 0 rest, 1-4 axes (E N W S), 5-8 diagonals (NE NW SW SE); first component along i.
constexpr int kCx[kQ] = {0, 1, 0, -1, 0, 1, -1, -1, 1};
constexpr int kCy[kQ] = {0, 0, 1, 0, -1, 1, 1, -1, -1};
constexpr float kCxf[kQ] = {0, 1, 0, -1, 0, 1, -1, -1, 1};
constexpr float kCyf[kQ] = {0, 0, 1, 0, -1, 1, 1, -1, -1};
constexpr int kOpposite[kQ] = {0, 3, 4, 1, 2, 7, 8, 5, 6};
constexpr int kMirrorY[kQ] = {0, 1, 4, 3, 2, 8, 7, 6, 5};  // cy -> -cy: specular reflection at a side
constexpr float kW[kQ] = {4.0f / 9, 1.0f / 9, 1.0f / 9, 1.0f / 9, 1.0f / 9,
                          1.0f / 36, 1.0f / 36, 1.0f / 36, 1.0f / 36};

// Equilibrium minus the rest weights: w_q (rho - 1) + w_q rho (3 c.u + 4.5 (c.u)^2 - 1.5 u.u).
inline void equilibrium_deviation(float rho, float ux, float uy, float* geq) {
  const float usq = 1.5f * (ux * ux + uy * uy);
  const float drho = rho - 1.0f;
  for (int q = 0; q < kQ; ++q) {
    const float cu = 3.0f * (kCxf[q] * ux + kCyf[q] * uy);
    geq[q] = kW[q] * drho + kW[q] * rho * (cu + 0.5f * cu * cu - usq);
  }
}

// sqrt(x) for x >= 0 to float precision (relative error < 2e-7) by three Newton steps on 1/sqrt.
// std::sqrt may set errno, which keeps GCC (without -fno-math-errno) from vectorising the loop.
inline float vector_friendly_sqrt(float x) {
  std::uint32_t bits = std::bit_cast<std::uint32_t>(x);
  bits = 0x5f375a86u - (bits >> 1);
  float y = std::bit_cast<float>(bits);
  const float half = 0.5f * x;
  y = y * (1.5f - half * y * y);
  y = y * (1.5f - half * y * y);
  y = y * (1.5f - half * y * y);
  return x * y;  // 0 for x = 0: y stays finite
}

// The collision of one row of nodes, in place: g[q][j] for j in [0, count).
// Templated so the plain BGK and the unforced cases carry no dead arithmetic in the inner loop.
template <bool kSmagorinsky, bool kForce, bool kRecord, bool kRegularized>
__attribute__((target_clones("avx512f", "avx2", "default"))) void collide(float* const* g, int count, const float* fluid, float tau0, float smag_factor, float force_x,
             float relax_rate, float relax_velocity, float* ux_out, float* uy_out) {
  float* __restrict g0 = g[0];
  float* __restrict g1 = g[1];
  float* __restrict g2 = g[2];
  float* __restrict g3 = g[3];
  float* __restrict g4 = g[4];
  float* __restrict g5 = g[5];
  float* __restrict g6 = g[6];
  float* __restrict g7 = g[7];
  float* __restrict g8 = g[8];
  const float tau0_sq = tau0 * tau0;
  // The nine rows never overlap; GCC ignores __restrict on locals, so say it here.
#pragma GCC ivdep
  for (int j = 0; j < count; ++j) {
    const float f0 = g0[j], f1 = g1[j], f2 = g2[j], f3 = g3[j], f4 = g4[j];
    const float f5 = g5[j], f6 = g6[j], f7 = g7[j], f8 = g8[j];
    const float drho = f0 + f1 + f2 + f3 + f4 + f5 + f6 + f7 + f8;
    const float rho = 1.0f + drho;
    const float inv_rho = 1.0f / rho;
    float jx = f1 - f3 + f5 - f6 - f7 + f8;
    float jy = f2 - f4 + f5 + f6 - f7 - f8;
    float fx = 0.0f, fy = 0.0f;
    if constexpr (kForce) {
      // A uniform force plus a relaxation towards (relax_velocity, 0), evaluated explicitly.
      fx = force_x + relax_rate * (rho * relax_velocity - jx);
      fy = -relax_rate * jy;
      jx += 0.5f * fx;
      jy += 0.5f * fy;
    }
    const float ux = jx * inv_rho;
    const float uy = jy * inv_rho;
    // Equilibrium deviations (see equilibrium_deviation), written out so the loop vectorises.
    const float usq = 1.5f * (ux * ux + uy * uy);
    const float a = rho * (1.0f - usq) - 1.0f;  // rho - 1 - 1.5 rho u.u: the part shared by all q
    const float e0 = (4.0f / 9) * a;
    const float cu1 = 3.0f * ux, cu2 = 3.0f * uy;
    const float cu5 = 3.0f * (ux + uy), cu6 = 3.0f * (uy - ux);
    const float e1 = (1.0f / 9) * (a + rho * (cu1 + 0.5f * cu1 * cu1));
    const float e3 = (1.0f / 9) * (a + rho * (-cu1 + 0.5f * cu1 * cu1));
    const float e2 = (1.0f / 9) * (a + rho * (cu2 + 0.5f * cu2 * cu2));
    const float e4 = (1.0f / 9) * (a + rho * (-cu2 + 0.5f * cu2 * cu2));
    const float e5 = (1.0f / 36) * (a + rho * (cu5 + 0.5f * cu5 * cu5));
    const float e7 = (1.0f / 36) * (a + rho * (-cu5 + 0.5f * cu5 * cu5));
    const float e6 = (1.0f / 36) * (a + rho * (cu6 + 0.5f * cu6 * cu6));
    const float e8 = (1.0f / 36) * (a + rho * (-cu6 + 0.5f * cu6 * cu6));
    float n0 = f0 - e0, n1 = f1 - e1, n2 = f2 - e2, n3 = f3 - e3, n4 = f4 - e4;
    float n5 = f5 - e5, n6 = f6 - e6, n7 = f7 - e7, n8 = f8 - e8;
    float omega;
    if constexpr (kSmagorinsky) {
      // Non-equilibrium momentum flux Pi; tau = (tau0 + sqrt(tau0^2 + 18 sqrt(2) Cs^2 |Pi| / rho)) / 2
      // is the relaxation time whose viscosity nu0 + (Cs dx)^2 |S| matches the strain rate it implies.
      const float diag = n5 + n6 + n7 + n8;
      const float pxx = n1 + n3 + diag;
      const float pyy = n2 + n4 + diag;
      const float pxy = n5 - n6 + n7 - n8;
      const float pi_norm = vector_friendly_sqrt(pxx * pxx + pyy * pyy + 2.0f * pxy * pxy);
      const float tau = 0.5f * (tau0 + vector_friendly_sqrt(tau0_sq + smag_factor * pi_norm * inv_rho));
      omega = 1.0f / tau;
    } else {
      omega = 1.0f / tau0;
    }
    const float keep = 1.0f - omega;
    if constexpr (kRegularized) {
      // Keep only the non-equilibrium part carried by the momentum flux Pi (its second-order Hermite
      // projection): the ghost modes that make BGK blow up near tau = 1/2 are dropped.
      const float diag = n5 + n6 + n7 + n8;
      const float pxx = n1 + n3 + diag;
      const float pyy = n2 + n4 + diag;
      const float pxy = n5 - n6 + n7 - n8;
      const float trace = pxx + pyy;
      n0 = -(2.0f / 3) * trace;
      n1 = n3 = pxx * (1.0f / 3) - pyy * (1.0f / 6);
      n2 = n4 = pyy * (1.0f / 3) - pxx * (1.0f / 6);
      n5 = n7 = trace * (1.0f / 12) + pxy * 0.25f;
      n6 = n8 = trace * (1.0f / 12) - pxy * 0.25f;
    }
    float s0 = e0 + keep * n0, s1 = e1 + keep * n1, s2 = e2 + keep * n2, s3 = e3 + keep * n3;
    float s4 = e4 + keep * n4, s5 = e5 + keep * n5, s6 = e6 + keep * n6, s7 = e7 + keep * n7;
    float s8 = e8 + keep * n8;
    if constexpr (kForce) {
      // Guo forcing: (1 - omega/2) w_q [3 (c - u) + 9 (c.u) c] . F
      const float pre = 1.0f - 0.5f * omega;
      const float uf = ux * fx + uy * fy;
      const float cf5 = fx + fy, du5 = ux + uy, cf6 = fy - fx, du6 = uy - ux;
      s0 += pre * (4.0f / 9) * (-3.0f * uf);
      s1 += pre * (1.0f / 9) * (3.0f * (fx - uf) + 9.0f * ux * fx);
      s3 += pre * (1.0f / 9) * (3.0f * (-fx - uf) + 9.0f * ux * fx);
      s2 += pre * (1.0f / 9) * (3.0f * (fy - uf) + 9.0f * uy * fy);
      s4 += pre * (1.0f / 9) * (3.0f * (-fy - uf) + 9.0f * uy * fy);
      s5 += pre * (1.0f / 36) * (3.0f * (cf5 - uf) + 9.0f * du5 * cf5);
      s7 += pre * (1.0f / 36) * (3.0f * (-cf5 - uf) + 9.0f * du5 * cf5);
      s6 += pre * (1.0f / 36) * (3.0f * (cf6 - uf) + 9.0f * du6 * cf6);
      s8 += pre * (1.0f / 36) * (3.0f * (-cf6 - uf) + 9.0f * du6 * cf6);
    }
    // Solid nodes stay at rest (deviation 0), so anything read from them by mistake is harmless.
    const float keep_node = fluid[j];
    g0[j] = s0 * keep_node;
    g1[j] = s1 * keep_node;
    g2[j] = s2 * keep_node;
    g3[j] = s3 * keep_node;
    g4[j] = s4 * keep_node;
    g5[j] = s5 * keep_node;
    g6[j] = s6 * keep_node;
    g7[j] = s7 * keep_node;
    g8[j] = s8 * keep_node;
    if constexpr (kRecord) {
      ux_out[j] = ux * keep_node;
      uy_out[j] = uy * keep_node;
    }
  }
}

}  // namespace

LatticeBoltzmann2D::LatticeBoltzmann2D(LatticeSetup setup) : setup_(std::move(setup)) {
  const int nx = setup_.nx, ny = setup_.ny;
  if (nx < 3 || ny < 3 || ny > 65535) {
    throw InputError("lattice: " + std::to_string(nx) + " x " + std::to_string(ny) +
                     " nodes; need nx >= 3 and 3 <= ny <= 65535");
  }
  nodes_ = static_cast<std::size_t>(nx) * ny;
  if (setup_.solid.empty()) setup_.solid.assign(nodes_, 0);
  if (setup_.solid.size() != nodes_) {
    throw InputError("lattice: the solid mask has " + std::to_string(setup_.solid.size()) + " nodes, expected " +
                     std::to_string(nodes_));
  }
  if (!(setup_.viscosity > 0.0) || !(setup_.sponge_viscosity > 0.0) || setup_.smagorinsky < 0.0) {
    throw InputError("lattice: viscosities must be > 0 and the Smagorinsky constant >= 0");
  }
  if (std::abs(setup_.inflow_velocity) > 0.3) {
    throw InputError("lattice: inflow velocity " + std::to_string(setup_.inflow_velocity) +
                     " is too compressible; keep |u| <= 0.3 lattice units (Mach 0.5)");
  }
  current_.assign(kQ * nodes_, 0.0f);
  next_.assign(kQ * nodes_, 0.0f);
  ghost_in_.assign(static_cast<std::size_t>(kQ) * ny, 0.0f);
  ghost_out_.assign(static_cast<std::size_t>(kQ) * ny, 0.0f);
  fluid_.resize(nodes_);
  for (std::size_t n = 0; n < nodes_; ++n) fluid_[n] = setup_.solid[n] ? 0.0f : 1.0f;
  ux_.assign(nodes_, 0.0f);
  uy_.assign(nodes_, 0.0f);

  tau0_per_row_.resize(nx);
  const int sponge = setup_.periodic_streamwise ? 0 : std::min(setup_.sponge_nodes, nx);
  for (int i = 0; i < nx; ++i) {
    double nu = setup_.viscosity;
    const int depth = i - (nx - sponge) + 1;  // 1 .. sponge inside the sponge
    if (depth > 0) {
      const double t = static_cast<double>(depth) / sponge;
      nu += (setup_.sponge_viscosity - setup_.viscosity) * t * t;  // quadratic: no sudden step to reflect off
    }
    tau0_per_row_[i] = static_cast<float>(3.0 * nu + 0.5);
  }

  // Bounce-back links. Sources beyond the sides are the specular images (same row, same column).
  row_begin_.assign(nx + 1, 0);
  for (int i = 0; i < nx; ++i) {
    row_begin_[i] = static_cast<std::uint32_t>(link_j_.size());
    for (int j = 0; j < ny; ++j) {
      if (solid(i, j)) continue;
      for (int q = 1; q < kQ; ++q) {
        int r = i - kCx[q];
        if (setup_.periodic_streamwise) r = (r + nx) % nx;
        if (r < 0 || r >= nx) continue;  // a ghost row: never solid
        int c = j - kCy[q];
        if (c < 0 || c >= ny) c = j;
        if (solid(r, c)) {
          link_j_.push_back(static_cast<std::uint16_t>(j));
          link_q_.push_back(static_cast<std::uint8_t>(q));
        }
      }
    }
  }
  row_begin_[nx] = static_cast<std::uint32_t>(link_j_.size());
  initialise(setup_.inflow_velocity, 0.0);
}

void LatticeBoltzmann2D::initialise(double ux, double uy, double spanwise_kick) {
  const int nx = setup_.nx, ny = setup_.ny;
  float geq[kQ];
  for (int i = 0; i < nx; ++i) {
    for (int j = 0; j < ny; ++j) {
      const std::size_t n = static_cast<std::size_t>(i) * ny + j;
      const double kick = spanwise_kick * std::sin(3.141592653589793 * (j + 0.5) / ny) * (i + 0.5) / nx;
      equilibrium_deviation(1.0f, static_cast<float>(ux), static_cast<float>(uy + kick), geq);
      for (int q = 0; q < kQ; ++q) current_[q * nodes_ + n] = setup_.solid[n] ? 0.0f : geq[q];
    }
  }
  steps_done_ = 0;
}

void LatticeBoltzmann2D::build_ghost_rows() {
  const int nx = setup_.nx, ny = setup_.ny;
  float g[kQ], geq_here[kQ], geq_target[kQ];
  const float inflow = static_cast<float>(setup_.inflow_velocity);
  for (int side = 0; side < 2; ++side) {
    const int i = side == 0 ? 0 : nx - 1;
    float* ghost = side == 0 ? ghost_in_.data() : ghost_out_.data();
    for (int j = 0; j < ny; ++j) {
      const std::size_t n = static_cast<std::size_t>(i) * ny + j;
      float drho = 0.0f, jx = 0.0f, jy = 0.0f;
      for (int q = 0; q < kQ; ++q) {
        g[q] = current_[q * nodes_ + n];
        drho += g[q];
        jx += kCxf[q] * g[q];
        jy += kCyf[q] * g[q];
      }
      const float rho = 1.0f + drho;
      const float ux = jx / rho, uy = jy / rho;
      // Non-equilibrium extrapolation: the ghost keeps the neighbour's non-equilibrium part and
      // takes the prescribed velocity (inflow, density free) or density (outflow, velocity free).
      equilibrium_deviation(rho, ux, uy, geq_here);
      if (side == 0) equilibrium_deviation(rho, inflow, 0.0f, geq_target);
      else equilibrium_deviation(1.0f, ux, uy, geq_target);
      if (setup_.solid[n] != 0) {
        // A solid node on the boundary has no populations to extrapolate: use the target state.
        equilibrium_deviation(1.0f, side == 0 ? inflow : 0.0f, 0.0f, geq_target);
        for (int q = 0; q < kQ; ++q) ghost[q * ny + j] = geq_target[q];
        continue;
      }
      for (int q = 0; q < kQ; ++q) ghost[q * ny + j] = geq_target[q] + (g[q] - geq_here[q]);
    }
  }
}

void LatticeBoltzmann2D::step(bool record_velocity) {
  const int nx = setup_.nx, ny = setup_.ny;
  const bool periodic = setup_.periodic_streamwise;
  if (!periodic) build_ghost_rows();
  auto source_row = [&](int q, int r) -> const float* {
    if (periodic) r = (r + nx) % nx;
    if (r < 0) return ghost_in_.data() + static_cast<std::size_t>(q) * ny;
    if (r >= nx) return ghost_out_.data() + static_cast<std::size_t>(q) * ny;
    return current_.data() + q * nodes_ + static_cast<std::size_t>(r) * ny;
  };
  for (int i = 0; i < nx; ++i) {
    const std::size_t row = static_cast<std::size_t>(i) * ny;
    float* dst[kQ];
    for (int q = 0; q < kQ; ++q) {
      dst[q] = next_.data() + q * nodes_ + row;
      const int r = i - kCx[q];
      const float* src = source_row(q, r);
      if (kCy[q] == 0) {
        std::memcpy(dst[q], src, sizeof(float) * ny);
      } else if (kCy[q] == 1) {
        std::memcpy(dst[q] + 1, src, sizeof(float) * (ny - 1));
        dst[q][0] = source_row(kMirrorY[q], r)[0];
      } else {
        std::memcpy(dst[q], src + 1, sizeof(float) * (ny - 1));
        dst[q][ny - 1] = source_row(kMirrorY[q], r)[ny - 1];
      }
    }
    // Halfway bounce-back: what would come from a solid node is what this node sent towards it.
    for (std::uint32_t l = row_begin_[i]; l < row_begin_[i + 1]; ++l) {
      const int q = link_q_[l], j = link_j_[l];
      dst[q][j] = current_[kOpposite[q] * nodes_ + row + j];
    }
    const float tau0 = tau0_per_row_[i];
    const float smag = static_cast<float>(18.0 * std::sqrt(2.0) * setup_.smagorinsky * setup_.smagorinsky);
    const float force = static_cast<float>(setup_.body_force_x);
    float* ux = record_velocity ? ux_.data() + row : nullptr;
    float* uy = record_velocity ? uy_.data() + row : nullptr;
    const float* fluid = fluid_.data() + row;
    const float relax = static_cast<float>(setup_.relaxation_rate);
    const float relax_u = static_cast<float>(setup_.relaxation_velocity);
    const bool smagorinsky = setup_.smagorinsky > 0.0;
    const bool forced = setup_.body_force_x != 0.0 || setup_.relaxation_rate != 0.0;
    // One instantiation per combination: the inner loop has no branches and vectorises.
    const int variant = (smagorinsky ? 8 : 0) + (forced ? 4 : 0) + (record_velocity ? 2 : 0) +
                        (setup_.regularized ? 1 : 0);
    switch (variant) {
#define RISKSTAR_COLLIDE_CASE(n)                                                                           \
  case n:                                                                                                 \
    collide<(n & 8) != 0, (n & 4) != 0, (n & 2) != 0, (n & 1) != 0>(dst, ny, fluid, tau0, smag, force, relax, relax_u, ux, uy); \
    break;
      RISKSTAR_COLLIDE_CASE(0) RISKSTAR_COLLIDE_CASE(1) RISKSTAR_COLLIDE_CASE(2) RISKSTAR_COLLIDE_CASE(3)
      RISKSTAR_COLLIDE_CASE(4) RISKSTAR_COLLIDE_CASE(5) RISKSTAR_COLLIDE_CASE(6) RISKSTAR_COLLIDE_CASE(7)
      RISKSTAR_COLLIDE_CASE(8) RISKSTAR_COLLIDE_CASE(9) RISKSTAR_COLLIDE_CASE(10) RISKSTAR_COLLIDE_CASE(11)
      RISKSTAR_COLLIDE_CASE(12) RISKSTAR_COLLIDE_CASE(13) RISKSTAR_COLLIDE_CASE(14) RISKSTAR_COLLIDE_CASE(15)
#undef RISKSTAR_COLLIDE_CASE
    }
  }
  std::swap(current_, next_);
  ++steps_done_;
}

void LatticeBoltzmann2D::advance(int steps) {
  for (int s = 0; s < steps; ++s) step(false);
}

void LatticeBoltzmann2D::advance_recording_velocity() { step(true); }

double LatticeBoltzmann2D::density(int i, int j) const {
  const std::size_t n = static_cast<std::size_t>(i) * setup_.ny + j;
  double drho = 0.0;
  for (int q = 0; q < kQ; ++q) drho += current_[q * nodes_ + n];
  return 1.0 + drho;
}

double LatticeBoltzmann2D::total_mass() const {
  double mass = 0.0;
  for (std::size_t n = 0; n < nodes_; ++n) {
    if (setup_.solid[n]) continue;
    double rho = 1.0;
    for (int q = 0; q < kQ; ++q) rho += current_[q * nodes_ + n];
    mass += rho;
  }
  return mass;
}

bool LatticeBoltzmann2D::finite() const {
  for (float v : current_)
    if (!std::isfinite(v)) return false;
  return true;
}

}  // namespace riskstar
