#!/usr/bin/env bash
# One device call comparing builds of the normed matmul (kernels/cuda/norm_matmul.cuh), by stage:
#   own    each build's own tests, where the build carries riskstar_tests (with a timeout: a ring
#          that never fills would hang);
#   rows   the large-batch rows of both compact models in alternating rounds: `/norm_matmul` for
#          every build and `/layernorm_kernels` (LayerNorm kernels + cuBLASLt) for the first, or
#          with DEFAULT_ROWS=1 each build's default rows;
#   ncu    the last build's normed matmul launches at compact-256 and 4096 queries;
#   torch  on an H100 only, eager PyTorch on the bench's weights (TORCH_PRESETS, 512 and 4096);
#   tests  every CUDA test, on the build after the first whose compact-256 rows at 4096 queries
#          took least (or the last, without rows).
# Carry .deps and build-attn/pack, which holds one pack per build, <name>.tar.xz: the stripped
# bench_inference_cuda and, for the own and tests stages, riskstar_tests of that tree
# (ninja -C build-attn riskstar_tests bench_inference_cuda, then strip and tar -cJf).
# Usage, from the repository root:
#   OUT=... PACKS="base new" [STAGES="own rows ncu torch tests"] [ROUNDS=2] [OWN_REPEAT=1]
#   [DEFAULT_ROWS=1] [TORCH_PRESETS=compact-256] tools/gpu/norm_matmul_ab.sh
set -u -o pipefail
OUT=${OUT:-/tmp/riskstar-gpu-out}
PACKS=${PACKS:-base carry}
STAGES=${STAGES:-own rows ncu}
mkdir -p "$OUT"
# The shared set-up: .deps unpacked, the logs folder $L, the card, elapsed (no pack of its own:
# this script unpacks one folder per build below).
BIN=build-cuda/gpu-unused
source tools/gpu/common.sh
pack_logs_on_exit
for pack in $PACKS; do
  mkdir -p "build-cuda/gpu-$pack" && tar -C "build-cuda/gpu-$pack" -xJf "build-attn/pack/$pack.tar.xz"
done
first=${PACKS%% *}
last=${PACKS##* }
for stage in $STAGES; do
  case $stage in
    own)
      for pack in $PACKS; do
        [ -x "build-cuda/gpu-$pack/riskstar_tests" ] || continue
        elapsed "== $pack: the normed matmul's own tests, ${OWN_REPEAT:-1} rounds"
        timeout 150 "build-cuda/gpu-$pack/riskstar_tests" --gtest_filter='*NormMatmul*' \
          --gtest_repeat="${OWN_REPEAT:-1}" > "$L/own-tests-$pack.log" 2>&1
        echo "rc $?"
        grep -E "normed matmul|FAILED|Failure|Expected|Which is|skipped" "$L/own-tests-$pack.log" |
          sort | uniq -c | sort -rn | cut -c1-160 | head -24
      done ;;
    rows)
      for round in $(seq 1 "${ROUNDS:-2}"); do
        for pack in $PACKS; do
          paths='(norm_matmul)/'; [ "$pack" = "$first" ] && paths='(norm_matmul|layernorm_kernels)/'
          [ -n "${DEFAULT_ROWS:-}" ] && paths=''  # each build's default path
          elapsed "== rows, round $round, $pack"
          timeout 150 "build-cuda/gpu-$pack/bench_inference_cuda" \
            --benchmark_filter="^device/compact-(128|256)/bf16/$paths(512|4096)/" \
            --benchmark_out="$L/bench-$round-$pack.json" --benchmark_out_format=json 2>&1 |
            grep -E "^device" | cut -c1-100
        done
      done ;;
    ncu)
      elapsed "== ncu, $last, compact-256 4096, four normed matmul launches"
      timeout 120 ncu --kernel-name regex:norm_matmul_kernel --launch-skip 16 --launch-count 4 \
        --section SpeedOfLight --section Occupancy --section WarpStateStats \
        "build-cuda/gpu-$last/bench_inference_cuda" \
        --benchmark_filter='^device/compact-256/bf16/norm_matmul/4096/' --benchmark_min_time=0.1 \
        > "$L/ncu.txt" 2> "$L/ncu.err"
      echo "rc $?"
      grep -E "norm_matmul_kernel|Duration|Memory Throughput|DRAM Throughput|Compute \(SM\) Throughput|Stall|Warp Cycles Per Issued" "$L/ncu.txt" |
        sed 's/ \{2,\}/ /g' | cut -c1-140 | head -60 ;;
    torch) eager_torch "${TORCH_PRESETS:-compact-256}" ;;
    tests)
      pick=$(python3 - "$L" $PACKS <<'PY'
import glob, json, sys
out, packs = sys.argv[1], sys.argv[2:]
best = (float("inf"), packs[-1])
for pack in packs[1:]:
    times = [row["real_time"] for path in glob.glob(f"{out}/bench-*-{pack}.json")
             for row in json.load(open(path))["benchmarks"] if "compact-256" in row["name"] and "/4096/" in row["name"]]
    if times: best = min(best, (sum(times) / len(times), pack))
print(best[1])
PY
)
      elapsed "== $pick: all CUDA tests"
      timeout 240 "build-cuda/gpu-$pick/riskstar_tests" --gtest_filter='CublasLt.*:Cuda*.*' > "$L/tests.log" 2>&1
      echo "rc $?"
      grep -E "^\[  (FAILED|PASSED|SKIPPED) |FAILED  \]|Failure" "$L/tests.log" | head -30 ;;
  esac
done
elapsed "== done"
