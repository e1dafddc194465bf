// `riskstar infer` (hidden from --help; docs/inference.md): raw model outputs for a batch of cases,
// the C++ half of the Python round-trip test (train, export, infer here, compare with PyTorch).
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/npy.h"
#include "engine/risk_map.h"
#include "kernels/learned_heuristic.h"
#include "kernels/transformer_config.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct InferArgs {
  std::string weights;
  std::string maps;
  std::string cases;
  std::string out;
  std::string device = "cpu";
  std::string precision = "float32";
  int threads = 0;
};

// Queries per backend call: bounds the staging buffers, not the answer.
constexpr std::size_t kChunk = 4096;

void run_infer(const InferArgs& args) {
  check_output_file(args.out);
  for (const std::string* input : {&args.weights, &args.maps, &args.cases})
    check_not_same_file(args.out, *input, "the input");
  auto weights = std::make_shared<const TransformerWeights>(load_transformer(args.weights));
  const auto& config = weights->config;
  const std::vector<RiskMap> maps = load_maps(args.maps);
  for (std::size_t k = 0; k < maps.size(); ++k)
    if (maps[k].rows != config.rows || maps[k].cols != config.cols)
      throw InputError(args.maps + ": map " + std::to_string(k) + " is " +
                       std::to_string(maps[k].rows) + " x " + std::to_string(maps[k].cols) +
                       " but " + args.weights + " was trained for " + std::to_string(config.rows) +
                       " x " + std::to_string(config.cols) + " maps");
  const NpyArray cases = read_npy(args.cases);
  if (cases.shape.size() != 2 || cases.shape[1] != 3)
    throw InputError(args.cases + ": shape " + shape_string(cases.shape) +
                     ", expected (N, 3) rows of map index, start cell, goal cell");
  const std::size_t count = cases.shape[0];
  const int T = config.tokens();
  std::vector<int> map_of(count), start(count), goal(count);
  for (std::size_t i = 0; i < count; ++i) {
    const double* row = &cases.values[3 * i];
    for (int j = 0; j < 3; ++j)
      if (row[j] != std::floor(row[j]))
        throw InputError(args.cases + ": value " + exact_number(row[j]) + " at (" +
                         std::to_string(i) + ", " + std::to_string(j) + ") is not an integer");
    if (row[0] < 0 || row[0] >= double(maps.size()))
      throw InputError(args.cases + ": map index " + exact_number(row[0]) +
                       " at row " + std::to_string(i) + " is outside [0, " +
                       std::to_string(maps.size()) + ") of " + args.maps);
    for (int j = 1; j < 3; ++j)
      if (row[j] < 0 || row[j] >= T)
        throw InputError(args.cases + ": " + (j == 1 ? "start" : "goal") + " cell " +
                         exact_number(row[j]) + " at row " + std::to_string(i) +
                         " is outside [0, " + std::to_string(T) + ") of a " +
                         std::to_string(config.rows) + " x " + std::to_string(config.cols) + " map");
    map_of[i] = int(row[0]);
    start[i] = int(row[1]);
    goal[i] = int(row[2]);
  }

  auto backend = make_inference_backend(weights, args.device, args.threads,
                                        parse_inference_precision(args.precision));
  std::vector<float> outputs(count * T);
  std::vector<float> risk;
  for (std::size_t first = 0; first < count; first += kChunk) {
    const std::size_t n = std::min(kChunk, count - first);
    risk.resize(n * T);
    for (std::size_t i = 0; i < n; ++i)
      for (int t = 0; t < T; ++t) risk[i * T + t] = float(maps[map_of[first + i]].risk[t]);
    backend->forward(risk.data(), start.data() + first, goal.data() + first, int(n),
                     outputs.data() + first * T);
  }
  write_npy(args.out, {count, std::size_t(T)}, outputs.data());
  std::fprintf(stderr, "riskstar infer: %zu cases through %s on %s -> %s\n", count,
               args.weights.c_str(), backend->description().c_str(), args.out.c_str());
}

const bool registered = register_command([](CLI::App& root) {
  auto* command = root.add_subcommand(
      "infer", "Raw model outputs (N, T) for cases (N, 3) of map, start, goal (for tests)");
  command->group("");  // hidden from `riskstar --help`: a test tool, documented in docs/inference.md
  auto args = std::make_shared<InferArgs>();
  command->add_option("--weights", args->weights, "model file (.safetensors)")->required();
  command->add_option("--maps", args->maps, "maps.npy, (k, m, n) risk maps")->required();
  command->add_option("--cases", args->cases, "cases.npy, (N, 3) int32: map index, start, goal")
      ->required();
  command->add_option("--out", args->out, "out.npy to write, (N, m*n) float32")->required();
  command->add_option("--device", args->device, "cpu, cuda or auto")->capture_default_str();
  command->add_option("--precision", args->precision, "float32, or bf16 on CUDA")->capture_default_str();
  add_threads_option(command, args->threads, "CPU threads (0: all)");
  command->callback([args] { run_infer(*args); });
});

}  // namespace
}  // namespace riskstar
