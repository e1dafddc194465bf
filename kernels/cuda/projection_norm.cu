// The fused projection + residual + LayerNorm (see projection_norm.cuh). Persistent blocks of 8
// warps: a block stages the C x C projection weight in shared memory once, then walks 32-row
// tiles of the batch (blockIdx.x, + gridDim.x, ...). A tile's attention rows and x rows arrive
// together by cp.async, kStages - 1 tiles ahead of the one being multiplied (mma.sync
// m16n8k16, float32 accumulation), so no global load waits in the epilogue. Warp w owns rows
// 16 (w % 2) .. + 15 of a tile and output columns (w / 2) C/4 .. + C/4 - 1, so a row's C values
// sit in four warps: they add their parts of each row statistic through shared memory (a
// 128-thread named barrier per row group), then write the new x and normed through the tile's
// staged rows, as 16-byte stores.
//
// Every output is written by one thread in a fixed order and every sum has a fixed order:
// repeated runs are bit-identical.
#include "kernels/cuda/projection_norm.cuh"

#include <cuda_bf16.h>

#include <cstddef>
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
constexpr int kTileRows = 32;
constexpr int kRowGroups = kTileRows / 16;        // 2
constexpr int kColumnParts = kWarps / kRowGroups;  // 4 warps share a row group
constexpr int kGroupThreads = 32 * kColumnParts;

// Shared memory of the d_model C variant: the weight (C x C), then kStages slots of one tile's
// attention rows and x rows (32 x C each), rows padded by 16 bytes so that an ldmatrix's 8 row
// addresses fall on distinct banks; then the projection bias, LN2's weight and bias as float32,
// and each warp's parts of its 16 rows' sums and centred squares. C 256: two slots, 207 KB (one
// block a multiprocessor); C 128: three slots, 87 KB (two blocks).
template <int C>
struct Layout {
  static constexpr int kStages = C == 128 ? 3 : 2;
  static constexpr int kStride = C + 8;
  static constexpr int kWeightElements = C * kStride;
  static constexpr int kSlotElements = 2 * kTileRows * kStride;  // attention rows, then x rows
  static constexpr std::size_t kSharedBytes =
      sizeof(bf16) * (kWeightElements + kStages * kSlotElements) +
      sizeof(float) * (3 * C + 2 * kWarps * 16);
};

std::size_t shared_bytes_for(int channels) {
  return channels == 128 ? Layout<128>::kSharedBytes : Layout<256>::kSharedBytes;
}

// The four warps of row group `group` meet; barrier 0 is __syncthreads'.
__device__ __forceinline__ void row_group_barrier(int group) {
  asm volatile("bar.sync %0, %1;\n" ::"r"(1 + group), "r"(kGroupThreads) : "memory");
}

__device__ __forceinline__ float round_bf16(float value) {
  return __bfloat162float(__float2bfloat16_rn(value));
}

__device__ __forceinline__ uint32_t bf16_pair_bits(float low, float high) {
  const __nv_bfloat162 pair = __floats2bfloat162_rn(low, high);
  return *reinterpret_cast<const uint32_t*>(&pair);
}

// The row group's 16 staged rows (shared, stride `stride`) out to rows row0 .. of `out` (row
// length C), 16 bytes a thread and step; rows at or past `rows` are skipped.
template <int C>
__device__ __forceinline__ void copy_rows_out(const bf16* staged, int stride, bf16* out, long row0,
                                              int rows, int member) {
#pragma unroll
  for (int idx = member; idx < 16 * (C / 8); idx += kGroupThreads) {
    const int r = idx / (C / 8);
    const int k = (idx - r * (C / 8)) * 8;
    if (row0 + r < rows)
      *reinterpret_cast<uint4*>(out + (row0 + r) * C + k) =
          *reinterpret_cast<const uint4*>(staged + r * stride + k);
  }
}

// The sum of one row's parts (one per warp of its group, in part order): every warp of the group
// gets the same bits.
__device__ __forceinline__ float group_total(const float* parts, int group, int row) {
  float total = 0.0f;
#pragma unroll
  for (int p = 0; p < kColumnParts; ++p) total += parts[(group + kRowGroups * p) * 16 + row];
  return total;
}

// C 128: at most 128 registers, so that two blocks share a multiprocessor.
template <int C>
__global__ void __launch_bounds__(kThreads, C == 128 ? 2 : 1)
    projection_norm_kernel(ProjectionNormArgs args) {
  using L = Layout<C>;
  constexpr int kStride = L::kStride;
  constexpr int kStages = L::kStages;
  constexpr int kPart = C / kColumnParts;  // a warp's output columns
  constexpr int kTilesN = kPart / 8;       // its n8 tiles (even)
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  bf16* weight = reinterpret_cast<bf16*>(shared_bytes);
  bf16* slots = weight + L::kWeightElements;
  float* bias = reinterpret_cast<float*>(slots + kStages * L::kSlotElements);
  float* gamma = bias + C;
  float* beta = gamma + C;
  float* row_sums = beta + C;              // [warp][16 rows]
  float* row_squares = row_sums + kWarps * 16;

  const int thread = threadIdx.x, warp = thread >> 5, lane = thread & 31;
  const int group = warp % kRowGroups, part = warp / kRowGroups;
  const int member = part * 32 + lane;  // within the row group's threads
  const int g = lane >> 2, q = lane & 3;
  const int rows = args.rows;
  const int tile_count = (rows + kTileRows - 1) / kTileRows;
  if (static_cast<int>(blockIdx.x) >= tile_count) return;

  // The weight once, in the first tile's cp.async group.
  for (int idx = thread; idx < C * (C / 8); idx += kThreads) {
    const int n = idx / (C / 8), k = (idx - n * (C / 8)) * 8;
    cp_async_16(weight + n * kStride + k, args.proj_weight + static_cast<long>(n) * C + k);
  }
  for (int c = thread; c < C; c += kThreads) {
    bias[c] = __bfloat162float(args.proj_bias[c]);
    gamma[c] = args.ln_weight[c];
    beta[c] = args.ln_bias[c];
  }
  // A tile's attention rows and x rows into a slot (zeros past `rows`).
  const auto stage = [&](bf16* slot, int which) {
    for (int idx = thread; idx < 2 * kTileRows * (C / 8); idx += kThreads) {
      const int r = idx / (C / 8), k = (idx - r * (C / 8)) * 8;
      const bool x_row = r >= kTileRows;
      const long row = static_cast<long>(which) * kTileRows + (x_row ? r - kTileRows : r);
      const bool valid = row < rows;
      const bf16* source = x_row ? args.x : args.attention;
      cp_async_16_or_zero(slot + r * kStride + k, source + (valid ? row * C + k : 0), valid);
    }
  };
  for (int s = 0; s < kStages - 1; ++s) {
    const int ahead = blockIdx.x + s * gridDim.x;
    if (ahead < tile_count) stage(slots + s * L::kSlotElements, ahead);
    cp_async_commit();
  }

  int tile = blockIdx.x;
  for (int step = 0; tile < tile_count; ++step, tile += gridDim.x) {
    const int ahead = tile + (kStages - 1) * gridDim.x;
    if (ahead < tile_count) stage(slots + ((step + kStages - 1) % kStages) * L::kSlotElements, ahead);
    cp_async_commit();  // possibly empty: the wait below always leaves the newest groups
    cp_async_wait<kStages - 1>();
    __syncthreads();

    bf16* slot = slots + (step % kStages) * L::kSlotElements;
    bf16* attention_rows = slot + group * 16 * kStride;  // the group's 16 rows
    bf16* x_rows = slot + (kTileRows + group * 16) * kStride;
    const long row0 = static_cast<long>(tile) * kTileRows + group * 16;
    float acc[kTilesN][4];
#pragma unroll
    for (int n = 0; n < kTilesN; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
// Four k steps at a time: unrolled whole, ptxas holds every step's B fragments at once (255
    // registers and spills at C 256).
#pragma unroll 4
    for (int kk = 0; kk < C / 16; ++kk) {
      uint32_t a[4];
      load_a_fragment(a, attention_rows, kStride, 0, kk * 16, lane);
#pragma unroll
      for (int n = 0; n < kTilesN; n += 2) {
        uint32_t b[4];
        load_b_pair(b, weight, kStride, part * kPart + n * 8, kk * 16, lane);
        mma_16816(acc[n], a, b[0], b[1]);
        mma_16816(acc[n + 1], a, b[2], b[3]);
      }
    }

    // x + (product + bias), rounded to bf16 as stored, back into the staged x rows (each value
    // where this lane read it). Lane (g, q) holds rows g and g + 8 at columns 8 n + 2q, + 1 of
    // the warp's part.
    float sum[2] = {0.0f, 0.0f};
#pragma unroll
    for (int n = 0; n < kTilesN; ++n) {
      const int col = part * kPart + n * 8 + 2 * q;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        uint32_t* pair = reinterpret_cast<uint32_t*>(x_rows + (g + 8 * h) * kStride + col);
        const float2 old = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(pair));
        acc[n][2 * h] = round_bf16(old.x + (acc[n][2 * h] + bias[col]));
        acc[n][2 * h + 1] = round_bf16(old.y + (acc[n][2 * h + 1] + bias[col + 1]));
        *pair = bf16_pair_bits(acc[n][2 * h], acc[n][2 * h + 1]);  // exact: already rounded
        sum[h] += acc[n][2 * h] + acc[n][2 * h + 1];
      }
    }
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      sum[h] += __shfl_xor_sync(0xffffffffu, sum[h], 1);
      sum[h] += __shfl_xor_sync(0xffffffffu, sum[h], 2);
    }
    if (q == 0) {
      row_sums[warp * 16 + g] = sum[0];
      row_sums[warp * 16 + g + 8] = sum[1];
    }
    // Past this barrier the group's warps are done with its attention rows (their products)
    // and its x rows hold the new x.
    row_group_barrier(group);
    copy_rows_out<C>(x_rows, kStride, args.x, row0, rows, member);
    float mean[2], squares[2] = {0.0f, 0.0f};
#pragma unroll
    for (int h = 0; h < 2; ++h) mean[h] = group_total(row_sums, group, g + 8 * h) / C;
#pragma unroll
    for (int n = 0; n < kTilesN; ++n)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const float low = acc[n][2 * h] - mean[h], high = acc[n][2 * h + 1] - mean[h];
        squares[h] += low * low + high * high;
      }
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      squares[h] += __shfl_xor_sync(0xffffffffu, squares[h], 1);
      squares[h] += __shfl_xor_sync(0xffffffffu, squares[h], 2);
    }
    if (q == 0) {
      row_squares[warp * 16 + g] = squares[0];
      row_squares[warp * 16 + g + 8] = squares[1];
    }
    row_group_barrier(group);
    float inverse_std[2];
#pragma unroll
    for (int h = 0; h < 2; ++h)
      inverse_std[h] = rsqrtf(group_total(row_squares, group, g + 8 * h) / C + args.eps);
#pragma unroll
    for (int n = 0; n < kTilesN; ++n) {
      const int col = part * kPart + n * 8 + 2 * q;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const float low = (acc[n][2 * h] - mean[h]) * inverse_std[h] * gamma[col] + beta[col];
        const float high =
            (acc[n][2 * h + 1] - mean[h]) * inverse_std[h] * gamma[col + 1] + beta[col + 1];
        *reinterpret_cast<uint32_t*>(attention_rows + (g + 8 * h) * kStride + col) =
            bf16_pair_bits(low, high);
      }
    }
    row_group_barrier(group);
    copy_rows_out<C>(attention_rows, kStride, args.normed, row0, rows, member);
    __syncthreads();  // every warp is done with this slot before it is staged again
  }
}

template <int C>
int blocks_per_multiprocessor() {
  static const int blocks = [] {
    const auto kernel = projection_norm_kernel<C>;
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(Layout<C>::kSharedBytes)));
    int count = 0;
    CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&count, kernel, kThreads,
                                                             Layout<C>::kSharedBytes));
    return count;
  }();
  return blocks;
}

template <int C>
void launch_variant(const ProjectionNormArgs& args, cudaStream_t stream) {
  const long tiles = (static_cast<long>(args.rows) + kTileRows - 1) / kTileRows;
  const long resident = static_cast<long>(blocks_per_multiprocessor<C>()) *
                        current_device_attribute(cudaDevAttrMultiProcessorCount);
  const int grid = static_cast<int>(tiles < resident ? tiles : resident);
  projection_norm_kernel<C><<<grid, kThreads, Layout<C>::kSharedBytes, stream>>>(args);
  CUDA_CHECK(cudaGetLastError());
}

bool aligned16(const void* p) { return reinterpret_cast<std::uintptr_t>(p) % 16 == 0; }

}  // namespace

bool projection_norm_supports(int rows, int channels, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "fused projection + LayerNorm: " + reason;
    return false;
  };
  if (channels != 128 && channels != 256)
    return fail("d_model " + std::to_string(channels) + " (it takes 128 or 256)");
  if (rows <= 0) return fail("rows " + std::to_string(rows) + " (it needs at least one)");
  if (current_device_attribute(cudaDevAttrComputeCapabilityMajor) < 8)
    return fail("needs compute capability 8.0 (bf16 mma, cp.async)");
  if (shared_bytes_for(channels) >
      static_cast<std::size_t>(current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin)))
    return fail("needs " + std::to_string(shared_bytes_for(channels)) +
                " bytes of shared memory a block, more than this device has");
  // Answered now (the kernel's attributes set), before any graph capture.
  if ((channels == 128 ? blocks_per_multiprocessor<128>() : blocks_per_multiprocessor<256>()) < 1)
    return fail("no block fits a multiprocessor");
  return true;
}

void launch_projection_norm(const ProjectionNormArgs& args, cudaStream_t stream) {
  std::string why;
  if (!projection_norm_supports(args.rows, args.channels, &why)) throw std::invalid_argument(why);
  for (const void* p : {static_cast<const void*>(args.attention),
                        static_cast<const void*>(args.proj_weight),
                        static_cast<const void*>(args.x), static_cast<const void*>(args.normed)})
    if (p == nullptr || !aligned16(p))
      throw std::invalid_argument(
          "fused projection + LayerNorm: the attention, weight, x and normed buffers must be "
          "16-byte aligned device pointers");
  if (args.proj_bias == nullptr || args.ln_weight == nullptr || args.ln_bias == nullptr)
    throw std::invalid_argument("fused projection + LayerNorm: missing bias or LayerNorm weights");
  if (args.channels == 128) launch_variant<128>(args, stream);
  else launch_variant<256>(args, stream);
}

}  // namespace riskstar::cuda
