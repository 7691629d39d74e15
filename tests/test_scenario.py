"""Scenario files: loading, topology, events, and errors that name file and key."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from onboard.config import ConfigError
from sitl.scenario import (
    inside_convex,
    line_scenario,
    load_scenario,
    parse_scenario,
    topology_links,
)
from tests.conftest import REPO

FIG1 = REPO / "sitl" / "scenarios" / "fig1.toml"


def test_fig1_scenario_loads_with_delaunay_links():
    sc = load_scenario(FIG1)
    assert sc.name == "fig1" and sc.seed == 1 and sc.periods == 500
    assert len(sc.vehicles) == 7 and sc.vehicles[0].fixed and not sc.vehicles[1].fixed
    pts = np.array([v.position for v in sc.vehicles])
    expected = set()
    for s in Delaunay(pts).simplices:
        for i, j in ((0, 1), (1, 2), (0, 2)):
            a, b = sorted((int(s[i]) + 1, int(s[j]) + 1))
            expected.add((a, b))
    assert set(sc.links) == expected
    assert sc.algorithm["kappa_1"] == 200.0 and sc.algorithm["h_1"] == 20.0
    assert sc.algorithm["gamma"] == {"kind": "paper", "a": 0.05, "b": 0.1, "c": 0.01}
    ch = sc.channel_model()
    assert ch.n_nodes == 7
    assert sc.sik_params().txpower == 20
    # Homes are the origin offset by the start positions (metres east/north).
    h = sc.home_of(2)
    assert (h.lat - sc.origin.lat) * 111_319.5 == pytest.approx(10.0, abs=0.1)


def test_topologies():
    pts = np.array([[0, 0], [10, 0], [0, 10], [10, 10]], float)
    assert len(topology_links("all", pts, [1, 2, 3, 4])) == 6
    assert topology_links("explicit", pts, [1, 2, 3, 4], [(3, 1), (2, 4)]) == [(1, 3), (2, 4)]
    assert len(topology_links("delaunay", pts, [1, 2, 3, 4])) == 5
    # Collinear teams have no triangulation: the chain along the line.
    line = np.array([[0, 0], [60, 0], [30, 0]], float)
    assert topology_links("delaunay", line, [1, 2, 3]) == [(1, 3), (2, 3)]
    assert line_scenario(4).links == [(1, 2), (2, 3), (3, 4)]
    assert line_scenario(1).links == []


def test_event_sampling_stays_in_workspace_and_follows_the_mixture():
    sc = load_scenario(FIG1)
    z = sc.events.sample(np.random.default_rng(0), sc.workspace, 4000)
    assert z.shape == (4000, 2)
    assert inside_convex(sc.workspace, z).all()
    assert np.allclose(z.mean(axis=0), [300, 300], atol=5.0)
    assert z.std(axis=0) == pytest.approx([60, 60], rel=0.1)
    uni = parse_scenario({"vehicles": [{"position": [0, 0]}],
                          "workspace": {"polygon": [[0, 0], [100, 0], [0, 100]]}})
    zu = uni.events.sample(np.random.default_rng(1), uni.workspace, 2000)
    assert inside_convex(uni.workspace, zu).all() and (zu.sum(axis=1) <= 100 + 1e-9).all()


def _err(raw, tmp_path=None):
    with pytest.raises(ConfigError) as e:
        parse_scenario(raw, "team.toml")
    assert str(e.value).startswith("team.toml: ")
    return e.value


def test_bad_scenarios_name_file_key_and_expectation(tmp_path):
    ok = [{"position": [0, 0]}, {"position": [30, 0]}]
    assert _err({"vehicles": ok, "colour": 1}).key == "colour"
    assert _err({}).key == "vehicles"
    assert _err({"vehicles": [{"position": [0]}]}).key == "vehicles[0].position"
    assert _err({"vehicles": [{"position": [0, float("nan")]}]}).key == "vehicles[0].position"
    assert _err({"vehicles": [{"position": [0, 0], "speed": 3}]}).key == "vehicles[0].speed"
    e = _err({"vehicles": [{"position": [0, 0], "id": 1}, {"position": [5, 0], "id": 1}]})
    assert e.key == "vehicles.id" and "[1]" in e.expected
    assert _err({"vehicles": [{"position": [0, 0], "fixed": "yes"}]}).key == "vehicles[0].fixed"
    assert _err({"vehicles": ok, "topology": {"kind": "ring"}}).key == "topology.kind"
    assert _err({"vehicles": ok, "topology": {"kind": "explicit", "links": [[1, 9]]}}).key == \
        "topology.links[0]"
    e = _err({"vehicles": ok, "workspace": {"polygon": [[0, 0], [10, 10], [10, 0], [0, 10]]}})
    assert "convex" in e.expected
    e = _err({"vehicles": ok, "workspace": {"polygon": [[0, 0], [10, 0], [0, 10]]}})
    assert "outside: [2]" in e.expected
    assert _err({"vehicles": ok, "events": {"kind": "gaussian_mixture"}}).key == "events.means"
    assert _err({"vehicles": ok, "events": {"kind": "gaussian_mixture", "means": [[0, 0]],
                                            "stds": [-1.0]}}).key == "events.stds"
    e = _err({"vehicles": ok, "channel": {"shadowing": {"sigma": 3}}})
    assert e.key == "channel" and "sigma" in e.expected
    e = _err({"vehicles": ok, "radio": {"txpowr": 5}})
    assert e.key == "radio" and "txpowr" in e.expected
    assert _err({"vehicles": ok, "radio": {"preset": "nope"}}).key == "radio.preset"
    assert _err({"vehicles": ok, "seed": -1}).key == "seed"
    assert _err({"vehicles": ok, "periods": 2.5}).key == "periods"


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicles\nposition = 1\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(bad)
    assert str(bad) in str(e.value) and e.value.key == "<file>"
