"""MAVLink 2 signing on the bridge with pymavlink ground stations (docs/mavlink.md, "Signing
(bridge)").

Six flotilla-sim boats started with `--signing-key FILE`, `flotilla run --signing-key FILE` on
them, and a pymavlink ground station on the bridge's ground-station port: one that signs with
the key sees only verified frames (the bridge's own and the boats', forwarded) and its ARM to
the bridge is acknowledged and arms the boats; one that does not sign gets no COMMAND_ACK, the
boats stay disarmed, and the bridge's `sig_uns` counter equals the frames it sent.

Binaries: REPO/target/debug/{flotilla,flotilla-sim} (FLOTILLA_BIN / FLOTILLA_SIM_BIN override).
"""

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from test_bridge_gcs import bridge_config

mav = mavutil.mavlink
REPO = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("FLOTILLA_BIN", REPO / "target" / "debug" / "flotilla"))
KEY = bytes(range(32))
BRIDGE_SYSID = 200
NO_ACK_WAIT_S = 2.0


class SignedBridge:
    """`flotilla run --signing-key KEY` (not armed: it waits for a ground station's ARM)."""

    def __init__(self, config: Path, key: Path):
        if not BIN.exists():
            pytest.fail(f"{BIN} not built: run `cargo build --workspace --bins`")
        self.proc = subprocess.Popen(
            [str(BIN), "run", "--config", str(config), "--signing-key", str(key),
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
def signed_swarm(sim_factory, tmp_path):
    key = tmp_path / "swarm.key"
    key.write_text(KEY.hex() + "\n")
    # The simulator reads the same config (its SYSID_MYGCS is the bridge's id, 200).
    sim = sim_factory("--signing-key", str(key), "--config", str(REPO / "config" / "sim-swarm.toml"),
                      boats=6)
    cfg = tmp_path / "swarm.toml"
    cfg.write_text(bridge_config(sim.boats, tmp_path / "bridge.tlog"))
    bridge = SignedBridge(cfg, key)
    yield bridge
    assert bridge.stop() == 0, bridge.err[-20:]


def gcs(addr: str, key=None):
    m = mavutil.mavlink_connection(f"udpout:{addr}", source_system=255, source_component=190)
    # mavutil starts in MAVLink 1 and swaps in a new MAVLink object (losing the signing setup)
    # on the first MAVLink 2 byte it receives: make that switch now.
    if m.WIRE_PROTOCOL_VERSION != "2.0":
        m.auto_mavlink_version(b"\xfd")
    if key is not None:
        # No allow_unsigned_callback: pymavlink then drops every frame that does not verify.
        m.setup_signing(key, sign_outgoing=True)
    return m


def arm_bridge(m):
    m.mav.command_long_send(BRIDGE_SYSID, 191, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                            1, 0, 0, 0, 0, 0, 0)


def is_bridge_arm_ack(msg):
    """The bridge's answer to an ARM (the boats' acks to the bridge's own commands are
    forwarded to the ground station too)."""
    return (msg.get_type() == "COMMAND_ACK" and msg.get_srcSystem() == BRIDGE_SYSID
            and msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM)


def armed_boats(seen):
    return {s for s, hb in seen.items() if hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED}


def test_pymavlink_signed_gcs_gets_verified_frames_and_arms_the_swarm(signed_swarm):
    m = gcs(signed_swarm.gcs, KEY)
    m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    heartbeats, unsigned, ack = {}, 0, None
    deadline = time.monotonic() + 30
    arms_sent, last_arm = 0, 0.0
    while time.monotonic() < deadline and not (ack is not None and len(armed_boats(heartbeats)) == 6):
        msg = m.recv_match(blocking=True, timeout=0.1)
        # Arm once every boat is there; again every 2 s until acknowledged (this Python
        # client falls behind the forwarded telemetry, and UDP drops what overflows its socket).
        if len(heartbeats) == 6 and ack is None and arms_sent < 5 and time.monotonic() - last_arm > 2:
            arm_bridge(m)
            arms_sent += 1
            last_arm = time.monotonic()
        if msg is None:
            continue
        if not getattr(msg, "_signed", False):
            unsigned += 1
        if msg.get_type() == "HEARTBEAT" and 1 <= msg.get_srcSystem() <= 6:
            heartbeats[msg.get_srcSystem()] = msg
        if is_bridge_arm_ack(msg):
            ack = msg.result
    assert len(heartbeats) == 6, f"boats heard through the bridge: {sorted(heartbeats)}"
    assert unsigned == 0, f"{unsigned} frames without a signature reached the signed GCS"
    assert ack == mav.MAV_RESULT_ACCEPTED, f"ARM ack {ack}; {signed_swarm.err[-10:]}"
    assert armed_boats(heartbeats) == set(range(1, 7)), f"armed: {armed_boats(heartbeats)}; {signed_swarm.err[-15:]}"


def test_pymavlink_unsigned_gcs_is_dropped_and_counted(signed_swarm):
    m = gcs(signed_swarm.gcs)
    n_arm = 5
    for _ in range(n_arm):
        arm_bridge(m)
    counters, acks, heartbeats = {}, 0, {}
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and counters.get("sig_uns") != n_arm:
        msg = m.recv_match(blocking=True, timeout=0.1)
        if msg is None:
            continue
        if msg.get_type() == "NAMED_VALUE_FLOAT" and msg.name.startswith("sig_"):
            counters[msg.name] = int(msg.value)
        if is_bridge_arm_ack(msg):
            acks += 1
        if msg.get_type() == "HEARTBEAT" and 1 <= msg.get_srcSystem() <= 6:
            heartbeats[msg.get_srcSystem()] = msg
    # No ACK comes later either; the counters stay where they are.
    end = time.monotonic() + NO_ACK_WAIT_S
    while time.monotonic() < end:
        msg = m.recv_match(blocking=True, timeout=0.1)
        if msg is not None and is_bridge_arm_ack(msg):
            acks += 1
        if msg is not None and msg.get_type() == "NAMED_VALUE_FLOAT" and msg.name.startswith("sig_"):
            counters[msg.name] = int(msg.value)
        if msg is not None and msg.get_type() == "HEARTBEAT" and 1 <= msg.get_srcSystem() <= 6:
            heartbeats[msg.get_srcSystem()] = msg
    assert counters.get("sig_uns") == n_arm, counters
    assert counters.get("sig_rej") == n_arm, counters
    assert counters.get("sig_bad") == 0 and counters.get("sig_rpl") == 0, counters
    assert acks == 0, f"{acks} COMMAND_ACK from the bridge for unsigned ARMs"
    assert heartbeats, "no boat heard through the bridge"
    assert not armed_boats(heartbeats), f"armed by an unsigned GCS: {armed_boats(heartbeats)}"
