"""Fixtures for the third-party client tests: a flotilla-sim on free ports, stopped after.

The simulator binary is REPO/target/debug/flotilla-sim (built by `cargo build --workspace
--bins`); FLOTILLA_SIM_BIN overrides it. With `--listen 127.0.0.1:0` each boat binds an
ephemeral port and the simulator prints `boat K sysid S udp HOST:PORT` per boat on stdout.
"""

import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SIM_BIN = Path(os.environ.get("FLOTILLA_SIM_BIN", REPO / "target" / "debug" / "flotilla-sim"))
START_DEADLINE_S = 15.0


@dataclass
class Boat:
    index: int
    sysid: int
    host: str
    port: int

    @property
    def addr(self) -> str:
        return f"{self.host}:{self.port}"


@dataclass
class Sim:
    proc: subprocess.Popen
    boats: list
    stderr_lines: list = field(default_factory=list)

    def boat(self, sysid: int) -> Boat:
        return next(b for b in self.boats if b.sysid == sysid)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


def start_sim(*args: str, boats: int = 1) -> Sim:
    if not SIM_BIN.exists():
        pytest.fail(f"{SIM_BIN} not built: run `cargo build --workspace --bins`")
    cmd = [str(SIM_BIN), "--boats", str(boats), "--listen", "127.0.0.1:0", *args]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "info")},
    )
    sim = Sim(proc=proc, boats=[])
    lines = []

    def read_stdout():
        for line in proc.stdout:
            lines.append(line.strip())

    def read_stderr():
        for line in proc.stderr:
            sim.stderr_lines.append(line.rstrip())

    threading.Thread(target=read_stdout, daemon=True).start()
    threading.Thread(target=read_stderr, daemon=True).start()
    deadline = time.monotonic() + START_DEADLINE_S
    while time.monotonic() < deadline:
        found = [l for l in lines if l.startswith("boat ")]
        if len(found) >= boats:
            for l in found[:boats]:
                # boat K sysid S udp HOST:PORT
                parts = l.split()
                host, port = parts[5].rsplit(":", 1)
                sim.boats.append(Boat(int(parts[1]), int(parts[3]), host, int(port)))
            return sim
        if proc.poll() is not None:
            break
        time.sleep(0.02)
    sim.stop()
    pytest.fail(f"flotilla-sim did not start: stdout={lines} stderr={sim.stderr_lines[-20:]}")


@pytest.fixture
def sim_factory():
    """Call with (args..., boats=N); every simulator started is stopped after the test,
    and must exit with status 0 (a clean stop)."""
    started = []

    def factory(*args, boats=1):
        s = start_sim(*args, boats=boats)
        started.append(s)
        return s

    yield factory
    for s in started:
        rc = s.stop()
        assert rc == 0, f"flotilla-sim exited {rc}: {s.stderr_lines[-20:]}"


def wait_for(predicate, timeout_s: float, step_s: float = 0.02):
    """Poll `predicate` until it returns a truthy value or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        time.sleep(step_s)
    return predicate()
