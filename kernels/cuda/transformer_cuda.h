// The whole transformer forward pass on the GPU from exported weights: the ops of kernels/cuda/ in
// sequence over chunks of the batch, float32 or bf16 (float32 accumulation), with the single-query
// path (copy in, forward, copy out) captured once in a CUDA graph and replayed.
// Plain C++ header: includable without nvcc.
#pragma once

#include <cstddef>
#include <memory>
#include <string>
#include <vector>

#include "kernels/transformer_config.h"

namespace riskstar {

enum class CudaPrecision { f32, bf16 };

const char* cuda_precision_name(CudaPrecision precision);

class CudaTransformer {
 public:
  // Copies the weights to the current GPU in `precision` (the float32 TransformerWeights are not
  // kept). max_chunk > 0 caps the queries per pass (the workspace grows with it) on one lane; 0
  // picks the lanes and the chunk (set_lanes). Throws InputError for a model the kernels do not
  // support (d_model > 1024, head width > 256) and std::runtime_error for a CUDA failure.
  CudaTransformer(const TransformerWeights& weights, CudaPrecision precision, int max_chunk = 0);
  ~CudaTransformer();
  CudaTransformer(const CudaTransformer&) = delete;
  CudaTransformer& operator=(const CudaTransformer&) = delete;

  const TransformerConfig& config() const;
  CudaPrecision precision() const;
  int max_chunk() const;

  // A batch runs in chunks of max_chunk() queries (the last one shorter) that go round lanes()
  // workspaces, each on its own stream (forked from stream() and joined back into it), so that
  // one chunk's kernels fill the tails of another's. With two lanes or more, a batch that one
  // pass holds but whose halves have at least 65,536 token rows (256 queries of 256 tokens) runs
  // as one chunk a lane (bench/HISTORY.md "v20": on an H100, 512 queries 0.8-9.2% faster, 4096
  // queries within 1%). An engine built without max_chunk has 2 lanes of the most queries that
  // fit the memory budget between them (at most 4096 each), or RISKSTAR_CUDA_CHUNK queries and
  // RISKSTAR_CUDA_LANES lanes; with max_chunk, one lane. Lanes past the first get their buffers
  // when a batch first needs them. set_lanes reallocates the workspaces: `chunk` queries a pass
  // (0: from the budget) on `lanes` lanes. Results do not depend on the lanes for the same cut;
  // they may on the cut (cuBLASLt picks its algorithm per shape).
  void set_lanes(int chunk, int lanes);
  int lanes() const;

  // End to end from host memory: risk (B, T), start (B), goal (B) -> out (B, T). B == 1 replays
  // the captured graph (H2D, forward, D2H); larger batches run chunk by chunk. Blocks until done.
  void forward(const float* risk, const int* start, const int* goal, int batch, float* out);

  // forward() of one query in two halves: begin copies the inputs (T risk values) to pinned
  // staging and launches the graph; finish waits and copies the T outputs to out. The host is
  // free in between (the search's CPU work overlaps the forward pass). One query in flight, and
  // no other call on this object until finish.
  void begin_single_query(const float* risk, int start, int goal);
  void finish_single_query(float* out);

  // The same on device pointers, enqueued on stream() without synchronising (benchmarks, and
  // callers that keep their queries on the GPU). Any batch >= 1.
  void forward_device(const float* risk, const int* start, const int* goal, int batch, float* out);

  // The cudaStream_t all work runs on.
  void* stream() const;
  void synchronize() const;

  // bf16 compact models (cell input, 256 tokens, d_model 128 or 256) run chunks of up to 8
  // queries as one fused whole-model kernel (kernels/cuda/fused_compact.cuh) where the device
  // supports it, and chunks of 9 to 16 where its 32-row variant runs them in one wave of
  // clusters (fused_kernel_applies). fused_kernel_active() says whether it is in use;
  // set_fused_kernel(false) keeps the per-op path (benchmarks and tests compare the two). On by
  // default for d_model 128 only: faster than the per-op path there and slower for compact-256
  // (bench/HISTORY.md, "v5 measured"); RISKSTAR_CUDA_FUSED=1 asks for it wherever it applies, =0
  // nowhere.
  void set_fused_kernel(bool enabled);
  bool fused_kernel_active() const;
  bool fused_kernel_applies(int chunk_queries) const;

  // The single query (forward at batch 1, begin/finish_single_query) can go to a resident copy
  // of the fused kernel instead of the one-node graph: launched at the first query, it waits on
  // a mailbox in mapped host memory, so that a query costs no launch (kernels/cuda/
  // fused_compact.cuh, FusedResident; the same table bit for bit). It applies where the fused
  // kernel runs the single query with 16 rows and 8 warps a block. While it waits it keeps 16
  // multiprocessors busy; it leaves after idle_us without a query (idle_us > 0 sets it; 0 keeps
  // the current one, from RISKSTAR_CUDA_RESIDENT_IDLE_US or 5,000), and the next query
  // launches it again. Anything that waits for the whole device meanwhile (cudaDeviceSynchronize,
  // cudaFree) waits for it to leave. Off by default; RISKSTAR_CUDA_RESIDENT=1 turns it on.
  // resident_single_query_active() says whether single queries take it now; resident_launches()
  // counts its launches (0 before the first query).
  void set_resident_single_query(bool enabled, long long idle_us = 0);
  bool resident_single_query_active() const;
  int resident_launches() const;

  // bf16 pre-norm models can keep the residual stream in bf16 on the per-op path, as PyTorch's
  // bf16 model does, instead of float32: the matmuls that add onto it (proj, fc2) write bf16
  // with the bias in bf16, the LayerNorms read it in bf16 (float32 statistics), and the pool sums
  // it in float32. It halves the stream's device-memory traffic (at compact-128 and 4096 queries,
  // about 3 of the roughly 9 GB a block moves: an estimate by bytes counted), at the cost of
  // rounding the stream to bf16 after every residual add. Chunks of up to 8 queries keep the
  // float32 stream, on every path (at one query the bf16 stream was no faster, bench/HISTORY.md
  // v14). On by default (default_bf16_residual: measured fastest on an H100, bench/HISTORY.md
  // v14); post-norm and float32 models ignore it. bf16_residual_active() says whether it is on.
  void set_bf16_residual(bool enabled);
  bool bf16_residual_active() const;
  // The stream a bf16 pre-norm model starts with: float32 where RISKSTAR_CUDA_RESIDUAL=float32,
  // else bf16.
  static bool default_bf16_residual();

  // Pre-norm models can end the per-op pass with one kernel: ln_f per row, the mean pool and the
  // head (kernels/cuda/pool_head.cuh), instead of ln_f over the whole stream in place and then
  // the pool reading it back. That saves a write and a read of the stream once
  // a pass (at compact-128 and 4096 queries, about 0.5 GB on the bf16 stream and 1 GB on the
  // float32 one: estimates by bytes counted) and two launches. It applies to chunks of more than
  // 8 queries, on either stream; at one query that kernel measured slower than the three it
  // merges (bench/HISTORY.md v5). On by default (default_fused_final_pool); post-norm models
  // ignore it.
  void set_fused_final_pool(bool enabled);
  bool fused_final_pool_active() const;
  // The end a model starts with: fused unless RISKSTAR_CUDA_FINAL_POOL=unfused.
  static bool default_fused_final_pool();

  // bf16 pre-norm models of d_model 128 or 256 (d_ff a multiple of 64) can run LN1 + QKV
  // and LN2 + fc1 of the bf16 stream's per-op pass as normed matmuls
  // (kernels/cuda/norm_matmul.cuh: the LayerNorm as the matmul's prologue, on warpgroup MMAs),
  // so that the normed rows never reach device memory: at compact-256 and 4096 queries about
  // 2.1 GB of the 14.2 GB a block moves (bytes counted). It needs a compute capability 9.0
  // device and a build with sm_90a; elsewhere set_norm_matmul(true) leaves it off. It is on by
  // default (default_norm_matmul; RISKSTAR_CUDA_NORM_MATMUL=0 turns it off): with the normed FFN
  // below, also the default, it does LN1 + QKV of chunks of 64 queries or more, and LN2 + fc1
  // only under 64, at d_model 128 alone (norm_matmul_applies; bench/HISTORY.md "v25e", "v27",
  // "v28"). Chunks of up to 8 queries keep the float32 stream, and so the LayerNorm kernels and
  // cuBLASLt.
  void set_norm_matmul(bool enabled);
  bool norm_matmul_active() const;
  static bool default_norm_matmul();

  // The same models can run each FFN sublayer of the bf16 stream's pass, for chunks of 64 queries
  // or more, as one kernel (kernels/cuda/norm_ffn.cuh: LN2, fc1, ReLU, fc2 and the residual add
  // on warpgroup MMAs), so that neither the normed rows nor the hidden activations reach device
  // memory (at compact-256 and 4096 queries the hidden is 2.1 GB written and read back a block).
  // Same device and build needs as the normed matmul; the weight images (2 C F bf16 a layer) are
  // made on the first set_norm_ffn(true). On by default (default_norm_ffn: on an H100 at 4096
  // queries 17% faster than the per-op FFN at compact-128 and 10% at compact-256, bench/HISTORY.md
  // "v28"); RISKSTAR_CUDA_NORM_FFN=0 turns it off.
  void set_norm_ffn(bool enabled);
  bool norm_ffn_active() const;
  static bool default_norm_ffn();

  // Whether a chunk of `chunk` queries (at most max_chunk) takes LN1 + QKV, and where the normed
  // FFN does not, LN2 + fc1, as normed matmuls; and whether it takes the normed FFN. Both need
  // the bf16 stream (chunks of more than 8 queries); the normed FFN needs chunks of 64 or more,
  // and at d_model 256 so does the normed matmul (a chunk of 32 queries ran 15% slower through
  // it than through the LayerNorm kernels + cuBLASLt on an H100, bench/HISTORY.md "v28").
  bool norm_matmul_applies(int chunk) const;
  bool norm_ffn_applies(int chunk) const;

  // bf16 models run the projections (QKV, proj, fc1, fc2) of the float32 stream's chunks (up to
  // 8 queries, the single-query graph among them) on the row-block matmul
  // (kernels/cuda/row_block_matmul.cuh: a block takes 64 rows and up to 128 output columns over
  // all of K) wherever it beats cuBLASLt on the shape: the first projection of each shape in the
  // process times both (cuda::row_block_matmul_choice) and every model keeps the answer. It needs
  // a compute capability 9.0 device and a build with sm_90a, and every width a multiple of 8;
  // elsewhere set_row_block_matmul(true) leaves it off. On by default (default_row_block_matmul;
  // RISKSTAR_CUDA_ROW_BLOCK_MATMUL=0 turns it off); row_block_matmul_applies says whether a chunk
  // of `chunk` queries may take it. A change drops the single-query graph (the next single query
  // captures it again).
  void set_row_block_matmul(bool enabled);
  bool row_block_matmul_active() const;
  bool row_block_matmul_applies(int chunk) const;
  static bool default_row_block_matmul();

  // Pre-norm bf16 models of d_model 128 or 256 can also run each block's proj with LN2, and its
  // fc2 with the next block's LN1 (after the last block, ln_f), as one kernel each on the same
  // chunks: a row-block matmul whose 64-row blocks take all d_model outputs, so that each row is
  // whole in its accumulators and the LayerNorm runs there (kernels/cuda/row_block_matmul.cuh,
  // launch_row_block_norm). In the single-query graph that takes the LayerNorm kernels out of the
  // chain of dependent launches: 8 of compact-256's 9, all but the first LN1. Same device rules as
  // the row-block matmul. Off by default until a GPU run has measured it (default_norm_epilogue:
  // RISKSTAR_CUDA_NORM_EPILOGUE=1 or =0 decides; bench/HISTORY.md "v36"); norm_epilogue_applies
  // says whether a chunk of `chunk` queries takes it. A change drops the single-query graph.
  void set_norm_epilogue(bool enabled);
  bool norm_epilogue_active() const;
  bool norm_epilogue_applies(int chunk) const;
  static bool default_norm_epilogue();

  // Where the fused whole-model kernel's time goes for one query: `runs` launches (after three
  // to warm up) of its stamped variant (kernels/cuda/fused_compact.cuh, fused_phase_names) on
  // device copies of the query. median_us[p]: phase p's median over the runs of its median over
  // the query's blocks. kernel_us: the median span from the first block's start to the last
  // block's end (the global timer); start_spread_us: the median time between the first and the
  // last block's start. out: the last run's table. names stays empty where the fused kernel is
  // not active or has no stamped variant for its shape (16 rows, 8 warps only).
  struct FusedPhaseProfile {
    std::vector<std::string> names;
    std::vector<double> median_us;
    double kernel_us = 0.0;
    double start_spread_us = 0.0;
    std::vector<float> out;
  };
  FusedPhaseProfile fused_phase_profile(const float* risk, int start, int goal, int runs);

  // Bytes of weights one forward pass reads from device memory (the batch-1 floor's numerator).
  std::size_t weight_bytes() const;
  // Matrix FLOPs of one query (the projections, the input matmul and attention's two products).
  double flops_per_query() const;

  // True when a CUDA device is usable (and cuBLASLt opens); otherwise false and *why is one line
  // saying why.
  static bool device_available(std::string* why);
  // "NVIDIA H100 80GB HBM3" for the current device.
  static std::string device_name();

  class Engine;  // the precision-specific implementation (transformer_cuda.cu)

 private:
  std::unique_ptr<Engine> engine_;
};

}  // namespace riskstar
