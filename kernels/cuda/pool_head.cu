// Mean-pool and output-linear kernels (see pool_head.cuh).
#include "kernels/cuda/pool_head.cuh"

#include <cuda_bf16.h>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

constexpr int kPoolChannels = 32;  // channels per block: one per lane
constexpr int kPoolGroups = 8;     // warps per block, each summing a strided share of the tokens

// pooled[b, c] = mean_t x[b, t, c]. Each warp reads 32 consecutive channels of one token per
// step (coalesced); the warps' partial sums meet in shared memory in a fixed order.
__global__ void __launch_bounds__(kPoolChannels * kPoolGroups)
    mean_pool_kernel(const float* __restrict__ x, int tokens, int channels,
                     float* __restrict__ pooled) {
  __shared__ float partial[kPoolGroups][kPoolChannels];
  const int lane = threadIdx.x & 31;
  const int group = threadIdx.x >> 5;
  const int c = blockIdx.x * kPoolChannels + lane;
  const long b = blockIdx.y;
  float sum = 0.0f;
  if (c < channels) {
    const float* column = x + b * tokens * channels + c;
    for (int t = group; t < tokens; t += kPoolGroups) sum += column[static_cast<long>(t) * channels];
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

}  // namespace

template <typename Scalar>
void launch_mean_pool_head(const float* x, const Scalar* head_weight, const float* head_bias,
                           int batch, int tokens, int channels, float scale, float offset,
                           float* pooled, float* out, cudaStream_t stream) {
  const dim3 pool_grid((channels + kPoolChannels - 1) / kPoolChannels, batch);
  mean_pool_kernel<<<pool_grid, kPoolChannels * kPoolGroups, 0, stream>>>(x, tokens, channels,
                                                                          pooled);
  CUDA_CHECK(cudaGetLastError());
  const dim3 head_grid((tokens + kHeadWarps - 1) / kHeadWarps, batch);
  head_kernel<Scalar><<<head_grid, kHeadWarps * 32, 0, stream>>>(pooled, head_weight, head_bias,
                                                                 tokens, channels, scale, offset,
                                                                 out);
  CUDA_CHECK(cudaGetLastError());
}

template void launch_mean_pool_head<float>(const float*, const float*, const float*, int, int, int,
                                           float, float, float*, float*, cudaStream_t);
template void launch_mean_pool_head<__nv_bfloat16>(const float*, const __nv_bfloat16*,
                                                   const float*, int, int, int, float, float,
                                                   float*, float*, cudaStream_t);

}  // namespace riskstar::cuda
