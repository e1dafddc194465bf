#!/usr/bin/env bash
# A change that should leave the default kernels as they were (a removal, a refactor) on a GPU
# machine in one call: every CUDA test of this tree first; where the pack has riskstar, `plan`'s
# single-query latency (median of 300 repeats, map to path) on the six wind queries of
# docs/end-to-end.md with wind-128 (its one-node graph, then its resident kernel) and wind-256;
# then the default single-query rows (compact-128's one-node graph, compact-256's and the paper's
# per-op graphs) of this build and of the build before it (BASE) in two alternating rounds, while
# time is left. Logs under $OUT/logs (logs.tar.gz). Make .deps and build-attn/pack here with
# `BASE=<the commit before> tools/gpu/pack.sh` (carry.tar.xz: riskstar_tests, bench_inference_cuda
# and riskstar of this tree; base.tar.xz: the same of BASE), carry both, and run:
#   END=560 tools/gpu/defaults_ab_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-defaults-ab-out}
BENCH_TIMEOUT=${BENCH_TIMEOUT:-100}
source "$(dirname "$0")/common.sh"
unpack_base
pack_logs_on_exit

tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*' "$(left 150)"
if [ -x "$B/riskstar" ]; then
  echo "== plan latency, us (median of 300 repeats each; six wind queries)"
  QUERIES='3:1,2:14,13 10:0,5:15,9 20:2,14:13,1 30:15,0:1,15 40:4,4:12,12 50:0,0:15,15'
  for setting in wind-128: wind-128:RISKSTAR_CUDA_RESIDENT=1 wind-256:; do
    model=${setting%%:*} env_setting=${setting#*:}
    line="$model${env_setting:+ ($env_setting)}:"
    for query in $QUERIES; do
      IFS=: read -r index start goal <<< "$query"
      json="$L/plan-$model-$index${env_setting:+-resident}.json"
      env $env_setting timeout 30 "$B/riskstar" plan --map tests/data/seed-maps/wind.npy \
        --index "$index" --start "$start" --goal "$goal" --min-safety 0.8 --heuristic learned \
        --weights "weights/$model.safetensors" --prune --device "${PLAN_DEVICE:-cuda}" \
        --precision bf16 --repeat "${PLAN_REPEAT:-300}" --json > "$json" 2> "$json.err"
      line+=" $(python3 -c "import json, sys; r = json.load(open(sys.argv[1])); print('%.1f%s' % (r['latency_us'], '' if r['optimal'] else ' (not optimal)'))" "$json" 2>/dev/null || echo failed)"
    done
    echo "$line"
  done
  elapsed plan
fi
ROWS='^latency_e2e/(compact-128/bf16/fused|compact-256/bf16|paper/bf16)/min'
for round in 1 2; do
  for build in base new; do
    [ "$(left 10)" -gt 70 ] || break 2
    dir=$B; [ $build = base ] && dir=$BASE
    B=$dir bench $build$round "$ROWS"
  done
done
elapsed done
