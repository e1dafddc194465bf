// A 2D lattice Boltzmann flow solver (D2Q9, BGK collision with a Smagorinsky subgrid model).
#pragma once

#include <cstdint>
#include <vector>

namespace riskstar {

// Everything in lattice units (node spacing 1, time step 1). Node (i, j): i is streamwise
// (0 = inflow side), j spanwise; flat index i * ny + j.
struct LatticeSetup {
  int nx = 0;
  int ny = 0;
  std::vector<std::uint8_t> solid;  // (nx, ny); 1 = solid node, halfway bounce-back at its faces
  double viscosity = 0.01;          // molecular kinematic viscosity nu (tau = 3 nu + 1/2)
  double smagorinsky = 0.0;         // Smagorinsky constant C_s (0 = no subgrid model)
  // Regularized BGK (Latt & Chopard 2006): relax only the momentum-flux part of the non-equilibrium,
  // which keeps low-viscosity flows stable; off gives plain BGK.
  bool regularized = false;
  // Streamwise ends: an inflow at i = 0 with velocity (inflow_velocity, 0) and an open outflow at
  // i = nx - 1 held at density 1 (both by non-equilibrium extrapolation), or periodic.
  bool periodic_streamwise = false;
  double inflow_velocity = 0.0;
  // Sides j = 0 and j = ny - 1: free slip (specular reflection, the wall half a node outside).
  double body_force_x = 0.0;        // uniform force density along i (Guo forcing), for channel flows
  // A force rho (relaxation_velocity e_i - u) * relaxation_rate on every fluid node: the momentum
  // exchange of a horizontal slice with the wind above it (0 = none).
  double relaxation_rate = 0.0;
  double relaxation_velocity = 0.0;
  // A sponge in front of the outflow: the viscosity rises linearly over the last `sponge_nodes`
  // columns to `sponge_viscosity`, so eddies leave without reflecting off the open boundary.
  int sponge_nodes = 0;
  double sponge_viscosity = 0.1;
};

class LatticeBoltzmann2D {
 public:
  explicit LatticeBoltzmann2D(LatticeSetup setup);

  // Equilibrium at density 1 and velocity (ux, uy) on every fluid node; solid nodes at rest.
  // `spanwise_kick` adds uy = kick * sin(pi j / ny) * (fraction of the way downstream) to break symmetry.
  void initialise(double ux, double uy, double spanwise_kick = 0.0);

  // Advances `steps` time steps (stream, boundaries, collide).
  void advance(int steps);
  // Advances one step and stores the velocity of every node (0 on solids) for velocity_x/y().
  void advance_recording_velocity();

  int nx() const { return setup_.nx; }
  int ny() const { return setup_.ny; }
  long steps_done() const { return steps_done_; }
  const LatticeSetup& setup() const { return setup_; }
  bool solid(int i, int j) const { return setup_.solid[static_cast<std::size_t>(i) * setup_.ny + j] != 0; }

  // Recorded by the last advance_recording_velocity(), (nx, ny).
  const std::vector<float>& velocity_x() const { return ux_; }
  const std::vector<float>& velocity_y() const { return uy_; }

  // Density at one node from the current populations (mass is conserved by the collision).
  double density(int i, int j) const;
  // Total mass over the fluid nodes.
  double total_mass() const;
  // False once any population is not finite (the run went unstable).
  bool finite() const;

 private:
  void step(bool record_velocity);
  void build_ghost_rows();
  void collide_row(int i, bool record_velocity);

  LatticeSetup setup_;
  std::size_t nodes_ = 0;
  // Populations minus their rest weights (f_q - w_q), structure of arrays: q * nodes + node.
  // Storing the deviation keeps float rounding well below the flow's own variations.
  std::vector<float> current_, next_;
  std::vector<float> ghost_in_, ghost_out_;  // 9 x ny: the rows at i = -1 and i = nx
  std::vector<float> fluid_;                 // 1 on fluid nodes, 0 on solids
  std::vector<float> tau0_per_row_;          // molecular relaxation time per column i (sponge)
  // Bounce-back links: for row i, links_[row_begin_[i] .. row_begin_[i + 1]) as (j, q) pairs where
  // the population q arriving at (i, j) would come from a solid node.
  std::vector<std::uint32_t> row_begin_;
  std::vector<std::uint16_t> link_j_;
  std::vector<std::uint8_t> link_q_;
  std::vector<float> ux_, uy_;
  long steps_done_ = 0;
};

}  // namespace riskstar
