// cuBLASLt, opened on first use instead of linked. The library is 540 MB: linked, the loader mapped
// and relocated it at every start, which cost each riskstar command about 70 ms and 210 MB of
// resident memory, CPU-only commands (plan with manhattan, render, generate) included. Opened
// here, only a command that builds a CUDA model pays for it, and a machine without cuBLASLt
// still runs everything else (and --device auto falls back to the CPU, saying why).
#pragma once

#include <cublasLt.h>

#include <string>

namespace riskstar::cuda {

// The cuBLASLt entry points the kernels call, each named without its "cublasLt" prefix.
#define RISKSTAR_CUBLASLT_FUNCTIONS(X)                                                         \
  X(Create) X(Destroy) X(GetStatusName) X(GetStatusString) X(Matmul)                           \
  X(MatmulAlgoConfigGetAttribute) X(MatmulAlgoGetHeuristic) X(MatmulDescCreate)                \
  X(MatmulDescDestroy) X(MatmulDescSetAttribute) X(MatmulPreferenceCreate)                      \
  X(MatmulPreferenceDestroy) X(MatmulPreferenceSetAttribute) X(MatrixLayoutCreate)              \
  X(MatrixLayoutDestroy)

struct CublasLt {
#define RISKSTAR_CUBLASLT_POINTER(name) decltype(&::cublasLt##name) name = nullptr;
  RISKSTAR_CUBLASLT_FUNCTIONS(RISKSTAR_CUBLASLT_POINTER)
#undef RISKSTAR_CUBLASLT_POINTER
};

// The library, opened on the first call (thread-safe). Throws std::runtime_error naming the
// library and what to do where it cannot be opened or lacks an entry point.
const CublasLt& cublas_lt();

// Whether cublas_lt() succeeds; otherwise false and *why (when given) is its message.
bool cublas_lt_available(std::string* why = nullptr);

}  // namespace riskstar::cuda
