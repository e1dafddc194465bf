// CudaTransformer (transformer_cuda.h) and the CUDA inference backend of learned_heuristic.h.
#include "kernels/cuda/transformer_cuda.h"

#include <cuda_bf16.h>
#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <initializer_list>
#include <map>
#include <tuple>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "engine/errors.h"
#include "kernels/cuda/attention.cuh"
#include "kernels/cuda/batch_cut.h"
#include "kernels/cuda/cublas_lt.h"
#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/fused_compact.cuh"
#include "kernels/cuda/gemm.cuh"
#include "kernels/cuda/input_stage.cuh"
#include "kernels/cuda/layernorm.cuh"
#include "kernels/cuda/norm_ffn.cuh"
#include "kernels/cuda/norm_matmul.cuh"
#include "kernels/cuda/pool_head.cuh"
#include "kernels/cuda/row_block_matmul.cuh"
#include "kernels/learned_heuristic.h"
#include "kernels/safetensors.h"

namespace riskstar {

using cuda::DeviceBuffer;
using cuda::PinnedBuffer;

const char* cuda_precision_name(CudaPrecision precision) {
  return precision == CudaPrecision::bf16 ? "bf16" : "float32";
}

class CudaTransformer::Engine {
 public:
  virtual ~Engine() = default;
  virtual void forward(const float* risk, const int* start, const int* goal, int batch,
                       float* out) = 0;
  virtual void forward_device(const float* risk, const int* start, const int* goal, int batch,
                              float* out) = 0;
  virtual void begin_single_query(const float* risk, int start, int goal) = 0;
  virtual void finish_single_query(float* out) = 0;
  virtual cudaStream_t stream() const = 0;
  virtual std::size_t weight_bytes() const = 0;
  virtual const TransformerConfig& config() const = 0;
  virtual CudaPrecision precision() const = 0;
  virtual int max_chunk() const = 0;
  virtual void set_lanes(int chunk, int lanes) = 0;
  virtual int lanes() const = 0;
  virtual void set_fused_kernel(bool enabled) = 0;
  virtual bool fused_kernel_active() const = 0;
  virtual bool fused_kernel_applies(int count) const = 0;
  virtual void set_resident_single_query(bool enabled, long long idle_us) = 0;
  virtual bool resident_single_query_active() const = 0;
  virtual int resident_launches() const = 0;
  virtual void set_bf16_residual(bool enabled) = 0;
  virtual bool bf16_residual_active() const = 0;
  virtual void set_fused_final_pool(bool enabled) = 0;
  virtual bool fused_final_pool_active() const = 0;
  virtual void set_norm_matmul(bool enabled) = 0;
  virtual bool norm_matmul_active() const = 0;
  virtual void set_norm_ffn(bool enabled) = 0;
  virtual bool norm_ffn_active() const = 0;
  virtual bool norm_matmul_applies(int count) const = 0;
  virtual bool norm_ffn_applies(int count) const = 0;
  virtual void set_row_block_matmul(bool enabled) = 0;
  virtual bool row_block_matmul_active() const = 0;
  virtual bool row_block_matmul_applies(int count) const = 0;
  virtual void set_norm_epilogue(bool enabled) = 0;
  virtual bool norm_epilogue_active() const = 0;
  virtual bool norm_epilogue_applies(int count) const = 0;
  virtual FusedPhaseProfile fused_phase_profile(const float* risk, int start, int goal,
                                                int runs) = 0;
};

namespace {

using FusedPhaseProfile = CudaTransformer::FusedPhaseProfile;

std::string size_text(const TransformerConfig& c) {
  return "d_model " + std::to_string(c.d_model) + ", " + std::to_string(c.n_heads) + " heads";
}

// Why the CUDA kernels cannot run this model (empty when they can).
std::string unsupported_reason(const TransformerConfig& config, const std::string& source) {
  const std::string where = source.empty() ? std::string("model") : source;
  if (config.d_model > 1024)
    return where + ": " + size_text(config) + ": the CUDA kernels support d_model up to 1024";
  if (config.head_dim() > 256)
    return where + ": " + size_text(config) + " give head width " +
           std::to_string(config.head_dim()) + "; the CUDA kernels support up to 256";
  return {};
}

void check_supported(const TransformerConfig& config, const std::string& source) {
  const std::string reason = unsupported_reason(config, source);
  if (!reason.empty()) throw InputError(reason + "; run with --device cpu");
}

template <typename Scalar>
constexpr cuda::ElementType element_type() {
  return std::is_same_v<Scalar, float> ? cuda::ElementType::f32 : cuda::ElementType::bf16;
}

// Host float32 values -> a device array of Scalar (bf16 rounded to nearest even).
template <typename Scalar>
DeviceBuffer<Scalar> upload_as(const std::vector<float>& values) {
  DeviceBuffer<Scalar> buffer;
  if constexpr (std::is_same_v<Scalar, float>) {
    buffer.upload(values.data(), values.size());
  } else {
    std::vector<std::uint16_t> bits(values.size());
    for (std::size_t i = 0; i < values.size(); ++i) bits[i] = float_to_bf16(values[i]);
    buffer.resize(values.size());
    if (!bits.empty())
      CUDA_CHECK(cudaMemcpy(buffer.get(), bits.data(), bits.size() * sizeof(std::uint16_t),
                            cudaMemcpyHostToDevice));
  }
  return buffer;
}

// Queries per pass that count as a small batch (1..8: 256..2048 rows, where launches dominate):
// they keep the float32 stream and the unfused end of the pass (bench/HISTORY.md v5, v14).
constexpr int kSmallBatchMax = 8;

// The least queries a chunk for the normed FFN (set_norm_ffn): 16,384 rows, 128 of its 128-row
// tiles, about one a multiprocessor; smaller chunks keep the per-op FFN.
constexpr int kNormFfnMinBatch = 64;

// The least d_model at which the normed matmul (set_norm_matmul) also needs chunks of
// kNormFfnMinBatch queries: each of its blocks takes every output column of a 128-row tile, so
// a chunk of 32 queries fills 64 multiprocessors of an H100's 132. At d_model 256 that chunk
// ran 15% slower than the LayerNorm kernels + cuBLASLt (370 against 322 us); at d_model 128 it
// stayed 10% faster (154 against 171 us; bench/HISTORY.md "v28", session 41).
constexpr int kNormMatmulWideChannels = 256;

// Lanes of an engine built without a chunk (RISKSTAR_CUDA_LANES overrides).
constexpr int kDefaultLanes = 2;

template <typename Scalar>
class EngineImpl final : public CudaTransformer::Engine {
 public:
  EngineImpl(const TransformerWeights& weights, int max_chunk) : config_(weights.config) {
    check_supported(config_, weights.source);
    const int T = config_.tokens();
    const int C = config_.d_model;
    const int F = config_.d_ff;
    auto tensor = [&](const std::string& name) -> const std::vector<float>& {
      return weights.tensor(name).values;
    };
    auto floats = [&](const std::string& name) {
      weight_bytes_ += tensor(name).size() * sizeof(float);
      return upload_as<float>(tensor(name));
    };
    auto scalars = [&](const std::string& name) {
      weight_bytes_ += tensor(name).size() * sizeof(Scalar);
      return upload_as<Scalar>(tensor(name));
    };

    if (config_.input_kind == InputKind::full) {
      input_weight_scalar_ = scalars("input.weight");
    } else {
      input_weight_float_ = floats("input.weight");
    }
    input_bias_ = floats("input.bias");
    start_embedding_ = upload_as<float>(tensor("start_embedding.weight"));
    goal_embedding_ = upload_as<float>(tensor("goal_embedding.weight"));
    weight_bytes_ += 2 * C * sizeof(float);  // one row of each is read per query
    position_embedding_ = floats("position_embedding.weight");
    for (int i = 0; i < config_.n_layers; ++i) {
      const std::string p = "blocks." + std::to_string(i) + ".";
      Layer layer;
      layer.ln1_weight = floats(p + "ln1.weight");
      layer.ln1_bias = floats(p + "ln1.bias");
      layer.ln2_weight = floats(p + "ln2.weight");
      layer.ln2_bias = floats(p + "ln2.bias");
      layer.qkv_weight = scalars(p + "attn.qkv.weight");
      layer.qkv_bias = scalars(p + "attn.qkv.bias");
      layer.proj_weight = scalars(p + "attn.proj.weight");
      layer.proj_bias = floats(p + "attn.proj.bias");
      layer.fc1_weight = scalars(p + "ffn.fc1.weight");
      layer.fc1_bias = scalars(p + "ffn.fc1.bias");
      layer.fc2_weight = scalars(p + "ffn.fc2.weight");
      layer.fc2_bias = floats(p + "ffn.fc2.bias");
      if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
        layer.proj_bias_scalar = upload_as<Scalar>(tensor(p + "attn.proj.bias"));
        layer.fc2_bias_scalar = upload_as<Scalar>(tensor(p + "ffn.fc2.bias"));
      }
      layers_.push_back(std::move(layer));
    }
    if (config_.norm == NormPlacement::pre) {
      final_norm_weight_ = floats("ln_f.weight");
      final_norm_bias_ = floats("ln_f.bias");
    }
    head_weight_ = scalars("head.weight");
    head_bias_ = floats("head.bias");

    CUDA_CHECK(cudaStreamCreateWithFlags(&stream_, cudaStreamNonBlocking));
    CUDA_CHECK(cudaEventCreateWithFlags(&fork_, cudaEventDisableTiming));
    int lanes = 1;
    if (max_chunk <= 0) {
      max_chunk = positive_environment("RISKSTAR_CUDA_CHUNK");
      lanes = positive_environment("RISKSTAR_CUDA_LANES");
      if (lanes == 0) lanes = kDefaultLanes;
    }
    allocate_lanes(max_chunk, lanes);
    // The single-query graph's own inputs: T floats, then start and goal as ints.
    single_inputs_.resize(T + 2);
    single_staging_in_ = PinnedBuffer<float>(T + 2);
    single_staging_out_ = PinnedBuffer<float>(T);
    if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
      prepare_fused();
      prepare_norm_matmul();
      set_bf16_residual(CudaTransformer::default_bf16_residual());
      set_norm_matmul(CudaTransformer::default_norm_matmul());
      set_norm_ffn(CudaTransformer::default_norm_ffn());
      row_block_matmul_supported_ =
          cuda::row_block_matmul_supports(C, 3 * C) && cuda::row_block_matmul_supports(C, C) &&
          cuda::row_block_matmul_supports(C, F) && cuda::row_block_matmul_supports(F, C);
      set_row_block_matmul(CudaTransformer::default_row_block_matmul());
      norm_epilogue_supported_ = config_.norm == NormPlacement::pre && config_.n_layers > 0 &&
                                 cuda::row_block_norm_supports(C, C) &&
                                 cuda::row_block_norm_supports(F, C);
      set_norm_epilogue(CudaTransformer::default_norm_epilogue());
    }
    set_fused_final_pool(CudaTransformer::default_fused_final_pool());
  }

  ~EngineImpl() override {
    resident_.reset();  // the resident kernel leaves before the weights it reads are freed
    if (graph_exec_ != nullptr) cudaGraphExecDestroy(graph_exec_);
    lanes_.clear();  // their streams and events before the engine's stream
    if (fork_ != nullptr) cudaEventDestroy(fork_);
    if (stream_ != nullptr) cudaStreamDestroy(stream_);
  }

  const TransformerConfig& config() const override { return config_; }
  CudaPrecision precision() const override {
    return std::is_same_v<Scalar, float> ? CudaPrecision::f32 : CudaPrecision::bf16;
  }
  int max_chunk() const override { return chunk_; }
  cudaStream_t stream() const override { return stream_; }
  std::size_t weight_bytes() const override { return weight_bytes_; }
  // A setting that changes the pass drops the captured single-query graph; the next single
  // query captures it again.
  void drop_single_query_graph() {
    if (graph_exec_ != nullptr) cudaGraphExecDestroy(graph_exec_);
    graph_exec_ = nullptr;
  }

  // RISKSTAR_CUDA_FUSED=1 asks for the fused kernel wherever it applies, =0 nowhere; unset, it is
  // on for d_model 128, the one size where it measured faster than the per-op path (H100, batch
  // 1: 76.2 against 91.7 us end to end; compact-256: 240 against 125; bench/HISTORY.md "v5 measured").
  static bool fused_enabled_by_default(const TransformerConfig& config) {
    const char* value = std::getenv("RISKSTAR_CUDA_FUSED");
    if (value != nullptr && std::string(value) == "1") return true;
    if (value != nullptr && std::string(value) == "0") return false;
    return config.d_model == 128;
  }

  void set_fused_kernel(bool enabled) override {
    if (enabled == fused_enabled_) return;
    fused_enabled_ = enabled;
    drop_single_query_graph();
    resident_.reset();
  }

  // RISKSTAR_CUDA_RESIDENT=1 turns the resident single query on at start-up, and
  // RISKSTAR_CUDA_RESIDENT_IDLE_US sets how long it waits for the next query (5,000 us unset).
  static bool resident_enabled_by_default() {
    const char* value = std::getenv("RISKSTAR_CUDA_RESIDENT");
    return value != nullptr && std::string(value) == "1";
  }
  static long long resident_idle_us_by_default() {
    const char* value = std::getenv("RISKSTAR_CUDA_RESIDENT_IDLE_US");
    if (value == nullptr) return 5000;
    char* end = nullptr;
    const long long us = std::strtoll(value, &end, 10);
    if (end == value || *end != '\0' || us <= 0)
      throw InputError(std::string("RISKSTAR_CUDA_RESIDENT_IDLE_US=") + value +
                       ": give the idle wait in microseconds, a whole number above 0");
    return us;
  }
  void set_resident_single_query(bool enabled, long long idle_us) override {
    if (idle_us > 0 && idle_us != resident_idle_us_) {
      resident_idle_us_ = idle_us;
      resident_.reset();
    }
    resident_enabled_ = enabled;
    if (!enabled) resident_.reset();
  }
  // The resident kernel takes the single query where the 16-row, 8-warp fused kernel does.
  bool resident_single_query_active() const override {
    return resident_enabled_ && resident_supported_ && fused_kernel_active();
  }
  int resident_launches() const override { return resident_ ? resident_->launches() : 0; }
  bool fused_kernel_active() const override { return fused_enabled_ && fused_.rows_per_block > 0; }
  // Up to 8 queries, or up to 16 where the 32-row kernel takes them in one wave: at 16 queries in
  // two waves it measured no faster than the per-op path (141.7 against 139.1-142.0 us on an
  // H100, bench/HISTORY.md "v32").
  bool fused_kernel_applies(int count) const override {
    if (!fused_kernel_active() || count > cuda::kFusedMaxBatch) return false;
    return count <= cuda::kFusedAnyWavesBatch ||
           (fused_wide_.rows_per_block == 32 && count <= clusters_of_32_);
  }

  FusedPhaseProfile fused_phase_profile(const float* risk, int start, int goal,
                                        int runs) override {
    FusedPhaseProfile profile;
    if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
      if (!fused_kernel_active() || fused_.rows_per_block != 16 || fused_.warps != 8) return profile;
      const int T = config_.tokens();
      const int blocks = T / fused_.rows_per_block;
      const int values = cuda::fused_stamp_values(config_.n_layers);
      const int clocks = values - 2;  // then the global timer at start and end
      const std::vector<std::string> names = cuda::fused_phase_names(config_.n_layers);
      if (static_cast<int>(names.size()) != clocks - 1)
        throw std::logic_error("fused_phase_profile: the stamps and the phase names disagree");
      DeviceBuffer<float> risk_device;
      risk_device.upload(risk, static_cast<std::size_t>(T));
      const int cells[2] = {start, goal};
      DeviceBuffer<int> cells_device;
      cells_device.upload(cells, 2);
      DeviceBuffer<float> out_device(static_cast<std::size_t>(T));
      DeviceBuffer<long long> stamps_device(static_cast<std::size_t>(blocks) * values);
      cuda::FusedModel model = fused_;
      model.phase_clock = stamps_device.get();
      std::vector<long long> stamps(stamps_device.size());
      std::vector<std::vector<double>> phase_runs(names.size());
      std::vector<double> spans, spreads;
      const auto median = [](std::vector<double> v) {
        std::nth_element(v.begin(), v.begin() + v.size() / 2, v.end());
        return v[v.size() / 2];
      };
      for (int run = -3; run < std::max(runs, 1); ++run) {
        if (!cuda::launch_fused_forward(model, risk_device.get(), cells_device.get(),
                                        cells_device.get() + 1, 1, out_device.get(), stream_))
          return profile;
        CUDA_CHECK(cudaGetLastError());
        CUDA_CHECK(cudaStreamSynchronize(stream_));
        if (run < 0) continue;
        stamps_device.download(stamps.data(), stamps.size());
        long long first_start = stamps[clocks], last_start = first_start, last_end = 0;
        std::vector<std::vector<double>> block_us(names.size(), std::vector<double>(blocks));
        for (int b = 0; b < blocks; ++b) {
          const long long* s = stamps.data() + static_cast<std::size_t>(b) * values;
          // The SM clock's rate from the global timer over the whole block (ns per cycle).
          const double ns_per_cycle = static_cast<double>(s[clocks + 1] - s[clocks]) /
                                      static_cast<double>(std::max(1LL, s[clocks - 1] - s[0]));
          for (std::size_t p = 0; p < names.size(); ++p)
            block_us[p][b] = static_cast<double>(s[p + 1] - s[p]) * ns_per_cycle * 1e-3;
          first_start = std::min(first_start, s[clocks]);
          last_start = std::max(last_start, s[clocks]);
          last_end = std::max(last_end, s[clocks + 1]);
        }
        for (std::size_t p = 0; p < names.size(); ++p) phase_runs[p].push_back(median(block_us[p]));
        spans.push_back(static_cast<double>(last_end - first_start) * 1e-3);
        spreads.push_back(static_cast<double>(last_start - first_start) * 1e-3);
      }
      profile.names = names;
      for (const std::vector<double>& v : phase_runs) profile.median_us.push_back(median(v));
      profile.kernel_us = median(spans);
      profile.start_spread_us = median(spreads);
      profile.out.resize(static_cast<std::size_t>(T));
      out_device.download(profile.out.data(), profile.out.size());
    } else {
      (void)risk, (void)start, (void)goal, (void)runs;
    }
    return profile;
  }

  void set_bf16_residual(bool enabled) override {
    const bool supported = std::is_same_v<Scalar, __nv_bfloat16> &&
                           config_.norm == NormPlacement::pre;
    enabled = enabled && supported;
    if (enabled == bf16_residual_) return;
    bf16_residual_ = enabled;
    if (enabled) allocate_lane_extras();
    drop_single_query_graph();
  }
  bool bf16_residual_active() const override { return bf16_residual_; }

  void set_fused_final_pool(bool enabled) override {
    // The kernel's grid takes a query per row of blocks: at most 65,535 queries a chunk. Chunks
    // of up to 8 queries (the single-query graph among them) keep the unfused end.
    enabled = enabled && config_.norm == NormPlacement::pre && config_.n_layers > 0 &&
              chunk_ <= 65535;
    fused_final_pool_ = enabled;
    if (enabled) allocate_lane_extras();
  }
  bool fused_final_pool_active() const override { return fused_final_pool_; }

  void set_norm_matmul(bool enabled) override { norm_matmul_ = enabled && norm_matmul_supported_; }
  bool norm_matmul_active() const override { return norm_matmul_; }
  void set_norm_ffn(bool enabled) override {
    if (enabled && !norm_ffn_prepared_) prepare_norm_ffn();
    norm_ffn_ = enabled && norm_ffn_supported_;
  }
  bool norm_ffn_active() const override { return norm_ffn_; }
  // What a chunk of `count` queries takes (run_layers_on). Both kernels need the bf16 stream;
  // the normed FFN's grid, and at d_model 256 the normed matmul's, a chunk of kNormFfnMinBatch.
  bool norm_matmul_applies(int count) const override {
    return on_bf16_stream(count) && norm_matmul_ &&
           (config_.d_model < kNormMatmulWideChannels || count >= kNormFfnMinBatch);
  }
  bool norm_ffn_applies(int count) const override {
    return on_bf16_stream(count) && norm_ffn_ && count >= kNormFfnMinBatch;
  }
  void set_row_block_matmul(bool enabled) override {
    enabled = enabled && row_block_matmul_supported_;
    if (enabled != row_block_matmul_) drop_single_query_graph();
    row_block_matmul_ = enabled;
  }
  bool row_block_matmul_active() const override { return row_block_matmul_; }
  void set_norm_epilogue(bool enabled) override {
    enabled = enabled && norm_epilogue_supported_;
    if (enabled != norm_epilogue_) drop_single_query_graph();
    norm_epilogue_ = enabled;
  }
  bool norm_epilogue_active() const override { return norm_epilogue_; }
  // The float32 stream's chunks (up to kSmallBatchMax queries), as the row-block matmul.
  bool norm_epilogue_applies(int count) const override {
    return norm_epilogue_ && !on_bf16_stream(count) && count <= kSmallBatchMax;
  }
  // The float32 stream's chunks (up to kSmallBatchMax queries) of bf16 models.
  bool row_block_matmul_applies(int count) const override {
    return row_block_matmul_ && !on_bf16_stream(count) && count <= kSmallBatchMax;
  }
  // How a batch is cut (batch_cut.h): returns the chunks' size; *chunks gets their count.
  int chunk_size(int batch, int* chunks) const {
    const cuda::BatchCut cut = cuda::cut_batch(batch, chunk_, static_cast<int>(lanes_.size()),
                                               config_.tokens());
    *chunks = cut.chunks;
    return cut.chunk_queries;
  }

  void forward_device(const float* risk, const int* start, const int* goal, int batch,
                      float* out) override {
    const long T = config_.tokens();
    int chunks = 0;
    const int size = chunk_size(batch, &chunks);
    fork_lanes(chunks);
    for (int k = 0; k < chunks; ++k) {
      const int first = k * size;
      const int count = std::min(size, batch - first);
      lane_ = lanes_[k % lanes_.size()].get();
      run_chunk(risk + first * T, start + first, goal + first, count, out + first * T);
    }
    join_lanes(chunks);
  }

  // The single-query graph: inputs through pinned staging, H2D, forward, D2H, replayed (the fused
  // kernel reads and writes the pinned staging itself: capture_single_query_graph).
  void begin_single_query(const float* risk, int start, int goal) override {
    const int T = config_.tokens();
    if (resident_single_query_active()) {
      if (!resident_) resident_ = std::make_unique<cuda::FusedResident>(fused_, resident_idle_us_);
      resident_->begin(risk, start, goal);
      resident_in_flight_ = true;
      return;
    }
    if (graph_exec_ == nullptr) capture_single_query_graph();
    float* staging = single_staging_in_.get();
    std::memcpy(staging, risk, sizeof(float) * T);
    std::memcpy(staging + T, &start, sizeof(int));
    std::memcpy(staging + T + 1, &goal, sizeof(int));
    CUDA_CHECK(cudaGraphLaunch(graph_exec_, stream_));
  }

  void finish_single_query(float* out) override {
    if (resident_in_flight_) {
      resident_in_flight_ = false;
      resident_->finish(out);
      return;
    }
    CUDA_CHECK(cudaStreamSynchronize(stream_));
    std::memcpy(out, single_staging_out_.get(), sizeof(float) * config_.tokens());
  }

  void forward(const float* risk, const int* start, const int* goal, int batch,
               float* out) override {
    const int T = config_.tokens();
    if (batch == 1) {
      begin_single_query(risk, *start, *goal);
      finish_single_query(out);
      return;
    }
    // Rounds of one chunk a lane: each lane's copies in and its pass, then the copies out (to
    // pageable memory: each waits for its lane), so the lanes' passes overlap.
    int chunks = 0;
    const int size = chunk_size(batch, &chunks);
    const int lane_count = static_cast<int>(lanes_.size());
    for (int round = 0; round < chunks; round += lane_count) {
      const int round_chunks = std::min(lane_count, chunks - round);
      fork_lanes(round_chunks);
      for (int j = 0; j < round_chunks; ++j) {
        const int first = (round + j) * size;
        const int count = std::min(size, batch - first);
        lane_ = lanes_[j].get();
        const cudaStream_t stream = lane_->stream;
        const std::size_t values = static_cast<std::size_t>(count) * T;
        CUDA_CHECK(cudaMemcpyAsync(lane_->chunk_risk.get(),
                                   risk + static_cast<std::size_t>(first) * T,
                                   values * sizeof(float), cudaMemcpyHostToDevice, stream));
        CUDA_CHECK(cudaMemcpyAsync(lane_->chunk_start.get(), start + first, count * sizeof(int),
                                   cudaMemcpyHostToDevice, stream));
        CUDA_CHECK(cudaMemcpyAsync(lane_->chunk_goal.get(), goal + first, count * sizeof(int),
                                   cudaMemcpyHostToDevice, stream));
        run_chunk(lane_->chunk_risk.get(), lane_->chunk_start.get(), lane_->chunk_goal.get(),
                  count, lane_->chunk_out.get());
      }
      for (int j = 0; j < round_chunks; ++j) {
        const int first = (round + j) * size;
        const int count = std::min(size, batch - first);
        CUDA_CHECK(cudaMemcpyAsync(out + static_cast<std::size_t>(first) * T,
                                   lanes_[j]->chunk_out.get(),
                                   static_cast<std::size_t>(count) * T * sizeof(float),
                                   cudaMemcpyDeviceToHost, lanes_[j]->stream));
      }
      join_lanes(round_chunks);
      CUDA_CHECK(cudaStreamSynchronize(stream_));
    }
  }

  // Lanes 1 .. chunks - 1 start after everything enqueued on stream_ so far (the caller's order);
  // join_lanes makes stream_ wait for them again, so that whatever the caller enqueues next
  // (another pass, whose lanes reuse these workspaces) comes after. lane_ is lane 0 in between
  // and afterwards.
  void fork_lanes(int chunks) {
    lane_ = lanes_[0].get();
    if (chunks <= 1 || lanes_.size() <= 1) return;
    for (std::size_t j = 1; j < lanes_.size() && static_cast<int>(j) < chunks; ++j)
      allocate_lane(*lanes_[j]);
    CUDA_CHECK(cudaEventRecord(fork_, stream_));
    for (std::size_t j = 1; j < lanes_.size() && static_cast<int>(j) < chunks; ++j)
      CUDA_CHECK(cudaStreamWaitEvent(lanes_[j]->stream, fork_, 0));
  }
  void join_lanes(int chunks) {
    for (std::size_t j = 1; j < lanes_.size() && static_cast<int>(j) < chunks; ++j) {
      CUDA_CHECK(cudaEventRecord(lanes_[j]->done, lanes_[j]->stream));
      CUDA_CHECK(cudaStreamWaitEvent(stream_, lanes_[j]->done, 0));
    }
    lane_ = lanes_[0].get();
  }

  void set_lanes(int chunk, int lanes) override {
    CUDA_CHECK(cudaStreamSynchronize(stream_));
    allocate_lanes(chunk, lanes);
    set_fused_final_pool(fused_final_pool_);  // its grid limit is on the chunk
    drop_single_query_graph();
  }
  int lanes() const override { return static_cast<int>(lanes_.size()); }

 private:
  // One pass's device workspace and the stream it runs on. Lane 0 runs on stream_ (the
  // single-query graph, the host path's first chunk of each round, and every caller-visible
  // order); the chunks of a batch go round the lanes, whose streams fork from stream_ and join
  // it again (fork_lanes, join_lanes). A lane's cuBLASLt workspace is its own (lane 0 takes the
  // LtGemm's), so concurrent matmuls never share one.
  struct Lane {
    Lane() = default;
    Lane(const Lane&) = delete;
    Lane& operator=(const Lane&) = delete;
    ~Lane() {
      if (done != nullptr) cudaEventDestroy(done);
      if (owns_stream && stream != nullptr) cudaStreamDestroy(stream);
    }
    cudaStream_t stream = nullptr;
    bool owns_stream = false;  // lane 0 runs on the engine's stream_
    cudaEvent_t done = nullptr;
    DeviceBuffer<float> x;               // (n, T, C) residual stream
    DeviceBuffer<__nv_bfloat16> x_bf16;  // the bf16 residual stream, once asked for
    DeviceBuffer<Scalar> normed;         // (n, T, C) the next matmul's operand
    DeviceBuffer<Scalar> attention_out;  // (n, T, C)
    DeviceBuffer<Scalar> qkv;            // (n, T, 3C)
    DeviceBuffer<Scalar> hidden;         // (n, T, F)
    DeviceBuffer<float> pooled;          // (n, C)
    DeviceBuffer<Scalar> risk_operand;   // (n, T) the input matmul's operand
    DeviceBuffer<float> chunk_risk;      // host path inputs and outputs
    DeviceBuffer<int> chunk_start, chunk_goal;
    DeviceBuffer<float> chunk_out;
    // The fused ln_f + pool of the per-op path (set_fused_final_pool).
    DeviceBuffer<float> final_pool_partial;
    DeviceBuffer<unsigned> final_pool_arrivals;
    DeviceBuffer<unsigned char> gemm_workspace;  // empty in lane 0
    DeviceBuffer<__nv_bfloat16> fused_scratch;   // the fused kernel's K/V; empty in lane 0
  };

  static int positive_environment(const char* name) {
    const char* value = std::getenv(name);
    return value != nullptr && std::atoi(value) > 0 ? std::atoi(value) : 0;
  }

  // The workspaces: `lanes` of them (at least 1), each for passes of chunk_ queries, where
  // chunk_ is `chunk` or (0) the most that fits the budget over all lanes, at most 4096.
  // Lane 0's buffers come now, the others' on first use (allocate_lane).
  void allocate_lanes(int chunk, int lanes) {
    const int T = config_.tokens();
    const int C = config_.d_model;
    const int F = config_.d_ff;
    lanes = std::max(lanes, 1);
    // Per query: x (float); normed, attention out (Scalar); qkv; FFN hidden.
    const std::size_t per_query =
        static_cast<std::size_t>(T) *
        (C * sizeof(float) + 2 * C * sizeof(Scalar) + 3 * C * sizeof(Scalar) +
         F * sizeof(Scalar));
    lanes_.clear();  // first: the old workspaces must not count against the free memory
    chunk_ = chunk;
    if (chunk_ <= 0) {
      // 6 GiB over the lanes, or a quarter of what the device has free if that is less (a small
      // or shared card still builds an engine; docs/inference.md "Device memory").
      std::size_t free_bytes = 0, total_bytes = 0;
      CUDA_CHECK(cudaMemGetInfo(&free_bytes, &total_bytes));
      const std::size_t budget =
          std::min(std::size_t{6} << 30, free_bytes / 4) / static_cast<std::size_t>(lanes);
      chunk_ = static_cast<int>(std::clamp<std::size_t>(budget / per_query, 1, 4096));
    }
    for (int j = 0; j < lanes; ++j) {
      auto lane = std::make_unique<Lane>();
      lane->owns_stream = j > 0;
      if (j == 0) lane->stream = stream_;
      else CUDA_CHECK(cudaStreamCreateWithFlags(&lane->stream, cudaStreamNonBlocking));
      CUDA_CHECK(cudaEventCreateWithFlags(&lane->done, cudaEventDisableTiming));
      lanes_.push_back(std::move(lane));
    }
    lane_ = lanes_[0].get();
    allocate_lane(*lanes_[0]);
  }

  // A lane's buffers, on its first use (lanes past the first only where a batch needs them: a
  // planner's single queries never do).
  void allocate_lane(Lane& lane) {
    if (lane.x.size() != 0) return;
    const int T = config_.tokens(), C = config_.d_model, F = config_.d_ff;
    const std::size_t rows = static_cast<std::size_t>(chunk_) * T;
    if (&lane != lanes_[0].get()) lane.gemm_workspace.resize(gemm_.workspace_bytes());
    lane.x.resize(rows * C);
    lane.normed.resize(rows * C);
    lane.attention_out.resize(rows * C);
    lane.qkv.resize(rows * 3 * C);
    lane.hidden.resize(rows * F);
    lane.pooled.resize(static_cast<std::size_t>(chunk_) * C);
    lane.risk_operand.resize(rows);
    lane.chunk_risk.resize(rows);
    lane.chunk_start.resize(chunk_);
    lane.chunk_goal.resize(chunk_);
    lane.chunk_out.resize(rows);
    allocate_lane_extras();
  }

  // What the bf16 stream, the fused end and the fused kernel need in each allocated lane, once
  // they are on.
  void allocate_lane_extras() {
    const int T = config_.tokens(), C = config_.d_model;
    for (auto& lane : lanes_) {
      if (lane->x.size() == 0) continue;
      if (bf16_residual_ && lane->x_bf16.size() == 0)
        lane->x_bf16.resize(static_cast<std::size_t>(chunk_) * T * C);
      // Lane 0's fused kernel takes the engine's K/V scratch (the single-query graph's).
      if (fused_.rows_per_block > 0 && lane.get() != lanes_[0].get() &&
          lane->fused_scratch.size() == 0)
        lane->fused_scratch.resize(
            cuda::fused_scratch_elements(config_.d_model, cuda::kFusedMaxBatch));
      if (fused_final_pool_ && lane->final_pool_arrivals.size() == 0) {
        lane->final_pool_partial.resize(cuda::layernorm_pool_partial_floats(chunk_, T, C));
        lane->final_pool_arrivals.resize(static_cast<std::size_t>(chunk_));
        CUDA_CHECK(cudaMemset(lane->final_pool_arrivals.get(), 0, sizeof(unsigned) * chunk_));
      }
    }
  }

  void* lane_gemm_workspace() {
    return lane_->gemm_workspace.size() == 0 ? nullptr : lane_->gemm_workspace.get();
  }

 private:
  struct Layer {
    DeviceBuffer<float> ln1_weight, ln1_bias, ln2_weight, ln2_bias;
    DeviceBuffer<Scalar> qkv_weight, qkv_bias;  // bias in the output type: the epilogue adds it
    DeviceBuffer<Scalar> proj_weight;
    DeviceBuffer<float> proj_bias;  // float32: the epilogue adds it onto the float32 stream
    DeviceBuffer<Scalar> fc1_weight, fc1_bias;
    DeviceBuffer<Scalar> fc2_weight;
    DeviceBuffer<float> fc2_bias;
    // The bf16 stream's matmuls add their bias in the output type (bf16 models only).
    DeviceBuffer<Scalar> proj_bias_scalar, fc2_bias_scalar;
    // qkv and fc1 in the normed matmul's order (prepare_norm_matmul; bf16 models it supports).
    DeviceBuffer<Scalar> qkv_image, fc1_image;
    // fc1 and fc2 in the normed FFN's order (prepare_norm_ffn), once it is first asked for.
    DeviceBuffer<Scalar> ffn_image;
  };

  // The normed matmul's weight images: where the model is bf16, pre-norm and of a shape the
  // kernel takes on this device; norm_matmul_supported_ stays false otherwise.
  void prepare_norm_matmul() {
    const int C = config_.d_model, F = config_.d_ff;
    norm_matmul_supported_ = config_.norm == NormPlacement::pre && config_.n_layers > 0 &&
                             cuda::norm_matmul_supports(C, 3 * C) &&
                             cuda::norm_matmul_supports(C, F);
    if (!norm_matmul_supported_) return;
    for (Layer& l : layers_) {
      l.qkv_image.resize(l.qkv_weight.size());
      l.fc1_image.resize(l.fc1_weight.size());
      cuda::prepare_norm_matmul_weight(l.qkv_weight.get(), 3 * C, C, l.qkv_image.get(), stream_);
      cuda::prepare_norm_matmul_weight(l.fc1_weight.get(), F, C, l.fc1_image.get(), stream_);
    }
    CUDA_CHECK(cudaStreamSynchronize(stream_));
  }

  // The normed FFN's weight images, on the first set_norm_ffn(true) (2 C F bf16 a layer, which
  // models that never take the kernel do not hold); norm_ffn_supported_ stays false where the
  // kernel does not apply (float32 engines among them).
  void prepare_norm_ffn() {
    norm_ffn_prepared_ = true;
    if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
      const int C = config_.d_model, F = config_.d_ff;
      norm_ffn_supported_ = config_.norm == NormPlacement::pre && config_.n_layers > 0 &&
                            cuda::norm_ffn_supports(C, F);
      if (!norm_ffn_supported_) return;
      for (Layer& l : layers_) {
        l.ffn_image.resize(cuda::norm_ffn_image_elements(C, F));
        cuda::prepare_norm_ffn_weights(l.fc1_weight.get(), l.fc2_weight.get(), C, F,
                                       l.ffn_image.get(), stream_);
      }
      CUDA_CHECK(cudaStreamSynchronize(stream_));
    }
  }

  // x += fc2(relu(fc1(LN2(x)))) + fc2_bias for block i, in one kernel on the lane's stream.
  // Called from the bf16 stream's pass only.
  void run_norm_ffn(__nv_bfloat16* x, const Layer& layer, int rows) {
    cuda::NormFfnArgs args;
    args.x = x;
    args.ln_weight = layer.ln2_weight.get();
    args.ln_bias = layer.ln2_bias.get();
    args.eps = config_.layer_norm_eps;
    args.weight_image = layer.ffn_image.get();
    args.fc1_bias = layer.fc1_bias.get();
    args.fc2_bias = layer.fc2_bias_scalar.get();
    args.rows = rows;
    args.channels = config_.d_model;
    args.d_ff = config_.d_ff;
    cuda::launch_norm_ffn(args, lane_->stream);
  }

  // out = epilogue(bf16(LN(x)) weight^T + bias) on the lane's stream. Called from the bf16
  // stream's pass only, so it is instantiated for the bf16 engine alone.
  // Which kernel runs a projection of the per-op pass.
  enum class Projector { cublas_lt, row_block };
  Projector projector(int count) const {
    return row_block_matmul_applies(count) ? Projector::row_block : Projector::cublas_lt;
  }

  // One projection of the per-op pass, out (rows, N) = in (rows, K) weight^T [+ bias] [ReLU]
  // (accumulate: out += ...): the row-block matmul at its fastest width where that beats cuBLASLt
  // on the shape (cuda::row_block_matmul_choice, timed once a process), else cuBLASLt.
  void project(Projector how, cuda::ElementType out_type, const Scalar* in, const Scalar* weight,
               const void* bias, void* out, int rows, int in_features, int out_features,
               cuda::GemmEpilogue epilogue, bool accumulate = false) {
    if (how == Projector::row_block) {
      cuda::RowBlockMatmulArgs args;
      args.in = in;
      args.weight = weight;
      args.bias = bias;
      args.out = out;
      args.rows = rows;
      args.in_features = in_features;
      args.out_features = out_features;
      args.out_type = out_type;
      args.epilogue = epilogue;
      args.accumulate = accumulate;
      const RowBlockShape shape{rows, in_features, out_features, static_cast<int>(out_type),
                                static_cast<int>(epilogue), accumulate};
      auto known = row_block_widths_.find(shape);
      if (known == row_block_widths_.end())
        known = row_block_widths_
                    .emplace(shape, cuda::row_block_matmul_choice(args, gemm_,
                                                                  lane_gemm_workspace(),
                                                                  lane_->stream))
                    .first;
      args.columns = known->second;
      if (args.columns > 0) {
        cuda::launch_row_block_matmul(args, lane_->stream);
        return;
      }
    }
    gemm_.run(element_type<Scalar>(), out_type, in, weight, bias, out, rows, in_features,
              out_features, epilogue, lane_->stream, accumulate, lane_gemm_workspace());
  }

  // x += in weight^T + bias, then LN(x) (gamma, beta) into normed, or into x itself where normed
  // is null: one row-block kernel for a projection and the LayerNorm after it (set_norm_epilogue).
  void run_row_block_norm(const Scalar* in, const DeviceBuffer<Scalar>& weight,
                          const DeviceBuffer<float>& bias, float* x, const DeviceBuffer<float>& gamma,
                          const DeviceBuffer<float>& beta, int rows, int in_features,
                          Scalar* normed) {
    cuda::RowBlockNormArgs args;
    args.in = in;
    args.weight = weight.get();
    args.bias = bias.get();
    args.x = x;
    args.gamma = gamma.get();
    args.beta = beta.get();
    args.eps = config_.layer_norm_eps;
    args.normed = normed;
    args.rows = rows;
    args.in_features = in_features;
    args.channels = config_.d_model;
    cuda::launch_row_block_norm(args, lane_->stream);
  }

  void run_norm_matmul(const __nv_bfloat16* x, const DeviceBuffer<float>& ln_weight,
                       const DeviceBuffer<float>& ln_bias,
                       const DeviceBuffer<__nv_bfloat16>& image,
                       const DeviceBuffer<__nv_bfloat16>& bias, int rows, int outputs, bool relu,
                       __nv_bfloat16* out) {
    cuda::NormMatmulArgs args;
    args.x = x;
    args.ln_weight = ln_weight.get();
    args.ln_bias = ln_bias.get();
    args.eps = config_.layer_norm_eps;
    args.weight_image = image.get();
    args.bias = bias.get();
    args.relu = relu;
    args.out = out;
    args.rows = rows;
    args.channels = config_.d_model;
    args.outputs = outputs;
    cuda::launch_norm_matmul(args, lane_->stream);
  }

  // The fused kernel's view of the weights (bf16 engine, supported configs only); rows_per_block
  // stays 0 otherwise.
  void prepare_fused() {
    fused_.rows_per_block = 0;
    const int rows_per_block = cuda::fused_rows_per_block(config_, nullptr);
    if (rows_per_block == 0) return;
    cuda::FusedModel& m = fused_;
    m.channels = config_.d_model;
    m.heads = config_.n_heads;
    m.d_ff = config_.d_ff;
    m.layers = config_.n_layers;
    m.pre_norm = config_.norm == NormPlacement::pre;
    m.eps = config_.layer_norm_eps;
    m.output_scale = config_.output_scale;
    m.output_offset = config_.output_offset;
    m.input_weight = input_weight_float_.get();
    m.input_bias = input_bias_.get();
    m.start_embedding = start_embedding_.get();
    m.goal_embedding = goal_embedding_.get();
    m.position_embedding = position_embedding_.get();
    m.final_norm_weight = final_norm_weight_.get();
    m.final_norm_bias = final_norm_bias_.get();
    m.head_weight = head_weight_.get();
    m.head_bias = head_bias_.get();
    fused_scratch_.resize(cuda::fused_scratch_elements(config_.d_model, cuda::kFusedMaxBatch));
    m.kv_scratch = fused_scratch_.get();
    m.warps = cuda::fused_warps_per_block(config_, rows_per_block);
    m.ring_slots = cuda::fused_ring_slots(config_, rows_per_block, m.warps);
    // The block matrices in the kernel's order of use, packed for the weight ring, and each block's
    // small parameters in one run of bytes (once, from the device copies).
    const int C = config_.d_model, F = config_.d_ff;
    std::vector<__nv_bfloat16> matrix, stream;
    const auto append = [&](const DeviceBuffer<Scalar>& weight, int N, int K) {
      matrix.resize(static_cast<std::size_t>(N) * K);
      weight.download(matrix.data(), matrix.size());
      cuda::append_fused_weight_stream(matrix.data(), N, K, stream);
    };
    std::vector<unsigned char> params;
    const auto host = [](const auto& buffer) {
      std::vector<std::remove_cv_t<std::remove_pointer_t<decltype(buffer.get())>>> values(buffer.size());
      buffer.download(values.data(), values.size());
      return values;
    };
    for (const Layer& l : layers_) {
      append(l.qkv_weight, 3 * C, C);
      append(l.proj_weight, C, C);
      append(l.fc1_weight, F, C);
      append(l.fc2_weight, C, F);
      const auto ln1_weight = host(l.ln1_weight), ln1_bias = host(l.ln1_bias);
      const auto ln2_weight = host(l.ln2_weight), ln2_bias = host(l.ln2_bias);
      const auto proj_bias = host(l.proj_bias), fc2_bias = host(l.fc2_bias);
      const auto qkv_bias = host(l.qkv_bias), fc1_bias = host(l.fc1_bias);
      cuda::append_fused_layer_params({ln1_weight.data(), ln1_bias.data(), ln2_weight.data(),
                                       ln2_bias.data(), proj_bias.data(), fc2_bias.data(),
                                       qkv_bias.data(), fc1_bias.data()},
                                      C, F, params);
    }
    fused_weight_stream_.upload(stream.data(), stream.size());
    fused_layer_params_.upload(params.data(), params.size());
    m.weight_stream = fused_weight_stream_.get();
    m.weight_chunks = static_cast<int>(stream.size() / cuda::kFusedChunkElements);
    m.layer_params = fused_layer_params_.get();
    m.rows_per_block = rows_per_block;
    resident_supported_ = cuda::fused_resident_supports(m);
    // The 32-row kernel beside the 16-row one, for launches of more queries than clusters of 16
    // run at once (cuda::fused_rows_for_batch): the same weights and scratch, its own slots.
    fused_wide_.rows_per_block = 0;
    clusters_of_16_ = clusters_of_32_ = 0;
    const char* wide_setting = std::getenv("RISKSTAR_FUSED_WIDE");  // =0: 16 rows at any batch
    if (rows_per_block == 16 && (wide_setting == nullptr || std::string(wide_setting) != "0")) {
      clusters_of_16_ = cuda::fused_clusters_per_wave(config_, 16, m.warps);
      clusters_of_32_ = cuda::fused_clusters_per_wave(config_, 32, 8);
      if (clusters_of_32_ > 0) {
        fused_wide_ = m;
        fused_wide_.rows_per_block = 32;
        fused_wide_.warps = 8;
        fused_wide_.ring_slots = cuda::fused_ring_slots(config_, 32, 8);
      }
    }
  }

  // The fused kernel's variant for a launch of `count` queries.
  const cuda::FusedModel& fused_for_batch(int count) const {
    if (fused_wide_.rows_per_block == 32 &&
        cuda::fused_rows_for_batch(count, clusters_of_16_, clusters_of_32_) == 32)
      return fused_wide_;
    return fused_;
  }

  // x (n, T, C) from the inputs, for either input kind (the full input's GEMV for up to 8
  // queries, its matmul above that): the lane's x (float32) and, where x_copy is given, its
  // Scalar copy; with float_stream false the cell input writes the copy alone (the bf16 residual
  // stream, which is that copy).
  // With first_norm (a pre-norm cell-input model's first LN1, set_norm_epilogue) it also writes
  // LN1(x) into normed, in the same kernel where d_model allows (launch_input_cell_layernorm).
  void run_input_stage(const float* risk, const int* start, const int* goal, int count,
                       Scalar* x_copy, bool float_stream = true, const Layer* first_norm = nullptr) {
    const int T = config_.tokens();
    const int C = config_.d_model;
    constexpr cuda::ElementType kScalar = element_type<Scalar>();
    if (config_.input_kind == InputKind::full) {
      if (count <= 8) {
        cuda::launch_input_full_gemv<Scalar>(input_weight_scalar_.get(), input_bias_.get(),
                                             start_embedding_.get(), goal_embedding_.get(),
                                             position_embedding_.get(), risk, start, goal, count,
                                             T, C, lane_->x.get(), x_copy, lane_->stream);
      } else {
        cuda::launch_convert<Scalar>(risk, lane_->risk_operand.get(), static_cast<long>(count) * T,
                                     lane_->stream);
        gemm_.run(kScalar, cuda::ElementType::f32, lane_->risk_operand.get(),
                  input_weight_scalar_.get(), input_bias_.get(), lane_->x.get(), count, T, T * C,
                  cuda::GemmEpilogue::bias, lane_->stream, false, lane_gemm_workspace());
        cuda::launch_add_embeddings<Scalar>(start_embedding_.get(), goal_embedding_.get(),
                                            position_embedding_.get(), start, goal, count, T, C,
                                            lane_->x.get(), x_copy, lane_->stream);
      }
    } else if (first_norm != nullptr) {
      cuda::launch_input_cell_layernorm<Scalar>(
          input_weight_float_.get(), input_bias_.get(), start_embedding_.get(),
          goal_embedding_.get(), position_embedding_.get(), risk, start, goal, count, T, C,
          first_norm->ln1_weight.get(), first_norm->ln1_bias.get(), config_.layer_norm_eps,
          lane_->x.get(), lane_->normed.get(), lane_->stream);
    } else {
      cuda::launch_input_cell<Scalar>(input_weight_float_.get(), input_bias_.get(),
                                      start_embedding_.get(), goal_embedding_.get(),
                                      position_embedding_.get(), risk, start, goal, count, T, C,
                                      float_stream ? lane_->x.get() : nullptr, x_copy,
                                      lane_->stream);
    }
  }

  // One chunk of `count` <= chunk_ queries, all on device: risk (n, T), start, goal -> out (n, T).
  void run_chunk(const float* risk, const int* start, const int* goal, int count, float* out) {
    if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
      if (fused_kernel_applies(count)) {
        const cuda::FusedModel& chosen = fused_for_batch(count);
        const bool wide = &chosen == &fused_wide_;
        cuda::FusedModel model = chosen;
        if (lane_->fused_scratch.size() != 0) model.kv_scratch = lane_->fused_scratch.get();
        if (cuda::launch_fused_forward(model, risk, start, goal, count, out, lane_->stream))
          return;
        // Refused at launch: the 16-row kernel from now on, or the per-op path if that was it.
        if (wide) {
          fused_wide_.rows_per_block = 0;
          run_chunk(risk, start, goal, count, out);
          return;
        }
        fused_.rows_per_block = 0;
      }
    }
    run_layers(risk, start, goal, count, out);
  }

  // Chunks of up to 8 queries keep the float32 stream: at one query the bf16 one measured
  // 1.6-2.4% slower for the paper's model and no faster for the compact ones
  // (bench/HISTORY.md v14).
  bool on_bf16_stream(int count) const { return bf16_residual_ && count > kSmallBatchMax; }

  // The per-op pass of one chunk, on the float32 residual stream or (on_bf16_stream) the bf16
  // one.
  void run_layers(const float* risk, const int* start, const int* goal, int count, float* out) {
    if constexpr (std::is_same_v<Scalar, __nv_bfloat16>) {
      if (on_bf16_stream(count)) {
        run_layers_on(lane_->x_bf16.get(), risk, start, goal, count, out);
        return;
      }
    }
    run_layers_on(lane_->x.get(), risk, start, goal, count, out);
  }

  // XT: the residual stream's type, float or (pre-norm bf16 models only) __nv_bfloat16.
  template <typename XT>
  void run_layers_on(XT* x, const float* risk, const int* start, const int* goal, int count,
                     float* out) {
    constexpr bool kBf16Stream = std::is_same_v<XT, __nv_bfloat16>;
    // The stream's type in the matmuls that add onto it, and their biases in that type.
    constexpr cuda::ElementType kStream =
        kBf16Stream ? cuda::ElementType::bf16 : cuda::ElementType::f32;
    const auto stream_bias = [](const DeviceBuffer<float>& as_float,
                                const DeviceBuffer<Scalar>& as_scalar) -> const void* {
      return kBf16Stream ? static_cast<const void*>(as_scalar.get()) : as_float.get();
    };
    const int T = config_.tokens();
    const int C = config_.d_model;
    const int F = config_.d_ff;
    const int rows = count * T;
    const float eps = config_.layer_norm_eps;
    const bool pre = config_.norm == NormPlacement::pre;
    constexpr cuda::ElementType kScalar = element_type<Scalar>();
    // Post-norm feeds x itself to the first qkv matmul, so the input stage writes its Scalar copy;
    // a bf16 stream is that copy (the full input's matmul writes its float32 x as well; the
    // cell input writes the copy alone).
    Scalar* x_copy = pre ? nullptr : lane_->normed.get();
    if constexpr (kBf16Stream) x_copy = x;
    // ln_f, the pool and the head in one kernel (set_fused_final_pool), on either stream, for
    // chunks of more than 8 queries. At one query the kernel measured 1.8x slower than the
    // three it merges (16.6-19.3 against 9.1 us, compact-256 on an H200, bench/HISTORY.md v5
    // measured): a query's head then runs in one block.
    const bool final_pool = fused_final_pool_ && pre && config_.n_layers > 0 &&
                            count > kSmallBatchMax;
    // LN1 + QKV and LN2 + fc1 as normed matmuls: the normed rows never reach device memory.
    // LN2 + fc1 + fc2 as the normed FFN: neither the normed rows nor the hidden do.
    bool normed_matmuls = false, normed_ffn = false;
    if constexpr (kBf16Stream) {
      normed_matmuls = norm_matmul_applies(count);
      normed_ffn = norm_ffn_applies(count);
    }
    // The projections of small chunks on the row-block matmul where it wins (bf16 models, sm_90a).
    const Projector how = projector(count);
    // proj + LN2 and fc2 + the next LN1 (or ln_f) as one row-block kernel each (the float32
    // stream's small chunks of pre-norm bf16 models).
    // With them, the cell input writes the first LN1 as well.
    bool norm_epilogues = false;
    if constexpr (!kBf16Stream) norm_epilogues = pre && norm_epilogue_applies(count);
    const bool input_norm = norm_epilogues && config_.input_kind == InputKind::cell;
    run_input_stage(risk, start, goal, count, x_copy, !kBf16Stream,
                    input_norm ? &layers_[0] : nullptr);

    const int L = config_.n_layers;
    for (int i = 0; i < L; ++i) {
      Layer& layer = layers_[i];
      if (pre && i == 0 && !normed_matmuls && !input_norm) {
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::norm_only, x, nullptr,
                                                nullptr, layer.ln1_weight.get(),
                                                layer.ln1_bias.get(), rows, C, eps,
                                                lane_->normed.get(), lane_->stream);
      }
      // normed now holds LN1(x) (pre) or x (post), in Scalar; or the normed matmul makes it.
      if constexpr (kBf16Stream) {
        if (normed_matmuls)
          run_norm_matmul(x, layer.ln1_weight, layer.ln1_bias, layer.qkv_image, layer.qkv_bias,
                          rows, 3 * C, false, lane_->qkv.get());
      }
      if (!normed_matmuls)
        project(how, kScalar, lane_->normed.get(), layer.qkv_weight.get(),
                layer.qkv_bias.get(), lane_->qkv.get(), rows, C, 3 * C, cuda::GemmEpilogue::bias);
      cuda::launch_attention<Scalar>(lane_->qkv.get(), count, T, C, config_.n_heads,
                                     lane_->attention_out.get(), lane_->stream);
      // x += proj(attention) + bias in the matmul's epilogue (beta 1 on the stream).
      if constexpr (!kBf16Stream) {
        if (norm_epilogues)
          run_row_block_norm(lane_->attention_out.get(), layer.proj_weight, layer.proj_bias, x,
                             layer.ln2_weight, layer.ln2_bias, rows, C, lane_->normed.get());
      }
      if (!norm_epilogues)
        project(how, kStream, lane_->attention_out.get(), layer.proj_weight.get(),
                stream_bias(layer.proj_bias, layer.proj_bias_scalar), x, rows, C, C,
                cuda::GemmEpilogue::bias, true);
      if (normed_ffn) {
        if constexpr (kBf16Stream) run_norm_ffn(x, layer, rows);
      } else if (pre && norm_epilogues) {
        // proj's kernel wrote LN2(x).
      } else if (pre && normed_matmuls) {
        if constexpr (kBf16Stream)
          run_norm_matmul(x, layer.ln2_weight, layer.ln2_bias, layer.fc1_image, layer.fc1_bias,
                          rows, F, true, lane_->hidden.get());
      } else if (pre) {
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::norm_only, x, nullptr,
                                                nullptr, layer.ln2_weight.get(),
                                                layer.ln2_bias.get(), rows, C, eps,
                                                lane_->normed.get(), lane_->stream);
      } else {
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::post_norm, x, nullptr,
                                                nullptr, layer.ln1_weight.get(),
                                                layer.ln1_bias.get(), rows, C, eps,
                                                lane_->normed.get(), lane_->stream);
      }
      if (!normed_matmuls && !normed_ffn)
        project(how, kScalar, lane_->normed.get(), layer.fc1_weight.get(),
                layer.fc1_bias.get(), lane_->hidden.get(), rows, C, F,
                cuda::GemmEpilogue::bias_relu);
      const bool last = i + 1 == L;
      // x += fc2(hidden) + bias, likewise; with norm_epilogues, then the next LN1 or ln_f.
      if constexpr (!kBf16Stream) {
        if (norm_epilogues) {
          const DeviceBuffer<float>& gamma = last ? final_norm_weight_ : layers_[i + 1].ln1_weight;
          const DeviceBuffer<float>& beta = last ? final_norm_bias_ : layers_[i + 1].ln1_bias;
          run_row_block_norm(lane_->hidden.get(), layer.fc2_weight, layer.fc2_bias, x, gamma,
                             beta, rows, F, last ? nullptr : lane_->normed.get());
        }
      }
      if (!normed_ffn && !norm_epilogues)
        project(how, kStream, lane_->hidden.get(), layer.fc2_weight.get(),
                stream_bias(layer.fc2_bias, layer.fc2_bias_scalar), x, rows, F, C,
                cuda::GemmEpilogue::bias, true);
      if (pre && norm_epilogues) {
        // fc2's kernel wrote the next block's LN1(x), or ln_f(x) over x.
      } else if (pre && !last && normed_matmuls) {
        // The next block's QKV normalises x itself.
      } else if (pre && !last) {
        // The next block's LN1.
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::norm_only, x, nullptr,
                                                nullptr, layers_[i + 1].ln1_weight.get(),
                                                layers_[i + 1].ln1_bias.get(), rows, C, eps,
                                                lane_->normed.get(), lane_->stream);
      } else if (pre && final_pool) {
        // ln_f comes with the pool, below.
      } else if (pre) {
        // x = ln_f(x): x is not needed afterwards, so ln_f's output overwrites it.
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::post_norm, x, nullptr,
                                                nullptr, final_norm_weight_.get(),
                                                final_norm_bias_.get(), rows, C, eps,
                                                static_cast<Scalar*>(nullptr), lane_->stream);
      } else {
        cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::post_norm, x, nullptr,
                                                nullptr, layer.ln2_weight.get(),
                                                layer.ln2_bias.get(), rows, C, eps,
                                                last ? nullptr : lane_->normed.get(),
                                                lane_->stream);
      }
    }
    if (pre && L == 0) {
      cuda::launch_residual_layernorm<Scalar>(cuda::ResidualMode::post_norm, x, nullptr,
                                              nullptr, final_norm_weight_.get(),
                                              final_norm_bias_.get(), rows, C, eps,
                                              static_cast<Scalar*>(nullptr), lane_->stream);
    }
    if (final_pool) {
      cuda::launch_layernorm_mean_pool_head<Scalar>(
          x, final_norm_weight_.get(), final_norm_bias_.get(), eps, head_weight_.get(),
          head_bias_.get(), count, T, C, config_.output_scale, config_.output_offset,
          lane_->final_pool_partial.get(), lane_->final_pool_arrivals.get(), out, lane_->stream);
    }
    if (!final_pool)
      cuda::launch_mean_pool_head<Scalar>(x, head_weight_.get(), head_bias_.get(), count, T,
                                          C, config_.output_scale, config_.output_offset,
                                          lane_->pooled.get(), out, lane_->stream);
  }

  void capture_single_query_graph() {
    lane_ = lanes_[0].get();  // on stream_, which the capture records
    const int T = config_.tokens();
    float* risk = single_inputs_.get();
    const int* start = reinterpret_cast<const int*>(single_inputs_.get() + T);
    const int* goal = start + 1;
    // One eager run first: cuBLASLt picks its algorithms and kernels set their attributes, which
    // must not happen inside a capture.
    CUDA_CHECK(cudaMemsetAsync(single_inputs_.get(), 0, sizeof(float) * (T + 2), lane_->stream));
    run_chunk(risk, start, goal, 1, lane_->chunk_out.get());
    CUDA_CHECK(cudaStreamSynchronize(lane_->stream));

    cudaGraph_t graph = nullptr;
    CUDA_CHECK(cudaStreamBeginCapture(stream_, cudaStreamCaptureModeThreadLocal));
    if (fused_kernel_active()) {
      // The fused kernel reads the staged query and writes the table through the mapped pinned
      // buffers themselves (each block reads its inputs once): one graph node, no copies.
      float* staged_in = nullptr;
      float* staged_out = nullptr;
      CUDA_CHECK(cudaHostGetDevicePointer(reinterpret_cast<void**>(&staged_in),
                                          single_staging_in_.get(), 0));
      CUDA_CHECK(cudaHostGetDevicePointer(reinterpret_cast<void**>(&staged_out),
                                          single_staging_out_.get(), 0));
      const int* staged_start = reinterpret_cast<const int*>(staged_in + T);
      run_chunk(staged_in, staged_start, staged_start + 1, 1, staged_out);
    } else {
      CUDA_CHECK(cudaMemcpyAsync(single_inputs_.get(), single_staging_in_.get(),
                                 sizeof(float) * (T + 2), cudaMemcpyHostToDevice, lane_->stream));
      run_chunk(risk, start, goal, 1, lane_->chunk_out.get());
      CUDA_CHECK(cudaMemcpyAsync(single_staging_out_.get(), lane_->chunk_out.get(),
                                 sizeof(float) * T, cudaMemcpyDeviceToHost, lane_->stream));
    }
    CUDA_CHECK(cudaStreamEndCapture(stream_, &graph));
    const cudaError_t status = cudaGraphInstantiate(&graph_exec_, graph, 0);
    cudaGraphDestroy(graph);
    CUDA_CHECK(status);
  }

  TransformerConfig config_;
  std::size_t weight_bytes_ = 0;
  int chunk_ = 1;
  cudaStream_t stream_ = nullptr;
  // fused_enabled_by_default: on for d_model 128 (bench/HISTORY.md, "v4 measured", "v5 measured").
  bool fused_enabled_ = fused_enabled_by_default(config_);
  cuda::FusedModel fused_;
  // The 32-row variant where fused_ has 16 rows and 32 fit (rows_per_block 0 otherwise), and how
  // many clusters of each run at once (fused_for_batch).
  cuda::FusedModel fused_wide_;
  int clusters_of_16_ = 0, clusters_of_32_ = 0;
  // The fused ln_f + pool of the per-op path (set_fused_final_pool), for chunks up to chunk_.
  bool fused_final_pool_ = false;
  DeviceBuffer<__nv_bfloat16> fused_scratch_;  // K/V of the fused kernel
  DeviceBuffer<__nv_bfloat16> fused_weight_stream_;  // the fused kernel's weight ring source
  DeviceBuffer<unsigned char> fused_layer_params_;     // its blocks' small parameters
  cudaGraphExec_t graph_exec_ = nullptr;
  // The resident single query (set_resident_single_query): made at its first query.
  bool resident_enabled_ = resident_enabled_by_default();
  bool resident_supported_ = false;  // prepare_fused: cuda::fused_resident_supports(fused_)
  long long resident_idle_us_ = resident_idle_us_by_default();
  std::unique_ptr<cuda::FusedResident> resident_;
  bool resident_in_flight_ = false;
  cuda::LtGemm gemm_;

  DeviceBuffer<Scalar> input_weight_scalar_;  // full: (T*C, T)
  DeviceBuffer<float> input_weight_float_;    // cell: (C, 2)
  DeviceBuffer<float> input_bias_, start_embedding_, goal_embedding_, position_embedding_;
  std::vector<Layer> layers_;
  DeviceBuffer<float> final_norm_weight_, final_norm_bias_;
  DeviceBuffer<Scalar> head_weight_;
  DeviceBuffer<float> head_bias_;

  bool bf16_residual_ = false;
  // LN1 + QKV and LN2 + fc1 as normed matmuls on the bf16 stream (set_norm_matmul).
  bool norm_matmul_supported_ = false;
  bool norm_matmul_ = false;
  // The small chunks' projections on the row-block matmul (set_row_block_matmul), and proj and
  // fc2 with the LayerNorm after them (set_norm_epilogue).
  bool row_block_matmul_supported_ = false;
  bool norm_epilogue_supported_ = false;
  bool norm_epilogue_ = false;
  bool row_block_matmul_ = false;
  // Each shape's answer from cuda::row_block_matmul_choice (a width, or 0 for cuBLASLt), kept
  // here so that a pass's projections skip that function's process-wide lock.
  using RowBlockShape = std::tuple<int, int, int, int, int, bool>;
  std::map<RowBlockShape, int> row_block_widths_;
  // LN2 + fc1 + fc2 as the normed FFN on the bf16 stream (set_norm_ffn), for chunks of
  // kNormFfnMinBatch queries or more.
  bool norm_ffn_prepared_ = false;
  bool norm_ffn_supported_ = false;
  bool norm_ffn_ = false;
  std::vector<std::unique_ptr<Lane>> lanes_;  // lanes_[0] runs on stream_
  Lane* lane_ = nullptr;  // the lane run_chunk and what it calls enqueue on
  cudaEvent_t fork_ = nullptr;
  DeviceBuffer<float> single_inputs_;
  PinnedBuffer<float> single_staging_in_;
  PinnedBuffer<float> single_staging_out_;
};

}  // namespace

CudaTransformer::CudaTransformer(const TransformerWeights& weights, CudaPrecision precision,
                                 int max_chunk) {
  if (precision == CudaPrecision::bf16)
    engine_ = std::make_unique<EngineImpl<__nv_bfloat16>>(weights, max_chunk);
  else
    engine_ = std::make_unique<EngineImpl<float>>(weights, max_chunk);
}

CudaTransformer::~CudaTransformer() = default;

const TransformerConfig& CudaTransformer::config() const { return engine_->config(); }
CudaPrecision CudaTransformer::precision() const { return engine_->precision(); }
int CudaTransformer::max_chunk() const { return engine_->max_chunk(); }
void CudaTransformer::set_lanes(int chunk, int lanes) { engine_->set_lanes(chunk, lanes); }
int CudaTransformer::lanes() const { return engine_->lanes(); }
void* CudaTransformer::stream() const { return engine_->stream(); }
void CudaTransformer::synchronize() const { CUDA_CHECK(cudaStreamSynchronize(engine_->stream())); }
std::size_t CudaTransformer::weight_bytes() const { return engine_->weight_bytes(); }
void CudaTransformer::set_fused_kernel(bool enabled) { engine_->set_fused_kernel(enabled); }
void CudaTransformer::set_resident_single_query(bool enabled, long long idle_us) {
  engine_->set_resident_single_query(enabled, idle_us);
}
bool CudaTransformer::resident_single_query_active() const {
  return engine_->resident_single_query_active();
}
int CudaTransformer::resident_launches() const { return engine_->resident_launches(); }
bool CudaTransformer::fused_kernel_active() const { return engine_->fused_kernel_active(); }
bool CudaTransformer::fused_kernel_applies(int chunk_queries) const {
  return engine_->fused_kernel_applies(chunk_queries);
}
void CudaTransformer::set_bf16_residual(bool enabled) { engine_->set_bf16_residual(enabled); }
void CudaTransformer::set_fused_final_pool(bool enabled) { engine_->set_fused_final_pool(enabled); }
bool CudaTransformer::fused_final_pool_active() const { return engine_->fused_final_pool_active(); }
bool CudaTransformer::bf16_residual_active() const { return engine_->bf16_residual_active(); }
void CudaTransformer::set_norm_matmul(bool enabled) { engine_->set_norm_matmul(enabled); }
bool CudaTransformer::norm_matmul_active() const { return engine_->norm_matmul_active(); }
void CudaTransformer::set_norm_ffn(bool enabled) { engine_->set_norm_ffn(enabled); }
bool CudaTransformer::norm_ffn_active() const { return engine_->norm_ffn_active(); }
bool CudaTransformer::norm_matmul_applies(int chunk) const {
  return engine_->norm_matmul_applies(chunk);
}
bool CudaTransformer::norm_ffn_applies(int chunk) const { return engine_->norm_ffn_applies(chunk); }
void CudaTransformer::set_row_block_matmul(bool enabled) { engine_->set_row_block_matmul(enabled); }
bool CudaTransformer::row_block_matmul_active() const { return engine_->row_block_matmul_active(); }
bool CudaTransformer::row_block_matmul_applies(int chunk) const {
  return engine_->row_block_matmul_applies(chunk);
}
void CudaTransformer::set_norm_epilogue(bool enabled) { engine_->set_norm_epilogue(enabled); }
bool CudaTransformer::norm_epilogue_active() const { return engine_->norm_epilogue_active(); }
bool CudaTransformer::norm_epilogue_applies(int chunk) const {
  return engine_->norm_epilogue_applies(chunk);
}
CudaTransformer::FusedPhaseProfile CudaTransformer::fused_phase_profile(const float* risk,
                                                                       int start, int goal,
                                                                       int runs) {
  return engine_->fused_phase_profile(risk, start, goal, runs);
}

// Measured on an H100 (bench/HISTORY.md v14): the bf16 stream was the fastest path in every row
// timed, 10-15% faster than the default float32-stream path at 512 and 4096 queries for both
// compact models (compact-128 at 4096: 10,285 against 11,542 us; compact-256: 26,365 against
// 31,121), and 3.5% faster than the fastest float32-stream path (then the fused FFN, 10,660).
// On the shipped weights its error against the Eigen model equals the float32 stream's (1.3e-3
// and 6.3e-4); on random weights it is about twice it (1.2e-3 against 6.9e-4).
bool CudaTransformer::default_bf16_residual() {
  const char* value = std::getenv("RISKSTAR_CUDA_RESIDUAL");
  const std::string setting = value == nullptr ? "" : value;
  return setting != "float32";  // unset or bf16: the bf16 stream
}

// ln_f, the pool and the head fused (set_fused_final_pool) unless
// RISKSTAR_CUDA_FINAL_POOL=unfused: the unfused end normalises the whole stream in place and
// reads it back. On an H100 at 4096 queries the fused end took 212 us where the unfused one took
// 629 in three kernels (compact-128, bench/HISTORY.md v15).
bool CudaTransformer::default_fused_final_pool() {
  const char* value = std::getenv("RISKSTAR_CUDA_FINAL_POOL");
  return value == nullptr || std::string(value) != "unfused";
}

// RISKSTAR_CUDA_NORM_MATMUL=1 or =0 decides; unset, on (where the kernel takes the model:
// set_norm_matmul). Since the normed FFN became the default (bench/HISTORY.md "v28") it does LN1 +
// QKV of chunks of 64 queries or more, and LN2 + fc1 too under 64 at d_model 128 only
// (norm_matmul_applies). Beside the LayerNorm kernels + cuBLASLt in one run, with the normed FFN
// on, at compact-256: on an H100 3.1-3.3% faster at 4096 queries and 0.3-0.7% at 512; on an
// H200 0.3-0.9% faster at 4096 and 0.5-0.7% slower at 512. compact-128: faster on both cards
// since v25e.
bool CudaTransformer::default_norm_matmul() {
  const char* value = std::getenv("RISKSTAR_CUDA_NORM_MATMUL");
  return value == nullptr || std::string(value) != "0";
}

// RISKSTAR_CUDA_NORM_FFN=1 or =0 decides; unset, on (where the kernel takes the model:
// set_norm_ffn). Beside the per-op FFN in one run (bench/HISTORY.md "v28"), at 4096 queries
// against the earlier defaults: on an H100 17% faster at compact-128 and 10.2-10.7% at
// compact-256 (with the normed matmul for LN1 + QKV); on an H200 10% and 0.1-0.4%.
bool CudaTransformer::default_norm_ffn() {
  const char* value = std::getenv("RISKSTAR_CUDA_NORM_FFN");
  return value == nullptr || std::string(value) != "0";
}

// On unless RISKSTAR_CUDA_ROW_BLOCK_MATMUL=0: where it takes a projection, it was timed against
// cuBLASLt on that shape first (bench/HISTORY.md "v31").
bool CudaTransformer::default_row_block_matmul() {
  const char* value = std::getenv("RISKSTAR_CUDA_ROW_BLOCK_MATMUL");
  return value == nullptr || std::string(value) != "0";
}

// RISKSTAR_CUDA_NORM_EPILOGUE=1 or =0 decides; unset, off until a GPU run has measured it
// (bench/HISTORY.md "v36").
bool CudaTransformer::default_norm_epilogue() {
  const char* value = std::getenv("RISKSTAR_CUDA_NORM_EPILOGUE");
  return value != nullptr && std::string(value) == "1";
}

void CudaTransformer::forward(const float* risk, const int* start, const int* goal, int batch,
                              float* out) {
  if (batch <= 0) return;
  engine_->forward(risk, start, goal, batch, out);
}

void CudaTransformer::begin_single_query(const float* risk, int start, int goal) {
  engine_->begin_single_query(risk, start, goal);
}

void CudaTransformer::finish_single_query(float* out) { engine_->finish_single_query(out); }

void CudaTransformer::forward_device(const float* risk, const int* start, const int* goal,
                                     int batch, float* out) {
  if (batch <= 0) return;
  engine_->forward_device(risk, start, goal, batch, out);
}

double CudaTransformer::flops_per_query() const {
  const TransformerConfig& c = config();
  const double T = c.tokens(), C = c.d_model, F = c.d_ff;
  double flops = c.input_kind == InputKind::full ? 2.0 * T * T * C : 0.0;
  flops += c.n_layers * (2.0 * T * (4.0 * C * C + 2.0 * C * F) + 4.0 * T * T * C);
  flops += 2.0 * T * C;  // head after pooling
  return flops;
}

bool CudaTransformer::device_available(std::string* why) {
  int count = 0;
  const cudaError_t status = cudaGetDeviceCount(&count);
  if (status != cudaSuccess || count == 0) {
    if (why != nullptr)
      // Without a GPU the runtime's own words are "driver version is insufficient", which reads
      // as a call for a driver update: say first that no usable GPU was found.
      *why = std::string("no usable CUDA GPU on this machine (the CUDA runtime says: ") +
             (status != cudaSuccess ? cudaGetErrorString(status) : "no device") + ")";
    cudaGetLastError();  // clear the sticky-free error so later calls start clean
    return false;
  }
  return cuda::cublas_lt_available(why);
}

std::string CudaTransformer::device_name() {
  int device = 0;
  CUDA_CHECK(cudaGetDevice(&device));
  cudaDeviceProp properties{};
  CUDA_CHECK(cudaGetDeviceProperties(&properties, device));
  return properties.name;
}

namespace {

// The planner's backend: float32 by default (matches the CPU to float32 rounding, so search
// results agree); --precision bf16 trades that for speed.
class CudaBackend final : public InferenceBackend {
 public:
  CudaBackend(std::shared_ptr<const TransformerWeights> weights, CudaPrecision precision)
      : weights_(std::move(weights)), model_(*weights_, precision) {}

  void forward(const float* risk, const int* start, const int* goal, int batch,
               float* out) override {
    model_.forward(risk, start, goal, batch, out);
  }
  void begin_forward_one(const float* risk, int start, int goal) override {
    model_.begin_single_query(risk, start, goal);
  }
  void finish_forward_one(float* out) override { model_.finish_single_query(out); }
  const char* device() const override { return "cuda"; }
  std::string description() const override {
    return "cuda (" + CudaTransformer::device_name() + ", " +
           cuda_precision_name(model_.precision()) + ")";
  }

 private:
  std::shared_ptr<const TransformerWeights> weights_;
  CudaTransformer model_;
};

}  // namespace

std::unique_ptr<InferenceBackend> make_cuda_backend(std::shared_ptr<const TransformerWeights> weights,
                                                    InferencePrecision precision,
                                                    std::string* why_unavailable) {
  std::string why;
  // A model the kernels cannot run leaves the GPU unusable for it, as no GPU would: "auto" goes
  // to the CPU with this reason, "cuda" stops with it.
  if (!CudaTransformer::device_available(&why) ||
      !(why = unsupported_reason(weights->config, weights->source)).empty()) {
    if (why_unavailable != nullptr) *why_unavailable = why;
    return nullptr;
  }
  return std::make_unique<CudaBackend>(
      std::move(weights), precision == InferencePrecision::bf16 ? CudaPrecision::bf16 : CudaPrecision::f32);
}

}  // namespace riskstar
