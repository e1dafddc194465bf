#!/usr/bin/env bash
# Builds riskstar and plans a path on a bundled seed wind map, printing it and writing an SVG.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/install-deps.sh
[[ -x /usr/local/cuda/bin/nvcc && -z "${CUDACXX:-}" ]] && export CUDACXX=/usr/local/cuda/bin/nvcc
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF -DRISKSTAR_BENCH=OFF >/dev/null
cmake --build build -j"$(nproc)" --target riskstar
mkdir -p out
# Map 8 of the seed's wind maps; eps 0.8 as in the paper's wind experiments.
build/tools/riskstar plan --map tests/data/seed-maps/wind.npy --index 8 --start 6,12 --goal 15,9 \
  --min-safety 0.8 --heuristic bfs --prune --svg out/plan.svg
