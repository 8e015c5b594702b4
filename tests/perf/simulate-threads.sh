#!/usr/bin/env bash
# The paper scenario in process on one thread and on two, alternated round by round so both see
# the same load (docs/performance.md, "Two threads: a pipeline over the graph"). Each round runs
# `flotilla simulate --no-plots` once per variant and reads `wall_time_s` (stepping only) from
# its metrics.json; at the end the medians, minima, maxima and the median of the per-round
# ratios are printed, with the share of CPU time the hypervisor stole from the machine during
# each variant's runs (/proc/stat "steal"; a share that differs between variants makes their
# ratio unfair, e.g. two busy cores lose more than one). BASE=PATH adds a third variant:
# another build of flotilla run with its defaults (e.g. a build of an earlier commit, for an
# A/B of the code).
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
# The machine's CPU time so far: every core's busy ticks and the ticks the hypervisor stole
# (/proc/stat: user nice system idle iowait irq softirq steal).
ticks() { awk '/^cpu / {print $2 + $3 + $4 + $7 + $8, $9}' /proc/stat; }
: > "$OUT/rows"
# One run of a variant: its row is name, round, wall_time_s, busy and stolen ticks over the run.
one() {
  local name=$1 r=$2 out=$3; shift 3
  read -r b0 s0 < <(ticks)
  "$@" --duration-s "$DURATION_S" --no-plots --out "$out" > /dev/null
  read -r b1 s1 < <(ticks)
  echo "$name $r $(wall "$out/metrics.json") $((b1 - b0)) $((s1 - s0))" >> "$OUT/rows"
}
for r in $(seq 1 "$ROUNDS"); do
  if [ -n "$BASE" ]; then
    one base "$r" "$OUT/base" "$BASE" simulate
  fi
  for t in 1 2; do
    one "threads$t" "$r" "$OUT/t$t" "$BIN" simulate --threads "$t"
  done
done
python3 - "$OUT/rows" "$DURATION_S" <<'PY'
import statistics as st, sys
rows, steal = {}, {}
for line in open(sys.argv[1]):
    k, r, v, busy, stolen = line.split()
    rows.setdefault(k, {})[int(r)] = float(v)
    b, s = steal.get(k, (0, 0))
    steal[k] = (b + int(busy), s + int(stolen))
print(f"{sys.argv[2]} s of the paper scenario, {len(rows['threads1'])} rounds; wall_time_s:")
for k, v in rows.items():
    v = list(v.values())
    b, s = steal[k]
    # Stolen: CPU time the hypervisor gave to others while this machine wanted it.
    pct = 100 * s / max(b + s, 1)
    print(f"  {k:9} median {st.median(v):.3f}  min {min(v):.3f}  max {max(v):.3f}"
          f"  (stolen {pct:.0f} % of the CPU time wanted)")
def ratio(a, b):
    return st.median(rows[a][r] / rows[b][r] for r in rows[a])
print(f"  median per-round ratio threads1 / threads2: {ratio('threads1', 'threads2'):.2f}")
if "base" in rows:
    print(f"  median per-round ratio base / threads1: {ratio('base', 'threads1'):.2f}")
    print(f"  median per-round ratio base / threads2: {ratio('base', 'threads2'):.2f}")
PY
