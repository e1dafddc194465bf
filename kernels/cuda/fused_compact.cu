// The fused compact-model forward pass (see fused_compact.cuh). One cluster of 256 / M blocks per
// query, block r owning token rows [r M, (r + 1) M); W = 8 warps per block, or 16 (16 rows only),
// where the two warps of each 16-column strip split the matmuls' contraction and the attention's
// keys are split twice as finely.
//
// Per layer, all in one block's shared memory except K and V:
//   LN -> QKV (M, 3C) -> K (T, C) and V^T (C, T) to L2 -> cluster barrier -> attention of the own
//   M query rows over all 256 keys -> proj (+= x) -> LN -> fc1 + ReLU (M, F) -> fc2 (+= x) -> LN.
// K/V scratch alternates between two buffers by layer parity, so a block that runs ahead into the
// next layer never overwrites what a slower one still reads (it cannot get two layers ahead: the
// barrier of the next layer waits for it). After the last layer each block sums its rows, the
// cluster adds the partial sums through distributed shared memory (a fixed order: every block
// gets the same pooled vector) and block r computes head outputs [r M, (r + 1) M).
//
// Matmuls: mma.sync m16n8k16 (bf16, float32 accumulation). A warp owns 16-column strips of the
// output. The weights of all blocks, packed in the order the matmuls use them (one 32 KB chunk per
// 128 output columns and 128 of the contraction, each warp's B fragments 512 contiguous bytes per
// k step), stream through a ring of shared-memory slots: thread 0 keeps every free slot loading
// the next chunk with one bulk copy (cp.async.bulk, completion on the slot's mbarrier), so the next
// matmul's weights arrive while the block runs LayerNorm, attention or the cluster barrier, and a
// matmul waits on L2 only when the ring runs dry (measured: 68.6 -> 53.1 us at batch 1 for
// compact-128 against fragments loaded from L2 straight into registers, the same bits; bench/HISTORY.md
// v8). Each block's small parameters (LayerNorms, biases) arrive the same way, one bulk copy a layer,
// a layer before use, into two shared buffers. The contraction index is permuted within each
// 32-wide chunk (lane q takes k 8q..8q+7 for both A and B; a dot product does not care about the
// order), so every fragment load is one 16-byte access. Attention uses the same trick on the keys: the S tile's column n holds key
// 8 (n / 2) + 2 j + n % 2 of the 32-key block, which makes the P fragment's keys consecutive per
// lane and lets V^T fragments load 16 bytes at a time.
#include "kernels/cuda/fused_compact.cuh"

#include <cooperative_groups.h>
#include <cuda_bf16.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <map>
#include <stdexcept>
#include <mutex>
#include <string>
#include <utility>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

namespace cg = cooperative_groups;
using bf16 = __nv_bfloat16;

constexpr int kTokens = 256;
constexpr int kStripWarps = 8;  // warps of one 128-column chunk group, a 16-column strip each
constexpr int kPad = 32;   // bf16 elements per row: row strides are 64 mod 128 bytes (no conflicts)
constexpr int kXPad = 8;   // floats per row of the residual stream (conflict-free float2 stores)
constexpr int kChunkBytes = kFusedChunkElements * 2;
constexpr int kMaxRingSlots = 6;
__host__ __device__ constexpr int align16(int bytes) { return (bytes + 15) & ~15; }
__host__ __device__ constexpr int align128(int bytes) { return (bytes + 127) & ~127; }

// Byte offsets of one block's shared memory. `a` holds the matmul operand (LN output, then the
// attention output); `q` the QKV rows, then the FFN hidden rows; `s` the attention merge (and at
// 16 warps the matmuls' split-contraction hand-over, which it always outsizes); `params`
// two layers' small parameters; `ring` the weight ring's slots; `bars` the mbarriers (the ring's,
// then the two parameter buffers').
struct Layout {
  int x, a, q, s, pool, params, params_stride, ring, bars, total;
};

template <int C, int D, int MT, int W>
__host__ __device__ Layout block_layout(int F, int ring_slots) {
  constexpr int M = 16 * MT;
  Layout l{};
  int offset = 0;
  l.x = offset;
  offset += align16(M * (C + kXPad) * 4);
  l.a = offset;
  offset += align16(M * (C + kPad) * 2);
  l.q = offset;
  const int qkv = M * (3 * C + kPad), hidden = M * (F + kPad);
  offset += align16((qkv > hidden ? qkv : hidden) * 2);
  l.s = offset;
  static_assert(W * (D / 2 + 4) >= kStripWarps * 8, "the merge buffer holds ring_gemm's hand-over");
  offset += align16(W * 32 * MT * (D / 2 + 4) * 4);
  l.pool = offset;
  offset += 2 * C * 4;
  l.params = align128(offset);
  l.params_stride = align128(fused_layer_params_bytes(C, F));
  l.ring = l.params + 2 * l.params_stride;
  l.bars = l.ring + ring_slots * kChunkBytes;
  l.total = l.bars + (ring_slots + 2) * 8;
  return l;
}

// The device code needs clusters (sm_90); the sm_80 pass compiles an empty kernel.
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
constexpr float kLog2e = 1.4426950408889634f;

__device__ __forceinline__ void mma_16816(float (&c)[4], uint32_t a0, uint32_t a1, uint32_t a2,
                                          uint32_t a3, uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, "
      "{%8,%9}, {%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a0), "r"(a1), "r"(a2), "r"(a3), "r"(b0), "r"(b1));
}



__device__ __forceinline__ uint4 load_shared16(const bf16* p) {
  return *reinterpret_cast<const uint4*>(p);
}

// The weight ring. The j-th chunk a block consumes lands in slot j % slots, whose mbarrier
// completes one phase per fill, so that use waits for phase parity (j / slots) % 2: `slot` and
// `phase` walk that sequence (stepped, not divided: `consumed % slots` was a run-time division on
// every warp's chain for every chunk; H100, compact-128 at one query, the matmul phases 18.5
// against 21.8 us, bench/HISTORY.md v34). Every thread walks the chunks in the same order (all
// warps take part in every chunk), so they agree across the block. Thread 0 alone issues the
// copies, of the stream's chunk `next_source`; in the resident kernel (`endless`) the stream starts
// over after its last chunk, so that the next query's first chunks load while the kernel waits for
// it.
struct WeightRing {
  const bf16* stream;
  bf16* slots;
  uint64_t* full;
  int slot_count, chunks;
  bool endless;
  int slot = 0;        // the next chunk's slot
  uint32_t phase = 0;  // and the parity of the fill it waits for
  int issued = 0;      // thread 0: chunks issued (counted where the stream does not repeat)
  int next_source = 0; // thread 0: the stream's chunk the next copy takes

  // Thread 0, once the mbarriers are initialised: the first chunks.
  __device__ void start() {
    for (int i = 0; i < slot_count && (endless || i < chunks); ++i) issue(i);
  }

  __device__ void issue(int into) {
    bulk_copy_counted(slots + static_cast<long>(into) * kFusedChunkElements,
                      stream + static_cast<long>(next_source) * kFusedChunkElements, kChunkBytes,
                      full + into);
    if (!endless) ++issued;
    next_source = next_source + 1 == chunks ? 0 : next_source + 1;
  }

  // The next chunk, once it has landed.
  __device__ const bf16* acquire() const {
    mbarrier_wait_parity(full + slot, phase);
    return slots + static_cast<long>(slot) * kFusedChunkElements;
  }

  // Every thread is done reading the chunk acquire() gave: its slot is free for refill(). (Each
  // warp arriving on a per-slot mbarrier instead, so that the warps need not keep in step, was
  // slower: 47.2 against 45.0 us on the device, bench/HISTORY.md v34.)
  __device__ void release() {
    __syncthreads();
    if (++slot == slot_count) {
      slot = 0;
      phase ^= 1u;
    }
  }
  // Thread 0: the freed slot loads the next chunk. Called once thread 0 has issued the released
  // chunk's MMAs, so that the proxy fence and the copy's issue run under them instead of holding
  // up warp 0, which every warp waits for at the next release() (H100, compact-128 at one query:
  // 48.0 against 49.2 us, the matmul phases 21.8 against 23.2; bench/HISTORY.md v33).
  __device__ void refill() {
    if (threadIdx.x == 0 && (endless || issued < chunks)) {
      fence_proxy_async();
      issue(slot == 0 ? slot_count - 1 : slot - 1);
    }
  }
};

// One block's small parameters as staged in shared memory (fused_layer_params_bytes a layer).
struct LayerParams {
  const float *ln1_weight, *ln1_bias, *ln2_weight, *ln2_bias, *proj_bias, *fc2_bias;
  const bf16 *qkv_bias, *fc1_bias;
};

// Layer g's parameters go to buffer g % 2, one bulk copy each: layers 0 and 1 at the start, layer
// g + 2 once layer g is done with the buffer, a whole layer before its first use (the LayerNorm
// that ends layer g + 1). The j-th fill of a buffer completes its mbarrier's phase j. The
// resident kernel counts layers on across its queries (modulo 4 L, which keeps g % 2 and
// g / 2 % 2): layer g is block g % L, and its copies never stop (`endless`).
struct ParamStage {
  const unsigned char* stream;
  unsigned char* buffers;
  uint64_t* bars;
  int bytes, stride, channels, layers;
  bool endless;

  __device__ void issue(int layer) const {
    if (layers == 0 || (!endless && layer >= layers)) return;
    const int block = endless ? layer % layers : layer;
    bulk_copy_counted(buffers + (layer & 1) * stride, stream + static_cast<long>(block) * bytes,
                      bytes, bars + (layer & 1));
  }

  __device__ LayerParams wait(int layer) const {
    mbarrier_wait_parity(bars + (layer & 1), static_cast<uint32_t>(layer >> 1) & 1u);
    const float* f = reinterpret_cast<const float*>(buffers + (layer & 1) * stride);
    const int C = channels;
    const bf16* h = reinterpret_cast<const bf16*>(f + 6 * C);
    return {f, f + C, f + 2 * C, f + 3 * C, f + 4 * C, f + 5 * C, h, h + 3 * C};
  }
};

// out(M, N) = A(M, K) W(N, K)^T with W's chunks from the ring (N % 128 == 0, K % 128 == 0): warp w
// owns columns 16 (w % 8) + 128 j of group j; epilogue(row, col, v_col, v_col+1) for each pair of
// outputs. With W = 16 the two warps of a strip split every chunk's contraction (warp w < 8 takes
// its k steps 0-1, warp w + 8 steps 2-3), which halves each warp's loads and MMAs, the serial chain
// that sets the batch-1 time; the upper warp hands its partial sums to the lower one through
// `reduce` (8 KB per 16 rows), which adds them and runs the epilogue.
template <int MT, int W, typename Epilogue>
__device__ __forceinline__ void ring_gemm(const bf16* A, int lda, WeightRing& ring, float* reduce,
                                          int K, int N, Epilogue epilogue) {
  static_assert(W == kStripWarps || W == 2 * kStripWarps, "8 or 16 warps");
  constexpr int NT = 2;
  constexpr int SPLIT = W / kStripWarps;  // warps per 16-column strip
  constexpr int STEPS = 4 / SPLIT;        // 32-wide k steps a warp takes of each chunk
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  // Spelled out for W = 8 (warp < 8 there, which the compiler cannot know), so that kernel's code
  // is the measured one of v8: a runtime part * STEPS term cost it up to 4 registers.
  const int strip = SPLIT > 1 ? warp % kStripWarps : warp, part = SPLIT > 1 ? warp / kStripWarps : 0;
  const int groups = N / 128, kblocks = K / 128;
  // With one k block (K = 128: QKV, proj and fc1 of d_model 128) every group multiplies the same
  // A fragments: they stay in registers after the first group instead of being loaded again
  // (shared-memory reads per chunk are the matmul's largest cost: all W warps read the same A).
  // At 16 rows only; at 32 the second row tile's fragments would not fit.
  const bool keep_a = MT == 1 && kblocks == 1;
  uint4 lo[MT][STEPS], hi[MT][STEPS];
  // Each tile's products go to two accumulators (the two k16 halves of every 32-wide step), so
  // that the chain of dependent MMAs a tile waits on is half as long (H100, compact-128 at one
  // query: 49.2 against 50.1 us; bench/HISTORY.md v33); at 32 rows the second set would not fit
  // the registers.
  constexpr int CHAINS = MT == 1 ? 2 : 1;
  for (int group = 0; group < groups; ++group) {
    float acc[MT][NT][4], acc2[MT][NT][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
      for (int t = 0; t < NT; ++t)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[mt][t][e] = acc2[mt][t][e] = 0.0f;
    for (int kb = 0; kb < kblocks; ++kb) {
      const uint4* mine = reinterpret_cast<const uint4*>(ring.acquire()) + strip * 256 + lane;
      uint4 b[STEPS][NT];
#pragma unroll
      for (int c = 0; c < STEPS; ++c)
#pragma unroll
        for (int t = 0; t < NT; ++t) b[c][t] = mine[((part * STEPS + c) * NT + t) * 32];
      if (!keep_a || group == 0) {
#pragma unroll
        for (int mt = 0; mt < MT; ++mt)
#pragma unroll
          for (int c = 0; c < STEPS; ++c) {
            const bf16* row = A + (mt * 16 + g) * lda + kb * 128 + (part * STEPS + c) * 32 + 8 * q;
            lo[mt][c] = load_shared16(row);
            hi[mt][c] = load_shared16(row + 8 * lda);
          }
      }
      ring.release();  // the fragments are in registers: the slot is free (refilled below)
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int c = 0; c < STEPS; ++c)
#pragma unroll
          for (int t = 0; t < NT; ++t) {
            mma_16816(acc[mt][t], lo[mt][c].x, hi[mt][c].x, lo[mt][c].y, hi[mt][c].y, b[c][t].x,
                      b[c][t].y);
            mma_16816(CHAINS == 2 ? acc2[mt][t] : acc[mt][t], lo[mt][c].z, hi[mt][c].z,
                      lo[mt][c].w, hi[mt][c].w, b[c][t].z, b[c][t].w);
          }
      ring.refill();
    }
    if constexpr (CHAINS == 2) {
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int t = 0; t < NT; ++t)
#pragma unroll
          for (int e = 0; e < 4; ++e) acc[mt][t][e] += acc2[mt][t][e];
    }
    if constexpr (SPLIT > 1) {
      // The upper warp's sums to the lower one. `reduce` is free again by the next group's (or
      // matmul's) first chunk: the lower warps read it before they reach that chunk's release().
      // Fragment-major (a fragment's 256 lanes side by side), so a warp's float4 stores and
      // loads are consecutive 16-byte words: no bank conflicts.
      constexpr int kLanes = kStripWarps * 32;
      float4* slot = reinterpret_cast<float4*>(reduce) + strip * 32 + lane;
      if (part == 1) {
#pragma unroll
        for (int mt = 0; mt < MT; ++mt)
#pragma unroll
          for (int t = 0; t < NT; ++t)
            slot[(mt * NT + t) * kLanes] =
                make_float4(acc[mt][t][0], acc[mt][t][1], acc[mt][t][2], acc[mt][t][3]);
      }
      __syncthreads();
      if (part == 1) continue;
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int t = 0; t < NT; ++t) {
          const float4 other = slot[(mt * NT + t) * kLanes];
          acc[mt][t][0] += other.x;
          acc[mt][t][1] += other.y;
          acc[mt][t][2] += other.z;
          acc[mt][t][3] += other.w;
        }
    }
    const int col0 = group * 128 + strip * 16;
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
      for (int t = 0; t < NT; ++t) {
        const int row = mt * 16 + g, col = col0 + t * 8 + 2 * q;
        epilogue(row, col, acc[mt][t][0], acc[mt][t][1]);
        epilogue(row + 8, col, acc[mt][t][2], acc[mt][t][3]);
      }
  }
}

// LayerNorm of the block's M rows of x (one warp per row, the row in registers); the result
// goes to x (write_x) and/or to the bf16 operand `a` (nullptr: not written).
template <int C, int W>
__device__ __forceinline__ void layernorm_rows(float* x, int M, const float* __restrict__ weight,
                                               const float* __restrict__ bias, float eps,
                                               bool write_x, bf16* a) {
  constexpr int V = C / 32;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  for (int r = warp; r < M; r += W) {
    float* row = x + r * (C + kXPad);
    float v[V];
    float sum = 0.0f;
#pragma unroll
    for (int i = 0; i < V; ++i) {
      v[i] = row[lane + 32 * i];
      sum += v[i];
    }
    const float mean = warp_sum(sum) / C;
    float squares = 0.0f;
#pragma unroll
    for (int i = 0; i < V; ++i) squares += (v[i] - mean) * (v[i] - mean);
    const float inverse_std = rsqrtf(warp_sum(squares) / C + eps);
#pragma unroll
    for (int i = 0; i < V; ++i) {
      const int c = lane + 32 * i;
      const float y = (v[i] - mean) * inverse_std * weight[c] + bias[c];
      if (write_x) row[c] = y;
      if (a != nullptr) a[r * (C + kPad) + c] = __float2bfloat16_rn(y);
    }
  }
}

// Attention of the block's M query rows: warp w takes head w / WPH and keys
// [(w % WPH) 256 / WPH, ...); the WPH partial softmaxes of a head merge in shared memory.
// q_rows: the block's QKV rows (Q at columns [0, C)); K (T, C) and V^T (C, T) in global memory.
template <int C, int D, int MT, int W>
__device__ __forceinline__ void attention_rows(const bf16* q_rows, const bf16* keys,
                                               const bf16* values_t, float* merge, bf16* out) {
  constexpr int H = C / D;
  constexpr int WPH = W / H;
  constexpr int KEYS = kTokens / WPH;
  constexpr int BLOCKS = KEYS / 32;
  constexpr int QS = 3 * C + kPad;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31, g = lane >> 2, q = lane & 3;
  const int head = warp / WPH, part = warp % WPH;
  const float scale_log2 = kLog2e * rsqrtf(static_cast<float>(D));

  uint32_t qa[MT][D / 32][2][4];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
    for (int c = 0; c < D / 32; ++c) {
      const bf16* p = q_rows + (mt * 16 + g) * QS + head * D + c * 32 + 8 * q;
      const uint4 lo = load_shared16(p), hi = load_shared16(p + 8 * QS);
      qa[mt][c][0][0] = lo.x; qa[mt][c][0][1] = hi.x; qa[mt][c][0][2] = lo.y; qa[mt][c][0][3] = hi.y;
      qa[mt][c][1][0] = lo.z; qa[mt][c][1][1] = hi.z; qa[mt][c][1][2] = lo.w; qa[mt][c][1][3] = hi.w;
    }
  }

  float acc[MT][D / 8][4];
  float running_max[MT][2], running_sum[MT][2];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
    for (int n = 0; n < D / 8; ++n)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[mt][n][e] = 0.0f;
    running_max[mt][0] = running_max[mt][1] = -INFINITY;
    running_sum[mt][0] = running_sum[mt][1] = 0.0f;
  }

  const bf16* key_base = keys + head * D + 8 * q;
  const bf16* value_base = values_t + static_cast<long>(head * D + g) * kTokens + 8 * q;
  const int key0 = part * KEYS;
  uint4 kf[2][4][D / 32], vf[2][D / 8];
  auto fetch = [&](int slot, int block0) {
#pragma unroll
    for (int j = 0; j < 4; ++j) {
      const int key = block0 + 8 * (g >> 1) + 2 * j + (g & 1);
#pragma unroll
      for (int c = 0; c < D / 32; ++c)
        kf[slot][j][c] = __ldcg(reinterpret_cast<const uint4*>(key_base + key * C + c * 32));
    }
#pragma unroll
    for (int n = 0; n < D / 8; ++n)
      vf[slot][n] = __ldcg(reinterpret_cast<const uint4*>(value_base + n * 8 * kTokens + block0));
  };
  fetch(0, key0);

#pragma unroll
  for (int blk = 0; blk < BLOCKS; ++blk) {
    const int slot = blk & 1;
    if (blk + 1 < BLOCKS) fetch(slot ^ 1, key0 + (blk + 1) * 32);
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
      float s[4][4];
#pragma unroll
      for (int j = 0; j < 4; ++j) {
#pragma unroll
        for (int e = 0; e < 4; ++e) s[j][e] = 0.0f;
#pragma unroll
        for (int c = 0; c < D / 32; ++c) {
          const uint4 k = kf[slot][j][c];
          mma_16816(s[j], qa[mt][c][0][0], qa[mt][c][0][1], qa[mt][c][0][2], qa[mt][c][0][3],
                    k.x, k.y);
          mma_16816(s[j], qa[mt][c][1][0], qa[mt][c][1][1], qa[mt][c][1][2], qa[mt][c][1][3],
                    k.z, k.w);
        }
      }
      float tile_max[2] = {running_max[mt][0], running_max[mt][1]};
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
        rescale[r] = exp2f(running_max[mt][r] - tile_max[r]);  // 0 on the first block
        running_max[mt][r] = tile_max[r];
        running_sum[mt][r] *= rescale[r];
      }
#pragma unroll
      for (int j = 0; j < 4; ++j)
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          s[j][e] = exp2f(s[j][e] - running_max[mt][e >> 1]);
          running_sum[mt][e >> 1] += s[j][e];
        }
#pragma unroll
      for (int n = 0; n < D / 8; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) acc[mt][n][e] *= rescale[e >> 1];
#pragma unroll
      for (int ks = 0; ks < 2; ++ks) {
        const uint32_t p0 = pack_bf16(s[2 * ks][0], s[2 * ks][1]);
        const uint32_t p1 = pack_bf16(s[2 * ks][2], s[2 * ks][3]);
        const uint32_t p2 = pack_bf16(s[2 * ks + 1][0], s[2 * ks + 1][1]);
        const uint32_t p3 = pack_bf16(s[2 * ks + 1][2], s[2 * ks + 1][3]);
#pragma unroll
        for (int n = 0; n < D / 8; ++n) {
          const uint4 v = vf[slot][n];
          mma_16816(acc[mt][n], p0, p1, p2, p3, ks == 0 ? v.x : v.z, ks == 0 ? v.y : v.w);
        }
      }
    }
  }

#pragma unroll
  for (int mt = 0; mt < MT; ++mt)
#pragma unroll
    for (int r = 0; r < 2; ++r) {
      running_sum[mt][r] += __shfl_xor_sync(0xffffffffu, running_sum[mt][r], 1);
      running_sum[mt][r] += __shfl_xor_sync(0xffffffffu, running_sum[mt][r], 2);
    }

  if constexpr (WPH > 1) {
    constexpr int STRIDE = MT * (D / 2 + 4);
    float* mine = merge + (warp * 32 + lane) * STRIDE;
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
      float* m = mine + mt * (D / 2 + 4);
#pragma unroll
      for (int n = 0; n < D / 8; ++n)
#pragma unroll
        for (int e = 0; e < 4; ++e) m[n * 4 + e] = acc[mt][n][e];
      m[D / 2 + 0] = running_max[mt][0];
      m[D / 2 + 1] = running_max[mt][1];
      m[D / 2 + 2] = running_sum[mt][0];
      m[D / 2 + 3] = running_sum[mt][1];
    }
    __syncthreads();
    if (part != 0) return;
    for (int other = 1; other < WPH; ++other) {
      const float* theirs = merge + ((warp + other) * 32 + lane) * STRIDE;
#pragma unroll
      for (int mt = 0; mt < MT; ++mt) {
        const float* m = theirs + mt * (D / 2 + 4);
        float mine_factor[2], their_factor[2];
#pragma unroll
        for (int r = 0; r < 2; ++r) {
          const float other_max = m[D / 2 + r];
          const float joint = fmaxf(running_max[mt][r], other_max);
          mine_factor[r] = exp2f(running_max[mt][r] - joint);
          their_factor[r] = exp2f(other_max - joint);
          running_max[mt][r] = joint;
          running_sum[mt][r] = running_sum[mt][r] * mine_factor[r] + m[D / 2 + 2 + r] * their_factor[r];
        }
#pragma unroll
        for (int n = 0; n < D / 8; ++n)
#pragma unroll
          for (int e = 0; e < 4; ++e)
            acc[mt][n][e] = acc[mt][n][e] * mine_factor[e >> 1] + m[n * 4 + e] * their_factor[e >> 1];
      }
    }
  }

#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
    const float inverse[2] = {1.0f / running_sum[mt][0], 1.0f / running_sum[mt][1]};
#pragma unroll
    for (int n = 0; n < D / 8; ++n)
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        const int row = mt * 16 + g + half * 8;
        const int col = head * D + n * 8 + 2 * q;
        *reinterpret_cast<uint32_t*>(out + row * (C + kPad) + col) =
            pack_bf16(acc[mt][n][2 * half] * inverse[half], acc[mt][n][2 * half + 1] * inverse[half]);
      }
  }
}

// One query's pass in one block of its cluster: the input stage, the layers, the pool and the
// block's head outputs, write(row, value) for its rows [row0, row0 + M). The block's risk
// values are risk[risk_offset + r], its start and goal start[query] and goal[query].
// layer_base: the pass's first layer as the resident kernel counts them (the parameter buffers
// and the K/V scratch alternate by that count's parity), 0 in the plain kernel. kResident: the
// ring's and the parameters' first copies were issued before the first pass (by the resident
// kernel, which also owns the mbarriers); kStamped: the profile variant (fused_phase_names),
// thread 0 of every block writing its clock at each phase's end to model.phase_clock.
template <int C, int D, int MT, int W, bool kStamped, bool kResident, typename Write>
__device__ __forceinline__ void forward_pass(const FusedModel& model, unsigned char* shared,
                                             const Layout& layout, WeightRing& ring,
                                             const ParamStage& params, int layer_base, int query,
                                             const float* risk, int risk_offset, const int* start,
                                             const int* goal, Write write) {
  constexpr int M = 16 * MT;
  constexpr int kThreads = W * 32;
  constexpr int BLOCKS = kTokens / M;  // cluster size
  constexpr int XS = C + kXPad, AS = C + kPad, QS = 3 * C + kPad;
  const int F = model.d_ff;
  const int HS = F + kPad;
  float* x = reinterpret_cast<float*>(shared + layout.x);    // (M, C) residual stream
  bf16* a = reinterpret_cast<bf16*>(shared + layout.a);      // (M, C) operand / attention out
  bf16* qkv = reinterpret_cast<bf16*>(shared + layout.q);    // (M, 3C) / FFN hidden (M, F)
  float* merge = reinterpret_cast<float*>(shared + layout.s);
  float* partial = reinterpret_cast<float*>(shared + layout.pool);  // (C) this block's row sum
  float* pooled = partial + C;                                      // (C) the query's mean

  cg::cluster_group cluster = cg::this_cluster();
  const int rank = static_cast<int>(cluster.block_rank());
  const int row0 = rank * M;
  const int tid = threadIdx.x;
  long long* stamps = nullptr;  // this block's fused_stamp_values(layers) (kStamped only)
  int stamp_index = 0;
  const auto stamp = [&] {
    if constexpr (kStamped) {
      if (tid == 0) stamps[stamp_index] = clock64();
      ++stamp_index;
    }
  };
  if constexpr (kStamped) {
    stamps = model.phase_clock + static_cast<long>(blockIdx.x) * fused_stamp_values(model.layers);
    if (tid == 0) stamps[fused_stamp_values(model.layers) - 2] = global_timer_ns();
    stamp();
  }

  uint64_t* bars = reinterpret_cast<uint64_t*>(shared + layout.bars);
  // Input stage: x[r, c] = W (risk, risk >= 1) + bias + start/goal/position embeddings. Thread
  // t takes channel t % C of rows t / C, t / C + W 32 / C, ...: its weights, bias and start and
  // goal embedding values are the same for all its rows. All its loads are issued before thread
  // 0 queues the weight ring's first bulk copies (ring_slots x 32 KB, and two layers' small
  // parameters), which the input stage's loads would otherwise wait behind: that stage took
  // 3.8 us of a 48 us pass with its loads after the copies (H100, bench/HISTORY.md v14). Two
  // round trips: the query's start, goal and risk values with the position embeddings, then
  // the start and goal embedding values. The inputs may be mapped host memory (the
  // single-query graph): the warps that share a row read its risk value once each.
  static_assert(kThreads % C == 0 && M % (kThreads / C) == 0, "whole rows per pass");
  constexpr int kRowsPerPass = kThreads / C, kRowsPerThread = M / kRowsPerPass;
  float x_in[kRowsPerThread];
  {
    const int c = tid % C, r0 = tid / C;
    const int s = start[query], gl = goal[query];
    float value[kRowsPerThread], position[kRowsPerThread];
#pragma unroll
    for (int k = 0; k < kRowsPerThread; ++k) {
      const int r = r0 + k * kRowsPerPass;
      value[k] = risk[risk_offset + r];
      position[k] = model.position_embedding[(row0 + r) * C + c];
    }
    const float w_value = model.input_weight[2 * c], w_blocked = model.input_weight[2 * c + 1];
    const float bias = model.input_bias[c], start_term = model.start_embedding[s * C + c],
                goal_term = model.goal_embedding[gl * C + c];
#pragma unroll
    for (int k = 0; k < kRowsPerThread; ++k) {  // the sum in the order of the Eigen model's
      const float blocked = value[k] >= 1.0f ? 1.0f : 0.0f;
      x_in[k] = w_value * value[k] + w_blocked * blocked + bias + start_term + goal_term +
                position[k];
    }
  }
  if constexpr (!kResident) {
    if (tid == 0) {
      for (int i = 0; i < model.ring_slots + 2; ++i) mbarrier_init_count<1>(bars + i);
      // The initialised barriers, visible to the bulk-copy unit before it signals them.
      asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
      ring.start();  // the first chunks and parameters load during the first LayerNorm
      params.issue(0);
      params.issue(1);
    }
  }
  {
    const int c = tid % C, r0 = tid / C;
#pragma unroll
    for (int k = 0; k < kRowsPerThread; ++k) x[(r0 + k * kRowsPerPass) * XS + c] = x_in[k];
  }
  __syncthreads();
  LayerParams w{};  // the current layer's parameters (shared memory)
  if (model.layers > 0) w = params.wait(layer_base);
  if (model.pre_norm) {
    if (model.layers > 0)
      layernorm_rows<C, W>(x, M, w.ln1_weight, w.ln1_bias, model.eps, false, a);
    else
      layernorm_rows<C, W>(x, M, model.final_norm_weight, model.final_norm_bias, model.eps, true,
                        nullptr);
  } else {
    for (int i = tid; i < M * C; i += kThreads) {
      const int r = i / C, c = i % C;
      a[r * AS + c] = __float2bfloat16_rn(x[r * XS + c]);
    }
  }
  __syncthreads();
  stamp();  // input stage and the first LayerNorm

  for (int l = 0; l < model.layers; ++l) {
    const int layer = layer_base + l;
    // QKV (M, 3C) = a W_qkv^T + b.
    ring_gemm<MT, W>(a, AS, ring, merge, C, 3 * C, [&](int r, int c, float v0, float v1) {
      *reinterpret_cast<uint32_t*>(qkv + r * QS + c) =
          pack_bf16(v0 + __bfloat162float(w.qkv_bias[c]), v1 + __bfloat162float(w.qkv_bias[c + 1]));
    });
    __syncthreads();
    stamp();  // QKV
    // This block's K rows and V^T columns to the query's scratch (by the layer's parity).
    bf16* keys = model.kv_scratch + (static_cast<long>(query) * 2 + (layer & 1)) * 2 * kTokens * C;
    bf16* values_t = keys + kTokens * C;
    for (int i = tid; i < M * (C / 8); i += kThreads) {
      const int r = i / (C / 8), v = i % (C / 8);
      *reinterpret_cast<uint4*>(keys + (row0 + r) * C + 8 * v) =
          *reinterpret_cast<const uint4*>(qkv + r * QS + C + 8 * v);
    }
    for (int i = tid; i < C * (M / 8); i += kThreads) {
      const int c = i / (M / 8), r8 = (i % (M / 8)) * 8;
      uint32_t packed[4];
#pragma unroll
      for (int j = 0; j < 4; ++j) {
        const unsigned short lo =
            *reinterpret_cast<const unsigned short*>(qkv + (r8 + 2 * j) * QS + 2 * C + c);
        const unsigned short hi =
            *reinterpret_cast<const unsigned short*>(qkv + (r8 + 2 * j + 1) * QS + 2 * C + c);
        packed[j] = static_cast<uint32_t>(lo) | (static_cast<uint32_t>(hi) << 16);
      }
      *reinterpret_cast<uint4*>(values_t + static_cast<long>(c) * kTokens + row0 + r8) =
          make_uint4(packed[0], packed[1], packed[2], packed[3]);
    }
    stamp();  // K and V^T to L2 (thread 0's share)
    cluster.sync();  // release/acquire at cluster scope: every block's K/V is visible
    stamp();  // the cluster barrier
    attention_rows<C, D, MT, W>(qkv, keys, values_t, merge, a);
    __syncthreads();
    stamp();  // attention
    // x += attention W_proj^T + b.
    ring_gemm<MT, W>(a, AS, ring, merge, C, C, [&](int r, int c, float v0, float v1) {
      float2* p = reinterpret_cast<float2*>(x + r * XS + c);
      float2 old = *p;
      old.x += v0 + w.proj_bias[c];
      old.y += v1 + w.proj_bias[c + 1];
      *p = old;
    });
    __syncthreads();
    stamp();  // proj
    if (model.pre_norm)
      layernorm_rows<C, W>(x, M, w.ln2_weight, w.ln2_bias, model.eps, false, a);
    else
      layernorm_rows<C, W>(x, M, w.ln1_weight, w.ln1_bias, model.eps, true, a);
    __syncthreads();
    stamp();  // LN2
    // hidden (M, F) = relu(a W_fc1^T + b).
    bf16* hidden = qkv;
    ring_gemm<MT, W>(a, AS, ring, merge, C, F, [&](int r, int c, float v0, float v1) {
      *reinterpret_cast<uint32_t*>(hidden + r * HS + c) =
          pack_bf16(fmaxf(v0 + __bfloat162float(w.fc1_bias[c]), 0.0f),
                    fmaxf(v1 + __bfloat162float(w.fc1_bias[c + 1]), 0.0f));
    });
    __syncthreads();
    stamp();  // fc1
    // x += hidden W_fc2^T + b.
    ring_gemm<MT, W>(hidden, HS, ring, merge, F, C, [&](int r, int c, float v0, float v1) {
      float2* p = reinterpret_cast<float2*>(x + r * XS + c);
      float2 old = *p;
      old.x += v0 + w.fc2_bias[c];
      old.y += v1 + w.fc2_bias[c + 1];
      *p = old;
    });
    const bool last = l + 1 == model.layers;
    __syncthreads();
    stamp();  // fc2
    const LayerParams next = last ? w : params.wait(layer + 1);
    if (model.pre_norm) {
      if (!last)
        layernorm_rows<C, W>(x, M, next.ln1_weight, next.ln1_bias, model.eps, false, a);
      else
        layernorm_rows<C, W>(x, M, model.final_norm_weight, model.final_norm_bias, model.eps, true,
                          nullptr);
    } else {
      layernorm_rows<C, W>(x, M, w.ln2_weight, w.ln2_bias, model.eps, true, last ? nullptr : a);
    }
    __syncthreads();
    stamp();  // the next LayerNorm
    // This layer's buffer is read no more: it takes the parameters of the layer two on.
    if (tid == 0 && (kResident || l + 2 < model.layers)) {
      fence_proxy_async();
      params.issue(layer + 2);
    }
    w = next;
  }

  // Mean-pool across the cluster, then this block's head outputs.
  for (int c = tid; c < C; c += kThreads) {
    float sum = 0.0f;
    for (int r = 0; r < M; ++r) sum += x[r * XS + c];
    partial[c] = sum;
  }
  cluster.sync();
  stamp();  // the block's row sums and a cluster barrier
  for (int c = tid; c < C; c += kThreads) {
    float sum = 0.0f;
#pragma unroll
    for (int b = 0; b < BLOCKS; ++b) sum += cluster.map_shared_rank(partial, b)[c];
    pooled[c] = sum / kTokens;
  }
  cluster.sync();  // no block leaves while another still reads its partial sums
  stamp();  // the pooled mean and a cluster barrier
  const int warp = tid >> 5, lane = tid & 31;
  for (int i = warp; i < M; i += W) {
    const int j = row0 + i;
    const bf16* wrow = model.head_weight + static_cast<long>(j) * C;
    float sum = 0.0f;
#pragma unroll
    for (int c = lane; c < C; c += 32) sum = fmaf(__bfloat162float(wrow[c]), pooled[c], sum);
    sum = warp_sum(sum);
    if (lane == 0) write(j, (sum + model.head_bias[j]) * model.output_scale + model.output_offset);
  }
  if constexpr (kStamped) {
    __syncthreads();
    stamp();  // the head
    if (tid == 0) stamps[fused_stamp_values(model.layers) - 1] = global_timer_ns();
  }
}

// A 64-bit word of mapped host memory, read or written as one piece at system scope.
__device__ __forceinline__ unsigned long long load_system_word(const unsigned long long* p) {
  unsigned long long v;
  asm volatile("ld.relaxed.sys.global.b64 %0, [%1];\n" : "=l"(v) : "l"(p) : "memory");
  return v;
}
__device__ __forceinline__ void store_system_word(unsigned long long* p, unsigned long long v) {
  asm volatile("st.relaxed.sys.global.b64 [%0], %1;\n" ::"l"(p), "l"(v) : "memory");
}
__device__ __forceinline__ int load_system_int(const int* p) {
  int v;
  asm volatile("ld.relaxed.sys.global.b32 %0, [%1];\n" : "=r"(v) : "l"(p) : "memory");
  return v;
}
__device__ __forceinline__ void store_release_system_int(int* p, int v) {
  asm volatile("st.release.sys.global.b32 [%0], %1;\n" ::"l"(p), "r"(v) : "memory");
}

#endif  // __CUDA_ARCH__ >= 900

template <int C, int D, int MT, int W, bool kStamped>
__global__ void __launch_bounds__(W * 32, 1)
    fused_forward_kernel(const __grid_constant__ FusedModel model, const float* __restrict__ risk,
                         const int* __restrict__ start, const int* __restrict__ goal,
                         float* __restrict__ out) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr int M = 16 * MT;
  extern __shared__ __align__(128) unsigned char shared[];
  const Layout layout = block_layout<C, D, MT, W>(model.d_ff, model.ring_slots);
  uint64_t* bars = reinterpret_cast<uint64_t*>(shared + layout.bars);
  WeightRing ring{model.weight_stream, reinterpret_cast<bf16*>(shared + layout.ring), bars,
                  model.ring_slots, model.weight_chunks, false};
  const ParamStage params{model.layer_params, shared + layout.params, bars + model.ring_slots,
                          fused_layer_params_bytes(C, model.d_ff), layout.params_stride, C,
                          model.layers, false};
  const int query = blockIdx.x / (kTokens / M);
  const int row0 = static_cast<int>(cg::this_cluster().block_rank()) * M;
  forward_pass<C, D, MT, W, kStamped, false>(
      model, shared, layout, ring, params, 0, query, risk, query * kTokens + row0, start, goal,
      [&](int j, float value) { out[query * kTokens + j] = value; });
#endif
}

// The resident kernel (FusedResident): one cluster of 16 blocks of 8 warps that answers queries
// from a mailbox in mapped host memory until it is told to stop or has waited idle_ns for one.
// Each word of the mailbox carries the number of the query it belongs to (in its upper half), so
// a word read is valid by itself: no flag and no ordering between the host's stores. Block 0
// polls the whole query (thread t its word t, thread 0 also the start/goal word and the stop
// word), hands each block its 16 risk values, the start, the goal and the verdict (a query, or
// leave) through distributed shared memory, and a cluster barrier releases all blocks at once;
// each block then writes its head outputs as words tagged the same way. Between queries the
// ring and the parameter buffers already hold the next query's first chunks and layers.
template <int C, int D>
__global__ void __launch_bounds__(kStripWarps * 32, 1)
    fused_resident_kernel(const __grid_constant__ FusedModel model,
                          const __grid_constant__ FusedMailbox mailbox) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  constexpr int MT = 1, W = kStripWarps, M = 16;
  static_assert(W * 32 == kTokens, "block 0 polls one mailbox word a thread");
  extern __shared__ __align__(128) unsigned char shared[];
  const Layout layout = block_layout<C, D, MT, W>(model.d_ff, model.ring_slots);
  uint64_t* bars = reinterpret_cast<uint64_t*>(shared + layout.bars);
  // A model without blocks has no weight stream (and no parameters) to repeat.
  const bool streams = model.weight_chunks > 0;
  WeightRing ring{model.weight_stream, reinterpret_cast<bf16*>(shared + layout.ring), bars,
                  model.ring_slots, model.weight_chunks, streams};
  const ParamStage params{model.layer_params, shared + layout.params, bars + model.ring_slots,
                          fused_layer_params_bytes(C, model.d_ff), layout.params_stride, C,
                          model.layers, true};
  cg::cluster_group cluster = cg::this_cluster();
  const int rank = static_cast<int>(cluster.block_rank());
  const int tid = threadIdx.x;
  // The query as block 0 hands it over: M risk values, then start, goal and the verdict (the
  // query's number, or -1: leave). In the attention merge buffer, which no pass uses before its
  // first attention and none after its last.
  float* inbox = reinterpret_cast<float*>(shared + layout.s);
  int* inbox_ints = reinterpret_cast<int*>(inbox + M);
  if (tid == 0) {
    for (int i = 0; i < model.ring_slots + 2; ++i) mbarrier_init_count<1>(bars + i);
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
    ring.start();
    params.issue(0);
    params.issue(1);
  }
  // Every block of the cluster has started before block 0 writes into their shared memory
  // (distributed shared memory of a block that has not started is an illegal address).
  cluster.sync();
  unsigned target = static_cast<unsigned>(mailbox.served) + 1u;  // the query to wait for
  int layer_base = 0;
  for (;;) {
    if (rank == 0) {
      const long long deadline = global_timer_ns() + mailbox.idle_ns;
      unsigned long long word = 0, cells = 0;
      bool have = false, have_cells = tid != 0;
      int verdict;
      for (;;) {
        if (!have) {
          word = load_system_word(mailbox.in + tid);
          have = static_cast<unsigned>(word >> 32) == target;
        }
        if (!have_cells) {
          cells = load_system_word(mailbox.in + kTokens);
          have_cells = static_cast<unsigned>(cells >> 32) == target;
        }
        const bool leave =
            tid == 0 && (load_system_int(mailbox.stop) != 0 || global_timer_ns() > deadline);
        if (__syncthreads_and(have && have_cells)) {
          verdict = static_cast<int>(target & 0x7fffffffu);
          break;
        }
        if (__syncthreads_or(leave)) {
          verdict = -1;
          break;
        }
      }
      if (verdict >= 0)
        cluster.map_shared_rank(inbox, tid / M)[tid % M] =
            __uint_as_float(static_cast<unsigned>(word));
      if (tid == 0) {
        const int start = static_cast<int>(cells & 0xffffu);
        const int goal = static_cast<int>((cells >> 16) & 0xffffu);
        for (int b = 0; b < kTokens / M; ++b) {
          int* theirs = cluster.map_shared_rank(inbox_ints, b);
          theirs[0] = start;
          theirs[1] = goal;
          theirs[2] = verdict;
        }
      }
    }
    cluster.sync();  // the hand-over is visible to every block
    if (inbox_ints[2] < 0) break;
    const unsigned long long tag = static_cast<unsigned long long>(target) << 32;
    forward_pass<C, D, MT, W, false, true>(
        model, shared, layout, ring, params, layer_base, 0, inbox, 0, inbox_ints, inbox_ints + 1,
        [&](int j, float value) {
          store_system_word(mailbox.out + j, tag | __float_as_uint(value));
        });
    ++target;
    if (model.layers > 0) layer_base = (layer_base + model.layers) % (4 * model.layers);
  }
  // Leaving: no bulk copy may still be writing into this block's shared memory. Between queries
  // every ring slot and both parameter buffers have one fill in flight.
  for (int i = 0; streams && i < model.ring_slots; ++i) {
    ring.acquire();
    ring.release();
  }
  if (model.layers > 0) {
    params.wait(layer_base);
    params.wait(layer_base + 1);
  }
  __syncthreads();
  if (rank == 0 && tid == 0) store_release_system_int(mailbox.exited, mailbox.launch);
#endif
}

using Kernel = void (*)(FusedModel, const float*, const int*, const int*, float*);

// The instantiated (C, D, rows per block, warps per block) variants: 8 warps at 16 and 32 rows,
// 16 warps at 16 rows (at 32 rows the attention's fragments would not fit 128 registers).
#define RISKSTAR_FUSED_VARIANTS(X) \
  X(128, 32, 1, 8) X(128, 32, 2, 8) X(128, 64, 1, 8) X(128, 64, 2, 8) \
  X(256, 32, 1, 8) X(256, 32, 2, 8) X(256, 64, 1, 8) X(256, 64, 2, 8) \
  X(128, 32, 1, 16) X(128, 64, 1, 16) X(256, 32, 1, 16) X(256, 64, 1, 16)

// The stamped variant of each kernel (fused_phase_names) exists at 16 rows and 8 warps only, the
// shapes the engine picks by default.
template <int C, int D, int MT, int W>
Kernel stamped_kernel() {
  if constexpr (MT == 1 && W == kStripWarps) return fused_forward_kernel<C, D, MT, W, true>;
  return nullptr;
}

Kernel find_kernel(int channels, int head_dim, int rows, int warps, bool stamped = false) {
#define RISKSTAR_FUSED(C, D, MT, W) \
  if (channels == C && head_dim == D && rows == 16 * MT && warps == W) { \
    if (!stamped) return fused_forward_kernel<C, D, MT, W, false>; \
    return stamped_kernel<C, D, MT, W>(); \
  }
  RISKSTAR_FUSED_VARIANTS(RISKSTAR_FUSED)
#undef RISKSTAR_FUSED
  return nullptr;
}

using ResidentKernel = void (*)(FusedModel, FusedMailbox);

// The resident kernel's variants: every (C, D) of the 16-row, 8-warp kernel.
ResidentKernel find_resident_kernel(int channels, int head_dim) {
#define RISKSTAR_RESIDENT(C, D) \
  if (channels == C && head_dim == D) return fused_resident_kernel<C, D>;
  RISKSTAR_RESIDENT(128, 32) RISKSTAR_RESIDENT(128, 64) RISKSTAR_RESIDENT(256, 32)
  RISKSTAR_RESIDENT(256, 64)
#undef RISKSTAR_RESIDENT
  return nullptr;
}

int shared_bytes(int channels, int head_dim, int rows, int warps, int F, int ring_slots) {
#define RISKSTAR_FUSED(C, D, MT, W) \
  if (channels == C && head_dim == D && rows == 16 * MT && warps == W) \
    return block_layout<C, D, MT, W>(F, ring_slots).total;
  RISKSTAR_FUSED_VARIANTS(RISKSTAR_FUSED)
#undef RISKSTAR_FUSED
  return 0;
}
#undef RISKSTAR_FUSED_VARIANTS

cudaLaunchConfig_t launch_config(int rows, int warps, int batch, int shared, cudaStream_t stream,
                                 cudaLaunchAttribute* attribute) {
  cudaLaunchConfig_t config{};
  config.gridDim = dim3(static_cast<unsigned>(batch * (kTokens / rows)));
  config.blockDim = dim3(static_cast<unsigned>(warps * 32));
  config.dynamicSmemBytes = static_cast<size_t>(shared);
  config.stream = stream;
  attribute->id = cudaLaunchAttributeClusterDimension;
  attribute->val.clusterDim.x = static_cast<unsigned>(kTokens / rows);
  attribute->val.clusterDim.y = 1;
  attribute->val.clusterDim.z = 1;
  config.attrs = attribute;
  config.numAttrs = 1;
  return config;
}

// Sets the kernel's attributes and checks that one cluster of it fits on the device.
template <typename KernelPointer>
bool cluster_fits(KernelPointer kernel, int rows, int warps, int shared) {
  // The limit is the device's (not this model's size), so models of another d_ff that share the
  // kernel keep working.
  const int limit = current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin);
  if (shared > limit) return false;
  if (cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, limit) !=
      cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  if (kTokens / rows > 8 &&
      cudaFuncSetAttribute(kernel, cudaFuncAttributeNonPortableClusterSizeAllowed, 1) !=
          cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  cudaLaunchAttribute attribute{};
  cudaLaunchConfig_t config = launch_config(rows, warps, 1, shared, nullptr, &attribute);
  int clusters = 0;
  if (cudaOccupancyMaxActiveClusters(&clusters, kernel, &config) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  return clusters > 0;
}

// As many ring slots as fit beside the block's own buffers (at most kMaxRingSlots; fewer than 2
// cannot overlap a load with use: 0, and the kernel does not run).
int ring_slots_for(int channels, int head_dim, int rows, int warps, int F) {
  if (channels % 128 != 0 || F % 128 != 0) return 0;
  const int limit = current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin);
  const int base = shared_bytes(channels, head_dim, rows, warps, F, 0);
  if (base == 0) return 0;  // no such variant
  const int slots = std::min(kMaxRingSlots, (limit - align128(base)) / (kChunkBytes + 8));
  return slots >= 2 ? slots : 0;
}

// cluster_fits, asked once per kernel and shared-memory size (the attributes it sets stay set).
template <typename KernelPointer>
bool cluster_fits_once(KernelPointer kernel, int rows, int warps, int shared) {
  static std::mutex mutex;
  static std::map<std::pair<const void*, int>, bool> checked;
  std::lock_guard<std::mutex> lock(mutex);
  const auto key = std::make_pair(reinterpret_cast<const void*>(kernel), shared);
  auto found = checked.find(key);
  if (found == checked.end())
    found = checked.emplace(key, cluster_fits(kernel, rows, warps, shared)).first;
  return found->second;
}

// Whether the (rows, warps) variant runs this config here (attributes set, cluster checked once
// per variant and shared-memory size).
bool variant_fits(const TransformerConfig& config, int rows, int warps) {
  const int C = config.d_model, D = config.head_dim(), F = config.d_ff;
  Kernel kernel = find_kernel(C, D, rows, warps);
  const int slots = ring_slots_for(C, D, rows, warps, F);
  if (kernel == nullptr || slots == 0) return false;
  return cluster_fits_once(kernel, rows, warps, shared_bytes(C, D, rows, warps, F, slots));
}

int& fused_warps_setting() {
  static int warps = [] {
    const char* value = std::getenv("RISKSTAR_FUSED_WARPS");
    return value != nullptr && std::string(value) == "16" ? 16 : 8;
  }();
  return warps;
}

}  // namespace

void append_fused_weight_stream(const bf16* weight, int N, int K, std::vector<bf16>& stream) {
  if (N % 128 != 0 || K % 128 != 0)
    throw std::invalid_argument("append_fused_weight_stream: N and K must be multiples of 128");
  stream.reserve(stream.size() + static_cast<std::size_t>(N) * K);
  for (int group = 0; group < N / 128; ++group)
    for (int kb = 0; kb < K / 128; ++kb)
      for (int warp = 0; warp < kStripWarps; ++warp)
        for (int c = 0; c < 4; ++c)
          for (int t = 0; t < 2; ++t)
            for (int lane = 0; lane < 32; ++lane) {
              const int n = group * 128 + warp * 16 + t * 8 + lane / 4;
              const int k = kb * 128 + c * 32 + 8 * (lane % 4);
              const bf16* source = weight + static_cast<std::size_t>(n) * K + k;
              stream.insert(stream.end(), source, source + 8);
            }
}

void append_fused_layer_params(const FusedLayerParams& layer, int C, int F,
                               std::vector<unsigned char>& stream) {
  const std::size_t begin = stream.size();
  const auto append = [&](const void* values, std::size_t bytes) {
    const auto* p = static_cast<const unsigned char*>(values);
    stream.insert(stream.end(), p, p + bytes);
  };
  for (const float* v : {layer.ln1_weight, layer.ln1_bias, layer.ln2_weight, layer.ln2_bias,
                         layer.proj_bias, layer.fc2_bias})
    append(v, sizeof(float) * C);
  append(layer.qkv_bias, sizeof(bf16) * 3 * C);
  append(layer.fc1_bias, sizeof(bf16) * F);
  if (stream.size() - begin != static_cast<std::size_t>(fused_layer_params_bytes(C, F)))
    throw std::logic_error("append_fused_layer_params: the layout and its size disagree");
}

int fused_clusters_per_wave(const TransformerConfig& config, int rows_per_block, int warps) {
  if (!variant_fits(config, rows_per_block, warps)) return 0;
  const int C = config.d_model, D = config.head_dim(), F = config.d_ff;
  const int shared = shared_bytes(C, D, rows_per_block, warps, F,
                                  ring_slots_for(C, D, rows_per_block, warps, F));
  cudaLaunchAttribute attribute{};
  cudaLaunchConfig_t launch = launch_config(rows_per_block, warps, 1, shared, nullptr, &attribute);
  int clusters = 0;
  if (cudaOccupancyMaxActiveClusters(&clusters, find_kernel(C, D, rows_per_block, warps), &launch) !=
      cudaSuccess) {
    cudaGetLastError();
    return 0;
  }
  return clusters;
}

int fused_rows_for_batch(int batch, int clusters_of_16, int clusters_of_32) {
  if (clusters_of_16 <= 0) return 32;
  if (clusters_of_32 <= 0 || batch <= clusters_of_16) return 16;
  const long waves_16 = (batch + clusters_of_16 - 1) / clusters_of_16;
  const long waves_32 = (batch + clusters_of_32 - 1) / clusters_of_32;
  return waves_32 * 141 < waves_16 * 100 ? 32 : 16;
}

int fused_ring_slots(const TransformerConfig& config, int rows_per_block, int warps) {
  return ring_slots_for(config.d_model, config.head_dim(), rows_per_block, warps, config.d_ff);
}

int fused_rows_per_block(const TransformerConfig& config, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = reason;
    return 0;
  };
  if (config.input_kind != InputKind::cell) return fail("full input (the fused kernel is for cell input)");
  if (config.tokens() != kTokens) return fail("the fused kernel needs 256 tokens");
  const int C = config.d_model;
  if (C != 128 && C != 256) return fail("the fused kernel needs d_model 128 or 256");
  const int D = config.head_dim();
  if (D != 32 && D != 64) return fail("the fused kernel needs head width 32 or 64");
  if (config.d_ff % 128 != 0 || config.d_ff > 2048)
    return fail("the fused kernel needs d_ff a multiple of 128, at most 2048");
  if (current_device_attribute(cudaDevAttrComputeCapabilityMajor) < 9) return fail("the fused kernel needs compute capability 9.0 (clusters)");
  // 16 rows per block (a cluster of 16, non-portable) where the device schedules it, else 32.
  // RISKSTAR_FUSED_ROWS=32 asks for 32 (benchmarks compare the two).
  const char* forced = std::getenv("RISKSTAR_FUSED_ROWS");
  const bool only32 = forced != nullptr && std::string(forced) == "32";
  for (int rows : {16, 32}) {
    if (only32 && rows == 16) continue;
    if (variant_fits(config, rows, kStripWarps)) return rows;
  }
  return fail("no cluster of the fused kernel fits on this device");
}

int fused_warps_per_block(const TransformerConfig& config, int rows_per_block) {
  if (fused_warps_setting() == 2 * kStripWarps && variant_fits(config, rows_per_block, 2 * kStripWarps))
    return 2 * kStripWarps;
  return kStripWarps;
}

int set_fused_warps(int warps) {
  const int previous = fused_warps_setting();
  fused_warps_setting() = warps == 2 * kStripWarps ? warps : kStripWarps;
  return previous;
}

std::vector<std::string> fused_phase_names(int layers) {
  std::vector<std::string> names{"input stage + first LayerNorm"};
  for (int l = 0; l < layers; ++l)
    for (const char* phase : {"QKV", "K, V^T to L2", "cluster barrier", "attention", "proj",
                              "LayerNorm 2", "fc1", "fc2", "next LayerNorm"})
      names.push_back("layer " + std::to_string(l) + " " + phase);
  for (const char* phase : {"row sums + cluster barrier", "pooled mean + cluster barrier", "head"})
    names.emplace_back(phase);
  return names;
}

std::size_t fused_scratch_elements(int channels, int batch) {
  return static_cast<std::size_t>(batch) * 2 * 2 * kTokens * channels;
}

bool launch_fused_forward(const FusedModel& model, const float* risk, const int* start,
                          const int* goal, int batch, float* out, cudaStream_t stream) {
  const int D = model.channels / model.heads;
  const bool stamped = model.phase_clock != nullptr;
  Kernel kernel = find_kernel(model.channels, D, model.rows_per_block, model.warps, stamped);
  if (kernel == nullptr) return false;
  const int shared = shared_bytes(model.channels, D, model.rows_per_block, model.warps, model.d_ff,
                                  model.ring_slots);
  // The stamped variant's attributes (variant_fits has set the plain one's).
  if (stamped && !cluster_fits_once(kernel, model.rows_per_block, model.warps, shared)) return false;
  if (batch <= 0) return true;
  cudaLaunchAttribute attribute{};
  cudaLaunchConfig_t config =
      launch_config(model.rows_per_block, model.warps, batch, shared, stream, &attribute);
  if (cudaLaunchKernelEx(&config, kernel, model, risk, start, goal, out) != cudaSuccess) {
    cudaGetLastError();  // a launch-configuration error is not sticky: clear it
    return false;
  }
  return true;
}

// ---- the resident kernel's host side ----

namespace {

// The mailbox in mapped host memory: the query's words, the table's words and the two control
// words, each on its own cache lines (the device writes `out` and `exited` while the host writes
// `in` and `stop`).
constexpr std::size_t kMailboxIn = 0;                                    // T + 1 words
constexpr std::size_t kMailboxOut = align128((kTokens + 1) * 8);         // T words
constexpr std::size_t kMailboxStop = kMailboxOut + align128(kTokens * 8);
constexpr std::size_t kMailboxExited = kMailboxStop + 128;
constexpr std::size_t kMailboxBytes = kMailboxExited + 128;

// Host-side loads and stores of words the device reads or writes over the bus.
template <typename T>
T load_shared_word(const unsigned char* at) {
  return std::atomic_ref<T>(*reinterpret_cast<T*>(const_cast<unsigned char*>(at)))
      .load(std::memory_order_acquire);
}
template <typename T>
void store_shared_word(unsigned char* at, T value) {
  std::atomic_ref<T>(*reinterpret_cast<T*>(at)).store(value, std::memory_order_release);
}

std::string cuda_failure(const char* what, cudaError_t status) {
  return std::string("FusedResident: ") + what + ": " + cudaGetErrorString(status);
}
void check(cudaError_t status, const char* what) {
  if (status != cudaSuccess) throw std::runtime_error(cuda_failure(what, status));
}

}  // namespace

bool fused_resident_supports(const FusedModel& model) {
  if (model.rows_per_block != 16 || model.warps != kStripWarps || model.heads <= 0) return false;
  const int D = model.channels / model.heads;
  ResidentKernel kernel = find_resident_kernel(model.channels, D);
  if (kernel == nullptr || model.ring_slots < 2) return false;
  return cluster_fits_once(kernel, 16, kStripWarps,
                           shared_bytes(model.channels, D, 16, kStripWarps, model.d_ff,
                                        model.ring_slots));
}

FusedResident::FusedResident(const FusedModel& model, long long idle_us)
    : model_(model), idle_ns_(std::max(idle_us, 1LL) * 1000) {
  if (!fused_resident_supports(model))
    throw std::runtime_error("FusedResident: the resident kernel does not run this model here "
                             "(it needs the 16-row, 8-warp fused kernel and one cluster of 16)");
  const int D = model.channels / model.heads;
  shared_ = shared_bytes(model.channels, D, 16, kStripWarps, model.d_ff, model.ring_slots);
  check(cudaStreamCreateWithFlags(&stream_, cudaStreamNonBlocking), "stream");
  check(cudaHostAlloc(reinterpret_cast<void**>(&host_), kMailboxBytes, cudaHostAllocMapped),
        "mapped mailbox");
  std::memset(host_, 0, kMailboxBytes);
  unsigned char* device = nullptr;
  check(cudaHostGetDevicePointer(reinterpret_cast<void**>(&device), host_, 0), "mailbox pointer");
  device_.in = reinterpret_cast<const unsigned long long*>(device + kMailboxIn);
  device_.out = reinterpret_cast<unsigned long long*>(device + kMailboxOut);
  device_.stop = reinterpret_cast<const int*>(device + kMailboxStop);
  device_.exited = reinterpret_cast<int*>(device + kMailboxExited);
  device_.idle_ns = idle_ns_;
  // Its own K/V, so that nothing the engine runs on its streams meanwhile shares them.
  check(cudaMalloc(reinterpret_cast<void**>(&scratch_),
                   fused_scratch_elements(model.channels, 1) * sizeof(__nv_bfloat16)),
        "K/V scratch");
  model_.kv_scratch = scratch_;
  model_.phase_clock = nullptr;
}

FusedResident::~FusedResident() {
  try {
    stop();
  } catch (const std::exception&) {
    // A failed kernel: nothing is left to wait for, and a destructor does not throw.
  }
  if (scratch_ != nullptr) cudaFree(scratch_);
  if (host_ != nullptr) cudaFreeHost(host_);
  if (stream_ != nullptr) cudaStreamDestroy(stream_);
}

void FusedResident::reap() {
  check(cudaStreamSynchronize(stream_), "the kernel's last run");
  running_ = false;
}

bool FusedResident::has_exited() const {
  return load_shared_word<int>(host_ + kMailboxExited) == launches_;
}

void FusedResident::launch() {
  device_.launch = ++launches_;
  device_.served = served_;
  cudaLaunchAttribute attribute{};
  cudaLaunchConfig_t config = launch_config(16, kStripWarps, 1, shared_, stream_, &attribute);
  const int D = model_.channels / model_.heads;
  check(cudaLaunchKernelEx(&config, find_resident_kernel(model_.channels, D), model_, device_),
        "launch");
  running_ = true;
}

void FusedResident::begin(const float* risk, int start, int goal) {
  if (in_flight_) throw std::logic_error("FusedResident::begin: the last query was not finished");
  if (start < 0 || start >= kTokens || goal < 0 || goal >= kTokens)
    throw std::invalid_argument("FusedResident::begin: start " + std::to_string(start) +
                                " or goal " + std::to_string(goal) + " is off the 256 cells");
  if (running_ && has_exited()) reap();  // it waited idle_us and left
  if (!running_) launch();
  const unsigned long long tag = static_cast<unsigned long long>(static_cast<unsigned>(served_ + 1))
                                 << 32;
  for (int i = 0; i < kTokens; ++i) {
    unsigned bits;
    std::memcpy(&bits, risk + i, sizeof bits);
    store_shared_word<unsigned long long>(host_ + kMailboxIn + 8 * i, tag | bits);
  }
  const unsigned cells = static_cast<unsigned>(start) | (static_cast<unsigned>(goal) << 16);
  store_shared_word<unsigned long long>(host_ + kMailboxIn + 8 * kTokens, tag | cells);
  in_flight_ = true;
}

void FusedResident::finish(float* out) {
  if (!in_flight_) throw std::logic_error("FusedResident::finish: no query in flight");
  const unsigned query = static_cast<unsigned>(served_ + 1);
  const auto give_up = std::chrono::steady_clock::now() + std::chrono::seconds(10);
  int ready = 0;  // table words seen with this query's number
  for (long spin = 0;; ++spin) {
    while (ready < kTokens &&
           static_cast<unsigned>(load_shared_word<unsigned long long>(
               host_ + kMailboxOut + 8 * ready) >> 32) == query)
      ++ready;
    if (ready == kTokens) break;
    // It left at its idle deadline as the query came in: launch it again for the same query.
    if (has_exited()) {
      reap();
      launch();
      continue;
    }
    if (spin % 4096 == 4095) {
      const cudaError_t status = cudaStreamQuery(stream_);
      if (status != cudaSuccess && status != cudaErrorNotReady) {
        in_flight_ = running_ = false;
        throw std::runtime_error(cuda_failure("the kernel failed", status));
      }
      if (std::chrono::steady_clock::now() > give_up) {
        in_flight_ = false;
        throw std::runtime_error("FusedResident: no answer in 10 s (is the device busy?)");
      }
    }
  }
  for (int i = 0; i < kTokens; ++i) {
    const auto bits = static_cast<unsigned>(
        load_shared_word<unsigned long long>(host_ + kMailboxOut + 8 * i) & 0xffffffffu);
    std::memcpy(out + i, &bits, sizeof bits);
  }
  served_ = static_cast<int>(query);
  in_flight_ = false;
}

void FusedResident::stop() {
  if (!running_) return;
  store_shared_word<int>(host_ + kMailboxStop, 1);
  const cudaError_t status = cudaStreamSynchronize(stream_);
  store_shared_word<int>(host_ + kMailboxStop, 0);
  running_ = false;
  in_flight_ = false;
  check(status, "the kernel's run");
}

}  // namespace riskstar::cuda
