// The whole compact model (cell input, T = 256 tokens, d_model 128 or 256) in one kernel launch
// for small batches, bf16 operands with float32 accumulation: one thread-block cluster per query,
// each block owning 16 (or 32) token rows from the input stage to its share of the head. Only K
// and V cross blocks (through L2, one cluster barrier per layer); the mean-pool meets in
// distributed shared memory. Needs compute capability 9.0 (clusters). Pairs with
// cpu_ops::forward_reference; CudaTransformer uses it for bf16 batches of 1..kFusedMaxBatch.
#pragma once

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <cstddef>
#include <string>
#include <vector>

#include "kernels/transformer_config.h"

namespace riskstar::cuda {

// Queries per launch the engine sends (any count runs): up to kFusedAnyWavesBatch in any number
// of waves of clusters, and up to kFusedMaxBatch where the 32-row kernel's clusters of 8 run
// them in one wave (12 of them on the H100s of bench/HISTORY.md "v32"; CudaTransformer's
// fused_kernel_applies).
constexpr int kFusedAnyWavesBatch = 8;
constexpr int kFusedMaxBatch = 16;

// One block's small parameters, host pointers, for append_fused_layer_params.
struct FusedLayerParams {
  const float* ln1_weight;
  const float* ln1_bias;
  const float* ln2_weight;
  const float* ln2_bias;
  const float* proj_bias;            // (C)
  const float* fc2_bias;             // (C)
  const __nv_bfloat16* qkv_bias;     // (3C)
  const __nv_bfloat16* fc1_bias;     // (F)
};

// Bytes of one block's parameters as the kernel stages them: the six float32 vectors of C, then
// the bf16 biases of QKV (3C) and fc1 (F); a multiple of 16 for the C and F the kernel takes.
__host__ __device__ constexpr int fused_layer_params_bytes(int C, int F) {
  return 6 * C * 4 + (3 * C + F) * 2;
}

// Device pointers of the whole model, passed by value to the kernel.
struct FusedModel {
  int channels = 0;  // C
  int heads = 0;     // H
  int d_ff = 0;      // F
  int layers = 0;    // L
  int rows_per_block = 0;  // M: 16 (a cluster of 16 blocks) or 32 (a cluster of 8); 0: unset
  int warps = 8;           // per block: 8, or 16 at 16 rows (fused_warps_per_block)
  bool pre_norm = true;
  // The weight ring: every block matrix in the order the kernel uses them (per block QKV, proj,
  // fc1, fc2), packed by append_fused_weight_stream, streamed through ring_slots (fused_ring_slots)
  // shared-memory slots of one chunk each by bulk copies.
  const __nv_bfloat16* weight_stream = nullptr;
  int weight_chunks = 0;
  int ring_slots = 0;
  // The blocks' small parameters, append_fused_layer_params for each block in order.
  const unsigned char* layer_params = nullptr;
  float eps = 1e-5f;
  float output_scale = 1.0f;
  float output_offset = 0.0f;
  const float* input_weight = nullptr;        // (C, 2)
  const float* input_bias = nullptr;          // (C)
  const float* start_embedding = nullptr;     // (T, C)
  const float* goal_embedding = nullptr;      // (T, C)
  const float* position_embedding = nullptr;  // (T, C)
  const float* final_norm_weight = nullptr;  // pre-norm ln_f
  const float* final_norm_bias = nullptr;
  const __nv_bfloat16* head_weight = nullptr;  // (T, C)
  const float* head_bias = nullptr;            // (T)
  __nv_bfloat16* kv_scratch = nullptr;  // fused_scratch_elements(C, batch) values
  // Set only to profile (16 rows, 8 warps): the kernel's stamped variant writes
  // fused_stamp_values(layers) values for every block of the grid, block-major.
  long long* phase_clock = nullptr;
};

// The phase profile. The stamped kernel is the plain one with thread 0 of each block writing its
// SM clock (clock64) when the block starts and when each of the fused_phase_names(layers) phases
// ends (after the barrier that closes it, so a phase is the block's, not one warp's), then the
// global timer (ns) at start and end, from which the clock's rate follows.
__host__ __device__ constexpr int fused_stamp_values(int layers) { return (2 + 9 * layers + 3) + 2; }
std::vector<std::string> fused_phase_names(int layers);

// The weight ring's unit: 128 output columns (8 strips x 16) by 128 of the contraction, 32 KB.
constexpr int kFusedChunkElements = 128 * 128;

// Appends the (N, K) row-major matrix `weight` (N and K multiples of 128) to `stream` in the
// order the ring consumes it: for each group of 128 output columns, for each 128-wide slice of
// the contraction, one chunk in which warp w's 4 KB holds its 16 columns as mma.m16n8k16 B
// fragments, lane order (per 32-wide k step c and 8-column tile t, lane (g, q) has column
// 16 w + 8 t + g, k 32 c + 8 q .. + 7), so a warp reads its fragments as 512 contiguous bytes.
void append_fused_weight_stream(const __nv_bfloat16* weight, int N, int K,
                                std::vector<__nv_bfloat16>& stream);

// Appends one block's parameters to `stream` (fused_layer_params_bytes(C, F) bytes).
void append_fused_layer_params(const FusedLayerParams& layer, int C, int F,
                               std::vector<unsigned char>& stream);

// The rows per block (16 or 32) the fused kernel runs this config with on the current device, or
// 0 with *why saying what it lacks (the engine then keeps the per-op path). Sets the kernel's
// attributes, so call it before any capture.
int fused_rows_per_block(const TransformerConfig& config, std::string* why);

// The warps per block the kernel runs this config with at these rows: 16 where asked for
// (set_fused_warps(16), or RISKSTAR_FUSED_WARPS=16 at start-up) and that variant fits (16 rows
// only), else 8. The 16-warp blocks split each matmul's contraction between two warps a strip,
// which was meant to halve a warp's serial chain; on an H200 the hand-off's extra instructions
// ate the gain (compact-128 batch 1: 60.2 against 59.9 us; bench/HISTORY.md "v9 and v10
// measured"), so 8 stays the default. Sets the kernel's attributes, so call it before any capture.
int fused_warps_per_block(const TransformerConfig& config, int rows_per_block);
int set_fused_warps(int warps);  // 16, else 8, for models prepared afterwards; returns the old one

// How many clusters of the (rows, warps) variant run at once on the current device (one query
// each), 0 where the variant does not fit. Sets the kernel's attributes, so call it before any
// capture.
int fused_clusters_per_wave(const TransformerConfig& config, int rows_per_block, int warps);

// The rows per block for a launch of `batch` queries, given how many clusters of the 16-row and
// of the 32-row kernel (8 warps) run at once (0: that variant is not available): 32 rows where
// they take fewer waves of clusters, weighed by the 32-row kernel's cost a wave (1.41 times the
// 16-row one's at one query on an H100: 72.2 against 51.0 us, bench/HISTORY.md "v32"), else 16.
// So at 8 queries, which an H100 cannot run as 8 clusters of 16 at once, the launch takes 8
// clusters of 8 in one wave (72.6 against 95.8 us).
int fused_rows_for_batch(int batch, int clusters_of_16, int clusters_of_32);

// The ring slots the kernel gets for this config on the current device (2 or more wherever
// fused_rows_per_block and fused_warps_per_block chose these rows and warps).
int fused_ring_slots(const TransformerConfig& config, int rows_per_block, int warps);

// bf16 values of K/V scratch for `batch` queries per launch.
std::size_t fused_scratch_elements(int channels, int batch);

// risk (B, T), start (B), goal (B) -> out (B, T), all device pointers; model.kv_scratch must hold
// fused_scratch_elements(C, batch). Enqueued on `stream` (capturable). False when the launch was
// refused (say, the cluster does not fit next to other work): nothing ran, the caller falls back.
bool launch_fused_forward(const FusedModel& model, const float* risk, const int* start,
                          const int* goal, int batch, float* out, cudaStream_t stream);

// The resident kernel's mailbox: device pointers into mapped host memory (FusedResident). Every
// word carries the number of the query it belongs to in its upper 32 bits.
struct FusedMailbox {
  const unsigned long long* in = nullptr;  // T risk values (bits), then start | goal << 16
  unsigned long long* out = nullptr;       // T table values (bits)
  const int* stop = nullptr;               // nonzero: leave at the next wait
  int* exited = nullptr;                   // set to `launch` as the kernel leaves
  int launch = 0;
  int served = 0;            // the last query answered before this launch: it waits for served + 1
  long long idle_ns = 0;     // leave after waiting this long for a query
};

// One query at a time through a resident copy of the fused kernel (16 rows and 8 warps a block:
// one cluster of 16 blocks): launched once, it waits in a loop on a mailbox in mapped host
// memory, so that a query costs no launch. Measured against the one-node graph of the same
// kernel in bench/HISTORY.md "v34". It keeps its 16 multiprocessors busy while it waits, and
// leaves after idle_us without a query (or at stop()); the next query launches it again. Any
// work that waits for the whole device meanwhile (cudaDeviceSynchronize, cudaFree) waits until
// it has left, so at most idle_us. Not thread-safe; one query in flight: begin, then finish.
class FusedResident {
 public:
  // model: a 16-row, 8-warp model of fused_rows_per_block's (the kernel gets its own K/V
  // scratch). Throws std::runtime_error where the resident kernel cannot run it
  // (fused_resident_supports) or on a CUDA failure.
  FusedResident(const FusedModel& model, long long idle_us);
  ~FusedResident();
  FusedResident(const FusedResident&) = delete;
  FusedResident& operator=(const FusedResident&) = delete;

  // risk (T values), start and goal (cells in [0, T)) from host memory; launches the kernel if
  // it is not running. Throws std::invalid_argument for a cell off the grid.
  void begin(const float* risk, int start, int goal);
  // Waits for the table (T values) and copies it to out. Throws std::runtime_error on a CUDA
  // error, or after 10 s without an answer.
  void finish(float* out);
  // Tells the kernel to leave and waits until it has (no-op where it is not running).
  void stop();
  int launches() const { return launches_; }  // kernel launches so far

 private:
  void launch();
  bool has_exited() const;  // the running kernel has left (idle, or told to stop)
  void reap();              // waits for the kernel that has left to finish

  FusedModel model_;
  long long idle_ns_;
  int shared_ = 0;
  cudaStream_t stream_ = nullptr;
  unsigned char* host_ = nullptr;  // the mailbox (mapped pinned memory)
  FusedMailbox device_{};          // its device view
  __nv_bfloat16* scratch_ = nullptr;
  int served_ = 0, launches_ = 0;
  bool running_ = false, in_flight_ = false;
};

// Whether FusedResident runs this model (16 rows and 8 warps a block, a resident variant for its
// width and head width, and the cluster fits on this device).
bool fused_resident_supports(const FusedModel& model);

}  // namespace riskstar::cuda
