#!/usr/bin/env bash
# The short form of softmax_check.sh for a call with little device time (v13, bench/README.md):
# the fused kernel's batch-1 phase profile of both binaries first (BASE in full, BIN without the
# per-layer rows), then the GPU tests of v11-v13, then the large-batch rows under the classic and
# the lean softmax, each step while time is left. Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# Same pack and carry as softmax_check.sh:
#   BIN=build-attn/carry BASE=build-attn/base END=270 tools/gpu/phase_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-phase-out}
BENCH_TIMEOUT=60
source "$(dirname "$0")/common.sh"
BASE=${BASE:-$(dirname "$BIN")/base}
base_pack="$(dirname "$BIN")/pack/base.tar.xz"
[ -f "$base_pack" ] && mkdir -p "$BASE" && tar -C "$BASE" -xJf "$base_pack"
finish() { tar -C "$OUT" -czf "$OUT/logs.tar.gz" logs && rm -rf "$L"; }
trap finish EXIT

phases() {  # name, binary folder, grep filter of the printed lines
  timeout 40 "$2/profile_fused_phases" --runs 500 --json "$L/phases-$1.json" \
    weights/wind-128.safetensors weights/wind-256.safetensors > "$L/phases-$1.txt" 2>&1
  echo "rc=$?" >> "$L/phases-$1.txt"
  elapsed "phases $1"; grep -v -E "$3" "$L/phases-$1.txt"
}
phases base "$BASE" '^$'
[ "$(left 10)" -gt 30 ] && phases new "$BIN" '^  layer '
[ "$(left 10)" -gt 60 ] && tests v13 \
  'CudaTransformer.TimedFfn*:CudaTransformer.Bf16*:CudaTransformer.Fused*:CudaOp*:CudaOps*' \
  "$(left 40)" X=1
LARGE='^device/compact-(128|256)/bf16/(no_fused_ffn/|timed_ffn/|bf16_residual/|fused_pool/)?4096/'
for path in classic lean; do
  [ "$(left 10)" -gt 40 ] && bench "$path" "$LARGE" RISKSTAR_ATTENTION_SOFTMAX=$path
done
elapsed done
