// GPU inference benchmarks of CudaTransformer: batch-1 latency end to end (host risk map in, host
// heuristic table out: H2D, graph replay, D2H) and device throughput at batch 8 to 4096, for the
// paper configuration and the compact presets, float32 and bf16. GPU time is measured with CUDA
// events (UseManualTime); the end-to-end latency with the host clock, since it ends on the host.
// Weights: random (seeded) unless $RISKSTAR_BENCH_WEIGHTS names a folder, where <preset>.safetensors
// is loaded if present and written otherwise (so bench/torch_inference.py runs the same weights).
// Without a GPU every benchmark reports SkipWithError.
#include <benchmark/benchmark.h>

#if defined(RISKSTAR_HAVE_CUDA)
#include <cuda_runtime.h>

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <initializer_list>
#include <map>
#include <memory>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "kernels/cuda/cuda_check.cuh"
#include "kernels/cuda/device_buffer.h"
#include "kernels/cuda/transformer_cuda.h"
#include "kernels/transformer_config.h"

namespace riskstar {
namespace {

const char* kPresets[] = {"paper", "compact-128", "compact-256"};

bool gpu_missing(benchmark::State& state) {
  std::string why;
  if (CudaTransformer::device_available(&why)) return false;
  state.SkipWithError(("no GPU: " + why).c_str());
  return true;
}

// The run's weights and models, one per preset and (preset, precision), kept for the whole run
// (uploads are slow for the paper size). main() destroys the models before it returns: left to
// the static destructors at exit, their cuBLASLt handles and plans could be destroyed after
// libraries' own exit-time teardown. One run ended in "double free or corruption" at exit after
// its last benchmark (bench/HISTORY.md, "v9 and v10 measured"); it did not come back in six more, so this
// order is the safer one, not a proven fix.
std::map<std::string, TransformerWeights>& weight_cache() {
  static std::map<std::string, TransformerWeights> cache;
  return cache;
}
std::map<std::pair<std::string, int>, std::unique_ptr<CudaTransformer>>& model_cache() {
  static std::map<std::pair<std::string, int>, std::unique_ptr<CudaTransformer>> cache;
  return cache;
}

const TransformerWeights& bench_weights(const std::string& preset) {
  auto& cache = weight_cache();
  auto found = cache.find(preset);
  if (found != cache.end()) return found->second;
  TransformerWeights weights;
  const char* folder = std::getenv("RISKSTAR_BENCH_WEIGHTS");
  const std::filesystem::path file =
      folder != nullptr ? std::filesystem::path(folder) / (preset + ".safetensors") : "";
  if (folder != nullptr && std::filesystem::exists(file)) {
    weights = load_transformer(file.string());
  } else {
    weights = random_transformer(transformer_preset(preset), 2026);
    if (folder != nullptr) {
      std::filesystem::create_directories(folder);
      save_transformer(file.string(), weights);
    }
  }
  return cache.emplace(preset, std::move(weights)).first->second;
}

CudaTransformer& bench_model(const std::string& preset, CudaPrecision precision) {
  auto& cache = model_cache();
  auto key = std::make_pair(preset, static_cast<int>(precision));
  auto found = cache.find(key);
  if (found != cache.end()) return *found->second;
  auto model = std::make_unique<CudaTransformer>(bench_weights(preset), precision);
  return *cache.emplace(key, std::move(model)).first->second;
}

struct HostQueries {
  std::vector<float> risk;
  std::vector<int> start, goal;
};

HostQueries make_queries(const TransformerConfig& config, int batch, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> unit(0.0f, 1.0f);
  const int T = config.tokens();
  HostQueries q;
  q.risk.resize(static_cast<std::size_t>(batch) * T);
  for (float& r : q.risk) {
    const float u = unit(rng);
    r = u < 0.2f ? 1.0f : (u < 0.4f ? 0.0f : 0.01f * unit(rng));
  }
  for (int b = 0; b < batch; ++b) {
    q.start.push_back(static_cast<int>(rng() % T));
    q.goal.push_back(static_cast<int>(rng() % T));
  }
  return q;
}

void set_model_counters(benchmark::State& state, const CudaTransformer& model, int batch) {
  state.counters["weight_MB"] = static_cast<double>(model.weight_bytes()) / 1e6;
  state.counters["GFLOP_per_query"] = model.flops_per_query() / 1e9;
  state.counters["batch"] = batch;
  state.SetItemsProcessed(state.iterations() * batch);
}

// Which small-batch path a row measures (where the model takes it; others run per-op anyway):
// per_op, the default (cuBLASLt + the LayerNorm kernels; for bf16 pre-norm models on the bf16
// residual stream above 8 queries, where the other per-op rows keep the float32 stream);
// fused, the whole-model kernel (on by default for compact-128 only); fused_resident, its single
// query through the resident kernel (CudaTransformer::set_resident_single_query);
// float32_stream, the per-op path on the float32 residual stream; bf16_residual, the per-op path
// on the bf16 residual stream (CudaTransformer::set_bf16_residual; the default since v14) with
// the unfused end (ln_f in place, then the pool and the head): for bf16 pre-norm models the
// default path but for the end, fused by default since v15; fused_pool, the per-op path on the
// float32 stream ending in one ln_f + pool + head kernel (CudaTransformer::set_fused_final_pool);
// then the default path with its LayerNorms named: layernorm_kernels, LN1 + QKV and LN2 + fc1 as
// the LayerNorm kernels + cuBLASLt (the default for compact-256 until v28); norm_matmul, both as
// normed matmuls (CudaTransformer::set_norm_matmul; the default for compact-128 until v28);
// norm_ffn, each FFN sublayer as the normed FFN (CudaTransformer::set_norm_ffn) and LN1 + QKV as
// the LayerNorm kernels + cuBLASLt; norm_ffn_norm_matmul, the normed FFN and LN1 + QKV as a
// normed matmul (the default since v28).
enum class Path {
  per_op, fused, fused_resident, float32_stream, bf16_residual, fused_pool, norm_matmul,
  layernorm_kernels, norm_ffn, norm_ffn_norm_matmul
};

void select_path(CudaTransformer& model, Path path) {
  model.set_fused_kernel(path == Path::fused || path == Path::fused_resident);
  model.set_resident_single_query(path == Path::fused_resident);
  // The four LayerNorm rows name their kernels; every other row takes the defaults.
  const bool layernorm_row = path == Path::layernorm_kernels || path == Path::norm_matmul ||
                             path == Path::norm_ffn || path == Path::norm_ffn_norm_matmul;
  model.set_norm_matmul(path == Path::norm_matmul || path == Path::norm_ffn_norm_matmul ||
                        (!layernorm_row && CudaTransformer::default_norm_matmul()));
  model.set_norm_ffn(path == Path::norm_ffn || path == Path::norm_ffn_norm_matmul ||
                     (!layernorm_row && CudaTransformer::default_norm_ffn()));
  const bool default_stream = path == Path::per_op || layernorm_row;
  // The bf16_residual row keeps the unfused end: beside the default row, the fused end's gain on
  // the bf16 stream.
  model.set_fused_final_pool(path == Path::fused_pool ||
                             (default_stream && CudaTransformer::default_fused_final_pool()));
  // The stream (per_op and the LayerNorm rows: the default, the bf16 stream where the model
  // takes it).
  if (path == Path::bf16_residual) model.set_bf16_residual(true);
  else if (default_stream)
    model.set_bf16_residual(CudaTransformer::default_bf16_residual());
  else model.set_bf16_residual(false);
}

void set_path_counters(benchmark::State& state, const CudaTransformer& model, int batch) {
  const int chunk = std::min(batch, model.max_chunk());
  const bool fused = model.fused_kernel_applies(chunk);
  state.counters["fused"] = fused ? 1 : 0;
  if (fused && batch == 1 && model.resident_single_query_active())
    state.SetLabel("fused kernel, resident");
  else if (fused)
    state.SetLabel("fused kernel");
  else if (batch > 8)
    state.SetLabel(std::string(model.bf16_residual_active() ? "bf16 stream" : "float32 stream") +
                   (model.fused_final_pool_active() ? ", fused final pool" : "") +
                   (model.norm_matmul_applies(chunk) ? ", normed matmuls" : "") +
                   (model.norm_ffn_applies(chunk) ? ", normed FFN" : ""));
  else if (model.row_block_matmul_applies(chunk) || model.norm_epilogue_applies(chunk))
    state.SetLabel(std::string(model.row_block_matmul_applies(chunk)
                                   ? "row-block matmul where it wins"
                                   : "cuBLASLt") +
                   (model.norm_epilogue_applies(chunk) ? ", LayerNorm epilogues" : ""));
}

// Host risk map in, host table out: what the planner waits for per query.
void BM_LatencyEndToEnd(benchmark::State& state, std::string preset, CudaPrecision precision,
                        Path path) {
  if (gpu_missing(state)) return;
  CudaTransformer& model = bench_model(preset, precision);
  select_path(model, path);
  const int T = model.config().tokens();
  // Rotate among 16 queries so no run reuses the last one's inputs.
  const HostQueries q = make_queries(model.config(), 16, 1);
  std::vector<float> out(T);
  model.forward(q.risk.data(), q.start.data(), q.goal.data(), 1, out.data());  // capture
  int i = 0;
  for (auto _ : state) {
    const auto begin = std::chrono::steady_clock::now();
    model.forward(q.risk.data() + i * T, &q.start[i], &q.goal[i], 1, out.data());
    const auto end = std::chrono::steady_clock::now();
    state.SetIterationTime(std::chrono::duration<double>(end - begin).count());
    i = (i + 1) % 16;
  }
  set_model_counters(state, model, 1);
  set_path_counters(state, model, 1);
}

// Inputs already on the device, CUDA events around the forward pass (no graph for batch > 1;
// the launches of a large batch are hidden behind its kernels).
void BM_DeviceBatch(benchmark::State& state, std::string preset, CudaPrecision precision,
                    Path path) {
  if (gpu_missing(state)) return;
  const int batch = static_cast<int>(state.range(0));
  CudaTransformer& model = bench_model(preset, precision);
  select_path(model, path);
  const HostQueries q = make_queries(model.config(), batch, 2);
  cuda::DeviceBuffer<float> risk(q.risk.size()), out(q.risk.size());
  cuda::DeviceBuffer<int> start(batch), goal(batch);
  CUDA_CHECK(cudaMemcpy(risk.get(), q.risk.data(), q.risk.size() * 4, cudaMemcpyHostToDevice));
  CUDA_CHECK(cudaMemcpy(start.get(), q.start.data(), batch * 4, cudaMemcpyHostToDevice));
  CUDA_CHECK(cudaMemcpy(goal.get(), q.goal.data(), batch * 4, cudaMemcpyHostToDevice));
  auto stream = static_cast<cudaStream_t>(model.stream());
  model.forward_device(risk.get(), start.get(), goal.get(), batch, out.get());  // warm-up
  model.synchronize();
  cudaEvent_t begin, end;
  CUDA_CHECK(cudaEventCreate(&begin));
  CUDA_CHECK(cudaEventCreate(&end));
  for (auto _ : state) {
    CUDA_CHECK(cudaEventRecord(begin, stream));
    model.forward_device(risk.get(), start.get(), goal.get(), batch, out.get());
    CUDA_CHECK(cudaEventRecord(end, stream));
    CUDA_CHECK(cudaEventSynchronize(end));
    float ms = 0.0f;
    CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
    state.SetIterationTime(ms / 1e3);
  }
  CUDA_CHECK(cudaEventDestroy(begin));
  CUDA_CHECK(cudaEventDestroy(end));
  set_model_counters(state, model, batch);
  set_path_counters(state, model, batch);
}

// The card's device-memory bandwidth as a large copy sees it (bytes read + bytes written).
void BM_DeviceCopy(benchmark::State& state) {
  if (gpu_missing(state)) return;
  const std::size_t bytes = std::size_t{1} << 30;
  cuda::DeviceBuffer<unsigned char> a(bytes), b(bytes);
  CUDA_CHECK(cudaMemset(a.get(), 1, bytes));
  cudaEvent_t begin, end;
  CUDA_CHECK(cudaEventCreate(&begin));
  CUDA_CHECK(cudaEventCreate(&end));
  for (auto _ : state) {
    CUDA_CHECK(cudaEventRecord(begin));
    CUDA_CHECK(cudaMemcpyAsync(b.get(), a.get(), bytes, cudaMemcpyDeviceToDevice));
    CUDA_CHECK(cudaEventRecord(end));
    CUDA_CHECK(cudaEventSynchronize(end));
    float ms = 0.0f;
    CUDA_CHECK(cudaEventElapsedTime(&ms, begin, end));
    state.SetIterationTime(ms / 1e3);
  }
  state.SetBytesProcessed(state.iterations() * 2 * static_cast<std::int64_t>(bytes));
  CUDA_CHECK(cudaEventDestroy(begin));
  CUDA_CHECK(cudaEventDestroy(end));
}

// The registration both row kinds share: CUDA-event (device) or host-clock (end-to-end) times
// handed to Google Benchmark as manual time, in microseconds, at least 0.2 s a row.
benchmark::internal::Benchmark* timed_row(benchmark::internal::Benchmark* row) {
  return row->UseManualTime()->Unit(benchmark::kMicrosecond)->MinTime(0.2);
}

void latency_row(const std::string& name, const char* preset, CudaPrecision precision,
                 Path path) {
  timed_row(benchmark::RegisterBenchmark(name.c_str(), BM_LatencyEndToEnd, std::string(preset),
                                         precision, path));
}

benchmark::internal::Benchmark* device_row(const std::string& name, const char* preset,
                                           CudaPrecision precision, Path path,
                                           std::initializer_list<int> batches) {
  auto* row = timed_row(benchmark::RegisterBenchmark(name.c_str(), BM_DeviceBatch,
                                                     std::string(preset), precision, path));
  for (int batch : batches) row->Arg(batch);
  return row;
}

bool register_all() {
  benchmark::RegisterBenchmark("device_copy_1GiB", BM_DeviceCopy)->UseManualTime()->Unit(benchmark::kMicrosecond);
  for (const char* preset : kPresets) {
    for (CudaPrecision precision : {CudaPrecision::bf16, CudaPrecision::f32}) {
      const std::string tag = std::string(preset) + "/" + cuda_precision_name(precision);
      // The plain rows run the per-op path: the default but for compact-128 bf16, whose default
      // is the "/fused" row.
      latency_row("latency_e2e/" + tag, preset, precision, Path::per_op);
      // The compact bf16 models: "/fused" is the whole-model kernel, beside the plain (per-op)
      // rows on the same card in the same run.
      const bool fusable = std::string(preset) != "paper" && precision == CudaPrecision::bf16;
      if (fusable) {
        latency_row("latency_e2e/" + tag + "/fused", preset, precision, Path::fused);
        latency_row("latency_e2e/" + tag + "/fused_resident", preset, precision,
                    Path::fused_resident);
        device_row("device/" + tag + "/fused", preset, precision, Path::fused, {1, 8, 12, 16});
        device_row("device/" + tag + "/float32_stream", preset, precision, Path::float32_stream,
                   {64, 512, 4096});
        device_row("device/" + tag + "/fused_pool", preset, precision, Path::fused_pool,
                   {64, 512, 4096});
        device_row("device/" + tag + "/norm_matmul", preset, precision, Path::norm_matmul,
                   {64, 512, 4096});
        device_row("device/" + tag + "/layernorm_kernels", preset, precision,
                   Path::layernorm_kernels, {32, 64, 512, 4096});
        device_row("device/" + tag + "/norm_ffn", preset, precision, Path::norm_ffn,
                   {64, 512, 4096});
        device_row("device/" + tag + "/norm_ffn_norm_matmul", preset, precision,
                   Path::norm_ffn_norm_matmul, {64, 512, 4096});
      }
      if (precision == CudaPrecision::bf16) {
        if (std::string(preset) == "paper")
          device_row("device/" + tag + "/bf16_residual", preset, precision, Path::bf16_residual,
                     {512});
        else
          device_row("device/" + tag + "/bf16_residual", preset, precision, Path::bf16_residual,
                     {64, 512, 4096});
      }
      auto* device = device_row("device/" + tag, preset, precision, Path::per_op, {});
      // 32 queries: past the small batches and under the normed FFN's least chunk, where the
      // normed matmul does LN2 + fc1 (beside "/layernorm_kernels/32").
      if (fusable) device->Arg(2)->Arg(4)->Arg(12)->Arg(16)->Arg(32);
      const bool paper_f32 = std::string(preset) == "paper" && precision == CudaPrecision::f32;
      // float32 at the paper's size runs without tensor cores: 4096 queries take seconds.
      for (int batch : {1, 8, 64, 512, 4096})
        if (!(paper_f32 && batch > 512)) device->Arg(batch);
    }
  }
  return true;
}

const bool registered = register_all();

}  // namespace

void release_bench_models() {
  model_cache().clear();
  weight_cache().clear();
}
}  // namespace riskstar

#else  // no CUDA in this build: one benchmark that says so

static void BM_CudaNotBuilt(benchmark::State& state) {
  state.SkipWithError("this build has no CUDA (configure with -DRISKSTAR_CUDA=ON)");
  for (auto _ : state) {
  }
}
BENCHMARK(BM_CudaNotBuilt);

#endif

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
#if defined(RISKSTAR_HAVE_CUDA)
  riskstar::release_bench_models();
#endif
  benchmark::Shutdown();
  return 0;
}
