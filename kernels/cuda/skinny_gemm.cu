// The few-row projection kernel (see skinny_gemm.cuh). A block of 8 warps takes 128 rows x NT
// columns of the output and a contiguous share of the contraction's 32-wide chunks: the chunks of
// its input rows and weight rows arrive through a kStages-slot cp.async ring, and warp w
// multiplies rows 16 w .. + 15 against all NT columns (mma.sync m16n8k16, float32 accumulation).
// With split > 1 (sm_90) the `split` blocks of a tile are one cluster: each leaves its partial
// sums in its shared memory, and block r adds rows r 128/split .. of all of them, rank by rank,
// then applies the epilogue. No atomics: repeated runs are bit-identical.
#include "kernels/cuda/skinny_gemm.cuh"

#include <cooperative_groups.h>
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
constexpr int kTileRows = 16 * kWarps;  // 128
constexpr int kChunk = 32;              // contraction elements a ring slot
constexpr int kStride = kChunk + 8;     // padded row: conflict-free ldmatrix rows
constexpr int kStages = 4;
constexpr int kMaxRows = 2048;

template <int NT>
constexpr std::size_t kSlotElements = static_cast<std::size_t>(kTileRows + NT) * kStride;
template <int NT>
constexpr std::size_t kSharedBytes = sizeof(bf16) * kStages * kSlotElements<NT>;
// The partial sums of a tile (float32, rows x NT) reuse the ring once the products are done.
static_assert(sizeof(float) * kTileRows * 64 <= kSharedBytes<64>, "partials fit the ring");
static_assert(sizeof(float) * kTileRows * 32 <= kSharedBytes<32>, "partials fit the ring");

struct Args {
  const bf16* in;
  const bf16* weight;
  const void* bias;
  void* out;
  int rows, K, N;
  int epilogue;  // GemmEpilogue
  bool accumulate;
};

template <typename OutT>
__device__ __forceinline__ float bias_value(const void* bias, int col) {
  if constexpr (sizeof(OutT) == 2) return __bfloat162float(static_cast<const bf16*>(bias)[col]);
  else return static_cast<const float*>(bias)[col];
}

// Two adjacent outputs (row, col .. col + 1) from their sums: bias, ReLU, then store or add.
template <typename OutT>
__device__ __forceinline__ void finish_pair(const Args& a, long row, int col, float low,
                                            float high) {
  if (a.epilogue != static_cast<int>(GemmEpilogue::none)) {
    low += bias_value<OutT>(a.bias, col);
    high += bias_value<OutT>(a.bias, col + 1);
  }
  if (a.epilogue == static_cast<int>(GemmEpilogue::bias_relu)) {
    low = fmaxf(low, 0.0f);
    high = fmaxf(high, 0.0f);
  }
  OutT* out = static_cast<OutT*>(a.out) + row * a.N + col;
  if constexpr (sizeof(OutT) == 2) {
    __nv_bfloat162* pair = reinterpret_cast<__nv_bfloat162*>(out);
    if (a.accumulate) {
      const float2 old = __bfloat1622float2(*pair);
      low += old.x;
      high += old.y;
    }
    *pair = __floats2bfloat162_rn(low, high);
  } else {
    float2* pair = reinterpret_cast<float2*>(out);
    if (a.accumulate) {
      const float2 old = *pair;
      low += old.x;
      high += old.y;
    }
    *pair = make_float2(low, high);
  }
}

template <int NT, int SPLIT, typename OutT>
__global__ void __launch_bounds__(kThreads) skinny_gemm_kernel(Args a) {
  extern __shared__ __align__(16) unsigned char shared_bytes[];
  bf16* ring = reinterpret_cast<bf16*>(shared_bytes);
  const int thread = threadIdx.x, warp = thread >> 5, lane = thread & 31;
  const int g = lane >> 2, q = lane & 3;
  const int n0 = blockIdx.x * NT;
  const long m0 = static_cast<long>(blockIdx.y) * kTileRows;
  const int chunks = a.K / kChunk;
  const int c_begin = static_cast<int>(blockIdx.z) * chunks / SPLIT;
  const int c_end = (static_cast<int>(blockIdx.z) + 1) * chunks / SPLIT;

  // Chunk c into slot s: 128 input rows (zeros past `rows`), then NT weight rows.
  const auto stage = [&](int s, int c) {
    bf16* slot = ring + s * kSlotElements<NT>;
    const int k0 = c * kChunk;
    for (int idx = thread; idx < (kTileRows + NT) * (kChunk / 8); idx += kThreads) {
      const int r = idx / (kChunk / 8), k = (idx - r * (kChunk / 8)) * 8;
      if (r < kTileRows) {
        const long row = m0 + r;
        const bool valid = row < a.rows;
        cp_async_16_or_zero(slot + r * kStride + k, a.in + (valid ? row * a.K + k0 + k : 0), valid);
      } else {
        const long n = n0 + (r - kTileRows);
        cp_async_16(slot + r * kStride + k, a.weight + n * a.K + k0 + k);
      }
    }
  };
  for (int s = 0; s < kStages - 1; ++s) {
    if (c_begin + s < c_end) stage(s, c_begin + s);
    cp_async_commit();
  }

  float acc[NT / 8][4];
#pragma unroll
  for (int n = 0; n < NT / 8; ++n)
#pragma unroll
    for (int e = 0; e < 4; ++e) acc[n][e] = 0.0f;
  for (int c = c_begin; c < c_end; ++c) {
    const int i = c - c_begin;
    cp_async_wait<kStages - 2>();
    __syncthreads();  // chunk c has landed, and every warp is done with the slot refilled next
    if (c + kStages - 1 < c_end) stage((i + kStages - 1) % kStages, c + kStages - 1);
    cp_async_commit();
    const bf16* slot = ring + (i % kStages) * kSlotElements<NT>;
    const bf16* weights = slot + kTileRows * kStride;
#pragma unroll
    for (int ks = 0; ks < kChunk / 16; ++ks) {
      uint32_t frag[4];
      load_a_fragment(frag, slot, kStride, 16 * warp, ks * 16, lane);
#pragma unroll
      for (int n = 0; n < NT / 8; n += 2) {
        uint32_t b[4];
        load_b_pair(b, weights, kStride, n * 8, ks * 16, lane);
        mma_16816(acc[n], frag, b[0], b[1]);
        mma_16816(acc[n + 1], frag, b[2], b[3]);
      }
    }
  }

  if constexpr (SPLIT == 1) {
#pragma unroll
    for (int n = 0; n < NT / 8; ++n)
#pragma unroll
      for (int h = 0; h < 2; ++h) {
        const long row = m0 + 16 * warp + g + 8 * h;
        if (row < a.rows) finish_pair<OutT>(a, row, n0 + n * 8 + 2 * q, acc[n][2 * h], acc[n][2 * h + 1]);
      }
  } else {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
    namespace cg = cooperative_groups;
    cg::cluster_group cluster = cg::this_cluster();
    cp_async_wait<0>();
    __syncthreads();  // the ring is free: it holds the partial sums now
    float* partial = reinterpret_cast<float*>(shared_bytes);
#pragma unroll
    for (int n = 0; n < NT / 8; ++n)
#pragma unroll
      for (int h = 0; h < 2; ++h)
        *reinterpret_cast<float2*>(partial + (16 * warp + g + 8 * h) * NT + n * 8 + 2 * q) =
            make_float2(acc[n][2 * h], acc[n][2 * h + 1]);
    cluster.sync();  // every block's partials are visible to the cluster
    const int rank = static_cast<int>(cluster.block_rank());
    constexpr int kRowsEach = kTileRows / SPLIT;
    for (int idx = thread; idx < kRowsEach * (NT / 2); idx += kThreads) {
      const int r = rank * kRowsEach + idx / (NT / 2);
      const int col = (idx % (NT / 2)) * 2;
      float low = 0.0f, high = 0.0f;
#pragma unroll
      for (int s = 0; s < SPLIT; ++s) {
        const float2 p =
            *reinterpret_cast<const float2*>(cluster.map_shared_rank(partial, s) + r * NT + col);
        low += p.x;
        high += p.y;
      }
      const long row = m0 + r;
      if (row < a.rows) finish_pair<OutT>(a, row, n0 + col, low, high);
    }
    cluster.sync();  // no block leaves while another still reads its partials
#else
    __trap();  // split variants are offered on sm_90 only
#endif
  }
}

template <int NT, int SPLIT, typename OutT>
void launch_variant(const Args& args, cudaStream_t stream) {
  const auto kernel = skinny_gemm_kernel<NT, SPLIT, OutT>;
  static const bool prepared = [&] {
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(kSharedBytes<NT>)));
    return true;
  }();
  (void)prepared;
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(args.N / NT, (args.rows + kTileRows - 1) / kTileRows, SPLIT);
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = kSharedBytes<NT>;
  config.stream = stream;
  cudaLaunchAttribute cluster = {};
  cluster.id = cudaLaunchAttributeClusterDimension;
  cluster.val.clusterDim.x = 1;
  cluster.val.clusterDim.y = 1;
  cluster.val.clusterDim.z = SPLIT;
  config.attrs = &cluster;
  config.numAttrs = SPLIT > 1 ? 1 : 0;
  CUDA_CHECK(cudaLaunchKernelEx(&config, kernel, args));
}

template <typename OutT>
void launch_typed(const SkinnyVariant& v, const Args& args, cudaStream_t stream) {
#define RISKSTAR_SKINNY(NT, SPLIT) \
  if (v.n_tile == NT && v.split == SPLIT) return launch_variant<NT, SPLIT, OutT>(args, stream)
  RISKSTAR_SKINNY(32, 1);
  RISKSTAR_SKINNY(32, 2);
  RISKSTAR_SKINNY(32, 4);
  RISKSTAR_SKINNY(64, 1);
  RISKSTAR_SKINNY(64, 2);
  RISKSTAR_SKINNY(64, 4);
#undef RISKSTAR_SKINNY
  throw std::invalid_argument("skinny matmul: no variant " + std::to_string(v.n_tile) + " x split " +
                              std::to_string(v.split));
}

bool aligned16(const void* p) { return reinterpret_cast<std::uintptr_t>(p) % 16 == 0; }

}  // namespace

std::vector<SkinnyVariant> skinny_gemm_variants(ElementType in_type, int rows, int in_features,
                                                int out_features, const void* in,
                                                const void* weight, const void* out) {
  std::vector<SkinnyVariant> variants;
  if (in_type != ElementType::bf16 || rows < 1 || rows > kMaxRows || in_features % kChunk != 0 ||
      out_features % 32 != 0 || in_features < kChunk || !aligned16(in) || !aligned16(weight) ||
      !aligned16(out))
    return variants;
  const int major = current_device_attribute(cudaDevAttrComputeCapabilityMajor);
  if (major < 8) return variants;
  const int chunks = in_features / kChunk;
  for (int n_tile : {32, 64}) {
    if (out_features % n_tile != 0) continue;
    for (int split : {1, 2, 4}) {
      // Each block keeps at least two chunks; clusters need sm_90.
      if (split > 1 && (major < 9 || chunks < 2 * split)) continue;
      variants.push_back({n_tile, split});
    }
  }
  return variants;
}

void launch_skinny_gemm(const SkinnyVariant& variant, ElementType out_type, const void* in,
                        const void* weight, const void* bias, void* out, int rows,
                        int in_features, int out_features, GemmEpilogue epilogue, bool accumulate,
                        cudaStream_t stream) {
  if (epilogue != GemmEpilogue::none && bias == nullptr)
    throw std::invalid_argument("skinny matmul: a bias epilogue without a bias");
  const Args args{static_cast<const bf16*>(in), static_cast<const bf16*>(weight), bias, out,
                  rows, in_features, out_features, static_cast<int>(epilogue), accumulate};
  if (out_type == ElementType::bf16) launch_typed<bf16>(variant, args, stream);
  else launch_typed<float>(variant, args, stream);
}

}  // namespace riskstar::cuda
