#!/usr/bin/env bash
# One GPU call for issue 6 (larger maps): train a compact transformer on 32 x 32 maps (T = 1,024
# tokens), choose its table rule on the validation split and measure it on a seeded sample of the
# test split beside manhattan, bfs+prune and oracle+prune, all inside one time budget.
#
# Usage, from the repository root on the device (RISKSTAR: a CUDA build of this tree):
#   RISKSTAR=build-e2e/tools/riskstar OUT=/tmp/out tools/gpu/train_32.sh              # wind maps
#   RISKSTAR=build-e2e/tools/riskstar FAMILY=random OUT=/tmp/out tools/gpu/train_32.sh
# Stages: checks and a CUDA-against-CPU forward check of a random 32 x 32 model (so a broken
# T = 1,024 CUDA path shows before training; the evals then run on the CPU with fewer cases), then
# tools/gpu/train_tune_e2e.sh with SKIP_E2E=1 (datasets, train.py, model card, table rule), then
# `riskstar eval` on EVAL_CASES seeded cases of the test split, then a summary table.
# Knobs (environment): FAMILY (wind: data/maps32/wind32.npy, eps 0.8; random: data/maps32/random32.npy,
#   generated when absent, eps 0.9), BUDGET (540 s for the whole script), TRAIN_SECONDS (300),
#   TRAIN_CASES (2000000), VAL_CASES (20000), TUNE_CASES (2000), EVAL_CASES (20000), CONFIG
#   (compact-128), BATCH (1024), LR (2e-3), EXTRA_TRAIN_ARGS (--reachable-only --checkpoint-every 500),
#   NAME ($FAMILY32-128), DEVICE (cuda; cpu for a dry run without a GPU), CPU_TUNE_CASES (300) and
#   CPU_EVAL_CASES (2000) when the evals fall back to the CPU, WORK (/tmp/riskstar-32), PYTHON
#   (python3), THREADS (all cores); OFFSETS, FLOORS, TUNE_PRECISION as train_tune_e2e.sh takes them.
# Writes to OUT (default /tmp/riskstar-32-out), at most 8 files: NAME.safetensors, NAME.md (model
# card with the tuning rows), pipeline.log, tune.jsonl, result.json (train.py's summary),
# test-eval.md, test-eval.json, summary.md. They are copied on every exit, a failed one included.
# Write nothing else under OUT on the device (no `> $OUT/log`): it returns at most 8 files, and a
# ninth leaves one of these behind (session 6 lost the weights file that way).
# Costs behind the defaults (docs/results.md 3c): datasets about 10 s (wind) / 25 s (random), train.py
# about 60 s besides TRAIN_SECONDS (start, targets to the GPU, torch.compile, validation), the card
# and the tuning about 45 s, the test eval about 10 s: about 440 s of the 540.
set -euo pipefail
cd "$(dirname "$0")/../.."
FAMILY=${FAMILY:-wind}
BUDGET=${BUDGET:-540}
TRAIN_SECONDS=${TRAIN_SECONDS:-300}
TRAIN_CASES=${TRAIN_CASES:-2000000}
VAL_CASES=${VAL_CASES:-20000}
TUNE_CASES=${TUNE_CASES:-2000}
EVAL_CASES=${EVAL_CASES:-20000}
CPU_TUNE_CASES=${CPU_TUNE_CASES:-300}
CPU_EVAL_CASES=${CPU_EVAL_CASES:-2000}
CONFIG=${CONFIG:-compact-128}
BATCH=${BATCH:-1024}
LR=${LR:-2e-3}
# A checkpoint every 500 steps: if the budget runs out inside training, the last one is exported.
EXTRA_TRAIN_ARGS=${EXTRA_TRAIN_ARGS:---reachable-only --checkpoint-every 500}
NAME=${NAME:-${FAMILY}32-${CONFIG#compact-}}
DEVICE=${DEVICE:-cuda}
WORK=${WORK:-/tmp/riskstar-32}
OUT=${OUT:-/tmp/riskstar-32-out}
PYTHON=${PYTHON:-python3}
THREADS=${THREADS:-$(nproc)}
: "${RISKSTAR:?set RISKSTAR to a CUDA build of riskstar (e.g. build-e2e/tools/riskstar)}"

started=$(date +%s)
deadline=$((started + BUDGET))
left() { echo $((deadline - $(date +%s))); }
results=$WORK/out   # train_tune_e2e.sh's OUT; the chosen files go to $OUT at the end
mkdir -p "$OUT" "$results"
# A run of the same NAME left its files here: train.py appends to log.jsonl, and a stale result.json
# would pass for this run's in the summary.
rm -rf "${results:?}"/* "$WORK/summary.log" "$WORK/runs/$NAME" "$WORK/runs/$NAME.log" "$WORK/data/$NAME-train" "$WORK/data/$NAME-val"
failed=""           # the stages that did not finish, for the summary and the exit status
log() { echo "== $(date -u +%H:%M:%S) +$(($(date +%s) - started)) s: $*" | tee -a "$WORK/summary.log"; }
fail() { log "FAILED: $*"; exit 2; }

# On every exit: the summary and at most 8 small files in $OUT (the device returns only those).
finish() {
  local status=$?
  set +e
  [ -n "$failed" ] && [ "$status" = 0 ] && status=1
  log "finished with status $status${failed:+ (not finished:$failed)} after $(($(date +%s) - started)) s of a $BUDGET s budget"
  "$PYTHON" - "$results" "$NAME" "$WORK/summary.log" "$WORK/runs/$NAME/result.json" > "$results/summary.md" 2>&1 <<'PY'
import json, os, struct, sys
results, name, stage_log, result_path = sys.argv[1:5]
print(f"# {name}: tools/gpu/train_32.sh\n")
if os.path.exists(result_path):
    r = json.load(open(result_path))
    v, c = r.get("val") or {}, r.get("model_config", {})
    print(f"- model: {r.get('parameters', 0):,} parameters, {c.get('rows')} x {c.get('cols')} grid, C {c.get('d_model')}, "
          f"L {c.get('n_layers')}, H {c.get('n_heads')}, F {c.get('d_ff')}; {r.get('device_name')}, torch {r.get('torch')}")
    print(f"- training: {r.get('steps')} steps in {r.get('train_seconds', 0):.0f} s, "
          f"{r.get('samples_per_second') or 0:,.0f} samples/s, {r.get('wall_seconds', 0):.0f} s wall for train.py")
    if v:
        precision = "bf16 autocast" if r.get("amp") else "float32"
        print(f"- validation at the end of training ({precision}, {v.get('val_cases')} cases): MAE reachable "
              f"{v.get('val_mae_reachable', float('nan')):.3f}, overestimated {100 * v.get('val_overestimated', 0):.2f}%, "
              f"exact {100 * v.get('val_exact', 0):.2f}%")
weights = os.path.join(results, f"{name}.safetensors")
if os.path.exists(weights):
    with open(weights, "rb") as f:  # the header alone (docs/model-format.md): no torch needed here
        header = json.loads(f.read(struct.unpack("<Q", f.read(8))[0]))
    config = json.loads(header["__metadata__"]["config"])
    print(f"- table rule in the weights: table_offset {config.get('table_offset', 0.0)}, "
          f"table_floor {config.get('table_floor', 'none')}; {os.path.getsize(weights) / 2 ** 20:.2f} MiB")
tune = os.path.join(results, "tune.jsonl")
if os.path.exists(tune):
    rows = [json.loads(line) for line in open(tune)]
    print("- tuning (validation split): " + "; ".join(
        f"{row.get('floor', 'none')}/{row['offset']}: {row['expanded']:.1f} exp, {100 * row['optimal']:.2f}%" for row in rows))
evaluation = os.path.join(results, "test-eval.json")
if os.path.exists(evaluation):
    rows = json.load(open(evaluation))
    print(f"\nTest split, {rows[0]['cases']} seeded cases (seed 1), eps {rows[0]['min_safety']}:\n")
    print("| heuristic | cases | mean expanded | time per path (us) | mean moves | optimal | no path |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(f"| {row['heuristic']} | {row['cases']} | {row['mean_expanded']:.1f} | {row['mean_time_us']:.1f} | "
              f"{row['mean_moves']:.2f} | {100 * row['optimal_rate']:.2f}% | {row['no_path']} |")
else:
    print("\nno test-split eval (see the stages below)")
print("\nStages:\n```")
print(open(stage_log).read().rstrip())
print("```")
PY
  cat "$results/summary.md"
  local copied=()
  for f in "$NAME.safetensors" "$NAME.md" pipeline.log tune.jsonl test-eval.md test-eval.json summary.md; do
    [ -f "$results/$f" ] || continue
    if [ "$(stat -c %s "$results/$f")" -ge $((16 << 20)) ]; then
      echo "train_32.sh: $f is 16 MiB or more and is not copied to $OUT (the device returns smaller files only)"
      continue
    fi
    cp "$results/$f" "$OUT/" && copied+=("$f")
  done
  [ -f "$WORK/runs/$NAME/result.json" ] && cp "$WORK/runs/$NAME/result.json" "$OUT/" && copied+=(result.json)
  echo "train_32.sh: copied to $OUT: ${copied[*]:-nothing}"
  exit "$status"
}
trap finish EXIT

# --- checks: what each later stage needs, before any time is spent
case $FAMILY in
  wind) MAPS=data/maps32/wind32.npy; eps=0.8 ;;
  random) MAPS=data/maps32/random32.npy; eps=0.9 ;;
  *) fail "FAMILY=$FAMILY: use wind or random" ;;
esac
[ -x "$RISKSTAR" ] || fail "RISKSTAR=$RISKSTAR is not an executable file; build riskstar with -DRISKSTAR_CUDA=ON (docs/end-to-end.md)"
"$RISKSTAR" --help > /dev/null 2>&1 ||
  fail "$RISKSTAR does not run here ($(ldd "$RISKSTAR" 2>&1 | grep -m2 'not found' | tr '\n' ' ')); build it on this machine or set LD_LIBRARY_PATH"
eval_help=$("$RISKSTAR" eval --help)
grep -q "learned+prune" <<< "$eval_help" || fail "$RISKSTAR eval has no learned+prune; rebuild riskstar from this tree"
# train_tune_e2e.sh passes every eval flag it uses to this binary: they must be there.
# shellcheck disable=SC2013  # one flag per word
for flag in $(grep -o -- '--learned-[a-z]*' tools/gpu/train_tune_e2e.sh | sort -u); do
  grep -q -- "$flag" <<< "$eval_help" || fail "tools/gpu/train_tune_e2e.sh uses eval $flag, which $RISKSTAR lacks; rebuild riskstar from this tree"
done
"$PYTHON" -c 'import numpy, torch' 2> /dev/null || fail "$PYTHON cannot import torch and numpy; set PYTHON to a Python that has them"
if [ "$DEVICE" = cuda ]; then
  "$PYTHON" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' ||
    fail "torch sees no CUDA device; run on the GPU machine, or DEVICE=cpu for a dry run"
fi
if [ "$FAMILY" = random ] && [ ! -f "$MAPS" ]; then
  # The split file data/maps32/random32-split.txt was written for exactly this command.
  "$RISKSTAR" generate random --count 1000 --size 32,32 --seed 32 --out "$MAPS" > /dev/null
  log "generated $MAPS"
fi
[ -f "$MAPS" ] || fail "$MAPS is missing (data/maps32/README.md says how it is made)"
[ -f "${MAPS%.npy}-split.txt" ] || fail "${MAPS%.npy}-split.txt is missing: check out data/maps32/ whole"
split_lines=$(wc -l < "${MAPS%.npy}-split.txt")
"$PYTHON" - "$MAPS" "$split_lines" <<'PY' || fail "$MAPS does not match its split file; regenerate it (data/maps32/README.md)"
import sys
import numpy as np
maps = np.load(sys.argv[1], mmap_mode="r")
if maps.ndim != 3 or maps.shape[1:] != (32, 32) or maps.shape[0] != int(sys.argv[2]):
    sys.exit(f"{sys.argv[1]}: shape {maps.shape}, expected ({sys.argv[2]}, 32, 32)")
PY
torch_line=$("$PYTHON" -c 'import torch
print("torch", torch.__version__, torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU")')
log "riskstar $RISKSTAR; maps $MAPS (eps $eps); $torch_line; $THREADS threads"
[ $((TRAIN_SECONDS + 120)) -lt "$BUDGET" ] || fail "TRAIN_SECONDS=$TRAIN_SECONDS leaves under 120 s of BUDGET=$BUDGET for data, tuning and eval; lower it"

# --- the forward pass at T = 1,024 on the eval device against PyTorch, on a random model of CONFIG
eval_device=$DEVICE
check=$WORK/forward-check
mkdir -p "$check"
"$PYTHON" - "$MAPS" "$CONFIG" "$check" <<'PY' || fail "could not write the random model for the forward check"
import sys
import numpy as np
import torch
sys.path.insert(0, "tools/train")
from riskstar_train.export import export_model
from riskstar_train.model import RiskTransformer, make_config
maps_path, config, out = sys.argv[1:4]
maps = np.array(np.load(maps_path, mmap_mode="r")[:4], dtype=np.float32)  # a writable copy for torch
torch.manual_seed(0)
model = RiskTransformer(make_config(config, rows=maps.shape[1], cols=maps.shape[2], output_scale=5.0, output_offset=20.0))
with torch.no_grad():  # away from the near-constant initial outputs, so the comparison means something
    for p in model.parameters():
        p.add_(0.05 * torch.randn_like(p))
export_model(model, f"{out}/random.safetensors")
rng = np.random.default_rng(0)
cases = []
for i in range(32):
    free = np.flatnonzero(maps[i % 4].reshape(-1) < 1.0)
    cases.append((i % 4, rng.choice(free), rng.choice(free)))
cases = np.array(cases, dtype=np.int32)
np.save(f"{out}/maps.npy", maps)
np.save(f"{out}/cases.npy", cases)
risk = torch.from_numpy(maps.reshape(len(maps), -1))[torch.from_numpy(cases[:, 0]).long()]
with torch.no_grad():
    np.save(f"{out}/torch.npy", model.forward_pooled(risk, torch.from_numpy(cases[:, 1]).long(),
                                                     torch.from_numpy(cases[:, 2]).long()).numpy())
PY
compare() {
  "$PYTHON" -c 'import sys, numpy as np
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
e = float(np.abs(a - b).max() / np.abs(b).max())
print(f"{e:.2e}"); sys.exit(0 if e <= 1e-3 else 1)' "$1" "$2"
}
t0=$(date +%s%N)
if timeout 120 "$RISKSTAR" infer --weights "$check/random.safetensors" --maps "$check/maps.npy" --cases "$check/cases.npy" \
     --device "$DEVICE" --out "$check/device.npy" > "$check/infer.log" 2>&1 &&
   error=$(compare "$check/device.npy" "$check/torch.npy"); then
  log "forward check ($CONFIG, 32 x 32, 32 queries on $DEVICE, $(( ($(date +%s%N) - t0) / 1000000 )) ms with start-up): max error / max |output| $error against PyTorch"
else
  why="${error:-no output}: $(tail -2 "$check/infer.log" | tr '\n' ' ')"
  [ "$DEVICE" = cpu ] && fail "riskstar's CPU forward pass at T = 1,024 disagrees with PyTorch ($why); $check has the inputs"
  # A CUDA bug at this size should not cost the training run: the evals move to the CPU (Eigen).
  log "WARNING: the $DEVICE forward pass at T = 1,024 failed or disagrees with PyTorch ($why); tuning and the test eval run on the CPU with $CPU_TUNE_CASES and $CPU_EVAL_CASES cases"
  failed+=" forward-check"
  eval_device=cpu
  TUNE_CASES=$CPU_TUNE_CASES
  EVAL_CASES=$CPU_EVAL_CASES
  export TUNE_BATCH=64  # one Eigen thread per eval worker: small batches spread the cases over them
fi

# --- datasets, training, model card and the table rule (tools/gpu/train_tune_e2e.sh, SKIP_E2E=1)
eval_reserve=35   # the test eval below: about 10 s measured on the CPU side, plus margin
stage_seconds=$(( $(left) - eval_reserve ))
[ "$stage_seconds" -gt $((TRAIN_SECONDS + 60)) ] || fail "only $stage_seconds s left for $TRAIN_SECONDS s of training and its data; raise BUDGET or lower TRAIN_SECONDS"
log "train_tune_e2e.sh: $CONFIG, $TRAIN_CASES training cases, $TRAIN_SECONDS s of training, tuning on $TUNE_CASES validation cases ($eval_device); stopped after $stage_seconds s"
rc=0
# RISKSTAR_BINARY would make train.py run its own eval without the arguments it needs: unset.
timeout -k 20 "$stage_seconds" env -u RISKSTAR_BINARY OUT="$results" SKIP_E2E=1 RISKSTAR="$RISKSTAR" NAME="$NAME" \
  MAPS="$MAPS" CONFIG="$CONFIG" TRAIN_SECONDS="$TRAIN_SECONDS" TRAIN_CASES="$TRAIN_CASES" VAL_CASES="$VAL_CASES" \
  TUNE_CASES="$TUNE_CASES" BATCH="$BATCH" LR="$LR" EXTRA_TRAIN_ARGS="$EXTRA_TRAIN_ARGS" DEVICE="$eval_device" \
  WORK="$WORK" PYTHON="$PYTHON" THREADS="$THREADS" \
  NOTE="tools/gpu/train_32.sh FAMILY=$FAMILY, a $BUDGET s budget for data, training, tuning and the test eval" \
  tools/gpu/train_tune_e2e.sh > "$results/pipeline.log" 2>&1 || rc=$?
grep -v "^dataset: [0-9]* / " "$results/pipeline.log" | tail -40 || true
weights=$results/$NAME.safetensors
checkpoint=$WORK/runs/$NAME/checkpoint.pt
if [ "$rc" = 0 ]; then
  log "trained and tuned: $(tail -1 "$results/tune.log" 2>/dev/null)"
else
  if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then
    log "train_tune_e2e.sh stopped by the budget (status $rc)"
  else
    log "train_tune_e2e.sh failed with status $rc (pipeline.log has its output)"
  fi
  failed+=" train-tune"
  # train.py exports only at its end: when it was stopped inside training, export its last checkpoint.
  if [ ! -f "$weights" ] && [ -f "$checkpoint" ]; then
    "$PYTHON" tools/train/export.py --checkpoint "$checkpoint" --out "$weights" >> "$results/pipeline.log" 2>&1 &&
      log "exported the last checkpoint (step $(PYTHONPATH=tools/train "$PYTHON" -c 'import sys
from riskstar_train.export import load_checkpoint
print(load_checkpoint(sys.argv[1])["step"])' "$checkpoint")) with table_offset 0"
  fi
  [ -f "$weights" ] || exit 1
  log "evaluating $weights as it is (its table rule may be the default one)"
fi

# --- the test split: a seeded sample (the whole split holds millions of cases)
learned_row=learned
grep -qa '\\"loss_cells\\": \\"reachable\\"' "$weights" && learned_row=learned+prune
eval_seconds=$(( $(left) - 5 ))
[ "$eval_seconds" -gt 5 ] || { failed+=" test-eval"; log "no time left for the test eval"; exit 1; }
if [ "$eval_seconds" -lt 30 ]; then
  EVAL_CASES=$((EVAL_CASES / 5))
  log "only $eval_seconds s left: the test eval takes $EVAL_CASES cases"
fi
log "test eval: $EVAL_CASES seeded cases of the test split, manhattan, bfs+prune, oracle+prune, $learned_row ($eval_device)"
timeout -k 5 "$eval_seconds" "$RISKSTAR" eval --maps "$MAPS" --split test --min-safety "$eps" --cases "$EVAL_CASES" --seed 1 \
  --heuristics "manhattan,bfs+prune,oracle+prune,$learned_row" --weights "$weights" --device "$eval_device" \
  --batch "${TUNE_BATCH:-1024}" --threads "$THREADS" --quiet --json "$results/test-eval.json" \
  > "$results/test-eval.md" 2> "$results/test-eval.log" ||
  { failed+=" test-eval"; log "test eval failed or ran out of time: $(tail -2 "$results/test-eval.log" | tr '\n' ' ')"; exit 1; }
cat "$results/test-eval.log" >> "$results/test-eval.md"
log "test eval done"
