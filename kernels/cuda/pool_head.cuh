// Mean-pool over tokens, then the output linear (pooling first is exact: the mean and the linear
// map commute): x (B, T, C) -> pooled (B, C) -> out (B, T) = (W_head pooled + b) * scale + offset.
// Pairs with cpu_ops::mean_pool_head (and, with the final LayerNorm in front, cpu_ops::layernorm).
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

namespace riskstar::cuda {

// x (B, T, C): float32, or bf16 (a bf16 residual stream, with a bf16 head); head_weight (T, C) of
// Scalar; head_bias (T) float32; pooled (B, C) float32 scratch (float32 sums); out (B, T) float32.
template <typename Scalar, typename XT>
void launch_mean_pool_head(const XT* x, const Scalar* head_weight, const float* head_bias,
                           int batch, int tokens, int channels, float scale, float offset,
                           float* pooled, float* out, cudaStream_t stream);

// Pre-norm's end in one launch: x (B, T, C) float32 or bf16 (a bf16 residual stream, read as
// float32) -> ln_f per row (float32, the arithmetic of the LayerNorm kernel), mean-pool, head ->
// out (B, T). Blocks of 16 rows (64 in large grids) each write their share of the pool to
// `partial`; the last block of a query to arrive (a counter per query in
// `arrivals`, which must start zeroed and is left zeroed) adds the shares in a fixed order and
// runs the head, so results do not depend on the arrival order. partial holds
// layernorm_pool_partial_floats(B, T, C) floats; arrivals B counters. C <= 1024.
std::size_t layernorm_pool_partial_floats(int batch, int tokens, int channels);

template <typename Scalar, typename XT>
void launch_layernorm_mean_pool_head(const XT* x, const float* norm_weight,
                                     const float* norm_bias, float eps, const Scalar* head_weight,
                                     const float* head_bias, int batch, int tokens, int channels,
                                     float scale, float offset, float* partial,
                                     unsigned* arrivals, float* out, cudaStream_t stream);

}  // namespace riskstar::cuda
