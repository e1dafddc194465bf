// Shared-memory staging helpers of the tensor-core kernels (row_gemm.cu, fused_ffn.cu): 16-byte
// cp.async copies with their group bookkeeping, and ldmatrix.x4 fragment loads. Included from .cu
// files only. (attention.cu keeps its own variants: a predicated copy, and a commit whose machine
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

// Four 8 x 8 bf16 matrices; lanes 8i..8i+7 give the row addresses of matrix i, and each lane gets
// (row lane / 4, columns 2 (lane % 4), +1) of every matrix: the mma.m16n8k16 fragment layout.
__device__ __forceinline__ void ldmatrix_x4(uint32_t (&r)[4], const __nv_bfloat16* row) {
  const unsigned address = static_cast<unsigned>(__cvta_generic_to_shared(row));
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0, %1, %2, %3}, [%4];\n"
               : "=r"(r[0]), "=r"(r[1]), "=r"(r[2]), "=r"(r[3])
               : "r"(address));
}

}  // namespace riskstar::cuda
