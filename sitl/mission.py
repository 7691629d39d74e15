"""``mavswarm mission``: the whole swarm in real time from one scenario file.

One command does what a field team does by hand: it starts ``mavswarm sitl`` (simulated
ArduCopters, or real ArduPilot SITL, and one emulated SiK pair per radio link), writes the
scenario's field kit into the run directory (``sitl.kit``: every node's ``agent.toml``, the
swarm key, the seeded events, the wiring table), starts the event source
(``mavswarm events``) and one ``mavswarm agent`` process per node wired to its autopilot and
radio link ends, waits until every agent is ready, and lets the mission run its periods.
Each agent stays its own process, as on vehicles; this module only starts, watches and stops
them (by PID) and reads what they write.

Rate mode (a scenario with ``[rates]``, Section V, e.g. ``mission_rates_small``): the kit has
the ground station's ``gcs.toml`` too, and one ``mavswarm gcs`` process takes the event
source's place: every agent's events port is its ground link to the station (one loopback
port per agent), which collects the robots' ``x_hat``, projects them (25), sends plans and
routes, and announces the events on the same links.  The station follows the vehicles'
clock (``--clock``, the mast's spare port: its ``wait_s``, ``retry_s`` and heartbeat timeout
are the mission's seconds at any ``--speedup``).  The live view adds the flows, delivered
against demanded over the last period (the destination agent's data plane); the report is
``mavswarm sim rates``'s (``sitl.rates``' own report functions), from the agents' and the
station's records, the delivered rate per flow counted from the destination agent's radio
tlogs (each flow packet once) and checked against its data plane's own count.

Timeline: the kit's ``mission_start`` is on the vehicles' clock (SITL's ``--speedup`` runs it
faster than the host's), ``lead_s`` vehicle seconds for the bring-up (warm-up, arming,
takeoff, the flight to the start) plus ``start_wall_s`` host seconds for the processes to
start after the harness is up.  The mission ends after ``periods`` periods, or at Ctrl-C.
Then the agents are stopped (they stop commanding; ArduCopter in GUIDED holds its last
target), the vehicles are landed or left holding (``at_end``), the event source and the
harness are stopped, and the report is written.

The report (``report.txt``, ``report.json``, plots) has ``mavswarm sim connectivity``'s form,
from the agents' own records (each agent's ``metrics.json``): the windowed cost, the minimum
link gain (the scenario's channel at the recorded positions, as the simulated radios drew
it; and the agents' own filtered gains), the link lengths, Floodmin's completeness, the
failsafes each agent logged, and the oracle on the same events for reference.  An agent
that exits before the end is named, with its last period.

Run directory: ``sitl/`` (the harness: its tlogs, ``endpoints.json``, ``harness.json``),
``kit/`` (the field kit), ``events/`` (the event source) or, in rate mode, ``gcs/`` (the
ground station's run directory: plans, records, tlogs, ``announced.json``), ``agent<id>/``
(each agent's tlogs, metrics, events, status), ``*.log`` (each process's output), and the
report (in rate mode also ``metrics.json``/``.csv``, ``agents.json``, ``rates.png``,
``fig3a.png``, ``fig3b.png``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from onboard.agent import PeriodRecord
from sitl.connectivity import (
    ConnectivitySetup,
    draw_events,
    report_plots,
    run_oracle,
    seed_figures,
    seed_result,
    trajectory,
    worst_seed_plots,
)
from sitl.kit import Kit, agent_command, gcs_command, is_rates, write_kit
from sitl.rates import RatesSetup, rates_report
from sitl.scenario import Scenario, load_scenario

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


def _harness_args(sc_path: Path, m: Mission) -> list[str]:
    o = m.opts
    args = ["sitl", str(sc_path), "--out", str(m.out / "sitl"), "--endpoints",
            str(m.out / "sitl" / "endpoints.json"), "--tcp-base", "0", "--udp-base", "0",
            "--link-base", "0", "--speedup", f"{o.speedup:g}", "--autopilot", o.autopilot]
    if o.autopilot == "arducopter" and o.ardupilot_bin:
        args += ["--ardupilot-bin", o.ardupilot_bin]
    if o.personality:
        args += ["--personality", o.personality]
    return args


def launch(sc_path: Path, out: Path, opts: MissionOptions) -> Mission:
    """Start the harness, the event source and every agent; returns the running mission."""
    if opts.at_end not in AT_END:
        raise MissionError(f"at_end must be one of {AT_END}, got {opts.at_end!r}")
    if not opts.speedup > 0:
        raise MissionError("the speed-up must be positive")
    sc = load_scenario(sc_path)
    if opts.personality:
        sc = dataclasses.replace(sc, personality=opts.personality)
    setup: ConnectivitySetup | RatesSetup = RatesSetup.from_scenario(sc, opts.periods) \
        if is_rates(sc) else ConnectivitySetup.from_scenario(sc, opts.periods)
    out.mkdir(parents=True, exist_ok=True)
    m = Mission(sc, setup, out, opts)
    try:
        h = m.start("sitl", _harness_args(sc_path, m))
        m.endpoints = m.wait_file(h, out / "sitl" / "endpoints.json",
                                  180.0 if opts.autopilot == "arducopter" else 60.0)
        kit_dir = out / "kit"
        # Period 0 starts lead_s (the vehicles' seconds) after the agents start, on the
        # vehicles' clock; the event source runs on this computer's, so it gets the same
        # moment in host time.
        sim_now, host_now = m.sim_unix()
        # (the processes take host seconds to start, which a speed-up makes more vehicle
        # seconds: both are in the lead)
        lead = opts.lead_s + opts.start_wall_s * opts.speedup
        mission_start = sim_now + lead
        period_s = setup.timing.period_s
        m.host_start = host_now + lead / opts.speedup
        m.period_wall = period_s / opts.speedup
        kit_dir.mkdir(parents=True, exist_ok=True)
        if m.rates:
            m.kit = _start_gcs(m, kit_dir, mission_start)
        else:
            m.kit = _start_events(m, kit_dir, mission_start)
        for row in m.kit.wiring:
            vid = row["id"]
            m.start(f"agent{vid}", agent_command(row, m.kit.agents[vid], m.agent_dir(vid)))
        return m
    except BaseException:
        shutdown(m)
        raise


def _start_gcs(m: Mission, kit_dir: Path, mission_start: float) -> Kit:
    """Rate mode: the ground station, on free loopback ports, one per agent; it announces
    the events too (an agent has one events port, and in rate mode that is its ground
    link).  The kit is written once with port 0 everywhere, then again with the ports the
    station got (its ``gcs.json``)."""
    sc, setup = m.sc, m.setup
    ids = m.agent_ids
    kit = write_kit(sc, kit_dir, mission_start, setup.periods, setup, m.endpoints,
                    events={vid: "udpout:127.0.0.1:0" for vid in ids},
                    ground={vid: "udpin:127.0.0.1:0" for vid in ids})
    g = m.start("gcs", gcs_command(kit, m.out / "gcs"))
    ports = m.wait_file(g, m.out / "gcs" / "gcs.json", 30.0)["ports"]
    local = {vid: ports[f"agent{vid}"]["local"] for vid in ids}
    if not all(local.values()):
        raise MissionError(f"gcs: a ground port did not open: {ports}\n{g.tail()}")
    return write_kit(sc, kit_dir, mission_start, setup.periods, setup, m.endpoints,
                     events={vid: f"udpout:{a}" for vid, a in local.items()},
                     ground={vid: f"udpin:{a}" for vid, a in local.items()})


def _start_events(m: Mission, kit_dir: Path, mission_start: float) -> Kit:
    """Connectivity mode: the event source (``mavswarm events``) on this computer's clock."""
    sc, setup, opts, out = m.sc, m.setup, m.opts, m.out
    period_s = setup.timing.period_s
    # The event source needs the key and the schedule before the agents' wiring can name
    # its port: the kit is written once without it, then again with it.
    kit = write_kit(sc, kit_dir, mission_start, setup.periods, setup, m.endpoints)
    ev = m.start("events", [
        "events", "--schedule", str(kit.events), "--mission-start", repr(m.host_start),
        "--period", repr(m.period_wall), "--periods", str(setup.periods),
        "--listen", "udpin:127.0.0.1:0", "--key", str(kit.key),
        "--lead", f"{min(3.0, 0.5 * period_s) / opts.speedup:g}",
        "--out", str(out / "events")])
    addr = m.wait_file(ev, out / "events" / "events_service.json", 30.0)["agents"]
    events_conn = "udpout:" + addr.split(":", 1)[1]
    return write_kit(sc, kit_dir, mission_start, setup.periods, setup, m.endpoints,
                     events={vid: events_conn for vid in m.agent_ids})


def _failsafes(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """An agent's logged state changes into a failsafe state."""
    return [e for e in events if any(f"-> {s}" in e.get("kind", "") for s in FAILSAFE_STATES)]


def _rows(m: Mission) -> list[dict[str, Any]]:
    """What the live view shows of each agent (from its status.json and metrics.json)."""
    rows = []
    for vid in m.agent_ids:
        st = m.read(vid, "status.json") or {}
        recs = m.read(vid, "metrics.json") or []
        evs = m.read(vid, "events.json") or []
        last = recs[-1] if recs else None
        gains = [g for lk in (last or {}).get("links", {}).values() for g in lk.values()
                 if isinstance(g, int | float)] if last else []
        proc = m.procs.get(f"agent{vid}")
        rows.append({
            "id": vid, "alive": proc is not None and proc.alive(),
            "state": st.get("state", "starting"), "periods": len(recs),
            "k": last["k"] if last else None,
            "position": st.get("position"), "rel_alt": st.get("rel_alt"),
            "min_gain_db": min(gains) if gains else None,
            "floodmin": None if last is None else last["floodmin_complete"],
            "failsafes": len(_failsafes(evs)),
        })
    return rows


def _view(m: Mission, now: float) -> Any:
    from rich.table import Table

    k = math.floor((now - m.host_start) / m.period_wall)
    title = (f"mavswarm mission {m.sc.name}: " +
             (f"period {k} of {m.setup.periods}" if k >= 0 else
              f"bring-up, period 0 in {m.host_start - now:.0f} s")
             + f" (speed-up {m.opts.speedup:g})")
    t = Table(title=title)
    for col in ("agent", "state", "periods", "east, north (m)", "alt (m)", "min gain (dB)",
                "Floodmin", "failsafes"):
        t.add_column(col)
    rows = _rows(m)
    for r in rows:
        pos = r["position"]
        t.add_row(str(r["id"]) + ("" if r["alive"] else " (exited)"), r["state"],
                  str(r["periods"]),
                  "-" if pos is None else f"{pos[0]:.1f}, {pos[1]:.1f}",
                  "-" if r["rel_alt"] is None else f"{r['rel_alt']:.1f}",
                  "-" if r["min_gain_db"] is None else f"{r['min_gain_db']:.1f}",
                  "-" if r["floodmin"] is None else ("complete" if r["floodmin"] else "no"),
                  str(r["failsafes"]))
    if not m.rates:
        return t
    from rich.console import Group

    f = Table(title=f"flows to node {m.setup.dest}, over the last period (rate units)")
    for col in ("from", "demanded", "delivered", "planned (station)"):
        f.add_column(col)
    planned = _planned(m)
    got = flow_rates(m)
    for src, a in sorted(_demand(m).items()):
        d = got.get(src)
        f.add_row(str(src), f"{a:g}", "-" if d is None else f"{d:.2f}",
                  "-" if planned is None else f"{planned:.2f} (all)")
    return Group(t, f)


def _demand(m: Mission) -> dict[int, float]:
    """Each source's a_i (rate mode)."""
    assert m.kit is not None and m.kit.gcs_config is not None
    return dict(m.kit.gcs_config.request.flows[0].demand)


def _planned(m: Mission) -> float | None:
    """The flow the station's last projection planned into the destination (gcs status)."""
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError, IndexError):
        st = json.loads((m.out / "gcs" / "status.json").read_text())
        return float(st["plan"]["flows"][0]["planned_in"])
    return None


def sample_flows(m: Mission, now: float) -> None:
    """Note what the destination agent's data plane has delivered so far (its status.json)."""
    assert isinstance(m.setup, RatesSetup)
    dest = m.setup.dest
    st = m.read(dest, "status.json") or {}
    here = ((st.get("data") or {}).get("delivered") or {}).get(str(dest), {})
    m.flow_samples.append((now, {int(s): int(v["bytes"]) for s, v in here.items()}))
    # an hour of samples at most (the view looks one period back)
    del m.flow_samples[:-7200]


def flow_rates(m: Mission) -> dict[int, float]:
    """Delivered rate units per source over the last period (host time), from the samples."""
    assert isinstance(m.setup, RatesSetup)
    if len(m.flow_samples) < 2:
        return {}
    t1, b1 = m.flow_samples[-1]
    t0, b0 = next(((t, b) for t, b in reversed(m.flow_samples) if t1 - t >= m.period_wall),
                  m.flow_samples[0])
    if t1 <= t0:
        return {}
    vehicle_s = (t1 - t0) * m.opts.speedup
    unit = m.setup.bytes_per_unit
    return {src: (b1.get(src, 0) - b0.get(src, 0)) / vehicle_s / unit for src in _demand(m)}


def watch(m: Mission, stop: list[int] | None = None) -> None:
    """Until every agent has run the mission's periods, the mission's time is up, or
    ``stop`` gets an entry (Ctrl-C).  Agents that exit early are noted in ``m.deaths``."""
    # the last period's final move (to the new iterate) is part of it
    t_end = m.host_start + m.setup.periods * m.period_wall + 2.0
    live = m.opts.live if m.opts.live is not None else sys.stdout.isatty()
    ctx: Any = contextlib.nullcontext()
    if live:
        from rich.live import Live
        ctx = Live(_view(m, time.time()), refresh_per_second=2)
    stop = stop if stop is not None else []
    with ctx as view:
        while not stop:
            now = time.time()
            for vid in m.agent_ids:
                p = m.procs[f"agent{vid}"]
                if not p.alive() and vid not in m.deaths:
                    recs = m.read(vid, "metrics.json") or []
                    m.deaths[vid] = {"returncode": p.popen.returncode, "unix": now,
                                     "last_period": recs[-1]["k"] if recs else None}
                    log.warning("mission: agent %d exited (%s) after %d periods", vid,
                                p.popen.returncode, len(recs))
            if not m.procs["sitl"].alive():
                log.error("mission: the harness exited:\n%s", m.procs["sitl"].tail())
                break
            g = m.procs.get("gcs")
            if g is not None and not g.alive() and "gcs" not in m.gcs_exit:
                m.gcs_exit["gcs"] = g.popen.returncode
                log.error("mission: the ground station exited (%s):\n%s", g.popen.returncode,
                          g.tail())
            if m.rates:
                sample_flows(m, now)
            done = all(len(m.read(vid, "metrics.json") or []) >= m.setup.periods
                       for vid in m.agent_ids if vid not in m.deaths)
            # (rate mode: the flows of the last period are counted to its end)
            if now >= t_end or (done and now >= m.host_start and
                                (not m.rates or now >= t_end - 2.0)):
                break
            if view is not None:
                view.update(_view(m, now))
            time.sleep(0.5)


def land(m: Mission, timeout_s: float = 60.0) -> dict[int, bool]:
    """Land every robot through a port the agents do not use (ArduCopter: the harness's GCS
    port, LAND mode; PX4: SERIAL1, MAV_CMD_NAV_LAND, since its UDP port is the agent's);
    whether each disarmed."""
    from pymavlink import mavutil

    from sitl.vehicle_params import LAND

    landed: dict[int, bool] = {}
    for v in m.endpoints.get("vehicles", []):
        px4 = v.get("personality") == "px4"
        conn = v.get("serial1") if px4 else v.get("udp")
        if v.get("fixed") or not conn:
            continue
        c = mavutil.mavlink_connection(conn, source_system=255, source_component=190)
        try:
            deadline = time.monotonic() + timeout_s / m.opts.speedup
            sent = 0.0
            landed[v["id"]] = False
            while time.monotonic() < deadline:
                if time.monotonic() - sent > 1.0:
                    c.mav.heartbeat_send(6, 8, 0, 0, 0)
                    if px4:
                        c.mav.command_long_send(v["sysid"], 1, mavutil.mavlink.MAV_CMD_NAV_LAND,
                                                0, 0, 0, 0, 0, 0, 0, 0)
                    else:
                        c.mav.set_mode_send(v["sysid"], 1, LAND)
                    sent = time.monotonic()
                hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if hb is not None and hb.get_srcSystem() == v["sysid"] and \
                        (px4 or hb.custom_mode == LAND) and not hb.base_mode & 128 \
                        and sent > 0:
                    landed[v["id"]] = True
                    break
        finally:
            c.close()
    return landed


def shutdown(m: Mission) -> dict[str, int | None]:
    """Stop every process: agents first (they stop commanding), then the event source, the
    landing if asked, and the harness last.  Exit codes by process name."""
    codes: dict[str, int | None] = {}
    m.stopped_at = time.time()
    for name, p in m.procs.items():
        if name.startswith("agent"):
            codes[name] = p.stop()
    for name in ("gcs", "events"):
        if name in m.procs:
            codes[name] = m.procs[name].stop()
    if m.opts.at_end == "land" and "sitl" in m.procs and m.procs["sitl"].alive():
        m.landed = land(m)
    if "sitl" in m.procs:
        codes["sitl"] = m.procs["sitl"].stop(timeout=30.0)
    return codes


def _recorded(m: Mission) -> dict[int, Any]:
    """Each agent's records of the mission's periods, read back from its metrics.json, as
    the report's agents (a period begun after the last one, before the stop, is left out)."""
    out = {}
    for v in m.sc.vehicles:
        rows = m.read(v.id, "metrics.json") or []
        recs = [PeriodRecord(**r) for r in rows if 0 <= r["k"] < m.setup.periods]
        out[v.id] = SimpleNamespace(cfg=SimpleNamespace(fixed=v.fixed), records=recs)
    return out


def delivered_at(tlogs: list[Path], dest: int, dest_sysid: int, times: list[float]
                 ) -> tuple[list[dict[int, int]], dict[int, int]]:
    """From the destination agent's radio tlogs: per source, the unique payload bytes that
    had arrived for ``dest`` by each of ``times`` (host Unix), and in all.

    A payload is one flow packet, ``(source, seq)``: a copy re-sent by a hop whose ack was
    lost counts once, as the agent's data plane counts it."""
    from pymavlink import mavutil

    from onboard.protocol import Data, ProtocolError, decode_tunnel

    first: dict[tuple[int, int], tuple[float, int]] = {}
    for path in tlogs:
        mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        try:
            while (msg := mlog.recv_match(type="TUNNEL")) is not None:
                if msg.get_srcSystem() == dest_sysid:
                    continue          # its own frames (acks) are in the same log
                try:
                    p = decode_tunnel(msg)
                except ProtocolError:
                    continue
                if isinstance(p, Data) and p.dest == dest:
                    key = (p.source, p.seq)
                    t = float(msg._timestamp)
                    if key not in first or t < first[key][0]:
                        first[key] = (t, len(p.body))
        finally:
            mlog.close()
    samples = [{} for _ in times]
    total: dict[int, int] = {}
    for (src, _), (t, n) in first.items():
        total[src] = total.get(src, 0) + n
        for i, b in enumerate(times):
            if t <= b:
                samples[i][src] = samples[i].get(src, 0) + n
    return samples, total


def _agent_record(m: Mission, vid: int, fixed: bool, periods: int) -> Any:
    """An agent as the fast simulator's rate report reads it, from the files it wrote."""
    rows = m.read(vid, "metrics.json") or []
    st = m.read(vid, "status.json") or {}
    data = st.get("data")
    return SimpleNamespace(
        cfg=SimpleNamespace(fixed=fixed),
        records=[PeriodRecord(**r) for r in rows if 0 <= r["k"] < periods],
        events=[(e.get("t"), e.get("kind", ""), e.get("detail", ""))
                for e in m.read(vid, "events.json") or []],
        counters=Counter(st.get("counters") or {}),
        data=None if data is None else SimpleNamespace(stats=lambda d=data: d))


def _station_record(m: Mission) -> Any:
    """The ground station as the rate report reads it: its projection records, the last
    feasible plan it made (the plan in force), its counters."""
    from groundstation.plan_io import read_plan

    d = m.out / "gcs"
    recs: list[dict[str, Any]] = []
    with contextlib.suppress(OSError, ValueError):
        recs = json.loads((d / "gcs-metrics.json").read_text())
    st: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        st = json.loads((d / "status.json").read_text())
    plans = sorted(d.glob("plan-*.json"), key=lambda f: int(f.stem.split("-")[1]))
    last = next((p for f in reversed(plans) if (p := read_plan(f)).feasible), None)
    return SimpleNamespace(records=recs, counters=st.get("counters") or {},
                           in_force=None if last is None else SimpleNamespace(plan=last))


def _settled_links(m: Mission, agents: dict[int, Any], periods: int) -> float:
    """The longest radio link at the waypoints (each period's start and the end), from the
    records (``new_x`` of period k is where the vehicle flew for period k + 1)."""
    sc = m.sc
    traj = trajectory(sc, agents, periods)
    ij = [(sc.index(a), sc.index(b)) for a, b in sc.links]
    return float(max((np.linalg.norm(traj[:, a] - traj[:, b], axis=1).max() for a, b in ij),
                     default=0.0))


def report_rates(m: Mission, codes: dict[str, int | None]) -> dict[str, Any]:
    """Rate mode's report: ``mavswarm sim rates``'s (``sitl.rates``), from the agents' and
    the station's own records; delivered at the destination from its radio tlogs."""
    sc, setup, kit = m.sc, m.setup, m.kit
    assert kit is not None and isinstance(setup, RatesSetup)
    specs = {v.id: v for v in sc.vehicles}
    ids = m.agent_ids
    probe = {vid: _agent_record(m, vid, specs[vid].fixed, setup.periods) for vid in ids}
    ks = sorted({r.k for a in probe.values() for r in a.records})
    n = min(max(ks) + 1 if ks else 0, setup.periods)
    # periods that ended before the stop: the last one counts only if it ran to its end
    ended = math.floor((min(time.time(), m.stopped_at or time.time()) - m.host_start)
                       / m.period_wall + 1e-6)
    n = max(0, min(n, ended))
    agents = {vid: _agent_record(m, vid, specs[vid].fixed, n) for vid in ids}
    dest = setup.dest
    tlogs = sorted(m.agent_dir(dest).glob(f"agent{dest}-radio*.tlog"))
    times = [m.host_start + k * m.period_wall for k in range(n + 1)]
    samples, total = delivered_at(tlogs, dest, specs[dest].sysid, times)
    gcs = _station_record(m)
    st = replace(setup, periods=max(n, 1), transient=min(setup.transient, max(n - 1, 0)))
    events = draw_events(sc, st.periods, sc.seed)
    checks = {"longest_radio_link_settled_m": _settled_links(m, agents, n)}
    if n == 0:
        data: dict[str, Any] = {"scenario": sc.name, "periods": 0, "files": []}
    else:
        data = rates_report(sc, st, m.out, events, agents, gcs, samples, m.wall_s(),
                            n * kit.period_s, (), checks).data
    own = ((m.read(dest, "status.json") or {}).get("data") or {}).get("delivered", {})
    own = {int(s_): int(v["bytes"]) for s_, v in own.get(str(dest), {}).items()}
    files = [f for f in data.get("files", []) if f not in ("tlogs/", "gcs/")]
    data.update({
        "mode": "rates", "autopilot": m.opts.autopilot, "speedup": m.opts.speedup,
        "periods": setup.periods, "periods_run": n, "period_s": kit.period_s,
        "mission_start_unix": kit.mission_start,
        # the radio tlogs' count against the destination's data plane's own, in all
        "delivered_bytes": {"tlog": {str(k): v for k, v in sorted(total.items())},
                            "data_plane": {str(k): v for k, v in sorted(own.items())}},
        "per_agent": {vid: {"periods": len(agents[vid].records),
                            "floodmin_complete": (sum(r.floodmin_complete
                                                      for r in agents[vid].records)
                                                  / max(len(agents[vid].records), 1)),
                            "plans_applied": sum(r.plan == "applied"
                                                 for r in agents[vid].records),
                            "failsafes": _failsafes(m.read(vid, "events.json") or []),
                            "period_clock": _period_clock(m, vid),
                            "exit": codes.get(f"agent{vid}")}
                      for vid in ids},
        "ground_station": {"exit": codes.get("gcs"), "exited_early": "gcs" in m.gcs_exit,
                           "announced": _announced(m)},
        "exited_early": {str(k): v for k, v in m.deaths.items()},
        "exit_codes": codes, "landed": m.landed,
        "files": ["report.txt", *files, "gcs/", "sitl/", "kit/",
                  *(f"agent{vid}/" for vid in ids)]})
    (m.out / "report.json").write_text(json.dumps(data, indent=1, default=_json))
    (m.out / "report.txt").write_text(report_text(data) + "\n")
    return data


def _announced(m: Mission) -> int | None:
    """Events the station announced (at least one copy sent)."""
    with contextlib.suppress(OSError, ValueError):
        rec = json.loads((m.out / "gcs" / "announced.json").read_text())
        return sum(1 for e in rec if any(t is not None for t in e["sent_unix"]))
    return None


def report(m: Mission, codes: dict[str, int | None]) -> dict[str, Any]:
    """The mission's report (see the module docstring); writes it beside the processes'."""
    if m.rates:
        return report_rates(m, codes)
    sc, setup, kit = m.sc, m.setup, m.kit
    assert kit is not None and isinstance(setup, ConnectivitySetup)
    agents = _recorded(m)
    ks = sorted({r.k for a in agents.values() for r in a.records if r.k >= 0})
    n_periods = max(ks) + 1 if ks else 0
    n_periods = min(n_periods, setup.periods)
    events = draw_events(sc, setup.periods, sc.seed)[:max(n_periods, 1)]
    traj = trajectory(sc, agents, len(events))
    st = replace(setup, periods=len(events), window=min(setup.window, len(events)))
    otraj = run_oracle(sc, events, st)
    info = {"wall_s": 0.0, "flight_s": n_periods * kit.period_s}
    result = seed_result(sc, events, traj, otraj, agents, info, st)
    figs = seed_figures(sc, result, st, m.opts.transient)
    failsafes = {vid: _failsafes(m.read(vid, "events.json") or []) for vid in m.agent_ids}
    own_gains = [g for a in agents.values() if not a.cfg.fixed for r in a.records
                 for lk in r.links.values() for g in lk.values()
                 if isinstance(g, int | float)]
    data = {
        "scenario": sc.name, "autopilot": m.opts.autopilot, "speedup": m.opts.speedup,
        "periods": setup.periods, "periods_run": n_periods, "period_s": kit.period_s,
        "mission_start_unix": kit.mission_start,
        "per_agent": {vid: {"periods": len(agents[vid].records),
                            "floodmin_complete": (sum(r.floodmin_complete
                                                      for r in agents[vid].records)
                                                  / max(len(agents[vid].records), 1)),
                            "failsafes": failsafes[vid],
                            "period_clock": _period_clock(m, vid),
                            "exit": codes.get(f"agent{vid}")}
                      for vid in m.agent_ids},
        "exited_early": {str(k): v for k, v in m.deaths.items()},
        "floodmin_complete": result["floodmin_complete"],
        "windowed_cost": result["spsa"]["windowed_cost"].tolist(),
        "oracle_windowed_cost": result["oracle"]["windowed_cost"].tolist(),
        "cost": result["spsa"]["cost"].tolist(),
        "min_gain_db": result["spsa"]["min_gain_db"].tolist(),
        "mean_link_m": result["spsa"]["mean_link_m"].tolist(),
        "agents_min_filtered_gain_db": min(own_gains) if own_gains else None,
        "figures": figs, "exit_codes": codes, "landed": m.landed,
    }
    files = ["report.txt", "report.json"]
    if n_periods:
        first = {"traj": traj, "oracle": otraj, "events": events}
        mean = {"spsa": result["spsa"], "oracle": result["oracle"]}
        files += report_plots(m.out, sc, st, mean, first)
        files += worst_seed_plots(m.out, sc, st, result, figs)
    data["files"] = files
    (m.out / "report.json").write_text(json.dumps(data, indent=1, default=_json))
    (m.out / "report.txt").write_text(report_text(data) + "\n")
    return data


def _period_clock(m: Mission, vid: int) -> dict[str, Any] | None:
    """The agent's period clock in its last period: whom it followed, how far off
    (``onboard.timesync``; not its status at exit, when its neighbours may have stopped)."""
    rows = m.read(vid, "metrics.json") or []
    return rows[-1].get("clock") if rows else None


def _clock_line(d: dict[str, Any]) -> str | None:
    clocks = {vid: a.get("period_clock") for vid, a in d["per_agent"].items()}
    if not any(clocks.values()):
        return None
    parts = []
    for vid, c in clocks.items():
        if not c:
            parts.append(f"{vid} ?")
        elif c["stratum"] == 0:
            parts.append(f"{vid} reference")
        elif c["parent"] is None:
            parts.append(f"{vid} UNSYNCHRONISED")
        else:
            parts.append(f"{vid} via {c['parent']} {1000 * (c['correction_s'] or 0):+.0f} ms")
    return "  period clock (each agent: whom it follows, its correction to its own time source): " \
        + ", ".join(parts)


def _json(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _rates_lines(d: dict[str, Any]) -> list[str]:
    """Rate mode's lines of the report: flows, projections, floor, links, cost."""
    lines = []
    if d["periods_run"]:
        s = d["delivered"]
        lines.append(f"  flows to node {d['dest']}: delivered after period {d['transient']} "
                     f"{s['total']:.3f} of {s['demanded']:.3f} units demanded "
                     f"({100 * s['ratio']:.1f}%); per source "
                     + ", ".join(f"{k}: {v:.3f} of {d['demand']:g}"
                                 for k, v in s["per_source"].items()))
        p = d["projections"]
        lines.append(f"  ground station: {p['feasible']}/{p['count']} projections feasible, "
                     f"solve {p['mean_solve_s']:.3f} s mean, {p['max_solve_s']:.3f} s max; "
                     f"plan acknowledged by every agent in {p['all_acked']}/{p['count']}")
        fl = d.get("floor") or {}
        if fl.get("dbm") is not None:
            lines.append(f"  control floor {fl['dbm']:g} dBm: kept in {fl['kept']}/"
                         f"{p['count']} projections; link-loss failsafes "
                         f"{sum(d['link_lost'].values())}, periods sat out "
                         f"{sum(d['sat_out'].values())}")
        c = d.get("constraints") or {}
        if d.get("link_range_m"):
            lines.append(f"  radio links planned within {d['link_range_m']:.0f} m; longest at "
                         f"the waypoints {c.get('longest_radio_link_settled_m', 0.0):.0f} m")
        lines.append(f"  coverage cost (windowed): {d['cost_first']:.0f} -> "
                     f"{d['cost_last']:.0f}; Floodmin complete in "
                     f"{100 * d['floodmin_complete']:.0f}% of agent-periods")
    g = d["ground_station"]
    lines.append(f"  ground station: events announced {g['announced']}, exit {g['exit']}"
                 + (" (EXITED EARLY)" if g["exited_early"] else ""))
    for vid, a in d["per_agent"].items():
        fs = ", ".join(f"{e['kind']} ({e.get('detail', '')})" for e in a["failsafes"]) or "none"
        lines.append(f"  agent {vid}: {a['periods']} periods, plans applied "
                     f"{a['plans_applied']}, Floodmin {100 * a['floodmin_complete']:.0f}%, "
                     f"failsafes: {fs}; exit {a['exit']}")
    return lines


def report_text(d: dict[str, Any]) -> str:
    """What ``mavswarm mission`` prints at the end."""
    lines = [f"mavswarm mission: {d['scenario']}, {d['periods_run']} of {d['periods']} periods "
             f"({d['period_s']:g} s each), autopilot {d['autopilot']}, speed-up "
             f"{d['speedup']:g}" + (", rate mode" if d.get("mode") == "rates" else "")]
    if d.get("mode") == "rates":
        lines += _rates_lines(d)
    elif d["periods_run"]:
        wc, oc = d["windowed_cost"], d["oracle_windowed_cost"]
        lines.append(f"  cost (windowed): first {wc[0]:.0f}, last {wc[-1]:.0f}; oracle on the "
                     f"same events {oc[-1]:.0f}")
        g = [x for x in d["min_gain_db"] if x is not None and math.isfinite(x)]
        if g:
            lines.append(f"  minimum link gain (channel truth): lowest {min(g):.1f} dB, last "
                         f"{g[-1]:.1f} dB above noise; mean link at the end "
                         f"{d['mean_link_m'][-1]:.0f} m")
        if d["agents_min_filtered_gain_db"] is not None:
            lines.append(f"  agents' own filtered gains: lowest "
                         f"{d['agents_min_filtered_gain_db']:.1f} dB")
    if d.get("mode") != "rates":
        lines.append(f"  Floodmin complete in {100 * d['floodmin_complete']:.0f}% of "
                     f"agent-periods")
        for vid, a in d["per_agent"].items():
            fs = ", ".join(f"{e['kind']} ({e.get('detail', '')})"
                           for e in a["failsafes"]) or "none"
            lines.append(f"  agent {vid}: {a['periods']} periods, Floodmin "
                         f"{100 * a['floodmin_complete']:.0f}%, failsafes: {fs}; "
                         f"exit {a['exit']}")
    clock = _clock_line(d)
    if clock:
        lines.append(clock)
    if d.get("landed"):
        lines.append("  landed (LAND, disarmed): " + ", ".join(
            f"{vid} {'yes' if ok else 'NO'}" for vid, ok in d["landed"].items()))
    for vid, dd in d["exited_early"].items():
        lines.append(f"  agent {vid} EXITED EARLY (status {dd['returncode']}) after period "
                     f"{dd['last_period']}")
    lines.append("  outputs: " + ", ".join(d["files"]))
    return "\n".join(lines)


def run_mission(sc_path: Path, out: Path, opts: MissionOptions) -> dict[str, Any]:
    """Launch, watch until the end or Ctrl-C, stop everything, report."""
    stop: list[int] = []
    old = signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    m = None
    try:
        m = launch(sc_path, out, opts)
        watch(m, stop)
    finally:
        signal.signal(signal.SIGINT, old)
        codes = shutdown(m) if m is not None else {}
    return report(m, codes)
