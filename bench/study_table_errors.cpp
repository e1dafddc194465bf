// How exact must a per-cell table be? The oracle table of seeded cases, perturbed by Gaussian
// noise (the goal cell kept at 0), shifted by an offset, rounded to nearest as learned tables are,
// then searched with and without resource pruning: mean expanded and optimal rate per variant.
// It measures what the learned heuristic's errors cost (docs/training.md quotes its table).
//
//   study_table_errors MAPS.npy SPLIT EPS CASES [SEED]
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <string>
#include <vector>

#include "engine/cases.h"
#include "engine/dataset.h"
#include "engine/errors.h"
#include "engine/search.h"
#include "engine/targets.h"

namespace {

using namespace riskstar;

struct Variant {
  double noise_sd;
  float offset;
  bool prune;
};

struct Tally {
  double expanded = 0.0;
  std::size_t optimal = 0, found = 0;
};

int run(int argc, char** argv) {
  if (argc < 5) {
    std::fprintf(stderr, "usage: %s MAPS.npy SPLIT EPS CASES [SEED]\n", argv[0]);
    return 2;
  }
  const MapSet set = load_map_set(argv[1], argv[2]);
  CaseFilter filter;
  filter.min_safety = std::atof(argv[3]);
  std::vector<Case> cases = select_cases(set.maps, filter, 0);
  sample_cases(cases, static_cast<std::size_t>(std::atol(argv[4])), argc > 5 ? std::strtoull(argv[5], nullptr, 10) : 1);

  std::vector<Variant> variants;
  for (const double sd : {0.0, 0.15, 0.3, 0.6}) {
    for (const float offset : {0.0f, 0.5f}) {
      for (const bool prune : {false, true}) variants.push_back({sd, offset, prune});
    }
  }
  std::vector<Tally> tallies(variants.size());
  std::mt19937_64 rng(7);
  Planner planner;
  for (const Case& c : cases) {
    const RiskMap& map = set.maps[c.map];
    SearchOptions exact;
    exact.min_safety = filter.min_safety;
    exact.heuristic = HeuristicKind::bfs;
    exact.prune = true;
    const int optimum = planner.plan(map, c.start, c.goal, exact).moves;
    const HeuristicTable oracle = oracle_table(map, c.start, c.goal, filter.min_safety);
    for (std::size_t k = 0; k < variants.size(); ++k) {
      const Variant& variant = variants[k];
      HeuristicTable table = oracle;
      table.round_up = false;  // as a learned table
      std::normal_distribution<float> noise(0.0f, static_cast<float>(variant.noise_sd));
      for (std::size_t v = 0; v < table.values.size(); ++v) {
        if (!std::isfinite(table.values[v]) || static_cast<int>(v) == c.goal) continue;
        table.values[v] += (variant.noise_sd > 0.0 ? noise(rng) : 0.0f) - variant.offset;
      }
      SearchOptions options;
      options.min_safety = filter.min_safety;
      options.prune = variant.prune;
      const SearchResult result = planner.plan(map, c.start, c.goal, options, table);
      Tally& tally = tallies[k];
      if (!result.found()) continue;
      ++tally.found;
      tally.expanded += static_cast<double>(result.expanded);
      tally.optimal += result.moves == optimum;
    }
  }
  std::printf("%s split %s, eps %s, %zu cases: the oracle table + N(0, sd) noise - offset, rounded\n\n",
              argv[1], argv[2], argv[3], cases.size());
  std::printf("| noise sd | offset | pruning | mean expanded | optimal |\n|---:|---:|---|---:|---:|\n");
  for (std::size_t k = 0; k < variants.size(); ++k) {
    const Tally& tally = tallies[k];
    std::printf("| %.2f | %.1f | %s | %.1f | %.2f%% |\n", variants[k].noise_sd, variants[k].offset,
                variants[k].prune ? "yes" : "no", tally.found ? tally.expanded / double(tally.found) : 0.0,
                cases.empty() ? 0.0 : 100.0 * double(tally.optimal) / double(cases.size()));
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const riskstar::InputError& error) {
    std::fprintf(stderr, "study_table_errors: %s\n", error.what());
    return 1;
  }
}
