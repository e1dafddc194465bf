// The projections of a small batch (a few hundred token rows) on warpgroup MMAs, split along K
// over a thread-block cluster (sm_90a):
//   out = epilogue(in weight^T + bias)  or  out += in weight^T + bias  (float32, the residual add),
// the same contract as LtGemm::run for bf16 operands. At one query of the paper configuration
// (256 rows) cuBLASLt's matmuls moved their weights at a sixth of the card's memory rate
// (bench/HISTORY.md v29, call 5): a few dozen output tiles for 132 multiprocessors. Here each
// output tile (256 rows x 64 columns) is a cluster of up to 8 blocks, each taking a share of K;
// the partial sums meet in distributed shared memory, each block adding up its share of the
// tile's rows over the cluster's blocks in rank order (no atomics: repeated runs are
// bit-identical). Both operands arrive by tensor-memory-accelerator copies (128-byte swizzle,
// out-of-range rows and channels read as zeros), the weight's ahead of the previous kernel's end
// where launches are dependent (dependent_launch.h). So far slower than cuBLASLt where it
// matters (the single-query graphs, bench/HISTORY.md "v30"), so the engine takes it only when
// asked (CudaTransformer::set_cluster_matmul). Its phases, measured (bench/HISTORY.md "v31"): half
// a block's time came after its products, in the partial sums' round trip.
// The row-block matmul below has the same contract and no split along K (no partial sums); the
// engine takes it per shape where it beats cuBLASLt (row_block_matmul_choice).
// Both pair with cpu_ops::linear and cpu_ops::linear_relu (and x + linear for the residual add).
#pragma once

#include <cuda_runtime.h>

#include <string>

#include "kernels/cuda/gemm.cuh"

namespace riskstar::cuda {

struct ClusterMatmulArgs {
  const void* in = nullptr;      // (rows, in_features) bf16, row-major
  const void* weight = nullptr;  // (out_features, in_features) bf16: nn.Linear's layout
  const void* bias = nullptr;    // (out_features) of out_type, or nullptr (GemmEpilogue::none)
  void* out = nullptr;           // (rows, out_features) of out_type
  int rows = 0, in_features = 0, out_features = 0;
  ElementType out_type = ElementType::bf16;
  GemmEpilogue epilogue = GemmEpilogue::bias;
  bool accumulate = false;  // out += ..., float32 output only
  // Blocks along K each tile's cluster gets, 1 to 8 and at most the K steps (64 channels each);
  // 0 takes cluster_matmul_split's pick. Other splits add the same products in other groupings.
  int split = 0;
  // The row-block matmul's tile width (16 to 128, multiples of 16); 0 takes
  // row_block_matmul_columns's pick. The cluster matmul ignores it.
  int columns = 0;
  // Profiling (bench/profile_cluster_matmul.cpp): where not null, kClusterMatmulStamps values a
  // block, in block order (x fastest): see ClusterMatmulStamp.
  long long* phase_stamps = nullptr;
};

// What a block records in ClusterMatmulArgs::phase_stamps: the global timer (ns) at its start
// and end, and the multiprocessor's clock at its start and at each point of its pass.
enum ClusterMatmulStamp : int {
  kStampStartNs,        // %globaltimer, thread 0, on entry
  kStampStartClock,     // clock64, thread 0, on entry
  kStampCopiesIssued,   // the producer has issued the ring's first fill (after the grid wait)
  kStampFirstData,      // consumer warp 0 has the first K step's operands
  kStampProductsDone,   // consumer warp 0's products are done
  kStampPartialsMet,    // thread 0 is past the first cluster barrier (every partial tile written)
  kStampEpilogueDone,   // thread 0 has stored its outputs
  kStampEndClock,       // thread 0 is past the second cluster barrier
  kStampEndNs,          // %globaltimer there
  kClusterMatmulStamps
};

// Whether the kernel runs this shape here: in and out features multiples of 8, a compute
// capability 9.0 device and a binary built with sm_90a. Otherwise false, with *why saying which
// rule failed. Answers the device question once: call it before any graph capture.
bool cluster_matmul_supports(int in_features, int out_features, std::string* why = nullptr);

// The blocks along K each output tile's cluster gets (1 to 8) for this shape on this device.
int cluster_matmul_split(int rows, int in_features, int out_features);

// Enqueues the matmul on `stream` (capturable once the first launch has set the kernel's
// attributes). Throws std::invalid_argument for a shape or device cluster_matmul_supports refuses,
// a missing or misaligned operand, or accumulate / ReLU with the wrong output type.
void launch_cluster_matmul(const ClusterMatmulArgs& args, cudaStream_t stream);

// The row-block matmul: the same contract (ClusterMatmulArgs, split 0 and no stamps) without a
// split along K. Each block owns 64 rows and `columns` output columns over all of K, so there
// are no partial sums to exchange; the epilogue works from the accumulators. Same device rule as
// cluster_matmul_supports.
void launch_row_block_matmul(const ClusterMatmulArgs& args, cudaStream_t stream);

// Its tile width for this shape on this device: the one whose busiest multiprocessor reads the
// fewest operand rows (64 + columns a block), one wave where it can.
int row_block_matmul_columns(int rows, int out_features);

// The row-block matmul's tile width that runs this projection (args as for
// launch_row_block_matmul; columns and out ignored) in the least device time on this device, or
// 0 where `lt` (cuBLASLt, its tuned pick, on `lt_workspace` as in LtGemm::run) runs it faster
// than every width. The first call for a shape times cuBLASLt and each width, as CUDA graphs of
// launches on a stream of its own once `stream` has drained, into scratch memory (not
// capturable); every later call in the process, whichever model makes it, gets the same answer,
// so a model built twice runs the same kernels (float32 outputs repeat bit for bit).
// RISKSTAR_LT_REPORT=1 prints each choice on stderr.
int row_block_matmul_choice(const ClusterMatmulArgs& args, LtGemm& lt, void* lt_workspace,
                            cudaStream_t stream);

}  // namespace riskstar::cuda
