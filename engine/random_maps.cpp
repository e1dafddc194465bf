// Random risk maps per the seed's published generator: exact counts of free, risky and building
// cells, shuffled, drawn from a portable seeded stream.
#include "engine/random_maps.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>

#include "engine/errors.h"

namespace riskstar {

PortableRandom::PortableRandom(std::uint64_t seed) : engine_(seed) {}

double PortableRandom::uniform() {
  // The top 53 bits scaled by 2^-53: every value a multiple of 2^-53 in [0, 1).
  return static_cast<double>(engine_() >> 11) * 0x1.0p-53;
}

std::uint64_t PortableRandom::below(std::uint64_t bound) {
  // Rejection keeps every residue equally likely: drop draws from the last partial block.
  const std::uint64_t limit = std::numeric_limits<std::uint64_t>::max() -
                              std::numeric_limits<std::uint64_t>::max() % bound;
  std::uint64_t draw = engine_();
  while (draw >= limit) draw = engine_();
  return draw % bound;
}

namespace {
// floor(fraction * cells), robust to products such as 0.6 * 10 = 5.999999999999999.
int count_of(double fraction, int cells) {
  return static_cast<int>(std::floor(fraction * cells + 1e-9));
}
}  // namespace

void validate_random_map_options(const RandomMapOptions& options) {
  std::ostringstream why;
  if (options.rows <= 0 || options.cols <= 0) {
    why << "random map size " << options.rows << " x " << options.cols
        << " is not positive: give --size M,N with M, N >= 1";
    throw InputError(why.str());
  }
  check_map_size(options.rows, options.cols, 1, "random maps");
  const struct {
    double value;
    const char* option;
    const char* cells;
    const char* example;
  } fractions[] = {{options.free_fraction, "--free", "free", "0.5"},
                   {options.risky_fraction, "--risky", "risky", "0.3"},
                   {options.building_fraction, "--buildings", "building", "0.2"}};
  for (const auto& fraction : fractions) {
    if (!(fraction.value >= 0.0 && fraction.value <= 1.0)) {
      why << fraction.option << " " << exact_number(fraction.value) << " is outside [0, 1]; give the share of "
          << fraction.cells << " cells, such as " << fraction.example;
      throw InputError(why.str());
    }
  }
  const double sum = fractions[0].value + fractions[1].value + fractions[2].value;
  if (std::abs(sum - 1.0) > 1e-9) {
    why << "free + risky + building fractions sum to " << sum
        << ", not 1: adjust --free, --risky or --buildings";
    throw InputError(why.str());
  }
  if (!(options.max_risk >= 0.0 && options.max_risk < 1.0)) {
    why << "--max-risk " << exact_number(options.max_risk)
        << " is outside [0, 1): risk 1 is a building; give the risky cells' highest risk, such as 0.01";
    throw InputError(why.str());
  }
}

std::vector<RiskMap> generate_random_maps(const RandomMapOptions& options, int count,
                                          std::uint64_t seed) {
  validate_random_map_options(options);
  if (count < 0) throw InputError("random map count " + std::to_string(count) + " is negative");
  check_map_size(options.rows, options.cols, count, "random maps");
  const int cells = options.rows * options.cols;
  const int free_cells = count_of(options.free_fraction, cells);
  const int risky_cells = std::min(count_of(options.risky_fraction, cells), cells - free_cells);
  PortableRandom random(seed);
  std::vector<RiskMap> maps;
  maps.reserve(static_cast<std::size_t>(count));
  for (int k = 0; k < count; ++k) {
    RiskMap map;
    map.rows = options.rows;
    map.cols = options.cols;
    map.risk.assign(static_cast<std::size_t>(cells), 1.0);  // buildings fill the remainder
    for (int i = 0; i < free_cells; ++i) map.risk[i] = 0.0;
    for (int i = free_cells; i < free_cells + risky_cells; ++i) {
      // Float32 rounding cannot reach 1 (max_risk < 1), so no risky cell becomes a building.
      map.risk[i] = static_cast<double>(static_cast<float>(random.uniform() * options.max_risk));
    }
    random.shuffle(map.risk);
    maps.push_back(std::move(map));
  }
  return maps;
}

}  // namespace riskstar
