#!/usr/bin/env bash
# One command on a GPU machine: `riskstar dataset` for the wind and random train/val splits, three
# compact models (wind oracle, random oracle, wind paper labels) trained and exported to weights/
# with model cards, and a summary table. Usage: tools/train/gpu_train.sh [path/to/riskstar]
#
# The random model differs (weights/random-compact.md says why): RANDOM_CONFIG (compact-256), RANDOM_LR
# (1e-3), trained on RANDOM_MAPS_COUNT (10000) fresh maps of `riskstar generate random` (0: the seed's
# train split), RANDOM_CASES (2000000) cases.
# Knobs (environment): CONFIG (compact-128), TRAIN_SECONDS per model (300), TRAIN_CASES per training
# set (3000000), VAL_CASES (20000), EVAL_CASES for riskstar eval (1000), EVAL_TIMEOUT (300 s), BATCH (1024), LR (2e-3), CONCURRENT=1 to train the three models
# at once on the one GPU (small models leave it mostly idle), NPROC>1 for torchrun DDP, WORK (scratch,
# /tmp/riskstar-gpu), WEIGHTS (weights), PYTHON (python3), THREADS (all cores), EXTRA_TRAIN_ARGS.
set -euo pipefail
cd "$(dirname "$0")/../.."
RISKSTAR=${1:-${RISKSTAR_BINARY:-build/tools/riskstar}}
CONFIG=${CONFIG:-compact-128}
TRAIN_SECONDS=${TRAIN_SECONDS:-300}
TRAIN_CASES=${TRAIN_CASES:-3000000}
VAL_CASES=${VAL_CASES:-20000}
BATCH=${BATCH:-1024}
LR=${LR:-2e-3}
CONCURRENT=${CONCURRENT:-0}
NPROC=${NPROC:-1}
WORK=${WORK:-/tmp/riskstar-gpu}
WEIGHTS=${WEIGHTS:-weights}
PYTHON=${PYTHON:-python3}
THREADS=${THREADS:-$(nproc)}
EXTRA_TRAIN_ARGS=${EXTRA_TRAIN_ARGS:-}
RANDOM_CONFIG=${RANDOM_CONFIG:-compact-256}
RANDOM_LR=${RANDOM_LR:-1e-3}
RANDOM_MAPS_COUNT=${RANDOM_MAPS_COUNT:-10000}
RANDOM_CASES=${RANDOM_CASES:-2000000}
MAPS=tests/data/seed-maps

if [ ! -x "$RISKSTAR" ]; then
  echo "gpu_train.sh: $RISKSTAR is not an executable; build riskstar (cmake --build build --target riskstar) and pass its path" >&2
  exit 2
fi
if ! "$RISKSTAR" dataset --help >/dev/null 2>&1; then
  echo "gpu_train.sh: $RISKSTAR has no 'dataset' subcommand; rebuild it from this tree" >&2
  exit 2
fi
mkdir -p "$WORK/data" "$WORK/runs" "$WEIGHTS"
"$PYTHON" -c 'import torch; print(f"torch {torch.__version__}, cuda {torch.cuda.is_available()}, " + (torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"))'

declare -A DATA_SECONDS
make_dataset() {  # name maps split target cases min-safety (split "" keeps every map)
  local name=$1 maps=$2 split=$3 target=$4 cases=$5 eps=$6 dir=$WORK/data/$1 t0 split_args=()
  if [ -f "$dir/meta.json" ]; then echo "dataset $dir exists, kept"; DATA_SECONDS[$name]=0; return; fi
  [ -n "$split" ] && split_args=(--split "$split")
  t0=$(date +%s%N)
  "$RISKSTAR" dataset --maps "$maps" "${split_args[@]}" --target "$target" --cases "$cases" --seed 1 \
    --min-safety "$eps" --threads "$THREADS" --quiet --out "$dir"
  local ms=$(( ($(date +%s%N) - t0) / 1000000 ))
  DATA_SECONDS[$name]=$(( ms / 1000 )).$(( ms % 1000 / 100 ))
}

start_all=$(date +%s)
make_dataset wind-train "$MAPS/wind.npy" train oracle "$TRAIN_CASES" 0.8
make_dataset wind-val "$MAPS/wind.npy" val oracle "$VAL_CASES" 0.8
make_dataset wind-train-paper "$MAPS/wind.npy" train paper "$TRAIN_CASES" 0.8
make_dataset wind-val-paper "$MAPS/wind.npy" val paper "$VAL_CASES" 0.8
if [ "$RANDOM_MAPS_COUNT" -gt 0 ]; then
  # Fresh maps of the seed's generator: none is in the seed's val or test split (those are its own maps).
  [ -f "$WORK/random-fresh.npy" ] || "$RISKSTAR" generate random --count "$RANDOM_MAPS_COUNT" --seed 7 --out "$WORK/random-fresh.npy"
  make_dataset random-train "$WORK/random-fresh.npy" "" oracle "$RANDOM_CASES" 0.9
else
  make_dataset random-train "$MAPS/random.npy" train oracle "$RANDOM_CASES" 0.9
fi
make_dataset random-val "$MAPS/random.npy" val oracle "$VAL_CASES" 0.9
echo "datasets ready after $(( $(date +%s) - start_all )) s"

# `riskstar eval` on the validation maps, when the binary has the learned heuristic (train.py checks).
EVAL_CASES=${EVAL_CASES:-1000}
declare -A EPS=([wind]=0.8 [random]=0.9)
eval_args() { echo "--maps $MAPS/$1.npy --split val --min-safety ${EPS[$1]} --cases $EVAL_CASES --threads $THREADS --quiet"; }

train_one() {  # name train-set val-set maps-family config lr
  local name=$1 run=$WORK/runs/$1 launcher=("$PYTHON")
  if [ "$NPROC" -gt 1 ]; then launcher=(torchrun --standalone --nproc-per-node "$NPROC"); fi
  # shellcheck disable=SC2086
  "${launcher[@]}" tools/train/train.py --data "$WORK/data/$2" --val-data "$WORK/data/$3" --out "$run" \
    --config "$5" --time-budget "$TRAIN_SECONDS" --batch-size "$BATCH" --lr "$6" \
    --eval-every 1000 --val-cases "$VAL_CASES" --log-every 200 --checkpoint-every 2000 --quiet \
    --export "$WEIGHTS/$name.safetensors" --riskstar "$RISKSTAR" --riskstar-eval-args "$(eval_args "$4")" \
    --riskstar-eval-timeout "${EVAL_TIMEOUT:-300}" \
    $EXTRA_TRAIN_ARGS > "$run.log" 2>&1
}

NAMES=(wind-compact random-compact wind-compact-paperlabels)
declare -A TRAIN_SET=([wind-compact]=wind-train [random-compact]=random-train [wind-compact-paperlabels]=wind-train-paper)
declare -A VAL_SET=([wind-compact]=wind-val [random-compact]=random-val [wind-compact-paperlabels]=wind-val-paper)
declare -A FAMILY=([wind-compact]=wind [random-compact]=random [wind-compact-paperlabels]=wind)
declare -A MODEL_CONFIG=([wind-compact]=$CONFIG [random-compact]=$RANDOM_CONFIG [wind-compact-paperlabels]=$CONFIG)
declare -A MODEL_LR=([wind-compact]=$LR [random-compact]=$RANDOM_LR [wind-compact-paperlabels]=$LR)
status=0
if [ "$CONCURRENT" = 1 ]; then
  pids=()
  for name in "${NAMES[@]}"; do
    train_one "$name" "${TRAIN_SET[$name]}" "${VAL_SET[$name]}" "${FAMILY[$name]}" "${MODEL_CONFIG[$name]}" \
      "${MODEL_LR[$name]}" & pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
else
  for name in "${NAMES[@]}"; do
    train_one "$name" "${TRAIN_SET[$name]}" "${VAL_SET[$name]}" "${FAMILY[$name]}" "${MODEL_CONFIG[$name]}" \
      "${MODEL_LR[$name]}" || status=1
  done
fi
for name in "${NAMES[@]}"; do echo "== $name"; tail -n 4 "$WORK/runs/$name.log"; done
[ "$status" = 0 ] || { echo "gpu_train.sh: a training failed; its log is above and in $WORK/runs/" >&2; exit 1; }

gpu_name=$("$PYTHON" -c 'import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu")')
shared_note="trained alone on the GPU"
[ "$CONCURRENT" = 1 ] && shared_note="trained at the same time as the other two shipped models, sharing one $gpu_name"
: > "$WORK/summary.jsonl"
for name in "${NAMES[@]}"; do
  evals=(--eval "${VAL_SET[$name]}=$WORK/data/${VAL_SET[$name]}")
  [ "$name" = wind-compact-paperlabels ] && evals+=(--eval "wind-val=$WORK/data/wind-val")
  "$PYTHON" tools/train/model_card.py --name "$name" --run "$WORK/runs/$name" --weights "$WEIGHTS/$name.safetensors" \
    --out "$WEIGHTS/$name.md" "${evals[@]}" --eval-cases "$VAL_CASES" \
    --note "dataset generation: ${DATA_SECONDS[${TRAIN_SET[$name]}]} s for the training set on $THREADS threads" \
    --note "$shared_note" \
    --command "CONFIG=$CONFIG RANDOM_CONFIG=$RANDOM_CONFIG TRAIN_SECONDS=$TRAIN_SECONDS TRAIN_CASES=$TRAIN_CASES RANDOM_CASES=$RANDOM_CASES RANDOM_MAPS_COUNT=$RANDOM_MAPS_COUNT BATCH=$BATCH LR=$LR RANDOM_LR=$RANDOM_LR CONCURRENT=$CONCURRENT tools/train/gpu_train.sh" \
    >> "$WORK/summary.jsonl"
done
"$PYTHON" - "$WORK/summary.jsonl" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
keys = []
for r in rows:
    keys += [k for k in r if k not in keys]
print("| " + " | ".join(keys) + " |")
print("|" + " --- |" * len(keys))
for r in rows:
    print("| " + " | ".join(str(r.get(k, "")) for k in keys) + " |")
PY
echo "gpu_train.sh: done in $(( $(date +%s) - start_all )) s"
