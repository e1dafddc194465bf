// The projections of a small batch (a few hundred token rows) on warpgroup MMAs (sm_90a):
//   out = epilogue(in weight^T + bias)  or  out += in weight^T + bias  (float32, the residual add),
// the same contract as LtGemm::run for bf16 operands. Each block owns 64 rows and `columns`
// output columns over the whole of K, so there are no partial sums to exchange, and the epilogue
// works from the accumulators. Both operands arrive by tensor-memory-accelerator copies (128-byte
// swizzle, out-of-range rows and channels read as zeros), the weight's first boxes ahead of the
// previous kernel's end where launches are dependent (dependent_launch.h). It beats cuBLASLt at
// d_model 256 and loses at the paper's widths (bench/HISTORY.md "v31"), so the engine takes it
// per shape where a timing says it wins (row_block_matmul_choice). A split along K over a
// cluster (v30) spent as long exchanging its partial sums as multiplying and is gone (8e294d8
// holds it). Pairs with cpu_ops::linear and cpu_ops::linear_relu (and x + linear for
// the residual add).
#pragma once

#include <cuda_runtime.h>

#include <string>

#include "kernels/cuda/gemm.cuh"

namespace riskstar::cuda {

struct RowBlockMatmulArgs {
  const void* in = nullptr;      // (rows, in_features) bf16, row-major
  const void* weight = nullptr;  // (out_features, in_features) bf16: nn.Linear's layout
  const void* bias = nullptr;    // (out_features) of out_type, or nullptr (GemmEpilogue::none)
  void* out = nullptr;           // (rows, out_features) of out_type
  int rows = 0, in_features = 0, out_features = 0;
  ElementType out_type = ElementType::bf16;
  GemmEpilogue epilogue = GemmEpilogue::bias;
  bool accumulate = false;  // out += ..., float32 output only
  // The tile width (16 to 128, multiples of 16); 0 takes row_block_matmul_columns's pick.
  int columns = 0;
};

// Whether the kernel runs this shape here: in and out features multiples of 8, a compute
// capability 9.0 device and a binary built with sm_90a. Otherwise false, with *why saying which
// rule failed. Answers the device question once: call it before any graph capture.
bool row_block_matmul_supports(int in_features, int out_features, std::string* why = nullptr);

// Enqueues the matmul on `stream` (capturable once the first launch of a width has set its
// kernel's attributes). Throws std::invalid_argument for a shape or device
// row_block_matmul_supports refuses, a width it has no tile for, a missing or misaligned operand,
// or accumulate / ReLU with the wrong output type.
void launch_row_block_matmul(const RowBlockMatmulArgs& args, cudaStream_t stream);

// Its tile width for this shape on this device: the one whose busiest multiprocessor reads the
// fewest operand rows (64 + columns a block), one wave where it can.
int row_block_matmul_columns(int rows, int out_features);

// The tile width that runs this projection (args as for launch_row_block_matmul; columns and out
// ignored) in the least device time on this device, or 0 where `lt` (cuBLASLt, its tuned pick,
// on `lt_workspace` as in LtGemm::run) runs it faster than every width. The first call for a
// shape times cuBLASLt and each width, as CUDA graphs of launches on a stream of its own once
// `stream` has drained, into scratch memory (not capturable); every later call in the process,
// whichever model makes it, gets the same answer, so a model built twice runs the same kernels
// (float32 outputs repeat bit for bit). RISKSTAR_LT_REPORT=1 prints each choice on stderr.
int row_block_matmul_choice(const RowBlockMatmulArgs& args, LtGemm& lt, void* lt_workspace,
                            cudaStream_t stream);

// x += in weight^T + bias, then LN(x) (gamma, beta, eps) into `normed` as bf16 (the next
// matmul's operand: LN2 after the attention projection, the next block's LN1 after fc2) or, where
// normed is null, into x itself (ln_f before the pool). One block a 64-row block over all
// `channels` outputs (d_model 128 or 256), so that the LayerNorm runs on the accumulators and no
// LayerNorm kernel follows. Pairs with x + cpu_ops::linear, then cpu_ops::layernorm.
struct RowBlockNormArgs {
  const void* in = nullptr;      // (rows, in_features) bf16, row-major
  const void* weight = nullptr;  // (channels, in_features) bf16: nn.Linear's layout
  const float* bias = nullptr;   // (channels)
  float* x = nullptr;            // (rows, channels) float32, read and written
  const float* gamma = nullptr;  // (channels): the LayerNorm's weight
  const float* beta = nullptr;   // (channels): its bias
  float eps = 1e-5f;
  void* normed = nullptr;        // (rows, channels) bf16, or nullptr: LN(x) replaces x
  int rows = 0, in_features = 0, channels = 0;
};

// Whether it runs this shape here: row_block_matmul_supports's rules, and channels 128 or 256.
bool row_block_norm_supports(int in_features, int channels, std::string* why = nullptr);

// Enqueues it on `stream` (capturable once the first launch of a width has set its kernel's
// attributes). Throws std::invalid_argument for a shape row_block_norm_supports refuses or a
// missing or misaligned operand.
void launch_row_block_norm(const RowBlockNormArgs& args, cudaStream_t stream);

}  // namespace riskstar::cuda
