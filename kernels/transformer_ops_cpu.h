// The transformer's forward pass op by op on the CPU: plain loops over float32 row-major arrays with
// double accumulation. This is the oracle: the Eigen forward (transformer_cpu.h) and each CUDA kernel
// (kernels/cuda/) are tested against the op here that they replace. Simple beats fast in this file.
//
// Shapes: B batch, T = rows * cols tokens, C = d_model, H heads of width D = C / H, F = d_ff,
// N = B * T rows when an op treats every token alike.
#pragma once

#include "kernels/transformer_config.h"

namespace riskstar::cpu_ops {

// risk (B, T), start (B), goal (B) -> x (B, T, C).
// full: input_weight (T*C, T), input_bias (T*C): x[b] = reshape(W r[b] + bias, (T, C)).
// cell: input_weight (C, 2), input_bias (C): x[b, t] = W (r, r >= 1 ? 1 : 0) + bias.
// Then x[b, t] += start_embedding[start[b]] + goal_embedding[goal[b]] + position_embedding[t],
// each embedding (T, C). start and goal must lie in [0, T) (the caller validated the query).
void input_stage(const TransformerConfig& config, const float* input_weight, const float* input_bias,
                 const float* start_embedding, const float* goal_embedding,
                 const float* position_embedding, const float* risk, const int* start,
                 const int* goal, int batch, float* x);

// in (N, K), weight (M, K) (nn.Linear: out, in), bias (M) or nullptr -> out (N, M):
// out = in weight^T + bias.
void linear(const float* in, const float* weight, const float* bias, int rows, int in_features,
            int out_features, float* out);

// linear followed by max(0, .): the FFN's first layer.
void linear_relu(const float* in, const float* weight, const float* bias, int rows,
                 int in_features, int out_features, float* out);

// qkv (B, T, 3C) -> out (B, T, C). Channels [0, C) of a row are Q, [C, 2C) K, [2C, 3C) V; head h
// owns channels [h*D, (h+1)*D) of each. out[b, t, h*D + d] = sum_s softmax_s(q_t . k_s / sqrt(D))
// v_s[d]. No mask.
void attention(const float* qkv, int batch, int tokens, int channels, int heads, float* out);

// in (N, C) -> out (N, C): (in - mean) / sqrt(biased variance + eps) * weight + bias, per row.
// out may equal in.
void layernorm(const float* in, const float* weight, const float* bias, int rows, int channels,
               float eps, float* out);

// residual (N, C) += delta (N, C); then normed (N, C) = layernorm(residual). normed may equal
// residual, which is post-norm's x = LN(x + delta); pre-norm keeps x and feeds normed onward.
void add_residual_layernorm(float* residual, const float* delta, const float* weight,
                            const float* bias, int rows, int channels, float eps, float* normed);

// in (N, C), fc1_weight (F, C), fc1_bias (F), fc2_weight (C, F), fc2_bias (C) -> out (N, C):
// out = fc2(relu(fc1(in))). out must not alias in.
void ffn(const float* in, const float* fc1_weight, const float* fc1_bias, const float* fc2_weight,
         const float* fc2_bias, int rows, int channels, int hidden, float* out);

// x (B, T, C), head_weight (T, C), head_bias (T) -> out (B, T):
// out[b] = (head_weight mean_t(x[b, t]) + head_bias) * scale + offset. Pooling first is exact.
void mean_pool_head(const float* x, const float* head_weight, const float* head_bias, int batch,
                    int tokens, int channels, float scale, float offset, float* out);

// The whole model from the ops above: risk (B, T), start (B), goal (B) -> out (B, T).
// Slow (naive loops), single-threaded: the reference for the fast paths and the goldens.
void forward_reference(const TransformerWeights& weights, const float* risk, const int* start,
                       const int* goal, int batch, float* out);

}  // namespace riskstar::cpu_ops
