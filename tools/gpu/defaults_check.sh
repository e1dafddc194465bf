#!/usr/bin/env bash
# v14 (bench/HISTORY.md) on a GPU machine in one call: the defaults that v14 changed (the bf16
# residual stream and the lean softmax for bf16 pre-norm models, the fused kernel's input stage
# ahead of its weight copies) against the build before them. In order, each step while time is
# left: the fused kernel's batch-1 phase profile of both binaries; the CUDA tests of the new
# one; the default-path rows of both (batch 1 end to end and on device, 8 to 4096 queries for
# the compact models, 1 and 512 for the paper's) in two alternating rounds; PyTorch eager and
# torch.compile at 4096 against the new rows. Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# Same pack and carry as softmax_check.sh (BASE: the build before, BIN: the new one):
#   BIN=build-attn/carry BASE=build-attn/base END=420 tools/gpu/defaults_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-defaults-out}
BENCH_TIMEOUT=90
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

phases base "$BASE" 40 '^  layer '
phases new "$BIN" 40 '^  layer '
tests default 'Cuda*:FusedWeight*' 150 X=1

COMPACT='device/(compact-128|compact-256)/bf16/(1|8|64|512|4096)/'
ROWS="^(latency_e2e/(compact-128|compact-256|paper)/bf16/min|$COMPACT|device/paper/bf16/(1|512)/)"
for round in 1 2; do
  [ "$(left 60)" -gt 40 ] && B=$BASE bench "base-$round" "$ROWS" X=1
  [ "$(left 60)" -gt 40 ] && bench "new-$round" "$ROWS" X=1
done
if [ "$(left 0)" -gt 60 ]; then
  torch_rows 0 "$L/bench-new-1.json" compact-128,compact-256 4096 compact-128:bf16:4096,compact-256:bf16:4096
fi
elapsed done
