#!/usr/bin/env bash
# Cost growth (docs/performance.md): tests/scale/measure.sh for N = 10, 100, 1000 and
# D = 1, 2, 4, then the table and docs/img/scale-growth.png.
#
#   cargo build --release --workspace --bins
#   tests/scale/growth.sh out/growth [WINDOW_S]
set -euo pipefail
OUT=$1 WINDOW_S=${2:-15}
rm -f "$OUT/results.csv"
for n in 10 100 1000; do
  for d in 1 2 4; do
    SETTLE_S=3 tests/scale/measure.sh "$n" "$d" "$WINDOW_S" "$OUT" >/dev/null
  done
done
target/release/flotilla scale-plot --results "$OUT/results.csv" --out "${PNG:-docs/img/scale-growth.png}"
