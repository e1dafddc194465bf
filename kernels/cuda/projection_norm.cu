// The fused projection + residual + LayerNorm (see projection_norm.cuh). Persistent blocks of 8
// warps: a block stages the C x C projection weight in shared memory once, then walks 64-row
// tiles of the batch (blockIdx.x, + gridDim.x, ...), the next tile's attention rows arriving by
// cp.async while this one is multiplied (mma.sync m16n8k16, float32 accumulation). Warp w owns
// rows 16 (w % 4) .. + 15 of a tile and output columns (w / 4) C/2 .. + C/2 - 1, so a row's C
// values sit in two warps: they add their halves of each row statistic through shared memory
// (a 64-thread named barrier per row group), then write the new x and normed through their
// tile's rows in shared memory, which the products no longer need, as 16-byte stores.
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
constexpr int kTileRows = 64;
constexpr int kRowGroups = kTileRows / 16;  // warps w and w + 4 share row group w % 4

// Shared memory of the d_model C variant: the weight (C x C), two tiles of attention rows
// (64 x C), rows padded by 16 bytes so that an ldmatrix's 8 row addresses fall on distinct banks;
// then the projection bias, LN2's weight and bias as float32, and each warp's halves of its 16
// rows' sums and centred squares. C 256 takes 207 KB (one block a multiprocessor), C 128 71 KB.
template <int C>
struct Layout {
  static constexpr int kStride = C + 8;
  static constexpr int kWeightElements = C * kStride;
  static constexpr int kTileElements = kTileRows * kStride;
  static constexpr std::size_t kSharedBytes =
      sizeof(bf16) * (kWeightElements + 2 * kTileElements) +
      sizeof(float) * (3 * C + 2 * kWarps * 16);
};

std::size_t shared_bytes_for(int channels) {
  return channels == 128 ? Layout<128>::kSharedBytes : Layout<256>::kSharedBytes;
}

// The two warps of row group `group` (64 threads) meet; barrier 0 is __syncthreads'.
__device__ __forceinline__ void row_group_barrier(int group) {
  asm volatile("bar.sync %0, %1;\n" ::"r"(1 + group), "r"(64) : "memory");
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
#pragma unroll 4
  for (int idx = member; idx < 16 * (C / 8); idx += 64) {
    const int r = idx / (C / 8);
    const int k = (idx - r * (C / 8)) * 8;
    if (row0 + r < rows)
      *reinterpret_cast<uint4*>(out + (row0 + r) * C + k) =
          *reinterpret_cast<const uint4*>(staged + r * stride + k);
  }
}

// C 128: at most 128 registers, so that two blocks share a multiprocessor.
template <int C>
__global__ void __launch_bounds__(kThreads, C == 128 ? 2 : 1)
    projection_norm_kernel(ProjectionNormArgs args) {
  using L = Layout<C>;
  constexpr int kStride = L::kStride;
  constexpr int kHalf = C / 2;         // a warp's output columns
  constexpr int kTilesN = kHalf / 8;   // its n8 tiles (even)
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  bf16* weight = reinterpret_cast<bf16*>(shared_bytes);
  bf16* tiles = weight + L::kWeightElements;
  float* bias = reinterpret_cast<float*>(tiles + 2 * L::kTileElements);
  float* gamma = bias + C;
  float* beta = gamma + C;
  float* row_sums = beta + C;              // [warp][16 rows]
  float* row_squares = row_sums + kWarps * 16;

  const int thread = threadIdx.x, warp = thread >> 5, lane = thread & 31;
  const int group = warp % kRowGroups, half = warp / kRowGroups;
  const int partner = warp ^ kRowGroups;
  const int member = half * 32 + lane;  // within the row group's 64 threads
  const int g = lane >> 2, q = lane & 3;
  const int rows = args.rows;
  const int tile_count = (rows + kTileRows - 1) / kTileRows;
  int tile = blockIdx.x;
  if (tile >= tile_count) return;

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
  // A tile's attention rows (zeros past `rows`).
  const auto stage = [&](bf16* staged, int which) {
    for (int idx = thread; idx < kTileRows * (C / 8); idx += kThreads) {
      const int r = idx / (C / 8), k = (idx - r * (C / 8)) * 8;
      const long row = static_cast<long>(which) * kTileRows + r;
      const bool valid = row < rows;
      cp_async_16_or_zero(staged + r * kStride + k, args.attention + (valid ? row * C + k : 0),
                          valid);
    }
  };
  stage(tiles, tile);
  cp_async_commit();

  for (int step = 0; tile < tile_count; ++step, tile += gridDim.x) {
    const int next = tile + gridDim.x;
    if (next < tile_count) stage(tiles + ((step + 1) & 1) * L::kTileElements, next);
    cp_async_commit();  // possibly empty: the wait below always leaves the newest group
    const long row0 = static_cast<long>(tile) * kTileRows + group * 16;
    // The next tile's x rows of this group (16 C bf16, contiguous) on their way to L2 (and, on
    // the first step, this tile's), so that the loads below find them there.
    for (int ahead = step == 0 ? 0 : 1; ahead < 2; ++ahead) {
      const long first = row0 + (ahead == 0 ? 0 : static_cast<long>(gridDim.x) * kTileRows);
      if (member < 16 * C * 2 / 128 && first + member * 64 / C < rows)
        asm volatile("prefetch.global.L2 [%0];\n" ::"l"(args.x + first * C + member * 64));
    }
    // This tile's x at the lane's accumulator positions, loaded now so that the products hide
    // their latency: lane (g, q) holds rows g and g + 8 at columns 8 n + 2q, + 1 of the warp's
    // half.
    const bool present[2] = {row0 + g < rows, row0 + g + 8 < rows};
    uint32_t old_bits[kTilesN][2];
#pragma unroll
    for (int n = 0; n < kTilesN; ++n)
#pragma unroll
      for (int h = 0; h < 2; ++h)
        old_bits[n][h] = present[h] ? *reinterpret_cast<const uint32_t*>(
                                          args.x + (row0 + g + 8 * h) * C + half * kHalf +
                                          n * 8 + 2 * q)
                                    : 0u;
    cp_async_wait<1>();
    __syncthreads();

    bf16* staged = tiles + (step & 1) * L::kTileElements + group * 16 * kStride;
    float acc[kTilesN][4];
#pragma unroll
    for (int n = 0; n < kTilesN; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
#pragma unroll
    for (int kk = 0; kk < C / 16; ++kk) {
      uint32_t a[4];
      load_a_fragment(a, staged, kStride, 0, kk * 16, lane);
#pragma unroll
      for (int n = 0; n < kTilesN; n += 2) {
        uint32_t b[4];
        load_b_pair(b, weight, kStride, half * kHalf + n * 8, kk * 16, lane);
        mma_16816(acc[n], a, b[0], b[1]);
        mma_16816(acc[n + 1], a, b[2], b[3]);
      }
    }

    // x + (product + bias), rounded to bf16 as stored.
    float sum[2] = {0.0f, 0.0f};
#pragma unroll
    for (int n = 0; n < kTilesN; ++n) {
      const int col = half * kHalf + n * 8 + 2 * q;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const float2 old =
            __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&old_bits[n][h]));
        acc[n][2 * h] = round_bf16(old.x + (acc[n][2 * h] + bias[col]));
        acc[n][2 * h + 1] = round_bf16(old.y + (acc[n][2 * h + 1] + bias[col + 1]));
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
    // Past this barrier both warps are done with the group's staged rows (their products).
    row_group_barrier(group);
    float mean[2], squares[2] = {0.0f, 0.0f};
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      const int r = g + 8 * h;
      // Both warps add the same two halves (addition commutes exactly): the same mean.
      mean[h] = (row_sums[warp * 16 + r] + row_sums[partner * 16 + r]) / C;
    }
#pragma unroll
    for (int n = 0; n < kTilesN; ++n) {
      const int col = half * kHalf + n * 8 + 2 * q;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const float low = acc[n][2 * h] - mean[h], high = acc[n][2 * h + 1] - mean[h];
        squares[h] += low * low + high * high;
        *reinterpret_cast<uint32_t*>(staged + (g + 8 * h) * kStride + col) =
            bf16_pair_bits(acc[n][2 * h], acc[n][2 * h + 1]);  // exact: already rounded
      }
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
    copy_rows_out<C>(staged, kStride, args.x, row0, rows, member);
    float inverse_std[2];
#pragma unroll
    for (int h = 0; h < 2; ++h) {
      const int r = g + 8 * h;
      inverse_std[h] =
          rsqrtf((row_squares[warp * 16 + r] + row_squares[partner * 16 + r]) / C + args.eps);
    }
    row_group_barrier(group);  // the new x has left the staged rows
#pragma unroll
    for (int n = 0; n < kTilesN; ++n) {
      const int col = half * kHalf + n * 8 + 2 * q;
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const float low = (acc[n][2 * h] - mean[h]) * inverse_std[h] * gamma[col] + beta[col];
        const float high =
            (acc[n][2 * h + 1] - mean[h]) * inverse_std[h] * gamma[col + 1] + beta[col + 1];
        *reinterpret_cast<uint32_t*>(staged + (g + 8 * h) * kStride + col) =
            bf16_pair_bits(low, high);
      }
    }
    row_group_barrier(group);
    copy_rows_out<C>(staged, kStride, args.normed, row0, rows, member);
    __syncthreads();  // every warp is done with this buffer before it is staged again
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
