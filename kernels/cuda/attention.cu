// Attention kernels (see attention.cuh). Each walks the keys in tiles staged in shared memory and
// keeps each query row's running max, running sum and output accumulator in registers; for small
// grids the bf16 split-key variant gives each warp a share of the keys and merges the shares.
#include "kernels/cuda/attention.cuh"

#include <cuda_bf16.h>

#include <algorithm>
#include <array>
#include <cfloat>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <stdexcept>
#include <string>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;
constexpr float kLog2e = 1.4426950408889634f;

// ---- bf16, tensor cores -------------------------------------------------------------------

constexpr int kKeyTile = 64;


__device__ __forceinline__ uint32_t load_pair(const bf16* p) {
  return *reinterpret_cast<const uint32_t*>(p);
}

__device__ __forceinline__ void cp_async_16(void* shared, const void* global, bool valid) {
  const unsigned address = static_cast<unsigned>(__cvta_generic_to_shared(shared));
  const int bytes = valid ? 16 : 0;  // 0: the 16 bytes are zero-filled, nothing is read
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(address), "l"(global),
               "r"(bytes));
}

__device__ __forceinline__ void cp_async_commit() { asm volatile("cp.async.commit_group;\n" ::); }

// Waits until at most `pending` of this thread's most recent cp.async groups are still in flight
// (wait_group takes only a constant: larger counts wait for more, which is never wrong).
__device__ __forceinline__ void cp_async_wait_pending(int pending) {
  switch (pending) {
    case 0: asm volatile("cp.async.wait_group 0;\n" ::); break;
    case 1: asm volatile("cp.async.wait_group 1;\n" ::); break;
    case 2: asm volatile("cp.async.wait_group 2;\n" ::); break;
    case 3: asm volatile("cp.async.wait_group 3;\n" ::); break;
    case 4: asm volatile("cp.async.wait_group 4;\n" ::); break;
    case 5: asm volatile("cp.async.wait_group 5;\n" ::); break;
    case 6: asm volatile("cp.async.wait_group 6;\n" ::); break;
    default: asm volatile("cp.async.wait_group 7;\n" ::); break;
  }
}

// Row stride of a staged K or V tile: + 16 bytes makes fragment and ldmatrix reads conflict-free.
template <int DP>
constexpr int kTileStride = DP + 8;

// Bytes of one staged 64-key tile of K and V.
template <int DP>
constexpr std::size_t kKeyValueTileBytes = sizeof(bf16) * 2 * kKeyTile * kTileStride<DP>;

// Threads `thread` of `threads` copy keys tile0 .. tile0 + 63 of K and V (16-byte cp.async; keys
// past `tokens` and dims past head_dim are zero-filled). The caller commits the group.
// attention_bf16_kernel keeps its own copy of this loop and of attend_key_tile's body: calling
// them there moves ptxas's schedule and register counts (e.g. 91 -> 95 registers at DP 32, one
// warp), and that kernel's timings are the measured baseline.
template <int DP>
__device__ __forceinline__ void stage_key_value_tile(bf16* key_tile, bf16* value_tile,
                                                     const bf16* base, int tile0, int tokens,
                                                     long row_stride, int key_offset,
                                                     int value_offset, int head_dim, int thread,
                                                     int threads) {
  constexpr int kStride = kTileStride<DP>;
  // Unrolled so that a warp staging a tile alone (the split kernel: 36 steps a lane at head
  // width 144) has several steps' index arithmetic and copies in flight at once.
#pragma unroll 4
  for (int idx = thread; idx < kKeyTile * (DP / 8); idx += threads) {
    const int key = idx / (DP / 8);
    const int dim0 = (idx - key * (DP / 8)) * 8;
    const bool valid = tile0 + key < tokens && dim0 < head_dim;
    const bf16* row = base + (valid ? (tile0 + key) * row_stride : 0);
    cp_async_16(key_tile + key * kStride + dim0, row + (valid ? key_offset + dim0 : 0), valid);
    cp_async_16(value_tile + key * kStride + dim0, row + (valid ? value_offset + dim0 : 0), valid);
  }
}

// The A fragments of query rows row0 .. row0 + 15 (rows past `tokens` and dims past head_dim are
// zero). PAIRS: every (row, dim pair) is 4-byte aligned (head_dim and channels multiples of 8,
// qkv on 16 bytes: the resident kernel's launch condition), so each register is one 32-bit load
// instead of two bf16 loads and a repack. The values are the same.
template <int DP, bool PAIRS = false>
__device__ __forceinline__ void load_query_fragments(uint32_t (&query)[DP / 16][4],
                                                     const bf16* base, int row0, int tokens,
                                                     long row_stride, int query_offset,
                                                     int head_dim, int g, int q) {
#pragma unroll
  for (int kk = 0; kk < DP / 16; ++kk) {
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const int row = row0 + g + (i & 1) * 8;
      const int dim = kk * 16 + 2 * q + (i >> 1) * 8;
      if constexpr (PAIRS) {
        query[kk][i] = row < tokens && dim < head_dim
                           ? *reinterpret_cast<const uint32_t*>(base + row * row_stride +
                                                                query_offset + dim)
                           : 0u;
      } else {
        float low = 0.0f, high = 0.0f;
        if (row < tokens) {
          const bf16* p = base + row * row_stride + query_offset;
          if (dim < head_dim) low = __bfloat162float(p[dim]);
          if (dim + 1 < head_dim) high = __bfloat162float(p[dim + 1]);
        }
        query[kk][i] = pack_bf16(low, high);
      }
    }
  }
}

// acc += P V for keys ks 16 .. + 15 of a staged tile: p is the 16 x 16 A fragment of P, V's B
// fragments come transposed out of ldmatrix.
template <int DP>
__device__ __forceinline__ void multiply_p_v(const uint32_t (&p)[4], const bf16* value_tile,
                                             int ks, int lane, float (&acc)[DP / 8][4]) {
  constexpr int kStride = kTileStride<DP>;
#pragma unroll
  for (int n = 0; n < DP / 8; n += 2) {
    // Lanes 0-15 address keys ks*16 + 0..15 at dims n*8, lanes 16-31 the same keys at (n+1)*8;
    // .trans hands each lane its (keys 2q, 2q+1; dim g) pairs.
    const bf16* v = value_tile + (ks * 16 + (lane & 15)) * kStride + (n + (lane >> 4)) * 8;
    const unsigned address = static_cast<unsigned>(__cvta_generic_to_shared(v));
    uint32_t b0, b1, b2, b3;
    asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0, %1, %2, %3}, [%4];\n"
                 : "=r"(b0), "=r"(b1), "=r"(b2), "=r"(b3)
                 : "r"(address));
    mma_16816(acc[n], p, b0, b1);
    mma_16816(acc[n + 1], p, b2, b3);
  }
}

// One staged 64-key tile (keys tile0 ..) for one warp's 16 query rows: scores on the tensor
// cores, the online-softmax update of running max, running sum (this lane's share) and
// accumulator, then acc += P V with P rounded to bf16.
template <int DP>
__device__ __forceinline__ void attend_key_tile(const uint32_t (&query)[DP / 16][4],
                                                const bf16* key_tile, const bf16* value_tile,
                                                int tile0, int tokens, float scale_log2, int lane,
                                                float (&acc)[DP / 8][4], float (&running_max)[2],
                                                float (&running_sum)[2]) {
  constexpr int kStride = kTileStride<DP>;
  const int g = lane >> 2;
  const int q = lane & 3;
  float score[kKeyTile / 8][4];
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) score[j][e] = 0.0f;
#pragma unroll
  for (int kk = 0; kk < DP / 16; ++kk) {
#pragma unroll
    for (int j = 0; j < kKeyTile / 8; ++j) {
      const bf16* k = key_tile + (j * 8 + g) * kStride + kk * 16 + 2 * q;
      mma_16816(score[j], query[kk], load_pair(k), load_pair(k + 8));
    }
  }

  float tile_max[2] = {running_max[0], running_max[1]};
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j) {
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const int key = tile0 + j * 8 + 2 * q + (e & 1);
      score[j][e] = key < tokens ? score[j][e] * scale_log2 : -INFINITY;
      tile_max[e >> 1] = fmaxf(tile_max[e >> 1], score[j][e]);
    }
  }
  float rescale[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    tile_max[r] = fmaxf(tile_max[r], __shfl_xor_sync(0xffffffffu, tile_max[r], 1));
    tile_max[r] = fmaxf(tile_max[r], __shfl_xor_sync(0xffffffffu, tile_max[r], 2));
    rescale[r] = exp2f(running_max[r] - tile_max[r]);  // 0 on the first tile
    running_max[r] = tile_max[r];
    running_sum[r] *= rescale[r];
  }
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j) {
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      score[j][e] = exp2f(score[j][e] - running_max[e >> 1]);
      running_sum[e >> 1] += score[j][e];
    }
  }
#pragma unroll
  for (int n = 0; n < DP / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] *= rescale[e >> 1];

  // The score accumulators of two adjacent 8-key tiles are exactly the A fragment of P.
#pragma unroll
  for (int ks = 0; ks < kKeyTile / 16; ++ks) {
    const uint32_t p[4] = {pack_bf16(score[2 * ks][0], score[2 * ks][1]),
                           pack_bf16(score[2 * ks][2], score[2 * ks][3]),
                           pack_bf16(score[2 * ks + 1][0], score[2 * ks + 1][1]),
                           pack_bf16(score[2 * ks + 1][2], score[2 * ks + 1][3])};
    multiply_p_v<DP>(p, value_tile, ks, lane, acc);
  }
}

// The resident kernel's ways from scores to P (ResidentSoftmax, attention.cuh). classic:
// attend_key_tile (v9). lean: the scale folded into one FMA per score, ex2.approx.ftz (one MUFU
// op, no denormal handling), no key mask on full tiles, K fragments by ldmatrix, each row's
// sum on the tensor cores (P times a column of ones, so the sum is that of the bf16 P that
// multiplies V), and the lazy rescale (kLazyHeadroom). lean_packed_exp: lean with the exponent
// taken of bf16 pairs (ex2.approx.ftz.bf16x2: half the MUFU ops; the argument is rounded to bf16
// first, so P is coarser than classic's).
using SoftmaxPath = ResidentSoftmax;

__device__ __forceinline__ float exp2_approx(float x) {
  float y;
  asm("ex2.approx.ftz.f32 %0, %1;\n" : "=f"(y) : "f"(x));
  return y;
}

// 2^x of a bf16 pair: the A-fragment register of P as it is. One instruction on sm_90; before
// it (no bf16x2 exponent), two float32 ones of the same pair.
__device__ __forceinline__ uint32_t exp2_approx_bf16x2(uint32_t x) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  uint32_t y;
  asm("ex2.approx.ftz.bf16x2 %0, %1;\n" : "=r"(y) : "r"(x));
  return y;
#else
  const __nv_bfloat162 pair = *reinterpret_cast<const __nv_bfloat162*>(&x);
  return pack_bf16(exp2_approx(__low2float(pair)), exp2_approx(__high2float(pair)));
#endif
}

// How far (log2 units) a row's max may grow past its offset before the lean paths rescale.
constexpr float kLazyHeadroom = 8.0f;

// The raw scores of one staged 64-key tile against a warp's 16 query rows, on the tensor cores
// (the C fragments of eight 8-key tiles).
// ldmatrix x4: lanes 8m .. 8m + 7 address matrix m's rows, keys (j + m / 2) 8 + 0..7 at dims
// kk 16 + (m % 2) 8: the B fragments (b0, b1) of key tiles j and j + 1.
template <int DP>
__device__ __forceinline__ void score_key_tile(const uint32_t (&query)[DP / 16][4],
                                               const bf16* key_tile, int lane,
                                               float (&score)[kKeyTile / 8][4]) {
  constexpr int kStride = kTileStride<DP>;
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) score[j][e] = 0.0f;
  const int matrix = lane >> 3;
  const bf16* key_rows = key_tile + ((matrix >> 1) * 8 + (lane & 7)) * kStride + (matrix & 1) * 8;
#pragma unroll
  for (int kk = 0; kk < DP / 16; ++kk) {
#pragma unroll
    for (int j = 0; j < kKeyTile / 8; j += 2) {
      const unsigned address =
          static_cast<unsigned>(__cvta_generic_to_shared(key_rows + j * 8 * kStride + kk * 16));
      uint32_t b0, b1, b2, b3;
      asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
                   : "=r"(b0), "=r"(b1), "=r"(b2), "=r"(b3)
                   : "r"(address));
      mma_16816(score[j], query[kk], b0, b1);
      mma_16816(score[j + 1], query[kk], b2, b3);
    }
  }
}

// P = 2^(score scale_log2 + offset) of one tile, rounded to bf16 (the score accumulators of two
// adjacent 8-key tiles are exactly the A fragment of P), then row_sum += P ones (on the tensor
// cores, so the sum is that of the bf16 P that multiplies V) and acc += P V.
template <int DP, bool PACKED>
__device__ __forceinline__ void accumulate_key_tile(const float (&score)[kKeyTile / 8][4],
                                                    const float (&offset)[2], float scale_log2,
                                                    const bf16* value_tile, int lane,
                                                    float (&acc)[DP / 8][4],
                                                    float (&row_sum)[4]) {
  constexpr uint32_t kOnes = 0x3f803f80u;  // two bf16 1.0
#pragma unroll
  for (int ks = 0; ks < kKeyTile / 16; ++ks) {
    uint32_t p[4];
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const float* s = score[2 * ks + (i >> 1)] + 2 * (i & 1);
      const float o = offset[i & 1];
      if constexpr (PACKED)
        p[i] = exp2_approx_bf16x2(pack_bf16(fmaf(s[0], scale_log2, o), fmaf(s[1], scale_log2, o)));
      else
        p[i] = pack_bf16(exp2_approx(fmaf(s[0], scale_log2, o)),
                         exp2_approx(fmaf(s[1], scale_log2, o)));
    }
    mma_16816(row_sum, p, kOnes, kOnes);
    multiply_p_v<DP>(p, value_tile, ks, lane, acc);
  }
}

// Keys past `tokens` in a partial tile score -inf, so that P is 0 there.
__device__ __forceinline__ void mask_partial_tile(float (&score)[kKeyTile / 8][4], int tile0,
                                                  int tokens, int lane) {
  const int q = lane & 3;
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e)
      if (tile0 + j * 8 + 2 * q + (e & 1) >= tokens) score[j][e] = -INFINITY;
}

// One staged 64-key tile (keys tile0 ..) for one warp's 16 query rows on the lean paths. The
// running max is kept in raw score units (the scale is positive, so the max commutes with it);
// row_sum is the C fragment of P times ones, so row_sum[0] and [2] are rows g and g + 8 whole.
// PARTIAL: keys past `tokens` in this tile are masked.
template <int DP, bool PACKED, bool PARTIAL>
__device__ __forceinline__ void attend_key_tile_lean(const uint32_t (&query)[DP / 16][4],
                                                     const bf16* key_tile, const bf16* value_tile,
                                                     int tile0, int tokens, float scale_log2,
                                                     int lane, float (&acc)[DP / 8][4],
                                                     float (&row_sum)[4],
                                                     float (&running_max)[2]) {
  float score[kKeyTile / 8][4];
  score_key_tile<DP>(query, key_tile, lane, score);
  const int q = lane & 3;
  float tile_max[2] = {running_max[0], running_max[1]};
#pragma unroll
  for (int j = 0; j < kKeyTile / 8; ++j) {
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      if constexpr (PARTIAL) {
        const int key = tile0 + j * 8 + 2 * q + (e & 1);
        if (key >= tokens) score[j][e] = -INFINITY;
      }
      tile_max[e >> 1] = fmaxf(tile_max[e >> 1], score[j][e]);
    }
  }
  // Every tile holds a key below `tokens`, so the new max is finite (for finite scores) and the
  // first tile's rescale is 2^-inf = 0. The offset moves only when some row of the warp grew by
  // more than kLazyHeadroom (log2 units) past the max it was last rescaled to; otherwise P keeps
  // the old offset, so P <= 2^kLazyHeadroom (bf16 keeps its relative precision there, and the
  // sums stay far inside float32), and the tile skips the rescale of acc and row_sum.
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    tile_max[r] = fmaxf(tile_max[r], __shfl_xor_sync(0xffffffffu, tile_max[r], 1));
    tile_max[r] = fmaxf(tile_max[r], __shfl_xor_sync(0xffffffffu, tile_max[r], 2));
  }
  const bool grew = (tile_max[0] - running_max[0]) * scale_log2 > kLazyHeadroom ||
                    (tile_max[1] - running_max[1]) * scale_log2 > kLazyHeadroom;
  if (__any_sync(0xffffffffu, grew)) {
    float rescale[2];
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      rescale[r] = exp2_approx((running_max[r] - tile_max[r]) * scale_log2);
      running_max[r] = tile_max[r];
    }
#pragma unroll
    for (int n = 0; n < DP / 8; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[n][e] *= rescale[e >> 1];
#pragma unroll
    for (int e = 0; e < 4; ++e) row_sum[e] *= rescale[e >> 1];
  }
  const float offset[2] = {-running_max[0] * scale_log2, -running_max[1] * scale_log2};
  accumulate_key_tile<DP, PACKED>(score, offset, scale_log2, value_tile, lane, acc, row_sum);
}

// The bounded softmax path (ResidentSoftmax::bounded) takes P = 2^(s scale_log2 - b + headroom)
// with b = scale_log2 |q| max_j |k_j| for each query row: Cauchy-Schwarz puts every score of the
// row at most b, so no running max is needed and no tile waits on one. P is at most 2^headroom;
// the shipped compact models put the row max 9-25 log2 units under b in the median and at most 161
// (bench/HISTORY.md v26), where P still is a normal float32. A row group whose sums fall under
// kBoundedLeastSum (the bound too loose), or whose sums or accumulators are not finite, is run
// again on the lean path.
constexpr float kBoundedHeadroom = 96.0f;
constexpr float kBoundedLeastSum = 0x1p-80f;

// The largest |k| over the staged keys of a resident block (padding keys and dims are zero), once
// every tile has landed; every thread of the block gets it. Each warp's partial goes to
// warp_largest, past the tiles in dynamic shared memory (static shared memory would not leave the
// kernel the device's whole opt-in amount, which its launcher raises the limit to).
template <int DP, int WARPS>
__device__ __forceinline__ float largest_key_norm(const bf16* tiles, int tile_count,
                                                  float* warp_largest) {
  constexpr int kStride = kTileStride<DP>;
  constexpr int kTileElements = kKeyTile * kStride;
  float largest = 0.0f;
  for (int key = threadIdx.x; key < tile_count * kKeyTile; key += WARPS * 32) {
    const bf16* row = tiles + 2 * (key / kKeyTile) * kTileElements + (key % kKeyTile) * kStride;
    float squares = 0.0f;
#pragma unroll
    for (int d = 0; d < DP; d += 8) {
      const uint4 chunk = *reinterpret_cast<const uint4*>(row + d);
      for (const uint32_t pair : {chunk.x, chunk.y, chunk.z, chunk.w}) {
        const float low = low_bf16(pair), high = high_bf16(pair);
        squares = fmaf(low, low, fmaf(high, high, squares));
      }
    }
    largest = fmaxf(largest, squares);
  }
#pragma unroll
  for (int offset = 16; offset > 0; offset >>= 1)
    largest = fmaxf(largest, __shfl_xor_sync(0xffffffffu, largest, offset));
  if ((threadIdx.x & 31) == 0) warp_largest[threadIdx.x >> 5] = largest;
  __syncthreads();
  largest = warp_largest[0];
#pragma unroll
  for (int w = 1; w < WARPS; ++w) largest = fmaxf(largest, warp_largest[w]);
  return sqrtf(largest);
}

// The bounded path's offsets -b + headroom for rows g and g + 8 of a warp's row group, from its
// Q fragments (a quad holds a row's dims).
template <int DP>
__device__ __forceinline__ void bounded_offsets(const uint32_t (&query)[DP / 16][4],
                                                float key_norm, float scale_log2,
                                                float (&offset)[2]) {
  float squares[2] = {0.0f, 0.0f};
#pragma unroll
  for (int kk = 0; kk < DP / 16; ++kk)
#pragma unroll
    for (int i = 0; i < 4; ++i) {
      const float low = low_bf16(query[kk][i]), high = high_bf16(query[kk][i]);
      squares[i & 1] = fmaf(low, low, fmaf(high, high, squares[i & 1]));
    }
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    squares[r] += __shfl_xor_sync(0xffffffffu, squares[r], 1);
    squares[r] += __shfl_xor_sync(0xffffffffu, squares[r], 2);
    offset[r] = kBoundedHeadroom - sqrtf(squares[r]) * key_norm * scale_log2;
  }
}

// Whether a bounded pass is good for this lane's rows: sums at least kBoundedLeastSum and
// finite, accumulators finite (comparisons with NaN are false).
template <int DP>
__device__ __forceinline__ bool bounded_pass_holds(const float (&acc)[DP / 8][4],
                                                   const float (&row_sum)[4]) {
  bool holds = row_sum[0] >= kBoundedLeastSum && row_sum[0] <= FLT_MAX &&
               row_sum[2] >= kBoundedLeastSum && row_sum[2] <= FLT_MAX;
#pragma unroll
  for (int n = 0; n < DP / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) holds = holds && fabsf(acc[n][e]) <= FLT_MAX;
  return holds;
}

// One warp owns 16 query rows; the block's WARPS warps share each staged key tile, and the next
// tile streams in (cp.async, two stages) while this one is used. DP is the head width padded to
// a multiple of 16 (zeros in the padding leave Q K^T unchanged). Fragment layouts are those of
// mma.m16n8k16: lane = 4 g + q holds rows g and g + 8, columns 2q, 2q + 1 (+ 8). K and V tiles
// are row-major (key, dim); V's B fragments come transposed out of ldmatrix.
template <int DP, int WARPS>
__global__ void __launch_bounds__(WARPS * 32)
    attention_bf16_kernel(const bf16* __restrict__ qkv, bf16* __restrict__ out, int tokens,
                          int channels, int head_dim, float scale_log2, bool vector_loads) {
  constexpr int kStride = kTileStride<DP>;
  constexpr int kTileElements = kKeyTile * kStride;
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  bf16* tiles = reinterpret_cast<bf16*>(shared_bytes);  // [stage][K, V][kKeyTile][kStride]

  const int batch_index = blockIdx.z;
  const int head = blockIdx.y;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int q = lane & 3;
  const long row_stride = 3L * channels;
  const bf16* base = qkv + static_cast<long>(batch_index) * tokens * row_stride;
  const int query_offset = head * head_dim;
  const int key_offset = channels + head * head_dim;
  const int value_offset = 2 * channels + head * head_dim;
  const int row0 = (blockIdx.x * WARPS + warp) * 16;
  const int tile_count = (tokens + kKeyTile - 1) / kKeyTile;

  auto load_tile = [&](int stage, int tile0) {
    bf16* key_tile = tiles + (2 * stage) * kTileElements;
    bf16* value_tile = key_tile + kTileElements;
    if (vector_loads) {
      for (int idx = threadIdx.x; idx < kKeyTile * (DP / 8); idx += blockDim.x) {
        const int key = idx / (DP / 8);
        const int dim0 = (idx - key * (DP / 8)) * 8;
        const bool valid = tile0 + key < tokens && dim0 < head_dim;
        const bf16* row = base + (valid ? (tile0 + key) * row_stride : 0);
        cp_async_16(key_tile + key * kStride + dim0, row + (valid ? key_offset + dim0 : 0), valid);
        cp_async_16(value_tile + key * kStride + dim0, row + (valid ? value_offset + dim0 : 0),
                    valid);
      }
      asm volatile("cp.async.commit_group;\n" ::);
    } else {
      for (int idx = threadIdx.x; idx < kKeyTile * DP; idx += blockDim.x) {
        const int key = idx / DP;
        const int dim = idx - key * DP;
        bf16 k = __float2bfloat16_rn(0.0f), v = k;
        if (tile0 + key < tokens && dim < head_dim) {
          const bf16* row = base + (tile0 + key) * row_stride;
          k = row[key_offset + dim];
          v = row[value_offset + dim];
        }
        key_tile[key * kStride + dim] = k;
        value_tile[key * kStride + dim] = v;
      }
    }
  };
  load_tile(0, 0);

  uint32_t query[DP / 16][4];
  load_query_fragments<DP>(query, base, row0, tokens, row_stride, query_offset, head_dim, g, q);

  float acc[DP / 8][4];
#pragma unroll
  for (int n = 0; n < DP / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
  float running_max[2] = {-INFINITY, -INFINITY};
  float running_sum[2] = {0.0f, 0.0f};  // this lane's share; the quad adds up at the end

  for (int tile = 0; tile < tile_count; ++tile) {
    const int stage = tile & 1;
    const int tile0 = tile * kKeyTile;
    if (tile + 1 < tile_count) {
      load_tile(stage ^ 1, tile0 + kKeyTile);
      if (vector_loads) asm volatile("cp.async.wait_group 1;\n" ::);
    } else if (vector_loads) {
      asm volatile("cp.async.wait_group 0;\n" ::);
    }
    __syncthreads();  // this tile is in shared memory for every warp
    const bf16* key_tile = tiles + (2 * stage) * kTileElements;
    const bf16* value_tile = key_tile + kTileElements;
    attend_key_tile<DP>(query, key_tile, value_tile, tile0, tokens, scale_log2, lane, acc,
                        running_max, running_sum);
    __syncthreads();  // every warp is done with this stage before the next load overwrites it
  }

#pragma unroll
  for (int r = 0; r < 2; ++r) {
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 1);
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 2);
    running_sum[r] = 1.0f / running_sum[r];
  }
#pragma unroll
  for (int n = 0; n < DP / 8; ++n) {
#pragma unroll
    for (int e = 0; e < 4; ++e) {
      const int row = row0 + g + (e >> 1) * 8;
      const int dim = n * 8 + 2 * q + (e & 1);
      if (row < tokens && dim < head_dim) {
        out[(static_cast<long>(batch_index) * tokens + row) * channels + query_offset + dim] =
            __float2bfloat16_rn(acc[n][e] * running_sum[e >> 1]);
      }
    }
  }
}

// Large grids (many queries): one block per (query, head) keeps the whole sequence's K and V in
// shared memory, every tile requested at once (one cp.async group a tile), so each K and V row is
// read from device memory once per head rather than once per 64-row block. Warp w takes row
// groups w, w + WARPS, ... (16 query rows each) against all the staged tiles; only the first
// pass waits, tile by tile (on the bounded path, which needs the largest key norm first, every
// tile is waited for at once). Needs 16-byte loads and tile_count staged tiles in shared memory (the
// launcher checks).
template <int DP, int WARPS, SoftmaxPath PATH>
__global__ void __launch_bounds__(WARPS * 32, PATH == SoftmaxPath::bounded && DP == 32 ? 5 : 0)
    attention_bf16_resident_kernel(const bf16* __restrict__ qkv, bf16* __restrict__ out,
                                   int tokens, int channels, int head_dim, float scale_log2) {
  constexpr int kTileElements = kKeyTile * kTileStride<DP>;
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  bf16* tiles = reinterpret_cast<bf16*>(shared_bytes);  // [tile][K, V][kKeyTile][stride]

  const int head = blockIdx.x;
  const int batch_index = blockIdx.y;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int q = lane & 3;
  const long row_stride = 3L * channels;
  const bf16* base = qkv + static_cast<long>(batch_index) * tokens * row_stride;
  const int query_offset = head * head_dim;
  const int key_offset = channels + head * head_dim;
  const int value_offset = 2 * channels + head * head_dim;
  const int tile_count = (tokens + kKeyTile - 1) / kKeyTile;

  for (int tile = 0; tile < tile_count; ++tile) {
    bf16* key_tile = tiles + 2 * tile * kTileElements;
    stage_key_value_tile<DP>(key_tile, key_tile + kTileElements, base, tile * kKeyTile, tokens,
                             row_stride, key_offset, value_offset, head_dim, threadIdx.x,
                             WARPS * 32);
    cp_async_commit();  // one group a tile
  }
  // Each warp's first Q goes out beside the K and V copies, and every later one a row group
  // ahead, so that no row group starts by waiting on device memory.
  const int row_groups = (tokens + 15) / 16;
  uint32_t query[DP / 16][4];
  if (warp < row_groups)
    load_query_fragments<DP, true>(query, base, warp * 16, tokens, row_stride, query_offset,
                                   head_dim, g, q);
  // Where every warp has a row group, each warp's first one takes each tile as it lands (a
  // wait and a barrier a tile, the same count in every warp); otherwise all tiles at once.
  // (The bounded path needs every key's norm first.)
  constexpr bool kBounded = PATH == SoftmaxPath::bounded;
  const bool staggered = row_groups >= WARPS && !kBounded;
  if (!staggered) {
    cp_async_wait_pending(0);
    __syncthreads();
  }
  float key_norm = 0.0f;
  if constexpr (kBounded) {
    float* warp_largest = reinterpret_cast<float*>(tiles + 2 * tile_count * kTileElements);
    key_norm = largest_key_norm<DP, WARPS>(tiles, tile_count, warp_largest);
  }

  for (int group = warp; group < row_groups; group += WARPS) {
    const int row0 = group * 16;
    const bool first_pass = staggered && group == warp;
    const auto await_tile = [&](int tile) {
      if (first_pass) {
        cp_async_wait_pending(tile_count - 1 - tile);  // counts past 7 wait for more: never wrong
        __syncthreads();  // every thread's copies of this tile have landed
      }
    };
    uint32_t next_query[DP / 16][4] = {};
    if (group + WARPS < row_groups)
      load_query_fragments<DP, true>(next_query, base, row0 + 16 * WARPS, tokens, row_stride,
                                     query_offset, head_dim, g, q);
    float acc[DP / 8][4];
#pragma unroll
    for (int n = 0; n < DP / 8; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
    float running_max[2] = {-INFINITY, -INFINITY};
    float running_sum[2] = {0.0f, 0.0f};
    if constexpr (PATH == SoftmaxPath::classic) {
      for (int tile = 0; tile < tile_count; ++tile) {
        await_tile(tile);
        const bf16* key_tile = tiles + 2 * tile * kTileElements;
        attend_key_tile<DP>(query, key_tile, key_tile + kTileElements, tile * kKeyTile, tokens,
                            scale_log2, lane, acc, running_max, running_sum);
      }
#pragma unroll
      for (int r = 0; r < 2; ++r) {
        running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 1);
        running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 2);
        running_sum[r] = 1.0f / running_sum[r];
      }
    } else {
      constexpr bool kPacked = PATH == SoftmaxPath::lean_packed_exp;
      float row_sum[4] = {0.0f, 0.0f, 0.0f, 0.0f};
      const auto lean_pass = [&] {
        for (int tile = 0; tile < tile_count; ++tile) {
          await_tile(tile);
          const bf16* key_tile = tiles + 2 * tile * kTileElements;
          const int tile0 = tile * kKeyTile;
          if (tile0 + kKeyTile <= tokens)
            attend_key_tile_lean<DP, kPacked, false>(query, key_tile, key_tile + kTileElements,
                                                     tile0, tokens, scale_log2, lane, acc, row_sum,
                                                     running_max);
          else
            attend_key_tile_lean<DP, kPacked, true>(query, key_tile, key_tile + kTileElements,
                                                    tile0, tokens, scale_log2, lane, acc, row_sum,
                                                    running_max);
        }
      };
      if constexpr (kBounded) {
        float offset[2];
        bounded_offsets<DP>(query, key_norm, scale_log2, offset);
        // Every tile has landed (no stagger on this path).
        for (int tile = 0; tile < tile_count; ++tile) {
          const bf16* key_tile = tiles + 2 * tile * kTileElements;
          const int tile0 = tile * kKeyTile;
          float score[kKeyTile / 8][4];
          score_key_tile<DP>(query, key_tile, lane, score);
          if (tile0 + kKeyTile > tokens) mask_partial_tile(score, tile0, tokens, lane);
          accumulate_key_tile<DP, false>(score, offset, scale_log2, key_tile + kTileElements, lane,
                                         acc, row_sum);
        }
        if (!__all_sync(0xffffffffu, bounded_pass_holds<DP>(acc, row_sum))) {
          // The bound was too loose (or the sums overflowed) for some row: the lean path again.
#pragma unroll
          for (int n = 0; n < DP / 8; ++n)
#pragma unroll
            for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
#pragma unroll
          for (int e = 0; e < 4; ++e) row_sum[e] = 0.0f;
          lean_pass();
        }
      } else {
        lean_pass();
      }
      running_sum[0] = 1.0f / row_sum[0];
      running_sum[1] = 1.0f / row_sum[2];
    }
    bf16* out_rows = out + static_cast<long>(batch_index) * tokens * channels + query_offset;
#pragma unroll
    for (int n = 0; n < DP / 8; ++n) {
      const int dim = n * 8 + 2 * q;
      if (dim >= head_dim) continue;  // head_dim is a multiple of 8: a pair is in or out whole
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        const int row = row0 + g + 8 * half;
        if (row < tokens)
          *reinterpret_cast<__nv_bfloat162*>(out_rows + static_cast<long>(row) * channels + dim) =
              __floats2bfloat162_rn(acc[n][2 * half] * running_sum[half],
                                    acc[n][2 * half + 1] * running_sum[half]);
      }
    }
#pragma unroll
    for (int kk = 0; kk < DP / 16; ++kk)
#pragma unroll
      for (int i = 0; i < 4; ++i) query[kk][i] = next_query[kk][i];
  }
}

// The split kernel's merge area: each warp's 16 rows of weighted accumulators, [SPLIT][16][DP + 8]
// floats (conflict-free float2 fragment writes), over the tile slots once every warp is done with
// them; then, past both, each warp's 16 running maxima and 16 running sums.
template <int DP>
constexpr int kPartialStride = DP + 8;
template <int DP, int SPLIT>
constexpr std::size_t kSplitPartialBytes = sizeof(float) * SPLIT * 16 * kPartialStride<DP>;
template <int SPLIT>
constexpr std::size_t kSplitStatisticsBytes = sizeof(float) * SPLIT * 2 * 16;

// Where the statistics start: past the tile slots (`stages` for each warp with tiles, warps
// 0 .. min(SPLIT, tile_count) - 1) and past the accumulators that overlay them.
template <int DP, int SPLIT>
__host__ __device__ constexpr std::size_t split_statistics_offset(int tile_count, int stages) {
  const std::size_t slots =
      static_cast<std::size_t>(tile_count < SPLIT ? tile_count : SPLIT) * stages *
      kKeyValueTileBytes<DP>;
  return slots > kSplitPartialBytes<DP, SPLIT> ? slots : kSplitPartialBytes<DP, SPLIT>;
}

// Split-key variant for small grids (flash-decoding): the block's SPLIT warps all own the same 16
// query rows, and warp w walks only its own contiguous share of the key tiles (the first
// tile_count % SPLIT warps one tile more; warps past tile_count get none), so a row's serial
// chain is ceil(tile_count / SPLIT) tiles instead of tile_count. Each warp stages its own tiles
// in `stages` slots of its own (all of its tiles at once where they fit), issued before anything
// else. The warps' (max, sum, accumulator) partials are merged through shared memory in warp
// order, so repeated runs are bit-identical. Needs 16-byte loads (the launcher checks).
template <int DP, int SPLIT>
__global__ void __launch_bounds__(SPLIT * 32)
    attention_bf16_split_kernel(const bf16* __restrict__ qkv, bf16* __restrict__ out, int tokens,
                                int channels, int head_dim, float scale_log2, int stages) {
  constexpr int kTileElements = kKeyTile * kTileStride<DP>;
  extern __shared__ __align__(16) unsigned char shared_bytes[];

  const int batch_index = blockIdx.z;
  const int head = blockIdx.y;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const int g = lane >> 2;
  const int q = lane & 3;
  const long row_stride = 3L * channels;
  const bf16* base = qkv + static_cast<long>(batch_index) * tokens * row_stride;
  const int query_offset = head * head_dim;
  const int key_offset = channels + head * head_dim;
  const int value_offset = 2 * channels + head * head_dim;
  const int row0 = blockIdx.x * 16;
  const int tile_count = (tokens + kKeyTile - 1) / kKeyTile;
  const int tiles_each = tile_count / SPLIT;
  const int extra = tile_count - tiles_each * SPLIT;
  const int my_tiles = tiles_each + (warp < extra ? 1 : 0);
  const int first_tile = warp * tiles_each + min(warp, extra);
  // Only warps with tiles have slots: warps 0 .. min(SPLIT, tile_count) - 1.
  bf16* slots = reinterpret_cast<bf16*>(shared_bytes) + warp * stages * 2 * kTileElements;
  wait_for_previous_grid();  // qkv is the previous kernel's

  auto load_tile = [&](int slot, int tile) {
    bf16* key_tile = slots + 2 * slot * kTileElements;
    stage_key_value_tile<DP>(key_tile, key_tile + kTileElements, base, tile * kKeyTile, tokens,
                             row_stride, key_offset, value_offset, head_dim, lane, 32);
    cp_async_commit();
  };
  const int prefetched = min(my_tiles, stages);
  for (int i = 0; i < prefetched; ++i) load_tile(i, first_tile + i);

  uint32_t query[DP / 16][4];
  // 4-byte pairs: the launcher's alignment rule is the resident kernel's.
  load_query_fragments<DP, true>(query, base, row0, tokens, row_stride, query_offset, head_dim,
                                 g, q);

  float acc[DP / 8][4];
#pragma unroll
  for (int n = 0; n < DP / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
  float running_max[2] = {-INFINITY, -INFINITY};  // stays -inf in a warp without tiles
  float running_sum[2] = {0.0f, 0.0f};  // this lane's share; the quad adds up below

  for (int i = 0; i < my_tiles; ++i) {
    const int slot = i % stages;
    // Tiles i + 1 .. min(my_tiles, i + stages) - 1 may still be in flight.
    cp_async_wait_pending(min(my_tiles - 1 - i, stages - 1));
    __syncwarp();  // every lane's copies of tile i are visible to the whole warp
    const bf16* key_tile = slots + 2 * slot * kTileElements;
    attend_key_tile<DP>(query, key_tile, key_tile + kTileElements, (first_tile + i) * kKeyTile,
                        tokens, scale_log2, lane, acc, running_max, running_sum);
    if (i + stages < my_tiles) {
      __syncwarp();  // the whole warp is done with this slot before it is refilled
      load_tile(slot, first_tile + i + stages);
    }
  }

  // Statistics first (their own area), then every warp knows every share's max and sum.
  float* partial_acc = reinterpret_cast<float*>(shared_bytes);  // [SPLIT][16][DP + 8]
  float* partial_max = reinterpret_cast<float*>(
      shared_bytes + split_statistics_offset<DP, SPLIT>(tile_count, stages));  // [SPLIT][16]
  float* partial_sum = partial_max + SPLIT * 16;                               // [SPLIT][16]
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 1);
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 2);
  }
  if (q == 0) {
    partial_max[warp * 16 + g] = running_max[0];
    partial_max[warp * 16 + g + 8] = running_max[1];
    partial_sum[warp * 16 + g] = running_sum[0];
    partial_sum[warp * 16 + g + 8] = running_sum[1];
  }
  __syncthreads();  // and every warp is done with its tile slots: the accumulators overlay them

  // This share's weight in each of its two rows, exp2(max - row max) / row sum, with the row sum
  // added up in warp order. A warp without keys weighs 0 (exp2f(-inf - -inf) would be NaN).
  float weight[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    const int row = g + r * 8;
    float row_max = -INFINITY;
#pragma unroll
    for (int w = 0; w < SPLIT; ++w) row_max = fmaxf(row_max, partial_max[w * 16 + row]);
    float row_sum = 0.0f;
#pragma unroll
    for (int w = 0; w < SPLIT; ++w) {
      const float share_max = partial_max[w * 16 + row];
      if (share_max != -INFINITY) row_sum += exp2f(share_max - row_max) * partial_sum[w * 16 + row];
    }
    weight[r] = running_max[r] == -INFINITY
                    ? 0.0f
                    : exp2f(running_max[r] - row_max) * (1.0f / row_sum);
  }
  float* my_acc = partial_acc + warp * 16 * kPartialStride<DP>;
#pragma unroll
  for (int n = 0; n < DP / 8; ++n) {
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      *reinterpret_cast<float2*>(my_acc + (g + r * 8) * kPartialStride<DP> + n * 8 + 2 * q) =
          make_float2(acc[n][2 * r] * weight[r], acc[n][2 * r + 1] * weight[r]);
    }
  }
  __syncthreads();

  // Output = the weighted shares added in warp order; consecutive threads take consecutive dim
  // pairs of a row (head_dim is a multiple of 8 here), so the stores coalesce.
  const int pairs_per_row = head_dim / 2;
  for (int idx = threadIdx.x; idx < 16 * pairs_per_row; idx += SPLIT * 32) {
    const int r = idx / pairs_per_row;
    const int dim = 2 * (idx - r * pairs_per_row);
    const int row = row0 + r;
    if (row >= tokens) break;  // rows only grow with idx
    float2 value = make_float2(0.0f, 0.0f);
#pragma unroll
    for (int w = 0; w < SPLIT; ++w) {
      const float2 weighted = *reinterpret_cast<const float2*>(
          partial_acc + (w * 16 + r) * kPartialStride<DP> + dim);
      value.x += weighted.x;
      value.y += weighted.y;
    }
    *reinterpret_cast<__nv_bfloat162*>(
        out + (static_cast<long>(batch_index) * tokens + row) * channels + query_offset + dim) =
        __floats2bfloat162_rn(value.x, value.y);
  }
}

// Whether every K and V row segment of every head starts on 16 bytes (cp.async of 8 bf16).
bool vector_loads_fit(const bf16* qkv, int channels, int head_dim) {
  return channels % 8 == 0 && head_dim % 8 == 0 && reinterpret_cast<std::uintptr_t>(qkv) % 16 == 0;
}

template <int DP, int WARPS>
void launch_bf16_variant(const bf16* qkv, int batch, int tokens, int channels, int heads,
                         bf16* out, cudaStream_t stream) {
  const int head_dim = channels / heads;
  const size_t shared = sizeof(bf16) * 4 * kKeyTile * (DP + 8);  // 2 stages of K and V
  auto kernel = attention_bf16_kernel<DP, WARPS>;
  static const bool raised = [&] {
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(shared)));
    return true;
  }();
  (void)raised;
  const bool vector_loads = vector_loads_fit(qkv, channels, head_dim);
  const dim3 grid((tokens + 16 * WARPS - 1) / (16 * WARPS), heads, batch);
  kernel<<<grid, WARPS * 32, shared, stream>>>(qkv, out, tokens, channels, head_dim,
                                              kLog2e / std::sqrt(static_cast<float>(head_dim)),
                                              vector_loads);
  CUDA_CHECK(cudaGetLastError());
}

constexpr int kResidentWarps = 4;

// A resident block's dynamic shared memory: its staged tiles, then one float a warp (the bounded
// path's partial key norms).
template <int DP>
constexpr size_t resident_shared_bytes(int tile_count) {
  return static_cast<size_t>(tile_count) * kKeyValueTileBytes<DP> + kResidentWarps * sizeof(float);
}

// On by default: on an H200 it was faster at each batch timed (the compact models at 64, 512 and
// 4096 queries: 2-7%; bench/HISTORY.md "v9 and v10 measured"). RISKSTAR_CUDA_RESIDENT_ATTENTION=0
// turns it off (A/B runs without a rebuild).
bool& resident_attention_setting() {
  static bool enabled = [] {
    const char* value = std::getenv("RISKSTAR_CUDA_RESIDENT_ATTENTION");
    return value == nullptr || std::string(value) != "0";
  }();
  return enabled;
}

// bounded unless RISKSTAR_ATTENTION_SOFTMAX says classic, lean or packed (A/B runs without a
// rebuild): on an H100, bounded made the compact models' passes at 512 and 4096 queries 0.8-2.2%
// faster than lean in every row timed, on random and on the shipped trained weights (bench/
// HISTORY.md v26); lean was 1.4-5.9% faster than classic, and packed from 0.3% faster to 1.2%
// slower than lean (v14).
ResidentSoftmax& resident_softmax_setting() {
  static ResidentSoftmax path = [] {
    const char* value = std::getenv("RISKSTAR_ATTENTION_SOFTMAX");
    const std::string name = value == nullptr ? "" : value;
    if (name == "classic") return ResidentSoftmax::classic;
    if (name == "lean") return ResidentSoftmax::lean;
    if (name == "packed") return ResidentSoftmax::lean_packed_exp;
    return ResidentSoftmax::bounded;
  }();
  return path;
}

template <int DP, SoftmaxPath PATH>
auto resident_kernel_raised() {
  auto kernel = attention_bf16_resident_kernel<DP, kResidentWarps, PATH>;
  static const bool raised = [&] {
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin)));
    return true;
  }();
  (void)raised;
  return kernel;
}

// The resident kernel of width DP on a softmax path, its dynamic shared memory limit raised to the
// device's maximum once (before the occupancy query and the first launch).
template <int DP>
auto resident_kernel(ResidentSoftmax path) {
  switch (path) {
    case ResidentSoftmax::lean: return resident_kernel_raised<DP, SoftmaxPath::lean>();
    case ResidentSoftmax::lean_packed_exp:
      return resident_kernel_raised<DP, SoftmaxPath::lean_packed_exp>();
    case ResidentSoftmax::bounded: return resident_kernel_raised<DP, SoftmaxPath::bounded>();
    default: return resident_kernel_raised<DP, SoftmaxPath::classic>();
  }
}

template <int DP>
void launch_bf16_resident(const bf16* qkv, int batch, int tokens, int channels, int heads,
                          bf16* out, cudaStream_t stream, size_t shared) {
  auto kernel = resident_kernel<DP>(resident_softmax_setting());
  const int head_dim = channels / heads;
  kernel<<<dim3(heads, batch), kResidentWarps * 32, shared, stream>>>(
      qkv, out, tokens, channels, head_dim, kLog2e / std::sqrt(static_cast<float>(head_dim)));
  CUDA_CHECK(cudaGetLastError());
}

bool& split_attention_setting() {
  static bool enabled = [] {
    const char* value = std::getenv("RISKSTAR_CUDA_SPLIT_ATTENTION");
    return value == nullptr || std::string(value) != "0";
  }();
  return enabled;
}

// The device limits the launch rules need, read once.
struct DeviceLimits {
  int multiprocessors = 0;
  int shared_per_block = 0;  // the opt-in maximum of dynamic shared memory per block
};

const DeviceLimits& device_limits() {
  static const DeviceLimits limits = [] {
    DeviceLimits found;
    found.multiprocessors = current_device_attribute(cudaDevAttrMultiProcessorCount);
    found.shared_per_block = current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin);
    return found;
  }();
  return limits;
}

// Sequences of more key tiles than this are never resident (three blocks would need over 228 KB).
constexpr int kMaxResidentTiles = 16;

// Resident blocks a multiprocessor holds for a sequence of `tile_count` key tiles on the current
// softmax path, from the occupancy calculator (registers and the per-block reservation count too,
// which a bare shared-memory sum misses; the paths' register counts differ), asked once per width
// and path for every tile count rather than per launch.
template <int DP>
int resident_blocks_per_sm(int tile_count) {
  using Table = std::array<int, kMaxResidentTiles + 1>;
  const auto count = [](ResidentSoftmax path) {
    Table found{};
    auto kernel = resident_kernel<DP>(path);
    for (int tiles = 1; tiles <= kMaxResidentTiles; ++tiles) {
      const size_t shared = resident_shared_bytes<DP>(tiles);
      if (shared > static_cast<size_t>(device_limits().shared_per_block)) break;
      CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&found[tiles], kernel,
                                                               kResidentWarps * 32, shared));
    }
    return found;
  };
  static const std::array<Table, 4> tables = {
      count(ResidentSoftmax::classic), count(ResidentSoftmax::lean),
      count(ResidentSoftmax::lean_packed_exp), count(ResidentSoftmax::bounded)};
  const Table& table = tables[static_cast<int>(resident_softmax_setting())];
  return tile_count <= kMaxResidentTiles ? table[tile_count] : 0;
}

constexpr int kMaxSplitStages = 8;  // cp_async_wait_pending counts up to 7 groups exactly

// How the split kernel runs one shape: SPLIT warps per block, each with `stages` tile slots.
struct SplitPlan {
  int split = 0;  // 0: the split kernel does not fit or does not pay; use the shared-tile one
  int stages = 0;
  size_t shared = 0;
};

// Shared memory of a split block whose warps with tiles have `stages` slots each.
template <int DP, int SPLIT>
size_t split_shared_bytes(int tile_count, int stages) {
  return split_statistics_offset<DP, SPLIT>(tile_count, stages) + kSplitStatisticsBytes<SPLIT>;
}

// Resident SPLIT-warp blocks per multiprocessor for every stage count (index: stages), from the
// occupancy calculator, so registers and the per-block reservation count too. Raises each split
// kernel's dynamic shared memory limit to the device's maximum on the way.
template <int DP, int SPLIT>
const std::array<int, kMaxSplitStages + 1>& split_blocks_per_sm(int tile_count) {
  // Indexed by (busy warps, stages): busy = min(SPLIT, tile_count) takes values 1 .. SPLIT.
  static const auto table = [] {
    std::array<std::array<int, kMaxSplitStages + 1>, SPLIT + 1> found{};
    auto kernel = attention_bf16_split_kernel<DP, SPLIT>;
    const int limit = device_limits().shared_per_block;
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, limit));
    for (int busy = 1; busy <= SPLIT; ++busy) {
      for (int stages = 1; stages <= kMaxSplitStages; ++stages) {
        const size_t shared = split_shared_bytes<DP, SPLIT>(busy, stages);
        if (shared > static_cast<size_t>(limit)) break;
        CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&found[busy][stages], kernel,
                                                                 SPLIT * 32, shared));
      }
    }
    return found;
  }();
  return table[std::min(SPLIT, tile_count)];
}

// The most stages (up to one per tile of the warp) with which every block of the split grid is
// resident at once; split = 0 where even one stage leaves blocks waiting for a second wave.
template <int DP, int SPLIT>
SplitPlan plan_split(long blocks, int tile_count) {
  const int tiles_per_warp = (tile_count + SPLIT - 1) / SPLIT;
  const auto& resident = split_blocks_per_sm<DP, SPLIT>(tile_count);
  for (int stages = std::min(tiles_per_warp, kMaxSplitStages); stages >= 1; --stages) {
    if (blocks <= static_cast<long>(resident[stages]) * device_limits().multiprocessors)
      return {SPLIT, stages, split_shared_bytes<DP, SPLIT>(tile_count, stages)};
  }
  return {};
}

template <int DP, int SPLIT>
void launch_bf16_split(const bf16* qkv, int batch, int tokens, int channels, int heads,
                       bf16* out, cudaStream_t stream, const SplitPlan& plan) {
  const int head_dim = channels / heads;
  const dim3 grid((tokens + 15) / 16, heads, batch);
  launch_dependent(attention_bf16_split_kernel<DP, SPLIT>, grid, SPLIT * 32, plan.shared, stream,
                   qkv, out, tokens, channels, head_dim,
                   kLog2e / std::sqrt(static_cast<float>(head_dim)), plan.stages);
}

template <int DP>
void launch_bf16_width(const bf16* qkv, int batch, int tokens, int channels, int heads, bf16* out,
                       cudaStream_t stream) {
  const int sms = device_limits().multiprocessors;
  const bool vector_loads = vector_loads_fit(qkv, channels, channels / heads);
  const int tile_count = (tokens + kKeyTile - 1) / kKeyTile;
  // Blocks of the shared-tile kernel with four warps (64 rows each).
  const long big_blocks = static_cast<long>(tile_count) * heads * batch;
  // Small grids (a single query): split each row group's keys among warps where there are keys
  // to split and the split grid fits in one wave. SPLIT is the largest power of two up to 8 that
  // leaves fewer than half of its warps without a tile, then the next ones down until one fits.
  const bool aligned = vector_loads && reinterpret_cast<std::uintptr_t>(out) % 4 == 0;
  if (big_blocks < 2L * sms && aligned && tile_count >= 2 && split_attention_enabled()) {
    const long blocks = static_cast<long>((tokens + 15) / 16) * heads * batch;
    SplitPlan plan;
    if (tile_count > 4) plan = plan_split<DP, 8>(blocks, tile_count);
    if (plan.split == 0 && tile_count > 2) plan = plan_split<DP, 4>(blocks, tile_count);
    if (plan.split == 0) plan = plan_split<DP, 2>(blocks, tile_count);
    const int B = batch, T = tokens, C = channels, H = heads;
    switch (plan.split) {
      case 8: return launch_bf16_split<DP, 8>(qkv, B, T, C, H, out, stream, plan);
      case 4: return launch_bf16_split<DP, 4>(qkv, B, T, C, H, out, stream, plan);
      case 2: return launch_bf16_split<DP, 2>(qkv, B, T, C, H, out, stream, plan);
      default: break;
    }
  }
  // Large grids keep each head's whole K and V in shared memory where three such blocks fit a
  // multiprocessor (T = 256 at head widths up to 64); with fewer, too few warps would be
  // resident to hide the loads. The output pairs need 4-byte alignment, as in the split kernel.
  const size_t resident_shared = resident_shared_bytes<DP>(tile_count);
  if (big_blocks >= 2L * sms && aligned && resident_attention_enabled() &&
      resident_blocks_per_sm<DP>(tile_count) >= 3)
    return launch_bf16_resident<DP>(qkv, batch, tokens, channels, heads, out, stream,
                                    resident_shared);
  // Otherwise small grids fill more multiprocessors with one-warp blocks.
  if (big_blocks < 2L * sms)
    launch_bf16_variant<DP, 1>(qkv, batch, tokens, channels, heads, out, stream);
  else
    launch_bf16_variant<DP, 4>(qkv, batch, tokens, channels, heads, out, stream);
}

// ---- float32, CUDA cores -------------------------------------------------------------------

constexpr int kF32Warps = 8;
constexpr int kF32RowsPerWarp = 4;
constexpr int kF32KeyTile = 32;  // one key per lane

// Lane l scores key l of the tile against each of the warp's rows (keys padded by one float:
// conflict-free), then every lane accumulates output dims l, l + 32, ... (DPL of them).
template <int DPL>
__global__ void __launch_bounds__(kF32Warps * 32)
    attention_f32_kernel(const float* __restrict__ qkv, float* __restrict__ out, int tokens,
                         int channels, int head_dim, float scale_log2) {
  extern __shared__ float shared_floats[];
  constexpr int kRows = kF32Warps * kF32RowsPerWarp;
  float* query_rows = shared_floats;                           // (kRows, D), pre-scaled
  float* key_tile = query_rows + kRows * head_dim;             // (kF32KeyTile, D + 1)
  float* value_tile = key_tile + kF32KeyTile * (head_dim + 1); // (kF32KeyTile, D)

  const int batch_index = blockIdx.z;
  const int head = blockIdx.y;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;
  const long row_stride = 3L * channels;
  const float* base = qkv + static_cast<long>(batch_index) * tokens * row_stride;
  const int row_block = blockIdx.x * kRows;

  for (int idx = threadIdx.x; idx < kRows * head_dim; idx += blockDim.x) {
    const int r = idx / head_dim;
    const int d = idx - r * head_dim;
    const int row = row_block + r;
    query_rows[idx] = row < tokens ? base[row * row_stride + head * head_dim + d] * scale_log2 : 0.0f;
  }

  float acc[kF32RowsPerWarp][DPL];
  float running_max[kF32RowsPerWarp];
  float running_sum[kF32RowsPerWarp];  // this lane's keys only; the warp adds up at the end
#pragma unroll
  for (int r = 0; r < kF32RowsPerWarp; ++r) {
    running_max[r] = -INFINITY;
    running_sum[r] = 0.0f;
#pragma unroll
    for (int i = 0; i < DPL; ++i) acc[r][i] = 0.0f;
  }

  for (int tile0 = 0; tile0 < tokens; tile0 += kF32KeyTile) {
    __syncthreads();
    for (int idx = threadIdx.x; idx < kF32KeyTile * head_dim; idx += blockDim.x) {
      const int key = idx / head_dim;
      const int d = idx - key * head_dim;
      float k = 0.0f, v = 0.0f;
      if (tile0 + key < tokens) {
        const float* row = base + (tile0 + key) * row_stride + head * head_dim;
        k = row[channels + d];
        v = row[2 * channels + d];
      }
      key_tile[key * (head_dim + 1) + d] = k;
      value_tile[key * head_dim + d] = v;
    }
    __syncthreads();

    const int keys_here = min(kF32KeyTile, tokens - tile0);
    const bool valid = lane < keys_here;
    const float* my_key = key_tile + lane * (head_dim + 1);
#pragma unroll
    for (int r = 0; r < kF32RowsPerWarp; ++r) {
      const float* query = query_rows + (warp * kF32RowsPerWarp + r) * head_dim;
      float s0 = 0.0f, s1 = 0.0f;
      int d = 0;
      for (; d + 1 < head_dim; d += 2) {
        s0 = fmaf(query[d], my_key[d], s0);
        s1 = fmaf(query[d + 1], my_key[d + 1], s1);
      }
      if (d < head_dim) s0 = fmaf(query[d], my_key[d], s0);
      const float score = valid ? s0 + s1 : -INFINITY;
      const float new_max = fmaxf(running_max[r], warp_max(score));
      const float rescale = exp2f(running_max[r] - new_max);
      const float p = exp2f(score - new_max);
      running_max[r] = new_max;
      running_sum[r] = running_sum[r] * rescale + p;
#pragma unroll
      for (int i = 0; i < DPL; ++i) acc[r][i] *= rescale;
      for (int k = 0; k < keys_here; ++k) {
        const float pk = __shfl_sync(0xffffffffu, p, k);
        const float* value = value_tile + k * head_dim;
#pragma unroll
        for (int i = 0; i < DPL; ++i) {
          const int dim = lane + 32 * i;
          if (dim < head_dim) acc[r][i] = fmaf(pk, value[dim], acc[r][i]);
        }
      }
    }
  }

#pragma unroll
  for (int r = 0; r < kF32RowsPerWarp; ++r) {
    const float inverse = 1.0f / warp_sum(running_sum[r]);
    const int row = row_block + warp * kF32RowsPerWarp + r;
    if (row >= tokens) continue;
    float* target = out + (static_cast<long>(batch_index) * tokens + row) * channels + head * head_dim;
#pragma unroll
    for (int i = 0; i < DPL; ++i) {
      const int dim = lane + 32 * i;
      if (dim < head_dim) target[dim] = acc[r][i] * inverse;
    }
  }
}

template <int DPL>
void launch_f32_variant(const float* qkv, int batch, int tokens, int channels, int heads,
                        float* out, cudaStream_t stream) {
  const int head_dim = channels / heads;
  constexpr int kRows = kF32Warps * kF32RowsPerWarp;
  const size_t shared = sizeof(float) * (static_cast<size_t>(kRows) * head_dim +
                                         kF32KeyTile * (head_dim + 1) + kF32KeyTile * head_dim);
  auto kernel = attention_f32_kernel<DPL>;
  static const bool raised = [&] {
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(sizeof(float) * (kRows * 32 * DPL +
                                                                      kF32KeyTile * (32 * DPL + 1) +
                                                                      kF32KeyTile * 32 * DPL))));
    return true;
  }();
  (void)raised;
  const dim3 grid((tokens + kRows - 1) / kRows, heads, batch);
  kernel<<<grid, kF32Warps * 32, shared, stream>>>(
      qkv, out, tokens, channels, head_dim, kLog2e / std::sqrt(static_cast<float>(head_dim)));
  CUDA_CHECK(cudaGetLastError());
}

void check_shape(int channels, int heads) {
  if (heads <= 0 || channels % heads != 0 || channels / heads > 256)
    throw std::invalid_argument("attention: d_model " + std::to_string(channels) + " and " +
                                std::to_string(heads) +
                                " heads give a head width over 256 (or not whole); the CUDA "
                                "kernels support head widths up to 256: run with --device cpu");
}

}  // namespace

void set_split_attention(bool enabled) { split_attention_setting() = enabled; }
bool split_attention_enabled() { return split_attention_setting(); }
void set_resident_attention(bool enabled) { resident_attention_setting() = enabled; }
void set_resident_softmax(ResidentSoftmax path) { resident_softmax_setting() = path; }
ResidentSoftmax resident_softmax() { return resident_softmax_setting(); }
bool resident_attention_enabled() { return resident_attention_setting(); }

template <>
void launch_attention<float>(const float* qkv, int batch, int tokens, int channels, int heads,
                             float* out, cudaStream_t stream) {
  check_shape(channels, heads);
  const int per_lane = (channels / heads + 31) / 32;
  switch (per_lane) {
    case 1: return launch_f32_variant<1>(qkv, batch, tokens, channels, heads, out, stream);
    case 2: return launch_f32_variant<2>(qkv, batch, tokens, channels, heads, out, stream);
    case 3: return launch_f32_variant<3>(qkv, batch, tokens, channels, heads, out, stream);
    case 4: return launch_f32_variant<4>(qkv, batch, tokens, channels, heads, out, stream);
    case 5: return launch_f32_variant<5>(qkv, batch, tokens, channels, heads, out, stream);
    case 6: return launch_f32_variant<6>(qkv, batch, tokens, channels, heads, out, stream);
    default: return launch_f32_variant<8>(qkv, batch, tokens, channels, heads, out, stream);
  }
}

template <>
void launch_attention<bf16>(const bf16* qkv, int batch, int tokens, int channels, int heads,
                            bf16* out, cudaStream_t stream) {
  check_shape(channels, heads);
  const int head_dim = channels / heads;
  if (head_dim <= 32) return launch_bf16_width<32>(qkv, batch, tokens, channels, heads, out, stream);
  if (head_dim <= 64) return launch_bf16_width<64>(qkv, batch, tokens, channels, heads, out, stream);
  if (head_dim <= 128)
    return launch_bf16_width<128>(qkv, batch, tokens, channels, heads, out, stream);
  if (head_dim <= 144)
    return launch_bf16_width<144>(qkv, batch, tokens, channels, heads, out, stream);
  return launch_bf16_width<256>(qkv, batch, tokens, channels, heads, out, stream);
}

}  // namespace riskstar::cuda
