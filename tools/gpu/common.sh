# Shared set-up of the GPU scripts that take a carried pack (softmax_check.sh,
# profile_large_batch.sh, norm_matmul_ab.sh, norm_ffn_check.sh, norm_ffn_default_check.sh and
# others); sourced after the caller sets OUT. Unpacks .deps and the pack into $BIN, makes $L
# (logs), records the card, and defines elapsed, left, bench, tests, passed_or_stop, torch_rows,
# eager_torch, phases, unpack_base and pack_logs_on_exit.
# BIN: a folder with the stripped binaries a script names (riskstar_tests, bench_inference_cuda,
# ...) of a CUDA build of this tree (-DRISKSTAR_CUDA=ON -DRISKSTAR_NATIVE=OFF: the GPU host may
# lack this VM's AVX-512; architectures 80;90a), packed as $BIN/../pack/carry.tar.xz or unpacked
# in $BIN; carry .deps and the pack.
# `tools/gpu/pack.sh [targets]` makes .deps and the pack here (BASE=<commit> adds base.tar.xz for
# unpack_base). It packs with `xz -9e`: the large window shares the binaries' common code
# (riskstar_tests, bench_inference_cuda and profile_fused_phases: 6.6 MB, against 16.6 at xz -6),
# which keeps a call under the 64 MiB.
T0=$(date +%s)
END=${END:-540}
BIN=${BIN:-build-attn/carry}
mkdir -p /tmp/deps && for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
pack="$(dirname "$BIN")/pack/carry.tar.xz"
[ -f "$pack" ] && mkdir -p "$BIN" && tar -C "$BIN" -xJf "$pack"
B=$BIN; L=$OUT/logs; mkdir -p "$L"
export RISKSTAR_BENCH_WEIGHTS=/tmp/bench-weights
elapsed() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
left() { echo $(( END - $1 - ($(date +%s) - T0) )); }  # seconds left, keeping $1 in reserve
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader | tee "$L/card.txt"

bench() {  # name, benchmark filter, environment... (each run at most BENCH_TIMEOUT seconds)
  local name=$1 filter=$2; shift 2
  env "$@" timeout "${BENCH_TIMEOUT:-100}" "$B/bench_inference_cuda" --benchmark_filter="$filter" \
    --benchmark_repetitions=3 --benchmark_report_aggregates_only=true \
    --benchmark_out="$L/bench-$name.json" --benchmark_out_format=json > "$L/bench-$name.txt" 2>&1
  elapsed "bench $name"
  grep -E 'rror' "$L/bench-$name.txt" | head -5
  medians "$L/bench-$name.json"
}

medians() {  # a bench JSON: each median row's name, time (us) and label (the path a row took)
  python3 - "$1" <<'PY'
import json, sys
try:
    rows = json.load(open(sys.argv[1]))["benchmarks"]
except (OSError, ValueError, KeyError) as error:
    sys.exit(f"{sys.argv[1]}: {error}")
for row in rows:
    if row.get("aggregate_name") == "median":
        name = row["run_name"].replace("/min_time:0.200/manual_time", "")
        print(name, f"{row['real_time']:.1f}", row.get("label", ""))
PY
}

tests() {  # name, gtest filter, time limit, environment... (the summary lines and any failures)
  local name=$1 filter=$2 limit=$3; shift 3
  env "$@" timeout "$limit" "$B/riskstar_tests" --gtest_filter="$filter" > "$L/tests-$name.txt" 2>&1
  echo "rc=$?" >> "$L/tests-$name.txt"
  elapsed "tests $name"
  grep -E '^\[  (PASSED|FAILED) |^\[  FAILED|rc=|resident softmax|bf16 residual|fused final pool' \
    "$L/tests-$name.txt" | head -30
  grep -A8 "Failure" "$L/tests-$name.txt" | head -24
}

passed_or_stop() {  # name, count: stops the script unless tests-<name> passed that many tests
  grep -q "^\[  PASSED  \] $2 tests" "$L/tests-$1.txt" && return 0
  elapsed "$1 tests failed: stopped"; exit 1
}

torch_rows() {  # seconds kept in reserve, our rows' JSON, presets, batches, torch.compile list
  # PyTorch eager, torch.compile and CUDA-graph rows of the same weights, bf16, beside ours.
  PYTHONUNBUFFERED=1 timeout "$(left "$1")" python3 bench/torch_inference.py \
    --weights /tmp/bench-weights --presets "$3" --batches "$4" --precisions bf16 --compile "$5" \
    --cuda-json "$2" --out "$L/torch.md" > "$L/torch.txt" 2>&1
  elapsed torch; grep -v Warning "$L/torch.txt" | tail -14
}

eager_torch() {  # presets: eager PyTorch on the same weights at 512 and 4096 queries (H100s only)
  grep -q H100 "$L/card.txt" || { echo "== torch: not an H100, skipped"; return 0; }
  elapsed "== eager PyTorch, compact models, same weights"
  PYTHONUNBUFFERED=1 timeout 200 python3 bench/torch_inference.py --weights /tmp/bench-weights \
    --presets "$1" --batches 512,4096 --precisions bf16 --compile "" \
    --out "$L/torch.md" > "$L/torch.txt" 2>&1
  grep -v Warning "$L/torch.txt" | tail -8
}

pack_logs_on_exit() {  # $L packed as $OUT/logs.tar.gz when the script ends (what comes back)
  trap 'tar -C "$OUT" -czf "$OUT/logs.tar.gz" logs && rm -rf "$L"' EXIT
}

unpack_base() {  # BASE (default beside BIN): the build compared with, from the pack's base.tar.xz
  BASE=${BASE:-$(dirname "$BIN")/base}
  local base_pack
  base_pack="$(dirname "$BIN")/pack/base.tar.xz"
  [ -f "$base_pack" ] && mkdir -p "$BASE" && tar -C "$BASE" -xJf "$base_pack"
  return 0
}

phases() {  # name, binary folder, time limit, grep -E filter of the lines not printed
  # The fused kernel's batch-1 phase profile (profile_fused_phases) of the shipped compact models.
  timeout "$3" "$2/profile_fused_phases" --runs 500 --json "$L/phases-$1.json" \
    weights/wind-128.safetensors weights/wind-256.safetensors > "$L/phases-$1.txt" 2>&1
  echo "rc=$?" >> "$L/phases-$1.txt"
  elapsed "phases $1"; grep -v -E "$4" "$L/phases-$1.txt"
}
