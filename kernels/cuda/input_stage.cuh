// The input stage: risk (B, T), start (B), goal (B) -> x (B, T, C), float32 residual stream
// (and optionally a copy in the matmul type for a first matmul that reads x directly).
// Pairs with cpu_ops::input_stage.
#pragma once

#include <cuda_runtime.h>

namespace riskstar::cuda {

// full input, small batch (1..8 queries per weight pass): one streaming pass over the (T*C, T)
// weight, fused with the bias and the three embeddings. Weight-read bound: use it while the batch
// is too small for a matmul to pay.
template <typename Scalar>
void launch_input_full_gemv(const Scalar* weight, const float* bias, const float* start_embedding,
                            const float* goal_embedding, const float* position_embedding,
                            const float* risk, const int* start, const int* goal, int batch,
                            int tokens, int channels, float* x, Scalar* x_copy, cudaStream_t stream);

// full input, large batch: x already holds W r + b (a matmul with bias epilogue); adds
// start_embedding[start] + goal_embedding[goal] + position_embedding in place.
template <typename Scalar>
void launch_add_embeddings(const float* start_embedding, const float* goal_embedding,
                           const float* position_embedding, const int* start, const int* goal,
                           int batch, int tokens, int channels, float* x, Scalar* x_copy,
                           cudaStream_t stream);

// cell input: weight (C, 2), bias (C); x[b, t] = W (r, r >= 1) + bias + the three embeddings.
// x may be nullptr where only the copy is wanted (a bf16 residual stream).
template <typename Scalar>
void launch_input_cell(const float* weight, const float* bias, const float* start_embedding,
                       const float* goal_embedding, const float* position_embedding,
                       const float* risk, const int* start, const int* goal, int batch, int tokens,
                       int channels, float* x, Scalar* x_copy, cudaStream_t stream);

// The cell input, then a pre-norm model's first LayerNorm: x as launch_input_cell writes it, and
// LN(x) (ln_weight, ln_bias, eps) into normed. One kernel at d_model 64, 128 and 256, where a row
// is one aligned group of 8, 16 or 32 lanes, so the LayerNorm kernel's arithmetic runs on the
// values in registers and no LayerNorm kernel follows (CudaTransformer::set_norm_epilogue); the
// two kernels elsewhere. Pairs with cpu_ops::input_stage, then cpu_ops::layernorm.
template <typename Scalar>
void launch_input_cell_layernorm(const float* weight, const float* bias,
                                 const float* start_embedding, const float* goal_embedding,
                                 const float* position_embedding, const float* risk,
                                 const int* start, const int* goal, int batch, int tokens,
                                 int channels, const float* ln_weight, const float* ln_bias,
                                 float eps, float* x, Scalar* normed, cudaStream_t stream);

// out[i] = in[i] converted to Scalar (the risk vectors as the input matmul's operand).
template <typename Scalar>
void launch_convert(const float* in, Scalar* out, long count, cudaStream_t stream);

}  // namespace riskstar::cuda
