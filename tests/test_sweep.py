"""`mavswarm sweep` and the one way seeds are run (sitl.sweep, sitl.sweep_exec): the same numbers
on a cluster as one by one, resume after an interruption, a killed worker's task finishing
elsewhere, a failing run reported while the others finish, unknown keys refused up front.

Runs are a base station and one robot for 2 periods (~0.6 s each); the clusters are local, on
loopback, on ports Dask picks, without dashboards.
"""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard.config import ConfigError
from sitl import connectivity as cn
from sitl import sweep as sw
from sitl.scenario import parse_scenario
from sitl.sweep_exec import Runner, Task

TINY = {"name": "tiny", "seed": 3, "periods": 2,
        "workspace": {"polygon": [[-50, -50], [300, -50], [300, 300], [-50, 300]]},
        "vehicles": [{"position": [0, 0], "altitude": 3.0, "fixed": True},
                     {"position": [40, 10]}],
        "events": {"kind": "gaussian_mixture", "means": [[150, 150]], "stds": [40.0]},
        "channel": {"bands": [{"name": "915MHz",
                               "pathloss": {"model": "log_distance", "exponent": 3.5}}],
                    "shadowing": {"sigma_db": 4.0, "decorrelation_m": 20.0}},
        "radio": {"txpower": 20},
        "algorithm": {"kappa_1": 200.0, "h_1": 20.0, "penalty": "hinge", "cost": "quadratic",
                      "eps": 5.0, "window": 2}}


def _tiny_file(tmp_path: Path) -> Path:
    import tomli_w

    p = tmp_path / "tiny.toml"
    p.write_bytes(tomli_w.dumps(TINY).encode())
    return p


def _sweep(tmp_path: Path, **kw) -> sw.Sweep:
    raw = {"name": "t", "experiment": "connectivity", "scenario": str(_tiny_file(tmp_path)),
           "seeds": 3, "transient": 0, "grid": {"algorithm": {"max_step_m": [10.0, 20.0]}},
           **kw}
    return sw.parse_sweep(raw, str(tmp_path / "t.toml"), tmp_path)


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker LocalCluster shared by the tests that only need one running."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                     dashboard_address="127.0.0.1:0", worker_dashboard_address=None)
    try:
        yield c
    finally:
        c.close()


def test_sweep_on_two_workers_matches_the_seeds_run_one_by_one(tmp_path, cluster):
    sweep = _sweep(tmp_path)
    res = sw.run_sweep(sweep, tmp_path / "out", scheduler=cluster.scheduler_address)
    assert (res.runs, res.ran, res.skipped, res.failed) == (6, 6, 0, [])
    store = sw.Store(tmp_path / "out")
    for run in sweep.runs():
        # the same run by hand: the file's scenario at this step limit and seed, one by one
        doc = json.loads(json.dumps(TINY))
        doc["algorithm"]["max_step_m"] = run.point.values["algorithm.max_step_m"]
        sc = replace(parse_scenario(doc), seed=run.spec.seed)
        ref = cn._one_seed(sc, 0, cn.ConnectivitySetup.from_scenario(sc))
        got = store.get(run.key)["result"]
        for who in ("spsa", "oracle"):
            for m, v in ref[who].items():
                np.testing.assert_array_equal(np.asarray(got[who][m], dtype=float), v)
        assert got["floodmin_complete"] == ref["floodmin_complete"]
    assert [r.spec.seed for r in sweep.runs()] == [3, 4, 5] * 2
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [s["runs"] for s in summary] == [3, 3]
    for s in summary:
        assert s["windowed_cost_ci95_lo"] <= s["windowed_cost"] <= s["windowed_cost_ci95_hi"]
        assert s["flight_min"] > 0 and 0 <= s["floodmin_complete"] <= 1
    rows = (tmp_path / "out" / "table.csv").read_text().splitlines()
    assert len(rows) == 1 + 6 * 2   # a header, one row per run and period
    assert {"sweep_cost.png", "sweep_min_gain.png"} <= set(res.report.files)


def test_sim_connectivity_seeds_do_not_depend_on_the_workers(tmp_path, cluster):
    sc = parse_scenario(TINY)
    here = cn.run_connectivity(sc, tmp_path / "here", seeds=3, jobs=1)
    there = cn.run_connectivity(sc, tmp_path / "there", seeds=3,
                                scheduler=cluster.scheduler_address)
    for k in ("spsa", "oracle", "floodmin_complete"):
        assert here.data[k] == there.data[k]
    assert [f["seed"] for f in there.data["per_seed"]] == [3, 4, 5]


def test_an_interrupted_sweep_runs_only_what_was_missing(tmp_path):
    sweep = _sweep(tmp_path, seeds=2)
    out = tmp_path / "out"
    seen: list[str] = []

    def stop_halfway(rec):
        seen.append(rec["key"])
        if len(seen) == 2:
            raise KeyboardInterrupt

    # in this process (workers=0): the same runner and store, without a cluster's start-up
    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(sweep, out, workers=0, on_result=stop_halfway)
    stored = {p.stem: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert set(stored) == set(seen)
    again: list[str] = []
    res = sw.run_sweep(sweep, out, workers=0, on_result=lambda rec: again.append(rec["key"]))
    assert (res.ran, res.skipped) == (2, 2)
    assert set(again) == {r.key for r in sweep.runs()} - set(seen)
    # the first half was not run again
    assert all((out / "runs" / f"{k}.json").stat().st_mtime_ns == t for k, t in stored.items())
    res = sw.run_sweep(sweep, out, workers=0)
    assert (res.ran, res.skipped) == (0, 4)


def _slow(path: str, s: float) -> int:
    """Say which process runs it, then take ``s`` seconds."""
    Path(path).write_text(str(os.getpid()))
    time.sleep(s)
    return os.getpid()


def _fails(x: int) -> int:
    if x == 1:
        raise RuntimeError("run 1 goes wrong")
    return x


def test_a_killed_worker_has_its_task_finish_elsewhere(tmp_path):
    tasks = [Task(f"slow{i}", _slow, (str(tmp_path / f"started{i}"), 2.0)) for i in range(2)]
    with Runner(workers=2, retries=2) as r:
        ours = set(r.client.run(os.getpid).values())
        futures = r.submit(tasks)
        deadline = time.monotonic() + 60
        while not (tmp_path / "started0").exists():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(0.1)
        pid = int((tmp_path / "started0").read_text())
        assert pid in ours   # only a worker process of this test's cluster
        os.kill(pid, signal.SIGKILL)
        out = r.gather(futures, tasks)
    assert all(o.ok for o in out)
    assert out[0].value != pid   # it ran to the end on another worker process


def test_a_run_that_raises_is_reported_and_the_others_finish(tmp_path, cluster, monkeypatch):
    tasks = [Task(f"f{i}", _fails, (i,), f"run {i}") for i in range(3)]
    with Runner(scheduler=cluster.scheduler_address) as r:
        out = r.run(tasks)
    assert [o.ok for o in out] == [True, False, True]
    assert [o.value for o in out if o.ok] == [0, 2]
    assert out[1].error == "RuntimeError: run 1 goes wrong"
    assert "_fails" in out[1].traceback

    # through a sweep: recorded with its traceback, in the report, and run again next time
    sweep = _sweep(tmp_path, seeds=1)
    real = sw.run_one

    def one(spec):
        if spec.scenario["algorithm"]["max_step_m"] == 10.0:
            raise ValueError("this point is broken")
        return real(spec)

    monkeypatch.setattr(sw, "run_one", one)
    res = sw.run_sweep(sweep, tmp_path / "out", workers=0)
    assert (res.ran, len(res.failed)) == (2, 1)
    f = json.loads((tmp_path / "out" / "failures.json").read_text())
    assert len(f) == 1 and f[0]["error"] == "ValueError: this point is broken"
    assert "this point is broken" in f[0]["traceback"]
    assert "FAILED" in res.report.text()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [(s["runs"], s["failed"]) for s in summary] == [(0, 1), (1, 0)]
    monkeypatch.setattr(sw, "run_one", real)
    res = sw.run_sweep(sweep, tmp_path / "out", workers=0)
    assert (res.ran, res.skipped, res.failed) == (1, 1, [])


def test_unknown_grid_keys_fail_before_anything_runs_naming_the_key(tmp_path):
    for grid, key in (({"algorithm": {"epss": [1.0, 2.0]}}, "grid.algorithm.epss"),
                      ({"timing": {"pairz": [1, 2]}}, "grid.timing.pairz"),
                      ({"nosuch": {"x": [1, 2]}}, "grid.nosuch.x"),
                      ({"team": {"size": [3, 4]}}, "grid.team.size"),
                      # rates' keys change nothing in a connectivity run
                      ({"rates": {"demand": [1.0, 2.0]}}, "grid.rates.demand")):
        with pytest.raises(ConfigError) as e:
            _sweep(tmp_path, grid=grid)
        assert e.value.key == key, e.value
    with pytest.raises(ConfigError, match="bogus"):
        _sweep(tmp_path, bogus=1)
    with pytest.raises(ConfigError, match=r"grid\.algorithm\.eps"):
        _sweep(tmp_path, grid={"algorithm": {"eps": 5.0}})   # not a list


def test_sweep_keys_hash_the_resolved_run(tmp_path):
    sweep = _sweep(tmp_path, grid={"timing": {"pairs": [1, 2]},
                                   "team": {"spacing_m": [35.0], "n": [2, 3]}})
    runs = sweep.runs()
    assert len(runs) == 4 * 3 and len({r.key for r in runs}) == len(runs)
    # the key follows the resolved scenario, seed and version, not where the file lives
    spec = runs[0].spec
    assert replace(spec, source="elsewhere").key() == spec.key()
    assert replace(spec, version="9.9").key() != spec.key()
    assert spec.scenario["algorithm"]["timing"] == {"pairs": 1}
    sc, setup = sw.build(spec)
    assert setup.timing.pairs == 1 and len(sc.vehicles) == 2
    # team.n with a seed is the fig1_like team of that seed
    like = cn.fig1_like(3, seed=4)
    sc, _ = sw.build(replace(runs[3].spec, seed=4))
    assert [v.position for v in sc.vehicles] == [v.position for v in like.vehicles]
    assert sc.links == like.links


def test_the_cli_refuses_a_bad_sweep_file(tmp_path, capsys):
    from sitl.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('experiment = "connectivity"\nscenario = "fig1_small"\n'
                   '[grid]\nalgorithm.kapa_1 = [1.0, 2.0]\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "grid.algorithm.kapa_1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main(["sweep", str(Path(sw.__file__).parent / "sweeps" / "example.toml"),
                 "--dry-run", "--out", str(tmp_path / "o")]) == 0
    assert "2 grid points x seeds = 4 runs, 0 already" in capsys.readouterr().out


@pytest.mark.slow
def test_the_example_sweep_runs_and_resumes(tmp_path):
    example = Path(sw.__file__).parent / "sweeps" / "example.toml"
    sweep = sw.load_sweep(example)
    t0 = time.perf_counter()
    res = sw.run_sweep(sweep, tmp_path, workers=2)
    first = time.perf_counter() - t0
    assert (res.runs, res.ran, res.failed) == (4, 4, [])
    t0 = time.perf_counter()
    res = sw.run_sweep(sweep, tmp_path, workers=2)
    assert (res.ran, res.skipped) == (0, 4)
    assert first < 120 and time.perf_counter() - t0 < 15


def test_runner_rejects_negative_workers():
    with pytest.raises(ValueError):
        Runner(workers=-1)



@pytest.mark.slow
def test_a_rates_sweep_reports_the_delivered_share(tmp_path):
    raw = {"name": "r", "experiment": "rates", "scenario": "fig3", "seeds": 1, "periods": 3,
           "grid": {"rates": {"demand": [0.5, 1.0]}}}
    sweep = sw.parse_sweep(raw, str(tmp_path / "r.toml"), tmp_path)
    res = sw.run_sweep(sweep, tmp_path / "out", workers=0)
    assert (res.ran, res.failed) == (2, [])
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [s["rates.demand"] for s in summary] == [0.5, 1.0]
    assert all(0.5 < s["delivered_ratio"] <= 1.05 for s in summary)
    rows = (tmp_path / "out" / "table.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 and "delivered_2" in rows[0]
    assert "sweep_delivered.png" in res.report.files
