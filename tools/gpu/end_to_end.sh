#!/usr/bin/env bash
# The learned pipeline end to end on a GPU machine (issue 6): `riskstar eval` over every qualifying
# case of the clean test splits, single-query latency (plan --repeat) and batched throughput
# (solve over all test cases), with the CUDA backend and the machine's CPU cores.
# Usage, from the repository root on the device: tools/gpu/end_to_end.sh [wind] [random]
# Weights: WIND_WEIGHTS / RANDOM_WEIGHTS (default weights/wind-256 and weights/random-128); models trained
# with --reachable-only are run with resource pruning (PRUNE_LEARNED=1, the default when the weights'
# config says loss_cells "reachable"). Carries .deps (Debian headers) as the other scripts do.
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-e2e}
mkdir -p "$OUT"
families=${*:-wind random}
THREADS=${THREADS:-$(nproc)}
log() { echo "== $(date -u +%H:%M:%S) $*" | tee -a "$OUT/summary.txt"; }

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/card.txt" 2>&1
log "card: $(cat "$OUT/card.txt"); cpu: $(nproc) x $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"

riskstar=${RISKSTAR:-}
if [ -n "$riskstar" ] && ! "$riskstar" --help > /dev/null 2>&1; then
  log "carried $riskstar does not run here ($(ldd "$riskstar" 2>&1 | grep 'not found' | head -2 | tr '\n' ' ')): building"
  riskstar=""
fi
if [ -z "$riskstar" ]; then
  mkdir -p /tmp/deps
  for f in .deps/*.deb; do dpkg -x "$f" /tmp/deps; done
  cmake -S . -B /tmp/e2e-build -DCMAKE_BUILD_TYPE=Release -DCMAKE_PREFIX_PATH=/tmp/deps/usr -DRISKSTAR_CUDA=ON \
    -DCMAKE_CUDA_ARCHITECTURES=90a -DBUILD_TESTING=OFF -DRISKSTAR_BENCH=OFF > "$OUT/build.log" 2>&1 &&
    cmake --build /tmp/e2e-build -j "$THREADS" --target riskstar >> "$OUT/build.log" 2>&1 ||
    { log "build failed"; tail -30 "$OUT/build.log"; exit 1; }
  riskstar=/tmp/e2e-build/tools/riskstar
fi
log "riskstar: $riskstar"

declare -A EPS=([wind]=0.8 [random]=0.9)
for family in $families; do
  maps=tests/data/seed-maps/$family.npy
  upper=${family^^}
  weights_var=${upper}_WEIGHTS
  default_weights=weights/random-128.safetensors
  [ "$family" = wind ] && default_weights=weights/wind-256.safetensors
  weights=${!weights_var:-$default_weights}
  eps=${EPS[$family]}
  prune=()
  learned_row=learned
  if [ "${PRUNE_LEARNED:-auto}" = 1 ] || { [ "${PRUNE_LEARNED:-auto}" = auto ] && grep -qa '\\"loss_cells\\": \\"reachable\\"' "$weights" 2>/dev/null; }; then
    prune=(--prune); learned_row=learned+prune
  fi
  log "$family: weights $weights, learned rows as $learned_row"
  [ -f "$weights" ] || { log "$weights missing: skipped $family"; continue; }
  # Every qualifying case of the clean test split, as a queries CSV (dataset writes the cases).
  "$riskstar" dataset --maps "$maps" --split test --target oracle --threads "$THREADS" --quiet --out "/tmp/$family-test" \
    > "$OUT/$family-dataset.log" 2>&1 || { log "dataset failed"; tail "$OUT/$family-dataset.log"; continue; }
  python3 - "$family" "$eps" <<'PY'
import json, sys
import numpy as np
family, eps = sys.argv[1], sys.argv[2]
cases = np.load(f"/tmp/{family}-test/cases.npy")
maps = np.load(f"/tmp/{family}-test/maps.npy")
meta = json.load(open(f"/tmp/{family}-test/meta.json"))
# dataset's map index refers to its own maps.npy (the test maps only): map back to the seed stack.
full = np.load(f"tests/data/seed-maps/{family}.npy")
lookup = {full[i].astype(np.float32).tobytes(): i for i in range(len(full))}
cols = maps.shape[2]
with open(f"/tmp/{family}-queries.csv", "w") as out:
    out.write("map,sx,sy,gx,gy,min_safety\n")
    for m, s, g in cases:
        out.write(f"{lookup[maps[m].tobytes()]},{s // cols},{s % cols},{g // cols},{g % cols},{eps}\n")
print(f"{family}: {len(cases)} test cases over {len(maps)} maps")
PY
  log "$family: $(($(wc -l < /tmp/$family-queries.csv) - 1)) qualifying test cases"

  # Throughput: all cases, inference batched on the GPU, overlapped with search on every core.
  # float32 (the CPU's numbers, query for query), then bf16 (the fast path) with and without --prove.
  # Batch 1024 and 4096 gave the same throughput (docs/end-to-end.md), so only 4096 runs.
  "$riskstar" solve --maps "$maps" --queries "/tmp/$family-queries.csv" --heuristic learned --weights "$weights" "${prune[@]}" \
    --device cuda --threads "$THREADS" --batch 4096 --out "/tmp/$family-solve.csv" 2> "$OUT/$family-solve-4096.log"
  log "$family solve learned float32 batch 4096: $(tail -1 "$OUT/$family-solve-4096.log")"
  for prove in "" --prove; do
    "$riskstar" solve --maps "$maps" --queries "/tmp/$family-queries.csv" --heuristic learned --precision bf16 \
      --weights "$weights" "${prune[@]}" --device cuda --threads "$THREADS" --batch 4096 $prove \
      --out "/tmp/$family-solve-bf16$prove.csv" 2> "$OUT/$family-solve-bf16$prove.log"
    log "$family solve learned bf16 batch 4096 $prove: $(tail -2 "$OUT/$family-solve-bf16$prove.log" | tr '\n' ' ')"
  done
  "$riskstar" solve --maps "$maps" --queries "/tmp/$family-queries.csv" --heuristic bfs --prune \
    --threads "$THREADS" --out "/tmp/$family-solve-bfs.csv" 2> "$OUT/$family-solve-bfs.log"
  log "$family solve bfs+prune: $(tail -1 "$OUT/$family-solve-bfs.log")"

  # Single-query latency, inference included, on 10 cases spread over the test split, per precision.
  for precision in float32 bf16; do
  python3 - "$family" "$riskstar" "$weights" "$eps" "$OUT" "$precision" "${prune[@]}" <<'PY'
import json, subprocess, sys, statistics
family, riskstar, weights, eps, out, precision = sys.argv[1:7]
extra = ["--precision", precision] + sys.argv[7:]
rows = open(f"/tmp/{family}-queries.csv").read().splitlines()[1:]
picked = rows[:: max(1, len(rows) // 10)][:10]
lat, inf, optimal = [], [], 0
for row in picked:
    m, sx, sy, gx, gy, _ = row.split(",")
    r = json.loads(subprocess.check_output([riskstar, "plan", "--map", f"tests/data/seed-maps/{family}.npy", "--index", m,
        "--start", f"{sx},{sy}", "--goal", f"{gx},{gy}", "--min-safety", eps, "--heuristic", "learned",
        "--weights", weights, "--device", "cuda", "--repeat", "200", "--json"] + extra, stderr=subprocess.DEVNULL))
    lat.append(r["latency_us"]); inf.append(r["heuristic_us"]); optimal += r["optimal"]
line = (f"{family} plan latency, {precision} (end to end, median over 200 repeats, then median over {len(lat)} queries): "
        f"{statistics.median(lat):.1f} us (p90 {sorted(lat)[int(0.9 * len(lat))]:.1f}); "
        f"heuristic incl. inference {statistics.median(inf):.1f} us; optimal {optimal}/{len(lat)}")
print(line)
open(f"{out}/summary.txt", "a").write(line + "\n")
PY
  done

  # The tables: every qualifying test case, one thread per case stream so per-path times are clean.
  "$riskstar" eval --maps "$maps" --split test --min-safety "$eps" --heuristics manhattan,bfs+prune,oracle,oracle+prune,$learned_row \
    --weights "$weights" --device cuda --batch 1024 --threads "$THREADS" --quiet --json "$OUT/$family-eval.json" \
    > "$OUT/$family-eval.md" 2> "$OUT/$family-eval.log"
  "$riskstar" eval --maps "$maps" --split test --min-safety "$eps" --heuristics manhattan --paper-mode \
    --threads "$THREADS" --quiet --json "$OUT/$family-eval-paper.json" > "$OUT/$family-eval-paper.md" 2>> "$OUT/$family-eval.log"
  paper_weights=weights/random-128-paperlabels.safetensors
  [ "$family" = wind ] && paper_weights=weights/wind-compact-paperlabels.safetensors
  paper_row=learned
  grep -qa '\\"loss_cells\\": \\"reachable\\"' "$paper_weights" 2>/dev/null && paper_row=learned+prune
  if [ -f "$paper_weights" ]; then
    "$riskstar" eval --maps "$maps" --split test --min-safety "$eps" --heuristics $paper_row --weights "$paper_weights" \
      --device cuda --batch 1024 --threads "$THREADS" --quiet --json "$OUT/$family-eval-paperlabels.json" \
      > "$OUT/$family-eval-paperlabels.md" 2>> "$OUT/$family-eval.log"
  fi
  log "$family eval:"; cat "$OUT/$family-eval.md" "$OUT/$family-eval-paper.md" "$OUT/$family-eval-paperlabels.md" 2>/dev/null | tee -a "$OUT/summary.txt"
done
