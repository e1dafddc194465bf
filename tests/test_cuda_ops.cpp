// Each CUDA op (kernels/cuda/) against its float64-accumulating CPU reference (cpu_ops) on fresh
// random inputs: normalised error per precision, outputs poisoned with NaN before each run, and
// repeated float32 runs bit-identical. Skips with a message where no GPU is present.
#if defined(RISKSTAR_HAVE_CUDA)

#include <cuda_bf16.h>
#include <cuda_runtime.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels/cuda/attention.cuh"
#include "kernels/cuda/cublas_lt.h"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/gemm.cuh"
#include "kernels/cuda/input_stage.cuh"
#include "kernels/cuda/layernorm.cuh"
#include "kernels/cuda/norm_ffn.cuh"
#include "kernels/cuda/norm_matmul.cuh"
#include "kernels/cuda/pool_head.cuh"
#include "kernels/cuda/row_block_matmul.cuh"
#include "kernels/cuda/transformer_cuda.h"
#include "kernels/safetensors.h"
#include "kernels/transformer_ops_cpu.h"
#include "test_support.h"

namespace riskstar {
namespace {

using bf16 = __nv_bfloat16;
using cuda::DeviceBuffer;

#define REQUIRE_GPU()                                                              \
  do {                                                                             \
    std::string why_;                                                              \
    if (!CudaTransformer::device_available(&why_)) GTEST_SKIP() << "skipped: " << why_; \
  } while (0)

// cuBLASLt is opened at run time (kernels/cuda/cublas_lt.h); no GPU is needed to open it and
// resolve every entry point the projections call.
TEST(CublasLt, OpensWithEveryEntryPointTheProjectionsCall) {
  std::string why;
  ASSERT_TRUE(cuda::cublas_lt_available(&why)) << why;
  EXPECT_STREQ(cuda::cublas_lt().GetStatusName(CUBLAS_STATUS_NOT_INITIALIZED),
               "CUBLAS_STATUS_NOT_INITIALIZED");
}

std::mt19937_64& rng() {
  static std::mt19937_64 generator(std::random_device{}());
  return generator;
}

std::vector<float> uniform(std::size_t n, float low, float high) {
  std::uniform_real_distribution<float> dist(low, high);
  std::vector<float> v(n);
  for (float& x : v) x = dist(rng());
  return v;
}

// The values a bf16 operand really holds, for references that isolate the kernel's own error.
std::vector<float> rounded_bf16(const std::vector<float>& v) {
  std::vector<float> out(v.size());
  for (std::size_t i = 0; i < v.size(); ++i) out[i] = bf16_to_float(float_to_bf16(v[i]));
  return out;
}

template <typename T>
DeviceBuffer<T> to_device(const std::vector<float>& v) {
  DeviceBuffer<T> buffer(v.size());
  if constexpr (std::is_same_v<T, float>) {
    CUDA_CHECK(cudaMemcpy(buffer.get(), v.data(), v.size() * 4, cudaMemcpyHostToDevice));
  } else {
    std::vector<std::uint16_t> bits(v.size());
    for (std::size_t i = 0; i < v.size(); ++i) bits[i] = float_to_bf16(v[i]);
    CUDA_CHECK(cudaMemcpy(buffer.get(), bits.data(), v.size() * 2, cudaMemcpyHostToDevice));
  }
  return buffer;
}

DeviceBuffer<int> to_device(const std::vector<int>& v) {
  DeviceBuffer<int> buffer(v.size());
  buffer.upload(v.data(), v.size());
  return buffer;
}

template <typename T>
std::vector<float> to_host(const DeviceBuffer<T>& buffer) {
  CUDA_CHECK(cudaDeviceSynchronize());
  std::vector<float> v(buffer.size());
  if constexpr (std::is_same_v<T, float>) {
    CUDA_CHECK(cudaMemcpy(v.data(), buffer.get(), v.size() * 4, cudaMemcpyDeviceToHost));
  } else {
    std::vector<std::uint16_t> bits(v.size());
    CUDA_CHECK(cudaMemcpy(bits.data(), buffer.get(), v.size() * 2, cudaMemcpyDeviceToHost));
    for (std::size_t i = 0; i < v.size(); ++i) v[i] = bf16_to_float(bits[i]);
  }
  return v;
}

// All-ones bytes are NaN in float32 and bf16: an element the kernel skips shows up.
template <typename T>
void poison(DeviceBuffer<T>& buffer) {
  CUDA_CHECK(cudaMemset(buffer.get(), 0xFF, buffer.size() * sizeof(T)));
}

using test_support::relative_error;

template <typename T>
constexpr double tolerance() {
  return std::is_same_v<T, float> ? 1e-5 : 1e-2;
}

template <typename T>
std::vector<float> operand(const std::vector<float>& v) {
  return std::is_same_v<T, float> ? v : rounded_bf16(v);
}

template <typename T>
class CudaOpTest : public ::testing::Test {};
using Precisions = ::testing::Types<float, bf16>;
TYPED_TEST_SUITE(CudaOpTest, Precisions);

struct GridShape {
  int rows, cols, channels;
};

// ---- input stage -------------------------------------------------------------------------

TYPED_TEST(CudaOpTest, InputStageFullMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  cuda::LtGemm gemm;
  // 16 x 16 in bf16 is one 16-byte chunk of each weight row a lane; 24 x 24 takes three, the
  // last one partial, over more rows (36,864) than one wave of warps takes at once on an H100;
  // 5 x 7 has rows off the 16-byte grid (the scalar kernel).
  for (GridShape shape : {GridShape{16, 16, 32}, GridShape{24, 24, 64}, GridShape{5, 7, 24}}) {
    for (int batch : {1, 2, 3, 8, 13}) {
      TransformerConfig config;
      config.rows = shape.rows;
      config.cols = shape.cols;
      config.d_model = shape.channels;
      config.input_kind = InputKind::full;
      const int tokens = config.tokens(), C = config.d_model;
      const auto weight = operand<T>(uniform(std::size_t(tokens) * C * tokens, -0.1f, 0.1f));
      const auto bias = uniform(std::size_t(tokens) * C, -0.1f, 0.1f);
      const auto se = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto ge = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto pe = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      auto risk = uniform(std::size_t(batch) * tokens, 0.0f, 1.0f);
      risk[0] = 1.0f;
      std::vector<int> start(batch), goal(batch);
      for (int b = 0; b < batch; ++b) {
        start[b] = int(rng()() % tokens);
        goal[b] = int(rng()() % tokens);
      }
      // The matmul path rounds the risk operand too.
      const bool matmul_path = batch > 8;
      const auto risk_used = matmul_path ? operand<T>(risk) : risk;
      std::vector<float> ref(std::size_t(batch) * tokens * C);
      cpu_ops::input_stage(config, weight.data(), bias.data(), se.data(), ge.data(), pe.data(),
                           risk_used.data(), start.data(), goal.data(), batch, ref.data());

      auto d_weight = to_device<T>(weight);
      auto d_bias = to_device<float>(bias);
      auto d_se = to_device<float>(se), d_ge = to_device<float>(ge), d_pe = to_device<float>(pe);
      auto d_risk = to_device<float>(risk);
      const auto d_start = to_device(start), d_goal = to_device(goal);
      DeviceBuffer<float> x(ref.size());
      DeviceBuffer<T> x_copy(ref.size());
      DeviceBuffer<T> risk_operand(risk.size());
      std::vector<float> first;
      for (int repeat = 0; repeat < 2; ++repeat) {
        poison(x);
        poison(x_copy);
        if (!matmul_path) {
          cuda::launch_input_full_gemv<T>(d_weight.get(), d_bias.get(), d_se.get(), d_ge.get(),
                                          d_pe.get(), d_risk.get(), d_start.get(), d_goal.get(),
                                          batch, tokens, C, x.get(), x_copy.get(), nullptr);
        } else {
          cuda::launch_convert<T>(d_risk.get(), risk_operand.get(), long(risk.size()), nullptr);
          const auto type = std::is_same_v<T, float> ? cuda::ElementType::f32 : cuda::ElementType::bf16;
          gemm.run(type, cuda::ElementType::f32, risk_operand.get(), d_weight.get(), d_bias.get(),
                   x.get(), batch, tokens, tokens * C, cuda::GemmEpilogue::bias, nullptr);
          cuda::launch_add_embeddings<T>(d_se.get(), d_ge.get(), d_pe.get(), d_start.get(),
                                         d_goal.get(), batch, tokens, C, x.get(), x_copy.get(),
                                         nullptr);
        }
        const auto out = to_host(x);
        EXPECT_LT(relative_error(out, ref), 1e-5)
            << shape.rows << "x" << shape.cols << " batch " << batch;
        EXPECT_LT(relative_error(to_host(x_copy), ref), tolerance<T>());
        if (repeat == 0) first = out;
        else EXPECT_EQ(0, std::memcmp(first.data(), out.data(), out.size() * 4)) << "not repeatable";
      }
    }
  }
}

TYPED_TEST(CudaOpTest, InputStageCellMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  // d_model a multiple of 8 takes the vector kernel (16 and 32 threads a row, and 5, which leaves
  // threads idle; 32 tokens a block at 5 queries, a query's tokens a block at 70); 36 the scalar
  // one.
  for (int batch : {5, 70}) {
    for (GridShape shape : {GridShape{16, 16, 128}, GridShape{16, 16, 256}, GridShape{5, 7, 40},
                            GridShape{5, 7, 36}}) {
      TransformerConfig config;
      config.rows = shape.rows;
      config.cols = shape.cols;
      config.d_model = shape.channels;
      config.input_kind = InputKind::cell;
      const int tokens = config.tokens(), C = config.d_model;
      const auto weight = uniform(std::size_t(C) * 2, -1.0f, 1.0f);
      const auto bias = uniform(C, -0.1f, 0.1f);
      const auto se = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto ge = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto pe = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      auto risk = uniform(std::size_t(batch) * tokens, 0.0f, 1.0f);
      for (std::size_t i = 0; i < risk.size(); i += 3) risk[i] = 1.0f;  // buildings
      std::vector<int> start(batch), goal(batch);
      for (int b = 0; b < batch; ++b) {
        start[b] = int(rng()() % tokens);
        goal[b] = int(rng()() % tokens);
      }
      std::vector<float> ref(std::size_t(batch) * tokens * C);
      cpu_ops::input_stage(config, weight.data(), bias.data(), se.data(), ge.data(), pe.data(),
                           risk.data(), start.data(), goal.data(), batch, ref.data());
      auto d_weight = to_device<float>(weight), d_bias = to_device<float>(bias);
      auto d_se = to_device<float>(se), d_ge = to_device<float>(ge), d_pe = to_device<float>(pe);
      auto d_risk = to_device<float>(risk);
      const auto d_start = to_device(start), d_goal = to_device(goal);
      DeviceBuffer<float> x(ref.size());
      DeviceBuffer<T> x_copy(ref.size());
      poison(x);
      poison(x_copy);
      cuda::launch_input_cell<T>(d_weight.get(), d_bias.get(), d_se.get(), d_ge.get(), d_pe.get(),
                                 d_risk.get(), d_start.get(), d_goal.get(), batch, tokens, C,
                                 x.get(), x_copy.get(), nullptr);
      EXPECT_LT(relative_error(to_host(x), ref), 1e-6);
      EXPECT_LT(relative_error(to_host(x_copy), ref), tolerance<T>());
      // The copy alone (x nullptr: a bf16 residual stream), the same bits.
      DeviceBuffer<T> copy_only(ref.size());
      poison(copy_only);
      cuda::launch_input_cell<T>(d_weight.get(), d_bias.get(), d_se.get(), d_ge.get(), d_pe.get(),
                                 d_risk.get(), d_start.get(), d_goal.get(), batch, tokens, C,
                                 nullptr, copy_only.get(), nullptr);
      const auto with_x = to_host(x_copy), alone = to_host(copy_only);
      EXPECT_EQ(0, std::memcmp(with_x.data(), alone.data(), with_x.size() * sizeof(T)));
    }
  }
}

// The cell input with the first LayerNorm in the same kernel (d_model 64, 128 and 256: a row is
// one group of 8, 16 or 32 lanes; 35 tokens leave a warp's rows with unequal passes, which the
// kernel evens out), and the two kernels it stands for elsewhere (40: the vector cell kernel with
// 5 lanes a row; 512: two warps a row).
TYPED_TEST(CudaOpTest, InputCellLayerNormMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  const float eps = 1e-5f;
  for (int batch : {1, 5, 70}) {
    for (GridShape shape : {GridShape{16, 16, 64}, GridShape{16, 16, 128}, GridShape{16, 16, 256},
                            GridShape{5, 7, 128}, GridShape{5, 7, 64}, GridShape{5, 7, 40},
                            GridShape{16, 16, 512}}) {
      TransformerConfig config;
      config.rows = shape.rows;
      config.cols = shape.cols;
      config.d_model = shape.channels;
      config.input_kind = InputKind::cell;
      const int tokens = config.tokens(), C = config.d_model;
      const auto weight = uniform(std::size_t(C) * 2, -1.0f, 1.0f);
      const auto bias = uniform(C, -0.1f, 0.1f);
      const auto se = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto ge = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto pe = uniform(std::size_t(tokens) * C, -0.05f, 0.05f);
      const auto ln_weight = uniform(C, 0.5f, 1.5f);
      const auto ln_bias = uniform(C, -0.2f, 0.2f);
      auto risk = uniform(std::size_t(batch) * tokens, 0.0f, 1.0f);
      for (std::size_t i = 0; i < risk.size(); i += 3) risk[i] = 1.0f;  // buildings
      std::vector<int> start(batch), goal(batch);
      for (int b = 0; b < batch; ++b) {
        start[b] = int(rng()() % tokens);
        goal[b] = int(rng()() % tokens);
      }
      const int rows = batch * tokens;
      std::vector<float> ref_x(std::size_t(rows) * C), ref_normed(ref_x.size());
      cpu_ops::input_stage(config, weight.data(), bias.data(), se.data(), ge.data(), pe.data(),
                           risk.data(), start.data(), goal.data(), batch, ref_x.data());
      cpu_ops::layernorm(ref_x.data(), ln_weight.data(), ln_bias.data(), rows, C, eps,
                         ref_normed.data());
      auto d_weight = to_device<float>(weight), d_bias = to_device<float>(bias);
      auto d_se = to_device<float>(se), d_ge = to_device<float>(ge), d_pe = to_device<float>(pe);
      auto d_ln_weight = to_device<float>(ln_weight), d_ln_bias = to_device<float>(ln_bias);
      auto d_risk = to_device<float>(risk);
      const auto d_start = to_device(start), d_goal = to_device(goal);
      const std::string where = "C " + std::to_string(C) + ", " + std::to_string(tokens) +
                                " tokens, batch " + std::to_string(batch);

      // The unfused pair, as the engine runs it without the LayerNorm epilogues.
      DeviceBuffer<float> pair_x(ref_x.size());
      DeviceBuffer<T> pair_normed(ref_x.size());
      poison(pair_x);
      poison(pair_normed);
      cuda::launch_input_cell<T>(d_weight.get(), d_bias.get(), d_se.get(), d_ge.get(), d_pe.get(),
                                 d_risk.get(), d_start.get(), d_goal.get(), batch, tokens, C,
                                 pair_x.get(), static_cast<T*>(nullptr), nullptr);
      cuda::launch_residual_layernorm<T>(cuda::ResidualMode::norm_only, pair_x.get(), nullptr,
                                         nullptr, d_ln_weight.get(), d_ln_bias.get(), rows, C,
                                         eps, pair_normed.get(), nullptr);
      const auto pair_x_host = to_host(pair_x), pair_normed_host = to_host(pair_normed);

      std::vector<float> first_normed;
      for (int run = 0; run < 2; ++run) {
        DeviceBuffer<float> x(ref_x.size());
        DeviceBuffer<T> normed(ref_x.size());
        poison(x);
        poison(normed);
        cuda::launch_input_cell_layernorm<T>(
            d_weight.get(), d_bias.get(), d_se.get(), d_ge.get(), d_pe.get(), d_risk.get(),
            d_start.get(), d_goal.get(), batch, tokens, C, d_ln_weight.get(), d_ln_bias.get(), eps,
            x.get(), normed.get(), nullptr);
        const auto got_x = to_host(x), got_normed = to_host(normed);
        EXPECT_LT(relative_error(got_x, ref_x), 1e-6) << where;
        EXPECT_LT(relative_error(got_normed, ref_normed), tolerance<T>()) << where;
        // x is the cell kernel's, bit for bit; LN(x) the LayerNorm kernel's arithmetic (within
        // one bf16 rounding where the two kernels contract differently).
        EXPECT_EQ(0, std::memcmp(got_x.data(), pair_x_host.data(), got_x.size() * sizeof(float)))
            << where;
        const double pair_bound = std::is_same_v<T, float> ? 1e-6 : 4e-3;
        EXPECT_LT(relative_error(got_normed, pair_normed_host), pair_bound) << where;
        if (run == 0) first_normed = got_normed;
        else
          EXPECT_EQ(0, std::memcmp(first_normed.data(), got_normed.data(),
                                   got_normed.size() * sizeof(float)))
              << where << ": a second run differs";
      }
    }
  }
}

// ---- projections -------------------------------------------------------------------------

TYPED_TEST(CudaOpTest, LinearMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  const auto type = std::is_same_v<T, float> ? cuda::ElementType::f32 : cuda::ElementType::bf16;
  cuda::LtGemm gemm;
  struct Shape {
    int rows, in, out;
  };
  for (Shape s : {Shape{256, 128, 384}, Shape{70, 40, 120}, Shape{512, 864, 864}, Shape{35, 96, 288}}) {
    for (auto epilogue : {cuda::GemmEpilogue::none, cuda::GemmEpilogue::bias,
                          cuda::GemmEpilogue::bias_relu}) {
      const auto in = operand<T>(uniform(std::size_t(s.rows) * s.in, -1.0f, 1.0f));
      const auto weight = operand<T>(uniform(std::size_t(s.out) * s.in, -0.2f, 0.2f));
      const auto bias = operand<T>(uniform(s.out, -0.5f, 0.5f));
      std::vector<float> ref(std::size_t(s.rows) * s.out);
      const float* b = epilogue == cuda::GemmEpilogue::none ? nullptr : bias.data();
      if (epilogue == cuda::GemmEpilogue::bias_relu)
        cpu_ops::linear_relu(in.data(), weight.data(), b, s.rows, s.in, s.out, ref.data());
      else
        cpu_ops::linear(in.data(), weight.data(), b, s.rows, s.in, s.out, ref.data());
      auto d_in = to_device<T>(in), d_weight = to_device<T>(weight);
      // Output in the operand type (qkv, fc1) and in float32 (proj, fc2: before the residual).
      {
        auto d_bias = to_device<T>(bias);
        DeviceBuffer<T> out(ref.size());
        std::vector<float> first;
        for (int repeat = 0; repeat < 2; ++repeat) {
          poison(out);
          gemm.run(type, type, d_in.get(), d_weight.get(), b ? d_bias.get() : nullptr, out.get(),
                   s.rows, s.in, s.out, epilogue, nullptr);
          const auto got = to_host(out);
          EXPECT_LT(relative_error(got, ref), tolerance<T>()) << s.rows << "x" << s.in << "->" << s.out;
          if (repeat == 0) {
            first = got;
          } else if (std::is_same_v<T, float>) {
            EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4));
          }
        }
      }
      if (epilogue != cuda::GemmEpilogue::bias_relu) {
        auto d_bias = to_device<float>(bias);
        DeviceBuffer<float> out(ref.size());
        poison(out);
        gemm.run(type, cuda::ElementType::f32, d_in.get(), d_weight.get(),
                 b ? d_bias.get() : nullptr, out.get(), s.rows, s.in, s.out, epilogue, nullptr);
        // float32 output of bf16 operands: only accumulation order differs from the reference.
        EXPECT_LT(relative_error(to_host(out), ref), 1e-5);
        // accumulate: out += product (+ bias), the fused residual add.
        const auto residual = uniform(ref.size(), -1.0f, 1.0f);
        auto accumulated = to_device<float>(residual);
        gemm.run(type, cuda::ElementType::f32, d_in.get(), d_weight.get(),
                 b ? d_bias.get() : nullptr, accumulated.get(), s.rows, s.in, s.out, epilogue,
                 nullptr, true);
        std::vector<float> expected(ref.size());
        for (std::size_t i = 0; i < ref.size(); ++i) expected[i] = residual[i] + ref[i];
        EXPECT_LT(relative_error(to_host(accumulated), expected), 1e-5) << "accumulate";
      }
    }
  }
}

// ---- attention ---------------------------------------------------------------------------

TYPED_TEST(CudaOpTest, AttentionMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  struct Shape {
    int batch, tokens, channels, heads;
  };
  // Head widths 32 (compact), 64, 144 (paper), 256 and 20 (not a multiple of 8: scalar loads);
  // token counts 256 (16 x 16), 35 (5 x 7), 100, 130, 200, 300 (partial last tiles), 1024. The
  // kernel each bf16 shape takes on a 132-multiprocessor H100 with the split and resident
  // kernels on (launch_bf16_width's rule; every shape also runs with each of them off):
  const Shape shapes[] = {
      // split-key kernel, 4 warps each with one 64-key tile
      {1, 256, 256, 8}, {1, 256, 128, 4}, {2, 256, 128, 4}, {1, 256, 512, 8}, {1, 256, 864, 6},
      // split 2, one slot per warp: each warp's 2 tiles go through it in turn (4 tiles of head
      // width 256 do not fit in 227 KB; at batch 2, head 144, a wider split would need 2 waves)
      {1, 256, 512, 2}, {2, 256, 864, 6},
      // split with partial shares: 100 keys over 2 warps (36 keys in the second), 130 over 4
      // (warp 3 has none, the last tile 2 keys), 200 over 4 (8 keys), 300 over 8 (warps 5-7
      // have none)
      {1, 100, 128, 2}, {2, 100, 128, 2}, {1, 130, 256, 8}, {1, 200, 864, 6}, {1, 300, 64, 2},
      // split 8 with two slots per warp, tiles in flight while the first is used
      {1, 1024, 64, 2},
      // shared-tile kernel: one tile (nothing to split), scalar loads
      {1, 35, 96, 3}, {3, 35, 96, 3}, {2, 35, 40, 2}, {2, 100, 40, 2},
      // large grids (at least two blocks of the shared-tile kernel a multiprocessor): the
      // resident kernel, or the shared-tile one with it off: the compact models' shape, partial
      // last tiles at head widths 32 and 64; head width 144 stays on the shared-tile kernel
      {12, 200, 256, 8}, {20, 256, 128, 4}, {20, 200, 256, 4}, {15, 130, 864, 6}};
  const bool split_setting = cuda::split_attention_enabled();
  const bool resident_setting = cuda::resident_attention_enabled();
  const cuda::ResidentSoftmax softmax_setting = cuda::resident_softmax();
  for (Shape s : shapes) {
    const std::size_t n = std::size_t(s.batch) * s.tokens * 3 * s.channels;
    const auto qkv = operand<T>(uniform(n, -2.0f, 2.0f));
    std::vector<float> ref(std::size_t(s.batch) * s.tokens * s.channels);
    cpu_ops::attention(qkv.data(), s.batch, s.tokens, s.channels, s.heads, ref.data());
    auto d_qkv = to_device<T>(qkv);
    DeviceBuffer<T> out(ref.size());
    using Softmax = cuda::ResidentSoftmax;
    const Softmax softmaxes[] = {Softmax::classic, Softmax::lean, Softmax::lean_packed_exp,
                                 Softmax::bounded};
    const char* softmax_names[] = {"classic", "lean", "packed exponent", "bounded"};
    for (const bool split : {true, false}) {
      for (const bool resident : {true, false}) {
        // The resident kernel's four softmax paths (bf16 only; the other kernels ignore it).
        const bool paths = resident && sizeof(T) == 2;
        for (int path = 0; path < (paths ? 4 : 1); ++path) {
          cuda::set_split_attention(split);
          cuda::set_resident_attention(resident);
          cuda::set_resident_softmax(softmaxes[path]);
          std::vector<float> first;
          for (int repeat = 0; repeat < 2; ++repeat) {
            poison(out);
            cuda::launch_attention<T>(d_qkv.get(), s.batch, s.tokens, s.channels, s.heads,
                                      out.get(), nullptr);
            const auto got = to_host(out);
            const double error = relative_error(got, ref);
            EXPECT_LT(error, tolerance<T>())
                << "batch " << s.batch << " T " << s.tokens << " C " << s.channels << " H "
                << s.heads << (split ? " (split kernel on" : " (split kernel off")
                << (resident ? ", resident kernel on" : ", resident kernel off")
                << (paths ? std::string(", softmax ") + softmax_names[path] : "") << ")";
            if (repeat == 0) first = got;
            else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << "not repeatable";
            // The error of each resident softmax path, for bench/HISTORY.md (the large grids of
            // head width up to 64: the resident kernel runs there).
            if (repeat == 0 && paths && split && s.batch >= 12 && s.channels / s.heads <= 64)
              std::printf("attention bf16 B %d T %d C %d H %d, resident softmax %s: error %.3g\n",
                          s.batch, s.tokens, s.channels, s.heads, softmax_names[path], error);
          }
        }
      }
    }
  }
  cuda::set_split_attention(split_setting);
  cuda::set_resident_attention(resident_setting);
  cuda::set_resident_softmax(softmax_setting);
}

// Shapes on the resident attention kernel (as in AttentionMatchesReference): head widths 32 and
// 64, full and partial last tiles.
struct ResidentShape {
  int batch, tokens, channels, heads;
};
constexpr ResidentShape kResidentShapes[] = {{20, 256, 128, 4}, {12, 200, 256, 8}, {20, 200, 256, 4}};

// Scores whose row max grows tile after tile (keys scaled up along the sequence) in half of the
// query rows and stays at the first key in the other half, interleaved so that every warp holds
// both: the resident kernel's lean paths rescale only when some row of a warp grew past the
// headroom, so both branches run, and rows that did not grow take a rescale of 1. The growing
// rows span about 200 log2 units, so a P that kept a stale offset would overflow float32.
TEST(CudaOps, AttentionGrowingRowMaxMatchesReference) {
  REQUIRE_GPU();
  const bool resident_setting = cuda::resident_attention_enabled();
  const cuda::ResidentSoftmax softmax_setting = cuda::resident_softmax();
  for (const ResidentShape s : kResidentShapes) {
    const int D = s.channels / s.heads;
    std::vector<float> qkv =
        uniform(std::size_t(s.batch) * s.tokens * 3 * s.channels, -0.3f, 0.3f);
    for (int b = 0; b < s.batch; ++b) {
      for (int t = 0; t < s.tokens; ++t) {
        float* row = qkv.data() + (std::size_t(b) * s.tokens + t) * 3 * s.channels;
        // Raw scores of about +-3.2 j for key j at every width: 52 log2 units a 64-key tile at
        // D 32, 37 at D 64.
        const float sign = t % 2 == 0 ? 1.0f : -1.0f;
        for (int c = 0; c < s.channels; ++c) {
          row[c] += sign * 0.5f * 32.0f / D;
          row[s.channels + c] += 0.2f * t;
          row[2 * s.channels + c] = row[2 * s.channels + c] * 3.0f;  // V in (-0.9, 0.9)
        }
      }
    }
    qkv = rounded_bf16(qkv);
    std::vector<float> ref(std::size_t(s.batch) * s.tokens * s.channels);
    cpu_ops::attention(qkv.data(), s.batch, s.tokens, s.channels, s.heads, ref.data());
    auto d_qkv = to_device<bf16>(qkv);
    DeviceBuffer<bf16> out(ref.size());
    using Softmax = cuda::ResidentSoftmax;
    cuda::set_resident_attention(true);
    for (const Softmax path :
         {Softmax::classic, Softmax::lean, Softmax::lean_packed_exp, Softmax::bounded}) {
      cuda::set_resident_softmax(path);
      poison(out);
      cuda::launch_attention<bf16>(d_qkv.get(), s.batch, s.tokens, s.channels, s.heads,
                                   out.get(), nullptr);
      EXPECT_LT(relative_error(to_host(out), ref), tolerance<bf16>())
          << "batch " << s.batch << " T " << s.tokens << " C " << s.channels << " H " << s.heads
          << ", softmax path " << static_cast<int>(path);
    }
  }
  cuda::set_resident_attention(resident_setting);
  cuda::set_resident_softmax(softmax_setting);
}

// The bounded softmax path where its bound is far too loose for some row groups and tight for
// the others: one key of every head is long (norm about 100) and lies along a direction u; the
// rows of odd row groups point against u (|q| about 10), so their bound sits about 250 log2 units
// above their row max and their warps (1 and 3 of each block) must take the lean path again;
// the rows of even groups lean slightly along u and stay within the bound's range. The premise
// (both kinds present) is checked on the host with the kernel's formula.
TEST(CudaOps, AttentionBoundedFallbackMatchesReference) {
  REQUIRE_GPU();
  const bool resident_setting = cuda::resident_attention_enabled();
  const cuda::ResidentSoftmax softmax_setting = cuda::resident_softmax();
  for (const ResidentShape s : kResidentShapes) {
    const int D = s.channels / s.heads;
    const int long_key = 37 % s.tokens;
    std::vector<float> qkv =
        uniform(std::size_t(s.batch) * s.tokens * 3 * s.channels, -0.3f, 0.3f);
    const float direction = 1.0f / std::sqrt(static_cast<float>(D));  // u = (1, ..., 1) / sqrt(D)
    for (int b = 0; b < s.batch; ++b) {
      for (int t = 0; t < s.tokens; ++t) {
        float* row = qkv.data() + (std::size_t(b) * s.tokens + t) * 3 * s.channels;
        const bool loose = (t / 16) % 2 == 1;
        for (int c = 0; c < s.channels; ++c) {
          row[c] += (loose ? -20.0f : 0.2f) * direction;
          if (t == long_key) row[s.channels + c] = 100.0f * direction;
        }
      }
    }
    qkv = rounded_bf16(qkv);
    // The kernel's bound distance G = (|q| max |k| - max_j q.k_j) log2(e) / sqrt(D), per row.
    int tight_groups = 0, loose_groups = 0;
    for (int b = 0; b < s.batch; ++b) {
      for (int h = 0; h < s.heads; ++h) {
        const float* base = qkv.data() + std::size_t(b) * s.tokens * 3 * s.channels + h * D;
        auto dot = [&](int i, int ci, int j, int cj) {
          double sum = 0.0;
          for (int d = 0; d < D; ++d)
            sum += double(base[i * 3 * s.channels + ci + d]) * base[j * 3 * s.channels + cj + d];
          return sum;
        };
        double key_norm = 0.0;
        for (int j = 0; j < s.tokens; ++j)
          key_norm = std::max(key_norm, std::sqrt(dot(j, s.channels, j, s.channels)));
        for (int group = 0; group * 16 < s.tokens; ++group) {
          double largest_gap = 0.0;
          for (int i = group * 16; i < std::min(s.tokens, group * 16 + 16); ++i) {
            double row_max = -INFINITY;
            for (int j = 0; j < s.tokens; ++j)
              row_max = std::max(row_max, dot(i, 0, j, s.channels));
            const double gap = (std::sqrt(dot(i, 0, i, 0)) * key_norm - row_max) *
                               1.4426950408889634 / std::sqrt(double(D));
            largest_gap = std::max(largest_gap, gap);
          }
          tight_groups += largest_gap < 120.0;
          loose_groups += largest_gap > 200.0;
        }
      }
    }
    EXPECT_GT(tight_groups, 0) << "no row group the bound holds for: the test lost its premise";
    EXPECT_GT(loose_groups, 0) << "no row group the bound is too loose for: the test lost its premise";
    std::vector<float> ref(std::size_t(s.batch) * s.tokens * s.channels);
    cpu_ops::attention(qkv.data(), s.batch, s.tokens, s.channels, s.heads, ref.data());
    auto d_qkv = to_device<bf16>(qkv);
    DeviceBuffer<bf16> out(ref.size());
    cuda::set_resident_attention(true);
    for (const auto path : {cuda::ResidentSoftmax::lean, cuda::ResidentSoftmax::bounded}) {
      cuda::set_resident_softmax(path);
      poison(out);
      cuda::launch_attention<bf16>(d_qkv.get(), s.batch, s.tokens, s.channels, s.heads,
                                   out.get(), nullptr);
      EXPECT_LT(relative_error(to_host(out), ref), tolerance<bf16>())
          << "batch " << s.batch << " T " << s.tokens << " C " << s.channels << " H " << s.heads
          << ", softmax path " << static_cast<int>(path) << " (" << tight_groups << " tight and "
          << loose_groups << " loose row groups)";
    }
  }
  cuda::set_resident_attention(resident_setting);
  cuda::set_resident_softmax(softmax_setting);
}

// ---- residual + LayerNorm ----------------------------------------------------------------

// Random inputs of the residual + LayerNorm tests; delta_total is delta plus its bias per channel.
// x0 bf16-exact where the stream under test is bf16.
struct LayerNormInputs {
  std::vector<float> x0, delta, delta_bias, weight, bias, delta_total;
};

LayerNormInputs layernorm_inputs(int rows, int channels, bool bf16_stream) {
  const std::size_t n = std::size_t(rows) * channels;
  LayerNormInputs in;
  in.x0 = uniform(n, -3.0f, 3.0f);
  if (bf16_stream) in.x0 = rounded_bf16(in.x0);
  in.delta = uniform(n, -1.0f, 1.0f);
  in.delta_bias = uniform(channels, -0.5f, 0.5f);
  in.weight = uniform(channels, 0.5f, 1.5f);
  in.bias = uniform(channels, -0.5f, 0.5f);
  in.delta_total.resize(n);
  for (std::size_t i = 0; i < n; ++i) in.delta_total[i] = in.delta[i] + in.delta_bias[i % channels];
  return in;
}

TYPED_TEST(CudaOpTest, ResidualLayerNormMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  // Multiples of 8 take the lane-group kernel (groups of 8, 16 with idle lanes at 96, 16 and 32
  // lanes; 1 to 4 vectors a lane); 35 the one-warp kernel.
  for (int channels : {128, 864, 35, 1024, 64, 96, 256, 512}) {
    const int rows = 300;
    const float eps = 1e-5f;
    const std::size_t n = std::size_t(rows) * channels;
    const LayerNormInputs in = layernorm_inputs(rows, channels, false);
    const auto& [x0, delta, delta_bias, weight, bias, delta_total] = in;

    for (auto mode : {cuda::ResidualMode::norm_only, cuda::ResidualMode::pre_norm,
                      cuda::ResidualMode::post_norm}) {
      std::vector<float> ref_x = x0, ref_normed(n);
      if (mode == cuda::ResidualMode::norm_only) {
        cpu_ops::layernorm(ref_x.data(), weight.data(), bias.data(), rows, channels, eps,
                           ref_normed.data());
      } else {
        cpu_ops::add_residual_layernorm(ref_x.data(), delta_total.data(), weight.data(),
                                        bias.data(), rows, channels, eps, ref_normed.data());
        if (mode == cuda::ResidualMode::post_norm) ref_x = ref_normed;
      }
      auto d_x = to_device<float>(x0);
      auto d_delta = to_device<float>(delta), d_delta_bias = to_device<float>(delta_bias);
      auto d_weight = to_device<float>(weight), d_bias = to_device<float>(bias);
      DeviceBuffer<T> normed(n);
      poison(normed);
      cuda::launch_residual_layernorm<T>(mode, d_x.get(), d_delta.get(), d_delta_bias.get(),
                                         d_weight.get(), d_bias.get(), rows, channels, eps,
                                         normed.get(), nullptr);
      EXPECT_LT(relative_error(to_host(d_x), ref_x), 1e-6) << "C " << channels;
      EXPECT_LT(relative_error(to_host(normed), ref_normed), tolerance<T>())
          << "C " << channels << " mode " << int(mode);
    }
  }
}

// The bf16 residual stream (CudaTransformer::set_bf16_residual): x stored in bf16, read as
// float32. pre_norm stores the rounded sum and normalises what it stored; post_norm stores
// LN's output rounded.
TEST(CudaOps, Bf16StreamResidualLayerNormMatchesReference) {
  REQUIRE_GPU();
  for (int channels : {128, 256, 35, 864}) {
    const int rows = 300;
    const float eps = 1e-5f;
    const std::size_t n = std::size_t(rows) * channels;
    const LayerNormInputs in = layernorm_inputs(rows, channels, true);
    const auto& [x0, delta, delta_bias, weight, bias, delta_total] = in;
    for (auto mode : {cuda::ResidualMode::norm_only, cuda::ResidualMode::pre_norm,
                      cuda::ResidualMode::post_norm}) {
      std::vector<float> ref_x = x0, ref_normed(n);
      if (mode == cuda::ResidualMode::pre_norm)
        for (std::size_t i = 0; i < n; ++i) ref_x[i] = x0[i] + delta_total[i];
      if (mode == cuda::ResidualMode::post_norm) {
        cpu_ops::add_residual_layernorm(ref_x.data(), delta_total.data(), weight.data(),
                                        bias.data(), rows, channels, eps, ref_normed.data());
        ref_x = rounded_bf16(ref_normed);
      } else {
        ref_x = rounded_bf16(ref_x);
        cpu_ops::layernorm(ref_x.data(), weight.data(), bias.data(), rows, channels, eps,
                           ref_normed.data());
      }
      auto d_x = to_device<bf16>(x0);
      auto d_delta = to_device<float>(delta), d_delta_bias = to_device<float>(delta_bias);
      auto d_weight = to_device<float>(weight), d_bias = to_device<float>(bias);
      DeviceBuffer<bf16> normed(n);
      poison(normed);
      cuda::launch_residual_layernorm<bf16>(mode, d_x.get(), d_delta.get(), d_delta_bias.get(),
                                            d_weight.get(), d_bias.get(), rows, channels, eps,
                                            normed.get(), nullptr);
      // pre_norm's rounded sum is exact (same float32 sums); post_norm's rounds LN's output.
      const double x_bound = mode == cuda::ResidualMode::post_norm ? 1e-2 : 1e-6;
      EXPECT_LT(relative_error(to_host(d_x), ref_x), x_bound)
          << "C " << channels << " mode " << int(mode);
      EXPECT_LT(relative_error(to_host(normed), ref_normed), tolerance<bf16>())
          << "C " << channels << " mode " << int(mode);
    }
  }
}

TEST(CudaOps, Bf16StreamMeanPoolHeadMatchesReference) {
  REQUIRE_GPU();
  const int batch = 3, tokens = 256, C = 128;
  const auto x = rounded_bf16(uniform(std::size_t(batch) * tokens * C, -2.0f, 2.0f));
  const auto weight = rounded_bf16(uniform(std::size_t(tokens) * C, -0.1f, 0.1f));
  const auto bias = uniform(tokens, -1.0f, 1.0f);
  std::vector<float> ref(std::size_t(batch) * tokens);
  cpu_ops::mean_pool_head(x.data(), weight.data(), bias.data(), batch, tokens, C, 3.5f, 2.0f,
                          ref.data());
  auto d_x = to_device<bf16>(x), d_weight = to_device<bf16>(weight);
  auto d_bias = to_device<float>(bias);
  DeviceBuffer<float> pooled(std::size_t(batch) * C), out(ref.size());
  poison(pooled);
  poison(out);
  cuda::launch_mean_pool_head<bf16>(d_x.get(), d_weight.get(), d_bias.get(), batch, tokens, C,
                                    3.5f, 2.0f, pooled.get(), out.get(), nullptr);
  EXPECT_LT(relative_error(to_host(out), ref), 1e-5);
}

// ---- mean-pool + head --------------------------------------------------------------------

TYPED_TEST(CudaOpTest, MeanPoolHeadMatchesReference) {
  REQUIRE_GPU();
  using T = TypeParam;
  for (GridShape shape : {GridShape{16, 16, 864}, GridShape{5, 7, 40}}) {
    const int batch = 3, tokens = shape.rows * shape.cols, C = shape.channels;
    const auto x = uniform(std::size_t(batch) * tokens * C, -2.0f, 2.0f);
    const auto weight = operand<T>(uniform(std::size_t(tokens) * C, -0.1f, 0.1f));
    const auto bias = uniform(tokens, -1.0f, 1.0f);
    const float scale = 3.5f, offset = 2.0f;
    std::vector<float> ref(std::size_t(batch) * tokens);
    cpu_ops::mean_pool_head(x.data(), weight.data(), bias.data(), batch, tokens, C, scale, offset,
                            ref.data());
    auto d_x = to_device<float>(x), d_bias = to_device<float>(bias);
    auto d_weight = to_device<T>(weight);
    DeviceBuffer<float> pooled(std::size_t(batch) * C), out(ref.size());
    poison(pooled);
    poison(out);
    cuda::launch_mean_pool_head<T>(d_x.get(), d_weight.get(), d_bias.get(), batch, tokens, C,
                                   scale, offset, pooled.get(), out.get(), nullptr);
    EXPECT_LT(relative_error(to_host(out), ref), 1e-5);
  }
}

// ---- fused ln_f + mean-pool + head -------------------------------------------------------

// x float32, or bf16 (a bf16 residual stream). d_model a multiple of 8 takes the lane-group
// kernel (32, 16 and 8 lanes a row; 4 vectors a lane at 864), 36 the one-warp kernel. The large
// batches take the lane-group kernel's 64-row blocks (at least 8 blocks per multiprocessor of a
// 132-multiprocessor card).
template <typename T, typename XT>
void check_layernorm_mean_pool_head() {
  struct Case {
    GridShape shape;
    int batch;
  };
  for (Case test : {Case{{16, 16, 256}, 3}, Case{{16, 16, 128}, 3}, Case{{5, 7, 40}, 3},
                    Case{{5, 7, 36}, 3}, Case{{4, 5, 864}, 3}, Case{{16, 16, 128}, 300},
                    Case{{16, 16, 256}, 300}, Case{{5, 7, 40}, 1100}}) {
    const GridShape shape = test.shape;
    const int batch = test.batch, tokens = shape.rows * shape.cols, C = shape.channels;
    const float eps = 1e-5f;
    auto x = uniform(std::size_t(batch) * tokens * C, -2.0f, 2.0f);
    if constexpr (std::is_same_v<XT, bf16>) x = rounded_bf16(x);
    const auto norm_weight = uniform(C, 0.5f, 1.5f), norm_bias = uniform(C, -0.5f, 0.5f);
    const auto weight = operand<T>(uniform(std::size_t(tokens) * C, -0.1f, 0.1f));
    const auto bias = uniform(tokens, -1.0f, 1.0f);
    const float scale = 3.5f, offset = 2.0f;
    std::vector<float> normed(x.size()), ref(std::size_t(batch) * tokens);
    cpu_ops::layernorm(x.data(), norm_weight.data(), norm_bias.data(), batch * tokens, C, eps,
                       normed.data());
    cpu_ops::mean_pool_head(normed.data(), weight.data(), bias.data(), batch, tokens, C, scale,
                            offset, ref.data());
    auto d_x = to_device<XT>(x);
    auto d_bias = to_device<float>(bias);
    auto d_norm_weight = to_device<float>(norm_weight), d_norm_bias = to_device<float>(norm_bias);
    auto d_weight = to_device<T>(weight);
    DeviceBuffer<float> partial(cuda::layernorm_pool_partial_floats(batch, tokens, C)),
        out(ref.size());
    DeviceBuffer<unsigned> arrivals(batch);
    CUDA_CHECK(cudaMemset(arrivals.get(), 0, batch * sizeof(unsigned)));
    std::vector<float> first;
    for (int repeat = 0; repeat < 3; ++repeat) {  // the arrival counters must reset themselves
      poison(partial);
      poison(out);
      cuda::launch_layernorm_mean_pool_head<T>(d_x.get(), d_norm_weight.get(), d_norm_bias.get(),
                                               eps, d_weight.get(), d_bias.get(), batch, tokens,
                                               C, scale, offset, partial.get(), arrivals.get(),
                                               out.get(), nullptr);
      const auto got = to_host(out);
      EXPECT_LT(relative_error(got, ref), 1e-5) << "C " << C << " T " << tokens;
      if (repeat == 0) first = got;
      else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << "not repeatable";
    }
  }
}

TYPED_TEST(CudaOpTest, LayerNormMeanPoolHeadMatchesReference) {
  REQUIRE_GPU();
  check_layernorm_mean_pool_head<TypeParam, float>();
}

TEST(CudaOps, Bf16StreamLayerNormMeanPoolHeadMatchesReference) {
  REQUIRE_GPU();
  check_layernorm_mean_pool_head<bf16, bf16>();
}

// The normed matmul (LN as the matmul's prologue, sm_90a) against cpu_ops::layernorm rounded to
// bf16, then cpu_ops::linear(_relu): row counts that leave partial 128-row tiles and more tiles
// than multiprocessors (so that blocks take several tiles), column tile counts that leave groups
// of four, two and one, both widths, with and without bias and ReLU; the output poisoned before
// each run, repeats bit-identical.
// The row-block matmul (64 rows x a tile width over all of K, sm_90a) at its own width against
// cpu_ops::linear on bf16 operands, for every output it writes: bf16 with no bias, a bias, a bias
// and ReLU (qkv, fc1); float32 with a bias, written and added onto a residual (proj, fc2).
// Shapes: the paper's four projections at one query (256 rows) and at two, partial row tiles,
// column tiles and K steps (K 72: a step and an eighth), one row, and compact-256's at three
// queries; the width each shape got is printed. Outputs poisoned before each run; repeats
// bit-identical.
TEST(CudaOps, RowBlockMatmulMatchesReferenceOnEveryOutput) {
  REQUIRE_GPU();
  std::string why;
  if (!cuda::row_block_matmul_supports(864, 2592, &why)) GTEST_SKIP() << "skipped: " << why;
  struct Shape {
    int rows, in, out;
  };
  for (Shape s : {Shape{256, 864, 2592}, Shape{256, 864, 864}, Shape{256, 864, 3456},
                  Shape{256, 3456, 864}, Shape{512, 864, 2592}, Shape{100, 72, 200},
                  Shape{1, 8, 8}, Shape{768, 256, 1024}, Shape{300, 1024, 256}}) {
    const std::string where = std::to_string(s.rows) + " rows, " + std::to_string(s.in) + " -> " +
                              std::to_string(s.out) + " (width " +
                              std::to_string(cuda::row_block_matmul_columns(s.rows, s.out)) + ")";
    const auto in = rounded_bf16(uniform(std::size_t(s.rows) * s.in, -1.0f, 1.0f));
    const auto weight = rounded_bf16(uniform(std::size_t(s.out) * s.in, -0.2f, 0.2f));
    const auto bias = rounded_bf16(uniform(s.out, -0.5f, 0.5f));
    auto d_in = to_device<bf16>(in), d_weight = to_device<bf16>(weight);
    auto d_bias_bf16 = to_device<bf16>(bias);
    auto d_bias_f32 = to_device<float>(bias);
    cuda::RowBlockMatmulArgs args;
    args.in = d_in.get();
    args.weight = d_weight.get();
    args.rows = s.rows;
    args.in_features = s.in;
    args.out_features = s.out;
    std::vector<float> ref(std::size_t(s.rows) * s.out);
    double worst = 0.0;
    for (auto epilogue : {cuda::GemmEpilogue::none, cuda::GemmEpilogue::bias,
                          cuda::GemmEpilogue::bias_relu}) {
      const float* b = epilogue == cuda::GemmEpilogue::none ? nullptr : bias.data();
      if (epilogue == cuda::GemmEpilogue::bias_relu)
        cpu_ops::linear_relu(in.data(), weight.data(), b, s.rows, s.in, s.out, ref.data());
      else
        cpu_ops::linear(in.data(), weight.data(), b, s.rows, s.in, s.out, ref.data());
      args.epilogue = epilogue;
      args.out_type = cuda::ElementType::bf16;
      args.bias = b ? d_bias_bf16.get() : nullptr;
      args.accumulate = false;
      DeviceBuffer<bf16> out(ref.size());
      std::vector<float> first;
      for (int repeat = 0; repeat < 2; ++repeat) {
        poison(out);
        args.out = out.get();
        cuda::launch_row_block_matmul(args, nullptr);
        const auto got = to_host(out);
        const double error = relative_error(got, ref);
        worst = std::max(worst, error);
        // bf16 rounding of the output alone is up to 2^-9 relative.
        EXPECT_LT(error, 4e-3) << where << ", bf16 out, epilogue " << int(epilogue);
        if (repeat == 0) first = got;
        else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << where;
      }
      if (epilogue == cuda::GemmEpilogue::bias_relu) continue;
      args.out_type = cuda::ElementType::f32;
      args.bias = b ? d_bias_f32.get() : nullptr;
      DeviceBuffer<float> out32(ref.size());
      poison(out32);
      args.out = out32.get();
      cuda::launch_row_block_matmul(args, nullptr);
      // float32 output of bf16 operands: only the order of the float32 sums differs.
      EXPECT_LT(relative_error(to_host(out32), ref), 1e-5) << where << ", float32 out";
      const auto residual = uniform(ref.size(), -1.0f, 1.0f);
      std::vector<float> expected(ref.size()), first32;
      for (std::size_t i = 0; i < ref.size(); ++i) expected[i] = residual[i] + ref[i];
      for (int repeat = 0; repeat < 2; ++repeat) {
        auto accumulated = to_device<float>(residual);
        args.out = accumulated.get();
        args.accumulate = true;
        cuda::launch_row_block_matmul(args, nullptr);
        const auto got = to_host(accumulated);
        EXPECT_LT(relative_error(got, expected), 1e-5) << where << ", accumulate";
        if (repeat == 0) first32 = got;
        else EXPECT_EQ(0, std::memcmp(first32.data(), got.data(), got.size() * 4)) << where;
      }
      args.accumulate = false;
    }
    std::printf("[ row-block matmul ] %s: bf16 relative error up to %.2e\n", where.c_str(), worst);
  }
}

// One of our matmuls (`launch` fills in its own fields of the args, then launches) on a shape
// against cpu_ops::linear(_relu) on bf16 operands: bf16 out with bias and ReLU, float32 with a
// bias added onto a residual; outputs poisoned, repeats bit-identical.
template <typename Launch>
void expect_matmul_matches_reference(int rows, int in_features, int out_features,
                                     const std::string& where, Launch launch) {
  const auto in = rounded_bf16(uniform(std::size_t(rows) * in_features, -1.0f, 1.0f));
  const auto weight = rounded_bf16(uniform(std::size_t(out_features) * in_features, -0.2f, 0.2f));
  const auto bias = rounded_bf16(uniform(out_features, -0.5f, 0.5f));
  const auto residual = uniform(std::size_t(rows) * out_features, -1.0f, 1.0f);
  auto d_in = to_device<bf16>(in), d_weight = to_device<bf16>(weight);
  auto d_bias_bf16 = to_device<bf16>(bias);
  auto d_bias_f32 = to_device<float>(bias);
  std::vector<float> relu_ref(residual.size()), ref(residual.size());
  cpu_ops::linear_relu(in.data(), weight.data(), bias.data(), rows, in_features, out_features,
                       relu_ref.data());
  cpu_ops::linear(in.data(), weight.data(), bias.data(), rows, in_features, out_features,
                  ref.data());
  for (std::size_t i = 0; i < ref.size(); ++i) ref[i] += residual[i];
  cuda::RowBlockMatmulArgs args;
  args.in = d_in.get();
  args.weight = d_weight.get();
  args.rows = rows;
  args.in_features = in_features;
  args.out_features = out_features;
  args.epilogue = cuda::GemmEpilogue::bias_relu;
  args.out_type = cuda::ElementType::bf16;
  args.bias = d_bias_bf16.get();
  DeviceBuffer<bf16> out(ref.size());
  std::vector<float> first;
  for (int repeat = 0; repeat < 2; ++repeat) {
    poison(out);
    args.out = out.get();
    launch(args);
    const auto got = to_host(out);
    EXPECT_LT(relative_error(got, relu_ref), 4e-3) << where << ", bf16 out";
    if (repeat == 0) first = got;
    else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << where;
  }
  args.epilogue = cuda::GemmEpilogue::bias;
  args.out_type = cuda::ElementType::f32;
  args.bias = d_bias_f32.get();
  args.accumulate = true;
  for (int repeat = 0; repeat < 2; ++repeat) {
    auto accumulated = to_device<float>(residual);
    args.out = accumulated.get();
    launch(args);
    const auto got = to_host(accumulated);
    EXPECT_LT(relative_error(got, ref), 1e-5) << where << ", accumulate";
    if (repeat == 0) first = got;
    else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << where;
  }
}

// The row-block matmul at every width, on shapes with a partial column tile, a partial second
// row block and a partial last K step, plus the paper's four projections at one query and
// compact-256's at eight (its own width each), and one row.
TEST(CudaOps, RowBlockMatmulMatchesReference) {
  REQUIRE_GPU();
  std::string why;
  if (!cuda::row_block_matmul_supports(576, 200, &why)) GTEST_SKIP() << "skipped: " << why;
  struct Shape {
    int rows, in, out, columns;  // columns 0: its own pick
  };
  std::vector<Shape> shapes;
  for (int columns : {16, 32, 48, 64, 80, 96, 112, 128}) {
    shapes.push_back({256, 576, 200, columns});
    shapes.push_back({300, 520, 136, columns});
  }
  for (Shape s : {Shape{256, 864, 2592, 0}, Shape{256, 864, 864, 0}, Shape{256, 864, 3456, 0},
                  Shape{256, 3456, 864, 0}, Shape{2048, 256, 768, 0}, Shape{2048, 1024, 256, 0},
                  Shape{1, 8, 8, 0}})
    shapes.push_back(s);
  for (const Shape& s : shapes) {
    const int columns = s.columns > 0 ? s.columns : cuda::row_block_matmul_columns(s.rows, s.out);
    const std::string where = std::to_string(s.rows) + " rows, " + std::to_string(s.in) + " -> " +
                              std::to_string(s.out) + ", width " + std::to_string(columns);
    expect_matmul_matches_reference(s.rows, s.in, s.out, where,
                                    [&](cuda::RowBlockMatmulArgs& args) {
                                      args.columns = s.columns;
                                      cuda::launch_row_block_matmul(args, nullptr);
                                    });
  }
  cuda::RowBlockMatmulArgs args;  // a width it has no tile for
  DeviceBuffer<bf16> in(64 * 64), weight(64 * 64), out(64 * 64);
  args.in = in.get();
  args.weight = weight.get();
  args.out = out.get();
  args.rows = 64;
  args.in_features = 64;
  args.out_features = 64;
  args.epilogue = cuda::GemmEpilogue::none;
  args.columns = 40;
  EXPECT_THROW(cuda::launch_row_block_matmul(args, nullptr), std::invalid_argument);
}

TEST(CudaOps, RowBlockMatmulRefusesWhatItCannotRun) {
  REQUIRE_GPU();
  std::string why;
  EXPECT_FALSE(cuda::row_block_matmul_supports(100, 256, &why));
  EXPECT_NE(why.find("multiples of 8"), std::string::npos) << why;
  EXPECT_FALSE(cuda::row_block_matmul_supports(256, 0, &why));
  if (!cuda::row_block_matmul_supports(256, 256)) return;  // the rest needs a device that runs it
  DeviceBuffer<bf16> in(256 * 256), weight(256 * 256), out(256 * 256);
  cuda::RowBlockMatmulArgs args;
  args.in = in.get();
  args.weight = weight.get();
  args.out = out.get();
  args.rows = 256;
  args.in_features = 256;
  args.out_features = 256;
  args.epilogue = cuda::GemmEpilogue::none;
  args.accumulate = true;  // onto a bf16 output
  EXPECT_THROW(cuda::launch_row_block_matmul(args, nullptr), std::invalid_argument);
  args.accumulate = false;
  args.epilogue = cuda::GemmEpilogue::bias;  // without a bias
  EXPECT_THROW(cuda::launch_row_block_matmul(args, nullptr), std::invalid_argument);
  args.epilogue = cuda::GemmEpilogue::none;
  args.in = static_cast<const bf16*>(in.get()) + 1;  // off the 16-byte grid
  EXPECT_THROW(cuda::launch_row_block_matmul(args, nullptr), std::invalid_argument);
}

// The row-block matmul with the LayerNorm in its epilogue (sm_90a) against x + cpu_ops::linear on
// bf16 operands, then cpu_ops::layernorm: x within 1e-5 (float32 sums in another order), the
// normed rows within 5e-3 (their bf16 rounding is up to 2^-9), and LN in place of x (ln_f)
// within 1e-4. Both widths, K of one step and of 16, a partial last row block and one row;
// outputs poisoned (x starts as the residual), repeats bit-identical.
TEST(CudaOps, RowBlockNormMatchesReference) {
  REQUIRE_GPU();
  std::string why;
  if (!cuda::row_block_norm_supports(256, 256, &why)) GTEST_SKIP() << "skipped: " << why;
  struct Shape {
    int rows, in, channels;
  };
  for (Shape s : {Shape{256, 256, 256}, Shape{256, 1024, 256}, Shape{100, 64, 256},
                  Shape{300, 512, 128}, Shape{1, 128, 128}}) {
    const std::string where = std::to_string(s.rows) + " rows, " + std::to_string(s.in) + " -> " +
                              std::to_string(s.channels);
    const auto in = rounded_bf16(uniform(std::size_t(s.rows) * s.in, -1.0f, 1.0f));
    const auto weight = rounded_bf16(uniform(std::size_t(s.channels) * s.in, -0.2f, 0.2f));
    const auto bias = uniform(s.channels, -0.5f, 0.5f);
    const auto gamma = uniform(s.channels, 0.5f, 1.5f);
    const auto beta = uniform(s.channels, -0.5f, 0.5f);
    const auto residual = uniform(std::size_t(s.rows) * s.channels, -2.0f, 2.0f);
    std::vector<float> added(residual.size()), normed_ref(residual.size());
    cpu_ops::linear(in.data(), weight.data(), bias.data(), s.rows, s.in, s.channels, added.data());
    for (std::size_t i = 0; i < added.size(); ++i) added[i] += residual[i];
    cpu_ops::layernorm(added.data(), gamma.data(), beta.data(), s.rows, s.channels, 1e-5f,
                       normed_ref.data());
    auto d_in = to_device<bf16>(in), d_weight = to_device<bf16>(weight);
    auto d_bias = to_device<float>(bias), d_gamma = to_device<float>(gamma),
         d_beta = to_device<float>(beta);
    DeviceBuffer<bf16> normed(residual.size());
    cuda::RowBlockNormArgs args;
    args.in = d_in.get();
    args.weight = d_weight.get();
    args.bias = d_bias.get();
    args.gamma = d_gamma.get();
    args.beta = d_beta.get();
    args.rows = s.rows;
    args.in_features = s.in;
    args.channels = s.channels;
    std::vector<float> first_x, first_normed;
    for (int repeat = 0; repeat < 2; ++repeat) {
      auto x = to_device<float>(residual);
      poison(normed);
      args.x = x.get();
      args.normed = normed.get();
      cuda::launch_row_block_norm(args, nullptr);
      const auto got_x = to_host(x), got_normed = to_host(normed);
      EXPECT_LT(relative_error(got_x, added), 1e-5) << where << ": x";
      EXPECT_LT(relative_error(got_normed, normed_ref), 5e-3) << where << ": normed";
      if (repeat == 0) {
        first_x = got_x;
        first_normed = got_normed;
      } else {
        EXPECT_EQ(0, std::memcmp(first_x.data(), got_x.data(), got_x.size() * 4)) << where;
        EXPECT_EQ(0, std::memcmp(first_normed.data(), got_normed.data(), got_normed.size() * 4))
            << where;
      }
    }
    auto x = to_device<float>(residual);
    args.x = x.get();
    args.normed = nullptr;  // ln_f: LN(x) replaces x
    cuda::launch_row_block_norm(args, nullptr);
    EXPECT_LT(relative_error(to_host(x), normed_ref), 1e-4) << where << ": in place";
  }
  EXPECT_FALSE(cuda::row_block_norm_supports(256, 192, &why));
  EXPECT_NE(why.find("128 or 256"), std::string::npos) << why;
  cuda::RowBlockNormArgs missing;  // no operands
  missing.rows = 64;
  missing.in_features = 256;
  missing.channels = 256;
  EXPECT_THROW(cuda::launch_row_block_norm(missing, nullptr), std::invalid_argument);
}

TEST(CudaOps, NormMatmulMatchesReference) {
  REQUIRE_GPU();
  std::string why;
  if (!cuda::norm_matmul_supports(256, 768, &why)) GTEST_SKIP() << "skipped: " << why;
  struct Shape {
    int rows, channels, outputs;
    bool relu, bias;
  };
  const float eps = 1e-5f;
  // From 17,000 rows: more 128-row tiles than an H100 or H200 has multiprocessors.
  for (Shape s : {Shape{300, 128, 384, false, true}, Shape{1000, 256, 768, false, true},
                  Shape{77, 256, 1024, true, true}, Shape{2000, 256, 1024, true, true},
                  Shape{34000, 256, 128, false, true}, Shape{70001, 128, 128, true, false},
                  Shape{256, 256, 128, false, true}, Shape{20000, 256, 1024, true, true},
                  Shape{20001, 128, 384, false, true}, Shape{17000, 256, 320, false, false},
                  Shape{300, 256, 192, true, true}}) {
    const int N = s.rows, C = s.channels, M = s.outputs;
    const std::string where = std::to_string(N) + " rows, C " + std::to_string(C) + ", " +
                              std::to_string(M) + " outputs" + (s.relu ? ", relu" : "") +
                              (s.bias ? "" : ", no bias");
    // The stream as stored (bf16), with an offset per row so that the mean matters.
    std::vector<float> x = uniform(std::size_t(N) * C, -2.0f, 2.0f);
    const auto offsets = uniform(N, -4.0f, 4.0f);
    for (int r = 0; r < N; ++r)
      for (int c = 0; c < C; ++c) x[std::size_t(r) * C + c] += offsets[r];
    x = rounded_bf16(x);
    const auto gamma = uniform(C, 0.5f, 1.5f), beta = uniform(C, -0.5f, 0.5f);
    const auto weight = rounded_bf16(uniform(std::size_t(M) * C, -0.1f, 0.1f));
    const auto bias = rounded_bf16(uniform(M, -0.3f, 0.3f));
    std::vector<float> normed(x.size()), ref(std::size_t(N) * M);
    cpu_ops::layernorm(x.data(), gamma.data(), beta.data(), N, C, eps, normed.data());
    normed = rounded_bf16(normed);
    if (s.relu)
      cpu_ops::linear_relu(normed.data(), weight.data(), s.bias ? bias.data() : nullptr, N, C, M,
                           ref.data());
    else
      cpu_ops::linear(normed.data(), weight.data(), s.bias ? bias.data() : nullptr, N, C, M,
                      ref.data());

    auto d_x = to_device<bf16>(x);
    auto d_gamma = to_device<float>(gamma), d_beta = to_device<float>(beta);
    auto d_weight = to_device<bf16>(weight), d_bias = to_device<bf16>(bias);
    DeviceBuffer<bf16> image(d_weight.size()), out(ref.size());
    cuda::prepare_norm_matmul_weight(d_weight.get(), M, C, image.get(), nullptr);
    cuda::NormMatmulArgs args;
    args.x = d_x.get();
    args.ln_weight = d_gamma.get();
    args.ln_bias = d_beta.get();
    args.eps = eps;
    args.weight_image = image.get();
    args.bias = s.bias ? d_bias.get() : nullptr;
    args.relu = s.relu;
    args.out = out.get();
    args.rows = N;
    args.channels = C;
    args.outputs = M;
    std::vector<float> first;
    for (int repeat = 0; repeat < 2; ++repeat) {
      poison(out);
      cuda::launch_norm_matmul(args, nullptr);
      const auto got = to_host(out);
      const double error = relative_error(got, ref);
      if (repeat == 0) std::printf("[ normed matmul ] %s: relative error %.2e\n", where.c_str(), error);
      // bf16 rounding of the output alone is up to 2^-9 relative.
      EXPECT_LT(error, 4e-3) << where;
      if (repeat == 0) first = got;
      else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << where;
    }
  }
}

TEST(CudaOps, NormMatmulRefusesOtherShapes) {
  REQUIRE_GPU();
  std::string why;
  EXPECT_FALSE(cuda::norm_matmul_supports(864, 2592, &why));  // the paper's width
  EXPECT_NE(why.find("d_model"), std::string::npos) << why;
  EXPECT_FALSE(cuda::norm_matmul_supports(256, 200, &why));
  EXPECT_NE(why.find("multiple of 64"), std::string::npos) << why;
  cuda::NormMatmulArgs args;
  args.rows = 256;
  args.channels = 96;
  args.outputs = 256;
  EXPECT_THROW(cuda::launch_norm_matmul(args, nullptr), std::invalid_argument);
}

// The normed FFN (LN2, fc1, ReLU, fc2 and the residual add in one kernel, sm_90a, in place on the
// bf16 stream) against cpu_ops at the per-op path's rounding points: LN2 rounded to bf16, the
// hidden relu(fc1 + bias) rounded to bf16, x + (fc2 + bias) in float32. Bounds: the new x within
// 4e-3 (its own bf16 rounding is up to 2^-9 relative), and the sublayer's delta (x_new - x)
// within 1e-2 of the reference's, so that a wrong FFN cannot hide behind x. Shapes: both widths,
// hidden counts that leave chunk groups of four, two and one, row counts with partial 128-row
// tiles and more tiles than multiprocessors; the image poisoned before it is written, each run
// from a fresh copy of x (the kernel works in place), and repeats bit-identical.
TEST(CudaOps, NormFfnMatchesReference) {
  REQUIRE_GPU();
  std::string why;
  if (!cuda::norm_ffn_supports(256, 1024, &why)) GTEST_SKIP() << "skipped: " << why;
  struct Shape {
    int rows, channels, d_ff;
  };
  const float eps = 1e-5f;
  for (Shape s : {Shape{300, 128, 512}, Shape{1000, 256, 1024}, Shape{77, 256, 1024},
                  Shape{20001, 256, 1024}, Shape{17000, 128, 512}, Shape{2000, 256, 320},
                  Shape{300, 256, 192}, Shape{256, 128, 64}, Shape{5000, 256, 2048},
                  Shape{18000, 128, 448}}) {
    const int N = s.rows, C = s.channels, F = s.d_ff;
    const std::string where = std::to_string(N) + " rows, C " + std::to_string(C) + ", d_ff " +
                              std::to_string(F);
    std::vector<float> x = uniform(std::size_t(N) * C, -2.0f, 2.0f);
    const auto offsets = uniform(N, -3.0f, 3.0f);
    for (int r = 0; r < N; ++r)
      for (int c = 0; c < C; ++c) x[std::size_t(r) * C + c] += offsets[r];
    x = rounded_bf16(x);
    const auto gamma = uniform(C, 0.5f, 1.5f), beta = uniform(C, -0.5f, 0.5f);
    const float fc1_scale = 2.0f / std::sqrt(float(C)), fc2_scale = 2.0f / std::sqrt(float(F));
    const auto fc1 = rounded_bf16(uniform(std::size_t(F) * C, -fc1_scale, fc1_scale));
    const auto fc1_bias = rounded_bf16(uniform(F, -0.3f, 0.3f));
    const auto fc2 = rounded_bf16(uniform(std::size_t(C) * F, -fc2_scale, fc2_scale));
    const auto fc2_bias = rounded_bf16(uniform(C, -0.3f, 0.3f));
    std::vector<float> normed(x.size()), hidden(std::size_t(N) * F), delta(x.size());
    cpu_ops::layernorm(x.data(), gamma.data(), beta.data(), N, C, eps, normed.data());
    normed = rounded_bf16(normed);
    cpu_ops::linear_relu(normed.data(), fc1.data(), fc1_bias.data(), N, C, F, hidden.data());
    hidden = rounded_bf16(hidden);
    cpu_ops::linear(hidden.data(), fc2.data(), fc2_bias.data(), N, F, C, delta.data());
    std::vector<float> ref(x.size());
    for (std::size_t i = 0; i < x.size(); ++i) ref[i] = x[i] + delta[i];

    auto d_gamma = to_device<float>(gamma), d_beta = to_device<float>(beta);
    auto d_fc1 = to_device<bf16>(fc1), d_fc2 = to_device<bf16>(fc2);
    auto d_fc1_bias = to_device<bf16>(fc1_bias), d_fc2_bias = to_device<bf16>(fc2_bias);
    DeviceBuffer<bf16> image(cuda::norm_ffn_image_elements(C, F));
    poison(image);
    cuda::prepare_norm_ffn_weights(d_fc1.get(), d_fc2.get(), C, F, image.get(), nullptr);
    std::vector<float> first;
    for (int repeat = 0; repeat < 2; ++repeat) {
      auto d_x = to_device<bf16>(x);  // in place: each run starts from the same x
      cuda::NormFfnArgs args;
      args.x = d_x.get();
      args.ln_weight = d_gamma.get();
      args.ln_bias = d_beta.get();
      args.eps = eps;
      args.weight_image = image.get();
      args.fc1_bias = d_fc1_bias.get();
      args.fc2_bias = d_fc2_bias.get();
      args.rows = N;
      args.channels = C;
      args.d_ff = F;
      cuda::launch_norm_ffn(args, nullptr);
      const auto got = to_host(d_x);
      std::vector<float> got_delta(got.size());
      for (std::size_t i = 0; i < got.size(); ++i) got_delta[i] = got[i] - x[i];
      const double error = relative_error(got, ref), delta_error = relative_error(got_delta, delta);
      if (repeat == 0)
        std::printf("[ normed FFN ] %s: relative error %.2e, of the delta %.2e\n", where.c_str(),
                    error, delta_error);
      EXPECT_LT(error, 4e-3) << where;
      EXPECT_LT(delta_error, 1e-2) << where;
      if (repeat == 0) first = got;
      else EXPECT_EQ(0, std::memcmp(first.data(), got.data(), got.size() * 4)) << where;
    }
  }
}

TEST(CudaOps, NormFfnRefusesOtherShapes) {
  REQUIRE_GPU();
  std::string why;
  EXPECT_FALSE(cuda::norm_ffn_supports(864, 3456, &why));  // the paper's width
  EXPECT_NE(why.find("d_model"), std::string::npos) << why;
  EXPECT_FALSE(cuda::norm_ffn_supports(256, 1000, &why));
  EXPECT_NE(why.find("multiple of 64"), std::string::npos) << why;
  EXPECT_FALSE(cuda::norm_ffn_supports(128, 4096, &why));
  EXPECT_NE(why.find("2048"), std::string::npos) << why;
  cuda::NormFfnArgs args;
  args.rows = 256;
  args.channels = 96;
  args.d_ff = 384;
  EXPECT_THROW(cuda::launch_norm_ffn(args, nullptr), std::invalid_argument);
}

}  // namespace
}  // namespace riskstar

#endif  // RISKSTAR_HAVE_CUDA
