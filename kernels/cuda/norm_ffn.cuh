// The pre-norm FFN sublayer in one kernel on the bf16 residual stream (sm_90a warpgroup MMAs):
//   x += fc2(bf16(relu(bf16(LN2(x)) fc1^T + fc1_bias))) + fc2_bias,  in place,
// in place of the LayerNorm kernel, the fc1 matmul (bias + ReLU) and the fc2 matmul (+= x) of the
// per-op path. Neither the normed rows nor the hidden activations reach device memory: at
// compact-256 and 4096 queries the hidden alone is 2.1 GB written and read back a block.
// Pairs with cpu_ops::layernorm rounded to bf16, cpu_ops::linear_relu rounded to bf16, then
// cpu_ops::linear and the residual add.
//
// Rounding points are the per-op bf16 path's: LN in float32 (sum, then centred squares) rounded
// to bf16 once, fc1 accumulated in float32 plus its bias, ReLU, rounded to bf16; fc2 accumulated in
// float32 onto x + fc2_bias (float32), the new x rounded to bf16 once. The float32 sums run in
// another order than cuBLASLt's, so results match the per-op path to rounding, not bit for bit.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstddef>
#include <string>

namespace riskstar::cuda {

struct NormFfnArgs {
  __nv_bfloat16* x = nullptr;        // (rows, C): the bf16 residual stream, read and written
  const float* ln_weight = nullptr;  // LN2 (C)
  const float* ln_bias = nullptr;
  float eps = 1e-5f;
  const __nv_bfloat16* weight_image = nullptr;  // prepare_norm_ffn_weights' image of fc1 and fc2
  const __nv_bfloat16* fc1_bias = nullptr;      // (F)
  const __nv_bfloat16* fc2_bias = nullptr;      // (C)
  int rows = 0, channels = 0, d_ff = 0;
};

// Whether the kernel runs this shape here: d_model 128 or 256, d_ff a multiple of 64 up to 2048, a
// compute capability 9.0 device and a binary built with sm_90a. Otherwise false, with *why saying
// which rule failed. Answers the device question once: call it before any graph capture.
bool norm_ffn_supports(int channels, int d_ff, std::string* why = nullptr);

// Elements of the weight image: fc1 and fc2 together, 2 C F.
std::size_t norm_ffn_image_elements(int channels, int d_ff);

// fc1 (F, C) and fc2 (C, F), nn.Linear's layouts, in the order the kernel's ring reads them: per
// 64 hidden units, fc1's 64 x C rows then fc2's C x 64 columns, in 8 KB tiles of core matrices.
// `image` holds norm_ffn_image_elements. Enqueued on `stream`; once per layer, at model load.
void prepare_norm_ffn_weights(const __nv_bfloat16* fc1_weight, const __nv_bfloat16* fc2_weight,
                              int channels, int d_ff, __nv_bfloat16* image, cudaStream_t stream);

// Enqueues the sublayer on `stream` (capturable). Throws std::invalid_argument for a shape or
// device norm_ffn_supports refuses, or a missing operand.
void launch_norm_ffn(const NormFfnArgs& args, cudaStream_t stream);

}  // namespace riskstar::cuda
