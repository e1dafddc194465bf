#!/usr/bin/env bash
# v11 (bench/HISTORY.md) on a GPU machine in one call: the lean softmax paths of the resident
# attention kernel (RISKSTAR_ATTENTION_SOFTMAX=lean, packed) against the classic one, and the
# batch-1 fused whole-model rows of two binaries (BASE and BIN: they differ where the fused kernel
# does, e.g. with its lean softmax of ed08a63 put back). In order, each step while time is left:
# the CUDA tests; the fused kernel's batch-1 phase profile of both binaries (profile_fused_phases,
# where built); the large-batch rows (compact models, 512 and 4096 queries: the default,
# float32-stream and bf16-residual rows of v12) under the three paths and the batch-1
# fused rows of both binaries (round 1); the whole-model tests under the
# lean path; PyTorch eager and torch.compile at 4096; the whole-model tests under the packed
# path; round 2; per-kernel times of the classic and lean passes.
# Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# BIN: the new build (as in common.sh, packed as $BIN/../pack/carry.tar.xz);
# BASE: the build it is compared with (packed as $BIN/../pack/base.tar.xz). From the repository
# root, carrying .deps and the pack:
#   BIN=build-attn/carry BASE=build-attn/base END=540 tools/gpu/softmax_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-softmax-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests default 'Cuda*:FusedWeight*' 150 X=1

[ -x "$BASE/profile_fused_phases" ] && phases base "$BASE" 60 '^  layer '
[ -x "$BIN/profile_fused_phases" ] && phases new "$BIN" 60 '^  layer '

PATHS='(float32_stream/|bf16_residual/|fused_pool/)?'
LARGE="^device/compact-(128|256)/bf16/$PATHS(512|4096)/"
SMALL='^(latency_e2e/compact-128/bf16/min|device/compact-128/bf16/fused/(1|8)/)'
round() {
  for path in classic lean packed; do
    [ "$(left 30)" -gt 40 ] && bench "$path-$1" "$LARGE" RISKSTAR_ATTENTION_SOFTMAX=$path
  done
  [ "$(left 30)" -gt 20 ] && B=$BASE bench "small-base-$1" "$SMALL" X=1
  [ "$(left 30)" -gt 20 ] && bench "small-new-$1" "$SMALL" X=1
}
round 1
[ "$(left 60)" -gt 60 ] && tests lean 'CudaTransformer.*' 60 RISKSTAR_ATTENTION_SOFTMAX=lean
if [ "$(left 100)" -gt 60 ]; then
  torch_rows 100 "$L/bench-lean-1.json" compact-128,compact-256 4096 compact-128:bf16:4096
fi
[ "$(left 60)" -gt 60 ] && tests packed 'CudaTransformer.*' 60 RISKSTAR_ATTENTION_SOFTMAX=packed
[ "$(left 150)" -gt 0 ] && round 2
for path in classic lean; do
  [ "$(left 10)" -gt 40 ] || break
  RISKSTAR_ATTENTION_SOFTMAX=$path timeout "$(left 10)" ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum --csv --launch-skip 300 --launch-count 60 "$B/bench_inference_cuda" \
    --benchmark_filter='^device/compact-128/bf16/float32_stream/4096/' --benchmark_min_time=0.05 \
    > "$L/times-$path.csv" 2> "$L/times-$path.err"
  python3 tools/gpu/kernel_times.py "$L/times-$path.csv" > "$L/times-$path.txt"
  elapsed "times $path"; tail -10 "$L/times-$path.txt"
done
