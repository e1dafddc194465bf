// Many queries at once: worker threads search while (optionally) a producer thread computes the
// heuristic tables of the next batches, so inference on a GPU overlaps with search on the CPUs.
#pragma once

#include <cstdint>
#include <functional>
#include <span>
#include <vector>

#include "engine/risk_map.h"
#include "engine/search.h"

namespace riskstar {

struct BatchQuery {
  const RiskMap* map = nullptr;
  int start = 0;
  int goal = 0;
  SearchOptions options;
};

// Fills one HeuristicTable per query of the batch (tables.size() == batch.size() on return).
using TableProvider = std::function<void(std::span<const BatchQuery> batch, std::vector<HeuristicTable>& tables)>;

struct BatchOptions {
  int threads = 0;         // search workers (0: one per hardware thread)
  int batch_size = 1024;   // queries per provider call
  int batches_ahead = 3;   // how far the provider may run ahead of the searches
  bool prove = false;      // run prove_optimal after each table-guided search
  bool progress = false;   // a progress line on stderr for runs longer than a second
};

struct BatchOutcome {
  std::vector<SearchResult> results;
  std::vector<std::uint8_t> proven_optimal;  // prove only: the table's path was already optimal
  std::vector<double> proof_us;              // prove only: the proof's own time per query
  // With a provider: the table-guided search found no path and the exact search found one (the
  // result holds the exact path). Every "no path" of a table-guided query is checked this way,
  // with or without prove, so a returned no_path is always proven.
  std::vector<std::uint8_t> no_path_corrected;
  double seconds = 0.0;                      // wall time of the whole run
  double provider_seconds = 0.0;             // time spent inside the provider (inference)
};

// Without a provider every query uses its options.heuristic. With one, each query's search uses its
// table and heuristic_us includes the provider's time for its batch divided by the batch size; a
// "no path" from a table is checked by the exact search (BatchOutcome::no_path_corrected).
BatchOutcome solve_batch(std::span<const BatchQuery> queries, const BatchOptions& options,
                         const TableProvider* provider = nullptr);

}  // namespace riskstar
