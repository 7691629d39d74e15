"""``mavswarm sim rates``: the Fig. 3 mission end to end in the fast simulator.

Agents in rate mode, the ground station's projection (25) with acknowledged plans and routes,
powers set on the emulated SiK radios through AT commands, and the flows as real bytes on the
radio links, measured at the base station.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from pymavlink import mavutil

from groundstation.plan_io import read_plan
from groundstation.planner import check_plan
from groundstation.radio_power import SIK_TX_POWER_LEVELS_DBM
from sitl.rates import RatesSetup, plan_request, planner_channel, run_rates
from sitl.scenario import ScenarioError, load_scenario, parse_scenario

FIG3 = Path(__file__).parent.parent / "sitl" / "scenarios" / "fig3.toml"


def _check_run(out: Path, data: dict, tol: float) -> None:
    p = data["projections"]
    assert p["count"] >= data["periods"] - 1
    assert p["feasible"] == p["count"]
    assert p["all_acked"] >= p["count"] - 1
    s = data["delivered"]
    for src, rate in s["per_source"].items():
        assert abs(rate - data["demand"]) <= tol * data["demand"], (src, rate)
    assert abs(s["ratio"] - 1.0) <= tol
    # every plan the station sent satisfies (8)-(12), recomputed from positions and powers
    plans = sorted((out / "gcs").glob("plan-*.json"))
    assert len(plans) >= data["periods"] - 1
    for f in plans[:: max(1, len(plans) // 10)]:
        plan = read_plan(f)
        if plan.feasible:
            assert check_plan(plan) == [], f.name


def test_rates_mission_short(tmp_path):
    sc = load_scenario(FIG3)
    setup = replace(RatesSetup.from_scenario(sc, 24), transient=6)
    rep = run_rates(sc, tmp_path, 24, setup)
    _check_run(tmp_path, rep.data, tol=0.05)
    agents = json.loads((tmp_path / "agents.json").read_text())
    levels = set(SIK_TX_POWER_LEVELS_DBM["hm-trp"])
    changed = 0
    for a in agents.values():
        c = a["counters"]
        assert c["plan_timeouts"] <= 1
        assert c["power_change_failed"] == 0
        changed += c["power_changes"]
        for _, kind, detail in a["events"]:
            if kind == "tx power":
                assert int(detail.split(": ")[1].split()[0]) in levels
    assert changed > 0
    # the tlogs replay with pymavlink
    for name in ("agent2-link1-2.tlog", "agent1-events.tlog"):
        m = mavutil.mavlink_connection(str(tmp_path / "tlogs" / name))
        kinds = set()
        while (msg := m.recv_match()) is not None:
            kinds.add(msg.get_type())
        assert "TUNNEL" in kinds and "HEARTBEAT" in kinds, name
    gcs_logs = sorted((tmp_path / "gcs").glob("*.tlog"))
    assert len(gcs_logs) == 6
    assert "rates.png" in rep.data["files"]
    assert "delivered" in rep.text()


@pytest.mark.slow
def test_rates_mission_fig3_150_events(tmp_path):
    """The issue's check: every flow within 5% of its demand after the transient."""
    sc = load_scenario(FIG3)
    rep = run_rates(sc, tmp_path)
    assert rep.data["periods"] == 150
    _check_run(tmp_path, rep.data, tol=0.05)
    # coverage still works under the constraints: the windowed cost falls
    assert rep.data["cost_last"] < 0.8 * rep.data["cost_first"]


def test_planner_model_is_conservative():
    """(19) is a tangent of the truth's mean path loss: never above it."""
    import numpy as np

    sc = load_scenario(FIG3)
    setup = RatesSetup.from_scenario(sc)
    ch = planner_channel(sc, setup)
    truth = sc.channel_model().bands[0].pathloss
    d = np.linspace(5.0, 600.0, 200)
    b = ch.bands[0]
    assert np.all(b.c1_db - b.c2_db_per_m * d <= truth.gain_db(d) + 1e-9)
    req = plan_request(sc, setup)
    assert req.settings.links == tuple(sc.links)


def test_bad_rates_tables_fail_before_flight():
    raw = {"vehicles": [{"position": [0, 0], "fixed": True}, {"position": [30, 0]}],
           "rates": {"dest": 9}}
    with pytest.raises(ScenarioError, match=r"rates\.dest"):
        RatesSetup.from_scenario(parse_scenario(raw))
    raw["rates"] = {"dest": 1, "speed": 3}
    with pytest.raises(ScenarioError, match=r"rates\.speed"):
        RatesSetup.from_scenario(parse_scenario(raw))
    raw["rates"] = {"dest": 1, "demand": -1.0}
    with pytest.raises(ScenarioError, match=r"rates\.demand"):
        RatesSetup.from_scenario(parse_scenario(raw))
