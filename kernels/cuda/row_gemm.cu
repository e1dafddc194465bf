// The row GEMM (see row_gemm.cuh): one block of 4 warps per (BM x BN) output tile, the weight
// tiles (BN x 64) streamed through a 4-stage cp.async ring, A either streamed alongside (BM x 64
// tiles) or, with the LayerNorm prologue, normalised once into a (BM x K) bf16 panel that stays in
// shared memory. Operand fragments come from ldmatrix, products from mma.sync m16n8k16 (bf16 in,
// float32 accumulate); every output element is written by exactly one thread, in a fixed order:
// repeated runs are bit-identical.
#include "kernels/cuda/row_gemm.cuh"

#include <cuda_bf16.h>

#include <cstdint>
#include <stdexcept>
#include <string>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.cuh"
#include "kernels/cuda/device_math.cuh"

namespace riskstar::cuda {
namespace {

using bf16 = __nv_bfloat16;

constexpr int kThreads = 128;  // 4 warps as 2 x 2 over the tile
constexpr int kStages = 4;     // K = 256 (most of the compact model's matmuls) is in flight at once
constexpr int kTileK = 64;
constexpr int kTileStride = kTileK + 8;  // + 16 bytes: ldmatrix rows fall on distinct banks
constexpr int kMaxLayerNormK = 512;

constexpr std::size_t shared_bytes(int tile_rows, int tile_cols, bool layernorm, int in_features) {
  const std::size_t weights = sizeof(bf16) * kStages * tile_cols * kTileStride;
  if (!layernorm) return weights + sizeof(bf16) * kStages * tile_rows * kTileStride;
  return weights + sizeof(bf16) * tile_rows * (in_features + 8) +
         sizeof(float) * tile_rows * in_features;
}

// Warp (wr, wc) owns rows [wr BM/2, (wr+1) BM/2) and columns [wc BN/2, (wc+1) BN/2) of the tile:
// MT m16 tiles by NT n8 tiles of accumulators.
template <int BM, int BN, bool kLayerNorm, RowGemmEpilogue kEpilogue>
__global__ void __launch_bounds__(kThreads) row_gemm_kernel(RowGemmArgs args) {
  constexpr int WM = BM / 2, WN = BN / 2;
  constexpr int MT = WM / 16, NT = WN / 8;
  static_assert(MT >= 1 && NT % 2 == 0, "warp tile: whole m16 tiles, pairs of n8 tiles");
  extern __shared__ __align__(16) unsigned char shared_raw[];
  const int K = args.in_features;
  const int N = args.out_features;
  const int row0 = blockIdx.y * BM;
  const int col0 = blockIdx.x * BN;
  const int tiles_k = K / kTileK;
  const int warp = threadIdx.x >> 5;
  const int lane = threadIdx.x & 31;

  bf16* weight_stages = reinterpret_cast<bf16*>(shared_raw);  // [stage][BN][kTileStride]
  bf16* a_smem = weight_stages + kStages * BN * kTileStride;
  // Without LayerNorm: [stage][BM][kTileStride]; with it: the (BM, K + 8) panel, then x (BM, K).
  const int panel_stride = K + 8;

  auto load_weight_tile = [&](int stage, int tile) {
    bf16* dst = weight_stages + stage * BN * kTileStride;
    const bf16* src = args.weight + static_cast<long>(col0) * K + tile * kTileK;
    for (int i = threadIdx.x; i < BN * (kTileK / 8); i += kThreads) {
      const int r = i / (kTileK / 8), c = (i % (kTileK / 8)) * 8;
      cp_async_16(dst + r * kTileStride + c, src + static_cast<long>(r) * K + c);
    }
  };
  auto load_a_tile = [&](int stage, int tile) {
    bf16* dst = a_smem + stage * BM * kTileStride;
    const bf16* src = args.a + static_cast<long>(row0) * K + tile * kTileK;
    for (int i = threadIdx.x; i < BM * (kTileK / 8); i += kThreads) {
      const int r = i / (kTileK / 8), c = (i % (kTileK / 8)) * 8;
      cp_async_16(dst + r * kTileStride + c, src + static_cast<long>(r) * K + c);
    }
  };

  // Weights are never written by a kernel: their first stages load before the wait, overlapping
  // the previous kernel's tail. One group for all of them (it completes before A's groups).
  for (int s = 0; s < kStages - 1; ++s)
    if (s < tiles_k) load_weight_tile(s, s);
  cp_async_commit();
  wait_for_previous_kernel();
  allow_next_kernel();

  if constexpr (kLayerNorm) {
    float* x_panel = reinterpret_cast<float*>(a_smem + BM * panel_stride);
    const float* src = args.layernorm_x + static_cast<long>(row0) * K;  // BM whole rows: contiguous
    for (int i = threadIdx.x; i < BM * K / 4; i += kThreads) cp_async_16(x_panel + 4 * i, src + 4 * i);
    cp_async_commit();
    cp_async_wait<0>();
    __syncthreads();
    // Warp w normalises rows w, w + 4, ... (RPW of them, interleaved so that their shuffles and
    // shared-memory reads overlap), lane l on channels l, l + 32, ...: the sums in the order of
    // the per-op LayerNorm kernel (layernorm.cu), so both paths normalise to the same values.
    constexpr int RPW = BM / (kThreads / 32);
    float mean[RPW], inverse_std[RPW];
#pragma unroll
    for (int i = 0; i < RPW; ++i) mean[i] = 0.0f;
    for (int c = lane; c < K; c += 32)
#pragma unroll
      for (int i = 0; i < RPW; ++i) mean[i] += x_panel[(warp + 4 * i) * K + c];
#pragma unroll
    for (int i = 0; i < RPW; ++i) {
      mean[i] = warp_sum(mean[i]) / K;
      inverse_std[i] = 0.0f;
    }
    for (int c = lane; c < K; c += 32)
#pragma unroll
      for (int i = 0; i < RPW; ++i) {
        const float centred = x_panel[(warp + 4 * i) * K + c] - mean[i];
        inverse_std[i] += centred * centred;
      }
#pragma unroll
    for (int i = 0; i < RPW; ++i)
      inverse_std[i] = rsqrtf(warp_sum(inverse_std[i]) / K + args.layernorm_eps);
    for (int c = lane; c < K; c += 32) {
      const float gamma = args.layernorm_weight[c], beta = args.layernorm_bias[c];
#pragma unroll
      for (int i = 0; i < RPW; ++i) {
        const int r = warp + 4 * i;
        const float y = (x_panel[r * K + c] - mean[i]) * inverse_std[i] * gamma + beta;
        a_smem[r * panel_stride + c] = __float2bfloat16_rn(y);
      }
    }
    __syncthreads();
  } else {
    for (int s = 0; s < kStages - 1; ++s) {
      if (s < tiles_k) load_a_tile(s, s);
      cp_async_commit();  // one group per stage, empty or not, so the wait counts stay fixed
    }
  }

  const int warp_row = (warp >> 1) * WM;
  const int warp_col = (warp & 1) * WN;
  float acc[MT][NT][4];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt)
#pragma unroll
    for (int nt = 0; nt < NT; ++nt)
#pragma unroll
      for (int e = 0; e < 4; ++e) acc[mt][nt][e] = 0.0f;

  for (int tile = 0; tile < tiles_k; ++tile) {
    const int next = tile + kStages - 1;  // into the stage the previous iteration finished with
    if (next < tiles_k) {
      load_weight_tile(next % kStages, next);
      if constexpr (!kLayerNorm) load_a_tile(next % kStages, next);
    }
    cp_async_commit();
    cp_async_wait<kStages - 1>();  // this tile's group (and every older one) has landed
    __syncthreads();
    const bf16* weight_tile = weight_stages + (tile % kStages) * BN * kTileStride;
    const bf16* a_tile;
    int a_stride;
    if constexpr (kLayerNorm) {
      a_tile = a_smem + tile * kTileK;
      a_stride = panel_stride;
    } else {
      a_tile = a_smem + (tile % kStages) * BM * kTileStride;
      a_stride = kTileStride;
    }
#pragma unroll
    for (int ks = 0; ks < kTileK / 16; ++ks) {
      uint32_t a[MT][4];
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
        load_a_fragment(a[mt], a_tile, a_stride, warp_row + mt * 16, ks * 16, lane);
      uint32_t b[NT][2];
#pragma unroll
      for (int np = 0; np < NT / 2; ++np) {
        uint32_t r[4];
        load_b_pair(r, weight_tile, kTileStride, warp_col + np * 16, ks * 16, lane);
        b[2 * np][0] = r[0];
        b[2 * np][1] = r[1];
        b[2 * np + 1][0] = r[2];
        b[2 * np + 1][1] = r[3];
      }
#pragma unroll
      for (int mt = 0; mt < MT; ++mt)
#pragma unroll
        for (int nt = 0; nt < NT; ++nt) mma_16816(acc[mt][nt], a[mt], b[nt][0], b[nt][1]);
    }
    __syncthreads();  // every warp is done with this stage before it is refilled
  }

  // Accumulator (mt, nt): lane 4g + q holds rows g and g + 8, columns 2q and 2q + 1.
  const int g = lane >> 2, q = lane & 3;
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
#pragma unroll
    for (int nt = 0; nt < NT; ++nt) {
      const int col = col0 + warp_col + nt * 8 + 2 * q;
#pragma unroll
      for (int half = 0; half < 2; ++half) {
        const long row = row0 + warp_row + mt * 16 + g + half * 8;
        const float v0 = acc[mt][nt][2 * half], v1 = acc[mt][nt][2 * half + 1];
        if constexpr (kEpilogue == RowGemmEpilogue::add_residual) {
          const float* bias = static_cast<const float*>(args.bias);
          float2* x = reinterpret_cast<float2*>(static_cast<float*>(args.out) + row * N + col);
          float2 value = *x;
          value.x += v0 + bias[col];  // x + (product + bias): the reference's rounding order
          value.y += v1 + bias[col + 1];
          *x = value;
        } else {
          const bf16* bias = static_cast<const bf16*>(args.bias);
          float y0 = v0 + __bfloat162float(bias[col]);
          float y1 = v1 + __bfloat162float(bias[col + 1]);
          if constexpr (kEpilogue == RowGemmEpilogue::bias_relu) {
            y0 = fmaxf(y0, 0.0f);
            y1 = fmaxf(y1, 0.0f);
          }
          *reinterpret_cast<__nv_bfloat162*>(static_cast<bf16*>(args.out) + row * N + col) =
              __floats2bfloat162_rn(y0, y1);
        }
      }
    }
  }
}

struct Tile {
  int rows, cols;
};
// Largest first. 256 rows (one query) give 4 x N/64 blocks of 64 x 64, too few to spread the
// weight reads over the device's ~132 multiprocessors, so smaller tiles take over there: the
// first tile that yields at least 3/4 of a wave is used, else the smallest.
constexpr Tile kTiles[] = {{64, 64}, {32, 64}, {32, 32}};

struct DeviceLimits {
  int major = 0, multiprocessors = 0, shared_optin = 0;
};

const DeviceLimits& device_limits() {
  static const DeviceLimits limits = [] {
    DeviceLimits l;
    l.major = current_device_attribute(cudaDevAttrComputeCapabilityMajor);
    l.multiprocessors = current_device_attribute(cudaDevAttrMultiProcessorCount);
    l.shared_optin = current_device_attribute(cudaDevAttrMaxSharedMemoryPerBlockOptin);
    return l;
  }();
  return limits;
}

bool tile_fits(Tile tile, int rows, int in_features, int out_features, bool layernorm) {
  return rows % tile.rows == 0 && out_features % tile.cols == 0 &&
         shared_bytes(tile.rows, tile.cols, layernorm, in_features) <=
             static_cast<std::size_t>(device_limits().shared_optin);
}

template <int BM, int BN, bool kLayerNorm, RowGemmEpilogue kEpilogue>
void launch_variant(const RowGemmArgs& args, bool overlap_previous, cudaStream_t stream) {
  auto kernel = row_gemm_kernel<BM, BN, kLayerNorm, kEpilogue>;
  // The device's limit, not this shape's: one attribute call per kernel, before any capture.
  static const bool raised = [&] {
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    device_limits().shared_optin));
    return true;
  }();
  (void)raised;
  const dim3 grid(args.out_features / BN, args.rows / BM);
  launch_kernel(kernel, grid, dim3(kThreads), shared_bytes(BM, BN, kLayerNorm, args.in_features),
                stream, overlap_previous, args);
}

template <int BM, int BN, bool kLayerNorm>
void launch_epilogue(const RowGemmArgs& args, bool overlap_previous, cudaStream_t stream) {
  switch (args.epilogue) {
    case RowGemmEpilogue::bias:
      return launch_variant<BM, BN, kLayerNorm, RowGemmEpilogue::bias>(args, overlap_previous,
                                                                        stream);
    case RowGemmEpilogue::bias_relu:
      return launch_variant<BM, BN, kLayerNorm, RowGemmEpilogue::bias_relu>(args, overlap_previous,
                                                                             stream);
    case RowGemmEpilogue::add_residual:
      if constexpr (!kLayerNorm)
        return launch_variant<BM, BN, false, RowGemmEpilogue::add_residual>(args,
                                                                            overlap_previous, stream);
  }
  throw std::invalid_argument("row GEMM: the LayerNorm prologue does not combine with add_residual");
}

template <int BM, int BN>
void launch_tile(const RowGemmArgs& args, bool overlap_previous, cudaStream_t stream) {
  if (args.layernorm_x != nullptr) return launch_epilogue<BM, BN, true>(args, overlap_previous, stream);
  launch_epilogue<BM, BN, false>(args, overlap_previous, stream);
}

}  // namespace

bool row_gemm_supports(int rows, int in_features, int out_features, bool layernorm,
                       std::string* why) {
  auto fail = [&](const std::string& reason) {
    if (why != nullptr) *why = "row GEMM: " + reason;
    return false;
  };
  if (device_limits().major < 8) return fail("needs compute capability 8.0 (bf16 mma, cp.async)");
  if (rows <= 0 || rows % 32 != 0) return fail("rows " + std::to_string(rows) + " not a multiple of 32");
  if (in_features <= 0 || in_features % kTileK != 0)
    return fail("in_features " + std::to_string(in_features) + " not a multiple of 64");
  if (out_features <= 0 || out_features % 64 != 0)
    return fail("out_features " + std::to_string(out_features) + " not a multiple of 64");
  if (layernorm && in_features > kMaxLayerNormK)
    return fail("the LayerNorm prologue takes in_features up to 512, not " +
                std::to_string(in_features));
  for (Tile tile : kTiles)
    if (tile_fits(tile, rows, in_features, out_features, layernorm)) return true;
  return fail("no tile fits this device's shared memory");
}

void launch_row_gemm(const RowGemmArgs& args, bool overlap_previous, cudaStream_t stream) {
  const bool layernorm = args.layernorm_x != nullptr;
  std::string why;
  if (!row_gemm_supports(args.rows, args.in_features, args.out_features, layernorm, &why))
    throw std::invalid_argument(why);
  if (layernorm && args.epilogue == RowGemmEpilogue::add_residual)
    throw std::invalid_argument("row GEMM: the LayerNorm prologue does not combine with add_residual");
  const long wave = device_limits().multiprocessors * 3L / 4;
  Tile chosen{0, 0};
  for (Tile tile : kTiles) {
    if (!tile_fits(tile, args.rows, args.in_features, args.out_features, layernorm)) continue;
    chosen = tile;
    const long blocks = static_cast<long>(args.rows / tile.rows) * (args.out_features / tile.cols);
    if (blocks >= wave) break;
  }
  if (chosen.rows == 64) return launch_tile<64, 64>(args, overlap_previous, stream);
  if (chosen.cols == 64) return launch_tile<32, 64>(args, overlap_previous, stream);
  launch_tile<32, 32>(args, overlap_previous, stream);
}

}  // namespace riskstar::cuda
