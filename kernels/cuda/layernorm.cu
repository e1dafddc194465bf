// The residual + LayerNorm kernels (see layernorm.cuh), the row in registers: for d_model a
// multiple of 8 from 64 to 1024, a group of 8 to 32 lanes per row with 16-byte accesses
// (vector_rows.cuh); otherwise one warp per row, a channel per lane and step.
#include "kernels/cuda/layernorm.cuh"

#include <cuda_bf16.h>

#include <stdexcept>
#include <string>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/vector_rows.cuh"

namespace riskstar::cuda {
namespace {

constexpr int kRowsPerBlock = 4;

// Lane l holds channels l, l + 32, ..., (VPL of them): coalesced 128-byte accesses per step.
template <typename XT, typename OutT, int VPL>
__global__ void __launch_bounds__(kRowsPerBlock * 32)
    residual_layernorm_kernel(ResidualMode mode, XT* __restrict__ x,
                              const float* __restrict__ delta,
                              const float* __restrict__ delta_bias,
                              const float* __restrict__ weight, const float* __restrict__ bias,
                              int rows, int channels, float eps, OutT* __restrict__ normed) {
  wait_for_previous_grid();
  allow_next_grid();
  const int lane = threadIdx.x & 31;
  const long row = static_cast<long>(blockIdx.x) * kRowsPerBlock + (threadIdx.x >> 5);
  if (row >= rows) return;
  XT* x_row = x + row * channels;
  // All loads first, so the row's 3 * VPL loads are in flight together.
  float values[VPL], added[VPL];
#pragma unroll
  for (int i = 0; i < VPL; ++i) {
    const int c = lane + 32 * i;
    values[i] = c < channels ? to_float(x_row[c]) : 0.0f;
    added[i] = 0.0f;
    if (mode != ResidualMode::norm_only && c < channels) {
      if (delta != nullptr) added[i] = delta[row * channels + c];
      if (delta_bias != nullptr) added[i] += delta_bias[c];
    }
  }
#pragma unroll
  for (int i = 0; i < VPL; ++i) values[i] += added[i];
  if (mode == ResidualMode::pre_norm) {
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      // The statistics below are of the stream as stored (a bf16 stream rounds first).
      values[i] = to_float(from_float<XT>(values[i]));
      if (lane + 32 * i < channels) x_row[lane + 32 * i] = from_float<XT>(values[i]);
    }
  }
  float sum = 0.0f;
#pragma unroll
  for (int i = 0; i < VPL; ++i) sum += values[i];
  const float mean = warp_sum(sum) / channels;
  float squares = 0.0f;
#pragma unroll
  for (int i = 0; i < VPL; ++i) {
    const int c = lane + 32 * i;
    const float centred = c < channels ? values[i] - mean : 0.0f;
    squares += centred * centred;
  }
  const float inverse_std = rsqrtf(warp_sum(squares) / channels + eps);
#pragma unroll
  for (int i = 0; i < VPL; ++i) {
    const int c = lane + 32 * i;
    if (c < channels) {
      const float y = (values[i] - mean) * inverse_std * weight[c] + bias[c];
      if (mode == ResidualMode::post_norm) x_row[c] = from_float<XT>(y);
      if (normed != nullptr) normed[row * channels + c] = from_float<OutT>(y);
    }
  }
}

constexpr int kVectorWarps = 8;
// Rows of 32 / G each that a warp of the vector kernel loads together: two where a lane holds at
// most two vectors of a row.
__host__ __device__ constexpr int vector_steps(int depth) { return depth <= 2 ? 2 : 1; }

// The vector kernel: G lanes per row, V vectors of 8 channels a lane (vector_rows.cuh), each warp
// kSteps x 32 / G rows with all their loads in flight together. The weight and bias of the lane's
// channels are loaded once. Statistics in float32 as in the one-warp kernel (sum, then centred
// squares), over the stream as stored: a bf16 stream's pre_norm sum is rounded first.
template <typename XT, typename OutT, int G, int V>
__global__ void __launch_bounds__(kVectorWarps * 32)
    residual_layernorm_vector_kernel(ResidualMode mode, XT* __restrict__ x,
                                     const float* __restrict__ delta,
                                     const float* __restrict__ delta_bias,
                                     const float* __restrict__ weight,
                                     const float* __restrict__ bias, int rows, int channels,
                                     float eps, OutT* __restrict__ normed) {
  constexpr int kGroups = 32 / G;            // rows a warp holds at once
  constexpr int kSteps = vector_steps(V);    // of kGroups rows each, loaded together
  const int lane = threadIdx.x & 31;
  const int member = lane % G;
  const long warp = static_cast<long>(blockIdx.x) * kVectorWarps + (threadIdx.x >> 5);
  const long first_row = warp * kGroups * kSteps + lane / G;
  bool valid[V];
  float gamma[V][8], beta[V][8];
  load_row_affine<G, V>(weight, bias, channels, member, valid, gamma, beta);
  wait_for_previous_grid();  // the weights above are the model's; x and delta are the pass's
  allow_next_grid();
  float values[kSteps][V][8];
#pragma unroll
  for (int s = 0; s < kSteps; ++s) {
    const long row = first_row + s * kGroups;
#pragma unroll
    for (int v = 0; v < V; ++v) {
      const int c = vector_channel<G>(v, member);
#pragma unroll
      for (int e = 0; e < 8; ++e) values[s][v][e] = 0.0f;
      if (row >= rows || !valid[v]) continue;
      load8(x + row * channels + c, values[s][v]);
      if (mode == ResidualMode::norm_only) continue;
      // x + (delta + delta_bias), the one-warp kernel's order.
      float added[8] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
      if (delta != nullptr) load8(delta + row * channels + c, added);
      if (delta_bias != nullptr) {
        float row_bias[8];
        load8(delta_bias + c, row_bias);
#pragma unroll
        for (int e = 0; e < 8; ++e) added[e] += row_bias[e];
      }
#pragma unroll
      for (int e = 0; e < 8; ++e) values[s][v][e] += added[e];
    }
  }
#pragma unroll
  for (int s = 0; s < kSteps; ++s) {
    const long row = first_row + s * kGroups;
    const bool present = row < rows;  // absent rows still take part in the group's shuffles
    if (mode == ResidualMode::pre_norm) {
#pragma unroll
      for (int v = 0; v < V; ++v) {
#pragma unroll
        for (int e = 0; e < 8; ++e) values[s][v][e] = to_float(from_float<XT>(values[s][v][e]));
        if (present && valid[v])
          store8(x + row * channels + vector_channel<G>(v, member), values[s][v]);
      }
    }
    float mean, inverse_std;
    row_moments<G, V>(values[s], valid, channels, eps, mean, inverse_std);
    if (!present) continue;
#pragma unroll
    for (int v = 0; v < V; ++v) {
      if (!valid[v]) continue;
      const int c = vector_channel<G>(v, member);
      float y[8];
#pragma unroll
      for (int e = 0; e < 8; ++e)
        y[e] = (values[s][v][e] - mean) * inverse_std * gamma[v][e] + beta[v][e];
      if (mode == ResidualMode::post_norm) store8(x + row * channels + c, y);
      if (normed != nullptr) store8(normed + row * channels + c, y);
    }
  }
}

template <typename XT, typename OutT, int G, int V>
void launch_vector_variant(ResidualMode mode, XT* x, const float* delta, const float* delta_bias,
                           const float* weight, const float* bias, int rows, int channels,
                           float eps, OutT* normed, cudaStream_t stream) {
  constexpr int kRowsPerVectorBlock = kVectorWarps * (32 / G) * vector_steps(V);
  const int blocks = (rows + kRowsPerVectorBlock - 1) / kRowsPerVectorBlock;
  launch_dependent(residual_layernorm_vector_kernel<XT, OutT, G, V>, blocks, kVectorWarps * 32, 0,
                   stream, mode, x, delta, delta_bias, weight, bias, rows, channels, eps, normed);
}

template <typename XT, typename OutT, int VPL>
void launch_variant(ResidualMode mode, XT* x, const float* delta, const float* delta_bias,
                    const float* weight, const float* bias, int rows, int channels, float eps,
                    OutT* normed, cudaStream_t stream) {
  const int blocks = (rows + kRowsPerBlock - 1) / kRowsPerBlock;
  launch_dependent(residual_layernorm_kernel<XT, OutT, VPL>, blocks, kRowsPerBlock * 32, 0, stream,
                   mode, x, delta, delta_bias, weight, bias, rows, channels, eps, normed);
}

}  // namespace

template <typename OutT, typename XT>
void launch_residual_layernorm(ResidualMode mode, XT* x, const float* delta,
                               const float* delta_bias, const float* weight, const float* bias,
                               int rows, int channels, float eps, OutT* normed,
                               cudaStream_t stream) {
  if (vector_row_lanes(channels) != 0 &&
      vector_aligned({x, delta, delta_bias, weight, bias, normed})) {
    const int lanes = vector_row_lanes(channels), depth = vector_row_depth(channels);
#define RISKSTAR_VECTOR_LN(G, V)                                                              \
  if (lanes == G && depth == V)                                                               \
    return launch_vector_variant<XT, OutT, G, V>(mode, x, delta, delta_bias, weight, bias, rows, \
                                                 channels, eps, normed, stream)
    RISKSTAR_VECTOR_LN(8, 1);
    RISKSTAR_VECTOR_LN(16, 1);
    RISKSTAR_VECTOR_LN(32, 1);
    RISKSTAR_VECTOR_LN(32, 2);
    RISKSTAR_VECTOR_LN(32, 3);
    RISKSTAR_VECTOR_LN(32, 4);
#undef RISKSTAR_VECTOR_LN
  }
  const int per_lane = (channels + 31) / 32;
#define RISKSTAR_LN(VPL) \
  return launch_variant<XT, OutT, VPL>(mode, x, delta, delta_bias, weight, bias, rows, channels, \
                                       eps, normed, stream)
  if (per_lane <= 1) RISKSTAR_LN(1);
  if (per_lane <= 2) RISKSTAR_LN(2);
  if (per_lane <= 4) RISKSTAR_LN(4);
  if (per_lane <= 8) RISKSTAR_LN(8);
  if (per_lane <= 12) RISKSTAR_LN(12);
  if (per_lane <= 16) RISKSTAR_LN(16);
  if (per_lane <= 20) RISKSTAR_LN(20);
  if (per_lane <= 24) RISKSTAR_LN(24);
  if (per_lane <= 28) RISKSTAR_LN(28);
  if (per_lane <= 32) RISKSTAR_LN(32);
#undef RISKSTAR_LN
  throw std::invalid_argument("layernorm: d_model " + std::to_string(channels) +
                              " is over the CUDA kernels' limit of 1024: run with --device cpu");
}

#define RISKSTAR_LN_INSTANCE(OutT, XT)                                                         \
  template void launch_residual_layernorm<OutT, XT>(ResidualMode, XT*, const float*, const float*, \
                                                    const float*, const float*, int, int, float,   \
                                                    OutT*, cudaStream_t);
RISKSTAR_LN_INSTANCE(float, float)
RISKSTAR_LN_INSTANCE(__nv_bfloat16, float)
RISKSTAR_LN_INSTANCE(__nv_bfloat16, __nv_bfloat16)
#undef RISKSTAR_LN_INSTANCE

}  // namespace riskstar::cuda
