// Mean-pool over tokens, then the output linear (pooling first is exact: the mean and the linear
// map commute): x (B, T, C) -> pooled (B, C) -> out (B, T) = (W_head pooled + b) * scale + offset.
// Pairs with cpu_ops::mean_pool_head.
#pragma once

#include <cuda_runtime.h>

namespace riskstar::cuda {

// x float32 (B, T, C); head_weight (T, C) of Scalar; head_bias (T) float32; pooled (B, C) float32
// scratch; out (B, T) float32.
template <typename Scalar>
void launch_mean_pool_head(const float* x, const Scalar* head_weight, const float* head_bias,
                           int batch, int tokens, int channels, float scale, float offset,
                           float* pooled, float* out, cudaStream_t stream);

}  // namespace riskstar::cuda
