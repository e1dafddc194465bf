// The residual + LayerNorm kernel (see layernorm.cuh): one warp per row, the row in registers.
#include "kernels/cuda/layernorm.cuh"

#include <cuda_bf16.h>

#include <stdexcept>
#include <string>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"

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
  float sum = 0.0f;
#pragma unroll
  for (int i = 0; i < VPL; ++i) {
    values[i] += added[i];
    sum += values[i];
  }
  if (mode == ResidualMode::pre_norm) {
#pragma unroll
    for (int i = 0; i < VPL; ++i) {
      // The statistics below are of the stream as stored (a bf16 stream rounds first).
      values[i] = to_float(from_float<XT>(values[i]));
      if (lane + 32 * i < channels) x_row[lane + 32 * i] = from_float<XT>(values[i]);
    }
  }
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

template <typename XT, typename OutT, int VPL>
void launch_variant(ResidualMode mode, XT* x, const float* delta, const float* delta_bias,
                    const float* weight, const float* bias, int rows, int channels, float eps,
                    OutT* normed, cudaStream_t stream) {
  const int blocks = (rows + kRowsPerBlock - 1) / kRowsPerBlock;
  residual_layernorm_kernel<XT, OutT, VPL><<<blocks, kRowsPerBlock * 32, 0, stream>>>(
      mode, x, delta, delta_bias, weight, bias, rows, channels, eps, normed);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace

template <typename OutT, typename XT>
void launch_residual_layernorm(ResidualMode mode, XT* x, const float* delta,
                               const float* delta_bias, const float* weight, const float* bias,
                               int rows, int channels, float eps, OutT* normed,
                               cudaStream_t stream) {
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
