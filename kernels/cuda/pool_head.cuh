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

// Pre-norm's end for a small batch (the single query's among them) in one launch, as
// launch_layernorm_mean_pool_head computes it, with each query's blocks in one thread-block
// cluster: the blocks share their pool partials through `partial` behind a cluster barrier, and
// each block then computes its own share of the head's outputs, where the other kernel leaves the
// whole head to the query's last block (1.8x slower than ln_f, pool and head as three kernels at
// one query, bench/HISTORY.md v5). Launched as a dependent launch (dependent_launch.h). Throws
// std::invalid_argument where cluster_end_supports refuses the shape, for more than 65,535
// queries, or for an operand not 16-byte aligned. partial holds
// layernorm_pool_partial_floats(B, T, C) floats.
template <typename Scalar, typename XT>
void launch_layernorm_mean_pool_head_in_clusters(const XT* x, const float* norm_weight,
                                                 const float* norm_bias, float eps,
                                                 const Scalar* head_weight,
                                                 const float* head_bias, int batch, int tokens,
                                                 int channels, float scale, float offset,
                                                 float* partial, float* out, cudaStream_t stream);

// Whether this device and shape take the cluster end: compute capability 9.0 or newer, at most
// 1,024 tokens, channels a multiple of 8 from 64 to 1,024.
bool cluster_end_supports(int tokens, int channels);

// The cluster end's blocks a query (at most kClusterEndBlocks, the portable cluster size) take
// this many token rows each: the fewest of 16, 32, 64 and 128 that fit, 0 over 1,024 tokens.
constexpr int kClusterEndBlocks = 8;
int cluster_end_rows_per_block(int tokens);

}  // namespace riskstar::cuda
