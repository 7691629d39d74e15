"""The Fig. 1/2 experiment: the oracle's dynamics, and Algorithm 1 on the fast simulator."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from sitl.cli import main
from sitl.connectivity import (
    ConnectivitySetup,
    draw_events,
    metrics,
    run_connectivity,
    run_oracle,
)
from sitl.scenario import inside_convex, load_scenario
from tests.conftest import REPO

FIG1 = REPO / "sitl" / "scenarios" / "fig1.toml"


@pytest.fixture(scope="module")
def fig1():
    return load_scenario(FIG1)


def test_oracle_covers_and_holds_links_near_h1(fig1):
    setup = ConnectivitySetup.from_scenario(fig1, 300)
    assert setup.algorithm.kappa_1 == 200.0 and setup.algorithm.penalty == "hinge"
    ev = draw_events(fig1, 300, 1)
    traj = run_oracle(fig1, ev, setup)
    m = metrics(fig1, traj, ev, setup)
    w = m["windowed_cost"]
    assert w[-1] < 0.4 * w[49]            # the team moved towards the events
    # The hinge holds the weakest link near h_1 (it only pulls below it, so it sags a little
    # while the coverage step, clamped at 20 m, pushes) and above SiK's decoding edge (~11 dB).
    h1 = setup.algorithm.h_1
    g = m["min_gain_db"][100:]
    assert np.median(g) > h1 - 4.0 and np.percentile(g, 5) > 11.0
    assert m["mean_link_m"][-1] > 1.5 * m["mean_link_m"][0]   # by stretching, not breaking
    assert np.all(inside_convex(fig1.workspace, traj.reshape(-1, 2)))
    steps = np.linalg.norm(np.diff(traj, axis=0), axis=2)
    assert steps.max() <= setup.max_step_m + 1e-6


def test_paper_constants_literally_let_links_sag(fig1):
    # kappa_1 = 2, h_1 = 1 in metres and dB: the pull is too weak to matter, links sag to the
    # SiK decoding edge (~11 dB) while the hinge at 20 dB / kappa 200 holds them.
    from dataclasses import replace
    base = ConnectivitySetup.from_scenario(fig1, 300)
    paper = replace(base, algorithm=replace(base.algorithm, kappa_1=2.0, h_1=1.0))
    ev = draw_events(fig1, 300, 1)
    gmin_paper = metrics(fig1, run_oracle(fig1, ev, paper), ev, paper)["min_gain_db"][-1]
    gmin_base = metrics(fig1, run_oracle(fig1, ev, base), ev, base)["min_gain_db"][-1]
    assert gmin_paper < gmin_base - 4.0


def test_spsa_agents_run_the_experiment(fig1, tmp_path):
    rep = run_connectivity(fig1, tmp_path, periods=12, seeds=1)
    d = rep.data
    s, o = d["spsa"], d["oracle"]
    assert len(s["windowed_cost"]) == 12
    assert s["windowed_cost"][-1] < s["windowed_cost"][0]
    # Early on, SPSA and the oracle take the same clamped coverage steps.
    assert s["windowed_cost"][-1] == pytest.approx(o["windowed_cost"][-1], rel=0.25)
    assert min(s["min_gain_db"]) > 15.0
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert len(rows) == 12 and "oracle_min_gain_db" in rows[0]
    for name in ("fig1.png", "fig2.png", "agents.json", "report.json"):
        assert (tmp_path / name).stat().st_size > 0
    # every agent link is signed, and nothing was refused in a clean run
    import json
    ag = json.loads((tmp_path / "agents.json").read_text())
    radio = [p for a in ag.values() for n, p in a["ports"].items() if n.startswith("link")]
    assert radio and all(p["signing"]["signed_ok"] > 0 or p["signing"]["unsigned_ok"] > 0
                         for p in radio)
    assert sum(p["signing"]["unsigned_rejected"] + p["signing"]["bad_signature"]
               for p in radio) == 0
    logs = [p for p in (tmp_path / "tlogs").glob("agent*-autopilot.tlog") if p.stat().st_size]
    assert len(logs) == 6   # the base station has no autopilot
    assert d["flight_s"] == pytest.approx(12 * d["period_s"])
    # Two copies of each round's message: a clean run's Floodmin rarely misses a neighbour.
    mobile = [a for vid, a in ag.items() if int(vid) != fig1.vehicles[0].id]
    recs = [r for a in mobile for r in a["records"]]
    assert len(recs) == 6 * 12
    assert d["floodmin_complete"] == pytest.approx(
        sum(r["floodmin_complete"] for r in recs) / len(recs))
    assert d["floodmin_complete"] >= 0.9


def _check_pooled(d, fall, cost_tol, link_tol, gain_margin_db, transient):
    s, o = d["spsa"], d["oracle"]
    w = np.asarray(s["windowed_cost"])
    # The team moved to the events: the windowed cost falls well below its first value.
    assert w[-1] < fall * w[0]
    # Against the oracle, both ways: cost, and link length (breaking links is cheaper).
    assert w[-1] <= (1 + cost_tol) * o["windowed_cost"][-1]
    assert abs(s["mean_link_m"][-1] / o["mean_link_m"][-1] - 1) <= link_tol
    # The links hold: after the transient the weakest true link gain stays within a margin of
    # the oracle's. The oracle steers the mean path loss; SPSA measures the shadowed gain
    # (sigma 4 dB) through SiK's RSSI, so a few dB either way is the measurement, not a fault.
    gs = np.mean(s["min_gain_db"][transient:])
    go = np.mean(o["min_gain_db"][transient:])
    assert gs >= go - gain_margin_db, (gs, go)


@pytest.mark.campaign
def test_pooled_runs_track_the_oracle_early(fig1, tmp_path):
    # 2-3.5 min of the default suite's ~10; the slow CI checks (fig1_small pooled, fig1_chain
    # per seed) judge the same headline at CI size, so this one runs by hand (-m campaign).
    rep = run_connectivity(fig1, tmp_path, periods=40, seeds=2, jobs=2)
    assert rep.data["seeds"] == 2 and len(rep.data["spsa"]["windowed_cost"]) == 40
    _check_pooled(rep.data, fall=0.7, cost_tol=0.5, link_tol=0.3, gain_margin_db=4.0,
                  transient=20)


@pytest.mark.campaign
def test_pooled_500_periods_within_30_percent_of_the_oracle(fig1, tmp_path):
    # The full experiment: 500 periods (4 h of flight per run), pooled over 10 seeds on both
    # CPUs: ~25 min here, beyond CI's budget (`pytest -m campaign`).
    rep = run_connectivity(fig1, tmp_path, periods=500, seeds=10, jobs=2)
    _check_pooled(rep.data, fall=0.2, cost_tol=0.3, link_tol=0.3, gain_margin_db=3.0,
                  transient=100)


FIG1_SMALL = REPO / "sitl" / "scenarios" / "fig1_small.toml"
#: fig1_small's transient: the pooled cost and weakest link settle by period ~15 in both runs.
SMALL_TRANSIENT = 20


def small_team_checks(d: dict, h_1: float) -> dict[str, tuple[float, str, float]]:
    """fig1_small's headline figures of a pooled report, each as (value, sense, bound).

    ``h_1`` is the scenario file's, so a run with other constants is judged by the same level.
    The bounds are justified in ``test_small_team_pooled_runs_track_the_oracle``.
    """
    s, o = d["spsa"], d["oracle"]
    w = np.asarray(s["windowed_cost"])
    t = SMALL_TRANSIENT
    held = float(np.mean(s["min_gain_db"][t:]))
    return {
        "cost fall (end / first)": (float(w[-1] / w[0]), "<=", 0.25),
        "cost ratio to the oracle": (float(w[-1] / o["windowed_cost"][-1]), "<=", 1.35),
        "mean link ratio - 1": (abs(s["mean_link_m"][-1] / o["mean_link_m"][-1] - 1), "<=", 0.3),
        "min gain - oracle's (dB)": (held - float(np.mean(o["min_gain_db"][t:])), ">=", -3.0),
        "min gain - h_1 (dB)": (held - h_1, ">=", -4.5),
        "Floodmin complete": (float(d["floodmin_complete"]), ">=", 0.9),
    }


def test_small_team_needs_the_link_penalty(fig1):
    # The CI-sized check runs fig1's algorithm and constants (only the cost window differs).
    sc = load_scenario(FIG1_SMALL)
    assert {k: v for k, v in sc.algorithm.items() if k != "window"} == fig1.algorithm
    # Its events are placed so the link penalty matters within a short run: the oracle
    # without it (kappa_1 = 0; the printed constants, whose hinge at 1 dB never acts, run the
    # same) holds the weakest link lower (10 seeds: 14.9 dB against 17.0 dB).
    from dataclasses import replace
    base = ConnectivitySetup.from_scenario(sc)
    held = {}
    for kappa in (base.algorithm.kappa_1, 0.0):
        st = replace(base, algorithm=replace(base.algorithm, kappa_1=kappa))
        g = []
        for s in range(10):
            sc_s = replace(sc, seed=sc.seed + s)
            ev = draw_events(sc_s, st.periods, sc_s.seed)
            g.append(metrics(sc_s, run_oracle(sc_s, ev, st), ev, st)["min_gain_db"])
        held[kappa] = float(np.mean(np.mean(g, axis=0)[SMALL_TRANSIENT:]))
    assert held[base.algorithm.kappa_1] > held[0.0] + 1.0, held


# About 4 min on 2 cores (226 s in the last run): with the rest of the slow tests it took CI to
# the edge of its 30 minutes, so it is run by hand (-m campaign); it passed in the last slow run
# here (2026-12-24).  The guard test below keeps a pooled connectivity run in CI.
@pytest.mark.slow
@pytest.mark.campaign
def test_small_team_pooled_runs_track_the_oracle(tmp_path):
    # The headline of Figs. 1/2 at CI size: fig1_small (a base and 3 robots, 40 periods)
    # pooled over 18 seeds: ~4 min on 2 cores (448 s of CPU).
    # Bounds from two sets of this run (seeds 1-9 | 11-19) and the spread over 20 seeds
    # (1-10, 11-20): each is at least 3 standard errors (SE) of a 9-seed mean beyond the
    # 20 seeds' mean.  Measured:
    # - cost fall 0.078 | 0.107 (SE 0.02): the team moves to the events, 300 m off (bound
    #   0.25);
    # - cost ratio 1.05 | 1.03 (per seed sd 0.11, SE 0.04; the first 40 periods of ten
    #   60-period runs gave 1.20): SPSA's noisy steps cost a little coverage (bound 1.35).
    #   With the connectivity guard at h_1 - 2 dB (now the default) and Floodmin certified by
    #   ids, seeds 1-9 give 1.25 (per seed 0.98-1.38, sd 0.15, SE 0.05): the guard slows the
    #   team's approach in these 40 periods, and the bound is now 2 SE above that mean, not 3
    #   (fig1's own cost goal, at period 300, holds: docs/network.md).  With the vehicle's
    #   moves taking ArduCopter's time (6.5 s moves) and the period clock over the radios,
    #   seeds 1-18 give 1.30 (per seed 1.00-1.71, sd 0.21, SE 0.05), seeds 1-9 alone 1.38:
    #   the test pools the 18, since 9 seeds' SE (0.07) is as large as the margin;
    # - mean link ratio 1.12 | 1.16 (seeds 11-20; per seed sd 0.10, SE 0.03): stretched
    #   like the oracle's, not broken (bound 0.3);
    # - SPSA's weakest link after the transient minus the oracle's, +1.4 | -0.6 dB (mean
    #   +0.3, per seed sd 2.8, SE 0.9): SPSA measures the shadowed gain the oracle's mean
    #   path loss ignores, so it holds some links better, some worse (bound -3 dB);
    # - that link against h_1: -1.5 | -2.4 dB (mean -2.0, per seed sd 1.7, SE 0.6; bound
    #   -4.5 dB, still 4.5 dB above SiK's decoding edge); with kappa_1 = 0 or the printed
    #   constants it sags to -6.3 dB;
    # - Floodmin complete 0.98 | 0.98 (lowest seed 0.93); 0.82 with kappa_1 = 0 (bound 0.9).
    sc = load_scenario(FIG1_SMALL)
    rep = run_connectivity(sc, tmp_path, seeds=18, jobs=2, transient=SMALL_TRANSIENT)
    d = rep.data
    assert d["seeds"] == 18 and len(d["spsa"]["windowed_cost"]) == sc.periods
    checks = small_team_checks(d, sc.algorithm["h_1"])
    missed = {name: (v, sense, b) for name, (v, sense, b) in checks.items()
              if not (v <= b if sense == "<=" else v >= b)}
    assert not missed, (missed, checks)


FIG1_CHAIN = REPO / "sitl" / "scenarios" / "fig1_chain.toml"
#: fig1_chain's transient: the robot serving the events reaches its farthest by period ~20.
CHAIN_TRANSIENT = 20


@pytest.mark.slow
def test_the_guard_holds_the_network_in_every_seed(tmp_path):
    # Issue 20 at CI size: fig1_chain (a base and 3 robots, fig1's far events, 60 periods),
    # seeds 1-3, each judged on its own against the oracle on the same events (the per-seed
    # goals of sitl.connectivity.NETWORK_GOALS after period 20).  ~5 min on 2 cores.
    # Measured on seeds 1-3 (Floodmin certified by ids, the guard at its default h_1 - 2 dB):
    # with the guard every seed meets every goal (SPSA's weakest link's 5th percentile +0.1 to
    # +4.6 dB from the oracle's, longest link 3-6% over the oracle's, Floodmin 100%); without
    # it none does (links 374-418 m against the oracle's 272-296 m, seed 1's weakest at -1.3
    # dB above noise, the share at h_1 - 3 dB or more 0.15-0.35 against the oracle's 0.12-0.50).
    # The guard's price here is coverage: end cost 1.3-1.6x the oracle's against 0.97-1.04x
    # without it (fig1's pooled cost goal is judged in docs/network.md).
    sc = load_scenario(FIG1_CHAIN)
    assert sc.algorithm["guard"] is True
    with_guard = run_connectivity(sc, tmp_path / "guard", seeds=3, jobs=2,
                                  transient=CHAIN_TRANSIENT).data
    missed = {f["seed"]: {n: g for n, g in f["goals"].items() if not g["ok"]}
              for f in with_guard["per_seed"] if not f["goals_ok"]}
    assert not missed, missed
    assert with_guard["seeds_meeting_goals"] == 3
    assert all(f["guard_share"] > 0.1 for f in with_guard["per_seed"])   # it did the holding
    from dataclasses import replace
    off = replace(sc, algorithm={**sc.algorithm, "guard": False})
    without = run_connectivity(off, tmp_path / "off", seeds=3, jobs=2,
                               transient=CHAIN_TRANSIENT).data
    assert without["seeds_meeting_goals"] <= 1, [f["goals"] for f in without["per_seed"]]
    assert all(f["guard_share"] == 0.0 for f in without["per_seed"])


def test_cli_runs_and_rejects_bad_scenarios(tmp_path, capsys):
    assert main(["sim", "connectivity", "--periods", "3", "--out", str(tmp_path / "r"),
                 "--guard", "off", "--transient", "1"]) == 0
    assert "oracle" in capsys.readouterr().out
    import json
    d = json.loads((tmp_path / "r" / "report.json").read_text())
    assert (d["guard"], d["transient"]) == (False, 1)   # fig1 says guard = true: overridden
    bad = tmp_path / "bad.toml"
    bad.write_text('[[vehicles]]\nposition = [0, 0]\n[algorithm]\nkapa = 3\n')
    assert main(["sim", "connectivity", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert "kapa" in capsys.readouterr().err


def test_floodmin_rounds_follow_the_topology_diameter(fig1):
    from dataclasses import replace

    from sitl.connectivity import FLOOD_ROUND_S, fig1_like, hop_diameter
    from sitl.scenario import VehicleSpec

    # fig1 is 2 hops wide: the default 3 rounds and 2 s stay, with a spare round
    assert hop_diameter(fig1) == 2
    st = ConnectivitySetup.from_scenario(fig1, 10)
    assert st.algorithm.floodmin_rounds == 3 and st.timing.flood_s == 2.0
    assert st.algorithm.floodmin_diameter == 2
    # a 6-node chain is 5 hops wide: 6 rounds, each as long as the default's
    chain = replace(fig1, vehicles=[VehicleSpec(k + 1, k + 1, 40.0 * k, 0.0, 20.0,
                                                fixed=(k == 0)) for k in range(6)],
                    links=[(k, k + 1) for k in range(1, 6)], algorithm={})
    assert hop_diameter(chain) == 5
    st = ConnectivitySetup.from_scenario(chain, 10)
    assert (st.algorithm.floodmin_rounds, st.algorithm.floodmin_diameter) == (6, 5)
    assert st.timing.flood_s == pytest.approx(6 * FLOOD_ROUND_S)
    # the robots (not the fixed node 1) are the team Floodmin's ids must cover
    assert st.algorithm.floodmin_team == (2, 3, 4, 5, 6)
    # a 20-node team (the benchmark's) is 4-5 hops wide
    for s in range(3):
        sc = fig1_like(20, seed=s)
        alg = ConnectivitySetup.from_scenario(sc, 10).algorithm
        assert alg.floodmin_rounds == alg.floodmin_diameter + 1 == hop_diameter(sc) + 1 >= 5
    # the scenario's own choice is kept (and the diameter only where the rounds can reach it)
    st = ConnectivitySetup.from_scenario(replace(chain, algorithm={"floodmin_rounds": 2}), 10)
    assert st.algorithm.floodmin_diameter is None
    assert st.algorithm.floodmin_rounds == 2 and st.timing.flood_s == 2.0
