// The row-block matmul (kernels/cuda/row_block_matmul.cuh) against cuBLASLt, op by op, at the
// projections' shapes of the paper and compact-256 configurations. For each shape and row count:
//   - the time a launch, as a CUDA graph of kGraphLaunches dependent launches replayed --runs
//     times (the single-query graph's view: no host cost), for cuBLASLt (its tuned pick) and for
//     the row-block matmul at its own tile width and every other;
//   - the largest difference between each output and cuBLASLt's, relative to the largest output
//     (a wrong kernel shows here before its timing is read).
//   profile_row_block_matmul [--runs 50] [--rows 256,2048] [--widths own|all] [--untimed]
//                            [--json out.json]
// --untimed skips the graphs (a profiler's run), and --widths own keeps to the width
// row_block_matmul_columns picks. Exits 1 without a GPU, or where the device does not run the
// row-block matmul.
#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.h"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/gemm.cuh"
#include "kernels/cuda/row_block_matmul.cuh"
#include "kernels/cuda/transformer_cuda.h"

namespace riskstar {
namespace {

using bf16 = __nv_bfloat16;
constexpr int kGraphLaunches = 20;

struct Projection {
  const char* model;
  const char* name;
  int in, out;
  cuda::ElementType out_type;
  cuda::GemmEpilogue epilogue;
  bool accumulate;  // x += ..., the residual stream
};

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::nth_element(v.begin(), v.begin() + static_cast<long>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

// Median time of one launch of `enqueue`, captured kGraphLaunches times into a graph.
template <typename Enqueue>
double graph_us_per_launch(cudaStream_t stream, int runs, Enqueue enqueue) {
  cudaGraph_t graph = nullptr;
  cudaGraphExec_t exec = nullptr;
  CUDA_CHECK(cudaStreamBeginCapture(stream, cudaStreamCaptureModeThreadLocal));
  for (int i = 0; i < kGraphLaunches; ++i) enqueue();
  CUDA_CHECK(cudaStreamEndCapture(stream, &graph));
  CUDA_CHECK(cudaGraphInstantiate(&exec, graph, 0));
  cudaEvent_t begin = nullptr, end = nullptr;
  CUDA_CHECK(cudaEventCreate(&begin));
  CUDA_CHECK(cudaEventCreate(&end));
  std::vector<double> times;
  for (int run = -3; run < runs; ++run) {
    CUDA_CHECK(cudaEventRecord(begin, stream));
    CUDA_CHECK(cudaGraphLaunch(exec, stream));
    CUDA_CHECK(cudaEventRecord(end, stream));
    CUDA_CHECK(cudaEventSynchronize(end));
    float ms = 0.0f;
    CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
    if (run >= 0) times.push_back(1e3 * ms / kGraphLaunches);
  }
  cudaEventDestroy(begin);
  cudaEventDestroy(end);
  cudaGraphExecDestroy(exec);
  cudaGraphDestroy(graph);
  return median(times);
}

std::vector<float> to_floats(const cuda::DeviceBuffer<unsigned char>& out, std::size_t count,
                             cuda::ElementType type) {
  std::vector<float> values(count);
  if (type == cuda::ElementType::f32) {
    out.download(reinterpret_cast<unsigned char*>(values.data()), count * sizeof(float));
  } else {
    std::vector<bf16> raw(count);
    out.download(reinterpret_cast<unsigned char*>(raw.data()), count * sizeof(bf16));
    for (std::size_t i = 0; i < count; ++i) values[i] = __bfloat162float(raw[i]);
  }
  return values;
}

// The largest |got - reference| over the largest |reference|.
double largest_difference(const std::vector<float>& got, const std::vector<float>& reference) {
  double difference = 0.0, largest = 1e-30;
  for (std::size_t i = 0; i < got.size(); ++i) {
    difference = std::max(difference, double(std::fabs(got[i] - reference[i])));
    largest = std::max(largest, double(std::fabs(reference[i])));
  }
  return difference / largest;
}

struct Options {
  int runs = 50;
  bool own_width_only = false;
  bool timed = true;
};

void profile(const Projection& shape, int rows, const Options& options, cuda::LtGemm& lt,
             cudaStream_t stream, nlohmann::json& report) {
  const int runs = options.runs;
  std::mt19937_64 rng(2026 + rows + shape.in * 7 + shape.out);
  std::uniform_real_distribution<float> unit(-1.0f, 1.0f);
  const std::size_t in_count = std::size_t(rows) * shape.in,
                    weight_count = std::size_t(shape.out) * shape.in,
                    out_count = std::size_t(rows) * shape.out;
  std::vector<bf16> in(in_count), weight(weight_count), bias_bf16(shape.out);
  std::vector<float> bias_f32(shape.out);
  for (auto& v : in) v = __float2bfloat16(unit(rng));
  for (auto& v : weight) v = __float2bfloat16(0.05f * unit(rng));
  for (int i = 0; i < shape.out; ++i) {
    bias_bf16[i] = __float2bfloat16(0.1f * unit(rng));
    bias_f32[i] = __bfloat162float(bias_bf16[i]);
  }
  cuda::DeviceBuffer<bf16> d_in, d_weight, d_bias_bf16;
  cuda::DeviceBuffer<float> d_bias_f32;
  d_in.upload(in.data(), in_count);
  d_weight.upload(weight.data(), weight_count);
  d_bias_bf16.upload(bias_bf16.data(), bias_bf16.size());
  d_bias_f32.upload(bias_f32.data(), bias_f32.size());
  const bool f32 = shape.out_type == cuda::ElementType::f32;
  const void* bias = f32 ? static_cast<const void*>(d_bias_f32.get()) : d_bias_bf16.get();
  const std::size_t out_bytes = out_count * (f32 ? sizeof(float) : sizeof(bf16));
  cuda::DeviceBuffer<unsigned char> lt_out(out_bytes), row_block_out(out_bytes);

  // Outputs written once from zero (accumulating ones too), for the comparison.
  auto run_lt = [&](void* out) {
    lt.run(cuda::ElementType::bf16, shape.out_type, d_in.get(), d_weight.get(), bias, out, rows,
           shape.in, shape.out, shape.epilogue, stream, shape.accumulate);
  };
  cuda::RowBlockMatmulArgs args;
  args.in = d_in.get();
  args.weight = d_weight.get();
  args.bias = bias;
  args.rows = rows;
  args.in_features = shape.in;
  args.out_features = shape.out;
  args.out_type = shape.out_type;
  args.epilogue = shape.epilogue;
  args.accumulate = shape.accumulate;
  CUDA_CHECK(cudaMemsetAsync(lt_out.get(), 0, out_bytes, stream));
  run_lt(lt_out.get());  // also tunes cuBLASLt for the shape (not capturable)
  CUDA_CHECK(cudaStreamSynchronize(stream));
  const std::vector<float> lt_values = to_floats(lt_out, out_count, shape.out_type);

  const double lt_us =
      options.timed ? graph_us_per_launch(stream, runs, [&] { run_lt(lt_out.get()); }) : 0.0;
  std::printf("%s %s %d -> %d, %d rows: cuBLASLt %.2f us a launch (graph of %d)\n", shape.model,
              shape.name, shape.in, shape.out, rows, lt_us, kGraphLaunches);
  // One launch from zero, compared with cuBLASLt's output; then its time a launch in the graph.
  args.out = row_block_out.get();
  const auto check_and_time = [&](auto launch) {
    CUDA_CHECK(cudaMemsetAsync(row_block_out.get(), 0, out_bytes, stream));
    launch();
    CUDA_CHECK(cudaStreamSynchronize(stream));
    const double error =
        largest_difference(to_floats(row_block_out, out_count, shape.out_type), lt_values);
    const double us = options.timed ? graph_us_per_launch(stream, runs, launch) : 0.0;
    return std::pair<double, double>{error, us};
  };
  // The row-block matmul at its own width and every other.
  const int own_columns = cuda::row_block_matmul_columns(rows, shape.out);
  std::printf("  %-8s %9s %7s %9s   (row-block matmul: 64 rows x width a block, all of K)\n",
              "width", "us", "vs Lt", "max err");
  nlohmann::json widths = nlohmann::json::array();
  for (int columns : {16, 32, 48, 64, 80, 96, 112, 128}) {
    if (options.own_width_only && columns != own_columns) continue;
    args.columns = columns;
    const auto [error, us] = check_and_time([&] { cuda::launch_row_block_matmul(args, stream); });
    std::printf("  %-8s %9.2f %6.2fx %9.1e\n",
                (std::to_string(columns) + (columns == own_columns ? "*" : "")).c_str(), us,
                lt_us > 0.0 ? us / lt_us : 0.0, error);
    widths.push_back({{"columns", columns},
                      {"own_pick", columns == own_columns},
                      {"us_per_launch", us},
                      {"max_error_relative", error}});
  }
  report.push_back({{"model", shape.model},
                    {"projection", shape.name},
                    {"in", shape.in},
                    {"out", shape.out},
                    {"rows", rows},
                    {"cublaslt_us_per_launch", lt_us},
                    {"row_block", widths}});
}

}  // namespace
}  // namespace riskstar

int main(int argc, char** argv) {
  using namespace riskstar;
  CLI::App app{"The row-block matmul against cuBLASLt, op by op, at every tile width"};
  Options options;
  std::vector<int> row_counts{256, 2048};
  std::string json_path, widths = "all";
  app.add_option("--runs", options.runs, "graph replays per row")->check(CLI::Range(1, 100000));
  app.add_option("--widths", widths, "every tile width, or the kernel's own pick")
      ->check(CLI::IsMember({"own", "all"}));
  bool untimed = false;
  app.add_flag("--untimed", untimed, "no graphs: a profiler's run");
  app.add_option("--rows", row_counts, "row counts (256 a query)")->delimiter(',');
  app.add_option("--json", json_path, "write the table here as JSON");
  CLI11_PARSE(app, argc, argv);
  options.own_width_only = widths == "own";
  options.timed = !untimed;
  std::string why;
  if (!CudaTransformer::device_available(&why)) {
    std::fprintf(stderr, "profile_row_block_matmul: %s; run it on a machine with an NVIDIA GPU\n",
                 why.c_str());
    return 1;
  }
  if (!cuda::row_block_matmul_supports(864, 2592, &why)) {
    std::fprintf(stderr, "profile_row_block_matmul: %s\n", why.c_str());
    return 1;
  }
  using cuda::ElementType;
  using cuda::GemmEpilogue;
  const Projection shapes[] = {
      {"paper", "qkv", 864, 2592, ElementType::bf16, GemmEpilogue::bias, false},
      {"paper", "proj", 864, 864, ElementType::f32, GemmEpilogue::bias, true},
      {"paper", "fc1", 864, 3456, ElementType::bf16, GemmEpilogue::bias_relu, false},
      {"paper", "fc2", 3456, 864, ElementType::f32, GemmEpilogue::bias, true},
      {"compact-256", "qkv", 256, 768, ElementType::bf16, GemmEpilogue::bias, false},
      {"compact-256", "proj", 256, 256, ElementType::f32, GemmEpilogue::bias, true},
      {"compact-256", "fc1", 256, 1024, ElementType::bf16, GemmEpilogue::bias_relu, false},
      {"compact-256", "fc2", 1024, 256, ElementType::f32, GemmEpilogue::bias, true},
  };
  nlohmann::json report = nlohmann::json::array();
  try {
    std::printf("%s; dependent launches %s\n", CudaTransformer::device_name().c_str(),
                cuda::dependent_launches_enabled() ? "on" : "off");
    cuda::LtGemm lt;
    cudaStream_t stream = nullptr;
    CUDA_CHECK(cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking));
    for (int rows : row_counts)
      for (const Projection& shape : shapes) profile(shape, rows, options, lt, stream, report);
    CUDA_CHECK(cudaStreamDestroy(stream));
  } catch (const std::exception& error) {
    std::fprintf(stderr, "profile_row_block_matmul: %s\n", error.what());
    return 1;
  }
  if (!json_path.empty()) {
    std::ofstream file(json_path);
    file << report.dump(2) << "\n";
    if (!file) {
      std::fprintf(stderr, "profile_row_block_matmul: could not write %s; check the folder exists\n",
                   json_path.c_str());
      return 1;
    }
  }
  return 0;
}
