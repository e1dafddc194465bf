// The normed matmul (see norm_matmul.cuh). One persistent block per multiprocessor walks tiles of
// 256 token rows; per tile:
//   1. each of four consumer warpgroups normalises its 64 rows: 16-byte loads of the bf16 stream,
//      float32 statistics in registers (a row sits in 4 lanes: two shuffles per statistic), the
//      normed row rounded to bf16 into the warpgroup's panel in shared memory (core matrices, the
//      layout wgmma reads without swizzle);
//   2. per 128 output columns, the weight arrives in 16 KB slots (128 columns x 64 channels) of a
//      ring that one producer thread fills with bulk copies (cp.async.bulk, completion counted by
//      each slot's "full" mbarrier); each warpgroup runs wgmma m64n128k16 with both operands in
//      shared memory, and each warp releases a slot on its "empty" mbarrier once its products
//      have read it. The four warpgroups walk the same slots;
//   3. bias, ReLU, bf16, and the stores, straight from the accumulators.
// The weight is read from L2 once per 256 rows (its 0.4-0.5 MB stay resident there); the next
// tile's rows are prefetched into L2 while this one runs. Every output is written by one thread
// after a fixed order of products: repeated runs are bit-identical.
#include "kernels/cuda/norm_matmul.cuh"

#include <cuda_bf16.h>

#include <algorithm>
#include <cstdint>
#include <stdexcept>
#include <string>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/wgmma.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;

constexpr int kGroups = 4;  // consumer warpgroups
constexpr int kGroupRows = 64;
constexpr int kBlockRows = kGroups * kGroupRows;
constexpr int kConsumerWarps = 4 * kGroups;
constexpr int kThreads = 32 * kConsumerWarps + 32;  // and one producer warp
constexpr int kTileColumns = 128;                    // one wgmma n128 accumulator
constexpr int kSlotDepth = 64;                       // channels of one ring slot
constexpr int kSlotElements = kTileColumns * kSlotDepth;
constexpr uint32_t kSlotBytes = kSlotElements * sizeof(bf16);
constexpr uint32_t kCoreBytes = 128;  // one core matrix; the stride between 8-row groups
constexpr std::size_t kSharedLimit = 227 * 1024;  // a compute capability 9.0 block's most

// Shared memory: the panel (four warpgroups' 64 x C normed rows), as many 16 KB ring slots as fit
// beside it (C 256: 6; C 128: 10), then each slot's two mbarriers.
template <int C>
struct Layout {
  static constexpr int kPanelElements = kBlockRows * C;
  static constexpr std::size_t kPanelBytes = sizeof(bf16) * kPanelElements;
  static constexpr int kSlots = static_cast<int>((kSharedLimit - kPanelBytes - 1024) / kSlotBytes);
  static constexpr std::size_t kBarrierOffset = kPanelBytes + std::size_t{kSlots} * kSlotBytes;
  static constexpr std::size_t kSharedBytes = kBarrierOffset + 2 * kSlots * sizeof(uint64_t);
};
static_assert(Layout<256>::kSlots >= 4 && Layout<256>::kSharedBytes <= kSharedLimit);
static_assert(Layout<128>::kSharedBytes <= kSharedLimit);

// The four warps of warpgroup `group` meet (named barriers 1-4; 0 is __syncthreads).
__device__ __forceinline__ void warpgroup_barrier(int group) {
  asm volatile("bar.sync %0, 128;\n" ::"r"(1 + group) : "memory");
}

__device__ __forceinline__ float low_bf16(uint32_t pair) { return __uint_as_float(pair << 16); }
__device__ __forceinline__ float high_bf16(uint32_t pair) {
  return __uint_as_float(pair & 0xFFFF0000u);
}

__device__ __forceinline__ uint32_t pack_bf16(float low, float high) {
  const __nv_bfloat162 pair = __floats2bfloat162_rn(low, high);
  return *reinterpret_cast<const uint32_t*>(&pair);
}

// 1. LN of one warp's 16 rows of the warpgroup (rows 16 w .. 16 w + 15 of its 64) into the
// panel, two halves of 8 rows: lane l holds row l % 8 of the half, 8-channel vectors l / 8,
// l / 8 + 4, ... (a row's four lanes read 64 contiguous bytes a step, and the 8 lanes that
// store one vector of 8 rows fill one 128-byte core matrix). One half at a time: both at once
// spill at d_model 256 (96 registers a thread for 17 warps). Rows past the end normalise zeros,
// so the products read finite values; their outputs are not stored.
template <int C>
__device__ __forceinline__ void normalise_rows(const NormMatmulArgs& args, long group_row0,
                                               int warp_in_group, int lane, bf16* group_panel) {
  constexpr int kVectors = C / 32;  // a lane's vectors of one row
  const int row_in_half = lane & 7;
  const int part = lane >> 3;
#pragma unroll 1
  for (int half = 0; half < 2; ++half) {
    const int r = warp_in_group * 16 + half * 8 + row_in_half;
    const long row = group_row0 + r;
    uint32_t raw[kVectors][4];
#pragma unroll
    for (int i = 0; i < kVectors; ++i) {
      const uint4 v = row < args.rows ? __ldg(reinterpret_cast<const uint4*>(
                                            args.x + row * C + 8 * (part + 4 * i)))
                                      : make_uint4(0u, 0u, 0u, 0u);
      raw[i][0] = v.x, raw[i][1] = v.y, raw[i][2] = v.z, raw[i][3] = v.w;
    }
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < kVectors; ++i)
#pragma unroll
      for (int e = 0; e < 4; ++e) sum += low_bf16(raw[i][e]) + high_bf16(raw[i][e]);
    sum += __shfl_xor_sync(0xffffffffu, sum, 8);
    sum += __shfl_xor_sync(0xffffffffu, sum, 16);
    const float mean = sum / C;
    float squares = 0.0f;
#pragma unroll
    for (int i = 0; i < kVectors; ++i)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const float c0 = low_bf16(raw[i][e]) - mean, c1 = high_bf16(raw[i][e]) - mean;
        squares += c0 * c0 + c1 * c1;
      }
    squares += __shfl_xor_sync(0xffffffffu, squares, 8);
    squares += __shfl_xor_sync(0xffffffffu, squares, 16);
    const float inverse_std = rsqrtf(squares / C + args.eps);
#pragma unroll
    for (int i = 0; i < kVectors; ++i) {
      const int c0 = 8 * (part + 4 * i);
      const float4 g0 = __ldg(reinterpret_cast<const float4*>(args.ln_weight + c0));
      const float4 g1 = __ldg(reinterpret_cast<const float4*>(args.ln_weight + c0 + 4));
      const float4 b0 = __ldg(reinterpret_cast<const float4*>(args.ln_bias + c0));
      const float4 b1 = __ldg(reinterpret_cast<const float4*>(args.ln_bias + c0 + 4));
      const float gamma[8] = {g0.x, g0.y, g0.z, g0.w, g1.x, g1.y, g1.z, g1.w};
      const float beta[8] = {b0.x, b0.y, b0.z, b0.w, b1.x, b1.y, b1.z, b1.w};
      uint32_t normed[4];
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        const float y0 = (low_bf16(raw[i][e]) - mean) * inverse_std * gamma[2 * e] + beta[2 * e];
        const float y1 =
            (high_bf16(raw[i][e]) - mean) * inverse_std * gamma[2 * e + 1] + beta[2 * e + 1];
        normed[e] = pack_bf16(y0, y1);
      }
      *reinterpret_cast<uint4*>(group_panel + core_matrix_offset(r, c0, kGroupRows)) =
          make_uint4(normed[0], normed[1], normed[2], normed[3]);
    }
  }
}

// 3. One warp's 16 rows x 128 columns of the accumulator (the mma.m16n8k16 C layout, n8 tile by
// n8 tile: lane 4g + q holds rows g and g + 8, columns 8 j + 2q and + 1) with bias and ReLU, in
// bf16.
__device__ __forceinline__ void store_tile(const NormMatmulArgs& args, const float (&acc)[16][4],
                                           long warp_row0, int column0, int lane) {
  const int g = lane >> 2, q = lane & 3;
  const long row = warp_row0 + g;
  const int N = args.outputs;
#pragma unroll
  for (int j = 0; j < 16; ++j) {
    const int column = column0 + 8 * j + 2 * q;
    float b0 = 0.0f, b1 = 0.0f;
    if (args.bias != nullptr) {
      const __nv_bfloat162 pair = *reinterpret_cast<const __nv_bfloat162*>(args.bias + column);
      b0 = __low2float(pair);
      b1 = __high2float(pair);
    }
    float v[4] = {acc[j][0] + b0, acc[j][1] + b1, acc[j][2] + b0, acc[j][3] + b1};
    if (args.relu)
#pragma unroll
      for (int e = 0; e < 4; ++e) v[e] = fmaxf(v[e], 0.0f);
    if (row < args.rows)
      *reinterpret_cast<uint32_t*>(args.out + row * N + column) = pack_bf16(v[0], v[1]);
    if (row + 8 < args.rows)
      *reinterpret_cast<uint32_t*>(args.out + (row + 8) * N + column) = pack_bf16(v[2], v[3]);
  }
}

template <int C>
__global__ void __launch_bounds__(kThreads, 1)
    norm_matmul_kernel(NormMatmulArgs args, int row_tiles) {
  // Built for every target, but launched only where wgmma_compiled_for_current_device():
  // elsewhere the wgmma helpers trap.
  using L = Layout<C>;
  constexpr int kDepthSlots = C / kSlotDepth;  // slots per 128 output columns
  extern __shared__ __align__(128) unsigned char norm_matmul_shared[];
  bf16* panel = reinterpret_cast<bf16*>(norm_matmul_shared);
  bf16* ring = panel + L::kPanelElements;
  uint64_t* full = reinterpret_cast<uint64_t*>(norm_matmul_shared + L::kBarrierOffset);
  uint64_t* empty = full + L::kSlots;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int column_tiles = args.outputs / kTileColumns;
  if (threadIdx.x == 0) {
    for (int s = 0; s < L::kSlots; ++s) {
      mbarrier_init_count(full + s, 1);
      mbarrier_init_count(empty + s, kConsumerWarps);
    }
#if RISKSTAR_HAS_BULK_COPY
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
#endif
  }
  __syncthreads();

  if (warp == kConsumerWarps) {
    // The producer: the weight image in ring order, once per row tile, each slot refilled once
    // all 16 consumer warps have released it; the next tile's rows head for L2 meanwhile.
    if (lane != 0) return;
    const int slots_per_tile = column_tiles * kDepthSlots;
    long use = 0;
    for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x) {
      const int next = tile + gridDim.x;
      if (next < row_tiles) {
        const long first = static_cast<long>(next) * kBlockRows;
        const long left = args.rows - first;
        const long count = left < kBlockRows ? left : kBlockRows;
        const uint32_t bytes = static_cast<uint32_t>(count * C * sizeof(bf16));
        constexpr uint32_t kPiece = 16384;
        for (uint32_t offset = 0; offset < bytes; offset += kPiece)
          prefetch_to_l2(reinterpret_cast<const unsigned char*>(args.x + first * C) + offset,
                         bytes - offset < kPiece ? bytes - offset : kPiece);
      }
      for (int i = 0; i < slots_per_tile; ++i, ++use) {
        const int slot = static_cast<int>(use % L::kSlots);
        if (use >= L::kSlots)
          mbarrier_wait_parity(empty + slot, static_cast<uint32_t>(use / L::kSlots - 1) & 1u);
        bulk_copy_counted(ring + slot * kSlotElements,
                          args.weight_image + static_cast<long>(i) * kSlotElements, kSlotBytes,
                          full + slot);
      }
    }
    return;
  }

  const int group = warp / 4;
  const int warp_in_group = warp % 4;
  bf16* group_panel = panel + group * kGroupRows * C;
  long use = 0;
  for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x) {
    const long group_row0 = static_cast<long>(tile) * kBlockRows + group * kGroupRows;
    // 1. The warpgroup's rows into its panel, once its last products are done with it.
    warpgroup_barrier(group);
    normalise_rows<C>(args, group_row0, warp_in_group, lane, group_panel);
    fence_proxy_async();  // the panel's stores, before the tensor cores read them
    warpgroup_barrier(group);
    // 2. Column tile by column tile; a slot is released once the products after it are issued
    // and its own have finished (at most two slots' products in flight).
    for (int column_tile = 0; column_tile < column_tiles; ++column_tile) {
      // Zeroed here, though the first product ignores them, so that the accumulators are dead
      // between tiles: the normalisation's registers come from the same 96 a thread (17 warps).
      float acc[16][4];
#pragma unroll
      for (int j = 0; j < 16; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[j][e] = 0.0f;
      for (int d = 0; d < kDepthSlots; ++d, ++use) {
        const int slot = static_cast<int>(use % L::kSlots);
        mbarrier_wait_parity(full + slot, static_cast<uint32_t>(use / L::kSlots) & 1u);
        const bf16* weight_slot = ring + slot * kSlotElements;
        wgmma_fence();
#pragma unroll
        for (int ks = 0; ks < kSlotDepth / 16; ++ks) {
          const int step = d * (kSlotDepth / 16) + ks;  // k16 step over C
          const uint64_t a = wgmma_descriptor(group_panel + step * 2 * (kGroupRows / 8) * 64,
                                              kGroupRows * 16, kCoreBytes);
          const uint64_t b = wgmma_descriptor(weight_slot + ks * 2 * (kTileColumns / 8) * 64,
                                              kTileColumns * 16, kCoreBytes);
          wgmma_m64n128k16_ss(acc, a, b, step > 0);
        }
        wgmma_commit();
        if (d > 0) {
          wgmma_wait<1>();
          if (lane == 0) mbarrier_arrive_here(empty + (use - 1) % L::kSlots);
        }
      }
      wgmma_wait<0>();
      wgmma_pin(acc);
      if (lane == 0) mbarrier_arrive_here(empty + (use - 1) % L::kSlots);
      // 3. This warp's 16 rows of the tile.
      store_tile(args, acc, group_row0 + warp_in_group * 16, column_tile * kTileColumns, lane);
    }
  }
}

// Element (n, k) of the weight (N, C) goes to slot (n / 128) * (C / 64) + k / 64, at its core
// matrix offset within the slot's 128 x 64 tile.
__global__ void weight_image_kernel(const bf16* __restrict__ weight, int outputs, int channels,
                                    bf16* __restrict__ image) {
  const long i = static_cast<long>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= static_cast<long>(outputs) * channels) return;
  const int n = static_cast<int>(i / channels), k = static_cast<int>(i % channels);
  const long slot = static_cast<long>(n / kTileColumns) * (channels / kSlotDepth) + k / kSlotDepth;
  image[slot * kSlotElements + core_matrix_offset(n % kTileColumns, k % kSlotDepth, kTileColumns)] =
      weight[i];
}

template <int C>
void launch_for(const NormMatmulArgs& args, cudaStream_t stream) {
  static const bool raised = [] {  // once, before any capture (norm_matmul_supports ran first)
    CUDA_CHECK(cudaFuncSetAttribute(norm_matmul_kernel<C>,
                                    cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(Layout<C>::kSharedBytes)));
    return true;
  }();
  (void)raised;
  const int row_tiles = (args.rows + kBlockRows - 1) / kBlockRows;
  const int blocks =
      std::min(row_tiles, current_device_attribute(cudaDevAttrMultiProcessorCount));
  norm_matmul_kernel<C><<<blocks, kThreads, Layout<C>::kSharedBytes, stream>>>(args, row_tiles);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace

bool norm_matmul_supports(int channels, int outputs, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "normed matmul: " + reason;
    return false;
  };
  if (channels != 128 && channels != 256)
    return fail("d_model " + std::to_string(channels) + " (it takes 128 or 256)");
  if (outputs <= 0 || outputs % kTileColumns != 0)
    return fail(std::to_string(outputs) + " outputs, not a positive multiple of 128");
  if (!wgmma_compiled_for_current_device())
    return fail("needs a compute capability 9.0 device and a build for sm_90a "
                "(CMAKE_CUDA_ARCHITECTURES with 90a)");
  return true;
}

void prepare_norm_matmul_weight(const bf16* weight, int outputs, int channels, bf16* image,
                                cudaStream_t stream) {
  if (outputs <= 0 || outputs % kTileColumns != 0 || channels <= 0 || channels % kSlotDepth != 0)
    throw std::invalid_argument("normed matmul weight: " + std::to_string(outputs) + " x " +
                                std::to_string(channels) +
                                " (outputs a multiple of 128, channels of 64)");
  const long elements = static_cast<long>(outputs) * channels;
  const int threads = 256;
  weight_image_kernel<<<static_cast<unsigned>((elements + threads - 1) / threads), threads, 0,
                        stream>>>(weight, outputs, channels, image);
  CUDA_CHECK(cudaGetLastError());
}

void launch_norm_matmul(const NormMatmulArgs& args, cudaStream_t stream) {
  std::string why;
  if (!norm_matmul_supports(args.channels, args.outputs, &why)) throw std::invalid_argument(why);
  if (args.x == nullptr || args.ln_weight == nullptr || args.ln_bias == nullptr ||
      args.weight_image == nullptr || args.out == nullptr)
    throw std::invalid_argument("normed matmul: x, the norm's weight and bias, the weight image "
                                "and out are all needed");
  if (args.rows < 0) throw std::invalid_argument("normed matmul: negative rows");
  if (args.rows == 0) return;
  if (args.channels == 128) return launch_for<128>(args, stream);
  launch_for<256>(args, stream);
}

}  // namespace riskstar::cuda
