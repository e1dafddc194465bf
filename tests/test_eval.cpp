// Evaluation: a small run of every heuristic on the seed's wind test maps, the report formats,
// the shared seeded sample, and bad inputs (unknown heuristic, missing split file).
#include <gtest/gtest.h>

#include "test_support.h"

#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "engine/errors.h"
#include "engine/evaluate.h"

namespace riskstar {
namespace {

using test_support::run_riskstar;

const std::string kWind = std::string(RISKSTAR_TEST_DATA) + "/seed-maps/wind.npy";

EvalOptions wind_options(std::size_t cases, std::uint64_t seed) {
  EvalOptions options;
  options.filter.min_safety = 0.8;
  options.max_cases = cases;
  options.seed = seed;
  return options;
}

const HeuristicRow& row_of(const EvalReport& report, const std::string& name) {
  for (const HeuristicRow& row : report.rows) {
    if (row.heuristic == name) return row;
  }
  throw std::runtime_error("no row " + name);
}

TEST(Eval, EveryHeuristicOnTheSameCases) {
  const MapSet set = load_map_set(kWind, "test");
  const std::vector<std::string> names = {"zero", "manhattan", "bfs", "bfs+prune", "paper-expert", "oracle",
                                          "oracle+prune"};
  const EvalReport report = evaluate(set, names, wind_options(150, 1));
  ASSERT_EQ(report.rows.size(), names.size());
  EXPECT_EQ(report.cases, 150u);
  EXPECT_GT(report.qualifying_cases, 100000u);
  EXPECT_GE(report.mean_optimal_moves, 17.0);
  for (const HeuristicRow& row : report.rows) {
    EXPECT_EQ(row.cases, 150u);
    EXPECT_FALSE(row.paper_mode);
    EXPECT_EQ(row.no_path, 0u) << row.heuristic;
    EXPECT_GT(row.mean_search_us, 0.0);
    EXPECT_NEAR(row.mean_time_us, row.mean_heuristic_us + row.mean_search_us, 1e-9);
    if (row.heuristic != "paper-expert") {  // every admissible heuristic is exact
      EXPECT_EQ(row.optimal_rate, 1.0) << row.heuristic;
      EXPECT_DOUBLE_EQ(row.mean_moves, report.mean_optimal_moves) << row.heuristic;
    }
  }
  const HeuristicRow& manhattan = row_of(report, "manhattan");
  const HeuristicRow& oracle = row_of(report, "oracle");
  EXPECT_TRUE(std::isnan(manhattan.win_rate_time));
  EXPECT_TRUE(std::isnan(manhattan.win_rate_expanded));
  EXPECT_LT(oracle.mean_expanded, 0.5 * manhattan.mean_expanded);
  EXPECT_GT(oracle.win_rate_expanded, 0.5);
  EXPECT_LT(row_of(report, "zero").win_rate_expanded, 0.5);
  // Tables cost time: the oracle's heuristic time is its two passes, far above Manhattan's.
  EXPECT_GT(oracle.mean_heuristic_us, manhattan.mean_heuristic_us);

  const std::string markdown = format_markdown(report);
  EXPECT_NE(markdown.find("| heuristic | cases | mean expanded"), std::string::npos);
  EXPECT_NE(markdown.find("| oracle | 150 |"), std::string::npos) << markdown;
  const nlohmann::json json = nlohmann::json::parse(format_json(report));
  ASSERT_EQ(json.size(), names.size());
  for (const char* key : {"heuristic", "paper_mode", "cases", "mean_expanded", "mean_heuristic_us",
                          "mean_search_us", "mean_moves", "optimal_rate", "win_rate_time",
                          "win_rate_expanded"}) {
    EXPECT_TRUE(json[0].contains(key)) << key;
  }
  EXPECT_TRUE(json[1]["win_rate_time"].is_null());  // manhattan against itself
  EXPECT_EQ(json[5]["heuristic"], "oracle");

  // The CSV: the same rows and numbers as the JSON, one line each after the header.
  std::istringstream csv(format_csv(report));
  std::string line;
  std::getline(csv, line);
  EXPECT_EQ(line.rfind("heuristic,paper_mode,cases,mean_expanded,", 0), 0u) << line;
  const auto columns = std::count(line.begin(), line.end(), ',');
  std::vector<std::string> lines;
  while (std::getline(csv, line)) lines.push_back(line);
  ASSERT_EQ(lines.size(), names.size());
  for (std::size_t i = 0; i < lines.size(); ++i) {
    EXPECT_EQ(std::count(lines[i].begin(), lines[i].end(), ','), columns) << lines[i];
    EXPECT_EQ(lines[i].rfind(json[i]["heuristic"].get<std::string>() + ",false," +
                                 std::to_string(json[i]["cases"].get<std::size_t>()) + ",", 0),
              0u) << lines[i];
  }
  // win_rate_time and win_rate_expanded (columns 10 and 11): empty for manhattan, whose rates
  // are NaN, and numbers for the oracle.
  auto field = [](const std::string& row, int index) {
    std::istringstream fields(row);
    std::string value;
    for (int i = 0; i <= index; ++i) std::getline(fields, value, ',');
    return value;
  };
  EXPECT_EQ(field(lines[1], 10), "") << lines[1];
  EXPECT_EQ(field(lines[1], 11), "") << lines[1];
  EXPECT_NE(field(lines[5], 10), "") << lines[5];
  EXPECT_DOUBLE_EQ(std::stod(field(lines[5], 11)), json[5]["win_rate_expanded"].get<double>());
}

TEST(Eval, SampleIsSharedAndSeeded) {
  const MapSet set = load_map_set(kWind, "test");
  const EvalReport a = evaluate(set, {"bfs"}, wind_options(60, 9));
  const EvalReport b = evaluate(set, {"oracle"}, wind_options(60, 9));
  const EvalReport c = evaluate(set, {"bfs"}, wind_options(60, 10));
  EXPECT_DOUBLE_EQ(a.mean_optimal_moves, b.mean_optimal_moves);
  EXPECT_DOUBLE_EQ(a.rows[0].mean_moves, b.rows[0].mean_moves);
  EXPECT_NE(a.mean_optimal_moves, c.mean_optimal_moves);
  // manhattan runs as the baseline without a row of its own.
  ASSERT_EQ(a.rows.size(), 1u);
  EXPECT_FALSE(std::isnan(a.rows[0].win_rate_time));
}

TEST(Eval, PaperModeReportsTheSeedsLength) {
  const MapSet set = load_map_set(kWind, "test");
  const EvalReport report = evaluate(set, {"manhattan"}, [] {
    EvalOptions options = wind_options(40, 2);
    options.paper_mode = true;
    return options;
  }());
  const HeuristicRow& row = report.rows[0];
  EXPECT_TRUE(row.paper_mode);
  EXPECT_DOUBLE_EQ(row.mean_seed_length, row.mean_moves - 1.0);
  EXPECT_LE(row.constraint_breaks, row.cases);
  const std::string markdown = format_markdown(report);
  EXPECT_NE(markdown.find("seed length"), std::string::npos);
  EXPECT_NE(markdown.find("manhattan (paper mode)"), std::string::npos);
  EXPECT_TRUE(nlohmann::json::parse(format_json(report))[0].contains("constraint_breaks"));
}

TEST(Eval, ExtraResolverPlugsInABatchedTableProvider) {
  // The hook `learned` uses: a name resolved outside the built-ins, tables made in batches.
  const MapSet set = load_map_set(kWind, "test");
  int batches = 0;
  const HeuristicResolver extra = [&batches](const std::string& name, HeuristicSpec& spec) {
    if (name != "batched-oracle") return false;
    spec.kind = HeuristicKind::table;
    spec.batch_size = 7;
    spec.make_provider = [&batches]() -> TableProvider {
      return [&batches](std::span<const BatchQuery> batch, std::vector<HeuristicTable>& tables) {
        ++batches;
        tables.clear();
        for (const BatchQuery& q : batch) {
          tables.push_back(oracle_table(*q.map, q.start, q.goal, q.options.min_safety));
        }
      };
    };
    return true;
  };
  const EvalReport report = evaluate(set, {"oracle", "batched-oracle"}, wind_options(50, 4), extra);
  ASSERT_EQ(report.rows.size(), 2u);
  EXPECT_EQ(report.rows[1].heuristic, "batched-oracle");
  EXPECT_DOUBLE_EQ(report.rows[1].mean_expanded, report.rows[0].mean_expanded);
  EXPECT_EQ(report.rows[1].optimal_rate, 1.0);
  EXPECT_EQ(batches, 8);  // 50 cases in batches of 7
  EXPECT_THROW(evaluate(set, {"learned"}, wind_options(5, 4), extra), InputError);
}

TEST(Eval, BadInputs) {
  EvalOptions options = wind_options(10, 0);
  EXPECT_THROW(resolve_heuristic("astar", options), InputError);
  EXPECT_THROW(parse_heuristic_list("bfs,,bfs"), InputError);
  EXPECT_THROW(parse_heuristic_list(" , "), InputError);
  // An empty list names every heuristic eval takes, the learned ones too.
  EXPECT_NE(test_support::error_of([] { parse_heuristic_list(" "); }).find("learned, learned+prune (with --weights)"),
            std::string::npos);
  // A stray comma, inside or at either end, names the empty entry instead of skipping it.
  for (const char* list : {",bfs", "bfs,", "zero,,bfs"}) {
    try {
      parse_heuristic_list(list);
      ADD_FAILURE() << list << " was accepted";
    } catch (const InputError& error) {
      EXPECT_NE(std::string(error.what()).find("is empty; separate the names with single commas"),
                std::string::npos)
          << error.what();
    }
  }
  EXPECT_EQ(parse_heuristic_list("zero, bfs+prune"), (std::vector<std::string>{"zero", "bfs+prune"}));
  // A map file without its <stem>-split.txt cannot be split.
  const auto dir = std::filesystem::temp_directory_path() / ("riskstar_eval_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const std::string copy = (dir / "lonely.npy").string();
  std::filesystem::copy_file(kWind, copy, std::filesystem::copy_options::overwrite_existing);
  EXPECT_THROW(load_map_set(copy, "test"), InputError);
  EXPECT_EQ(load_map_set(copy, "").maps.size(), 1080u);
  std::filesystem::remove_all(dir);
}

TEST(EvalCommand, TableAndJson) {
  const auto json_path = std::filesystem::temp_directory_path() / ("riskstar_eval_" + std::to_string(::getpid()) + ".json");
  const auto [status, output] = run_riskstar("eval --maps " + kWind + " --split test --min-safety 0.8 "
                                             "--cases 30 --heuristics manhattan,oracle --quiet --json " +
                                             json_path.string());
  ASSERT_EQ(status, 0) << output;
  EXPECT_NE(output.find("| manhattan | 30 |"), std::string::npos) << output;
  EXPECT_NE(output.find("| oracle | 30 |"), std::string::npos) << output;
  std::ifstream in(json_path);
  const nlohmann::json json = nlohmann::json::parse(in);
  EXPECT_EQ(json.size(), 2u);
  std::filesystem::remove(json_path);
}

TEST(EvalCommand, BadInputsExitTwo) {
  const auto [status, output] = run_riskstar("eval --maps " + kWind + " --split test --min-safety 0.8 "
                                             "--heuristics manhattan,astar");
  EXPECT_EQ(status, 2);
  EXPECT_NE(output.find("unknown heuristic 'astar'"), std::string::npos) << output;
  const auto dir = std::filesystem::temp_directory_path() / ("riskstar_evalcmd_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  std::ofstream(dir / "maps.txt") << "0 0\n0 0\n";
  const auto no_split = run_riskstar("eval --maps " + (dir / "maps.txt").string() +
                                     " --split test --min-safety 0.8 --heuristics manhattan");
  EXPECT_EQ(no_split.status, 2);
  EXPECT_NE(no_split.output.find("split file"), std::string::npos) << no_split.output;
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace riskstar
