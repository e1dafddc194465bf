// The tiled fused kernel: the whole compact-128 forward pass (cell input, T = 256, d_model 128,
// 4 heads of 32, d_ff 128 to 512) in one launch, for small batches, bf16 operands with float32
// accumulation. Like the row kernel of fused_compact.cuh it is one thread-block cluster of 16 per
// query, but the cluster is a 4 x 4 grid of tiles: block (r, h) holds token rows
// [64 r, 64 r + 64) and head h. It keeps a copy of its rows' whole residual stream, computes
// head h's Q, K and V, the attention of its rows for head h, the whole attention projection of
// its rows (the 4 blocks of a row group compute it alike), column slice h of fc1 and of fc2, and
// exchanges K and V (within a head), the attention output, the FFN hidden and fc2's output
// (within a row group) through distributed shared memory. So each block streams a quarter of the
// weights the row kernel's blocks stream (all of them), and its matmuls have 64 rows, the height
// of a warpgroup MMA. Needs sm_90a (wgmma, clusters of 16). Pairs with cpu_ops::forward_reference;
// CudaTransformer takes it for the configs it supports unless set_fused_tiled(false).
#pragma once

#include <cuda_bf16.h>

#include <string>
#include <vector>

#include "kernels/cuda/fused_compact.cuh"
#include "kernels/transformer_config.h"

namespace riskstar::cuda {

// Token rows a block of the tiled kernel holds: fused_rows_per_block answers this where it
// chose the tiled kernel.
constexpr int kFusedTiledRows = 64;

// Whether the tiled kernel runs this config here (d_model 128, head width 32, d_ff a multiple of
// 128 up to 512, cell input, 256 tokens, an sm_90a device with this binary's sm_90a code, and a
// cluster of 16 that fits). Sets the kernel's attributes, so call it before any capture. *why
// (if given) says what is missing.
bool fused_tiled_fits(const TransformerConfig& config, std::string* why);

// Whether the engine takes the tiled kernel where it fits (off unless RISKSTAR_FUSED_TILED=1, or
// set_fused_tiled(true): it measured slower than the row kernel, bench/HISTORY.md "v32"); for
// models prepared afterwards. Returns the previous setting.
bool fused_tiled_enabled();
bool set_fused_tiled(bool enabled);

// One block's matrices, host pointers in nn.Linear's (out, in) row-major layout.
struct FusedTiledLayer {
  const __nv_bfloat16* qkv;   // (3C, C)
  const __nv_bfloat16* proj;  // (C, C)
  const __nv_bfloat16* fc1;   // (F, C)
  const __nv_bfloat16* fc2;   // (C, F)
};

// The tiled kernel's weight stream: for each head h, for each block, the four matrices it reads
// in order of use (QKV's rows of head h, the whole projection, fc1's rows [h F/4, (h+1) F/4),
// fc2's rows [32 h, 32 h + 32)), each as warpgroup-MMA core matrices (K-major, no swizzle:
// core_matrix_offset in wgmma.cuh). Replaces `stream`.
std::vector<__nv_bfloat16> fused_tiled_weight_stream(const std::vector<FusedTiledLayer>& layers,
                                                     int C, int F);

// The weight ring's slots for this d_ff (3 at d_ff 512), 0 where none fit.
int fused_tiled_ring_slots(int F);

// The phase profile of the tiled kernel: as fused_phase_names / fused_stamp_values.
__host__ __device__ constexpr int fused_tiled_stamp_values(int layers) {
  return (2 + 23 * layers + 3) + 2;
}
std::vector<std::string> fused_tiled_phase_names(int layers);

// risk (B, T), start (B), goal (B) -> out (B, T), device pointers; model.rows_per_block is
// kFusedTiledRows and model.weight_stream fused_tiled_weight_stream's (model.kv_scratch unused).
// False when the launch was refused.
bool launch_fused_tiled_forward(const FusedModel& model, const float* risk, const int* start,
                                const int* goal, int batch, float* out, cudaStream_t stream);

}  // namespace riskstar::cuda
