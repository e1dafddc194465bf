#!/usr/bin/env bash
# Session 29 on a GPU machine in one call: the resident attention kernel's emulated exponents
# (RISKSTAR_ATTENTION_SOFTMAX=emulated, RISKSTAR_ATTENTION_EMULATED_PAIRS=2, 4 or 8 of a lane's 16
# P pairs a tile on the FMA pipe) against lean, and the first GPU run of the lanes' final build.
# In order, each step while time is left: the CUDA tests (default paths, emulated at 4 pairs
# included); round 1 of the large-batch rows (compact models at 512 and 4096 queries, bf16) under
# lean (with the paper's rows beside them), each emulated setting and one lane
# (RISKSTAR_CUDA_LANES=1); the batch-1 end-to-end rows; the attention tests at 2 and 8 emulated
# pairs; PyTorch eager and torch.compile on the same weights beside round 1's lean rows; round 2.
# Logs under $OUT/logs, packed as $OUT/logs.tar.gz. Pack here (Release, -DRISKSTAR_CUDA=ON
# -DRISKSTAR_NATIVE=OFF "-DCMAKE_CUDA_ARCHITECTURES=80;90a"; ninja riskstar_tests
# bench_inference_cuda; strip both into build-attn/carry; tar -C build-attn/carry -cJf
# build-attn/pack/carry.tar.xz .), then from the repository root, carrying .deps and build-attn/pack:
#   END=560 tools/gpu/exp_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-exp-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
export PATH=$PATH:/usr/local/cuda/bin
pack_logs_on_exit

# TESTS_FILTER, TESTS_LIMIT and LEAN_ROWS narrow a short call.
tests default "${TESTS_FILTER:-*Cuda*:BatchCut*}" "${TESTS_LIMIT:-240}"

COMPACT='^device/compact-(128|256)/bf16/(512|4096)/'
round() {
  if [ "$1" = 1 ]; then
    local rows=${LEAN_ROWS:-'^device/(compact-128|compact-256|paper)/bf16/(512|4096)/'}
    [ "$(left 20)" -gt 30 ] && bench lean-1 "$rows" RISKSTAR_ATTENTION_SOFTMAX=lean
  else
    [ "$(left 20)" -gt 30 ] && bench "lean-$1" "$COMPACT" RISKSTAR_ATTENTION_SOFTMAX=lean
  fi
  for pairs in 4 2 8; do
    [ "$(left 20)" -gt 30 ] && bench "emulated$pairs-$1" "$COMPACT" \
      RISKSTAR_ATTENTION_SOFTMAX=emulated RISKSTAR_ATTENTION_EMULATED_PAIRS=$pairs
  done
  [ "$(left 20)" -gt 30 ] && bench "one-lane-$1" "$COMPACT" RISKSTAR_CUDA_LANES=1
}
round 1
[ "$(left 20)" -gt 40 ] && bench e2e '^latency_e2e/' X=1
for pairs in 2 8; do
  [ "$(left 20)" -gt 40 ] && tests "emulated$pairs" 'CudaOps.Attention*' 60 \
    RISKSTAR_ATTENTION_SOFTMAX=emulated RISKSTAR_ATTENTION_EMULATED_PAIRS=$pairs
done
if [ "$(left 60)" -gt 90 ]; then
  torch_rows 60 "$L/bench-lean-1.json" compact-128,compact-256,paper 512,4096 \
    compact-128:bf16:4096,compact-256:bf16:4096,paper:bf16:512
fi
[ "$(left 20)" -gt 60 ] && round 2
# The resident kernels' SASS at head width 32 (the compact models'): MUFU exponents and all
# instructions of each softmax path, where cuobjdump is on the machine.
if command -v cuobjdump > /dev/null && [ "$(left 5)" -gt 20 ]; then
  cuobjdump -sass -arch sm_90a "$B/riskstar_tests" 2>/dev/null | awk '
    /Function :/ { name = $3; keep = name ~ /resident_kernelILi32E/ }
    keep && /\/\*[0-9a-f]+\*\// { total[name]++; if ($0 ~ /MUFU.EX2/) mufu[name]++ }
    END { for (n in total) print n, "instructions", total[n], "MUFU.EX2", mufu[n] + 0 }' \
    | tee "$L/sass-counts.txt"
fi
elapsed done
