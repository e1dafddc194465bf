// Case selection: each filter rule on a hand-made ring, completeness against the planner on
// random maps, seeded sampling, and the thread pool.
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdlib>
#include <set>
#include <stdexcept>
#include <tuple>

#include "engine/cases.h"
#include "engine/errors.h"
#include "engine/random_maps.h"
#include "engine/search.h"

namespace riskstar {
namespace {

// 3 x 3 ring around a building at (1,1). Flat index x * 3 + y:
//   0 1 2      (1,0) = 3 to (1,2) = 5: Manhattan 2, 4 moves over the top or the bottom row.
//   3 # 5      (1,0) = 3 to (0,2) = 2: Manhattan 3, 3 moves over the top, 5 around the bottom.
//   6 7 8
RiskMap ring() {
  RiskMap map;
  map.rows = 3;
  map.cols = 3;
  map.risk = {0, 0, 0, 0, 1, 0, 0, 0, 0};
  return map;
}

CaseFilter loose() {
  CaseFilter filter;
  filter.min_safety = 0.9;
  filter.max_endpoint_risk = 0.1;
  filter.min_manhattan = 0;
  filter.min_moves = 0;
  return filter;
}

const Case* find(const std::vector<Case>& cases, int start, int goal) {
  for (const Case& c : cases) {
    if (c.start == start && c.goal == goal) return &c;
  }
  return nullptr;
}

TEST(CaseFilter, ManhattanRule) {
  CaseFilter filter = loose();
  filter.min_manhattan = 2;
  EXPECT_NE(find(select_cases(ring(), 0, filter), 3, 5), nullptr);
  filter.min_manhattan = 3;
  const auto cases = select_cases(ring(), 0, filter);
  EXPECT_EQ(find(cases, 3, 5), nullptr);  // 4 moves, but only 2 apart
  EXPECT_NE(find(cases, 3, 2), nullptr);
  for (const Case& c : cases) {
    EXPECT_GE(std::abs(c.start / 3 - c.goal / 3) + std::abs(c.start % 3 - c.goal % 3), 3);
  }
}

TEST(CaseFilter, MovesRule) {
  CaseFilter filter = loose();
  filter.min_moves = 4;
  const auto four = select_cases(ring(), 0, filter);
  ASSERT_NE(find(four, 3, 5), nullptr);
  EXPECT_EQ(find(four, 3, 5)->optimal_moves, 4);
  EXPECT_EQ(find(four, 3, 2), nullptr);  // 3 moves
  filter.min_moves = 5;
  EXPECT_TRUE(select_cases(ring(), 0, filter).empty());  // no pair of the ring needs 5 moves
}

TEST(CaseFilter, EndpointRiskRule) {
  RiskMap map = ring();
  map.risk[3] = 0.05;
  CaseFilter filter = loose();
  EXPECT_NE(find(select_cases(map, 0, filter), 3, 5), nullptr);
  EXPECT_NE(find(select_cases(map, 0, filter), 5, 3), nullptr);
  filter.max_endpoint_risk = 0.04;
  for (const Case& c : select_cases(map, 0, filter)) {
    EXPECT_NE(c.start, 3);
    EXPECT_NE(c.goal, 3);
  }
  EXPECT_FALSE(select_cases(map, 0, filter).empty());
}

TEST(CaseFilter, FeasibilityRule) {
  RiskMap map = ring();
  map.risk[1] = 0.5;  // the top route now breaks eps 0.9; the bottom one still works
  EXPECT_NE(find(select_cases(map, 0, loose()), 3, 5), nullptr);
  map.risk[7] = 0.5;  // and now the bottom one too
  EXPECT_EQ(find(select_cases(map, 0, loose()), 3, 5), nullptr);
}

TEST(CaseFilter, OptimalMovesRespectTheConstraint) {
  RiskMap map = ring();
  map.risk[1] = 0.5;  // 3 -> 2 must go around the bottom: 5 moves, not 3
  CaseFilter filter = loose();
  const std::vector<Case> cases = select_cases(map, 0, filter);  // keep them alive for `c`
  const Case* c = find(cases, 3, 2);
  ASSERT_NE(c, nullptr);
  EXPECT_EQ(c->optimal_moves, 5);
  filter.min_moves = 5;
  EXPECT_NE(find(select_cases(map, 0, filter), 3, 2), nullptr);
  filter.min_moves = 6;
  EXPECT_EQ(find(select_cases(map, 0, filter), 3, 2), nullptr);
  filter.min_moves = 0;
  filter.min_safety = 0.4;  // a looser eps lets the top route back in
  EXPECT_EQ(find(select_cases(map, 0, filter), 3, 2)->optimal_moves, 3);
}

TEST(CaseFilter, EveryQualifyingPairAndNothingElseOnRandomMaps) {
  RandomMapOptions options;
  options.rows = 8;
  options.cols = 9;
  options.max_risk = 0.05;  // eps 0.9 then binds on long paths
  CaseFilter filter;
  filter.min_safety = 0.9;
  filter.min_manhattan = 5;
  filter.min_moves = 8;
  filter.max_endpoint_risk = 0.02;
  Planner planner;
  SearchOptions exact;
  exact.min_safety = 0.9;
  exact.heuristic = HeuristicKind::bfs;
  exact.prune = true;
  int kept = 0, infeasible = 0, too_short = 0;
  for (const RiskMap& map : generate_random_maps(options, 4, 99)) {
    const std::vector<Case> cases = select_cases(map, 7, filter);
    std::set<std::pair<int, int>> expected;
    for (int s = 0; s < map.cells(); ++s) {
      for (int t = 0; t < map.cells(); ++t) {
        if (s == t || !map.passable(s) || !map.passable(t)) continue;
        if (map.risk[s] > 0.02 || map.risk[t] > 0.02) continue;
        if (std::abs(map.x_of(s) - map.x_of(t)) + std::abs(map.y_of(s) - map.y_of(t)) < 5) continue;
        const SearchResult result = planner.plan(map, s, t, exact);
        if (!result.found()) {
          ++infeasible;
        } else if (result.moves < 8) {
          ++too_short;
        } else {
          expected.insert({s, t});
          const Case* c = find(cases, s, t);
          ASSERT_NE(c, nullptr) << s << " -> " << t;
          EXPECT_EQ(c->optimal_moves, result.moves);
          EXPECT_EQ(c->map, 7);
        }
      }
    }
    EXPECT_EQ(cases.size(), expected.size());
    kept += static_cast<int>(cases.size());
    // Ordered by goal, then start.
    EXPECT_TRUE(std::is_sorted(cases.begin(), cases.end(), [](const Case& a, const Case& b) {
      return std::tie(a.goal, a.start) < std::tie(b.goal, b.start);
    }));
  }
  // Every rule removed some pairs, and some pairs remain.
  EXPECT_GT(kept, 50);
  EXPECT_GT(infeasible, 0);
  EXPECT_GT(too_short, 0);
}

TEST(CaseSampling, SeededSubsetInOriginalOrder) {
  std::vector<Case> all;
  for (int i = 0; i < 1000; ++i) all.push_back({i / 100, i, i + 1, 20});
  std::vector<Case> a = all, b = all, c = all;
  sample_cases(a, 100, 5);
  sample_cases(b, 100, 5);
  sample_cases(c, 100, 6);
  ASSERT_EQ(a.size(), 100u);
  EXPECT_TRUE(std::is_sorted(a.begin(), a.end(), [](const Case& x, const Case& y) { return x.start < y.start; }));
  std::set<int> distinct;
  for (std::size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].start, b[i].start);
    distinct.insert(a[i].start);
  }
  EXPECT_EQ(distinct.size(), 100u);
  bool differs = false;
  for (std::size_t i = 0; i < a.size(); ++i) differs |= a[i].start != c[i].start;
  EXPECT_TRUE(differs);
  std::vector<Case> whole = all;
  sample_cases(whole, 5000, 1);
  EXPECT_EQ(whole.size(), all.size());
}

TEST(CaseSelection, ThreadCountDoesNotChangeTheResult) {
  const auto maps = generate_random_maps(RandomMapOptions{}, 6, 3);
  CaseFilter filter;
  const auto one = select_cases(maps, filter, 1);
  const auto two = select_cases(maps, filter, 2);
  ASSERT_EQ(one.size(), two.size());
  ASSERT_FALSE(one.empty());
  for (std::size_t i = 0; i < one.size(); ++i) {
    EXPECT_EQ(std::tie(one[i].map, one[i].start, one[i].goal, one[i].optimal_moves),
              std::tie(two[i].map, two[i].start, two[i].goal, two[i].optimal_moves));
  }
}

TEST(ParallelFor, RethrowsTheWorkersError) {
  EXPECT_THROW(parallel_for(10, 2, [](int item, int) {
                 if (item == 7) throw InputError("item 7 is bad");
               }),
               InputError);
}

TEST(CaseFilter, BadThresholdsSayWhatIsWrong) {
  CaseFilter filter;
  filter.min_safety = 0.0;
  EXPECT_THROW(select_cases(ring(), 0, filter), InputError);
  filter = CaseFilter{};
  filter.max_endpoint_risk = 1.5;
  EXPECT_THROW(select_cases(ring(), 0, filter), InputError);
  filter = CaseFilter{};
  filter.min_moves = -1;
  EXPECT_THROW(select_cases(ring(), 0, filter), InputError);
}


// The bounded-memory sampler against select_cases + sample_cases on the same maps: with a budget
// that holds every case (one pass) and with budgets that force the two passes, for several sample
// sizes, seeds and thread counts, the same cases in the same order.
TEST(CaseSampling, BoundedMemorySamplerMatchesSelectThenSample) {
  RandomMapOptions options;
  options.rows = 9;
  options.cols = 8;
  options.max_risk = 0.05;
  CaseFilter filter;
  filter.min_safety = 0.9;
  filter.min_manhattan = 4;
  filter.min_moves = 5;
  filter.max_endpoint_risk = 0.03;
  const std::vector<RiskMap> maps = generate_random_maps(options, 7, 41);
  const std::vector<Case> every = select_cases(maps, filter, 1);
  ASSERT_GT(every.size(), 300u);
  const auto same = [](const std::vector<Case>& a, const std::vector<Case>& b) {
    if (a.size() != b.size()) return false;
    for (std::size_t i = 0; i < a.size(); ++i) {
      if (std::tie(a[i].map, a[i].start, a[i].goal, a[i].optimal_moves) !=
          std::tie(b[i].map, b[i].start, b[i].goal, b[i].optimal_moves))
        return false;
    }
    return true;
  };
  for (std::size_t count : {std::size_t{0}, std::size_t{1}, std::size_t{37}, every.size() - 1, every.size(),
                            every.size() + 5}) {
    for (std::uint64_t seed : {0u, 9u}) {
      std::vector<Case> expected = every;
      if (count > 0) sample_cases(expected, count, seed);
      for (std::size_t budget : {std::size_t{1} << 26, every.size(), std::size_t{50}, std::size_t{0}}) {
        for (int threads : {1, 3}) {
          std::size_t qualifying = 0;
          const std::vector<Case> got =
              select_sampled_cases(maps, filter, threads, count, seed, &qualifying, budget);
          EXPECT_EQ(every.size(), qualifying);
          EXPECT_TRUE(same(expected, got)) << "count " << count << ", seed " << seed << ", budget "
                                           << budget << ", threads " << threads << ": "
                                           << got.size() << " cases against " << expected.size();
        }
      }
    }
  }
}

}  // namespace
}  // namespace riskstar
