// CPU inference throughput of the transformer heuristic (Eigen forward): queries per second for the
// paper's size and the compact configs, on one thread and on every hardware thread, with random
// weights (speed does not depend on the values) and the seed wind maps as inputs.
//
//   build/bench/bench_inference_cpu --benchmark_repetitions=3 --benchmark_report_aggregates_only=true
//
// items_per_second is queries per wall-clock second. On a shared machine, divide the batch by the
// CPU column instead (process CPU time, all threads): queries per CPU-second.
#include <algorithm>
#include <map>
#include <memory>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <benchmark/benchmark.h>

#include "engine/risk_map.h"
#include "kernels/learned_heuristic.h"
#include "kernels/transformer_config.h"
#include "kernels/transformer_cpu.h"

namespace riskstar {
namespace {

const char* const kPresets[] = {"compact-128", "compact-256", "paper"};

// One random model per preset, built on first use (the paper's takes a few seconds and 444 MB).
const TransformerWeights& model_for(const std::string& preset) {
  static std::map<std::string, std::unique_ptr<TransformerWeights>> cache;
  auto& slot = cache[preset];
  if (!slot) slot = std::make_unique<TransformerWeights>(random_transformer(transformer_preset(preset), 1));
  return *slot;
}

// `batch` queries on the seed wind maps (16 x 16), cycling through the maps.
struct Queries {
  std::vector<float> risk;
  std::vector<int> start;
  std::vector<int> goal;
};

Queries make_queries(const TransformerConfig& config, int batch) {
  static const std::vector<RiskMap> maps =
      load_maps(std::string(RISKSTAR_SOURCE_DIR) + "/tests/data/seed-maps/wind.npy");
  const int T = config.tokens();
  std::mt19937 generator(3);
  std::uniform_int_distribution<int> cell(0, T - 1);
  Queries queries;
  for (int b = 0; b < batch; ++b) {
    const RiskMap& map = maps[std::size_t(b) % maps.size()];
    for (const double r : map.risk) queries.risk.push_back(float(r));
    queries.start.push_back(cell(generator));
    queries.goal.push_back(cell(generator));
  }
  return queries;
}

int all_threads() { return int(std::max(1u, std::thread::hardware_concurrency())); }

// Args: preset index, threads (0: all). A batch of 8 queries per thread for the compact models
// (enough that every thread runs full micro-batches) and 2 per thread for the paper's.
void BM_cpu_forward(benchmark::State& state) {
  const std::string preset = kPresets[state.range(0)];
  const int threads = state.range(1) == 0 ? all_threads() : int(state.range(1));
  const auto& weights = model_for(preset);
  const int batch = threads * (preset == "paper" ? 2 : 8);
  const auto queries = make_queries(weights.config, batch);
  std::vector<float> out(std::size_t(batch) * weights.config.tokens());
  const CpuTransformer model(weights);
  for (auto _ : state) {
    model.forward(queries.risk.data(), queries.start.data(), queries.goal.data(), batch, out.data(),
                  threads);
    benchmark::DoNotOptimize(out.data());
    benchmark::ClobberMemory();
  }
  state.SetItemsProcessed(state.iterations() * batch);  // items/s = queries/s
  state.counters["queries_per_s"] =
      benchmark::Counter(double(state.iterations()) * batch, benchmark::Counter::kIsRate);
  state.SetLabel(preset + ", " + std::to_string(threads) + " thread(s), batch " +
                 std::to_string(batch) + ", " +
                 std::to_string(parameter_count(weights.config) / 1000) + "k params");
}
BENCHMARK(BM_cpu_forward)
    ->ArgNames({"preset", "threads"})
    ->ArgsProduct({{0, 1, 2}, {1, 0}})
    ->Unit(benchmark::kMillisecond)
    ->MeasureProcessCPUTime()  // the CPU column sums every worker thread
    ->UseRealTime();

// What one planner query pays: one (map, start, goal) through LearnedHeuristic::table, the
// HeuristicTable conversion included. Args: preset index, threads (0: all), which share the
// query's units (64 or 128 token rows).
void BM_learned_table_single_query(benchmark::State& state) {
  const std::string preset = kPresets[state.range(0)];
  const int threads = state.range(1) == 0 ? all_threads() : int(state.range(1));
  const auto& weights = model_for(preset);
  // The heuristic shares the cached weights without owning them.
  LearnedHeuristic heuristic(std::shared_ptr<const TransformerWeights>(&weights, [](auto*) {}), "cpu",
                             threads);
  const RiskMap map = load_map(std::string(RISKSTAR_SOURCE_DIR) + "/tests/data/seed-maps/wind.npy", 0);
  int query = 0;
  for (auto _ : state) {
    auto table = heuristic.table(map, query % map.cells(), (7 * query + 3) % map.cells());
    benchmark::DoNotOptimize(table.values.data());
    ++query;
  }
  state.SetItemsProcessed(state.iterations());
  state.SetLabel(preset + ", " + std::to_string(threads) + " thread(s)");
}
BENCHMARK(BM_learned_table_single_query)
    ->ArgNames({"preset", "threads"})
    ->ArgsProduct({{0, 1, 2}, {1, 0}})
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

}  // namespace
}  // namespace riskstar

BENCHMARK_MAIN();
