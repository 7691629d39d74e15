"""The running ``mavswarm mission``: its options, its processes (each started and stopped by
PID, its output in ``<name>.log``) and what each node writes in the run directory, read back
as the mission goes (:class:`Mission`); which agent events are failsafes."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sitl.connectivity import ConnectivitySetup
from sitl.kit import Kit
from sitl.rates import RatesSetup
from sitl.scenario import Scenario

log = logging.getLogger(__name__)


#: Agent events that are failsafes (``onboard.agent`` state changes and their causes).
FAILSAFE_STATES = ("link_lost", "no_autopilot", "pilot")


AT_END = ("hold", "land")


class MissionError(RuntimeError):
    """The mission could not start (named process, what it said)."""


@dataclass
class MissionOptions:
    """What ``mavswarm mission`` takes besides the scenario."""

    autopilot: str = "sim"                 # "sim" or "arducopter"
    ardupilot_bin: str | None = None
    personality: str | None = None         # the simulated vehicles' (None: the scenario's)
    speedup: float = 1.0
    periods: int | None = None             # default: the scenario's
    lead_s: float = 30.0                   # bring-up: agents started -> period 0 (vehicle s)
    start_wall_s: float = 8.0              # and the processes' own start, host seconds
    at_end: str = "hold"
    live: bool | None = None               # the rich view (None: when stdout is a terminal)
    transient: int = 0                     # periods left out of the per-seed gain figures
    python: str = sys.executable


@dataclass
class Proc:
    """One process of the mission and its log file."""

    name: str
    popen: subprocess.Popen
    log_path: Path
    exited_at: float | None = None

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text()[-n:]
        except OSError:
            return ""

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int | None:
        """Signal it (by PID), wait, kill it if it does not stop."""
        p = self.popen
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("mission: %s (pid %d) did not stop in %.0f s: killed", self.name,
                            p.pid, timeout)
                p.kill()
                p.wait(5.0)
        return p.returncode


@dataclass
class Mission:
    """A running mission: its processes and files."""

    sc: Scenario
    setup: ConnectivitySetup | RatesSetup
    out: Path
    opts: MissionOptions
    procs: dict[str, Proc] = field(default_factory=dict)
    kit: Kit | None = None
    endpoints: dict[str, Any] = field(default_factory=dict)
    deaths: dict[int, dict[str, Any]] = field(default_factory=dict)
    landed: dict[int, bool] = field(default_factory=dict)
    #: host Unix time of period 0's start, and a period in host seconds
    host_start: float = 0.0
    period_wall: float = 0.0
    #: rate mode: (host time, bytes delivered at the destination per source), as the live
    #: view sampled the destination agent's status.json
    flow_samples: list[tuple[float, dict[int, int]]] = field(default_factory=list)
    #: host times: launched, and every agent told to stop
    launched_at: float = field(default_factory=time.time)
    stopped_at: float | None = None
    #: the ground station's exit status, if it exited before the end
    gcs_exit: dict[str, int | None] = field(default_factory=dict)

    def wall_s(self) -> float:
        """Host seconds from the launch to the stop."""
        return (self.stopped_at or time.time()) - self.launched_at

    @property
    def rates(self) -> bool:
        """A rate mission (Section V): the ground station plans, the agents carry flows."""
        return isinstance(self.setup, RatesSetup)

    def sim_unix(self, timeout_s: float = 90.0) -> tuple[float, float]:
        """(the vehicles' Unix time, host Unix time) at one moment: from the harness's clock
        for simulated vehicles, from a vehicle's SYSTEM_TIME for real SITL."""
        c = self.endpoints.get("clock")
        if c and c.get("unix0") is not None:
            w = time.time()
            return c["unix0"] + c["speedup"] * (w - c["unix0"]), w
        from pymavlink import mavutil

        v = next(v for v in self.endpoints["vehicles"] if v.get("udp"))
        conn = mavutil.mavlink_connection(v["udp"], source_system=255, source_component=190)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                conn.mav.heartbeat_send(6, 8, 0, 0, 0)
                msg = conn.recv_match(type="SYSTEM_TIME", blocking=True, timeout=1.0)
                if msg is not None and msg.time_unix_usec > 0:
                    return msg.time_unix_usec * 1e-6, time.time()
        finally:
            conn.close()
        raise MissionError(f"vehicle {v['id']} sent no SYSTEM_TIME with a Unix time in "
                           f"{timeout_s:.0f} s (no GPS time yet?)")

    def start(self, name: str, args: list[str], cwd: Path | None = None) -> Proc:
        logf = self.out / f"{name}.log"
        with logf.open("w") as f:
            p = subprocess.Popen([self.opts.python, "-m", "sitl.cli", *args], stdout=f,
                                 stderr=subprocess.STDOUT, cwd=cwd,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = Proc(name, p, logf)
        return self.procs[name]

    def wait_file(self, proc: Proc, path: Path, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            with contextlib.suppress(OSError, ValueError):
                return json.loads(path.read_text())
            if not proc.alive():
                raise MissionError(f"{proc.name} exited ({proc.popen.returncode}) before "
                                   f"writing {path.name}:\n{proc.tail()}")
            if time.monotonic() > deadline:
                raise MissionError(f"{proc.name}: no {path.name} after {timeout:.0f} s:\n"
                                   f"{proc.tail()}")
            time.sleep(0.1)

    @property
    def agent_ids(self) -> list[int]:
        return [v.id for v in self.sc.vehicles]

    def agent_dir(self, vid: int) -> Path:
        return self.out / f"agent{vid}"

    def read(self, vid: int, name: str) -> Any:
        with contextlib.suppress(OSError, ValueError):
            return json.loads((self.agent_dir(vid) / name).read_text())
        return None


def failsafe_events(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """An agent's logged state changes into a failsafe state."""
    return [e for e in events if any(f"-> {s}" in e.get("kind", "") for s in FAILSAFE_STATES)]
