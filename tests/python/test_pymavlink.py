"""pymavlink against flotilla-sim: identity, parameters, commands, RC override signs (NED),
override expiry and gating, message intervals, lockstep."""

import math
import time

import pytest
from pymavlink import mavutil

from conftest import wait_for

mav = mavutil.mavlink
GCS_SYSID = 255  # ArduPilot's default SYSID_MYGCS


def connect(boat, source_system=GCS_SYSID):
    m = mavutil.mavlink_connection(
        f"udpout:{boat.addr}", source_system=source_system, source_component=190
    )
    # Any datagram makes this socket a peer of the boat.
    m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=10)
    assert hb is not None, "no HEARTBEAT from the boat"
    return m


def recv(m, mtype, timeout_s=5.0, cond=lambda msg: True):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = m.recv_match(type=mtype, blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == m.target_system and cond(msg):
            return msg
    return None


def command(m, cmd, *params, timeout_s=5.0):
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, 1, cmd, 0, *p)
    ack = recv(m, "COMMAND_ACK", timeout_s, lambda a: a.command == cmd)
    assert ack is not None, f"no COMMAND_ACK for {cmd}"
    return ack.result


def set_interval(m, msg_id, interval_us):
    assert command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us) == mav.MAV_RESULT_ACCEPTED


def param_set(m, name, value):
    m.mav.param_set_send(m.target_system, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
    pv = recv(m, "PARAM_VALUE", 5.0, lambda p: p.param_id == name)
    assert pv is not None, f"no PARAM_VALUE for {name}"
    return pv.param_value


def override(m, ch1=65535, ch3=65535, ch4=65535):
    m.mav.rc_channels_override_send(
        m.target_system, 1, ch1, 65535, ch3, ch4, 65535, 65535, 65535, 65535
    )


def test_pymavlink_heartbeat_fields(sim_factory):
    sim = sim_factory(boats=2)
    for boat in sim.boats:
        m = connect(boat)
        hb = recv(m, "HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (boat.sysid, 1)
        assert hb.type == mav.MAV_TYPE_SURFACE_BOAT
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == 0  # Rover MANUAL
        assert hb.system_status == mav.MAV_STATE_ACTIVE
        assert hb.mavlink_version == 3
        assert m.flightmode == "MANUAL"
        # 1 Hz on wall time at speedup 1: count over 3.5 s.
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 3.5:
            if recv(m, "HEARTBEAT", 0.2):
                n += 1
        assert 3 <= n <= 4, f"{n} heartbeats in 3.5 s"


def test_pymavlink_param_list_complete_and_set_sticks(sim_factory):
    sim = sim_factory()
    m = connect(sim.boats[0])
    m.mav.param_request_list_send(m.target_system, 1)
    seen = {}
    count = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (count is None or len(seen) < count):
        p = recv(m, "PARAM_VALUE", 1.0)
        if p is None:
            continue
        count = p.param_count
        seen[p.param_index] = (p.param_id, p.param_value)
    assert count is not None and sorted(seen) == list(range(count)), seen
    names = {name: v for name, v in seen.values()}
    required = [
        "SYSID_THISMAV", "SYSID_MYGCS", "FRAME_CLASS", "FRAME_TYPE", "RC_OVERRIDE_TIME",
        "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_ACTION", "GUID_TIMEOUT",
        "RC1_MIN", "RC1_MAX", "RC1_TRIM", "RC3_MIN", "RC3_MAX", "RC3_TRIM",
        "RC4_MIN", "RC4_MAX", "RC4_TRIM", "SIM_TAU_MAX_X", "SIM_TAU_MAX_Y", "SIM_TAU_MAX_N",
    ]
    missing = [n for n in required if n not in names]
    assert not missing, missing
    assert names["SYSID_THISMAV"] == 1 and names["FRAME_CLASS"] == 2 and names["SYSID_MYGCS"] == 255
    assert names["SIM_TAU_MAX_X"] == pytest.approx(2.0)
    assert param_set(m, "RC_OVERRIDE_TIME", 1.5) == pytest.approx(1.5)
    m.mav.param_request_read_send(m.target_system, 1, b"RC_OVERRIDE_TIME", -1)
    pv = recv(m, "PARAM_VALUE", 5.0, lambda p: p.param_id == "RC_OVERRIDE_TIME")
    assert pv.param_value == pytest.approx(1.5)


def test_pymavlink_arm_mode_and_command_acks(sim_factory):
    sim = sim_factory()
    m = connect(sim.boats[0])
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    # ArduPilot addresses the ACK to the requester (extension fields).
    ack = m.messages["COMMAND_ACK"]
    assert (ack.target_system, ack.target_component) == (GCS_SYSID, 190)
    assert recv(m, "HEARTBEAT", 5, lambda h: h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert command(m, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15) == mav.MAV_RESULT_ACCEPTED
    assert recv(m, "HEARTBEAT", 5, lambda h: h.custom_mode == 15)
    # SET_MODE message: ArduPilot acknowledges it with COMMAND_ACK command 11.
    m.mav.set_mode_send(m.target_system, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    ack = recv(m, "COMMAND_ACK", 5, lambda a: a.command == 11)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    assert recv(m, "HEARTBEAT", 5, lambda h: h.custom_mode == 4 and h.system_status == mav.MAV_STATE_STANDBY)
    # A Rover mode the simulator does not implement (AUTO 10): denied, with a reason.
    assert command(m, mav.MAV_CMD_DO_SET_MODE, 1, 10) == mav.MAV_RESULT_DENIED
    # (it came before the ACK; pymavlink keeps the last message of each type)
    st = m.messages.get("STATUSTEXT")
    assert st is not None and "Auto" in st.text, st
    # Unknown commands: UNSUPPORTED, also numbers the dialect does not know.
    assert command(m, mav.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mav.MAV_RESULT_UNSUPPORTED
    assert command(m, 64999, 1) == mav.MAV_RESULT_UNSUPPORTED
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_ACCEPTED
    assert recv(m, "HEARTBEAT", 5, lambda h: not h.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    # Mission protocol: an empty mission.
    m.mav.mission_request_list_send(m.target_system, 1)
    mc = recv(m, "MISSION_COUNT", 5)
    assert mc is not None and mc.count == 0


def drive(m, duration_s, **channels):
    """Arm, send an RC override at 20 Hz (wall) for `duration_s` of vehicle time; return the
    pose (x, y, yaw) before and after, and the last yaw rate."""
    set_interval(m, 32, 50_000)  # LOCAL_POSITION_NED
    set_interval(m, 30, 50_000)  # ATTITUDE
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    p0 = recv(m, "LOCAL_POSITION_NED")
    a0 = recv(m, "ATTITUDE")
    t_end = p0.time_boot_ms + duration_s * 1000
    last_p, last_a = p0, a0
    next_send = 0.0
    deadline = time.monotonic() + duration_s * 5 + 10
    while last_p.time_boot_ms < t_end and time.monotonic() < deadline:
        if time.monotonic() >= next_send:
            override(m, **channels)
            next_send = time.monotonic() + 0.05
        msg = m.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=True, timeout=0.05)
        if msg is None or msg.get_srcSystem() != m.target_system:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            last_p = msg
        else:
            last_a = msg
    assert last_p.time_boot_ms >= t_end, "vehicle time did not advance"
    return (p0.x, p0.y, a0.yaw), (last_p.x, last_p.y, last_a.yaw), last_a.yawspeed


def body_displacement(before, after):
    dn, de = after[0] - before[0], after[1] - before[1]
    psi = before[2]
    fwd = dn * math.cos(psi) + de * math.sin(psi)
    stbd = -dn * math.sin(psi) + de * math.cos(psi)
    return fwd, stbd


def test_pymavlink_rc_override_ch3_ch4_ch1_move_forward_starboard_clockwise(sim_factory):
    sim = sim_factory("--speedup", "4", boats=3)
    b1, b2, b3 = sim.boats
    # ch3 high: surge forward
    before, after, _ = drive(connect(b1), 4.0, ch3=1900)
    fwd, stbd = body_displacement(before, after)
    print(f"ch3 1900 for 4 s: forward {fwd:.3f} m, starboard {stbd:.3f} m")
    assert fwd > 0.3 and abs(stbd) < 0.2 * fwd, (fwd, stbd)
    # ch4 high: sway to starboard (omni FRAME_TYPE)
    before, after, _ = drive(connect(b2), 4.0, ch4=1900)
    fwd, stbd = body_displacement(before, after)
    print(f"ch4 1900 for 4 s: forward {fwd:.3f} m, starboard {stbd:.3f} m")
    assert stbd > 0.2 and abs(fwd) < 0.5 * stbd, (fwd, stbd)
    # ch1 high: yaw clockwise (heading grows in NED), without going anywhere much
    before, after, r = drive(connect(b3), 2.0, ch1=1900)
    dyaw = math.atan2(math.sin(after[2] - before[2]), math.cos(after[2] - before[2]))
    print(f"ch1 1900 for 2 s: yaw change {dyaw:.3f} rad, r {r:.3f} rad/s")
    assert dyaw > 0.3 and r > 0.1, (dyaw, r)
    fwd, stbd = body_displacement(before, after)
    assert math.hypot(fwd, stbd) < 0.1


def test_pymavlink_rc_override_stops_after_rc_override_time(sim_factory):
    sim = sim_factory()
    m = connect(sim.boats[0])
    assert param_set(m, "RC_OVERRIDE_TIME", 1.0) == pytest.approx(1.0)
    set_interval(m, 65, 20_000)  # RC_CHANNELS at 50 Hz
    set_interval(m, 36, 20_000)  # SERVO_OUTPUT_RAW
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    last_sent_vehicle_ms = None
    t_stop = time.monotonic() + 1.5
    latest_ms = 0
    while time.monotonic() < t_stop:
        # The newest vehicle time seen just before each send: drain what has arrived.
        while (msg := m.recv_match(type="RC_CHANNELS", blocking=False)) is not None:
            if msg.get_srcSystem() == m.target_system:
                latest_ms = max(latest_ms, msg.time_boot_ms)
        override(m, ch3=1900)
        last_sent_vehicle_ms = latest_ms
        time.sleep(0.03)
    # the override is active while it is being sent ...
    on = recv(m, "RC_CHANNELS", 1, lambda c: c.chan3_raw == 1900)
    assert on is not None
    # ... and released RC_OVERRIDE_TIME after the last one
    off = recv(m, "RC_CHANNELS", 5, lambda c: c.chan3_raw == 0)
    assert off is not None, "override never expired"
    delay_s = (off.time_boot_ms - last_sent_vehicle_ms) / 1000
    print(f"override released {delay_s:.3f} s (vehicle) after the last one, RC_OVERRIDE_TIME 1.0")
    assert 0.9 <= delay_s <= 1.25, delay_s
    # the thruster follows (MOT_SLEWRATE 100 %/s brings it back to trim within 1 s)
    servo = recv(m, "SERVO_OUTPUT_RAW", 3, lambda s: s.servo3_raw == 1500)
    assert servo is not None and servo.time_usec / 1e6 - off.time_boot_ms / 1e3 < 1.1


def test_pymavlink_override_from_another_sysid_ignored(sim_factory):
    sim = sim_factory("--speedup", "4")
    boat = sim.boats[0]
    gcs = connect(boat)
    other = connect(boat, source_system=77)
    set_interval(gcs, 36, 50_000)
    set_interval(gcs, 32, 50_000)
    assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    p0 = recv(gcs, "LOCAL_POSITION_NED")
    t_end = p0.time_boot_ms + 3000
    servo_max = 1500
    p = p0
    while p.time_boot_ms < t_end:
        override(other, ch3=1900, ch4=1900, ch1=1900)
        s = recv(gcs, "SERVO_OUTPUT_RAW", 0.05)
        if s:
            servo_max = max(servo_max, s.servo1_raw, s.servo3_raw, s.servo4_raw)
        p = recv(gcs, "LOCAL_POSITION_NED", 0.05) or p
    assert servo_max == 1500
    assert math.hypot(p.x - p0.x, p.y - p0.y) < 0.01
    # Once SYSID_MYGCS names that sender, the same override drives the boat.
    assert param_set(gcs, "SYSID_MYGCS", 77) == 77
    s = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        override(other, ch3=1900)
        s = recv(gcs, "SERVO_OUTPUT_RAW", 0.05, lambda s: s.servo3_raw > 1700)
        if s:
            break
    assert s is not None


def test_pymavlink_message_interval_change_measured(sim_factory):
    sim = sim_factory()
    m = connect(sim.boats[0])

    def rate(duration_s):
        first = last = None
        n = 0
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            a = recv(m, "ATTITUDE", 0.1)
            if a:
                n += 1
                first = first if first is not None else a.time_boot_ms
                last = a.time_boot_ms
        return (n - 1) / ((last - first) / 1000) if n > 1 else 0.0

    before = rate(3.5)
    set_interval(m, 30, 100_000)
    after = rate(2.0)
    print(f"ATTITUDE {before:.3f} Hz by default, {after:.3f} Hz at interval 100 ms")
    assert before == pytest.approx(1.0, abs=0.05)
    assert after == pytest.approx(10.0, abs=0.3)
    m.mav.command_long_send(m.target_system, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30, 0, 0, 0, 0, 0, 0)
    mi = recv(m, "MESSAGE_INTERVAL", 5, lambda x: x.message_id == 30)
    assert mi is not None and mi.interval_us == 100_000


def run_lockstep(sim_factory, steps):
    sim = sim_factory("--lockstep", "--lockstep-step-ms", "20")
    m = connect(sim.boats[0])
    set_interval(m, 32, 20_000)
    assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    times = []
    p = None
    for k in range(1, steps + 1):
        override(m, ch3=1900, ch1=1600)
        p = recv(m, "LOCAL_POSITION_NED", 5, lambda q, k=k: q.time_boot_ms >= 20 * k)
        assert p is not None, f"no telemetry after setpoint {k}"
        times.append(p.time_boot_ms)
    return m, times, p


def test_pymavlink_lockstep_advances_one_quantum_per_setpoint(sim_factory):
    m, times, p = run_lockstep(sim_factory, 50)
    assert times == [20 * k for k in range(1, 51)]
    # no setpoints: time stands still, heartbeats still come on wall time
    assert recv(m, "HEARTBEAT", 3) is not None
    assert recv(m, "LOCAL_POSITION_NED", 1.5, lambda q: q.time_boot_ms > 1000) is None
    # deterministic: a second simulator given the same setpoints is in the same place
    _, _, p2 = run_lockstep(sim_factory, 50)
    assert (p2.x, p2.y, p2.vx, p2.vy) == (p.x, p.y, p.vx, p.vy)
    assert p.x != 0.0
