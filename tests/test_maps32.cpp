// 32 x 32 maps (T = 1,024 tokens, issue 6): the learned heuristic's tables, the pruned search on
// them and `riskstar eval --heuristics learned+prune` beyond the 16 x 16 grid the shipped models use.
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "test_support.h"

#include "engine/cases.h"
#include "engine/dataset.h"
#include "engine/risk_map.h"
#include "engine/search.h"
#include "engine/targets.h"
#include "kernels/learned_heuristic.h"
#include "kernels/transformer_config.h"
#include "kernels/transformer_cpu.h"

namespace riskstar {
namespace {

const std::string kWind32 = std::string(RISKSTAR_SOURCE_DIR) + "/data/maps32/wind32.npy";
constexpr double kWindEps = 0.8;

// Small enough that the CPU forward at T = 1,024 takes milliseconds; the cap is `riskstar dataset`'s
// default for 32 x 32, 2 * (rows + cols).
TransformerConfig config_32() {
  TransformerConfig config;
  config.rows = 32;
  config.cols = 32;
  config.d_model = 8;
  config.n_layers = 1;
  config.n_heads = 2;
  config.d_ff = 8;
  config.output_scale = 1.0f;
  config.output_offset = 20.0f;  // outputs near 20 moves: far from the unreachable mark
  config.unreachable_cap = 128.0f;
  return config;
}

const MapSet& wind32_test() {
  static const MapSet set = load_map_set(kWind32, "test");
  return set;
}

// Seeded qualifying cases of the first maps of the test split (the seed's filter).
std::vector<Case> test_cases(int maps, std::size_t per_map) {
  CaseFilter filter;
  filter.min_safety = kWindEps;
  std::vector<Case> cases;
  for (int m = 0; m < maps; ++m) {
    std::vector<Case> of_map = select_cases(wind32_test().maps.at(m), m, filter);
    sample_cases(of_map, per_map, 7 + m);
    cases.insert(cases.end(), of_map.begin(), of_map.end());
  }
  return cases;
}

TEST(Maps32, LearnedTablesHoldTheForwardPassOutputsAndBatchesEqualSingles) {
  const auto weights = std::make_shared<const TransformerWeights>(random_transformer(config_32(), 3));
  LearnedHeuristic heuristic(weights, "cpu", 3);  // a team of 3 threads on 16 units a query
  const std::vector<Case> cases = test_cases(2, 2);
  ASSERT_EQ(cases.size(), 4u);
  std::vector<const RiskMap*> maps;
  std::vector<int> starts, goals;
  for (const Case& c : cases) {
    maps.push_back(&wind32_test().maps[c.map]);
    starts.push_back(c.start);
    goals.push_back(c.goal);
  }
  const auto tables = heuristic.tables(maps, starts, goals);
  ASSERT_EQ(tables.size(), cases.size());
  for (std::size_t i = 0; i < cases.size(); ++i) {
    std::vector<float> risk(maps[i]->risk.begin(), maps[i]->risk.end());
    std::vector<float> expected(1024);
    CpuTransformer(*weights).forward(risk.data(), &starts[i], &goals[i], 1, expected.data());
    const auto single = heuristic.table(*maps[i], starts[i], goals[i]);
    ASSERT_EQ(single.values.size(), 1024u);
    EXPECT_EQ(single.values, expected) << "case " << i;
    EXPECT_FLOAT_EQ(single.unreachable, 127.5f);
    EXPECT_EQ(tables[i].values, expected) << "case " << i << " in a batch of " << cases.size();
  }
}

// A model whose head is zero and whose head bias is a case's oracle table (+inf as the cap) outputs
// that table for every input: the pruned search on it must find the exact optimum, and the cells it
// marks unreachable must be the oracle's +inf cells. Guards the output -> table -> search chain at
// T = 1,024 (the 16 x 16 version is in test_learned_heuristic.cpp).
TEST(Maps32, AModelHoldingTheOracleTableGivesOptimalPrunedPaths) {
  const std::vector<Case> cases = test_cases(3, 2);
  ASSERT_EQ(cases.size(), 6u);
  SearchOptions options;
  options.min_safety = kWindEps;
  options.prune = true;
  Planner planner;
  for (const Case& c : cases) {
    const RiskMap& map = wind32_test().maps[c.map];
    const HeuristicTable oracle = oracle_table(map, c.start, c.goal, kWindEps);
    TransformerConfig config = config_32();
    config.output_offset = 0.0f;
    TransformerWeights weights = random_transformer(config, 11);
    auto& head = weights.tensors.at("head.weight").values;
    std::fill(head.begin(), head.end(), 0.0f);
    auto& bias = weights.tensors.at("head.bias").values;
    for (int v = 0; v < map.cells(); ++v)
      bias[v] = std::isfinite(oracle.values[v]) ? static_cast<float>(oracle.values[v])
                                                : config.unreachable_cap;
    LearnedHeuristic heuristic(std::make_shared<const TransformerWeights>(std::move(weights)), "cpu", 1);
    const HeuristicTable learned = heuristic.table(map, c.start, c.goal);
    for (int v = 0; v < map.cells(); ++v) {
      ASSERT_EQ(learned.values[v] >= learned.unreachable, !std::isfinite(oracle.values[v])) << "cell " << v;
    }
    const SearchResult result = planner.plan(map, c.start, c.goal, options, learned);
    ASSERT_TRUE(result.found());
    EXPECT_EQ(result.moves, c.optimal_moves);
  }
}

TEST(Maps32, EvalRunsLearnedPlusPruneWith32x32Weights) {
  const auto dir = std::filesystem::temp_directory_path() / ("riskstar_maps32_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const std::string weights = (dir / "random32.safetensors").string();
  save_transformer(weights, random_transformer(config_32(), 5));
  const std::string json = (dir / "eval.json").string();
  const auto run = test_support::run_riskstar(
      "eval --maps " + kWind32 + " --split test --min-safety 0.8 --cases 6 --seed 1 --heuristics "
      "bfs+prune,learned+prune --weights " + weights + " --device cpu --threads 2 --quiet --json " + json);
  ASSERT_EQ(run.status, 0) << run.output;
  const auto rows = nlohmann::json::parse(std::ifstream(json));
  ASSERT_EQ(rows.size(), 2u);
  EXPECT_EQ(rows[0]["heuristic"], "bfs+prune");
  EXPECT_EQ(rows[1]["heuristic"], "learned+prune");
  for (const auto& row : rows) {
    EXPECT_EQ(row["cases"], 6);
    EXPECT_EQ(row["no_path"], 0);  // pruning keeps the search complete whatever the table says
  }
  EXPECT_DOUBLE_EQ(rows[0]["optimal_rate"].get<double>(), 1.0);
  EXPECT_GE(rows[1]["mean_moves"].get<double>(), rows[0]["mean_moves"].get<double>());

  // A 16 x 16 model on these maps: one line naming both sizes, exit status 2.
  const auto wrong = test_support::run_riskstar(
      "eval --maps " + kWind32 + " --split test --min-safety 0.8 --cases 2 --heuristics learned+prune "
      "--weights " + std::string(RISKSTAR_SOURCE_DIR) + "/weights/wind-256.safetensors --device cpu --quiet");
  EXPECT_EQ(wrong.status, 2) << wrong.output;
  EXPECT_NE(wrong.output.find("is 32 x 32 but"), std::string::npos) << wrong.output;
  EXPECT_NE(wrong.output.find("16 x 16 maps"), std::string::npos) << wrong.output;
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace riskstar
