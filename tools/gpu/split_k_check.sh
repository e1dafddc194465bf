#!/usr/bin/env bash
# The cuBLASLt autotune with split-K variants of its candidates (RISKSTAR_LT_SPLIT_K=1, gemm.cu)
# against the plain autotune, one binary, in alternating rounds: the batch-1 and batch-8 rows
# whose projections have small outputs (the paper configuration and compact-256 on the per-op
# path), then the CUDA tests with the variants on, and each shape's pick (RISKSTAR_LT_REPORT=1).
# Logs under $OUT/logs, packed as $OUT/logs.tar.gz. Carry build-attn/pack and .deps:
#   BIN=build-attn/carry END=300 tools/gpu/split_k_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-split-k-out}
BENCH_TIMEOUT=90
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

ROWS='^latency_e2e/(paper|compact-256)/bf16/min_time|^device/(paper|compact-256)/bf16/(1|8)/min_time'
for round in 1 2; do
  [ "$(left 120)" -gt 30 ] && bench "plain-$round" "$ROWS" RISKSTAR_LT_SPLIT_K=0
  [ "$(left 120)" -gt 30 ] && bench "split-$round" "$ROWS" RISKSTAR_LT_SPLIT_K=1 RISKSTAR_LT_REPORT=1
done
grep -h '^cuBLASLt' "$L"/bench-split-1.txt 2> /dev/null | sort -u | head -24
[ "$(left 0)" -gt 60 ] && tests split-k 'CudaOp*:CudaTransformer.*' "$(left 10)" RISKSTAR_LT_SPLIT_K=1
elapsed done
