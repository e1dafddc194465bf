// The attention sublayer's end and the next norm in one launch, on the bf16 residual stream of
// large batches of compact models (d_model 128 or 256):
//   x = bf16(x + attention proj_weight^T + proj_bias);  normed = bf16(LN2(x)).
// Per token it reads attention and x once and writes x and normed once. The per-op pair it
// replaces (the proj matmul adding onto x in its epilogue, then the LayerNorm kernel) reads x a
// second time: 0.54 GB a block at compact-256 and 4096 queries, about 1/26 of the block's
// traffic. Pairs with cpu_ops::linear, the residual add rounded to bf16, then cpu_ops::layernorm.
//
// Rounding points are the per-op bf16 path's: the sum x + (product + bias) in float32 rounded to
// bf16 once, LN2's statistics over the rounded values in float32, normed rounded once.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <string>

namespace riskstar::cuda {

struct ProjectionNormArgs {
  const __nv_bfloat16* attention = nullptr;    // (rows, C)
  const __nv_bfloat16* proj_weight = nullptr;  // (C, C), nn.Linear's layout
  const __nv_bfloat16* proj_bias = nullptr;    // (C)
  __nv_bfloat16* x = nullptr;                  // (rows, C), read and written
  const float* ln_weight = nullptr;            // (C)
  const float* ln_bias = nullptr;              // (C)
  float eps = 1e-5f;
  __nv_bfloat16* normed = nullptr;             // (rows, C)
  int rows = 0, channels = 0;
};

// Whether the kernel runs this shape on the current device: d_model 128 or 256, rows > 0,
// compute capability 8.0 or more and the shared memory it needs. Otherwise false with *why
// saying which rule failed.
bool projection_norm_supports(int rows, int channels, std::string* why = nullptr);

// Enqueues the kernel on `stream` (capturable). Throws std::invalid_argument for a shape
// projection_norm_supports refuses or a pointer that is missing or not 16-byte aligned.
void launch_projection_norm(const ProjectionNormArgs& args, cudaStream_t stream);

}  // namespace riskstar::cuda
