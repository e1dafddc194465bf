#!/usr/bin/env bash
# One model on a GPU machine, in one command: `riskstar dataset` for its training and validation
# sets, train.py, the export and its model card. gpu_train.sh trains the three first shipped models
# together; this script trains any single one (the compact-256 wind model, 32 x 32 maps, ...).
#
# Usage: NAME=wind-256 MAPS=tests/data/seed-maps/wind.npy tools/train/train_one.sh [path/to/riskstar]
# Knobs (environment):
#   NAME (required): weights/$NAME.safetensors and weights/$NAME.md are written
#   MAPS (required): the .npy stack; TRAIN_SPLIT (train) and VAL_SPLIT (val) per its -split.txt,
#     or TRAIN_MAPS / VAL_MAPS: other stacks whose every map is used (VAL_MAPS keeps VAL_SPLIT)
#   EPS (from the file name: random 0.9, wind 0.8), TARGET (oracle or paper), CONFIG (compact-256),
#   TRAIN_SECONDS (300), TRAIN_CASES (3000000), VAL_CASES (20000), BATCH (1024), LR (1e-3),
#   EXTRA_TRAIN_ARGS (e.g. --reachable-only), WORK (/tmp/riskstar-gpu), WEIGHTS (weights),
#   PYTHON (python3), THREADS (all cores), NOTE (one more line for the card's Run section),
#   SHARED_GPU=1 (the card says the card was shared with another training run, not "trained alone")
set -euo pipefail
cd "$(dirname "$0")/../.."
RISKSTAR=${1:-${RISKSTAR_BINARY:-build/tools/riskstar}}
: "${NAME:?set NAME, the name of the weights file}" "${MAPS:?set MAPS, the .npy stack of risk maps}"
TRAIN_MAPS=${TRAIN_MAPS:-}
VAL_MAPS=${VAL_MAPS:-$MAPS}
TRAIN_SPLIT=${TRAIN_SPLIT:-train}
VAL_SPLIT=${VAL_SPLIT:-val}
TARGET=${TARGET:-oracle}
CONFIG=${CONFIG:-compact-256}
TRAIN_SECONDS=${TRAIN_SECONDS:-300}
TRAIN_CASES=${TRAIN_CASES:-3000000}
VAL_CASES=${VAL_CASES:-20000}
BATCH=${BATCH:-1024}
LR=${LR:-1e-3}
EXTRA_TRAIN_ARGS=${EXTRA_TRAIN_ARGS:-}
WORK=${WORK:-/tmp/riskstar-gpu}
WEIGHTS=${WEIGHTS:-weights}
PYTHON=${PYTHON:-python3}
THREADS=${THREADS:-$(nproc)}
# eps: EPS, else riskstar dataset's own rule from the file name (random 0.9, wind 0.8).
eps_args=()
[ -n "${EPS:-}" ] && eps_args=(--min-safety "$EPS")

if ! "$RISKSTAR" dataset --help >/dev/null 2>&1; then
  echo "train_one.sh: $RISKSTAR is not a riskstar with a 'dataset' subcommand; build it from this tree" >&2
  exit 2
fi
mkdir -p "$WORK/data" "$WORK/runs" "$WEIGHTS"
"$PYTHON" -c 'import torch; print(f"torch {torch.__version__}, " + (torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"))'

started=$(date +%s)
train_set=$WORK/data/$NAME-train
val_set=$WORK/data/$NAME-val
if [ -n "$TRAIN_MAPS" ]; then train_args=(--maps "$TRAIN_MAPS"); else train_args=(--maps "$MAPS" --split "$TRAIN_SPLIT"); fi
t0=$(date +%s%N)
"$RISKSTAR" dataset "${train_args[@]}" --target "$TARGET" --cases "$TRAIN_CASES" --seed 1 \
  "${eps_args[@]}" --threads "$THREADS" --quiet --out "$train_set"
data_ms=$(( ($(date +%s%N) - t0) / 1000000 ))
"$RISKSTAR" dataset --maps "$VAL_MAPS" --split "$VAL_SPLIT" --target "$TARGET" --cases "$VAL_CASES" --seed 1 \
  "${eps_args[@]}" --threads "$THREADS" --quiet --out "$val_set"
echo "datasets ready after $(( $(date +%s) - started )) s (training set: $(( data_ms / 1000 )).$(( data_ms % 1000 / 100 )) s)"

run=$WORK/runs/$NAME
# shellcheck disable=SC2086
"$PYTHON" tools/train/train.py --data "$train_set" --val-data "$val_set" --out "$run" --config "$CONFIG" \
  --time-budget "$TRAIN_SECONDS" --batch-size "$BATCH" --lr "$LR" --eval-every 2000 --val-cases "$VAL_CASES" \
  --log-every 200 --checkpoint-every 4000 --quiet --export "$WEIGHTS/$NAME.safetensors" $EXTRA_TRAIN_ARGS \
  2>&1 | tee "$run.log"

gpu_name=$("$PYTHON" -c 'import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu")')
notes=(--note "dataset generation: $(( data_ms / 1000 )).$(( data_ms % 1000 / 100 )) s for the training set on $THREADS threads"
       --note "trained alone on one $gpu_name")
[ "${SHARED_GPU:-0}" = 1 ] && notes[3]="trained on one $gpu_name, beside another training run on the same card"
[ -n "${NOTE:-}" ] && notes+=(--note "$NOTE")
"$PYTHON" tools/train/model_card.py --name "$NAME" --run "$run" --weights "$WEIGHTS/$NAME.safetensors" \
  --out "$WEIGHTS/$NAME.md" --eval "$NAME-val=$val_set" --eval-cases "$VAL_CASES" "${notes[@]}" \
  --command "NAME=$NAME MAPS=$MAPS TRAIN_MAPS=$TRAIN_MAPS TARGET=$TARGET CONFIG=$CONFIG TRAIN_SECONDS=$TRAIN_SECONDS TRAIN_CASES=$TRAIN_CASES BATCH=$BATCH LR=$LR EXTRA_TRAIN_ARGS='$EXTRA_TRAIN_ARGS' tools/train/train_one.sh"
echo "train_one.sh: $NAME done in $(( $(date +%s) - started )) s"
