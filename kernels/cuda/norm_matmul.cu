// The normed matmul (see norm_matmul.cuh). One persistent block per multiprocessor walks tiles of
// 128 token rows; per tile:
//   1. a loader warp bulk-copies the tile's rows of the bf16 stream into shared memory (the next
//      tile's rows are prefetched into L2 meanwhile); each of two consumer warpgroups normalises its
//      64 rows from there in float32 (a row sits in the four lanes of a quad: two shuffles per
//      statistic) straight into the A fragments of its warpgroup MMAs, in registers;
//   2. per 64 output columns (a column tile), the weight arrives in 8 KB slots (64 columns x 64
//      channels) of a ring that a producer warp fills with bulk copies (completion counted by each
//      slot's "full" mbarrier); each warpgroup waits for the column tile's slots, then issues its
//      wgmma m64n64k16 (A in registers, the slots in shared memory) as one commit group, into one
//      of two accumulator tiles. Both warpgroups walk the same slots; each consumer warp releases
//      a slot on its "empty" mbarrier once the group has finished;
//   3. while the next column tile's products run into the other accumulator tile: bias, ReLU and
//      bf16 into a small staging area per warp, and the staged outputs leave in whole 128-byte
//      lines.
// The channels are taken in a permuted order, the same for the rows and the weight (the image
// prepare_norm_matmul_weight writes), so that each lane's 16-byte loads of a row land in its A
// fragment registers as they are: the sum over channels does not depend on their order, but the
// float32 accumulation order does, so results match the per-op path to rounding, not bit for bit.
// Every output is written by one thread after a fixed order of products: repeated runs are
// bit-identical.
#include "kernels/cuda/norm_matmul.cuh"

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

// Two consumer warpgroups and a third whose first warp fills the ring and whose second loads the
// rows. The third gives its registers to the consumers (setmaxnreg: 40 a thread there, 232 in the
// consumers), which hold the A fragments (64 a thread at d_model 256) and two accumulator tiles
// (32 each). ptxas, whose -v report is the guide here: spills, or products serialised (C7514,
// C7518, C7519), each cost the earlier versions (bench/HISTORY.md "v25", "v27").
constexpr int kGroups = 2;
constexpr int kGroupRows = 64;
constexpr int kBlockRows = kGroups * kGroupRows;
constexpr int kConsumerWarps = 4 * kGroups;
constexpr int kProducerWarp = kConsumerWarps;
constexpr int kLoaderWarp = kConsumerWarps + 1;
constexpr int kThreads = 32 * (kConsumerWarps + 4);
constexpr int kProducerRegisters = 40;
constexpr int kConsumerRegisters = 232;
static_assert(kConsumerWarps * 32 * kConsumerRegisters + 128 * kProducerRegisters <= 65536);

// One wgmma n64 accumulator: n128 would need 16 KB slots, too few of which fit beside the rows
// and the staging at d_model 256.
constexpr int kTileColumns = 64;
constexpr int kSlotDepth = 64;     // channels of one ring slot
constexpr int kSlotElements = kTileColumns * kSlotDepth;
constexpr uint32_t kSlotBytes = kSlotElements * sizeof(bf16);
constexpr std::size_t kSharedLimit = 227 * 1024;  // a compute capability 9.0 block's most
// Each consumer warp's output staging: 16 rows x 64 columns of bf16, so that the stores leave in
// whole 128-byte lines (4-byte stores straight from the accumulators, 8 rows x 16 bytes an
// instruction, took a compact-256 pass from 21.4 to 29.6 ms on an H200).
constexpr int kStageColumns = kTileColumns;
constexpr int kStageElements = 16 * kStageColumns;

constexpr int kMaxOutputs = 2048;  // the bias, staged in shared memory

// Shared memory: the tile's rows (kBlockRows x C, as in device memory), each consumer warp's
// staging, the bias, as many 8 KB ring slots as fit (C 256: 17; C 128: 20), then the mbarriers:
// each slot's full and empty, and the rows' full and empty.
template <int C>
struct Layout {
  static constexpr std::size_t kRowBytes = sizeof(bf16) * kBlockRows * C;
  static constexpr std::size_t kStagingBytes = sizeof(bf16) * kConsumerWarps * kStageElements;
  static constexpr std::size_t kBiasBytes = sizeof(float) * kMaxOutputs;
  static constexpr int kSlots = std::min<int>(
      20, static_cast<int>((kSharedLimit - kRowBytes - kStagingBytes - kBiasBytes - 1024) /
                           kSlotBytes));
  static constexpr std::size_t kStagingOffset = kRowBytes;
  static constexpr std::size_t kBiasOffset = kRowBytes + kStagingBytes;
  static constexpr std::size_t kRingOffset = kBiasOffset + kBiasBytes;
  static constexpr std::size_t kBarrierOffset = kRingOffset + std::size_t{kSlots} * kSlotBytes;
  static constexpr std::size_t kSharedBytes = kBarrierOffset + (2 * kSlots + 2) * sizeof(uint64_t);
};
static_assert(Layout<256>::kSlots >= 12 && Layout<256>::kSharedBytes <= kSharedLimit);
static_assert(Layout<128>::kSharedBytes <= kSharedLimit);

// The channel order: logical k (the MMA's) of k16 step s = 2t + u, offset kk, is stored channel
// 32 t + 8 q + 4 u + 2 (kk / 8) + kk % 2 with q = (kk % 8) / 2. So lane 4g + q's 16-byte chunk
// 4t + q of a row holds, as four bf16 pairs, its A fragment registers a0/a2 (row g) or a1/a3
// (row g + 8) of steps 2t and 2t + 1.
__host__ __device__ constexpr int stored_channel(int k) {
  const int s = k / 16, kk = k % 16;
  return 32 * (s / 2) + 8 * ((kk % 8) / 2) + 4 * (s % 2) + 2 * (kk / 8) + kk % 2;
}

// 1. LN of a warp's 16 rows (g and g + 8 for lane 4g + q) from the tile's rows in shared memory,
// rounded to bf16 into the A fragments of the C / 16 k16 steps: a[s] = {a0, a1, a2, a3}. Rows past
// the end normalise zeros, so the products read finite values; their outputs are not stored.
template <int C>
__device__ __forceinline__ void normalise_into_fragments(const NormMatmulArgs& args,
                                                         const bf16* rows, long warp_row0,
                                                         int warp_row_in_tile, int lane,
                                                         uint32_t (&a)[C / 16][4]) {
  const int g = lane >> 2, q = lane & 3;
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    const int r = warp_row_in_tile + g + 8 * half;
    uint32_t raw[C / 32][4];
    load_row_chunks<C>(rows + r * C, q, warp_row0 + g + 8 * half < args.rows, raw);
    float mean, inverse_std;
    bf16_row_moments<C, 1>(raw, args.eps, mean, inverse_std);
#pragma unroll
    for (int t = 0; t < C / 32; ++t) {
      uint32_t packed[4];
      normalise_chunk(raw[t], 8 * (4 * t + q), args.ln_weight, args.ln_bias, mean, inverse_std,
                      packed);
      // pair e: step 2t + e / 2, register a0/a1 (e even) or a2/a3 (e odd), row half.
#pragma unroll
      for (int e = 0; e < 4; ++e) a[2 * t + e / 2][2 * (e % 2) + half] = packed[e];
    }
  }
}

// 3. One warp's 16 rows x 64 columns of the accumulator (the mma.m16n8k16 C layout, n8 tile by
// n8 tile: lane 4g + q holds rows g and g + 8, columns 8 j + 2q and + 1) plus the bias (float32,
// staged), ReLU, in bf16, into the warp's staging: 16-byte chunk c of staged row r sits at chunk
// c ^ (r % 8), so that both these 4-byte writes (8 rows of one chunk) and flush_tile's 16-byte
// reads (8 chunks of one row) fall on distinct banks.
__device__ __forceinline__ void stage_tile(const NormMatmulArgs& args, const float (&acc)[8][4],
                                           const float* bias, int column0, int lane,
                                           bf16* staging) {
  const int g = lane >> 2, q = lane & 3;
  __syncwarp();  // the last flush's reads of the staging are done
#pragma unroll
  for (int j = 0; j < kTileColumns / 8; ++j) {
    const float2 b = *reinterpret_cast<const float2*>(bias + column0 + 8 * j + 2 * q);
    float v[4] = {acc[j][0] + b.x, acc[j][1] + b.y, acc[j][2] + b.x, acc[j][3] + b.y};
    if (args.relu)
#pragma unroll
      for (int e = 0; e < 4; ++e) v[e] = fmaxf(v[e], 0.0f);
    const int chunk = (j ^ g) * 8 + 2 * q;  // rows g and g + 8 share g % 8
    *reinterpret_cast<uint32_t*>(staging + g * kStageColumns + chunk) = pack_bf16(v[0], v[1]);
    *reinterpret_cast<uint32_t*>(staging + (g + 8) * kStageColumns + chunk) = pack_bf16(v[2], v[3]);
  }
  __syncwarp();
}

// The staged tile to device memory: each 8 lanes store one row's 128 bytes.
__device__ __forceinline__ void flush_tile(const NormMatmulArgs& args, long warp_row0, int column0,
                                           int lane, const bf16* staging) {
#pragma unroll
  for (int pass = 0; pass < 4; ++pass) {
    const int r = pass * 4 + (lane >> 3), c = lane & 7;
    const uint4 chunk =
        *reinterpret_cast<const uint4*>(staging + r * kStageColumns + ((c ^ (r & 7)) * 8));
    const long row = warp_row0 + r;
    if (row < args.rows)
      *reinterpret_cast<uint4*>(args.out + row * args.outputs + column0 + 8 * c) = chunk;
  }
}

template <int C>
__global__ void __launch_bounds__(kThreads, 1)
    norm_matmul_kernel(NormMatmulArgs args, int row_tiles) {
  // Built for every target, but launched only where wgmma_compiled_for_current_device():
  // elsewhere the wgmma helpers trap.
  using L = Layout<C>;
  constexpr int kDepthSlots = C / kSlotDepth;  // slots per column tile
  constexpr uint32_t kCoreBytes = 128;         // one core matrix; the stride between 8-row groups
  extern __shared__ __align__(128) unsigned char norm_matmul_shared[];
  bf16* rows = reinterpret_cast<bf16*>(norm_matmul_shared);
  bf16* staging = reinterpret_cast<bf16*>(norm_matmul_shared + L::kStagingOffset);
  bf16* ring = reinterpret_cast<bf16*>(norm_matmul_shared + L::kRingOffset);
  float* bias = reinterpret_cast<float*>(norm_matmul_shared + L::kBiasOffset);
  uint64_t* full = reinterpret_cast<uint64_t*>(norm_matmul_shared + L::kBarrierOffset);
  uint64_t* empty = full + L::kSlots;
  uint64_t* rows_full = empty + L::kSlots;
  uint64_t* rows_empty = rows_full + 1;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int column_tiles = args.outputs / kTileColumns;
  if (threadIdx.x == 0) {
    for (int s = 0; s < L::kSlots; ++s) {
      mbarrier_init_count<1>(full + s);
      mbarrier_init_count<kConsumerWarps>(empty + s);
    }
    mbarrier_init_count<1>(rows_full);
    mbarrier_init_count<32 * kConsumerWarps>(rows_empty);
#if RISKSTAR_HAS_BULK_COPY
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
#endif
  }
  __syncthreads();

  const auto tile_rows = [&](int tile) {
    const long left = args.rows - static_cast<long>(tile) * kBlockRows;
    return left < kBlockRows ? left : static_cast<long>(kBlockRows);
  };
  // The weight image in ring order, once per row tile; each slot is refilled once every consumer
  // thread has released it.
  const auto fill_ring = [&]() {
    const int slots_per_tile = column_tiles * kDepthSlots;
    long use = 0;
    for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x)
      for (int i = 0; i < slots_per_tile; ++i, ++use) {
        const int slot = static_cast<int>(use % L::kSlots);
        if (use >= L::kSlots)
          mbarrier_wait_parity(empty + slot, static_cast<uint32_t>(use / L::kSlots - 1) & 1u);
        bulk_copy_counted(ring + slot * kSlotElements,
                          args.weight_image + static_cast<long>(i) * kSlotElements, kSlotBytes,
                          full + slot);
      }
  };
  // The tile's rows, once every consumer warp has normalised the last tile's; the next tile's
  // rows head for L2 meanwhile.
  const auto load_rows = [&]() {
    int n = 0;
    for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x, ++n) {
      if (n > 0) mbarrier_wait_parity(rows_empty, static_cast<uint32_t>(n - 1) & 1u);
      const uint32_t bytes = static_cast<uint32_t>(tile_rows(tile) * C * sizeof(bf16));
      bulk_copy_counted(rows, args.x + static_cast<long>(tile) * kBlockRows * C, bytes, rows_full);
      const int next = tile + gridDim.x;
      if (next < row_tiles)
        prefetch_to_l2(args.x + static_cast<long>(next) * kBlockRows * C,
                       static_cast<uint32_t>(tile_rows(next) * C * sizeof(bf16)));
    }
  };
  if (warp >= kConsumerWarps) {
    lower_registers<kProducerRegisters>();
    if (warp == kProducerWarp && lane == 0) fill_ring();
    if (warp == kLoaderWarp && lane == 0) load_rows();
    return;
  }
  raise_registers<kConsumerRegisters>();

  // The bias in float32 (zeros without one), once; named barrier 2 holds the consumer warps.
  for (int i = threadIdx.x; i < args.outputs; i += 32 * kConsumerWarps)
    bias[i] = args.bias != nullptr ? __bfloat162float(args.bias[i]) : 0.0f;
  asm volatile("bar.sync 2, %0;\n" ::"n"(32 * kConsumerWarps) : "memory");
  const int group = warp / 4;
  const int warp_in_group = warp % 4;
  const int warp_row_in_tile = group * kGroupRows + warp_in_group * 16;
  bf16* warp_staging = staging + warp * kStageElements;
  long use = 0;
  int n = 0;
  // Two accumulator tiles: while one column tile's outputs are staged and stored, the next one's
  // products run (one group in flight, the other drained), so the tensor cores never wait for the
  // epilogue. Neither tile is touched while a group that writes it is in flight (C7514).
  float acc0[8][4], acc1[8][4];  // the first product of a column tile ignores what they hold
#pragma unroll
  for (int j = 0; j < 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc0[j][e] = acc1[j][e] = 0.0f;
  for (int tile = blockIdx.x; tile < row_tiles; tile += gridDim.x, ++n) {
    const long warp_row0 = static_cast<long>(tile) * kBlockRows + warp_row_in_tile;
    // 1. The warp's rows into its A fragments (the last tile's products are done with them).
    uint32_t a[C / 16][4];
    mbarrier_wait_parity(rows_full, static_cast<uint32_t>(n) & 1u);
    normalise_into_fragments<C>(args, rows, warp_row0, warp_row_in_tile, lane, a);
    mbarrier_arrive_here(rows_empty);
    // 2. A column tile's products: its slots first (no wait between the products of one group:
    // C7519), then its C / 16 products as one commit group.
    const auto issue = [&](int column_tile, float(&acc)[8][4]) {
      const long first = use + static_cast<long>(column_tile) * kDepthSlots;
#pragma unroll
      for (int d = 0; d < kDepthSlots; ++d)
        mbarrier_wait_parity(full + (first + d) % L::kSlots,
                             static_cast<uint32_t>((first + d) / L::kSlots) & 1u);
      wgmma_fence();
#pragma unroll
      for (int d = 0; d < kDepthSlots; ++d) {
        const bf16* weight_slot = ring + static_cast<int>((first + d) % L::kSlots) * kSlotElements;
#pragma unroll
        for (int ks = 0; ks < kSlotDepth / 16; ++ks) {
          const int step = d * (kSlotDepth / 16) + ks;  // k16 step over C
          const uint64_t b = wgmma_descriptor(weight_slot + ks * 2 * (kTileColumns / 8) * 64,
                                              kTileColumns * 16, kCoreBytes);
          wgmma_m64n64k16_rs(acc, a[step], b, step > 0);
        }
      }
      wgmma_commit();
    };
    // 3. A finished column tile: its slots released (one arrival a warp: the warp's wait above
    // covers its lanes), this warp's 16 rows of it staged and stored.
    const auto drain = [&](int column_tile, float(&acc)[8][4]) {
      wgmma_pin(acc);
      const long first = use + static_cast<long>(column_tile) * kDepthSlots;
      if (lane == 0)
#pragma unroll
        for (int d = 0; d < kDepthSlots; ++d) mbarrier_arrive_here(empty + (first + d) % L::kSlots);
      stage_tile(args, acc, bias, column_tile * kTileColumns, lane, warp_staging);
      flush_tile(args, warp_row0, column_tile * kTileColumns, lane, warp_staging);
    };
    // Column tiles in straight-line groups of up to four, each ending with nothing in flight:
    // ptxas tracks which group a wait retires only within straight-line code, and serialises
    // every product where a group stays in flight across a loop's back edge (C7514).
    const auto run_group = [&](auto tiles, int first_tile) {
      constexpr int kTiles = decltype(tiles)::value;
      issue(first_tile, acc0);
#pragma unroll
      for (int i = 0; i < kTiles; ++i) {
        if (i + 1 < kTiles) {
          if (i % 2 == 0) issue(first_tile + i + 1, acc1);
          else issue(first_tile + i + 1, acc0);
          wgmma_wait<1>();
        } else {
          wgmma_wait<0>();
        }
        if (i % 2 == 0) drain(first_tile + i, acc0);
        else drain(first_tile + i, acc1);
      }
    };
    int column_tile = 0;
    for (; column_tile + 4 <= column_tiles; column_tile += 4)
      run_group(std::integral_constant<int, 4>{}, column_tile);
    if (column_tiles - column_tile >= 2) {
      run_group(std::integral_constant<int, 2>{}, column_tile);
      column_tile += 2;
    }
    if (column_tile < column_tiles) run_group(std::integral_constant<int, 1>{}, column_tile);
    use += static_cast<long>(column_tiles) * kDepthSlots;
  }
}

// Element (n, k) of the image's slot (n / 64) * (C / 64) + k / 64, at its core-matrix offset in
// the slot's 64 x 64 tile, is the weight's (n, stored_channel(k)).
__global__ void weight_image_kernel(const bf16* __restrict__ weight, int outputs, int channels,
                                    bf16* __restrict__ image) {
  const long i = static_cast<long>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= static_cast<long>(outputs) * channels) return;
  const int n = static_cast<int>(i / channels), k = static_cast<int>(i % channels);
  const long slot = static_cast<long>(n / kTileColumns) * (channels / kSlotDepth) + k / kSlotDepth;
  image[slot * kSlotElements + core_matrix_offset(n % kTileColumns, k % kSlotDepth, kTileColumns)] =
      weight[static_cast<long>(n) * channels + stored_channel(k)];
}

}  // namespace

bool norm_matmul_supports(int channels, int outputs, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "normed matmul: " + reason;
    return false;
  };
  if (channels != 128 && channels != 256)
    return fail("d_model " + std::to_string(channels) + " (it takes 128 or 256)");
  if (outputs <= 0 || outputs % kTileColumns != 0 || outputs > kMaxOutputs)
    return fail(std::to_string(outputs) + " outputs, not a multiple of 64 up to 2048");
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
                                " (outputs and channels multiples of 64)");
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
  if (args.channels == 128)
    return launch_persistent_rows<norm_matmul_kernel<128>>(args, kBlockRows, kThreads,
                                                           Layout<128>::kSharedBytes, stream);
  launch_persistent_rows<norm_matmul_kernel<256>>(args, kBlockRows, kThreads,
                                                  Layout<256>::kSharedBytes, stream);
}

}  // namespace riskstar::cuda
