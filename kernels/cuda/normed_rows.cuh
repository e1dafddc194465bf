// LayerNorm of bf16 rows as the normed kernels (norm_matmul.cu, norm_ffn.cu) hold them before a
// product: four lanes `kStride` apart share a row of C channels, the lane at place p (0 to 3)
// holding the row's 16-byte chunks p, p + 4, ... (C / 32 of them) as bf16 pairs. Each kernel
// then packs the normalised pairs where its products read them (A fragments, a shared panel).
// Also the host launch both persistent kernels share. Included from .cu files only.
#pragma once

#include <cuda_bf16.h>

#include <algorithm>
#include <cstddef>
#include <cstdint>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {

// The lane's chunks of one row (zeros where the row is past the end, so that the products read
// finite values; their outputs are not stored).
template <int C>
__device__ __forceinline__ void load_row_chunks(const __nv_bfloat16* row, int place, bool valid,
                                                uint32_t (&raw)[C / 32][4]) {
#pragma unroll
  for (int t = 0; t < C / 32; ++t) {
    const uint4 v = valid ? *reinterpret_cast<const uint4*>(row + 8 * (4 * t + place))
                          : make_uint4(0u, 0u, 0u, 0u);
    raw[t][0] = v.x, raw[t][1] = v.y, raw[t][2] = v.z, raw[t][3] = v.w;
  }
}

// The row's mean and 1 / std, float32, from the four lanes' chunks: the sum first, then the
// centred squares, each combined over the four lanes in a fixed order (every lane gets the
// same bits).
template <int C, int kStride>
__device__ __forceinline__ void bf16_row_moments(const uint32_t (&raw)[C / 32][4], float eps,
                                                 float& mean, float& inverse_std) {
  float sum = 0.0f;
#pragma unroll
  for (int t = 0; t < C / 32; ++t)
#pragma unroll
    for (int e = 0; e < 4; ++e) sum += low_bf16(raw[t][e]) + high_bf16(raw[t][e]);
  sum += __shfl_xor_sync(0xffffffffu, sum, kStride);
  sum += __shfl_xor_sync(0xffffffffu, sum, 2 * kStride);
  mean = sum / C;
  float squares = 0.0f;
#pragma unroll
  for (int t = 0; t < C / 32; ++t)
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const float c0 = low_bf16(raw[t][e]) - mean, c1 = high_bf16(raw[t][e]) - mean;
      squares += c0 * c0 + c1 * c1;
    }
  squares += __shfl_xor_sync(0xffffffffu, squares, kStride);
  squares += __shfl_xor_sync(0xffffffffu, squares, 2 * kStride);
  inverse_std = rsqrtf(squares / C + eps);
}

// One chunk (channels c0 .. c0 + 7) normalised and scaled by the LayerNorm's weight and bias,
// rounded to four bf16 pairs.
__device__ __forceinline__ void normalise_chunk(const uint32_t (&chunk)[4], int c0,
                                                const float* ln_weight, const float* ln_bias,
                                                float mean, float inverse_std,
                                                uint32_t (&packed)[4]) {
  const float4 g0 = __ldg(reinterpret_cast<const float4*>(ln_weight + c0));
  const float4 g1 = __ldg(reinterpret_cast<const float4*>(ln_weight + c0 + 4));
  const float4 b0 = __ldg(reinterpret_cast<const float4*>(ln_bias + c0));
  const float4 b1 = __ldg(reinterpret_cast<const float4*>(ln_bias + c0 + 4));
  const float gamma[8] = {g0.x, g0.y, g0.z, g0.w, g1.x, g1.y, g1.z, g1.w};
  const float beta[8] = {b0.x, b0.y, b0.z, b0.w, b1.x, b1.y, b1.z, b1.w};
#pragma unroll
  for (int e = 0; e < 4; ++e) {
    const float y0 = (low_bf16(chunk[e]) - mean) * inverse_std * gamma[2 * e] + beta[2 * e];
    const float y1 =
        (high_bf16(chunk[e]) - mean) * inverse_std * gamma[2 * e + 1] + beta[2 * e + 1];
    packed[e] = pack_bf16(y0, y1);
  }
}

// Launches a persistent normed kernel `kKernel(args, row_tiles)`: at most one block a
// multiprocessor, each walking tiles of `block_rows` rows from its index in steps of the grid.
// The shared-memory limit is raised once per kernel (the first launch comes from the engine's
// set-up, before any capture), so later launches can be captured into graphs.
template <auto kKernel, typename Args>
void launch_persistent_rows(const Args& args, int block_rows, int threads,
                            std::size_t shared_bytes, cudaStream_t stream) {
  static const bool raised = [shared_bytes] {
    CUDA_CHECK(cudaFuncSetAttribute(kKernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(shared_bytes)));
    return true;
  }();
  (void)raised;
  const int row_tiles = (args.rows + block_rows - 1) / block_rows;
  const int blocks =
      std::min(row_tiles, current_device_attribute(cudaDevAttrMultiProcessorCount));
  kKernel<<<blocks, threads, shared_bytes, stream>>>(args, row_tiles);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace riskstar::cuda
