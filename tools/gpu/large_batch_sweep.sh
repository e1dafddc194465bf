#!/usr/bin/env bash
# The large-batch defaults on a GPU machine in one call: batches 64, 512 and 4096 of the three
# presets (bf16) on the per-op path, with the fused FFN forced on and off, under three settings in
# two alternating rounds: without resident attention (RISKSTAR_CUDA_RESIDENT_ATTENTION=0), with it
# (the default since session 16), and with it and the wgmma fused FFN (RISKSTAR_FUSED_FFN_WGMMA=1);
# then PyTorch eager and torch.compile on the same weights at 512 and 4096. Logs under $OUT/logs,
# packed as one $OUT/logs.tar.gz (the device returns a few files only).
# BIN and the pack as in pending_kernels_check.sh. From the repository root, carrying .deps and
# the pack:
#   BIN=build-attn/carry END=540 tools/gpu/large_batch_sweep.sh      # ROUNDS=1 for one round
# QUICK=1 (about a minute and a half): only the default path's rows, with and without resident
# attention, in two alternating rounds.
set -u
OUT=${OUT:-/tmp/riskstar-sweep-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

if [ "${QUICK:-0}" = 1 ]; then
  for round in 1 2; do
    bench "quick-base-$round" '^device/(compact-128|compact-256|paper)/bf16/(64|512|4096)/' \
      RISKSTAR_CUDA_RESIDENT_ATTENTION=0
    bench "quick-resident-$round" '^device/(compact-128|compact-256|paper)/bf16/(64|512|4096)/' \
      RISKSTAR_CUDA_RESIDENT_ATTENTION=1
  done
  exit 0
fi
bench latency '^latency_e2e/[a-z0-9-]+/bf16/min' X=1
ROWS='^device/(compact-128|compact-256|paper)/bf16/((no_)?fused_ffn/)?(64|512|4096)/'
RESIDENT=RISKSTAR_CUDA_RESIDENT_ATTENTION=1
for round in $(seq 1 "${ROUNDS:-2}"); do
  [ "$(left 200)" -gt 0 ] || break
  bench "base-$round" "$ROWS" RISKSTAR_CUDA_RESIDENT_ATTENTION=0
  bench "resident-$round" "$ROWS" $RESIDENT
  bench "resident-wgmma-$round" "$ROWS" $RESIDENT RISKSTAR_FUSED_FFN_WGMMA=1
done
if [ "$(left 20)" -gt 60 ]; then
  torch_rows 20 "$L/bench-resident-1.json" compact-128,compact-256,paper 512,4096 \
    compact-128:bf16:4096,compact-256:bf16:4096,compact-128:bf16:512,compact-256:bf16:512,paper:bf16:512
fi
