#!/usr/bin/env bash
# v15 (bench/HISTORY.md) on a GPU machine in one call: the lane-group LayerNorm, final-pool and
# cell-input kernels and the fused end on the bf16 stream (the default now) against the build
# before them. In order, while time is left: the CUDA tests of the new build; the large-batch
# rows of both (the default path, the bf16 stream with the unfused end, the float32 stream with
# the fused end; 512 and 4096 queries) and the per-op batch-1 rows, in two alternating rounds;
# PyTorch eager and torch.compile at 4096 against the new rows; ncu's per-kernel times of one
# compact-128 pass at 4096 on both builds. Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# Same pack and carry as softmax_check.sh (BASE: the build before, BIN: the new one):
#   BIN=build-attn/carry BASE=build-attn/base END=480 tools/gpu/final_pool_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-final-pool-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests default 'Cuda*:FusedWeight*' 150 X=1

COMPACT='device/(compact-128|compact-256)/bf16/(bf16_residual/|fused_pool/)?(512|4096)/'
ROWS="^(latency_e2e/(compact-256|paper)/bf16/min|$COMPACT|device/paper/bf16/(1|512)/)"
for round in 1 2; do
  [ "$(left 150)" -gt 50 ] && B=$BASE bench "base-$round" "$ROWS" X=1
  [ "$(left 150)" -gt 50 ] && bench "new-$round" "$ROWS" X=1
done
if [ "$(left 60)" -gt 60 ]; then
  torch_rows 60 "$L/bench-new-1.json" compact-128,compact-256 4096 compact-128:bf16:4096,compact-256:bf16:4096
fi
for build in base new; do  # one steady-state pass's kernels (after cuBLASLt's autotune)
  [ "$(left 10)" -gt 25 ] || break
  dir=$BIN; [ "$build" = base ] && dir=$BASE
  timeout "$(left 10)" ncu --clock-control none --cache-control none --metrics gpu__time_duration.sum \
    --csv --launch-skip 300 --launch-count 30 "$dir/bench_inference_cuda" \
    --benchmark_filter='^device/compact-128/bf16/4096/' --benchmark_min_time=0.05 \
    > "$L/times-$build.csv" 2> "$L/times-$build.err"
  python3 tools/gpu/kernel_times.py "$L/times-$build.csv" > "$L/times-$build.txt"
  elapsed "times $build"; tail -9 "$L/times-$build.txt"
done
elapsed done
