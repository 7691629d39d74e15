"""The ground-station planner: the projection (25) by sequential convex approximation."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from groundstation.nlp_baseline import solve_nlp
from groundstation.plan_io import (
    CHANNEL_KEYS,
    LINK_KEYS,
    NODE_KEYS,
    PLAN_KEYS,
    RATE_KEYS,
    ConfigError,
    load_config,
    plan_to_dict,
    read_plan,
)
from groundstation.planner import (
    FORMULATIONS,
    Band,
    Channel,
    Flow,
    Node,
    Planner,
    PlanRequest,
    Settings,
    Subproblem,
    candidate_pairs,
    check_plan,
)
from groundstation.teams import random_team
from sitl.cli import main

SIGMA = 1e-10


def independent_check(d: dict, model: str | None = None, tol: float = 1e-7,
                      scale: float | None = None) -> list[str]:
    """(8)-(12) recomputed from a plan file's positions and powers alone, (19) in dB; the
    interference terms times ``scale`` (default: the file's ``interference_scale``, or 1)."""
    model = model or (d["channel"] if isinstance(d["channel"], dict)
                      else d["channel"][0])["interference"]
    chans = d["channel"] if isinstance(d["channel"], list) else [d["channel"]]
    if scale is None:
        scale = chans[0].get("interference_scale", 1.0)
    pos = {n["id"]: np.array(n["position"]) for n in d["nodes"]}
    bad = []

    def h(b: int, i: int, j: int) -> float:
        ch = chans[b]
        dist = float(np.linalg.norm(pos[i] - pos[j]))
        return 10 ** ((ch["c1_db"] - ch["c2_db_per_m"] * dist) / 10)

    links = d["links"]
    for e in links:
        b = e.get("band", 0)
        interf = 0.0
        for g in links:
            if g is e or g.get("band", 0) != b:
                continue
            if model == "paper":
                interf += h(b, g["from"], g["to"]) * g["power_w"]
            elif model == "physical" and g["from"] != e["to"]:
                interf += h(b, g["from"], e["to"]) * g["power_w"]
        sinr = h(b, e["from"], e["to"]) * e["power_w"] / (chans[b]["noise_w"] + scale * interf)
        C = chans[b]["K"] * math.log1p(sinr)
        if e["capacity"] > C * (1 + tol) + 1e-12:
            bad.append(f"capacity {e} > {C}")
    for n in d["nodes"]:
        if sum(e["power_w"] for e in links if e["from"] == n["id"]) > n["p_max"] * (1 + tol):
            bad.append(f"budget {n['id']}")
    cap: dict = {}
    for e in links:
        cap[e["from"], e["to"]] = cap.get((e["from"], e["to"]), 0.0) + e["capacity"]
    used: dict = {}
    for f in d["flows"]:
        for lr in f["link_rates"]:
            assert lr["rate"] >= 0
            used[lr["from"], lr["to"]] = used.get((lr["from"], lr["to"]), 0.0) + lr["rate"]
    for key, r in used.items():
        if r > cap.get(key, 0.0) * (1 + tol) + 1e-12:
            bad.append(f"rates {key} {r} > {cap.get(key)}")
    return bad


def balance(d: dict, phi: int = 0) -> dict[int, float]:
    """out - in of flow phi at every node."""
    out = {n["id"]: 0.0 for n in d["nodes"]}
    for lr in d["flows"][phi]["link_rates"]:
        out[lr["from"]] += lr["rate"]
        out[lr["to"]] -= lr["rate"]
    return out


def fig3_request(interference: str = "paper", p_max: float = 2e-5, n_robots: int = 4,
                 trust: float = 200.0) -> PlanRequest:
    cur = [(0, 0), (40, 10), (30, -35), (-20, 45), (70, 40), (-45, -20)][:n_robots + 1]
    far = [(0, 0), (120, 30), (90, -100), (-60, 130), (200, 120), (-150, -60)]
    nodes = tuple(Node(i, (float(cur[i][0]), float(cur[i][1])),
                       (float(far[i][0]), float(far[i][1])), i == 0, p_max)
                  for i in range(n_robots + 1))
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=5.0, interference=interference)
    return PlanRequest(nodes, (Flow(0, dict.fromkeys(range(1, n_robots + 1), 1.0)),), ch,
                       Settings(trust_region_m=trust))


# --- Section V's 2-node example -------------------------------------------------------------

def test_two_node_sequential_needs_less_power_than_high_sinr():
    a, K, d = 0.1, 1.0, 50.0
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=K, interference="paper")
    nodes = (Node(1, (0.0, 0.0), (0.0, 0.0), True, 0.1), Node(2, (d, 0.0), (d, 0.0), False, 0.1))
    plan = Planner(PlanRequest(nodes, (Flow(1, {2: a}),), ch)).project()
    assert plan.feasible and plan.start == "high_sinr"
    assert plan.initial is not None and plan.initial.feasible
    dist = np.linalg.norm(np.subtract(plan.nodes[1].position, plan.nodes[0].position))
    assert dist == pytest.approx(d, abs=0.01)
    h = 10 ** ((-40.0 - 0.2 * dist) / 10)
    (link,) = plan.links
    assert (link.src, link.dst) == (2, 1) and link.capacity == pytest.approx(a, rel=1e-9)
    # least power for K ln(1 + SINR) >= a, against K ln SINR >= a for the high-SINR problem
    assert link.power_w == pytest.approx(SIGMA * math.expm1(a / K) / h, rel=1e-6)
    hs = plan.initial.total_power()
    assert hs == pytest.approx(SIGMA * math.exp(a / K) / h, rel=1e-4)
    assert plan.total_power() < hs / 10
    assert plan.flows[0].rates[(2, 1)] == pytest.approx(a, abs=1e-9)


# --- Fig. 3-like: robots sending a_i = 1 to a base station on one band ----------------------

def test_fig3_like_projection_is_feasible_and_pulls_targets_in():
    req = fig3_request("paper")
    plan = Planner(req).project()
    assert plan.feasible, plan.violations
    assert plan.unmet == {} and plan.violations == ()
    d = plan_to_dict(plan)
    assert independent_check(d, "paper") == []
    bal = balance(d)
    for i in range(1, 5):
        assert bal[i] == pytest.approx(1.0, abs=1e-6)
    assert bal[0] == pytest.approx(-4.0, abs=1e-6)
    # rates <= capacities <= exact capacities (paper's (22)), budgets
    assert check_plan(plan, {nd.id: nd.position for nd in req.nodes}, 200.0) == []
    for nd_plan, nd_req in zip(plan.nodes[1:], req.nodes[1:], strict=True):
        r_plan = np.hypot(*nd_plan.position)
        assert r_plan < np.hypot(*nd_req.target) - 30.0     # far targets projected inward
    # with four equal links into the base, (22) as printed needs S/(sigma + 3S) >= e^(1/K) - 1
    g = math.expm1(1 / 5.0)
    s_min = g * SIGMA / (1 - 3 * g)
    d_max = (-40.0 - 10 * math.log10(s_min / 2e-5)) / 0.2
    radii = [np.hypot(*nd.position) for nd in plan.nodes[1:]]
    # every target is beyond d_max: each robot stops on that circle, the closest to its target
    assert radii == pytest.approx([d_max] * 4, abs=0.05)
    # robot 4 starts at 80.6 m, beyond d_max: the projection pulls it towards the base
    assert d_max < np.hypot(70, 40) - 5


def test_infeasible_demand_is_reported_and_last_feasible_kept():
    req = fig3_request("paper", n_robots=2)
    planner = Planner(req)
    ok = planner.project()
    assert ok.feasible and planner.last_feasible is ok
    greedy = (Flow(0, {1: 1.0, 2: 40.0}),)
    bad = planner.project(flows=greedy)
    assert not bad.feasible
    assert planner.last_feasible is ok                     # the caller keeps applying this
    assert set(bad.unmet) == {(0, 2)} and 0 < bad.unmet[0, 2] < 40.0
    d = plan_to_dict(bad)
    assert d["feasible"] is False
    # what is sent is consistent: node 2 delivers its demand minus the unmet slack
    assert balance(d)[2] == pytest.approx(40.0 - bad.unmet[0, 2], abs=1e-6)
    assert balance(d)[1] == pytest.approx(1.0, abs=1e-6)
    assert independent_check(d) == []
    # one structure, re-solved with new demand values
    assert len(planner.cache) == 1


def test_dpp_problem_built_once_and_resolved():
    req = fig3_request("paper", n_robots=5, trust=40.0)
    planner = Planner(req)
    first = planner.project()
    (sub,) = planner.cache.values()
    assert sub.is_dpp() and sub.problem.is_dcp(dpp=True)
    problem = sub.problem
    compile_first = first.compile_s
    assert compile_first > 0
    moved = {nd.id: (nd.target[0] + 5.0, nd.target[1] - 3.0) for nd in req.nodes
             if not nd.fixed}
    second = planner.project(targets=moved)
    assert len(planner.cache) == 1 and next(iter(planner.cache.values())).problem is problem
    assert second.compile_s == 0.0 and first.feasible and second.feasible
    # a re-solve only maps parameter values into the cached problem data (cvxpy's own
    # "compilation" time of the last solve), far cheaper than the first canonicalisation
    assert problem.compilation_time * 3 <= compile_first


# --- physical interference ------------------------------------------------------------------

def test_physical_plan_is_feasible_under_physical_interference():
    # two parallel pairs close to each other: the printed (22) under-counts what receiver 2
    # hears from transmitter 3 (h_32 p_34 vs h_34 p_34)
    nodes = (Node(1, (0.0, 0.0), (0.0, 0.0), False, 1e-4),
             Node(2, (30.0, 0.0), (60.0, 0.0), False, 1e-4),
             Node(3, (40.0, 10.0), (50.0, 10.0), False, 1e-4),
             Node(4, (70.0, 10.0), (110.0, 10.0), False, 1e-4))
    flows = (Flow(2, {1: 1.0}), Flow(4, {3: 1.0}))
    plans = {}
    for model in ("paper", "physical"):
        ch = Channel((Band(-40.0, 0.2, SIGMA),), K=2.0, interference=model)
        s = Settings(trust_region_m=40.0, candidates="gain", min_gain_db=-60.0)
        plans[model] = Planner(PlanRequest(nodes, flows, ch, s)).project()
    phys = plan_to_dict(plans["physical"])
    assert plans["physical"].feasible, plans["physical"].violations
    assert independent_check(phys, "physical") == []
    for phi, (src, dst) in enumerate(((1, 2), (3, 4))):
        b = balance(phys, phi)
        assert b[src] == pytest.approx(1.0, abs=1e-6) and b[dst] == pytest.approx(-1.0, abs=1e-6)
    # the paper-model plan, re-checked under physical interference, is not feasible
    assert plans["paper"].feasible
    assert independent_check(plan_to_dict(plans["paper"]), "physical") != []


# --- the benchmark's teams (bench/planner.py) -----------------------------------------------

def trust_bound(req: PlanRequest) -> float:
    """sum ||x - x_hat||^2 with every robot moved straight towards its target by <= R."""
    R = req.settings.trust_region_m
    return sum(max(0.0, math.dist(nd.position, nd.target) - R) ** 2
               for nd in req.nodes if not nd.fixed)


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_twenty_node_team_is_feasible(model):
    # the reported case: 20 nodes (19 robots), candidates l >= -56 dB (80 m) at the current
    # positions: 84 pairs, none of them at robot 5, 80.6 m from its nearest neighbour
    req = random_team(19, model, trust_region_m=20.0)
    pos = np.array([nd.position for nd in req.nodes])
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=2)
    threshold = [(i, j) for i in range(1, 20) for j in range(20)
                 if i != j and -40.0 - 0.2 * d[i, j] >= -56.0]
    assert len(threshold) == 84 and not any(5 in p for p in threshold)
    pairs = candidate_pairs(req.nodes, req.flows, req.channel, req.settings)
    assert set(threshold) < set(pairs) and len(pairs) == 101
    assert (5, 0) in pairs and any(i == 5 for i, j in pairs if j != 0)
    plan = Planner(req).project()
    assert plan.feasible, plan.violations
    assert plan.unmet == {} and plan.violations == ()
    dct = plan_to_dict(plan)
    assert independent_check(dct, model) == []
    assert check_plan(plan, {nd.id: nd.position for nd in req.nodes}, 20.0) == []
    bal = balance(dct)
    assert all(bal[i] == pytest.approx(1.0, abs=1e-6) for i in range(1, 20))
    assert bal[0] == pytest.approx(-19.0, abs=1e-6)
    # a 20 m trust region holds every robot back before the rates do: each moves 20 m
    # straight towards its target
    assert plan.objective == pytest.approx(trust_bound(req), rel=1e-6)
    assert trust_bound(req) == pytest.approx(18464.26, abs=0.01)


def test_gain_candidates_keep_a_route_for_every_demand():
    # robot 2 is 85 m from robot 1 and 115 m from the base: no pair of it clears -56 dB (80 m)
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 1e-4),
             Node(1, (30.0, 0.0), (30.0, 0.0), False, 1e-4),
             Node(2, (115.0, 0.0), (115.0, 0.0), False, 1e-4))
    flows = (Flow(0, {1: 1.0, 2: 1.0}),)
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=5.0, interference="physical")
    st = Settings(candidates="gain", min_gain_db=-56.0)
    pairs = candidate_pairs(nodes, flows, ch, st)
    # threshold: 1 -> 0 (the base never sends); spanning tree: 1 <-> 2; direct: 2 -> 0
    assert sorted(pairs) == [(1, 0), (1, 2), (2, 0), (2, 1)]
    plan = Planner(PlanRequest(nodes, flows, ch, st)).project()
    assert plan.feasible, plan.violations
    assert balance(plan_to_dict(plan))[2] == pytest.approx(1.0, abs=1e-6)


def test_default_solver_step_regression_reaches_the_targets():
    # 8 robots, 200 m trust region: every target is reachable (paper model).  Clarabel's
    # default step (0.99) stalled here (four "almost solved" subproblems, one failure) and the
    # projection stopped 41.3 m^2 short; every subproblem must end "optimal"
    req = random_team(8, "paper", trust_region_m=200.0)
    statuses = []
    planner = Planner(req)
    solve = Subproblem.solve

    def recording(self):
        st, spent = solve(self)
        statuses.append(st)
        return st, spent

    Subproblem.solve = recording
    try:
        plan = planner.project()
    finally:
        Subproblem.solve = solve
    assert plan.feasible and statuses and set(statuses) == {"optimal"}
    assert plan.objective < 1e-3


def test_unused_links_stay_alive_so_the_routing_can_change():
    # 16 robots, 60 m trust region, printed (22): linearising at the solver's c (0 on a link
    # that carries nothing in one iteration) froze the routing after one iteration and ended
    # at 30.9 m^2; at the capacity the powers support the SCA reaches the trust-region bound
    req = random_team(16, "paper", trust_region_m=60.0)
    plan = Planner(req).project()
    assert plan.feasible, plan.violations
    assert trust_bound(req) == pytest.approx(16.32, abs=0.01)
    assert plan.objective == pytest.approx(trust_bound(req), rel=1e-3)
    assert independent_check(plan_to_dict(plan), "paper") == []


def test_warm_projection_starts_from_the_last_solution():
    req = random_team(8, "physical", trust_region_m=60.0)
    planner = Planner(req)
    cold = planner.project()
    moved = {nd.id: (nd.target[0] + 2.0, nd.target[1] - 1.0) for nd in req.nodes
             if not nd.fixed}
    warm = planner.project(targets=moved)
    assert cold.feasible and warm.feasible
    assert cold.start == "split" and warm.start == "previous"
    assert warm.compile_s == 0.0 and len(planner.cache) == 1
    assert warm.subproblems < cold.subproblems
    assert independent_check(plan_to_dict(warm), "physical") == []


def test_warm_periods_keep_up_with_fresh_projections():
    # later periods: robots 5% of the way to the last plan, targets moved by a few metres.  The
    # warm start used to inherit the link set left after pruning trickle flows, and by the
    # second period ended 25.4 m^2 from targets it could reach to within 0.6 m^2
    req = random_team(12, "physical", trust_region_m=60.0)
    planner = Planner(req)
    last = planner.project()
    rng = np.random.default_rng(1)
    cur = {nd.id: np.array(nd.position) for nd in req.nodes}
    tgt = {nd.id: np.array(nd.target) for nd in req.nodes}
    for _ in range(3):
        planned = {nd.id: np.array(nd.position) for nd in last.nodes}
        cur = {i: x + 0.05 * (planned[i] - x) for i, x in cur.items()}
        tgt = {i: x + rng.normal(0.0, 3.0, 2) for i, x in tgt.items()}
        last = planner.project(positions=cur, targets=tgt)
        moved = PlanRequest(tuple(replace(nd, position=tuple(cur[nd.id]),
                                          target=tuple(tgt[nd.id])) for nd in req.nodes),
                            req.flows, req.channel, req.settings)
        assert last.feasible and last.start == "previous"
        assert last.objective <= trust_bound(moved) + 0.05


def test_candidate_changes_reuse_compiled_structures():
    # robots 1 and 2 are 79 m apart (a link at -56 dB, i.e. 80 m), robot 3 far from both
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 1e-4),
             Node(1, (40.0, 0.0), (45.0, 0.0), False, 1e-4),
             Node(2, (-39.0, 0.0), (-44.0, 0.0), False, 1e-4),
             Node(3, (0.0, 100.0), (0.0, 105.0), False, 1e-4))
    flows = (Flow(0, {1: 1.0, 2: 1.0, 3: 1.0}),)
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=6.0, interference="physical")
    st = Settings(trust_region_m=20.0, candidates="gain", min_gain_db=-56.0)
    planner = Planner(PlanRequest(nodes, flows, ch, st))
    first = planner.project()
    (sub,) = planner.cache.values()
    assert {(1, 2), (2, 1)} <= set(sub.pairs) and (1, 3) not in sub.pairs
    # 81 m apart: a subset of the compiled links, reused with 1 <-> 2 switched off, warm
    far = planner.project(positions={2: (-41.0, 0.0)})
    assert len(planner.cache) == 1 and far.compile_s == 0.0 and far.start == "previous"
    assert all({lk.src, lk.dst} != {1, 2} for lk in far.links)
    # robot 3 within 80 m of robot 1: a new structure, the union with the last one
    both = planner.project(positions={2: (-41.0, 0.0), 3: (20.0, 75.0)})
    assert len(planner.cache) == 2 and both.compile_s > 0
    union = list(planner.cache.values())[-1]
    assert {(1, 2), (2, 1), (1, 3), (3, 1)} <= set(union.pairs)
    # and back: covered by the union, no compilation
    back = planner.project(positions={2: (-39.0, 0.0), 3: (0.0, 100.0)})
    assert len(planner.cache) == 2 and back.compile_s == 0.0
    for plan in (first, far, both, back):
        assert plan.feasible, plan.violations
        assert independent_check(plan_to_dict(plan), "physical") == []


@pytest.mark.parametrize("model", ["paper", "physical", "none"])
@pytest.mark.parametrize("form", FORMULATIONS)
def test_every_formulation_is_dpp_and_agrees(model, form):
    req = fig3_request(model, n_robots=3)
    req = PlanRequest(req.nodes, req.flows, req.channel, Settings(trust_region_m=200.0,
                                                                  formulation=form))
    planner = Planner(req)
    plan = planner.project()
    (sub,) = planner.cache.values()
    assert sub.is_dpp()
    assert plan.feasible, plan.violations
    assert independent_check(plan_to_dict(plan), model) == []
    # three equal links into the base: each robot on the circle where S/(sigma + 2S) (paper,
    # physical: every link ends at the base) or S/sigma (none) gives a_i = 1
    g = math.expm1(1 / 5.0)
    s_min = g * SIGMA / (1 - 2 * g) if model != "none" else g * SIGMA
    d_max = (-40.0 - 10 * math.log10(s_min / 2e-5)) / 0.2
    radii = [np.hypot(*nd.position) for nd in plan.nodes[1:]]
    assert radii == pytest.approx([d_max] * 3, abs=0.05)


def test_high_sinr_start_skipped_where_it_cannot_be_feasible():
    # under the printed (22) two links of a band cannot both have SINR >= 1
    req = fig3_request("paper", n_robots=2)
    planner = Planner(req)
    plan = planner.project()
    (sub,) = planner.cache.values()
    assert not sub.high_sinr_possible()
    assert plan.feasible and plan.start == "split" and plan.initial is None
    assert plan.subproblems == plan.iterations      # no solve spent on the high-SINR problem


# --- the NLP baseline -------------------------------------------------------------------------

@pytest.mark.parametrize("model", ["paper", "physical"])
def test_nlp_baseline_on_three_nodes_and_sca_no_worse(model):
    req = fig3_request(model, n_robots=2)
    planner = Planner(req)
    plan = planner.project()
    assert plan.feasible
    results = [solve_nlp(s, req.channel, 200.0) for s in planner.last_starts]
    feasible = [r for r in results if r.plan.feasible]
    assert feasible, [r.plan.violations for r in results]
    best = min(r.plan.objective for r in feasible)
    assert all(r.success for r in feasible)
    assert plan.objective <= best * (1 + 1e-6)
    # both end where the two links into the base carry a_i = 1 exactly
    g = math.expm1(1 / 5.0)
    d_max = (-40.0 - 10 * math.log10(g * SIGMA / (1 - g) / 2e-5)) / 0.2
    for r in feasible:
        assert [np.hypot(*nd.position) for nd in r.plan.nodes[1:]] == pytest.approx(
            [d_max] * 2, abs=0.05)
        assert r.plan.objective == pytest.approx(plan.objective, rel=1e-3)
    expected = sum((np.hypot(*nd.target) - d_max) ** 2 for nd in req.nodes[1:])
    assert plan.objective == pytest.approx(expected, rel=1e-4)


# --- CLI and plan file -------------------------------------------------------------------------

def test_cli_plan_writes_exact_schema_and_png(tmp_path, capsys):
    from pathlib import Path

    cfg = Path(__file__).resolve().parents[1] / "groundstation" / "examples" / "fig3.toml"
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    assert main(["plan", str(cfg), "--out", str(out), "--plot", str(png)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["feasible"] is True
    d = json.loads(out.read_text())
    assert set(d) == PLAN_KEYS
    assert set(d["channel"]) == CHANNEL_KEYS
    assert all(set(n) == NODE_KEYS for n in d["nodes"])
    assert all(set(e) == LINK_KEYS for e in d["links"]) and d["links"]
    for f in d["flows"]:
        assert set(f) == {"dest", "demand", "link_rates"}
        assert all(set(r) == RATE_KEYS for r in f["link_rates"])
        assert all(isinstance(k, str) for k in f["demand"])
    assert isinstance(d["objective"], float) and d["feasible"] is True
    assert isinstance(d["iterations"], int) and d["solver"] == "CLARABEL"
    assert independent_check(d) == []
    b = balance(d)
    assert all(b[i] == pytest.approx(1.0, abs=1e-6) for i in range(1, 6))
    assert check_plan(read_plan(out)) == []
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_several_bands_add_band_keys(tmp_path):
    cfg = tmp_path / "two.toml"
    cfg.write_text("""
[channel]
K = 2.0
interference = "paper"
bands = [{c1_db = -40.0, c2_db_per_m = 0.2, noise_w = 1e-10},
         {c1_db = -45.0, c2_db_per_m = 0.2, noise_w = 1e-10}]
[[nodes]]
id = 0
position = [0.0, 0.0]
fixed = true
p_max = 1e-5
[[nodes]]
id = 1
position = [40.0, 0.0]
target = [80.0, 0.0]
p_max = 1e-5
[[flows]]
dest = 0
demand = {1 = 3.0}
""")
    out = tmp_path / "p.json"
    assert main(["plan", str(cfg), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert [set(c) for c in d["channel"]] == [CHANNEL_KEYS | {"band"}] * 2
    assert all(set(e) == LINK_KEYS | {"band"} for e in d["links"])
    assert {e["band"] for e in d["links"]} == {0, 1}           # both bands carry the flow
    assert independent_check(d) == [] and balance(d)[1] == pytest.approx(3.0, abs=1e-6)


def test_bad_config_names_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[channel]\nc1_db = -40.0\nc2_db_per_m = 0.2\nnoise_w = 1e-10\nK = 1.0\n'
                   'interference = "cellular"\n')
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert e.value.key == "channel.interference" and str(cfg) in str(e.value)
    assert main(["plan", str(cfg), "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and "channel.interference" in err


# --- radio links that exist (Settings.links) ------------------------------------------------

def chain_request(links: tuple[tuple[int, int], ...] | None,
                  **settings: object) -> PlanRequest:
    """0 (base) - 1 - 2 on a line, 60 m apart, node 2 sending 1 unit to the base."""
    ch = Channel((Band(-60.0, 0.1, 1e-13),), K=5.0, interference="paper")
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 0.1),
             Node(1, (60.0, 0.0), (80.0, 0.0), False, 0.1),
             Node(2, (120.0, 0.0), (150.0, 0.0), False, 0.1))
    return PlanRequest(nodes, (Flow(0, {2: 1.0}),), ch, Settings(links=links, **settings))


def test_links_restrict_the_plan_to_existing_radio_links():
    free = Planner(chain_request(None)).project()
    # without the restriction the strong direct link 2 -> 0 carries most of the flow
    assert free.feasible and free.flows[0].rates[(2, 0)] > 0.5
    plan = Planner(chain_request(((0, 1), (1, 2)))).project()
    assert plan.feasible, plan.violations
    pairs = {(lk.src, lk.dst) for lk in plan.links}
    assert (2, 0) not in pairs and (0, 2) not in pairs
    assert plan.flows[0].rates == pytest.approx({(2, 1): 1.0, (1, 0): 1.0}, abs=1e-6)
    assert check_plan(plan, {0: (0, 0), 1: (60, 0), 2: (120, 0)}, 20.0) == []


def test_links_keep_the_gain_rule_and_its_tree_inside_the_radio_graph():
    req = chain_request(((1, 0), (2, 1)), candidates="gain", min_gain_db=-61.0)
    # no pair clears -61 dB (10 m); the tree is 0-1-2 and the direct 2 -> 0 is not a radio link
    assert sorted(candidate_pairs(req.nodes, req.flows, req.channel, req.settings)) == \
        [(1, 0), (1, 2), (2, 1)]
    # a disconnected radio graph: node 2 has no route, its demand is unmet, nothing crashes
    cut = chain_request(((0, 1),), candidates="gain", min_gain_db=-61.0)
    assert candidate_pairs(cut.nodes, cut.flows, cut.channel, cut.settings) == [(1, 0)]
    plan = Planner(cut).project()
    assert not plan.feasible and set(plan.unmet) == {(0, 2)}


def test_links_are_validated(tmp_path):
    with pytest.raises(ValueError, match=r"link \(1, 7\)"):
        Planner(chain_request(((0, 1), (1, 7))))
    with pytest.raises(ValueError, match="two different nodes"):
        Settings(links=((1, 1),))
    base = ('[channel]\nc1_db = -60.0\nc2_db_per_m = 0.1\nnoise_w = 1e-13\nK = 5.0\n'
            '[[nodes]]\nid = 0\nposition = [0.0, 0.0]\nfixed = true\np_max = 0.1\n'
            '[[nodes]]\nid = 1\nposition = [60.0, 0.0]\np_max = 0.1\n'
            '[[flows]]\ndest = 0\ndemand = {1 = 1.0}\n')
    cfg = tmp_path / "links.toml"
    cfg.write_text(base.replace("[[nodes]]", "[planner]\nlinks = [[0, 1]]\n[[nodes]]", 1))
    assert load_config(cfg).settings.links == ((0, 1),)
    assert load_config(cfg).settings == replace(Settings(), links=((0, 1),))
    for bad, why in (("[[0, 5]]", "no node with id 5"), ("[[0]]", "expected [id, id]"),
                     ("[[1, 1]]", "two different nodes"), ("3", "expected an array")):
        cfg.write_text(base.replace("[[nodes]]", f"[planner]\nlinks = {bad}\n[[nodes]]", 1))
        with pytest.raises(ConfigError, match=re.escape(why)) as e:
            load_config(cfg)
        assert e.value.key.startswith("planner.links")


def test_link_power_cap_holds_where_the_budget_alone_would_not():
    """Each link is its own radio: with a node budget of three radios, one link still gets no
    more than one radio's maximum."""
    ch = Channel((Band(-60.0, 0.1, 1e-13),), K=2.0, interference="none")
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 0.3),
             Node(1, (300.0, 0.0), (300.0, 0.0), False, 0.3))
    flows = (Flow(0, {1: 15.0}),)   # e^7.5 - 1 = 1807: 0.18 W at 300 m
    free = Planner(PlanRequest(nodes, flows, ch)).project()
    assert free.feasible and max(lk.power_w for lk in free.links) > 0.1
    capped = Planner(PlanRequest(nodes, flows, ch, Settings(link_p_max_w=0.1))).project()
    assert all(lk.power_w <= 0.1 * (1 + 1e-6) for lk in capped.links)
    # the demand needs more than 0.1 W at that distance: reported unmet, not sent as feasible
    assert not capped.feasible and capped.unmet
    with pytest.raises(ValueError, match="link_p_max_w"):
        Settings(link_p_max_w=0.0)


# --- the interference scale (SiK pairs hopping on one band) ----------------------------------

def scaled(req: PlanRequest, scale: float, **settings: object) -> PlanRequest:
    return replace(req, channel=replace(req.channel, interference_scale=scale),
                   settings=replace(req.settings, **settings))


def circle_radius(scale: float, n_links: int = 3) -> float:
    """Where n equal links into the base carry a_i = 1 each (fig3_request: K = 5, 2e-5 W):
    S / (sigma + s (n - 1) S) = e^(1/K) - 1, paper and physical alike (every link ends at the
    base, so each hears the others at their own gains)."""
    g = math.expm1(1 / 5.0)
    s_min = g * SIGMA / (1 - scale * (n_links - 1) * g)
    return (-40.0 - 10 * math.log10(s_min / 2e-5)) / 0.2


@pytest.mark.parametrize("model", ["paper", "physical"])
@pytest.mark.parametrize("form", FORMULATIONS)
@pytest.mark.parametrize("scale", [0.02, 0.5])
def test_scaled_interference_rows_are_exact(model, form, scale):
    # the robots end on the circle of the scaled (22): every formulation is tight there
    req = scaled(fig3_request(model, n_robots=3), scale, trust_region_m=200.0, formulation=form)
    plan = Planner(req).project()
    assert plan.feasible, plan.violations
    radii = [np.hypot(*nd.position) for nd in plan.nodes[1:]]
    assert radii == pytest.approx([circle_radius(scale)] * 3, abs=0.05)
    # 97.60 m at 1/50 and 92.36 m at 1/2, between (22) as printed (85.09 m) and none (97.79 m)
    assert circle_radius(1.0) < circle_radius(scale) < circle_radius(0.0)
    d = plan_to_dict(plan)
    assert d["channel"]["interference_scale"] == scale
    assert independent_check(d) == []


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_scale_zero_is_none_and_one_is_as_printed(model):
    req = fig3_request(model, n_robots=3, trust=40.0)
    none = Planner(replace(req, channel=replace(req.channel, interference="none"))).project()
    zero = Planner(scaled(req, 0.0)).project()
    assert zero.feasible and none.feasible
    assert zero.channel.heard == "none" and zero.channel.interference == model
    np.testing.assert_allclose([nd.position for nd in zero.nodes],
                               [nd.position for nd in none.nodes], atol=1e-6)
    assert [(lk.src, lk.dst) for lk in zero.links] == [(lk.src, lk.dst) for lk in none.links]
    assert [lk.power_w for lk in zero.links] == pytest.approx(
        [lk.power_w for lk in none.links], rel=1e-6)
    # scale 1 is the default: the same problem, the same plan
    one, default = Planner(scaled(req, 1.0)).project(), Planner(req).project()
    assert [nd.position for nd in one.nodes] == [nd.position for nd in default.nodes]
    assert [lk.power_w for lk in one.links] == [lk.power_w for lk in default.links]
    assert "interference_scale" not in plan_to_dict(one)["channel"]


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_check_plan_applies_the_scale(model):
    """A plan feasible at 1/50 passes the re-check at 1/50, and fails it under (22) as printed:
    on its circle the margin for three full-power interferers is gone."""
    req = scaled(fig3_request(model, n_robots=3), 0.02, trust_region_m=200.0)
    plan = Planner(req).project()
    assert plan.feasible and check_plan(plan) == []
    printed = replace(plan, channel=replace(plan.channel, interference_scale=1.0))
    bad = check_plan(printed)
    assert len(bad) == 3 and all(v.startswith("(8) link") for v in bad)
    assert independent_check(plan_to_dict(plan)) == []
    assert len(independent_check(plan_to_dict(plan), scale=1.0)) == 3
    # the exact capacities at 1/50 are those of the scaled SINR, by hand for link 2 -> 0
    (lk,) = [lk for lk in plan.links if lk.src == 2]
    pos = {nd.id: np.array(nd.position) for nd in plan.nodes}
    h = {i: 10 ** ((-40.0 - 0.2 * np.linalg.norm(pos[i] - pos[0])) / 10) for i in (1, 2, 3)}
    sinr = h[2] * lk.power_w / (SIGMA + 0.02 * sum(h[o.src] * o.power_w for o in plan.links
                                                    if o.src != 2))
    assert lk.capacity == pytest.approx(5.0 * math.log1p(sinr), rel=1e-6)


def test_high_sinr_start_with_a_scale():
    # nine candidate links on the band (three robots to the base and to each other): SINR >= 1
    # on every one, with I - S counted as sigma + s T, needs s * 9 < 1
    for scale, possible in ((0.02, True), (0.1, True), (0.12, False), (1.0, False)):
        planner = Planner(scaled(fig3_request("paper", n_robots=3), scale))
        plan = planner.project()
        (sub,) = planner.cache.values()
        assert sub.P == 9 and sub.high_sinr_possible() is possible, scale
        assert plan.feasible
        # tried (one more solve than the SCA's) only where possible
        assert (plan.subproblems > plan.iterations) is possible, scale
        if not possible:
            assert plan.start != "high_sinr" and plan.initial is None
    req = scaled(fig3_request("physical", n_robots=3), 0.02)
    plan = Planner(req).project()
    assert plan.start == "high_sinr" and plan.initial is not None and plan.initial.feasible
    assert check_plan(plan.initial) == []   # its conservative I - S: still (21)-feasible


def test_plan_file_scale_key_round_trip_and_default(tmp_path):
    req = scaled(fig3_request("physical", n_robots=2), 0.02)
    plan = Planner(req).project()
    d = plan_to_dict(plan)
    assert set(d["channel"]) == CHANNEL_KEYS | {"interference_scale"}
    out = tmp_path / "p.json"
    out.write_text(json.dumps(d))
    back = read_plan(out)
    assert back.channel == plan.channel and check_plan(back) == []
    # a reader that finds no key takes 1: the same plan read as (22) as printed fails
    del d["channel"]["interference_scale"]
    out.write_text(json.dumps(d))
    assert read_plan(out).channel.interference_scale == 1.0
    assert check_plan(read_plan(out)) != []
    for bad in (1.5, -0.1, "half", True):
        d["channel"]["interference_scale"] = bad
        out.write_text(json.dumps(d))
        with pytest.raises(ConfigError) as e:
            read_plan(out)
        assert e.value.key == "channel.interference_scale"
    with pytest.raises(ValueError, match="interference_scale"):
        Channel((Band(-40.0, 0.2, SIGMA),), K=1.0, interference_scale=2.0)


def test_config_reads_the_scale(tmp_path):
    base = ('[channel]\nc1_db = -40.0\nc2_db_per_m = 0.2\nnoise_w = 1e-10\nK = 5.0\n'
            'interference = "physical"\n{extra}'
            '[[nodes]]\nid = 0\nposition = [0.0, 0.0]\nfixed = true\np_max = 2e-5\n'
            '[[nodes]]\nid = 1\nposition = [60.0, 0.0]\np_max = 2e-5\n'
            '[[flows]]\ndest = 0\ndemand = {{1 = 1.0}}\n')
    cfg = tmp_path / "c.toml"
    cfg.write_text(base.format(extra=""))
    assert load_config(cfg).channel.interference_scale == 1.0
    cfg.write_text(base.format(extra="interference_scale = 0.02\n"))
    assert load_config(cfg).channel.interference_scale == 0.02
    cfg.write_text(base.format(extra="interference_scale = 3\n"))
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert e.value.key == "channel.interference_scale" and "[0, 1]" in str(e.value)
    # the planner's headroom for rounded-up powers
    cfg.write_text(base.format(extra="[planner]\ninterference_headroom = 2.0\n"))
    assert load_config(cfg).settings.interference_headroom == 2.0
    cfg.write_text(base.format(extra="[planner]\ninterference_headroom = 0.5\n"))
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert e.value.key == "planner.interference_headroom"


def test_headroom_keeps_plans_feasible_when_powers_round_up():
    """rho = 2 (HM-TRP's largest step, 2 -> 5 dBm): solved at 2 x 1/50, kept at 1/50; every
    link's power doubled (the most rounding up can do) still meets (8)."""
    base = scaled(fig3_request("physical", n_robots=3), 0.02, trust_region_m=200.0)
    room = Planner(replace(base, settings=replace(base.settings,
                                                  interference_headroom=2.0))).project()
    tight = Planner(base).project()
    assert room.feasible and tight.feasible
    assert room.channel.interference_scale == 0.02          # what it is checked with
    radii = [np.hypot(*nd.position) for nd in room.nodes[1:]]
    assert radii == pytest.approx([circle_radius(0.04)] * 3, abs=0.05)   # solved at 0.04

    def doubled(plan, victim):
        return replace(plan, links=tuple(lk if lk.src == victim else
                                         replace(lk, power_w=2 * lk.power_w)
                                         for lk in plan.links))

    for victim in (1, 2, 3):
        # (the doubled interferers break their budgets (10) here; it is (8) that matters)
        assert [v for v in check_plan(doubled(room, victim)) if v.startswith("(8)")] == []
        assert any(v.startswith(f"(8) link {victim}->0") for v in
                   check_plan(doubled(tight, victim)))
    # nothing above (22) as printed: at scale 1 the headroom changes nothing
    printed = fig3_request("physical", n_robots=3, trust=40.0)
    a = Planner(printed).project()
    b = Planner(replace(printed, settings=replace(printed.settings,
                                                  interference_headroom=2.0))).project()
    assert [nd.position for nd in a.nodes] == [nd.position for nd in b.nodes]
    with pytest.raises(ValueError, match="interference_headroom"):
        Settings(interference_headroom=0.5)


# --- control-traffic floors on every radio link ----------------------------------------------

FLOOR = 1e-4
TRIANGLE = ((0, 1), (0, 2), (1, 2))


def triangle_request(model: str, form: str = "aggregate", floor: float | None = FLOOR,
                     p_max: float = 1e-3, **settings: object) -> PlanRequest:
    """A base (0, fixed, the destination, sending nothing) and robots at 40 m east (1) and
    north (2), all three pairs radio links, robot 1 sending a_i = 1; targets where they are."""
    pos = {0: (0.0, 0.0), 1: (40.0, 0.0), 2: (0.0, 40.0)}
    nodes = tuple(Node(i, pos[i], pos[i], i == 0, p_max) for i in range(3))
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=2.0, interference=model)
    return PlanRequest(nodes, (Flow(0, {1: 1.0}),), ch,
                       Settings(trust_region_m=10.0, links=TRIANGLE, formulation=form,
                                link_p_min_w=floor, **settings))


def db_gain(d: float) -> float:
    return 10 ** ((-40.0 - 0.2 * d) / 10)


@pytest.mark.parametrize("model", ["physical", "paper"])
@pytest.mark.parametrize("form", FORMULATIONS)
def test_floored_links_carry_the_floor_and_their_interference_is_planned(model, form):
    planner = Planner(triangle_request(model, form))
    plan = planner.project()
    assert plan.feasible, plan.violations
    want = {(a, b) for x, y in TRIANGLE for a, b in ((x, y), (y, x))}
    assert plan.floors == dict.fromkeys(want, FLOOR) and plan.floor_lowered == ()
    power = {(lk.src, lk.dst): lk.power_w for lk in plan.links}
    cap = {(lk.src, lk.dst): lk.capacity for lk in plan.links}
    # every direction is on the air (out of the base too, which sends no data); the five that
    # carry nothing at exactly the floor, with no capacity
    assert set(power) == want
    for pq in want - {(1, 0)}:
        assert power[pq] == pytest.approx(FLOOR, rel=1e-9) and cap[pq] == 0.0
    assert plan.flows[0].rates == pytest.approx({(1, 0): 1.0})
    # 1 -> 0 at the least power that gives SINR = e^(1/K) - 1 against the floored links
    h40, h57 = db_gain(40.0), db_gain(40.0 * math.sqrt(2))
    if model == "physical":
        # receiver 0 hears 1's other link at h(1, 0) and 2's two links at h(2, 0)
        heard = h40 * FLOOR + 2 * h40 * FLOOR
    else:
        # (22) as printed: every other link at its own gain
        heard = 3 * h40 * FLOOR + 2 * h57 * FLOOR
    p10 = math.expm1(1 / 2.0) * (SIGMA + heard) / h40
    assert power[1, 0] == pytest.approx(p10, rel=1e-6)      # 2.01e-4 W / 2.51e-4 W
    assert p10 > 1.9 * FLOOR and check_plan(plan) == []
    assert independent_check(plan_to_dict(plan), model) == []
    (sub,) = planner.cache.values()
    assert sub.is_dpp() and sub.floored.all()
    # a floored link below its floor, or missing, fails the re-check
    low = replace(plan, links=tuple(replace(lk, power_w=0.9 * FLOOR) if (lk.src, lk.dst)
                                    == (0, 2) else lk for lk in plan.links))
    assert check_plan(low) == [f"floor link 0->2 band 0: power {0.9 * FLOOR:.9g} W < floor "
                               f"{FLOOR:.9g} W"]
    gone = replace(plan, links=tuple(lk for lk in plan.links if (lk.src, lk.dst) != (2, 1)))
    assert [v.split(":")[0] for v in check_plan(gone)] == ["floor link 2->1 band 0"]
    # the floor plans 1 -> 0 against interference the plain plan never sees
    plain = Planner(triangle_request(model, form, floor=None)).project()
    assert plain.feasible and plain.floors == {}
    assert max(lk.power_w for lk in plain.links) < 0.1 * p10


def test_floors_under_no_interference_still_count_in_the_budgets():
    plan = Planner(triangle_request("none")).project()
    assert plan.feasible and check_plan(plan) == []
    assert len(plan.links) == 6 and all(lk.power_w >= FLOOR * (1 - 1e-9) for lk in plan.links)
    # the budget of a node holds its floors: 2 x 1e-4 of 1e-3
    tight = Planner(triangle_request("none", p_max=2.5e-4)).project()
    assert tight.feasible and check_plan(tight) == []
    assert all(sum(lk.power_w for lk in tight.links if lk.src == i) <= 2.5e-4 * (1 + 1e-7)
               for i in range(3))


def test_floors_yield_to_budgets_and_the_radio_maximum():
    # 2 radio links per node: a budget of 1.5e-4 holds 0.75e-4 on each (less the margin)
    plan = Planner(triangle_request("physical", p_max=1.5e-4)).project()
    assert plan.floor_lowered == (0, 1, 2)
    assert list(plan.floors.values()) == pytest.approx([0.75e-4 * (1 - 1e-4)] * 6, rel=1e-12)
    assert check_plan(plan) == []
    # per node, and capped by link_p_max_w
    req = triangle_request("physical", node_p_min_w={2: 5e-5}, link_p_max_w=8e-5)
    planner = Planner(req)
    assert planner.floor_lowered == (0, 1)
    assert planner.floors[2, 0] == planner.floors[2, 1] == 5e-5
    assert planner.floors[0, 1] == pytest.approx(8e-5 * (1 - 1e-4))
    plan = planner.project()
    assert check_plan(plan) == [] and plan.floors[2, 1] == 5e-5
    assert min(lk.power_w for lk in plan.links if lk.src == 2) == pytest.approx(5e-5)
    for bad in (0.0, -1.0, math.inf, True):
        with pytest.raises(ValueError, match="link_p_min_w"):
            Settings(link_p_min_w=bad)
    with pytest.raises(ValueError, match="node_p_min_w of node 2"):
        Settings(node_p_min_w={2: 0.0})
    assert Settings(node_p_min_w={3: 1e-3, 1: 2e-3}).node_p_min_w == ((1, 2e-3), (3, 1e-3))


def test_floored_team_stays_feasible_and_reuses_its_structure():
    """A 10-robot team with every gain-rule candidate as a radio link floored: warm
    projections re-solve the same compiled problem, every plan holds its floors."""
    req = random_team(10, "physical", trust_region_m=30.0)
    cand = candidate_pairs(req.nodes, req.flows, req.channel, req.settings)
    links = tuple(sorted({tuple(sorted(p)) for p in cand}))
    req = replace(req, settings=replace(req.settings, links=links, link_p_min_w=1e-6))
    planner = Planner(req)
    first = planner.project()
    assert first.feasible and len(first.floors) == 2 * len(links)
    for k in range(3):
        moved = {nd.id: (nd.position[0] + 0.5 * k, nd.position[1]) for nd in first.nodes}
        plan = planner.project(positions={i: p for i, p in moved.items()
                                          if not req.nodes[i].fixed})
        assert plan.feasible and check_plan(plan) == [] and plan.compile_s == 0.0
    assert len(planner.cache) == 1


def test_least_powers_with_floors_is_the_least_fixed_point():
    from groundstation.planner_check import _interference_matrix, _least_powers, _own_gain

    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 80, (5, 2))
    tx, rx = np.array([1, 2, 3, 4, 0, 1]), np.array([0, 0, 1, 2, 3, 4])
    band = np.zeros(6, int)
    ch = Channel((Band(-40.0, 0.2, SIGMA),), K=2.0, interference="physical")
    gamma = np.array([0.15, 0.1, 0.0, 0.25, 0.0, 0.05])
    floor = np.array([5e-5, 0.0, 2e-5, 1e-7, 3e-6, 0.0])
    p = _least_powers(pos, tx, rx, band, gamma, ch, floor)
    h, G = _own_gain(pos, tx, rx, band, ch), _interference_matrix(pos, tx, rx, band, ch)
    q = floor.copy()
    for _ in range(2000):       # the monotone iteration from below
        q = np.maximum(floor, np.where(gamma > 0, gamma * (SIGMA + G @ q) / h, 0.0))
    np.testing.assert_allclose(p, q, rtol=1e-9)
    assert np.all(p >= floor) and p[1] > 0 and p[5] > 0
    assert np.all(h * p >= gamma * (SIGMA + G @ p) * (1 - 1e-9))
    # link 0 held at its floor with SINR to spare, link 3 above its floor at its target
    assert p[0] == floor[0] and h[0] * p[0] > 1.5 * gamma[0] * (SIGMA + G[0] @ p)
    assert p[3] > 100 * floor[3]
    assert h[3] * p[3] == pytest.approx(gamma[3] * (SIGMA + G[3] @ p), rel=1e-9)
    # links with neither a target nor a floor stay off; none: the floors alone
    np.testing.assert_allclose(_least_powers(pos, tx, rx, band, np.zeros(6), ch, floor), floor)


def test_plan_file_carries_floors_and_config_reads_them(tmp_path):
    plan = Planner(triangle_request("physical")).project()
    d = plan_to_dict(plan)
    assert set(d) == PLAN_KEYS | {"link_floors"}
    assert d["link_floors"][0] == {"from": 0, "to": 1, "power_w": FLOOR}
    out = tmp_path / "p.json"
    out.write_text(json.dumps(d))
    back = read_plan(out)
    assert back.floors == plan.floors and check_plan(back) == []
    d["links"] = [e for e in d["links"] if (e["from"], e["to"]) != (0, 2)]
    out.write_text(json.dumps(d))
    assert [v.split(":")[0] for v in check_plan(read_plan(out))] == ["floor link 0->2 band 0"]
    assert "link_floors" not in plan_to_dict(Planner(triangle_request(
        "physical", floor=None)).project())
    d["link_floors"][0]["power_w"] = -1.0
    out.write_text(json.dumps(d))
    with pytest.raises(ConfigError) as e:
        read_plan(out)
    assert e.value.key == "link_floors[0].power_w"
    base = ('[channel]\nc1_db = -40.0\nc2_db_per_m = 0.2\nnoise_w = 1e-10\nK = 5.0\n'
            '[planner]\n{extra}'
            '[[nodes]]\nid = 0\nposition = [0.0, 0.0]\nfixed = true\np_max = 2e-5\n'
            '[[nodes]]\nid = 1\nposition = [60.0, 0.0]\np_max = 2e-5\n'
            '[[flows]]\ndest = 0\ndemand = {{1 = 1.0}}\n')
    cfg = tmp_path / "c.toml"
    cfg.write_text(base.format(extra="link_p_min_w = 1e-6\nnode_p_min_w = {1 = 5e-7}\n"))
    st = load_config(cfg).settings
    assert st.link_p_min_w == 1e-6 and st.node_p_min_w == ((1, 5e-7),)
    for extra, key in (("link_p_min_w = 0.0\n", "planner.link_p_min_w"),
                       ("node_p_min_w = {7 = 1e-6}\n", "planner.node_p_min_w.7"),
                       ("node_p_min_w = 1e-6\n", "planner.node_p_min_w")):
        cfg.write_text(base.format(extra=extra))
        with pytest.raises(ConfigError) as e:
            load_config(cfg)
        assert e.value.key == key


@pytest.mark.parametrize("model", ["paper", "physical"])
def test_nlp_baseline_applies_the_interference_scale(model):
    from groundstation.nlp_baseline import _Problem
    from groundstation.planner import exact_capacities

    req = scaled(fig3_request(model, n_robots=3), 0.02, trust_region_m=200.0)
    planner = Planner(req)
    plan = planner.project()
    start = planner.last_start
    pb = _Problem(start, req.channel, 200.0)
    z = pb.pack(start.x, np.log(np.maximum(start.power, 1e-30)), np.zeros(pb.E), start.rates)
    exact = exact_capacities(start.x, pb.tx, pb.rx, pb.band, start.power, req.channel)
    np.testing.assert_allclose(pb.capacity(z), exact, rtol=1e-9)
    printed = exact_capacities(start.x, pb.tx, pb.rx, pb.band, start.power,
                               replace(req.channel, interference_scale=1.0))
    assert np.all(printed < 0.9 * exact)
    # and it ends on the scaled circle, as the SCA does
    res = solve_nlp(start, req.channel, 200.0)
    assert res.plan.feasible, res.plan.violations
    assert [np.hypot(*nd.position) for nd in res.plan.nodes[1:]] == pytest.approx(
        [circle_radius(0.02)] * 3, abs=0.05)
    assert res.plan.objective == pytest.approx(plan.objective, rel=1e-3)


# --- radio links kept in range (Settings.link_range_m) ---------------------------------------

def _ranged_request(range_m: float | None, trust: float = 200.0) -> PlanRequest:
    """fig3_request's team (no interference), its radio links a tree out of the base station:
    0-1, 1-2, 0-3, 1-4, all shorter than 50 m; the targets pull them apart."""
    req = fig3_request("none", n_robots=4, trust=trust)
    links = ((0, 1), (1, 2), (0, 3), (1, 4))
    return replace(req, settings=replace(req.settings, links=links, link_range_m=range_m))


def _lengths(plan) -> dict[tuple[int, int], float]:
    pos = {nd.id: nd.position for nd in plan.nodes}
    return {(a, b): math.dist(pos[a], pos[b]) for a, b in ((0, 1), (1, 2), (0, 3), (1, 4))}


def test_radio_links_are_planned_within_their_range():
    free = Planner(_ranged_request(None)).project()
    held = Planner(_ranged_request(80.0)).project()
    assert free.feasible and held.feasible
    # without a range the targets stretch links well beyond 80 m
    assert max(_lengths(free).values()) > 95.0
    assert all(v <= 80.0 + 1e-6 for v in _lengths(held).values()), _lengths(held)
    assert held.ranges == dict.fromkeys(((0, 1), (0, 3), (1, 2), (1, 4)), 80.0)
    assert held.objective > free.objective          # the range costs coverage
    assert check_plan(held) == []
    # a planned position past the range is a violation of the plan, found from it alone
    bad = replace(held, nodes=tuple(replace(nd, position=(150.0, 0.0)) if nd.id == 1 else nd
                                    for nd in held.nodes))
    assert any(v.startswith("range link 0-1") for v in check_plan(bad))


def test_a_link_already_too_long_is_not_stretched_further():
    req = _ranged_request(80.0, trust=30.0)
    # robot 2 starts 120 m from robot 1, beyond the range; its target is farther still
    nodes = tuple(replace(nd, position=(160.0, 10.0), target=(300.0, 10.0)) if nd.id == 2
                  else nd for nd in req.nodes)
    req = replace(req, nodes=nodes)
    d0 = math.dist(nodes[1].position, nodes[2].position)
    plan = Planner(req).project()
    assert plan.feasible and plan.ranges[1, 2] == pytest.approx(d0)
    assert _lengths(plan)[1, 2] <= d0 + 1e-6
    assert all(v <= 80.0 + 1e-6 for k, v in _lengths(plan).items() if k != (1, 2))


def test_plan_file_carries_ranges_and_config_reads_them(tmp_path):
    plan = Planner(_ranged_request(80.0)).project()
    d = plan_to_dict(plan)
    assert set(d) == PLAN_KEYS | {"link_ranges"}
    assert {"from": 0, "to": 1, "max_m": 80.0} in d["link_ranges"]
    out = tmp_path / "p.json"
    out.write_text(json.dumps(d))
    back = read_plan(out)
    assert back.ranges == plan.ranges and check_plan(back) == []
    assert "link_ranges" not in plan_to_dict(Planner(_ranged_request(None)).project())
    cfg = _two_node_config(tmp_path / "c.toml", planner="link_range_m = 150.0\n")
    assert load_config(cfg).settings.link_range_m == 150.0
    _two_node_config(cfg, planner="link_range_m = -1.0\n")
    with pytest.raises(ConfigError) as e:
        load_config(cfg)
    assert e.value.key == "planner.link_range_m"


def _two_node_config(path, channel: str = "", planner: str = ""):
    """A planner configuration file: a base station and one robot 60 m away, one flow."""
    path.write_text('[channel]\nc1_db = -40.0\nc2_db_per_m = 0.2\nnoise_w = 1e-10\nK = 5.0\n'
                    + channel + ("[planner]\n" + planner if planner else "")
                    + '[[nodes]]\nid = 0\nposition = [0.0, 0.0]\nfixed = true\np_max = 2e-5\n'
                    '[[nodes]]\nid = 1\nposition = [60.0, 0.0]\np_max = 2e-5\n'
                    '[[flows]]\ndest = 0\ndemand = {1 = 1.0}\n')
    return path
