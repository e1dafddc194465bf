// The pre-norm FFN sublayer in one launch, for large batches of compact models (bf16):
//   x += fc2(relu(fc1(bf16(LN2(x))))) + fc2_bias,
// then, optionally, the next LayerNorm of the new x: the next block's LN1 (bf16 out, the QKV
// matmul's operand) or ln_f (float32, in place, before the mean-pool). The hidden activations
// never leave registers, and the LayerNorms need no launch of their own: per token the sublayer
// reads and writes the float32 stream once (1 KB at d_model 128), where LN2 + fc1 + fc2 + LN1
// as four kernels move 4 KB. Pairs with cpu_ops::layernorm + cpu_ops::ffn + the residual add
// (and cpu_ops::layernorm again for the next norm).
//
// Rounding points are the per-op bf16 path's: LN2 in float32 rounded to bf16 once, the hidden
// relu(acc + bias) rounded to bf16, x + (acc + bias) in float32, the next norm in float32.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <string>

namespace riskstar::cuda {

enum class FfnNextNorm {
  none,          // x only
  bf16_normed,   // next_normed = bf16(LN(x) * weight + bias): the next block's LN1
  float32_in_place,  // x = LN(x) * weight + bias: ln_f before the pool
};

// Which kernel runs the sublayer: automatic takes the warpgroup (wgmma) kernel where
// fused_ffn_wgmma_available() and RISKSTAR_FUSED_FFN_WGMMA=1 (opt-in: 6% faster than mma.sync on an
// H200, where the per-op FFN beat both; bench/HISTORY.md "v9 and v10 measured"), else the mma.sync
// one.
enum class FusedFfnKernel { automatic, mma_sync, wgmma };

struct FusedFfnArgs {
  float* x = nullptr;  // (rows, C) float32, read and written
  const float* ln_weight = nullptr;  // LN2 (C)
  const float* ln_bias = nullptr;
  float eps = 1e-5f;
  const __nv_bfloat16* fc1_weight = nullptr;  // (F, C), nn.Linear's layout
  const __nv_bfloat16* fc1_bias = nullptr;    // (F)
  const __nv_bfloat16* fc2_weight = nullptr;  // (C, F)
  const float* fc2_bias = nullptr;            // (C)
  FfnNextNorm next = FfnNextNorm::none;
  const float* next_weight = nullptr;  // (C)
  const float* next_bias = nullptr;
  __nv_bfloat16* next_normed = nullptr;  // (rows, C) for bf16_normed
  int rows = 0, channels = 0, d_ff = 0;
  FusedFfnKernel kernel = FusedFfnKernel::automatic;
  // Optional, warpgroup kernel and d_model 128 only: the attention sublayer's output projection first,
  // x += attention proj_weight^T + proj_bias (the per-op path's proj matmul), so that LN2 reads
  // the new x from registers and x crosses device memory once for both sublayers.
  const __nv_bfloat16* attention = nullptr;    // (rows, C)
  const __nv_bfloat16* proj_weight = nullptr;  // (C, C), nn.Linear's layout
  const float* proj_bias = nullptr;            // (C)
};

// Whether the fused FFN runs this shape on the current device: d_model 128 or 256, d_ff a
// multiple of 64, rows a multiple of 16, compute capability 8.0 or more, and the shared memory
// the variant needs. Otherwise false with *why saying which rule failed.
bool fused_ffn_supports(int rows, int channels, int d_ff, std::string* why = nullptr);

// Whether the warpgroup kernel can run here: a compute capability 9.0 device and this binary
// built with its sm_90a code.
bool fused_ffn_wgmma_available();

// Whether FusedFfnKernel::automatic takes the warpgroup kernel: it is available and
// RISKSTAR_FUSED_FFN_WGMMA=1 asks for it.
bool fused_ffn_wgmma_chosen();

// Whether the warpgroup kernel should also take the attention projection at d_model 128
// (FusedFfnArgs::attention): RISKSTAR_FUSED_FFN_PROJECTION is not 0.
bool fused_ffn_projection_allowed();

// Enqueues the sublayer on `stream` (capturable). Throws std::invalid_argument for a shape
// fused_ffn_supports refuses, a next norm without its buffers, or the warpgroup kernel (asked for,
// or needed by a projection) where it is not available.
void launch_fused_ffn(const FusedFfnArgs& args, cudaStream_t stream);

}  // namespace riskstar::cuda
