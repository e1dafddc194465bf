#!/usr/bin/env bash
# The row-block matmul (kernels/cuda/row_block_matmul.cuh; bench/HISTORY.md "v31") on a GPU machine
# in one call: the matmul op tests first (a wrong result stops the call there), then the
# single-query graphs and small chunks with it (the default: where its per-shape timing beats
# cuBLASLt) and without (RISKSTAR_CUDA_ROW_BLOCK_MATMUL=0) in two alternating rounds, the choices
# it made (RISKSTAR_LT_REPORT=1), every CUDA test, and, with PROFILE=1, the op-by-op profile
# (bench/profile_row_block_matmul.cpp) at one query. Logs under $OUT/logs (logs.tar.gz). Carry .deps
# and build-attn/pack (carry.tar.xz: the stripped riskstar_tests, bench_inference_cuda and
# profile_row_block_matmul of this tree):
#   END=480 tools/gpu/row_block_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-row-block-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests ops 'CudaOps.RowBlockMatmul*' 120
passed_or_stop ops 3
if [ -n "${PROFILE:-}" ]; then
  timeout "$(left 200)" "$B/profile_row_block_matmul" --runs 30 --rows 256 --widths own \
    --json "$L/profile.json" > "$L/profile.txt" 2>&1
  elapsed profile
  grep -E "^paper|^compact|^  [0-9]+\* " "$L/profile.txt"
fi
ROWS='^(latency_e2e/paper/bf16/min|device/paper/bf16/(1|8)/|latency_e2e/compact-256/bf16/min'
ROWS+='|device/compact-256/bf16/(1|8)/)'
for round in 1 2; do
  bench on$round "$ROWS" RISKSTAR_LT_REPORT=1
  bench off$round "$ROWS" RISKSTAR_CUDA_ROW_BLOCK_MATMUL=0
done
echo "== choices (round 1)"; grep -h "^row-block matmul" "$L/bench-on1.txt" | sort -u
[ "$(left 30)" -gt 90 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:LearnedHeuristic*' "$(left 30)" X=1
elapsed done
