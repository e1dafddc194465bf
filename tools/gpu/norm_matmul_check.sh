#!/usr/bin/env bash
# One device call for the normed matmul (kernels/cuda/norm_matmul.cuh): its own tests first (with
# a timeout: a ring that never fills would hang), then the large-batch rows of both compact models
# with it (`/norm_matmul`) beside the LayerNorm kernels + cuBLASLt (`/layernorm_kernels`), two rounds,
# eager PyTorch on the same weights, the rest of the CUDA tests, and ncu's per-kernel times and
# DRAM bytes of one compact-256 4096-query pass each way.
# Carry .deps and build-attn/pack (stripped riskstar_tests and bench_inference_cuda of this tree:
#   ninja -C build-attn riskstar_tests bench_inference_cuda, strip, tar -cJf
#   build-attn/pack/carry.tar.xz).
# Usage, from the repository root:
#   OUT=... [STAGES="own rows torch tests ncu"] [ROUNDS=2] tools/gpu/norm_matmul_check.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
STAGES=${STAGES:-own rows torch tests ncu}
mkdir -p "$OUT" build-cuda/gpu-bin /tmp/deps
tar -C build-cuda/gpu-bin -xJf build-attn/pack/carry.tar.xz
for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export OUT LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
bin=build-cuda/gpu-bin
weights=/tmp/bench-weights
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader | tee "$OUT/card.txt"
rows='^device/compact-(128|256)/bf16/(norm_matmul|layernorm_kernels)/(512|4096)/'
for stage in $STAGES; do
  case $stage in
    own)
      echo "== own tests"
      timeout 60 "$bin/riskstar_tests" --gtest_filter='*NormMatmul*' 2>&1 | tee "$OUT/own-tests.log" |
        grep -E "normed matmul|OK \]|FAILED|Failure|Expected|Which is|skipped|NOTE" | cut -c1-200
      echo "rc ${PIPESTATUS[0]}" ;;
    rows)
      for round in $(seq 1 "${ROUNDS:-2}"); do
        echo "== rows, round $round"
        RISKSTAR_BENCH_WEIGHTS=$weights timeout 150 "$bin/bench_inference_cuda" --benchmark_filter="$rows" \
          --benchmark_out="$OUT/bench-$round.json" --benchmark_out_format=json 2>&1 |
          grep -E "^device" | cut -c1-120
      done ;;
    torch)
      echo "== eager PyTorch"
      PYTHONUNBUFFERED=1 timeout 200 python3 bench/torch_inference.py --weights "$weights" \
        --presets compact-128,compact-256 --batches 512,4096 --precisions bf16 --compile "" \
        --cuda-json "$OUT/bench-1.json" --out "$OUT/table.md" 2>&1 | grep -v Warning | tail -20 ;;
    tests)
      echo "== all CUDA tests"
      timeout 200 "$bin/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' > "$OUT/tests.log" 2>&1
      echo "rc $?"
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure|normed matmul|bf16 residual" "$OUT/tests.log" | head -40 ;;
    ncu)
      for variant in /layernorm_kernels /norm_matmul; do
        echo "== ncu compact-256 4096$variant"
        RISKSTAR_BENCH_WEIGHTS=$weights timeout 120 ncu --clock-control none --cache-control none \
          --metrics gpu__time_duration.sum,dram__bytes_read.sum,dram__bytes_write.sum --csv \
          --launch-skip 700 --launch-count 130 "$bin/bench_inference_cuda" \
          --benchmark_filter="^device/compact-256/bf16$variant/4096/" --benchmark_min_time=0.5 \
          > "$OUT/ncu${variant//\//-}.csv" 2> "$OUT/ncu${variant//\//-}.err"
        python3 tools/gpu/kernel_times.py "$OUT/ncu${variant//\//-}.csv" 2>&1 | tail -22
      done ;;
  esac
done
echo "== done"
