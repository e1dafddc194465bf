#!/usr/bin/env bash
# A change to the fused kernel (this tree) against the build before it (BASE) on a GPU machine in
# one call: the 8 fused tests, the resident kernel's among them (a wrong result stops the call;
# FUSED_TESTS overrides the count for an older tree), both builds' batch-1 phase profiles, the
# compact-128 rows at 1, 8 and 12 queries (and the resident single query where the build has it)
# in two alternating rounds, then every CUDA test where 210 s are left for them (they take about
# 200). Logs under $OUT/logs. Carry .deps and
# build-attn/pack (carry.tar.xz: the stripped riskstar_tests, bench_inference_cuda and
# profile_fused_phases of this tree; base.tar.xz: bench_inference_cuda and profile_fused_phases
# of the tree before; optionally mid.tar.xz, the same two of a build between them, timed as a
# third build):
#   END=420 tools/gpu/fused_ab_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-fused-ab-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
unpack_base
MID=$(dirname "$BIN")/mid
[ -f "$(dirname "$BIN")/pack/mid.tar.xz" ] && mkdir -p "$MID" && tar -C "$MID" -xJf "$(dirname "$BIN")/pack/mid.tar.xz"
builds="base new"; [ -x "$MID/bench_inference_cuda" ] && builds="base mid new"
dir_of() { case $1 in base) echo "$BASE" ;; mid) echo "$MID" ;; *) echo "$B" ;; esac; }
pack_logs_on_exit

tests fused 'FusedRows*:FusedWeight*:CudaTransformer.FusedKernel*:CudaTransformer.FusedPhaseProfile*:CudaTransformer.Resident*' 150
passed_or_stop fused "${FUSED_TESTS:-8}"
for build in $builds; do phases $build "$(dir_of $build)" 90 'layer [0-9]'; done
ROWS='^(latency_e2e/compact-128/bf16/fused|device/compact-128/bf16/fused/(1|8|12)/)'
for round in 1 2; do
  for build in $builds; do B=$(dir_of $build) bench $build$round "$ROWS"; done
done
[ "$(left 20)" -gt 210 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*:LearnedHeuristic*' "$(left 20)"
elapsed done
