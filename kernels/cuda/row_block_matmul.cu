// The row-block matmul (see row_block_matmul.cuh). A block owns 64 rows x kColumns output
// columns and the whole of K: one consumer warpgroup (m64nNk16, both operands from shared
// memory) and a producer warp filling a ring of kRowStages slots with tensor copies, each slot
// one K step of 64 channels (the input's 64 x 64 box and the weight's kColumns x 64 box,
// 128-byte swizzled). A slot's "full" mbarrier counts its copies in, its "empty" one the consumer
// warps' release. Each K step is one commit group, drained before the slot is freed (a group left
// in flight across the loop's back edge makes ptxas serialise the products: norm_matmul.cu).
#include "kernels/cuda/row_block_matmul.cuh"

#include <cuda.h>
#include <cuda_bf16.h>
#include <cudaTypedefs.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <mutex>
#include <tuple>
#include <stdexcept>
#include <string>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/wgmma.cuh"
#include "kernels/cuda/wgmma_ss.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;

constexpr int kStepDepth = 64;  // channels a K step: one 128-byte swizzle row of bf16

struct Params {
  const void* bias;
  void* out;
  int rows, outputs, steps;  // steps: K steps of the whole product
  bool relu, accumulate;
};

// Device code for sm_90a only (the kernel's body is empty elsewhere).
#if RISKSTAR_HAS_WGMMA
// A K-major operand tile in shared memory as a 128-byte-swizzled tensor copy wrote it: row r's
// 64 channels in the 128 bytes at r * 128, eight-row groups 1024 bytes apart (the stride); the
// leading offset is unused for swizzled K-major layouts. Layout type 1: 128-byte swizzle.
__device__ __forceinline__ uint64_t swizzled_descriptor(uint32_t shared_address) {
  return static_cast<uint64_t>((shared_address >> 4) & 0x3FFFu) | (uint64_t{1} << 16) |
         (uint64_t{1024 >> 4} << 32) | (uint64_t{1} << 62);
}

__device__ __forceinline__ void prefetch_tensor_map(const CUtensorMap* map) {
  asm volatile("prefetch.tensormap [%0];\n" ::"l"(reinterpret_cast<uint64_t>(map)) : "memory");
}

__device__ __forceinline__ void tensor_copy_2d(uint32_t destination, const CUtensorMap* map,
                                               int inner, int outer, uint32_t barrier) {
  asm volatile(
      "cp.async.bulk.tensor.2d.shared::cluster.global.tile.mbarrier::complete_tx::bytes"
      " [%0], [%1, {%2, %3}], [%4];\n" ::"r"(destination),
      "l"(reinterpret_cast<uint64_t>(map)), "r"(inner), "r"(outer), "r"(barrier)
      : "memory");
}
#endif

// The weight's first slots go out before the grid wait. The epilogue works on the accumulators in
// registers: bias, ReLU or the residual (loaded before the products), stored straight to global
// memory.
constexpr int kBlockRows = 64;
constexpr int kRowStages = 8;
constexpr int kRowConsumerThreads = 128;
constexpr int kRowThreads = kRowConsumerThreads + 32;
constexpr uint32_t kRowInBoxBytes = kBlockRows * kStepDepth * sizeof(bf16);

#if RISKSTAR_HAS_WGMMA
// The producer's refills after the ring's first fill: K step i's weight box (the block's output
// columns from column0) and input box (its rows from row0) into slot i % kStages once every
// consumer warp has freed it.
template <int kStages, uint32_t kStageBytes>
__device__ __forceinline__ void refill_ring(uint32_t ring, uint64_t* full, uint64_t* empty,
                                            const CUtensorMap* in_map,
                                            const CUtensorMap* weight_map, int steps, int column0,
                                            int row0) {
  for (int i = kStages; i < steps; ++i) {
    const int s = i % kStages;
    mbarrier_wait_parity(empty + s, static_cast<uint32_t>(i / kStages - 1) & 1u);
    const uint32_t slot = ring + s * kStageBytes;
    arrive_expecting_bytes(full + s, kStageBytes);
    tensor_copy_2d(slot + kRowInBoxBytes, weight_map, i * kStepDepth, column0,
                   shared_address_of(full + s));
    tensor_copy_2d(slot, in_map, i * kStepDepth, row0, shared_address_of(full + s));
  }
}

// The consumer warpgroup's products over every K step, acc (64 x N) from zero: each slot as it
// fills, its commit group drained before the slot is freed.
template <int N, int kStages, uint32_t kStageBytes>
__device__ __forceinline__ void ring_products(float (&acc)[N / 8][4], uint32_t ring,
                                              uint64_t* full, uint64_t* empty, int steps,
                                              int lane) {
#pragma unroll
  for (int j = 0; j < N / 8; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[j][e] = 0.0f;
  for (int i = 0; i < steps; ++i) {
    const int s = i % kStages;
    mbarrier_wait_parity(full + s, static_cast<uint32_t>(i / kStages) & 1u);
    const uint32_t slot = ring + s * kStageBytes;
    wgmma_fence();
#pragma unroll
    for (int k = 0; k < kStepDepth / 16; ++k)
      wgmma_m64k16_ss<N>(acc, swizzled_descriptor(slot + 32 * k),
                         swizzled_descriptor(slot + kRowInBoxBytes + 32 * k), true);
    wgmma_commit();
    wgmma_wait<0>();
    wgmma_pin(acc);
    if (lane == 0) mbarrier_arrive_here(empty + s);
  }
}
#endif

template <int kColumns>
struct RowBlockLayout {
  static constexpr uint32_t weight_box = kColumns * kStepDepth * sizeof(bf16);
  static constexpr uint32_t stage = kRowInBoxBytes + weight_box;
  static constexpr uint32_t barriers = kRowStages * stage;
  static constexpr std::size_t shared = 1024 + barriers + 2 * kRowStages * sizeof(uint64_t);
  static_assert(weight_box % 1024 == 0, "128-byte swizzled boxes start on 1024-byte boundaries");
};

template <int kColumns, bool kF32Out>
__global__ void __launch_bounds__(kRowThreads, 1)
    row_block_matmul_kernel(const __grid_constant__ CUtensorMap in_map,
                            const __grid_constant__ CUtensorMap weight_map,
                            const __grid_constant__ Params p) {
#if RISKSTAR_HAS_WGMMA
  using Layout = RowBlockLayout<kColumns>;
  constexpr int kTiles = kColumns / 8;
  extern __shared__ unsigned char shared_raw[];
  const uint32_t raw_address = shared_address_of(shared_raw);
  const uint32_t pad = ((raw_address + 1023u) & ~1023u) - raw_address;
  unsigned char* shared = shared_raw + pad;
  const uint32_t ring = raw_address + pad;
  auto* full = reinterpret_cast<uint64_t*>(shared + Layout::barriers);
  uint64_t* empty = full + kRowStages;
  const int column0 = blockIdx.x * kColumns;
  const int row0 = blockIdx.y * kBlockRows;
  const int steps = p.steps;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;

  if (threadIdx.x == 0) {
    for (int s = 0; s < kRowStages; ++s) {
      mbarrier_init_count<1>(full + s);
      mbarrier_init_count<kRowConsumerThreads / 32>(empty + s);
    }
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
  }
  __syncthreads();

  if (warp == kRowConsumerThreads / 32) {
    if (lane == 0) {
      prefetch_tensor_map(&in_map);
      prefetch_tensor_map(&weight_map);
      const int ahead = min(steps, kRowStages);
      for (int i = 0; i < ahead; ++i) {
        const uint32_t slot = ring + i * Layout::stage;
        arrive_expecting_bytes(full + i, Layout::stage);
        tensor_copy_2d(slot + kRowInBoxBytes, &weight_map, i * kStepDepth, column0,
                       shared_address_of(full + i));
      }
      wait_for_previous_grid();
      for (int i = 0; i < ahead; ++i)
        tensor_copy_2d(ring + i * Layout::stage, &in_map, i * kStepDepth, row0,
                       shared_address_of(full + i));
      refill_ring<kRowStages, Layout::stage>(ring, full, empty, &in_map, &weight_map, steps,
                                             column0, row0);
    }
    return;
  }

  // Consumer lane 4 g + q of warp w: rows 16 w + g and + 8, columns 8 j + 2 q and + 1.
  const int g = lane >> 2, q = lane & 3;
  const int row_a = row0 + 16 * warp + g, row_b = row_a + 8;
  wait_for_previous_grid();  // out may be read (the residual add) and is written
  float2 bias[kTiles], residual_a[kTiles], residual_b[kTiles];
#pragma unroll
  for (int j = 0; j < kTiles; ++j) {
    const int column = column0 + 8 * j + 2 * q;
    bias[j] = residual_a[j] = residual_b[j] = make_float2(0.0f, 0.0f);
    if (column >= p.outputs) continue;  // outputs are a multiple of 8: both columns or neither
    if (p.bias != nullptr) {
      if constexpr (kF32Out) {
        bias[j] = *reinterpret_cast<const float2*>(static_cast<const float*>(p.bias) + column);
      } else {
        const uint32_t raw =
            *reinterpret_cast<const uint32_t*>(static_cast<const bf16*>(p.bias) + column);
        bias[j] = make_float2(low_bf16(raw), high_bf16(raw));
      }
    }
    if constexpr (kF32Out) {
      const auto* out = static_cast<const float*>(p.out);
      if (p.accumulate && row_a < p.rows)
        residual_a[j] =
            *reinterpret_cast<const float2*>(out + static_cast<long>(row_a) * p.outputs + column);
      if (p.accumulate && row_b < p.rows)
        residual_b[j] =
            *reinterpret_cast<const float2*>(out + static_cast<long>(row_b) * p.outputs + column);
    }
  }

  float acc[kTiles][4];
  ring_products<kColumns, kRowStages, Layout::stage>(acc, ring, full, empty, steps, lane);
  allow_next_grid();

#pragma unroll
  for (int j = 0; j < kTiles; ++j) {
    const int column = column0 + 8 * j + 2 * q;
    if (column >= p.outputs) continue;
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int row = half == 0 ? row_a : row_b;
      if (row >= p.rows) continue;
      float x = acc[j][2 * half] + bias[j].x, y = acc[j][2 * half + 1] + bias[j].y;
      if (p.relu) x = fmaxf(x, 0.0f), y = fmaxf(y, 0.0f);
      const long offset = static_cast<long>(row) * p.outputs + column;
      if constexpr (kF32Out) {
        const float2 r = half == 0 ? residual_a[j] : residual_b[j];  // zeros unless accumulating
        *reinterpret_cast<float2*>(static_cast<float*>(p.out) + offset) = make_float2(r.x + x, r.y + y);
      } else {
        *reinterpret_cast<uint32_t*>(static_cast<bf16*>(p.out) + offset) = pack_bf16(x, y);
      }
    }
  }
#else
  (void)in_map, (void)weight_map, (void)p;
  __trap();
#endif
}

// ---- The row-block matmul with the next LayerNorm in its epilogue (launch_row_block_norm) ----
// A block owns 64 rows and all C output columns (C = 128 or 256: the model's width), so every
// row is whole in its accumulators: x += in weight^T + bias, then LN(x) with the LayerNorm
// kernel's arithmetic (the mean, then the centred squares, in float32) as bf16 into `normed`
// (the next matmul's operand) or, for ln_f before the pool, into x itself. The residual rows
// come in by bulk copies after the grid wait, behind the input's first boxes, into rows padded by
// 8 floats (the accumulators' float2 reads of a warp's 8 rows then fall on distinct banks); the
// bias, gamma and beta, which are the model's, before it. No LayerNorm launch follows: its loads
// and stores were a kernel's whole critical path in the single-query graph (bench/HISTORY.md
// "v35"), and here the rows are already in registers.
constexpr int kNormStages = 3;

template <int C>
struct RowNormLayout {
  static constexpr uint32_t weight_box = C * kStepDepth * sizeof(bf16);
  static constexpr uint32_t stage = kRowInBoxBytes + weight_box;
  static constexpr int residual_stride = C + 8;  // floats
  static constexpr uint32_t residual = kNormStages * stage;
  static constexpr uint32_t vectors = residual + kBlockRows * residual_stride * sizeof(float);
  static constexpr uint32_t barriers = vectors + 3 * C * sizeof(float);  // bias, gamma, beta
  static constexpr std::size_t shared = 1024 + barriers + (2 * kNormStages + 2) * sizeof(uint64_t);
  static_assert(weight_box % 1024 == 0 && residual % 16 == 0 && vectors % 16 == 0,
                "boxes on 1024-byte boundaries, bulk copies on 16-byte ones");
};

struct NormParams {
  const float* bias;   // (C)
  const float* gamma;  // (C)
  const float* beta;   // (C)
  float* x;            // (rows, C): the residual stream, read and written
  bf16* normed;        // (rows, C), or nullptr: LN(x) replaces x
  float eps;
  int rows, steps;
};

#if RISKSTAR_HAS_WGMMA
// A bulk copy global -> shared counted by `bar`, whose expected bytes the caller has set.
__device__ __forceinline__ void bulk_copy(void* destination, const void* source, uint32_t bytes,
                                          uint64_t* bar) {
  asm volatile(
      "cp.async.bulk.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1], %2, [%3];\n"
      ::"r"(shared_address_of(destination)), "l"(source), "r"(bytes), "r"(shared_address_of(bar))
      : "memory");
}
#endif

template <int C>
__global__ void __launch_bounds__(kRowThreads, 1)
    row_block_norm_kernel(const __grid_constant__ CUtensorMap in_map,
                          const __grid_constant__ CUtensorMap weight_map,
                          const __grid_constant__ NormParams p) {
#if RISKSTAR_HAS_WGMMA
  using Layout = RowNormLayout<C>;
  constexpr int kTiles = C / 8;
  constexpr int RS = Layout::residual_stride;
  extern __shared__ unsigned char shared_raw[];
  const uint32_t raw_address = shared_address_of(shared_raw);
  const uint32_t pad = ((raw_address + 1023u) & ~1023u) - raw_address;
  unsigned char* shared = shared_raw + pad;
  const uint32_t ring = raw_address + pad;
  float* residual = reinterpret_cast<float*>(shared + Layout::residual);
  float* vectors = reinterpret_cast<float*>(shared + Layout::vectors);
  auto* full = reinterpret_cast<uint64_t*>(shared + Layout::barriers);
  uint64_t* empty = full + kNormStages;
  uint64_t* rows_in = empty + kNormStages;  // the residual rows
  uint64_t* vectors_in = rows_in + 1;       // bias, gamma and beta
  const int row0 = blockIdx.x * kBlockRows;
  const int rows_here = min(kBlockRows, p.rows - row0);
  const int steps = p.steps;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;

  if (threadIdx.x == 0) {
    for (int s = 0; s < kNormStages; ++s) {
      mbarrier_init_count<1>(full + s);
      mbarrier_init_count<kRowConsumerThreads / 32>(empty + s);
    }
    mbarrier_init_count<1>(rows_in);
    mbarrier_init_count<1>(vectors_in);
    asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
  }
  __syncthreads();

  if (warp == kRowConsumerThreads / 32) {
    if (lane == 0) {
      prefetch_tensor_map(&in_map);
      prefetch_tensor_map(&weight_map);
      arrive_expecting_bytes(vectors_in, 3 * C * sizeof(float));
      bulk_copy(vectors, p.bias, C * sizeof(float), vectors_in);
      bulk_copy(vectors + C, p.gamma, C * sizeof(float), vectors_in);
      bulk_copy(vectors + 2 * C, p.beta, C * sizeof(float), vectors_in);
      const int ahead = min(steps, kNormStages);
      for (int i = 0; i < ahead; ++i) {
        arrive_expecting_bytes(full + i, Layout::stage);
        tensor_copy_2d(ring + i * Layout::stage + kRowInBoxBytes, &weight_map, i * kStepDepth, 0,
                       shared_address_of(full + i));
      }
      wait_for_previous_grid();
      // The input's first boxes gate the products; the residual rows are needed after them.
      for (int i = 0; i < ahead; ++i)
        tensor_copy_2d(ring + i * Layout::stage, &in_map, i * kStepDepth, row0,
                       shared_address_of(full + i));
      arrive_expecting_bytes(rows_in, rows_here * C * sizeof(float));
      for (int r = 0; r < rows_here; ++r)
        bulk_copy(residual + r * RS, p.x + static_cast<long>(row0 + r) * C, C * sizeof(float),
                  rows_in);
      refill_ring<kNormStages, Layout::stage>(ring, full, empty, &in_map, &weight_map, steps, 0,
                                              row0);
    }
    return;
  }

  // Consumer lane 4 g + q of warp w: block rows 16 w + g and + 8, columns 8 j + 2 q and + 1; a
  // row's C values sit in the four lanes of a quad.
  const int g = lane >> 2, q = lane & 3;
  const int local_a = 16 * warp + g;  // and local_a + 8
  float acc[kTiles][4];
  ring_products<C, kNormStages, Layout::stage>(acc, ring, full, empty, steps, lane);
  allow_next_grid();

  mbarrier_wait_parity(vectors_in, 0);
  mbarrier_wait_parity(rows_in, 0);
  const float* bias = vectors;
  const float* gamma = vectors + C;
  const float* beta = vectors + 2 * C;
  // x + (acc + bias), the order of the residual add in the matmuls' epilogues; then its row sums.
  float sum[2] = {0.0f, 0.0f};
#pragma unroll
  for (int j = 0; j < kTiles; ++j) {
    const int column = 8 * j + 2 * q;
    const float2 b = *reinterpret_cast<const float2*>(bias + column);
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int row = local_a + 8 * half;
      const float2 r = *reinterpret_cast<const float2*>(residual + row * RS + column);
      acc[j][2 * half] = r.x + (acc[j][2 * half] + b.x);
      acc[j][2 * half + 1] = r.y + (acc[j][2 * half + 1] + b.y);
      sum[half] += acc[j][2 * half] + acc[j][2 * half + 1];
    }
  }
  float mean[2], inverse_std[2];
#pragma unroll
  for (int half = 0; half < 2; ++half) {
    mean[half] = group_sum<4>(sum[half]) / C;
    float squares = 0.0f;
#pragma unroll
    for (int j = 0; j < kTiles; ++j) {
      const float d0 = acc[j][2 * half] - mean[half], d1 = acc[j][2 * half + 1] - mean[half];
      squares += d0 * d0 + d1 * d1;
    }
    inverse_std[half] = rsqrtf(group_sum<4>(squares) / C + p.eps);
  }
  wait_for_previous_grid();  // x is written (the producer's wait already ordered this thread)
#pragma unroll
  for (int j = 0; j < kTiles; ++j) {
    const int column = 8 * j + 2 * q;
    const float2 w = *reinterpret_cast<const float2*>(gamma + column);
    const float2 b = *reinterpret_cast<const float2*>(beta + column);
#pragma unroll
    for (int half = 0; half < 2; ++half) {
      const int row = local_a + 8 * half;
      if (row >= rows_here) continue;
      const long offset = static_cast<long>(row0 + row) * C + column;
      const float v0 = acc[j][2 * half], v1 = acc[j][2 * half + 1];
      const float y0 = (v0 - mean[half]) * inverse_std[half] * w.x + b.x;
      const float y1 = (v1 - mean[half]) * inverse_std[half] * w.y + b.y;
      if (p.normed != nullptr) {
        *reinterpret_cast<float2*>(p.x + offset) = make_float2(v0, v1);
        *reinterpret_cast<uint32_t*>(p.normed + offset) = pack_bf16(y0, y1);
      } else {
        *reinterpret_cast<float2*>(p.x + offset) = make_float2(y0, y1);
      }
    }
  }
#else
  (void)in_map, (void)weight_map, (void)p;
  __trap();
#endif
}

PFN_cuTensorMapEncodeTiled_v12000 tensor_map_encoder() {
  static PFN_cuTensorMapEncodeTiled_v12000 encoder = [] {
    void* function = nullptr;
    cudaDriverEntryPointQueryResult found{};
    CUDA_CHECK(cudaGetDriverEntryPointByVersion("cuTensorMapEncodeTiled", &function, 12000,
                                                cudaEnableDefault, &found));
    if (found != cudaDriverEntryPointSuccess || function == nullptr)
      throw std::runtime_error("row-block matmul: the driver has no cuTensorMapEncodeTiled "
                               "(needs a CUDA 12 driver or newer)");
    return reinterpret_cast<PFN_cuTensorMapEncodeTiled_v12000>(function);
  }();
  return encoder;
}

// A bf16 (outer, inner) row-major matrix as boxes of (box_outer, 64) elements, 128-byte swizzled;
// out-of-range elements read as zeros.
CUtensorMap bf16_tensor_map(const void* data, int inner, int outer, int box_outer) {
  CUtensorMap map{};
  const cuuint64_t dims[2] = {static_cast<cuuint64_t>(inner), static_cast<cuuint64_t>(outer)};
  const cuuint64_t strides[1] = {static_cast<cuuint64_t>(inner) * sizeof(bf16)};
  const cuuint32_t box[2] = {kStepDepth, static_cast<cuuint32_t>(box_outer)};
  const cuuint32_t element_strides[2] = {1, 1};
  const CUresult result = tensor_map_encoder()(
      &map, CU_TENSOR_MAP_DATA_TYPE_BFLOAT16, 2, const_cast<void*>(data), dims, strides, box,
      element_strides, CU_TENSOR_MAP_INTERLEAVE_NONE, CU_TENSOR_MAP_SWIZZLE_128B,
      CU_TENSOR_MAP_L2_PROMOTION_L2_256B, CU_TENSOR_MAP_FLOAT_OOB_FILL_NONE);
  if (result != CUDA_SUCCESS)
    throw std::runtime_error("row-block matmul: cuTensorMapEncodeTiled failed with error " +
                             std::to_string(static_cast<int>(result)) + " for a " +
                             std::to_string(outer) + " x " + std::to_string(inner) + " operand");
  return map;
}

// The row-block matmul's tile widths, and the launch of one.
constexpr int kRowBlockColumns[] = {16, 32, 48, 64, 80, 96, 112, 128};

template <int kColumns, bool kF32Out>
void launch_row_blocks(const CUtensorMap& in_map, const CUtensorMap& weight_map,
                       const Params& params, int rows, cudaStream_t stream) {
  constexpr std::size_t shared = RowBlockLayout<kColumns>::shared;
  static const bool set = [] {
    CUDA_CHECK(cudaFuncSetAttribute(row_block_matmul_kernel<kColumns, kF32Out>,
                                    cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(shared)));
    return true;
  }();
  (void)set;
  const dim3 grid((params.outputs + kColumns - 1) / kColumns, (rows + kBlockRows - 1) / kBlockRows);
  launch_dependent(row_block_matmul_kernel<kColumns, kF32Out>, grid, kRowThreads, shared, stream,
                   in_map, weight_map, params);
}

template <bool kF32Out>
void launch_row_blocks_of_width(int columns, const CUtensorMap& in_map,
                                const CUtensorMap& weight_map, const Params& params, int rows,
                                cudaStream_t stream) {
  switch (columns) {
    case 16: return launch_row_blocks<16, kF32Out>(in_map, weight_map, params, rows, stream);
    case 32: return launch_row_blocks<32, kF32Out>(in_map, weight_map, params, rows, stream);
    case 48: return launch_row_blocks<48, kF32Out>(in_map, weight_map, params, rows, stream);
    case 64: return launch_row_blocks<64, kF32Out>(in_map, weight_map, params, rows, stream);
    case 80: return launch_row_blocks<80, kF32Out>(in_map, weight_map, params, rows, stream);
    case 96: return launch_row_blocks<96, kF32Out>(in_map, weight_map, params, rows, stream);
    case 112: return launch_row_blocks<112, kF32Out>(in_map, weight_map, params, rows, stream);
    case 128: return launch_row_blocks<128, kF32Out>(in_map, weight_map, params, rows, stream);
    default:
      throw std::invalid_argument("row-block matmul: no tile of " + std::to_string(columns) +
                                  " columns (16 to 128, multiples of 16)");
  }
}

void check_operands(const RowBlockMatmulArgs& args) {
  std::string why;
  if (!row_block_matmul_supports(args.in_features, args.out_features, &why))
    throw std::invalid_argument(why);
  const bool f32_out = args.out_type == ElementType::f32;
  const std::string name = "row-block matmul";
  if (args.in == nullptr || args.weight == nullptr || args.out == nullptr ||
      (args.epilogue != GemmEpilogue::none && args.bias == nullptr))
    throw std::invalid_argument(name + ": in, weight, out and (with a bias epilogue) bias are all "
                                       "needed");
  if (args.accumulate && !f32_out)
    throw std::invalid_argument(name + ": accumulate needs a float32 output");
  if (args.epilogue == GemmEpilogue::bias_relu && f32_out)
    throw std::invalid_argument(name + ": ReLU needs a bf16 output");
  const auto aligned = [](const void* p, std::uintptr_t bytes) {
    return reinterpret_cast<std::uintptr_t>(p) % bytes == 0;
  };
  if (!aligned(args.in, 16) || !aligned(args.weight, 16) || !aligned(args.out, 16) ||
      (args.bias != nullptr && !aligned(args.bias, 16)))
    throw std::invalid_argument(name + ": every operand must be 16-byte aligned");
  if (args.rows < 0) throw std::invalid_argument(name + ": negative rows");
}

}  // namespace

bool row_block_matmul_supports(int in_features, int out_features, std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "row-block matmul: " + reason;
    return false;
  };
  if (in_features <= 0 || in_features % 8 != 0 || out_features <= 0 || out_features % 8 != 0)
    return fail(std::to_string(in_features) + " -> " + std::to_string(out_features) +
                " features (both must be positive multiples of 8)");
  if (!wgmma_compiled_for_current_device())
    return fail("needs a compute capability 9.0 device and a build for sm_90a "
                "(CMAKE_CUDA_ARCHITECTURES with 90a)");
  return true;
}

int row_block_matmul_columns(int rows, int out_features) {
  const int multiprocessors = current_device_attribute(cudaDevAttrMultiProcessorCount);
  const int row_blocks = (rows + kBlockRows - 1) / kBlockRows;
  int best = kRowBlockColumns[0];
  long best_cost = -1;
  for (int columns : kRowBlockColumns) {
    // A block reads (64 + columns) rows of K; the busiest multiprocessor takes ceil(blocks / SMs).
    const long blocks = static_cast<long>(row_blocks) * ((out_features + columns - 1) / columns);
    const long cost = ((blocks + multiprocessors - 1) / multiprocessors) * (kBlockRows + columns);
    if (best_cost < 0 || cost <= best_cost) best = columns, best_cost = cost;
  }
  return best;
}

void launch_row_block_matmul(const RowBlockMatmulArgs& args, cudaStream_t stream) {
  check_operands(args);
  const int columns =
      args.columns > 0 ? args.columns : row_block_matmul_columns(args.rows, args.out_features);
  if (args.rows == 0) return;
  const CUtensorMap in_map = bf16_tensor_map(args.in, args.in_features, args.rows, kBlockRows);
  const CUtensorMap weight_map =
      bf16_tensor_map(args.weight, args.in_features, args.out_features, columns);
  Params params{};
  params.bias = args.epilogue == GemmEpilogue::none ? nullptr : args.bias;
  params.out = args.out;
  params.rows = args.rows;
  params.outputs = args.out_features;
  params.steps = (args.in_features + kStepDepth - 1) / kStepDepth;
  params.relu = args.epilogue == GemmEpilogue::bias_relu;
  params.accumulate = args.accumulate;
  if (args.out_type == ElementType::f32)
    launch_row_blocks_of_width<true>(columns, in_map, weight_map, params, args.rows, stream);
  else
    launch_row_blocks_of_width<false>(columns, in_map, weight_map, params, args.rows, stream);
}

namespace {

template <int C>
void launch_row_block_norm_of_width(const CUtensorMap& in_map, const CUtensorMap& weight_map,
                                    const NormParams& params, cudaStream_t stream) {
  constexpr std::size_t shared = RowNormLayout<C>::shared;
  static const bool set = [] {
    CUDA_CHECK(cudaFuncSetAttribute(row_block_norm_kernel<C>,
                                    cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(shared)));
    return true;
  }();
  (void)set;
  const dim3 grid((params.rows + kBlockRows - 1) / kBlockRows);
  launch_dependent(row_block_norm_kernel<C>, grid, kRowThreads, shared, stream, in_map,
                   weight_map, params);
}

}  // namespace

bool row_block_norm_supports(int in_features, int channels, std::string* why) {
  if (!row_block_matmul_supports(in_features, channels, why)) return false;
  if (channels != 128 && channels != 256) {
    if (why != nullptr)
      *why = "row-block matmul with LayerNorm: d_model " + std::to_string(channels) +
             " (it takes 128 or 256: a row block's whole rows)";
    return false;
  }
  return true;
}

void launch_row_block_norm(const RowBlockNormArgs& args, cudaStream_t stream) {
  std::string why;
  if (!row_block_norm_supports(args.in_features, args.channels, &why))
    throw std::invalid_argument(why);
  const auto aligned = [](const void* p) { return reinterpret_cast<std::uintptr_t>(p) % 16 == 0; };
  if (args.in == nullptr || args.weight == nullptr || args.bias == nullptr || args.x == nullptr ||
      args.gamma == nullptr || args.beta == nullptr)
    throw std::invalid_argument("row-block matmul with LayerNorm: in, weight, bias, x, gamma and "
                                "beta are all needed");
  if (!aligned(args.in) || !aligned(args.weight) || !aligned(args.bias) || !aligned(args.x) ||
      !aligned(args.gamma) || !aligned(args.beta) ||
      (args.normed != nullptr && !aligned(args.normed)))
    throw std::invalid_argument("row-block matmul with LayerNorm: every operand must be 16-byte "
                                "aligned");
  if (args.rows < 0) throw std::invalid_argument("row-block matmul with LayerNorm: negative rows");
  if (args.rows == 0) return;
  const CUtensorMap in_map = bf16_tensor_map(args.in, args.in_features, args.rows, kBlockRows);
  const CUtensorMap weight_map =
      bf16_tensor_map(args.weight, args.in_features, args.channels, args.channels);
  NormParams params{};
  params.bias = args.bias;
  params.gamma = args.gamma;
  params.beta = args.beta;
  params.x = args.x;
  params.normed = static_cast<bf16*>(args.normed);
  params.eps = args.eps;
  params.rows = args.rows;
  params.steps = (args.in_features + kStepDepth - 1) / kStepDepth;
  if (args.channels == 128)
    launch_row_block_norm_of_width<128>(in_map, weight_map, params, stream);
  else
    launch_row_block_norm_of_width<256>(in_map, weight_map, params, stream);
}

namespace {

// Median-free minimum of three replays of a graph of kChoiceLaunches launches: the device time
// of one launch as the single-query graph sees it.
constexpr int kChoiceLaunches = 10;

template <typename Enqueue>
float graph_launch_us(cudaStream_t timing, Enqueue enqueue) {
  cudaGraph_t graph = nullptr;
  cudaGraphExec_t replay = nullptr;
  CUDA_CHECK(cudaStreamBeginCapture(timing, cudaStreamCaptureModeThreadLocal));
  for (int i = 0; i < kChoiceLaunches; ++i) enqueue();
  CUDA_CHECK(cudaStreamEndCapture(timing, &graph));
  CUDA_CHECK(cudaGraphInstantiate(&replay, graph, 0));
  CUDA_CHECK(cudaGraphDestroy(graph));
  cudaEvent_t begin = nullptr, end = nullptr;
  CUDA_CHECK(cudaEventCreate(&begin));
  CUDA_CHECK(cudaEventCreate(&end));
  CUDA_CHECK(cudaGraphLaunch(replay, timing));  // the first replay uploads the graph
  float best = 0.0f;
  for (int run = 0; run < 3; ++run) {
    CUDA_CHECK(cudaEventRecord(begin, timing));
    CUDA_CHECK(cudaGraphLaunch(replay, timing));
    CUDA_CHECK(cudaEventRecord(end, timing));
    CUDA_CHECK(cudaEventSynchronize(end));
    float ms = 0.0f;
    CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
    if (run == 0 || ms < best) best = ms;
  }
  CUDA_CHECK(cudaEventDestroy(begin));
  CUDA_CHECK(cudaEventDestroy(end));
  CUDA_CHECK(cudaGraphExecDestroy(replay));
  return best * 1e3f / kChoiceLaunches;
}

using ChoiceKey = std::tuple<int, int, int, int, int, int, bool, bool>;

}  // namespace

int row_block_matmul_choice(const RowBlockMatmulArgs& args, LtGemm& lt, void* lt_workspace,
                            cudaStream_t stream) {
  static std::mutex mutex;
  static std::map<ChoiceKey, int> known;
  int device = 0;
  CUDA_CHECK(cudaGetDevice(&device));
  const ChoiceKey key{device,
                      args.rows,
                      args.in_features,
                      args.out_features,
                      static_cast<int>(args.out_type),
                      static_cast<int>(args.epilogue),
                      args.accumulate,
                      args.bias != nullptr};
  std::lock_guard<std::mutex> lock(mutex);
  const auto found = known.find(key);
  if (found != known.end()) return found->second;
  if (args.rows == 0) return 0;

  CUDA_CHECK(cudaStreamSynchronize(stream));  // the inputs may still be on their way
  cudaStream_t timing = nullptr;
  CUDA_CHECK(cudaStreamCreateWithFlags(&timing, cudaStreamNonBlocking));
  const std::size_t out_bytes = static_cast<std::size_t>(args.rows) * args.out_features *
                                (args.out_type == ElementType::f32 ? sizeof(float) : sizeof(bf16));
  void* scratch = nullptr;
  CUDA_CHECK(cudaMalloc(&scratch, out_bytes));
  CUDA_CHECK(cudaMemsetAsync(scratch, 0, out_bytes, timing));
  RowBlockMatmulArgs scratch_args = args;
  scratch_args.out = scratch;
  const auto run_lt = [&] {
    lt.run(ElementType::bf16, args.out_type, args.in, args.weight, args.bias, scratch, args.rows,
           args.in_features, args.out_features, args.epilogue, timing, args.accumulate,
           lt_workspace);
  };
  run_lt();  // cuBLASLt picks its algorithm for the shape first (not capturable)
  CUDA_CHECK(cudaStreamSynchronize(timing));
  const float lt_us = graph_launch_us(timing, run_lt);
  int chosen = 0;
  float best_us = lt_us;
  std::string report;
  for (int columns : kRowBlockColumns) {
    scratch_args.columns = columns;
    launch_row_block_matmul(scratch_args, timing);  // the kernel sets its attributes first
    CUDA_CHECK(cudaStreamSynchronize(timing));
    const float us =
        graph_launch_us(timing, [&] { launch_row_block_matmul(scratch_args, timing); });
    report += " " + std::to_string(columns) + ": " + std::to_string(us).substr(0, 5);
    if (us < best_us) best_us = us, chosen = columns;
  }
  CUDA_CHECK(cudaFree(scratch));
  CUDA_CHECK(cudaStreamDestroy(timing));
  const char* setting = std::getenv("RISKSTAR_LT_REPORT");
  if (setting != nullptr && std::string(setting) == "1")
    std::fprintf(stderr, "row-block matmul %d x %d -> %d: cuBLASLt %.2f us; widths%s: %s\n",
                 args.rows, args.in_features, args.out_features, lt_us, report.c_str(),
                 chosen > 0 ? ("row-block " + std::to_string(chosen)).c_str() : "cuBLASLt");
  known.emplace(key, chosen);
  return chosen;
}

}  // namespace riskstar::cuda
