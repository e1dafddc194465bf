// Mean-pool and output-linear kernels (see pool_head.cuh).
#include "kernels/cuda/pool_head.cuh"

#include <cuda_bf16.h>

#include <stdexcept>
#include <string>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

constexpr int kPoolChannels = 32;  // channels per block: one per lane
constexpr int kPoolGroups = 8;     // warps per block, each summing a strided share of the tokens

// pooled[b, c] = mean_t x[b, t, c]. Each warp reads 32 consecutive channels of one token per
// step (coalesced); the warps' partial sums meet in shared memory in a fixed order.
template <typename XT>
__global__ void __launch_bounds__(kPoolChannels * kPoolGroups)
    mean_pool_kernel(const XT* __restrict__ x, int tokens, int channels,
                     float* __restrict__ pooled) {
  __shared__ float partial[kPoolGroups][kPoolChannels];
  const int lane = threadIdx.x & 31;
  const int group = threadIdx.x >> 5;
  const int c = blockIdx.x * kPoolChannels + lane;
  const long b = blockIdx.y;
  float sum = 0.0f;
  if (c < channels) {
    const XT* column = x + b * tokens * channels + c;
    for (int t = group; t < tokens; t += kPoolGroups)
      sum += to_float(column[static_cast<long>(t) * channels]);
  }
  partial[group][lane] = sum;
  __syncthreads();
  if (group == 0 && c < channels) {
    float total = 0.0f;
#pragma unroll
    for (int i = 0; i < kPoolGroups; ++i) total += partial[i][lane];
    pooled[b * channels + c] = total / tokens;
  }
}

constexpr int kHeadWarps = 8;

// One warp per output cell j: dot(W_head[j], pooled[b]).
template <typename Scalar>
__global__ void __launch_bounds__(kHeadWarps * 32)
    head_kernel(const float* __restrict__ pooled, const Scalar* __restrict__ head_weight,
                const float* __restrict__ head_bias, int tokens, int channels, float scale,
                float offset, float* __restrict__ out) {
  const int lane = threadIdx.x & 31;
  const int j = blockIdx.x * kHeadWarps + (threadIdx.x >> 5);
  const long b = blockIdx.y;
  if (j >= tokens) return;
  const float* p = pooled + b * channels;
  const Scalar* w = head_weight + static_cast<long>(j) * channels;
  float sum = 0.0f;
  for (int c = lane; c < channels; c += 32) sum = fmaf(to_float(w[c]), p[c], sum);
  sum = warp_sum(sum);
  if (lane == 0) out[b * tokens + j] = (sum + head_bias[j]) * scale + offset;
}


constexpr int kNormPoolRows = 16;   // rows per block: 16 blocks per query at T = 256
constexpr int kNormPoolWarps = 8;   // two rows per warp
constexpr int kHeadOutputsPerStep = 4;  // head outputs per warp in flight at once

// Block (chunk, b): ln_f of rows [16 chunk, 16 chunk + 16) of query b, their column sums to
// partial[b, chunk]; the query's last block to finish pools and runs the head.
template <typename Scalar, int VPL>
__global__ void __launch_bounds__(kNormPoolWarps * 32)
    layernorm_pool_head_kernel(const float* __restrict__ x, const float* __restrict__ norm_weight,
                               const float* __restrict__ norm_bias, float eps,
                               const Scalar* __restrict__ head_weight,
                               const float* __restrict__ head_bias, int tokens, int channels,
                               float scale, float offset, float* __restrict__ partial,
                               unsigned* __restrict__ arrivals, float* __restrict__ out) {
  __shared__ float warp_sums[kNormPoolWarps][VPL * 32];
  __shared__ float pooled[VPL * 32];
  __shared__ bool last;
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int chunk = blockIdx.x;
  const int chunks = gridDim.x;
  const long b = blockIdx.y;
  wait_for_previous_kernel();  // x is the previous kernel's output

  // Both rows' loads first, then each row as layernorm.cu normalises it (same sums, same order).
  constexpr int kRowsPerWarp = kNormPoolRows / kNormPoolWarps;
  float values[kRowsPerWarp][VPL];
  bool present[kRowsPerWarp];
#pragma unroll
  for (int k = 0; k < kRowsPerWarp; ++k) {
    const int t = chunk * kNormPoolRows + warp * kRowsPerWarp + k;
    present[k] = t < tokens;
    const float* x_row = x + (b * tokens + (present[k] ? t : 0)) * channels;
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      const int c = lane + 32 * i;
      values[k][i] = present[k] && c < channels ? x_row[c] : 0.0f;
    }
  }
  float column[VPL];
#pragma unroll
  for (int i = 0; i < VPL; ++i) column[i] = 0.0f;
#pragma unroll
  for (int k = 0; k < kRowsPerWarp; ++k) {
    if (!present[k]) continue;  // warp-uniform
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < VPL; ++i) sum += values[k][i];
    const float mean = warp_sum(sum) / channels;
    float squares = 0.0f;
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      const int c = lane + 32 * i;
      const float centred = c < channels ? values[k][i] - mean : 0.0f;
      squares += centred * centred;
    }
    const float inverse_std = rsqrtf(warp_sum(squares) / channels + eps);
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      const int c = lane + 32 * i;
      if (c < channels) column[i] += (values[k][i] - mean) * inverse_std * norm_weight[c] + norm_bias[c];
    }
  }
#pragma unroll
  for (int i = 0; i < VPL; ++i) warp_sums[warp][lane + 32 * i] = column[i];
  __syncthreads();
  float* block_partial = partial + (b * chunks + chunk) * channels;
  for (int c = threadIdx.x; c < channels; c += blockDim.x) {
    float total = 0.0f;
#pragma unroll
    for (int w = 0; w < kNormPoolWarps; ++w) total += warp_sums[w][c];
    block_partial[c] = total;
  }
  // The classic last-block reduction: every thread's partial is visible device-wide before
  // thread 0 counts the block in.
  __threadfence();
  __syncthreads();
  if (threadIdx.x == 0) last = atomicAdd(&arrivals[b], 1u) == static_cast<unsigned>(chunks - 1);
  __syncthreads();
  if (!last) return;
  __threadfence();
  for (int c = threadIdx.x; c < channels; c += blockDim.x) {
    float total = 0.0f;
    for (int k = 0; k < chunks; ++k) total += __ldcg(partial + (b * chunks + k) * channels + c);
    pooled[c] = total / tokens;
  }
  if (threadIdx.x == 0) arrivals[b] = 0;  // every block of this query has counted: ready for the next run
  __syncthreads();

  // The head: warp w computes outputs w, w + 8, ..., kHeadOutputsPerStep at a time.
  for (int j0 = warp * kHeadOutputsPerStep; j0 < tokens; j0 += kNormPoolWarps * kHeadOutputsPerStep) {
    float sum[kHeadOutputsPerStep];
#pragma unroll
    for (int u = 0; u < kHeadOutputsPerStep; ++u) sum[u] = 0.0f;
    for (int c = lane; c < channels; c += 32) {
      const float p = pooled[c];
#pragma unroll
      for (int u = 0; u < kHeadOutputsPerStep; ++u)
        if (j0 + u < tokens)
          sum[u] = fmaf(to_float(head_weight[static_cast<long>(j0 + u) * channels + c]), p, sum[u]);
    }
#pragma unroll
    for (int u = 0; u < kHeadOutputsPerStep; ++u) {
      const float total = warp_sum(sum[u]);
      if (lane == 0 && j0 + u < tokens) out[b * tokens + j0 + u] = (total + head_bias[j0 + u]) * scale + offset;
    }
  }
}

template <typename Scalar, int VPL>
void launch_layernorm_pool_variant(const float* x, const float* norm_weight,
                                   const float* norm_bias, float eps, const Scalar* head_weight,
                                   const float* head_bias, int batch, int tokens, int channels,
                                   float scale, float offset, float* partial, unsigned* arrivals,
                                   float* out, bool overlap_previous, cudaStream_t stream) {
  const dim3 grid((tokens + kNormPoolRows - 1) / kNormPoolRows, batch);
  launch_kernel(layernorm_pool_head_kernel<Scalar, VPL>, grid, dim3(kNormPoolWarps * 32), 0, stream,
                overlap_previous, x, norm_weight, norm_bias, eps, head_weight, head_bias, tokens,
                channels, scale, offset, partial, arrivals, out);
}

}  // namespace

template <typename Scalar, typename XT>
void launch_mean_pool_head(const XT* x, const Scalar* head_weight, const float* head_bias,
                           int batch, int tokens, int channels, float scale, float offset,
                           float* pooled, float* out, cudaStream_t stream) {
  const dim3 pool_grid((channels + kPoolChannels - 1) / kPoolChannels, batch);
  mean_pool_kernel<XT><<<pool_grid, kPoolChannels * kPoolGroups, 0, stream>>>(x, tokens, channels,
                                                                          pooled);
  CUDA_CHECK(cudaGetLastError());
  const dim3 head_grid((tokens + kHeadWarps - 1) / kHeadWarps, batch);
  head_kernel<Scalar><<<head_grid, kHeadWarps * 32, 0, stream>>>(pooled, head_weight, head_bias,
                                                                 tokens, channels, scale, offset,
                                                                 out);
  CUDA_CHECK(cudaGetLastError());
}

#define RISKSTAR_POOL_INSTANCE(Scalar, XT)                                               \
  template void launch_mean_pool_head<Scalar, XT>(const XT*, const Scalar*, const float*, int, \
                                                  int, int, float, float, float*, float*,       \
                                                  cudaStream_t);
RISKSTAR_POOL_INSTANCE(float, float)
RISKSTAR_POOL_INSTANCE(__nv_bfloat16, float)
RISKSTAR_POOL_INSTANCE(__nv_bfloat16, __nv_bfloat16)
#undef RISKSTAR_POOL_INSTANCE

std::size_t layernorm_pool_partial_floats(int batch, int tokens, int channels) {
  return static_cast<std::size_t>(batch) * ((tokens + kNormPoolRows - 1) / kNormPoolRows) * channels;
}

template <typename Scalar>
void launch_layernorm_mean_pool_head(const float* x, const float* norm_weight,
                                     const float* norm_bias, float eps, const Scalar* head_weight,
                                     const float* head_bias, int batch, int tokens, int channels,
                                     float scale, float offset, float* partial,
                                     unsigned* arrivals, float* out, bool overlap_previous,
                                     cudaStream_t stream) {
  const int per_lane = (channels + 31) / 32;
#define RISKSTAR_NORM_POOL(VPL)                                                                 \
  return launch_layernorm_pool_variant<Scalar, VPL>(x, norm_weight, norm_bias, eps, head_weight, \
                                                    head_bias, batch, tokens, channels, scale,   \
                                                    offset, partial, arrivals, out,              \
                                                    overlap_previous, stream)
  if (per_lane <= 1) RISKSTAR_NORM_POOL(1);
  if (per_lane <= 2) RISKSTAR_NORM_POOL(2);
  if (per_lane <= 4) RISKSTAR_NORM_POOL(4);
  if (per_lane <= 8) RISKSTAR_NORM_POOL(8);
  if (per_lane <= 16) RISKSTAR_NORM_POOL(16);
  if (per_lane <= 32) RISKSTAR_NORM_POOL(32);
#undef RISKSTAR_NORM_POOL
  throw std::invalid_argument("layernorm + pool + head: d_model " + std::to_string(channels) +
                              " is over the CUDA kernels' limit of 1024: run with --device cpu");
}

template void launch_layernorm_mean_pool_head<float>(const float*, const float*, const float*,
                                                     float, const float*, const float*, int, int,
                                                     int, float, float, float*, unsigned*, float*,
                                                     bool, cudaStream_t);
template void launch_layernorm_mean_pool_head<__nv_bfloat16>(
    const float*, const float*, const float*, float, const __nv_bfloat16*, const float*, int, int,
    int, float, float, float*, unsigned*, float*, bool, cudaStream_t);

}  // namespace riskstar::cuda
