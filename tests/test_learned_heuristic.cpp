// LearnedHeuristic: outputs become HeuristicTables the planner can use (values per flat cell, the
// unreachable threshold, rounding), batches agree with single queries, bad queries and devices are
// rejected with a clear message.
#include <cmath>
#include <limits>
#include <memory>
#include <random>
#include <stdexcept>
#include <utility>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "test_support.h"

#include "engine/cases.h"
#include "engine/dataset.h"
#include "engine/errors.h"
#include "engine/risk_map.h"
#include "engine/search.h"
#include "engine/targets.h"
#include "kernels/learned_heuristic.h"
#include "kernels/transformer_cpu.h"

namespace riskstar {
namespace {

using test_support::error_of;

TransformerConfig config_for(int rows, int cols) {
  TransformerConfig config;
  config.rows = rows;
  config.cols = cols;
  config.d_model = 8;
  config.n_layers = 1;
  config.n_heads = 2;
  config.d_ff = 8;
  config.unreachable_cap = 40.0f;
  return config;
}

std::shared_ptr<const TransformerWeights> random_model(int rows, int cols) {
  return std::make_shared<const TransformerWeights>(random_transformer(config_for(rows, cols), 5));
}

RiskMap map_with(int rows, int cols, double risk) {
  RiskMap map;
  map.rows = rows;
  map.cols = cols;
  map.risk.assign(std::size_t(rows) * cols, risk);
  return map;
}

const std::vector<RiskMap>& wind_maps() {
  static const auto maps = load_maps(std::string(RISKSTAR_SOURCE_DIR) + "/tests/data/seed-maps/wind.npy");
  return maps;
}

TEST(LearnedHeuristic, TableFromOutputsKeepsValuesAndMarksUnreachableAtCapMinusHalf) {
  const auto config = config_for(1, 3);
  const float outputs[] = {2.4f, 39.6f, 12.0f};
  const auto table = LearnedHeuristic::table_from_outputs(config, outputs);
  EXPECT_EQ(table.values, (std::vector<float>{2.4f, 39.6f, 12.0f}));
  EXPECT_FLOAT_EQ(table.unreachable, 39.5f);
  EXPECT_FALSE(table.round_up);    // round to nearest
  EXPECT_FALSE(table.consistent);  // never assumed for a network
  EXPECT_FALSE(table.floor_with_bfs);
  EXPECT_TRUE(LearnedHeuristic::table_from_outputs(config, outputs, 0.0f, TableFloor::bfs).floor_with_bfs);
}

TEST(LearnedHeuristic, TableFloorComesFromTheConfigAndCanBeSet) {
  auto config = config_for(16, 16);
  config.table_floor = TableFloor::bfs;
  const auto weights = std::make_shared<const TransformerWeights>(random_transformer(config, 5));
  LearnedHeuristic heuristic(weights, "cpu", 1);
  EXPECT_EQ(heuristic.table_floor(), TableFloor::bfs);
  const RiskMap& map = wind_maps().at(3);
  EXPECT_TRUE(heuristic.table(map, 17, 200).floor_with_bfs);
  heuristic.set_table_floor(TableFloor::none);
  EXPECT_FALSE(heuristic.table(map, 17, 200).floor_with_bfs);
}

TEST(LearnedHeuristic, TableOffsetShiftsValuesAndTheUnreachableMark) {
  const auto config = config_for(1, 3);
  const float outputs[] = {2.4f, 39.6f, 12.0f};
  const auto table = LearnedHeuristic::table_from_outputs(config, outputs, 0.5f);
  EXPECT_EQ(table.values, (std::vector<float>{2.4f - 0.5f, 39.6f - 0.5f, 12.0f - 0.5f}));
  EXPECT_FLOAT_EQ(table.unreachable, 39.0f);  // cell 1 stays unreachable
  EXPECT_GE(table.values[1], table.unreachable);

  auto offset_config = config_for(16, 16);
  offset_config.table_offset = 0.75f;
  const auto weights = std::make_shared<const TransformerWeights>(random_transformer(offset_config, 5));
  LearnedHeuristic heuristic(weights, "cpu", 1);
  EXPECT_EQ(heuristic.table_offset(), 0.75f);  // from the config
  const RiskMap& map = wind_maps().at(3);
  const auto shifted = heuristic.table(map, 17, 200);
  heuristic.set_table_offset(0.0f);
  const auto plain = heuristic.table(map, 17, 200);
  for (std::size_t v = 0; v < plain.values.size(); ++v) EXPECT_FLOAT_EQ(shifted.values[v], plain.values[v] - 0.75f);
}

TEST(LearnedHeuristic, TableHoldsTheModelOutputsOfTheQuery) {
  const auto weights = random_model(16, 16);
  LearnedHeuristic heuristic(weights, "cpu", 1);
  const RiskMap& map = wind_maps().at(3);
  const auto table = heuristic.table(map, 17, 200);
  std::vector<float> risk(map.risk.begin(), map.risk.end());
  std::vector<float> expected(256);
  const int start = 17;
  const int goal = 200;
  CpuTransformer(*weights).forward(risk.data(), &start, &goal, 1, expected.data());
  EXPECT_EQ(table.values, expected);
  EXPECT_FLOAT_EQ(table.unreachable, 39.5f);
}

TEST(LearnedHeuristic, BatchEqualsSingleQueries) {
  const auto weights = random_model(16, 16);
  LearnedHeuristic heuristic(weights, "cpu", 2);
  const std::vector<const RiskMap*> maps = {&wind_maps()[0], &wind_maps()[1], &wind_maps()[0]};
  const std::vector<int> starts = {0, 100, 255};
  const std::vector<int> goals = {255, 3, 0};
  const auto tables = heuristic.tables(maps, starts, goals);
  ASSERT_EQ(tables.size(), 3u);
  for (int i = 0; i < 3; ++i) {
    // The same bits: the CPU forward's GEMMs have the same shapes in any batch.
    const auto single = heuristic.table(*maps[i], starts[i], goals[i]);
    EXPECT_EQ(tables[i].values, single.values) << "query " << i;
  }
  // Different queries on one map get different tables (start and goal reach the network).
  EXPECT_NE(tables[0].values, tables[2].values);
}

TEST(LearnedHeuristic, BeginAndFinishGiveTheTableOfOneCall) {
  const auto weights = random_model(16, 16);
  LearnedHeuristic heuristic(weights, "cpu", 1);
  heuristic.set_table_floor(TableFloor::bfs);
  const RiskMap& map = wind_maps().at(5);
  for (const auto& [start, goal] : {std::pair{17, 200}, std::pair{255, 0}}) {
    const auto whole = heuristic.table(map, start, goal);
    heuristic.begin_table(map, start, goal);
    const auto halves = heuristic.finish_table();
    EXPECT_EQ(halves.values, whole.values);
    EXPECT_EQ(halves.unreachable, whole.unreachable);
    EXPECT_TRUE(halves.floor_with_bfs);
  }
  // One query in flight at a time, and a bad query is refused before anything starts.
  EXPECT_THROW(heuristic.finish_table(), std::logic_error);
  heuristic.begin_table(map, 1, 2);
  EXPECT_THROW(heuristic.begin_table(map, 1, 2), std::logic_error);
  heuristic.finish_table();
  EXPECT_NE(error_of([&] { heuristic.begin_table(map, 0, 256); }).find("outside the 16 x 16 grid"),
            std::string::npos);
  EXPECT_THROW(heuristic.finish_table(), std::logic_error);
}

TEST(LearnedHeuristic, RejectsAMapOfAnotherSizeAndCellsOffTheGrid) {
  LearnedHeuristic heuristic(random_model(4, 5), "cpu", 1);
  const auto map = map_with(8, 8, 0.0);
  auto message = error_of([&] { heuristic.table(map, 0, 1); });
  EXPECT_NE(message.find("the map is 8 x 8 but the model was trained for 4 x 5 maps"),
            std::string::npos)
      << message;
  const auto small = map_with(4, 5, 0.0);
  message = error_of([&] { heuristic.table(small, 0, 20); });
  EXPECT_NE(message.find("the query names cell 20, outside the 4 x 5 grid"), std::string::npos)
      << message;
  // In a batch of several the message names the query.
  const std::vector<const RiskMap*> pair = {&small, &map};
  const std::vector<int> zeros = {0, 0}, ones = {1, 1};
  message = error_of([&] { heuristic.tables(pair, zeros, ones); });
  EXPECT_NE(message.find("the map of query 1 is 8 x 8"), std::string::npos) << message;
  const std::vector<const RiskMap*> maps = {&small};
  const std::vector<int> two = {0, 1};
  message = error_of([&] { heuristic.tables(maps, two, two); });
  EXPECT_NE(message.find("1 maps, 2 starts and 2 goals"), std::string::npos) << message;
}

TEST(LearnedHeuristic, DeviceChoice) {
  const auto weights = random_model(4, 5);
  EXPECT_STREQ(make_inference_backend(weights, "cpu", 1)->device(), "cpu");
  EXPECT_EQ(make_inference_backend(weights, "cpu", 3)->description(), "cpu (Eigen, 3 threads)");
  EXPECT_NE(error_of([&] { make_inference_backend(weights, "tpu", 1); })
                .find("unknown inference device \"tpu\": use cpu, cuda or auto"),
            std::string::npos);
  // auto runs somewhere: on the GPU when one is usable, else on the CPU.
  const std::string automatic = make_inference_backend(weights, "auto", 1)->device();
  EXPECT_TRUE(automatic == "cpu" || automatic == "cuda") << automatic;
  // bf16 is the CUDA kernels' arithmetic: refused on the CPU, float32 where auto falls back.
  EXPECT_NE(error_of([&] { make_inference_backend(weights, "cpu", 1, InferencePrecision::bf16); })
                .find("--precision bf16 runs on the CUDA kernels only"),
            std::string::npos);
  EXPECT_EQ(parse_inference_precision("float32"), InferencePrecision::float32);
  EXPECT_EQ(parse_inference_precision("bf16"), InferencePrecision::bf16);
  EXPECT_NE(error_of([&] { parse_inference_precision("half"); }).find("use float32 or bf16"), std::string::npos);
#if !defined(RISKSTAR_HAVE_CUDA)
  EXPECT_EQ(automatic, "cpu");
  EXPECT_STREQ(make_inference_backend(weights, "auto", 1, InferencePrecision::bf16)->device(), "cpu");
  EXPECT_NE(error_of([&] { make_inference_backend(weights, "cuda", 1); }).find("built without CUDA"),
            std::string::npos);
#endif
}

// A model whose head ignores its input and outputs fixed values: head.weight 0, head.bias = the
// table we want. Its tables must reach the planner cell by cell.
std::shared_ptr<const TransformerWeights> constant_model(const std::vector<float>& outputs,
                                                         TransformerConfig config = config_for(16, 16)) {
  auto weights = random_transformer(config, 9);
  auto& head = weights.tensors.at("head.weight").values;
  std::fill(head.begin(), head.end(), 0.0f);
  weights.tensors.at("head.bias").values = outputs;
  return std::make_shared<const TransformerWeights>(std::move(weights));
}

TEST(LearnedHeuristic, PlannerFindsTheOptimalPathWithAManhattanTableFromTheModel) {
  const RiskMap& map = wind_maps().at(0);
  int start = -1;
  int goal = -1;
  for (int cell = 0; cell < map.cells() && start < 0; ++cell)
    if (map.passable(cell)) start = cell;
  for (int cell = map.cells() - 1; cell >= 0 && goal < 0; --cell)
    if (map.passable(cell)) goal = cell;
  std::vector<float> manhattan(map.cells());
  for (int cell = 0; cell < map.cells(); ++cell)
    manhattan[cell] = float(std::abs(map.x_of(cell) - map.x_of(goal)) +
                            std::abs(map.y_of(cell) - map.y_of(goal)));
  LearnedHeuristic heuristic(constant_model(manhattan), "cpu", 1);
  const auto table = heuristic.table(map, start, goal);
  for (int cell = 0; cell < map.cells(); ++cell) ASSERT_NEAR(table.values[cell], manhattan[cell], 1e-5);

  SearchOptions options;
  options.min_safety = 0.5;
  options.heuristic = HeuristicKind::manhattan;
  Planner planner;
  const auto exact = planner.plan(map, start, goal, options);
  const auto learned = planner.plan(map, start, goal, options, table);
  ASSERT_EQ(learned.status, exact.status);
  EXPECT_EQ(learned.moves, exact.moves);

  // Every output at the cap: no cell can reach the goal, so there is no path.
  LearnedHeuristic capped(constant_model(std::vector<float>(map.cells(), 40.0f)), "cpu", 1);
  const auto blocked = planner.plan(map, start, goal, options, capped.table(map, start, goal));
  EXPECT_FALSE(blocked.found());
}

// A NaN or infinite output must never reach the search's rounding (NaN to int is undefined): the
// table is refused, naming the model and the cell (x, y).
TEST(LearnedHeuristic, NonFiniteOutputsAreRefusedNotRounded) {
  const auto config = config_for(2, 3);
  for (const float bad : {std::nanf(""), std::numeric_limits<float>::infinity(),
                          -std::numeric_limits<float>::infinity()}) {
    const float outputs[] = {2.4f, 39.6f, 12.0f, 1.0f, bad, 3.0f};
    const auto message = error_of([&] { LearnedHeuristic::table_from_outputs(config, outputs); });
    const std::string text = std::isnan(bad) ? "NaN" : bad > 0 ? "inf" : "-inf";
    EXPECT_NE(message.find("learned heuristic: the model gave " + text + " for cell (1, 1)"), std::string::npos)
        << message;
  }
  // Finite weights whose forward pass overflows float32: (0 * pooled + 3e38) * 4 is inf.
  auto scaled = config_for(16, 16);
  scaled.output_scale = 4.0f;
  LearnedHeuristic overflowing(constant_model(std::vector<float>(256, 3e38f), scaled), "cpu", 1);
  const RiskMap& map = wind_maps().at(0);
  auto message = error_of([&] { overflowing.table(map, 0, 255); });
  EXPECT_NE(message.find("the model gave inf for cell (0, 0): its forward pass overflowed float32"),
            std::string::npos) << message;
  const std::vector<const RiskMap*> maps = {&map, &map};
  const std::vector<int> starts = {0, 1}, goals = {255, 254};
  message = error_of([&] { overflowing.tables(maps, starts, goals); });
  EXPECT_NE(message.find("the model on query 0 gave inf"), std::string::npos) << message;
  overflowing.begin_table(map, 0, 255);
  message = error_of([&] { overflowing.finish_table(); });
  EXPECT_NE(message.find("the model gave inf"), std::string::npos) << message;
}

// Planner::prepare_goal (the goal passes run while the GPU infers) must not change any answer:
// the same paths and expansions with it as without, for pruning and the hop floor on and off,
// and a preparation for another goal or threshold must be ignored, not used.
TEST(LearnedHeuristic, PreparedGoalPassesGiveTheSameSearch) {
  const std::vector<RiskMap>& maps = wind_maps();
  CaseFilter filter;
  filter.min_safety = 0.8;
  std::mt19937 noise_source(7);
  std::normal_distribution<float> noise(0.0f, 0.6f);
  Planner planner;
  int compared = 0;
  for (int m = 0; m < 6; ++m) {
    std::vector<Case> cases = select_cases(maps[m], m, filter);
    sample_cases(cases, 4, 30 + m);
    for (const Case& c : cases) {
      HeuristicTable table = oracle_table(maps[m], c.start, c.goal, filter.min_safety);
      for (float& v : table.values) v += noise(noise_source);  // an inexact, learned-like table
      for (const bool prune : {false, true}) {
        for (const bool floor : {false, true}) {
          table.floor_with_bfs = floor;
          SearchOptions options;
          options.min_safety = filter.min_safety;
          options.prune = prune;
          const SearchResult plain = planner.plan(maps[m], c.start, c.goal, options, table);
          planner.prepare_goal(maps[m], c.goal, options, floor);
          const SearchResult prepared = planner.plan(maps[m], c.start, c.goal, options, table);
          // Prepared for the start cell as goal (another query's passes): ignored.
          planner.prepare_goal(maps[m], c.start, options, floor);
          const SearchResult other_goal = planner.plan(maps[m], c.start, c.goal, options, table);
          // Prepared at another threshold: ignored when pruning.
          SearchOptions looser = options;
          looser.min_safety = 0.3;
          planner.prepare_goal(maps[m], c.goal, looser, floor);
          const SearchResult other_eps = planner.plan(maps[m], c.start, c.goal, options, table);
          for (const SearchResult* r : {&prepared, &other_goal, &other_eps}) {
            ASSERT_EQ(r->status, plain.status);
            EXPECT_EQ(r->path, plain.path);
            EXPECT_EQ(r->expanded, plain.expanded);
            EXPECT_EQ(r->generated, plain.generated);
          }
          ++compared;
        }
      }
    }
  }
  EXPECT_EQ(compared, 6 * 4 * 4);
}

// A shipped oracle-target wind model on 40 seeded qualifying cases of the clean wind test split (CPU,
// float32): its tables must stay close to the oracle it was trained on (its card: MAE about 0.2
// moves over 20,000 validation cases) and, searched with pruning, give optimal paths. Guards the file, the loader,
// the CPU forward pass and the table rule (table_offset, table_floor) together, on real weights.
void expect_shipped_wind_model_close_to_the_oracle(const std::string& name) {
  SCOPED_TRACE(name);
  const std::string weights = std::string(RISKSTAR_SOURCE_DIR) + "/weights/" + name + ".safetensors";
  LearnedHeuristic heuristic(weights, "cpu", 1);
  EXPECT_NEAR(heuristic.table_offset(), 0.4f, 1e-6f);  // chosen on the validation split (its card)
  EXPECT_EQ(heuristic.table_floor(), TableFloor::bfs);
  const MapSet test = load_map_set(std::string(RISKSTAR_SOURCE_DIR) + "/tests/data/seed-maps/wind.npy", "test");
  CaseFilter filter;
  filter.min_safety = 0.8;
  std::vector<Case> cases;
  for (int m = 0; m < 8; ++m) {
    std::vector<Case> of_map = select_cases(test.maps[m], m, filter);
    sample_cases(of_map, 5, 11 + m);
    cases.insert(cases.end(), of_map.begin(), of_map.end());
  }
  ASSERT_EQ(cases.size(), 40u);
  SearchOptions options;
  options.min_safety = filter.min_safety;
  options.prune = true;
  Planner planner;
  double abs_error = 0.0;
  int reachable = 0, optimal = 0;
  for (const Case& c : cases) {
    const RiskMap& map = test.maps[c.map];
    const HeuristicTable oracle = oracle_table(map, c.start, c.goal, filter.min_safety);
    const HeuristicTable learned = heuristic.table(map, c.start, c.goal);
    for (int cell = 0; cell < map.cells(); ++cell) {
      if (!std::isfinite(oracle.values[cell])) continue;
      abs_error += std::abs(learned.values[cell] + heuristic.table_offset() - oracle.values[cell]);
      ++reachable;
    }
    const SearchResult result = planner.plan(map, c.start, c.goal, options, learned);
    ASSERT_TRUE(result.found());
    EXPECT_GE(result.moves, c.optimal_moves);  // never shorter than the exact answer
    optimal += result.moves == c.optimal_moves;
  }
  EXPECT_LT(abs_error / reachable, 0.4) << "mean |learned - oracle| over " << reachable << " reachable cells";
  EXPECT_GE(optimal, 38) << "of 40 learned paths optimal";
}

TEST(LearnedHeuristic, ShippedWindModelIsCloseToTheOracleOnTestCases) {
  expect_shipped_wind_model_close_to_the_oracle("wind-256");  // compact-256 (MAE 0.187 on its card)
}

TEST(LearnedHeuristic, ShippedCompactWindModelIsCloseToTheOracleOnTestCases) {
  expect_shipped_wind_model_close_to_the_oracle("wind-128");  // compact-128, the fused kernel's size (MAE 0.198)
}

}  // namespace
}  // namespace riskstar
