// `riskstar generate random`: seeded random risk maps per the seed's generator, saved as .npy.
#include <algorithm>
#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "engine/files.h"
#include "engine/random_maps.h"
#include "tools/cli_options.h"
#include "tools/command.h"

namespace riskstar {
namespace {

struct GenerateRandomArgs {
  bool buildings_given = false;  // else buildings take what free and risky cells leave
  int count = 1;
  std::vector<int> size = {16, 16};
  std::uint64_t seed = 0;
  RandomMapOptions options;
  std::string out;
};

void run_generate_random(const GenerateRandomArgs& args) {
  if (args.size.size() != 2) {
    throw InputError("--size takes two numbers, rows and columns, e.g. --size 16,16");
  }
  if (args.count < 1) {
    throw InputError("--count " + std::to_string(args.count) +
                     " is below 1; give the number of maps to write, such as --count 10");
  }
  RandomMapOptions options = args.options;
  if (!args.buildings_given) {
    // Not below 0: --free 0.9 --risky 0.3 is refused as a sum past 1, not as a --buildings never typed.
    options.building_fraction = std::max(0.0, 1.0 - options.free_fraction - options.risky_fraction);
  }
  options.rows = args.size[0];
  options.cols = args.size[1];
  check_output_file(args.out);
  const std::vector<RiskMap> maps = generate_random_maps(options, args.count, args.seed);
  save_maps(args.out, maps);
  std::fprintf(stderr, "wrote %d random %d x %d maps (seed %llu) to %s\n", args.count,
               options.rows, options.cols, static_cast<unsigned long long>(args.seed),
               args.out.c_str());
}

const bool registered = register_command([](CLI::App& root) {
  CLI::App* generate = root.add_subcommand("generate", "Generate risk maps");
  generate->require_subcommand(1);
  auto args = std::make_shared<GenerateRandomArgs>();
  CLI::App* random = generate->add_subcommand(
      "random", "Random maps per the seed's generator: free (R = 0), risky (R ~ U(0, max-risk)) "
                "and building (R = 1) cells in exact proportions, shuffled");
  random->add_option("--count", args->count, "Number of maps")->capture_default_str();
  random->add_option("--size", args->size, "Rows,columns")->delimiter(',')->expected(2)
      ->capture_default_str();
  random->add_option("--seed", args->seed, "Seed of the portable random stream")
      ->capture_default_str()
      ->check(non_negative_integer("--seed"));
  random->add_option("--free", args->options.free_fraction, "Fraction of cells with R = 0")
      ->capture_default_str();
  random->add_option("--risky", args->options.risky_fraction,
                     "Fraction of cells with R ~ U(0, max-risk)")->capture_default_str();
  CLI::Option* buildings = random->add_option(
      "--buildings", args->options.building_fraction,
      "Fraction of cells with R = 1 (default: 1 - free - risky; the three must sum to 1)");
  random->add_option("--max-risk", args->options.max_risk,
                     "Upper bound of the risky cells' risk (the seed code: 0.01; its text: 0.02)")
      ->capture_default_str();
  random->add_option("--out", args->out, "Output .npy, shape (count, rows, cols) float32")
      ->required();
  random->callback([args, buildings] {
    args->buildings_given = buildings->count() > 0;
    run_generate_random(*args);
  });
});

}  // namespace
}  // namespace riskstar
