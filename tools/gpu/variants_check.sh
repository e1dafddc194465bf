#!/usr/bin/env bash
# Builds of bench_inference_cuda side by side on a GPU machine in one call: the same rows of each,
# in alternating rounds, then ncu's duration of one kernel (KERNEL, a regex) in each, and ncu's
# detail of DETAIL_KERNEL (a regex) in the first build, and, with PROFILE_ROW (a benchmark name)
# and PASS_START (the regex of a pass's first kernel), ncu's duration of every kernel of that
# row's last pass in the first build. Each build is a folder of
# build-attn/variants/ holding its stripped bench_inference_cuda, carried packed as
# build-attn/pack/variants.tar.xz (with .deps); FOLDER:VARIABLE=VALUE names a folder's binary run
# with that variable set:
#   ROWS='^latency_e2e/paper/bf16/min_time' KERNEL=input_full_gemv END=240 \
#     tools/gpu/variants_check.sh base v1 v2
# Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
set -u
OUT=${OUT:-/tmp/riskstar-variants-out}
BENCH_TIMEOUT=60
source "$(dirname "$0")/common.sh"
pack_logs_on_exit
V=build-attn/variants
packed=build-attn/pack/variants.tar.xz
[ -f "$packed" ] && mkdir -p "$V" && tar -C "$V" -xJf "$packed"
FILTER=${FILTER:-^device/paper/bf16/1/}

# A build may be named FOLDER:VARIABLE=VALUE, that folder's binary with that variable set.
folder() { echo "${1%%:*}"; }
setting() { case $1 in *:*) echo "${1#*:}" ;; *) echo X=1 ;; esac; }
label() { echo "$1" | tr ':=' '--'; }
for round in 1 2; do
  for build in "$@"; do
    [ "$(left 90)" -gt 20 ] &&
      B=$V/$(folder "$build") bench "$(label "$build")-$round" "$ROWS" "$(setting "$build")"
  done
done
for build in "$@"; do
  [ -n "${KERNEL:-}" ] && [ "$(left 60)" -gt 15 ] || break
  env "$(setting "$build")" timeout 40 ncu --clock-control none --kernel-name "regex:$KERNEL" \
    --launch-skip 5 --launch-count 5 \
    --metrics gpu__time_duration.sum,dram__throughput.avg.pct_of_peak_sustained_elapsed \
    "$V/$(folder "$build")/bench_inference_cuda" --benchmark_filter="$FILTER" \
    > "$L/kernel-$(label "$build").txt" 2>&1
  log="$L/kernel-$(label "$build").txt"
  elapsed "$KERNEL in $build:" \
    "$(grep -E 'gpu__time_duration.sum' "$log" | awk '{print $NF}' | tr '\n' ' ')us;" \
    "DRAM % of peak: $(grep -E 'dram__throughput' "$log" | awk '{print $NF}' | tr '\n' ' ')"
done
if [ -n "${DETAIL_KERNEL:-}" ] && [ "$(left 10)" -gt 25 ]; then
  env "$(setting "$1")" timeout 60 ncu --clock-control none --kernel-name "regex:$DETAIL_KERNEL" \
    --launch-skip 5 \
    --launch-count 1 --section SpeedOfLight --section MemoryWorkloadAnalysis --section Occupancy \
    --section WarpStateStats --section LaunchStats --section InstructionStats \
    --section SchedulerStats "$V/$(folder "$1")/bench_inference_cuda" --benchmark_filter="$FILTER" \
    > "$L/detail.txt" 2>&1
  elapsed "detail $DETAIL_KERNEL in $1"
  wanted='Duration|DRAM Throughput|L1/TEX Cache Throughput|L2 Cache Throughput'
  wanted+='|Compute \(SM\) Throughput|Achieved Occupancy|Grid Size|Block Size|Registers Per Thread'
  wanted+='|Dynamic Shared Memory Per Block|Warp Cycles Per Issued Instruction'
  wanted+='|Executed Instructions|Issue Slots Busy|No Eligible'
  grep -E "^ +($wanted) " "$L/detail.txt" | head -16
  grep -E 'On average, each warp' -A1 "$L/detail.txt" | head -6
fi
if [ -n "${PROFILE_ROW:-}" ] && [ "$(left 10)" -gt 25 ]; then
  env "$(setting "$1")" timeout "$(left 10)" ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum --csv --launch-count 4000 \
    "$V/$(folder "$1")/bench_inference_cuda" --benchmark_filter="^$PROFILE_ROW" \
    > "$L/times.csv" 2> "$L/times.err"
  python3 tools/gpu/kernel_times.py "$L/times.csv" --from-last "${PASS_START:-.}" > "$L/times.txt"
  elapsed "times of $PROFILE_ROW in $1"; cat "$L/times.txt"
fi
elapsed done
