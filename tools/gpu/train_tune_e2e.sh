#!/usr/bin/env bash
# One GPU call for one map family: train a model (tools/train/train_one.sh), choose its
# table_offset on the validation split, then run tools/gpu/end_to_end.sh with it.
#
# Usage, from the repository root on the device:
#   RISKSTAR=build-e2e/tools/riskstar NAME=wind-256 MAPS=tests/data/seed-maps/wind.npy \
#     EXTRA_TRAIN_ARGS=--reachable-only tools/gpu/train_tune_e2e.sh
# RISKSTAR must be a CUDA build. Other knobs: those of train_one.sh, OFFSETS (0 0.1 0.2 0.3 0.4 0.5),
# TUNE_CASES (2000), SKIP_E2E=1. The tuning rows are appended to the model card. Writes under OUT (default /tmp/riskstar-e2e): the weights, the card,
# tune.md and the end-to-end logs.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/riskstar-e2e}
: "${RISKSTAR:?set RISKSTAR to a CUDA build of riskstar}" "${NAME:?set NAME}" "${MAPS:?set MAPS}"
OFFSETS=${OFFSETS:-0 0.1 0.2 0.3 0.4 0.5}
TUNE_CASES=${TUNE_CASES:-2000}
PYTHON=${PYTHON:-python3}
mkdir -p "$OUT"
case "$(basename "$MAPS")" in random*) family=random; eps=0.9 ;; wind*) family=wind; eps=0.8 ;; *) family=other; eps=${EPS:?set EPS} ;; esac

WEIGHTS="$OUT" tools/train/train_one.sh "$RISKSTAR" 2>&1 | grep -v "^step .* loss" | tee "$OUT/train.log"
weights=$OUT/$NAME.safetensors
prune_row=learned
grep -qa '\\"loss_cells\\": \\"reachable\\"' "$weights" && prune_row=learned+prune

# The offset: the fewest expansions among the offsets whose paths are at least 99.5% optimal on the
# validation split (else the most optimal one).
for offset in $OFFSETS; do
  "$RISKSTAR" eval --maps "$MAPS" --split "${VAL_SPLIT:-val}" --min-safety "$eps" --cases "$TUNE_CASES" --seed 2 \
    --heuristics "$prune_row" --weights "$weights" --device "${DEVICE:-cuda}" --batch 1024 --threads "$(nproc)" \
    --learned-offset "$offset" --quiet --json "$OUT/tune-$offset.json" > "$OUT/tune-$offset.md"
done
best=$("$PYTHON" - "$OUT" "$NAME" "$prune_row" "$TUNE_CASES" $OFFSETS <<'PY'
import json, sys
out, name, row_name, cases, offsets = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5:]
rows = []
for offset in offsets:
    r = json.load(open(f"{out}/tune-{offset}.json"))[0]
    rows.append({"offset": float(offset), "expanded": r["mean_expanded"], "optimal": r["optimal_rate"]})
with open(f"{out}/tune.jsonl", "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
good = [r for r in rows if r["optimal"] >= 0.995]
best = min(good, key=lambda r: r["expanded"]) if good else max(rows, key=lambda r: (r["optimal"], -r["expanded"]))
for r in rows:
    print(f"offset {r['offset']}: {r['expanded']:.1f} expanded, {100 * r['optimal']:.2f}% optimal", file=sys.stderr)
print(best["offset"])
# The rows, for the model card.
with open(f"{out}/{name}.md", "a") as card:
    card.write(f"\n## table_offset (chosen on the validation split)\n"
               f"`riskstar eval` {row_name} on {cases} seeded cases "
               f"(seed 2) of the validation split; the offset kept is the one with the fewest expansions among "
               f"those with at least 99.5% optimal paths: **{best['offset']}**.\n\n"
               "| table_offset | mean expanded | optimal |\n| ---: | ---: | ---: |\n")
    for r in rows:
        card.write(f"| {r['offset']} | {r['expanded']:.2f} | {100 * r['optimal']:.2f}% |\n")
PY
)
echo "table_offset chosen on the validation split: $best" | tee -a "$OUT/tune.log"
"$PYTHON" tools/train/export.py --weights "$weights" --table-offset "$best"
rm -f "$OUT"/tune-*.json

[ "${SKIP_E2E:-0}" = 1 ] && exit 0
upper=${family^^}
env "${upper}_WEIGHTS=$weights" OUT="$OUT" RISKSTAR="$RISKSTAR" tools/gpu/end_to_end.sh "$family"
