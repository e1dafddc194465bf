#!/usr/bin/env bash
# The cluster matmul op by op against cuBLASLt, with its phase stamps
# (bench/profile_cluster_matmul.cpp), on a GPU machine in one call: its op tests first (a wrong
# result stops the call there), then the profile, the single-query rows with the cluster matmul
# and without (two alternating rounds), every CUDA test with it on, and ncu's warp-state view of
# one launch of each paper projection. Logs under $OUT/logs (logs.tar.gz).
# Carry .deps and build-attn/pack (carry.tar.xz: the stripped riskstar_tests and
# profile_cluster_matmul and bench_inference_cuda of this tree):
#   END=300 tools/gpu/cluster_matmul_profile.sh   (OPS_ONLY=1: the op tests and the profile alone)
set -u
OUT=${OUT:-/tmp/riskstar-cluster-out}
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests ops 'CudaOps.ClusterMatmul*:CudaOps.RowBlockMatmul*' 120
passed_or_stop ops 4
timeout "$(left 60)" "$B/profile_cluster_matmul" --runs 30 --json "$L/profile-pdl.json" \
  | tee "$L/profile-pdl.txt"
elapsed "profile, dependent launches on"
# The single-query graphs and small chunks with the cluster matmul and without (cuBLASLt).
ROWS='^(latency_e2e/paper/bf16/min|device/paper/bf16/(1|8)/|latency_e2e/compact-256/bf16/min'
ROWS+='|device/compact-256/bf16/(1|8)/)'
if [ -x "$B/bench_inference_cuda" ] && [ -z "${OPS_ONLY:-}" ]; then
  for round in 1 2; do
    bench on$round "$ROWS" RISKSTAR_CUDA_CLUSTER_MATMUL=1
    bench off$round "$ROWS" RISKSTAR_CUDA_CLUSTER_MATMUL=0
  done
fi
[ -z "${OPS_ONLY:-}" ] && [ "$(left 120)" -gt 90 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:LearnedHeuristic*' "$(left 120)" \
  RISKSTAR_CUDA_CLUSTER_MATMUL=1
if [ "$(left 10)" -gt 40 ]; then
  timeout "$(left 10)" ncu --clock-control none --kernel-name regex:cluster_matmul \
    --launch-count 12 --section SpeedOfLight --section WarpStateStats \
    --section MemoryWorkloadAnalysis --section LaunchStats --section Occupancy \
    "$B/profile_cluster_matmul" --untimed --splits own --rows 256 > "$L/ncu.txt" 2>&1
  elapsed "ncu"; grep -E "Duration|Stall|Warp Cycles|Issued|Memory Throughput|Waves" "$L/ncu.txt" | head -40
fi
elapsed done
