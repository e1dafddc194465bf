// Hopper's warpgroup matrix multiply (wgmma.mma_async, sm_90a only) for the kernels that use it
// (norm_matmul.cu, norm_ffn.cu, row_block_matmul.cu). Included from .cu files only. Where
// RISKSTAR_HAS_WGMMA is 0 (any target but sm_90a) the MMAs trap and the fences are empty; callers
// check availability on the host first.
//
// Conventions (PTX ISA, "Asynchronous Warpgroup Level Matrix Multiply-Accumulate"):
// - A warpgroup is 4 consecutive warps; warp w of it owns rows 16 w .. 16 w + 15 of the m64 tile.
// - Accumulators: per n8 tile j, the four floats d[j][0..3] of a lane 4 g + q sit at row g
//   (d[j][0], d[j][1]) and row g + 8 (d[j][2], d[j][3]), columns 8 j + 2 q and + 1: the mma.m16n8k16
//   C layout, n8 tile by n8 tile.
// - A in registers: the mma.m16n8k16 A fragment of the warp's 16 rows (a0: row g, k 2q; a1: row
//   g + 8; a2: row g, k 2q + 8; a3: row g + 8, k 2q + 8), so an accumulator pair of two adjacent n8
//   tiles, rounded to bf16, is the A operand of the next k16 step.
// - Operands in shared memory, K-major, no swizzle: 8 x 8 "core matrices" of 8 rows of 16
//   contiguous bytes (128 bytes each). The descriptor gives the byte distance between core
//   matrices adjacent along K (leading) and along M or N (stride).
#pragma once

#include <cuda_runtime.h>

#include <cstdint>

#if defined(__CUDA_ARCH_FEAT_SM90_ALL)
#define RISKSTAR_HAS_WGMMA 1
#else
#define RISKSTAR_HAS_WGMMA 0
#endif

namespace riskstar::cuda {

// Whether the current device is compute capability 9.0 and this binary holds the sm_90a code of
// the warpgroup kernels (norm_matmul.cu, norm_ffn.cu, row_block_matmul.cu). Answered once (a
// one-thread launch the first time), so call it before any graph capture.
bool wgmma_compiled_for_current_device();

// Element offset of (row, k) in a K-major tile of `rows` rows stored as core matrices: the 8 x 8
// matrix (row / 8, k / 8) is 64 contiguous elements (8 rows of 16 bytes), and the matrices of one
// k group follow each other along the rows. So the descriptor's stride (next 8 rows) is 128
// bytes and its leading offset (next 8 k) is rows * 16 bytes.
__host__ __device__ constexpr int core_matrix_offset(int row, int k, int rows) {
  return ((k >> 3) * (rows >> 3) + (row >> 3)) * 64 + (row & 7) * 8 + (k & 7);
}

// The shared-memory matrix descriptor: start address, leading (K) and stride (M/N) byte offsets,
// each in 16-byte units; base offset 0 and layout type 0 (no swizzle).
__device__ __forceinline__ uint64_t wgmma_descriptor(const void* shared, uint32_t leading_bytes,
                                                     uint32_t stride_bytes) {
  const auto address = static_cast<uint32_t>(__cvta_generic_to_shared(shared));
  return static_cast<uint64_t>((address >> 4) & 0x3FFFu) |
         (static_cast<uint64_t>((leading_bytes >> 4) & 0x3FFFu) << 16) |
         (static_cast<uint64_t>((stride_bytes >> 4) & 0x3FFFu) << 32);
}

// Orders this thread's earlier register and shared-memory accesses before the wgmma that follow.
__device__ __forceinline__ void wgmma_fence() {
#if RISKSTAR_HAS_WGMMA
  asm volatile("wgmma.fence.sync.aligned;\n" ::: "memory");
#endif
}

__device__ __forceinline__ void wgmma_commit() {
#if RISKSTAR_HAS_WGMMA
  asm volatile("wgmma.commit_group.sync.aligned;\n" ::: "memory");
#endif
}

// Waits until at most `Pending` committed groups of this warpgroup are still running.
template <int Pending>
__device__ __forceinline__ void wgmma_wait() {
#if RISKSTAR_HAS_WGMMA
  asm volatile("wgmma.wait_group.sync.aligned %0;\n" ::"n"(Pending) : "memory");
#endif
}

// Pins accumulator registers at this point of the program: reads after a wgmma_wait cannot be
// hoisted above it, and writes before a wgmma cannot sink below it.
template <int Tiles>
__device__ __forceinline__ void wgmma_pin(float (&d)[Tiles][4]) {
#pragma unroll
  for (int j = 0; j < Tiles; ++j)
#pragma unroll
    for (int e = 0; e < 4; ++e) asm volatile("" : "+f"(d[j][e])::"memory");
}

// setmaxnreg: the executing warpgroup's registers a thread, lowered or raised (the kernels with a
// producer warpgroup give its registers to the consumers).
template <int Registers>
__device__ __forceinline__ void lower_registers() {
#if RISKSTAR_HAS_WGMMA
  asm volatile("setmaxnreg.dec.sync.aligned.u32 %0;\n" ::"n"(Registers));
#endif
}
template <int Registers>
__device__ __forceinline__ void raise_registers() {
#if RISKSTAR_HAS_WGMMA
  asm volatile("setmaxnreg.inc.sync.aligned.u32 %0;\n" ::"n"(Registers));
#endif
}

// d (64 x 64, float32) = (accumulate ? d : 0) + A (64 x 16, shared) B (16 x 64, shared), bf16.
__device__ __forceinline__ void wgmma_m64n64k16_ss(float (&d)[8][4], uint64_t a, uint64_t b,
                                                   bool accumulate) {
#if RISKSTAR_HAS_WGMMA
  asm volatile(
      "{\n"
      ".reg .pred p;\n"
      "setp.ne.b32 p, %34, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 "
      "{%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, "
      "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, "
      "%32, %33, p, 1, 1, 0, 0;\n"
      "}\n"
      : "+f"(d[0][0]), "+f"(d[0][1]), "+f"(d[0][2]), "+f"(d[0][3]), "+f"(d[1][0]), "+f"(d[1][1]),
        "+f"(d[1][2]), "+f"(d[1][3]), "+f"(d[2][0]), "+f"(d[2][1]), "+f"(d[2][2]), "+f"(d[2][3]),
        "+f"(d[3][0]), "+f"(d[3][1]), "+f"(d[3][2]), "+f"(d[3][3]), "+f"(d[4][0]), "+f"(d[4][1]),
        "+f"(d[4][2]), "+f"(d[4][3]), "+f"(d[5][0]), "+f"(d[5][1]), "+f"(d[5][2]), "+f"(d[5][3]),
        "+f"(d[6][0]), "+f"(d[6][1]), "+f"(d[6][2]), "+f"(d[6][3]), "+f"(d[7][0]), "+f"(d[7][1]),
        "+f"(d[7][2]), "+f"(d[7][3])
      : "l"(a), "l"(b), "r"(static_cast<int>(accumulate)));
#else
  (void)d, (void)a, (void)b, (void)accumulate;
  __trap();
#endif
}

// d (64 x 64, float32) = (accumulate ? d : 0) + A (64 x 16, registers) B (16 x 64, shared), bf16.
__device__ __forceinline__ void wgmma_m64n64k16_rs(float (&d)[8][4], const uint32_t (&a)[4],
                                                   uint64_t b, bool accumulate) {
#if RISKSTAR_HAS_WGMMA
  asm volatile(
      "{\n"
      ".reg .pred p;\n"
      "setp.ne.b32 p, %37, 0;\n"
      "wgmma.mma_async.sync.aligned.m64n64k16.f32.bf16.bf16 "
      "{%0, %1, %2, %3, %4, %5, %6, %7, %8, %9, %10, %11, %12, %13, %14, %15, "
      "%16, %17, %18, %19, %20, %21, %22, %23, %24, %25, %26, %27, %28, %29, %30, %31}, "
      "{%32, %33, %34, %35}, %36, p, 1, 1, 0;\n"
      "}\n"
      : "+f"(d[0][0]), "+f"(d[0][1]), "+f"(d[0][2]), "+f"(d[0][3]), "+f"(d[1][0]), "+f"(d[1][1]),
        "+f"(d[1][2]), "+f"(d[1][3]), "+f"(d[2][0]), "+f"(d[2][1]), "+f"(d[2][2]), "+f"(d[2][3]),
        "+f"(d[3][0]), "+f"(d[3][1]), "+f"(d[3][2]), "+f"(d[3][3]), "+f"(d[4][0]), "+f"(d[4][1]),
        "+f"(d[4][2]), "+f"(d[4][3]), "+f"(d[5][0]), "+f"(d[5][1]), "+f"(d[5][2]), "+f"(d[5][3]),
        "+f"(d[6][0]), "+f"(d[6][1]), "+f"(d[6][2]), "+f"(d[6][3]), "+f"(d[7][0]), "+f"(d[7][1]),
        "+f"(d[7][2]), "+f"(d[7][3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "l"(b), "r"(static_cast<int>(accumulate)));
#else
  (void)d, (void)a, (void)b, (void)accumulate;
  __trap();
#endif
}


}  // namespace riskstar::cuda
