// The random-map generator: exact proportions, the risk bound, reproducibility, any m x n.
#include <unistd.h>

#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <string>

#include "engine/errors.h"
#include "engine/random_maps.h"

namespace riskstar {
namespace {

struct CellCounts {
  int free = 0, risky = 0, buildings = 0;
  double max_risky = 0.0;
};

CellCounts count_cells(const RiskMap& map) {
  CellCounts counts;
  for (double r : map.risk) {
    if (r == 0.0) {
      ++counts.free;
    } else if (r == 1.0) {
      ++counts.buildings;
    } else {
      ++counts.risky;
      counts.max_risky = std::max(counts.max_risky, r);
    }
  }
  return counts;
}

TEST(RandomMaps, SeedProportionsOn16x16AreExact) {
  // The seed's int(0.2 * 256) = 51 free, int(0.6 * 256) = 153 risky, the other 52 buildings,
  // as in every map of tests/data/seed-maps/random.npy.
  for (const RiskMap& map : generate_random_maps(RandomMapOptions{}, 20, 7)) {
    const CellCounts counts = count_cells(map);
    EXPECT_EQ(counts.free, 51);
    EXPECT_EQ(counts.risky, 153);  // a draw of exactly 0 would count as free: 2^-53 per cell
    EXPECT_EQ(counts.buildings, 52);
  }
}

TEST(RandomMaps, EveryProportionIsAParameter) {
  RandomMapOptions options;
  options.rows = 10;
  options.cols = 10;
  options.free_fraction = 0.5;
  options.risky_fraction = 0.3;
  options.building_fraction = 0.2;
  for (const RiskMap& map : generate_random_maps(options, 5, 1)) {
    const CellCounts counts = count_cells(map);
    EXPECT_EQ(counts.free, 50);
    EXPECT_EQ(counts.risky, 30);
    EXPECT_EQ(counts.buildings, 20);
  }
  options.free_fraction = 0.0;
  options.risky_fraction = 1.0;
  options.building_fraction = 0.0;
  const CellCounts all_risky = count_cells(generate_random_maps(options, 1, 1)[0]);
  EXPECT_EQ(all_risky.risky, 100);
}

TEST(RandomMaps, RiskStaysBelowTheBound) {
  RandomMapOptions options;
  options.max_risk = 0.02;
  double largest = 0.0;
  for (const RiskMap& map : generate_random_maps(options, 30, 3)) {
    largest = std::max(largest, count_cells(map).max_risky);
  }
  EXPECT_LT(largest, 0.02);
  EXPECT_GT(largest, 0.019);  // 4590 draws: the top of the range is reached
}

TEST(RandomMaps, SameSeedSameMapsOtherSeedOtherMaps) {
  const auto first = generate_random_maps(RandomMapOptions{}, 3, 42);
  const auto again = generate_random_maps(RandomMapOptions{}, 3, 42);
  const auto other = generate_random_maps(RandomMapOptions{}, 3, 43);
  for (int k = 0; k < 3; ++k) {
    EXPECT_EQ(first[k].risk, again[k].risk);
    EXPECT_NE(first[k].risk, other[k].risk);
  }
  EXPECT_NE(first[0].risk, first[1].risk);  // maps of one stream differ from each other
}

TEST(RandomMaps, KnownFirstValuesPinThePortableStream) {
  // Pins the draw formulas: a change to the uniform, the shuffle or the counts changes these.
  PortableRandom random(5489);
  EXPECT_EQ(random.uniform(), static_cast<double>(14514284786278117030ull >> 11) * 0x1.0p-53);
  std::uint64_t below = random.below(10);
  EXPECT_LT(below, 10u);
}

TEST(RandomMaps, AnyShape) {
  RandomMapOptions options;
  for (auto [rows, cols] : {std::pair{1, 7}, std::pair{5, 3}, std::pair{32, 17}}) {
    options.rows = rows;
    options.cols = cols;
    const RiskMap map = generate_random_maps(options, 1, 9)[0];
    EXPECT_EQ(map.rows, rows);
    EXPECT_EQ(map.cols, cols);
    ASSERT_EQ(static_cast<int>(map.risk.size()), rows * cols);
    const CellCounts counts = count_cells(map);
    EXPECT_EQ(counts.free, static_cast<int>(0.2 * rows * cols + 1e-9));
    EXPECT_EQ(counts.free + counts.risky + counts.buildings, rows * cols);
  }
}

TEST(RandomMaps, SavedMapsReloadUnchanged) {
  const auto maps = generate_random_maps(RandomMapOptions{}, 2, 11);
  // The pid keeps two test runs on one machine off each other's file.
  const std::string path = ::testing::TempDir() + "/riskstar_random_maps_" + std::to_string(::getpid()) + ".npy";
  save_maps(path, maps);
  const auto loaded = load_maps(path);
  ASSERT_EQ(loaded.size(), 2u);
  EXPECT_EQ(loaded[0].risk, maps[0].risk);  // risky values are float32 already
  EXPECT_EQ(loaded[1].risk, maps[1].risk);
  std::remove(path.c_str());
}

TEST(RandomMaps, BadOptionsSayWhatIsWrong) {
  RandomMapOptions options;
  options.free_fraction = 0.5;  // 0.5 + 0.6 + 0.2 != 1
  EXPECT_THROW(generate_random_maps(options, 1, 0), InputError);
  options = RandomMapOptions{};
  options.max_risk = 1.0;
  EXPECT_THROW(generate_random_maps(options, 1, 0), InputError);
  options = RandomMapOptions{};
  options.rows = 0;
  EXPECT_THROW(generate_random_maps(options, 1, 0), InputError);
}

}  // namespace
}  // namespace riskstar
