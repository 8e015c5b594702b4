"""Third-party ground stations against `flotilla run` (six flotilla-sim boats in lockstep):
MAVProxy on the bridge's ground-station port sees all six boats and the bridge's named
values; a pymavlink ground station's command reaches only the boat it addresses; the .tlog of
a demo run opens with pymavlink and holds every boat's positions.

Binaries: REPO/target/debug/{flotilla,flotilla-sim} (FLOTILLA_BIN / FLOTILLA_SIM_BIN override).
"""

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from conftest import start_sim
from test_mavproxy import Pty

REPO = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("FLOTILLA_BIN", REPO / "target" / "debug" / "flotilla"))


def bridge_config(boats, tlog: Path) -> str:
    """config/sim-swarm.toml with each boat's endpoint set to the simulator's port, the
    ground-station port on a free port, and a tlog."""
    out, k = [], 0
    for line in (REPO / "config" / "sim-swarm.toml").read_text().splitlines():
        t = line.strip()
        if t.startswith("endpoint") or t.startswith("tlog") or (t.startswith("gcs") and "=" in t):
            continue
        out.append(line)
        if t.startswith("[[boat]]"):
            out.append(f'endpoint = "udpout:{boats[k].addr}"')
            k += 1
        if t.startswith("[bridge]"):
            out.append('gcs = ["udpin:127.0.0.1:0"]')
            out.append(f'tlog = "{tlog}"')
    return "\n".join(out) + "\n"


class Bridge:
    def __init__(self, config: Path):
        if not BIN.exists():
            pytest.fail(f"{BIN} not built: run `cargo build --workspace --bins`")
        self.proc = subprocess.Popen(
            [str(BIN), "run", "--config", str(config), "--arm", "--lockstep",
             "--set-param", "MOT_SLEWRATE=0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
        )
        self.lines, self.err = [], []
        threading.Thread(target=lambda: [self.lines.append(l.strip()) for l in self.proc.stdout], daemon=True).start()
        threading.Thread(target=lambda: [self.err.append(l.rstrip()) for l in self.proc.stderr], daemon=True).start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            g = [l for l in self.lines if l.startswith("gcs udp ")]
            if g:
                self.gcs = g[0].split()[2]
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        self.stop()
        pytest.fail(f"flotilla run did not start: {self.err[-20:]}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


@pytest.fixture
def swarm(tmp_path):
    cfg_text = (REPO / "config" / "sim-swarm.toml").read_text()
    sim_cfg = tmp_path / "sim.toml"
    sim_cfg.write_text(cfg_text)
    sim = start_sim("--lockstep", "--lockstep-step-ms", "5", "--config", str(sim_cfg), boats=6)
    cfg = tmp_path / "run.toml"
    cfg.write_text(bridge_config(sim.boats, tmp_path / "run.tlog"))
    bridge = Bridge(cfg)
    yield sim, bridge
    rc = bridge.stop()
    sim.stop()
    assert rc == 0, f"flotilla run exited {rc}: {bridge.err[-20:]}"


def test_mavproxy_sees_all_six_boats_and_the_named_values(swarm, tmp_path):
    _sim, bridge = swarm
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    p = Pty([sys.executable, str(mavproxy), f"--master=udpout:{bridge.gcs}", "--no-state",
             "--source-system=255"], cwd=tmp_path)
    try:
        # Every boat (sysid:1) and the bridge itself (200:191). "Detected vehicle 200:191"
        # also matches a pattern of "(\d+):1", so the components are read whole.
        want = {(b, 1) for b in range(1, 7)} | {(200, 191)}
        seen = set()
        deadline = time.monotonic() + 60
        while not want <= seen and time.monotonic() < deadline:
            m = p.expect(r"Detected vehicle (\d+):(\d+) on link", deadline - time.monotonic())
            if not m:
                break
            seen.add((int(m.group(1)), int(m.group(2))))
        assert seen == want, (sorted(seen), p.buf[-2000:])
        # The bridge is a vehicle of its own (200:191); MAVProxy shows the status of one.
        p.send("vehicle 200:191")
        m = None
        for _ in range(30):
            p.send("status NAMED_VALUE_FLOAT")
            m = p.expect(r"NAMED_VALUE_FLOAT \{[^}]*name : (b[1-6]_(?:blf|err|fu|fv|fr))", 2)
            if m:
                break
        assert m, p.buf[-2000:]
    finally:
        p.close()


def test_pymavlink_command_reaches_only_the_boat_it_addresses(swarm):
    _sim, bridge = swarm
    gcs = mavutil.mavlink_connection(f"udpout:{bridge.gcs}", source_system=255, dialect="ardupilotmega")
    seen = set()
    deadline = time.monotonic() + 60
    while len(seen) < 6 and time.monotonic() < deadline:
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        m = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if m and m.get_srcComponent() == 1:
            seen.add(m.get_srcSystem())
    assert seen == {1, 2, 3, 4, 5, 6}, seen
    # MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) to boat 4 only. The bridge itself never asks
    # for AUTOPILOT_VERSION, so only the boat the command reached answers with one. As a ground
    # station does (MAVLink command protocol), the command is sent again, with confirmation
    # counting up, while nothing has answered it within 1 s; at most 5 times. (The boats' ACKs
    # cannot tell it apart from the bridge's own REQUEST_MESSAGEs, also forwarded here.)
    versions, sent = [], 0
    resend_at = time.monotonic()
    deadline = time.monotonic() + 8
    while time.monotonic() < deadline:
        now = time.monotonic()
        if not versions and sent < 5 and now >= resend_at:
            gcs.mav.command_long_send(4, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, sent, 148, 0, 0, 0, 0, 0, 0)
            sent += 1
            resend_at = now + 1
        m = gcs.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=0.2)
        if m is not None:
            versions.append(m.get_srcSystem())
        # Answered: listen 2 s more for any other boat answering too.
        if versions and now > resend_at + 1:
            break
    assert versions and set(versions) == {4}, (sent, versions, bridge.err[-10:])


def test_pymavlink_reads_the_demo_tlog_with_every_boats_positions(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([str(BIN), "demo", "--boats", "6", "--duration-s", "20", "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    log = mavutil.mavlink_connection(str(out / "demo.tlog"), dialect="ardupilotmega")
    first, last, count, boot_ms = {}, {}, {}, {}
    stamps = []
    while True:
        m = log.recv_match(type=["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"], blocking=False)
        if m is None:
            break
        s = m.get_srcSystem()
        stamps.append(m._timestamp)
        if m.get_type() == "LOCAL_POSITION_NED":
            count[s] = count.get(s, 0) + 1
            first.setdefault(s, (m.x, m.y))
            last[s] = (m.x, m.y)
            boot_ms.setdefault(s, []).append(m.time_boot_ms)
    assert set(count) == {1, 2, 3, 4, 5, 6}, count
    # The demo runs in lockstep at 50 Hz: every setpoint moves a boat's clock 20 ms, and each
    # boat streams one LOCAL_POSITION_NED per step. 20 s of leader time is at least 1000 of
    # them per boat (a boat's clock also runs while it waits at rest for the others' setup, so
    # there are more), and no step is missing from the log.
    assert min(count.values()) >= 1000, count
    for s, t in boot_ms.items():
        steps = [b - a for a, b in zip(t, t[1:])]
        assert all(d == 20 for d in steps), (s, sorted(set(steps)))
    # Boat 1 starts at (1.4, 0.2) and, 20 s into the paper's path, is 2 m north of it.
    assert abs(first[1][0] - 1.4) < 0.05 and abs(first[1][1] - 0.2) < 0.05, first[1]
    assert 2.5 < last[1][0] < 3.9, last[1]
    # Timestamps are the 8-byte microsecond stamps of the file, in order.
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    assert abs(stamps[0] - time.time()) < 3600
