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
    -DRISKSTAR_BENCH=OFF -DBUILD_TESTING=ON >/dev/null
  cmake --build build-sanitize -j"$jobs"
  export ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
  ctest --test-dir build-sanitize -j"$jobs" --output-on-failure --no-tests=error -E '^python\.'
else
  # BUILD_TESTING and RISKSTAR_BENCH explicitly ON: tools/quickstart.sh configures the same build
  # directory with both OFF, and a cached OFF would leave ctest with no tests (--no-tests=error
  # makes that a failure, not a pass).
  cmake -S . -B build -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=ON -DRISKSTAR_BENCH=ON \
    -DRISKSTAR_PYTHON=/usr/bin/python3 >/dev/null
  cmake --build build -j"$jobs"
  ctest --test-dir build -j"$jobs" --output-on-failure --no-tests=error
fi
