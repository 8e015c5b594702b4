#!/usr/bin/env bash
# One scale measurement (docs/performance.md, "At scale"): a generated lattice swarm of N boats
# with in-degree D, one flotilla-sim process (1 kHz physics, real time) and one `flotilla run`
# at HZ telemetry, both release builds. After the leader starts and SETTLE_S more seconds, CPU
# time (utime + stime from /proc/PID/stat) is read over WINDOW_S seconds of wall time for both
# processes, then peak RSS (VmHWM); the bridge writes its inside latency report at exit, and
# with PROBE=K the first K boats go through tests/src/bin/latency-probe.rs (outside latency,
# vehicle-time lag). One CSV row is appended to OUT/results.csv.
#
#   cargo build --release --workspace --bins
#   tests/scale/measure.sh 1000 2 30 out/scale            # N D WINDOW_S OUTDIR
#   PROBE=20 tests/scale/measure.sh 1000 2 30 out/scale
#   PERF=1 tests/scale/measure.sh 1000 2 20 out/scale     # also `perf record` the bridge
#   BRIDGE_ARGS="--threads 1" tests/scale/measure.sh ...   # extra `flotilla run` flags
#   SIM_ARGS="--boot-spread-s 1" tests/scale/measure.sh ... # extra `flotilla-sim` flags
#   NICE_BRIDGE="chrt -f 20" PROBE_SCHED="chrt -f 30" PROBE=20 tests/scale/measure.sh ...
#                                # bridge and probe at real-time priority (SCHED_FIFO, root)
#
# Ports: the simulator listens on SIM_PORT.. (default 20000), the probe on RELAY_PORT..
# (default 40000). Every process started here is stopped here, by its own PID.
set -euo pipefail
N=$1 D=$2 WINDOW_S=$3 OUT=$4
HZ=${HZ:-20} SETTLE_S=${SETTLE_S:-5} PROBE=${PROBE:-0} PERF=${PERF:-0}
SIM_PORT=${SIM_PORT:-20000} RELAY_PORT=${RELAY_PORT:-40000}
BIN=${BIN:-target/release} BRIDGE_ARGS=${BRIDGE_ARGS:-} SIM_ARGS=${SIM_ARGS:-}
# The bridge runs at normal priority by default: under `nice` its latency measures the other
# load on the machine more than itself. NICE_BRIDGE=nice to be polite instead, or
# NICE_BRIDGE="chrt -f 20" for real-time priority, as on a boat's companion computer
# (docs/operations.md, "Starting").
NICE_BRIDGE=${NICE_BRIDGE:-}
RUN="$OUT/n${N}-d${D}"
mkdir -p "$RUN"
TCK=$(getconf CLK_TCK)

"$BIN/flotilla" scale-config --boats "$N" --degree "$D" --telemetry-hz "$HZ" \
  --sim-port "$SIM_PORT" --relay-first "$PROBE" --relay-port "$RELAY_PORT" >"$RUN/config.toml"

cleanup() {
  for p in ${BR:-} ${PROBE_PID:-} ${SIM:-}; do kill -INT "$p" 2>/dev/null || true; done
}
trap cleanup EXIT

RUST_LOG=warn nice "$BIN/flotilla-sim" --boats "$N" --config "$RUN/config.toml" \
  --listen "127.0.0.1:$SIM_PORT" $SIM_ARGS >"$RUN/sim.out" 2>"$RUN/sim.err" &
SIM=$!
for _ in $(seq 600); do
  [ "$(wc -l <"$RUN/sim.out")" -ge "$N" ] && break
  sleep 0.1
done

if [ "$PROBE" -gt 0 ]; then
  # Runs until SIGINT; SIGUSR1 (with the bridge's) starts its window.
  # Above the bridge and the simulator in priority (PROBE_NICE, default -5; without the right
  # to raise priority nice warns and runs it at normal priority): the probe measures them, and
  # three processes on two cores otherwise put its own wake-ups into every sample.
  # PROBE_SCHED replaces the `nice` prefix, e.g. "chrt -f 30" (above a real-time bridge).
  ${PROBE_SCHED:-nice -n "${PROBE_NICE:--5}"} "$BIN/latency-probe" --boats "$PROBE" --listen "127.0.0.1:$RELAY_PORT" \
    --forward "127.0.0.1:$SIM_PORT" --duration-s 100000 --out "$RUN/outside.json" \
    >"$RUN/probe.out" 2>"$RUN/probe.err" &
  PROBE_PID=$!
fi

T_START=$(date +%s.%N)
RUST_LOG=flotilla=info $NICE_BRIDGE "$BIN/flotilla" run --config "$RUN/config.toml" --arm \
  --set-param MOT_SLEWRATE=0 --latency-report "$RUN/inside.json" $BRIDGE_ARGS \
  >"$RUN/run.out" 2>"$RUN/run.err" &
BR=$!
# The leader starts once every boat is ready; a bridge that cannot keep up never gets there
# (boats flap between "position lost" and "rejoining"): measure anyway after LEADER_WAIT_S.
LEADER=false
for _ in $(seq $((${LEADER_WAIT_S:-90} * 10))); do
  grep -q "leader started" "$RUN/run.err" && { LEADER=true; break; }
  sleep 0.1
done
T_LEADER=$(date +%s.%N)
sleep "$SETTLE_S"

cpu() { awk '{print $14 + $15}' "/proc/$1/stat"; }
LOAD0=$(cut -d' ' -f1 /proc/loadavg)
kill -USR1 "$BR"   # the inside (and outside) latency window starts now
[ -n "${PROBE_PID:-}" ] && kill -USR1 "$PROBE_PID"
# The machine's busy and stolen ticks (/proc/stat), for the share the hypervisor took.
ticks() { awk '/^cpu / {print $2 + $3 + $4 + $7 + $8, $9}' /proc/stat; }
read -r BUSY0 STEAL0 < <(ticks)
W0=$(date +%s.%N) S0=$(cpu $SIM) B0=$(cpu $BR)
if [ "$PERF" = 1 ]; then
  perf record -F 499 -g -p "$BR" -o "$RUN/perf-bridge.data" -- sleep "$WINDOW_S" \
    >/dev/null 2>"$RUN/perf.err" &
  PERF_PID=$!
fi
sleep "$WINDOW_S"
W1=$(date +%s.%N) S1=$(cpu $SIM) B1=$(cpu $BR)
read -r BUSY1 STEAL1 < <(ticks)
INSIDE_END=$(date +%s.%N)
LOAD1=$(cut -d' ' -f1 /proc/loadavg)
[ -n "${PERF_PID:-}" ] && wait "$PERF_PID" || true
hwm() { awk '/VmHWM/ {print $2 / 1024}' "/proc/$1/status"; }
SIM_RSS=$(hwm $SIM) BR_RSS=$(hwm $BR)

kill -INT "$BR"
wait "$BR" || true
BR=
if [ -n "${PROBE_PID:-}" ]; then kill -INT "$PROBE_PID"; wait "$PROBE_PID" || true; PROBE_PID=; fi
kill -INT "$SIM"
wait "$SIM" || true
SIM=

python3 - "$RUN" "$N" "$D" "$HZ" "$W0" "$W1" "$S0" "$S1" "$B0" "$B1" "$TCK" "$SIM_RSS" \
  "$BR_RSS" "$LOAD0" "$LOAD1" "$T_START" "$T_LEADER" "$OUT/results.csv" "$LEADER" \
  "$SIM_ARGS $BRIDGE_ARGS" "$((BUSY1 - BUSY0))" "$((STEAL1 - STEAL0))" <<'EOF'
import json, os, sys
run, n, d, hz, w0, w1, s0, s1, b0, b1, tck, srss, brss, l0, l1, ts, tl, csv, leader, extra, \
    busy, stolen = sys.argv[1:]
n, d, hz, tck = int(n), int(d), float(hz), int(tck)
wall = float(w1) - float(w0)
sim_cpu = (int(s1) - int(s0)) / tck / wall
br_cpu = (int(b1) - int(b0)) / tck / wall
tick_us = br_cpu / hz * 1e6                     # bridge CPU per 1/HZ tick (all boats)
boat_tick_us = tick_us / n                      # ... per boat and tick
inside = json.load(open(os.path.join(run, "inside.json")))["summary"]
outside = {}
p = os.path.join(run, "outside.json")
if os.path.exists(p):
    o = json.load(open(p))
    outside = {"out_" + k: v for k, v in o["setpoint_latency"]["summary"].items()}
    outside.update({"lag_" + k: v for k, v in o["vehicle_time_lag_us"].items()})
row = {
    "boats": n, "degree": d, "hz": hz, "window_s": round(wall, 2), "leader_started": leader,
    "args": extra.strip().replace(",", ";"),
    "position_lost": sum(l.count("position lost") for l in open(os.path.join(run, "run.err"))),
    # Boats held because a barrier broke (the formation, not only the traffic, must hold).
    "barrier_broken": sum(l.count("barrier broken") for l in open(os.path.join(run, "run.err"))),
    "startup_s": round(float(tl) - float(ts), 2),
    "sim_cpu_cores": round(sim_cpu, 3), "bridge_cpu_cores": round(br_cpu, 3),
    "bridge_cpu_per_tick_us": round(tick_us, 1),
    "bridge_cpu_per_boat_tick_us": round(boat_tick_us, 2),
    # CPU per setpoint actually sent (a bridge that falls behind answers fewer poses).
    "bridge_cpu_per_setpoint_us": round(br_cpu * wall / max(inside["samples"], 1) * 1e6, 2),
    "sim_rss_mb": round(float(srss), 1), "bridge_rss_mb": round(float(brss), 1),
    "in_samples": inside["samples"], "in_p50_us": inside["p50_us"], "in_p99_us": inside["p99_us"],
    "in_p999_us": inside["p999_us"], "in_max_us": inside["max_us"],
    "poses_per_boat_s": round(inside["samples"] / n / max(wall, 1e-9), 2),
    "load_start": float(l0), "load_end": float(l1),
    # CPU time the hypervisor gave to others while this machine wanted it, over the window.
    "steal_pct": round(100 * int(stolen) / max(int(busy) + int(stolen), 1), 1),
}
row.update({k: (round(v, 1) if isinstance(v, float) else v) for k, v in outside.items()})
print(json.dumps(row))
new = not os.path.exists(csv)
keys = list(row)
with open(csv, "a") as f:
    if new:
        f.write(",".join(keys) + "\n")
    f.write(",".join(str(row[k]) for k in keys) + "\n")
EOF
