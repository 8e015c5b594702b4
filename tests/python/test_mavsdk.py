"""MAVSDK (Python, v4 C bindings) against flotilla-sim: discovery of every boat, position,
attitude, armed state, flight mode, and arming / disarming through the Action plugin.

MAVSDK's own system id is 245, so it is not SYSID_MYGCS (255): ArduPilot gates only RC
override and MANUAL_CONTROL on that, never COMMAND_LONG, so Action works."""

import math
import time

from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.telemetry import FlightMode, Telemetry
from pymavlink import mavutil

from conftest import wait_for

HOME = (-35.363262, 149.165237)
PAPER_NED_M = [(1.4, 0.2), (0.7, 1.0), (-0.7, 1.0), (-1.3, -0.2), (-0.5, -1.5), (0.7, -1.5)]


def expected_latlon(north_m, east_m):
    # Small offsets: spherical approximation, good to a few mm at this range.
    r_n = 6_335_439.0 / (1 - 0.00669438 * math.sin(math.radians(HOME[0])) ** 2) ** 1.5
    r_e = 6_378_137.0 / math.sqrt(1 - 0.00669438 * math.sin(math.radians(HOME[0])) ** 2)
    lat = HOME[0] + math.degrees(north_m / r_n)
    lon = HOME[1] + math.degrees(east_m / (r_e * math.cos(math.radians(HOME[0]))))
    return lat, lon


def test_mavsdk_discovers_every_boat_and_reads_state_and_arms(sim_factory):
    sim = sim_factory(boats=6)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        for b in sim.boats:
            sdk.add_any_connection(f"udpout://{b.addr}")

        def all_found():
            systems = sdk.get_systems()
            ok = len(systems) == 6 and all(s.has_autopilot() and s.is_connected() for s in systems)
            return systems if ok else None

        systems = wait_for(all_found, 15.0, 0.1)
        assert systems, f"found {[s.get_system_id() for s in sdk.get_systems()]}"
        by_id = {s.get_system_id(): s for s in systems}
        assert sorted(by_id) == [1, 2, 3, 4, 5, 6]

        for sysid, system in sorted(by_id.items()):
            tel = Telemetry(system)
            pos = wait_for(lambda: (p := tel.position()) and not math.isnan(p.latitude_deg) and p, 10.0, 0.1)
            assert pos, f"boat {sysid}: no position"
            lat, lon = expected_latlon(*PAPER_NED_M[sysid - 1])
            # 1e-7 deg (GLOBAL_POSITION_INT's resolution) is about 1 cm.
            assert abs(pos.latitude_deg - lat) < 3e-7, (sysid, pos.latitude_deg, lat)
            assert abs(pos.longitude_deg - lon) < 3e-7, (sysid, pos.longitude_deg, lon)
            att = wait_for(lambda: (a := tel.attitude_euler()) and a.timestamp_us > 0 and a, 10.0, 0.1)
            assert abs(att.yaw_deg - 9.0) < 0.01, att  # heading pi/20
            assert tel.armed() is False
            assert tel.flight_mode() == FlightMode.MANUAL
            assert wait_for(lambda: tel.health().is_armable, 5.0, 0.1)

        # Arm and disarm boat 3 through Action; the others stay disarmed.
        system = by_id[3]
        tel, action = Telemetry(system), Action(system)
        action.arm()
        assert wait_for(lambda: tel.armed(), 5.0, 0.05)
        assert Telemetry(by_id[2]).armed() is False
        action.disarm()
        assert wait_for(lambda: not tel.armed(), 5.0, 0.05)

        # A mode change by another ground station shows in MAVSDK's flight mode.
        gcs = mavutil.mavlink_connection(f"udpout:{sim.boat(3).addr}", source_system=255)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        gcs.wait_heartbeat(timeout=5)
        gcs.mav.command_long_send(3, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)  # HOLD
        assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD, 5.0, 0.05)
    finally:
        sdk.destroy()
