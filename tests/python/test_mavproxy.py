"""MAVProxy against flotilla-sim, run as a person would, on a pseudo-terminal: it detects the
boat, switches mode, arms, and shows the position."""

import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path


class Pty:
    def __init__(self, args, cwd):
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            args, stdin=slave, stdout=slave, stderr=slave, close_fds=True, cwd=cwd
        )
        os.close(slave)
        self.buf = ""

    def expect(self, pattern, timeout_s):
        """Wait until `pattern` (regex) appears after what was matched so far."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while True:
            m = rx.search(self.buf)
            if m:
                self.buf = self.buf[m.end():]
                return m
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            r, _, _ = select.select([self.master], [], [], min(left, 0.2))
            if r:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return None
                self.buf += data.decode(errors="replace")

    def send(self, line):
        os.write(self.master, (line + "\n").encode())

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        os.close(self.master)


def test_mavproxy_switches_mode_arms_and_shows_position(sim_factory, tmp_path):
    sim = sim_factory(boats=2)
    boat = sim.boat(2)
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    p = Pty(
        [sys.executable, str(mavproxy), f"--master=udpout:{boat.addr}", "--no-state",
         "--source-system=255"],
        cwd=tmp_path,
    )
    try:
        assert p.expect(r"Detected vehicle 2:1", 30), p.buf[-2000:]
        assert p.expect(r"MANUAL>", 15), p.buf[-2000:]
        p.send("mode GUIDED")
        assert p.expect(r"DO_SET_MODE: ACCEPTED", 15), p.buf[-2000:]
        assert p.expect(r"GUIDED>", 15), p.buf[-2000:]
        p.send("arm throttle")
        assert p.expect(r"COMPONENT_ARM_DISARM: ACCEPTED", 15), p.buf[-2000:]
        assert p.expect(r"ARMED", 15), p.buf[-2000:]
        p.send("status GLOBAL_POSITION_INT")
        m = p.expect(r"GLOBAL_POSITION_INT \{[^}]*lat : (-?\d+), lon : (-?\d+)", 15)
        assert m, p.buf[-2000:]
        lat, lon = int(m.group(1)), int(m.group(2))
        # boat 2 of the paper scenario: 0.7 m north, 1.0 m east of home
        assert abs(lat - (-353632620 + 63)) <= 2, lat
        assert abs(lon - (1491652370 + 110)) <= 2, lon
        p.send("mode HOLD")
        assert p.expect(r"HOLD>", 15), p.buf[-2000:]
        p.send("disarm")
        assert p.expect(r"DISARMED", 15), p.buf[-2000:]
    finally:
        p.close()
