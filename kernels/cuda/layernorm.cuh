// Fused bias + residual + LayerNorm over the C channels of each of N = B*T rows, float32 statistics
// (two passes over values held in registers). Pairs with cpu_ops::layernorm and
// cpu_ops::add_residual_layernorm.
#pragma once

#include <cuda_runtime.h>

namespace riskstar::cuda {

enum class ResidualMode {
  norm_only,  // normed = LN(x)                              (the first pre-norm block)
  pre_norm,   // x += delta + delta_bias; normed = LN(x)     (x keeps the residual stream)
  post_norm,  // x = LN(x + delta + delta_bias); normed = x  (both hold the new stream)
};

// x (N, C) in place (not written in norm_only): float32, or bf16 for a bf16 residual stream
// (read as float32, the new stream rounded to bf16 before its statistics in pre_norm, ln's output
// rounded in post_norm); delta (N, C) float32 and delta_bias (C) float32 (ignored in norm_only;
// either may be nullptr: nothing added); weight, bias (C); normed (N, C) of OutT, or nullptr when
// only x is wanted (post_norm). channels <= 1024. XT is float or __nv_bfloat16.
template <typename OutT, typename XT>
void launch_residual_layernorm(ResidualMode mode, XT* x, const float* delta,
                               const float* delta_bias, const float* weight, const float* bias,
                               int rows, int channels, float eps, OutT* normed,
                               cudaStream_t stream);

}  // namespace riskstar::cuda
