// Whether our kernels go out as programmatic dependent launches (dependent_launch.cuh): on by
// default on compute capability 9.0 devices; RISKSTAR_CUDA_PDL=0 turns them off at start-up.
// Launched kernel by kernel (no graph), the paper configuration's pass at one query took
// 6.5-6.9% less with them (two rounds: 339.4 / 334.5 against 362.9 / 359.3 us), at 8 queries
// 1.8-1.9% less, compact-256's single query 3.0-4.9% less; the single-query graphs and 512
// queries did not move (H100, bench/HISTORY.md "v29"). Process-wide; set it before launching,
// not while kernels are being enqueued on other threads, and before a CudaTransformer captures
// its single-query graph (the graph keeps the launches it captured).
#pragma once

namespace riskstar::cuda {

bool set_dependent_launches(bool enabled);  // returns the setting it replaces
// The setting, and a compute capability 9.0 device or newer.
bool dependent_launches_enabled();

}  // namespace riskstar::cuda
