// The CPU forward passes: the reference ops on hand-computed cases, the Eigen forward against the
// reference on random models of every shape, and both against the PyTorch goldens in
// tests/data/golden/ (docs/training.md). Error measure: max |ours - theirs| / max |theirs|.
#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "engine/npy.h"
#include "kernels/transformer_config.h"
#include "kernels/transformer_cpu.h"
#include "kernels/transformer_ops_cpu.h"

namespace riskstar {
namespace {

// The bounds docs/inference.md states. Goldens are float64 PyTorch rounded once to float32; the
// reference accumulates in double, so it sits at float32 rounding of its inputs; the Eigen forward
// accumulates in float32.
constexpr double kReferenceVsGolden = 1e-6;
constexpr double kEigenVsGolden = 1e-6;
constexpr double kEigenVsReference = 2e-6;

double relative_error(const std::vector<float>& ours, const std::vector<float>& theirs) {
  EXPECT_EQ(ours.size(), theirs.size());
  double largest = 0.0;
  double worst = 0.0;
  for (std::size_t i = 0; i < std::min(ours.size(), theirs.size()); ++i) {
    largest = std::max(largest, std::abs(double(theirs[i])));
    worst = std::max(worst, std::abs(double(ours[i]) - double(theirs[i])));
    if (!std::isfinite(ours[i])) return INFINITY;
  }
  return worst / std::max(largest, 1e-30);
}

std::vector<float> uniform_values(std::size_t count, std::mt19937& generator, float low = -1.0f,
                                  float high = 1.0f) {
  std::uniform_real_distribution<float> uniform(low, high);
  std::vector<float> values(count);
  for (auto& value : values) value = uniform(generator);
  return values;
}

// Risk maps in the seed's style: zeros, small risks and buildings (R = 1).
std::vector<float> random_risk(int batch, int tokens, std::mt19937& generator) {
  std::uniform_real_distribution<float> uniform(0.0f, 1.0f);
  std::vector<float> risk(std::size_t(batch) * tokens);
  for (auto& r : risk) {
    const float u = uniform(generator);
    r = u < 0.2f ? 0.0f : u > 0.8f ? 1.0f : 0.01f * uniform(generator);
  }
  return risk;
}

TEST(TransformerOps, LinearMatchesHandComputedValues) {
  const std::vector<float> in = {1, 2, 3, -1, 0, 2};          // (2, 3)
  const std::vector<float> weight = {1, 0, -1, 0.5, 0.5, 0.5};  // (2, 3)
  const std::vector<float> bias = {10, 20};
  std::vector<float> out(4);
  cpu_ops::linear(in.data(), weight.data(), bias.data(), 2, 3, 2, out.data());
  EXPECT_EQ(out, (std::vector<float>{8, 23, 7, 20.5}));
  cpu_ops::linear_relu(in.data(), weight.data(), nullptr, 2, 3, 2, out.data());
  EXPECT_EQ(out, (std::vector<float>{0, 3, 0, 0.5}));
}

TEST(TransformerOps, LayerNormUsesBiasedVarianceAndAffine) {
  const std::vector<float> in = {1, 2, 3, 4};
  const std::vector<float> weight = {1, 2, 1, 1};
  const std::vector<float> bias = {0, 0, 0, 5};
  std::vector<float> out(4);
  cpu_ops::layernorm(in.data(), weight.data(), bias.data(), 1, 4, 1e-5f, out.data());
  const double inverse = 1.0 / std::sqrt(1.25 + 1e-5);  // variance of 1..4 over n, not n - 1
  EXPECT_NEAR(out[0], -1.5 * inverse, 1e-6);
  EXPECT_NEAR(out[1], -0.5 * inverse * 2, 1e-6);
  EXPECT_NEAR(out[2], 0.5 * inverse, 1e-6);
  EXPECT_NEAR(out[3], 1.5 * inverse + 5, 1e-6);

  // add_residual_layernorm: residual becomes in + delta; normed may alias residual.
  std::vector<float> residual = {0, 1, 2, 3};
  const std::vector<float> delta = {1, 1, 1, 1};
  cpu_ops::add_residual_layernorm(residual.data(), delta.data(), weight.data(), bias.data(), 1, 4,
                                  1e-5f, residual.data());
  for (int c = 0; c < 4; ++c) EXPECT_NEAR(residual[c], out[c], 1e-6);
}

TEST(TransformerOps, AttentionAveragesValuesForEqualKeysAndPicksADominantKey) {
  // T = 3 tokens, C = 4 channels, 2 heads of width 2. Row layout: Q (4) | K (4) | V (4).
  const int T = 3;
  const int C = 4;
  std::vector<float> qkv(T * 3 * C, 0.0f);
  for (int t = 0; t < T; ++t) {
    for (int c = 0; c < C; ++c) qkv[t * 3 * C + 2 * C + c] = float(10 * t + c);  // V
    // Head 0: every key is zero, so every weight is 1/3. Head 1: token 2's key is large and
    // aligned with every query, so head 1 copies token 2's value.
    qkv[t * 3 * C + 2] = 1.0f;  // q of head 1, channel 0
    if (t == 2) qkv[t * 3 * C + C + 2] = 100.0f;
  }
  std::vector<float> out(T * C);
  cpu_ops::attention(qkv.data(), 1, T, C, 2, out.data());
  for (int t = 0; t < T; ++t) {
    EXPECT_NEAR(out[t * C + 0], (0 + 10 + 20) / 3.0, 1e-5);
    EXPECT_NEAR(out[t * C + 1], (1 + 11 + 21) / 3.0, 1e-5);
    EXPECT_NEAR(out[t * C + 2], 22.0, 1e-5);
    EXPECT_NEAR(out[t * C + 3], 23.0, 1e-5);
  }
}

TEST(TransformerOps, InputStageFullReshapesRowTCPlusCAndCellUsesTwoFeatures) {
  TransformerConfig config;
  config.rows = 2;
  config.cols = 2;
  config.d_model = 3;
  config.n_heads = 1;
  const int T = 4;
  const int C = 3;
  std::mt19937 generator(11);
  const auto start_embedding = uniform_values(T * C, generator);
  const auto goal_embedding = uniform_values(T * C, generator);
  const auto position_embedding = uniform_values(T * C, generator);
  const std::vector<float> risk = {0.0f, 0.25f, 1.0f, 0.5f};
  const int start = 1;
  const int goal = 3;
  const auto embeddings = [&](int t, int c) {
    return start_embedding[start * C + c] + goal_embedding[goal * C + c] +
           position_embedding[t * C + c];
  };

  // Full: row t*C + c of W_in selects r[(t + c) % T]; the bias is t*C + c.
  config.input_kind = InputKind::full;
  std::vector<float> weight(T * C * T, 0.0f);
  std::vector<float> bias(T * C);
  for (int t = 0; t < T; ++t)
    for (int c = 0; c < C; ++c) {
      weight[(t * C + c) * T + (t + c) % T] = 1.0f;
      bias[t * C + c] = float(t * C + c);
    }
  std::vector<float> x(T * C);
  cpu_ops::input_stage(config, weight.data(), bias.data(), start_embedding.data(),
                       goal_embedding.data(), position_embedding.data(), risk.data(), &start, &goal,
                       1, x.data());
  for (int t = 0; t < T; ++t)
    for (int c = 0; c < C; ++c)
      EXPECT_NEAR(x[t * C + c], risk[(t + c) % T] + float(t * C + c) + embeddings(t, c), 1e-6);

  // Cell: x_t = W (r_t, r_t >= 1) + b with W (C, 2).
  config.input_kind = InputKind::cell;
  const std::vector<float> cell_weight = {1, 0, 2, 10, -1, 100};
  const std::vector<float> cell_bias = {0.5f, 0, 0};
  cpu_ops::input_stage(config, cell_weight.data(), cell_bias.data(), start_embedding.data(),
                       goal_embedding.data(), position_embedding.data(), risk.data(), &start, &goal,
                       1, x.data());
  for (int t = 0; t < T; ++t) {
    const float blocked = risk[t] >= 1.0f ? 1.0f : 0.0f;
    EXPECT_NEAR(x[t * C + 0], risk[t] + 0.5f + embeddings(t, 0), 1e-6);
    EXPECT_NEAR(x[t * C + 1], 2 * risk[t] + 10 * blocked + embeddings(t, 1), 1e-6);
    EXPECT_NEAR(x[t * C + 2], -risk[t] + 100 * blocked + embeddings(t, 2), 1e-6);
  }
}

TEST(TransformerOps, PoolingBeforeTheHeadEqualsTheHeadPerTokenThenTheMean) {
  const int B = 2;
  const int T = 5;
  const int C = 4;
  std::mt19937 generator(5);
  const auto x = uniform_values(B * T * C, generator);
  const auto weight = uniform_values(T * C, generator);
  const auto bias = uniform_values(T, generator);
  std::vector<float> out(B * T);
  cpu_ops::mean_pool_head(x.data(), weight.data(), bias.data(), B, T, C, 2.5f, 7.0f, out.data());
  for (int b = 0; b < B; ++b)
    for (int j = 0; j < T; ++j) {
      double mean = 0.0;  // the paper's order: head on every token, then the mean over tokens
      for (int t = 0; t < T; ++t) {
        double head = bias[j];
        for (int c = 0; c < C; ++c) head += double(weight[j * C + c]) * x[(b * T + t) * C + c];
        mean += head / T;
      }
      EXPECT_NEAR(out[b * T + j], mean * 2.5 + 7.0, 1e-5);
    }
}

TEST(TransformerOps, FfnIsFc2OfReluOfFc1) {
  const int N = 3;
  const int C = 4;
  const int F = 6;
  std::mt19937 generator(9);
  const auto in = uniform_values(N * C, generator);
  const auto w1 = uniform_values(F * C, generator);
  const auto b1 = uniform_values(F, generator);
  const auto w2 = uniform_values(C * F, generator);
  const auto b2 = uniform_values(C, generator);
  std::vector<float> out(N * C);
  cpu_ops::ffn(in.data(), w1.data(), b1.data(), w2.data(), b2.data(), N, C, F, out.data());
  for (int n = 0; n < N; ++n)
    for (int c = 0; c < C; ++c) {
      double value = b2[c];
      for (int f = 0; f < F; ++f) {
        double hidden = b1[f];
        for (int k = 0; k < C; ++k) hidden += double(w1[f * C + k]) * in[n * C + k];
        value += double(w2[c * F + f]) * std::max(hidden, 0.0);
      }
      EXPECT_NEAR(out[n * C + c], value, 1e-5);
    }
}

struct Variant {
  const char* name;
  InputKind input_kind;
  NormPlacement norm;
  int rows, cols, d_model, n_layers, n_heads, d_ff;
  int batch = 7;
};

class EigenVsReference : public testing::TestWithParam<Variant> {};

TEST_P(EigenVsReference, AgreesToFloat32RoundingWithTheSameBitsInAnyBatchOrThreadCount) {
  const auto& variant = GetParam();
  TransformerConfig config;
  config.input_kind = variant.input_kind;
  config.norm = variant.norm;
  config.rows = variant.rows;
  config.cols = variant.cols;
  config.d_model = variant.d_model;
  config.n_layers = variant.n_layers;
  config.n_heads = variant.n_heads;
  config.d_ff = variant.d_ff;
  // No offset: it would dilute the error relative to max |output|.
  config.output_scale = 3.0f;
  config.output_offset = 0.0f;
  const auto weights = random_transformer(config, 17);
  const int T = config.tokens();
  const int batch = variant.batch;
  std::mt19937 generator(23);
  const auto risk = random_risk(batch, T, generator);
  std::vector<int> start(batch);
  std::vector<int> goal(batch);
  std::uniform_int_distribution<int> cell(0, T - 1);
  for (int b = 0; b < batch; ++b) {
    start[b] = cell(generator);
    goal[b] = cell(generator);
  }
  start[batch - 1] = 0;
  goal[batch - 1] = T - 1;

  std::vector<float> reference(std::size_t(batch) * T);
  cpu_ops::forward_reference(weights, risk.data(), start.data(), goal.data(), batch,
                             reference.data());
  const CpuTransformer model(weights);
  std::vector<float> one_thread(std::size_t(batch) * T, NAN);
  model.forward(risk.data(), start.data(), goal.data(), batch, one_thread.data(), 1);
  const double error = relative_error(one_thread, reference);
  EXPECT_LE(error, kEigenVsReference);
  std::printf("%s: max abs error / max |output| %.2e\n", variant.name, error);
  // The threads share 64-token units whose GEMMs have the same shapes however the work is split,
  // so the outputs are the same bits: more threads than units, a ragged split, a team per query.
  for (const int threads : {2, 3, 8}) {
    std::vector<float> eigen(std::size_t(batch) * T, NAN);
    model.forward(risk.data(), start.data(), goal.data(), batch, eigen.data(), threads);
    EXPECT_EQ(eigen, one_thread) << threads << " threads";
  }
  // Nor do a sample's bits depend on its batch neighbours or its place in the batch.
  for (int b = 0; b < batch; b += 3) {
    std::vector<float> alone(T, NAN);
    model.forward(risk.data() + std::size_t(b) * T, &start[b], &goal[b], 1, alone.data(), 2);
    EXPECT_EQ(alone, std::vector<float>(one_thread.begin() + std::size_t(b) * T,
                                        one_thread.begin() + std::size_t(b + 1) * T))
        << "sample " << b;
  }
}

INSTANTIATE_TEST_SUITE_P(
    Shapes, EigenVsReference,
    testing::Values(Variant{"pre_cell", InputKind::cell, NormPlacement::pre, 6, 6, 32, 2, 4, 48},
                    Variant{"post_cell", InputKind::cell, NormPlacement::post, 6, 6, 32, 2, 4, 48},
                    Variant{"pre_full_3x5", InputKind::full, NormPlacement::pre, 3, 5, 16, 2, 2, 40},
                    Variant{"post_full_3x5", InputKind::full, NormPlacement::post, 3, 5, 16, 2, 2, 40},
                    Variant{"pre_no_blocks", InputKind::cell, NormPlacement::pre, 4, 4, 8, 0, 1, 8},
                    Variant{"post_wide_heads", InputKind::cell, NormPlacement::post, 8, 8, 48, 1, 3, 96},
                    Variant{"compact_128", InputKind::cell, NormPlacement::pre, 16, 16, 128, 3, 4, 512, 3},
                    // 130 tokens: units of 64, 64 and 2 rows.
                    Variant{"pre_full_10x13", InputKind::full, NormPlacement::pre, 10, 13, 24, 2, 3, 40, 4},
                    // 12.6 MB of block weights: units of 128 rows (144 tokens: 128 and 16).
                    Variant{"wide_128_row_units", InputKind::cell, NormPlacement::post, 12, 12, 512, 1, 8, 2048, 2}),
    [](const testing::TestParamInfo<Variant>& info) { return std::string(info.param.name); });

// Without blocks d_ff sizes no tensor, yet each worker's FFN scratch took unit rows * d_ff floats:
// 2 GB a worker and 19 s a query for a 9 kB file whose config said d_ff 8388607; 1 TB here
// (std::bad_alloc).
TEST(CpuTransformer, AModelWithoutBlocksTakesNoScratchForItsFfnWidth) {
  TransformerConfig config;
  config.rows = config.cols = 1;
  config.d_model = 8;
  config.n_heads = 2;
  config.n_layers = 0;
  config.d_ff = std::numeric_limits<int>::max();
  const auto weights = random_transformer(config, 5);
  const float risk = 0.25f;
  const int cell = 0;
  float reference = NAN, eigen = NAN;
  cpu_ops::forward_reference(weights, &risk, &cell, &cell, 1, &reference);
  CpuTransformer(weights).forward(&risk, &cell, &cell, 1, &eigen, 2);
  EXPECT_NEAR(eigen, reference, 1e-5f * std::max(1.0f, std::abs(reference)));
}

// Goldens written by tools/train/export.py --goldens (docs/training.md "Golden sets").
class PytorchGolden : public testing::TestWithParam<const char*> {};

TEST_P(PytorchGolden, BothForwardsMatchThePytorchOutputs) {
  const std::string stem = std::string(RISKSTAR_TEST_DATA) + "/golden/" + GetParam();
  const auto weights = load_transformer(stem + ".safetensors");
  const auto risk_array = read_npy(stem + "-risk.npy");
  const auto start_array = read_npy(stem + "-starts.npy");
  const auto goal_array = read_npy(stem + "-goals.npy");
  const auto output_array = read_npy(stem + "-outputs.npy");
  const int T = weights.config.tokens();
  ASSERT_EQ(risk_array.shape.size(), 2u);
  ASSERT_EQ(int(risk_array.shape[1]), T);
  const int batch = int(risk_array.shape[0]);
  ASSERT_EQ(output_array.shape, risk_array.shape);
  const std::vector<float> risk(risk_array.values.begin(), risk_array.values.end());
  const std::vector<int> start(start_array.values.begin(), start_array.values.end());
  const std::vector<int> goal(goal_array.values.begin(), goal_array.values.end());
  const std::vector<float> golden(output_array.values.begin(), output_array.values.end());

  std::vector<float> reference(golden.size());
  cpu_ops::forward_reference(weights, risk.data(), start.data(), goal.data(), batch,
                             reference.data());
  const double reference_error = relative_error(reference, golden);
  EXPECT_LE(reference_error, kReferenceVsGolden);

  std::vector<float> eigen(golden.size(), NAN);
  CpuTransformer(weights).forward(risk.data(), start.data(), goal.data(), batch, eigen.data(), 2);
  const double eigen_error = relative_error(eigen, golden);
  EXPECT_LE(eigen_error, kEigenVsGolden);
  RecordProperty("reference_error", std::to_string(reference_error));
  RecordProperty("eigen_error", std::to_string(eigen_error));
  std::printf("%s: max abs error / max |output|: reference %.2e, eigen %.2e\n", GetParam(),
              reference_error, eigen_error);
}

INSTANTIATE_TEST_SUITE_P(Sets, PytorchGolden,
                         testing::Values("tiny-pre-cell-16x16", "tiny-post-cell-16x16",
                                         "tiny-pre-full-5x7", "tiny-post-full-5x7",
                                         "tiny-pre-cell-5x7-bf16", "tiny-post-full-8x8-1layer"),
                         [](const testing::TestParamInfo<const char*>& info) {
                           std::string name = info.param;
                           std::replace(name.begin(), name.end(), '-', '_');
                           return name;
                         });

TEST(PytorchGoldenMetadata, OutputScaleOffsetAndCapComeFromTheFile) {
  const auto weights =
      load_transformer(std::string(RISKSTAR_TEST_DATA) + "/golden/tiny-post-full-8x8-1layer.safetensors");
  EXPECT_EQ(weights.config.rows, 8);
  EXPECT_EQ(weights.config.n_layers, 1);
  EXPECT_EQ(weights.config.d_ff, 24);
  EXPECT_EQ(weights.config.norm, NormPlacement::post);
  EXPECT_FLOAT_EQ(weights.config.output_scale, 2.5f);
  EXPECT_FLOAT_EQ(weights.config.output_offset, 7.0f);
  EXPECT_FLOAT_EQ(weights.config.unreachable_cap, 40.0f);
}

}  // namespace
}  // namespace riskstar
