"""Planner benchmark: DPP compile vs re-solve, projection times by team size, vectorised build.

    python bench/planner.py [--quick]

Prints JSON.  Teams: a fixed base station at (0, 0) and n - 1 robots each sending a_i = 1 to
it on one band (the paper's Fig. 3 set-up), targets pushed outwards as coverage would; K grows
with n so the demands stay feasible under (22) as printed.  "cold" is a Planner's first
projection (cvxpy compiles), "warm" a later one with new targets (parameters only).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import machine
from groundstation.planner import (
    Band,
    Channel,
    Flow,
    Node,
    Planner,
    PlanRequest,
    Settings,
    Subproblem,
    candidate_pairs,
)


def team(n: int, interference: str = "paper", candidates: str = "all", seed: int = 0,
         min_gain_db: float = -56.0) -> PlanRequest:
    rng = np.random.default_rng(seed)
    radius = 30.0 * np.sqrt(n)
    nodes = [Node(0, (0.0, 0.0), (0.0, 0.0), True, 1e-4)]
    for i in range(1, n):
        r, th = radius * np.sqrt(rng.uniform(0.05, 1.0)), rng.uniform(0, 2 * np.pi)
        p = np.array([r * np.cos(th), r * np.sin(th)])
        t = p * 1.5 + rng.normal(0, 10, 2)
        nodes.append(Node(i, (float(p[0]), float(p[1])), (float(t[0]), float(t[1])), False,
                          1e-4))
    ch = Channel((Band(-40.0, 0.2, 1e-10),), K=2.0 * n, interference=interference)
    st = Settings(trust_region_m=20.0, candidates=candidates, min_gain_db=min_gain_db)
    return PlanRequest(tuple(nodes), (Flow(0, dict.fromkeys(range(1, n), 1.0)),), ch, st)


def projection_row(n: int, interference: str, candidates: str,
                   max_links: int) -> dict[str, object]:
    req = team(n, interference, candidates)
    n_links = len(candidate_pairs(req.nodes, req.flows, req.channel, req.settings))
    if n_links > max_links:
        # one exponential cone per (link, interferer): L^2 of them per subproblem
        return {"n": n, "interference": interference, "candidates": candidates,
                "links": n_links, "skipped": f"{n_links} links > --max-links {max_links} "
                                             f"({n_links ** 2} exponential cones per subproblem)"}
    planner = Planner(req)
    t0 = time.perf_counter()
    cold = planner.project()
    cold_s = time.perf_counter() - t0
    (sub,) = planner.cache.values()
    moved = {nd.id: (nd.target[0] + 3.0, nd.target[1] - 2.0) for nd in req.nodes if not nd.fixed}
    t0 = time.perf_counter()
    warm = planner.project(targets=moved)
    warm_s = time.perf_counter() - t0
    return {"n": n, "interference": interference, "candidates": candidates,
            "links": sub.E, "scalar_variables": int(sub.problem.size_metrics.num_scalar_variables),
            "build_s": round(sub.build_s, 4), "compile_s": round(cold.compile_s, 4),
            "cold_s": round(cold_s, 4), "warm_s": round(warm_s, 4),
            "warm_solver_share": round(warm.solver_s / warm_s, 3),
            "iterations_cold": cold.iterations, "iterations_warm": warm.iterations,
            "subproblems_warm": warm.subproblems,
            "warm_per_subproblem_s": round(warm_s / max(warm.subproblems, 1), 4),
            "start": cold.start, "feasible_cold": cold.feasible, "feasible_warm": warm.feasible,
            "objective_warm_m2": round(warm.objective, 2)}


def compile_vs_resolve(n: int, candidates: str = "gain") -> dict[str, object]:
    """One subproblem: the first solve (canonicalise + solve) against later solves.

    Without DPP every solve would pay ``compile_s``; with it a re-solve pays only the parameter
    mapping (``resolve_cvxpy_s``) on top of Clarabel.
    """
    req = team(n, "paper", candidates)
    planner = Planner(req)
    planner.project()                       # sets every parameter to meaningful values
    (sub,) = planner.cache.values()
    fresh = Subproblem(req.nodes, sub.pairs, req.flows, req.channel)
    for p_old, p_new in zip(sub.problem.parameters(), fresh.problem.parameters(), strict=True):
        p_new.value = p_old.value
    t0 = time.perf_counter()
    fresh.solve()
    first = time.perf_counter() - t0
    best, solver, mapping = float("inf"), 0.0, 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        fresh.solve()
        w = time.perf_counter() - t0
        if w < best:
            best, solver = w, float(fresh.problem.solver_stats.solve_time)
            mapping = float(fresh.problem.compilation_time)
    return {"n": n, "candidates": candidates, "links": fresh.E, "dpp": fresh.is_dpp(),
            "first_solve_s": round(first, 4), "compile_s": round(fresh.compile_s, 4),
            "resolve_s": round(best, 4), "resolve_solver_s": round(solver, 4),
            "resolve_cvxpy_s": round(mapping, 4),
            "ratio_compile_to_resolve_cvxpy": round(fresh.compile_s / max(mapping, 1e-9), 1),
            "ratio_first_to_resolve": round(first / best, 2)}


def build_speedup(n: int) -> dict[str, object]:
    """Vectorised (30) rows against one log_sum_exp per link: build + canonicalisation."""
    req = team(n, "paper", "all")
    pairs = candidate_pairs(req.nodes, req.flows, req.channel, req.settings)
    out: dict[str, object] = {"n": n, "links": len(pairs)}
    for vec in (True, False):
        t0 = time.perf_counter()
        sub = Subproblem(req.nodes, pairs, req.flows, req.channel, vectorised=vec)
        t1 = time.perf_counter()
        sub.problem.get_problem_data("CLARABEL")
        t2 = time.perf_counter()
        key = "vectorised" if vec else "per_link"
        out[key] = {"build_s": round(t1 - t0, 4), "canonicalise_s": round(t2 - t1, 4),
                    "total_s": round(t2 - t0, 4)}
    out["speedup"] = round(out["per_link"]["total_s"] / out["vectorised"]["total_s"], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="n = 5 and 10 only")
    ap.add_argument("--max-links", type=int, default=200,
                    help="skip candidate sets larger than this (default 200)")
    args = ap.parse_args()
    sizes = (5, 10) if args.quick else (5, 10, 20)
    rows = []
    for n in sizes:
        for cand in ("gain", "all"):
            for model in ("paper", "physical"):
                rows.append(projection_row(n, model, cand, args.max_links))
                print(json.dumps(rows[-1]), file=sys.stderr)
    result = {"machine": machine(), "solver": "CLARABEL",
              "compile_vs_resolve": [compile_vs_resolve(n, c) for n, c in
                                     ((10, "all"), (20, "gain"))],
              "build_speedup": build_speedup(10),
              "projections": rows}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
