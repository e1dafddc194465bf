// Programmatic dependent launch (compute capability 9.0): a kernel launched with
// launch_dependent may be scheduled before the kernel ahead of it in the stream has finished, and
// waits in wait_for_previous_grid until that grid has completed and its writes are visible. What
// it does before the wait (loading its own weights) overlaps the previous kernel's tail and the
// launch itself. In a captured graph the launch becomes a programmatic edge. On by default
// (dependent_launch.h; bench/HISTORY.md "v29"); when off, and on older devices, a plain launch,
// and the device calls do nothing. Included from .cu files only.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>
#include <utility>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/dependent_launch.h"

namespace riskstar::cuda {

// Every kernel launched by launch_dependent calls this before it reads anything an earlier
// kernel writes, or writes anything an earlier kernel reads.
__device__ __forceinline__ void wait_for_previous_grid() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.wait;\n" ::: "memory");
#endif
}

// Lets the next kernel, if launch_dependent launched it, be scheduled now: it still waits for
// this grid to finish before it touches this grid's outputs.
__device__ __forceinline__ void allow_next_grid() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("griddepcontrol.launch_dependents;\n" ::: "memory");
#endif
}

// kernel<<<grid, block, shared, stream>>>(args...) in clusters of `cluster_blocks` blocks along x
// (0: no cluster attribute), with programmatic stream serialisation where
// dependent_launches_enabled().
template <typename... Params, typename... Args>
void launch_dependent_in_clusters(void (*kernel)(Params...), unsigned cluster_blocks, dim3 grid,
                                  dim3 block, std::size_t shared, cudaStream_t stream,
                                  Args&&... args) {
  cudaLaunchAttribute attributes[2]{};
  unsigned count = 0;
  if (cluster_blocks > 0) {
    attributes[count].id = cudaLaunchAttributeClusterDimension;
    attributes[count].val.clusterDim.x = cluster_blocks;
    attributes[count].val.clusterDim.y = 1;
    attributes[count].val.clusterDim.z = 1;
    ++count;
  }
  if (dependent_launches_enabled()) {
    attributes[count].id = cudaLaunchAttributeProgrammaticStreamSerialization;
    attributes[count].val.programmaticStreamSerializationAllowed = 1;
    ++count;
  }
  if (count == 0) {
    kernel<<<grid, block, shared, stream>>>(std::forward<Args>(args)...);
    CUDA_CHECK(cudaGetLastError());
    return;
  }
  cudaLaunchConfig_t config{};
  config.gridDim = grid;
  config.blockDim = block;
  config.dynamicSmemBytes = shared;
  config.stream = stream;
  config.attrs = attributes;
  config.numAttrs = count;
  CUDA_CHECK(cudaLaunchKernelEx(&config, kernel, std::forward<Args>(args)...));
}

// The same without clusters.
template <typename... Params, typename... Args>
void launch_dependent(void (*kernel)(Params...), dim3 grid, dim3 block, std::size_t shared,
                      cudaStream_t stream, Args&&... args) {
  launch_dependent_in_clusters(kernel, 0, grid, block, shared, stream,
                               std::forward<Args>(args)...);
}

}  // namespace riskstar::cuda
