#!/usr/bin/env bash
# v19's measurement (session 26, one H100 call): the CUDA tests of this commit's build and of the
# same build with the input GEMV's weight loads as __ldcs (streaming) instead of __ldg, then the
# small-batch scheduling rows (plain, /l2_prefetch, /l2_ahead, /pdl), two rounds, each round the
# plain build's rows and then the __ldcs build's paper rows, repetitions interleaved at random.
# Build here (PATH with /usr/local/cuda/bin):
#   cmake -S . -B build-attn -G Ninja -DCMAKE_BUILD_TYPE=Release -DRISKSTAR_CUDA=ON \
#     -DRISKSTAR_NATIVE=OFF "-DCMAKE_CUDA_ARCHITECTURES=80;90a"
#   ninja -C build-attn riskstar_tests bench_inference_cuda  -> strip both into build-cuda/gpu-bin
#   then the same with __ldg -> __ldcs in input_full_gemv (kernels/cuda/input_stage.cu)
#   -> build-cuda/gpu-bin-ldcs; tar -cJf build-cuda/pack/bins.tar.xz -C build-cuda gpu-bin gpu-bin-ldcs
# and carry build-cuda/pack and .deps (tools/gpu/cuda_check.sh's header). Logs: $OUT/logs.tgz.
set -u
W=/tmp/w; mkdir -p $W
tar -xJf build-cuda/pack/bins.tar.xz -C build-cuda
use() { rm -rf build-cuda/gpu-bin; cp -r build-cuda/gpu-bin-$1 build-cuda/gpu-bin; }
cp -r build-cuda/gpu-bin build-cuda/gpu-bin-head
echo "== tests head"; use head; OUT=$W/t-head TEST_TIMEOUT=240 tools/gpu/cuda_check.sh tests 2>&1 | tail -25
echo "== tests ldcs"; use ldcs; OUT=$W/t-ldcs TEST_TIMEOUT=240 tools/gpu/cuda_check.sh tests 2>&1 | grep -E "PASSED|FAILED|Failure" | head -20
export BENCH_ARGS="--benchmark_repetitions=5 --benchmark_enable_random_interleaving=true"
F='^latency_e2e/(paper|compact-256)/bf16(/l2_prefetch|/l2_ahead|/pdl)?/min_time'
G='^latency_e2e/paper/bf16(/l2_ahead)?/min_time'
for round in 1 2; do
  echo "== round $round head"; use head; OUT=$W/b-head$round BENCH_FILTER=$F tools/gpu/cuda_check.sh bench table > $W/head$round.txt 2>&1; cat $W/b-head$round/table.txt
  echo "== round $round ldcs"; use ldcs; OUT=$W/b-ldcs$round BENCH_FILTER=$G tools/gpu/cuda_check.sh bench table > $W/ldcs$round.txt 2>&1; cat $W/b-ldcs$round/table.txt
done
tar -czf $OUT/logs.tgz -C $W .
