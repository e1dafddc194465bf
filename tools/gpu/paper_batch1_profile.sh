#!/usr/bin/env bash
# Where the paper configuration's single query goes (bf16), on a GPU machine in one call: the
# batch-1 rows (end to end through the CUDA graph, and the device pass launched kernel by kernel),
# ncu's duration of every kernel of one steady-state pass both ways (the graph's kernel nodes
# are profiled one by one), then ncu's detail (speed of light, memory, occupancy, warp stalls)
# of the input GEMV and of one launch of each of the block's four matmuls. Logs under $OUT/logs,
# packed as $OUT/logs.tar.gz. Same pack and carry as attention_check.sh (BIN only):
#   BIN=build-attn/carry END=240 tools/gpu/paper_batch1_profile.sh
# EXTRA_ROWS (a Google Benchmark regex) adds rows to the first step.
set -u
OUT=${OUT:-/tmp/riskstar-paper1-out}
BENCH_TIMEOUT=90
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

ROWS='^(latency_e2e/paper/bf16/min_time|device/paper/bf16/1/)'
[ -n "${EXTRA_ROWS:-}" ] && ROWS="$ROWS|$EXTRA_ROWS"
bench rows "$ROWS" X=1

# Every launch of a short run (the rows' minimum time is fixed at 0.2 s, so a launch skip would
# have to guess how many passes ran); kernel_times.py keeps the last pass, from its input GEMV.
for row in latency_e2e/paper/bf16/min_time device/paper/bf16/1/; do
  [ "$(left 60)" -gt 30 ] || break
  name=$(echo "$row" | cut -d/ -f1)
  timeout "$(left 60)" ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum --csv --launch-count 4000 \
    "$B/bench_inference_cuda" --benchmark_filter="^$row" > "$L/times-$name.csv" \
    2> "$L/times-$name.err"
  python3 tools/gpu/kernel_times.py "$L/times-$name.csv" --from-last input_full_gemv \
    > "$L/times-$name.txt"
  elapsed "times $name"; grep -A14 '^total' "$L/times-$name.txt"
done

detail() {  # name, kernel regex, launches to skip
  [ "$(left 10)" -gt 25 ] || return 0
  timeout 60 ncu --clock-control none --kernel-name "regex:$2" --launch-skip "$3" \
    --launch-count 1 --section SpeedOfLight --section MemoryWorkloadAnalysis --section Occupancy \
    --section WarpStateStats --section LaunchStats "$B/bench_inference_cuda" \
    --benchmark_filter='^device/paper/bf16/1/' > "$L/detail-$1.txt" 2>&1
  elapsed "detail $1"
  local wanted='Duration|DRAM Throughput|L2 Cache Throughput|Memory Throughput'
  wanted+='|Compute \(SM\) Throughput|Achieved Occupancy|Grid Size|Registers Per Thread'
  wanted+='|Warp Cycles Per Issued'
  grep -E " ($wanted) " "$L/detail-$1.txt" | head -9
}
# Past the autotune's trial launches (at most 32 candidates x 6 launches a shape) and into the
# steady state; four consecutive matmul launches are one of each of the block's four.
detail gemv input_full_gemv 3
detail matmul-1 'nvjet|gemm|cutlass|xmma' 800
detail matmul-2 'nvjet|gemm|cutlass|xmma' 801
detail matmul-3 'nvjet|gemm|cutlass|xmma' 802
detail matmul-4 'nvjet|gemm|cutlass|xmma' 803
elapsed done
