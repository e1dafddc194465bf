#!/usr/bin/env bash
# A change that should leave the default kernels as they were (a removal, a refactor) on a GPU
# machine in one call: every CUDA test of this tree first, then the default single-query rows
# (compact-128's one-node graph, compact-256's and the paper's per-op graphs) of this build and
# of the build before it (BASE) in two alternating rounds, while time is left. Logs under
# $OUT/logs (logs.tar.gz). Carry .deps and build-attn/pack (carry.tar.xz: the stripped
# riskstar_tests and bench_inference_cuda of this tree; base.tar.xz: bench_inference_cuda of the
# tree before, as common.sh says):
#   END=560 tools/gpu/defaults_ab_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-defaults-ab-out}
BENCH_TIMEOUT=${BENCH_TIMEOUT:-100}
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*' "$(left 150)"
ROWS='^latency_e2e/(compact-128/bf16/fused|compact-256/bf16|paper/bf16)/min'
for round in 1 2; do
  for build in base new; do
    [ "$(left 10)" -gt 70 ] || break 2
    dir=$B; [ $build = base ] && dir=$BASE
    B=$dir bench $build$round "$ROWS"
  done
done
elapsed done
