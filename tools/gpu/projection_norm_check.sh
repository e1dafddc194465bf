#!/usr/bin/env bash
# One device call for the fused projection + residual + LN2 kernel (kernels/cuda/projection_norm.cuh):
# its tests and the whole-model ones, the default per-op rows beside the /projection_norm rows
# (two rounds, compact models, bf16, 64 to 4096 queries), eager PyTorch on the same weights, and
# ncu's time and device-memory bytes for the new kernel and the pair it replaces.
# Carry .deps and build-attn/pack (stripped riskstar_tests and bench_inference_cuda of this tree:
#   ninja -C build-attn riskstar_tests bench_inference_cuda && strip, tar -cJf build-attn/pack/carry.tar.xz).
# Usage, from the repository root: OUT=... tools/gpu/projection_norm_check.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
mkdir -p "$OUT" build-cuda/gpu-bin
tar -C build-cuda/gpu-bin -xJf build-attn/pack/carry.tar.xz
export OUT
tools/gpu/cuda_check.sh tests
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
bin=build-cuda/gpu-bin
rows='^device/compact-(128|256)/bf16/(projection_norm/)?(64|512|4096)/'
for round in 1 2; do
  echo "== round $round"
  RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights timeout 150 "$bin/bench_inference_cuda" \
    --benchmark_filter="$rows" --benchmark_out="$OUT/bench-$round.json" --benchmark_out_format=json \
    --benchmark_counters_tabular=true 2>&1 | grep -E "^device" | cut -c1-110
done
cp "$OUT/bench-1.json" "$OUT/bench.json"
PYTHONUNBUFFERED=1 timeout 200 python3 bench/torch_inference.py --weights /tmp/bench-weights \
  --presets compact-128,compact-256 --batches 512,4096 --precisions bf16 --compile "" \
  --cuda-json "$OUT/bench.json" --out "$OUT/table.md" 2>&1 | grep -v Warning | tail -20
# Per kernel: one 4096-query compact-256 pass each way (the kernels of both lanes, serialised).
for path in "" "projection_norm/"; do
  RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights timeout 120 ncu --clock-control none --cache-control none \
    --metrics gpu__time_duration.sum,dram__bytes_read.sum,dram__bytes_write.sum --csv \
    --launch-skip 700 --launch-count 130 "$bin/bench_inference_cuda" \
    --benchmark_filter="^device/compact-256/bf16/${path}4096/" --benchmark_min_time=0.5 \
    > "$OUT/ncu-${path%/}.csv" 2> "$OUT/ncu-${path%/}.err"
  echo "== ncu ${path:-default}: $(wc -l < "$OUT/ncu-${path%/}.csv") lines"
done
echo "== done"
