#!/usr/bin/env bash
# One device call for the normed FFN (kernels/cuda/norm_ffn.cuh), by stage:
#   own    its own tests (the op's shapes and the whole model), OWN_REPEAT rounds, with a timeout
#          (a ring that never fills would hang);
#   sass   where cuobjdump and HAZARD (a SASS scanner for registers an in-flight HGMMA reads or
#          writes) are there, the kernel's SASS scanned;
#   rows   the large-batch rows of both compact models in ROUNDS alternating rounds, one process
#          a row set: the LayerNorm kernels, the normed matmuls, the normed FFN, and both; the
#          normed FFN's rows once for each of VARIANTS (environment settings, "-" for none);
#   ncu    the normed FFN's launches at compact-256 and 4096 queries, for each of VARIANTS, at
#          the card's own clocks: time, the tensor pipe's use, shared-memory traffic and where
#          the warps stall;
#   torch  on an H100 only, eager PyTorch on the bench's weights (TORCH_PRESETS, 512 and 4096);
#   tests  every CUDA test.
# Carry .deps and build-attn/pack (carry.tar.xz: the stripped riskstar_tests and
# bench_inference_cuda of this tree, as scratch/pack.sh makes it).
# Usage, from the repository root:
#   OUT=... [STAGES="own rows ncu torch tests"] [ROUNDS=2] [OWN_REPEAT=1] tools/gpu/norm_ffn_check.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
STAGES=${STAGES:-own rows ncu torch tests}
mkdir -p "$OUT"
source tools/gpu/common.sh
pack_logs_on_exit
for stage in $STAGES; do
  case $stage in
    own)
      elapsed "== the normed FFN's own tests, ${OWN_REPEAT:-1} rounds"
      for variant in ${VARIANTS:--}; do
        elapsed "-- variant $variant"
        env ${variant#-} timeout 200 "$B/riskstar_tests" --gtest_filter='*NormFfn*' \
          --gtest_repeat="${OWN_REPEAT:-1}" > "$L/own-tests-${variant//[^A-Za-z0-9]/_}.log" 2>&1
        echo "rc $?"
        grep -E "normed FFN|FAILED|Failure|Expected|Which is|skipped|NOTE" \
          "$L/own-tests-${variant//[^A-Za-z0-9]/_}.log" |
          sort | uniq -c | sort -rn | cut -c1-170 | head -40
      done ;;
    sass)
      if command -v cuobjdump > /dev/null && [ -n "${HAZARD:-}" ] && [ -f "$HAZARD" ]; then
        for width in 128 256; do
          cuobjdump -sass -arch sm_90a "$B/riskstar_tests" |
            awk -v w="norm_ffn_kernelILi${width}E" '/Function :/ {on = index($0, w) > 0} on' \
            > "$L/sass-$width.txt"
          elapsed "== SASS, d_model $width: $(grep -c HGMMA "$L/sass-$width.txt") HGMMA, \
$(grep -c 'WARPGROUP.DEPBAR' "$L/sass-$width.txt") waits"
          python3 "$HAZARD" "$L/sass-$width.txt" | tail -5
        done
      else
        echo "== sass: no cuobjdump or no HAZARD script, skipped"
      fi ;;
    rows)
      for round in $(seq 1 "${ROUNDS:-2}"); do
        for path in layernorm_kernels norm_matmul; do
          elapsed "== rows, round $round, $path"
          timeout 150 "$B/bench_inference_cuda" \
            --benchmark_filter="^device/compact-(128|256)/bf16/$path/(512|4096)/" \
            --benchmark_out="$L/bench-$round-$path.json" --benchmark_out_format=json 2>&1 |
            grep -E "^device" | cut -c1-110
        done
        for variant in ${VARIANTS:--}; do
          elapsed "== rows, round $round, normed FFN, variant $variant"
          env ${variant#-} timeout 150 "$B/bench_inference_cuda" \
            --benchmark_filter="^device/compact-(128|256)/bf16/norm_ffn(_norm_matmul)?/(512|4096)/" \
            --benchmark_out="$L/bench-$round-norm_ffn-${variant//[^A-Za-z0-9]/_}.json" \
            --benchmark_out_format=json 2>&1 | grep -E "^device" | cut -c1-110
        done
      done ;;
    ncu)
      for variant in ${VARIANTS:--}; do
        name=${variant//[^A-Za-z0-9]/_}
        elapsed "== ncu, compact-256 4096, two normed FFN launches, variant $variant"
        env ${variant#-} timeout 150 ncu --clock-control none --kernel-name regex:norm_ffn_kernel \
          --launch-skip 8 --launch-count 2 --section SpeedOfLight \
          --metrics "gpu__time_duration.sum,sm__pipe_tensor_op_gmma_cycles_active.avg.pct_of_peak_sustained_active,l1tex__data_pipe_lsu_wavefronts_mem_shared.sum,l1tex__data_bank_conflicts_pipe_lsu_mem_shared.sum,regex:smsp__average_warps_issue_stalled_.*_per_issue_active\.ratio" \
          --csv --page raw "$B/bench_inference_cuda" \
          --benchmark_filter='^device/compact-256/bf16/norm_ffn/4096/' --benchmark_min_time=0.1 \
          > "$L/ncu-$name.csv" 2> "$L/ncu-$name.err"
        echo "rc $?"
        python3 - "$L/ncu-$name.csv" <<'PY'
import csv, sys
rows = [r for r in csv.reader(open(sys.argv[1])) if r]
start = next(i for i, r in enumerate(rows) if "ID" in r or '"ID"' in r or r[0] == "ID")
head, units, data = rows[start], rows[start + 1], rows[start + 2:]
for name, unit, *values in zip(head, units, *data):
    if any(k in name for k in ("gpu__time_duration", "gmma", "shared", "stalled", "throughput")):
        try:
            vals = [float(v.replace(",", "")) for v in values]
        except ValueError:
            continue
        if "stalled" in name and max(vals) < 0.05:
            continue
        short = name.replace("smsp__average_warps_issue_stalled_", "stall ").replace("_per_issue_active.ratio", "")
        print(f"{short[:70]:70s} {unit[:8]:8s}", " ".join(f"{v:.3g}" for v in vals))
PY
      done ;;
    torch) eager_torch "${TORCH_PRESETS:-compact-256}" ;;
    tests)
      elapsed "== all CUDA tests"
      timeout 300 "$B/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' > "$L/tests.log" 2>&1
      echo "rc $?"
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure" "$L/tests.log" | head -30 ;;
  esac
done
elapsed "== done"
