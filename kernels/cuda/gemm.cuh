// The projections: out (N, M) = in (N, K) weight (M, K)^T [+ bias] [ReLU] over all B*T rows at
// once, through cuBLASLt with the bias and ReLU fused into its epilogue. Pairs with
// cpu_ops::linear and cpu_ops::linear_relu.
#pragma once

#include <cublasLt.h>
#include <cuda_runtime.h>

#include <cstddef>
#include <map>
#include <tuple>

namespace riskstar::cuda {

enum class ElementType { f32, bf16 };
enum class GemmEpilogue { none, bias, bias_relu };

class LtGemm {
 public:
  explicit LtGemm(std::size_t workspace_bytes = std::size_t{32} << 20);
  ~LtGemm();
  LtGemm(const LtGemm&) = delete;
  LtGemm& operator=(const LtGemm&) = delete;

  // in (rows, in_features) and weight (out_features, in_features) of `in_type`, row-major;
  // out (rows, out_features) of `out_type`; bias (out_features) of `out_type` (the epilogue's
  // rule), or nullptr with GemmEpilogue::none. Float32 accumulation; the f32 path never uses TF32.
  // The first call for a shape picks the algorithm (not capturable; later calls are): for outputs
  // up to 64 MB it times the heuristic's first 32 candidates (split-K among them) on scratch
  // memory and keeps the fastest (small batches, where the heuristic's first pick is often not
  // the best), otherwise it takes the first. Each candidate is timed as a CUDA graph of 5
  // launches, on a stream of its own once `stream` has drained: the device's time, as
  // the single-query graph sees it (RISKSTAR_LT_TUNE=eager times 5 launches from the host, which
  // at a few microseconds a kernel weighs cuBLASLt's host cost as much as the kernel's; bench/
  // HISTORY.md v24). RISKSTAR_LT_REPORT=1 prints each choice. (Split-K
  // copies of every candidate, timed beside them, never won at batch 1 or 8 on an H100:
  // bench/HISTORY.md "v17 measured".) The choice is fixed afterwards, and every LtGemm of the
  // process with the same workspace size takes the first choice made for a shape on a device, so
  // float32 runs repeat bit for bit, also across model instances.
  // accumulate: out += in weight^T [+ bias] instead of out = ... (the residual add, fused).
  // workspace: workspace_bytes() of device memory for this call's algorithm (and its tuning) in
  // place of the object's own, so that calls on concurrent streams never share one; nullptr
  // takes the object's (calls on one stream, or streams ordered by events).
  void run(ElementType in_type, ElementType out_type, const void* in, const void* weight,
           const void* bias, void* out, int rows, int in_features, int out_features,
           GemmEpilogue epilogue, cudaStream_t stream, bool accumulate = false,
           void* workspace = nullptr);
  std::size_t workspace_bytes() const { return workspace_bytes_; }

 private:
  struct Plan {
    cublasLtMatmulDesc_t operation = nullptr;
    cublasLtMatrixLayout_t weight_layout = nullptr;
    cublasLtMatrixLayout_t in_layout = nullptr;
    cublasLtMatrixLayout_t out_layout = nullptr;
    cublasLtMatmulAlgo_t algorithm{};
    cublasLtMatmulAlgo_t candidates[32]{};  // the heuristic's picks, best first
    int candidate_count = 0;
    bool tuned = false;
  };
  using PlanKey = std::tuple<int, int, int, int, int, int, int, int>;
  Plan& plan(ElementType in_type, ElementType out_type, int rows, int in_features,
             int out_features, GemmEpilogue epilogue, int alignment);

  cublasLtHandle_t handle_ = nullptr;
  void* workspace_ = nullptr;
  std::size_t workspace_bytes_ = 0;
  std::map<PlanKey, Plan> plans_;
};

}  // namespace riskstar::cuda
