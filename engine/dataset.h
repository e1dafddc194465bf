// Training datasets: the cases of a set of maps with one heuristic target per case, written as
// the directory that training reads (docs/model-format.md, "Dataset directory").
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "engine/cases.h"
#include "engine/risk_map.h"
#include "engine/targets.h"

namespace riskstar {

// Maps read for a command: all of `path`, or those of one split (split_indices).
struct MapSet {
  std::string path;
  std::string split;             // "" when every map is kept
  std::vector<RiskMap> maps;     // the kept maps, in array order
  std::vector<int> source_index; // their indices into the file's stack
};

// Loads `path` and keeps `split` ("train", "val", "test", or "" for all). Throws InputError for a
// missing split file or a split that keeps no map.
MapSet load_map_set(const std::string& path, const std::string& split);

// The seed's eps for its map families, from the file name: 0.9 for names starting "random", 0.8
// for "wind"; 0 when the name says neither (the caller must then ask for --min-safety).
double default_min_safety_for(const std::string& path);

enum class TargetKind { oracle, paper };
TargetKind parse_target(const std::string& name);  // "oracle" | "paper", else InputError
const char* target_name(TargetKind kind);

struct DatasetOptions {
  TargetKind target = TargetKind::oracle;
  CaseFilter filter;
  std::size_t max_cases = 0;   // 0: every qualifying case; else a seeded sample of this many
  std::uint64_t seed = 0;      // of the sample
  int threads = 0;             // <= 0: one per hardware thread
  float unreachable_cap = 0.0f;  // 0: 2 * (rows + cols)
  float path_value = 0.0f;     // paper target: value of the optimal path's cells (seed: 0 or 0.5)
  bool progress = true;        // a line on stderr about once a second
};

struct DatasetSummary {
  std::size_t cases = 0;
  std::size_t maps = 0;
  float unreachable_cap = 0.0f;
  double selection_seconds = 0.0;  // choosing the cases
  double target_seconds = 0.0;     // computing and writing the targets
  double cases_per_second() const {
    const double total = selection_seconds + target_seconds;
    return total > 0.0 ? static_cast<double>(cases) / total : 0.0;
  }
};

// Selects the cases of `set`, computes their targets on `threads` threads and writes maps.npy,
// cases.npy, eps.npy, targets.npy and meta.json into `out_dir` (created if missing). Each is written
// as `out_dir`/.<name>.partial-<pid> and renamed into place once all five are complete; on failure
// the temporaries are removed and the previous files are left as they were. A later run removes
// those a killed run left where no process has their pid (a live one's are its own). The old meta.json is
// removed before the first rename and the new one renamed last: a folder with a meta.json holds one
// run's complete dataset. targets.npy is streamed: each map's rows are written at their final
// offset as soon as they are computed, so memory stays O(cases of one map) per thread at any scale. Oracle: fewest moves for the best
// safety reachable from the start; paper: the seed's expert labels on the exact optimal path.
// Cells that cannot reach the goal hold the cap; finite values are clamped to cap - 1.
DatasetSummary write_dataset(const MapSet& set, const DatasetOptions& options,
                             const std::string& out_dir);

}  // namespace riskstar
