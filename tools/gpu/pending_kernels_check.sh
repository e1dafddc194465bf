#!/usr/bin/env bash
# The opt-in kernels of bench/HISTORY.md v9 and v10 on a GPU machine in one call (first run: session
# 16, "v9 and v10 measured"; resident attention has been the default since, so the rows without it
# say RISKSTAR_CUDA_RESIDENT_ATTENTION=0): the
# CUDA tests with default settings (the fused kernel at 8 and 16 warps), the wgmma fused FFN's and
# the resident attention's tests each in its own process, the batch-1 fused rows at 8 and 16 warps,
# the 4096-query rows with the v9 kernels on and off (and each alone), PyTorch eager and compiled at
# 4096, plan latency at 8 and 16 warps, then ncu of the fused kernel while time is left. Logs under
# $OUT/logs. Every later step checks the time left against END seconds from the start.
# BIN: a folder with stripped riskstar_tests, bench_inference_cuda and riskstar of a CUDA build of
# this tree (-DRISKSTAR_CUDA=ON -DRISKSTAR_NATIVE=OFF: the GPU host may lack this VM's AVX-512;
# architectures 80;90a), packed as $BIN/../pack/carry.tar.xz or
# unpacked in $BIN. From the repository root, carrying .deps and the pack:
#   BIN=build-attn/carry END=540 tools/gpu/pending_kernels_check.sh
# SHORT=1 (about two minutes, for a small budget): only the fused kernel's tests and the batch-1
# rows at 8 and 16 warps.
set -u
OUT=${OUT:-/tmp/riskstar-pending-out}
source "$(dirname "$0")/common.sh"
echo "host: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2), avx512f: $(grep -c -m1 avx512f /proc/cpuinfo)" | tee -a "$L/card.txt"
[ -x "$B/wgmma_probe" ] && timeout 30 "$B/wgmma_probe" 2>&1 | tee "$L/probe.txt"

SMALL='^(latency_e2e/compact-(128|256)/bf16/(fused/)?min|device/compact-(128|256)/bf16/fused/(1|8)/)'
if [ "${SHORT:-0}" = 1 ]; then
  tests fused 'CudaTransformer.Fused*:FusedWeight*' 90 X=1
  bench warps8 "$SMALL" X=1
  bench warps16 "$SMALL" RISKSTAR_FUSED_WARPS=16
  exit 0
fi
tests default 'Cuda*:FusedWeight*:LearnedHeuristic*' 200 X=1
tests wgmma 'CudaFusedFfn*:CudaTransformer.*Ffn*' 90 RISKSTAR_FUSED_FFN_WGMMA=1
tests resident 'CudaOp*:CudaTransformer.*Matches*' 90 RISKSTAR_CUDA_RESIDENT_ATTENTION=1
bench warps8 "$SMALL" X=1
bench warps16 "$SMALL" RISKSTAR_FUSED_WARPS=16
V9="RISKSTAR_FUSED_FFN_WGMMA=1 RISKSTAR_CUDA_RESIDENT_ATTENTION=1"
LARGE='^device/compact-(128|256)/bf16/((no_)?fused_ffn/)?4096/'
bench v9 "$LARGE" $V9
bench base "$LARGE" RISKSTAR_CUDA_RESIDENT_ATTENTION=0
if [ "$(left 140)" -gt 60 ]; then
  torch_rows 140 "$L/bench-v9.json" compact-128,compact-256 4096 compact-128:bf16:4096
fi
[ "$(left 80)" -gt 40 ] && bench v9-no-projection "$LARGE" $V9 RISKSTAR_FUSED_FFN_PROJECTION=0
[ "$(left 80)" -gt 40 ] && bench wgmma-only "$LARGE" RISKSTAR_FUSED_FFN_WGMMA=1 RISKSTAR_CUDA_RESIDENT_ATTENTION=0
[ "$(left 80)" -gt 40 ] && bench resident-only "$LARGE" RISKSTAR_CUDA_RESIDENT_ATTENTION=1
for warps in 8 16; do
  for query in "3 1,2 14,13" "20 2,14 13,1" "50 0,0 15,15"; do
    [ "$(left 40)" -gt 10 ] || break
    set -- $query
    RISKSTAR_FUSED_WARPS=$warps "$B/riskstar" plan --map tests/data/seed-maps/wind.npy --index "$1" \
      --start "$2" --goal "$3" --min-safety 0.8 --heuristic learned --weights weights/wind-128.safetensors \
      --prune --device cuda --precision bf16 --repeat 300 --json > "$L/plan-$warps-$1.json" 2>&1
    python3 -c "import json; d=json.load(open('$L/plan-$warps-$1.json')); print('plan, $warps warps, map $1:', d['latency_us'], d['heuristic_us'], d['search_us'], d['optimal'], d['device'])" 2>&1 | tail -1
  done
done
for warps in 8 16; do
  [ "$(left 10)" -gt 25 ] || break
  RISKSTAR_FUSED_WARPS=$warps timeout "$(left 0)" ncu --clock-control none --kernel-name regex:'fused_forward' \
    --launch-skip 20 --launch-count 1 --section SpeedOfLight --section WarpStateStats --section LaunchStats \
    --section InstructionStats "$B/bench_inference_cuda" --benchmark_filter='^device/compact-128/bf16/fused/1/' \
    --benchmark_min_time=0.05 > "$L/ncu-warps$warps.txt" 2>&1
  elapsed "ncu $warps warps"
  grep -E "Duration|Registers Per|Executed Instructions  |Issued Ipc|Warp Cycles Per Issued" "$L/ncu-warps$warps.txt" | head -8
done
