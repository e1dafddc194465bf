#!/usr/bin/env bash
# The small-batch per-op pass's two launch savers on a GPU machine in one call: the cluster end
# (ln_f, pool and head in one launch, RISKSTAR_CUDA_CLUSTER_END) and the normed row-block matmul
# (LN1 + QKV and LN2 + fc1 in one launch each, RISKSTAR_CUDA_NORMED_ROW_BLOCK). Their tests first
# (a failure stops the call), then the batch-1 and batch-8 rows of compact-256 and the paper
# configuration with both on, each off and both off, in two alternating rounds (one binary, the
# settings by environment), the choices the timing made (RISKSTAR_LT_REPORT), then every CUDA
# test where 210 s are left for them. Logs under $OUT/logs. Carry .deps and build-attn/pack
# (carry.tar.xz: the stripped riskstar_tests and bench_inference_cuda of this tree):
#   END=540 tools/gpu/small_batch_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-small-batch-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests new 'CudaOps.NormedRowBlock*:CudaOpTest*ClusterEnd*:CudaOpTest*LayerNormMeanPool*:CudaOps.RowBlock*:CudaTransformer.NormedRowBlock*:CudaTransformer.RowBlock*' 200
passed_or_stop new "${NEW_TESTS:-9}"
ROWS=${ROWS:-'^(latency_e2e/(compact-256|paper)/bf16/min|device/(compact-256|paper)/bf16/(1|8)/)'}
RISKSTAR_LT_REPORT=1 timeout 100 "$B/bench_inference_cuda" --benchmark_filter='^latency_e2e/(compact-256|paper)/bf16/min' \
  --benchmark_min_time=0.05s > "$L/choices.txt" 2>&1
grep -E "normed row-block|row-block matmul" "$L/choices.txt" | sort -u | head -20
for round in 1 2; do
  bench both$round "$ROWS"
  bench no_end$round "$ROWS" RISKSTAR_CUDA_CLUSTER_END=0
  bench no_normed$round "$ROWS" RISKSTAR_CUDA_NORMED_ROW_BLOCK=0
  bench neither$round "$ROWS" RISKSTAR_CUDA_CLUSTER_END=0 RISKSTAR_CUDA_NORMED_ROW_BLOCK=0
done
[ "$(left 20)" -gt 210 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*:LearnedHeuristic*' "$(left 20)"
elapsed done
