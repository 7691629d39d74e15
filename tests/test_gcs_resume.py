"""Nothing lost: a ground station restarted on the run directory of a killed one keeps that
run's records and events, and takes up its plan in force, its agents' planned positions and
its period clock (``StationFiles.resume``, ``GroundStation.restore``; ``mavswarm gcs``)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from groundstation.plan_io import plan_to_dict, read_plan
from groundstation.planner import Flow
from groundstation.runtime import GcsRuntime, load_gcs_config
from groundstation.station_files import METRICS_FILE
from tests.conftest import REPO, stop_process
from tests.test_gcs_runtime import (
    Swarm,
    _text,
    _write,
    chain_toml,
    free_udp_ports,
    tlog_frames,
    tlog_types,
)
from tests.test_service import Sim, chain_cfg

HEAVY = (Flow(0, {1: 1.0, 2: 1000.0}),)      # no plan carries it: projections infeasible


# ---------------------------------------------------------------------------------------------
# helpers
def first_run(run_dir: Path, periods: int = 3) -> Sim:
    """A station that projected ``periods`` feasible periods and was then killed: its outputs
    as the runtime leaves them (flushed at the last second), its files closed unwritten."""
    sim = Sim(chain_cfg(), run_dir=run_dir)
    sim.until(2.0)
    for k in range(1, periods + 1):
        assert sim.period(k)["feasible"]
    sim.files.flush()
    for w in sim.files.tlogs.writers.values():
        w.close()
    return sim


def restarted(first: Sim, run_dir: Path) -> Sim:
    """A new station on the same run directory; the agents are where the first one left them."""
    sim = Sim(chain_cfg(), run_dir=run_dir)
    for i, a in sim.agents.items():
        a.pos = first.agents[i].pos
    return sim


def metrics(run_dir: Path) -> list[dict[str, Any]]:
    return json.loads((run_dir / METRICS_FILE).read_text())


# ---------------------------------------------------------------------------------------------
# (a) the core
def test_resume_restores_the_plan_in_force_the_clock_and_the_records(tmp_path):
    first = first_run(tmp_path)
    old = first.gs.in_force
    sim = restarted(first, tmp_path)
    gs = sim.gs
    assert sim.files.resume() == {"period": 3, "in_force_period": 3, "records": 3,
                                  "plans_skipped": [], "moved_aside": [],
                                  "tlog_bytes_dropped": {}}
    # the plan of period 3, re-checked and re-snapped to the same SiK levels and routes
    assert gs.in_force_period == 3 and gs.in_force.feasible
    assert gs.in_force.levels_dbm == old.levels_dbm
    assert [(lk.src, lk.dst) for lk in gs.in_force.plan.links] == \
        [(lk.src, lk.dst) for lk in old.plan.links]
    assert [lk.power_w for lk in gs.in_force.plan.links] == \
        pytest.approx([lk.power_w for lk in old.plan.links], rel=1e-12)
    assert [dict(f.rates) for f in gs.in_force.plan.flows] == \
        [pytest.approx(dict(f.rates)) for f in old.plan.flows]
    # the agents' estimates: their planned waypoints of period 3
    for nd in old.plan.nodes:
        assert gs.tracks[nd.id].estimate == pytest.approx(nd.position)
    assert gs.status()["in_force_period"] == 3 and gs.records == []
    sim.until(2.0)
    # XHATs of period 3 and before (re-sends, or an agent's stale ones) are late
    sim.report(3)
    sim.report(2, ids=(1,))
    assert gs.counters["xhat_late"] == 3 and gs._xhats == {} and gs.records == []
    # the first projection after the restart is infeasible: the agents hold with the powers
    # and routes of period 3 (the plan in force), not with none
    gs.set_flows(HEAVY)
    rec = sim.period(4)
    assert rec["period"] == 4 and not rec["feasible"] and gs.in_force_period == 3
    for i, a in sim.agents.items():
        (p4,), routes4 = a.of(4)
        (p3,), routes3 = first.agents[i].of(3)
        assert not p4.feasible and p4.powers_dbm == p3.powers_dbm
        assert (p4.east, p4.north) == pytest.approx((p3.east, p3.north), abs=1e-4)
        assert {d: r.hops for d, r in routes4.items()} == \
            {d: r.hops for d, r in routes3.items()}
    assert sim.agents[1].of(4)[0][0].powers_dbm == ((0, 8.0),)
    assert dict(sim.agents[1].of(4)[1][0].hops) == pytest.approx({0: 2.0}, abs=1e-3)
    # feasible again: a new plan in force, from where the agents are
    gs.set_flows(chain_cfg().request.flows)
    rec = sim.period(5)
    assert rec["feasible"] and gs.in_force_period == 5
    sim.files.close()
    # the earlier run's rows, exactly, then this run's
    rows = metrics(tmp_path)
    assert [r["period"] for r in rows] == [1, 2, 3, 4, 5]
    assert rows[:3] == json.loads(json.dumps(first.gs.records))
    assert sorted(int(p.stem[5:]) for p in tmp_path.glob("plan-*.json")) == [1, 2, 3, 4, 5]
    # the tlogs hold both runs' frames, readable end to end
    for i in range(3):
        frames, left = tlog_frames(tmp_path / f"gcs-agent{i}.tlog")
        assert left == 0 and frames
        assert tlog_types(tmp_path / f"gcs-agent{i}.tlog")["TUNNEL"] >= 2 * 4


def test_a_silent_agent_after_the_restart_is_held_at_its_planned_position(tmp_path):
    first = first_run(tmp_path, 2)
    sim = restarted(first, tmp_path)
    sim.files.resume()
    sim.until(2.0)
    rec = sim.period(3, ids=(1,))          # agent 2 alive but quiet: held after wait_s
    assert rec["agents_reported"] == [1] and rec["feasible"]
    (p3,), _ = sim.agents[2].of(3)
    (p2,), _ = first.agents[2].of(2)
    # where the plan in force sent it, not its configured start position
    assert (p3.east, p3.north) == pytest.approx((p2.east, p2.north), abs=1e-3)
    assert (p2.east, p2.north) != pytest.approx((120.0, 0.0), abs=1.0)


def test_the_period_clock_runs_on_from_the_last_projection(tmp_path):
    first = first_run(tmp_path, 2)
    sim = restarted(first, tmp_path)
    sim.files.resume()
    sim.until(2.0)
    gs, a1 = sim.gs, sim.agents[1]
    gs.deliver("agent1", a1.xhat(10**6, sim.t), sim.t)    # far beyond period 2: refused
    gs.deliver("agent1", a1.xhat(2, sim.t), sim.t)        # already projected: late
    assert gs.counters["xhat_implausible"] == 1 and gs.counters["xhat_late"] == 1
    assert sim.period(3)["period"] == 3


def test_the_last_period_may_come_from_the_records_alone(tmp_path):
    first = first_run(tmp_path, 3)
    (tmp_path / "plan-3.json").unlink()      # e.g. a solver error: a record, no plan file
    sim = restarted(first, tmp_path)
    got = sim.files.resume()
    assert (got["period"], got["in_force_period"], got["records"]) == (3, 2, 3)
    sim.until(2.0)
    sim.report(3)
    assert sim.gs.counters["xhat_late"] == 2 and sim.period(4)["feasible"]


def test_resume_on_an_empty_run_directory_changes_nothing(tmp_path):
    sim = Sim(chain_cfg(), run_dir=tmp_path)
    assert sim.files.resume() == {"period": None, "in_force_period": None, "records": 0,
                               "plans_skipped": [], "moved_aside": [],
                               "tlog_bytes_dropped": {}}
    assert sim.gs.in_force is None and sim.gs._last_k is None
    sim.until(2.0)
    assert sim.period(1)["feasible"]
    with pytest.raises(RuntimeError, match="not started"):
        sim.files.resume()
    with pytest.raises(RuntimeError, match="not started"):
        sim.gs.restore([], {})


# ---------------------------------------------------------------------------------------------
# (c) unreadable outputs: moved aside, never overwritten; damaged plans not taken
def test_unreadable_metrics_are_moved_aside_and_the_station_starts(tmp_path):
    first = first_run(tmp_path, 2)
    cut = (tmp_path / METRICS_FILE).read_text()[:100]          # a half-written file
    (tmp_path / METRICS_FILE).write_text(cut)
    (tmp_path / f"{METRICS_FILE}.unreadable-1").write_text("kept from before")
    sim = restarted(first, tmp_path)
    got = sim.files.resume()
    assert got["moved_aside"] == [f"{METRICS_FILE}.unreadable-2"] and got["records"] == 0
    assert (tmp_path / f"{METRICS_FILE}.unreadable-2").read_text() == cut
    assert (tmp_path / f"{METRICS_FILE}.unreadable-1").read_text() == "kept from before"
    # the plan files still give the plan in force and the clock
    assert got["period"] == 2 and got["in_force_period"] == 2
    sim.until(2.0)
    assert sim.period(3)["feasible"]
    sim.files.flush()
    assert [r["period"] for r in metrics(tmp_path)] == [3]


def test_newest_plans_that_do_not_hold_are_not_taken(tmp_path):
    first = first_run(tmp_path, 2)
    good = plan_to_dict(read_plan(tmp_path / "plan-2.json"))
    # 3: infeasible (written so by a station), 4: cut short by a kill, 5: over a power
    # budget, 6: from a configuration with another node
    (tmp_path / "plan-3.json").write_text(json.dumps({**good, "feasible": False}))
    (tmp_path / "plan-4.json").write_text(json.dumps(good)[:200])
    hot = {**good, "links": [{**lk, "power_w": 1.0} for lk in good["links"]]}
    (tmp_path / "plan-5.json").write_text(json.dumps(hot))
    other = {**good, "nodes": [*good["nodes"], {**good["nodes"][1], "id": 9}]}
    (tmp_path / "plan-6.json").write_text(json.dumps(other))
    sim = restarted(first, tmp_path)
    got = sim.files.resume()
    assert got["period"] == 6 and got["in_force_period"] == 2
    why = {s["period"]: s["reason"] for s in got["plans_skipped"]}
    assert sorted(why) == [3, 4, 5, 6]
    assert why[3] == "infeasible" and why[4].startswith("unreadable")
    assert "(10)" in why[5] and "node 9" in why[6]
    assert sim.gs.in_force.levels_dbm == first.gs.in_force.levels_dbm
    sim.until(2.0)
    sim.report(6)
    assert sim.gs.counters["xhat_late"] == 2
    assert sim.period(7)["period"] == 7


def test_an_incomplete_last_tlog_record_is_cut_off(tmp_path):
    first = first_run(tmp_path, 1)
    path = tmp_path / "gcs-agent1.tlog"
    whole = path.read_bytes()
    path.write_bytes(whole + whole[:8 + 5])        # killed while writing a record
    sim = restarted(first, tmp_path)
    assert sim.files.resume()["tlog_bytes_dropped"] == {"agent1": 13}
    assert path.read_bytes() == whole
    sim.until(2.0)
    sim.period(2)
    sim.files.close()
    frames, left = tlog_frames(path)
    assert left == 0 and path.read_bytes().startswith(whole)
    assert len(frames) > len(tlog_frames(tmp_path / "gcs-agent0.tlog")[0]) // 2


def test_unreadable_events_and_metrics_are_kept_aside_by_the_runtime(tmp_path):
    ports = free_udp_ports(3)
    gf = load_gcs_config(_write(tmp_path, chain_toml(ports)))
    out = tmp_path / "run"
    out.mkdir()
    (out / "events.json").write_text('{"not": "a list"}')
    (out / METRICS_FILE).write_bytes(b"\xff\xfe not text")
    rt = GcsRuntime(gf, out, duration_s=1.0)
    assert rt.serve() == 0
    assert (out / "events.json.unreadable-1").read_text() == '{"not": "a list"}'
    assert (out / f"{METRICS_FILE}.unreadable-1").read_bytes() == b"\xff\xfe not text"
    events = json.loads((out / "events.json").read_text())
    assert [e["kind"] for e in events] == ["started", "unreadable", "unreadable", "stopped"]
    assert {e["detail"] for e in events if e["kind"] == "unreadable"} == \
        {"kept aside as events.json.unreadable-1", f"kept aside as {METRICS_FILE}.unreadable-1"}
    assert json.loads((out / METRICS_FILE).read_text()) == []
    status = json.loads((out / "status.json").read_text())
    assert status["resumed"]["period"] is None
    assert status["resumed"]["moved_aside"] == [f"{METRICS_FILE}.unreadable-1"]


# ---------------------------------------------------------------------------------------------
# (b) the process: SIGKILL mid-run, started again on the same --out
def _start(config: Path, out: Path, log_name: str, *extra: str) -> subprocess.Popen:
    log = open(out.parent / log_name, "w")  # noqa: SIM115 - closed by the process end
    return subprocess.Popen([sys.executable, "-m", "sitl.cli", "gcs", "--config", str(config),
                             "--out", str(out), "--no-status", *extra], cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT)


def _rows(path: Path) -> list[Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def test_killed_gcs_restarted_on_its_run_directory_resumes(tmp_path):
    ports = free_udp_ports(3)
    cfg = _write(tmp_path, chain_toml(ports))
    out = tmp_path / "run"
    proc = _start(cfg, out, "run1.log")
    swarm = Swarm(ports)
    try:
        swarm.pump(lambda: len(_rows(out / METRICS_FILE) or []) >= 2
                   or proc.poll() is not None, 40.0)
        swarm.next_period = float("inf")         # the agents wait for the station
        swarm.pump(lambda: False, 1.2)           # past the next once-a-second flush
        assert proc.poll() is None, (tmp_path / "run1.log").read_text()
        assert stop_process(proc, signal.SIGKILL) == -signal.SIGKILL
    finally:
        stop_process(proc)
    events1 = _rows(out / "events.json")
    metrics1 = _rows(out / METRICS_FILE)
    assert events1 and events1[0]["kind"] == "started" and len(metrics1) >= 2
    last = max([r["period"] for r in metrics1]
               + [int(p.stem[5:]) for p in out.glob("plan-*.json")])
    tlogs1 = {i: (out / f"gcs-agent{i}.tlog").read_bytes() for i in range(3)}
    parsed1 = {i: tlog_frames(out / f"gcs-agent{i}.tlog") for i in range(3)}

    for a in swarm.agents.values():
        a.heard = False
    proc = _start(cfg, out, "run2.log", "--duration", "8")
    try:
        swarm.pump(lambda: all(a.heard for a in swarm.agents.values())
                   or proc.poll() is not None, 20.0)
        for i in (1, 2):                          # a re-send of the last period: late
            swarm.agents[i].xhat(swarm.k)
        swarm.next_period = time.monotonic() + 0.3
        swarm.pump(lambda: proc.poll() is not None, 30.0)
        rc = proc.wait(10)
    finally:
        stop_process(proc)
        swarm.close()
    log2 = (tmp_path / "run2.log").read_text()
    assert rc == 0, log2
    # events: the first run's, as it left them, then this run's
    events = json.loads((out / "events.json").read_text())
    assert events[:len(events1)] == events1
    kinds = [e["kind"] for e in events[len(events1):]]
    assert kinds[:2] == ["started", "resumed"] and kinds[-1] == "stopped", kinds
    resumed = events[len(events1) + 1]["detail"]
    assert resumed.startswith(f"resumed from period {last}: plan of period "), resumed
    # records: the first run's, then new periods only (the late re-send was not projected)
    rows = json.loads((out / METRICS_FILE).read_text())
    assert rows[:len(metrics1)] == metrics1
    new = rows[len(metrics1):]
    assert new and all(r["period"] > last for r in new), [r["period"] for r in rows]
    assert [r["period"] for r in new] == sorted({r["period"] for r in new})
    assert all(r["feasible"] and r["snapped_feasible"] for r in new)
    # status: the resumed period, the late XHATs, the plan in force
    status = json.loads((out / "status.json").read_text())
    assert status["resumed"]["period"] == last and status["resumed"]["records"] == \
        len(metrics1)
    assert status["counters"]["xhat_late"] >= 2
    assert status["in_force_period"] == new[-1]["period"]
    assert f"resumed from period {last} (plan of period" in _text(status)
    assert f"mavswarm gcs: resumed from period {last}: " in log2
    # the agents got feasible plans of the new periods
    first_new = new[0]["period"]
    assert all(a.of(first_new)[0] and a.of(first_new)[0][0].feasible
               for a in swarm.agents.values())
    # tlogs: the first run's records (an incomplete last one cut), then the second's
    for i in range(3):
        path = out / f"gcs-agent{i}.tlog"
        data = path.read_bytes()
        frames1, cut = parsed1[i]
        assert data.startswith(tlogs1[i][:len(tlogs1[i]) - cut])
        frames, left = tlog_frames(path)
        assert left == 0 and frames[:len(frames1)] == frames1 and len(frames) > len(frames1)
        stamps = [s for s, _ in frames]
        assert stamps == sorted(stamps)
        kinds_i = tlog_types(path)
        assert kinds_i["HEARTBEAT"] >= 2 * 8 and kinds_i["TUNNEL"] >= 2

