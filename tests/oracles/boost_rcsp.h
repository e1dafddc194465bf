// Test oracle: the risk-constrained shortest path by Boost's r_c_shortest_paths (all Pareto labels).
//
// Resources per label: moves and -ln(safety). Boost sums logarithms where the engine multiplies
// safeties, so the two disagree in the last bits: a sum of k logs and a product of k factors each
// carry about k * 2^-53 relative error, under 3e-13 for k <= 1024. Hence:
//   - `moves` and `path` accept a path iff  -ln(sigma0) + sum -ln S(v) <= -ln(eps) + 1e-12
//     (a relative tolerance of 1e-12 on safety, far above rounding and far below any real margin);
//   - `moves_tight` / `moves_loose` are the same answer with the budget moved by -/+ 1e-9 (safety
//     within a relative 1e-9 of eps). When they differ the query sits on the feasibility boundary:
//     `near_boundary()` is true and an agreement test should accept any answer in between.
// One Boost run gives all three: every feasible path under a tighter budget is dominated only by
// paths that are also feasible under it, so the Pareto set at the goal under the loosest budget
// contains the optimum for every tighter one.
//
// The single-solution overload of r_c_shortest_paths stops at the first goal label it pops, which
// in Boost 1.74 need not be the shortest feasible one; this oracle uses the all-Pareto overload.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <vector>

#include <boost/graph/adjacency_list.hpp>
#include <boost/graph/r_c_shortest_paths.hpp>

#include "engine/risk_map.h"

namespace riskstar::oracle {

inline constexpr double rcsp_rounding_tolerance = 1e-12;  // on -ln(safety), i.e. relative on safety
inline constexpr double rcsp_boundary_band = 1e-9;        // ties: safety within this of eps (relative)

struct RcspAnswer {
  int moves = -1;            // fewest moves, budget -ln(eps) + 1e-12; -1: no feasible path
  std::vector<int> path;     // one such path, start first (empty if none)
  double safety = 0.0;       // that path's safety, the product recomputed in path order
  int moves_tight = -1;      // fewest moves with budget -ln(eps) - 1e-9 (-1: none)
  int moves_loose = -1;      // fewest moves with budget -ln(eps) + 1e-9 (-1: none)
  std::size_t pareto_labels = 0;  // goal labels Boost returned (for curiosity and benches)
  bool feasible() const { return moves >= 0; }
  bool near_boundary() const { return moves_tight != moves_loose; }
};

namespace detail {

struct RcspResources {
  int moves = 0;
  double neg_log_safety = 0.0;
};

// Boost's priority queue pops the smallest container first: fewest moves, then safest.
inline bool operator<(const RcspResources& a, const RcspResources& b) {
  return a.moves != b.moves ? a.moves < b.moves : a.neg_log_safety < b.neg_log_safety;
}
inline bool operator==(const RcspResources& a, const RcspResources& b) {
  return a.moves == b.moves && a.neg_log_safety == b.neg_log_safety;
}

using RcspGraph = boost::adjacency_list<boost::vecS, boost::vecS, boost::directedS, boost::no_property,
                                        boost::property<boost::edge_index_t, int>>;
using RcspEdge = boost::graph_traits<RcspGraph>::edge_descriptor;

struct RcspExtend {
  const std::vector<double>* cell_cost;  // -ln S per cell
  double budget;

  bool operator()(const RcspGraph& graph, RcspResources& next, const RcspResources& previous,
                  RcspEdge edge) const {
    const double cost = (*cell_cost)[boost::target(edge, graph)];
    if (!std::isfinite(cost)) return false;  // S == 0: a building (such edges are not built anyway)
    next.moves = previous.moves + 1;
    next.neg_log_safety = previous.neg_log_safety + cost;
    return next.neg_log_safety <= budget;
  }
};

struct RcspDominance {
  bool operator()(const RcspResources& a, const RcspResources& b) const {
    return a.moves <= b.moves && a.neg_log_safety <= b.neg_log_safety;
  }
};

}  // namespace detail

// Builds the 4-connected graph of one map once; solve() may then be called for many queries.
class RcspOracle {
 public:
  explicit RcspOracle(const RiskMap& map) : map_(map), graph_(static_cast<std::size_t>(map.cells())) {
    cell_cost_.resize(map.cells());
    for (int cell = 0; cell < map.cells(); ++cell) {
      const double safety = 1.0 - map.risk[cell];
      cell_cost_[cell] = safety > 0.0 ? -std::log(safety) : std::numeric_limits<double>::infinity();
    }
    int edge_count = 0;
    const int dx[4] = {0, 1, -1, 0};
    const int dy[4] = {1, 0, 0, -1};
    for (int x = 0; x < map.rows; ++x) {
      for (int y = 0; y < map.cols; ++y) {
        const int from = map.index(x, y);
        if (!std::isfinite(cell_cost_[from])) continue;
        for (int k = 0; k < 4; ++k) {
          if (!map.contains(x + dx[k], y + dy[k])) continue;
          const int to = map.index(x + dx[k], y + dy[k]);
          if (!std::isfinite(cell_cost_[to])) continue;
          boost::add_edge(static_cast<std::size_t>(from), static_cast<std::size_t>(to), edge_count++,
                          graph_);
        }
      }
    }
  }

  RcspOracle(const RcspOracle&) = delete;  // a graph per map: build once, never copy
  RcspOracle& operator=(const RcspOracle&) = delete;

  // Same semantics as the engine (DESIGN.md section 1): sigma0 * S(v1) * ... * S(vk) >= eps, every
  // cell passable, the start's risk not charged; start == goal is the empty path of safety sigma0.
  RcspAnswer solve(int start, int goal, double min_safety, double initial_safety) const {
    if (start < 0 || start >= map_.cells() || goal < 0 || goal >= map_.cells()) {
      throw std::invalid_argument("RcspOracle::solve: start or goal is off the grid");
    }
    RcspAnswer answer;
    const double budget = -std::log(min_safety);
    const double initial_cost = initial_safety > 0.0 ? -std::log(initial_safety)
                                                     : std::numeric_limits<double>::infinity();
    if (!std::isfinite(cell_cost_[start]) || !(initial_cost <= budget + rcsp_boundary_band)) {
      return answer;
    }

    // Goal labels: moves, cost and the path, start first.
    struct GoalLabel {
      int moves;
      double cost;
      std::vector<int> path;
    };
    std::vector<GoalLabel> labels;
    if (start == goal) {
      labels.push_back({0, initial_cost, {start}});
    } else {
      std::vector<std::vector<detail::RcspEdge>> solutions;
      std::vector<detail::RcspResources> resources;
      detail::RcspExtend extend{&cell_cost_, budget + rcsp_boundary_band};
      boost::r_c_shortest_paths(graph_, boost::get(boost::vertex_index, graph_),
                                boost::get(boost::edge_index, graph_),
                                static_cast<std::size_t>(start), static_cast<std::size_t>(goal),
                                solutions, resources, detail::RcspResources{0, initial_cost}, extend,
                                detail::RcspDominance{});
      for (std::size_t i = 0; i < solutions.size(); ++i) {
        // Boost lists a path's edges goal first.
        std::vector<int> path{start};
        for (auto edge = solutions[i].rbegin(); edge != solutions[i].rend(); ++edge) {
          path.push_back(static_cast<int>(boost::target(*edge, graph_)));
        }
        labels.push_back({resources[i].moves, resources[i].neg_log_safety, std::move(path)});
      }
    }
    answer.pareto_labels = labels.size();

    auto fewest_moves = [&](double limit) -> const GoalLabel* {
      const GoalLabel* best = nullptr;
      for (const GoalLabel& label : labels) {
        if (label.cost > limit) continue;
        if (best == nullptr || label.moves < best->moves ||
            (label.moves == best->moves && label.cost < best->cost)) {
          best = &label;
        }
      }
      return best;
    };
    // A cost of exactly 0 is a product of exactly 1, feasible for every eps: never band it away.
    if (const GoalLabel* tight = fewest_moves(std::max(budget - rcsp_boundary_band, 0.0))) {
      answer.moves_tight = tight->moves;
    }
    if (const GoalLabel* loose = fewest_moves(budget + rcsp_boundary_band)) {
      answer.moves_loose = loose->moves;
    }
    if (const GoalLabel* best = fewest_moves(budget + rcsp_rounding_tolerance)) {
      answer.moves = best->moves;
      answer.path = best->path;
      double safety = initial_safety;
      for (std::size_t i = 1; i < best->path.size(); ++i) safety *= 1.0 - map_.risk[best->path[i]];
      answer.safety = safety;
    }
    return answer;
  }

 private:
  RiskMap map_;
  detail::RcspGraph graph_;
  std::vector<double> cell_cost_;
};

// One-shot convenience for a single query.
inline RcspAnswer rcsp_shortest(const RiskMap& map, int start, int goal, double min_safety,
                                double initial_safety) {
  return RcspOracle(map).solve(start, goal, min_safety, initial_safety);
}

}  // namespace riskstar::oracle
