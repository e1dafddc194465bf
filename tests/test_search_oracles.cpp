// ASD A* against two independent oracles (brute force on <= 4 x 4, Boost's r_c_shortest_paths on
// everything) over random maps: every mode that claims optimality must agree on length and
// feasibility, and every returned path must be valid and safe enough.
//
// RISKSTAR_ORACLE_QUERIES scales the sweep (default 5000, about 1.5 s in Release);
// RISKSTAR_ORACLE_SEED picks another random sweep. A disagreement prints the whole case.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <limits>
#include <map>
#include <optional>
#include <queue>
#include <random>
#include <sstream>
#include <string>
#include <tuple>
#include <vector>

#include <gtest/gtest.h>

#include "engine/search.h"
#include "tests/oracles/boost_rcsp.h"
#include "tests/oracles/brute_force.h"

namespace riskstar {
namespace {

using oracle::BruteForceAnswer;
using oracle::RcspAnswer;

long env_long(const char* name, long fallback) {
  const char* text = std::getenv(name);
  if (text == nullptr || *text == '\0') return fallback;
  char* end = nullptr;
  const long value = std::strtol(text, &end, 10);
  if (end == text || *end != '\0' || value < 0) {
    ADD_FAILURE() << name << "=" << text << " is not a non-negative integer; using " << fallback;
    return fallback;
  }
  return value;
}

// ---------------------------------------------------------------------------------------------
// Random cases

// Probabilities of each kind of cell in one map; each map draws its own mix.
struct RiskMix {
  double zero, small, mid, high, building;
};

RiskMix random_mix(std::mt19937_64& rng) {
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  switch (rng() % 6) {
    case 0: return {0.2, 0.6, 0.0, 0.0, 0.2};  // the seed's random maps
    case 1: return {0.1, 0.3, 0.4, 0.0, 0.2};  // wind-like: many mid risks
    case 2: return {1.0, 0.0, 0.0, 0.0, 0.0};  // risk free: plain shortest paths
    case 3: return {0.0, 0.0, 0.3, 0.3, 0.4};  // hostile: few routes survive
    default: {
      RiskMix mix{unit(rng), unit(rng), unit(rng), unit(rng) * 0.5, unit(rng) * 0.6};
      return mix;
    }
  }
}

RiskMap random_map(std::mt19937_64& rng, int rows, int cols) {
  const RiskMix mix = random_mix(rng);
  const double total = mix.zero + mix.small + mix.mid + mix.high + mix.building;
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  RiskMap map;
  map.rows = rows;
  map.cols = cols;
  map.risk.resize(map.cells());
  for (double& risk : map.risk) {
    double pick = unit(rng) * total;
    if ((pick -= mix.zero) < 0) {
      risk = 0.0;
    } else if ((pick -= mix.small) < 0) {
      risk = unit(rng) * 0.01;
    } else if ((pick -= mix.mid) < 0) {
      risk = 0.01 + unit(rng) * 0.29;
    } else if ((pick -= mix.high) < 0) {
      risk = 0.3 + unit(rng) * 0.69;
    } else {
      risk = 1.0;
    }
  }
  return map;
}

std::vector<int> passable_cells(const RiskMap& map) {
  std::vector<int> cells;
  for (int cell = 0; cell < map.cells(); ++cell) {
    if (map.passable(cell)) cells.push_back(cell);
  }
  return cells;
}

const int kDx[4] = {0, 1, -1, 0};
const int kDy[4] = {1, 0, 0, -1};

// Safety of a random self-avoiding walk from start: used as eps, it puts a query exactly on the
// feasibility boundary of that walk.
double random_walk_safety(std::mt19937_64& rng, const RiskMap& map, int start, double sigma0) {
  std::vector<char> seen(map.cells(), 0);
  seen[start] = 1;
  int cell = start;
  double safety = sigma0;
  const int steps = 1 + static_cast<int>(rng() % static_cast<unsigned>(2 * (map.rows + map.cols)));
  for (int step = 0; step < steps; ++step) {
    std::vector<int> next;
    for (int k = 0; k < 4; ++k) {
      const int nx = map.x_of(cell) + kDx[k];
      const int ny = map.y_of(cell) + kDy[k];
      if (!map.contains(nx, ny)) continue;
      const int neighbour = map.index(nx, ny);
      if (!seen[neighbour] && map.passable(neighbour)) next.push_back(neighbour);
    }
    if (next.empty()) break;
    cell = next[rng() % next.size()];
    seen[cell] = 1;
    safety *= map.safety(cell);
  }
  return safety;
}

struct Query {
  int start = 0;
  int goal = 0;
  double min_safety = 0.9;
  double initial_safety = 1.0;
};

Query random_query(std::mt19937_64& rng, const RiskMap& map, const std::vector<int>& passable) {
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  Query query;
  query.start = passable[rng() % passable.size()];
  query.goal = rng() % 20 == 0 ? query.start : passable[rng() % passable.size()];
  const unsigned sigma_kind = rng() % 20;
  if (sigma_kind < 12) {
    query.initial_safety = 1.0;
  } else if (sigma_kind < 19) {
    query.initial_safety = 0.3 + 0.7 * unit(rng);
  } else {
    query.initial_safety = rng() % 2 == 0 ? 0.0 : 0.05;  // usually below eps: nothing is feasible
  }
  const unsigned eps_kind = rng() % 20;
  if (eps_kind < 2) {
    query.min_safety = 1.0;
  } else if (eps_kind < 3) {
    query.min_safety = 1e-12;
  } else if (eps_kind < 4) {
    query.min_safety = 1e-300;
  } else if (eps_kind < 7) {
    query.min_safety = rng() % 2 == 0 ? 0.9 : 0.8;
  } else if (eps_kind < 14) {
    query.min_safety = 0.5 + 0.5 * unit(rng);
  } else if (eps_kind < 16) {
    query.min_safety = 0.01 + 0.49 * unit(rng);
  } else {
    query.min_safety = random_walk_safety(rng, map, query.start, query.initial_safety);
  }
  if (!(query.min_safety > 0.0)) query.min_safety = 0.5;
  return query;
}

// ---------------------------------------------------------------------------------------------
// Heuristic tables, computed here and not by the engine so that a shared bug cannot hide.

std::vector<int> hop_distances_to(const RiskMap& map, int goal) {
  std::vector<int> distance(map.cells(), -1);
  std::deque<int> frontier{goal};
  distance[goal] = 0;
  while (!frontier.empty()) {
    const int cell = frontier.front();
    frontier.pop_front();
    for (int k = 0; k < 4; ++k) {
      const int nx = map.x_of(cell) + kDx[k];
      const int ny = map.y_of(cell) + kDy[k];
      if (!map.contains(nx, ny)) continue;
      const int next = map.index(nx, ny);
      if (distance[next] >= 0 || !map.passable(next)) continue;
      distance[next] = distance[cell] + 1;
      frontier.push_back(next);
    }
  }
  return distance;
}

enum class TableKind {
  hops,          // exact hop distances, consistent (and said to be)
  hops_unsaid,   // the same table, consistency not claimed
  lowered,       // hop distances, some cells lowered at random: admissible, inconsistent
  fractional,    // hop distances minus a random fraction: admissible reals, rounded up
  fractional_nearest,  // the same, rounded to nearest (still admissible: true costs are integers)
  capped,        // hop distances with unreachable cells marked by a finite cap instead of +inf
  tight,         // the fewest moves still feasible for the safest arrival (see tight_table)
  tight_lowered, // the same, some cells lowered at random
  floored,       // tight_lowered with some cells (unreachable ones too) at 0, floored with the hop
                 // distance (HeuristicTable::floor_with_bfs): still admissible
};

// h(v) = fewest moves of a path v -> goal that a label arriving at v with the best safety reachable
// from the start could still afford; -1 where none (DESIGN.md section 3, `oracle`). Admissible: a
// label at v has safety <= that best one, so it can only afford fewer paths. Not consistent, and
// it marks every cell that no feasible path passes as unreachable. Costs are -ln S with a slack of
// 1e-9, so the forward products of the engine can never round below a table value.
std::vector<int> tight_table(const RiskMap& map, int start, int goal, double eps, double sigma0) {
  const int cells = map.cells();
  const double inf = std::numeric_limits<double>::infinity();
  auto cost_of = [&](int cell) { return map.passable(cell) ? -std::log(map.safety(cell)) : inf; };
  // Forward: the cheapest -ln safety of arriving at each cell (Dijkstra).
  std::vector<double> arrive(cells, inf);
  using Item = std::pair<double, int>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> heap;
  arrive[start] = sigma0 > 0.0 ? -std::log(sigma0) : inf;
  heap.emplace(arrive[start], start);
  while (!heap.empty()) {
    const auto [cost, cell] = heap.top();
    heap.pop();
    if (cost > arrive[cell]) continue;
    for (int k = 0; k < 4; ++k) {
      const int nx = map.x_of(cell) + kDx[k];
      const int ny = map.y_of(cell) + kDy[k];
      if (!map.contains(nx, ny)) continue;
      const int next = map.index(nx, ny);
      const double through = cost + cost_of(next);
      if (through < arrive[next]) {
        arrive[next] = through;
        heap.emplace(through, next);
      }
    }
  }
  // Backward, breadth first by moves: per cell, the cheapest remaining cost seen so far. Labels of
  // one cell arrive in nondecreasing moves, so a label is Pareto-new iff it is cheaper than all.
  const double budget = -std::log(eps) + 1e-9;
  std::vector<double> cheapest(cells, inf);
  std::vector<int> h(cells, -1);
  std::deque<std::tuple<int, int, double>> frontier;  // (cell, moves, cost of the cells after it)
  frontier.emplace_back(goal, 0, 0.0);
  cheapest[goal] = 0.0;
  while (!frontier.empty()) {
    const auto [cell, moves, cost] = frontier.front();
    frontier.pop_front();
    if (h[cell] < 0 && arrive[cell] + cost <= budget) h[cell] = moves;
    const double through = cost + cost_of(cell);  // stepping back from `cell` pays for `cell`
    if (!(through <= budget)) continue;
    for (int k = 0; k < 4; ++k) {
      const int nx = map.x_of(cell) + kDx[k];
      const int ny = map.y_of(cell) + kDy[k];
      if (!map.contains(nx, ny)) continue;
      const int prev = map.index(nx, ny);
      if (!map.passable(prev) || !(through < cheapest[prev])) continue;
      cheapest[prev] = through;
      frontier.emplace_back(prev, moves + 1, through);
    }
  }
  return h;
}

HeuristicTable make_table(TableKind kind, const std::vector<int>& hops, const std::vector<int>& tight,
                          std::mt19937_64& rng) {
  std::uniform_real_distribution<double> unit(0.0, 1.0);
  HeuristicTable table;
  table.values.resize(hops.size());
  const float inf = std::numeric_limits<float>::infinity();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  for (std::size_t cell = 0; cell < hops.size(); ++cell) {
    const bool tight_kind =
        kind == TableKind::tight || kind == TableKind::tight_lowered || kind == TableKind::floored;
    const int hop = tight_kind ? tight[cell] : hops[cell];
    float value = hop < 0 ? inf : static_cast<float>(hop);
    switch (kind) {
      case TableKind::hops:
      case TableKind::hops_unsaid:
        break;
      case TableKind::lowered:
        if (hop > 0 && rng() % 3 == 0) value = static_cast<float>(rng() % static_cast<unsigned>(hop));
        if (hop < 0 && rng() % 2 == 0) value = nan;  // NaN also marks a cell unreachable
        break;
      case TableKind::fractional:
      case TableKind::fractional_nearest:
        if (hop > 0) value = static_cast<float>(hop - unit(rng) * std::min(hop, 3));
        break;
      case TableKind::capped:
        if (hop < 0) value = 1000.0f + static_cast<float>(rng() % 3);
        break;
      case TableKind::tight:
        break;
      case TableKind::tight_lowered:
        if (hop > 0 && rng() % 3 == 0) value = static_cast<float>(hop) - static_cast<float>(unit(rng) * hop);
        break;
      case TableKind::floored:
        if (hop > 0 && rng() % 3 == 0) value = static_cast<float>(hop) - static_cast<float>(unit(rng) * hop);
        if (rng() % 4 == 0) value = 0.0f;
        break;
    }
    table.values[cell] = value;
  }
  table.consistent = kind == TableKind::hops;
  table.round_up =
      kind == TableKind::fractional || kind == TableKind::tight_lowered || kind == TableKind::floored;
  table.floor_with_bfs = kind == TableKind::floored;
  if (kind == TableKind::capped) table.unreachable = 1000.0f;
  return table;
}

// ---------------------------------------------------------------------------------------------
// Modes and checks

struct Mode {
  std::string name;
  HeuristicKind heuristic = HeuristicKind::manhattan;
  bool prune = false;
  std::optional<TableKind> table;
  bool fifo_ties = false;
};

std::vector<Mode> optimal_modes() {
  std::vector<Mode> modes;
  for (HeuristicKind kind : {HeuristicKind::zero, HeuristicKind::manhattan, HeuristicKind::bfs}) {
    for (bool prune : {false, true}) {
      modes.push_back({std::string(heuristic_name(kind)) + (prune ? "+prune" : ""), kind, prune, {}});
    }
  }
  const std::pair<TableKind, const char*> tables[] = {
      {TableKind::hops, "table:hops"},
      {TableKind::hops_unsaid, "table:hops-unclaimed"},
      {TableKind::lowered, "table:lowered"},
      {TableKind::fractional, "table:fractional-round-up"},
      {TableKind::fractional_nearest, "table:fractional-nearest"},
      {TableKind::capped, "table:capped"},
      {TableKind::tight, "table:tight"},
      {TableKind::tight_lowered, "table:tight-lowered"},
  };
  for (const auto& [kind, name] : tables) {
    modes.push_back({name, HeuristicKind::table, false, kind});
  }
  modes.push_back({"table:lowered+prune", HeuristicKind::table, true, TableKind::lowered});
  modes.push_back({"table:tight-lowered+prune", HeuristicKind::table, true, TableKind::tight_lowered});
  modes.push_back({"table:floored", HeuristicKind::table, false, TableKind::floored});
  modes.push_back({"table:floored+prune", HeuristicKind::table, true, TableKind::floored});
  // First-in first-out ties change the order of expansion, never the answer.
  modes.push_back({"manhattan,fifo", HeuristicKind::manhattan, false, {}, true});
  modes.push_back({"bfs+prune,fifo", HeuristicKind::bfs, true, {}, true});
  modes.push_back({"table:lowered,fifo", HeuristicKind::table, false, TableKind::lowered, true});
  return modes;
}

std::string describe_case(const RiskMap& map, const Query& query, const std::string& mode) {
  std::ostringstream out;
  out.precision(17);
  out << "mode " << mode << ", map " << map.rows << " x " << map.cols << ", start (" << map.x_of(query.start)
      << ", " << map.y_of(query.start) << "), goal (" << map.x_of(query.goal) << ", "
      << map.y_of(query.goal) << "), eps " << query.min_safety << ", sigma0 " << query.initial_safety
      << "\nrisk, line x holds y = 0..n-1:\n";
  for (int x = 0; x < map.rows; ++x) {
    for (int y = 0; y < map.cols; ++y) out << (y ? ", " : "") << map.risk[map.index(x, y)];
    out << "\n";
  }
  return out.str();
}

std::string describe_result(const SearchResult& result) {
  std::ostringstream out;
  out.precision(17);
  out << status_name(result.status) << " moves " << result.moves << " safety " << result.safety
      << " expanded " << result.expanded << " generated " << result.generated << " path";
  for (int cell : result.path) out << " " << cell;
  return out.str();
}

// Checks one returned path; empty string when it is sound.
std::string path_defect(const RiskMap& map, const Query& query, const SearchResult& result,
                        bool require_safety) {
  std::string why;
  if (!path_is_valid(map, result.path, query.start, query.goal, &why)) return "invalid path: " + why;
  if (static_cast<int>(result.path.size()) != result.moves + 1) return "moves != path length - 1";
  // The same checks once more without the engine's helpers, so that a bug there cannot hide one.
  if (result.path.front() != query.start || result.path.back() != query.goal) return "wrong ends";
  double own_safety = query.initial_safety;
  for (std::size_t i = 0; i < result.path.size(); ++i) {
    const int cell = result.path[i];
    if (cell < 0 || cell >= map.cells() || !(map.risk[cell] < 1.0)) return "off-grid or building cell";
    if (i == 0) continue;
    const int prev = result.path[i - 1];
    if (std::abs(map.x_of(cell) - map.x_of(prev)) + std::abs(map.y_of(cell) - map.y_of(prev)) != 1) {
      return "step " + std::to_string(i) + " is not a 4-connected move";
    }
    own_safety *= 1.0 - map.risk[cell];
  }
  const double recomputed = path_safety(map, result.path, query.initial_safety);
  if (recomputed != own_safety) return "path_safety differs from the product in path order";
  if (require_safety) {
    if (!(recomputed >= query.min_safety)) return "recomputed safety below eps";
    if (!(std::abs(recomputed - result.safety) <= 1e-12 * std::max(recomputed, 1e-300))) {
      return "reported safety differs from the recomputed one";
    }
  }
  if (result.expanded > result.generated) return "expanded > generated";
  return {};
}

// True if `moves` lies between Boost's loose and tight answers; -1 (no path) counts as infinity.
bool moves_within(int moves, int loose, int tight) {
  const auto key = [](int m) { return m < 0 ? std::numeric_limits<int>::max() : m; };
  return key(loose) <= key(moves) && key(moves) <= key(tight);
}

struct SweepStats {
  long queries = 0;
  long brute_force_queries = 0;
  long large_queries = 0;
  long feasible = 0;
  long boundary_ties = 0;
  long disagreements = 0;
  std::map<std::string, long> disagreements_by_mode;
  long paper_found = 0;
  long paper_exactly_unsafe = 0;  // paper-mode paths whose exact safety is below eps
  long paper_not_optimal = 0;     // paper-mode paths longer than the exact optimum (recorded only)
};

class OracleSweep {
 public:
  explicit OracleSweep(std::uint64_t seed) : rng_(seed), modes_(optimal_modes()) {}

  void run_query(const RiskMap& map, const oracle::RcspOracle& boost_oracle, const Query& query) {
    ++stats_.queries;
    const RcspAnswer boost = boost_oracle.solve(query.start, query.goal, query.min_safety,
                                                query.initial_safety);
    std::optional<BruteForceAnswer> brute;
    if (map.cells() <= oracle::brute_force_max_cells) {
      brute = oracle::brute_force_shortest(map, query.start, query.goal, query.min_safety,
                                           query.initial_safety);
      ++stats_.brute_force_queries;
    }
    if (map.cells() > 256) ++stats_.large_queries;
    if (boost.near_boundary()) ++stats_.boundary_ties;
    if (boost.feasible()) ++stats_.feasible;

    // The two oracles must agree with each other before they judge the engine.
    if (brute) {
      const bool agree = boost.near_boundary()
                             ? moves_within(brute->moves, boost.moves_loose, boost.moves_tight)
                             : brute->moves == boost.moves;
      if (!agree) {
        fail(map, query, "oracles",
             "brute force " + std::to_string(brute->moves) + " vs Boost " + std::to_string(boost.moves));
      }
    }

    const std::vector<int> hops = hop_distances_to(map, query.goal);
    const std::vector<int> tight =
        tight_table(map, query.start, query.goal, query.min_safety, query.initial_safety);
    SearchOptions options;
    options.min_safety = query.min_safety;
    options.initial_safety = query.initial_safety;
    for (const Mode& mode : modes_) {
      options.heuristic = mode.heuristic;
      options.prune = mode.prune;
      options.fifo_ties = mode.fifo_ties;
      options.paper_mode = false;
      options.f_limit = std::numeric_limits<int>::max();
      const std::optional<HeuristicTable> table =
          mode.table ? std::optional<HeuristicTable>(make_table(*mode.table, hops, tight, rng_)) : std::nullopt;
      auto plan = [&] {
        return table ? planner_.plan(map, query.start, query.goal, options, *table)
                     : planner_.plan(map, query.start, query.goal, options);
      };
      const SearchResult result = plan();
      check_optimal(map, query, mode.name, result, boost, brute);
      if (!result.found() || boost.near_boundary()) continue;
      // f_limit = the optimum proves it: nothing shorter exists, and one more lets it through.
      options.f_limit = result.moves;
      const SearchResult below = plan();
      if (below.status != SearchStatus::no_path) {
        fail(map, query, mode.name + ",f_limit", "f_limit = optimum should give no_path; got " + describe_result(below));
      }
      options.f_limit = result.moves + 1;
      check_optimal(map, query, mode.name + ",f_limit", plan(), boost, brute);
    }
    options.fifo_ties = false;
    options.f_limit = std::numeric_limits<int>::max();

    // Paper mode claims no optimality: only its paths' soundness is asserted.
    options.heuristic = HeuristicKind::manhattan;
    options.prune = false;
    options.paper_mode = true;
    const SearchResult paper = planner_.plan(map, query.start, query.goal, options);
    if (paper.status == SearchStatus::budget_exceeded) {
      fail(map, query, "paper", "budget_exceeded without a budget");
    }
    if (paper.found()) {
      ++stats_.paper_found;
      const std::string defect = path_defect(map, query, paper, false);
      if (!defect.empty()) fail(map, query, "paper", defect + "; got " + describe_result(paper));
      if (!(path_safety(map, paper.path, query.initial_safety) >= query.min_safety)) {
        ++stats_.paper_exactly_unsafe;
      } else if (boost.feasible() && paper.moves > boost.moves) {
        ++stats_.paper_not_optimal;
      }
    }
  }

  void run(long queries) {
    std::uniform_real_distribution<double> unit(0.0, 1.0);
    while (stats_.queries < queries) {
      // Half the maps fit the brute force; a few are larger than the paper's 16 x 16.
      int rows, cols;
      const unsigned size_kind = rng_() % 100;
      if (size_kind < 50) {
        rows = 1 + static_cast<int>(rng_() % 4);
        cols = 1 + static_cast<int>(rng_() % 4);
      } else if (size_kind < 98) {
        rows = 1 + static_cast<int>(rng_() % 16);
        cols = 1 + static_cast<int>(rng_() % 16);
      } else {
        rows = rng_() % 2 == 0 ? 24 : 32;
        cols = rng_() % 2 == 0 ? 24 : 32;
      }
      const RiskMap map = random_map(rng_, rows, cols);
      const std::vector<int> passable = passable_cells(map);
      if (passable.empty()) continue;
      const oracle::RcspOracle boost_oracle(map);
      const int per_map = 1 + static_cast<int>(rng_() % 4);
      for (int i = 0; i < per_map && stats_.queries < queries; ++i) {
        Query query = random_query(rng_, map, passable);
        // Loose budgets on the large maps make Boost's Pareto sets (not the engine) slow.
        if (map.cells() > 256) query.min_safety = std::max(query.min_safety, 0.5);
        run_query(map, boost_oracle, query);
      }
    }
  }

  const SweepStats& stats() const { return stats_; }

 private:
  void check_optimal(const RiskMap& map, const Query& query, const std::string& mode,
                     const SearchResult& result, const RcspAnswer& boost,
                     const std::optional<BruteForceAnswer>& brute) {
    if (result.status == SearchStatus::budget_exceeded) {
      fail(map, query, mode, "budget_exceeded without a budget");
      return;
    }
    const int moves = result.found() ? result.moves : -1;
    if (brute && moves != brute->moves) {
      fail(map, query, mode,
           "brute force says " + std::to_string(brute->moves) + " moves; got " + describe_result(result));
    }
    const bool boost_agrees = boost.near_boundary()
                                  ? moves_within(moves, boost.moves_loose, boost.moves_tight)
                                  : moves == boost.moves;
    if (!boost_agrees) {
      fail(map, query, mode,
           "Boost says " + std::to_string(boost.moves) + " moves (tight " +
               std::to_string(boost.moves_tight) + ", loose " + std::to_string(boost.moves_loose) +
               "); got " + describe_result(result));
    }
    if (result.found()) {
      const std::string defect = path_defect(map, query, result, true);
      if (!defect.empty()) fail(map, query, mode, defect + "; got " + describe_result(result));
    }
  }

  void fail(const RiskMap& map, const Query& query, const std::string& mode, const std::string& what) {
    ++stats_.disagreements;
    ++stats_.disagreements_by_mode[mode];
    if (stats_.disagreements <= 5) {
      ADD_FAILURE() << what << "\n" << describe_case(map, query, mode);
    }
  }

  std::mt19937_64 rng_;
  std::vector<Mode> modes_;
  Planner planner_;
  SweepStats stats_;
};

// ---------------------------------------------------------------------------------------------

TEST(SearchOracles, OraclesSolveThePaperExample) {
  RiskMap map;
  map.rows = 2;
  map.cols = 2;
  map.risk = {0.0, 0.1, 0.05, 0.05};  // g00, g01, g10, g11 (flat index x * cols + y)
  const BruteForceAnswer brute = oracle::brute_force_shortest(map, 0, 3, 0.9, 1.0);
  const RcspAnswer boost = oracle::rcsp_shortest(map, 0, 3, 0.9, 1.0);
  ASSERT_TRUE(brute.feasible);
  EXPECT_EQ(brute.moves, 2);
  EXPECT_EQ(brute.path, (std::vector<int>{0, 2, 3}));
  EXPECT_DOUBLE_EQ(brute.safety, 0.9025);
  ASSERT_TRUE(boost.feasible());
  EXPECT_FALSE(boost.near_boundary());
  EXPECT_EQ(boost.moves, 2);
  EXPECT_EQ(boost.path, (std::vector<int>{0, 2, 3}));
  EXPECT_DOUBLE_EQ(boost.safety, 0.9025);
  // eps above the best path's safety: neither route survives.
  EXPECT_FALSE(oracle::brute_force_shortest(map, 0, 3, 0.95, 1.0).feasible);
  EXPECT_FALSE(oracle::rcsp_shortest(map, 0, 3, 0.95, 1.0).feasible());
  // sigma0 shrinks every path: 0.96 * 0.9025 < 0.9.
  EXPECT_FALSE(oracle::brute_force_shortest(map, 0, 3, 0.9, 0.96).feasible);
  EXPECT_FALSE(oracle::rcsp_shortest(map, 0, 3, 0.9, 0.96).feasible());
}

TEST(SearchOracles, OraclesPreferALongerSaferDetour) {
  // 3 x 3, the direct column x = 0 is risky; the detour through x = 1, 2 is risk free.
  RiskMap map;
  map.rows = 3;
  map.cols = 3;
  map.risk = {0.0, 0.5, 0.0,   // x = 0
              0.0, 1.0, 0.0,   // x = 1: a building in the middle
              0.0, 0.0, 0.0};  // x = 2
  const int start = map.index(0, 0);
  const int goal = map.index(0, 2);
  for (double eps : {0.4, 0.9}) {
    const BruteForceAnswer brute = oracle::brute_force_shortest(map, start, goal, eps, 1.0);
    const RcspAnswer boost = oracle::rcsp_shortest(map, start, goal, eps, 1.0);
    const int expected = eps < 0.5 ? 2 : 6;
    EXPECT_EQ(brute.moves, expected) << "eps " << eps;
    EXPECT_EQ(boost.moves, expected) << "eps " << eps;
  }
}

TEST(SearchOracles, OraclesHandleStartEqualsGoalAndSigma0) {
  RiskMap map;
  map.rows = 1;
  map.cols = 3;
  map.risk = {0.3, 0.0, 0.2};
  // The start's own risk is never charged; the empty path has safety sigma0.
  EXPECT_EQ(oracle::brute_force_shortest(map, 0, 0, 0.9, 1.0).moves, 0);
  EXPECT_EQ(oracle::rcsp_shortest(map, 0, 0, 0.9, 1.0).moves, 0);
  EXPECT_FALSE(oracle::brute_force_shortest(map, 0, 0, 0.9, 0.8).feasible);
  EXPECT_FALSE(oracle::rcsp_shortest(map, 0, 0, 0.9, 0.8).feasible());
  EXPECT_EQ(oracle::brute_force_shortest(map, 0, 2, 0.79, 1.0).moves, 2);
  EXPECT_EQ(oracle::rcsp_shortest(map, 0, 2, 0.79, 1.0).moves, 2);
  EXPECT_FALSE(oracle::brute_force_shortest(map, 0, 2, 0.79, 0.98).feasible);  // 0.784 < 0.79
  EXPECT_FALSE(oracle::rcsp_shortest(map, 0, 2, 0.79, 0.98).feasible());
  // A goal behind a building is unreachable at any eps.
  map.risk = {0.0, 1.0, 0.0};
  EXPECT_FALSE(oracle::brute_force_shortest(map, 0, 2, 1e-300, 1.0).feasible);
  EXPECT_FALSE(oracle::rcsp_shortest(map, 0, 2, 1e-300, 1.0).feasible());
}

TEST(SearchOracles, BoostFlagsTheFeasibilityBoundary) {
  // eps equal to the only path's safety: exactly feasible, and Boost calls it a tie.
  RiskMap map;
  map.rows = 1;
  map.cols = 4;
  map.risk = {0.0, 0.013, 0.07, 0.0021};
  const double exact = 1.0 * (1 - 0.013) * (1 - 0.07) * (1 - 0.0021);
  EXPECT_EQ(oracle::brute_force_shortest(map, 0, 3, exact, 1.0).moves, 3);
  const RcspAnswer tie = oracle::rcsp_shortest(map, 0, 3, exact, 1.0);
  EXPECT_TRUE(tie.near_boundary());
  EXPECT_EQ(tie.moves_loose, 3);
  EXPECT_EQ(tie.moves_tight, -1);
  const RcspAnswer clear = oracle::rcsp_shortest(map, 0, 3, exact * (1 - 1e-6), 1.0);
  EXPECT_FALSE(clear.near_boundary());
  EXPECT_EQ(clear.moves, 3);
  // eps = 1 over a risk-free route is exactly feasible and no tie.
  map.risk = {0.0, 0.0, 0.0, 0.0};
  const RcspAnswer free_route = oracle::rcsp_shortest(map, 0, 3, 1.0, 1.0);
  EXPECT_FALSE(free_route.near_boundary());
  EXPECT_EQ(free_route.moves, 3);
}

TEST(SearchOracles, BruteForceAndBoostAgreeOnRandomSmallMaps) {
  std::mt19937_64 rng(7);
  int compared = 0;
  for (int trial = 0; trial < 3000; ++trial) {
    const RiskMap map = random_map(rng, 1 + static_cast<int>(rng() % 4), 1 + static_cast<int>(rng() % 4));
    const std::vector<int> passable = passable_cells(map);
    if (passable.empty()) continue;
    const Query query = random_query(rng, map, passable);
    const BruteForceAnswer brute = oracle::brute_force_shortest(map, query.start, query.goal,
                                                                query.min_safety, query.initial_safety);
    const RcspAnswer boost = oracle::rcsp_shortest(map, query.start, query.goal, query.min_safety,
                                                   query.initial_safety);
    if (boost.near_boundary()) {
      EXPECT_TRUE(moves_within(brute.moves, boost.moves_loose, boost.moves_tight))
          << describe_case(map, query, "oracles");
      continue;
    }
    ++compared;
    ASSERT_EQ(brute.moves, boost.moves) << describe_case(map, query, "oracles");
    if (brute.feasible) {
      EXPECT_LE(std::abs(brute.safety - boost.safety), 1e-12) << describe_case(map, query, "oracles");
    }
  }
  EXPECT_GT(compared, 2000);
}

TEST(SearchOracles, EveryOptimalModeAgreesWithBothOracles) {
  const long queries = env_long("RISKSTAR_ORACLE_QUERIES", 5000);
  const auto seed = static_cast<std::uint64_t>(env_long("RISKSTAR_ORACLE_SEED", 20261213));
  OracleSweep sweep(seed);
  sweep.run(queries);
  const SweepStats& stats = sweep.stats();
  std::printf(
      "[ oracles ] %ld queries (seed %llu): %ld with brute force, %ld on maps > 16 x 16, %ld feasible, "
      "%ld boundary ties, %ld disagreements; paper mode: %ld found, %ld exactly below eps, %ld "
      "longer than optimal\n",
      stats.queries, static_cast<unsigned long long>(seed), stats.brute_force_queries,
      stats.large_queries, stats.feasible, stats.boundary_ties, stats.disagreements, stats.paper_found,
      stats.paper_exactly_unsafe, stats.paper_not_optimal);
  for (const auto& [mode, count] : stats.disagreements_by_mode) {
    std::printf("[ oracles ]   %s: %ld disagreements\n", mode.c_str(), count);
  }
  EXPECT_EQ(stats.disagreements, 0);
  EXPECT_EQ(stats.queries, queries);
  if (queries >= 1000) {
    // The sweep must exercise both answers, both oracles and the large maps.
    EXPECT_GT(stats.feasible, queries / 10);
    EXPECT_GT(stats.queries - stats.feasible, queries / 10);
    EXPECT_GT(stats.brute_force_queries, queries / 4);
    EXPECT_GT(stats.large_queries, 0);
  }
}

}  // namespace
}  // namespace riskstar
