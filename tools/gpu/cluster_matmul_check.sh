#!/usr/bin/env bash
# The cluster matmul (kernels/cuda/cluster_matmul.cuh; bench/HISTORY.md "v30") on a GPU machine in
# one call: its op tests first (a wrong result or a hang stops the call there), then the small
# batches' rows with it (the default) and without (RISKSTAR_CUDA_CLUSTER_MATMUL=0: cuBLASLt) in
# two alternating rounds, every CUDA test, and, while time is left, ncu's duration of each kernel
# of one steady-state pass of the paper configuration's single-query graph. Logs under
# $OUT/logs, packed as $OUT/logs.tar.gz. Carry .deps and build-attn/pack (carry.tar.xz: the
# stripped riskstar_tests and bench_inference_cuda of this tree):
#   END=500 tools/gpu/cluster_matmul_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-cluster-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests ops 'CudaOps.ClusterMatmul*' 120 X=1
passed_or_stop ops 3
ROWS='^(latency_e2e/paper/bf16/min|device/paper/bf16/(1|8)/|latency_e2e/compact-256/bf16/min'
ROWS+='|device/compact-256/bf16/(1|2|4|8)/)'
for round in 1 2; do
  bench on$round "$ROWS" X=1
  bench off$round "$ROWS" RISKSTAR_CUDA_CLUSTER_MATMUL=0
done
[ "$(left 120)" -gt 60 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:LearnedHeuristic*' "$(left 120)" X=1
if [ "$(left 10)" -gt 60 ]; then
  timeout "$(left 10)" ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum --csv --launch-count 4000 \
    "$B/bench_inference_cuda" --benchmark_filter='^latency_e2e/paper/bf16/min_time' \
    > "$L/times-graph.csv" 2> "$L/times-graph.err"
  python3 tools/gpu/kernel_times.py "$L/times-graph.csv" --from-last input_full_gemv \
    > "$L/times-graph.txt"
  elapsed "times graph"; grep -A16 '^total' "$L/times-graph.txt"
fi
elapsed done
