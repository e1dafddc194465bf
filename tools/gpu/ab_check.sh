#!/usr/bin/env bash
# Two builds of bench_inference_cuda side by side on one card: ROUNDS rounds (default 3), each
# running the old binary's rows and then the new one's, REPS repetitions (default 5) interleaved at
# random within a run; prints each row's median over all repetitions and per round, old | new.
# Usage, from the repository root: tools/gpu/ab_check.sh OLD_BINARY NEW_BINARY [FILTER]
# Build each here (-DRISKSTAR_CUDA=ON -DRISKSTAR_NATIVE=OFF "-DCMAKE_CUDA_ARCHITECTURES=80;90a",
# target bench_inference_cuda), strip, carry both with .deps (tools/gpu/cuda_check.sh's header).
# Logs and the JSON of every run: $OUT/ab.tgz.
set -u -o pipefail
old=$1 new=$2
filter=${3:-'^latency_e2e/(paper|compact-128|compact-256)/bf16(/fused)?/min_time'}
rounds=${ROUNDS:-3} reps=${REPS:-5}
OUT=${OUT:-/tmp/riskstar-gpu-out}
work=/tmp/ab; mkdir -p "$OUT" "$work/old" "$work/new"
mkdir -p /tmp/deps; for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
export LD_LIBRARY_PATH=/tmp/deps/usr/lib/x86_64-linux-gnu:/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
nvidia-smi --query-gpu=name,clocks.max.sm,temperature.gpu,power.draw --format=csv,noheader
for round in $(seq "$rounds"); do
  for side in old new; do
    binary=$old; [ "$side" = new ] && binary=$new
    RISKSTAR_BENCH_WEIGHTS=/tmp/ab-weights timeout "${BENCH_TIMEOUT:-150}" "$binary" \
      --benchmark_filter="$filter" --benchmark_repetitions="$reps" \
      --benchmark_enable_random_interleaving=true --benchmark_out="$work/$side/r$round.json" \
      --benchmark_out_format=json > "$work/$side/r$round.log" 2>&1 || echo "$side round $round failed"
  done
done
python3 - "$work" "$rounds" "$reps" <<'PY'
import collections, json, statistics, sys
work, rounds, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rows = collections.defaultdict(lambda: collections.defaultdict(list))
for side in ("old", "new"):
    for r in range(1, rounds + 1):
        for b in json.load(open(f"{work}/{side}/r{r}.json"))["benchmarks"]:
            if b.get("run_type") == "iteration" and not b.get("error_occurred"):
                rows[b["run_name"].split("/min_time")[0]][side].append(b["real_time"])
print(f"{'row':40} {'old':>10} {'new':>10}  per round: old | new")
for name, sides in sorted(rows.items()):
    per = {s: [statistics.median(v[i * reps:(i + 1) * reps]) for i in range(rounds)] for s, v in sides.items()}
    print(f"{name:40} {statistics.median(sides['old']):10.1f} {statistics.median(sides['new']):10.1f}  "
          + " ".join(f"{x:.1f}" for x in per["old"]) + " | " + " ".join(f"{x:.1f}" for x in per["new"]))
PY
tar -czf "$OUT/ab.tgz" -C "$work" .
