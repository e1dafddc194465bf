// One error-checking macro for every CUDA runtime and cuBLAS(Lt) call, and the [[noreturn]] handler
// it ends in: the message names the call, its status, the file and line, and what to try.
#pragma once

#include <cublasLt.h>
#include <cuda_runtime.h>

namespace riskstar::cuda {

// Throw std::runtime_error with a message built from the failed call.
[[noreturn]] void fail_cuda(cudaError_t status, const char* expression, const char* file, int line);
[[noreturn]] void fail_cublas(cublasStatus_t status, const char* expression, const char* file,
                              int line);

inline void check_status(cudaError_t status, const char* expression, const char* file, int line) {
  if (status != cudaSuccess) fail_cuda(status, expression, file, line);
}
inline void check_status(cublasStatus_t status, const char* expression, const char* file,
                         int line) {
  if (status != CUBLAS_STATUS_SUCCESS) fail_cublas(status, expression, file, line);
}

}  // namespace riskstar::cuda

// Works on cudaError_t and cublasStatus_t alike. After a kernel launch: CUDA_CHECK(cudaGetLastError()).
#define CUDA_CHECK(expression) \
  ::riskstar::cuda::check_status((expression), #expression, __FILE__, __LINE__)

namespace riskstar::cuda {

// One attribute of the current device (cudaDevAttrMultiProcessorCount, ...).
inline int current_device_attribute(cudaDeviceAttr attribute) {
  int device = 0, value = 0;
  CUDA_CHECK(cudaGetDevice(&device));
  CUDA_CHECK(cudaDeviceGetAttribute(&value, attribute, device));
  return value;
}

}  // namespace riskstar::cuda
