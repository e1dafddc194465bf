// Random risk maps per the seed's published generator (DESIGN.md section 4), seeded and portable.
#pragma once

#include <cstdint>
#include <random>
#include <vector>

#include "engine/risk_map.h"

namespace riskstar {

// Proportions of the three kinds of cell. Counts are floor(fraction * cells) for free and risky
// cells (the seed's int(0.2 * n)); buildings take the remainder, so 16 x 16 gets 51 / 153 / 52.
struct RandomMapOptions {
  int rows = 16;
  int cols = 16;
  double free_fraction = 0.2;    // R = 0
  double risky_fraction = 0.6;   // R ~ U(0, max_risk)
  double building_fraction = 0.2;  // R = 1; must equal 1 - free - risky (checked)
  double max_risk = 0.01;        // the seed code's bound (its paper's text says 0.02)
};

// Throws InputError for a non-positive size, fractions outside [0, 1] or not summing to 1, or a
// max_risk outside [0, 1).
void validate_random_map_options(const RandomMapOptions& options);

// `count` maps from one std::mt19937_64 seeded with `seed`, drawn in order. Uniform reals and the
// shuffle use our own formulas on the raw 64-bit output (not std::uniform_real_distribution or
// std::shuffle, which differ between standard libraries), so a seed gives the same maps anywhere.
// Risky values are rounded to float32, the precision save_maps writes, so a saved and reloaded map
// equals the generated one.
std::vector<RiskMap> generate_random_maps(const RandomMapOptions& options, int count,
                                          std::uint64_t seed);

// Portable draws on std::mt19937_64 output, shared by every seeded sampler in the engine.
class PortableRandom {
 public:
  explicit PortableRandom(std::uint64_t seed);
  // Uniform in [0, 1) with 53 random bits.
  double uniform();
  // Uniform integer in [0, bound) without modulo bias; bound >= 1.
  std::uint64_t below(std::uint64_t bound);
  // Shuffles values in place (Fisher-Yates from the back, as numpy does).
  template <typename T>
  void shuffle(std::vector<T>& values) {
    for (std::size_t i = values.size(); i > 1; --i) {
      std::size_t j = static_cast<std::size_t>(below(i));
      std::swap(values[i - 1], values[j]);
    }
  }

 private:
  std::mt19937_64 engine_;
};

}  // namespace riskstar
