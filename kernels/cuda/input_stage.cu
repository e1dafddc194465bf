// Kernels of the input stage (see input_stage.cuh).
#include "kernels/cuda/input_stage.cuh"

#include <cuda_bf16.h>

#include <algorithm>
#include <stdexcept>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_math.cuh"
#include "kernels/cuda/layernorm.cuh"
#include "kernels/cuda/vector_rows.cuh"

namespace riskstar::cuda {
namespace {

constexpr int kGemvWarps = 8;
constexpr int kGemvRowsPerWarp = 4;  // independent 16-byte loads in flight per lane

int multiprocessor_count() {
  static const int count = current_device_attribute(cudaDevAttrMultiProcessorCount);
  return count;
}

// Each warp owns kGemvRowsPerWarp consecutive weight rows (row j = t*C + c makes token t, channel
// c) at a time and dots them with the NB risk vectors held in shared memory. kVector: rows are
// 16-byte multiples, so each lane streams whole 16-byte chunks. The lanes that store a row's
// result fetch its bias and embeddings together with the weights; fetched after the reduction,
// they cost every row group a second trip to memory (H100: the kernel 47.5 -> 45.2 us, DRAM at
// 73% -> 78% of peak; bench/HISTORY.md v18).
template <typename Scalar, int NB, bool kVector>
__global__ void __launch_bounds__(kGemvWarps * 32)
    input_full_gemv_kernel(const Scalar* __restrict__ weight, const float* __restrict__ bias,
                           const float* __restrict__ start_embedding,
                           const float* __restrict__ goal_embedding,
                           const float* __restrict__ position_embedding,
                           const float* __restrict__ risk, const int* __restrict__ start,
                           const int* __restrict__ goal, int batch, int tokens, int channels,
                           float* __restrict__ x, Scalar* __restrict__ x_copy) {
  extern __shared__ float risk_shared[];  // (NB, T); queries >= batch are zero
  for (int i = threadIdx.x; i < NB * tokens; i += blockDim.x)
    risk_shared[i] = i < batch * tokens ? risk[i] : 0.0f;
  __syncthreads();

  const int lane = threadIdx.x & 31;
  const long rows = static_cast<long>(tokens) * channels;
  const long warp_index = static_cast<long>(blockIdx.x) * kGemvWarps + (threadIdx.x >> 5);
  const long warp_stride = static_cast<long>(gridDim.x) * kGemvWarps;
  constexpr int R = kGemvRowsPerWarp;

  // Lane i stores pair i = (row mine_r, query mine_b) of each row group (see the end of the loop).
  const int mine_r = lane / NB;
  const int mine_b = lane - mine_r * NB;
  const bool storing = lane < R * NB && mine_b < batch;
  const int mine_start = storing ? start[mine_b] : 0;
  const int mine_goal = storing ? goal[mine_b] : 0;

  for (long row0 = warp_index * R; row0 < rows; row0 += warp_stride * R) {
    const long mine_row = row0 + mine_r;
    float addend = 0.0f;
    if (storing && mine_row < rows) {
      const int c = static_cast<int>(mine_row % channels);
      addend = bias[mine_row] + start_embedding[mine_start * channels + c] +
               goal_embedding[mine_goal * channels + c] + position_embedding[mine_row];
    }
    float acc[R][NB];
#pragma unroll
    for (int r = 0; r < R; ++r)
#pragma unroll
      for (int b = 0; b < NB; ++b) acc[r][b] = 0.0f;

    if constexpr (kVector) {
      constexpr int V = 16 / sizeof(Scalar);
      for (int k0 = lane * V; k0 < tokens; k0 += 32 * V) {
        uint4 chunk[R];
#pragma unroll
        for (int r = 0; r < R; ++r) {
          chunk[r] = row0 + r < rows
                         ? __ldg(reinterpret_cast<const uint4*>(weight + (row0 + r) * tokens + k0))
                         : make_uint4(0, 0, 0, 0);
        }
        float risk_values[NB][V];
#pragma unroll
        for (int b = 0; b < NB; ++b)
#pragma unroll
          for (int v = 0; v < V; ++v) risk_values[b][v] = risk_shared[b * tokens + k0 + v];
#pragma unroll
        for (int r = 0; r < R; ++r) {
          const Scalar* elements = reinterpret_cast<const Scalar*>(&chunk[r]);
#pragma unroll
          for (int v = 0; v < V; ++v) {
            const float w = to_float(elements[v]);
#pragma unroll
            for (int b = 0; b < NB; ++b) acc[r][b] = fmaf(w, risk_values[b][v], acc[r][b]);
          }
        }
      }
    } else {
      for (int k = lane; k < tokens; k += 32) {
#pragma unroll
        for (int r = 0; r < R; ++r) {
          const float w = row0 + r < rows ? to_float(weight[(row0 + r) * tokens + k]) : 0.0f;
#pragma unroll
          for (int b = 0; b < NB; ++b) acc[r][b] = fmaf(w, risk_shared[b * tokens + k], acc[r][b]);
        }
      }
    }

#pragma unroll
    for (int r = 0; r < R; ++r)
#pragma unroll
      for (int b = 0; b < NB; ++b) acc[r][b] = warp_sum(acc[r][b]);

    // Lane i writes pair i = (row r, query b), so the R*NB stores go out in parallel.
#pragma unroll
    for (int r = 0; r < R; ++r) {
#pragma unroll
      for (int b = 0; b < NB; ++b) {
        if (lane == r * NB + b && storing && mine_row < rows) {
          const float value = acc[r][b] + addend;
          x[b * rows + mine_row] = value;
          if (x_copy != nullptr) x_copy[b * rows + mine_row] = from_float<Scalar>(value);
        }
      }
    }
  }
}

// The elementwise kernels walk (query, token, channel) as blockIdx.y, blockIdx.x * kRowsPerBlock
// + i and threadIdx.x: no index divisions (64-bit ones made the cell kernel 3x slower than its
// stores at 4096 queries).
constexpr int kRowsPerBlock = 4;

dim3 elementwise_grid(int batch, int tokens) {
  return dim3(static_cast<unsigned>((tokens + kRowsPerBlock - 1) / kRowsPerBlock),
              static_cast<unsigned>(std::min(batch, 65535)));
}
int elementwise_threads(int channels) { return std::min(256, (channels + 31) / 32 * 32); }

template <typename Scalar>
__global__ void add_embeddings_kernel(const float* __restrict__ start_embedding,
                                      const float* __restrict__ goal_embedding,
                                      const float* __restrict__ position_embedding,
                                      const int* __restrict__ start, const int* __restrict__ goal,
                                      int batch, int tokens, int channels, float* __restrict__ x,
                                      Scalar* __restrict__ x_copy) {
  for (int b = blockIdx.y; b < batch; b += gridDim.y) {
    const float* se = start_embedding + start[b] * channels;
    const float* ge = goal_embedding + goal[b] * channels;
    const long base = static_cast<long>(b) * tokens * channels;
    for (int r = 0; r < kRowsPerBlock; ++r) {
      const int t = blockIdx.x * kRowsPerBlock + r;
      if (t >= tokens) break;
      for (int c = threadIdx.x; c < channels; c += blockDim.x) {
        const int within = t * channels + c;
        const long i = base + within;
        const float value = x[i] + se[c] + ge[c] + position_embedding[within];
        x[i] = value;
        if (x_copy != nullptr) x_copy[i] = from_float<Scalar>(value);
      }
    }
  }
}

template <typename Scalar>
__global__ void input_cell_kernel(const float* __restrict__ weight, const float* __restrict__ bias,
                                  const float* __restrict__ start_embedding,
                                  const float* __restrict__ goal_embedding,
                                  const float* __restrict__ position_embedding,
                                  const float* __restrict__ risk, const int* __restrict__ start,
                                  const int* __restrict__ goal, int batch, int tokens,
                                  int channels, float* __restrict__ x,
                                  Scalar* __restrict__ x_copy) {
  for (int b = blockIdx.y; b < batch; b += gridDim.y) {
    const float* se = start_embedding + start[b] * channels;
    const float* ge = goal_embedding + goal[b] * channels;
    const long base = static_cast<long>(b) * tokens * channels;
    for (int r = 0; r < kRowsPerBlock; ++r) {
      const int t = blockIdx.x * kRowsPerBlock + r;
      if (t >= tokens) break;
      const float value = risk[static_cast<long>(b) * tokens + t];
      const float blocked = value >= 1.0f ? 1.0f : 0.0f;
      for (int c = threadIdx.x; c < channels; c += blockDim.x) {
        const int within = t * channels + c;
        const float y = weight[2 * c] * value + weight[2 * c + 1] * blocked + bias[c] + se[c] +
                        ge[c] + position_embedding[within];
        if (x != nullptr) x[base + within] = y;
        if (x_copy != nullptr) x_copy[base + within] = from_float<Scalar>(y);
      }
    }
  }
}

// The cell input for d_model a multiple of 8: thread i of a block takes vector i % VR (channels
// 8 (i % VR) .. + 7, VR = C / 8 vectors a row) of rows i / VR, i / VR + 256 / VR, ... of the
// block's tokens_per_block tokens, with the query's weights, bias and embeddings in registers and
// 16-byte stores: per 8 values two 16-byte loads of the position embedding, one risk value and
// one 16-byte store, where the scalar kernel issued six loads and a store per value (it measured
// compute-bound, at a fifth of the card's memory bandwidth, at 4096 queries). The same arithmetic
// in the same order, value for value. Large batches take a whole query's tokens a block, so that
// the per-block set-up (the dependent loads of start, goal and their embedding rows) is paid once
// a query (at 32 tokens a block the kernel took 215 us at 4096 queries on an H200, against 135);
// small ones 32, for more blocks.
constexpr int kCellThreads = 256;
constexpr int kCellTokens = 32;
constexpr int kCellWideBatch = 64;  // queries from which a block takes all of a query's tokens

// With kNormLanes (the row's C / 8 lanes: 8, 16 or 32, a row one aligned lane group as in
// vector_rows.cuh) it also writes LN(x) (ln_weight, ln_bias, eps) into `normed`: the LayerNorm
// kernel's arithmetic (row_moments) on the values in registers, so no LayerNorm kernel follows.
// Every lane of a warp then takes the same number of passes (the group sums need them all), and
// rows past the end compute zeros and store nothing.
template <typename Scalar, int kNormLanes>
__global__ void __launch_bounds__(kCellThreads)
    input_cell_vector_kernel(const float* __restrict__ weight, const float* __restrict__ bias,
                             const float* __restrict__ start_embedding,
                             const float* __restrict__ goal_embedding,
                             const float* __restrict__ position_embedding,
                             const float* __restrict__ risk, const int* __restrict__ start,
                             const int* __restrict__ goal, int batch, int tokens, int channels,
                             int tokens_per_block, float* __restrict__ x,
                             Scalar* __restrict__ x_copy, const float* __restrict__ ln_weight,
                             const float* __restrict__ ln_bias, float eps,
                             Scalar* __restrict__ normed) {
  const int vectors = channels / 8;
  const int rows_per_pass = kCellThreads / vectors;
  const int row_in_pass = threadIdx.x / vectors;
  if (row_in_pass >= rows_per_pass) return;
  const int c = 8 * (threadIdx.x % vectors);
  // weight (C, 2): channel c + e's pair is w[e / 4][2 (e % 4)] and the next one.
  float w[2][8], b0[8];
  load8(weight + 2 * c, w[0]);
  load8(weight + 2 * c + 8, w[1]);
  load8(bias + c, b0);
  float gamma[8], beta[8];
  if constexpr (kNormLanes > 0) {
    load8(ln_weight + c, gamma);
    load8(ln_bias + c, beta);
  }
  // The warp's first row of a pass: its lanes step together (kNormLanes) or each row alone.
  const int lead_row = kNormLanes > 0 ? (threadIdx.x & ~31) / vectors : row_in_pass;
  for (int b = blockIdx.y; b < batch; b += gridDim.y) {
    float se[8], ge[8];
    load8(start_embedding + start[b] * channels + c, se);
    load8(goal_embedding + goal[b] * channels + c, ge);
    const long base = static_cast<long>(b) * tokens * channels;
    const int first = blockIdx.x * tokens_per_block;
    const int end = min(first + tokens_per_block, tokens);
#pragma unroll 4
    for (int lead = first + lead_row; lead < end; lead += rows_per_pass) {
      const int t = lead + row_in_pass - lead_row;
      const bool inside = t < end;
      const float value = inside ? risk[static_cast<long>(b) * tokens + t] : 0.0f;
      const float blocked = value >= 1.0f ? 1.0f : 0.0f;
      const int within = t * channels + c;
      float position[8], y[8];
      if (inside) {
        load8(position_embedding + within, position);
      } else {
#pragma unroll
        for (int e = 0; e < 8; ++e) position[e] = 0.0f;
      }
#pragma unroll
      for (int e = 0; e < 8; ++e)
        y[e] = w[e / 4][2 * (e % 4)] * value + w[e / 4][2 * (e % 4) + 1] * blocked + b0[e] +
               se[e] + ge[e] + position[e];
      if (inside && x != nullptr) store8(x + base + within, y);
      if (inside && x_copy != nullptr) store8(x_copy + base + within, y);
      if constexpr (kNormLanes > 0) {
        float row[1][8];
        const bool valid[1] = {true};
#pragma unroll
        for (int e = 0; e < 8; ++e) row[0][e] = y[e];
        float mean, inverse_std;
        row_moments<kNormLanes, 1>(row, valid, channels, eps, mean, inverse_std);
        float out[8];
#pragma unroll
        for (int e = 0; e < 8; ++e) out[e] = (y[e] - mean) * inverse_std * gamma[e] + beta[e];
        if (inside) store8(normed + base + within, out);
      }
    }
  }
}

template <typename Scalar>
__global__ void convert_kernel(const float* __restrict__ in, Scalar* __restrict__ out, long count) {
  for (long i = blockIdx.x * static_cast<long>(blockDim.x) + threadIdx.x; i < count;
       i += static_cast<long>(gridDim.x) * blockDim.x)
    out[i] = from_float<Scalar>(in[i]);
}

int elementwise_blocks(long total) {
  const long wanted = (total + 255) / 256;
  return static_cast<int>(std::max<long>(1, std::min<long>(wanted, multiprocessor_count() * 16L)));
}

template <typename Scalar, int NB, bool kVector>
void launch_gemv_variant(const Scalar* weight, const float* bias, const float* start_embedding,
                         const float* goal_embedding, const float* position_embedding,
                         const float* risk, const int* start, const int* goal, int batch,
                         int tokens, int channels, float* x, Scalar* x_copy, cudaStream_t stream) {
  const size_t shared = sizeof(float) * NB * tokens;
  auto kernel = input_full_gemv_kernel<Scalar, NB, kVector>;
  if (shared > 48 * 1024)
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize,
                                    static_cast<int>(shared)));
  const long rows = static_cast<long>(tokens) * channels;
  const long wanted = (rows + kGemvWarps * kGemvRowsPerWarp - 1) / (kGemvWarps * kGemvRowsPerWarp);
  // One wave of as many blocks as are resident at once (the rows are walked grid-stride). 8 a
  // multiprocessor, where 5 fit at 48 registers a thread, made 1.6 waves: the kernel 2-3% slower
  // on an H200 (bench/HISTORY.md v18).
  int resident = 0;
  CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&resident, kernel, kGemvWarps * 32,
                                                           shared));
  const long wave = static_cast<long>(std::max(resident, 1)) * multiprocessor_count();
  const int blocks = static_cast<int>(std::max<long>(1, std::min<long>(wanted, wave)));
  kernel<<<blocks, kGemvWarps * 32, shared, stream>>>(weight, bias, start_embedding,
                                                      goal_embedding, position_embedding, risk,
                                                      start, goal, batch, tokens, channels, x,
                                                      x_copy);
  CUDA_CHECK(cudaGetLastError());
}

// The vector cell kernel's split: a block takes kCellTokens of a query's tokens, or all of them
// from kCellWideBatch queries on; grid.y strides over the queries.
int cell_tokens_per_block(int batch, int tokens) {
  return batch >= kCellWideBatch ? tokens : kCellTokens;
}
dim3 cell_vector_grid(int batch, int tokens) {
  const int tokens_per_block = cell_tokens_per_block(batch, tokens);
  return dim3(static_cast<unsigned>((tokens + tokens_per_block - 1) / tokens_per_block),
              static_cast<unsigned>(std::min(batch, 65535)));
}

}  // namespace

template <typename Scalar>
void launch_input_full_gemv(const Scalar* weight, const float* bias, const float* start_embedding,
                            const float* goal_embedding, const float* position_embedding,
                            const float* risk, const int* start, const int* goal, int batch,
                            int tokens, int channels, float* x, Scalar* x_copy,
                            cudaStream_t stream) {
  const bool vector = (tokens * sizeof(Scalar)) % 16 == 0 && vector_aligned({weight});
  const long per_query = static_cast<long>(tokens) * channels;
  // Up to 8 queries share one pass over the weight; larger batches take several passes.
  for (int first = 0; first < batch; first += 8) {
    const int count = std::min(8, batch - first);
    const float* r = risk + static_cast<long>(first) * tokens;
    float* xo = x + first * per_query;
    Scalar* xc = x_copy != nullptr ? x_copy + first * per_query : nullptr;
    const int* s = start + first;
    const int* g = goal + first;
#define RISKSTAR_GEMV(NB)                                                                    \
  (vector ? launch_gemv_variant<Scalar, NB, true>(weight, bias, start_embedding, goal_embedding, \
                                                  position_embedding, r, s, g, count, tokens,    \
                                                  channels, xo, xc, stream)                      \
          : launch_gemv_variant<Scalar, NB, false>(weight, bias, start_embedding, goal_embedding,\
                                                   position_embedding, r, s, g, count, tokens,   \
                                                   channels, xo, xc, stream))
    if (count == 1) RISKSTAR_GEMV(1);
    else if (count == 2) RISKSTAR_GEMV(2);
    else if (count <= 4) RISKSTAR_GEMV(4);
    else RISKSTAR_GEMV(8);
#undef RISKSTAR_GEMV
  }
}

template <typename Scalar>
void launch_add_embeddings(const float* start_embedding, const float* goal_embedding,
                           const float* position_embedding, const int* start, const int* goal,
                           int batch, int tokens, int channels, float* x, Scalar* x_copy,
                           cudaStream_t stream) {
  add_embeddings_kernel<Scalar><<<elementwise_grid(batch, tokens), elementwise_threads(channels),
                                  0, stream>>>(start_embedding, goal_embedding, position_embedding,
                                               start, goal, batch, tokens, channels, x, x_copy);
  CUDA_CHECK(cudaGetLastError());
}

template <typename Scalar>
void launch_input_cell(const float* weight, const float* bias, const float* start_embedding,
                       const float* goal_embedding, const float* position_embedding,
                       const float* risk, const int* start, const int* goal, int batch, int tokens,
                       int channels, float* x, Scalar* x_copy, cudaStream_t stream) {
  const bool aligned = vector_aligned(
      {weight, bias, start_embedding, goal_embedding, position_embedding, x, x_copy});
  if (channels % 8 == 0 && channels / 8 <= kCellThreads && aligned) {
    const int tokens_per_block = cell_tokens_per_block(batch, tokens);
    const dim3 grid = cell_vector_grid(batch, tokens);
    input_cell_vector_kernel<Scalar, 0><<<grid, kCellThreads, 0, stream>>>(
        weight, bias, start_embedding, goal_embedding, position_embedding, risk, start, goal,
        batch, tokens, channels, tokens_per_block, x, x_copy, nullptr, nullptr, 0.0f, nullptr);
    CUDA_CHECK(cudaGetLastError());
    return;
  }
  input_cell_kernel<Scalar><<<elementwise_grid(batch, tokens), elementwise_threads(channels), 0,
                              stream>>>(weight, bias, start_embedding, goal_embedding,
                                        position_embedding, risk, start, goal, batch, tokens,
                                        channels, x, x_copy);
  CUDA_CHECK(cudaGetLastError());
}

template <typename Scalar>
void launch_input_cell_layernorm(const float* weight, const float* bias,
                                 const float* start_embedding, const float* goal_embedding,
                                 const float* position_embedding, const float* risk,
                                 const int* start, const int* goal, int batch, int tokens,
                                 int channels, const float* ln_weight, const float* ln_bias,
                                 float eps, float* x, Scalar* normed, cudaStream_t stream) {
  const int lanes = vector_row_lanes(channels);
  const bool one_group = lanes != 0 && lanes == channels / 8;  // d_model 64, 128 or 256
  if (one_group && vector_aligned({weight, bias, start_embedding, goal_embedding,
                                   position_embedding, x, ln_weight, ln_bias, normed})) {
    const int tokens_per_block = cell_tokens_per_block(batch, tokens);
    const dim3 grid = cell_vector_grid(batch, tokens);
#define RISKSTAR_CELL_LN(G)                                                                     \
  if (lanes == G)                                                                               \
    input_cell_vector_kernel<Scalar, G><<<grid, kCellThreads, 0, stream>>>(                     \
        weight, bias, start_embedding, goal_embedding, position_embedding, risk, start, goal,   \
        batch, tokens, channels, tokens_per_block, x, static_cast<Scalar*>(nullptr), ln_weight, \
        ln_bias, eps, normed);
    RISKSTAR_CELL_LN(8)
    RISKSTAR_CELL_LN(16)
    RISKSTAR_CELL_LN(32)
#undef RISKSTAR_CELL_LN
    CUDA_CHECK(cudaGetLastError());
    return;
  }
  launch_input_cell<Scalar>(weight, bias, start_embedding, goal_embedding, position_embedding,
                            risk, start, goal, batch, tokens, channels, x,
                            static_cast<Scalar*>(nullptr), stream);
  launch_residual_layernorm<Scalar>(ResidualMode::norm_only, x, nullptr, nullptr, ln_weight,
                                    ln_bias, batch * tokens, channels, eps, normed, stream);
}

template <typename Scalar>
void launch_convert(const float* in, Scalar* out, long count, cudaStream_t stream) {
  convert_kernel<Scalar><<<elementwise_blocks(count), 256, 0, stream>>>(in, out, count);
  CUDA_CHECK(cudaGetLastError());
}

#define RISKSTAR_INSTANTIATE(Scalar)                                                           \
  template void launch_input_full_gemv<Scalar>(const Scalar*, const float*, const float*,      \
                                               const float*, const float*, const float*,       \
                                               const int*, const int*, int, int, int, float*,  \
                                               Scalar*, cudaStream_t);                         \
  template void launch_add_embeddings<Scalar>(const float*, const float*, const float*,        \
                                              const int*, const int*, int, int, int, float*,   \
                                              Scalar*, cudaStream_t);                          \
  template void launch_input_cell<Scalar>(const float*, const float*, const float*,            \
                                          const float*, const float*, const float*, const int*, \
                                          const int*, int, int, int, float*, Scalar*,          \
                                          cudaStream_t);                                       \
  template void launch_input_cell_layernorm<Scalar>(                                           \
      const float*, const float*, const float*, const float*, const float*, const float*,      \
      const int*, const int*, int, int, int, const float*, const float*, float, float*, Scalar*, \
      cudaStream_t);                                                                           \
  template void launch_convert<Scalar>(const float*, Scalar*, long, cudaStream_t);
RISKSTAR_INSTANTIATE(float)
RISKSTAR_INSTANTIATE(__nv_bfloat16)
#undef RISKSTAR_INSTANTIATE

}  // namespace riskstar::cuda
