// The normed FFN (see norm_ffn.cuh). One persistent block per multiprocessor walks tiles of 128
// token rows, 64 a consumer warpgroup; per tile:
//   1. each consumer warp normalises its 16 rows, read from device memory (a producer lane asked
//      L2 for them a tile ahead), in float32 into the warpgroup's A panel in shared memory (bf16,
//      core matrices), and loads x + fc2_bias into its fc2 accumulators (64 rows x C a warpgroup);
//   2. per 64 hidden units (a chunk), fc1's and then fc2's 8 KB tiles arrive in a ring of slots
//      that a producer warp fills with bulk copies (the image prepare_norm_ffn_weights wrote, in
//      ring order). Each warpgroup runs h = panel fc1_chunk^T (wgmma m64n64k16, both operands in
//      shared memory), then relu(h + bias) in bf16 as the register A operand of
//      out += h fc2_chunk^T (wgmma m64n64k16, C / 64 of them a k16 step). fc2's products are
//      issued together with the next chunk's fc1 products, so each warpgroup's tensor-core queue
//      holds both while the other warpgroup works on its hidden units;
//   3. out in bf16 through a staging area (the panel, free once the last fc1 product is done), to
//      the stream in whole lines, in place.
// Both warpgroups walk the same slots; each consumer warp releases a slot on its "empty" mbarrier
// once its warpgroup's products that read it are done. Every output is written by one thread
// after a fixed order of products: repeated runs are bit-identical.
#include "kernels/cuda/norm_ffn.cuh"

#include <cuda_bf16.h>

#include <algorithm>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <type_traits>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/normed_rows.cuh"
#include "kernels/cuda/wgmma.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;

// Two consumer warpgroups and a producer warpgroup whose first warp fills the ring. The consumers
// hold the fc2 accumulators (C / 2 a thread: 128 at d_model 256), fc1's (32) and the hidden A
// fragments (16); the producers give them their registers (setmaxnreg).
constexpr int kGroups = 2;
constexpr int kGroupRows = 64;
constexpr int kBlockRows = kGroups * kGroupRows;
constexpr int kConsumerWarps = 4 * kGroups;
constexpr int kConsumerThreads = 32 * kConsumerWarps;
constexpr int kProducerWarp = kConsumerWarps;
constexpr int kThreads = 32 * (kConsumerWarps + 4);
constexpr int kProducerRegisters = 40;
constexpr int kConsumerRegisters = 232;
static_assert(kConsumerThreads * kConsumerRegisters + 128 * kProducerRegisters <= 65536);

constexpr int kChunk = 64;  // hidden units a chunk: fc1's n64 products
constexpr int kSlotRows = 64;
constexpr int kSlotDepth = 64;
constexpr int kSlotElements = kSlotRows * kSlotDepth;
constexpr uint32_t kSlotBytes = kSlotElements * sizeof(bf16);
constexpr uint32_t kCoreBytes = 128;  // one core matrix; the stride between 8-row groups
constexpr int kMaxDff = 2048;         // fc1's bias, staged in shared memory
constexpr std::size_t kSharedLimit = 227 * 1024;

// Shared memory: the two warpgroups' A panels (64 x C bf16 each), fc1's bias and fc2's (float32),
// as many 8 KB slots as fit (C 256: 19, C 128: 24), then each slot's full and empty mbarriers.
template <int C>
struct Layout {
  static constexpr int kPanelElements = kGroupRows * C;
  static constexpr std::size_t kPanelBytes = sizeof(bf16) * kGroups * kPanelElements;
  static constexpr std::size_t kBiasOffset = kPanelBytes;
  static constexpr std::size_t kBiasBytes = sizeof(float) * (kMaxDff + C);
  static constexpr std::size_t kRingOffset = kBiasOffset + kBiasBytes;
  static constexpr int kSlots = std::min<int>(
      24, static_cast<int>((kSharedLimit - kRingOffset - 1024) / kSlotBytes));
  static constexpr std::size_t kBarrierOffset = kRingOffset + std::size_t{kSlots} * kSlotBytes;
  static constexpr std::size_t kSharedBytes = kBarrierOffset + 2 * kSlots * sizeof(uint64_t);
  static_assert(kRingOffset % 128 == 0);
};
// A chunk takes 2 C / 64 slots; the ring holds more than two chunks of them.
static_assert(Layout<256>::kSlots >= 17 && Layout<256>::kSharedBytes <= kSharedLimit);
static_assert(Layout<128>::kSlots >= 9 && Layout<128>::kSharedBytes <= kSharedLimit);

// The k16 step `step` of a 64-row K-major core-matrix tile: two 8-column groups of 8 row groups.
__device__ __forceinline__ uint64_t step_descriptor(const bf16* tile, int step) {
  return wgmma_descriptor(tile + step * 2 * (kSlotRows / 8) * 64, kSlotRows * 16, kCoreBytes);
}

// 1. LN of a warp's 16 rows into the warpgroup's panel (64 rows x C, core matrices). Lane
// 8 h + g takes rows g and g + 8 of the warp, 16-byte chunks h, h + 4, ... of each: eight lanes
// of one h write eight rows of one core matrix (128 contiguous bytes, no bank conflict). Rows past
// the end normalise zeros, so the products read finite values; their outputs are not stored.
template <int C>
__device__ __forceinline__ void normalise_into_panel(const NormFfnArgs& args, long warp_row0,
                                                     int warp_row_in_group, int lane, bf16* panel) {
  const int g = lane & 7, h = lane >> 3;
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const long row = warp_row0 + g + 8 * half;
    uint32_t raw[C / 32][4];
    load_row_chunks<C>(args.x + row * C, h, row < args.rows, raw);
    float mean, inverse_std;
    bf16_row_moments<C, 8>(raw, args.eps, mean, inverse_std);
    const int r = warp_row_in_group + g + 8 * half;
#pragma unroll
    for (int t = 0; t < C / 32; ++t) {
      const int c0 = 8 * (4 * t + h);
      uint32_t packed[4];
      normalise_chunk(raw[t], c0, args.ln_weight, args.ln_bias, mean, inverse_std, packed);
      *reinterpret_cast<uint4*>(panel + core_matrix_offset(r, c0, kGroupRows)) =
          make_uint4(packed[0], packed[1], packed[2], packed[3]);
    }
  }
}

// fc2's accumulators start at x + fc2_bias: out[n][j] covers columns 64 n + 8 j + 2 q and + 1 of
// rows g and g + 8 (lane 4 g + q; the wgmma accumulator layout).
template <int C>
__device__ __forceinline__ void load_residual(const NormFfnArgs& args, long warp_row0, int lane,
                                              const float* fc2_bias,
                                              float (&out)[C / 64][8][4]) {
  const int g = lane >> 2, q = lane & 3;
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const long row = warp_row0 + g + 8 * half;
    const bool valid = row < args.rows;
#pragma unroll
    for (int n = 0; n < C / 64; ++n)
#pragma unroll
      for (int j = 0; j < 8; ++j) {
        const int c = 64 * n + 8 * j + 2 * q;
        const uint32_t pair =
            valid ? *reinterpret_cast<const uint32_t*>(args.x + row * C + c) : 0u;
        const float2 b = *reinterpret_cast<const float2*>(fc2_bias + c);
        out[n][j][2 * half] = low_bf16(pair) + b.x;
        out[n][j][2 * half + 1] = high_bf16(pair) + b.y;
      }
  }
}

// relu(h + bias) in bf16 as the A fragments of fc2's four k16 steps: step s takes hidden n8 tiles
// 2 s (registers a0, a1: rows g, g + 8) and 2 s + 1 (a2, a3).
__device__ __forceinline__ void hidden_fragments(const float (&h)[8][4], const float* bias, int q,
                                                 uint32_t (&a)[kChunk / 16][4]) {
#pragma unroll
  for (int s = 0; s < kChunk / 16; ++s)
#pragma unroll
    for (int t = 0; t < 2; ++t) {
      const int j = 2 * s + t;
      const float2 b = *reinterpret_cast<const float2*>(bias + 8 * j + 2 * q);
      a[s][2 * t] = pack_bf16(fmaxf(h[j][0] + b.x, 0.0f), fmaxf(h[j][1] + b.y, 0.0f));
      a[s][2 * t + 1] = pack_bf16(fmaxf(h[j][2] + b.x, 0.0f), fmaxf(h[j][3] + b.y, 0.0f));
    }
}

// 3. The warp's 16 rows x C of out, in bf16, through its staging (16 rows x C in the panel; the
// 16-byte chunk c of staged row r sits at c ^ (r % 8) within its group of eight, so that the
// 4-byte writes from the accumulators and the 16-byte reads of whole rows fall on distinct
// banks), to the stream.
template <int C>
__device__ __forceinline__ void store_rows(const NormFfnArgs& args, const float (&out)[C / 64][8][4],
                                           long warp_row0, int lane, bf16* staging) {
  const int g = lane >> 2, q = lane & 3;
  const auto swizzled = [](int chunk, int r) { return (chunk & ~7) | ((chunk ^ r) & 7); };
#pragma unroll
  for (int n = 0; n < C / 64; ++n)
#pragma unroll
    for (int j = 0; j < 8; ++j) {
      const int chunk = 8 * n + j;
      *reinterpret_cast<uint32_t*>(staging + g * C + 8 * swizzled(chunk, g) + 2 * q) =
          pack_bf16(out[n][j][0], out[n][j][1]);
      *reinterpret_cast<uint32_t*>(staging + (g + 8) * C + 8 * swizzled(chunk, g + 8) + 2 * q) =
          pack_bf16(out[n][j][2], out[n][j][3]);
    }
  __syncwarp();
  constexpr int kRowChunks = C / 8;
  constexpr int kRowsAPass = 32 / kRowChunks;
#pragma unroll
  for (int pass = 0; pass < 16 / kRowsAPass; ++pass) {
    const int r = pass * kRowsAPass + lane / kRowChunks, c = lane % kRowChunks;
    const uint4 v = *reinterpret_cast<const uint4*>(staging + r * C + 8 * swizzled(c, r));
    const long row = warp_row0 + r;
    if (row < args.rows) *reinterpret_cast<uint4*>(args.x + row * C + 8 * c) = v;
  }
}

template <int C>
__global__ void __launch_bounds__(kThreads, 1)
    norm_ffn_kernel(NormFfnArgs args, int row_tiles) {
  // Built for every target, but launched only where wgmma_compiled_for_current_device():
  // elsewhere the wgmma helpers trap.
  using L = Layout<C>;
  constexpr int kDepthSlots = C / 64;  // fc1 slots (64 hidden x 64 channels) a chunk; as many of fc2's
  constexpr int kChunkSlots = 2 * kDepthSlots;
  extern __shared__ __align__(128) unsigned char norm_ffn_shared[];
  bf16* panels = reinterpret_cast<bf16*>(norm_ffn_shared);
  float* fc1_bias = reinterpret_cast<float*>(norm_ffn_shared + L::kBiasOffset);
  float* fc2_bias = fc1_bias + kMaxDff;
  bf16* ring = reinterpret_cast<bf16*>(norm_ffn_shared + L::kRingOffset);
  uint64_t* full = reinterpret_cast<uint64_t*>(norm_ffn_shared + L::kBarrierOffset);
  uint64_t* empty = full + L::kSlots;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int chunks = args.d_ff / kChunk;
  if (threadIdx.x == 0) {
    for (int s = 0; s < L::kSlots; ++s) {
      mbarrier_init_count<1>(full + s);
      mbarrier_init_count<kConsumerWarps>(empty + s);
    }
#if RISKSTAR_HAS_BULK_COPY
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
#endif
  }
  __syncthreads();

  const auto tile_bytes = [&](int tile) {
    const long left = args.rows - static_cast<long>(tile) * kBlockRows;
    return static_cast<uint32_t>((left < kBlockRows ? left : kBlockRows) * C * sizeof(bf16));
  };
  if (warp >= kConsumerWarps) {
    lower_registers<kProducerRegisters>();
    if (warp != kProducerWarp || lane != 0) return;
    // The whole image once per row tile, slot by slot; a slot is refilled once every consumer
    // warp has released it. Each tile's start asks L2 for the block's next tile of rows.
    const int slots_per_tile = chunks * kChunkSlots;
    uint32_t use = 0;  // slot uses so far (32 bits: cheap modulo)
    if (blockIdx.x < row_tiles)
      prefetch_to_l2(args.x + static_cast<long>(blockIdx.x) * kBlockRows * C,
                     tile_bytes(blockIdx.x));
    for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x) {
      const int next = tile + gridDim.x;
      if (next < row_tiles)
        prefetch_to_l2(args.x + static_cast<long>(next) * kBlockRows * C, tile_bytes(next));
      for (int i = 0; i < slots_per_tile; ++i, ++use) {
        const int slot = static_cast<int>(use % L::kSlots);
        if (use >= L::kSlots)
          mbarrier_wait_parity(empty + slot, (use / L::kSlots - 1) & 1u);
        bulk_copy_counted(ring + slot * kSlotElements,
                          args.weight_image + static_cast<long>(i) * kSlotElements, kSlotBytes,
                          full + slot);
      }
    }
    return;
  }
  raise_registers<kConsumerRegisters>();

  // The biases in float32, once; named barrier 3 holds the consumer warps.
  for (int i = threadIdx.x; i < args.d_ff; i += kConsumerThreads)
    fc1_bias[i] = __bfloat162float(args.fc1_bias[i]);
  for (int i = threadIdx.x; i < C; i += kConsumerThreads)
    fc2_bias[i] = __bfloat162float(args.fc2_bias[i]);
  asm volatile("bar.sync 3, %0;\n" ::"n"(kConsumerThreads) : "memory");
  const int group = warp / 4;
  const int warp_in_group = warp % 4;
  const int q = lane & 3;
  bf16* panel = panels + group * L::kPanelElements;
  bf16* staging = panel + warp_in_group * 16 * C;  // the warp's 16 x C, once the panel is free
  // Named barrier 1 + group: the warpgroup's four warps.
  const auto group_barrier = [&]() {
    asm volatile("bar.sync %0, %1;\n" ::"r"(1 + group), "n"(128) : "memory");
  };
  uint32_t use = 0;  // slot uses so far (32 bits: cheap modulo)
  float out[C / 64][8][4];
  float h[8][4];
#pragma unroll
  for (int j = 0; j < 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) h[j][e] = 0.0f;
  for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x) {
    const long warp_row0 = static_cast<long>(tile) * kBlockRows + group * kGroupRows +
                           warp_in_group * 16;
    // 1. The panel is free once the warpgroup's last stores have read their staging.
    group_barrier();
    normalise_into_panel<C>(args, warp_row0, warp_in_group * 16, lane, panel);
    fence_proxy_async();  // the panel's generic-proxy writes, before the tensor cores read them
    load_residual<C>(args, warp_row0, lane, fc2_bias, out);
    group_barrier();  // the whole panel is written

    // 2. Chunk c's slots: fc1's at use + c * kChunkSlots + d, fc2's kDepthSlots further on.
    const auto wait_full = [&](uint32_t first) {
#pragma unroll
      for (int d = 0; d < kDepthSlots; ++d)
        mbarrier_wait_parity(full + (first + d) % L::kSlots,
                             ((first + d) / L::kSlots) & 1u);
    };
    const auto release = [&](uint32_t first) {
      if (lane == 0)
#pragma unroll
        for (int d = 0; d < kDepthSlots; ++d) mbarrier_arrive_here(empty + (first + d) % L::kSlots);
    };
    const auto slot_of = [&](uint32_t u) {
      return static_cast<const bf16*>(ring + static_cast<int>(u % L::kSlots) * kSlotElements);
    };
    const auto issue_fc1 = [&](int c) {
      const uint32_t first = use + c * kChunkSlots;
      wait_full(first);
      wgmma_fence();
#pragma unroll
      for (int d = 0; d < kDepthSlots; ++d)
#pragma unroll
        for (int ks = 0; ks < kSlotDepth / 16; ++ks) {
          const int step = d * (kSlotDepth / 16) + ks;  // k16 step over C
          wgmma_m64n64k16_ss(h, step_descriptor(panel, step), step_descriptor(slot_of(first + d), ks),
                             step > 0);
        }
      wgmma_commit();
    };
    const auto issue_fc2 = [&](int c, const uint32_t(&a)[kChunk / 16][4]) {
      const uint32_t first = use + c * kChunkSlots + kDepthSlots;
      wait_full(first);
      wgmma_fence();
#pragma unroll
      for (int ks = 0; ks < kChunk / 16; ++ks)
#pragma unroll
        for (int n = 0; n < C / 64; ++n)
          wgmma_m64n64k16_rs(out[n], a[ks], step_descriptor(slot_of(first + n), ks), true);
      wgmma_commit();
    };
    // Chunks in straight-line groups of up to four, each ending with nothing in flight: ptxas
    // tracks which products a wait retires only within straight-line code, and serialises every
    // product where some stay in flight across a loop's back edge (C7514; bench/HISTORY.md
    // "v27").
    const auto run_group = [&](auto count, int first_chunk) {
      constexpr int kCount = decltype(count)::value;
      issue_fc1(first_chunk);
#pragma unroll
      for (int i = 0; i < kCount; ++i) {
        const int c = first_chunk + i;
        wgmma_wait<0>();  // fc1 of chunk c, and fc2 of chunk c - 1
        wgmma_pin(h);
        release(use + c * kChunkSlots);
        if (i > 0) release(use + (c - 1) * kChunkSlots + kDepthSlots);
        uint32_t a[kChunk / 16][4];
        hidden_fragments(h, fc1_bias + c * kChunk, q, a);
        issue_fc2(c, a);
        if (i + 1 < kCount) issue_fc1(c + 1);
      }
      wgmma_wait<0>();
      release(use + (first_chunk + kCount - 1) * kChunkSlots + kDepthSlots);
    };
    int c = 0;
    for (; c + 4 <= chunks; c += 4) run_group(std::integral_constant<int, 4>{}, c);
    if (chunks - c >= 2) {
      run_group(std::integral_constant<int, 2>{}, c);
      c += 2;
    }
    if (c < chunks) run_group(std::integral_constant<int, 1>{}, c);
    use += chunks * kChunkSlots;

    // 3. Every fc1 product of the warpgroup is done (the waits above; the barrier has all four
    // warps past theirs), so its panel is free.
#pragma unroll
    for (int n = 0; n < C / 64; ++n) wgmma_pin(out[n]);
    group_barrier();
    store_rows<C>(args, out, warp_row0, lane, staging);
  }
}

// Slot p of chunk c (p < C / 64: fc1's hidden 64 c .. + 63 x channels 64 p .. + 63; then fc2's
// outputs 64 (p - C / 64) .. + 63 x hidden 64 c .. + 63), at the core-matrix offset of its 64 x 64
// tile: (row, k) = (hidden, channel) for fc1 and (output, hidden) for fc2, K-major.
__global__ void ffn_image_kernel(const bf16* __restrict__ fc1, const bf16* __restrict__ fc2,
                                 int channels, int d_ff, bf16* __restrict__ image) {
  const long i = static_cast<long>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= 2L * channels * d_ff) return;
  const long slot = i / kSlotElements;
  const int within = static_cast<int>(i % kSlotElements);
  // Undo core_matrix_offset(row, k, 64): ((k / 8) * 8 + row / 8) * 64 + (row % 8) * 8 + k % 8.
  const int core = within / 64, k = (core / 8) * 8 + within % 8,
            row = (core % 8) * 8 + (within % 64) / 8;
  const int depth_slots = channels / 64;
  const int c = static_cast<int>(slot / (2 * depth_slots)), p = static_cast<int>(slot % (2 * depth_slots));
  image[i] = p < depth_slots
                 ? fc1[static_cast<long>(64 * c + row) * channels + 64 * p + k]
                 : fc2[static_cast<long>(64 * (p - depth_slots) + row) * d_ff + 64 * c + k];
}

}  // namespace

bool norm_ffn_supports(int channels, int d_ff, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "normed FFN: " + reason;
    return false;
  };
  if (channels != 128 && channels != 256)
    return fail("d_model " + std::to_string(channels) + " (it takes 128 or 256)");
  if (d_ff <= 0 || d_ff % kChunk != 0 || d_ff > kMaxDff)
    return fail("d_ff " + std::to_string(d_ff) + ", not a multiple of 64 up to 2048");
  if (!wgmma_compiled_for_current_device())
    return fail("needs a compute capability 9.0 device and a build for sm_90a "
                "(CMAKE_CUDA_ARCHITECTURES with 90a)");
  return true;
}

std::size_t norm_ffn_image_elements(int channels, int d_ff) {
  return 2 * static_cast<std::size_t>(channels) * static_cast<std::size_t>(d_ff);
}

void prepare_norm_ffn_weights(const bf16* fc1_weight, const bf16* fc2_weight, int channels,
                              int d_ff, bf16* image, cudaStream_t stream) {
  if (channels <= 0 || channels % 64 != 0 || d_ff <= 0 || d_ff % kChunk != 0)
    throw std::invalid_argument("normed FFN weights: d_model " + std::to_string(channels) +
                                ", d_ff " + std::to_string(d_ff) + " (both multiples of 64)");
  const long elements = static_cast<long>(norm_ffn_image_elements(channels, d_ff));
  const int threads = 256;
  ffn_image_kernel<<<static_cast<unsigned>((elements + threads - 1) / threads), threads, 0,
                     stream>>>(fc1_weight, fc2_weight, channels, d_ff, image);
  CUDA_CHECK(cudaGetLastError());
}

void launch_norm_ffn(const NormFfnArgs& args, cudaStream_t stream) {
  std::string why;
  if (!norm_ffn_supports(args.channels, args.d_ff, &why)) throw std::invalid_argument(why);
  if (args.x == nullptr || args.ln_weight == nullptr || args.ln_bias == nullptr ||
      args.weight_image == nullptr || args.fc1_bias == nullptr || args.fc2_bias == nullptr)
    throw std::invalid_argument("normed FFN: x, the norm's weight and bias, the weight image and "
                                "both biases are all needed");
  if (args.rows < 0) throw std::invalid_argument("normed FFN: negative rows");
  if (args.rows == 0) return;
  if (args.channels == 128)
    return launch_persistent_rows<norm_ffn_kernel<128>>(args, kBlockRows, kThreads,
                                                        Layout<128>::kSharedBytes, stream);
  launch_persistent_rows<norm_ffn_kernel<256>>(args, kBlockRows, kThreads,
                                               Layout<256>::kSharedBytes, stream);
}

}  // namespace riskstar::cuda
