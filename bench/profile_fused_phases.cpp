// Where the fused whole-model kernel's batch-1 time goes, phase by phase (input stage, each
// layer's QKV, K/V hand-off, cluster barrier, attention, proj, LayerNorms, fc1, fc2, the pool and
// the head), from the stamped variant of the kernel (CudaTransformer::fused_phase_profile). Also
// times the plain kernel (CUDA events around forward_device) in the same process, so the stamps'
// own cost is on record, and checks that the stamped kernel's table is the plain one's, bit for
// bit.
//   profile_fused_phases [--runs 300] [--json out.json] weights.safetensors...
// Default weights: the shipped wind-128 (compact-128). Exits 1 without a GPU or where the model
// does not take the fused kernel's stamped variant (16 rows a block, 8 warps).
#include <cuda_runtime.h>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <map>
#include <random>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/transformer_cuda.h"
#include "kernels/transformer_config.h"

namespace riskstar {
namespace {

double median(std::vector<double> v) {
  std::nth_element(v.begin(), v.begin() + static_cast<long>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

// Median device time of `runs` plain batch-1 passes (CUDA events around each).
double plain_kernel_us(CudaTransformer& model, const std::vector<float>& risk, int start, int goal,
                       int runs) {
  const int T = model.config().tokens();
  cuda::DeviceBuffer<float> risk_device, out_device(static_cast<std::size_t>(T));
  risk_device.upload(risk.data(), risk.size());
  const int cells[2] = {start, goal};
  cuda::DeviceBuffer<int> cells_device;
  cells_device.upload(cells, 2);
  auto stream = static_cast<cudaStream_t>(model.stream());
  cudaEvent_t begin = nullptr, end = nullptr;
  CUDA_CHECK(cudaEventCreate(&begin));
  CUDA_CHECK(cudaEventCreate(&end));
  std::vector<double> times;
  for (int run = -3; run < runs; ++run) {
    CUDA_CHECK(cudaEventRecord(begin, stream));
    model.forward_device(risk_device.get(), cells_device.get(), cells_device.get() + 1, 1,
                         out_device.get());
    CUDA_CHECK(cudaEventRecord(end, stream));
    CUDA_CHECK(cudaEventSynchronize(end));
    float ms = 0.0f;
    CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
    if (run >= 0) times.push_back(1e3 * ms);
  }
  cudaEventDestroy(begin);
  cudaEventDestroy(end);
  return median(times);
}

// "layer 2 attention" -> "attention"; phases outside the layers keep their name.
std::string phase_kind(const std::string& name) {
  if (name.rfind("layer ", 0) != 0) return name;
  return name.substr(name.find(' ', 6) + 1);
}

int profile(const std::string& path, int runs, nlohmann::json& report) {
  const TransformerWeights weights = load_transformer(path);
  CudaTransformer model(weights, CudaPrecision::bf16);
  model.set_fused_kernel(true);  // d_model 256 runs per-op by default; the profile is of the kernel
  const int T = model.config().tokens();
  // A seeded map like the benchmarks' (a fifth of the cells buildings), the query corner to corner.
  std::mt19937_64 rng(2026);
  std::uniform_real_distribution<float> unit(0.0f, 1.0f);
  std::vector<float> risk(static_cast<std::size_t>(T));
  for (float& r : risk) r = unit(rng) < 0.2f ? 1.0f : 0.01f * unit(rng);
  const int start = 0, goal = T - 1;
  risk[start] = risk[goal] = 0.0f;

  const CudaTransformer::FusedPhaseProfile phases =
      model.fused_phase_profile(risk.data(), start, goal, runs);
  if (phases.names.empty()) {
    std::fprintf(stderr,
                 "%s: this model does not run the fused kernel's stamped variant here (bf16, "
                 "d_model 128 or 256, 16 rows and 8 warps a block, compute capability 9.0)\n",
                 path.c_str());
    return 1;
  }
  const double plain_us = plain_kernel_us(model, risk, start, goal, runs);
  std::vector<float> plain_out(static_cast<std::size_t>(T));
  model.forward(risk.data(), &start, &goal, 1, plain_out.data());
  const bool same = std::memcmp(plain_out.data(), phases.out.data(), sizeof(float) * T) == 0;

  double sum = 0.0;
  for (double us : phases.median_us) sum += us;
  const TransformerConfig& config = model.config();
  const std::string shape = "d_model " + std::to_string(config.d_model) + ", " +
                            std::to_string(config.n_heads) + " heads, " +
                            std::to_string(config.n_layers) + " layers, d_ff " +
                            std::to_string(config.d_ff);
  std::printf("%s (%s) on %s, %d runs, medians:\n", path.c_str(), shape.c_str(),
              CudaTransformer::device_name().c_str(), runs);
  std::printf("  plain kernel (events, device batch 1) %.1f us; stamped kernel span %.1f us; "
              "the phases' medians add up to %.1f us; blocks start within %.2f us\n",
              plain_us, phases.kernel_us, sum, phases.start_spread_us);
  std::printf("  stamped table %s the plain one\n", same ? "is bit for bit" : "DIFFERS from");
  std::map<std::string, double> by_kind;
  std::vector<std::string> kinds;
  nlohmann::json rows = nlohmann::json::array();
  for (std::size_t p = 0; p < phases.names.size(); ++p) {
    std::printf("  %-36s %8.2f us %5.1f%%\n", phases.names[p].c_str(), phases.median_us[p],
                100.0 * phases.median_us[p] / sum);
    rows.push_back(nlohmann::json{{"phase", phases.names[p]}, {"median_us", phases.median_us[p]}});
    const std::string kind = phase_kind(phases.names[p]);
    if (by_kind.count(kind) == 0) kinds.push_back(kind);
    by_kind[kind] += phases.median_us[p];
  }
  std::printf("  summed over the layers:\n");
  for (const std::string& kind : kinds)
    std::printf("  %-36s %8.2f us %5.1f%%\n", kind.c_str(), by_kind[kind],
                100.0 * by_kind[kind] / sum);
  report.push_back(nlohmann::json{{"weights", path},
                    {"config", shape},
                    {"device", CudaTransformer::device_name()},
                    {"runs", runs},
                    {"plain_kernel_us", plain_us},
                    {"stamped_span_us", phases.kernel_us},
                    {"start_spread_us", phases.start_spread_us},
                    {"stamped_matches_plain", same},
                    {"phases", rows}});
  return same ? 0 : 1;
}

}  // namespace
}  // namespace riskstar

int main(int argc, char** argv) {
  CLI::App app{"Phase profile of the fused whole-model kernel at batch 1"};
  std::vector<std::string> paths;
  int runs = 300;
  std::string json_path;
  app.add_option("weights", paths, "exported weights (.safetensors)")->check(CLI::ExistingFile);
  app.add_option("--runs", runs, "timed launches per model")->check(CLI::Range(1, 100000));
  app.add_option("--json", json_path, "write the profile here as JSON");
  CLI11_PARSE(app, argc, argv);
  if (paths.empty())
    paths.push_back(std::string(RISKSTAR_SOURCE_DIR) + "/weights/wind-128.safetensors");
  std::string why;
  if (!riskstar::CudaTransformer::device_available(&why)) {
    std::fprintf(stderr, "profile_fused_phases: %s; run it on a machine with an NVIDIA GPU\n",
                 why.c_str());
    return 1;
  }
  nlohmann::json report = nlohmann::json::array();
  int status = 0;
  try {
    for (const std::string& path : paths) status |= riskstar::profile(path, runs, report);
  } catch (const std::exception& error) {
    std::fprintf(stderr, "profile_fused_phases: %s\n", error.what());
    return 1;
  }
  if (!json_path.empty()) {
    std::ofstream file(json_path);
    file << report.dump(2) << "\n";
    if (!file) {
      std::fprintf(stderr, "profile_fused_phases: could not write %s; check the folder exists\n",
                   json_path.c_str());
      return 1;
    }
  }
  return status;
}
