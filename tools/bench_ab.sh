#!/usr/bin/env bash
# Before/after timing of search or inference benchmarks on a shared machine: runs two (or more)
# Google Benchmark binaries alternately, ROUNDS times, and prints each round's medians of
# cpu_us_per_query (falling back to the real time) per benchmark, one line per binary per round.
# Quote the median over rounds; alternating keeps a slow spell of the machine from landing on
# one side only.
#   tools/bench_ab.sh 'search/(random|wind)/bfs$' 5 OLD/bench_search build/bench/bench_search
set -euo pipefail
if [[ $# -lt 3 ]]; then
  echo "usage: $0 FILTER ROUNDS BINARY [BINARY...]" >&2
  exit 2
fi
filter=$1
rounds=$2
shift 2
for ((round = 1; round <= rounds; ++round)); do
  for binary in "$@"; do
    "$binary" --benchmark_filter="$filter" --benchmark_repetitions=3 \
      --benchmark_report_aggregates_only=true --benchmark_format=json 2>/dev/null |
      python3 -c '
import json, sys
rows = []
for b in json.load(sys.stdin)["benchmarks"]:
    if b.get("aggregate_name") != "median":
        continue
    value = b.get("cpu_us_per_query", b["real_time"])
    rows.append("%s=%.3g" % (b["run_name"], value))
print("round %s %s: %s" % (sys.argv[1], sys.argv[2], " ".join(rows)))' "$round" "$binary"
  done
done
