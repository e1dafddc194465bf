#!/usr/bin/env bash
# One GPU call for one map family: train a model (tools/train/train_one.sh), choose its
# table_floor and table_offset on the validation split, then run tools/gpu/end_to_end.sh with it.
#
# Usage, from the repository root on the device:
#   RISKSTAR=build-e2e/tools/riskstar NAME=wind-256 MAPS=tests/data/seed-maps/wind.npy \
#     EXTRA_TRAIN_ARGS=--reachable-only tools/gpu/train_tune_e2e.sh
# RISKSTAR must be a CUDA build. Other knobs: those of train_one.sh, OFFSETS (0 0.1 0.2 0.3 0.4 0.5),
# FLOORS (none bfs), TUNE_CASES (2000, or all), TUNE_PRECISION (float32 or bf16), SKIP_E2E=1,
# SKIP_TRAIN=1 (tune an existing $OUT/$NAME.safetensors). The tuning rows are appended to the model
# card. Writes under OUT (default /tmp/riskstar-e2e): the weights, the card, tune.log, tune.jsonl and
# the end-to-end logs.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-/tmp/riskstar-e2e}
: "${RISKSTAR:?set RISKSTAR to a CUDA build of riskstar}" "${NAME:?set NAME}" "${MAPS:?set MAPS}"
OFFSETS=${OFFSETS:-0 0.1 0.2 0.3 0.4 0.5}
FLOORS=${FLOORS:-none bfs}
TUNE_CASES=${TUNE_CASES:-2000}
TUNE_PRECISION=${TUNE_PRECISION:-float32}
PYTHON=${PYTHON:-python3}
mkdir -p "$OUT"
case "$(basename "$MAPS")" in random*) family=random; eps=0.9 ;; wind*) family=wind; eps=0.8 ;; *) family=other; eps=${EPS:?set EPS} ;; esac

if [ "${SKIP_TRAIN:-0}" != 1 ]; then
  WEIGHTS="$OUT" tools/train/train_one.sh "$RISKSTAR" 2>&1 | grep -v "^step .* loss" | tee "$OUT/train.log"
fi
weights=$OUT/$NAME.safetensors
prune_row=learned
grep -qa '\\"loss_cells\\": \\"reachable\\"' "$weights" && prune_row=learned+prune

# The table rule: the fewest expansions among the (floor, offset) pairs whose paths are at least
# 99.5% optimal on the validation split (else the most optimal one).
case_args=(--cases "$TUNE_CASES")
[ "$TUNE_CASES" = all ] && case_args=()
for floor in $FLOORS; do
  for offset in $OFFSETS; do
    "$RISKSTAR" eval --maps "$MAPS" --split "${VAL_SPLIT:-val}" --min-safety "$eps" "${case_args[@]}" --seed 2 \
      --heuristics "$prune_row" --weights "$weights" --device "${DEVICE:-cuda}" --precision "$TUNE_PRECISION" \
      --batch "${TUNE_BATCH:-1024}" --threads "$(nproc)" --learned-floor "$floor" --learned-offset "$offset" \
      --quiet --json "$OUT/tune-$floor-$offset.json" > "$OUT/tune-$floor-$offset.md"
  done
done
best=$("$PYTHON" - "$OUT" "$NAME" "$prune_row" "$TUNE_CASES" "$TUNE_PRECISION" "$FLOORS" $OFFSETS <<'PY'
import json, sys
out, name, row_name, cases, precision, floors, offsets = sys.argv[1:6] + [sys.argv[6].split(), sys.argv[7:]]
rows = []
for floor in floors:
    for offset in offsets:
        r = json.load(open(f"{out}/tune-{floor}-{offset}.json"))[0]
        rows.append({"floor": floor, "offset": float(offset), "cases": r["cases"],
                     "expanded": r["mean_expanded"], "optimal": r["optimal_rate"]})
with open(f"{out}/tune.jsonl", "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)
good = [r for r in rows if r["optimal"] >= 0.995]
best = min(good, key=lambda r: r["expanded"]) if good else max(rows, key=lambda r: (r["optimal"], -r["expanded"]))
for r in rows:
    print(f"floor {r['floor']}, offset {r['offset']}: {r['expanded']:.2f} expanded, "
          f"{100 * r['optimal']:.3f}% optimal", file=sys.stderr)
print(best["floor"], best["offset"])
# The rows, for the model card.
sample = "every qualifying case" if cases == "all" else f"{cases} seeded cases (seed 2)"
rule = ("the one with the fewest expansions among those with at least 99.5% optimal paths" if good else
        "the most often optimal one, since none reached 99.5% optimal paths")
with open(f"{out}/{name}.md", "a") as card:
    card.write(f"\n## table_floor and table_offset (chosen on the validation split)\n"
               f"`riskstar eval` {row_name} ({precision}) on {sample} of the validation split ({rows[0]['cases']} "
               f"cases); the rule kept is {rule}: **table_floor {best['floor']}, table_offset {best['offset']}**.\n\n"
               "| table_floor | table_offset | mean expanded | optimal |\n| --- | ---: | ---: | ---: |\n")
    for r in rows:
        card.write(f"| {r['floor']} | {r['offset']} | {r['expanded']:.3f} | {100 * r['optimal']:.3f}% |\n")
PY
)
read -r best_floor best_offset <<< "$best"
echo "table rule chosen on the validation split: table_floor $best_floor, table_offset $best_offset" | tee -a "$OUT/tune.log"
"$PYTHON" tools/train/export.py --weights "$weights" --table-offset "$best_offset" --table-floor "$best_floor"
rm -f "$OUT"/tune-*.json

[ "${SKIP_E2E:-0}" = 1 ] && exit 0
upper=${family^^}
env "${upper}_WEIGHTS=$weights" OUT="$OUT" RISKSTAR="$RISKSTAR" tools/gpu/end_to_end.sh "$family"
