#!/usr/bin/env bash
# The small-batch CUDA paths on a GPU machine in one call (bench/README.md v4/v5): the CUDA tests,
# then the compact bf16 latency/device benchmarks on the per-op path (plain rows), the row path
# (/row_gemm, also with RISKSTAR_CUDA_PDL=0) and the fused kernel (/fused), logs under $OUT.
# BIN: a folder with stripped riskstar_tests and bench_inference_cuda of a CUDA build of this tree
# (-DRISKSTAR_CUDA=ON -DCMAKE_CUDA_ARCHITECTURES=90a -DRISKSTAR_NATIVE=OFF). From the repository root:
#   BIN=build-v5/carry tools/gpu/small_batch_check.sh      # carry .deps and $BIN
set -u
HERE="$(cd "${BIN:-build-v5/carry}" && pwd)"
OUT="${OUT:-/tmp/riskstar-v5-out}"
mkdir -p "$OUT"
START=$(date +%s)

mkdir -p /tmp/deps && for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
# The tests find the shipped weights under RISKSTAR_SOURCE_DIR, compiled in as /work/main.
if [ ! -e /work/main ]; then mkdir -p /work && ln -sfn "$PWD" /work/main; fi

echo "== device"
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader 2>&1 | tee "$OUT/device.txt"
for binary in riskstar_tests bench_inference_cuda; do
  missing=$(ldd "$HERE/$binary" | grep "not found")
  [ -n "$missing" ] && echo "$binary: missing libraries: $missing"
done

echo "== tests (CUDA ops, row GEMM, whole model, fused kernel)"
timeout 85 "$HERE/riskstar_tests" --gtest_color=no \
  --gtest_filter='CudaOp*:CudaRowGemm*:CudaTransformer*' \
  > "$OUT/tests.log" 2>&1
echo "riskstar_tests exit $? ($(($(date +%s) - START)) s)"
grep -E "^\[       OK |^\[  FAILED  \]|^\[  PASSED  \]|^\[  SKIPPED \]" "$OUT/tests.log" | head -60
grep -A4 "Failure$" "$OUT/tests.log" | head -60

BENCH="$HERE/bench_inference_cuda"
COMMON="--benchmark_min_time=0.2 --benchmark_counters_tabular=true"
table() {  # name and median time (us) of each row of a Google Benchmark console log
  grep -E "_median|^(latency|device)" "$1" | grep -v "_mean\|_stddev\|_cv" |
    awk '{printf "  %-62s %10s %s\n", $1, $2, $3}'
}

echo "== benchmarks: cuBLASLt per-op path (plain rows) vs row path (/row_gemm), medians of 3"
timeout 45 "$BENCH" $COMMON --benchmark_repetitions=3 --benchmark_report_aggregates_only=true \
  --benchmark_filter='^(latency_e2e|device)/compact-(128|256)/bf16(/row_gemm)?(/(1|8))?/min_time' \
  --benchmark_out="$OUT/bench_rowgemm.json" --benchmark_out_format=json > "$OUT/bench_rowgemm.log" 2>&1
echo "exit $? ($(($(date +%s) - START)) s)"
table "$OUT/bench_rowgemm.log"

echo "== benchmarks: row path without PDL (RISKSTAR_CUDA_PDL=0), medians of 3"
RISKSTAR_CUDA_PDL=0 timeout 25 "$BENCH" $COMMON --benchmark_repetitions=3 --benchmark_report_aggregates_only=true \
  --benchmark_filter='^(latency_e2e|device)/compact-(128|256)/bf16/row_gemm(/(1|8))?/min_time' \
  --benchmark_out="$OUT/bench_nopdl.json" --benchmark_out_format=json > "$OUT/bench_nopdl.log" 2>&1
echo "exit $? ($(($(date +%s) - START)) s)"
table "$OUT/bench_nopdl.log"

echo "== benchmarks: fused whole-model kernel (/fused; its own process, so a fault there loses no other row)"
timeout 20 "$BENCH" $COMMON \
  --benchmark_filter='^(latency_e2e|device)/compact-(128|256)/bf16/fused(/(1|8))?/min_time' \
  --benchmark_out="$OUT/bench_fused.json" --benchmark_out_format=json > "$OUT/bench_fused.log" 2>&1
echo "exit $? ($(($(date +%s) - START)) s)"
table "$OUT/bench_fused.log"

echo "== done in $(($(date +%s) - START)) s; logs in $OUT"
