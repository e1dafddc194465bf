// A bf16 tensor-core matmul for the few-row projections of small batches (up to 2048 rows: 8
// queries of 256 tokens), out (rows, N) = in (rows, K) weight (N, K)^T [+ bias] [ReLU] [+= out],
// the shapes where cuBLASLt's large tiles leave most multiprocessors idle (at one query of the
// paper's configuration its matmuls move their weights at about 0.55 TB/s). Each block takes a
// 128-row x NT-column tile (NT 32 or 64) and a share of the contraction; on sm_90 the blocks that
// share a tile form a cluster and add their partial sums in distributed shared memory, in a
// fixed order. LtGemm times these variants beside its cuBLASLt candidates and keeps the fastest
// (gemm.cuh). Pairs with cpu_ops::linear and cpu_ops::linear_relu.
#pragma once

#include <cuda_runtime.h>

#include <vector>

#include "kernels/cuda/gemm.cuh"

namespace riskstar::cuda {

struct SkinnyVariant {
  int n_tile = 0;  // 32 or 64 output columns a block
  int split = 1;   // blocks (a cluster, sm_90) sharing a tile's contraction: 1, 2 or 4
};

// The variants that can run this shape on the current device, best guess first; empty where the
// kernel does not take it (in_type float32, rows outside 1..2048, K or N not a multiple of 32, a
// pointer not 16-byte aligned, compute capability below 8.0).
std::vector<SkinnyVariant> skinny_gemm_variants(ElementType in_type, int rows, int in_features,
                                                int out_features, const void* in,
                                                const void* weight, const void* out);

// Enqueues the product on `stream` (capturable): in and weight bf16, out and bias of out_type
// (bias nullptr with GemmEpilogue::none); accumulate: out += product [+ bias]. Float32
// accumulation; every output element is summed in a fixed order, so runs repeat bit for bit.
void launch_skinny_gemm(const SkinnyVariant& variant, ElementType out_type, const void* in,
                        const void* weight, const void* bias, void* out, int rows,
                        int in_features, int out_features, GemmEpilogue epilogue, bool accumulate,
                        cudaStream_t stream);

}  // namespace riskstar::cuda
