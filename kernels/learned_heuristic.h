// The learned heuristic as the planner sees it: a model behind an inference backend (CPU now,
// CUDA when built) that turns (map, start, goal) queries into HeuristicTables for ASD A*.
#pragma once

#include <memory>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "engine/risk_map.h"
#include "engine/search.h"
#include "kernels/transformer_config.h"

namespace riskstar {

// Runs the model on a batch. One call at a time per object (a backend may keep scratch buffers).
class InferenceBackend {
 public:
  virtual ~InferenceBackend() = default;

  // risk (B, T), start (B), goal (B) -> out (B, T), all host memory; B >= 1 of any size (the
  // backend splits it as its memory needs). Queries must be valid: start, goal in [0, T).
  virtual void forward(const float* risk, const int* start, const int* goal, int batch,
                       float* out) = 0;

  // One query in two halves, so that the caller can work while it runs: begin_forward_one starts
  // it (risk: T floats, copied before it returns), finish_forward_one waits for it and writes out
  // (T floats). One query in flight per object. The CPU backend does the work in finish (nothing
  // overlaps); the CUDA one launches in begin and synchronises in finish.
  virtual void begin_forward_one(const float* risk, int start, int goal) = 0;
  virtual void finish_forward_one(float* out) = 0;

  // "cpu" or "cuda": where the work runs.
  virtual const char* device() const = 0;
  // One line for logs, e.g. "cpu (Eigen, 2 threads)" or "cuda (NVIDIA H100 80GB HBM3)".
  virtual std::string description() const = 0;
};

// The Eigen forward pass; `threads` <= 0 means one per hardware thread. This backend (unlike the
// interface's promise) also allows concurrent forward calls: each call has its own scratch.
std::unique_ptr<InferenceBackend> make_cpu_backend(std::shared_ptr<const TransformerWeights> weights,
                                                   int threads);

// The arithmetic of the forward pass. float32 everywhere (the CPU and the CUDA backends give the
// same tables); bf16 operands with float32 accumulation on CUDA only (about 8x the float32
// throughput on an H100, tables within bf16 rounding: docs/inference.md).
enum class InferencePrecision { float32, bf16 };

// "float32" and "bf16"; InputError naming the flag and the choices otherwise.
InferencePrecision parse_inference_precision(const std::string& name);

// Defined by the CUDA library (kernels/cuda/), and called only in builds where RISKSTAR_HAVE_CUDA
// is defined. Returns nullptr and sets *why_unavailable (one line: "no usable CUDA GPU on this
// machine (...)", or why the kernels do not support this model, e.g. d_model over 1024) when no
// GPU can run the model.
std::unique_ptr<InferenceBackend> make_cuda_backend(std::shared_ptr<const TransformerWeights> weights,
                                                    InferencePrecision precision,
                                                    std::string* why_unavailable);

// `device`: "cpu"; "cuda" (throws InputError when this build has no CUDA, no GPU is usable or the
// kernels do not support the model); "auto" (CUDA when usable for the model, else the CPU after
// one line on stderr saying why). Throws InputError
// for any other name, and for bf16 on "cpu" (the CPU runs float32; "auto" falls back to float32
// and says so).
std::unique_ptr<InferenceBackend> make_inference_backend(
    std::shared_ptr<const TransformerWeights> weights, const std::string& device, int threads,
    InferencePrecision precision = InferencePrecision::float32);

// Throws InputError when `map` is not the size `weights` were trained for, naming both sizes and the
// weights file; `its_map` says which map ("the map", "map 3 of wind.npy"). Commands check their
// maps with it before any work, as LearnedHeuristic checks every query.
void check_map_fits_model(const TransformerWeights& weights, const RiskMap& map, const std::string& its_map);

class LearnedHeuristic {
 public:
  // Loads and checks `weights_path` (load_transformer) and picks the backend for `device`.
  LearnedHeuristic(const std::string& weights_path, const std::string& device = "cpu",
                   int threads = 1, InferencePrecision precision = InferencePrecision::float32);
  LearnedHeuristic(std::shared_ptr<const TransformerWeights> weights, const std::string& device,
                   int threads, InferencePrecision precision = InferencePrecision::float32);

  const TransformerConfig& config() const { return weights_->config; }
  // Moves subtracted from the outputs before rounding (the config's table_offset unless set here).
  float table_offset() const { return table_offset_; }
  void set_table_offset(float offset) { table_offset_ = offset; }
  // The admissible floor the search applies to the table (the config's table_floor unless set here).
  TableFloor table_floor() const { return table_floor_; }
  void set_table_floor(TableFloor floor) { table_floor_ = floor; }
  const TransformerWeights& weights() const { return *weights_; }
  InferenceBackend& backend() { return *backend_; }

  // One query. Throws InputError when the map's size is not the model's (naming both sizes and the
  // weights file) or start/goal lie off the grid.
  HeuristicTable table(const RiskMap& map, int start, int goal);

  // table() in two halves (InferenceBackend::begin_forward_one): the caller works between them,
  // e.g. the search's goal-side passes (Planner::prepare_goal) while the GPU infers. begin checks
  // the query as table() does; finish returns its table. One query in flight at a time.
  void begin_table(const RiskMap& map, int start, int goal);
  HeuristicTable finish_table();

  // Query i is (*maps[i], starts[i], goals[i]); the three spans have one length. Runs in batches.
  // Concurrent calls are safe exactly when the backend's forward is (the CPU one's is).
  std::vector<HeuristicTable> tables(std::span<const RiskMap* const> maps,
                                     std::span<const int> starts, std::span<const int> goals);

  // The table for one query's outputs (T values): values = outputs - table_offset, unreachable =
  // unreachable_cap - 0.5 (tested before the offset), round to nearest (round_up false),
  // consistency not assumed, floored with the hop distance when `floor` is bfs. Throws InputError
  // naming `what` (the model and the query) and the cell when an output is NaN or infinite: finite
  // weights can still overflow float32 (or bf16 on the GPU) on some input, and the search must not
  // round a NaN into a heuristic.
  static HeuristicTable table_from_outputs(const TransformerConfig& config, const float* outputs,
                                           float table_offset = 0.0f, TableFloor floor = TableFloor::none,
                                           const std::string& what = "the model");

 private:
  std::shared_ptr<const TransformerWeights> weights_;
  std::unique_ptr<InferenceBackend> backend_;
  float table_offset_ = 0.0f;
  TableFloor table_floor_ = TableFloor::none;
  // Throws InputError when the query does not fit the model (index, in a batch of several, names
  // it in the message).
  void check_query(const RiskMap& map, int start, int goal, std::optional<std::size_t> index) const;

  std::vector<float> single_risk_, single_outputs_;  // begin_table / finish_table staging
  bool single_in_flight_ = false;
};

}  // namespace riskstar
