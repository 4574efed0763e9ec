#!/usr/bin/env bash
# One accelerator run of the benchmarks (issue: performance, item 7): box fill, scaling,
# collapse, ensemble and gravity, each printing its JSON line, collected in one file.
#   bash benchmarks/device.sh [--quick]      # --quick: the CPU check, a few minutes
# Writes $OUT/device.jsonl (OUT defaults to benchmarks/out-device) and each benchmark's
# full output beside it; a benchmark that fails leaves its error in its .log and the
# others still run. Sized to finish in under 8 minutes on one H100; on a CPU use --quick.
set -uo pipefail
cd "$(dirname "$0")"
OUT=${OUT:-out-device}
mkdir -p "$OUT"
QUICK=${1:-}
: > "$OUT/device.jsonl"
run() {  # name, time limit [s] (they add up to 7.5 min), then the benchmark's command line
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  if timeout "$limit" python "$@" $QUICK > "$OUT/$name.log" 2>&1; then
    tail -n 1 "$OUT/$name.log" >> "$OUT/device.jsonl"
    echo "$name: $((SECONDS - t0)) s"
  else
    echo "{\"bench\": \"$name\", \"error\": \"exit $? after $((SECONDS - t0)) s, see $name.log\"}" >> "$OUT/device.jsonl"
    echo "$name: FAILED ($((SECONDS - t0)) s), see $OUT/$name.log"
  fi
}
if [ -n "$QUICK" ]; then SIZES=2e3,16e3; else SIZES=1e4,1e5,1e6; fi
run box_fill 60 box_fill.py --repeats 3
run scaling 100 scaling.py --sizes "$SIZES" --repeats 3
run collapse 90 collapse.py
run ensemble 140 ensemble.py
run gravity 60 gravity.py --method fast
echo "JSON lines in $OUT/device.jsonl"
