// cuBLASLt plans for the projections (see gemm.cuh).
#include "kernels/cuda/gemm.cuh"

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstdio>
#include <map>
#include <mutex>
#include <optional>
#include <stdexcept>
#include <string>
#include <tuple>

#include "kernels/cuda/cublas_lt.h"
#include "kernels/cuda/cuda_check.cuh"

namespace riskstar::cuda {
namespace {

cudaDataType_t data_type(ElementType type) {
  return type == ElementType::bf16 ? CUDA_R_16BF : CUDA_R_32F;
}

int element_bytes(ElementType type) { return type == ElementType::bf16 ? 2 : 4; }

// The largest power of two (at most 256) that divides the address: the plan must not assume more.
int address_alignment(const void* pointer) {
  const auto address = reinterpret_cast<std::uintptr_t>(pointer);
  int alignment = 256;
  while (alignment > 1 && address % static_cast<std::uintptr_t>(alignment) != 0) alignment /= 2;
  return alignment;
}

std::string environment(const char* name) {
  const char* value = std::getenv(name);
  return value == nullptr ? "" : value;
}

// RISKSTAR_LT_REPORT=1: each autotuned shape's first candidate (the heuristic's first pick) and
// the choice, on stderr.
bool report_setting() {
  static const bool enabled = environment("RISKSTAR_LT_REPORT") == "1";
  return enabled;
}

// How candidates are timed: graph (the default) replays 5 launches captured in a CUDA graph, the
// device's time as the single-query graph and the chunked passes see it; eager (RISKSTAR_LT_TUNE=
// eager) times 5 launches from the host, which at a few microseconds a launch measures the host's
// launch cost as much as the kernel.
bool graph_tuning() {
  static const bool enabled = environment("RISKSTAR_LT_TUNE") != "eager";
  return enabled;
}

template <typename T>
T config_attribute(const cublasLtMatmulAlgo_t& algorithm,
                   cublasLtMatmulAlgoConfigAttributes_t what) {
  T value{};
  std::size_t written = 0;
  cublas_lt().MatmulAlgoConfigGetAttribute(&algorithm, what, &value, sizeof(value), &written);
  return value;
}

// The tuned choice of each shape, shared by every LtGemm of the process: a model built twice in
// one process runs the same algorithms both times, so its float32 results repeat bit for bit
// across instances too (a second timing could pick another candidate of about the same speed,
// which adds in another order: CudaTransformer.DependentLaunchesMatchPlainLaunches built its two
// models that way and failed on an H200). Keyed by device, plan and workspace size.
using TuningKey = std::tuple<int, int, int, int, int, int, int, int, std::size_t>;

class TunedChoices {
 public:
  std::optional<cublasLtMatmulAlgo_t> find(const TuningKey& key) {
    std::lock_guard<std::mutex> lock(mutex_);
    const auto found = chosen_.find(key);
    if (found == chosen_.end()) return std::nullopt;
    return found->second;
  }
  void remember(const TuningKey& key, const cublasLtMatmulAlgo_t& algorithm) {
    std::lock_guard<std::mutex> lock(mutex_);
    chosen_.emplace(key, algorithm);  // the first choice stays
  }

 private:
  std::mutex mutex_;
  std::map<TuningKey, cublasLtMatmulAlgo_t> chosen_;
};

TunedChoices& tuned_choices() {
  static TunedChoices choices;
  return choices;
}

}  // namespace

LtGemm::LtGemm(std::size_t workspace_bytes) : workspace_bytes_(workspace_bytes) {
  CUDA_CHECK(cublas_lt().Create(&handle_));
  CUDA_CHECK(cudaMalloc(&workspace_, workspace_bytes_));
}

LtGemm::~LtGemm() {
  for (auto& [key, plan] : plans_) {
    cublas_lt().MatrixLayoutDestroy(plan.weight_layout);
    cublas_lt().MatrixLayoutDestroy(plan.in_layout);
    cublas_lt().MatrixLayoutDestroy(plan.out_layout);
    cublas_lt().MatmulDescDestroy(plan.operation);
  }
  cudaFree(workspace_);
  cublas_lt().Destroy(handle_);
}

LtGemm::Plan& LtGemm::plan(ElementType in_type, ElementType out_type, int rows, int in_features,
                           int out_features, GemmEpilogue epilogue, int alignment) {
  const PlanKey key{static_cast<int>(in_type), static_cast<int>(out_type), rows, in_features,
                    out_features, static_cast<int>(epilogue), alignment, 0};
  auto found = plans_.find(key);
  if (found != plans_.end()) return found->second;

  // Row-major out (N, M) = in (N, K) W^T is column-major out^T (M, N) = W^T-op (M, K) in^T (K, N),
  // with W stored (M, K) row-major = (K, M) column-major, transposed by the operation.
  Plan plan;
  CUDA_CHECK(cublas_lt().MatmulDescCreate(&plan.operation, CUBLAS_COMPUTE_32F, CUDA_R_32F));
  const cublasOperation_t transpose = CUBLAS_OP_T;
  const cublasOperation_t keep = CUBLAS_OP_N;
  CUDA_CHECK(cublas_lt().MatmulDescSetAttribute(plan.operation, CUBLASLT_MATMUL_DESC_TRANSA,
                                                &transpose, sizeof(transpose)));
  CUDA_CHECK(cublas_lt().MatmulDescSetAttribute(plan.operation, CUBLASLT_MATMUL_DESC_TRANSB, &keep,
                                                sizeof(keep)));
  cublasLtEpilogue_t lt_epilogue = CUBLASLT_EPILOGUE_DEFAULT;
  if (epilogue == GemmEpilogue::bias) lt_epilogue = CUBLASLT_EPILOGUE_BIAS;
  if (epilogue == GemmEpilogue::bias_relu) lt_epilogue = CUBLASLT_EPILOGUE_RELU_BIAS;
  CUDA_CHECK(cublas_lt().MatmulDescSetAttribute(plan.operation, CUBLASLT_MATMUL_DESC_EPILOGUE,
                                                &lt_epilogue, sizeof(lt_epilogue)));
  if (epilogue != GemmEpilogue::none) {
    const cudaDataType_t bias_type = data_type(out_type);
    CUDA_CHECK(cublas_lt().MatmulDescSetAttribute(
        plan.operation, CUBLASLT_MATMUL_DESC_BIAS_DATA_TYPE, &bias_type, sizeof(bias_type)));
  }
  CUDA_CHECK(cublas_lt().MatrixLayoutCreate(&plan.weight_layout, data_type(in_type), in_features,
                                            out_features, in_features));
  CUDA_CHECK(cublas_lt().MatrixLayoutCreate(&plan.in_layout, data_type(in_type), in_features, rows,
                                            in_features));
  CUDA_CHECK(cublas_lt().MatrixLayoutCreate(&plan.out_layout, data_type(out_type), out_features,
                                            rows, out_features));

  cublasLtMatmulPreference_t preference = nullptr;
  CUDA_CHECK(cublas_lt().MatmulPreferenceCreate(&preference));
  CUDA_CHECK(cublas_lt().MatmulPreferenceSetAttribute(preference,
                                                      CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES,
                                                      &workspace_bytes_, sizeof(workspace_bytes_)));
  // In-place split-K reductions add partial sums in whatever order blocks finish; the others are
  // deterministic, so repeated float32 runs stay bit-identical.
  const std::uint32_t reductions = CUBLASLT_REDUCTION_SCHEME_MASK & ~CUBLASLT_REDUCTION_SCHEME_INPLACE;
  CUDA_CHECK(cublas_lt().MatmulPreferenceSetAttribute(
      preference, CUBLASLT_MATMUL_PREF_REDUCTION_SCHEME_MASK, &reductions, sizeof(reductions)));
  const std::uint32_t align = static_cast<std::uint32_t>(alignment);
  for (auto attribute : {CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_A_BYTES,
                         CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_B_BYTES,
                         CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_C_BYTES,
                         CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_D_BYTES})
    CUDA_CHECK(
        cublas_lt().MatmulPreferenceSetAttribute(preference, attribute, &align, sizeof(align)));

  // 32, not 8: at M = 256 rows (batch 1) the split-K variants sit further down the list.
  constexpr int kCandidates = 32;
  cublasLtMatmulHeuristicResult_t results[kCandidates] = {};
  int found_count = 0;
  const cublasStatus_t status = cublas_lt().MatmulAlgoGetHeuristic(
      handle_, plan.operation, plan.weight_layout, plan.in_layout, plan.out_layout, plan.out_layout,
      preference, kCandidates, results, &found_count);
  cublas_lt().MatmulPreferenceDestroy(preference);
  if (status != CUBLAS_STATUS_SUCCESS || found_count == 0) {
    throw std::runtime_error("cuBLASLt has no algorithm for a " + std::to_string(rows) + " x " +
                             std::to_string(in_features) + " -> " + std::to_string(out_features) +
                             " projection (alignment " + std::to_string(alignment) +
                             " bytes); status " + cublas_lt().GetStatusName(status));
  }
  for (int i = 0; i < found_count; ++i) plan.candidates[i] = results[i].algo;
  plan.candidate_count = found_count;
  plan.algorithm = results[0].algo;
  return plans_.emplace(key, plan).first->second;
}

void LtGemm::run(ElementType in_type, ElementType out_type, const void* in, const void* weight,
                 const void* bias, void* out, int rows, int in_features, int out_features,
                 GemmEpilogue epilogue, cudaStream_t stream, bool accumulate, void* workspace) {
  if (workspace == nullptr) workspace = workspace_;
  int alignment = std::min({address_alignment(in), address_alignment(weight),
                            address_alignment(out)});
  // Each row must start on the alignment as well.
  while (alignment > 1 && ((in_features * element_bytes(in_type)) % alignment != 0 ||
                           (out_features * element_bytes(out_type)) % alignment != 0))
    alignment /= 2;
  Plan& chosen = plan(in_type, out_type, rows, in_features, out_features, epilogue, alignment);
  if (epilogue != GemmEpilogue::none) {
    CUDA_CHECK(cublas_lt().MatmulDescSetAttribute(
        chosen.operation, CUBLASLT_MATMUL_DESC_BIAS_POINTER, &bias, sizeof(bias)));
  }
  const float one = 1.0f;
  const float zero = 0.0f;
  if (!chosen.tuned) {
    chosen.tuned = true;
    int device = 0;
    CUDA_CHECK(cudaGetDevice(&device));
    const TuningKey tuning_key{device,         static_cast<int>(in_type), static_cast<int>(out_type),
                               rows,           in_features,               out_features,
                               static_cast<int>(epilogue), alignment,     workspace_bytes_};
    const std::size_t out_bytes =
        static_cast<std::size_t>(rows) * out_features * element_bytes(out_type);
    if (const auto known = tuned_choices().find(tuning_key)) {
      chosen.algorithm = *known;  // this process timed the shape already
    } else if (chosen.candidate_count > 1 && out_bytes <= (std::size_t{64} << 20)) {
      // The inputs may come from work still queued on `stream`; the timing runs on a stream of
      // its own (the legacy stream cannot be captured) once that work is done.
      CUDA_CHECK(cudaStreamSynchronize(stream));
      cudaStream_t timing = nullptr;
      CUDA_CHECK(cudaStreamCreateWithFlags(&timing, cudaStreamNonBlocking));
      void* scratch = nullptr;
      CUDA_CHECK(cudaMalloc(&scratch, out_bytes));
      cudaEvent_t begin, end;
      CUDA_CHECK(cudaEventCreate(&begin));
      CUDA_CHECK(cudaEventCreate(&end));
      float best = 0.0f, first = 0.0f;  // ms for 5 launches
      int best_index = 0;
      for (int candidate = 0; candidate < chosen.candidate_count; ++candidate) {
        const cublasLtMatmulAlgo_t& algorithm = chosen.candidates[candidate];
        auto launch = [&] {
          return cublas_lt().Matmul(handle_, chosen.operation, &one, weight, chosen.weight_layout,
                                    in, chosen.in_layout, &zero, scratch, chosen.out_layout,
                                    scratch, chosen.out_layout, &algorithm, workspace,
                                    workspace_bytes_, timing);
        };
        if (launch() != CUBLAS_STATUS_SUCCESS) continue;  // this candidate cannot run here
        cudaGraphExec_t replay = nullptr;
        if (graph_tuning()) {
          cudaGraph_t graph = nullptr;
          CUDA_CHECK(cudaStreamBeginCapture(timing, cudaStreamCaptureModeThreadLocal));
          bool captured = true;
          for (int rep = 0; rep < 5 && captured; ++rep) captured = launch() == CUBLAS_STATUS_SUCCESS;
          captured = cudaStreamEndCapture(timing, &graph) == cudaSuccess && captured;
          if (captured) captured = cudaGraphInstantiate(&replay, graph, 0) == cudaSuccess;
          if (graph != nullptr) cudaGraphDestroy(graph);
          if (!captured) {  // a candidate that cannot be captured cannot serve a graph either
            if (replay != nullptr) cudaGraphExecDestroy(replay);
            cudaGetLastError();
            continue;
          }
          CUDA_CHECK(cudaGraphLaunch(replay, timing));  // the first replay uploads the graph
        }
        // Four replays, so that one replay's start-up weighs a quarter.
        constexpr int kReplays = 4;
        CUDA_CHECK(cudaEventRecord(begin, timing));
        if (replay != nullptr)
          for (int r = 0; r < kReplays; ++r) CUDA_CHECK(cudaGraphLaunch(replay, timing));
        else
          for (int rep = 0; rep < 5; ++rep) CUDA_CHECK(launch());
        CUDA_CHECK(cudaEventRecord(end, timing));
        CUDA_CHECK(cudaEventSynchronize(end));
        float ms = 0.0f;
        CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
        if (replay != nullptr) {
          CUDA_CHECK(cudaGraphExecDestroy(replay));
          ms /= kReplays;
        }
        if (candidate == 0) first = ms;
        if (best == 0.0f || ms < best) {
          best = ms;
          best_index = candidate;
          chosen.algorithm = algorithm;
        }
      }
      if (report_setting()) {
        std::fprintf(stderr,
                     "cuBLASLt %d x %d -> %d: first candidate %.2f us, chosen %.2f us (candidate "
                     "%d of %d, algo %d, tile %u, split-K %d)\n",
                     rows, in_features, out_features, first * 200.0f, best * 200.0f, best_index,
                     chosen.candidate_count,
                     config_attribute<int32_t>(chosen.algorithm, CUBLASLT_ALGO_CONFIG_ID),
                     config_attribute<uint32_t>(chosen.algorithm, CUBLASLT_ALGO_CONFIG_TILE_ID),
                     config_attribute<int32_t>(chosen.algorithm, CUBLASLT_ALGO_CONFIG_SPLITK_NUM));
      }
      CUDA_CHECK(cudaEventDestroy(begin));
      CUDA_CHECK(cudaEventDestroy(end));
      CUDA_CHECK(cudaFree(scratch));
      CUDA_CHECK(cudaStreamDestroy(timing));
    }
    tuned_choices().remember(tuning_key, chosen.algorithm);
  }
  // C = D = out: with beta 1 the product lands on top of what out holds.
  CUDA_CHECK(cublas_lt().Matmul(handle_, chosen.operation, &one, weight, chosen.weight_layout, in,
                                chosen.in_layout, accumulate ? &one : &zero, out, chosen.out_layout,
                                out, chosen.out_layout, &chosen.algorithm, workspace,
                                workspace_bytes_, stream));
}

}  // namespace riskstar::cuda
