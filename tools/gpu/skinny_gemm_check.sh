#!/usr/bin/env bash
# One device call for the few-row projection kernel (kernels/cuda/skinny_gemm.cuh): the CUDA tests,
# then the small-batch rows with LtGemm choosing among cuBLASLt and the skinny variants (default)
# beside cuBLASLt alone (RISKSTAR_SKINNY_GEMM=0), each with candidates timed as graph replays
# (the default) and from the host (RISKSTAR_LT_TUNE=eager): two rounds of the four, interleaved,
# with each shape's choice (RISKSTAR_LT_REPORT=1) kept in $OUT/choices-*.txt.
# Carry .deps and build-attn/pack (stripped riskstar_tests and bench_inference_cuda of this tree:
#   ninja -C build-attn riskstar_tests bench_inference_cuda, strip, tar -cJf build-attn/pack/carry.tar.xz).
# Usage, from the repository root: OUT=... tools/gpu/skinny_gemm_check.sh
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
  for config in graph:1 graph:0 eager:1 eager:0; do
    IFS=: read -r tune skinny <<< "$config"
    echo "== round $round, tune $tune, skinny $skinny"
    RISKSTAR_LT_TUNE=$tune RISKSTAR_SKINNY_GEMM=$skinny RISKSTAR_LT_REPORT=1 \
      RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights timeout 200 "$bin/bench_inference_cuda" \
      --benchmark_filter="$rows" --benchmark_out="$OUT/bench-$round-$tune-$skinny.json" \
      --benchmark_out_format=json 2> "$OUT/choices-$round-$tune-$skinny.txt" |
      grep -E "^(device|latency)" | cut -c1-100
  done
done
for c in graph-1 graph-0; do
  echo "== choices (round 1, $c)"
  grep -E "^cuBLASLt" "$OUT/choices-1-$c.txt" | sort | uniq | head -40
done
echo "== done"
