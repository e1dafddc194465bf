// The tiled fused kernel (see fused_tiled.cuh). Cluster rank b = 4 r + h: block (r, h) holds
// token rows [64 r, 64 r + 64) and head h; 8 warps, two warpgroups.
//
// Per layer, with the block's copy of its rows' residual stream x (64 x 128, float32):
//   LN1 (all 128 columns, alike in the row group's 4 blocks) -> a
//   QKV of head h (64 x 96, wgmma) -> Q local; K rows and V^T columns to the head's 4 blocks
//   cluster barrier 1
//   attention of the 64 rows for head h (mma.sync, keys split over the two warpgroups) -> a's
//   columns [32 h, 32 h + 32), and to the row group's 3 other blocks
//   cluster barrier 2
//   the whole projection (64 x 128) += x; LN2 -> a
//   fc1 columns [h F/4, (h + 1) F/4) + ReLU -> the hidden's columns, and to the row group
//   cluster barrier 3
//   fc2 columns [32 h, 32 h + 32) += x, and to the row group
//   cluster barrier 4
// A block writes into a peer only what that peer reads after the next barrier, and only into
// buffers the peer is done with before it reaches the barrier ahead of the write: `a` takes the
// attention output between barriers 1 and 2 (the peer read `a` for QKV before barrier 1), the
// hidden overlays K, V and Q (read by attention before barrier 2) between barriers 2 and 3, x's
// slices arrive between barriers 3 and 4 (each block touches only its own slice there), and K and
// V arrive after barrier 4 of the layer before (the hidden, read by fc2 before it, is done).
//
// Weights: each block streams its own matrices (fused_tiled_weight_stream, a quarter of the
// layer's) through a ring of bulk copies, one slot a matrix, refilled by thread 0 once both
// warpgroups have read a slot. Operands of the warpgroup MMAs are core matrices in shared memory
// (wgmma.cuh); the LayerNorms and epilogues write `a` and the hidden in that layout.
#include "kernels/cuda/fused_tiled.cuh"

#include <cooperative_groups.h>
#include <cuda_bf16.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <map>
#include <mutex>
#include <stdexcept>
#include <string>
#include <utility>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/wgmma.cuh"
#include "kernels/cuda/wgmma_ss.cuh"

namespace riskstar::cuda {
namespace {

namespace cg = cooperative_groups;
using bf16 = __nv_bfloat16;

constexpr int kTokens = 256;
constexpr int kChannels = 128;  // C
constexpr int kHeadDim = 32;    // D
constexpr int kHeads = kChannels / kHeadDim;  // column groups of the tile grid
constexpr int kRows = kFusedTiledRows;        // token rows a block
constexpr int kRowGroups = kTokens / kRows;
constexpr int kBlocks = kRowGroups * kHeads;  // the cluster
constexpr int kThreads = 256;                 // two warpgroups
constexpr int kXStride = kChannels + 4;       // floats a row of x: conflict-free float4 rows
constexpr int kVtStride = kTokens + 32;       // bf16 a row of V^T: rows 64 mod 128 bytes apart
constexpr int kQkvColumns = 3 * kHeadDim;     // a head's Q, K and V columns
constexpr int kMergeFloats = kHeadDim / 2 + 4;  // a lane's attention partials: 16 sums, max, sum
constexpr int kMaxRingSlots = 4;
constexpr int kMatricesPerLayer = 4;  // QKV (head h), proj (all), fc1 (slice h), fc2 (slice h)
static_assert(kBlocks == 16, "a cluster of 16");

__host__ __device__ constexpr int align128(int bytes) { return (bytes + 127) & ~127; }

// Elements of matrix `kind` (0 QKV, 1 proj, 2 fc1, 3 fc2) of one block in one head's stream, and
// their offsets within a layer.
__host__ __device__ constexpr int matrix_elements(int kind, int F) {
  return kind == 0 ? kQkvColumns * kChannels
                   : kind == 1 ? kChannels * kChannels : kind == 2 ? (F / kHeads) * kChannels
                                                                   : kHeadDim * F;
}
__host__ __device__ constexpr int matrix_offset(int kind, int F) {
  int offset = 0;
  for (int k = 0; k < kind; ++k) offset += matrix_elements(k, F);
  return offset;
}
__host__ __device__ constexpr int layer_elements(int F) { return matrix_offset(kMatricesPerLayer, F); }
__host__ __device__ constexpr int slot_bytes(int F) {
  int largest = 0;
  for (int k = 0; k < kMatricesPerLayer; ++k)
    largest = matrix_elements(k, F) > largest ? matrix_elements(k, F) : largest;
  return align128(2 * largest);
}

// Byte offsets of one block's shared memory. `region` is K (256 x 32), V^T (32 x 256), Q
// (64 x 32) and the attention merge during attention, and the FFN hidden (64 x F, core matrices)
// from fc1 to fc2.
struct Layout {
  int x, a, keys, values_t, q, merge, hidden, partial, pooled, params, params_stride, ring, slot,
      bars, total;
};

__host__ __device__ inline Layout tiled_layout(int F, int ring_slots) {
  Layout l{};
  int offset = 0;
  l.x = offset;
  offset += align128(kRows * kXStride * 4);
  l.a = offset;
  offset += kRows * kChannels * 2;
  const int region = offset;
  l.keys = region;
  l.values_t = l.keys + kTokens * kHeadDim * 2;
  l.q = l.values_t + kHeadDim * kVtStride * 2;
  l.merge = l.q + kRows * kHeadDim * 2;
  const int attention_end = l.merge + 4 * 32 * kMergeFloats * 4;
  l.hidden = region;
  const int hidden_end = region + kRows * F * 2;
  offset = align128(attention_end > hidden_end ? attention_end : hidden_end);
  l.partial = offset;  // 8 warps' column sums (8 x 32), then the block's 32
  offset += (8 * 32 + 32) * 4;
  l.pooled = offset;  // the query's mean (C)
  offset += kChannels * 4;
  l.params = align128(offset);
  l.params_stride = align128(fused_layer_params_bytes(kChannels, F));
  l.ring = l.params + 2 * l.params_stride;
  l.slot = slot_bytes(F);
  l.bars = l.ring + ring_slots * l.slot;
  l.total = l.bars + (ring_slots + 2) * 8;
  return l;
}

#if RISKSTAR_HAS_WGMMA
constexpr float kLog2e = 1.4426950408889634f;

// Element offset of (row, k) in a 64-row operand tile of core matrices.
__device__ constexpr int tile_offset(int row, int k) { return core_matrix_offset(row, k, kRows); }

__device__ __forceinline__ void mma_16816(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2,
                                          uint32_t a3, uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}

// This thread's stores into other blocks' shared memory, ordered before the tensor cores (async
// proxy) there read them, once the barrier that follows has been passed.
__device__ __forceinline__ void fence_proxy_async_all() {
  asm volatile("fence.proxy.async;\n" ::: "memory");
}

// The exchange: `count` 16-byte words at `local` (this block's shared memory) to the same offset
// in each block of `ranks` but this one, spread over the block's threads.
template <int Peers>
__device__ __forceinline__ void push_to_peers(cg::cluster_group& cluster, const void* local,
                                              int count, const int (&ranks)[Peers], int self) {
  const uint4* source = static_cast<const uint4*>(local);
  for (int i = threadIdx.x; i < count; i += kThreads) {
    const uint4 value = source[i];
#pragma unroll
    for (int p = 0; p < Peers; ++p) {
      if (ranks[p] == self) continue;
      uint4* target = cluster.map_shared_rank(const_cast<uint4*>(source), ranks[p]);
      target[i] = value;
    }
  }
}

// Same, for a strided set of rows: `rows` rows of `words` 16-byte words, `stride` bytes apart.
template <int Peers>
__device__ __forceinline__ void push_rows_to_peers(cg::cluster_group& cluster, const void* local,
                                                   int rows, int words, int stride,
                                                   const int (&ranks)[Peers], int self) {
  const unsigned char* base = static_cast<const unsigned char*>(local);
  for (int i = threadIdx.x; i < rows * words; i += kThreads) {
    const uint4* source = reinterpret_cast<const uint4*>(base + (i / words) * stride) + i % words;
    const uint4 value = *source;
#pragma unroll
    for (int p = 0; p < Peers; ++p) {
      if (ranks[p] == self) continue;
      uint4* target = cluster.map_shared_rank(const_cast<uint4*>(source), ranks[p]);
      *target = value;
    }
  }
}

// The weight ring: matrix i of the block's stream in slot i % slots, its mbarrier completing one
// phase per fill. All threads walk the matrices in order, so `consumed` agrees across the block.
struct TiledRing {
  const bf16* stream;
  unsigned char* slots;
  uint64_t* full;
  int slot_count, slot_bytes, F, matrices, consumed;

  __device__ void issue(int matrix) const {
    const int layer = matrix / kMatricesPerLayer, kind = matrix % kMatricesPerLayer;
    const bf16* source =
        stream + static_cast<long>(layer) * layer_elements(F) + matrix_offset(kind, F);
    const int slot = matrix % slot_count;
    bulk_copy_counted(slots + static_cast<long>(slot) * slot_bytes, source,
                      static_cast<uint32_t>(2 * matrix_elements(kind, F)), full + slot);
  }
  __device__ void start() const {
    for (int i = 0; i < slot_count && i < matrices; ++i) issue(i);
  }
  __device__ const bf16* acquire() const {
    const int slot = consumed % slot_count;
    mbarrier_wait_parity(full + slot, static_cast<uint32_t>(consumed / slot_count) & 1u);
    return reinterpret_cast<const bf16*>(slots + static_cast<long>(slot) * slot_bytes);
  }
  // Both warpgroups' MMAs on the slot have completed (wgmma_wait): it loads matrix consumed + slots.
  __device__ void release() {
    __syncthreads();
    if (threadIdx.x == 0 && consumed + slot_count < matrices) issue(consumed + slot_count);
    ++consumed;
  }
};

struct LayerParams {
  const float *ln1_weight, *ln1_bias, *ln2_weight, *ln2_bias, *proj_bias, *fc2_bias;
  const bf16 *qkv_bias, *fc1_bias;
};

// Layer l's small parameters (append_fused_layer_params) in buffer l % 2, as in fused_compact.cu.
struct ParamStage {
  const unsigned char* stream;
  unsigned char* buffers;
  uint64_t* bars;
  int bytes, stride, layers;

  __device__ void issue(int layer) const {
    if (layer >= layers) return;
    bulk_copy_counted(buffers + (layer & 1) * stride, stream + static_cast<long>(layer) * bytes,
                      bytes, bars + (layer & 1));
  }
  __device__ LayerParams wait(int layer) const {
    mbarrier_wait_parity(bars + (layer & 1), static_cast<uint32_t>(layer >> 1) & 1u);
    const float* f = reinterpret_cast<const float*>(buffers + (layer & 1) * stride);
    constexpr int C = kChannels;
    const bf16* h = reinterpret_cast<const bf16*>(f + 6 * C);
    return {f, f + C, f + 2 * C, f + 3 * C, f + 4 * C, f + 5 * C, h, h + 3 * C};
  }
};

// d (64 x NW) = A (64 x K, core matrices) B[n0, n0 + NW)^T, B the (rows x K) core-matrix matrix
// in the slot; this warpgroup's share of a matmul, complete on return.
template <int NW>
__device__ __forceinline__ void warpgroup_gemm(float (&d)[NW / 8][4], const bf16* a, int K,
                                               const bf16* b, int b_rows, int n0, int chains) {
  const auto step = [&](float (&acc)[NW / 8][4], int ks) {
    const uint64_t a_desc = wgmma_descriptor(a + ks * 2 * (kRows / 8) * 64, kRows * 16, 128);
    const uint64_t b_desc =
        wgmma_descriptor(b + ks * 2 * (b_rows / 8) * 64 + (n0 / 8) * 64, b_rows * 16, 128);
    wgmma_m64k16_ss<NW>(acc, a_desc, b_desc, ks > 1 || (chains == 1 && ks > 0));
  };
  // With two accumulator chains (even and odd k steps) consecutive MMAs do not wait on each
  // other's sums; e is added at the end.
  float e[NW / 8][4];
#pragma unroll
  for (int j = 0; j < NW / 8; ++j)
#pragma unroll
    for (int i = 0; i < 4; ++i) e[j][i] = 0.0f;
  wgmma_fence();
  if (chains == 2) {
    for (int ks = 0; ks < K / 16; ks += 2) {
      step(d, ks);
      step(e, ks + 1);
    }
    wgmma_commit();
    wgmma_wait<0>();
    wgmma_pin(d);
    wgmma_pin(e);
#pragma unroll
    for (int j = 0; j < NW / 8; ++j)
#pragma unroll
      for (int i = 0; i < 4; ++i) d[j][i] += e[j][i];
    return;
  }
  for (int ks = 0; ks < K / 16; ++ks) step(d, ks);
  wgmma_commit();
  wgmma_wait<0>();
  wgmma_pin(d);
}

// epilogue(row, col, v, v + 1) over a warpgroup's accumulators (col relative to n0 = 0).
template <int NW, typename Epilogue>
__device__ __forceinline__ void for_each_pair(const float (&d)[NW / 8][4], Epilogue epilogue) {
  const int lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  const int row0 = 16 * ((threadIdx.x >> 5) & 3) + g;
#pragma unroll
  for (int j = 0; j < NW / 8; ++j) {
    epilogue(row0, 8 * j + 2 * q, d[j][0], d[j][1]);
    epilogue(row0 + 8, 8 * j + 2 * q, d[j][2], d[j][3]);
  }
}

// LayerNorm of the block's 64 rows of x over all 128 columns: each warp takes 8 rows at a time,
// lane (row i % 8, part i / 8) 32 columns of a row. The result goes to x (write_x) and/or to `a`
// (core matrices, bf16; nullptr: not written). Every block of a row group computes the same bits.
__device__ __forceinline__ void layernorm_tile(float* x, const float* __restrict__ weight,
                                               const float* __restrict__ bias, float eps,
                                               bool write_x, bf16* a) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  const int rr = lane & 7, part = lane >> 3;
  const int row = warp * 8 + rr;
  float* xr = x + row * kXStride + part * 32;
  float v[32];
#pragma unroll
  for (int i = 0; i < 8; ++i) {
    const float4 f = *reinterpret_cast<const float4*>(xr + 4 * i);
    v[4 * i] = f.x, v[4 * i + 1] = f.y, v[4 * i + 2] = f.z, v[4 * i + 3] = f.w;
  }
  float sum = 0.0f;
#pragma unroll
  for (int i = 0; i < 32; ++i) sum += v[i];
  sum += __shfl_xor_sync(0xffffffffu, sum, 8);
  sum += __shfl_xor_sync(0xffffffffu, sum, 16);
  const float mean = sum / kChannels;
  float squares = 0.0f;
#pragma unroll
  for (int i = 0; i < 32; ++i) squares += (v[i] - mean) * (v[i] - mean);
  squares += __shfl_xor_sync(0xffffffffu, squares, 8);
  squares += __shfl_xor_sync(0xffffffffu, squares, 16);
  const float inverse_std = rsqrtf(squares / kChannels + eps);
#pragma unroll
  for (int i = 0; i < 32; ++i) {
    const int c = part * 32 + i;
    v[i] = (v[i] - mean) * inverse_std * weight[c] + bias[c];
  }
  if (write_x) {
#pragma unroll
    for (int i = 0; i < 8; ++i)
      *reinterpret_cast<float4*>(xr + 4 * i) =
          make_float4(v[4 * i], v[4 * i + 1], v[4 * i + 2], v[4 * i + 3]);
  }
  if (a != nullptr) {
#pragma unroll
    for (int group = 0; group < 4; ++group)
      *reinterpret_cast<uint4*>(a + tile_offset(row, part * 32 + group * 8)) =
          make_uint4(pack_bf16(v[8 * group], v[8 * group + 1]),
                     pack_bf16(v[8 * group + 2], v[8 * group + 3]),
                     pack_bf16(v[8 * group + 4], v[8 * group + 5]),
                     pack_bf16(v[8 * group + 6], v[8 * group + 7]));
  }
}

// x (bf16) -> a, for the post-norm blocks' QKV operand.
__device__ __forceinline__ void copy_x_to_tile(const float* x, bf16* a) {
  for (int i = threadIdx.x; i < kRows * (kChannels / 8); i += kThreads) {
    const int row = i / (kChannels / 8), k = (i % (kChannels / 8)) * 8;
    const float* xr = x + row * kXStride + k;
    *reinterpret_cast<uint4*>(a + tile_offset(row, k)) =
        make_uint4(pack_bf16(xr[0], xr[1]), pack_bf16(xr[2], xr[3]), pack_bf16(xr[4], xr[5]),
                   pack_bf16(xr[6], xr[7]));
  }
}

// Attention of the block's 64 rows for its head: warp w takes rows 16 (w % 4) and keys
// [128 (w / 4), + 128), 32 at a time (the key order of fused_compact.cu's S tiles: column n of a
// tile holds key 8 (n / 2) + 2 j + n % 2, so a lane's P keys are consecutive and V^T loads are 16
// bytes); the second warpgroup's partial softmax merges into the first's, which writes the head's
// columns of `out` (core matrices).
__device__ __forceinline__ void attention_tile(const bf16* q_rows, const bf16* keys,
                                               const bf16* values_t, float* merge, bf16* out,
                                               int head) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  const int rt = warp & 3, half = warp >> 2;
  const float scale_log2 = kLog2e * rsqrtf(static_cast<float>(kHeadDim));
  uint32_t qa[2][4];
  {
    const bf16* p = q_rows + (16 * rt + g) * kHeadDim + 8 * q;
    const uint4 lo = *reinterpret_cast<const uint4*>(p);
    const uint4 hi = *reinterpret_cast<const uint4*>(p + 8 * kHeadDim);
    qa[0][0] = lo.x; qa[0][1] = hi.x; qa[0][2] = lo.y; qa[0][3] = hi.y;
    qa[1][0] = lo.z; qa[1][1] = hi.z; qa[1][2] = lo.w; qa[1][3] = hi.w;
  }
  float acc[kHeadDim / 8][4];
#pragma unroll
  for (int n = 0; n < kHeadDim / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
  float running_max[2] = {-INFINITY, -INFINITY}, running_sum[2] = {0.0f, 0.0f};
  const int key0 = half * (kTokens / 2);
#pragma unroll
  for (int blk = 0; blk < kTokens / 2 / 32; ++blk) {
    const int block0 = key0 + blk * 32;
    float s[4][4];
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int key = block0 + 8 * (g >> 1) + 2 * j + (g & 1);
      const uint4 k = *reinterpret_cast<const uint4*>(keys + key * kHeadDim + 8 * q);
#pragma unroll
      for (int e = 0; e < 4; ++e) s[j][e] = 0.0f;
      mma_16816(s[j], qa[0][0], qa[0][1], qa[0][2], qa[0][3], k.x, k.y);
      mma_16816(s[j], qa[1][0], qa[1][1], qa[1][2], qa[1][3], k.z, k.w);
    }
    float tile_max[2] = {running_max[0], running_max[1]};
#pragma unroll
    for (int j = 0; j < 4; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        s[j][e] *= scale_log2;
        tile_max[e >> 1] = fmaxf(tile_max[e >> 1], s[j][e]);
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
    for (int j = 0; j < 4; ++j)
#pragma unroll
      for (int e = 0; e < 4; ++e) {
        s[j][e] = exp2f(s[j][e] - running_max[e >> 1]);
        running_sum[e >> 1] += s[j][e];
      }
#pragma unroll
    for (int n = 0; n < kHeadDim / 8; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[n][e] *= rescale[e >> 1];
#pragma unroll
    for (int ks = 0; ks < 2; ++ks) {
      const uint32_t p0 = pack_bf16(s[2 * ks][0], s[2 * ks][1]);
      const uint32_t p1 = pack_bf16(s[2 * ks][2], s[2 * ks][3]);
      const uint32_t p2 = pack_bf16(s[2 * ks + 1][0], s[2 * ks + 1][1]);
      const uint32_t p3 = pack_bf16(s[2 * ks + 1][2], s[2 * ks + 1][3]);
#pragma unroll
      for (int n = 0; n < kHeadDim / 8; ++n) {
        const uint4 v =
            *reinterpret_cast<const uint4*>(values_t + (n * 8 + g) * kVtStride + block0 + 8 * q);
        mma_16816(acc[n], p0, p1, p2, p3, ks == 0 ? v.x : v.z, ks == 0 ? v.y : v.w);
      }
    }
  }
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 1);
    running_sum[r] += __shfl_xor_sync(0xffffffffu, running_sum[r], 2);
  }
  float* slot = merge + ((rt * 32) + lane) * kMergeFloats;
  if (half == 1) {
#pragma unroll
    for (int n = 0; n < kHeadDim / 8; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) slot[n * 4 + e] = acc[n][e];
    slot[kHeadDim / 2 + 0] = running_max[0];
    slot[kHeadDim / 2 + 1] = running_max[1];
    slot[kHeadDim / 2 + 2] = running_sum[0];
    slot[kHeadDim / 2 + 3] = running_sum[1];
  }
  __syncthreads();
  if (half == 1) return;
  float mine_factor[2], their_factor[2];
#pragma unroll
  for (int r = 0; r < 2; ++r) {
    const float other_max = slot[kHeadDim / 2 + r];
    const float joint = fmaxf(running_max[r], other_max);
    mine_factor[r] = exp2f(running_max[r] - joint);
    their_factor[r] = exp2f(other_max - joint);
    running_sum[r] = running_sum[r] * mine_factor[r] + slot[kHeadDim / 2 + 2 + r] * their_factor[r];
  }
  const float inverse[2] = {1.0f / running_sum[0], 1.0f / running_sum[1]};
#pragma unroll
  for (int n = 0; n < kHeadDim / 8; ++n)
#pragma unroll
    for (int h2 = 0; h2 < 2; ++h2) {
      const float v0 = (acc[n][2 * h2] * mine_factor[h2] + slot[n * 4 + 2 * h2] * their_factor[h2]) *
                       inverse[h2];
      const float v1 =
          (acc[n][2 * h2 + 1] * mine_factor[h2] + slot[n * 4 + 2 * h2 + 1] * their_factor[h2]) *
          inverse[h2];
      const int row = 16 * rt + g + 8 * h2, col = head * kHeadDim + n * 8 + 2 * q;
      *reinterpret_cast<uint32_t*>(out + tile_offset(row, col)) = pack_bf16(v0, v1);
    }
}

#endif  // RISKSTAR_HAS_WGMMA

// kStamped: the profile variant (fused_tiled_phase_names), thread 0 of every block writing its
// clock at each phase's end.
template <int F, bool kStamped>
__global__ void __launch_bounds__(kThreads, 1)
    fused_tiled_kernel(const __grid_constant__ FusedModel model, const float* __restrict__ risk,
                       const int* __restrict__ start, const int* __restrict__ goal,
                       float* __restrict__ out) {
#if RISKSTAR_HAS_WGMMA
  constexpr int C = kChannels;
  constexpr int FH = F / kHeads;  // fc1 columns a block
  const Layout layout = tiled_layout(F, model.ring_slots);
  extern __shared__ __align__(128) unsigned char shared[];
  float* x = reinterpret_cast<float*>(shared + layout.x);
  bf16* a = reinterpret_cast<bf16*>(shared + layout.a);
  bf16* keys = reinterpret_cast<bf16*>(shared + layout.keys);
  bf16* values_t = reinterpret_cast<bf16*>(shared + layout.values_t);
  bf16* q_rows = reinterpret_cast<bf16*>(shared + layout.q);
  float* merge = reinterpret_cast<float*>(shared + layout.merge);
  bf16* hidden = reinterpret_cast<bf16*>(shared + layout.hidden);
  float* partial = reinterpret_cast<float*>(shared + layout.partial);
  float* pooled = reinterpret_cast<float*>(shared + layout.pooled);

  cg::cluster_group cluster = cg::this_cluster();
  const int rank = static_cast<int>(cluster.block_rank());
  const int r = rank / kHeads, h = rank % kHeads;
  const int query = blockIdx.x / kBlocks;
  const int row0 = r * kRows;
  const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
  const int group = warp >> 2;  // warpgroup
  const int head_ranks[kRowGroups] = {h, kHeads + h, 2 * kHeads + h, 3 * kHeads + h};
  const int row_ranks[kHeads] = {r * kHeads, r * kHeads + 1, r * kHeads + 2, r * kHeads + 3};

  long long* stamps = nullptr;
  int stamp_index = 0;
  const auto stamp = [&] {
    if constexpr (kStamped) {
      if (tid == 0) stamps[stamp_index] = clock64();
      ++stamp_index;
    }
  };
  if constexpr (kStamped) {
    stamps = model.phase_clock + static_cast<long>(blockIdx.x) * fused_tiled_stamp_values(model.layers);
    if (tid == 0) stamps[fused_tiled_stamp_values(model.layers) - 2] = global_timer_ns();
    stamp();
  }
  // Every block of the cluster has started before any writes into another's shared memory (the
  // wait comes before the first exchange).
  cluster_arrive_release();

  uint64_t* bars = reinterpret_cast<uint64_t*>(shared + layout.bars);
  TiledRing ring{model.weight_stream + static_cast<long>(h) * model.layers * layer_elements(F),
                 shared + layout.ring, bars, model.ring_slots, layout.slot, F,
                 model.layers * kMatricesPerLayer, 0};
  const ParamStage params{model.layer_params, shared + layout.params, bars + model.ring_slots,
                          fused_layer_params_bytes(C, F), layout.params_stride, model.layers};

  // Input stage: all 128 columns of the block's rows (the row group's 4 blocks alike). Thread t
  // takes channel t % C of rows t / C, t / C + 2, ...; the sum in the Eigen model's order.
  constexpr int kRowsPerPass = kThreads / C, kRowsPerThread = kRows / kRowsPerPass;
  {
    const int c = tid % C, rr0 = tid / C;
    const int s = start[query], gl = goal[query];
    float value[kRowsPerThread], position[kRowsPerThread];
#pragma unroll
    for (int k = 0; k < kRowsPerThread; ++k) {
      const int row = rr0 + k * kRowsPerPass;
      value[k] = risk[query * kTokens + row0 + row];
      position[k] = model.position_embedding[(row0 + row) * C + c];
    }
    const float w_value = model.input_weight[2 * c], w_blocked = model.input_weight[2 * c + 1];
    const float bias = model.input_bias[c], start_term = model.start_embedding[s * C + c],
                goal_term = model.goal_embedding[gl * C + c];
    if (tid == 0) {
      for (int i = 0; i < model.ring_slots + 2; ++i) mbarrier_init_count<1>(bars + i);
      asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
      ring.start();
      params.issue(0);
      params.issue(1);
    }
#pragma unroll
    for (int k = 0; k < kRowsPerThread; ++k) {
      const float blocked = value[k] >= 1.0f ? 1.0f : 0.0f;
      x[(rr0 + k * kRowsPerPass) * kXStride + c] = w_value * value[k] + w_blocked * blocked + bias +
                                                   start_term + goal_term + position[k];
    }
  }
  __syncthreads();
  LayerParams w{};
  if (model.layers > 0) w = params.wait(0);
  if (model.pre_norm) {
    if (model.layers > 0)
      layernorm_tile(x, w.ln1_weight, w.ln1_bias, model.eps, false, a);
    else
      layernorm_tile(x, model.final_norm_weight, model.final_norm_bias, model.eps, true, nullptr);
  } else if (model.layers > 0) {
    copy_x_to_tile(x, a);
  }
  fence_proxy_async();
  __syncthreads();
  cluster_wait_acquire();
  stamp();  // input stage, first LayerNorm

  for (int l = 0; l < model.layers; ++l) {
    // QKV of head h: warpgroup g takes columns [48 g, 48 g + 48) of Q | K | V.
    {
      const bf16* weights = ring.acquire();
      stamp();  // QKV's weights
      float d[6][4];
      warpgroup_gemm<48>(d, a, C, weights, kQkvColumns, 48 * group, model.tiled_chains);
      stamp();  // QKV's products (thread 0's warpgroup)
      ring.release();
      for_each_pair<48>(d, [&](int row, int col0, float v0, float v1) {
        const int col = 48 * group + col0, kind = col / kHeadDim, cc = col % kHeadDim;
        const bf16* bias = w.qkv_bias + kind * C + h * kHeadDim + cc;
        v0 += __bfloat162float(bias[0]);
        v1 += __bfloat162float(bias[1]);
        if (kind == 0) {
          *reinterpret_cast<uint32_t*>(q_rows + row * kHeadDim + cc) = pack_bf16(v0, v1);
        } else if (kind == 1) {
          *reinterpret_cast<uint32_t*>(keys + (row0 + row) * kHeadDim + cc) = pack_bf16(v0, v1);
        } else {
          values_t[cc * kVtStride + row0 + row] = __float2bfloat16_rn(v0);
          values_t[(cc + 1) * kVtStride + row0 + row] = __float2bfloat16_rn(v1);
        }
      });
    }
    __syncthreads();
    stamp();  // QKV's epilogue
    // This block's K rows and V^T columns to the head's other row groups.
    push_to_peers(cluster, keys + row0 * kHeadDim, kRows * kHeadDim / 8, head_ranks, rank);
    push_rows_to_peers(cluster, values_t + row0, kHeadDim, kRows / 8, kVtStride * 2, head_ranks,
                       rank);
    stamp();  // the K/V exchange (thread 0's share)
    cluster.sync();
    stamp();  // cluster barrier 1
    attention_tile(q_rows, keys, values_t, merge, a, h);
    __syncthreads();
    stamp();  // attention
    // The head's attention columns (core matrices: k groups 4 h .. 4 h + 3, contiguous).
    push_to_peers(cluster, a + h * (kHeadDim / 8) * (kRows / 8) * 64, kRows * kHeadDim / 8,
                  row_ranks, rank);
    fence_proxy_async_all();
    stamp();  // the attention output's exchange
    cluster.sync();
    fence_proxy_async();
    stamp();  // cluster barrier 2
    // x += attention W_proj^T + b, all 128 columns: warpgroup g takes [64 g, 64 g + 64).
    {
      const bf16* weights = ring.acquire();
      stamp();  // proj's weights
      float d[8][4];
      warpgroup_gemm<64>(d, a, C, weights, C, 64 * group, model.tiled_chains);
      stamp();  // proj's products
      ring.release();
      for_each_pair<64>(d, [&](int row, int col0, float v0, float v1) {
        const int col = 64 * group + col0;
        float2* p = reinterpret_cast<float2*>(x + row * kXStride + col);
        float2 old = *p;
        old.x += v0 + w.proj_bias[col];
        old.y += v1 + w.proj_bias[col + 1];
        *p = old;
      });
    }
    __syncthreads();
    stamp();  // proj's epilogue
    if (model.pre_norm)
      layernorm_tile(x, w.ln2_weight, w.ln2_bias, model.eps, false, a);
    else
      layernorm_tile(x, w.ln1_weight, w.ln1_bias, model.eps, true, a);
    fence_proxy_async();
    __syncthreads();
    stamp();  // LayerNorm 2
    // hidden columns [h FH, (h + 1) FH) = relu(a W_fc1^T + b): warpgroup g takes FH / 2 of them.
    {
      const bf16* weights = ring.acquire();
      stamp();  // fc1's weights
      float d[FH / 16][4];
      warpgroup_gemm<FH / 2>(d, a, C, weights, FH, (FH / 2) * group, model.tiled_chains);
      stamp();  // fc1's products
      ring.release();
      for_each_pair<FH / 2>(d, [&](int row, int col0, float v0, float v1) {
        const int col = h * FH + (FH / 2) * group + col0;
        *reinterpret_cast<uint32_t*>(hidden + tile_offset(row, col)) =
            pack_bf16(fmaxf(v0 + __bfloat162float(w.fc1_bias[col]), 0.0f),
                      fmaxf(v1 + __bfloat162float(w.fc1_bias[col + 1]), 0.0f));
      });
    }
    __syncthreads();
    stamp();  // fc1's epilogue
    push_to_peers(cluster, hidden + h * (FH / 8) * (kRows / 8) * 64, kRows * FH / 8, row_ranks,
                  rank);
    fence_proxy_async_all();
    stamp();  // the hidden's exchange
    cluster.sync();
    fence_proxy_async();
    stamp();  // cluster barrier 3
    // x[:, 32 h + ...] += hidden W_fc2^T + b: warpgroup g takes 16 of the 32 columns.
    {
      const bf16* weights = ring.acquire();
      stamp();  // fc2's weights
      float d[2][4];
      warpgroup_gemm<16>(d, hidden, F, weights, kHeadDim, 16 * group, model.tiled_chains);
      stamp();  // fc2's products
      ring.release();
      for_each_pair<16>(d, [&](int row, int col0, float v0, float v1) {
        const int col = h * kHeadDim + 16 * group + col0;
        float2* p = reinterpret_cast<float2*>(x + row * kXStride + col);
        float2 old = *p;
        old.x += v0 + w.fc2_bias[col];
        old.y += v1 + w.fc2_bias[col + 1];
        *p = old;
      });
    }
    __syncthreads();
    stamp();  // fc2's epilogue
    push_rows_to_peers(cluster, x + h * kHeadDim, kRows, kHeadDim / 4, kXStride * 4, row_ranks,
                       rank);
    stamp();  // the stream's exchange
    cluster.sync();
    stamp();  // cluster barrier 4
    const bool last = l + 1 == model.layers;
    const LayerParams next = last ? w : params.wait(l + 1);
    if (model.pre_norm) {
      if (!last)
        layernorm_tile(x, next.ln1_weight, next.ln1_bias, model.eps, false, a);
      else
        layernorm_tile(x, model.final_norm_weight, model.final_norm_bias, model.eps, true, nullptr);
    } else {
      layernorm_tile(x, w.ln2_weight, w.ln2_bias, model.eps, true, last ? nullptr : a);
    }
    fence_proxy_async();
    __syncthreads();
    stamp();  // the next LayerNorm
    if (tid == 0 && l + 2 < model.layers) params.issue(l + 2);
    w = next;
  }

  // Mean-pool: block (r, h) sums its rows' columns [32 h, 32 h + 32) (warp w rows 8 w .. 8 w + 7,
  // then the 8 warps' sums in order); every block adds the 4 row groups' sums in order.
  {
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < 8; ++i) sum += x[(warp * 8 + i) * kXStride + h * kHeadDim + lane];
    partial[warp * 32 + lane] = sum;
  }
  __syncthreads();
  float* block_sum = partial + 8 * 32;
  if (tid < 32) {
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < 8; ++i) sum += partial[i * 32 + tid];
    block_sum[tid] = sum;
  }
  cluster.sync();
  stamp();  // row sums and a cluster barrier
  if (tid < C) {
    const int head = tid / kHeadDim;
    float sum = 0.0f;
#pragma unroll
    for (int g = 0; g < kRowGroups; ++g)
      sum += cluster.map_shared_rank(block_sum, g * kHeads + head)[tid % kHeadDim];
    pooled[tid] = sum / kTokens;
  }
  cluster_arrive_release();  // this block has read the others' sums (the wait is at the end)
  __syncthreads();
  stamp();  // the pooled mean
  // Head outputs [16 rank, 16 rank + 16): warp w the two at 16 rank + 2 w.
  for (int i = 0; i < 2; ++i) {
    const int j = 16 * rank + 2 * warp + i;
    const bf16* wrow = model.head_weight + static_cast<long>(j) * C;
    float sum = 0.0f;
#pragma unroll
    for (int c = lane; c < C; c += 32) sum = fmaf(__bfloat162float(wrow[c]), pooled[c], sum);
    sum = warp_sum(sum);
    if (lane == 0)
      out[query * kTokens + j] = (sum + model.head_bias[j]) * model.output_scale + model.output_offset;
  }
  cluster_wait_acquire();  // no block leaves while another still reads its sums
  if constexpr (kStamped) {
    __syncthreads();
    stamp();  // the head
    if (tid == 0) stamps[fused_tiled_stamp_values(model.layers) - 1] = global_timer_ns();
  }
#else
  (void)model, (void)risk, (void)start, (void)goal, (void)out;
#endif
}

using Kernel = void (*)(FusedModel, const float*, const int*, const int*, float*);

Kernel find_kernel(int F, bool stamped) {
  switch (F) {
    case 128: return stamped ? fused_tiled_kernel<128, true> : fused_tiled_kernel<128, false>;
    case 256: return stamped ? fused_tiled_kernel<256, true> : fused_tiled_kernel<256, false>;
    case 384: return stamped ? fused_tiled_kernel<384, true> : fused_tiled_kernel<384, false>;
    case 512: return stamped ? fused_tiled_kernel<512, true> : fused_tiled_kernel<512, false>;
    default: return nullptr;
  }
}

cudaLaunchConfig_t launch_config(int batch, int shared, cudaStream_t stream,
                                 cudaLaunchAttribute* attribute) {
  cudaLaunchConfig_t config{};
  config.gridDim = dim3(static_cast<unsigned>(batch * kBlocks));
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = static_cast<size_t>(shared);
  config.stream = stream;
  attribute->id = cudaLaunchAttributeClusterDimension;
  attribute->val.clusterDim.x = kBlocks;
  attribute->val.clusterDim.y = 1;
  attribute->val.clusterDim.z = 1;
  config.attrs = attribute;
  config.numAttrs = 1;
  return config;
}

// Sets the kernel's attributes and checks that one cluster fits on the device (asked once per
// kernel and size).
bool cluster_fits_once(Kernel kernel, int shared) {
  static std::mutex mutex;
  static std::map<std::pair<Kernel, int>, bool> checked;
  std::lock_guard<std::mutex> lock(mutex);
  const auto key = std::make_pair(kernel, shared);
  auto found = checked.find(key);
  if (found != checked.end()) return found->second;
  bool fits = shared <= current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin) &&
              cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, shared) ==
                  cudaSuccess &&
              cudaFuncSetAttribute(kernel, cudaFuncAttributeNonPortableClusterSizeAllowed, 1) ==
                  cudaSuccess;
  if (fits) {
    cudaLaunchAttribute attribute{};
    cudaLaunchConfig_t config = launch_config(1, shared, nullptr, &attribute);
    int clusters = 0;
    fits = cudaOccupancyMaxActiveClusters(&clusters, kernel, &config) == cudaSuccess && clusters > 0;
  }
  if (!fits) cudaGetLastError();
  checked.emplace(key, fits);
  return fits;
}

bool& tiled_setting() {
  static bool enabled = [] {
    const char* value = std::getenv("RISKSTAR_FUSED_TILED");
    return value != nullptr && std::string(value) == "1";
  }();
  return enabled;
}

}  // namespace

bool fused_tiled_enabled() { return tiled_setting(); }

bool set_fused_tiled(bool enabled) {
  const bool previous = tiled_setting();
  tiled_setting() = enabled;
  return previous;
}

int fused_tiled_ring_slots(int F) {
  if (find_kernel(F, false) == nullptr) return 0;
  const int limit = current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin);
  const int base = tiled_layout(F, 0).total;
  const int slots = std::min(kMaxRingSlots, (limit - base) / (slot_bytes(F) + 8));
  return slots >= 2 ? slots : 0;
}

bool fused_tiled_fits(const TransformerConfig& config, std::string* why) {
  const auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = reason;
    return false;
  };
  if (config.input_kind != InputKind::cell) return fail("the tiled kernel is for cell input");
  if (config.tokens() != kTokens) return fail("the tiled kernel needs 256 tokens");
  if (config.d_model != kChannels || config.head_dim() != kHeadDim)
    return fail("the tiled kernel needs d_model 128 and heads of 32");
  Kernel kernel = find_kernel(config.d_ff, false);
  if (kernel == nullptr) return fail("the tiled kernel needs d_ff 128, 256, 384 or 512");
  if (!wgmma_compiled_for_current_device())
    return fail("the tiled kernel needs an sm_90a device (warpgroup MMAs)");
  const int slots = fused_tiled_ring_slots(config.d_ff);
  if (slots == 0) return fail("the tiled kernel's weight ring does not fit in shared memory");
  if (!cluster_fits_once(kernel, tiled_layout(config.d_ff, slots).total))
    return fail("no cluster of 16 of the tiled kernel fits on this device");
  return true;
}

std::vector<__nv_bfloat16> fused_tiled_weight_stream(const std::vector<FusedTiledLayer>& layers,
                                                     int C, int F) {
  if (C != kChannels || find_kernel(F, false) == nullptr)
    throw std::invalid_argument("fused_tiled_weight_stream: d_model 128 and d_ff 128-512 only");
  const int FH = F / kHeads;
  std::vector<__nv_bfloat16> stream(static_cast<std::size_t>(kHeads) * layers.size() *
                                    layer_elements(F));
  // Rows `rows` of an (N, K) matrix as core matrices at `out`: row i of the tile is row
  // source_row(i) of the matrix.
  const auto pack = [&](__nv_bfloat16* out, const __nv_bfloat16* matrix, int K, int rows,
                        auto source_row) {
    for (int i = 0; i < rows; ++i)
      for (int k = 0; k < K; ++k)
        out[core_matrix_offset(i, k, rows)] = matrix[static_cast<std::size_t>(source_row(i)) * K + k];
  };
  for (int h = 0; h < kHeads; ++h)
    for (std::size_t l = 0; l < layers.size(); ++l) {
      __nv_bfloat16* base =
          stream.data() + (static_cast<std::size_t>(h) * layers.size() + l) * layer_elements(F);
      const FusedTiledLayer& layer = layers[l];
      pack(base + matrix_offset(0, F), layer.qkv, C, kQkvColumns,
           [&](int i) { return (i / kHeadDim) * C + h * kHeadDim + i % kHeadDim; });
      pack(base + matrix_offset(1, F), layer.proj, C, C, [](int i) { return i; });
      pack(base + matrix_offset(2, F), layer.fc1, C, FH, [&](int i) { return h * FH + i; });
      pack(base + matrix_offset(3, F), layer.fc2, F, kHeadDim,
           [&](int i) { return h * kHeadDim + i; });
    }
  return stream;
}

std::vector<std::string> fused_tiled_phase_names(int layers) {
  std::vector<std::string> names{"input stage + first LayerNorm"};
  for (int l = 0; l < layers; ++l)
    for (const char* phase :
         {"QKV weights wait", "QKV products", "QKV epilogue", "K/V exchange", "cluster barrier 1",
          "attention", "attention exchange", "cluster barrier 2", "proj weights wait",
          "proj products", "proj epilogue", "LayerNorm 2", "fc1 weights wait", "fc1 products",
          "fc1 epilogue", "hidden exchange", "cluster barrier 3", "fc2 weights wait",
          "fc2 products", "fc2 epilogue", "stream exchange", "cluster barrier 4",
          "next LayerNorm"})
      names.push_back("layer " + std::to_string(l) + " " + phase);
  for (const char* phase : {"row sums + cluster barrier", "pooled mean", "head"})
    names.emplace_back(phase);
  return names;
}

bool launch_fused_tiled_forward(const FusedModel& model, const float* risk, const int* start,
                                const int* goal, int batch, float* out, cudaStream_t stream) {
  const bool stamped = model.phase_clock != nullptr;
  Kernel kernel = find_kernel(model.d_ff, stamped);
  if (kernel == nullptr || model.channels != kChannels || model.ring_slots < 2) return false;
  const int shared = tiled_layout(model.d_ff, model.ring_slots).total;
  if (!cluster_fits_once(kernel, shared)) return false;
  if (batch <= 0) return true;
  static const int chains = [] {
    const char* value = std::getenv("RISKSTAR_FUSED_TILED_CHAINS");
    return value != nullptr && std::string(value) == "2" ? 2 : 1;
  }();
  FusedModel launched = model;
  launched.tiled_chains = chains;
  cudaLaunchAttribute attribute{};
  cudaLaunchConfig_t config = launch_config(batch, shared, stream, &attribute);
  if (cudaLaunchKernelEx(&config, kernel, launched, risk, start, goal, out) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  return true;
}

}  // namespace riskstar::cuda
