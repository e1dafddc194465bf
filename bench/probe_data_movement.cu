// What one GPU moves into a multiprocessor's shared memory, and what its barriers and host round
// trips cost, measured in the patterns the batch-1 kernels use (issue 5, "How far from the
// physical limit" in bench/README.md). A GPU tool (sm_90), not a benchmark suite: it prints one
// table and writes the same rows as JSON.
//   probe_data_movement [--runs 7] [--json out.json]
// Rows:
//   - stream/bulk: each block pulls the same 1.18 MB (compact-128's weights; L2-resident after the
//     first run) through a ring of shared-memory slots by bulk copies, as the fused kernel's weight
//     ring does, with nothing done to the data; blocks 1..132, slot counts and chunk sizes varied.
//     stream/bulk-distinct gives each block its own 256 KB instead (aggregate L2 reads).
//   - stream/ldg: the same bytes by 16-byte loads into registers (every thread of 8 warps).
//   - stream/multicast: a cluster's blocks each issue every c-th chunk to all c blocks at once.
//   - exchange/dsmem and exchange/l2: an all-gather of one piece a block (c pieces of P bytes), then
//     a cluster barrier, per round: the stage any split of the weights over a cluster pays, pushed
//     into the peers' shared memory by bulk copies, or written to global memory and read back by
//     one bulk copy a block.
//   - barrier/cluster and barrier/grid: one barrier (the grid's over global-memory atomics, in a
//     cooperative launch).
//   - host/graph and host/mailbox: one query's host round trip with no work in it: a CUDA graph of a
//     1 KB copy in, a kernel of one cluster of 16 blocks and a 1 KB copy out, replayed and waited
//     for; and a resident kernel that answers a flag written to mapped host memory.
// Every copied piece carries a tag that its reader checks; a row with mismatches says so. Its
// rows on an H100, and what they mean for the batch-1 targets: bench/HISTORY.md "v33".
// Exits 1 without a GPU or where the device is not compute capability 9.x.
#include <cuda_runtime.h>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include "kernels/cuda/async_copy.cuh"
#include "kernels/cuda/cuda_check.cuh"

namespace riskstar {
namespace {

using cuda::shared_address_of;

constexpr int kThreads = 256;  // 8 warps, the fused kernel's block
constexpr int kMaxSlots = 8;
constexpr int kRingOffset = 1024;  // the mbarriers sit below the ring
constexpr long kWeightBytes = 36L * 32 * 1024;  // compact-128: 3 layers x 12 chunks of 32 KB

struct BlockTiming {
  long long cycles;
  unsigned long long nanoseconds;
};

// ---- device helpers this probe needs beyond async_copy.cuh (sm_90) ----

__device__ __forceinline__ unsigned long long global_nanoseconds() {
  unsigned long long t;
  asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
  return t;
}
__device__ __forceinline__ unsigned cluster_rank() {
  unsigned r;
  asm volatile("mov.u32 %0, %%cluster_ctarank;" : "=r"(r));
  return r;
}
__device__ __forceinline__ unsigned cluster_size() {
  unsigned n;
  asm volatile("mov.u32 %0, %%cluster_nctarank;" : "=r"(n));
  return n;
}
__device__ __forceinline__ void mbarrier_init(uint64_t* bar, unsigned arrivals) {
  asm volatile("mbarrier.init.shared::cta.b64 [%0], %1;" ::"r"(shared_address_of(bar)),
               "r"(arrivals)
               : "memory");
}
// The address of `local`'s offset in block `rank` of the cluster (shared::cluster window).
__device__ __forceinline__ uint32_t remote_address(const void* local, unsigned rank) {
  uint32_t remote;
  asm volatile("mapa.shared::cluster.u32 %0, %1, %2;"
               : "=r"(remote)
               : "r"(shared_address_of(local)), "r"(rank));
  return remote;
}
__device__ __forceinline__ void arrive_remote(uint64_t* bar, unsigned rank) {
  asm volatile("mbarrier.arrive.release.cluster.shared::cluster.b64 _, [%0];" ::"r"(
                   remote_address(bar, rank))
               : "memory");
}
__device__ __forceinline__ void wait_parity_cluster(uint64_t* bar, uint32_t parity) {
  asm volatile(
      "{\n"
      ".reg .pred ready;\n"
      "PROBE_WAIT:\n"
      "mbarrier.try_wait.parity.acquire.cluster.shared::cta.b64 ready, [%0], %1;\n"
      "@!ready bra PROBE_WAIT;\n"
      "}\n" ::"r"(shared_address_of(bar)),
      "r"(parity)
      : "memory");
}
__device__ __forceinline__ void bulk_copy_multicast(void* destination, const void* source,
                                                    uint32_t bytes, uint64_t* bar, uint16_t mask) {
  asm volatile(
      "cp.async.bulk.shared::cluster.global.mbarrier::complete_tx::bytes.multicast::cluster "
      "[%0], [%1], %2, [%3], %4;" ::"r"(shared_address_of(destination)),
      "l"(source), "r"(bytes), "r"(shared_address_of(bar)), "h"(mask)
      : "memory");
}
// Shared -> shared of block `rank`, completing on that block's mbarrier at `bar`'s offset.
__device__ __forceinline__ void bulk_copy_to_peer(void* destination, const void* source,
                                                  uint32_t bytes, uint64_t* bar, unsigned rank) {
  asm volatile(
      "cp.async.bulk.shared::cluster.shared::cta.mbarrier::complete_tx::bytes [%0], [%1], %2, "
      "[%3];" ::"r"(remote_address(destination, rank)),
      "r"(shared_address_of(source)), "r"(bytes), "r"(remote_address(bar, rank))
      : "memory");
}
__device__ __forceinline__ void cluster_barrier() {
  asm volatile(
      "barrier.cluster.arrive.release.aligned;\n"
      "barrier.cluster.wait.acquire.aligned;\n" ::
          : "memory");
}
// The cluster barrier, once every block's mbarriers are initialised (visible to its peers).
__device__ __forceinline__ void cluster_sync_all() {
  asm volatile("fence.mbarrier_init.release.cluster;\n" ::: "memory");
  cluster_barrier();
}
__device__ __forceinline__ void fence_proxy_async_global() {
  asm volatile("fence.proxy.async.global;" ::: "memory");
}

struct Ring {
  uint64_t* full;
  uint64_t* empty;
  uint8_t* slots;
};
__device__ Ring ring_in(uint8_t* shared, int slot_count) {
  auto* bars = reinterpret_cast<uint64_t*>(shared);
  return {bars, bars + slot_count, shared + kRingOffset};
}

// Word w of the source holds w, so a reader knows what each chunk must hold.
__global__ void fill_index_kernel(uint32_t* words, long count) {
  for (long i = blockIdx.x * static_cast<long>(blockDim.x) + threadIdx.x; i < count;
       i += static_cast<long>(gridDim.x) * blockDim.x)
    words[i] = static_cast<uint32_t>(i);
}

__device__ void record(BlockTiming* timing, long long cycles0, unsigned long long ns0) {
  if (threadIdx.x == 0)
    timing[blockIdx.x] = {clock64() - cycles0, global_nanoseconds() - ns0};
}

// Thread 0 copies chunk i into slot i % slots once the 7 consumer warps have released it; each
// consumer lane checks one word of every chunk.
__global__ void __launch_bounds__(kThreads)
    stream_bulk_kernel(const uint8_t* source, long region_bytes, bool shared_region,
                       int chunk_bytes, int slot_count, int chunks, BlockTiming* timing,
                       unsigned* mismatches) {
  extern __shared__ __align__(128) uint8_t shared[];
  const Ring ring = ring_in(shared, slot_count);
  const int warp = static_cast<int>(threadIdx.x) / 32, lane = static_cast<int>(threadIdx.x) % 32;
  if (threadIdx.x == 0)
    for (int s = 0; s < slot_count; ++s) {
      mbarrier_init(ring.full + s, 1);
      mbarrier_init(ring.empty + s, kThreads / 32 - 1);
    }
  __syncthreads();
  const long region_offset = shared_region ? 0 : blockIdx.x * region_bytes;
  const long chunks_per_region = region_bytes / chunk_bytes;
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  if (warp == 0) {
    if (lane == 0)
      for (int i = 0; i < chunks; ++i) {
        const int s = i % slot_count, use = i / slot_count;
        if (use > 0) cuda::mbarrier_wait_parity(ring.empty + s, (use - 1) & 1);
        cuda::bulk_copy_counted(ring.slots + static_cast<long>(s) * chunk_bytes,
                                source + region_offset + (i % chunks_per_region) * chunk_bytes,
                                chunk_bytes, ring.full + s);
      }
  } else {
    unsigned wrong = 0;
    const int word = (warp - 1) * 32 + lane;
    for (int i = 0; i < chunks; ++i) {
      const int s = i % slot_count;
      cuda::mbarrier_wait_parity(ring.full + s, (i / slot_count) & 1);
      const uint32_t expected = static_cast<uint32_t>(
          (region_offset + (i % chunks_per_region) * chunk_bytes) / 4 + word);
      wrong += reinterpret_cast<const uint32_t*>(ring.slots + static_cast<long>(s) * chunk_bytes)[word] !=
               expected;
      __syncwarp();
      if (lane == 0) cuda::mbarrier_arrive_here(ring.empty + s);
    }
    if (wrong != 0) atomicAdd(mismatches, wrong);
  }
  __syncthreads();
  record(timing, cycles0, ns0);
}

// Every thread streams 16-byte L2 loads (Depth in flight) and folds them into a register.
template <int Depth>
__global__ void __launch_bounds__(kThreads)
    stream_ldg_kernel(const uint4* source, long region_vectors, bool shared_region, int passes,
                      BlockTiming* timing, unsigned* sink) {
  const uint4* base = source + (shared_region ? 0 : blockIdx.x * region_vectors);
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  uint32_t fold = 0;
  for (int pass = 0; pass < passes; ++pass)
    for (long j = threadIdx.x; j < region_vectors; j += static_cast<long>(Depth) * kThreads) {
      uint4 v[Depth];
#pragma unroll
      for (int u = 0; u < Depth; ++u) {
        const long k = j + u * kThreads;
        v[u] = k < region_vectors ? __ldcg(base + k) : make_uint4(0, 0, 0, 0);
      }
#pragma unroll
      for (int u = 0; u < Depth; ++u) fold ^= v[u].x ^ v[u].y ^ v[u].z ^ v[u].w;
    }
  if (fold == 0x9e3779b9u) *sink = fold;  // keeps the loads
  __syncthreads();
  record(timing, cycles0, ns0);
}

// Chunk i is issued by block i % c of the cluster to every block; each block's consumer warp
// expects it on its own full barrier and, once it has read it, releases the slot on the empty
// barrier of the block that issues the chunk that next fills the slot (c arrivals a phase).
__global__ void __launch_bounds__(kThreads)
    stream_multicast_kernel(const uint8_t* source, long region_bytes, int chunk_bytes,
                            int slot_count, int chunks, BlockTiming* timing, unsigned* mismatches) {
  extern __shared__ __align__(128) uint8_t shared[];
  const Ring ring = ring_in(shared, slot_count);
  const unsigned rank = cluster_rank(), c = cluster_size();
  const int warp = static_cast<int>(threadIdx.x) / 32, lane = static_cast<int>(threadIdx.x) % 32;
  if (threadIdx.x == 0)
    for (int s = 0; s < slot_count; ++s) {
      mbarrier_init(ring.full + s, 1);
      mbarrier_init(ring.empty + s, c);
      // Each chunk is expected before any block can issue it (below: before the slot's release).
      if (s < chunks) cuda::arrive_expecting_bytes(ring.full + s, chunk_bytes);
    }
  cluster_sync_all();
  const long chunks_per_region = region_bytes / chunk_bytes;
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  if (warp == 0 && lane == 0) {
    int waits[kMaxSlots] = {};
    for (int i = static_cast<int>(rank); i < chunks; i += static_cast<int>(c)) {
      const int s = i % slot_count;
      if (i >= slot_count) wait_parity_cluster(ring.empty + s, (waits[s]++) & 1);
      bulk_copy_multicast(ring.slots + static_cast<long>(s) * chunk_bytes,
                          source + (i % chunks_per_region) * chunk_bytes, chunk_bytes,
                          ring.full + s, static_cast<uint16_t>((1u << c) - 1));
    }
  } else if (warp == 1) {
    unsigned wrong = 0;
    for (int i = 0; i < chunks; ++i) {
      const int s = i % slot_count;
      cuda::mbarrier_wait_parity(ring.full + s, (i / slot_count) & 1);
      const uint32_t expected =
          static_cast<uint32_t>((i % chunks_per_region) * chunk_bytes / 4 + lane);
      wrong += reinterpret_cast<const uint32_t*>(ring.slots + static_cast<long>(s) * chunk_bytes)[lane] !=
               expected;
      __syncwarp();
      if (lane == 0 && i + slot_count < chunks) {
        cuda::arrive_expecting_bytes(ring.full + s, chunk_bytes);
        arrive_remote(ring.empty + s, static_cast<unsigned>((i + slot_count) % static_cast<int>(c)));
      }
    }
    if (wrong != 0) atomicAdd(mismatches, wrong);
  }
  __syncthreads();
  record(timing, cycles0, ns0);
  cluster_barrier();  // no block leaves while a peer may still write into it
}

// The round's tag of block `rank`'s piece: a reader checks the first word of every piece.
__device__ __forceinline__ uint32_t piece_tag(unsigned rank, int round) {
  return 0x10000u * static_cast<uint32_t>(round + 1) + rank;
}

// Round k: each block writes its piece (P bytes, tagged) into its send buffer and pushes it into
// slot [k % 2][rank] of every peer; it waits for the c - 1 pieces pushed into it, checks their
// tags, and all meet at a cluster barrier (after which a round-k slot may be reused at k + 2).
__global__ void __launch_bounds__(kThreads)
    exchange_dsmem_kernel(int piece_bytes, int rounds, BlockTiming* timing, unsigned* mismatches) {
  extern __shared__ __align__(128) uint8_t shared[];
  auto* full = reinterpret_cast<uint64_t*>(shared);
  uint8_t* send = shared + kRingOffset;
  uint8_t* receive = send + piece_bytes;  // (2, c, P)
  const unsigned rank = cluster_rank(), c = cluster_size();
  // Round k's bytes are expected before any peer can push them: rounds 0 and 1 here, round k + 2
  // once round k has landed (a peer pushes round k + 2 only after round k + 1's cluster barrier).
  if (threadIdx.x == 0)
    for (int b = 0; b < 2; ++b) {
      mbarrier_init(full + b, 1);
      if (b < rounds) cuda::arrive_expecting_bytes(full + b, (c - 1) * piece_bytes);
    }
  cluster_sync_all();
  unsigned wrong = 0;
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  for (int k = 0; k < rounds; ++k) {
    const int b = k & 1;
    for (int w = static_cast<int>(threadIdx.x); w < piece_bytes / 4; w += kThreads)
      reinterpret_cast<uint32_t*>(send)[w] = piece_tag(rank, k);
    cuda::fence_proxy_async();  // the bulk copies (async proxy) read these stores
    __syncthreads();
    if (threadIdx.x < c && threadIdx.x != rank)
      bulk_copy_to_peer(receive + (static_cast<long>(b) * c + rank) * piece_bytes, send,
                        piece_bytes, full + b, threadIdx.x);
    wait_parity_cluster(full + b, (k >> 1) & 1);
    if (threadIdx.x == 0 && k + 2 < rounds)
      cuda::arrive_expecting_bytes(full + b, (c - 1) * piece_bytes);
    if (threadIdx.x < c && threadIdx.x != rank)
      wrong += *reinterpret_cast<const uint32_t*>(
                   receive + (static_cast<long>(b) * c + threadIdx.x) * piece_bytes) !=
               piece_tag(threadIdx.x, k);
    cluster_barrier();
  }
  record(timing, cycles0, ns0);
  if (wrong != 0) atomicAdd(mismatches, wrong);
}

// Round k: each block stores its piece into global slot [k % 2][rank] of its cluster's buffer,
// all meet at a cluster barrier, then each block reads the whole (c, P) round by one bulk copy
// and checks every piece's tag.
__global__ void __launch_bounds__(kThreads)
    exchange_l2_kernel(uint8_t* scratch, int piece_bytes, int rounds, BlockTiming* timing,
                       unsigned* mismatches) {
  extern __shared__ __align__(128) uint8_t shared[];
  auto* full = reinterpret_cast<uint64_t*>(shared);
  uint8_t* receive = shared + kRingOffset;  // (2, c, P)
  const unsigned rank = cluster_rank(), c = cluster_size();
  uint8_t* buffer = scratch + (blockIdx.x / c) * 2L * c * piece_bytes;  // this cluster's (2, c, P)
  if (threadIdx.x == 0) {
    mbarrier_init(full, 1);
    mbarrier_init(full + 1, 1);
  }
  cluster_sync_all();
  unsigned wrong = 0;
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  for (int k = 0; k < rounds; ++k) {
    const int b = k & 1;
    uint4* mine = reinterpret_cast<uint4*>(buffer + (static_cast<long>(b) * c + rank) * piece_bytes);
    const uint32_t tag = piece_tag(rank, k);
    for (int v = static_cast<int>(threadIdx.x); v < piece_bytes / 16; v += kThreads)
      mine[v] = make_uint4(tag, tag, tag, tag);
    fence_proxy_async_global();
    cluster_barrier();
    if (threadIdx.x == 0) {
      fence_proxy_async_global();
      cuda::bulk_copy_counted(receive + static_cast<long>(b) * c * piece_bytes,
                              buffer + static_cast<long>(b) * c * piece_bytes, c * piece_bytes,
                              full + b);
    }
    cuda::mbarrier_wait_parity(full + b, (k >> 1) & 1);
    if (threadIdx.x < c)
      wrong += *reinterpret_cast<const uint32_t*>(
                   receive + (static_cast<long>(b) * c + threadIdx.x) * piece_bytes) !=
               piece_tag(threadIdx.x, k);
  }
  record(timing, cycles0, ns0);
  if (wrong != 0) atomicAdd(mismatches, wrong);
}

__global__ void __launch_bounds__(kThreads) cluster_barrier_kernel(int rounds, BlockTiming* timing) {
  cluster_sync_all();
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  for (int k = 0; k < rounds; ++k) cluster_barrier();
  record(timing, cycles0, ns0);
}

// A sense-counting barrier over the grid's blocks: the last to arrive resets the count and bumps
// the generation the others spin on.
__device__ void grid_barrier(unsigned* count, unsigned* generation, unsigned& seen) {
  __syncthreads();
  if (threadIdx.x == 0) {
    __threadfence();
    if (atomicAdd(count, 1u) == gridDim.x - 1) {
      *count = 0;
      __threadfence();
      atomicAdd(generation, 1u);
    } else {
      unsigned now;
      do {
        asm volatile("ld.acquire.gpu.u32 %0, [%1];" : "=r"(now) : "l"(generation) : "memory");
      } while (now == seen);
    }
    ++seen;
  }
  __syncthreads();
}
__global__ void __launch_bounds__(kThreads)
    grid_barrier_kernel(unsigned* count, unsigned* generation, int rounds, BlockTiming* timing) {
  unsigned seen = 0;
  grid_barrier(count, generation, seen);
  const long long cycles0 = clock64();
  const unsigned long long ns0 = global_nanoseconds();
  for (int k = 0; k < rounds; ++k) grid_barrier(count, generation, seen);
  record(timing, cycles0, ns0);
}

// One cluster: each block copies its share of the 256 input floats to the output (a query's work
// replaced by nothing).
__global__ void __launch_bounds__(kThreads) pass_through_kernel(const float* in, float* out, int n) {
  for (int i = static_cast<int>(blockIdx.x * blockDim.x + threadIdx.x); i < n;
       i += static_cast<int>(gridDim.x * blockDim.x))
    out[i] = in[i] + 1.0f;
  cluster_barrier();
}

// Spins on the mapped request word; answers each new value by writing it to the reply word.
__global__ void mailbox_kernel(volatile int* request, volatile int* reply) {
  if (threadIdx.x != 0) return;
  int last = 0;
  for (;;) {
    int now;
    do {
      now = *request;
    } while (now == last);
    if (now < 0) return;
    last = now;
    __threadfence_system();
    *reply = now;
  }
}

// ---- host side ----

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::nth_element(v.begin(), v.begin() + static_cast<long>(v.size() / 2), v.end());
  return v[v.size() / 2];
}

struct Row {
  std::string name;
  int blocks = 0, cluster = 1;
  double bytes_per_block = 0;  // into each block's shared memory (0: a barrier or host row)
  double cycles = 0;           // median over runs of the median over blocks
  double microseconds = 0;     // the same interval by the global timer
  double per_round_us = 0;     // exchanges and barriers: one round
  unsigned mismatches = 0;
  std::string note;
};

struct Probe {
  int runs = 7;
  std::vector<Row> rows;
  uint8_t* source = nullptr;  // (132 * 256 KB or more) index words, filled once
  long source_bytes = 0;
  BlockTiming* timing = nullptr;
  unsigned* counters = nullptr;  // [0] mismatches, [1] sink, [2..3] grid barrier
  uint8_t* scratch = nullptr;
  int multiprocessors = 0;
};

// Each row is printed as it is measured (a hung row still leaves the ones before it) and kept
// for the JSON.
void print_header() {
  std::printf("%-22s %6s %5s %10s %10s %9s %10s %9s %10s %5s  %s\n", "row", "blocks", "clus",
              "KB/block", "cycles", "us", "B/clk/SM", "GB/s/SM", "TB/s all", "bad", "note");
}
nlohmann::json row_json(const Row& r) {
  const double per_clock = r.cycles > 0 ? r.bytes_per_block / r.cycles : 0.0;
  const double per_sm = r.microseconds > 0 ? r.bytes_per_block / r.microseconds * 1e-3 : 0.0;
  return {{"row", r.name}, {"blocks", r.blocks}, {"cluster", r.cluster},
          {"bytes_per_block", r.bytes_per_block}, {"cycles", r.cycles}, {"us", r.microseconds},
          {"bytes_per_clock_per_sm", per_clock}, {"gb_per_s_per_sm", per_sm},
          {"tb_per_s_all", per_sm * r.blocks * 1e-3}, {"us_per_round", r.per_round_us},
          {"mismatches", r.mismatches}, {"note", r.note}};
}
void add_row(Probe& probe, const Row& r) {
  const nlohmann::json j = row_json(r);
  std::printf("%-22s %6d %5d %10.0f %10.0f %9.2f %10.2f %9.1f %10.2f %5u  %s", r.name.c_str(),
              r.blocks, r.cluster, r.bytes_per_block / 1024, r.cycles, r.microseconds,
              j["bytes_per_clock_per_sm"].get<double>(), j["gb_per_s_per_sm"].get<double>(),
              j["tb_per_s_all"].get<double>(), r.mismatches, r.note.c_str());
  if (r.per_round_us > 0) std::printf(" [%.3f us a round]", r.per_round_us);
  std::printf("\n");
  std::fflush(stdout);
  probe.rows.push_back(r);
}

// Runs `launch` runs + 1 times (the first warms L2 and is dropped) and reduces each run's block
// timings to their median; the row gets the median of those.
template <typename Launch>
void measure(Probe& probe, Row row, int rounds, Launch launch) {
  std::vector<double> cycles, microseconds;
  CUDA_CHECK(cudaMemset(probe.counters, 0, 4 * sizeof(unsigned)));
  for (int run = -1; run < probe.runs; ++run) {
    launch();
    CUDA_CHECK(cudaGetLastError());
    CUDA_CHECK(cudaDeviceSynchronize());
    std::vector<BlockTiming> host(static_cast<size_t>(row.blocks));
    CUDA_CHECK(cudaMemcpy(host.data(), probe.timing, host.size() * sizeof(BlockTiming),
                          cudaMemcpyDeviceToHost));
    if (run < 0) continue;
    std::vector<double> c, t;
    for (const auto& h : host) {
      c.push_back(static_cast<double>(h.cycles));
      t.push_back(static_cast<double>(h.nanoseconds) * 1e-3);
    }
    cycles.push_back(median(c));
    microseconds.push_back(median(t));
  }
  unsigned mismatches = 0;
  CUDA_CHECK(cudaMemcpy(&mismatches, probe.counters, sizeof(unsigned), cudaMemcpyDeviceToHost));
  row.cycles = median(cycles);
  row.microseconds = median(microseconds);
  row.per_round_us = rounds > 0 ? row.microseconds / rounds : 0.0;
  row.mismatches = mismatches;
  add_row(probe, row);
}

template <typename Kernel>
void allow_shared(Kernel kernel, int bytes, bool nonportable_cluster) {
  CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, bytes));
  if (nonportable_cluster)
    CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeNonPortableClusterSizeAllowed, 1));
}

cudaLaunchConfig_t clustered_config(int blocks, int cluster, int shared,
                                     cudaLaunchAttribute& attribute, cudaStream_t stream = nullptr) {
  cudaLaunchConfig_t config = {};
  config.gridDim = dim3(static_cast<unsigned>(blocks));
  config.blockDim = dim3(kThreads);
  config.dynamicSmemBytes = static_cast<size_t>(shared);
  config.stream = stream;
  attribute = {};
  attribute.id = cudaLaunchAttributeClusterDimension;
  attribute.val.clusterDim.x = static_cast<unsigned>(cluster);
  attribute.val.clusterDim.y = attribute.val.clusterDim.z = 1;
  config.attrs = &attribute;
  config.numAttrs = 1;
  return config;
}

// Whether `blocks` blocks in clusters of `cluster`, `shared` bytes each, can all be resident.
template <typename Kernel>
bool clusters_fit(Kernel kernel, int blocks, int cluster, int shared) {
  cudaLaunchAttribute attribute;
  const cudaLaunchConfig_t config = clustered_config(blocks, cluster, shared, attribute);
  int fits = 0;
  if (cudaOccupancyMaxActiveClusters(&fits, kernel, &config) != cudaSuccess) {
    cudaGetLastError();
    return false;
  }
  return fits >= blocks / cluster;
}

template <typename Kernel, typename... Args>
void launch_clustered(Kernel kernel, int blocks, int cluster, int shared, Args... args) {
  cudaLaunchAttribute attribute;
  const cudaLaunchConfig_t config = clustered_config(blocks, cluster, shared, attribute);
  CUDA_CHECK(cudaLaunchKernelEx(&config, kernel, args...));
}

// A row for a launch that cannot be resident at once: named, not run.
void not_run(Probe& probe, Row row) {
  row.note = "does not fit on this device: not run";
  add_row(probe, row);
}

// Shared memory that keeps one block a multiprocessor, whatever the ring needs.
constexpr int kOneBlockShared = 200 * 1024;

void stream_rows(Probe& probe) {
  allow_shared(stream_bulk_kernel, kOneBlockShared, false);
  const int chunks = 36 * 8;  // the weights 8 times: 9.4 MB a block
  auto bulk = [&](int blocks, int chunk, int slots, bool shared_region, long region) {
    Row row{shared_region ? "stream/bulk" : "stream/bulk-distinct", blocks, 1,
            static_cast<double>(chunk) * chunks};
    row.note = std::to_string(chunk / 1024) + " KB x " + std::to_string(slots) + " slots";
    measure(probe, row, 0, [&] {
      stream_bulk_kernel<<<blocks, kThreads, kOneBlockShared>>>(
          probe.source, region, shared_region, chunk, slots, chunks, probe.timing, probe.counters);
    });
  };
  for (int blocks : {1, 8, 16, 32, 66, 132}) bulk(blocks, 32 * 1024, 4, true, kWeightBytes);
  for (int slots : {2, 3, 6}) bulk(16, 32 * 1024, slots, true, kWeightBytes);
  bulk(16, 16 * 1024, 8, true, kWeightBytes);
  bulk(16, 64 * 1024, 2, true, kWeightBytes);
  for (int blocks : {16, 132}) bulk(blocks, 32 * 1024, 4, false, 256 * 1024);

  auto ldg = [&](auto kernel, int depth, int blocks) {
    const int passes = 8;
    Row row{"stream/ldg", blocks, 1, static_cast<double>(kWeightBytes) * passes};
    row.note = "16-byte ld.global.cg, " + std::to_string(depth) + " in flight a thread";
    measure(probe, row, 0, [&] {
      kernel<<<blocks, kThreads>>>(reinterpret_cast<const uint4*>(probe.source),
                                   kWeightBytes / 16, true, passes, probe.timing,
                                   probe.counters + 1);
    });
  };
  for (int blocks : {1, 16, 132}) ldg(stream_ldg_kernel<4>, 4, blocks);
  ldg(stream_ldg_kernel<1>, 1, 16);
  ldg(stream_ldg_kernel<2>, 2, 16);
  ldg(stream_ldg_kernel<8>, 8, 16);
  ldg(stream_ldg_kernel<16>, 16, 16);

  allow_shared(stream_multicast_kernel, kOneBlockShared, true);
  for (int cluster : {2, 4, 8, 16}) {
    for (int clusters : {1, 8}) {
      const int blocks = cluster * clusters;
      if (clusters > 1 && blocks > probe.multiprocessors) continue;
      Row row{"stream/multicast", blocks, cluster, 32.0 * 1024 * chunks};
      row.note = "32 KB x 4 slots, one issuer a chunk";
      if (!clusters_fit(stream_multicast_kernel, blocks, cluster, kOneBlockShared)) {
        not_run(probe, row);
        continue;
      }
      measure(probe, row, 0, [&] {
        launch_clustered(stream_multicast_kernel, blocks, cluster, kOneBlockShared,
                         static_cast<const uint8_t*>(probe.source), kWeightBytes, 32 * 1024, 4,
                         chunks, probe.timing, probe.counters);
      });
    }
  }
}

void exchange_rows(Probe& probe) {
  const int rounds = 200;
  allow_shared(exchange_dsmem_kernel, kOneBlockShared, true);
  allow_shared(exchange_l2_kernel, kOneBlockShared, true);
  for (int cluster : {4, 16}) {
    for (int piece : {1024, 4096, 8192}) {
      const int shared = kRingOffset + piece * (2 * cluster + 1);
      if (shared > kOneBlockShared) continue;
      const std::string note = std::to_string(cluster) + " pieces of " +
                               std::to_string(piece / 1024) + " KB, then a cluster barrier";
      Row dsmem{"exchange/dsmem", cluster, cluster,
                static_cast<double>(piece) * (cluster - 1) * rounds, 0, 0, 0, 0, note};
      Row l2{"exchange/l2", cluster, cluster, static_cast<double>(piece) * cluster * rounds,
             0, 0, 0, 0, note};
      if (!clusters_fit(exchange_dsmem_kernel, cluster, cluster, kOneBlockShared)) {
        not_run(probe, dsmem);
        not_run(probe, l2);
        continue;
      }
      measure(probe, dsmem, rounds, [&] {
        launch_clustered(exchange_dsmem_kernel, cluster, cluster, kOneBlockShared, piece, rounds,
                         probe.timing, probe.counters);
      });
      measure(probe, l2, rounds, [&] {
        launch_clustered(exchange_l2_kernel, cluster, cluster, kOneBlockShared, probe.scratch,
                         piece, rounds, probe.timing, probe.counters);
      });
    }
  }
}

void barrier_rows(Probe& probe) {
  const int rounds = 1000;
  allow_shared(cluster_barrier_kernel, kOneBlockShared, true);
  for (int cluster : {2, 4, 8, 16}) {
    Row row{"barrier/cluster", cluster, cluster};
    if (!clusters_fit(cluster_barrier_kernel, cluster, cluster, kOneBlockShared)) {
      not_run(probe, row);
      continue;
    }
    measure(probe, row, rounds, [&] {
      launch_clustered(cluster_barrier_kernel, cluster, cluster, kOneBlockShared, rounds,
                       probe.timing);
    });
  }
  for (int blocks : {16, 64, probe.multiprocessors}) {
    Row row{"barrier/grid", blocks, 1};
    row.note = "global atomics, cooperative launch";
    measure(probe, row, rounds, [&] {
      CUDA_CHECK(cudaMemset(probe.counters + 2, 0, 2 * sizeof(unsigned)));
      unsigned* count = probe.counters + 2;
      unsigned* generation = probe.counters + 3;
      int r = rounds;
      void* args[] = {&count, &generation, &r, &probe.timing};
      CUDA_CHECK(cudaLaunchCooperativeKernel(reinterpret_cast<void*>(grid_barrier_kernel),
                                             dim3(static_cast<unsigned>(blocks)), dim3(kThreads),
                                             args, 0, nullptr));
    });
  }
}

void host_rows(Probe& probe) {
  const int n = 256, replays = 2000;
  float *host_in = nullptr, *host_out = nullptr, *device_in = nullptr, *device_out = nullptr;
  CUDA_CHECK(cudaMallocHost(&host_in, n * sizeof(float)));
  CUDA_CHECK(cudaMallocHost(&host_out, n * sizeof(float)));
  CUDA_CHECK(cudaMalloc(&device_in, n * sizeof(float)));
  CUDA_CHECK(cudaMalloc(&device_out, n * sizeof(float)));
  for (int i = 0; i < n; ++i) host_in[i] = static_cast<float>(i);
  cudaStream_t stream = nullptr;
  CUDA_CHECK(cudaStreamCreateWithFlags(&stream, cudaStreamNonBlocking));
  allow_shared(pass_through_kernel, kOneBlockShared, true);

  auto graph_row = [&](bool copies, const char* note) {
    cudaGraph_t graph = nullptr;
    cudaGraphExec_t exec = nullptr;
    CUDA_CHECK(cudaStreamBeginCapture(stream, cudaStreamCaptureModeThreadLocal));
    if (copies)
      CUDA_CHECK(cudaMemcpyAsync(device_in, host_in, n * sizeof(float), cudaMemcpyHostToDevice,
                                 stream));
    cudaLaunchAttribute attribute;
    const cudaLaunchConfig_t config = clustered_config(16, 16, kOneBlockShared, attribute, stream);
    CUDA_CHECK(cudaLaunchKernelEx(&config, pass_through_kernel,
                                  static_cast<const float*>(device_in), device_out, n));
    if (copies)
      CUDA_CHECK(cudaMemcpyAsync(host_out, device_out, n * sizeof(float), cudaMemcpyDeviceToHost,
                                 stream));
    CUDA_CHECK(cudaStreamEndCapture(stream, &graph));
    CUDA_CHECK(cudaGraphInstantiate(&exec, graph, 0));
    std::vector<double> times;
    for (int r = -100; r < replays; ++r) {
      const auto t0 = std::chrono::steady_clock::now();
      CUDA_CHECK(cudaGraphLaunch(exec, stream));
      CUDA_CHECK(cudaStreamSynchronize(stream));
      const auto t1 = std::chrono::steady_clock::now();
      if (r >= 0) times.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count());
    }
    Row row{copies ? "host/graph" : "host/graph-no-copies", 16, 16};
    row.microseconds = row.per_round_us = median(times);
    row.note = note;
    if (copies)
      for (int i = 0; i < n; ++i) row.mismatches += host_out[i] != host_in[i] + 1.0f;
    add_row(probe, row);
    CUDA_CHECK(cudaGraphExecDestroy(exec));
    CUDA_CHECK(cudaGraphDestroy(graph));
  };
  if (clusters_fit(pass_through_kernel, 16, 16, kOneBlockShared)) {
    graph_row(true, "1 KB in, one cluster of 16 blocks, 1 KB out; replay + wait, host clock");
    graph_row(false, "the same kernel alone");
  } else {
    not_run(probe, Row{"host/graph", 16, 16});
  }

  int* mailbox = nullptr;  // [0] request, [1] reply, mapped into the device's address space
  CUDA_CHECK(cudaHostAlloc(&mailbox, 2 * sizeof(int), cudaHostAllocMapped));
  mailbox[0] = mailbox[1] = 0;
  int* device_mailbox = nullptr;
  CUDA_CHECK(cudaHostGetDevicePointer(&device_mailbox, mailbox, 0));
  mailbox_kernel<<<1, 32, 0, stream>>>(device_mailbox, device_mailbox + 1);
  CUDA_CHECK(cudaGetLastError());
  std::atomic_ref<int> request(mailbox[0]), reply(mailbox[1]);
  std::vector<double> times;
  Row row{"host/mailbox", 1, 1};
  row.note = "resident kernel answers a flag in mapped host memory; host clock";
  for (int r = 1; r <= replays + 100; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    request.store(r, std::memory_order_release);
    const auto give_up = t0 + std::chrono::seconds(2);
    while (reply.load(std::memory_order_acquire) != r) {
      if (std::chrono::steady_clock::now() > give_up) {
        ++row.mismatches;
        break;
      }
    }
    const auto t1 = std::chrono::steady_clock::now();
    if (r > 100) times.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count());
    if (row.mismatches > 0) break;
  }
  request.store(-1, std::memory_order_release);
  CUDA_CHECK(cudaStreamSynchronize(stream));
  row.microseconds = row.per_round_us = median(times);
  add_row(probe, row);

  CUDA_CHECK(cudaFreeHost(mailbox));
  CUDA_CHECK(cudaStreamDestroy(stream));
  CUDA_CHECK(cudaFree(device_in));
  CUDA_CHECK(cudaFree(device_out));
  CUDA_CHECK(cudaFreeHost(host_in));
  CUDA_CHECK(cudaFreeHost(host_out));
}

}  // namespace
}  // namespace riskstar

int main(int argc, char** argv) {
  using namespace riskstar;
  CLI::App app{"What one GPU moves into a multiprocessor, and what its barriers cost"};
  Probe probe;
  std::string json_path;
  app.add_option("--runs", probe.runs, "timed runs a row (median)")->check(CLI::Range(1, 1000));
  app.add_option("--json", json_path, "also write the rows here");
  CLI11_PARSE(app, argc, argv);
  int devices = 0;
  if (cudaGetDeviceCount(&devices) != cudaSuccess || devices == 0) {
    std::fprintf(stderr, "probe_data_movement: no CUDA device; run it on the GPU machine\n");
    return 1;
  }
  cudaDeviceProp properties{};
  try {
    CUDA_CHECK(cudaGetDeviceProperties(&properties, 0));
    if (properties.major != 9) {
      std::fprintf(stderr, "probe_data_movement: %s is compute capability %d.%d; the probe needs 9.x\n",
                   properties.name, properties.major, properties.minor);
      return 1;
    }
    probe.multiprocessors = properties.multiProcessorCount;
    probe.source_bytes = std::max(kWeightBytes, 256L * 1024 * probe.multiprocessors);
    CUDA_CHECK(cudaMalloc(&probe.source, static_cast<size_t>(probe.source_bytes)));
    fill_index_kernel<<<264, 256>>>(reinterpret_cast<uint32_t*>(probe.source), probe.source_bytes / 4);
    CUDA_CHECK(cudaGetLastError());
    CUDA_CHECK(cudaMalloc(&probe.timing, static_cast<size_t>(probe.multiprocessors) * sizeof(BlockTiming)));
    CUDA_CHECK(cudaMalloc(&probe.counters, 4 * sizeof(unsigned)));
    CUDA_CHECK(cudaMalloc(&probe.scratch, 2L * 16 * 8192 * 16));
    std::printf("%s, %d multiprocessors, L2 %d MB; %d runs a row (medians)\n", properties.name,
                probe.multiprocessors, properties.l2CacheSize >> 20, probe.runs);
    print_header();
    stream_rows(probe);
    exchange_rows(probe);
    barrier_rows(probe);
    host_rows(probe);
    if (!json_path.empty()) {
      nlohmann::json rows = nlohmann::json::array();
      for (const Row& r : probe.rows) rows.push_back(row_json(r));
      std::ofstream(json_path) << rows.dump(1) << "\n";
    }
  } catch (const std::exception& error) {
    std::fprintf(stderr, "probe_data_movement: %s\n", error.what());
    return 1;
  }
  return 0;
}
