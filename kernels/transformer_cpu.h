// The transformer heuristic's fast CPU forward pass: Eigen GEMMs over units of 64 token rows (128
// for the widest models), shared by std::threads. Agrees with cpu_ops::forward_reference to float32
// rounding, and a query's outputs are the same bits in any batch and with any thread count
// (docs/inference.md).
#pragma once

#include "kernels/transformer_config.h"

namespace riskstar {

class CpuTransformer {
 public:
  // Keeps a reference to `weights`, which must outlive this object (nothing is copied).
  explicit CpuTransformer(const TransformerWeights& weights);
  // A temporary would dangle (it did, in two GPU tests: garbage sizes, std::length_error).
  explicit CpuTransformer(TransformerWeights&&) = delete;

  const TransformerConfig& config() const { return weights_.config; }

  // risk (B, T) float32 risk values in [0, 1], flat index x * cols + y; start (B), goal (B) flat
  // cell indices in [0, T) -> out (B, T) moves-to-goal estimates. `threads` workers (<= 0: one per
  // hardware thread) take a slice of the batch each; when the batch is smaller, the threads of a
  // query share its units. Safe to call from several threads.
  void forward(const float* risk, const int* start, const int* goal, int batch, float* out,
               int threads = 1) const;

 private:
  const TransformerWeights& weights_;
};

}  // namespace riskstar
