#!/usr/bin/env bash
# The LayerNorm epilogues (bench/HISTORY.md "v36" and "v37": LN2 and the next LN1 in the row-block
# matmul's epilogue, the first LN1 in the cell input) on a GPU machine in one call: their op and
# engine tests first (a wrong result stops the call there), then the small
# chunks' rows with it (RISKSTAR_CUDA_NORM_EPILOGUE=1) and without (=0) in two alternating rounds,
# plan's single query with wind-256 both ways, and every CUDA test (with it on) while time is
# left. Logs under $OUT/logs (logs.tar.gz). Make .deps and build-attn/pack here with
# `tools/gpu/pack.sh` (riskstar_tests, bench_inference_cuda and riskstar), carry both, and run:
#   END=540 tools/gpu/norm_epilogue_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-norm-epilogue-out}
BENCH_TIMEOUT=${BENCH_TIMEOUT:-100}
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

tests new 'CudaOps.RowBlockNorm*:CudaOpTest/*.InputCellLayerNorm*:CudaTransformer.NormEpilogue*' 150
passed_or_stop new 5
ROWS='^(latency_e2e/(compact-256|compact-128)/bf16/min|device/(compact-256|compact-128)/bf16/(1|8)/)'
for round in 1 2; do
  bench on$round "$ROWS" RISKSTAR_CUDA_NORM_EPILOGUE=1
  bench off$round "$ROWS" RISKSTAR_CUDA_NORM_EPILOGUE=0
done
if [ -x "$B/riskstar" ]; then
  for setting in 1 0; do
    line="wind-256 plan, us (RISKSTAR_CUDA_NORM_EPILOGUE=$setting):"
    for query in 3:1,2:14,13 10:0,5:15,9 20:2,14:13,1 30:15,0:1,15 40:4,4:12,12 50:0,0:15,15; do
      IFS=: read -r index start goal <<< "$query"
      json="$L/plan-$setting-$index.json"
      env RISKSTAR_CUDA_NORM_EPILOGUE=$setting timeout 30 "$B/riskstar" plan \
        --map tests/data/seed-maps/wind.npy --index "$index" --start "$start" --goal "$goal" \
        --min-safety 0.8 --heuristic learned --weights weights/wind-256.safetensors --prune \
        --device cuda --precision bf16 \
        --repeat 300 --json > "$json" 2> "$json.err"
      line+=" $(python3 -c "import json, sys; r = json.load(open(sys.argv[1])); print('%.1f%s' % (r['latency_us'], '' if r['optimal'] else ' (not optimal)'))" "$json" 2>/dev/null || echo failed)"
    done
    echo "$line"
  done
  elapsed plan
fi
[ "$(left 10)" -gt 120 ] &&
  tests all 'CublasLt.*:Cuda*.*:FusedWeight*:FusedRows*' "$(left 10)" RISKSTAR_CUDA_NORM_EPILOGUE=1
elapsed done
