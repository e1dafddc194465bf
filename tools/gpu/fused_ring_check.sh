#!/usr/bin/env bash
# The fused kernels at batch 1 (bench/HISTORY.md "v32") on a GPU machine in one call: the fused
# kernels' tests first (a wrong result stops the call there), then the phase profiles of the row
# kernel with its multicast weight ring (the default), with a copy a block
# (RISKSTAR_FUSED_MULTICAST=0) and of the tiled kernel (RISKSTAR_FUSED_TILED=1) on the shipped
# wind-128, the compact-128 single-query graph and device rows of each in two alternating rounds,
# and with ALL=1 every CUDA test. Logs under $OUT/logs (logs.tar.gz). Carry .deps and
# build-attn/pack (carry.tar.xz: the stripped riskstar_tests, bench_inference_cuda and
# profile_fused_phases of this tree):
#   END=480 ALL=1 tools/gpu/fused_ring_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-fused-ring-out}
BENCH_TIMEOUT=100
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests fused 'FusedTiled*:FusedWeight*:CudaTransformer.FusedKernel*:CudaTransformer.FusedPhaseProfile*' 120
grep -q '^\[  PASSED  \] 7 tests' "$L/tests-fused.txt" || { elapsed "fused tests failed: stopped"; exit 1; }
variant_env() {  # the settings of a variant
  case $1 in
    multicast) echo RISKSTAR_FUSED_MULTICAST=1 ;;
    per_block) echo RISKSTAR_FUSED_MULTICAST=0 ;;
    tiled) echo RISKSTAR_FUSED_TILED=1 ;;
  esac
}
for variant in multicast per_block tiled; do
  env $(variant_env $variant) timeout 90 "$B/profile_fused_phases" --runs 300 \
    --json "$L/phases-$variant.json" weights/wind-128.safetensors weights/wind-256.safetensors \
    > "$L/phases-$variant.txt" 2>&1
  elapsed "phases $variant"; grep -v -E "^  layer [0-9]+ " "$L/phases-$variant.txt"
done
ROWS='^(latency_e2e/compact-(128|256)/bf16/fused|device/compact-(128|256)/bf16/fused/(1|8)/)'
for round in 1 2; do
  for variant in multicast per_block tiled; do bench $variant$round "$ROWS" $(variant_env $variant); done
done
[ -n "${ALL:-}" ] && [ "$(left 30)" -gt 90 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedTiled*:LearnedHeuristic*' "$(left 30)"
elapsed done
