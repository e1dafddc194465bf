// A pre-norm LayerNorm as the prologue of the matmul it feeds, on the bf16 residual stream
// (sm_90a warpgroup MMAs):
//   out = epilogue(bf16(LN(x) * ln_weight + ln_bias) weight^T + bias),  epilogue: none or ReLU,
// in place of the LayerNorm kernel that writes the normed rows and the cuBLASLt matmul that reads
// them back: LN1 + QKV and LN2 + fc1 of each block. The normed rows never reach device memory
// (at compact-256 and 4096 queries, 1.07 GB of the 14.2 GB a block moves, twice a block).
// Pairs with cpu_ops::layernorm, rounded to bf16, then cpu_ops::linear or cpu_ops::linear_relu.
//
// Rounding points are the per-op path's: LN in float32 (sum, then centred squares) rounded to
// bf16 once, products accumulated in float32, bias added in float32, the output rounded to bf16.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <string>

namespace riskstar::cuda {

struct NormMatmulArgs {
  const __nv_bfloat16* x = nullptr;  // (rows, C): the bf16 residual stream, read only
  const float* ln_weight = nullptr;  // (C)
  const float* ln_bias = nullptr;    // (C)
  float eps = 1e-5f;
  const __nv_bfloat16* weight_image = nullptr;  // (N, C) as prepare_norm_matmul_weight laid it out
  const __nv_bfloat16* bias = nullptr;          // (N), or nullptr for none
  bool relu = false;
  __nv_bfloat16* out = nullptr;  // (rows, N), row-major
  int rows = 0, channels = 0, outputs = 0;
};

// Whether the kernel runs this shape here: d_model 128 or 256, N a multiple of 64 up to 2048, a
// compute capability 9.0 device and a binary built with sm_90a. Otherwise false, with *why
// saying which rule failed. Answers the device question once: call it before any graph capture.
bool norm_matmul_supports(int channels, int outputs, std::string* why = nullptr);

// The weight (N, C), nn.Linear's layout, in the order the kernel's ring reads it: tiles of 64
// output columns x 64 channels, each 8 KB of core matrices, column tile by column tile, with the
// channels in the kernel's permuted order. `image` holds N * C elements. Enqueued on `stream`; once per weight, at model load.
void prepare_norm_matmul_weight(const __nv_bfloat16* weight, int outputs, int channels,
                                __nv_bfloat16* image, cudaStream_t stream);

// Enqueues the normed matmul on `stream` (capturable). Throws std::invalid_argument for a shape or
// device norm_matmul_supports refuses, or a missing operand.
void launch_norm_matmul(const NormMatmulArgs& args, cudaStream_t stream);

}  // namespace riskstar::cuda
