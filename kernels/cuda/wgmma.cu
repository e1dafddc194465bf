// Whether this binary's warpgroup kernels run on the current device (see wgmma.cuh).
#include "kernels/cuda/wgmma.cuh"

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_buffer.h"

namespace riskstar::cuda {
namespace {

// 1 where this binary holds the sm_90a code of the warpgroup kernels for the current device.
__global__ void wgmma_compiled_kernel(int* compiled) { *compiled = RISKSTAR_HAS_WGMMA; }

}  // namespace

bool wgmma_compiled_for_current_device() {
  static const bool compiled = [] {
    if (current_device_attribute(cudaDevAttrComputeCapabilityMajor) != 9 ||
        current_device_attribute(cudaDevAttrComputeCapabilityMinor) != 0)
      return false;
    DeviceBuffer<int> flag(1);
    wgmma_compiled_kernel<<<1, 1>>>(flag.get());
    CUDA_CHECK(cudaGetLastError());
    int host = 0;
    flag.download(&host, 1);
    return host == 1;
  }();
  return compiled;
}

}  // namespace riskstar::cuda
