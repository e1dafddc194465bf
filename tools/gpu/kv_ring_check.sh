#!/usr/bin/env bash
# The fused kernel's K and V^T through the weight ring (bulk copies into shared memory, this
# tree) against attention's 16-byte loads from L2 (BASE, the tree before) on a GPU machine in one
# call: the fused tests (a wrong result stops the call), both builds' batch-1 phase profiles, the
# compact-128 rows at 1, 8 and 12 queries in two alternating rounds, then every CUDA test in the
# time left. Logs under $OUT/logs. Carry .deps and build-attn/pack (carry.tar.xz: the stripped
# riskstar_tests, bench_inference_cuda, profile_fused_phases and probe_data_movement of this
# tree; base.tar.xz: bench_inference_cuda and profile_fused_phases of the tree before):
#   END=420 tools/gpu/kv_ring_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-kv-ring-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests fused 'FusedRows*:FusedWeight*:CudaTransformer.FusedKernel*:CudaTransformer.FusedPhaseProfile*' 150
passed_or_stop fused 7
for build in base ring; do
  [ $build = base ] && dir=$BASE || dir=$B
  phases $build "$dir" 90 'layer [0-9]'
done
ROWS='^(latency_e2e/compact-128/bf16/fused|device/compact-128/bf16/fused/(1|8|12)/)'
for round in 1 2; do
  B=$BASE bench base$round "$ROWS"
  bench ring$round "$ROWS"
done
[ "$(left 20)" -gt 90 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*:LearnedHeuristic*' "$(left 20)"
elapsed done
