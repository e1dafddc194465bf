#!/usr/bin/env bash
# One device call for the resident attention kernel's bounded softmax (the default since v26,
# bench/HISTORY.md; RISKSTAR_ATTENTION_SOFTMAX=lean runs the path before it): all CUDA tests, and
# the whole-model ones again on lean; the large-batch rows of both compact models under lean and
# bounded in alternating rounds, on the bench's random weights and on the shipped trained ones
# (wind-128 as compact-128, wind-256 as compact-256: how often the bound falls back depends on the
# weights); ncu's view of one compact-256 4096-query attention launch each way; and PyTorch on
# the same random weights, beside round 1's bounded rows.
# Carry .deps and build-attn/pack (stripped riskstar_tests and bench_inference_cuda of this tree:
#   ninja -C build-attn riskstar_tests bench_inference_cuda, strip, tar -cJf
#   build-attn/pack/carry.tar.xz).
# Usage, from the repository root:
#   OUT=... [STAGES="tests rows ncu torch"] [ROUNDS=2] [TRAINED_ROUNDS=1] [TORCH_COMPILE=compact-256:bf16:4096]
#   tools/gpu/bounded_check.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
STAGES=${STAGES:-tests rows ncu torch}
mkdir -p "$OUT" build-cuda/gpu-bin /tmp/deps /tmp/trained-weights
tar -C build-cuda/gpu-bin -xJf build-attn/pack/carry.tar.xz
for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export OUT LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
# Everything under $OUT leaves as one archive (a call returns a limited number of files).
trap 'tar -C "$OUT" -czf /tmp/bounded-check.tgz . && rm -rf "${OUT:?}"/* && mv /tmp/bounded-check.tgz "$OUT/"' EXIT
cp weights/wind-128.safetensors /tmp/trained-weights/compact-128.safetensors
cp weights/wind-256.safetensors /tmp/trained-weights/compact-256.safetensors
bin=build-cuda/gpu-bin
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader | tee "$OUT/card.txt"
rows='^device/compact-(128|256)/bf16/(512|4096)/'
attention_kernel='regex:attention_bf16_resident_kernel'
for stage in $STAGES; do
  case $stage in
    tests)
      echo "== all CUDA tests (default softmax: bounded), then the whole model on lean"
      timeout 200 "$bin/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' > "$OUT/tests.log" 2>&1
      rc=$?
      echo "rc $rc"
      grep -m3 -B2 -A6 "Failure" "$OUT/tests.log" | cut -c1-240
      [ "$rc" != 0 ] && [ -n "${STOP_ON_FAILURE:-}" ] && { echo "== tests failed: stopping"; exit 1; }
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure|Expected|Which is|resident softmax" "$OUT/tests.log" | head -40
      RISKSTAR_ATTENTION_SOFTMAX=lean timeout 120 "$bin/riskstar_tests" --gtest_filter='CudaTransformer.*' \
        > "$OUT/tests-lean.log" 2>&1
      echo "rc $?"
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure|Expected|Which is" "$OUT/tests-lean.log" | head -20 ;;
    rows)
      for round in $(seq 1 "${ROUNDS:-2}"); do
        for weights in random trained; do
          [ "$weights" = trained ] && [ "$round" -gt "${TRAINED_ROUNDS:-1}" ] && continue
          for path in lean bounded; do
            folder=/tmp/bench-weights; [ "$weights" = trained ] && folder=/tmp/trained-weights
            echo "== rows, round $round, $weights weights, $path"
            RISKSTAR_ATTENTION_SOFTMAX=$path RISKSTAR_BENCH_WEIGHTS=$folder timeout 120 "$bin/bench_inference_cuda" \
              --benchmark_filter="$rows" --benchmark_out="$OUT/bench-$round-$weights-$path.json" \
              --benchmark_out_format=json 2>&1 | grep -E "^device" | cut -c1-100
          done
        done
      done ;;
    ncu)
      for path in ${NCU_PATHS:-lean bounded}; do
        echo "== ncu, one compact-256 4096-query attention launch, $path"
        RISKSTAR_ATTENTION_SOFTMAX=$path RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights timeout 90 ncu \
          --clock-control none --kernel-name "$attention_kernel" --launch-skip 20 --launch-count 1 \
          --metrics gpu__time_duration.sum,smsp__inst_executed.sum,smsp__issue_active.avg.pct_of_peak_sustained_active,sm__warps_active.avg.pct_of_peak_sustained_active \
          --csv "$bin/bench_inference_cuda" --benchmark_filter='^device/compact-256/bf16/4096/' \
          --benchmark_min_time=0.05 > "$OUT/ncu-$path.csv" 2> "$OUT/ncu-$path.err"
        grep -E '"(gpu__time|smsp__|sm__)' "$OUT/ncu-$path.csv" | awk -F'","' '{print $(NF-2), $(NF-1), $NF}'
        tail -3 "$OUT/ncu-$path.err"
      done ;;
    torch)
      echo "== eager PyTorch (random weights; ratios against round 1's bounded rows)"
      PYTHONUNBUFFERED=1 timeout 200 python3 bench/torch_inference.py --weights /tmp/bench-weights \
        --presets compact-128,compact-256 --batches 512,4096 --precisions bf16 --compile "${TORCH_COMPILE:-}" \
        --cuda-json "$OUT/bench-1-random-bounded.json" --out "$OUT/table.md" 2>&1 | grep -v Warning | tail -8 ;;
  esac
done
echo "== done"
