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
//
// Two kernels share that plan and its LayerNorm prologue and epilogue. fused_ffn_kernel runs the
// products as mma.sync (sm_80 on), each warp reading its B fragments from shared memory itself.
// fused_ffn_wgmma_kernel (sm_90a) runs them as warpgroup MMAs: the two warpgroups of the block
// (64 rows each) take A from shared memory (LN2) or registers (the hidden), and the tensor cores
// read each weight chunk from shared memory once per warpgroup, not once per warp. Its d_model 128
// variant can also run the attention sublayer's output projection first (project_then_normalise).
#include "kernels/cuda/fused_ffn.cuh"

#include <cuda_bf16.h>

#include <cstdint>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/wgmma.cuh"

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


// 1. LN2 of one warp's 16 rows (float32, the per-op LayerNorm kernel's summation order), rounded
// to bf16 into the block's panel at element panel_offset(r, c) for row r of the warp, channel c:
// all 16 rows' loads in flight at once, then the statistics of the 16 rows interleaved. A warp
// without rows writes zeros, so that the warpgroup products read finite values.
template <int C, typename PanelOffset>
__device__ __forceinline__ void normalise_warp_rows(const FusedFfnArgs& args, long row0,
                                                    bool active, int lane, bf16* panel,
                                                    PanelOffset panel_offset) {
  constexpr int kPerLane = C / 32;  // lane l holds channels l, l + 32, ...
  if (!active) {
#pragma unroll
    for (int r = 0; r < kWarpRows; ++r)
#pragma unroll
      for (int i = 0; i < kPerLane; ++i)
        panel[panel_offset(r, lane + 32 * i)] = __float2bfloat16_rn(0.0f);
    return;
  }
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
      panel[panel_offset(r, c)] =
          __float2bfloat16_rn((v[r][i] - mean[r]) * inverse_std[r] * gamma + beta);
  }
}

// relu(h + fc1 bias) of one 64-unit hidden chunk in bf16, as the A fragments of the chunk's four
// k16 steps of fc2: tile 2s gives a0 (row g) and a1 (row g + 8) of step s, tile 2s + 1 gives a2
// and a3.
__device__ __forceinline__ void hidden_fragments(const float (&h)[8][4], const bf16* fc1_bias,
                                                 int q, uint32_t (&hidden)[4][4]) {
#pragma unroll
  for (int nt = 0; nt < 8; ++nt) {
    const __nv_bfloat162 bias = *reinterpret_cast<const __nv_bfloat162*>(fc1_bias + nt * 8 + 2 * q);
    const float b0 = __low2float(bias), b1 = __high2float(bias);
    hidden[nt / 2][(nt % 2) * 2] = pack_bf16(fmaxf(h[nt][0] + b0, 0.0f), fmaxf(h[nt][1] + b1, 0.0f));
    hidden[nt / 2][(nt % 2) * 2 + 1] =
        pack_bf16(fmaxf(h[nt][2] + b0, 0.0f), fmaxf(h[nt][3] + b1, 0.0f));
  }
}

// 3. x += out + bias for one warp's 16 rows (or, kAddResidual false, x = out: out already holds
// it), then the next norm of the new rows; lane 4g + q holds rows g and g + 8, columns 8 nt + 2q
// and + 1 (out in the mma.m16n8k16 C layout, tile by tile).
template <int C, bool kAddResidual = true>
__device__ __forceinline__ void add_and_normalise(const FusedFfnArgs& args, long row0, int lane,
                                                  float (&out)[C / 8][4]) {
  constexpr int kTiles = C / 8;
  const int g = lane >> 2;
  const int q = lane & 3;
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    float* x_row = args.x + (row0 + g + 8 * half) * C;
    float sum = 0.0f;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const int c = nt * 8 + 2 * q;
      if constexpr (kAddResidual) {
        const float2 old = *reinterpret_cast<const float2*>(x_row + c);
        out[nt][2 * half] = old.x + (out[nt][2 * half] + args.fc2_bias[c]);
        out[nt][2 * half + 1] = old.y + (out[nt][2 * half + 1] + args.fc2_bias[c + 1]);
      }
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

template <int C>
__global__ void __launch_bounds__(kThreads, 1) fused_ffn_kernel(FusedFfnArgs args) {
  using L = Layout<C>;
  constexpr int kTiles = C / 8;  // n8 tiles of the output row block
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

  // 1. LN2 while the first chunks arrive.
  bf16* my_panel = panel + warp * kWarpRows * L::kPanelStride;
  if (active)
    normalise_warp_rows<C>(args, row0, true, lane, my_panel,
                           [](int r, int c) { return r * L::kPanelStride + c; });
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
      uint32_t hidden[4][4];
      hidden_fragments(h, args.fc1_bias + chunk * kChunk, q, hidden);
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
  if (active) add_and_normalise<C>(args, row0, lane, out);
}

// ---- the warpgroup variant (sm_90a) -------------------------------------------------------------

constexpr int kWarpgroupRows = 64;
// The projection's variant is built for d_model 128 only: at 256 its 128 accumulators a thread
// and the projection epilogue spill (ptxas, sm_90a).
constexpr int kProjectionChannels = 128;

// Shared memory of the d_model C warpgroup variant: the LN2 panel (two warpgroups' 64 x C tiles),
// then kStages slots of one fc1 chunk (kChunk x C) and one fc2 chunk (C x kChunk), all in
// core-matrix order (no padding: a core matrix row is 16 contiguous bytes, so the 8 row reads of
// a phase fall on distinct banks). C 128: four slots (160 KB); C 256: two (192 KB).
template <int C>
struct WarpgroupLayout {
  static constexpr int kStages = C == 128 ? 4 : 2;
  static constexpr int kPanelElements = kBlockRows * C;
  static constexpr int kFc1Elements = kChunk * C;
  static constexpr int kStageElements = 2 * kChunk * C;
  static constexpr std::size_t kSharedBytes =
      sizeof(bf16) * (kPanelElements + static_cast<std::size_t>(kStages) * kStageElements);
};

// With a projection (args.attention set), before the FFN, on the same ring: proj chunks of 128
// output columns x C (the slot size), out = attention proj^T; then x1 = x + (out + proj bias) in
// registers, LN2(x1) into the panel, and out = x1 + fc2 bias, onto which the FFN accumulates:
// x2 = x1 + fc2 bias + fc2(...). So x is read once and written once for both sublayers.
template <int C>
__device__ __forceinline__ void project_then_normalise(const FusedFfnArgs& args, long row0,
                                                       bool active, int lane, bf16* group_panel,
                                                       int group_row0, float (&out)[C / 8][4]) {
  constexpr int kTiles = C / 8;
  const int g = lane >> 2;
  const int q = lane & 3;
  float mean[2], scale[2];
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const float* x_row = args.x + (row0 + g + 8 * half) * C;
    float sum = 0.0f;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const int c = nt * 8 + 2 * q;
      const float2 old = active ? *reinterpret_cast<const float2*>(x_row + c) : make_float2(0.0f, 0.0f);
      out[nt][2 * half] = old.x + (out[nt][2 * half] + args.proj_bias[c]);
      out[nt][2 * half + 1] = old.y + (out[nt][2 * half + 1] + args.proj_bias[c + 1]);
      sum += out[nt][2 * half] + out[nt][2 * half + 1];
    }
    sum += __shfl_xor_sync(0xffffffffu, sum, 1);
    sum += __shfl_xor_sync(0xffffffffu, sum, 2);
    mean[half] = sum / C;
    float squares = 0.0f;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const float c0 = out[nt][2 * half] - mean[half], c1 = out[nt][2 * half + 1] - mean[half];
      squares += c0 * c0 + c1 * c1;
    }
    squares += __shfl_xor_sync(0xffffffffu, squares, 1);
    squares += __shfl_xor_sync(0xffffffffu, squares, 2);
    scale[half] = rsqrtf(squares / C + args.eps);
  }
  __syncthreads();  // every warpgroup's products have read the attention rows in the panel
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const int r = group_row0 + g + 8 * half;
#pragma unroll
    for (int nt = 0; nt < kTiles; ++nt) {
      const int c = nt * 8 + 2 * q;
      const float v0 = out[nt][2 * half], v1 = out[nt][2 * half + 1];
      *reinterpret_cast<__nv_bfloat162*>(group_panel + core_matrix_offset(r, c, kWarpgroupRows)) =
          __floats2bfloat162_rn((v0 - mean[half]) * scale[half] * args.ln_weight[c] + args.ln_bias[c],
                                (v1 - mean[half]) * scale[half] * args.ln_weight[c + 1] +
                                    args.ln_bias[c + 1]);
      out[nt][2 * half] = v0 + args.fc2_bias[c];
      out[nt][2 * half + 1] = v1 + args.fc2_bias[c + 1];
    }
  }
  fence_proxy_async();  // LN2's rows, before the tensor cores read them
}

template <int C, bool kProjection>
__global__ void __launch_bounds__(kThreads, 1) fused_ffn_wgmma_kernel(FusedFfnArgs args) {
  // Built for every target, but launched only where wgmma_compiled_for_current_device(): elsewhere
  // the wgmma helpers trap.
  using L = WarpgroupLayout<C>;
  constexpr int kTiles = C / 8;
  constexpr int kProjColumns = 128;  // output columns of one projection chunk: one slot
  constexpr uint32_t kCoreBytes = 128;  // one core matrix; also the stride between row groups
  extern __shared__ __align__(128) unsigned char wgmma_shared_raw[];
  bf16* panel = reinterpret_cast<bf16*>(wgmma_shared_raw);
  bf16* stages = panel + L::kPanelElements;
  const int F = args.d_ff;
  const int proj_chunks = kProjection ? C / kProjColumns : 0;
  const int chunks = proj_chunks + F / kChunk;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const long block_row0 = static_cast<long>(blockIdx.x) * kBlockRows;
  const long row0 = block_row0 + warp * kWarpRows;
  const bool active = row0 < args.rows;

  // Eight consecutive threads copy the 8 rows of one core matrix (128 contiguous bytes of shared
  // memory); a warp covers 8 rows x 64 contiguous bytes of each source row.
  auto load_tile = [&](bf16* tile, const bf16* source, long source_stride, int rows, int depth) {
    for (int i = threadIdx.x; i < rows * (depth / 8); i += kThreads) {
      const int row_in_group = i & 7;
      const int k_group = (i >> 3) % (depth / 8);
      const int row = ((i >> 3) / (depth / 8)) * 8 + row_in_group;
      cp_async_16(tile + core_matrix_offset(row, k_group * 8, rows),
                  source + row * source_stride + k_group * 8);
    }
  };
  // Chunk i of the ring: the projection's first, then the FFN's.
  auto load_chunk = [&](int stage, int chunk) {
    bf16* slot = stages + stage * L::kStageElements;
    if (chunk < proj_chunks) {
      load_tile(slot, args.proj_weight + static_cast<long>(chunk) * kProjColumns * C, C,
                kProjColumns, C);
      return;
    }
    const int hidden_chunk = chunk - proj_chunks;
    load_tile(slot, args.fc1_weight + static_cast<long>(hidden_chunk) * kChunk * C, C, kChunk, C);
    load_tile(slot + L::kFc1Elements, args.fc2_weight + static_cast<long>(hidden_chunk) * kChunk,
              F, C, kChunk);
  };

  bf16* group_panel = panel + (warp / 4) * kWarpgroupRows * C;
  const int group_row0 = (warp % 4) * kWarpRows;
  if constexpr (kProjection) {
    // x is first read after the projection: its warp's 16 rows (C floats each) head for L2 now.
    if (active) {
      constexpr int kLines = kWarpRows * C * 4 / 128;
      for (int line = lane; line < kLines; line += 32)
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(args.x + row0 * C + line * 32));
    }
    // The block's attention rows into the panel, in the first copy group (rows past the end:
    // zeros).
    for (int i = threadIdx.x; i < kBlockRows * (C / 8); i += kThreads) {
      const int row_in_group = i & 7;
      const int k_group = (i >> 3) % (C / 8);
      const int row = ((i >> 3) / (C / 8)) * 8 + row_in_group;
      bf16* target = panel + (row / kWarpgroupRows) * kWarpgroupRows * C +
                     core_matrix_offset(row % kWarpgroupRows, k_group * 8, kWarpgroupRows);
      if (block_row0 + row < args.rows)
        cp_async_16(target, args.attention + (block_row0 + row) * C + k_group * 8);
      else
        *reinterpret_cast<uint4*>(target) = make_uint4(0u, 0u, 0u, 0u);
    }
  }
  for (int s = 0; s < L::kStages - 1; ++s) {
    if (s < chunks) load_chunk(s, s);
    cp_async_commit();
  }

  // 1. Without a projection, LN2 of x into the warpgroup's 64-row tile of the panel; warp w % 4
  // owns its rows 16 (w % 4) on.
  if constexpr (!kProjection) {
    normalise_warp_rows<C>(args, row0, active, lane, group_panel, [&](int r, int c) {
      return core_matrix_offset(group_row0 + r, c, kWarpgroupRows);
    });
  }
  fence_proxy_async();  // the panel's generic-proxy writes, before the tensor cores read them

  // 2. The ring's chunks; both warpgroups walk the same ring.
  float out[kTiles][4];
#pragma unroll
  for (int nt = 0; nt < kTiles; ++nt)
#pragma unroll
    for (int e = 0; e < 4; ++e) out[nt][e] = 0.0f;
  float h[8][4];
#pragma unroll
  for (int nt = 0; nt < 8; ++nt)
#pragma unroll
    for (int e = 0; e < 4; ++e) h[nt][e] = 0.0f;
  const int q = lane & 3;
  // The ring: acquire() waits for the next chunk (and refills the slot the previous one used),
  // release() lets both warpgroups finish with it first.
  int consumed = 0;
  auto acquire = [&]() {
    const int next = consumed + L::kStages - 1;
    if (next < chunks) load_chunk(next % L::kStages, next);
    cp_async_commit();
    cp_async_wait<L::kStages - 1>();
    fence_proxy_async();  // this thread's copies, visible to the tensor cores after the barrier
    __syncthreads();
    return static_cast<const bf16*>(stages + (consumed % L::kStages) * L::kStageElements);
  };
  auto release = [&]() {
    __syncthreads();
    ++consumed;
  };
  if constexpr (kProjection) {
#pragma unroll
    for (int pc = 0; pc < C / kProjColumns; ++pc) {
      // out columns 128 pc .. + 127 = attention panel (64 x C) proj_chunk^T.
      const bf16* slot = acquire();
      wgmma_fence();
#pragma unroll
      for (int ks = 0; ks < C / 16; ++ks) {
        const uint64_t a = wgmma_descriptor(group_panel + ks * 2 * (kWarpgroupRows / 8) * 64,
                                            kWarpgroupRows * 16, kCoreBytes);
#pragma unroll
        for (int p = 0; p < kProjColumns / 64; ++p) {
          const uint64_t b = wgmma_descriptor(slot + ks * 2 * (kProjColumns / 8) * 64 + p * 8 * 64,
                                              kProjColumns * 16, kCoreBytes);
          wgmma_m64n64k16_ss(*reinterpret_cast<float(*)[8][4]>(out[8 * (2 * pc + p)]), a, b,
                             ks > 0);
        }
      }
      wgmma_commit();
      wgmma_wait<0>();
      wgmma_pin(out);
      if (pc == C / kProjColumns - 1)
        project_then_normalise<C>(args, row0, active, lane, group_panel, group_row0, out);
      release();
    }
  }
  for (int hidden_chunk = 0; hidden_chunk < F / kChunk; ++hidden_chunk) {
    const bf16* fc1 = acquire();
    const bf16* fc2 = fc1 + L::kFc1Elements;
    // h = LN2 panel (64 x C) fc1_chunk^T: C / 16 k steps of two core matrices each.
    wgmma_fence();
#pragma unroll
    for (int ks = 0; ks < C / 16; ++ks) {
      const uint64_t a = wgmma_descriptor(group_panel + ks * 2 * (kWarpgroupRows / 8) * 64,
                                          kWarpgroupRows * 16, kCoreBytes);
      const uint64_t b = wgmma_descriptor(fc1 + ks * 2 * (kChunk / 8) * 64, kChunk * 16, kCoreBytes);
      wgmma_m64n64k16_ss(h, a, b, ks > 0);
    }
    wgmma_commit();
    wgmma_wait<0>();
    wgmma_pin(h);
    uint32_t hidden[4][4];
    hidden_fragments(h, args.fc1_bias + hidden_chunk * kChunk, q, hidden);
    // out += hidden (64 x 64) fc2_chunk^T, 64 output columns (8 core matrices) per instruction.
    wgmma_fence();
#pragma unroll
    for (int s = 0; s < kChunk / 16; ++s)
#pragma unroll
      for (int p = 0; p < C / 64; ++p) {
        const uint64_t b =
            wgmma_descriptor(fc2 + s * 2 * (C / 8) * 64 + p * 8 * 64, C * 16, kCoreBytes);
        wgmma_m64n64k16_rs(*reinterpret_cast<float(*)[8][4]>(out[8 * p]), hidden[s], b, true);
      }
    wgmma_commit();
    wgmma_wait<0>();
    wgmma_pin(out);
    release();  // both warpgroups are done with this slot before it is refilled
  }
  if (active) add_and_normalise<C, !kProjection>(args, row0, lane, out);
}

// Opt-in (RISKSTAR_FUSED_FFN_WGMMA=1): its tests pass, but on the one card it has run on (an H200)
// the per-op FFN was faster still (bench/HISTORY.md "v9 and v10 measured"); an H100 run decides.
bool wgmma_enabled_by_environment() {
  static const bool enabled = [] {
    const char* value = std::getenv("RISKSTAR_FUSED_FFN_WGMMA");
    return value != nullptr && std::string(value) == "1";
  }();
  return enabled;
}

// The mma.sync kernel's, which any supported device may run. The warpgroup kernel's layouts (160
// and 192 KB) run only on compute capability 9.0, whose blocks take up to 227 KB.
std::size_t shared_bytes_for(int channels) {
  static_assert(WarpgroupLayout<128>::kSharedBytes <= 227 * 1024 &&
                WarpgroupLayout<256>::kSharedBytes <= 227 * 1024);
  return channels == 128 ? Layout<128>::kSharedBytes : Layout<256>::kSharedBytes;
}

template <typename Kernel>
void launch_with_shared(Kernel kernel, std::size_t shared, const FusedFfnArgs& args,
                        cudaStream_t stream) {
  const int blocks = (args.rows + kBlockRows - 1) / kBlockRows;
  kernel<<<blocks, kThreads, shared, stream>>>(args);
  CUDA_CHECK(cudaGetLastError());
}

template <int C>
void launch_variant(const FusedFfnArgs& args, bool warpgroups, cudaStream_t stream) {
  // Once per variant, before any capture.
  static const bool raised = [] {
    CUDA_CHECK(cudaFuncSetAttribute(fused_ffn_kernel<C>, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(Layout<C>::kSharedBytes)));
    if (wgmma_compiled_for_current_device()) {
      CUDA_CHECK(cudaFuncSetAttribute(fused_ffn_wgmma_kernel<C, false>,
                                      cudaFuncAttributeMaxDynamicSharedMemorySize,
                                      static_cast<int>(WarpgroupLayout<C>::kSharedBytes)));
      if constexpr (C == kProjectionChannels)
        CUDA_CHECK(cudaFuncSetAttribute(fused_ffn_wgmma_kernel<C, true>,
                                        cudaFuncAttributeMaxDynamicSharedMemorySize,
                                        static_cast<int>(WarpgroupLayout<C>::kSharedBytes)));
    }
    return true;
  }();
  (void)raised;
  if constexpr (C == kProjectionChannels) {
    if (warpgroups && args.attention != nullptr)
      return launch_with_shared(fused_ffn_wgmma_kernel<C, true>, WarpgroupLayout<C>::kSharedBytes,
                                args, stream);
  }
  if (warpgroups)
    launch_with_shared(fused_ffn_wgmma_kernel<C, false>, WarpgroupLayout<C>::kSharedBytes, args, stream);
  else
    launch_with_shared(fused_ffn_kernel<C>, Layout<C>::kSharedBytes, args, stream);
}

// 1 where this binary holds the sm_90a code of the warpgroup kernels for the current device.
__global__ void wgmma_compiled_kernel(int* compiled) { *compiled = RISKSTAR_HAS_WGMMA; }

}  // namespace

bool wgmma_compiled_for_current_device() {
  static const bool compiled = [] {
    if (current_device_attribute(cudaDevAttrComputeCapabilityMajor) != 9 ||
        current_device_attribute(cudaDevAttrComputeCapabilityMinor) != 0)
      return false;
    DeviceBuffer<int> flag(1);
    wgmma_compiled_kernel<<<1, 1>>>(flag.get());
    CUDA_CHECK(cudaGetLastError());
    int host = 0;
    flag.download(&host, 1);
    return host == 1;
  }();
  return compiled;
}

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
  wgmma_compiled_for_current_device();  // answered now, before any graph capture
  return true;
}

bool fused_ffn_wgmma_available() { return wgmma_compiled_for_current_device(); }

bool fused_ffn_projection_allowed() {
  static const bool allowed = [] {
    const char* value = std::getenv("RISKSTAR_FUSED_FFN_PROJECTION");
    return value == nullptr || std::string(value) != "0";
  }();
  return allowed;
}

bool fused_ffn_wgmma_chosen() {
  return fused_ffn_wgmma_available() && wgmma_enabled_by_environment();
}

void launch_fused_ffn(const FusedFfnArgs& args, cudaStream_t stream) {
  std::string why;
  if (!fused_ffn_supports(args.rows, args.channels, args.d_ff, &why)) throw std::invalid_argument(why);
  if (args.next != FfnNextNorm::none && (args.next_weight == nullptr || args.next_bias == nullptr))
    throw std::invalid_argument("fused FFN: a next norm needs its weight and bias");
  if (args.next == FfnNextNorm::bf16_normed && args.next_normed == nullptr)
    throw std::invalid_argument("fused FFN: bf16_normed needs next_normed");
  bool warpgroups = false;
  switch (args.kernel) {
    case FusedFfnKernel::automatic:
      warpgroups = fused_ffn_wgmma_chosen();
      break;
    case FusedFfnKernel::mma_sync: break;
    case FusedFfnKernel::wgmma:
      if (!fused_ffn_wgmma_available())
        throw std::invalid_argument(
            "fused FFN: the wgmma kernel needs an sm_90 device and a build for sm_90a "
            "(CMAKE_CUDA_ARCHITECTURES with 90a)");
      warpgroups = true;
      break;
  }
  if (args.attention != nullptr) {
    if (!warpgroups)
      throw std::invalid_argument("fused FFN: the projection runs on the wgmma kernel only");
    if (args.proj_weight == nullptr || args.proj_bias == nullptr)
      throw std::invalid_argument("fused FFN: the projection needs its weight and bias");
    if (args.channels != kProjectionChannels)
      throw std::invalid_argument("fused FFN: the projection takes d_model 128 only");
  }
  if (args.channels == 128) return launch_variant<128>(args, warpgroups, stream);
  launch_variant<256>(args, warpgroups, stream);
}

}  // namespace riskstar::cuda
