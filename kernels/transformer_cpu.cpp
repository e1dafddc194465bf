// The Eigen forward pass. A micro-batch's work is cut into units: up to 64 (or 128) token rows of
// one sample. Every op runs on one unit (pooling and the head on one sample), and each sample's data
// starts at a 64-byte boundary, so a query's outputs are the same bits whatever batch it is in and
// however many threads share the work. A batch with a sample per thread is cut into slices, one a
// thread; a smaller one gets a team of threads a slice, which split each micro-batch's units and
// meet at a barrier after each block's QKV projection, since a unit's attention reads the keys and
// values of its whole sample.
#include "kernels/transformer_cpu.h"

#include <algorithm>
#include <barrier>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <exception>
#include <functional>
#include <string>
#include <thread>
#include <vector>

#include <Eigen/Core>

#include "engine/cases.h"

namespace riskstar {

namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using MatrixView = Eigen::Map<RowMatrix>;
using ConstMatrixView = Eigen::Map<const RowMatrix>;
using StridedView = Eigen::Map<RowMatrix, 0, Eigen::OuterStride<>>;
using ConstStridedView = Eigen::Map<const RowMatrix, 0, Eigen::OuterStride<>>;
using ConstVectorView = Eigen::Map<const Eigen::RowVectorXf>;
using VectorView = Eigen::Map<Eigen::RowVectorXf>;

// Token rows of one unit. They fix the shape of every GEMM, and with it the rounding, so they depend
// on the model alone, never on the thread count. 64 rows keep Eigen's GEMMs at their large-matrix
// speed while a 16 x 16 query splits four ways; but each GEMM repacks its weights, and where a
// block's weights overflow the caches (the paper's 36 MB) 128-row units are faster on one thread
// and on two (docs/inference.md, "How fast (CPU)").
int unit_tokens(const TransformerConfig& config) {
  const std::size_t C = config.d_model, F = config.d_ff;
  const std::size_t block_bytes = sizeof(float) * (4 * C * C + 2 * C * F);
  return block_bytes > (std::size_t{8} << 20) ? 128 : 64;
}

int units_per_sample(const TransformerConfig& config) {
  return (config.tokens() + unit_tokens(config) - 1) / unit_tokens(config);
}
// Floats of shared activations per micro-batch (about 32 MB): enough samples that every thread of
// a large machine has several units between barriers.
constexpr std::size_t kScratchFloats = std::size_t{8} << 20;

// Each sample's block of a buffer starts at a multiple of 16 floats (64 bytes, the widest packet):
// Eigen peels scalar iterations up to the first aligned element of a reduction or GEMV, so a block
// at a varying alignment could round differently from one batch to the next.
std::size_t padded(std::size_t floats) { return (floats + 15) / 16 * 16; }

using AlignedFloats = std::vector<float, Eigen::aligned_allocator<float>>;

// out (N, M) = in (N, K) weight^T + bias, weight (M, K) row-major as nn.Linear stores it.
void linear(const float* in, const float* weight, const float* bias, int rows, int in_features,
            int out_features, float* out) {
  ConstMatrixView input(in, rows, in_features);
  ConstMatrixView w(weight, out_features, in_features);
  MatrixView output(out, rows, out_features);
  output.noalias() = input * w.transpose();
  output.rowwise() += ConstVectorView(bias, out_features);
}

struct Norm {
  const float* weight = nullptr;
  const float* bias = nullptr;
};

// rows (N, C) -> LayerNorm over C, in place or into out.
void layernorm(const float* in, Norm norm, int rows, int channels, float eps, float* out) {
  const ConstVectorView gain(norm.weight, channels);
  const ConstVectorView shift(norm.bias, channels);
  for (int n = 0; n < rows; ++n) {
    const ConstVectorView row(in + std::size_t(n) * channels, channels);
    const float mean = row.mean();
    const float variance = (row.array() - mean).square().mean();  // biased, as torch
    const float inverse = 1.0f / std::sqrt(variance + eps);
    VectorView result(out + std::size_t(n) * channels, channels);
    result = ((row.array() - mean) * inverse * gain.array() + shift.array()).matrix();
  }
}

// The weights of one block, with the LayerNorm that follows each residual add: pre-norm's ln2
// (before the FFN) and the next block's ln1 or ln_f; post-norm's ln1 and ln2 (of x itself).
struct Layer {
  const float *qkv_weight, *qkv_bias, *proj_weight, *proj_bias;
  const float *fc1_weight, *fc1_bias, *fc2_weight, *fc2_bias;
  Norm after_attention, after_ffn;
};

struct Model {
  const TransformerConfig& config;
  const float *input_weight, *input_bias, *start_embedding, *goal_embedding, *position_embedding;
  const float *head_weight, *head_bias;
  Eigen::RowVectorXf weight_risk, weight_blocked;  // cell input: the two columns of W_in (C, 2)
  bool pre_norm;
  Norm input_norm;  // pre-norm: LN of the input stage's output (ln1 of block 0, or ln_f)
  std::vector<Layer> layers;

  explicit Model(const TransformerWeights& weights) : config(weights.config) {
    const auto w = [&](const std::string& name) { return weights.data(name); };
    const auto norm = [&](const std::string& prefix) {
      return Norm{w(prefix + ".weight"), w(prefix + ".bias")};
    };
    const auto block = [](int layer) { return "blocks." + std::to_string(layer) + "."; };
    input_weight = w("input.weight");
    input_bias = w("input.bias");
    start_embedding = w("start_embedding.weight");
    goal_embedding = w("goal_embedding.weight");
    position_embedding = w("position_embedding.weight");
    head_weight = w("head.weight");
    head_bias = w("head.bias");
    const int C = config.d_model;
    weight_risk.resize(C);
    weight_blocked.resize(C);
    if (config.input_kind == InputKind::cell) {
      for (int c = 0; c < C; ++c) {
        weight_risk[c] = input_weight[2 * c];
        weight_blocked[c] = input_weight[2 * c + 1];
      }
    }
    pre_norm = config.norm == NormPlacement::pre;
    const int L = config.n_layers;
    if (pre_norm) input_norm = norm(L == 0 ? "ln_f" : block(0) + "ln1");
    for (int layer = 0; layer < L; ++layer) {
      const std::string b = block(layer);
      Layer l{w(b + "attn.qkv.weight"), w(b + "attn.qkv.bias"), w(b + "attn.proj.weight"),
              w(b + "attn.proj.bias"),  w(b + "ffn.fc1.weight"), w(b + "ffn.fc1.bias"),
              w(b + "ffn.fc2.weight"),  w(b + "ffn.fc2.bias"),  {}, {}};
      if (pre_norm) {
        l.after_attention = norm(b + "ln2");
        l.after_ffn = norm(layer + 1 == L ? "ln_f" : block(layer + 1) + "ln1");
      } else {
        l.after_attention = norm(b + "ln1");
        l.after_ffn = norm(b + "ln2");
      }
      layers.push_back(l);
    }
  }
};

// The micro-batch's activations, shared by the team; sample b's block of each starts at
// b * padded(T * width).
struct Activations {
  std::size_t x_stride, qkv_stride;
  AlignedFloats x;       // (m, T, C) residual stream
  AlignedFloats normed;  // (m, T, C) pre-norm: the LayerNorm fed to the next sublayer
  AlignedFloats qkv[2];  // (m, T, 3C), by layer parity: layer l + 1 writes while l's are read

  Activations(const TransformerConfig& config, int samples)
      : x_stride(padded(std::size_t(config.tokens()) * config.d_model)),
        qkv_stride(padded(std::size_t(config.tokens()) * 3 * config.d_model)),
        x(samples * x_stride),
        normed(samples * x_stride),
        qkv{AlignedFloats(samples * qkv_stride), AlignedFloats(samples * qkv_stride)} {}

  static std::size_t floats_per_sample(const TransformerConfig& config) {
    const std::size_t T = config.tokens();
    return 2 * padded(T * config.d_model) + 2 * padded(T * 3 * config.d_model);
  }
};

// One worker's buffers for one unit (and one sample's pooling and head). Without blocks d_ff sizes
// no tensor the file holds, so nothing bounds it (a 9 kB file said 8388607: 2 GB a worker).
struct UnitScratch {
  AlignedFloats mixed, delta, hidden, scores, pooled, head_out;
  explicit UnitScratch(const TransformerConfig& config)
      : mixed(std::size_t(unit_tokens(config)) * config.d_model),
        delta(std::size_t(unit_tokens(config)) * config.d_model),
        hidden(config.n_layers > 0 ? std::size_t(unit_tokens(config)) * config.d_ff : 0),
        scores(std::size_t(unit_tokens(config)) * config.tokens()),
        pooled(config.d_model),
        head_out(config.tokens()) {}
};

// Query rows t0 .. t0 + rows - 1 of one sample's qkv (T, 3C) -> mixed (rows, C), head by head.
void attend(const float* sample_qkv, int t0, int rows, int tokens, int channels, int heads,
            float* scores_buffer, float* mixed) {
  const int D = channels / heads;
  const float scale = 1.0f / std::sqrt(float(D));
  const Eigen::OuterStride<> qkv_stride(3 * channels);
  MatrixView scores(scores_buffer, rows, tokens);
  for (int h = 0; h < heads; ++h) {
    ConstStridedView q(sample_qkv + std::size_t(t0) * 3 * channels + h * D, rows, D, qkv_stride);
    ConstStridedView k(sample_qkv + channels + h * D, tokens, D, qkv_stride);
    ConstStridedView v(sample_qkv + 2 * channels + h * D, tokens, D, qkv_stride);
    scores.noalias() = (q * k.transpose()) * scale;
    for (int r = 0; r < rows; ++r) {  // softmax, shifted by the row maximum so exp never overflows
      auto row = scores.row(r);
      const float largest = row.maxCoeff();
      row = (row.array() - largest).exp().matrix();
      row /= row.sum();
    }
    StridedView result(mixed + h * D, rows, D, Eigen::OuterStride<>(channels));
    result.noalias() = scores * v;
  }
}

// The ops on a micro-batch's units and samples, over the activations its team shares. sample0 is
// the micro-batch's first sample in the call's batch (the row of inputs, start, goal and out).
class MicroBatch {
 public:
  MicroBatch(const Model& model, const AlignedFloats& inputs, std::size_t input_stride, const int* start,
       const int* goal, Activations& activations)
      : model_(model),
        config_(model.config),
        inputs_(inputs),
        input_stride_(input_stride),
        start_(start),
        goal_(goal),
        act_(activations) {}

  // Unit u of the micro-batch starting at sample0: the input stage, and block 0's QKV.
  void input_stage(int sample0, int u) const {
    const auto [b, t0, rows] = unit(u);
    const int T = config_.tokens(), C = config_.d_model;
    const int sample = sample0 + b;
    const float* r = inputs_.data() + std::size_t(sample) * input_stride_;
    float* x = x_rows(b, t0);
    if (config_.input_kind == InputKind::full) {
      // Output row t*C + c of W_in is token t, channel c, so tokens t0 .. are its rows t0*C ...
      linear(r, model_.input_weight + std::size_t(t0) * C * T, model_.input_bias + std::size_t(t0) * C,
             1, T, rows * C, x);
    } else {
      const ConstVectorView bias(model_.input_bias, C);
      MatrixView tokens(x, rows, C);
      for (int n = 0; n < rows; ++n) {
        const float value = r[t0 + n];
        tokens.row(n) = bias + value * model_.weight_risk +
                        (value >= 1.0f ? 1.0f : 0.0f) * model_.weight_blocked;
      }
    }
    MatrixView tokens(x, rows, C);
    tokens += ConstMatrixView(model_.position_embedding + std::size_t(t0) * C, rows, C);
    tokens.rowwise() += ConstVectorView(model_.start_embedding + std::size_t(start_[sample]) * C, C) +
                        ConstVectorView(model_.goal_embedding + std::size_t(goal_[sample]) * C, C);
    if (model_.pre_norm) layernorm(x, model_.input_norm, rows, C, config_.layer_norm_eps, normed_rows(b, t0));
    if (!model_.layers.empty()) qkv_projection(0, b, t0, rows);
  }

  // Unit u's share of block `layer` after its QKV: attention, Proj, FFN, both residual adds and
  // their LayerNorms; then the next block's QKV.
  void block(int layer, int u, UnitScratch& scratch) const {
    const auto [b, t0, rows] = unit(u);
    const Layer& l = model_.layers[layer];
    const int T = config_.tokens(), C = config_.d_model, F = config_.d_ff;
    const float eps = config_.layer_norm_eps;
    float* x = x_rows(b, t0);
    float* normed = model_.pre_norm ? normed_rows(b, t0) : x;
    attend(act_.qkv[layer % 2].data() + b * act_.qkv_stride, t0, rows, T, C, config_.n_heads,
           scratch.scores.data(), scratch.mixed.data());
    linear(scratch.mixed.data(), l.proj_weight, l.proj_bias, rows, C, C, scratch.delta.data());
    MatrixView residual(x, rows, C);
    residual += MatrixView(scratch.delta.data(), rows, C);
    layernorm(x, l.after_attention, rows, C, eps, normed);
    linear(normed, l.fc1_weight, l.fc1_bias, rows, C, F, scratch.hidden.data());
    MatrixView hidden(scratch.hidden.data(), rows, F);
    hidden = hidden.cwiseMax(0.0f);
    linear(scratch.hidden.data(), l.fc2_weight, l.fc2_bias, rows, F, C, scratch.delta.data());
    residual += MatrixView(scratch.delta.data(), rows, C);
    layernorm(x, l.after_ffn, rows, C, eps, normed);
    if (layer + 1 < int(model_.layers.size())) qkv_projection(layer + 1, b, t0, rows);
  }

  // Sample b of the micro-batch: mean over tokens, then the head (pooling first is exact: the
  // mean and the linear map commute) -> out row sample0 + b.
  void pool_head(int sample0, int b, UnitScratch& scratch, float* out) const {
    const int T = config_.tokens(), C = config_.d_model;
    const float* tokens = model_.pre_norm ? act_.normed.data() : act_.x.data();
    VectorView pooled(scratch.pooled.data(), C);
    pooled = ConstMatrixView(tokens + b * act_.x_stride, T, C).colwise().mean();
    linear(scratch.pooled.data(), model_.head_weight, model_.head_bias, 1, C, T, scratch.head_out.data());
    VectorView result(scratch.head_out.data(), T);
    result = (result.array() * config_.output_scale + config_.output_offset).matrix();
    std::copy_n(scratch.head_out.data(), T, out + std::size_t(sample0 + b) * T);
  }

 private:
  struct Unit {
    int sample, t0, rows;
  };
  Unit unit(int u) const {
    const int per_sample = units_per_sample(config_);
    const int t0 = (u % per_sample) * unit_tokens_;
    return {u / per_sample, t0, std::min(unit_tokens_, config_.tokens() - t0)};
  }
  float* x_rows(int b, int t0) const {
    return act_.x.data() + b * act_.x_stride + std::size_t(t0) * config_.d_model;
  }
  float* normed_rows(int b, int t0) const {
    return act_.normed.data() + b * act_.x_stride + std::size_t(t0) * config_.d_model;
  }
  void qkv_projection(int layer, int b, int t0, int rows) const {
    const Layer& l = model_.layers[layer];
    const int C = config_.d_model;
    linear(model_.pre_norm ? normed_rows(b, t0) : x_rows(b, t0), l.qkv_weight, l.qkv_bias, rows, C,
           3 * C, act_.qkv[layer % 2].data() + b * act_.qkv_stride + std::size_t(t0) * 3 * C);
  }

  const Model& model_;
  const TransformerConfig& config_;
  const int unit_tokens_ = unit_tokens(config_);
  const AlignedFloats& inputs_;
  std::size_t input_stride_;
  const int* start_;
  const int* goal_;
  Activations& act_;
};

// Runs worker(i) for i in [0, count) at once, the members of one team that meets at `meet`: the
// caller runs worker(0), helper threads the rest. A worker that throws leaves the barrier, so the
// others finish (with garbage) and its error is rethrown after the join. If the system refuses a
// helper, the members that will never arrive (the caller's share too) leave the barrier, and
// start_threads joins the started ones and throws its InputError.
void run_team_members(int count, std::barrier<>& meet, const std::function<void(int)>& worker) {
  std::vector<std::exception_ptr> errors(count);
  const auto guarded = [&](int i) {
    try {
      worker(i);
    } catch (...) {
      errors[i] = std::current_exception();
      meet.arrive_and_drop();
    }
  };
  std::vector<std::thread> helpers;
  start_threads(
      helpers, count - 1, [&](int helper) { guarded(helper + 1); },
      [&] {
        for (int missing = int(helpers.size()); missing < count; ++missing) meet.arrive_and_drop();
      });
  guarded(0);
  for (auto& helper : helpers) helper.join();
  for (const auto& error : errors)
    if (error) std::rethrow_exception(error);
}

// Samples [first, first + count) by a team of `workers` threads, which split each micro-batch's
// units and meet at a barrier after each block's QKV and around pooling.
void run_team(const Model& model, const AlignedFloats& inputs, std::size_t input_stride,
              const int* start, const int* goal, int first, int count, int workers, float* out) {
  const TransformerConfig& config = model.config;
  const int micro_batch =
      std::clamp(int(kScratchFloats / Activations::floats_per_sample(config)), 1, count);
  Activations activations(config, micro_batch);
  const MicroBatch micro(model, inputs, input_stride, start, goal, activations);
  const int per_sample = units_per_sample(config);
  std::barrier<> meet(workers);
  const auto sync = [&] {
    if (workers > 1) meet.arrive_and_wait();
  };
  run_team_members(workers, meet, [&](int worker) {
    UnitScratch scratch(config);
    for (int done = 0; done < count; done += micro_batch) {
      const int m = std::min(micro_batch, count - done);
      const int sample0 = first + done;
      const int units = m * per_sample;
      const int first_unit = units * worker / workers, last_unit = units * (worker + 1) / workers;
      for (int u = first_unit; u < last_unit; ++u) micro.input_stage(sample0, u);
      sync();
      for (int layer = 0; layer < config.n_layers; ++layer) {
        for (int u = first_unit; u < last_unit; ++u) micro.block(layer, u, scratch);
        sync();
      }
      for (int b = m * worker / workers; b < m * (worker + 1) / workers; ++b)
        micro.pool_head(sample0, b, scratch, out);
      sync();  // the next micro-batch overwrites what pooling reads
    }
  });
}

}  // namespace

CpuTransformer::CpuTransformer(const TransformerWeights& weights) : weights_(weights) {
  validate_transformer_weights(weights_);
}

void CpuTransformer::forward(const float* risk, const int* start, const int* goal, int batch,
                             float* out, int threads) const {
  if (batch <= 0) return;
  const TransformerConfig& config = weights_.config;
  const Model model(weights_);
  const int T = config.tokens();
  // The risk values, each sample's at a 64-byte boundary (the full input's GEMV reads them whole).
  const std::size_t input_stride = padded(T);
  AlignedFloats inputs(batch * input_stride);
  for (int b = 0; b < batch; ++b)
    std::copy_n(risk + std::size_t(b) * T, T, inputs.begin() + b * input_stride);

  // Teams of one thread on contiguous slices while the batch has a sample per thread (no barriers
  // to wait at); for a smaller batch, a team a sample, of as many threads as it has units for.
  if (threads <= 0) threads = int(std::max(1u, std::thread::hardware_concurrency()));
  const int teams = std::clamp(threads, 1, batch);
  const int workers = std::clamp(threads / teams, 1, units_per_sample(config));
  parallel_for(teams, teams, [&](int t, int) {
    const int first = int(std::int64_t(batch) * t / teams);
    const int last = int(std::int64_t(batch) * (t + 1) / teams);
    run_team(model, inputs, input_stride, start, goal, first, last - first, workers, out);
  });
}

}  // namespace riskstar
