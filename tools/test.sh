#!/usr/bin/env bash
# Builds everything (CUDA kernels too when nvcc is present) and runs the whole test suite.
# Usage: tools/test.sh [--sanitize]   (--sanitize: a separate ASan + UBSan build of the C++ tests)
set -euo pipefail
cd "$(dirname "$0")/.."
tools/install-deps.sh --tests
[[ -x /usr/local/cuda/bin/nvcc && -z "${CUDACXX:-}" ]] && export CUDACXX=/usr/local/cuda/bin/nvcc
jobs=$(nproc)
if [[ "${1:-}" == "--sanitize" ]]; then
  # Sanitizers instrument host code only: CUDA and benchmarks stay out of this build.
  cmake -S . -B build-sanitize -DCMAKE_BUILD_TYPE=RelWithDebInfo -DRISKSTAR_SANITIZE=ON -DRISKSTAR_CUDA=OFF \
    -DRISKSTAR_BENCH=OFF >/dev/null
  cmake --build build-sanitize -j"$jobs"
  export ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
  ctest --test-dir build-sanitize -j"$jobs" --output-on-failure -E '^python\.'
else
  cmake -S . -B build -DCMAKE_BUILD_TYPE=Release -DRISKSTAR_PYTHON=/usr/bin/python3 >/dev/null
  cmake --build build -j"$jobs"
  ctest --test-dir build -j"$jobs" --output-on-failure
fi
