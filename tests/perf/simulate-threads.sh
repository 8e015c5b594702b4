#!/usr/bin/env bash
# The paper scenario in process on one thread and on two, alternated round by round so both see
# the same load (docs/performance.md, "Two threads: a pipeline over the graph"). Each round runs
# `flotilla simulate --no-plots` once per variant and reads `wall_time_s` (stepping only) from
# its metrics.json; at the end the medians, minima, maxima and the median of the per-round
# ratios are printed. BASE=PATH adds a third variant: another build of flotilla run with its
# defaults (e.g. a build of an earlier commit, for an A/B of the code).
#
#   cargo build --release -p flotilla
#   tests/perf/simulate-threads.sh 15 400          # ROUNDS DURATION_S
#   BASE=../flotilla-old/target/release/flotilla tests/perf/simulate-threads.sh 15 100
set -euo pipefail
ROUNDS=${1:-10} DURATION_S=${2:-400}
BIN=${BIN:-target/release/flotilla} BASE=${BASE:-}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
wall() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["wall_time_s"])' "$1"; }
: > "$OUT/rows"
for r in $(seq 1 "$ROUNDS"); do
  if [ -n "$BASE" ]; then
    "$BASE" simulate --duration-s "$DURATION_S" --no-plots --out "$OUT/base" > /dev/null
    echo "base $r $(wall "$OUT/base/metrics.json")" >> "$OUT/rows"
  fi
  for t in 1 2; do
    "$BIN" simulate --threads "$t" --duration-s "$DURATION_S" --no-plots --out "$OUT/t$t" > /dev/null
    echo "threads$t $r $(wall "$OUT/t$t/metrics.json")" >> "$OUT/rows"
  done
done
python3 - "$OUT/rows" "$DURATION_S" <<'PY'
import statistics as st, sys
rows = {}
for line in open(sys.argv[1]):
    k, r, v = line.split()
    rows.setdefault(k, {})[int(r)] = float(v)
print(f"{sys.argv[2]} s of the paper scenario, {len(rows['threads1'])} rounds; wall_time_s:")
for k, v in rows.items():
    v = list(v.values())
    print(f"  {k:9} median {st.median(v):.3f}  min {min(v):.3f}  max {max(v):.3f}")
def ratio(a, b):
    return st.median(rows[a][r] / rows[b][r] for r in rows[a])
print(f"  median per-round ratio threads1 / threads2: {ratio('threads1', 'threads2'):.2f}")
if "base" in rows:
    print(f"  median per-round ratio base / threads1: {ratio('base', 'threads1'):.2f}")
    print(f"  median per-round ratio base / threads2: {ratio('base', 'threads2'):.2f}")
PY
