#!/usr/bin/env bash
# v28 (bench/HISTORY.md) on a GPU machine in one call: the normed FFN and the normed matmul as
# the defaults. In order, each step while time is left: the compact models' default rows (32, 64,
# 512 and 4096 queries) beside the paths the earlier defaults took (the LayerNorm kernels, the
# normed matmuls), three repetitions each; eager PyTorch and torch.compile on the same weights
# against those rows; every CUDA test. Logs under $OUT/logs, packed as $OUT/logs.tar.gz.
# Carry .deps and build-attn/pack (carry.tar.xz: the stripped riskstar_tests and
# bench_inference_cuda of this tree):
#   END=480 tools/gpu/norm_ffn_default_check.sh
set -u
OUT=${OUT:-/tmp/riskstar-norm-ffn-default-out}
BENCH_TIMEOUT=120
source "$(dirname "$0")/common.sh"
pack_logs_on_exit

bench rows '^device/compact-(128|256)/bf16/((layernorm_kernels|norm_matmul)/)?(32|64|512|4096)/' X=1
[ "$(left 200)" -gt 60 ] && torch_rows 200 "$L/bench-rows.json" compact-128,compact-256 512,4096 \
  compact-128:bf16:4096,compact-256:bf16:4096
[ "$(left 0)" -gt 120 ] && tests all 'CublasLt.*:Cuda*.*:FusedWeight*:LearnedHeuristic*' "$(left 0)" X=1
elapsed done
