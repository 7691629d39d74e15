"""Issue 20's per-seed network figures in ``mavswarm sim connectivity``'s report."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from sitl.connectivity import (
    GAIN_GOALS,
    NEAR_H1_DB,
    NETWORK_GOALS,
    ConnectivitySetup,
    draw_events,
    metrics,
    run_connectivity,
    run_oracle,
    seed_figures,
)
from sitl.scenario import load_scenario
from tests.conftest import REPO

FIG1 = REPO / "sitl" / "scenarios" / "fig1.toml"
PERIODS, SEEDS, TRANSIENT = 10, 2, 5


@pytest.fixture(scope="module")
def fig1():
    return load_scenario(FIG1)


@pytest.fixture(scope="module")
def run(fig1, tmp_path_factory):
    # One short run for every test here (~65 s of CPU over two processes): two seeds, the
    # second in a worker; 10 periods, 5 after the transient, are enough to check the figures.
    out = tmp_path_factory.mktemp("network")
    rep = run_connectivity(fig1, out, periods=PERIODS, seeds=SEEDS, jobs=2, transient=TRANSIENT)
    rows = json.loads((out / "metrics.json").read_text())
    return rep, json.loads((out / "report.json").read_text()), rows


def _column(rows, who, fig, seed):
    return np.array([r[f"{who}_{fig}_seed{seed}"] for r in rows])


def _result_from_files(d, rows, f):
    """A ``seed_figures`` input rebuilt from what the run wrote (metrics.json, report.json)."""
    return {"seed": f["seed"], "floodmin_complete": f["floodmin_complete"],
            "flight_s": d["flight_s"],
            "end": {w: np.array(f[w]["end_positions"]) for w in ("spsa", "oracle")},
            **{w: {m: _column(rows, w, m, f["seed"]) for m in ("min_gain_db", "windowed_cost")}
               for w in ("spsa", "oracle")}}


def test_every_seed_has_its_figures_consistent_with_metrics_json(fig1, run):
    rep, d, rows = run
    assert rep.data["per_seed"] == d["per_seed"]
    assert [f["seed"] for f in d["per_seed"]] == [fig1.seed + s for s in range(SEEDS)]
    assert d["transient"] == TRANSIENT and len(rows) == PERIODS
    h_1 = d["h_1"]
    for f in d["per_seed"]:
        assert f["transient"] == TRANSIENT
        assert f["flight_min"] == pytest.approx(PERIODS * d["period_s"] / 60)
        assert 0.0 <= f["floodmin_complete"] <= 1.0
        for who in ("spsa", "oracle"):
            x = f[who]
            g = _column(rows, who, "min_gain_db", f["seed"])[TRANSIENT:]
            # metrics.json keeps 4 decimals; the report's figures are from the unrounded curves
            assert x["min_gain_p5_db"] == pytest.approx(np.percentile(g, 5), abs=1e-3)
            assert x["min_gain_lowest_db"] == pytest.approx(g.min(), abs=1e-3)
            assert x["share_near_h1"] == pytest.approx(np.mean(g >= h_1 - NEAR_H1_DB))
            w = _column(rows, who, "windowed_cost", f["seed"])
            assert x["windowed_cost_end"] == pytest.approx(w[-1], abs=1e-3)
            end = np.array(x["end_positions"])
            assert end.shape == (len(fig1.vehicles), 2)
            lengths = [float(np.linalg.norm(end[fig1.index(a)] - end[fig1.index(b)]))
                       for a, b in fig1.links]
            assert x["longest_link_m"] == pytest.approx(max(lengths))
            assert [lk["length_m"] for lk in x["end_links"]] == pytest.approx(lengths)
            assert all(math.isfinite(v) for v in (x["min_gain_p5_db"], x["min_gain_lowest_db"],
                                                    x["share_near_h1"], x["longest_link_m"]))
        assert f["cost_ratio"] == pytest.approx(
            f["spsa"]["windowed_cost_end"] / f["oracle"]["windowed_cost_end"])
    # The per-seed curves are the pooled ones' parts, and the pooled Floodmin their mean.
    for who in ("spsa", "oracle"):
        pooled = np.array([r[f"{who}_min_gain_db"] for r in rows])
        parts = np.mean([_column(rows, who, "min_gain_db", f["seed"]) for f in d["per_seed"]],
                        axis=0)
        assert pooled == pytest.approx(parts, abs=1e-3)
    assert d["floodmin_complete"] == pytest.approx(
        np.mean([f["floodmin_complete"] for f in d["per_seed"]]))


def test_oracle_end_positions_are_the_oracle_run_on_the_seed_events(fig1, run):
    # The second seed ran in a worker: its oracle redone here must give the same end and gains.
    _, d, rows = run
    f = d["per_seed"][1]
    sc = replace(fig1, seed=f["seed"])
    setup = ConnectivitySetup.from_scenario(sc, PERIODS)
    ev = draw_events(sc, PERIODS, sc.seed)
    otraj = run_oracle(sc, ev, setup)
    assert np.array(f["oracle"]["end_positions"]) == pytest.approx(otraj[-1])
    m = metrics(sc, otraj, ev, setup)
    assert _column(rows, "oracle", "min_gain_db", f["seed"]) == pytest.approx(
        m["min_gain_db"], abs=1e-3)
    gains = [lk["gain_db"] for lk in f["oracle"]["end_links"]]
    # the end gains are the same channel truth as min_gain_db's, one step later
    m_end = metrics(sc, otraj[1:], ev, setup)
    assert min(gains) == pytest.approx(m_end["min_gain_db"][-1])


def test_goals_follow_their_values_and_bounds(run):
    _, d, _ = run
    for f in d["per_seed"]:
        s, o = f["spsa"], f["oracle"]
        assert set(f["goals"]) == set(NETWORK_GOALS)
        expected = {
            "min_gain_p5": s["min_gain_p5_db"] - o["min_gain_p5_db"],
            "min_gain_lowest": s["min_gain_lowest_db"] - o["min_gain_lowest_db"],
            "share_near_h1": s["share_near_h1"] - o["share_near_h1"],
            "longest_link": abs(s["longest_link_m"] / o["longest_link_m"] - 1),
            "floodmin_complete": f["floodmin_complete"],
        }
        for name, gl in f["goals"].items():
            _, sense, bound = NETWORK_GOALS[name]
            assert gl["bound"] == bound and gl["sense"] == sense
            assert gl["value"] == pytest.approx(expected[name])
            met = gl["value"] >= bound - 1e-9 if sense == ">=" else gl["value"] <= bound + 1e-9
            assert gl["ok"] is met
        assert f["goals_ok"] is all(gl["ok"] for gl in f["goals"].values())
    assert d["seeds_meeting_goals"] == sum(f["goals_ok"] for f in d["per_seed"])


def test_a_seed_that_loses_its_links_fails_the_gain_goals(fig1, run):
    # The same seed with SPSA's minimum gain 5 dB under the oracle's in every period.
    _, d, rows = run
    f = d["per_seed"][0]
    res = _result_from_files(d, rows, f)
    setup = ConnectivitySetup.from_scenario(fig1, PERIODS)
    same = seed_figures(replace(fig1, seed=f["seed"]), res, setup, TRANSIENT)
    assert same["goals"]["min_gain_p5"]["value"] == pytest.approx(
        f["goals"]["min_gain_p5"]["value"], abs=1e-3)
    bad = copy.deepcopy(res)
    bad["spsa"]["min_gain_db"] = res["oracle"]["min_gain_db"] - 5.0
    got = seed_figures(replace(fig1, seed=f["seed"]), bad, setup, TRANSIENT)
    assert got["goals"]["min_gain_p5"]["value"] == pytest.approx(-5.0)
    assert got["goals"]["min_gain_lowest"]["value"] == pytest.approx(-5.0)
    assert not got["goals"]["min_gain_p5"]["ok"] and not got["goals"]["min_gain_lowest"]["ok"]
    assert not got["goals_ok"] and got["worst_score"] >= 1.5 - 1e-9   # (5 - 2) / 2


def test_transient_is_clipped_to_the_run(fig1, run):
    _, d, rows = run
    f = d["per_seed"][0]
    res = _result_from_files(d, rows, f)
    setup = ConnectivitySetup.from_scenario(fig1, PERIODS)
    got = seed_figures(replace(fig1, seed=f["seed"]), res, setup)   # default 50 > 12 periods
    assert got["transient"] == PERIODS - 1
    last = res["spsa"]["min_gain_db"][-1]
    assert got["spsa"]["min_gain_p5_db"] == got["spsa"]["min_gain_lowest_db"] == last


def test_worst_seed_is_named_by_its_rule_with_its_plots(run):
    rep, d, _ = run
    per = d["per_seed"]
    scores = {f["seed"]: max((f["goals"][n]["bound"] - f["goals"][n]["value"])
                             / abs(f["goals"][n]["bound"]) for n in GAIN_GOALS) for f in per}
    for f in per:
        assert f["worst_score"] == pytest.approx(scores[f["seed"]])
    worst = max(scores, key=lambda s: (scores[s], -s))
    w = d["worst_seed"]
    assert w["seed"] == worst and w["rule"]
    assert {k: v for k, v in w.items() if k not in ("rule", "files")} == \
        next(f for f in per if f["seed"] == worst)
    assert w["files"] == ["worst_seed_config.png", "worst_seed_min_gain.png"]
    for name in w["files"]:
        assert (rep.run_dir / name).stat().st_size > 0 and name in d["files"]
    text = rep.text()
    assert f"worst seed {worst}" in text
    for f in per:
        assert any(line.split()[:1] == [str(f["seed"])] for line in text.splitlines())
