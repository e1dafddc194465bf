#!/usr/bin/env bash
# The fused kernel's 32-row variant for launches of more queries than clusters of 16 run at once
# (cuda::fused_rows_for_batch; bench/HISTORY.md "v32") on a GPU machine in one call: the fused
# tests (a wrong result stops the call), the compact-128 rows at 1, 8, 12 and 16 queries with the
# choice (the default), with 16 rows at every batch (RISKSTAR_FUSED_WIDE=0) and on the per-op path,
# in two alternating rounds, then the transformer tests in the time left. Logs under $OUT/logs.
# Carry .deps and build-attn/pack (carry.tar.xz: the stripped riskstar_tests, bench_inference_cuda
# and profile_fused_phases of this tree):
#   END=400 tools/gpu/fused_wide_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-fused-wide-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests fused 'FusedRows*:FusedWeight*:CudaTransformer.FusedKernel*:CudaTransformer.FusedPhaseProfile*' 150
passed_or_stop fused 7
ROWS='^(latency_e2e/compact-128/bf16/fused|device/compact-128/bf16/fused/(1|8|12|16)/|device/compact-128/bf16/(8|12|16)/)'
for round in 1 2; do
  bench choice$round "$ROWS"
  bench sixteen$round '^device/compact-128/bf16/fused/(8|12)/' RISKSTAR_FUSED_WIDE=0
done
[ "$(left 20)" -gt 60 ] && tests transformer 'CudaTransformer.*' "$(left 20)"
elapsed done
