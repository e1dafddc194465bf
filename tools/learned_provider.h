// Glue between the learned heuristic (kernels/) and the batch pipeline (engine/).
#pragma once

#include <vector>

#include "engine/batch_solve.h"
#include "kernels/learned_heuristic.h"

namespace riskstar {

// A TableProvider that runs `model` on each batch of queries (the model must outlive it).
inline TableProvider learned_table_provider(LearnedHeuristic& model) {
  return [&model](std::span<const BatchQuery> batch, std::vector<HeuristicTable>& tables) {
    std::vector<const RiskMap*> maps(batch.size());
    std::vector<int> starts(batch.size());
    std::vector<int> goals(batch.size());
    for (std::size_t i = 0; i < batch.size(); ++i) {
      maps[i] = batch[i].map;
      starts[i] = batch[i].start;
      goals[i] = batch[i].goal;
    }
    tables = model.tables(maps, starts, goals);
  };
}

}  // namespace riskstar
