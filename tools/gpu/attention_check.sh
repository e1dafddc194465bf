#!/usr/bin/env bash
# v16 (bench/HISTORY.md) on a GPU machine in one call: the resident attention kernel's changes
# (Q a row group ahead, the first pass tile by tile, the lazy rescale) against the build before
# them. In order, while time is left: the attention and whole-model CUDA tests of the new build;
# the compact models' bf16 rows at 512 and 4096 queries of both builds, in two alternating
# rounds; PyTorch eager and torch.compile at 4096 against the new rows; ncu's per-kernel times
# of one compact-256 pass at 4096 (new build); ncu's detail of one resident attention launch of
# that pass (speed of light, occupancy, every warp-stall reason) on both builds; the new
# kernel's SASS where the machine has cuobjdump. Logs under $OUT/logs, packed as
# $OUT/logs.tar.gz. Same pack and carry as softmax_check.sh (BASE: the build before, BIN: the
# new one):
#   BIN=build-attn/carry BASE=build-attn/base END=540 tools/gpu/attention_check.sh
# SKIP_BASE=1 leaves out the base build's rows (the new build's standing against PyTorch only).
set -u
OUT=${OUT:-/tmp/riskstar-attention-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests attention '*Attention*:CudaTransformer.*' 200 X=1

ROWS='^device/(compact-128|compact-256)/bf16/(512|4096)/'
# The SM clock and board power every 200 ms while the rows run (is the event-timed pass slower
# than ncu's serialised kernel sum because the clock drops under sustained load?).
nvidia-smi --query-gpu=timestamp,clocks.sm,power.draw,power.limit --format=csv,noheader,nounits \
  -lms 200 > "$L/clocks.csv" 2>&1 &
CLOCKS=$!
for round in 1 2; do
  [ -z "${SKIP_BASE:-}" ] && [ "$(left 200)" -gt 40 ] && B=$BASE bench "base-$round" "$ROWS" X=1
  [ "$(left 200)" -gt 40 ] && bench "new-$round" "$ROWS" X=1
done

kill "$CLOCKS" 2> /dev/null
python3 - "$L/clocks.csv" <<'PY'
import statistics, sys
rows = [line.split(", ") for line in open(sys.argv[1]) if line.count(",") == 3]
clock = [float(r[1]) for r in rows if r[1].strip().replace(".", "").isdigit()]
power = [float(r[2]) for r in rows if r[2].strip().replace(".", "").isdigit()]
if clock and power:
    print(f"while the rows ran: SM clock min {min(clock):.0f} median {statistics.median(clock):.0f} "
          f"max {max(clock):.0f} MHz; power median {statistics.median(power):.0f} max "
          f"{max(power):.0f} W (limit {rows[0][3].strip()} W; {len(clock)} samples)")
PY
if [ "$(left 150)" -gt 60 ]; then
  torch_rows 150 "$L/bench-new-1.json" compact-128,compact-256 4096 \
    compact-128:bf16:4096,compact-256:bf16:4096
fi

FILTER='^device/compact-256/bf16/4096/'
if [ "$(left 120)" -gt 30 ]; then  # one steady-state pass's kernels (after cuBLASLt's autotune)
  timeout "$(left 120)" ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum --csv --launch-skip 300 --launch-count 35 \
    "$B/bench_inference_cuda" --benchmark_filter="$FILTER" --benchmark_min_time=0.05 \
    > "$L/times-c256-new.csv" 2> "$L/times-c256-new.err"
  python3 tools/gpu/kernel_times.py "$L/times-c256-new.csv" > "$L/times-c256-new.txt"
  elapsed "times c256 new"; tail -6 "$L/times-c256-new.txt"
fi
for build in new base; do
  [ "$(left 20)" -gt 40 ] || break
  dir=$BIN; [ "$build" = base ] && dir=$BASE
  timeout 90 ncu --clock-control none --kernel-name regex:attention_bf16_resident \
    --launch-skip 20 --launch-count 1 --section SpeedOfLight --section Occupancy \
    --section WarpStateStats --section InstructionStats --section ComputeWorkloadAnalysis \
    --metrics 'regex:smsp__average_warps_issue_stalled_.*_per_issue_active\.ratio' \
    "$dir/bench_inference_cuda" --benchmark_filter="$FILTER" --benchmark_min_time=0.05 \
    > "$L/detail-attention-$build.txt" 2>&1
  elapsed "detail attention $build"
  grep -E 'Duration|Issue Slots Busy|Achieved Occupancy|Registers Per|Executed Instructions  ' \
    "$L/detail-attention-$build.txt" | head -6
  grep -E 'issue_stalled' "$L/detail-attention-$build.txt" | sort -k3 -n -r | head -6
done
if command -v cuobjdump > /dev/null; then
  cuobjdump -sass "$BIN/bench_inference_cuda" > "$L/sass-all.txt" 2>&1
  python3 - "$L/sass-all.txt" > "$L/sass-resident-lean-32.txt" <<'PY'
import re, sys
text = open(sys.argv[1]).read().split("Function : ")
for chunk in text:
    if "attention_bf16_resident_kernelILi32ELi4ELNS0_15ResidentSoftmaxE1" in chunk.split("\n")[0]:
        print("Function : " + chunk)
PY
  rm -f "$L/sass-all.txt"
  elapsed "sass: $(grep -c '/\*[0-9a-f]\{4\}\*/' "$L/sass-resident-lean-32.txt") instructions"
fi
elapsed done
