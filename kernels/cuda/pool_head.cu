// Mean-pool and output-linear kernels (see pool_head.cuh).
#include "kernels/cuda/pool_head.cuh"

#include <cuda_bf16.h>

#include <stdexcept>
#include <string>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/vector_rows.cuh"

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
  wait_for_previous_grid();
  allow_next_grid();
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
  wait_for_previous_grid();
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

// The block's share of the pool (its warps' column sums, added in warp order) to partial[b,
// chunk], then the classic last-block reduction: every thread's partial is visible device-wide
// before thread 0 counts the block in, and the query's last block to arrive adds the shares in
// chunk order into pooled (the mean over tokens) and resets the query's counter for the next
// run. Returns whether this block was that last one; every thread of the block calls it.
template <int kWidth>
__device__ bool pool_across_blocks(const float (&warp_sums)[kNormPoolWarps][kWidth],
                                   float* __restrict__ partial, unsigned* __restrict__ arrivals,
                                   long b, int chunk, int chunks, int channels, int tokens,
                                   float* pooled) {
  __shared__ bool last;
  __syncthreads();
  float* block_partial = partial + (b * chunks + chunk) * channels;
  for (int c = threadIdx.x; c < channels; c += blockDim.x) {
    float total = 0.0f;
#pragma unroll
    for (int w = 0; w < kNormPoolWarps; ++w) total += warp_sums[w][c];
    block_partial[c] = total;
  }
  __threadfence();
  __syncthreads();
  if (threadIdx.x == 0) last = atomicAdd(&arrivals[b], 1u) == static_cast<unsigned>(chunks - 1);
  __syncthreads();
  if (!last) return false;
  __threadfence();
  for (int c = threadIdx.x; c < channels; c += blockDim.x) {
    float total = 0.0f;
    for (int k = 0; k < chunks; ++k) total += __ldcg(partial + (b * chunks + k) * channels + c);
    pooled[c] = total / tokens;
  }
  if (threadIdx.x == 0) arrivals[b] = 0;  // every block of this query has counted
  __syncthreads();
  return true;
}

// Block (chunk, b): ln_f of rows [16 chunk, 16 chunk + 16) of query b, their column sums to
// partial[b, chunk]; the query's last block to finish pools and runs the head.
template <typename XT, typename Scalar, int VPL>
__global__ void __launch_bounds__(kNormPoolWarps * 32)
    layernorm_pool_head_kernel(const XT* __restrict__ x, const float* __restrict__ norm_weight,
                               const float* __restrict__ norm_bias, float eps,
                               const Scalar* __restrict__ head_weight,
                               const float* __restrict__ head_bias, int tokens, int channels,
                               float scale, float offset, float* __restrict__ partial,
                               unsigned* __restrict__ arrivals, float* __restrict__ out) {
  __shared__ float warp_sums[kNormPoolWarps][VPL * 32];
  __shared__ float pooled[VPL * 32];
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int chunk = blockIdx.x;
  const int chunks = gridDim.x;
  const long b = blockIdx.y;

  // Both rows' loads first, then each row as layernorm.cu normalises it (same sums, same order).
  constexpr int kRowsPerWarp = kNormPoolRows / kNormPoolWarps;
  float values[kRowsPerWarp][VPL];
  bool present[kRowsPerWarp];
#pragma unroll
  for (int k = 0; k < kRowsPerWarp; ++k) {
    const int t = chunk * kNormPoolRows + warp * kRowsPerWarp + k;
    present[k] = t < tokens;
    const XT* x_row = x + (b * tokens + (present[k] ? t : 0)) * channels;
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      const int c = lane + 32 * i;
      values[k][i] = present[k] && c < channels ? to_float(x_row[c]) : 0.0f;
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
  if (!pool_across_blocks(warp_sums, partial, arrivals, b, chunk, chunks, channels, tokens,
                          pooled))
    return;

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

// The same end with the rows in lane groups (vector_rows.cuh: G lanes a row, V vectors of 8
// channels a lane): each block's kRows rows (16, or 64 for large grids), a pass of 8 x 32 / G
// rows at a time with kUnroll passes' loads in flight; each lane's column sums over its rows,
// then over the warp's groups and the block's warps in a fixed order. The head likewise: a group
// per output, two outputs a group per step.
template <typename XT, typename Scalar, int G, int V, int kRows>
__global__ void __launch_bounds__(kNormPoolWarps * 32)
    layernorm_pool_head_vector_kernel(const XT* __restrict__ x,
                                      const float* __restrict__ norm_weight,
                                      const float* __restrict__ norm_bias, float eps,
                                      const Scalar* __restrict__ head_weight,
                                      const float* __restrict__ head_bias, int tokens,
                                      int channels, float scale, float offset,
                                      float* __restrict__ partial, unsigned* __restrict__ arrivals,
                                      float* __restrict__ out) {
  constexpr int kWidth = V * G * 8;  // channels the groups cover (>= channels)
  constexpr int kGroups = 32 / G;
  constexpr int kPassRows = kNormPoolWarps * kGroups;
  constexpr int kPasses = (kRows + kPassRows - 1) / kPassRows;
  constexpr int kUnroll = V <= 2 && kPasses % 2 == 0 ? 2 : 1;
  __shared__ __align__(16) float warp_sums[kNormPoolWarps][kWidth];
  __shared__ __align__(16) float pooled[kWidth];
  const int lane = threadIdx.x & 31;
  const int warp = threadIdx.x >> 5;
  const int member = lane % G;
  const int chunk = blockIdx.x;
  const int chunks = gridDim.x;
  const long b = blockIdx.y;
  bool valid[V];
  float gamma[V][8], beta[V][8];
  load_row_affine<G, V>(norm_weight, norm_bias, channels, member, valid, gamma, beta);

  float column[V][8];
#pragma unroll
  for (int v = 0; v < V; ++v)
#pragma unroll
    for (int e = 0; e < 8; ++e) column[v][e] = 0.0f;
  for (int pass = 0; pass < kPasses; pass += kUnroll) {
    float values[kUnroll][V][8];
    bool present[kUnroll];
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) {
      const int r = (pass + u) * kPassRows + warp * kGroups + lane / G;  // row within the block
      const int t = chunk * kRows + r;
      present[u] = r < kRows && t < tokens;
#pragma unroll
      for (int v = 0; v < V; ++v) {
#pragma unroll
        for (int e = 0; e < 8; ++e) values[u][v][e] = 0.0f;
        if (present[u] && valid[v])
          load8(x + (b * tokens + t) * channels + vector_channel<G>(v, member), values[u][v]);
      }
    }
#pragma unroll
    for (int u = 0; u < kUnroll; ++u) {
      float mean, inverse_std;
      row_moments<G, V>(values[u], valid, channels, eps, mean, inverse_std);
      if (!present[u]) continue;
#pragma unroll
      for (int v = 0; v < V; ++v)
#pragma unroll
        for (int e = 0; e < 8; ++e)
          column[v][e] += (values[u][v][e] - mean) * inverse_std * gamma[v][e] + beta[v][e];
    }
  }
#pragma unroll
  for (int offset = G; offset < 32; offset <<= 1)
#pragma unroll
    for (int v = 0; v < V; ++v)
#pragma unroll
      for (int e = 0; e < 8; ++e)
        column[v][e] += __shfl_xor_sync(0xffffffffu, column[v][e], offset);
  if (lane < G) {
#pragma unroll
    for (int v = 0; v < V; ++v) {
      const int c = vector_channel<G>(v, member);
#pragma unroll
      for (int e = 0; e < 8; ++e) warp_sums[warp][c + e] = column[v][e];
    }
  }
  if (!pool_across_blocks(warp_sums, partial, arrivals, b, chunk, chunks, channels, tokens,
                          pooled))
    return;

  // The head: group g of warp w takes outputs (w kGroups + g) + k kStride, two at a time.
  constexpr int kStride = kNormPoolWarps * kGroups;
  for (int base = warp * kGroups + lane / G; base - lane / G < tokens; base += 2 * kStride) {
    float sum[2] = {0.0f, 0.0f};
#pragma unroll
    for (int u = 0; u < 2; ++u) {
      const int j = base + u * kStride;
      if (j >= tokens) continue;
#pragma unroll
      for (int v = 0; v < V; ++v) {
        if (!valid[v]) continue;
        const int c = vector_channel<G>(v, member);
        float w[8];
        load8(head_weight + static_cast<long>(j) * channels + c, w);
#pragma unroll
        for (int e = 0; e < 8; ++e) sum[u] = fmaf(w[e], pooled[c + e], sum[u]);
      }
    }
#pragma unroll
    for (int u = 0; u < 2; ++u) {
      const int j = base + u * kStride;
      const float total = group_sum<G>(sum[u]);
      if (member == 0 && j < tokens) out[b * tokens + j] = (total + head_bias[j]) * scale + offset;
    }
  }
}

template <typename XT, typename Scalar, int VPL>
void launch_layernorm_pool_variant(const XT* x, const float* norm_weight,
                                   const float* norm_bias, float eps, const Scalar* head_weight,
                                   const float* head_bias, int batch, int tokens, int channels,
                                   float scale, float offset, float* partial, unsigned* arrivals,
                                   float* out, cudaStream_t stream) {
  const dim3 grid((tokens + kNormPoolRows - 1) / kNormPoolRows, batch);
  layernorm_pool_head_kernel<XT, Scalar, VPL><<<grid, kNormPoolWarps * 32, 0, stream>>>(
      x, norm_weight, norm_bias, eps, head_weight, head_bias, tokens, channels, scale, offset,
      partial, arrivals, out);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace

template <typename Scalar, typename XT>
void launch_mean_pool_head(const XT* x, const Scalar* head_weight, const float* head_bias,
                           int batch, int tokens, int channels, float scale, float offset,
                           float* pooled, float* out, cudaStream_t stream) {
  const dim3 pool_grid((channels + kPoolChannels - 1) / kPoolChannels, batch);
  launch_dependent(mean_pool_kernel<XT>, pool_grid, kPoolChannels * kPoolGroups, 0, stream, x,
                   tokens, channels, pooled);
  const dim3 head_grid((tokens + kHeadWarps - 1) / kHeadWarps, batch);
  launch_dependent(head_kernel<Scalar>, head_grid, kHeadWarps * 32, 0, stream, pooled,
                   head_weight, head_bias, tokens, channels, scale, offset, out);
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

// Rows a block of the vector kernel takes where the grid is large: 16-row blocks do little each
// (one 16-byte load a lane at C = 128) beside every block's fence, arrival count and barriers
// (the 16-row kernel read the bf16 stream at 0.86 TB/s at 4096 queries on an H200; 64-row
// blocks took 209 us against 310, bench/HISTORY.md v15).
constexpr int kWideNormPoolRows = 64;

template <typename XT, typename Scalar, int G, int V>
void launch_layernorm_pool_vector_variant(const XT* x, const float* norm_weight,
                                          const float* norm_bias, float eps,
                                          const Scalar* head_weight, const float* head_bias,
                                          int batch, int tokens, int channels, float scale,
                                          float offset, float* partial, unsigned* arrivals,
                                          float* out, cudaStream_t stream) {
  // 64-row blocks once they fill every multiprocessor about eight times over; the partial sums
  // (sized for 16-row blocks) then take fewer rows.
  static const int multiprocessors = current_device_attribute(cudaDevAttrMultiProcessorCount);
  const long wide_blocks =
      static_cast<long>(batch) * ((tokens + kWideNormPoolRows - 1) / kWideNormPoolRows);
  if (wide_blocks >= 8L * multiprocessors) {
    const dim3 grid((tokens + kWideNormPoolRows - 1) / kWideNormPoolRows, batch);
    layernorm_pool_head_vector_kernel<XT, Scalar, G, V, kWideNormPoolRows>
        <<<grid, kNormPoolWarps * 32, 0, stream>>>(x, norm_weight, norm_bias, eps, head_weight,
                                                   head_bias, tokens, channels, scale, offset,
                                                   partial, arrivals, out);
    CUDA_CHECK(cudaGetLastError());
    return;
  }
  const dim3 grid((tokens + kNormPoolRows - 1) / kNormPoolRows, batch);
  layernorm_pool_head_vector_kernel<XT, Scalar, G, V, kNormPoolRows>
      <<<grid, kNormPoolWarps * 32, 0, stream>>>(x, norm_weight, norm_bias, eps, head_weight,
                                                 head_bias, tokens, channels, scale, offset,
                                                 partial, arrivals, out);
  CUDA_CHECK(cudaGetLastError());
}

template <typename Scalar, typename XT>
void launch_layernorm_mean_pool_head(const XT* x, const float* norm_weight,
                                     const float* norm_bias, float eps, const Scalar* head_weight,
                                     const float* head_bias, int batch, int tokens, int channels,
                                     float scale, float offset, float* partial,
                                     unsigned* arrivals, float* out, cudaStream_t stream) {
  if (vector_row_lanes(channels) != 0 &&
      vector_aligned({x, norm_weight, norm_bias, head_weight})) {
    const int lanes = vector_row_lanes(channels), depth = vector_row_depth(channels);
#define RISKSTAR_VECTOR_NORM_POOL(G, V)                                                        \
  if (lanes == G && depth == V)                                                                \
    return launch_layernorm_pool_vector_variant<XT, Scalar, G, V>(                              \
        x, norm_weight, norm_bias, eps, head_weight, head_bias, batch, tokens, channels, scale, \
        offset, partial, arrivals, out, stream)
    RISKSTAR_VECTOR_NORM_POOL(8, 1);
    RISKSTAR_VECTOR_NORM_POOL(16, 1);
    RISKSTAR_VECTOR_NORM_POOL(32, 1);
    RISKSTAR_VECTOR_NORM_POOL(32, 2);
    RISKSTAR_VECTOR_NORM_POOL(32, 3);
    RISKSTAR_VECTOR_NORM_POOL(32, 4);
#undef RISKSTAR_VECTOR_NORM_POOL
  }
  const int per_lane = (channels + 31) / 32;
#define RISKSTAR_NORM_POOL(VPL)                                                                \
  return launch_layernorm_pool_variant<XT, Scalar, VPL>(                                        \
      x, norm_weight, norm_bias, eps, head_weight, head_bias, batch, tokens, channels, scale,   \
      offset, partial, arrivals, out, stream)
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

#define RISKSTAR_NORM_POOL_INSTANCE(Scalar, XT)                                                  \
  template void launch_layernorm_mean_pool_head<Scalar, XT>(                                     \
      const XT*, const float*, const float*, float, const Scalar*, const float*, int, int, int,  \
      float, float, float*, unsigned*, float*, cudaStream_t);
RISKSTAR_NORM_POOL_INSTANCE(float, float)
RISKSTAR_NORM_POOL_INSTANCE(__nv_bfloat16, float)
RISKSTAR_NORM_POOL_INSTANCE(__nv_bfloat16, __nv_bfloat16)
#undef RISKSTAR_NORM_POOL_INSTANCE

}  // namespace riskstar::cuda
