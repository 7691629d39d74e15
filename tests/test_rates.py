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
from onboard.config import ConfigError
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM
from sitl.rates import RatesSetup, plan_request, planner_channel, run_rates
from sitl.scenario import Scenario, load_scenario, parse_scenario

FIG3 = Path(__file__).parent.parent / "sitl" / "scenarios" / "fig3.toml"
#: the same mission on one shared band, every SiK pair hopping over 50 channels
FIG3_SHARED = FIG3.with_name("fig3_shared.toml")


def _check_run(out: Path, data: dict, tol: float, sc: Scenario) -> None:
    p = data["projections"]
    assert p["count"] >= data["periods"] - 1
    assert p["feasible"] == p["count"]
    assert p["all_acked"] >= p["count"] - 1
    # the control floor held in (nearly) every period: planned with it, the snapped plan
    # passes the re-check with every radio link at 17 dBm; no robot lost a radio link long
    # enough for the failsafe, none sat a period out
    fl = data["floor"]
    assert fl["dbm"] == 17.0
    assert fl["kept"] >= p["count"] - max(1, p["count"] // 50) and fl["dropped"] <= 1 + \
        p["count"] // 50
    assert sum(data["link_lost"].values()) == 0, data["link_lost"]
    assert sum(data["sat_out"].values()) == 0, data["sat_out"]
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
            # with its floors: both directions of the 11 radio links, at 17 dBm or more
            assert len(plan.floors) == 2 * 11 and min(plan.floors.values()) >= 0.05
            # and every radio link within the range its radios hear each other at the floor
            assert len(plan.ranges) == 11 and max(plan.ranges.values()) == pytest.approx(
                data["link_range_m"], rel=1e-9)
    # the flown links too, so the control traffic got through (Floodmin completed in nearly
    # every agent-period).  At each period's start, every vehicle on its waypoint as the
    # safety filter let it be: the longest link's mean gain within 1 dB of the planned range's
    # (the range keeps margin_db = 8 dB above SiK's decoding for control traffic; own
    # channels, seed 1: 202.3 m against a 197.2 m range, 0.4 dB, with ids-certified Floodmin;
    # 201.5 m before).  On the way, where one end of a link may arrive before the other,
    # within one step more.
    assert 150.0 < data["link_range_m"] < 250.0
    c = data["constraints"]
    pl = sc.channel_model().bands[0].pathloss
    lost_db = float(pl.gain_db(data["link_range_m"])) - float(
        pl.gain_db(c["longest_radio_link_settled_m"]))
    assert lost_db <= 1.0, (lost_db, c)
    assert c["longest_radio_link_m"] <= data["link_range_m"] + setup_max_step(data), c
    assert data["floodmin_complete"] >= 0.9


def setup_max_step(data: dict) -> float:
    """The mission's step limit per period (the safety filter's), from its report."""
    return float(data["max_step_m"])


def test_rates_mission_short(tmp_path):
    sc = load_scenario(FIG3)
    setup = replace(RatesSetup.from_scenario(sc, 24), transient=6)
    rep = run_rates(sc, tmp_path, 24, setup)
    _check_run(tmp_path, rep.data, tol=0.05, sc=sc)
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
@pytest.mark.parametrize("path", [FIG3, FIG3_SHARED], ids=["own-channels", "shared-band"])
def test_rates_mission_fig3_150_events(tmp_path, path):
    """The issue's check, on every link's own channel and on one shared band: every flow within
    5% of its demand after the transient."""
    sc = load_scenario(path)
    rep = run_rates(sc, tmp_path)
    assert rep.data["periods"] == 150
    _check_run(tmp_path, rep.data, tol=0.05, sc=sc)
    # coverage still works under the constraints: the windowed cost falls
    assert rep.data["cost_last"] < 0.8 * rep.data["cost_first"]


def test_rates_mission_shared_band_short(tmp_path):
    """Fig. 3 on one band: the planner's physical (22) at 1/50 (SiK's 50 channels), the truth's
    hopping collisions; every projection feasible, every flow within 5%."""
    sc = load_scenario(FIG3_SHARED)
    assert sc.shared_band and sc.sik_params().num_channels == 50
    setup = replace(RatesSetup.from_scenario(sc, 24), transient=6)
    rep = run_rates(sc, tmp_path, 24, setup)
    d = rep.data
    assert d["shared_band"] is True and d["interference"] == "physical"
    assert d["interference_scale"] == pytest.approx(0.02)
    _check_run(tmp_path, d, tol=0.05, sc=sc)
    plan = read_plan(sorted((tmp_path / "gcs").glob("plan-*.json"))[0])
    assert plan.channel.interference == "physical"
    assert plan.channel.interference_scale == pytest.approx(0.02)
    assert "x 0.02" in rep.text() and "one shared band" in rep.text()
    assert "control floor 17 dBm on every radio link: kept in" in rep.text()


def test_interference_scale_of_the_planner():
    shared, own = load_scenario(FIG3_SHARED), load_scenario(FIG3)
    setup = RatesSetup.from_scenario(shared)
    assert setup.interference_scale is None and setup.scale(shared) == pytest.approx(1 / 50)
    assert planner_channel(shared, setup).interference_scale == pytest.approx(1 / 50)
    # solved with room for the radios' rounding up: HM-TRP's largest step, 2 -> 5 dBm
    assert plan_request(shared, setup).settings.interference_headroom == pytest.approx(
        10 ** 0.3)
    # the radios' S10 sets it; a configured value wins; without a shared band it is 1
    fewer = replace(shared, radio={**shared.radio, "num_channels": 20})
    assert RatesSetup.from_scenario(fewer).scale(fewer) == pytest.approx(1 / 20)
    assert replace(setup, interference_scale=1.0).scale(shared) == 1.0
    assert RatesSetup.from_scenario(own).scale(own) == 1.0
    raw = {"vehicles": [{"position": [0, 0], "fixed": True}, {"position": [30, 0]}],
           "rates": {"dest": 1, "interference": "physical", "interference_scale": 0.1}}
    assert RatesSetup.from_scenario(parse_scenario(raw)).interference_scale == 0.1
    for bad in (1.5, -0.5, "auto"):
        raw["rates"]["interference_scale"] = bad
        with pytest.raises(ConfigError, match=r"rates\.interference_scale"):
            RatesSetup.from_scenario(parse_scenario(raw))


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
    with pytest.raises(ConfigError, match=r"rates\.dest"):
        RatesSetup.from_scenario(parse_scenario(raw))
    raw["rates"] = {"dest": 1, "speed": 3}
    with pytest.raises(ConfigError, match=r"rates\.speed"):
        RatesSetup.from_scenario(parse_scenario(raw))
    raw["rates"] = {"dest": 1, "demand": -1.0}
    with pytest.raises(ConfigError, match=r"rates\.demand"):
        RatesSetup.from_scenario(parse_scenario(raw))
