#!/usr/bin/env bash
# One device call for LtGemm's candidate timing (kernels/cuda/gemm.cuh): the CUDA tests, then the
# small-batch rows with candidates timed as graph replays (the default) beside host-timed launches
# (RISKSTAR_LT_TUNE=eager), two rounds interleaved, each shape's choice (RISKSTAR_LT_REPORT=1)
# kept in $OUT/choices-*.txt; then `riskstar plan` with the learned heuristic on the GPU.
# Carry .deps, build-attn/pack (stripped riskstar_tests and bench_inference_cuda of this tree:
#   ninja -C build-attn riskstar_tests bench_inference_cuda riskstar, strip, tar -cJf
#   build-attn/pack/carry.tar.xz) and build-attn/pack2 (a stripped riskstar).
# Usage, from the repository root: OUT=... tools/gpu/lt_tuning_check.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
mkdir -p "$OUT" build-cuda/gpu-bin
tar -C build-cuda/gpu-bin -xJf build-attn/pack/carry.tar.xz
export OUT
tools/gpu/cuda_check.sh tests
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
bin=build-cuda/gpu-bin
rows='^(latency_e2e/(paper|compact-256|compact-128)/bf16(/fused)?/|device/(paper|compact-256)/bf16/(1|8)/)'
for round in 1 2; do
  for tune in graph eager; do
    echo "== round $round, tune $tune"
    RISKSTAR_LT_TUNE=$tune RISKSTAR_LT_REPORT=1 RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights \
      timeout 200 "$bin/bench_inference_cuda" --benchmark_filter="$rows" \
      --benchmark_out="$OUT/bench-$round-$tune.json" --benchmark_out_format=json \
      2> "$OUT/choices-$round-$tune.txt" | grep -E "^(device|latency)" | cut -c1-100
  done
done
echo "== riskstar plan, learned heuristic on the GPU"
for tune in graph eager; do
  RISKSTAR_LT_TUNE=$tune build-attn/pack2/riskstar plan --map tests/data/seed-maps/wind.npy --index 8 \
    --start 6,12 --goal 15,9 --min-safety 0.8 --heuristic learned --weights weights/wind-256.safetensors \
    --prune --device cuda --precision bf16 --repeat 200 --json | tee "$OUT/plan-$tune.json" | cut -c1-300
done
echo "== done"
