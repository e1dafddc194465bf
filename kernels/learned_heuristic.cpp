// Picks the inference backend and turns model outputs into the planner's HeuristicTables.
#include "kernels/learned_heuristic.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>
#include <thread>

#include "engine/errors.h"
#include "kernels/transformer_cpu.h"

namespace riskstar {

namespace {

// Queries per backend call in tables(): bounds the staging buffers (T floats in and out each).
constexpr std::size_t kQueriesPerCall = 1024;

class CpuBackend final : public InferenceBackend {
 public:
  CpuBackend(std::shared_ptr<const TransformerWeights> weights, int threads)
      : weights_(std::move(weights)),
        model_(*weights_),
        threads_(threads > 0 ? threads : int(std::max(1u, std::thread::hardware_concurrency()))) {}

  void forward(const float* risk, const int* start, const int* goal, int batch,
               float* out) override {
    model_.forward(risk, start, goal, batch, out, threads_);
  }
  void begin_forward_one(const float* risk, int start, int goal) override {
    pending_risk_.assign(risk, risk + weights_->config.tokens());
    pending_start_ = start;
    pending_goal_ = goal;
  }
  void finish_forward_one(float* out) override {
    model_.forward(pending_risk_.data(), &pending_start_, &pending_goal_, 1, out, threads_);
  }
  const char* device() const override { return "cpu"; }
  std::string description() const override {
    return "cpu (Eigen, " + std::to_string(threads_) + (threads_ == 1 ? " thread)" : " threads)");
  }

 private:
  std::shared_ptr<const TransformerWeights> weights_;  // owned here: model_ refers to it
  CpuTransformer model_;
  int threads_;
  std::vector<float> pending_risk_;  // the query begin_forward_one was given
  int pending_start_ = 0, pending_goal_ = 0;
};

std::string model_name(const TransformerWeights& weights) {
  return weights.source.empty() ? std::string("the model") : weights.source;
}

}  // namespace

std::unique_ptr<InferenceBackend> make_cpu_backend(std::shared_ptr<const TransformerWeights> weights,
                                                   int threads) {
  return std::make_unique<CpuBackend>(std::move(weights), threads);
}

InferencePrecision parse_inference_precision(const std::string& name) {
  if (name == "float32") return InferencePrecision::float32;
  if (name == "bf16") return InferencePrecision::bf16;
  throw InputError("unknown --precision \"" + name + "\": use float32 or bf16 (bf16 on CUDA only)");
}

std::unique_ptr<InferenceBackend> make_inference_backend(
    std::shared_ptr<const TransformerWeights> weights, const std::string& device, int threads,
    InferencePrecision precision) {
  if (device != "cpu" && device != "cuda" && device != "auto")
    throw InputError("unknown inference device \"" + device + "\": use cpu, cuda or auto");
  const bool bf16 = precision == InferencePrecision::bf16;
  if (device == "cpu") {
    if (bf16)
      throw InputError("--precision bf16 runs on the CUDA kernels only; the CPU backend is float32 "
                       "(use --device cuda or auto, or drop --precision)");
    return make_cpu_backend(std::move(weights), threads);
  }
  const char* fallback_note = bf16 ? " (in float32: bf16 is CUDA-only)" : "";
#if defined(RISKSTAR_HAVE_CUDA)
  std::string why;
  if (auto backend = make_cuda_backend(weights, precision, &why)) return backend;
  if (device == "cuda")
    throw InputError("--device cuda: " + why + " (use --device cpu or auto)");
  std::fprintf(stderr, "riskstar: inference on the CPU%s: %s\n", fallback_note, why.c_str());
#else
  if (device == "cuda")
    throw InputError("--device cuda: this riskstar was built without CUDA (reconfigure with "
                     "-DRISKSTAR_CUDA=ON on a machine with nvcc, or use --device cpu)");
  std::fprintf(stderr, "riskstar: inference on the CPU%s: this build has no CUDA\n", fallback_note);
#endif
  return make_cpu_backend(std::move(weights), threads);
}

LearnedHeuristic::LearnedHeuristic(const std::string& weights_path, const std::string& device,
                                   int threads, InferencePrecision precision)
    : LearnedHeuristic(std::make_shared<const TransformerWeights>(load_transformer(weights_path)),
                       device, threads, precision) {}

LearnedHeuristic::LearnedHeuristic(std::shared_ptr<const TransformerWeights> weights,
                                   const std::string& device, int threads, InferencePrecision precision)
    : weights_(std::move(weights)) {
  validate_transformer_weights(*weights_);
  table_offset_ = weights_->config.table_offset;
  table_floor_ = weights_->config.table_floor;
  backend_ = make_inference_backend(weights_, device, threads, precision);
}

HeuristicTable LearnedHeuristic::table_from_outputs(const TransformerConfig& config,
                                                    const float* outputs, float table_offset,
                                                    TableFloor floor, const std::string& what) {
  HeuristicTable table;
  // Training targets hold unreachable_cap for unreachable cells and at most cap - 1 otherwise:
  // the midpoint separates the two (shifted with the values, so the offset never unmarks a cell).
  table.values.resize(static_cast<std::size_t>(config.tokens()));
  for (int cell = 0; cell < config.tokens(); ++cell) {
    const float y = outputs[cell];
    if (!std::isfinite(y)) {
      const std::string value = std::isnan(y) ? "NaN" : y > 0 ? "inf" : "-inf";
      throw InputError("learned heuristic: " + what + " gave " + value + " for cell (" +
                       std::to_string(cell / config.cols) + ", " + std::to_string(cell % config.cols) +
                       "): its forward pass overflowed float32 "
                       "(or bf16 on the GPU) on this input, so no table can come of it; check the "
                       "weights for huge values, or compare with --device cpu --precision float32");
    }
    table.values[std::size_t(cell)] = y - table_offset;
  }
  table.unreachable = config.unreachable_cap - 0.5f - table_offset;
  table.round_up = false;    // round to nearest (DESIGN.md section 5)
  table.consistent = false;  // a network's table is not consistent in general
  table.floor_with_bfs = floor == TableFloor::bfs;
  return table;
}

void check_map_fits_model(const TransformerWeights& weights, const RiskMap& map, const std::string& its_map) {
  const auto& config = weights.config;
  if (map.rows != config.rows || map.cols != config.cols)
    throw InputError("learned heuristic: " + its_map + " is " +
                     std::to_string(map.rows) + " x " + std::to_string(map.cols) + " but " +
                     model_name(weights) + " was trained for " + std::to_string(config.rows) +
                     " x " + std::to_string(config.cols) + " maps: use weights trained on this map size");
}

void LearnedHeuristic::check_query(const RiskMap& map, int start, int goal,
                                   std::optional<std::size_t> index) const {
  const auto& config = weights_->config;
  const int T = config.tokens();
  // A batch names the query; a single query (plan) needs no number.
  const std::string query = index ? "query " + std::to_string(*index) : std::string("the query");
  const std::string its_map = index ? "the map of " + query : std::string("the map");
  check_map_fits_model(*weights_, map, its_map);
  if (int(map.risk.size()) != T)
    throw InputError("learned heuristic: " + its_map + " holds " +
                     std::to_string(map.risk.size()) + " values for " + std::to_string(T) + " cells");
  for (const int cell : {start, goal})
    if (cell < 0 || cell >= T)
      throw InputError("learned heuristic: " + query + " names cell " +
                       std::to_string(cell) + ", outside the " + std::to_string(config.rows) + " x " +
                       std::to_string(config.cols) + " grid");
}

void LearnedHeuristic::begin_table(const RiskMap& map, int start, int goal) {
  if (single_in_flight_) throw std::logic_error("LearnedHeuristic::begin_table: a query is already in flight");
  check_query(map, start, goal, std::nullopt);
  single_risk_.resize(map.risk.size());
  std::transform(map.risk.begin(), map.risk.end(), single_risk_.begin(), [](double r) { return float(r); });
  backend_->begin_forward_one(single_risk_.data(), start, goal);
  single_in_flight_ = true;
}

HeuristicTable LearnedHeuristic::finish_table() {
  if (!single_in_flight_) throw std::logic_error("LearnedHeuristic::finish_table: no query in flight");
  single_in_flight_ = false;
  single_outputs_.resize(static_cast<std::size_t>(weights_->config.tokens()));
  backend_->finish_forward_one(single_outputs_.data());
  return table_from_outputs(weights_->config, single_outputs_.data(), table_offset_, table_floor_,
                            model_name(*weights_));
}

HeuristicTable LearnedHeuristic::table(const RiskMap& map, int start, int goal) {
  const RiskMap* maps[] = {&map};
  return std::move(tables(maps, std::span<const int>(&start, 1), std::span<const int>(&goal, 1))[0]);
}

std::vector<HeuristicTable> LearnedHeuristic::tables(std::span<const RiskMap* const> maps,
                                                     std::span<const int> starts,
                                                     std::span<const int> goals) {
  const auto& config = weights_->config;
  if (maps.size() != starts.size() || maps.size() != goals.size())
    throw InputError("learned heuristic: " + std::to_string(maps.size()) + " maps, " +
                     std::to_string(starts.size()) + " starts and " + std::to_string(goals.size()) +
                     " goals: give one map, start and goal per query");
  const int T = config.tokens();
  for (std::size_t i = 0; i < maps.size(); ++i)
    check_query(*maps[i], starts[i], goals[i],
                maps.size() == 1 ? std::nullopt : std::optional<std::size_t>(i));

  std::vector<HeuristicTable> result;
  result.reserve(maps.size());
  std::vector<float> risk;
  std::vector<float> outputs;
  for (std::size_t first = 0; first < maps.size(); first += kQueriesPerCall) {
    const std::size_t count = std::min(kQueriesPerCall, maps.size() - first);
    risk.resize(count * T);
    outputs.resize(count * T);
    for (std::size_t i = 0; i < count; ++i)
      std::transform(maps[first + i]->risk.begin(), maps[first + i]->risk.end(),
                     risk.begin() + std::ptrdiff_t(i * T), [](double r) { return float(r); });
    backend_->forward(risk.data(), starts.data() + first, goals.data() + first, int(count),
                      outputs.data());
    for (std::size_t i = 0; i < count; ++i) {
      const std::string query = maps.size() == 1 ? std::string() : " on query " + std::to_string(first + i);
      result.push_back(table_from_outputs(config, outputs.data() + i * T, table_offset_, table_floor_,
                                          model_name(*weights_) + query));
    }
  }
  return result;
}

}  // namespace riskstar
