// `riskstar plan`: one query on one map, printed for people or as JSON, optionally drawn as SVG.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <iostream>
#include <memory>

#include <nlohmann/json.hpp>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/heuristics.h"
#include "engine/svg.h"
#include "kernels/learned_heuristic.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct PlanArgs {
  std::string map_path;
  int index = 0;
  std::string start;
  std::string goal;
  SearchFlags flags;
  bool json = false;
  std::string svg_path;
  int repeat = 1;
  int threads = 0;
};

// Whether buildings leave any route at all between start and goal, whatever its safety: a "no
// path" answer says which of the two it is, since the fixes differ (another threshold or another
// cell).
bool route_exists(const RiskMap& map, int start, int goal) {
  GridNeighbours neighbours;
  neighbours.reset(map.rows, map.cols);
  HeuristicWorkspace workspace;
  std::vector<int> hops;
  bfs_distance_to_goal(map, goal, neighbours, workspace, hops);
  return hops[start] < kUnreachable;
}

void run_plan(const PlanArgs& args) {
  if (!args.svg_path.empty()) check_output_file(args.svg_path);
  check_not_same_file(args.svg_path, args.map_path, "the input");
  check_not_same_file(args.svg_path, args.flags.weights, "the --weights model");
  const RiskMap map = load_map(args.map_path, args.index);
  const int start = parse_cell(args.start, map, "start", args.map_path);
  const int goal = parse_cell(args.goal, map, "goal", args.map_path);
  SearchOptions options = search_options(args.flags);
  options.record_expansions = !args.svg_path.empty();
  validate_query(map, start, goal, options, args.map_path);
  if (args.repeat < 1) throw InputError("--repeat " + std::to_string(args.repeat) + " must be at least 1");
  Planner planner;
  SearchResult result;
  std::unique_ptr<LearnedHeuristic> model;
  if (uses_learned(args.flags)) {
    model = std::make_unique<LearnedHeuristic>(args.flags.weights, args.flags.device, args.threads,
                                               parse_inference_precision(args.flags.precision));
    args.flags.learned_table.apply_to(*model);
  }
  // One query from map to path, end to end (inference included); repeated for a latency median.
  std::vector<double> latencies;
  bool proven_as_found = false;
  for (int round = 0; round < args.repeat; ++round) {
    const auto began = std::chrono::steady_clock::now();
    if (model) {
      // The goal's pruning pass and hop floor run on the CPU while the GPU infers the table.
      const auto inference_began = std::chrono::steady_clock::now();
      model->begin_table(map, start, goal);
      planner.prepare_goal(map, goal, options, model->table_floor() == TableFloor::bfs);
      const HeuristicTable table = model->finish_table();
      const double inference_us =
          std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - inference_began).count();
      result = planner.plan(map, start, goal, options, table);
      result.heuristic_us += inference_us;  // the goal passes ran inside it
      if (args.flags.prove) {
        ProvenResult proven = prove_optimal(planner, map, start, goal, options, result);
        proven_as_found = proven.candidate_optimal;
        result = std::move(proven.result);
      }
    } else {
      result = planner.plan(map, start, goal, options);
    }
    latencies.push_back(std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - began).count());
  }
  std::sort(latencies.begin(), latencies.end());
  const double latency_us = latencies[latencies.size() / 2];
  // A learned table is not admissible in general: say whether its path is the shortest.
  int exact_moves = -1;
  if (model) {
    SearchOptions exact = options;
    exact.heuristic = HeuristicKind::bfs;
    exact.prune = true;
    exact.record_expansions = false;
    const SearchResult reference = planner.plan(map, start, goal, exact);
    exact_moves = reference.found() ? reference.moves : -1;
  }
  if (!args.svg_path.empty()) write_svg(args.svg_path, map, start, goal, result);
  const bool cut_off = result.status == SearchStatus::no_path && !route_exists(map, start, goal);

  if (args.json) {
    nlohmann::json path = nlohmann::json::array();
    for (int cell : result.path) path.push_back({map.x_of(cell), map.y_of(cell)});
    nlohmann::json out = {
        {"found", result.found()},      {"status", status_name(result.status)},
        {"moves", result.found() ? nlohmann::json(result.moves) : nlohmann::json(nullptr)},
        {"safety", result.found() ? nlohmann::json(result.safety) : nlohmann::json(nullptr)},
        {"path", path},                 {"expanded", result.expanded},
        {"generated", result.generated}, {"heuristic_us", result.heuristic_us},
        {"search_us", result.search_us}, {"latency_us", latency_us}};
    if (result.status == SearchStatus::no_path) out["route_exists"] = !cut_off;
    if (model) {
      out["exact_moves"] = exact_moves >= 0 ? nlohmann::json(exact_moves) : nlohmann::json(nullptr);
      out["optimal"] = result.found() ? result.moves == exact_moves : exact_moves < 0;
      out["device"] = model->backend().device();
      if (args.flags.prove) out["proven_as_found"] = proven_as_found;
    }
    std::cout << out.dump() << '\n';
    return;
  }
  if (result.status == SearchStatus::found) {
    std::printf("path found: %d moves, safety %.6f (min %.6g)\n", result.moves, result.safety, options.min_safety);
    std::printf("path:");
    for (int cell : result.path) std::printf(" (%d,%d)", map.x_of(cell), map.y_of(cell));
    std::printf("\n");
  } else if (result.status == SearchStatus::no_path && model && exact_moves >= 0) {
    // The table marked a cell unreachable that is not: the line below gives the exact answer.
    std::printf("no path found by the learned search\n");
  } else if (cut_off) {
    std::printf("no path: buildings cut (%d,%d) off from (%d,%d), so no route joins them at any safety\n",
                map.x_of(start), map.y_of(start), map.x_of(goal), map.y_of(goal));
  } else if (result.status == SearchStatus::no_path) {
    std::printf("no feasible path: every route from (%d,%d) to (%d,%d) has safety below %.6g\n", map.x_of(start),
                map.y_of(start), map.x_of(goal), map.y_of(goal), options.min_safety);
  } else {
    std::printf("label budget exceeded after %lld labels: no answer (raise --label-budget)\n",
                static_cast<long long>(result.generated));
  }
  std::printf("expanded %lld, generated %lld, heuristic %.2f us, search %.2f us\n",
              static_cast<long long>(result.expanded), static_cast<long long>(result.generated),
              result.heuristic_us, result.search_us);
  if (args.repeat > 1) std::printf("end to end: median %.2f us over %d runs\n", latency_us, args.repeat);
  if (model) {
    std::printf("learned heuristic on %s: ", model->backend().description().c_str());
    if (result.found() && result.moves == exact_moves) std::printf("path is optimal (%d moves)\n", exact_moves);
    else if (result.found()) std::printf("path is LONGER than the optimal %d moves\n", exact_moves);
    else if (exact_moves >= 0) std::printf("missed a feasible path of %d moves (--prove finds it)\n", exact_moves);
    else std::printf("no path, confirmed by the exact search\n");
  }
  if (!args.svg_path.empty()) std::printf("wrote %s\n", args.svg_path.c_str());
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<PlanArgs>();
  CLI::App* command = root.add_subcommand("plan", "Plan one path on one map");
  command->add_option("--map", args->map_path, "risk map: .npy (m, n) or (k, m, n), or a text grid")->required();
  command->add_option("--index", args->index, "which map of a stack")->capture_default_str();
  command->add_option("--start", args->start, "start cell X,Y")->required();
  command->add_option("--goal", args->goal, "goal cell X,Y")->required();
  add_search_flags(command, args->flags, /*per_query_safety=*/false);
  command->add_flag("--json", args->json, "print one JSON object");
  command->add_option("--svg", args->svg_path, "draw the map, path and expansions to this SVG file");
  command->add_option("--repeat", args->repeat, "run the query N times and report the median end-to-end latency")
      ->capture_default_str();
  add_threads_option(command, args->threads,
                     "CPU inference threads, which share the one query (0: all cores; the table's "
                     "values do not depend on it)");
  command->callback([args] { run_plan(*args); });
});

}  // namespace
}  // namespace riskstar
