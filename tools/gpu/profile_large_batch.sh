#!/usr/bin/env bash
# Where the time of a large compact batch goes, on a GPU machine in one call: ncu's per-kernel
# device time of compact-128 and compact-256 at 4096 queries (bf16, the default path, and
# compact-128 also on the float32 stream), then ncu's detailed sections (speed of light, pipes,
# warp stalls, instruction mix) of one launch of each kernel family of the compact-128 pass. Logs
# under $OUT/logs, packed as $OUT/logs.tar.gz. BIN and the pack as in common.sh.
# From the repository root, carrying .deps and the pack:
#   BIN=build-attn/carry END=300 tools/gpu/profile_large_batch.sh
set -u
OUT=${OUT:-/tmp/riskstar-profile-out}
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

# Generates the bench weights once, so that every ncu run below profiles the same tensors.
bench weights '^device/compact-128/bf16/4096/' X=1

times() {  # name, benchmark filter: one steady-state forward's kernels (after cuBLASLt's autotune)
  local name=$1 filter=$2
  timeout "$(left 30)" ncu --clock-control none --cache-control none --metrics gpu__time_duration.sum \
    --csv --launch-skip 300 --launch-count 60 "$B/bench_inference_cuda" --benchmark_filter="$filter" \
    --benchmark_min_time=0.05 > "$L/times-$name.csv" 2> "$L/times-$name.err"
  python3 tools/gpu/kernel_times.py "$L/times-$name.csv" > "$L/times-$name.txt"
  elapsed "times $name"; tail -12 "$L/times-$name.txt"
}
times c128-default '^device/compact-128/bf16/4096/'
times c128-float32-stream '^device/compact-128/bf16/float32_stream/4096/'
times c256-default '^device/compact-256/bf16/4096/'

# One launch of each family, in detail (the kernels are named by regular expression).
for family in attention residual_layernorm input_cell layernorm_pool "nvjet|gemm|sm90"; do
  [ "$(left 30)" -gt 40 ] || break
  log="$L/detail-${family%%|*}.txt"
  timeout 90 ncu --clock-control none --kernel-name "regex:$family" --launch-skip 20 --launch-count 1 \
    --section SpeedOfLight --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis \
    --section WarpStateStats --section InstructionStats --section Occupancy --section LaunchStats \
    "$B/bench_inference_cuda" --benchmark_filter='^device/compact-128/bf16/4096/' \
    --benchmark_min_time=0.05 > "$log" 2>&1
  elapsed "detail $family"
  grep -E '^  [a-z_].*\(|Duration|Compute \(SM\) Throughput|Memory Throughput|Issue Slots Busy|Achieved Occupancy|Registers Per|Executed Ipc A' \
    "$log" | head -12
done
