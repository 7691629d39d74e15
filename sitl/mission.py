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

Run directory: ``sitl/`` (the harness: its tlogs, ``endpoints.json``, ``harness.json``),
``kit/`` (the field kit), ``events/`` (the event source) or, in rate mode, ``gcs/`` (the
ground station's run directory: plans, records, tlogs, ``announced.json``), ``agent<id>/``
(each agent's tlogs, metrics, events, status), ``*.log`` (each process's output), and the
report (in rate mode also ``metrics.json``/``.csv``, ``agents.json``, ``rates.png``,
``fig3a.png``, ``fig3b.png``).

The running mission's processes and what they write are ``sitl.mission_state``'s; the
report is ``sitl.mission_report``'s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from sitl.connectivity import ConnectivitySetup
from sitl.kit import Kit, agent_command, gcs_command, is_rates, write_kit
from sitl.mission_report import report, report_text
from sitl.mission_state import (
    AT_END,
    FAILSAFE_STATES,
    Mission,
    MissionError,
    MissionOptions,
    Proc,
    failsafe_events,
)
from sitl.rates import RatesSetup
from sitl.scenario import load_scenario

__all__ = ["AT_END", "FAILSAFE_STATES", "Mission", "MissionError", "MissionOptions", "Proc",
           "failsafe_events", "land", "launch", "report", "report_text", "run_mission", "shutdown",
           "watch"]

log = logging.getLogger(__name__)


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
            "failsafes": len(failsafe_events(evs)),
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
