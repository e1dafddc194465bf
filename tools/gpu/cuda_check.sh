#!/usr/bin/env bash
# All GPU work of one device call for the CUDA inference: build (or take the carried binaries),
# run the CUDA tests, the CUDA benchmarks and the PyTorch comparison; logs and tables to $OUT.
# Usage, from the repository root: tools/gpu/cuda_check.sh [tests] [bench] [table] [torch]
# (default: tests bench torch). BENCH_FILTER (a Google Benchmark regex) narrows `bench`; `table`
# prints one line per benchmark of $OUT/bench.json (median time, the fused-kernel counter).
# Prebuilt binaries are used when build-cuda/gpu-bin/ holds them (carry it, with .deps).
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
mkdir -p "$OUT"
stages=${*:-tests bench torch}
log() { echo "== $(date -u +%H:%M:%S) $*" | tee -a "$OUT/summary.txt"; }

nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm,clocks.mem,temperature.gpu,power.draw \
  --format=csv,noheader > /tmp/card.txt 2>&1
log "card: $(cat /tmp/card.txt)"

mkdir -p /tmp/deps
for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}

bin=build-cuda/gpu-bin
if [ -x "$bin/riskstar_tests" ] && [ -x "$bin/bench_inference_cuda" ] &&
   ! ldd "$bin/riskstar_tests" "$bin/bench_inference_cuda" | grep -q "not found"; then
  log "using carried binaries in $bin"
else
  log "building (no usable carried binaries)"
  bin=/tmp/build/gpu-bin
  cmake -S . -B /tmp/build -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_PREFIX_PATH=/tmp/deps/usr \
    -DRISKSTAR_CUDA=ON -DCMAKE_CUDA_ARCHITECTURES=90a > "$OUT/build.log" 2>&1 &&
  cmake --build /tmp/build -j 16 --target riskstar_tests bench_inference_cuda >> "$OUT/build.log" 2>&1 ||
    { log "build failed"; tail -40 "$OUT/build.log"; exit 1; }
  mkdir -p "$bin" && cp /tmp/build/tests/riskstar_tests /tmp/build/bench/bench_inference_cuda "$bin/"
  log "built"
fi

weights=/tmp/bench-weights
for stage in $stages; do
  case $stage in
    tests)
      log "tests"
      timeout "${TEST_TIMEOUT:-120}" "$bin/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' 2>&1 | tee "$OUT/tests.log" |
        grep -E "^\[  (FAILED|PASSED|SKIPPED) |OK \]|FAILED  \]|Failure|error|Expected|Which is|skipped" | head -80
      log "tests: $(grep -E '^\[  PASSED|^\[  FAILED' "$OUT/tests.log" | tr '\n' ' ')" ;;
    bench)
      log "bench"
      RISKSTAR_BENCH_WEIGHTS=$weights timeout "${BENCH_TIMEOUT:-150}" "$bin/bench_inference_cuda" --benchmark_out="$OUT/bench.json" \
        --benchmark_filter="${BENCH_FILTER:-.}" ${BENCH_ARGS:-} \
        --benchmark_out_format=json --benchmark_counters_tabular=true 2>&1 | tee "$OUT/bench.log" |
        grep -v "^\*\*\*" | cut -c1-150 ;;
    table)
      python3 - "$OUT/bench.json" <<'PY' | tee "$OUT/table.txt"
import json, sys
rows = {}
for b in json.load(open(sys.argv[1]))["benchmarks"]:
    if b.get("error_occurred"): continue
    name = b.get("run_name", b["name"])
    if b.get("aggregate_name") not in (None, "median"): continue
    rows[name] = (b["real_time"], b.get("fused", ""))
print(f"{'benchmark':58} {'us':>10} fused")
for name, (us, fused) in rows.items(): print(f"{name:58} {us:10.1f} {fused}")
PY
      ;;
    torch)
      log "torch"
      PYTHONUNBUFFERED=1 timeout "${TORCH_TIMEOUT:-300}" python3 bench/torch_inference.py --weights "$weights" \
        --cuda-json "$OUT/bench.json" --out "$OUT/table.md" 2>&1 | tee "$OUT/torch.log" | grep -v Warning | tail -60 ;;
    torch-quick)
      log "torch (no torch.compile)"
      PYTHONUNBUFFERED=1 python3 bench/torch_inference.py --weights "$weights" --cuda-json "$OUT/bench.json" \
        --compile "" --out "$OUT/table.md" 2>&1 | tee "$OUT/torch.log" | grep -v Warning | tail -60 ;;
    profile)
      # Per-kernel device time in steady state (the first launches, with cuBLASLt's autotuning,
      # are skipped): one batch-1 forward of paper and compact-128 and one 4096-query forward of
      # compact-128, bf16.
      log "profile"
      for spec in paper:1:400:60 compact-128:1:400:30 compact-128:4096:150:30; do
        IFS=: read -r preset batch skip count <<< "$spec"
        RISKSTAR_BENCH_WEIGHTS=$weights timeout "${PROFILE_TIMEOUT:-50}" ncu --clock-control none \
          --cache-control none --metrics gpu__time_duration.sum --csv --launch-skip "$skip" \
          --launch-count "$count" "$bin/bench_inference_cuda" \
          --benchmark_filter="^device/$preset/bf16/$batch/" --benchmark_min_time=0.05 \
          > "/tmp/profile-$preset-$batch.csv" 2> "/tmp/profile-$preset-$batch.err"
        python3 tools/gpu/kernel_times.py "/tmp/profile-$preset-$batch.csv" > "$OUT/profile-$preset-$batch.txt"
        tail -14 "$OUT/profile-$preset-$batch.txt"
      done ;;
    *) log "unknown stage $stage (expected tests, bench, torch, torch-quick, profile)" ;;
  esac
done
log "done"
