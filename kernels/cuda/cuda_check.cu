// The [[noreturn]] handlers behind CUDA_CHECK.
#include "kernels/cuda/cuda_check.cuh"

#include <stdexcept>
#include <string>

#include "kernels/cuda/cublas_lt.h"

namespace riskstar::cuda {

void fail_cuda(cudaError_t status, const char* expression, const char* file, int line) {
  std::string hint;
  if (status == cudaErrorMemoryAllocation) {
    hint = "; the GPU is out of memory: use a smaller batch or free other work on the card";
  } else if (status == cudaErrorNoDevice || status == cudaErrorInsufficientDriver) {
    hint = "; no usable GPU: run with --device cpu";
  }
  throw std::runtime_error(std::string("CUDA error ") + cudaGetErrorName(status) + " (" +
                           cudaGetErrorString(status) + ") in " + expression + " at " + file +
                           ":" + std::to_string(line) + hint);
}

void fail_cublas(cublasStatus_t status, const char* expression, const char* file, int line) {
  throw std::runtime_error(std::string("cuBLAS error ") + cublas_lt().GetStatusName(status) + " (" +
                           cublas_lt().GetStatusString(status) + ") in " + expression + " at " +
                           file + ":" + std::to_string(line));
}

}  // namespace riskstar::cuda
