// The L2 prefetch kernel (see l2_prefetch.cuh).
#include "kernels/cuda/l2_prefetch.cuh"

#include <algorithm>
#include <cstdint>

#include "kernels/cuda/cuda_check.cuh"

namespace riskstar::cuda {
namespace {

constexpr int kMaxRanges = 8;
constexpr unsigned kChunk = 64 * 1024;  // bytes per bulk prefetch instruction

struct RangeList {
  PrefetchRange ranges[kMaxRanges];
  int count;
};

// Thread i of the grid issues the prefetches of chunks i, i + stride, ... of every range. On
// Hopper one bulk instruction covers a 64 KiB chunk; elsewhere one prefetch per 128-byte line.
__global__ void l2_prefetch_kernel(RangeList list) {
  const unsigned stride = gridDim.x * blockDim.x;
  const unsigned first = blockIdx.x * blockDim.x + threadIdx.x;
  for (int r = 0; r < list.count; ++r) {
    const char* base = static_cast<const char*>(list.ranges[r].data);
    const std::size_t bytes = list.ranges[r].bytes & ~std::size_t{15};
    const std::size_t chunks = (bytes + kChunk - 1) / kChunk;
    for (std::size_t c = first; c < chunks; c += stride) {
      const char* p = base + c * kChunk;
      const std::size_t left = bytes - c * kChunk;
      const unsigned size = left < kChunk ? static_cast<unsigned>(left) : kChunk;
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
      asm volatile("cp.async.bulk.prefetch.L2.global [%0], %1;" ::"l"(p), "r"(size) : "memory");
#else
      for (unsigned offset = 0; offset < size; offset += 128)
        asm volatile("prefetch.global.L2 [%0];" ::"l"(p + offset));
#endif
    }
  }
}

}  // namespace

void launch_l2_prefetch(const PrefetchRange* ranges, int count, cudaStream_t stream) {
  RangeList list{};
  list.count = std::min(count, kMaxRanges);
  std::size_t chunks = 0;
  for (int i = 0; i < list.count; ++i) {
    // Bulk prefetches need 16-byte aligned addresses; cudaMalloc'd weights are.
    list.ranges[i] = ranges[i];
    chunks = std::max(chunks, (ranges[i].bytes + kChunk - 1) / kChunk);
  }
  const int threads = 128;
  const int blocks = static_cast<int>(std::max<std::size_t>(1, std::min<std::size_t>(16, (chunks + threads - 1) / threads)));
  l2_prefetch_kernel<<<blocks, threads, 0, stream>>>(list);
  CUDA_CHECK(cudaGetLastError());
}

}  // namespace riskstar::cuda
