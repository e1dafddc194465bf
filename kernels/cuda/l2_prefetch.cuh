// Pulls device arrays into the L2 cache ahead of use, on a side stream: at small batch the next
// block's weights arrive in L2 while the current block computes, so its matmuls read L2, not DRAM.
#pragma once

#include <cuda_runtime.h>

#include <cstddef>

namespace riskstar::cuda {

struct PrefetchRange {
  const void* data;
  std::size_t bytes;
};

// Up to 8 ranges per launch (more are ignored by the caller's design: one block's weights).
void launch_l2_prefetch(const PrefetchRange* ranges, int count, cudaStream_t stream);

}  // namespace riskstar::cuda
