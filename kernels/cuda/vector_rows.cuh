// Rows of C channels, C a multiple of 8, spread over aligned groups of G lanes as vectors of 8
// channels (one 16-byte access in bf16): member m of a group (lane % G) holds vectors m, m + G, ...
// (V of them), vector v covering channels 8 (v G + m) .. + 7. A warp so holds 32 / G rows at once,
// which keeps the per-row instruction count of the LayerNorm kernels (layernorm.cu, pool_head.cu)
// near their memory traffic: at C = 128 a row is 16 lanes of one 16-byte access each, where the
// one-warp-per-row kernel issued four 2-byte loads a lane. Included from .cu files only.
#pragma once

#include <cstdint>
#include <initializer_list>

#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {

// The group width a row of `channels` takes, or 0 where the vector kernels do not apply
// (channels not a multiple of 8, under 64 or over 1024): 8, 16 or 32 lanes.
__host__ __device__ constexpr int vector_row_lanes(int channels) {
  if (channels % 8 != 0 || channels < 64 || channels > 1024) return 0;
  const int vectors = channels / 8;
  return vectors >= 32 ? 32 : (vectors > 8 ? 16 : 8);
}

// Vectors per lane (1 to 4) for that width.
__host__ __device__ constexpr int vector_row_depth(int channels) {
  const int lanes = vector_row_lanes(channels);
  return lanes == 0 ? 0 : (channels / 8 + lanes - 1) / lanes;
}

// Whether every pointer is 16-byte aligned (rows of a multiple of 8 channels then stay aligned).
inline bool vector_aligned(std::initializer_list<const void*> pointers) {
  for (const void* p : pointers)
    if (reinterpret_cast<std::uintptr_t>(p) % 16 != 0) return false;
  return true;
}

// First channel of the lane's vector v.
template <int G>
__device__ __forceinline__ int vector_channel(int v, int member) {
  return 8 * (v * G + member);
}

// The lane's share of a LayerNorm's weight and bias (gamma, beta) for its vectors, and which of
// its vectors lie inside the row (valid).
template <int G, int V>
__device__ __forceinline__ void load_row_affine(const float* weight, const float* bias,
                                                int channels, int member, bool (&valid)[V],
                                                float (&gamma)[V][8], float (&beta)[V][8]) {
#pragma unroll
  for (int v = 0; v < V; ++v) {
    const int c = vector_channel<G>(v, member);
    valid[v] = c < channels;
    if (valid[v]) {
      load8(weight + c, gamma[v]);
      load8(bias + c, beta[v]);
    }
  }
}

// The mean and 1 / std of one row from its group's values (zeros in the vectors past the row's
// end, which `valid` marks): float32, the sum first, then the centred squares.
template <int G, int V>
__device__ __forceinline__ void row_moments(const float (&values)[V][8], const bool (&valid)[V],
                                            int channels, float eps, float& mean,
                                            float& inverse_std) {
  float sum = 0.0f;
#pragma unroll
  for (int v = 0; v < V; ++v)
#pragma unroll
    for (int e = 0; e < 8; ++e) sum += values[v][e];
  mean = group_sum<G>(sum) / channels;
  float squares = 0.0f;
#pragma unroll
  for (int v = 0; v < V; ++v)
#pragma unroll
    for (int e = 0; e < 8; ++e) {
      const float centred = valid[v] ? values[v][e] - mean : 0.0f;
      squares += centred * centred;
    }
  inverse_std = rsqrtf(group_sum<G>(squares) / channels + eps);
}

}  // namespace riskstar::cuda
