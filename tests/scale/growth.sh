#!/usr/bin/env bash
# Cost growth (docs/performance.md): tests/scale/measure.sh for N = 10, 100, 1000 and
# D = 1, 2, 4, then the table and docs/img/scale-growth.png.
#
#   cargo build --release --workspace --bins
#   tests/scale/growth.sh out/growth [WINDOW_S]
set -euo pipefail
OUT=$1 WINDOW_S=${2:-15}
# Boats boot over 1 s, as a fleet's do (flotilla-sim --boot-spread-s); 8 s past the leader's
# start before the window, so that 1000 boats are past their start-up.
export SIM_ARGS=${SIM_ARGS:---boot-spread-s 1}
rm -f "$OUT/results.csv"
for n in 10 100 1000; do
  for d in 1 2 4; do
    SETTLE_S=${SETTLE_S:-8} tests/scale/measure.sh "$n" "$d" "$WINDOW_S" "$OUT" >/dev/null
  done
done
target/release/flotilla scale-plot --results "$OUT/results.csv" --out "${PNG:-docs/img/scale-growth.png}"
