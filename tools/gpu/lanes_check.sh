#!/usr/bin/env bash
# Session 27's measurement of the lanes (CudaTransformer::set_lanes): large batches in chunks of
# CHUNK queries spread over LANES streams, so that each pass's activations stay in L2 between
# kernels. Stages (arguments, in order; default: tests sweep):
#   tests  the CUDA tests (CudaTransformer.*, the op tests; or TEST_FILTER);
#   sweep  bench rows ROWS (default the compact models at 4096 queries, bf16) under each
#          CHUNKxLANES of COMBOS (CHUNK 0: the most queries the budget gives each lane; 0x2 is
#          the default layout since v20, 0x1 one lane, the table's base), ROUNDS rounds
#          (default 2) of 3 repetitions, a table of medians per round;
#   torch  the rows again under BEST (a CHUNKxLANES) and 0x1 beside PyTorch eager and
#          torch.compile on the same weights (bench/torch_inference.py), the ratio table.
# Pack here: build bench_inference_cuda and riskstar_tests (-DRISKSTAR_CUDA=ON
# -DRISKSTAR_NATIVE=OFF "-DCMAKE_CUDA_ARCHITECTURES=80;90a"), strip them into build-cuda/gpu-bin,
# tar -cJf build-cuda/pack/bins.tar.xz -C build-cuda gpu-bin; carry build-cuda/pack and .deps.
# Logs: $OUT/lanes.tgz.
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
L=/tmp/lanes-logs; mkdir -p "$OUT" "$L"
T0=$(date +%s)
elapsed() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
trap 'tar -czf "$OUT/lanes.tgz" -C "$L" .' EXIT
mkdir -p /tmp/deps && for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
[ -f build-cuda/pack/bins.tar.xz ] && tar -xJf build-cuda/pack/bins.tar.xz -C build-cuda
B=build-cuda/gpu-bin
export RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm,temperature.gpu,power.draw \
  --format=csv,noheader | tee "$L/card.txt"
rows=${ROWS:-'^device/(compact-128|compact-256)/bf16/4096/'}
combos=${COMBOS:-0x1 256x1 128x1 64x1 32x1 128x2 64x2 32x2 64x3 32x3 32x4 16x4 16x8}

run_rows() {  # label, chunk, lanes, filter: one bench process, 3 repetitions, medians to $L
  local label=$1 chunk=$2 lanes=$3 filter=$4
  RISKSTAR_CUDA_CHUNK=$chunk RISKSTAR_CUDA_LANES=$lanes timeout "${BENCH_TIMEOUT:-90}" \
    "$B/bench_inference_cuda" --benchmark_filter="$filter" --benchmark_repetitions=3 \
    --benchmark_report_aggregates_only=true --benchmark_out="$L/$label.json" \
    --benchmark_out_format=json > "$L/$label.txt" 2>&1 || echo "$label failed: $(tail -3 "$L/$label.txt")"
}

table() {  # prefix: a table of each row's median (us) under each combo, one column a round
  python3 - "$L" "$1" <<'PY'
import collections, glob, json, os, re, sys
folder, prefix = sys.argv[1], sys.argv[2]
cells = collections.defaultdict(dict)
for path in sorted(glob.glob(f"{folder}/{prefix}-*.json")):
    combo, rnd = re.match(rf"{prefix}-(\d+x\d+)-r(\d+)\.json", os.path.basename(path)).groups()
    try:
        rows = json.load(open(path))["benchmarks"]
    except (OSError, ValueError, KeyError):
        continue
    for row in rows:
        if row.get("aggregate_name") == "median" and not row.get("error_occurred"):
            name = row["run_name"].split("/min_time")[0]
            cells[(name, combo)][int(rnd)] = row["real_time"]
base = {name: min(v.values()) for (name, combo), v in cells.items() if combo == "0x1"}
print(f"{'row':34} {'chunk x lanes':>13}  medians per round (us)   vs 0x1")
for (name, combo), v in sorted(cells.items(), key=lambda kv: (kv[0][0], int(kv[0][1].split('x')[0]), kv[0][1])):
    best = min(v.values())
    ratio = f"{base[name] / best:.3f}x" if name in base else ""
    print(f"{name:34} {combo:>13}  " + " ".join(f"{v[r]:10.1f}" for r in sorted(v)) + f"   {ratio}")
PY
}

for stage in ${*:-tests sweep}; do
  case $stage in
    tests)
      timeout "${TEST_TIMEOUT:-240}" "$B/riskstar_tests" \
        --gtest_filter="${TEST_FILTER:-CudaTransformer.*:*CudaOpTest*}" \
        > "$L/tests.txt" 2>&1
      echo "rc=$?" >> "$L/tests.txt"
      elapsed tests
      grep -E '^\[  (PASSED|FAILED) |^\[  FAILED|rc=' "$L/tests.txt" | head -20
      grep -B2 -A8 'Failure' "$L/tests.txt" | head -40 ;;
    sweep)
      for round in $(seq "${ROUNDS:-2}"); do
        for combo in $combos; do
          run_rows "sweep-$combo-r$round" "${combo%x*}" "${combo#*x}" "$rows"
        done
        elapsed "sweep round $round"
      done
      table sweep | tee "$L/sweep-table.txt" ;;
    torch)
      best=${BEST:?BEST=CHUNKxLANES}
      run_rows "final-0x1-r1" 0 1 "$rows"
      run_rows "final-$best-r1" "${best%x*}" "${best#*x}" "$rows"
      table final | tee "$L/final-table.txt"
      PYTHONUNBUFFERED=1 timeout "${TORCH_TIMEOUT:-300}" python3 bench/torch_inference.py \
        --weights "$RISKSTAR_BENCH_WEIGHTS" --presets "${TORCH_PRESETS:-compact-128,compact-256}" \
        --batches "${TORCH_BATCHES:-4096}" --precisions bf16 \
        --compile "${TORCH_COMPILE:-compact-128:bf16:4096,compact-256:bf16:4096}" \
        --cuda-json "$L/final-$best-r1.json" --out "$L/torch.md" > "$L/torch.txt" 2>&1
      elapsed torch
      grep -v Warning "$L/torch.txt" | tail -16 ;;
    *) echo "unknown stage $stage (expected tests, sweep, torch)" ;;
  esac
done
elapsed done
