// Probe (session 33, bench/HISTORY.md v23): does cuBLASLt run bf16 matmuls with a per-token alpha
// vector (LayerNorm's 1/sigma folded into the QKV and fc1 epilogues, so that LN1 and LN2 would
// write nothing), and how fast, beside the plain token-major matmul with a bias epilogue? On the
// GPU machine, from the repository root:
//   nvcc -O2 -arch=sm_90a tools/gpu/cublaslt_alpha_vector_probe.cu -o /tmp/probe -lcublasLt && /tmp/probe
// Links cuBLASLt directly (the project opens it at run time); zero-filled operands, timings only.
#include <cublasLt.h>
#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdio>
#include <vector>

#define CK(x)                                                                      \
  do {                                                                             \
    auto s_ = (x);                                                                 \
    if (static_cast<int>(s_) != 0) {                                               \
      std::printf("FAIL %s = %d at line %d\n", #x, static_cast<int>(s_), __LINE__); \
      return -1.0;                                                                 \
    }                                                                              \
  } while (0)

cublasLtHandle_t handle;
void* workspace;
const size_t kWorkspace = 32 << 20;

enum class Mode { standard, feature_major_alpha, row_order_alpha, row_order_plain };
const char* name(Mode m) {
  switch (m) {
    case Mode::standard: return "standard (m=features, bias epi)";
    case Mode::feature_major_alpha: return "m=tokens col-major D, alpha vector";
    case Mode::row_order_alpha: return "m=tokens ORDER_ROW D, alpha vector";
    default: return "m=tokens ORDER_ROW D, host alpha";
  }
}

// Returns median ms, or < 0 when unsupported.
double run(Mode mode, int tokens, int K, int N, bool relu, __nv_bfloat16* X, __nv_bfloat16* W,
           __nv_bfloat16* D, float* alpha_vec, __nv_bfloat16* bias) {
  cublasLtMatmulDesc_t op;
  CK(cublasLtMatmulDescCreate(&op, CUBLAS_COMPUTE_32F, CUDA_R_32F));
  cublasLtMatrixLayout_t a, b, d;
  cublasOperation_t T = CUBLAS_OP_T, Nop = CUBLAS_OP_N;
  if (mode == Mode::standard) {
    // D (N x tokens) col-major = W^T-ish: A = W stored (N,K) row-major = col-major (K x N): op T.
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_TRANSA, &T, sizeof(T)));
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_TRANSB, &Nop, sizeof(Nop)));
    CK(cublasLtMatrixLayoutCreate(&a, CUDA_R_16BF, K, N, K));
    CK(cublasLtMatrixLayoutCreate(&b, CUDA_R_16BF, K, tokens, K));
    CK(cublasLtMatrixLayoutCreate(&d, CUDA_R_16BF, N, tokens, N));
    cublasLtEpilogue_t epi = relu ? CUBLASLT_EPILOGUE_RELU_BIAS : CUBLASLT_EPILOGUE_BIAS;
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_EPILOGUE, &epi, sizeof(epi)));
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_BIAS_POINTER, &bias, sizeof(bias)));
  } else {
    // D (tokens x N): A = X stored (tokens, K) row-major = col-major (K x tokens): op T.
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_TRANSA, &T, sizeof(T)));
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_TRANSB, &Nop, sizeof(Nop)));
    CK(cublasLtMatrixLayoutCreate(&a, CUDA_R_16BF, K, tokens, K));
    CK(cublasLtMatrixLayoutCreate(&b, CUDA_R_16BF, K, N, K));
    if (mode == Mode::feature_major_alpha) {
      CK(cublasLtMatrixLayoutCreate(&d, CUDA_R_16BF, tokens, N, tokens));
    } else {
      CK(cublasLtMatrixLayoutCreate(&d, CUDA_R_16BF, tokens, N, N));
      cublasLtOrder_t row = CUBLASLT_ORDER_ROW;
      CK(cublasLtMatrixLayoutSetAttribute(d, CUBLASLT_MATRIX_LAYOUT_ORDER, &row, sizeof(row)));
    }
    cublasLtEpilogue_t epi = relu ? CUBLASLT_EPILOGUE_RELU : CUBLASLT_EPILOGUE_DEFAULT;
    CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_EPILOGUE, &epi, sizeof(epi)));
    if (mode != Mode::row_order_plain) {
      cublasLtPointerMode_t pm = CUBLASLT_POINTER_MODE_ALPHA_DEVICE_VECTOR_BETA_ZERO;
      CK(cublasLtMatmulDescSetAttribute(op, CUBLASLT_MATMUL_DESC_POINTER_MODE, &pm, sizeof(pm)));
    }
  }
  cublasLtMatmulPreference_t pref;
  CK(cublasLtMatmulPreferenceCreate(&pref));
  CK(cublasLtMatmulPreferenceSetAttribute(pref, CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES,
                                          &kWorkspace, sizeof(kWorkspace)));
  cublasLtMatmulHeuristicResult_t results[8];
  int found = 0;
  cublasStatus_t hs = cublasLtMatmulAlgoGetHeuristic(handle, op, a, b, d, d, pref, 8, results, &found);
  if (hs != CUBLAS_STATUS_SUCCESS || found == 0) {
    std::printf("  %-40s K %d N %d relu %d: no algorithm (status %d, found %d)\n", name(mode), K,
                N, relu, static_cast<int>(hs), found);
    return -1.0;
  }
  const float one = 1.0f, zero = 0.0f;
  const void* alpha = mode == Mode::standard || mode == Mode::row_order_plain
                          ? static_cast<const void*>(&one)
                          : static_cast<const void*>(alpha_vec);
  double best = 1e30;
  for (int r = 0; r < found; ++r) {
    cudaEvent_t e0, e1;
    cudaEventCreate(&e0);
    cudaEventCreate(&e1);
    std::vector<float> times;
    bool ok = true;
    for (int it = 0; it < 12 && ok; ++it) {
      cudaEventRecord(e0);
      cublasStatus_t s = cublasLtMatmul(handle, op, alpha, mode == Mode::standard ? static_cast<const void*>(W) : X,
                                        a, mode == Mode::standard ? static_cast<const void*>(X) : W, b, &zero, D, d, D, d,
                                        &results[r].algo, workspace, kWorkspace, nullptr);
      cudaEventRecord(e1);
      cudaEventSynchronize(e1);
      if (s != CUBLAS_STATUS_SUCCESS) { ok = false; std::printf("  algo %d: matmul status %d\n", r, (int)s); }
      float ms = 0;
      cudaEventElapsedTime(&ms, e0, e1);
      times.push_back(ms);
    }
    if (cudaGetLastError() != cudaSuccess) ok = false;
    if (!ok) continue;
    std::sort(times.begin(), times.end());
    best = std::min(best, static_cast<double>(times[times.size() / 2]));
  }
  const double tflops = 2.0 * tokens * K * N / (best * 1e-3) / 1e12;
  std::printf("  %-40s K %d N %d relu %d: %d algos, best median %.3f ms, %.0f TFLOP/s\n", name(mode),
              K, N, relu, found, best, tflops);
  return best;
}

int main() {
  cublasLtCreate(&handle);
  cudaMalloc(&workspace, kWorkspace);
  const int tokens = 512 * 256;  // one lane's 2048 queries would be 524288; 131072 is enough to compare
  for (int big : {0, 1}) {
    const int M = big ? 4 * tokens : tokens;
    std::printf("tokens %d\n", M);
    const int Kmax = 264, Nmax = 1024;
    __nv_bfloat16 *X, *W, *D, *bias;
    float* alpha;
    cudaMalloc(&X, sizeof(__nv_bfloat16) * M * Kmax);
    cudaMalloc(&W, sizeof(__nv_bfloat16) * Nmax * Kmax);
    cudaMalloc(&D, sizeof(__nv_bfloat16) * M * Nmax);
    cudaMalloc(&bias, sizeof(__nv_bfloat16) * Nmax);
    cudaMalloc(&alpha, sizeof(float) * M);
    cudaMemset(X, 0, sizeof(__nv_bfloat16) * M * Kmax);
    cudaMemset(W, 0, sizeof(__nv_bfloat16) * Nmax * Kmax);
    cudaMemset(bias, 0, sizeof(__nv_bfloat16) * Nmax);
    cudaMemset(alpha, 0, sizeof(float) * M);
    struct Shape { int K, N; bool relu; };
    for (Shape s : {Shape{256, 768, false}, Shape{264, 768, false}, Shape{256, 1024, true},
                    Shape{264, 1024, true}, Shape{128, 384, false}, Shape{136, 512, true}})
      for (Mode m : {Mode::standard, Mode::feature_major_alpha, Mode::row_order_alpha,
                     Mode::row_order_plain})
        run(m, M, s.K, s.N, s.relu, X, W, D, alpha, bias);
    cudaFree(X); cudaFree(W); cudaFree(D); cudaFree(bias); cudaFree(alpha);
  }
  return 0;
}
