"""Agent benchmark, as JSON: core cost, scenario wall time, SPSA against the oracle.

- ``core``: the onboard agent's own CPU time (``Agent.deliver`` + ``Agent.run``) per period and
  per message it handles, measured inside the fig1 scenario on the fast simulator;
- ``scenario``: wall time of the fig1 connectivity scenario for ``--periods`` periods, and its
  extrapolation to 500 periods against the goal (under 30 s on one core);
- ``codec_floor``: the frames pymavlink packs and decodes in that run (every wire carries real
  MAVLink 2 frames), each one's cost timed again on a sample of the run's own frames, and the
  time the codec alone needs for 500 periods: a lower bound on the scenario's wall time that no
  scheduling or model speed-up can remove (as a ratio to the goal);
- ``pooled``: for n = 10 and 20 nodes (fig1-like teams), pooled over ``--seeds`` seeds, the
  SPSA/oracle ratio of the windowed service cost at periods 100, 300 and 500 (those within
  ``--periods``), the minimum link gain and mean link length beside the oracle's, and the
  simulated flight time; for one perturbation pair per period (Algorithm 1 as printed) and
  for several (``--pairs``: estimates averaged, more flight per period).

The pooled runs are one sweep (``sitl.sweep``: tasks on Dask, a local cluster of ``--jobs``
workers or ``--scheduler``'s; ``--out DIR`` keeps its runs, so that it resumes).

    python bench/agent.py [--periods 500] [--seeds 20] [--jobs 2] [--pairs 1 2] [--quick]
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
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, machine
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import Agent
from onboard.config import read_toml
from sitl import connectivity as cn
from sitl import sweep as sw
from sitl.scenario import load_scenario
from sitl.sweep_exec import default_workers

FIG1 = Path(__file__).resolve().parents[1] / "sitl" / "scenarios" / "fig1.toml"
GOAL_500_S = 30.0


def bench_core(periods: int) -> tuple[dict[str, float], dict[str, float]]:
    """Agent CPU time inside a fig1 run, by wrapping the two entry points; and the codec's
    floor (frames packed and decoded in the same run, counted by wrapping pymavlink)."""
    spent = {"t": 0.0, "msgs": 0}
    orig_deliver, orig_run = Agent.deliver, Agent.run
    orig_pack, orig_decode = mavlink2.MAVLink_message._pack, mavlink2.MAVLink.decode
    codec = {"packs": 0, "decodes": 0}
    sample: list[bytes] = []

    def _pack(self, *a, **kw):
        codec["packs"] += 1
        out = orig_pack(self, *a, **kw)
        if codec["packs"] % 37 == 0 and len(sample) < 3000:
            sample.append(bytes(out))
        return out

    def _decode(self, msgbuf):
        codec["decodes"] += 1
        return orig_decode(self, msgbuf)

    def deliver(self, port, data, now):
        t0 = time.perf_counter()
        before = sum(p.received for p in self.ports.values())
        orig_deliver(self, port, data, now)
        spent["msgs"] += sum(p.received for p in self.ports.values()) - before
        spent["t"] += time.perf_counter() - t0

    def run(self, now):
        t0 = time.perf_counter()
        out = orig_run(self, now)
        spent["t"] += time.perf_counter() - t0
        return out

    Agent.deliver, Agent.run = deliver, run
    mavlink2.MAVLink_message._pack, mavlink2.MAVLink.decode = _pack, _decode
    try:
        sc = load_scenario(FIG1)
        setup = cn.ConnectivitySetup.from_scenario(sc, periods)
        ev = cn.draw_events(sc, periods, sc.seed)
        t0 = time.perf_counter()
        _, agents, info = cn.run_spsa(sc, ev, setup)
        wall = time.perf_counter() - t0
    finally:
        Agent.deliver, Agent.run = orig_deliver, orig_run
        mavlink2.MAVLink_message._pack, mavlink2.MAVLink.decode = orig_pack, orig_decode
    n = len(agents)
    floor = codec_floor(codec["packs"], codec["decodes"], sample, periods)
    return {"agents": n, "periods": periods, "agent_cpu_s": spent["t"],
            "per_agent_period_ms": 1e3 * spent["t"] / (n * periods),
            "messages": spent["msgs"], "per_message_us": 1e6 * spent["t"] / max(spent["msgs"], 1),
            "share_of_wall": spent["t"] / wall, "wall_s": wall,
            "realtime_factor": info["realtime_factor"]}, floor


def codec_floor(packs: int, decodes: int, sample: list[bytes], periods: int
                ) -> dict[str, float]:
    """Time pymavlink needs to pack and decode ``packs``/``decodes`` frames like ``sample``."""
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msgs = [rx.decode(bytearray(b)) for b in sample]
    bufs = [bytearray(b) for b in sample]
    t_dec = best_of(lambda: [rx.decode(b) for b in bufs], repeat=3) / len(bufs)
    t_pack = best_of(lambda: [m.pack(tx) for m in msgs], repeat=3) / len(msgs)
    run_s = packs * t_pack + decodes * t_dec
    at_500 = run_s * 500 / periods
    return {"frames_packed": packs, "frames_decoded": decodes, "sampled_frames": len(sample),
            "pack_us": 1e6 * t_pack, "decode_us": 1e6 * t_dec, "codec_s": run_s,
            "codec_500_periods_s": at_500, "codec_500_share_of_goal": at_500 / GOAL_500_S}


def pooled_sweep(nodes: list[int], seeds: int, periods: int, pairs: list[int],
                 copies: int | None = None) -> sw.Sweep:
    """The pooled runs as a sweep (``sitl.sweep``): fig1's constants on fig1-like teams
    (``team.n``: the jittered grid of each seed, as ``connectivity.fig1_like``), seeds
    0..seeds-1, every ``pairs`` x ``nodes``."""
    grid: dict[str, list] = {"timing.pairs": list(pairs), "team.n": list(nodes)}
    if copies is not None:
        grid["algorithm.floodmin_copies"] = [copies]
    sweep = sw.Sweep(name="agent-pooled", experiment="connectivity",
                     bases=[sw.Base("fig1", str(FIG1), read_toml(FIG1))], grid=grid,
                     seeds=list(range(seeds)), periods=periods, transient=cn.TRANSIENT,
                     source="bench/agent.py")
    sw.check(sweep)
    return sweep


def pooled_summary(point: sw.GridPoint, recs: list[dict], periods: int, workers: int | None
                   ) -> dict[str, object]:
    """One grid point's figures: the SPSA/oracle ratio of the pooled windowed cost at periods
    100, 300, 500 (those run) and the last, the gains and links beside the oracle's."""
    res = [r["result"] for r in recs]
    n, pairs = point.values["team.n"], point.values["timing.pairs"]
    copies = point.values.get("algorithm.floodmin_copies") or \
        cn.ConnectivitySetup.from_scenario(cn.fig1_like(n)).algorithm.floodmin_copies
    out: dict[str, object] = {"nodes": n, "pairs": pairs, "floodmin_copies": copies,
                              "seeds": len(res), "periods": periods,
                              "flight_min_per_run": res[0]["flight_s"] / 60.0,
                              "run_s_summed": sum(r["wall_s"] for r in res),
                              "jobs": workers or default_workers(),
                              # agent-periods whose Floodmin completed (onboard.agent)
                              "floodmin_complete": float(np.mean([r["floodmin_complete"]
                                                                  for r in res]))}
    ratios = {}
    marks = [(str(k), k - 1) for k in (100, 300, 500) if k <= periods]
    for label, i in [*marks, (f"{periods} (last)", periods - 1)]:
        sp = {m: float(np.mean([r["spsa"][m][i] for r in res])) for m in res[0]["spsa"]}
        orc = {m: float(np.mean([r["oracle"][m][i] for r in res])) for m in res[0]["oracle"]}
        ratios[label] = {"cost_ratio": sp["windowed_cost"] / orc["windowed_cost"],
                         "min_gain_db": sp["min_gain_db"], "oracle_min_gain_db":
                         orc["min_gain_db"], "mean_link_m": sp["mean_link_m"],
                         "oracle_mean_link_m": orc["mean_link_m"]}
    out["at_period"] = ratios
    return out


def bench_pooled(nodes: list[int], seeds: int, periods: int, pairs: list[int],
                 copies: int | None = None, workers: int | None = None,
                 scheduler: str | None = None, out: Path | None = None) -> list[dict]:
    """Every (pairs, nodes) point pooled over ``seeds`` seeds, run as one sweep on Dask
    (``out``: its directory, to resume; default a temporary one)."""
    sweep = pooled_sweep(nodes, seeds, periods, pairs, copies)
    with tempfile.TemporaryDirectory(prefix="bench-agent-") as tmp:
        res = sw.run_sweep(sweep, out or Path(tmp), scheduler=scheduler, workers=workers,
                           progress=sys.stderr.isatty())
        if res.failed:
            raise RuntimeError("pooled runs failed: " + "; ".join(
                f"{f['label']} seed {f['seed']}: {f['error']}" for f in res.failed))
        store = sw.Store(out or Path(tmp))
        runs = sweep.runs()
        return [pooled_summary(p, [store.get(r.key) for r in runs if r.point.index == p.index],
                               periods, workers) for p in sweep.points()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=500)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="30 periods, 2 seeds")
    ap.add_argument("--jobs", type=int, default=None,
                    help="local Dask worker processes for the pooled runs (default: one per "
                         "core)")
    ap.add_argument("--scheduler", default=None,
                    help="run the pooled runs on an existing Dask cluster (tcp://HOST:8786)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the pooled sweep's directory (started again: resumes)")
    ap.add_argument("--nodes", type=int, nargs="+", default=[10, 20])
    ap.add_argument("--pairs", type=int, nargs="+", default=[1, 2],
                    help="perturbation pairs per period to compare (flight time vs ratio)")
    ap.add_argument("--floodmin-copies", type=int, default=None,
                    help="copies of each Floodmin round's message (default: the scenario's)")
    args = ap.parse_args()
    periods, seeds = (30, 2) if args.quick else (args.periods, args.seeds)
    t0 = time.perf_counter()
    core, floor = bench_core(periods)
    out = {
        "benchmark": "agent", "machine": machine(), "core": core, "codec_floor": floor,
        "scenario": {"periods": periods, "wall_s": core["wall_s"],
                     "extrapolated_500_periods_s": core["wall_s"] * 500 / periods,
                     "goal_500_periods_s": GOAL_500_S,
                     "ratio_to_goal": core["wall_s"] * 500 / periods / GOAL_500_S},
        "pooled": bench_pooled(args.nodes, seeds, periods, args.pairs, args.floodmin_copies,
                               args.jobs, args.scheduler, args.out),
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
