// The Eigen forward pass: each thread takes a contiguous slice of the batch and runs it in
// micro-batches whose token rows are stacked, so every linear layer is one GEMM.
#include "kernels/transformer_cpu.h"

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <exception>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Core>

namespace riskstar {

namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using MatrixView = Eigen::Map<RowMatrix>;
using ConstMatrixView = Eigen::Map<const RowMatrix>;
using StridedView = Eigen::Map<RowMatrix, 0, Eigen::OuterStride<>>;
using ConstStridedView = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
using ConstVectorView = Eigen::Map<const Eigen::RowVectorXf>;

// Scratch floats one thread may hold for the largest activation, (micro-batch * T, max(3C, F)):
// about 32 MB. More samples per GEMM buys nothing once a GEMM has T >= 256 rows.
constexpr std::size_t kScratchFloats = std::size_t{8} << 20;
constexpr int kMaxMicroBatch = 32;

// out (N, M) = in (N, K) weight^T + bias, weight (M, K) row-major as nn.Linear stores it.
void linear(const float* in, const float* weight, const float* bias, int rows, int in_features,
            int out_features, float* out) {
  ConstMatrixView input(in, rows, in_features);
  ConstMatrixView w(weight, out_features, in_features);
  MatrixView output(out, rows, out_features);
  output.noalias() = input * w.transpose();
  output.rowwise() += ConstVectorView(bias, out_features);
}

// rows (N, C) -> LayerNorm over C, in place or into out.
void layernorm(const float* in, const float* weight, const float* bias, int rows, int channels,
               float eps, float* out) {
  const ConstVectorView gain(weight, channels);
  const ConstVectorView shift(bias, channels);
  for (int n = 0; n < rows; ++n) {
    Eigen::Map<const Eigen::RowVectorXf> row(in + std::size_t(n) * channels, channels);
    const float mean = row.mean();
    const float variance = (row.array() - mean).square().mean();  // biased, as torch
    const float inverse = 1.0f / std::sqrt(variance + eps);
    Eigen::Map<Eigen::RowVectorXf> result(out + std::size_t(n) * channels, channels);
    result = ((row.array() - mean) * inverse * gain.array() + shift.array()).matrix();
  }
}

// Per-thread buffers for one micro-batch of `samples` queries.
// Every buffer Eigen reads or writes is aligned to its widest packet: a vectorised GEMV or
// reduction peels scalar iterations up to the first aligned element, so with buffers at varying
// offsets (malloc's 16 bytes against AVX's 32) the same query could round differently from one
// call to the next. The caller's risk and output arrays go through `input` and `result` for the
// same reason.
using AlignedFloats = std::vector<float, Eigen::aligned_allocator<float>>;

struct Scratch {
  AlignedFloats input;   // (m, T) risk values
  AlignedFloats x;       // (m, T, C) residual stream
  AlignedFloats normed;  // (m, T, C)
  AlignedFloats qkv;     // (m, T, 3C)
  AlignedFloats mixed;   // (m, T, C)
  AlignedFloats delta;   // (m, T, C)
  AlignedFloats hidden;  // (m, T, F)
  AlignedFloats result;  // (m, T) outputs
  RowMatrix scores;      // (T, T) one head's attention

  Scratch(const TransformerConfig& config, int samples) {
    const std::size_t rows = std::size_t(samples) * config.tokens();
    const std::size_t C = config.d_model;
    input.resize(rows);
    result.resize(rows);
    x.resize(rows * C);
    normed.resize(rows * C);
    qkv.resize(rows * 3 * C);
    mixed.resize(rows * C);
    delta.resize(rows * C);
    hidden.resize(rows * config.d_ff);
    scores.resize(config.tokens(), config.tokens());
  }
};

// qkv (m, T, 3C) -> mixed (m, T, C), head by head.
void attention(const float* qkv, int samples, int tokens, int channels, int heads,
               RowMatrix& scores, float* mixed) {
  const int D = channels / heads;
  const float scale = 1.0f / std::sqrt(float(D));
  const Eigen::OuterStride<> qkv_stride(3 * channels);
  const Eigen::OuterStride<> out_stride(channels);
  for (int b = 0; b < samples; ++b) {
    const float* base = qkv + std::size_t(b) * tokens * 3 * channels;
    float* out = mixed + std::size_t(b) * tokens * channels;
    for (int h = 0; h < heads; ++h) {
      ConstStridedView q(base + h * D, tokens, D, qkv_stride);
      ConstStridedView k(base + channels + h * D, tokens, D, qkv_stride);
      ConstStridedView v(base + 2 * channels + h * D, tokens, D, qkv_stride);
      scores.noalias() = (q * k.transpose()) * scale;
      // Row softmax, shifted by the row maximum so exp never overflows.
      const Eigen::VectorXf largest = scores.rowwise().maxCoeff();
      scores.colwise() -= largest;
      scores = scores.array().exp().matrix();
      const Eigen::VectorXf totals = scores.rowwise().sum();
      scores.array().colwise() /= totals.array();
      StridedView result(out + h * D, tokens, D, out_stride);
      result.noalias() = scores * v;
    }
  }
}

}  // namespace

CpuTransformer::CpuTransformer(const TransformerWeights& weights) : weights_(weights) {
  validate_transformer_weights(weights_);
}

void CpuTransformer::forward(const float* risk, const int* start, const int* goal, int batch,
                             float* out, int threads) const {
  if (batch <= 0) return;
  if (threads <= 0) threads = int(std::max(1u, std::thread::hardware_concurrency()));
  threads = std::min(threads, batch);
  if (threads == 1) {
    forward_slice(risk, start, goal, 0, batch, out);
    return;
  }
  // Contiguous slices as even as possible; the first `extra` slices take one more sample.
  std::vector<std::thread> workers;
  std::vector<std::exception_ptr> errors(threads);
  const int base = batch / threads;
  const int extra = batch % threads;
  int first = 0;
  for (int worker = 0; worker < threads; ++worker) {
    const int count = base + (worker < extra ? 1 : 0);
    workers.emplace_back([&, worker, first, count] {
      try {
        forward_slice(risk, start, goal, first, count, out);
      } catch (...) {
        errors[worker] = std::current_exception();
      }
    });
    first += count;
  }
  for (auto& thread : workers) thread.join();
  for (const auto& error : errors)
    if (error) std::rethrow_exception(error);
}

void CpuTransformer::forward_slice(const float* risk, const int* start, const int* goal, int first,
                                   int count, float* out) const {
  const auto& config = weights_.config;
  const int T = config.tokens();
  const int C = config.d_model;
  const int F = config.d_ff;
  const float eps = config.layer_norm_eps;
  const std::size_t widest = std::size_t(T) * std::max(3 * C, F);
  const int micro_batch =
      std::clamp(int(kScratchFloats / widest), 1, std::min(kMaxMicroBatch, count));
  Scratch scratch(config, micro_batch);

  const auto w = [&](const std::string& name) { return weights_.data(name); };
  const auto block = [&](int layer, const char* rest) {
    return weights_.data("blocks." + std::to_string(layer) + "." + rest);
  };
  const float* input_weight = w("input.weight");
  const float* input_bias = w("input.bias");
  const float* start_embedding = w("start_embedding.weight");
  const float* goal_embedding = w("goal_embedding.weight");
  const ConstMatrixView position_embedding(w("position_embedding.weight"), T, C);
  // Cell input: the two columns of W_in (C, 2), for the features r and (r >= 1).
  Eigen::RowVectorXf weight_risk(C);
  Eigen::RowVectorXf weight_blocked(C);
  if (config.input_kind == InputKind::cell) {
    for (int c = 0; c < C; ++c) {
      weight_risk[c] = input_weight[2 * c];
      weight_blocked[c] = input_weight[2 * c + 1];
    }
  }
  const bool pre_norm = config.norm == NormPlacement::pre;

  for (int done = 0; done < count; done += micro_batch) {
    const int m = std::min(micro_batch, count - done);
    const int sample0 = first + done;
    const int N = m * T;
    std::copy_n(risk + std::size_t(sample0) * T, N, scratch.input.begin());
    const float* r = scratch.input.data();
    float* x = scratch.x.data();            // (m, T, C)
    float* normed = scratch.normed.data();  // (m, T, C)

    // Input stage -> x (m, T, C).
    if (config.input_kind == InputKind::full) {
      // (m, T) W_in^T: output row t*C + c of W_in is token t, channel c, so each sample's
      // T*C outputs are its (T, C) tokens in row-major order.
      linear(r, input_weight, input_bias, m, T, T * C, x);
    } else {
      const ConstVectorView bias(input_bias, C);
      MatrixView tokens(x, N, C);
      for (int n = 0; n < N; ++n) {
        const float value = r[n];
        tokens.row(n) = bias + value * weight_risk + (value >= 1.0f ? 1.0f : 0.0f) * weight_blocked;
      }
    }
    for (int b = 0; b < m; ++b) {
      const ConstVectorView start_row(start_embedding + std::size_t(start[sample0 + b]) * C, C);
      const ConstVectorView goal_row(goal_embedding + std::size_t(goal[sample0 + b]) * C, C);
      MatrixView sample(x + std::size_t(b) * T * C, T, C);
      sample += position_embedding;
      sample.rowwise() += start_row + goal_row;
    }

    // Blocks. Pre-norm keeps LN(x) of the next sublayer in `normed`; post-norm normalises x itself.
    if (pre_norm) {
      const bool no_blocks = config.n_layers == 0;
      layernorm(x, no_blocks ? w("ln_f.weight") : block(0, "ln1.weight"),
                no_blocks ? w("ln_f.bias") : block(0, "ln1.bias"), N, C, eps, normed);
    }
    for (int layer = 0; layer < config.n_layers; ++layer) {
      const float* attention_input = pre_norm ? normed : x;
      linear(attention_input, block(layer, "attn.qkv.weight"), block(layer, "attn.qkv.bias"), N, C,
             3 * C, scratch.qkv.data());
      attention(scratch.qkv.data(), m, T, C, config.n_heads, scratch.scores, scratch.mixed.data());
      linear(scratch.mixed.data(), block(layer, "attn.proj.weight"), block(layer, "attn.proj.bias"),
             N, C, C, scratch.delta.data());
      MatrixView residual(x, N, C);
      residual += MatrixView(scratch.delta.data(), N, C);
      if (pre_norm) {
        layernorm(x, block(layer, "ln2.weight"), block(layer, "ln2.bias"), N, C, eps, normed);
      } else {
        layernorm(x, block(layer, "ln1.weight"), block(layer, "ln1.bias"), N, C, eps, x);
      }

      const float* ffn_input = pre_norm ? normed : x;
      linear(ffn_input, block(layer, "ffn.fc1.weight"), block(layer, "ffn.fc1.bias"), N, C, F,
             scratch.hidden.data());
      MatrixView hidden(scratch.hidden.data(), N, F);
      hidden = hidden.cwiseMax(0.0f);
      linear(scratch.hidden.data(), block(layer, "ffn.fc2.weight"), block(layer, "ffn.fc2.bias"), N,
             F, C, scratch.delta.data());
      residual += MatrixView(scratch.delta.data(), N, C);
      if (pre_norm) {
        const bool last = layer + 1 == config.n_layers;
        layernorm(x, last ? w("ln_f.weight") : block(layer + 1, "ln1.weight"),
                  last ? w("ln_f.bias") : block(layer + 1, "ln1.bias"), N, C, eps, normed);
      } else {
        layernorm(x, block(layer, "ln2.weight"), block(layer, "ln2.bias"), N, C, eps, x);
      }
    }

    // Mean over tokens, then the head: (m, C) W_head^T -> (m, T).
    const float* final_tokens = pre_norm ? normed : x;
    RowMatrix pooled(m, C);
    for (int b = 0; b < m; ++b)
      pooled.row(b) = ConstMatrixView(final_tokens + std::size_t(b) * T * C, T, C).colwise().mean();
    float* result = scratch.result.data();
    linear(pooled.data(), w("head.weight"), w("head.bias"), m, C, T, result);
    MatrixView outputs(result, m, T);
    outputs = (outputs.array() * config.output_scale + config.output_offset).matrix();
    std::copy_n(result, N, out + std::size_t(sample0) * T);
  }
}

}  // namespace riskstar
