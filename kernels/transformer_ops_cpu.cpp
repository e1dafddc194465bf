// The reference ops: the formulas of docs/model-format.md as loops, accumulating in double.
#include "kernels/transformer_ops_cpu.h"

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

namespace riskstar::cpu_ops {

namespace {
using Index = std::size_t;
}  // namespace

void input_stage(const TransformerConfig& config, const float* input_weight, const float* input_bias,
                 const float* start_embedding, const float* goal_embedding,
                 const float* position_embedding, const float* risk, const int* start,
                 const int* goal, int batch, float* x) {
  const Index T = config.tokens();
  const Index C = config.d_model;
  for (Index b = 0; b < Index(batch); ++b) {
    const float* r = risk + b * T;
    const float* start_row = start_embedding + Index(start[b]) * C;
    const float* goal_row = goal_embedding + Index(goal[b]) * C;
    for (Index t = 0; t < T; ++t) {
      for (Index c = 0; c < C; ++c) {
        double value = 0.0;
        if (config.input_kind == InputKind::full) {
          const Index row = t * C + c;  // row t*C + c of W_in makes token t, channel c
          value = input_bias[row];
          for (Index k = 0; k < T; ++k) value += double(input_weight[row * T + k]) * r[k];
        } else {
          const double blocked = r[t] >= 1.0f ? 1.0 : 0.0;
          value = double(input_bias[c]) + double(input_weight[c * 2]) * r[t] +
                  double(input_weight[c * 2 + 1]) * blocked;
        }
        value += double(start_row[c]) + double(goal_row[c]) + double(position_embedding[t * C + c]);
        x[(b * T + t) * C + c] = float(value);
      }
    }
  }
}

void linear(const float* in, const float* weight, const float* bias, int rows, int in_features,
            int out_features, float* out) {
  const Index K = in_features;
  const Index M = out_features;
  for (Index n = 0; n < Index(rows); ++n) {
    for (Index m = 0; m < M; ++m) {
      double sum = bias ? double(bias[m]) : 0.0;
      for (Index k = 0; k < K; ++k) sum += double(in[n * K + k]) * weight[m * K + k];
      out[n * M + m] = float(sum);
    }
  }
}

void linear_relu(const float* in, const float* weight, const float* bias, int rows,
                 int in_features, int out_features, float* out) {
  linear(in, weight, bias, rows, in_features, out_features, out);
  for (Index i = 0; i < Index(rows) * Index(out_features); ++i) out[i] = std::max(out[i], 0.0f);
}

void attention(const float* qkv, int batch, int tokens, int channels, int heads, float* out) {
  const Index T = tokens;
  const Index C = channels;
  const Index D = C / Index(heads);
  const double scale = 1.0 / std::sqrt(double(D));
  std::vector<double> scores(T);
  for (Index b = 0; b < Index(batch); ++b) {
    const float* base = qkv + b * T * 3 * C;
    for (Index h = 0; h < Index(heads); ++h) {
      for (Index t = 0; t < T; ++t) {
        const float* q = base + t * 3 * C + h * D;
        double largest = -INFINITY;
        for (Index s = 0; s < T; ++s) {
          const float* k = base + s * 3 * C + C + h * D;
          double dot = 0.0;
          for (Index d = 0; d < D; ++d) dot += double(q[d]) * k[d];
          scores[s] = dot * scale;
          largest = std::max(largest, scores[s]);
        }
        double total = 0.0;
        for (Index s = 0; s < T; ++s) {
          scores[s] = std::exp(scores[s] - largest);
          total += scores[s];
        }
        for (Index d = 0; d < D; ++d) {
          double value = 0.0;
          for (Index s = 0; s < T; ++s) value += scores[s] * base[s * 3 * C + 2 * C + h * D + d];
          out[(b * T + t) * C + h * D + d] = float(value / total);
        }
      }
    }
  }
}

void layernorm(const float* in, const float* weight, const float* bias, int rows, int channels,
               float eps, float* out) {
  const Index C = channels;
  for (Index n = 0; n < Index(rows); ++n) {
    const float* row = in + n * C;
    double mean = 0.0;
    for (Index c = 0; c < C; ++c) mean += row[c];
    mean /= double(C);
    double variance = 0.0;
    for (Index c = 0; c < C; ++c) variance += (row[c] - mean) * (row[c] - mean);
    variance /= double(C);  // biased, as torch.nn.LayerNorm
    const double inverse = 1.0 / std::sqrt(variance + double(eps));
    // Read the whole row before writing: out may alias in.
    for (Index c = 0; c < C; ++c)
      out[n * C + c] = float((row[c] - mean) * inverse * weight[c] + bias[c]);
  }
}

void add_residual_layernorm(float* residual, const float* delta, const float* weight,
                            const float* bias, int rows, int channels, float eps, float* normed) {
  const Index count = Index(rows) * Index(channels);
  for (Index i = 0; i < count; ++i) residual[i] += delta[i];
  layernorm(residual, weight, bias, rows, channels, eps, normed);
}

void ffn(const float* in, const float* fc1_weight, const float* fc1_bias, const float* fc2_weight,
         const float* fc2_bias, int rows, int channels, int hidden, float* out) {
  std::vector<float> activations(Index(rows) * Index(hidden));  // (N, F)
  linear_relu(in, fc1_weight, fc1_bias, rows, channels, hidden, activations.data());
  linear(activations.data(), fc2_weight, fc2_bias, rows, hidden, channels, out);
}

void mean_pool_head(const float* x, const float* head_weight, const float* head_bias, int batch,
                    int tokens, int channels, float scale, float offset, float* out) {
  const Index T = tokens;
  const Index C = channels;
  std::vector<double> pooled(C);
  for (Index b = 0; b < Index(batch); ++b) {
    std::fill(pooled.begin(), pooled.end(), 0.0);
    for (Index t = 0; t < T; ++t)
      for (Index c = 0; c < C; ++c) pooled[c] += x[(b * T + t) * C + c];
    for (Index c = 0; c < C; ++c) pooled[c] /= double(T);
    for (Index t = 0; t < T; ++t) {
      double value = head_bias[t];
      for (Index c = 0; c < C; ++c) value += double(head_weight[t * C + c]) * pooled[c];
      out[b * T + t] = float(value * scale + offset);
    }
  }
}

void forward_reference(const TransformerWeights& weights, const float* risk, const int* start,
                       const int* goal, int batch, float* out) {
  const auto& config = weights.config;
  const int T = config.tokens();
  const int C = config.d_model;
  const int F = config.d_ff;
  const int N = batch * T;
  const float eps = config.layer_norm_eps;
  const auto w = [&](const std::string& name) { return weights.data(name); };
  const auto block = [&](int layer, const char* rest) {
    return weights.data("blocks." + std::to_string(layer) + "." + rest);
  };

  std::vector<float> x(Index(N) * C);        // (B, T, C) the residual stream
  std::vector<float> normed(Index(N) * C);   // (B, T, C) LayerNorm output fed to the next op
  std::vector<float> qkv(Index(N) * 3 * C);  // (B, T, 3C)
  std::vector<float> mixed(Index(N) * C);    // (B, T, C) attention output before Proj
  std::vector<float> delta(Index(N) * C);    // (B, T, C) a sublayer's output
  input_stage(config, w("input.weight"), w("input.bias"), w("start_embedding.weight"),
              w("goal_embedding.weight"), w("position_embedding.weight"), risk, start, goal, batch,
              x.data());

  if (config.norm == NormPlacement::pre) {
    const bool no_blocks = config.n_layers == 0;
    layernorm(x.data(), no_blocks ? w("ln_f.weight") : block(0, "ln1.weight"),
              no_blocks ? w("ln_f.bias") : block(0, "ln1.bias"), N, C, eps, normed.data());
    for (int layer = 0; layer < config.n_layers; ++layer) {
      linear(normed.data(), block(layer, "attn.qkv.weight"), block(layer, "attn.qkv.bias"), N, C,
             3 * C, qkv.data());
      attention(qkv.data(), batch, T, C, config.n_heads, mixed.data());
      linear(mixed.data(), block(layer, "attn.proj.weight"), block(layer, "attn.proj.bias"), N, C,
             C, delta.data());
      add_residual_layernorm(x.data(), delta.data(), block(layer, "ln2.weight"),
                             block(layer, "ln2.bias"), N, C, eps, normed.data());
      ffn(normed.data(), block(layer, "ffn.fc1.weight"), block(layer, "ffn.fc1.bias"),
          block(layer, "ffn.fc2.weight"), block(layer, "ffn.fc2.bias"), N, C, F, delta.data());
      // The next LayerNorm is the next block's ln1, or ln_f after the last block.
      const bool last = layer + 1 == config.n_layers;
      add_residual_layernorm(x.data(), delta.data(),
                             last ? w("ln_f.weight") : block(layer + 1, "ln1.weight"),
                             last ? w("ln_f.bias") : block(layer + 1, "ln1.bias"), N, C, eps,
                             normed.data());
    }
    mean_pool_head(normed.data(), w("head.weight"), w("head.bias"), batch, T, C,
                   config.output_scale, config.output_offset, out);
    return;
  }

  for (int layer = 0; layer < config.n_layers; ++layer) {
    linear(x.data(), block(layer, "attn.qkv.weight"), block(layer, "attn.qkv.bias"), N, C, 3 * C,
           qkv.data());
    attention(qkv.data(), batch, T, C, config.n_heads, mixed.data());
    linear(mixed.data(), block(layer, "attn.proj.weight"), block(layer, "attn.proj.bias"), N, C, C,
           delta.data());
    add_residual_layernorm(x.data(), delta.data(), block(layer, "ln1.weight"),
                           block(layer, "ln1.bias"), N, C, eps, x.data());
    ffn(x.data(), block(layer, "ffn.fc1.weight"), block(layer, "ffn.fc1.bias"),
        block(layer, "ffn.fc2.weight"), block(layer, "ffn.fc2.bias"), N, C, F, delta.data());
    add_residual_layernorm(x.data(), delta.data(), block(layer, "ln2.weight"),
                           block(layer, "ln2.bias"), N, C, eps, x.data());
  }
  mean_pool_head(x.data(), w("head.weight"), w("head.bias"), batch, T, C, config.output_scale,
                 config.output_offset, out);
}

}  // namespace riskstar::cpu_ops
