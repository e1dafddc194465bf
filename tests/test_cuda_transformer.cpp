// The whole CUDA forward pass (CudaTransformer) against the Eigen model (CpuTransformer) on random
// and shipped weights: several configurations (pre- and post-norm, full and cell input, 16 x 16
// and 5 x 7 grids, the paper's size), the single-query graph path and the chunked batch path.
// Skips with a message where no GPU is present.
#if defined(RISKSTAR_HAVE_CUDA)

#include <cuda_runtime.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <memory>
#include <random>
#include <stdexcept>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "engine/errors.h"
#include "kernels/cuda/batch_cut.h"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.h"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/fused_compact.cuh"
#include "kernels/cuda/transformer_cuda.h"
#include "kernels/learned_heuristic.h"
#include "kernels/safetensors.h"
#include "kernels/transformer_config.h"
#include "kernels/transformer_cpu.h"
#include "test_support.h"

namespace riskstar {
namespace {

#define REQUIRE_GPU()                                                                    \
  do {                                                                                   \
    std::string why_;                                                                    \
    if (!CudaTransformer::device_available(&why_)) GTEST_SKIP() << "skipped: " << why_; \
  } while (0)

struct Queries {
  std::vector<float> risk;
  std::vector<int> start, goal;
};

Queries random_queries(const TransformerConfig& config, int batch, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  const int T = config.tokens();
  Queries q;
  q.risk.resize(std::size_t(batch) * T);
  std::uniform_real_distribution<float> unit(0.0f, 1.0f);
  for (float& r : q.risk) {
    const float u = unit(rng);
    r = u < 0.2f ? 1.0f : (u < 0.4f ? 0.0f : 0.01f * unit(rng));  // the seed generator's mix
  }
  for (int b = 0; b < batch; ++b) {
    q.start.push_back(int(rng() % T));
    q.goal.push_back(int(rng() % T));
  }
  return q;
}

// forward_device on device copies of the batch's queries, the output poisoned (NaN bytes)
// before the run: the output, back on the host.
std::vector<float> forward_on_device(CudaTransformer& model, const Queries& q, int batch) {
  cuda::DeviceBuffer<float> risk, out(q.risk.size());
  cuda::DeviceBuffer<int> start, goal;
  risk.upload(q.risk.data(), q.risk.size());
  start.upload(q.start.data(), q.start.size());
  goal.upload(q.goal.data(), q.goal.size());
  CUDA_CHECK(cudaMemset(out.get(), 0xFF, out.size() * sizeof(float)));
  model.forward_device(risk.get(), start.get(), goal.get(), batch, out.get());
  model.synchronize();
  std::vector<float> result(out.size());
  out.download(result.data(), result.size());
  return result;
}

using test_support::relative_error;

// The weights as the bf16 path holds them (matrices and the biases its epilogues add), so the
// comparison measures the kernels' activation rounding, not the weights' storage.
TransformerWeights rounded_like_bf16_path(const TransformerWeights& weights) {
  TransformerWeights copy = weights;
  auto round = [&](const std::string& name) {
    for (float& v : copy.tensors.at(name).values) v = bf16_to_float(float_to_bf16(v));
  };
  if (copy.config.input_kind == InputKind::full) round("input.weight");
  for (int i = 0; i < copy.config.n_layers; ++i) {
    const std::string p = "blocks." + std::to_string(i) + ".";
    for (const char* name : {"attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight",
                             "ffn.fc1.weight", "ffn.fc1.bias", "ffn.fc2.weight"})
      round(p + name);
  }
  round("head.weight");
  return copy;
}

struct NamedModel {
  std::string name;
  TransformerWeights weights;
};

// The models the normed kernels take: random compact-128 and compact-256 weights (seeds `seed`
// and `seed + 1`), then the shipped wind-128 and wind-256 models where weights/ holds them.
std::vector<NamedModel> compact_models(std::uint64_t seed) {
  std::vector<NamedModel> models;
  models.push_back({"compact-128", random_transformer(transformer_preset("compact-128"), seed)});
  models.push_back(
      {"compact-256", random_transformer(transformer_preset("compact-256"), seed + 1)});
  const std::filesystem::path directory = std::filesystem::path(RISKSTAR_SOURCE_DIR) / "weights";
  for (const char* name : {"wind-128.safetensors", "wind-256.safetensors"})
    if (std::filesystem::exists(directory / name))
      models.push_back({name, load_transformer((directory / name).string())});
  return models;
}

struct Case {
  std::string name;
  TransformerConfig config;
};

TransformerConfig make_config(int rows, int cols, int channels, int layers, int heads, int ff,
                              InputKind input, NormPlacement norm) {
  TransformerConfig c;
  c.rows = rows;
  c.cols = cols;
  c.d_model = channels;
  c.n_layers = layers;
  c.n_heads = heads;
  c.d_ff = ff;
  c.input_kind = input;
  c.norm = norm;
  c.output_scale = 2.0f;
  c.output_offset = 0.25f;
  return c;
}

std::vector<Case> small_cases() {
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  return {
      {"compact-128", transformer_preset("compact-128")},
      {"compact-128-post", post},
      {"cell-5x7-pre", make_config(5, 7, 64, 2, 2, 128, InputKind::cell, NormPlacement::pre)},
      // head width 12: padded tensor-core tiles and scalar loads
      {"full-5x7-post", make_config(5, 7, 48, 2, 4, 96, InputKind::full, NormPlacement::post)},
      {"full-16x16-pre", make_config(16, 16, 64, 1, 2, 256, InputKind::full, NormPlacement::pre)},
      {"no-blocks-pre", make_config(16, 16, 32, 0, 2, 64, InputKind::cell, NormPlacement::pre)},
  };
}

// Batch 1 (graph replay), 7 in chunks of 3 (several passes, a partial last one), and 11 in one
// pass (the full input's matmul path).
void check_against_cpu(const TransformerWeights& weights, CudaPrecision precision,
                       double tolerance, const std::string& label, std::uint64_t seed) {
  const TransformerWeights reference_weights =
      precision == CudaPrecision::bf16 ? rounded_like_bf16_path(weights) : weights;
  const CpuTransformer cpu(reference_weights);
  CudaTransformer chunked(weights, precision, 3);
  CudaTransformer whole(weights, precision, 16);
  const int T = weights.config.tokens();
  for (int batch : {1, 7, 11}) {
    const Queries q = random_queries(weights.config, batch, seed + batch);
    std::vector<float> ref(std::size_t(batch) * T);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
    for (CudaTransformer* model : {&chunked, &whole}) {
      std::vector<float> out(ref.size(), NAN);
      model->forward(q.risk.data(), q.start.data(), q.goal.data(), batch, out.data());
      const double error = relative_error(out, ref);
      EXPECT_LT(error, tolerance) << label << " " << cuda_precision_name(precision) << " batch "
                                  << batch << " chunk " << model->max_chunk();
      if (precision == CudaPrecision::f32) {
        std::vector<float> again(ref.size(), NAN);
        model->forward(q.risk.data(), q.start.data(), q.goal.data(), batch, again.data());
        EXPECT_EQ(0, std::memcmp(out.data(), again.data(), out.size() * sizeof(float)))
            << label << ": repeated float32 runs differ (batch " << batch << ")";
      }
    }
  }
}

TEST(CudaTransformer, MatchesCpuOnRandomWeightsFloat32) {
  REQUIRE_GPU();
  std::uint64_t seed = 11;
  for (const Case& c : small_cases()) {
    const TransformerWeights weights = random_transformer(c.config, seed++);
    check_against_cpu(weights, CudaPrecision::f32, 2e-5, c.name, seed);
  }
}

TEST(CudaTransformer, MatchesCpuOnRandomWeightsBf16) {
  REQUIRE_GPU();
  std::uint64_t seed = 101;
  for (const Case& c : small_cases()) {
    const TransformerWeights weights = random_transformer(c.config, seed++);
    check_against_cpu(weights, CudaPrecision::bf16, 1e-2, c.name, seed);
  }
}

TEST(CudaTransformer, MatchesCpuOnPaperConfig) {
  REQUIRE_GPU();
  const TransformerWeights weights = random_transformer(transformer_preset("paper"), 7);
  const CpuTransformer cpu(weights);
  const TransformerWeights rounded = rounded_like_bf16_path(weights);
  const CpuTransformer cpu_rounded(rounded);
  const int T = weights.config.tokens();
  for (CudaPrecision precision : {CudaPrecision::f32, CudaPrecision::bf16}) {
    CudaTransformer model(weights, precision, 16);
    for (int batch : {1, 9}) {  // 9: the input matmul path, and a second chunk of one
      const Queries q = random_queries(weights.config, batch, 5 + batch);
      std::vector<float> ref(std::size_t(batch) * T), out(ref.size(), NAN);
      (precision == CudaPrecision::f32 ? cpu : cpu_rounded)
          .forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, out.data());
      EXPECT_LT(relative_error(out, ref), precision == CudaPrecision::f32 ? 2e-5 : 1e-2)
          << "paper " << cuda_precision_name(precision) << " batch " << batch;
    }
  }
}

TEST(CudaTransformer, MatchesCpuOnShippedWeights) {
  REQUIRE_GPU();
  const std::filesystem::path directory = std::filesystem::path(RISKSTAR_SOURCE_DIR) / "weights";
  std::vector<std::filesystem::path> files;
  if (std::filesystem::is_directory(directory))
    for (const auto& entry : std::filesystem::recursive_directory_iterator(directory))
      if (entry.path().extension() == ".safetensors") files.push_back(entry.path());
  if (files.empty()) GTEST_SKIP() << "skipped: no shipped weights under " << directory;
  for (const auto& file : files) {
    const TransformerWeights weights = load_transformer(file.string());
    check_against_cpu(weights, CudaPrecision::f32, 2e-5, file.filename().string(), 3);
    check_against_cpu(weights, CudaPrecision::bf16, 1e-2, file.filename().string(), 4);
  }
}

TEST(CudaTransformer, BackendAgreesWithCpuBackend) {
  REQUIRE_GPU();
  auto weights = std::make_shared<const TransformerWeights>(
      random_transformer(transformer_preset("compact-128"), 21));
  auto gpu = make_inference_backend(weights, "cuda", 1);
  auto cpu = make_inference_backend(weights, "cpu", 1);
  EXPECT_STREQ(gpu->device(), "cuda");
  EXPECT_NE(gpu->description().find("cuda ("), std::string::npos) << gpu->description();
  const int batch = 5, T = weights->config.tokens();
  const Queries q = random_queries(weights->config, batch, 77);
  std::vector<float> a(std::size_t(batch) * T, NAN), b(a.size(), NAN);
  gpu->forward(q.risk.data(), q.start.data(), q.goal.data(), batch, a.data());
  cpu->forward(q.risk.data(), q.start.data(), q.goal.data(), batch, b.data());
  EXPECT_LT(relative_error(a, b), 2e-5);
}

// The fused whole-model kernel beside cuBLASLt's per-op path on device-resident inputs: the
// output poisoned with NaN bytes before every run, the 1e-2 bf16 bound against the Eigen model
// on bf16-rounded weights, repeated runs bit-identical (no atomics, fixed reduction orders), the
// host path (batch 1: the graph) identical to forward_device, the kernel still taken at the end (a
// launch the device refused would fall back to the per-op path), and the cuBLASLt per-op path on
// the same model within the bound.
void check_fused_kernel(const TransformerWeights& weights, const std::string& label,
                        std::uint64_t seed) {
  const TransformerConfig& config = weights.config;
  std::string why;
  const int rows = cuda::fused_rows_per_block(config, &why);
  if (rows == 0) {
    ADD_FAILURE() << label << ": fused kernel unavailable: " << why;
    return;
  }
  const std::string name = "fused (" + std::to_string(rows) + " rows, " +
                           std::to_string(cuda::fused_warps_per_block(config, rows)) + " warps)";
  const TransformerWeights rounded = rounded_like_bf16_path(weights);
  const CpuTransformer cpu(rounded);
  CudaTransformer model(weights, CudaPrecision::bf16, cuda::kFusedMaxBatch);
  model.set_fused_kernel(true);
  const auto active = [&] { return model.fused_kernel_active(); };
  ASSERT_TRUE(active()) << label << ": the " << name << " does not take this model";
  const int T = config.tokens();
  // Also at 13 and 16 queries, where it may take 32 rows a block (fused_rows_for_batch).
  for (int batch : {1, 2, 5, 8, 13, 16}) {
    const Queries q = random_queries(config, batch, seed + batch);
    std::vector<float> ref(std::size_t(batch) * T);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
    std::vector<float> first;
    for (int repeat = 0; repeat < 2; ++repeat) {
      const std::vector<float> result = forward_on_device(model, q, batch);
      EXPECT_LT(relative_error(result, ref), 1e-2) << label << " " << name << " batch " << batch;
      if (repeat == 0) first = result;
      else
        EXPECT_EQ(0, std::memcmp(first.data(), result.data(), result.size() * sizeof(float)))
            << label << ": repeated " << name << " runs differ (batch " << batch << ")";
    }
    for (int repeat = 0; repeat < 2; ++repeat) {  // batch 1: capture, then replay
      std::vector<float> host_out(ref.size(), NAN);
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, host_out.data());
      EXPECT_EQ(0, std::memcmp(first.data(), host_out.data(), host_out.size() * sizeof(float)))
          << label << ": the host path (graph at batch 1) differs from forward_device, batch "
          << batch;
    }
  }
  EXPECT_TRUE(active()) << label << ": the " << name << " was refused at launch";
  model.set_fused_kernel(false);
  EXPECT_FALSE(active());
  const Queries q = random_queries(config, 3, seed);
  std::vector<float> per_op(std::size_t(3) * T, NAN), ref(per_op.size());
  model.forward(q.risk.data(), q.start.data(), q.goal.data(), 3, per_op.data());
  cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), 3, ref.data(), 0);
  EXPECT_LT(relative_error(per_op, ref), 1e-2) << label << " cuBLASLt per-op";
}

// check_fused_kernel on each case's random weights: case i draws its weights with seed
// first_seed + i and its queries with that seed times query_seed_factor.
void check_fused_kernel_on_random_weights(const std::vector<Case>& cases,
                                          std::uint64_t first_seed,
                                          std::uint64_t query_seed_factor) {
  std::uint64_t seed = first_seed;
  for (const Case& c : cases) {
    check_fused_kernel(random_transformer(c.config, seed), c.name, seed * query_seed_factor);
    ++seed;
  }
}

bool fused_device(std::string* why) {
  TransformerConfig probe = transformer_preset("compact-128");
  return cuda::fused_rows_per_block(probe, why) > 0;
}

// Runs check() with the fused kernel's 8-warp blocks, then with its 16-warp ones (which apply at 16
// rows a block: the models prepared in check() report which they got), and restores the setting
// the run started with (RISKSTAR_FUSED_WARPS).
template <typename Check>
void for_each_fused_warp_count(Check check) {
  const int initial = cuda::set_fused_warps(8);
  for (int warps : {8, 16}) {
    cuda::set_fused_warps(warps);
    const TransformerConfig compact = transformer_preset("compact-128");
    const int rows = cuda::fused_rows_per_block(compact, nullptr);
    if (rows == 16) {
      EXPECT_EQ(warps, cuda::fused_warps_per_block(compact, rows))
          << "compact-128 at 16 rows a block does not get the " << warps << "-warp kernel";
    }
    check();
  }
  cuda::set_fused_warps(initial);
}

TEST(CudaTransformer, FusedKernelMatchesCpuOnRandomWeights) {
  REQUIRE_GPU();
  std::string why;
  if (!fused_device(&why)) GTEST_SKIP() << "skipped: " << why;
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  TransformerConfig deep = transformer_preset("compact-128");
  deep.n_layers = 5;
  deep.output_scale = 3.0f;
  deep.output_offset = -1.0f;
  const std::vector<Case> cases = {
      {"compact-128", transformer_preset("compact-128")},
      {"compact-128-post", post},
      {"compact-256", transformer_preset("compact-256")},
      {"compact-128-5-blocks", deep},
      {"c128-h2-ff256-pre", make_config(16, 16, 128, 2, 2, 256, InputKind::cell, NormPlacement::pre)},
      {"c256-h4-ff512-post", make_config(16, 16, 256, 2, 4, 512, InputKind::cell, NormPlacement::post)},
      {"c256-h8-ff1536-pre", make_config(16, 16, 256, 1, 8, 1536, InputKind::cell, NormPlacement::pre)},
      {"c128-no-blocks-pre", make_config(16, 16, 128, 0, 4, 512, InputKind::cell, NormPlacement::pre)},
      {"c128-no-blocks-post", make_config(16, 16, 128, 0, 4, 512, InputKind::cell, NormPlacement::post)},
      {"c128-h4-ff256-pre", make_config(16, 16, 128, 2, 4, 256, InputKind::cell, NormPlacement::pre)},
      {"c128-h4-ff384-post", make_config(16, 16, 128, 2, 4, 384, InputKind::cell, NormPlacement::post)},
  };
  for_each_fused_warp_count([&] { check_fused_kernel_on_random_weights(cases, 301, 7); });
}

TEST(CudaTransformer, FusedKernelMatchesCpuOnShippedWeights) {
  REQUIRE_GPU();
  std::string why;
  if (!fused_device(&why)) GTEST_SKIP() << "skipped: " << why;
  const std::filesystem::path directory = std::filesystem::path(RISKSTAR_SOURCE_DIR) / "weights";
  int checked = 0;
  for (const char* name : {"wind-128.safetensors", "wind-256.safetensors", "wind-compact.safetensors",
                           "random-128.safetensors", "random-128-paperlabels.safetensors"}) {
    const std::filesystem::path file = directory / name;
    if (!std::filesystem::exists(file)) continue;
    const TransformerWeights weights = load_transformer(file.string());
    for_each_fused_warp_count([&] { check_fused_kernel(weights, name, 17); });
    ++checked;
  }
  if (checked == 0) GTEST_SKIP() << "skipped: no compact weights under " << directory;
}

// The phase profile's stamped kernel is the plain one plus clock stores: the same table, bit for
// bit, at both widths and head sizes it is built for; every phase is timed (none negative), and
// the phases fit inside the launch's span.
TEST(CudaTransformer, FusedPhaseProfileMatchesThePlainKernel) {
  REQUIRE_GPU();
  std::string why;
  if (!fused_device(&why)) GTEST_SKIP() << "skipped: " << why;
  int seed = 40;
  for (const TransformerConfig& config :
       {transformer_preset("compact-128"), transformer_preset("compact-256"),
        make_config(16, 16, 128, 2, 2, 256, InputKind::cell, NormPlacement::pre),
        make_config(16, 16, 256, 1, 4, 512, InputKind::cell, NormPlacement::post)}) {
    SCOPED_TRACE("d_model " + std::to_string(config.d_model) + ", head width " +
                 std::to_string(config.head_dim()) + ", " + std::to_string(config.n_layers) +
                 " layers");
    const TransformerWeights weights = random_transformer(config, ++seed);
    CudaTransformer model(weights, CudaPrecision::bf16);
    model.set_fused_kernel(true);
    ASSERT_TRUE(model.fused_kernel_active());
    std::mt19937 rng(static_cast<unsigned>(seed));
    std::uniform_real_distribution<float> unit(0.0f, 1.0f);
    const int T = config.tokens();
    std::vector<float> risk(static_cast<std::size_t>(T));
    for (float& r : risk) r = unit(rng) < 0.2f ? 1.0f : unit(rng) * 0.9f;
    const int start = 3, goal = T - 5;
    std::vector<float> plain(static_cast<std::size_t>(T), std::nanf(""));
    model.forward(risk.data(), &start, &goal, 1, plain.data());
    const CudaTransformer::FusedPhaseProfile profile =
        model.fused_phase_profile(risk.data(), start, goal, 5);
    ASSERT_EQ(profile.names, cuda::fused_phase_names(config.n_layers));
    ASSERT_EQ(profile.median_us.size(), profile.names.size());
    ASSERT_EQ(profile.out.size(), plain.size());
    EXPECT_EQ(std::memcmp(profile.out.data(), plain.data(), sizeof(float) * plain.size()), 0);
    double sum = 0.0;
    for (std::size_t p = 0; p < profile.names.size(); ++p) {
      EXPECT_GE(profile.median_us[p], 0.0) << profile.names[p];
      sum += profile.median_us[p];
    }
    EXPECT_GT(sum, 0.0);
    // Medians of medians need not add up exactly; a sum far past the span would mean a wrong rate.
    EXPECT_LT(sum, 1.5 * profile.kernel_us + 2.0);
    EXPECT_GE(profile.start_spread_us, 0.0);
  }
  // The float32 engine has no fused kernel: an empty profile, not an error.
  CudaTransformer f32(random_transformer(transformer_preset("compact-128"), 3), CudaPrecision::f32);
  std::vector<float> risk(256, 0.1f);
  EXPECT_TRUE(f32.fused_phase_profile(risk.data(), 0, 255, 3).names.empty());
}

// The weight ring's packing, checked on the host (no GPU needed): every element of a 256 x 384
// matrix lands where the kernel's lane (g, q) of warp w reads it, found here from the element's
// own coordinates (the inverse of append_fused_weight_stream's loops).
TEST(FusedWeightStream, PacksEachWarpsFragmentsInLaneOrder) {
  const int N = 256, K = 384;
  std::vector<__nv_bfloat16> matrix(std::size_t(N) * K);
  for (std::size_t i = 0; i < matrix.size(); ++i) {
    const auto bits = static_cast<std::uint16_t>(i * 40503u);  // distinct 16-bit patterns
    std::memcpy(static_cast<void*>(&matrix[i]), &bits, sizeof bits);
  }
  std::vector<__nv_bfloat16> stream(5);  // appends after what is already there
  cuda::append_fused_weight_stream(matrix.data(), N, K, stream);
  ASSERT_EQ(stream.size(), 5 + matrix.size());
  int misplaced = 0;
  for (int n = 0; n < N; ++n)
    for (int k = 0; k < K; ++k) {
      const int chunk = (n / 128) * (K / 128) + k / 128;
      const int warp = (n % 128) / 16, t = (n % 16) / 8, g = n % 8;
      const int c = (k % 128) / 32, q = (k % 32) / 8, e = k % 8;
      const std::size_t at = 5 + std::size_t(chunk) * cuda::kFusedChunkElements +
                             ((warp * 4 + c) * 2 + t) * 256 + (g * 4 + q) * 8 + e;
      if (std::memcmp(&stream[at], &matrix[std::size_t(n) * K + k], 2) != 0) ++misplaced;
    }
  EXPECT_EQ(misplaced, 0);
  std::vector<__nv_bfloat16> unused;
  EXPECT_THROW(cuda::append_fused_weight_stream(matrix.data(), 200, K, unused), std::invalid_argument);
}

// The fused kernel's rows a block by batch (host only): 16 while the batch's clusters of 16 run
// at once, then 32 where clusters of 8 take enough fewer waves to pay for their 1.41 times
// longer wave.
TEST(FusedRowsForBatch, TakesTheWideKernelWhereItSavesAWave) {
  EXPECT_EQ(cuda::fused_rows_for_batch(1, 7, 14), 16);
  EXPECT_EQ(cuda::fused_rows_for_batch(7, 7, 14), 16);
  EXPECT_EQ(cuda::fused_rows_for_batch(8, 7, 14), 32);   // 2 waves of 16 against 1 of 32
  EXPECT_EQ(cuda::fused_rows_for_batch(15, 7, 14), 32);  // 3 waves against 2 x 1.41
  EXPECT_EQ(cuda::fused_rows_for_batch(22, 7, 8), 16);   // 4 waves against 3 x 1.41
  EXPECT_EQ(cuda::fused_rows_for_batch(8, 8, 16), 16);
  EXPECT_EQ(cuda::fused_rows_for_batch(8, 7, 0), 16);    // no 32-row kernel
  EXPECT_EQ(cuda::fused_rows_for_batch(8, 0, 14), 32);   // no 16-row kernel
}

// The resident single query answers with the one-node graph's table, bit for bit (the same
// kernel body), query after query: 14 in a row run the weight ring and the parameter buffers
// round the model several times (5 blocks: past the 4 L wrap of its layer count), at every width,
// head width and norm placement, with 0 and 1 blocks. Then the kernel leaves after its idle wait
// and the next query launches it again; batches still run beside it; and turning it off stops it.
TEST(CudaTransformer, ResidentSingleQueryMatchesTheGraph) {
  REQUIRE_GPU();
  std::string why;
  if (!fused_device(&why)) GTEST_SKIP() << "skipped: " << why;
  if (cuda::fused_rows_per_block(transformer_preset("compact-128"), nullptr) != 16)
    GTEST_SKIP() << "skipped: the fused kernel runs 32 rows a block here (no cluster of 16)";
  const int initial_warps = cuda::set_fused_warps(8);
  TransformerConfig deep = transformer_preset("compact-128");
  deep.n_layers = 5;
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  const std::vector<Case> cases = {
      {"compact-128", transformer_preset("compact-128")},
      {"compact-128-5-blocks", deep},
      {"compact-128-post", post},
      {"compact-256", transformer_preset("compact-256")},
      {"c128-h2-ff256-pre", make_config(16, 16, 128, 2, 2, 256, InputKind::cell, NormPlacement::pre)},
      {"c256-h4-ff512-1-block", make_config(16, 16, 256, 1, 4, 512, InputKind::cell, NormPlacement::post)},
      {"c128-no-blocks-pre", make_config(16, 16, 128, 0, 4, 512, InputKind::cell, NormPlacement::pre)},
  };
  std::uint64_t seed = 500;
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    CudaTransformer model(random_transformer(c.config, ++seed), CudaPrecision::bf16);
    model.set_fused_kernel(true);
    ASSERT_TRUE(model.fused_kernel_active());
    const int T = c.config.tokens();
    const Queries q = random_queries(c.config, 14, seed);
    std::vector<float> graph(q.risk.size()), resident(q.risk.size(), std::nanf(""));
    model.set_resident_single_query(false);
    for (int i = 0; i < 14; ++i)
      model.forward(q.risk.data() + i * T, &q.start[i], &q.goal[i], 1, graph.data() + i * T);
    model.set_resident_single_query(true, 1'000'000);
    ASSERT_TRUE(model.resident_single_query_active());
    EXPECT_EQ(model.resident_launches(), 0);
    for (int i = 0; i < 14; ++i) {
      model.begin_single_query(q.risk.data() + i * T, q.start[i], q.goal[i]);
      model.finish_single_query(resident.data() + i * T);
    }
    EXPECT_EQ(model.resident_launches(), 1);
    for (int i = 0; i < 14; ++i)
      EXPECT_EQ(std::memcmp(graph.data() + i * T, resident.data() + i * T, sizeof(float) * T), 0)
          << "query " << i;

    // A short idle wait: the kernel leaves between queries, and the next one relaunches it.
    model.set_resident_single_query(true, 200);
    std::vector<float> again(static_cast<std::size_t>(T), std::nanf(""));
    for (int i = 0; i < 3; ++i) {
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
      model.forward(q.risk.data() + i * T, &q.start[i], &q.goal[i], 1, again.data());
      EXPECT_EQ(std::memcmp(graph.data() + i * T, again.data(), sizeof(float) * T), 0)
          << "query " << i << " after an idle exit";
    }
    EXPECT_EQ(model.resident_launches(), 3);

    // A batch beside the resident kernel (it waits between queries; the batch has its own K/V).
    std::vector<float> batch(q.risk.size(), std::nanf(""));
    model.set_resident_single_query(true, 1'000'000);
    model.forward(q.risk.data(), &q.start[0], &q.goal[0], 1, again.data());
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), 3, batch.data());
    model.forward(q.risk.data() + 4 * T, &q.start[4], &q.goal[4], 1, again.data());
    EXPECT_EQ(std::memcmp(graph.data() + 4 * T, again.data(), sizeof(float) * T), 0);
    model.set_resident_single_query(false);
    EXPECT_FALSE(model.resident_single_query_active());
    EXPECT_EQ(model.resident_launches(), 0);
    model.forward(q.risk.data() + 5 * T, &q.start[5], &q.goal[5], 1, again.data());
    EXPECT_EQ(std::memcmp(graph.data() + 5 * T, again.data(), sizeof(float) * T), 0);
  }
  // Off the fused kernel (float32, or the fused kernel turned off) it does not apply.
  CudaTransformer f32(random_transformer(transformer_preset("compact-128"), 3), CudaPrecision::f32);
  f32.set_resident_single_query(true);
  EXPECT_FALSE(f32.resident_single_query_active());
  CudaTransformer per_op(random_transformer(transformer_preset("compact-128"), 4), CudaPrecision::bf16);
  per_op.set_fused_kernel(false);
  per_op.set_resident_single_query(true);
  EXPECT_FALSE(per_op.resident_single_query_active());
  cuda::set_fused_warps(initial_warps);
}

TEST(CudaTransformer, FusedKernelOnlyWhereSupported) {
  REQUIRE_GPU();
  const TransformerWeights compact = random_transformer(transformer_preset("compact-128"), 5);
  // Asked for, the fused kernel still stays off where it does not apply.
  const auto fused_when_asked = [](const TransformerWeights& weights, CudaPrecision precision) {
    CudaTransformer model(weights, precision);
    model.set_fused_kernel(true);
    return model.fused_kernel_active();
  };
  EXPECT_TRUE(fused_when_asked(compact, CudaPrecision::bf16));
  EXPECT_FALSE(fused_when_asked(compact, CudaPrecision::f32));
  const TransformerWeights full =
      random_transformer(make_config(16, 16, 128, 1, 4, 256, InputKind::full, NormPlacement::pre), 6);
  EXPECT_FALSE(fused_when_asked(full, CudaPrecision::bf16));
  const TransformerWeights small = random_transformer(
      make_config(5, 7, 128, 1, 4, 256, InputKind::cell, NormPlacement::pre), 8);
  EXPECT_FALSE(fused_when_asked(small, CudaPrecision::bf16));
}

// The bf16 residual stream (set_bf16_residual) against the Eigen model (float32 stream) and the
// float32-stream path of the same model: random compact and paper weights, the shipped compact
// ones, in chunks (150 queries: 64, 64, 22; the paper's model 12); repeats bit for bit; 3
// queries keep the float32 stream. Each error is printed, so the precision cost of the option
// is on record. Post-norm and float32 models refuse it.
TEST(CudaTransformer, Bf16ResidualMatchesCpu) {
  REQUIRE_GPU();
  struct Model {
    std::string name;
    TransformerWeights weights;
    int batch;
  };
  std::vector<Model> models;
  for (const char* preset : {"compact-128", "compact-256"})
    models.push_back({preset, random_transformer(transformer_preset(preset), 61), 150});
  models.push_back({"paper", random_transformer(transformer_preset("paper"), 62), 12});
  const std::filesystem::path directory = std::filesystem::path(RISKSTAR_SOURCE_DIR) / "weights";
  for (const char* name : {"wind-128.safetensors", "wind-256.safetensors"})
    if (std::filesystem::exists(directory / name))
      models.push_back({name, load_transformer((directory / name).string()), 150});
  for (const Model& m : models) {
    const TransformerWeights rounded = rounded_like_bf16_path(m.weights);
    const CpuTransformer cpu(rounded);
    CudaTransformer model(m.weights, CudaPrecision::bf16, 64);
    const int T = m.weights.config.tokens();
    const Queries q = random_queries(m.weights.config, m.batch, 63);
    std::vector<float> ref(std::size_t(m.batch) * T), stream32(ref.size(), NAN),
        first(ref.size(), NAN), second(ref.size(), NAN);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), m.batch, ref.data(), 0);
    model.set_bf16_residual(false);  // the float32 stream (the bf16 one is the default)
    EXPECT_FALSE(model.bf16_residual_active()) << m.name;
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), m.batch, stream32.data());
    model.set_bf16_residual(true);
    ASSERT_TRUE(model.bf16_residual_active()) << m.name;
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), m.batch, first.data());
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), m.batch, second.data());
    const double error = relative_error(first, ref), error32 = relative_error(stream32, ref);
    std::printf("[ bf16 residual ] %s: relative error %.2e (float32 stream %.2e)\n", m.name.c_str(),
                error, error32);
    EXPECT_LT(error, 1e-2) << m.name;
    EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
        << m.name << ": repeated runs differ";
    // Chunks of up to 8 queries keep the float32 stream: the same bits with the option on.
    std::vector<float> small_on(std::size_t(3) * T, NAN), small_off(small_on.size(), NAN);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), 3, small_on.data());
    model.set_bf16_residual(false);
    EXPECT_FALSE(model.bf16_residual_active()) << m.name;
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), 3, small_off.data());
    EXPECT_EQ(0, std::memcmp(small_on.data(), small_off.data(), small_on.size() * sizeof(float)))
        << m.name << ": 3 queries took the bf16 stream";
  }
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  CudaTransformer post_model(random_transformer(post, 64), CudaPrecision::bf16);
  post_model.set_bf16_residual(true);
  EXPECT_FALSE(post_model.bf16_residual_active());
  CudaTransformer f32(random_transformer(transformer_preset("compact-128"), 65),
                      CudaPrecision::f32);
  f32.set_bf16_residual(true);
  EXPECT_FALSE(f32.bf16_residual_active());
}

// The normed matmul and the normed FFN are on by default wherever they take the model
// (bench/HISTORY.md "v28"; set_norm_matmul and set_norm_ffn leave out the models they do not
// take, as NormFfnMatchesCpu checks), and each environment variable's "0" turns its kernel off.
// No GPU needed.
TEST(CudaTransformer, NormedKernelsAreTheDefault) {
  if (std::getenv("RISKSTAR_CUDA_NORM_MATMUL") != nullptr ||
      std::getenv("RISKSTAR_CUDA_NORM_FFN") != nullptr)
    GTEST_SKIP() << "skipped: RISKSTAR_CUDA_NORM_MATMUL or RISKSTAR_CUDA_NORM_FFN is set";
  EXPECT_TRUE(CudaTransformer::default_norm_matmul());
  EXPECT_TRUE(CudaTransformer::default_norm_ffn());
  setenv("RISKSTAR_CUDA_NORM_MATMUL", "0", 1);
  setenv("RISKSTAR_CUDA_NORM_FFN", "0", 1);
  EXPECT_FALSE(CudaTransformer::default_norm_matmul());
  EXPECT_FALSE(CudaTransformer::default_norm_ffn());
  unsetenv("RISKSTAR_CUDA_NORM_MATMUL");
  unsetenv("RISKSTAR_CUDA_NORM_FFN");
}

// Our kernels as programmatic dependent launches (cuda::set_dependent_launches, the default):
// the same kernels in the same order, each waiting for the grid ahead of it, so every output
// equals the plain launches' bit for bit: one query through the single-query graph (captured with each
// setting), 3 queries, and 40 (the bf16 stream's chunk), per-op, for each width and precision.
TEST(CudaTransformer, DependentLaunchesMatchPlainLaunches) {
  REQUIRE_GPU();
  struct Model {
    const char* preset;
    CudaPrecision precision;
  };
  const bool setting = cuda::set_dependent_launches(false);
  const Model models[] = {{"paper", CudaPrecision::bf16},
                          {"compact-128", CudaPrecision::bf16},
                          {"compact-256", CudaPrecision::bf16},
                          {"compact-256", CudaPrecision::f32}};
  for (const Model& m : models) {
    const TransformerWeights weights = random_transformer(transformer_preset(m.preset), 91);
    const int T = weights.config.tokens();
    for (int batch : {1, 3, 40}) {
      const Queries q = random_queries(weights.config, batch, 93 + batch);
      std::vector<float> plain(std::size_t(batch) * T, NAN), dependent(plain.size(), NAN);
      for (bool on : {false, true}) {
        cuda::set_dependent_launches(on);
        CudaTransformer model(weights, m.precision);
        model.set_fused_kernel(false);
        model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch,
                      on ? dependent.data() : plain.data());
      }
      const std::string where = std::string(m.preset) + " " +
                                cuda_precision_name(m.precision) + ", " +
                                std::to_string(batch) + " queries";
      EXPECT_TRUE(std::all_of(plain.begin(), plain.end(), [](float v) { return std::isfinite(v); }))
          << where;
      EXPECT_EQ(0, std::memcmp(plain.data(), dependent.data(), plain.size() * sizeof(float)))
          << where << ": dependent launches changed the result";
    }
  }
  cuda::set_dependent_launches(setting);
}

// The small chunks' projections on the row-block matmul where it beats cuBLASLt (the default
// where the device has sm_90a) against the CPU model and against cuBLASLt alone: the paper
// configuration at one query (the single-query graph) and three, compact-256 at one and eight;
// repeated runs bit-identical, and a second model of the same weights gives the same bits (the
// per-shape choice is the process's). Float32 models and the bf16 stream's chunks never take it.
TEST(CudaTransformer, RowBlockMatmulMatchesCpu) {
  REQUIRE_GPU();
  for (const char* preset : {"paper", "compact-256"}) {
    const TransformerWeights weights = random_transformer(transformer_preset(preset), 98);
    CudaTransformer model(weights, CudaPrecision::bf16);
    model.set_fused_kernel(false);
    model.set_norm_epilogue(false);  // all four projections on the matmul compared
    model.set_row_block_matmul(true);
    if (!model.row_block_matmul_active()) {
      std::printf("[ NOTE     ] %s: no row-block matmul here (compute capability 9.0 and an "
                  "sm_90a build): not checked\n", preset);
      return;
    }
    EXPECT_TRUE(model.row_block_matmul_applies(1)) << preset;
    EXPECT_TRUE(model.row_block_matmul_applies(8)) << preset;
    EXPECT_FALSE(model.row_block_matmul_applies(9)) << preset << ": the bf16 stream's chunk";
    const TransformerWeights rounded = rounded_like_bf16_path(weights);
    const CpuTransformer cpu(rounded);
    const int T = weights.config.tokens();
    for (int batch : {1, std::string(preset) == "paper" ? 3 : 8}) {
      const Queries q = random_queries(weights.config, batch, 99 + batch);
      std::vector<float> ref(std::size_t(batch) * T), first(ref.size(), NAN),
          second(ref.size(), NAN), other(ref.size(), NAN), lt(ref.size(), NAN);
      cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
      model.set_row_block_matmul(true);
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, first.data());
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, second.data());
      {
        CudaTransformer again(weights, CudaPrecision::bf16);
        again.set_fused_kernel(false);
        again.set_norm_epilogue(false);
        again.set_row_block_matmul(true);
        again.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, other.data());
      }
      model.set_row_block_matmul(false);
      EXPECT_FALSE(model.row_block_matmul_applies(batch));
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, lt.data());
      const double error = relative_error(first, ref), lt_error = relative_error(lt, ref);
      std::printf("[ row-block matmul ] %s, %d queries: relative error %.2e (cuBLASLt %.2e)\n",
                  preset, batch, error, lt_error);
      EXPECT_LT(error, 1e-2) << preset << " batch " << batch;
      EXPECT_LT(error, 2.0 * lt_error + 1e-3) << preset << " batch " << batch;
      EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
          << preset << " batch " << batch << ": repeated runs differ";
      EXPECT_EQ(0, std::memcmp(first.data(), other.data(), first.size() * sizeof(float)))
          << preset << " batch " << batch << ": a second model differs";
    }
  }
  CudaTransformer f32(random_transformer(transformer_preset("compact-256"), 96), CudaPrecision::f32);
  f32.set_row_block_matmul(true);
  EXPECT_FALSE(f32.row_block_matmul_active());
}

// proj + LN2 and fc2 + the next LN1 (ln_f after the last block) as row-block kernels with the
// LayerNorm in their epilogue (set_norm_epilogue; opt-in, where the device has sm_90a) against
// the CPU model and against the same model with it off: compact-256 and compact-128 (the fused
// kernel off) at one query (the single-query graph) and eight, and a 5-block compact-128; repeated
// runs bit-identical, the host path identical to forward_device. The bf16 stream's chunks, the
// paper's width, post-norm and float32 models never take it.
TEST(CudaTransformer, NormEpilogueMatchesCpu) {
  REQUIRE_GPU();
  TransformerConfig deep = transformer_preset("compact-128");
  deep.n_layers = 5;
  // The cell input writes the first LN1 too; the full input's GEMV leaves it to the LayerNorm
  // kernel.
  TransformerConfig full_input = transformer_preset("compact-128");
  full_input.input_kind = InputKind::full;
  const std::vector<Case> cases = {{"compact-256", transformer_preset("compact-256")},
                                   {"compact-128", transformer_preset("compact-128")},
                                   {"compact-128-5-blocks", deep},
                                   {"compact-128-full-input", full_input}};
  std::uint64_t seed = 120;
  for (const Case& c : cases) {
    const TransformerWeights weights = random_transformer(c.config, ++seed);
    CudaTransformer model(weights, CudaPrecision::bf16);
    model.set_fused_kernel(false);
    model.set_norm_epilogue(true);
    if (!model.norm_epilogue_active()) {
      std::printf("[ NOTE     ] %s: no row-block LayerNorm epilogue here (compute capability 9.0 "
                  "and an sm_90a build): not checked\n", c.name.c_str());
      return;
    }
    EXPECT_TRUE(model.norm_epilogue_applies(1)) << c.name;
    EXPECT_TRUE(model.norm_epilogue_applies(8)) << c.name;
    EXPECT_FALSE(model.norm_epilogue_applies(9)) << c.name << ": the bf16 stream's chunk";
    const TransformerWeights rounded = rounded_like_bf16_path(weights);
    const CpuTransformer cpu(rounded);
    const int T = weights.config.tokens();
    for (int batch : {1, 8}) {
      const Queries q = random_queries(weights.config, batch, seed * 10 + batch);
      std::vector<float> ref(std::size_t(batch) * T), first(ref.size(), NAN),
          second(ref.size(), NAN), host(ref.size(), NAN), off(ref.size(), NAN);
      cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
      model.set_norm_epilogue(true);
      first = forward_on_device(model, q, batch);
      second = forward_on_device(model, q, batch);
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, host.data());
      model.set_norm_epilogue(false);
      EXPECT_FALSE(model.norm_epilogue_applies(batch));
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, off.data());
      const double error = relative_error(first, ref), off_error = relative_error(off, ref);
      std::printf("[ norm epilogue ] %s, %d queries: relative error %.2e (LayerNorm kernels %.2e)\n",
                  c.name.c_str(), batch, error, off_error);
      EXPECT_LT(error, 1e-2) << c.name << " batch " << batch;
      EXPECT_LT(error, 2.0 * off_error + 1e-3) << c.name << " batch " << batch;
      EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
          << c.name << " batch " << batch << ": repeated runs differ";
      EXPECT_EQ(0, std::memcmp(first.data(), host.data(), first.size() * sizeof(float)))
          << c.name << " batch " << batch << ": the host path (graph at batch 1) differs";
    }
  }
  CudaTransformer paper(random_transformer(transformer_preset("paper"), 130), CudaPrecision::bf16, 8);
  paper.set_norm_epilogue(true);
  EXPECT_FALSE(paper.norm_epilogue_active());
  TransformerConfig post = transformer_preset("compact-256");
  post.norm = NormPlacement::post;
  CudaTransformer post_model(random_transformer(post, 131), CudaPrecision::bf16);
  post_model.set_norm_epilogue(true);
  EXPECT_FALSE(post_model.norm_epilogue_active());
  CudaTransformer f32(random_transformer(transformer_preset("compact-256"), 132), CudaPrecision::f32);
  f32.set_norm_epilogue(true);
  EXPECT_FALSE(f32.norm_epilogue_active());
}

// The LayerNorm epilogue is off unless RISKSTAR_CUDA_NORM_EPILOGUE=1 (until a GPU run has
// measured it). No GPU needed.
TEST(CudaTransformer, NormEpilogueIsOptIn) {
  if (std::getenv("RISKSTAR_CUDA_NORM_EPILOGUE") != nullptr)
    GTEST_SKIP() << "skipped: RISKSTAR_CUDA_NORM_EPILOGUE is set";
  EXPECT_FALSE(CudaTransformer::default_norm_epilogue());
  setenv("RISKSTAR_CUDA_NORM_EPILOGUE", "1", 1);
  EXPECT_TRUE(CudaTransformer::default_norm_epilogue());
  setenv("RISKSTAR_CUDA_NORM_EPILOGUE", "0", 1);
  EXPECT_FALSE(CudaTransformer::default_norm_epilogue());
  unsetenv("RISKSTAR_CUDA_NORM_EPILOGUE");
}

// The row-block matmul is on unless RISKSTAR_CUDA_ROW_BLOCK_MATMUL=0. No GPU needed.
TEST(CudaTransformer, RowBlockMatmulIsTheDefault) {
  if (std::getenv("RISKSTAR_CUDA_ROW_BLOCK_MATMUL") != nullptr)
    GTEST_SKIP() << "skipped: RISKSTAR_CUDA_ROW_BLOCK_MATMUL is set";
  EXPECT_TRUE(CudaTransformer::default_row_block_matmul());
  setenv("RISKSTAR_CUDA_ROW_BLOCK_MATMUL", "0", 1);
  EXPECT_FALSE(CudaTransformer::default_row_block_matmul());
  unsetenv("RISKSTAR_CUDA_ROW_BLOCK_MATMUL");
}

// LN1 + QKV and LN2 + fc1 as normed matmuls (set_norm_matmul; on the bf16 stream where the device
// has sm_90a, on by default) against the CPU model and against the LayerNorm kernels + cuBLASLt,
// with the normed FFN off so that LN2 + fc1 takes the normed matmul too. 150 queries in chunks
// of 64: at d_model 256 the last chunk (22 queries) keeps the LayerNorm kernels.
TEST(CudaTransformer, NormMatmulMatchesCpu) {
  REQUIRE_GPU();
  const int batch = 150;
  for (const NamedModel& m : compact_models(71)) {
    CudaTransformer model(m.weights, CudaPrecision::bf16, 64);
    model.set_bf16_residual(true);
    model.set_norm_ffn(false);
    model.set_norm_matmul(true);
    if (!model.norm_matmul_active()) {
      std::printf("[ NOTE     ] %s: no normed matmul here (compute capability 9.0 and an sm_90a "
                  "build): not checked\n", m.name.c_str());
      continue;
    }
    EXPECT_FALSE(model.norm_matmul_applies(8)) << m.name << ": 8 queries keep the float32 stream";
    EXPECT_EQ(m.weights.config.d_model < 256, model.norm_matmul_applies(32)) << m.name;
    EXPECT_TRUE(model.norm_matmul_applies(64)) << m.name;
    const TransformerWeights rounded = rounded_like_bf16_path(m.weights);
    const CpuTransformer cpu(rounded);
    const int T = m.weights.config.tokens();
    const Queries q = random_queries(m.weights.config, batch, 73);
    std::vector<float> ref(std::size_t(batch) * T), first(ref.size(), NAN),
        second(ref.size(), NAN), unfused(ref.size(), NAN);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, first.data());
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, second.data());
    model.set_norm_matmul(false);
    EXPECT_FALSE(model.norm_matmul_active());
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, unfused.data());
    const double error = relative_error(first, ref), unfused_error = relative_error(unfused, ref);
    std::printf("[ normed matmul ] %s: relative error %.2e (LayerNorm kernels + cuBLASLt %.2e)\n",
                m.name.c_str(), error, unfused_error);
    EXPECT_LT(error, 1e-2) << m.name;
    EXPECT_LT(error, 2.0 * unfused_error + 1e-3) << m.name;
    EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
        << m.name << ": repeated runs differ";
  }
  // Where it does not apply: the paper's width, and float32 models.
  CudaTransformer paper(random_transformer(transformer_preset("paper"), 74), CudaPrecision::bf16, 8);
  paper.set_norm_matmul(true);
  EXPECT_FALSE(paper.norm_matmul_active());
  CudaTransformer f32(random_transformer(transformer_preset("compact-256"), 75), CudaPrecision::f32);
  f32.set_norm_matmul(true);
  EXPECT_FALSE(f32.norm_matmul_active());
}

// Each FFN sublayer as the normed FFN (set_norm_ffn; bf16 stream, chunks of 64 queries or more,
// where the device has sm_90a), with the QKV side on the LayerNorm kernels and on normed
// matmuls, against the CPU model and against the per-op FFN. 150 queries in chunks of 64: two
// chunks take the kernel, the last (22 queries) the per-op FFN.
TEST(CudaTransformer, NormFfnMatchesCpu) {
  REQUIRE_GPU();
  const int batch = 150;
  for (const NamedModel& m : compact_models(81)) {
    CudaTransformer model(m.weights, CudaPrecision::bf16, 64);
    model.set_bf16_residual(true);
    model.set_norm_ffn(true);
    if (!model.norm_ffn_active()) {
      std::printf("[ NOTE     ] %s: no normed FFN here (compute capability 9.0 and an sm_90a "
                  "build): not checked\n", m.name.c_str());
      continue;
    }
    EXPECT_TRUE(model.norm_ffn_applies(64)) << m.name;
    EXPECT_FALSE(model.norm_ffn_applies(63)) << m.name;
    const TransformerWeights rounded = rounded_like_bf16_path(m.weights);
    const CpuTransformer cpu(rounded);
    const int T = m.weights.config.tokens();
    const Queries q = random_queries(m.weights.config, batch, 83);
    std::vector<float> ref(std::size_t(batch) * T), unfused(ref.size(), NAN);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
    model.set_norm_ffn(false);
    EXPECT_FALSE(model.norm_ffn_active());
    model.set_norm_matmul(false);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, unfused.data());
    const double unfused_error = relative_error(unfused, ref);
    model.set_norm_ffn(true);
    for (bool norm_matmul : {false, true}) {
      model.set_norm_matmul(norm_matmul);
      std::vector<float> first(ref.size(), NAN), second(ref.size(), NAN);
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, first.data());
      model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, second.data());
      const double error = relative_error(first, ref);
      const std::string where = m.name + (norm_matmul ? ", normed matmuls" : ", LayerNorm kernels");
      std::printf("[ normed FFN ] %s: relative error %.2e (per-op FFN %.2e)\n", where.c_str(),
                  error, unfused_error);
      EXPECT_LT(error, 1e-2) << where;
      EXPECT_LT(error, 2.0 * unfused_error + 1e-3) << where;
      EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
          << where << ": repeated runs differ";
    }
  }
  // Where it does not apply: the paper's width, and float32 models.
  CudaTransformer paper(random_transformer(transformer_preset("paper"), 84), CudaPrecision::bf16, 8);
  paper.set_norm_ffn(true);
  EXPECT_FALSE(paper.norm_ffn_active());
  CudaTransformer f32(random_transformer(transformer_preset("compact-256"), 85), CudaPrecision::f32);
  f32.set_norm_ffn(true);
  EXPECT_FALSE(f32.norm_ffn_active());
}

// Chunks spread over several lanes (set_lanes: a workspace and a stream each, forked from the
// model's stream and joined back) give the bits of the same cut on one lane, on the host path and
// on device pointers, with the output poisoned before each run; against the Eigen model within the
// precision's bound; and repeat bit for bit. 75 queries in chunks of 16 (16, 16, 16, 16, 11), 37
// (16, 16, 5: the last on the small-batch path) and, in chunks of 4, 11 (4, 4, 3: the small-batch
// path, the fused kernel among them, on three lanes at once), with 3 lanes, so that lanes take
// several chunks; then the budget's layout on 2 lanes, and the single-query graph captured again.
TEST(CudaTransformer, LanesGiveTheBitsOfOneLane) {
  REQUIRE_GPU();
  struct Case {
    std::string name;
    TransformerConfig config;
    CudaPrecision precision;
    double tolerance;
  };
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  const std::vector<Case> cases = {
      {"compact-256 bf16", transformer_preset("compact-256"), CudaPrecision::bf16, 1e-2},
      {"compact-128 bf16", transformer_preset("compact-128"), CudaPrecision::bf16, 1e-2},
      {"compact-128 float32", transformer_preset("compact-128"), CudaPrecision::f32, 1e-4},
      {"compact-128-post bf16", post, CudaPrecision::bf16, 1e-2},
      {"full-16x16-pre bf16",
       make_config(16, 16, 64, 1, 2, 256, InputKind::full, NormPlacement::pre),
       CudaPrecision::bf16, 1e-2},
  };
  struct Layout {
    int chunk, batch;
  };
  std::uint64_t seed = 81;
  for (const Case& c : cases) {
    const TransformerWeights weights = random_transformer(c.config, seed++);
    const TransformerWeights reference =  // CpuTransformer keeps a reference to its weights
        c.precision == CudaPrecision::bf16 ? rounded_like_bf16_path(weights) : weights;
    const CpuTransformer cpu(reference);
    CudaTransformer model(weights, c.precision, 16);
    ASSERT_EQ(1, model.lanes()) << c.name << ": a model built with a chunk has one lane";
    const int T = c.config.tokens();
    for (const Layout layout : {Layout{16, 75}, Layout{16, 37}, Layout{4, 11}}) {
      const int batch = layout.batch;
      const std::string where = c.name + ", batch " + std::to_string(batch) + " in chunks of " +
                                std::to_string(layout.chunk);
      const Queries q = random_queries(c.config, batch, seed * 7 + batch);
      std::vector<float> ref(std::size_t(batch) * T);
      cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
      const auto on_device = [&] { return forward_on_device(model, q, batch); };
      const auto on_host = [&] {
        std::vector<float> result(ref.size(), NAN);
        model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, result.data());
        return result;
      };
      model.set_lanes(layout.chunk, 1);
      const std::vector<float> one_lane = on_device();
      EXPECT_LT(relative_error(one_lane, ref), c.tolerance) << where;
      model.set_lanes(layout.chunk, 3);
      ASSERT_EQ(3, model.lanes()) << where;
      ASSERT_EQ(layout.chunk, model.max_chunk()) << where;
      for (int repeat = 0; repeat < 2; ++repeat) {
        const std::vector<float> device = on_device(), host = on_host();
        EXPECT_EQ(0, std::memcmp(one_lane.data(), device.data(), device.size() * sizeof(float)))
            << where << ": 3 lanes on device pointers differ from one lane (repeat " << repeat
            << ")";
        EXPECT_EQ(0, std::memcmp(one_lane.data(), host.data(), host.size() * sizeof(float)))
            << where << ": 3 lanes on the host path differ from one lane (repeat " << repeat
            << ")";
      }
    }
    model.set_lanes(0, 2);
    EXPECT_EQ(2, model.lanes()) << c.name;
    EXPECT_GE(model.max_chunk(), 1) << c.name;
    const Queries q = random_queries(c.config, 20, seed);
    std::vector<float> ref(std::size_t(20) * T), out(ref.size(), NAN);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), 20, ref.data(), 0);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), 20, out.data());
    EXPECT_LT(relative_error(out, ref), c.tolerance) << c.name << " on the budget's layout";
    std::vector<float> single(T, NAN);  // the single-query graph, captured again after set_lanes
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), 1, single.data());
    EXPECT_LT(relative_error(single, std::vector<float>(ref.begin(), ref.begin() + T)),
              c.tolerance)
        << c.name << " single query after set_lanes";
  }
}

// A model built without a chunk has two lanes (unless RISKSTAR_CUDA_LANES says otherwise) and cuts
// a batch whose halves have 65,536 token rows in two even where one pass would hold it: 512
// queries of compact-128 (256 tokens each) against the Eigen model, on the host path and on device
// pointers (the same bits), and 300 queries (one pass: the halves are too small).
// The cut of a batch into passes (no GPU needed): the layouts bench/HISTORY.md "v20" measured,
// then the rule's invariants over many batches, pass sizes, lanes and token counts.
TEST(BatchCut, CutsAsMeasured) {
  struct Case {
    int batch, pass_queries, lanes, tokens, chunk_queries, chunks;
  };
  const std::vector<Case> cases = {
      {512, 4096, 2, 256, 256, 2},    // halves of 65,536 rows
      {511, 4096, 2, 256, 511, 1},    // halves below 65,536 rows: one pass
      {300, 4096, 2, 256, 300, 1},
      {64, 4096, 2, 256, 64, 1},
      {4096, 4096, 2, 256, 2048, 2},  // compact-128 at 4096
      {4096, 2184, 2, 256, 2184, 2},  // compact-256: a pass, then 1,912
      {4096, 645, 2, 256, 645, 7},    // the paper's model: 6 passes and 226
      {512, 4096, 1, 256, 512, 1},    // one lane: one pass
      {1000, 4096, 3, 256, 334, 3},   // three lanes, 256,000 rows: thirds
      {1000, 4096, 8, 256, 334, 3},   // no part below 65,536 rows
      {150, 64, 1, 256, 64, 3},       // chunks of a pass: 64, 64, 22
      {1, 4096, 2, 256, 1, 1},
      {5000, 4096, 2, 35, 4096, 2},   // a 5 x 7 grid
  };
  for (const Case& c : cases) {
    const cuda::BatchCut cut = cuda::cut_batch(c.batch, c.pass_queries, c.lanes, c.tokens);
    EXPECT_EQ(c.chunk_queries, cut.chunk_queries) << c.batch << " queries, passes of "
                                                  << c.pass_queries << ", " << c.lanes << " lanes";
    EXPECT_EQ(c.chunks, cut.chunks) << c.batch << " queries, passes of " << c.pass_queries << ", "
                                    << c.lanes << " lanes";
  }
  EXPECT_EQ(0, cuda::cut_batch(0, 4096, 2, 256).chunks);
  EXPECT_EQ(0, cuda::cut_batch(-3, 4096, 2, 256).chunks);

  for (int tokens : {35, 256, 1024}) {
    for (int pass_queries : {1, 7, 64, 300, 4096}) {
      for (int lanes = 1; lanes <= 4; ++lanes) {
        for (int batch = 1; batch <= 1200; batch += (batch < 80 ? 1 : 37)) {
          const cuda::BatchCut cut = cuda::cut_batch(batch, pass_queries, lanes, tokens);
          const std::string where = std::to_string(batch) + " queries of " +
                                    std::to_string(tokens) + " tokens, passes of " +
                                    std::to_string(pass_queries) + ", " + std::to_string(lanes) +
                                    " lanes";
          ASSERT_GE(cut.chunk_queries, 1) << where;
          EXPECT_LE(cut.chunk_queries, pass_queries) << where << ": a chunk larger than a pass";
          EXPECT_GE(long(cut.chunks) * cut.chunk_queries, batch) << where << ": queries left out";
          EXPECT_LT(long(cut.chunks - 1) * cut.chunk_queries, batch) << where << ": an empty chunk";
          if (batch <= pass_queries && cut.chunks > 1) {
            EXPECT_LE(cut.chunks, lanes) << where << ": more parts than lanes";
            EXPECT_GE(long(cut.chunk_queries) * tokens, cuda::kMinLaneRows)
                << where << ": a part below kMinLaneRows";
          }
          if (batch <= pass_queries && long(batch) * tokens < 2 * cuda::kMinLaneRows) {
            EXPECT_EQ(1, cut.chunks) << where << ": halves below kMinLaneRows";
          }
        }
      }
    }
  }
}

TEST(CudaTransformer, DefaultLanesCutLargeBatchesInTwo) {
  REQUIRE_GPU();
  const TransformerWeights weights = random_transformer(transformer_preset("compact-128"), 91);
  const TransformerWeights rounded = rounded_like_bf16_path(weights);
  const CpuTransformer cpu(rounded);
  CudaTransformer model(weights, CudaPrecision::bf16);
  if (std::getenv("RISKSTAR_CUDA_LANES") == nullptr) {
    EXPECT_EQ(2, model.lanes());
  }
  const int T = weights.config.tokens();
  for (int batch : {512, 300}) {
    const Queries q = random_queries(weights.config, batch, 92 + batch);
    std::vector<float> ref(std::size_t(batch) * T), host(ref.size(), NAN), device(ref.size());
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, ref.data(), 0);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), batch, host.data());
    EXPECT_LT(relative_error(host, ref), 1e-2) << "batch " << batch;
    device = forward_on_device(model, q, batch);
    EXPECT_EQ(0, std::memcmp(host.data(), device.data(), host.size() * sizeof(float)))
        << "batch " << batch << ": the host path and forward_device differ";
  }
}

// The fused end of the per-op pass (set_fused_final_pool: ln_f, pool and head in one kernel, the
// default) against the Eigen model and the unfused end: bf16 compact models in chunks (150
// queries: 64, 64, 22) on both residual streams, the paper's model at 12 and a float32 model;
// repeats bit for bit. Chunks of up to 8 queries keep the unfused end (one query through the
// captured graph and 3 through the per-op path: the same bits as unfused). Post-norm models
// refuse it.
TEST(CudaTransformer, FusedFinalPoolMatchesCpu) {
  REQUIRE_GPU();
  struct Case {
    std::string name;
    TransformerConfig config;
    CudaPrecision precision;
    int batch;
    bool bf16_stream;
  };
  const std::vector<Case> cases = {
      {"compact-128 bf16", transformer_preset("compact-128"), CudaPrecision::bf16, 150, false},
      {"compact-256 bf16", transformer_preset("compact-256"), CudaPrecision::bf16, 150, false},
      {"compact-128 bf16, bf16 stream", transformer_preset("compact-128"), CudaPrecision::bf16,
       150, true},
      {"compact-256 bf16, bf16 stream", transformer_preset("compact-256"), CudaPrecision::bf16,
       150, true},
      {"compact-256 bf16, one query", transformer_preset("compact-256"), CudaPrecision::bf16, 1,
       true},
      {"compact-128 bf16, 3 queries", transformer_preset("compact-128"), CudaPrecision::bf16, 3,
       true},
      {"compact-128 float32", transformer_preset("compact-128"), CudaPrecision::f32, 150, false},
      {"paper bf16", transformer_preset("paper"), CudaPrecision::bf16, 12, false},
      {"paper bf16, bf16 stream", transformer_preset("paper"), CudaPrecision::bf16, 12, true}};
  int seed = 70;
  for (const Case& c : cases) {
    const TransformerWeights weights = random_transformer(c.config, ++seed);
    const bool bf16 = c.precision == CudaPrecision::bf16;
    const TransformerWeights reference_weights = bf16 ? rounded_like_bf16_path(weights) : weights;
    const CpuTransformer cpu(reference_weights);
    CudaTransformer model(weights, c.precision, 64);
    EXPECT_EQ(CudaTransformer::default_fused_final_pool(), model.fused_final_pool_active())
        << c.name << ": a new model starts with the default end";
    model.set_fused_kernel(false);  // the per-op path at every batch size
    model.set_bf16_residual(c.bf16_stream);
    model.set_fused_final_pool(false);
    const int T = c.config.tokens();
    const Queries q = random_queries(c.config, c.batch, seed + 100);
    std::vector<float> ref(std::size_t(c.batch) * T), unfused(ref.size(), NAN),
        first(ref.size(), NAN), second(ref.size(), NAN);
    cpu.forward(q.risk.data(), q.start.data(), q.goal.data(), c.batch, ref.data(), 0);
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), c.batch, unfused.data());
    model.set_fused_final_pool(true);
    ASSERT_TRUE(model.fused_final_pool_active()) << c.name;
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), c.batch, first.data());
    model.forward(q.risk.data(), q.start.data(), q.goal.data(), c.batch, second.data());
    const double error = relative_error(first, ref);
    const double against_unfused = relative_error(first, unfused);
    std::printf("[ fused final pool ] %s: relative error %.2e (unfused %.2e; fused against unfused "
                "%.2e)\n", c.name.c_str(), error, relative_error(unfused, ref), against_unfused);
    EXPECT_LT(error, bf16 ? 1e-2 : 2e-5) << c.name;
    // The same ln_f arithmetic; only the pool's order of summation differs, and on the bf16
    // stream the unfused end's rounding of ln_f's output to bf16 before the pool.
    const bool stream_rounds = c.bf16_stream && bf16 && c.batch > 8;
    EXPECT_LT(against_unfused, stream_rounds ? 2e-3 : 1e-5) << c.name;
    if (c.batch <= 8) {
      EXPECT_EQ(0, std::memcmp(first.data(), unfused.data(), first.size() * sizeof(float)))
          << c.name << ": up to 8 queries keep the unfused end";
    }
    EXPECT_EQ(0, std::memcmp(first.data(), second.data(), first.size() * sizeof(float)))
        << c.name << ": repeated runs differ";
  }
  TransformerConfig post = transformer_preset("compact-128");
  post.norm = NormPlacement::post;
  CudaTransformer post_model(random_transformer(post, 79), CudaPrecision::bf16);
  post_model.set_fused_final_pool(true);
  EXPECT_FALSE(post_model.fused_final_pool_active());
}

// Unless RISKSTAR_CUDA_RESIDUAL=float32, a bf16 pre-norm model starts on the bf16 stream
// (chunks of more than 8 queries); float32 and post-norm models keep the float32 one.
TEST(CudaTransformer, Bf16StreamIsTheDefaultWhereSupported) {
  REQUIRE_GPU();
  if (std::getenv("RISKSTAR_CUDA_RESIDUAL") != nullptr)
    GTEST_SKIP() << "skipped: RISKSTAR_CUDA_RESIDUAL is set";
  const TransformerConfig compact = transformer_preset("compact-128");
  CudaTransformer model(random_transformer(compact, 10), CudaPrecision::bf16);
  EXPECT_TRUE(model.bf16_residual_active());
  model.set_bf16_residual(false);
  EXPECT_FALSE(model.bf16_residual_active());
  CudaTransformer f32(random_transformer(compact, 10), CudaPrecision::f32);
  EXPECT_FALSE(f32.bf16_residual_active());
  f32.set_bf16_residual(true);
  EXPECT_FALSE(f32.bf16_residual_active());
  TransformerConfig post = compact;
  post.norm = NormPlacement::post;
  CudaTransformer post_model(random_transformer(post, 10), CudaPrecision::bf16);
  EXPECT_FALSE(post_model.bf16_residual_active());
  post_model.set_bf16_residual(true);
  EXPECT_FALSE(post_model.bf16_residual_active());
}

// The stream's setting: float32 for RISKSTAR_CUDA_RESIDUAL=float32, bf16 otherwise. No GPU needed.
TEST(CudaTransformer, Bf16StreamSettingIsRead) {
  const char* before = std::getenv("RISKSTAR_CUDA_RESIDUAL");
  const std::string saved = before == nullptr ? "" : before;
  unsetenv("RISKSTAR_CUDA_RESIDUAL");
  EXPECT_TRUE(CudaTransformer::default_bf16_residual());
  setenv("RISKSTAR_CUDA_RESIDUAL", "float32", 1);
  EXPECT_FALSE(CudaTransformer::default_bf16_residual());
  setenv("RISKSTAR_CUDA_RESIDUAL", "bf16", 1);
  EXPECT_TRUE(CudaTransformer::default_bf16_residual());
  if (before == nullptr) unsetenv("RISKSTAR_CUDA_RESIDUAL");
  else setenv("RISKSTAR_CUDA_RESIDUAL", saved.c_str(), 1);
}

// Unless RISKSTAR_CUDA_FUSED says otherwise, the fused kernel is the default for d_model 128 only
// (the size where it measured faster), in bf16.
TEST(CudaTransformer, FusedKernelIsTheDefaultForCompact128Only) {
  REQUIRE_GPU();
  std::string why;
  if (!fused_device(&why)) GTEST_SKIP() << "skipped: " << why;
  if (std::getenv("RISKSTAR_CUDA_FUSED") != nullptr) GTEST_SKIP() << "skipped: RISKSTAR_CUDA_FUSED is set";
  const auto fused_by_default = [](const char* preset, CudaPrecision precision) {
    CudaTransformer model(random_transformer(transformer_preset(preset), 9), precision);
    return model.fused_kernel_active();
  };
  EXPECT_TRUE(fused_by_default("compact-128", CudaPrecision::bf16));
  EXPECT_FALSE(fused_by_default("compact-128", CudaPrecision::f32));
  EXPECT_FALSE(fused_by_default("compact-256", CudaPrecision::bf16));
}

TEST(CudaTransformer, RejectsUnsupportedWidth) {
  REQUIRE_GPU();
  TransformerConfig wide = make_config(4, 4, 1040, 1, 4, 64, InputKind::cell, NormPlacement::pre);
  const TransformerWeights weights = random_transformer(wide, 1);
  EXPECT_THROW(CudaTransformer(weights, CudaPrecision::f32), InputError);
  // Through the backends: "auto" runs such a model on the CPU (after one line saying why) and
  // "cuda" stops with the reason, for a d_model over 1024 and for a head over 256 wide.
  const TransformerWeights one_head =
      random_transformer(make_config(4, 4, 512, 1, 1, 64, InputKind::cell, NormPlacement::pre), 2);
  for (const auto& [model, reason] : {std::pair{&weights, "d_model up to 1024"},
                                      std::pair{&one_head, "support up to 256"}}) {
    const auto shared = std::make_shared<const TransformerWeights>(*model);
    EXPECT_STREQ(make_inference_backend(shared, "auto", 1)->device(), "cpu") << reason;
    try {
      make_inference_backend(shared, "cuda", 1);
      ADD_FAILURE() << "--device cuda took an unsupported model (" << reason << ")";
    } catch (const InputError& error) {
      EXPECT_NE(std::string(error.what()).find(reason), std::string::npos) << error.what();
    }
  }
}

}  // namespace
}  // namespace riskstar

#endif  // RISKSTAR_HAVE_CUDA
