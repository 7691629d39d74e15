"""Planner benchmark: projection (25) by SCA against a general NLP solver, cold and warm.

    python bench/planner.py [--quick] [--sizes 16 20] [--nlp-maxiter 3000] [--no-nlp] ...

Prints JSON (progress lines on stderr).  Teams (the paper's Fig. 3 set-up): a fixed base station
at (0, 0) and n mobile robots, each sending a_i = 1 to it on one band.  Every robot's flow has the
same destination, so they are one flow phi with n sources (the same constraints (8)-(12) up to
flow decomposition, with a rate variable per link instead of one per robot and link).  Targets
are pushed outwards as coverage would; K grows with the team so the demands stay feasible under
(22) as printed.  The trust region (default 60 m) is wide enough that the rate constraints bind
for the larger teams: ``objective_bound_m2`` is what the trust region alone would allow (every
robot moving straight towards its target), and a projection above it is held back by (8)-(12).

* ``cold``: a Planner's first projection (cvxpy compiles the DPP problem, the SCA runs from the
  routed start and from the split start and keeps the better; planner.py's docstring).
* ``warm``: later periods: robots 1% of the way to the last plan, targets moved by a few metres;
  parameters only, SCA from the last solution.  ``warm_s`` is the median over the
  ``--warm-periods`` projections that needed no new compiled structure, ``warm_max_s`` the
  slowest; ``warm_recompiled`` counts those whose candidate links no cached structure covered
  (a new structure compiles and starts cold; they are left out).
* NLP baseline (``groundstation.nlp_baseline``): SLSQP on the nonconvex (25) from the same
  start(s) as the SCA (from each start the SCA ran, best feasible result kept), for the cold
  projection and the first warm one, at most ``--nlp-maxiter`` SLSQP iterations (where a run
  did not converge, its time and so ``time_ratio`` are lower bounds).  The goals count a time
  ratio only where SLSQP found a feasible plan; the others are listed
  (``nlp_found_no_feasible_plan``).  ``time_ratio`` = NLP
  seconds / SCA seconds, ``objective_ratio`` = SCA objective / NLP objective (<= 1: the SCA is
  no worse; objectives below ``OBJ_RESOLUTION_M2`` count as that).
* Shares of a projection's wall time: ``solver_share`` inside Clarabel (``solver_stats.
  solve_time``), ``cold_compile_share`` cvxpy's compilation (cold only); the rest is cvxpy's
  parameter mapping and the planner's own work (starts, power tightening, the exact re-check).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import machine
from groundstation.nlp_baseline import solve_nlp
from groundstation.planner import (
    Channel,
    Node,
    Plan,
    Planner,
    StartPoint,
    Subproblem,
    candidate_pairs,
)
from groundstation.teams import random_team

SIZES = (4, 8, 10, 12, 16, 20)
QUICK_SIZES = (4, 8, 10)
#: the issue's goals on this machine (2 cores), seconds per projection
GOALS = {"warm_n10_s": 0.25, "warm_n20_s": 0.5, "cold_n20_s": 2.0, "nlp_time_ratio_min": 10.0}




def trust_bound(nodes: tuple[Node, ...], trust_region_m: float) -> float:
    """sum ||x - x_hat||^2 with every mobile node moved straight towards its target by <= R."""
    return float(sum(max(0.0, math.dist(nd.position, nd.target) - trust_region_m) ** 2
                     for nd in nodes if not nd.fixed))


def nlp_against(starts: list[StartPoint], channel: Channel, trust_region_m: float,
                maxiter: int) -> dict[str, object]:
    """SLSQP from every start; the best feasible objective and the total time."""
    best, total, runs = None, 0.0, []
    for stp in starts:
        res = solve_nlp(stp, channel, trust_region_m, maxiter=maxiter)
        total += res.solve_s
        runs.append({"start": stp.name, "s": round(res.solve_s, 3), "iterations": res.iterations,
                     "converged": res.success, "feasible": res.plan.feasible,
                     "objective_m2": round(res.plan.objective, 3)})
        if res.plan.feasible and (best is None or res.plan.objective < best):
            best = res.plan.objective
    return {"s": round(total, 3), "objective_m2": None if best is None else round(best, 3),
            "feasible": best is not None, "runs": runs}


#: objectives below this count as this (m^2): 0.1 m of position error over the whole team
OBJ_RESOLUTION_M2 = 0.01


def ratios(sca_s: float, sca: Plan, nlp: dict[str, object]) -> dict[str, object]:
    out: dict[str, object] = {"time_ratio": round(float(nlp["s"]) / max(sca_s, 1e-9), 1)}
    obj = nlp["objective_m2"]
    if obj is None:
        out["objective_ratio"] = None              # the NLP found no feasible plan
    else:
        out["objective_ratio"] = round(max(sca.objective, OBJ_RESOLUTION_M2)
                                       / max(float(obj), OBJ_RESOLUTION_M2), 6)
    return out


def projection_row(n_mobile: int, interference: str, candidates: str, trust: float,
                   max_links: int, warm_periods: int, nlp: bool,
                   nlp_maxiter: int) -> dict[str, object]:
    req = random_team(n_mobile, interference, candidates, trust_region_m=trust)
    row: dict[str, object] = {"n": n_mobile, "nodes": n_mobile + 1, "interference": interference,
                              "candidates": candidates, "trust_region_m": trust}
    n_links = len(candidate_pairs(req.nodes, req.flows, req.channel, req.settings))
    if n_links > max_links:
        row.update(links=n_links, skipped=f"{n_links} links > --max-links {max_links}")
        return row
    planner = Planner(req)
    t0 = time.perf_counter()
    cold = planner.project()
    cold_s = time.perf_counter() - t0
    cold_starts = list(planner.last_starts)
    (sub,) = planner.cache.values()
    row.update(links=sub.E, scalar_variables=int(sub.problem.size_metrics.num_scalar_variables),
               build_s=round(sub.build_s, 4), compile_s=round(cold.compile_s, 4),
               cold_s=round(cold_s, 4), cold_solver_share=round(cold.solver_s / cold_s, 3),
               cold_compile_share=round(cold.compile_s / cold_s, 3),
               iterations_cold=cold.iterations, subproblems_cold=cold.subproblems,
               start=cold.start, starts_cold=[s.name for s in cold_starts],
               feasible_cold=cold.feasible, objective_cold_m2=round(cold.objective, 3),
               objective_bound_m2=round(trust_bound(req.nodes, trust), 3))
    rng = np.random.default_rng(1)
    current = {nd.id: np.array(nd.position) for nd in req.nodes}
    targets = {nd.id: np.array(nd.target) for nd in req.nodes}
    last, warm, first_warm = cold, [], None
    for _ in range(warm_periods):
        planned = {nd.id: np.array(nd.position) for nd in last.nodes}
        current = {i: x + 0.01 * (planned[i] - x) for i, x in current.items()}
        targets = {i: x + rng.normal(0.0, 3.0, 2) for i, x in targets.items()}
        cache_before = len(planner.cache)
        t0 = time.perf_counter()
        plan = planner.project(positions=current, targets=targets)
        wall = time.perf_counter() - t0
        recompiled = len(planner.cache) > cache_before
        warm.append((wall, plan, recompiled))
        if first_warm is None and not recompiled:
            first_warm = (wall, plan, list(planner.last_starts))
        last = plan if plan.feasible else last
    hot = [(w, p) for w, p, new in warm if not new]
    if hot:
        ws = [w for w, _ in hot]
        wp = [p for _, p in hot]
        row.update(warm_s=round(statistics.median(ws), 4), warm_max_s=round(max(ws), 4),
                   warm_solver_share=round(sum(p.solver_s for p in wp) / sum(ws), 3),
                   iterations_warm=round(statistics.median(p.iterations for p in wp), 1),
                   subproblems_warm=round(statistics.median(p.subproblems for p in wp), 1),
                   warm_per_subproblem_s=round(sum(ws) / max(sum(p.subproblems for p in wp), 1),
                                               4),
                   starts_warm=sorted({p.start for p in wp}),
                   feasible_warm=all(p.feasible for p in wp),
                   objective_warm_m2=round(wp[0].objective, 3))
    row["warm_recompiled"] = sum(new for _, _, new in warm)
    if nlp:
        row["nlp_cold"] = nlp_against(cold_starts, req.channel, trust, nlp_maxiter)
        row["nlp_cold"].update(ratios(cold_s, cold, row["nlp_cold"]))
        if first_warm is not None:
            w_s, w_plan, w_starts = first_warm
            row["nlp_warm"] = nlp_against(w_starts, req.channel, trust, nlp_maxiter)
            row["nlp_warm"].update(ratios(w_s, w_plan, row["nlp_warm"]))
    return row


def compile_vs_resolve(n_mobile: int, candidates: str = "gain") -> dict[str, object]:
    """One subproblem: the first solve (canonicalise + solve) against later solves.

    Without DPP every solve would pay ``compile_s``; with it a re-solve pays only the parameter
    mapping (``resolve_cvxpy_s``) on top of Clarabel.
    """
    req = random_team(n_mobile, "paper", candidates)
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
    return {"n": n_mobile, "candidates": candidates, "links": fresh.E, "dpp": fresh.is_dpp(),
            "first_solve_s": round(first, 4), "compile_s": round(fresh.compile_s, 4),
            "resolve_s": round(best, 4), "resolve_solver_s": round(solver, 4),
            "resolve_cvxpy_s": round(mapping, 4),
            "ratio_compile_to_resolve_cvxpy": round(fresh.compile_s / max(mapping, 1e-9), 1),
            "ratio_first_to_resolve": round(first / best, 2)}


def build_speedup(n_mobile: int) -> dict[str, object]:
    """Vectorised capacity rows against one expression per row: build + canonicalisation."""
    req = random_team(n_mobile, "paper", "all")
    pairs = candidate_pairs(req.nodes, req.flows, req.channel, req.settings)
    out: dict[str, object] = {"n": n_mobile, "links": len(pairs)}
    for vec in (True, False):
        t0 = time.perf_counter()
        sub = Subproblem(req.nodes, pairs, req.flows, req.channel, vectorised=vec,
                         formulation="pairwise")
        t1 = time.perf_counter()
        sub.problem.get_problem_data("CLARABEL")
        t2 = time.perf_counter()
        key = "vectorised" if vec else "per_link"
        out[key] = {"build_s": round(t1 - t0, 4), "canonicalise_s": round(t2 - t1, 4),
                    "total_s": round(t2 - t0, 4)}
    out["speedup"] = round(out["per_link"]["total_s"] / out["vectorised"]["total_s"], 2)
    return out


def formulation_speedup(n_mobile: int) -> dict[str, object]:
    """One cold projection with the printed pairwise (30) against the aggregate rows."""
    out: dict[str, object] = {"n": n_mobile}
    for model in ("paper", "physical"):
        res = {}
        for form in ("pairwise", "aggregate"):
            req = random_team(n_mobile, model)
            req = replace(req, settings=replace(req.settings, formulation=form))
            t0 = time.perf_counter()
            plan = Planner(req).project()
            wall = time.perf_counter() - t0
            res[form] = {"s": round(wall, 3), "solver_s": round(plan.solver_s, 3),
                         "subproblems": plan.subproblems, "feasible": plan.feasible,
                         "objective_m2": round(plan.objective, 3)}
        res["speedup"] = round(res["pairwise"]["s"] / res["aggregate"]["s"], 1)
        out[model] = res
    return out


def goals(rows: list[dict[str, object]]) -> dict[str, object]:
    """The issue's goals against the rows of the default candidate rule."""
    def get(n: int, key: str) -> list[float]:
        return [r[key] for r in rows if r.get("n") == n and key in r]

    out: dict[str, object] = {}
    for key, n, field in (("warm_n10_s", 10, "warm_s"), ("warm_n20_s", 20, "warm_s"),
                          ("cold_n20_s", 20, "cold_s")):
        vals = get(n, field)
        if vals:
            out[key] = {"worst": max(vals), "goal": GOALS[key], "met": max(vals) < GOALS[key]}
    by_n: dict[int, float] = {}
    failed = []
    for r in rows:
        for k in ("nlp_cold", "nlp_warm"):
            if k not in r:
                continue
            if r[k]["feasible"]:
                by_n[r["n"]] = min(by_n.get(r["n"], math.inf), r[k]["time_ratio"])
            else:
                # no feasible plan from SLSQP: there is no time to compare (listed instead)
                failed.append(f"n={r['n']} {r['interference']} {k[4:]}")
    orat = [r[k]["objective_ratio"] for r in rows for k in ("nlp_cold", "nlp_warm")
            if k in r and r[k]["objective_ratio"] is not None]
    if by_n:
        goal = GOALS["nlp_time_ratio_min"]
        out["nlp_time_ratio"] = {"goal": goal, "min_by_n": by_n,
                                 "met_for_n": [n for n, v in by_n.items() if v >= goal],
                                 "nlp_found_no_feasible_plan": failed}
    if orat:
        out["nlp_objective_ratio"] = {"max": max(orat), "goal": 1.0,
                                      "met": max(orat) <= 1.0 + 1e-6}
    feas = [r[k] for r in rows for k in ("feasible_cold", "feasible_warm") if k in r]
    out["all_plans_feasible"] = all(feas)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help=f"n = {QUICK_SIZES} mobile nodes only")
    ap.add_argument("--max-links", type=int, default=200,
                    help="skip candidate sets larger than this (default 200)")
    ap.add_argument("--trust-region", type=float, default=60.0, help="metres (default 60)")
    ap.add_argument("--candidates", default="gain", choices=("gain", "all", "both"),
                    help="candidate rule of the projection rows (default gain)")
    ap.add_argument("--warm-periods", type=int, default=5)
    ap.add_argument("--no-nlp", action="store_true", help="skip the SLSQP baseline")
    # enough for SLSQP to converge on every team here (n = 20: up to ~650 iterations), so
    # that time ratios are not lower bounds
    ap.add_argument("--nlp-maxiter", type=int, default=3000)
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help=f"team sizes (default {SIZES}; --quick: {QUICK_SIZES})")
    args = ap.parse_args()
    sizes = tuple(args.sizes) if args.sizes else QUICK_SIZES if args.quick else SIZES
    cands = ("gain", "all") if args.candidates == "both" else (args.candidates,)
    rows = []
    for cand in cands:
        for n in sizes:
            for model in ("paper", "physical"):
                rows.append(projection_row(n, model, cand, args.trust_region, args.max_links,
                                           args.warm_periods, not args.no_nlp,
                                           args.nlp_maxiter))
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    result = {"machine": machine(), "solver": "CLARABEL",
              "goals": goals([r for r in rows if r["candidates"] == cands[0]]),
              "compile_vs_resolve": [compile_vs_resolve(n, c) for n, c in
                                     ((8, "all"), (20, "gain"))],
              "build_speedup": build_speedup(8),
              "formulation_speedup": formulation_speedup(8),
              "projections": rows}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
