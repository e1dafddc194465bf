// Shared-memory staging helpers of the fused, normed-matmul and normed-FFN kernels: 16-byte
// cp.async copies with their group bookkeeping, the proxy fence before wgmma reads what they
// wrote, and the ldmatrix.x4 loads of mma.m16n8k16's A and B fragments. Included from .cu files
// only. (attention.cu keeps its own variants: a predicated copy, and a commit whose machine
// code its measured timings were taken with.)
#pragma once

#include <cuda_bf16.h>

#include <cstdint>

namespace riskstar::cuda {

__device__ __forceinline__ void cp_async_16(void* shared, const void* global) {
  const unsigned address = static_cast<unsigned>(__cvta_generic_to_shared(shared));
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(address), "l"(global));
}
// "memory": no shared-memory access moves across a commit or a wait.
__device__ __forceinline__ void cp_async_commit() {
  asm volatile("cp.async.commit_group;\n" ::: "memory");
}
template <int Pending>
__device__ __forceinline__ void cp_async_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(Pending) : "memory");
}

// This thread's shared-memory writes so far (cp.async and plain stores: the generic proxy), made
// visible to the async proxy (the tensor cores' wgmma operand reads) past the next barrier.
__device__ __forceinline__ void fence_proxy_async() {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  asm volatile("fence.proxy.async.shared::cta;\n" ::: "memory");
#endif
}

// Four 8 x 8 bf16 matrices; lanes 8i..8i+7 give the row addresses of matrix i, and each lane gets
// (row lane / 4, columns 2 (lane % 4), +1) of every matrix: the mma.m16n8k16 fragment layout.
__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const __nv_bfloat16* row) {
  const unsigned address = static_cast<unsigned>(__cvta_generic_to_shared(row));
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(address));
}

// The A fragment (16 rows x 16 k, row-major) at (row0, k0) of a tile with `stride` elements a row:
// matrices (rows 0-7, k 0-7), (rows 8-15, k 0-7), (rows 0-7, k 8-15), (rows 8-15, k 8-15) =
// registers a0..a3.
__device__ __forceinline__ void load_a_fragment(uint32_t (&a)[4], const __nv_bfloat16* tile,
                                                int stride, int row0, int k0, int lane) {
  ldmatrix_x4(a, tile + (row0 + (lane & 15)) * stride + k0 + (lane >> 4) * 8);
}

// B fragments of two adjacent n8 tiles for one k16 step, from an (N, K) row-major tile (nn.Linear's
// layout is B column-major): matrices (n 0-7, k 0-7), (n 0-7, k 8-15), (n 8-15, k 0-7),
// (n 8-15, k 8-15), so r[0], r[1] are the first tile's b0, b1 and r[2], r[3] the second's.
__device__ __forceinline__ void load_b_pair(uint32_t (&r)[4], const __nv_bfloat16* tile, int stride,
                                            int n0, int k0, int lane) {
  const int m = lane >> 3;
  ldmatrix_x4(r, tile + (n0 + (m >> 1) * 8 + (lane & 7)) * stride + k0 + (m & 1) * 8);
}

// ---- mbarriers and bulk copies (sm_90): a ring of shared-memory slots filled by one thread ----
// Device code for compute capability 9.0 only: elsewhere these compile to nothing (callers are
// launched on sm_90 only).
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
#define RISKSTAR_HAS_BULK_COPY 1
#else
#define RISKSTAR_HAS_BULK_COPY 0
#endif

__device__ __forceinline__ uint32_t shared_address_of(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

// An mbarrier whose phase completes after `Arrivals` arrivals (and the bytes they expect).
template <uint32_t Arrivals>
__device__ __forceinline__ void mbarrier_init_count(uint64_t* bar) {
#if RISKSTAR_HAS_BULK_COPY
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;\n" ::"r"(shared_address_of(bar)),
               "n"(Arrivals)
               : "memory");
#else
  (void)bar;
#endif
}

__device__ __forceinline__ void mbarrier_arrive_here(uint64_t* bar) {
#if RISKSTAR_HAS_BULK_COPY
  asm volatile("mbarrier.arrive.shared::cta.b64 _, [%0];\n" ::"r"(shared_address_of(bar))
               : "memory");
#else
  (void)bar;
#endif
}

// Waits until the phase of parity `parity` of the mbarrier has completed.
__device__ __forceinline__ void mbarrier_wait_parity(uint64_t* bar, uint32_t parity) {
#if RISKSTAR_HAS_BULK_COPY
  asm volatile(
      "{\n"
      ".reg .pred ready;\n"
      "WAIT_PARITY:\n"
      "mbarrier.try_wait.parity.shared::cta.b64 ready, [%0], %1;\n"
      "@!ready bra WAIT_PARITY;\n"
      "}\n" ::"r"(shared_address_of(bar)),
      "r"(parity)
      : "memory");
#else
  (void)bar, (void)parity;
#endif
}

// This thread's arrival on the mbarrier, which also expects `bytes` more of asynchronous copies
// before its phase can complete.
__device__ __forceinline__ void arrive_expecting_bytes(uint64_t* bar, uint32_t bytes) {
#if RISKSTAR_HAS_BULK_COPY
  asm volatile("mbarrier.arrive.expect_tx.shared::cta.b64 _, [%0], %1;\n" ::"r"(
                   shared_address_of(bar)),
               "r"(bytes)
               : "memory");
#else
  (void)bar, (void)bytes;
#endif
}

// One bulk copy of `bytes` (a multiple of 16) global -> shared, counted by the mbarrier `bar`:
// the issuing thread arrives on it expecting the bytes, so its phase completes once they land.
__device__ __forceinline__ void bulk_copy_counted(void* destination, const void* source,
                                                  uint32_t bytes, uint64_t* bar) {
#if RISKSTAR_HAS_BULK_COPY
  const uint32_t bar_address = shared_address_of(bar);
  arrive_expecting_bytes(bar, bytes);
  asm volatile(
      "cp.async.bulk.shared::cluster.global.mbarrier::complete_tx::bytes [%0], [%1], %2, [%3];\n" ::"r"(
          shared_address_of(destination)),
      "l"(source), "r"(bytes), "r"(bar_address)
      : "memory");
#else
  (void)destination, (void)source, (void)bytes, (void)bar;
#endif
}

// Asks L2 to fetch `bytes` (a multiple of 16) from global memory ahead of their loads.
__device__ __forceinline__ void prefetch_to_l2(const void* source, uint32_t bytes) {
#if RISKSTAR_HAS_BULK_COPY
  asm volatile("cp.async.bulk.prefetch.L2.global [%0], %1;\n" ::"l"(source), "r"(bytes)
               : "memory");
#else
  (void)source, (void)bytes;
#endif
}

}  // namespace riskstar::cuda
