// A bf16 tensor-core matmul for the few-thousand-row projections of small batches (1..8 queries of
// 256 tokens): out (rows, N) = A (rows, K) W (N, K)^T with float32 accumulation, optionally with
// the pre-norm LayerNorm fused in front (A = bf16(LN(x)) from the float32 residual stream) and the
// bias, ReLU or residual add fused behind. An alternative to the LayerNorm kernel + cuBLASLt pair
// of the batch-1 path (off by default: 1.2-2.5x slower per matmul than cuBLASLt on an H100/H200,
// bench/README.md "v5 measured"); launches with programmatic dependent launch on sm_90. Pairs with
// cpu_ops::layernorm + cpu_ops::linear / linear_relu (and the residual add of the transformer).
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <string>

namespace riskstar::cuda {

enum class RowGemmEpilogue {
  bias,          // out bf16 = acc + bias (bf16)                 (QKV)
  bias_relu,     // out bf16 = max(0, acc + bias (bf16))         (fc1)
  add_residual,  // out float32 += acc + bias (float32)          (proj, fc2: the residual stream)
};

struct RowGemmArgs {
  // The A operand: a (rows, K) bf16, or, when layernorm_x is set, bf16(LN(layernorm_x) *
  // layernorm_weight + layernorm_bias) computed in float32 from layernorm_x (rows, K) float32.
  const __nv_bfloat16* a = nullptr;
  const float* layernorm_x = nullptr;
  const float* layernorm_weight = nullptr;  // (K)
  const float* layernorm_bias = nullptr;    // (K)
  float layernorm_eps = 1e-5f;
  const __nv_bfloat16* weight = nullptr;  // (N, K), nn.Linear's layout
  // (N): bf16 for bias and bias_relu, float32 for add_residual (the bf16 engine's storage).
  const void* bias = nullptr;
  void* out = nullptr;  // (rows, N): bf16, or float32 for add_residual (read and written)
  int rows = 0, in_features = 0, out_features = 0;
  RowGemmEpilogue epilogue = RowGemmEpilogue::bias;
};

// Whether the row GEMM runs this shape on the current device: rows a multiple of 32, K and N
// multiples of 64, K <= 512 with the LayerNorm prologue (the rows being normalised stay in shared
// memory), compute capability 8.0 or more. Otherwise false with *why saying which rule failed:
// the caller keeps cuBLASLt (and the LayerNorm kernel).
bool row_gemm_supports(int rows, int in_features, int out_features, bool layernorm,
                       std::string* why = nullptr);

// Enqueues the matmul on `stream` (capturable). overlap_previous: launch with programmatic
// dependent launch (sm_90 only; the kernel waits for the previous kernel before it touches A, x
// or out, and only prefetches weights before that). Throws std::invalid_argument for a shape
// row_gemm_supports refuses, or for the LayerNorm prologue with add_residual (x would be read and
// written by different blocks).
void launch_row_gemm(const RowGemmArgs& args, bool overlap_previous, cudaStream_t stream);

}  // namespace riskstar::cuda
