#!/usr/bin/env bash
# One device call for the normed FFN (kernels/cuda/norm_ffn.cuh), by stage:
#   own    its own tests (the op's shapes and the whole model), OWN_REPEAT rounds, with a timeout
#          (a ring that never fills would hang);
#   sass   where cuobjdump and HAZARD (a SASS scanner for registers an in-flight HGMMA reads or
#          writes) are there, the kernel's SASS scanned;
#   rows   the large-batch rows of both compact models in ROUNDS alternating rounds, one process
#          a row set: the LayerNorm kernels, the normed matmuls, the normed FFN, and both;
#   ncu    the normed FFN's launches at compact-256 and 4096 queries;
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
      timeout 200 "$B/riskstar_tests" --gtest_filter='*NormFfn*' \
        --gtest_repeat="${OWN_REPEAT:-1}" > "$L/own-tests.log" 2>&1
      echo "rc $?"
      grep -E "normed FFN|FAILED|Failure|Expected|Which is|skipped|NOTE" "$L/own-tests.log" |
        sort | uniq -c | sort -rn | cut -c1-170 | head -40 ;;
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
        for path in layernorm_kernels norm_matmul norm_ffn norm_ffn_norm_matmul; do
          elapsed "== rows, round $round, $path"
          timeout 150 "$B/bench_inference_cuda" \
            --benchmark_filter="^device/compact-(128|256)/bf16/$path/(512|4096)/" \
            --benchmark_out="$L/bench-$round-$path.json" --benchmark_out_format=json 2>&1 |
            grep -E "^device" | cut -c1-150
        done
      done ;;
    ncu)
      elapsed "== ncu, compact-256 4096, four normed FFN launches"
      timeout 120 ncu --kernel-name regex:norm_ffn_kernel --launch-skip 8 --launch-count 4 \
        --section SpeedOfLight --section Occupancy --section WarpStateStats \
        --section MemoryWorkloadAnalysis \
        "$B/bench_inference_cuda" \
        --benchmark_filter='^device/compact-256/bf16/norm_ffn/4096/' --benchmark_min_time=0.1 \
        > "$L/ncu.txt" 2> "$L/ncu.err"
      echo "rc $?"
      grep -E "norm_ffn_kernel|Duration|Memory Throughput|DRAM Throughput|L2 Cache Throughput|Compute \(SM\) Throughput|Stall|Warp Cycles Per Issued|Shared Memory" "$L/ncu.txt" |
        sed 's/ \{2,\}/ /g' | cut -c1-140 | head -70 ;;
    torch)
      grep -q H100 "$L/card.txt" || { echo "== torch: not an H100, skipped"; continue; }
      elapsed "== eager PyTorch, compact models, same weights"
      PYTHONUNBUFFERED=1 timeout 200 python3 bench/torch_inference.py --weights /tmp/bench-weights \
        --presets ${TORCH_PRESETS:-compact-256} --batches 512,4096 --precisions bf16 --compile "" \
        --out "$L/torch.md" > "$L/torch.txt" 2>&1
      grep -v Warning "$L/torch.txt" | tail -8 ;;
    tests)
      elapsed "== all CUDA tests"
      timeout 300 "$B/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' > "$L/tests.log" 2>&1
      echo "rc $?"
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure" "$L/tests.log" | head -30 ;;
  esac
done
elapsed "== done"
