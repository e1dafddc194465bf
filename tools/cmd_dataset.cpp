// `riskstar dataset`: the training directory (maps, cases, eps, targets, meta.json) for a split.
#include <cstdio>
#include <memory>
#include <optional>
#include <string>

#include "engine/dataset.h"
#include "engine/errors.h"
#include "engine/files.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct DatasetArgs {
  std::string maps;
  std::string split;
  std::string target = "oracle";
  std::size_t cases = 0;
  std::uint64_t seed = 0;
  std::optional<double> min_safety;  // absent: the default from the file name
  int threads = 0;
  float unreachable_cap = 0.0f;
  float path_value = 0.0f;
  CaseFilter filter;
  bool quiet = false;
  std::string out;
};

void run_dataset(DatasetArgs& args) {
  DatasetOptions options;
  options.target = parse_target(args.target);
  options.filter = args.filter;
  if (args.min_safety) {
    options.filter.min_safety = *args.min_safety;  // checked with the filter, even 0 or NaN
  } else {
    options.filter.min_safety = default_min_safety_for(args.maps);
    if (options.filter.min_safety <= 0.0) {
      throw InputError(args.maps + ": the file name says neither random nor wind, so the minimal "
                       "safety has no default; pass --min-safety E (the seed: 0.9 random, 0.8 wind)");
    }
    std::fprintf(stderr, "dataset: --min-safety not given; using %.2f from the file name %s\n",
                 options.filter.min_safety, args.maps.c_str());
  }
  options.max_cases = args.cases;
  options.seed = args.seed;
  options.threads = args.threads;
  options.unreachable_cap = args.unreachable_cap;
  options.path_value = args.path_value;
  options.progress = !args.quiet;
  check_output_folder(args.out);  // it is made after the cases are drawn, which may take minutes
  for (const char* file : {"maps.npy", "targets.npy", "cases.npy", "eps.npy", "meta.json"})
    check_not_same_file(args.out + "/" + file, args.maps, "the input");
  const MapSet set = load_map_set(args.maps, args.split);
  const DatasetSummary summary = write_dataset(set, options, args.out);
  std::fprintf(stderr,
               "dataset: wrote %zu cases of %zu maps to %s (target %s, cap %g): selection %.2f s, "
               "targets %.2f s, %.0f cases/s on %d threads\n",
               summary.cases, summary.maps, args.out.c_str(), args.target.c_str(),
               summary.unreachable_cap, summary.selection_seconds, summary.target_seconds,
               summary.cases_per_second(), resolve_threads(args.threads, static_cast<int>(summary.maps)));
}

const bool registered = register_command([](CLI::App& root) {
  auto args = std::make_shared<DatasetArgs>();
  CLI::App* command = root.add_subcommand(
      "dataset", "Write a training dataset: the seed's cases of a map file with per-cell targets");
  command->add_option("--maps", args->maps, "Risk maps (.npy stack or text)")->required();
  command->add_option("--split", args->split,
                      "Keep the maps of this split (train, val, test) per <stem>-split.txt");
  command->add_option("--target", args->target,
                      "oracle (fewest moves at the best reachable safety) or paper (the seed's "
                      "expert labels)")->capture_default_str();
  command->add_option("--cases", args->cases, "A seeded sample of N cases (default or 0: all)")
      ->check(non_negative_integer("--cases"));
  command->add_option("--seed", args->seed, "Seed of the sample")
      ->capture_default_str()
      ->check(non_negative_integer("--seed"));
  command->add_option("--min-safety", args->min_safety,
                      "eps of every case (default from the file name: random* 0.9, wind* 0.8)");
  add_threads_option(command, args->threads, "Worker threads (0: all cores)");
  command->add_option("--unreachable-cap", args->unreachable_cap,
                      "Target of cells that cannot reach the goal (0 or default: 2 * (rows + cols))")
      ->check(finite_number("--unreachable-cap", true));
  command->add_option("--path-value", args->path_value,
                      "paper target: value on the optimal path's cells (the seed: 0 or 0.5)")
      ->capture_default_str()
      ->check(finite_number("--path-value", true));
  add_case_filter_flags(command, args->filter);
  command->add_option("--initial-safety", args->filter.initial_safety, "sigma0")
      ->capture_default_str();
  command->add_flag("--quiet", args->quiet, "No progress lines");
  command->add_option("--out", args->out, "Output directory")->required();
  command->callback([args] { run_dataset(*args); });
});

}  // namespace
}  // namespace riskstar
