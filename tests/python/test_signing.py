"""MAVLink 2 signing against flotilla-sim with pymavlink (docs/mavlink.md, "Signing").

A simulator started with `--signing-key FILE` behaves as ArduPilot with a key set: a peer that
signs with the same key commands the boat; an unsigned peer, a peer with another key, and a
replayed signed packet are dropped without a COMMAND_ACK and the boat does not change. Every
rejection is counted by reason; the counts come out in the simulator's `boat stopped` log line
(`signing_rejected=unsigned=N,bad_signature=N,replay=N,...`), which each test reads after
stopping it, so the figures checked are the simulator's own.
"""

import re
import time

from pymavlink import mavutil

from conftest import wait_for

mav = mavutil.mavlink
GCS_SYSID = 255
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
GUIDED = 15
NO_ACK_WAIT_S = 2.0


def key_file(tmp_path, key=KEY, hex_form=True):
    p = tmp_path / "signing.key"
    if hex_form:
        p.write_text(key.hex() + "\n")
    else:
        p.write_bytes(key)
    return str(p)


class Peer:
    """A pymavlink client of one boat that counts the frames it sends."""

    def __init__(self, boat, key=None, accept_anything=False, source_system=GCS_SYSID):
        self.m = mavutil.mavlink_connection(
            f"udpout:{boat.addr}", source_system=source_system, source_component=190
        )
        # mavutil starts in MAVLink 1 and swaps in a new MAVLink object (losing the signing
        # setup) on the first MAVLink 2 byte it receives: make that switch now.
        if self.m.WIRE_PROTOCOL_VERSION != "2.0":
            self.m.auto_mavlink_version(b"\xfd")
        self.sysid = boat.sysid
        self.sent = 0
        if key is not None:
            cb = (lambda _mav, _msgid: True) if accept_anything else None
            self.m.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=cb)

    def send(self, msg):
        """Send one message; return its bytes as they went out (signature included)."""
        self.m.mav.send(msg)
        self.sent += 1
        return bytes(msg.get_msgbuf())

    def heartbeat(self):
        return self.send(
            self.m.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        )

    def command(self, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(self.m.mav.command_long_encode(self.sysid, 1, cmd, 0, *p))

    def recv(self, mtype, timeout_s, cond=lambda msg: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.m.recv_match(type=mtype, blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == self.sysid and cond(msg):
                return msg
        return None

    def ack(self, cmd, timeout_s=5.0):
        a = self.recv("COMMAND_ACK", timeout_s, lambda a: a.command == cmd)
        return None if a is None else a.result

    def connect(self):
        """Become a peer of the boat and wait for its HEARTBEAT."""
        self.heartbeat()
        hb = self.recv("HEARTBEAT", 10.0)
        assert hb is not None, "no HEARTBEAT from the boat"
        return hb


def arm(peer, value=1.0):
    return peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, value)


def set_guided(peer):
    return peer.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)


def latest_heartbeat(peer):
    """The boat's next HEARTBEAT (1 Hz), after anything already queued."""
    hb = None
    deadline = time.monotonic() + 3.0
    t0 = time.monotonic()
    while time.monotonic() < deadline:
        msg = peer.recv("HEARTBEAT", 0.2)
        if msg is not None:
            hb = msg
            if time.monotonic() - t0 > 1.1:
                break
    assert hb is not None, "no HEARTBEAT"
    return hb


def is_armed(hb):
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def rejections(sim):
    """Stop the simulator and read its signing counters from the `boat stopped` line."""
    assert sim.stop() == 0
    # The stderr reader thread may lag the exit by a moment.
    line = wait_for(
        lambda: next((l for l in sim.stderr_lines if "boat stopped" in l), None), 5.0
    )
    assert line, f"no 'boat stopped' line: {sim.stderr_lines[-10:]}"
    m = re.search(
        r"signing_rejected=unsigned=(\d+),bad_signature=(\d+),replay=(\d+),stale=(\d+),"
        r"too_many_streams=(\d+)",
        line,
    )
    assert m, line
    names = ["unsigned", "bad_signature", "replay", "stale", "too_many_streams"]
    out = dict(zip(names, map(int, m.groups())))
    acc = re.search(r"signed_accepted=(\d+)", line)
    out["signed_accepted"] = int(acc.group(1)) if acc else None
    return out


def test_pymavlink_signing_signed_peer_arms_and_changes_mode(sim_factory, tmp_path):
    sim = sim_factory("--signing-key", key_file(tmp_path))
    gcs = Peer(sim.boats[0], key=KEY)
    gcs.connect()
    assert gcs.m.mav.signing.goodsig_count > 0, "the boat's frames are signed with the key"
    assert gcs.m.mav.signing.badsig_count == 0
    arm(gcs)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    set_guided(gcs)
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
    hb = latest_heartbeat(gcs)
    assert is_armed(hb) and hb.custom_mode == GUIDED
    r = rejections(sim)
    assert r["unsigned"] == r["bad_signature"] == r["replay"] == 0, r
    assert r["signed_accepted"] == gcs.sent, r


def test_pymavlink_signing_raw_key_file_works(sim_factory, tmp_path):
    sim = sim_factory("--signing-key", key_file(tmp_path, hex_form=False))
    gcs = Peer(sim.boats[0], key=KEY)
    gcs.connect()
    arm(gcs)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED


def test_pymavlink_signing_unsigned_peer_is_ignored(sim_factory, tmp_path):
    sim = sim_factory("--signing-key", key_file(tmp_path))
    intruder = Peer(sim.boats[0])  # no key: reads signed telemetry, cannot command
    intruder.connect()
    arm(intruder)
    set_guided(intruder)
    assert intruder.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, NO_ACK_WAIT_S) is None
    assert intruder.ack(mav.MAV_CMD_DO_SET_MODE, 0.5) is None
    hb = latest_heartbeat(intruder)
    assert not is_armed(hb) and hb.custom_mode == 0, "state changed"
    # A keyed observer sees the same boat, unchanged.
    gcs = Peer(sim.boats[0], key=KEY)
    hb = gcs.connect()
    assert not is_armed(hb) and hb.custom_mode == 0
    r = rejections(sim)
    assert r["unsigned"] == intruder.sent, r
    assert r["bad_signature"] == r["replay"] == 0, r


def test_pymavlink_signing_other_key_is_ignored(sim_factory, tmp_path):
    sim = sim_factory("--signing-key", key_file(tmp_path))
    # accept_anything: this peer reads the boat's frames though their signatures fail for it,
    # so "no ACK" below means the boat sent none.
    intruder = Peer(sim.boats[0], key=OTHER_KEY, accept_anything=True)
    intruder.connect()
    assert intruder.m.mav.signing.badsig_count > 0
    arm(intruder)
    set_guided(intruder)
    assert intruder.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, NO_ACK_WAIT_S) is None
    assert intruder.ack(mav.MAV_CMD_DO_SET_MODE, 0.5) is None
    hb = latest_heartbeat(intruder)
    assert not is_armed(hb) and hb.custom_mode == 0, "state changed"
    r = rejections(sim)
    assert r["bad_signature"] == intruder.sent, r
    assert r["unsigned"] == r["replay"] == 0, r


def test_pymavlink_signing_replayed_packet_is_rejected(sim_factory, tmp_path):
    sim = sim_factory("--signing-key", key_file(tmp_path))
    gcs = Peer(sim.boats[0], key=KEY)
    gcs.connect()
    recorded_arm = arm(gcs)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    arm(gcs, 0.0)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    assert not is_armed(latest_heartbeat(gcs))
    # The recorded, validly signed ARM sent again, byte for byte.
    gcs.m.write(recorded_arm)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, NO_ACK_WAIT_S) is None
    assert not is_armed(latest_heartbeat(gcs)), "a replay armed the boat"
    r = rejections(sim)
    assert r["replay"] == 1, r
    assert r["unsigned"] == r["bad_signature"] == 0, r
    assert r["signed_accepted"] == gcs.sent, r


def test_pymavlink_signing_setup_signing_without_a_key(sim_factory):
    """No key at start: as ArduPilot, SETUP_SIGNING from any peer sets one; from then on an
    unsigned peer is ignored and only the key's holder commands the boat."""
    sim = sim_factory()
    setup = Peer(sim.boats[0])
    setup.connect()
    now_ts = int((time.time() - 1420070400) * 100_000)
    setup.send(setup.m.mav.setup_signing_encode(sim.boats[0].sysid, 1, KEY, now_ts))
    # No reply to SETUP_SIGNING (ArduPilot sends none): wait until the boat signs its frames.
    gcs = Peer(sim.boats[0], key=KEY)
    gcs.connect()
    assert wait_for(lambda: gcs.recv("HEARTBEAT", 0.5) and gcs.m.mav.signing.goodsig_count > 0, 5.0)
    arm(setup)
    assert setup.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, NO_ACK_WAIT_S) is None
    arm(gcs)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
    r = rejections(sim)
    # The unsigned peer's frames after the key: its ARM (its first two frames were accepted).
    assert r["unsigned"] == setup.sent - 2, r
