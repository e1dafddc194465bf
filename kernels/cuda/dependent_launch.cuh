// Programmatic dependent launch (sm_90): a kernel launched with `overlap_previous` may start while
// the kernel before it in the stream is still running, so its launch and its prologue (weight
// loads, which no kernel writes) hide behind that kernel's tail. The rule that keeps it correct:
// a kernel launched this way calls wait_for_previous_kernel() before it reads or writes any
// buffer another kernel touches. Included from .cu files only.
#pragma once

#include <cuda_runtime.h>

#include <utility>

#include "kernels/cuda/cuda_check.cuh"

namespace riskstar::cuda {

// Blocks until the previous kernel in the stream has finished and its writes are visible (a
// no-op without a programmatic dependency, and below sm_90).
__device__ __forceinline__ void wait_for_previous_kernel() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
}

// Lets the next kernel (if launched with overlap_previous) start launching. Called only after
// wait_for_previous_kernel(), so at most two kernels of the chain are ever resident at once and
// the next kernel's blocks never crowd out blocks of one still waiting to start.
__device__ __forceinline__ void allow_next_kernel() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
#endif
}

// kernel<<<grid, block, shared, stream>>>(args...), with the programmatic-serialization attribute
// when overlap_previous (callers pass it only on devices of compute capability 9.0 or more).
template <typename... Params, typename... Args>
void launch_kernel(void (*kernel)(Params...), dim3 grid, dim3 block, std::size_t shared,
                   cudaStream_t stream, bool overlap_previous, Args&&... args) {
  cudaLaunchConfig_t config{};
  config.gridDim = grid;
  config.blockDim = block;
  config.dynamicSmemBytes = shared;
  config.stream = stream;
  cudaLaunchAttribute attribute{};
  attribute.id = cudaLaunchAttributeProgrammaticStreamSerialization;
  attribute.val.programmaticStreamSerializationAllowed = 1;
  config.attrs = &attribute;
  config.numAttrs = overlap_previous ? 1 : 0;
  CUDA_CHECK(cudaLaunchKernelEx(&config, kernel, std::forward<Args>(args)...));
}

// Whether the current device supports programmatic dependent launch (compute capability >= 9.0).
inline bool device_overlaps_launches() {
  return current_device_attribute(cudaDevAttrComputeCapabilityMajor) >= 9;
}

}  // namespace riskstar::cuda
