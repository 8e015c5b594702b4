#!/usr/bin/env bash
# Two builds of flotilla on the paper scenario in process, alternated pair by pair, each pair
# run only when the core is the machine's own (docs/performance.md, "The same build on a slower
# machine"). On these shared hosts the hypervisor can run something else on a core without
# counting it as stolen time; a probe shows it: a chain of dependent adds, one per cycle, whose
# time doubles when the core is shared. Before each pair the probe runs; the pair runs only if
# the probe took at most GATE times its fastest time so far (default 1.15), else the script
# waits 3 s and probes again. Pairs alternate their order (A B, B A, ...). At the end: each
# build's best five and median `wall_time_s` and the median of the per-pair ratios B / A.
#
#   cargo build --release -p flotilla
#   BASE=../flotilla-old/target/release/flotilla tests/perf/gated-pairs.sh 40 2   # PAIRS THREADS
#
# Every row (time, probe before and after, A, B) is kept in OUT (default: a temporary file,
# printed at the end). The probe needs a C compiler (cc).
set -euo pipefail
PAIRS=${1:-40} THREADS=${2:-2}
A=${BASE:?BASE=PATH names the other build of flotilla}
B=${BIN:-target/release/flotilla} GATE=${GATE:-1.15} DURATION_S=${DURATION_S:-400}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
OUT=${OUT:-$TMP/rows}
cat > "$TMP/probe.c" <<'EOF'
#include <stdio.h>
#include <time.h>
int main(void) {
  struct timespec a, b;
  unsigned long x = 0;
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (unsigned long i = 0; i < 1000000000UL; i++) __asm__ volatile("add $1, %0" : "+r"(x));
  clock_gettime(CLOCK_MONOTONIC, &b);
  printf("%.3f\n", (b.tv_sec - a.tv_sec) + (b.tv_nsec - a.tv_nsec) * 1e-9);
  return x == 0;
}
EOF
cc -O2 -o "$TMP/probe" "$TMP/probe.c"
wall() { python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["wall_time_s"])' "$1"; }
run() {
  "$1" simulate --config config/paper.toml --threads "$THREADS" --duration-s "$DURATION_S" \
    --no-plots --out "$TMP/$2" > /dev/null
  wall "$TMP/$2/metrics.json"
}
best=""
n=0
: > "$OUT"
while [ "$n" -lt "$PAIRS" ]; do
  p0=$("$TMP/probe")
  if [ -z "$best" ] || awk -v p="$p0" -v b="$best" 'BEGIN { exit !(p < b) }'; then best=$p0; fi
  if ! awk -v p="$p0" -v b="$best" -v g="$GATE" 'BEGIN { exit !(p <= b * g) }'; then
    sleep 3
    continue
  fi
  n=$((n + 1))
  if [ $((n % 2)) = 1 ]; then a=$(run "$A" a); b=$(run "$B" b); else b=$(run "$B" b); a=$(run "$A" a); fi
  echo "$(date -u +%H:%M:%S) $p0 $("$TMP/probe") $a $b" >> "$OUT"
done
python3 - "$OUT" "$A" "$B" <<'EOF'
import statistics, sys
rows = [l.split() for l in open(sys.argv[1])]
a = [float(r[3]) for r in rows]
b = [float(r[4]) for r in rows]
for name, v in ((sys.argv[2], a), (sys.argv[3], b)):
    s = sorted(v)
    print(f"{name}: best five {', '.join(f'{x:.3f}' for x in s[:5])} s, median {statistics.median(s):.3f} s")
r = [y / x for x, y in zip(a, b)]
print(f"{len(rows)} pairs ({rows[0][0]}-{rows[-1][0]} UTC), B / A median {statistics.median(r):.3f}, "
      f"B faster in {sum(x < 1 for x in r)}")
EOF
[ "$OUT" = "$TMP/rows" ] && cat "$OUT"
exit 0
