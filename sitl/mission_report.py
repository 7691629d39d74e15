"""``mavswarm mission``'s report.

The report (``report.txt``, ``report.json``, plots) has ``mavswarm sim connectivity``'s form,
from the agents' own records (each agent's ``metrics.json``): the windowed cost, the minimum
link gain (the scenario's channel at the recorded positions, as the simulated radios drew
it; and the agents' own filtered gains), the link lengths, Floodmin's completeness, the
failsafes each agent logged, and the oracle on the same events for reference.  An agent
that exits before the end is named, with its last period.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections import Counter
from dataclasses import replace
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
from sitl.mission_state import Mission, failsafe_events
from sitl.rates import RatesSetup, rates_report

log = logging.getLogger(__name__)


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
                            "failsafes": failsafe_events(m.read(vid, "events.json") or []),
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
    failsafes = {vid: failsafe_events(m.read(vid, "events.json") or []) for vid in m.agent_ids}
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
