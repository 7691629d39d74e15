"""``mavswarm mission``: the whole swarm in real time, real processes, from one scenario file.

The packaged ``mission_small`` (a fixed base and three robots, 21.5 s periods) on simulated
vehicles at speed-up 5: about 40 s a run, so every test here is ``slow`` (CI runs them after
the default suite, which stays under 10 minutes), but the speed-up comparison, ``campaign``.
Every agent's timers run on its vehicle's clock (``onboard.clock``), so the periods are the
same as at speed-up 1.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO

SCENARIO = REPO / "sitl" / "scenarios" / "mission_small.toml"
RATES = REPO / "sitl" / "scenarios" / "mission_rates_small.toml"


def _mission(out: Path, *args: str, scenario: Path = SCENARIO) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sitl.cli", "mission", str(scenario),
                             "--no-live", "--out", str(out), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _flown(out: Path, *args: str, timeout: float, scenario: Path = SCENARIO
           ) -> tuple[str, dict]:
    """A whole mission's output and its report, after checking it ended well."""
    p = _mission(out, *args, scenario=scenario)
    try:
        text, _ = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:      # timed out: stop it (it stops its own processes)
            p.send_signal(signal.SIGINT)
            p.communicate(timeout=60)
    assert p.returncode == 0, text
    return text, json.loads((out / "report.json").read_text())


def _pids(out: Path) -> dict[str, int]:
    """Every process the mission started, by the PIDs their own files give."""
    pids = {"sitl": json.loads((out / "sitl" / "endpoints.json").read_text())["pid"]}
    for name, f in (("events", "events/events_service.json"), ("gcs", "gcs/gcs.json")):
        if (out / f).exists():
            pids[name] = json.loads((out / f).read_text())["pid"]
    for d in out.glob("agent*/agent.json"):
        pids[d.parent.name] = json.loads(d.read_text())["pid"]
    return pids


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie of ours would still answer: check its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def _records(out: Path, vid: int) -> list[dict]:
    return json.loads((out / f"agent{vid}" / "metrics.json").read_text())


@pytest.mark.slow
def test_mission_small_at_speedup_5(tmp_path):
    out = tmp_path / "m"
    text, rep = _flown(out, "--speedup", "5", "--lead", "30", timeout=240)
    assert rep["periods_run"] == 6 and rep["speedup"] == 5
    for vid, a in rep["per_agent"].items():
        assert a["periods"] == 6, (vid, text)
        assert a["floodmin_complete"] == 1.0, vid
        assert a["failsafes"] == [] and a["exit"] == 0, vid
        assert [r["k"] for r in _records(out, int(vid))][:6] == list(range(6))
    assert rep["exited_early"] == {}
    # one period clock: the base station's (the kit's reference), the robots on it hop by hop
    clocks = {int(v): a["period_clock"] for v, a in rep["per_agent"].items()}
    assert clocks[1]["stratum"] == 0 and clocks[1]["reference"] == 1
    assert {v: c["stratum"] for v, c in clocks.items() if v != 1} == {2: 1, 3: 1, 4: 2}
    assert all(c["synced"] and abs(c["error_s"]) < 0.1 for v, c in clocks.items() if v != 1)
    assert "period clock" in text and "4 via 2" in text
    # the cost falls: the robots reach the events
    wc = rep["windowed_cost"]
    assert wc[-1] < 0.5 * wc[0]
    for f in ("report.txt", "fig1.png", "fig2.png", "worst_seed_config.png"):
        assert (out / f).stat().st_size > 0, f
    # the field kit it flew with, the event source's record, every process's tlogs
    assert sorted(q.name for q in (out / "kit").glob("agent*.toml")) == \
        [f"agent{i}.toml" for i in (1, 2, 3, 4)]
    sent = json.loads((out / "events" / "events.json").read_text())
    assert [e["period"] for e in sent] == list(range(6)) and all(e["sent_unix"] for e in sent)
    assert list((out / "agent2").glob("*.tlog")) and list((out / "sitl").glob("*.tlog"))
    assert "mavswarm mission: mission_small, 6 of 6 periods" in text
    # no process left
    for name, pid in _pids(out).items():
        assert _gone(pid), name


@pytest.mark.slow
def test_the_same_in_rate_mode_with_the_ground_station(tmp_path):
    """``mission_rates_small`` (a base and three robots, each sending 1 rate unit to the base)
    at speed-up 5: the ground station plans every period on the vehicles' clock and
    announces the events; the flows are delivered (>= 90% of demand after the transient)."""
    out = tmp_path / "m"
    t0 = time.monotonic()
    text, rep = _flown(out, "--speedup", "5", "--lead", "30", timeout=240, scenario=RATES)
    assert time.monotonic() - t0 < 120, "a rate mission of 8 short periods"
    assert rep["mode"] == "rates" and rep["periods_run"] == 8 and rep["speedup"] == 5, text
    d = rep["delivered"]
    assert d["ratio"] >= 0.9, text
    assert all(v >= 0.9 * rep["demand"] for v in d["per_source"].values()), text
    # delivered as counted from the base's radio tlogs is what its data plane counted
    assert rep["delivered_bytes"]["tlog"] == rep["delivered_bytes"]["data_plane"], text
    assert sorted(d["per_source"]) == ["2", "3", "4"]
    p = rep["projections"]
    assert p["count"] >= 8 and p["feasible"] == p["count"], text
    for vid, a in rep["per_agent"].items():
        assert a["periods"] == 8 and a["exit"] == 0 and a["failsafes"] == [], (vid, text)
        assert a["plans_applied"] >= 7, (vid, text)
    assert rep["ground_station"] == {"exit": 0, "exited_early": False, "announced": 8}, text
    assert rep["exited_early"] == {}
    # the station ran on the vehicles' clock (the mast's spare port), five times the host's
    ep = json.loads((out / "sitl" / "endpoints.json").read_text())
    mast = next(v for v in ep["vehicles"] if v["fixed"])
    st = json.loads((out / "gcs" / "status.json").read_text())
    assert st["clock"]["conn"] == mast["serial2"] and abs(st["clock"]["rate"] - 5) < 0.2, st
    # the kit it flew with: the station's file, each agent's events port its ground link
    assert (out / "kit" / "gcs.toml").exists()
    wiring = json.loads((out / "kit" / "wiring.json").read_text())
    gcs = json.loads((out / "gcs" / "gcs.json").read_text())
    for row in wiring:
        local = gcs["ports"][f"agent{row['id']}"]["local"]
        assert row["events"] == f"udpout:{local}" and row["ground"] == f"udpin:{local}"
    for f in ("report.txt", "rates.png", "fig3a.png", "fig3b.png", "metrics.json"):
        assert (out / f).stat().st_size > 0, f
    assert "rate mode" in text and "flows to node 1" in text
    for name, pid in _pids(out).items():
        assert _gone(pid), name


@pytest.mark.slow
def test_a_px4_team(tmp_path):
    # the same mission with the vehicles speaking PX4: the kit flies them with MAVSDK (offboard)
    out = tmp_path / "m"
    text, rep = _flown(out, "--personality", "px4", "--speedup", "5", "--periods", "3",
                       "--lead", "30", "--at-end", "land", timeout=300)
    assert rep["periods_run"] == 3, text
    for vid, a in rep["per_agent"].items():
        assert a["periods"] == 3 and a["floodmin_complete"] == 1.0, (vid, text)
        assert a["failsafes"] == [] and a["exit"] == 0, vid
    doc = (out / "kit" / "agent2.toml").read_text()
    assert 'backend = "mavsdk"' in doc
    for vid in (2, 3, 4):
        st = json.loads((out / f"agent{vid}" / "status.json").read_text())
        # (left in HOLD by the agent as it stopped, before the mission landed it)
        assert st["autopilot_type"] == 12 and st["mode_name"] == "AUTO.LOITER", st
        assert st["mavsdk"]["params_changed"] == {}
        ev = json.loads((out / f"agent{vid}" / "events.json").read_text())
        assert not [e for e in ev if e["kind"] == "move late"], vid
    assert rep["landed"] == {"2": True, "3": True, "4": True}, rep["landed"]
    for name, pid in _pids(out).items():
        assert _gone(pid), name


@pytest.mark.slow
def test_one_agent_killed_mid_mission(tmp_path):
    """Robot 4's agent is killed in period 2.  The others fly on: its neighbours log it
    silent, Floodmin presumes it lost and completes again, and the report names it.  At the
    end every robot is landed (``--at-end land``), the one without its agent too."""
    out = tmp_path / "m"
    p = _mission(out, "--speedup", "5", "--lead", "30", "--at-end", "land")
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if len(_records(out, 4)) >= 2:
                    break
            except (OSError, ValueError):
                pass
            assert p.poll() is None and time.monotonic() < deadline, p.stdout.read()
            time.sleep(0.2)
        pid = json.loads((out / "agent4" / "agent.json").read_text())["pid"]
        os.kill(pid, signal.SIGKILL)
        text, _ = p.communicate(timeout=240)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, text            # an agent exited early
    rep = json.loads((out / "report.json").read_text())
    assert "4" in rep["exited_early"], text
    assert rep["landed"] == {"2": True, "3": True, "4": True}, text
    assert "agent 4 EXITED EARLY" in text
    for vid in (1, 2, 3):
        recs = _records(out, vid)
        assert [r["k"] for r in recs][:6] == list(range(6)), vid
        # after the presumption (two periods without robot 4's id) Floodmin completes again
        assert recs[-1]["floodmin_complete"], vid
    events = {vid: [e["kind"] for e in json.loads(
        (out / f"agent{vid}" / "events.json").read_text())] for vid in (2, 3)}
    assert all("robot presumed lost" in k for k in events.values()), events
    # robot 4's radio neighbours noticed it went quiet
    wiring = json.loads((out / "kit" / "wiring.json").read_text())
    nbs = [r["id"] for r in wiring if any(x["neighbour"] == 4 for x in r["radios"])]
    assert nbs and all("neighbour silent" in [e["kind"] for e in json.loads(
        (out / f"agent{v}" / "events.json").read_text())] for v in nbs), nbs


@pytest.mark.campaign
def test_speedup_1_and_5_give_the_same_decisions(tmp_path):
    """Same seed, same events: the same i* and the same next iterates, period by period.
    About 2 min (the real-time run is most of it): beyond what CI's 30 minutes leave, so by
    hand (``-m campaign``); passed here with the rest of issue 13's tests."""
    runs = {}
    for s in ("1", "5"):
        out = tmp_path / f"s{s}"
        _flown(out, "--speedup", s, "--lead", "20", "--periods", "4", timeout=400)
        runs[s] = {vid: _records(out, vid) for vid in (2, 3, 4)}
    for vid in (2, 3, 4):
        a, b = runs["1"][vid], runs["5"][vid]
        assert [r["k"] for r in a][:4] == [r["k"] for r in b][:4] == list(range(4))
        for ra, rb in zip(a[:4], b[:4], strict=True):
            assert ra["i_star"] == rb["i_star"] and ra["floodmin_complete"]
            assert abs(ra["new_x"][0] - rb["new_x"][0]) < 0.5
            assert abs(ra["new_x"][1] - rb["new_x"][1]) < 0.5


@pytest.mark.skipif(not os.environ.get("MAVSWARM_ARDUPILOT_BIN"),
                    reason="needs a real arducopter SITL binary ($MAVSWARM_ARDUPILOT_BIN)")
def test_mission_small_on_real_arducopter(tmp_path):
    _, rep = _flown(tmp_path / "m", "--autopilot", "arducopter", "--lead", "60", timeout=900)
    assert rep["periods_run"] == 6
    for vid, a in rep["per_agent"].items():
        assert a["periods"] == 6 and a["floodmin_complete"] == 1.0, vid
