#!/usr/bin/env bash
# The data-movement probe (bench/probe_data_movement.cu: what a multiprocessor takes in from L2 by
# bulk copies, plain loads and multicast, what a cluster exchange and a barrier cost, a host round
# trip's floor) on a GPU machine in one call, beside the fused kernel's batch-1 phase profile and
# compact-128's batch-1 rows, then the CUDA tests in the time left. Logs under $OUT/logs.
# Carry .deps and build-attn/pack (carry.tar.xz: the stripped riskstar_tests, bench_inference_cuda,
# profile_fused_phases and probe_data_movement of this tree):
#   END=400 tools/gpu/probe_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-probe-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

timeout 150 "$B/probe_data_movement" --runs 7 --json "$L/probe.json" > "$L/probe.txt" 2>&1
echo "rc=$?" >> "$L/probe.txt"
elapsed probe
cat "$L/probe.txt"
phases fused "$B" 90 '^$'
bench compact128 '^(latency_e2e/compact-128/bf16/fused|device/compact-128/bf16/fused/1/)'
[ "$(left 20)" -gt 90 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*:LearnedHeuristic*' "$(left 20)"
elapsed done
