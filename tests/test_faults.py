"""Faults in flight (sitl.faults) on the Fig. 3 mission: detection, recovery, no constraint broken.

Each run: 22 periods of the fig3 scenario, the fault at period 8 (3 periods long where it
ends), scored by ``sitl.faults.score``.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from sitl.faults import Fault
from sitl.rates import RatesSetup, run_rates
from sitl.scenario import load_scenario

FIG3 = Path(__file__).parent.parent / "sitl" / "scenarios" / "fig3.toml"
PERIODS = 22


def _run(tmp_path: Path, fault: Fault | list[Fault], **setup_kw) -> dict:
    sc = load_scenario(FIG3)
    setup = replace(RatesSetup.from_scenario(sc, PERIODS), transient=4, **setup_kw)
    faults = fault if isinstance(fault, list) else [fault]
    rep = run_rates(sc, tmp_path, PERIODS, setup, faults=faults)
    d = rep.data
    c = d["constraints"]
    assert c["samples"] > 250
    assert c["outside_fence"] == 0 and c["too_close"] == 0
    assert c["min_separation_m"] >= setup.min_separation_m - 1.0
    s = d["faults"][0]
    return {"data": d, "score": s, "dir": tmp_path}


def test_vehicle_lost_is_replanned_around_within_one_period(tmp_path):
    r = _run(tmp_path, Fault("vehicle_lost", 8, node=6))
    s, d = r["score"], r["data"]
    assert s["replanned_without_it_after_periods"] <= 1
    assert s["recovered_after_periods"] is not None and s["recovered_after_periods"] <= 2
    # the other four flows keep their rate; the lost robot's stops
    per = d["delivered"]["per_source"]
    assert all(abs(per[k] - 1.0) <= 0.05 for k in ("2", "3", "4", "5"))
    recs = json.loads((tmp_path / "gcs" / "gcs-metrics.json").read_text())
    recs = recs["records"] if isinstance(recs, dict) else recs
    later = [x for x in recs if x["period"] >= 10]
    assert later and all(6 in x["agents_lost"] and x["snapped_feasible"] for x in later)
    assert all("6" not in x["acks"] for x in later)   # nothing planned for it any more


def test_link_outage_reroutes_and_recovers(tmp_path):
    r = _run(tmp_path, Fault("link_outage", 8, 3, link=(1, 2)))
    s = r["score"]
    # the base's link to robot 2 is gone for 3 periods: packets given up on it go another way
    assert min(s["delivered_during"][:3]) >= 0.6 * 5.0
    assert s["recovered_after_periods"] is not None and s["recovered_after_periods"] <= 2
    agents = json.loads((tmp_path / "agents.json").read_text())
    assert agents["2"]["data"]["ports"]["link1-2"]["rerouted"] > 0
    # robot 2 noticed (no valid report for link_timeout_s), retreated and held, and went on
    # once the link was back; the base station, fixed, just waited
    kinds = [e[1] for e in agents["2"]["events"]]
    assert "state period -> link_lost" in kinds and "state link_lost -> ready" in kinds
    assert kinds.index("state link_lost -> ready") > kinds.index("state period -> link_lost")
    assert not any("link_lost" in e[1] for e in agents["1"]["events"])


def test_ground_station_loss_agents_hold_and_resume(tmp_path):
    r = _run(tmp_path, Fault("gcs_outage", 8, 3))
    s, d = r["score"], r["data"]
    # every agent held its position in each period without a station (no plan came)
    assert s["held_during"] == [6, 6, 6]
    assert s["plans_resumed_after_periods"] == 0
    agents = json.loads((tmp_path / "agents.json").read_text())
    assert all(a["counters"]["plan_timeouts"] >= 3 for a in agents.values())
    # the data plane does not need the station: the flows went on
    assert abs(d["delivered"]["ratio"] - 1.0) <= 0.05


def test_solver_failure_keeps_the_last_feasible_plan(tmp_path):
    r = _run(tmp_path, Fault("solver_failure", 8, 3))
    s, d = r["score"], r["data"]
    assert s["infeasible_projections"] == 3 and s["held_during"] == [6, 6, 6]
    assert s["plans_resumed_after_periods"] == 0
    # nothing of a failed projection was sent: no plan file for those periods, and every
    # agent was told to hold (PLAN feasible = 0) instead
    plans = {int(f.stem.split("-")[1]) for f in (tmp_path / "gcs").glob("plan-*.json")}
    assert not plans & {8, 9, 10} and {7, 11} <= plans
    agents = json.loads((tmp_path / "agents.json").read_text())
    assert all(a["counters"]["plans_infeasible"] == 3 for a in agents.values())
    assert abs(d["delivered"]["ratio"] - 1.0) <= 0.05


@pytest.mark.parametrize(("offset", "lo", "hi"), [(0.3, 0.9, 1.0), (1.0, 0.5, 0.88)])
def test_clock_offset_without_the_clock_exchange(tmp_path, offset, lo, hi):
    """Each agent on its own time source: a clock off by more than a Floodmin round loses
    coverage steps (the tolerance documented in onboard.period)."""
    r = _run(tmp_path, [Fault("clock_offset", node=3, offset_s=offset)], clock_sync=False)
    s, d = r["score"], r["data"]
    assert lo <= s["floodmin_complete_fraction"] <= hi
    # the plan phase is seconds long: plans still land; flows unaffected; nothing unsafe
    assert s["plans_applied_fraction"] >= 0.95
    assert abs(d["delivered"]["ratio"] - 1.0) <= 0.05


def test_clocks_2_s_apart_and_drifting_agree_over_the_radios(tmp_path):
    """Issue 13's clocks: two robots' SYSTEM_TIME 2 s ahead and 2 s behind, drifting
    +-50 ppm; the period clock follows the base station over TIMESYNC and Floodmin completes
    in at least 98% of agent-periods."""
    r = _run(tmp_path, [Fault("clock_offset", node=3, offset_s=2.0, drift_ppm=50.0),
                        Fault("clock_offset", node=5, offset_s=-2.0, drift_ppm=-50.0)])
    s, d = r["score"], r["data"]
    assert s["floodmin_complete_fraction"] >= 0.98
    assert s["plans_applied_fraction"] >= 0.98
    assert abs(d["delivered"]["ratio"] - 1.0) <= 0.05
    agents = json.loads((tmp_path / "agents.json").read_text())
    for i in (3, 5):
        c = agents[str(i)]["counters"]
        # one step to the reference's time before the first period, slews after
        assert c["clock_steps"] == 1 and c["timesync_samples"] > 100, (i, c)


def test_bad_faults_fail_before_flight(tmp_path):
    sc = load_scenario(FIG3)
    with pytest.raises(ValueError, match="no vehicle 42"):
        run_rates(sc, tmp_path, 3, faults=[Fault("vehicle_lost", 1, node=42)])
    with pytest.raises(ValueError, match="no radio link"):
        run_rates(sc, tmp_path, 3, faults=[Fault("link_outage", 1, link=(2, 6))])
    with pytest.raises(ValueError, match="fault kind"):
        Fault("meteor")


def test_ground_station_loss_falls_back_to_algorithm_1_when_configured(tmp_path):
    """With perturbation pairs, a silent station makes the agents fly Section IV's update on
    their own (after 2 periods without a plan) and take the plans again when it is back."""
    from onboard.agent import AlgorithmParams, PeriodTiming
    from onboard.spsa import StepSchedule

    sc = load_scenario(FIG3)
    setup = replace(RatesSetup.from_scenario(sc, 14), transient=3, on_ground_loss="connectivity",
                    timing=PeriodTiming(flood_s=2.0, move_s=6.0, dwell_s=5.0, pairs=1,
                                        plan_s=3.0),
                    algorithm=AlgorithmParams(kappa_1=200.0, h_1=20.0,
                                              eps=StepSchedule("constant", 5.0),
                                              floodmin_copies=2))
    rep = run_rates(sc, tmp_path, 14, setup, faults=[Fault("gcs_outage", 5, 5)])
    d = rep.data
    assert d["constraints"]["outside_fence"] == 0 and d["constraints"]["too_close"] == 0
    agents = json.loads((tmp_path / "agents.json").read_text())
    mobile = [a for vid, a in agents.items() if vid != "1"]
    # periods 5-9 without a station: held in 5; from 6, the second in a row without a plan,
    # to 9, Algorithm 1 on its own
    assert all(a["counters"]["ground_loss_moves"] == 4 for a in mobile)
    assert agents["1"]["counters"]["ground_loss_moves"] == 0   # the base never moves
    kinds = [e[1] for e in mobile[0]["events"]]
    assert "ground station lost" in kinds and "ground station back" in kinds
    (s,) = d["faults"]
    assert s["plans_resumed_after_periods"] == 0
    assert abs(d["delivered"]["ratio"] - 1.0) <= 0.05
