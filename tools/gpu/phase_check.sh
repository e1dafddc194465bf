#!/usr/bin/env bash
# The short form of softmax_check.sh for a call with little device time (v13, bench/HISTORY.md):
# the fused kernel's batch-1 phase profile of both binaries first (BASE in full, BIN without the
# per-layer rows), then the GPU tests of v11-v13, then the large-batch rows under the classic and
# the lean softmax, each step while time is left. Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# Same pack and carry as softmax_check.sh:
#   BIN=build-attn/carry BASE=build-attn/base END=270 tools/gpu/phase_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-phase-out}
BENCH_TIMEOUT=60
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

phases base "$BASE" 40 '^$'
[ "$(left 10)" -gt 30 ] && phases new "$BIN" 40 '^  layer '
[ "$(left 10)" -gt 60 ] && tests v13 \
  'CudaTransformer.Bf16*:CudaTransformer.Fused*:CudaOp*:CudaOps*' \
  "$(left 40)" X=1
LARGE='^device/compact-(128|256)/bf16/(float32_stream/|bf16_residual/|fused_pool/)?4096/'
for path in classic lean; do
  [ "$(left 10)" -gt 40 ] && bench "$path" "$LARGE" RISKSTAR_ATTENTION_SOFTMAX=$path
done
elapsed done
