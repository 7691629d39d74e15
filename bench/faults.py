"""Faults in flight, as JSON: recovery, refused frames, constraints (``sitl.faults``).

Each fault is injected into the Fig. 3 mission (``sitl/scenarios/fig3.toml``: five robots, each
sending 1 rate unit to the base station, agents in rate mode, the ground station's projection,
the data plane over emulated SiK links) at period ``--at``, for 3 periods where it ends; a run
without a fault, same seed, is the baseline.  Per fault:

- ``recovered_after_periods`` / ``_s``: from the fault's end (a lost vehicle: its loss) to the
  first of 3 periods in a row whose delivered rate of the live sources is within 5% of their
  demand; ``replanned_without_it_after_periods`` (vehicle lost): until the station's
  projection left it out; ``plans_resumed_after_periods``: until a feasible plan was
  acknowledged by every agent again;
- ``delivered_vs_baseline``: delivered rate over the run after the transient, live sources
  only, against the baseline's for the same sources;
- ``held_during``: agents holding their position (no plan or an infeasible one) per period of
  the fault (``gcs_outage_connectivity``: agents with SPSA perturbations that fly Algorithm 1
  on their own from the second period without a plan); ``floodmin_complete_fraction`` (clock
  offsets: a robot's ``SYSTEM_TIME`` off, with the period clock exchanged over the radios
  (``onboard.timesync``, the default) and, ``_own_clocks``, without);
- ``frames_refused``: what the agents and the station counted as refused (foreign sources,
  not for them, bad payloads, stale plans) and the station's counters;
- ``violations``: samples (every second, true positions) outside the workspace or closer than
  the minimum separation; ``min_separation_m``.  Must be 0 everywhere: ``all_safe``.

Each run is a task of ``sitl.sweep_exec`` (the sweeps' machinery, on Dask).

    python bench/faults.py [--periods 30] [--at 10] [--jobs 2] [--seed 1] [--scheduler ADDR]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import machine

FIG3 = Path(__file__).resolve().parent.parent / "sitl" / "scenarios" / "fig3.toml"


def faults(at: int) -> dict[str, object]:
    from sitl.faults import Fault

    return {
        "none": None,
        "vehicle_lost": Fault("vehicle_lost", at, node=6),
        "link_outage": Fault("link_outage", at, 3, link=(1, 2)),
        "gcs_outage": Fault("gcs_outage", at, 3),
        "gcs_outage_connectivity": Fault("gcs_outage", at, 3),
        "solver_failure": Fault("solver_failure", at, 3),
        # each agent on its own time source (no clock exchange): the tolerance
        "clock_offset_0.3s_own_clocks": Fault("clock_offset", node=3, offset_s=0.3),
        "clock_offset_1.0s_own_clocks": Fault("clock_offset", node=3, offset_s=1.0),
        # the period clock over the radios (the default)
        "clock_offset_1.0s": Fault("clock_offset", node=3, offset_s=1.0),
        "clock_offsets_2s_50ppm": [
            Fault("clock_offset", node=3, offset_s=2.0, drift_ppm=50.0),
            Fault("clock_offset", node=5, offset_s=-2.0, drift_ppm=-50.0),
            Fault("clock_offset", node=6, offset_s=1.2, drift_ppm=-50.0)],
    }


def one(name: str, periods: int, at: int, seed: int) -> dict[str, object]:
    import logging

    logging.disable(logging.WARNING)
    from sitl.rates import RatesSetup, run_rates
    from sitl.scenario import load_scenario

    sc = replace(load_scenario(FIG3), seed=seed)
    setup = replace(RatesSetup.from_scenario(sc, periods), transient=min(4, at))
    if name == "gcs_outage_connectivity":
        # agents with SPSA perturbations fly Algorithm 1 on their own while the station is away
        from onboard.agent import PeriodTiming
        from onboard.spsa import StepSchedule

        setup = replace(setup, on_ground_loss="connectivity",
                        timing=PeriodTiming(flood_s=2.0, move_s=6.0, dwell_s=5.0, pairs=1,
                                            plan_s=3.0),
                        algorithm=replace(setup.algorithm, kappa_1=200.0, h_1=20.0,
                                          eps=StepSchedule("constant", 5.0)))
    if name.endswith("_own_clocks"):
        setup = replace(setup, clock_sync=False)
    f = faults(at)[name]
    fs = [] if f is None else f if isinstance(f, list) else [f]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        rep = run_rates(sc, Path(out), periods, setup, faults=fs)
    d = rep.data
    refused = {"agents": sum(sum(v.values()) for v in d["refused"]["agents"].values()),
               "ground_station": {k: v for k, v in d["refused"]["ground_station"].items()
                                  if v and k in ("unknown_port", "wrong_sysid", "bad_payload",
                                                 "tunnel_not_for_us", "xhat_wrong_id",
                                                 "xhat_late", "ack_wrong_id", "ack_unknown",
                                                 "solver_errors", "infeasible",
                                                 "floor_dropped")}}
    c = d["constraints"]
    return {"name": name, "wall_s": round(time.perf_counter() - t0, 2),
            "score": d["faults"][0] if d["faults"] else None,
            "per_source": d["delivered"]["per_source"],
            "frames_refused": refused,
            "violations": c["outside_fence"] + c["too_close"],
            "min_separation_m": round(c["min_separation_m"], 2), "samples": c["samples"],
            "period_s": d["period_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=30)
    ap.add_argument("--at", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2, help="local Dask worker processes")
    ap.add_argument("--scheduler", default=None,
                    help="run on an existing Dask cluster (tcp://HOST:8786)")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    names = list(faults(a.at))
    t0 = time.perf_counter()
    from sitl.sweep_exec import Task, run_tasks, values

    # Each fault's run is one task of the sweep machinery (sitl.sweep_exec): a local Dask
    # cluster of --jobs workers, or --scheduler's; a run that raises fails the benchmark.
    tasks = [Task(n, one, (n, a.periods, a.at, a.seed), n) for n in names]
    results = values(run_tasks(tasks, scheduler=a.scheduler,
                               workers=None if a.scheduler else a.jobs,
                               progress=sys.stderr.isatty(), label="faults"))
    base = results[0]
    out = {}
    for r in results[1:]:
        s = dict(r["score"])
        live = [k for k in base["per_source"]
                if not (s["kind"] == "vehicle_lost" and k == "6")]
        mine = sum(r["per_source"][k] for k in live)
        ref = sum(base["per_source"][k] for k in live)
        s["delivered_vs_baseline"] = round(mine / ref, 4) if ref else None
        s.update(frames_refused=r["frames_refused"], violations=r["violations"],
                 min_separation_m=r["min_separation_m"], samples=r["samples"],
                 wall_s=r["wall_s"])
        out[r["name"]] = s
    print(json.dumps({
        "benchmark": "faults", "scenario": "fig3", "periods": a.periods, "fault_at": a.at,
        "seed": a.seed, "baseline": {"per_source": base["per_source"],
                                     "violations": base["violations"],
                                     "wall_s": base["wall_s"]},
        "faults": out,
        "all_safe": base["violations"] == 0 and all(v["violations"] == 0
                                                    for v in out.values()),
        "wall_s": round(time.perf_counter() - t0, 1), "machine": machine()}, indent=1))


if __name__ == "__main__":
    main()
