// The fused pre-norm FFN sublayer (see fused_ffn.cuh). One block of 8 warps per 128 token rows;
// warp w owns 16 of them for the whole sublayer, so nothing but the weights is shared between
// warps:
//   1. LN2 of the warp's rows (float32, the per-op LayerNorm kernel's summation order), rounded to
//      bf16 into the warp's rows of a shared-memory panel;
//   2. per chunk of 64 hidden units: the chunk of fc1 (64 x C) and of fc2 (C x 64) arrive through
//      a cp.async ring shared by the block; h = relu(panel fc1_chunk^T + bias) in registers (mma
//      m16n8k16, float32 accumulation), rounded to bf16 and reused in place as the A fragments of
//      out += h fc2_chunk^T (the accumulator layout of an n8 pair is the A layout of a k16 step);
//   3. x += out + fc2_bias, then the next norm of the new rows (a row's C values sit in the four
//      lanes of a quad: two shuffles per statistic).
// Every output is written by one thread in a fixed order: repeated runs are bit-identical.
#include "kernels/cuda/fused_ffn.cuh"

#include <cuda_bf16.h>

#include <cstdint>
#include <stdexcept>
#include <string>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;

constexpr int kWarps = 8;
constexpr int kThreads = 32 * kWarps;
constexpr int kWarpRows = 16;
constexpr int kBlockRows = kWarps * kWarpRows;
constexpr int kChunk = 64;  // hidden units per step of the ring

// Shared memory of the d_model C variant: the LN2 panel (kBlockRows x C), then kStages slots of
// one fc1 chunk (kChunk x C) and one fc2 chunk (C x kChunk). Rows are padded by 16 bytes so that
// the 8 row addresses of an ldmatrix fall on distinct banks. C 128 takes three slots (142 KB),
// C 256 two (209 KB): each the most that fits one block on a 227 KB multiprocessor.
template <int C>
struct Layout {
  static constexpr int kStages = C == 128 ? 3 : 2;
  static constexpr int kPanelStride = C + 8;
  static constexpr int kFc2Stride = kChunk + 8;
  static constexpr int kPanelElements = kBlockRows * kPanelStride;
  static constexpr int kFc1Elements = kChunk * kPanelStride;
  static constexpr int kStageElements = kFc1Elements + C * kFc2Stride;
  static constexpr std::size_t kSharedBytes =
      sizeof(bf16) * (kPanelElements + static_cast<std::size_t>(kStages) * kStageElements);
};

// Two floats as one register of bf16 (low half = first).
__device__ __forceinline__ uint32_t pack_bf16(float low, float high) {
  const __nv_bfloat162 pair = __floats2bfloat162_rn(low, high);
  return *reinterpret_cast<const uint32_t*>(&pair);
}

template <int C>
__global__ void __launch_bounds__(kThreads, 1) fused_ffn_kernel(FusedFfnArgs args) {
  using L = Layout<C>;
  constexpr int kTiles = C / 8;        // n8 tiles of the output row block
  constexpr int kPerLane = C / 32;     // LN2: lane l holds channels l, l + 32, ...
  extern __shared__ __align__(16) unsigned char shared_raw[];
  bf16* panel = reinterpret_cast<bf16*>(shared_raw);
  bf16* stages = panel + L::kPanelElements;
  const int F = args.d_ff;
  const int chunks = F / kChunk;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const long row0 = static_cast<long>(blockIdx.x) * kBlockRows + warp * kWarpRows;
  const bool active = row0 < args.rows;  // rows is a multiple of 16: a warp has all or none

  auto load_chunk = [&](int stage, int chunk) {
    bf16* fc1 = stages + stage * L::kStageElements;
    bf16* fc2 = fc1 + L::kFc1Elements;
    const bf16* fc1_src = args.fc1_weight + static_cast<long>(chunk) * kChunk * C;
    for (int i = threadIdx.x; i < kChunk * (C / 8); i += kThreads) {
      const int r = i / (C / 8), c = (i % (C / 8)) * 8;
      cp_async_16(fc1 + r * L::kPanelStride + c, fc1_src + static_cast<long>(r) * C + c);
    }
    const bf16* fc2_src = args.fc2_weight + static_cast<long>(chunk) * kChunk;
    for (int i = threadIdx.x; i < C * (kChunk / 8); i += kThreads) {
      const int r = i / (kChunk / 8), c = (i % (kChunk / 8)) * 8;
      cp_async_16(fc2 + r * L::kFc2Stride + c, fc2_src + static_cast<long>(r) * F + c);
    }
  };
  // One group per slot, empty or not, so that the wait counts below stay fixed.
  for (int s = 0; s < L::kStages - 1; ++s) {
    if (s < chunks) load_chunk(s, s);
    cp_async_commit();
  }

  // 1. LN2 while the first chunks arrive: all 16 rows' loads in flight at once, then the
  // statistics of the 16 rows interleaved.
  bf16* my_panel = panel + warp * kWarpRows * L::kPanelStride;
  if (active) {
    const float* x_rows = args.x + row0 * C;
    float v[kWarpRows][kPerLane];
#pragma unroll
    for (int r = 0; r < kWarpRows; ++r)
#pragma unroll
      for (int i = 0; i < kPerLane; ++i) v[r][i] = x_rows[r * C + lane + 32 * i];
    float mean[kWarpRows], inverse_std[kWarpRows];
#pragma unroll
    for (int r = 0; r < kWarpRows; ++r) {
      mean[r] = 0.0f;
#pragma unroll
      for (int i = 0; i < kPerLane; ++i) mean[r] += v[r][i];
    }
#pragma unroll
    for (int offset = 16; offset > 0; offset >>= 1)
#pragma unroll
      for (int r = 0; r < kWarpRows; ++r) mean[r] += __shfl_xor_sync(0xffffffffu, mean[r], offset);
#pragma unroll
    for (int r = 0; r < kWarpRows; ++r) {
      mean[r] /= C;
      inverse_std[r] = 0.0f;
#pragma unroll
      for (int i = 0; i < kPerLane; ++i) {
        const float centred = v[r][i] - mean[r];
        inverse_std[r] += centred * centred;
      }
    }
#pragma unroll
    for (int offset = 16; offset > 0; offset >>= 1)
#pragma unroll
      for (int r = 0; r < kWarpRows; ++r)
        inverse_std[r] += __shfl_xor_sync(0xffffffffu, inverse_std[r], offset);
#pragma unroll
    for (int r = 0; r < kWarpRows; ++r) inverse_std[r] = rsqrtf(inverse_std[r] / C + args.eps);
#pragma unroll
    for (int i = 0; i < kPerLane; ++i) {
      const int c = lane + 32 * i;
      const float gamma = args.ln_weight[c], beta = args.ln_bias[c];
#pragma unroll
      for (int r = 0; r < kWarpRows; ++r)
        my_panel[r * L::kPanelStride + c] =
            __float2bfloat16_rn((v[r][i] - mean[r]) * inverse_std[r] * gamma + beta);
    }
  }
  __syncwarp();

  // 2. The hidden units, one chunk at a time.
  float out[kTiles][4];
#pragma unroll
  for (int nt = 0; nt < kTiles; ++nt)
#pragma unroll
    for (int e = 0; e < 4; ++e) out[nt][e] = 0.0f;
  const int q = lane & 3;
  for (int chunk = 0; chunk < chunks; ++chunk) {
    const int next = chunk + L::kStages - 1;  // into the slot the previous step finished with
    if (next < chunks) load_chunk(next % L::kStages, next);
    cp_async_commit();
    cp_async_wait<L::kStages - 1>();  // this chunk's group (and every older one) has landed
    __syncthreads();
    const bf16* fc1 = stages + (chunk % L::kStages) * L::kStageElements;
    const bf16* fc2 = fc1 + L::kFc1Elements;
    if (active) {
      float h[8][4];
#pragma unroll
      for (int nt = 0; nt < 8; ++nt)
#pragma unroll
        for (int e = 0; e < 4; ++e) h[nt][e] = 0.0f;
#pragma unroll
      for (int ks = 0; ks < C / 16; ++ks) {
        uint32_t a[4];
        load_a_fragment(a, my_panel, L::kPanelStride, 0, ks * 16, lane);
#pragma unroll
        for (int np = 0; np < 4; ++np) {
          uint32_t b[4];
          load_b_pair(b, fc1, L::kPanelStride, np * 16, ks * 16, lane);
          mma_16816(h[2 * np], a, b[0], b[1]);
          mma_16816(h[2 * np + 1], a, b[2], b[3]);
        }
      }
      // relu(acc + bias) in bf16: tile 2s gives a0 (row g) and a1 (row g + 8) of k step s, tile
      // 2s + 1 gives a2 and a3.
      uint32_t hidden[4][4];
#pragma unroll
      for (int nt = 0; nt < 8; ++nt) {
        const __nv_bfloat162 bias = *reinterpret_cast<const __nv_bfloat162*>(
            args.fc1_bias + chunk * kChunk + nt * 8 + 2 * q);
        const float b0 = __low2float(bias), b1 = __high2float(bias);
        hidden[nt / 2][(nt % 2) * 2] = pack_bf16(fmaxf(h[nt][0] + b0, 0.0f), fmaxf(h[nt][1] + b1, 0.0f));
        hidden[nt / 2][(nt % 2) * 2 + 1] =
            pack_bf16(fmaxf(h[nt][2] + b0, 0.0f), fmaxf(h[nt][3] + b1, 0.0f));
      }
#pragma unroll
      for (int s = 0; s < kChunk / 16; ++s)
#pragma unroll
        for (int np = 0; np < kTiles / 2; ++np) {
          uint32_t b[4];
          load_b_pair(b, fc2, L::kFc2Stride, np * 16, s * 16, lane);
          mma_16816(out[2 * np], hidden[s], b[0], b[1]);
          mma_16816(out[2 * np + 1], hidden[s], b[2], b[3]);
        }
    }
    __syncthreads();  // every warp is done with this slot before it is refilled
  }
  if (!active) return;

  // 3. x += out + bias; lane 4g + q holds rows g and g + 8, columns 8 nt + 2q and + 1.
  const int g = lane >> 2;
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    float* x_row = args.x + (row0 + g + 8 * half) * C;
    float sum = 0.0f;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const int c = nt * 8 + 2 * q;
      const float2 old = *reinterpret_cast<const float2*>(x_row + c);
      out[nt][2 * half] = old.x + (out[nt][2 * half] + args.fc2_bias[c]);
      out[nt][2 * half + 1] = old.y + (out[nt][2 * half + 1] + args.fc2_bias[c + 1]);
      sum += out[nt][2 * half] + out[nt][2 * half + 1];
    }
    if (args.next == FfnNextNorm::none) {
#pragma unroll
      for (int nt = 0; nt < kTiles; ++nt)
        *reinterpret_cast<float2*>(x_row + nt * 8 + 2 * q) =
            make_float2(out[nt][2 * half], out[nt][2 * half + 1]);
      continue;
    }
    sum += __shfl_xor_sync(0xffffffffu, sum, 1);
    sum += __shfl_xor_sync(0xffffffffu, sum, 2);
    const float mean = sum / C;
    float squares = 0.0f;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const float c0 = out[nt][2 * half] - mean, c1 = out[nt][2 * half + 1] - mean;
      squares += c0 * c0 + c1 * c1;
    }
    squares += __shfl_xor_sync(0xffffffffu, squares, 1);
    squares += __shfl_xor_sync(0xffffffffu, squares, 2);
    const float scale = rsqrtf(squares / C + args.eps);
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const int c = nt * 8 + 2 * q;
      const float v0 = out[nt][2 * half], v1 = out[nt][2 * half + 1];
      const float y0 = (v0 - mean) * scale * args.next_weight[c] + args.next_bias[c];
      const float y1 = (v1 - mean) * scale * args.next_weight[c + 1] + args.next_bias[c + 1];
      if (args.next == FfnNextNorm::float32_in_place) {
        *reinterpret_cast<float2*>(x_row + c) = make_float2(y0, y1);
      } else {
        *reinterpret_cast<float2*>(x_row + c) = make_float2(v0, v1);
        *reinterpret_cast<__nv_bfloat162*>(args.next_normed + (row0 + g + 8 * half) * C + c) =
            __floats2bfloat162_rn(y0, y1);
      }
    }
  }
}

std::size_t shared_bytes_for(int channels) {
  return channels == 128 ? Layout<128>::kSharedBytes : Layout<256>::kSharedBytes;
}

template <int C>
void launch_variant(const FusedFfnArgs& args, cudaStream_t stream) {
  // Once per variant, before any capture.
  static const bool raised = [] {
    CUDA_CHECK(cudaFuncSetAttribute(fused_ffn_kernel<C>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(Layout<C>::kSharedBytes)));
    return true;
  }();
  (void)raised;
  const int blocks = (args.rows + kBlockRows - 1) / kBlockRows;
  fused_ffn_kernel<C><<<blocks, kThreads, Layout<C>::kSharedBytes, stream>>>(args);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace

bool fused_ffn_supports(int rows, int channels, int d_ff, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "fused FFN: " + reason;
    return false;
  };
  if (channels != 128 && channels != 256)
    return fail("d_model " + std::to_string(channels) + " (it takes 128 or 256)");
  if (d_ff <= 0 || d_ff % kChunk != 0)
    return fail("d_ff " + std::to_string(d_ff) + " not a multiple of 64");
  if (rows <= 0 || rows % kWarpRows != 0)
    return fail("rows " + std::to_string(rows) + " not a multiple of 16");
  if (current_device_attribute(cudaDevAttrComputeCapabilityMajor) < 8)
    return fail("needs compute capability 8.0 (bf16 mma, cp.async)");
  if (shared_bytes_for(channels) >
      static_cast<std::size_t>(current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin)))
    return fail("needs " + std::to_string(shared_bytes_for(channels)) +
                " bytes of shared memory a block, more than this device has");
  return true;
}

void launch_fused_ffn(const FusedFfnArgs& args, cudaStream_t stream) {
  std::string why;
  if (!fused_ffn_supports(args.rows, args.channels, args.d_ff, &why)) throw std::invalid_argument(why);
  if (args.next != FfnNextNorm::none && (args.next_weight == nullptr || args.next_bias == nullptr))
    throw std::invalid_argument("fused FFN: a next norm needs its weight and bias");
  if (args.next == FfnNextNorm::bf16_normed && args.next_normed == nullptr)
    throw std::invalid_argument("fused FFN: bf16_normed needs next_normed");
  if (args.channels == 128) return launch_variant<128>(args, stream);
  launch_variant<256>(args, stream);
}

}  // namespace riskstar::cuda
