// `riskstar eval`: every listed heuristic on one seeded sample of the seed's cases, as the
// paper's table in Markdown (and JSON with --json, CSV with --csv).
#include <algorithm>
#include <cstdio>
#include <fstream>
#include <memory>
#include <mutex>
#include <optional>
#include <string>

#include "engine/errors.h"
#include "engine/evaluate.h"
#include "engine/files.h"
#include "engine/risk_map.h"
#include "kernels/learned_heuristic.h"
#include "tools/cli_options.h"
#include "tools/command.h"
#include "tools/learned_provider.h"

namespace riskstar {
namespace {

struct EvalArgs {
  std::string maps;
  std::string split;
  double min_safety = 0.0;
  std::size_t cases = 0;
  std::uint64_t seed = 0;
  std::string heuristics;
  bool paper_mode = false;
  bool grid_order = false;
  std::string weights;
  std::string device = "auto";
  std::string precision = "float32";
  LearnedTableFlags learned_table;
  int threads = 1;
  int batch = 256;
  float expert_path_value = 0.0f;
  CaseFilter filter;
  bool quiet = false;
  std::string json;
  std::string csv;
};

// The model behind --weights, loaded by the first learned heuristic resolved (null before).
using SharedWeights = std::shared_ptr<std::shared_ptr<const TransformerWeights>>;

// "learned" and "learned+prune": the exported model behind --weights on --device, one model
// object per worker (the weights are loaded once, into `weights`, and shared), `batch` queries per
// inference call.
HeuristicResolver learned_resolver(const EvalArgs& args, SharedWeights weights) {
  return [&args, weights](const std::string& name, HeuristicSpec& spec) {
    if (name != "learned" && name != "learned+prune") return false;
    if (args.weights.empty()) {
      throw InputError("heuristic learned needs --weights FILE.safetensors (an exported model)");
    }
    if (!*weights) {
      *weights = std::make_shared<const TransformerWeights>(load_transformer(args.weights));
    }
    spec.kind = HeuristicKind::table;
    spec.prune = name == "learned+prune";
    spec.batch_size = args.batch;
    const auto shared = *weights;
    const std::string device = args.device;
    const InferencePrecision precision = parse_inference_precision(args.precision);
    const LearnedTableFlags table_flags = args.learned_table;
    // On the CPU every worker gets its own model (one thread each). A GPU is one device: the workers
    // share one CUDA model (one context, one set of buffers) and take turns with a mutex.
    struct SharedGpuModel {
      std::mutex mutex;
      std::shared_ptr<LearnedHeuristic> model;
    };
    auto gpu = std::make_shared<SharedGpuModel>();
    spec.make_provider = [shared, device, precision, gpu, table_flags]() -> TableProvider {
      std::shared_ptr<LearnedHeuristic> model;
      {
        // Under the lock, so that workers starting together create one CUDA model, not one each.
        std::lock_guard lock(gpu->mutex);
        model = gpu->model;
        if (!model) {
          model = std::make_shared<LearnedHeuristic>(shared, device, 1, precision);
          table_flags.apply_to(*model);
          std::fprintf(stderr, "eval: learned heuristic on %s\n", model->backend().description().c_str());
          if (std::string(model->backend().device()) == "cuda") gpu->model = model;
        }
      }
      TableProvider tables = learned_table_provider(*model);
      const bool on_gpu = std::string(model->backend().device()) == "cuda";
      return [model, tables, gpu, on_gpu](std::span<const BatchQuery> batch, std::vector<HeuristicTable>& out) {
        if (!on_gpu) return tables(batch, out);
        std::lock_guard lock(gpu->mutex);
        tables(batch, out);
      };
    };
    return true;
  };
}

void run_eval(const EvalArgs& args) {
  if (!args.json.empty()) check_output_file(args.json);
  if (!args.csv.empty()) check_output_file(args.csv);
  check_not_same_file(args.json, args.maps, "the input");
  check_not_same_file(args.csv, args.maps, "the input");
  check_not_same_file(args.csv, args.json, "the --json output");
  check_not_same_file(args.json, args.weights, "the --weights model");
  check_not_same_file(args.csv, args.weights, "the --weights model");
  if (!args.split.empty()) {
    check_not_same_file(args.json, split_file_of(args.maps), "the split file");
    check_not_same_file(args.csv, split_file_of(args.maps), "the split file");
  }
  EvalOptions options;
  options.filter = args.filter;
  options.filter.min_safety = args.min_safety;
  options.max_cases = args.cases;
  options.seed = args.seed;
  options.paper_mode = args.paper_mode;
  options.grid_order = args.grid_order;
  options.threads = args.threads;
  options.expert_path_value = args.expert_path_value;
  options.progress = !args.quiet;
  const std::vector<std::string> names = parse_heuristic_list(args.heuristics);
  const bool lists_learned = std::find(names.begin(), names.end(), "learned") != names.end() ||
                             std::find(names.begin(), names.end(), "learned+prune") != names.end();
  if (!args.weights.empty() && !lists_learned) {
    throw InputError("--weights is given but --heuristics lists neither learned nor learned+prune");
  }
  if (args.learned_table.given() && !lists_learned) {
    throw InputError(std::string(args.learned_table.offset ? "--learned-offset" : "--learned-floor") +
                     " is given but --heuristics lists neither learned nor learned+prune");
  }
  if (args.precision != "float32" && !lists_learned) {
    throw InputError("--precision is given but --heuristics lists neither learned nor learned+prune");
  }
  if (args.device != "auto" && !lists_learned) {
    throw InputError("--device is given but --heuristics lists neither learned nor learned+prune (the "
                     "search runs on the CPU)");
  }
  const auto weights = std::make_shared<std::shared_ptr<const TransformerWeights>>();
  const HeuristicResolver learned = learned_resolver(args, weights);
  for (const std::string& name : names) resolve_heuristic(name, options, learned);  // fail early
  const MapSet set = load_map_set(args.maps, args.split);
  // Before the cases are drawn (seconds to minutes), not at the first inference.
  if (*weights) {
    for (std::size_t i = 0; i < set.maps.size(); ++i)
      check_map_fits_model(**weights, set.maps[i],
                           "map " + std::to_string(set.source_index[i]) + " of " + args.maps);
  }
  const EvalReport report = evaluate(set, names, options, learned);
  std::printf("%s: split %s, eps %g, %zu of %zu qualifying cases (seed %llu), exact optimum %.2f "
              "moves on average\n\n",
              report.maps.c_str(), report.split.c_str(), report.min_safety, report.cases,
              report.qualifying_cases, static_cast<unsigned long long>(args.seed),
              report.mean_optimal_moves);
  std::printf("%s", format_markdown(report).c_str());
  if (!args.json.empty()) {
    std::ofstream out(args.json);
    out << format_json(report);
    close_output_file(out, args.json);
  }
  if (!args.csv.empty()) {
    std::ofstream out(args.csv);
    out << format_csv(report);
    close_output_file(out, args.csv);
  }
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<EvalArgs>();
  CLI::App* command = root.add_subcommand(
      "eval", "Compare heuristics on the seed's cases: expanded, time, moves, optimal and win rates");
  command->add_option("--maps", args->maps, "Risk maps (.npy stack or text)")->required();
  command->add_option("--split", args->split,
                      "Keep the maps of this split (train, val, test) per <stem>-split.txt");
  // Checked with the case filter (validate_case_filter): (0, 1], NaN refused, one message.
  command->add_option("--min-safety", args->min_safety,
                      "eps of every case in (0, 1] (the seed: random 0.9, wind 0.8)")
      ->required();
  command->add_option("--cases", args->cases, "A seeded sample of N cases (default or 0: all)")
      ->check(non_negative_integer("--cases"));
  command->add_option("--seed", args->seed, "Seed of the sample")
      ->capture_default_str()
      ->check(non_negative_integer("--seed"));
  command->add_option("--heuristics", args->heuristics,
                      "Comma-separated: zero, manhattan, bfs, bfs+prune, paper-expert, oracle, oracle+prune, "
                      "learned, learned+prune")
      ->required();
  command->add_flag("--paper-mode", args->paper_mode,
                    "Search with the seed's rules (3-decimal safety, strict eps, FIFO ties)");
  add_grid_order_flag(command, args->grid_order);
  command->add_option("--weights", args->weights, "Model weights (.safetensors) for learned");
  command->add_option("--device", args->device, "learned: cpu, cuda or auto")->capture_default_str();
  add_precision_flag(command, args->precision);
  add_learned_table_flags(command, args->learned_table);
  add_batch_option(command, args->batch, "learned: queries per inference call");
  add_threads_option(command, args->threads, "Worker threads over cases (1 keeps timings comparable; 0: all cores)");
  command->add_option("--expert-path-value", args->expert_path_value,
                      "paper-expert: value of the optimal path's cells (the seed: 0 or 0.5)")
      ->capture_default_str()
      ->check(finite_number("--expert-path-value", true));
  add_case_filter_flags(command, args->filter);
  command->add_flag("--quiet", args->quiet, "No progress lines");
  command->add_option("--json", args->json, "Also write the rows as a JSON list to this file");
  command->add_option("--csv", args->csv, "Also write the rows as CSV (a header, a row per heuristic) to this file");
  command->callback([args] { run_eval(*args); });
});

}  // namespace
}  // namespace riskstar
