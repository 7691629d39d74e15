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
    logs = [p for p in (tmp_path / "tlogs").glob("agent*-autopilot.tlog") if p.stat().st_size]
    assert len(logs) == 6   # the base station has no autopilot
    assert d["flight_s"] == pytest.approx(12 * d["period_s"])


def test_cli_runs_and_rejects_bad_scenarios(tmp_path, capsys):
    assert main(["sim", "connectivity", "--periods", "3", "--out", str(tmp_path / "r")]) == 0
    assert "oracle" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('[[vehicles]]\nposition = [0, 0]\n[algorithm]\nkapa = 3\n')
    assert main(["sim", "connectivity", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert "kapa" in capsys.readouterr().err
