#!/usr/bin/env bash
# The cuBLASLt autotune with split-K variants of its candidates (RISKSTAR_LT_SPLIT_K=1, gemm.cu)
# against the plain autotune, one binary, in alternating rounds: the batch-1 and batch-8 rows
# whose projections have small outputs (the paper configuration and compact-256 on the per-op
# path), each shape's pick (RISKSTAR_LT_REPORT=1) and ncu's per-kernel times of one paper pass
# at batch 1 both ways; between the rounds, the CUDA tests (TESTS, default all of them) with the
# variants forced wherever a shape has any (RISKSTAR_LT_SPLIT_K=force).
# Logs under $OUT/logs, packed as $OUT/logs.tar.gz. Carry build-attn/pack and .deps:
#   BIN=build-attn/carry END=300 tools/gpu/split_k_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-split-k-out}
BENCH_TIMEOUT=90
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

ROWS='^latency_e2e/(paper|compact-128|compact-256)/bf16/min_time'
ROWS+='|^device/(paper|compact-256)/bf16/(1|8)/min_time'
round() {
  [ "$(left 120)" -gt 30 ] && bench "plain-$1" "$ROWS" RISKSTAR_LT_SPLIT_K=0
  [ "$(left 120)" -gt 30 ] && bench "split-$1" "$ROWS" RISKSTAR_LT_SPLIT_K=1 RISKSTAR_LT_REPORT=1
}
round 1
# The tests with every small shape that has variants forced onto one (RISKSTAR_LT_SPLIT_K=force):
# bias, ReLU and accumulate epilogues, float32 repeatability and whole models, split wherever
# cuBLASLt allows it.
[ "$(left 150)" -gt 30 ] && tests split-k-forced "${TESTS:-CudaOp*:CudaTransformer.*}" \
  "$(left 150)" RISKSTAR_LT_SPLIT_K=force RISKSTAR_LT_REPORT=1
grep -c '^cuBLASLt' "$L/tests-split-k-forced.txt" 2> /dev/null | sed 's/^/shapes tuned in the tests: /'
grep '^cuBLASLt' "$L/tests-split-k-forced.txt" 2> /dev/null | grep -c 'split-K 1)' |
  sed 's/^/of them unsplit (no variants): /'
round 2
grep -h '^cuBLASLt' "$L"/bench-split-1.txt 2> /dev/null | sort -u | head -24
# One steady-state paper pass at batch 1, kernel by kernel (serialised), both ways. The skip
# passes the autotune's trial launches (thousands with the variants on).
for split in 0 1; do
  [ "$(left 60)" -gt 60 ] || break
  env RISKSTAR_LT_SPLIT_K=$split timeout "$(left 60)" ncu --clock-control none \
    --cache-control none --metrics gpu__time_duration.sum --csv --launch-skip 15000 \
    --launch-count 60 "$B/bench_inference_cuda" --benchmark_filter='^device/paper/bf16/1/' \
    --benchmark_min_time=1 > "$L/times-paper1-split$split.csv" 2> "$L/times-paper1-split$split.err"
  python3 tools/gpu/kernel_times.py "$L/times-paper1-split$split.csv" > "$L/times-paper1-split$split.txt"
  elapsed "times paper batch 1, split-K $split"; grep -A12 '^total' "$L/times-paper1-split$split.txt"
done
elapsed done
