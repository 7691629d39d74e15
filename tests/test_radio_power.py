"""SiK power levels for the planner's powers, and the re-check of the snapped plan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation import radio_power as rp
from groundstation.planner import Band, Channel, Flow, Node, Plan, Planner, PlanRequest
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM
from radio_sim.sik import SikParams, snap_tx_power


def test_levels_are_the_radios():
    # the ground station predicts what the radio (its emulation, which may not import the
    # ground station) sets for a request, on every board of the one table
    assert SikParams().tx_power_levels == SIK_TX_POWER_LEVELS_DBM["hm-trp"]
    for board, levels in SIK_TX_POWER_LEVELS_DBM.items():
        for req in np.arange(-5.0, 33.0, 0.5):
            assert rp.radio_level(board, req) == snap_tx_power(levels, req), (board, req)
        for lv in levels:   # a level sent as ATS4 is kept exactly
            assert rp.radio_level(board, rp.level_up(board, lv - 0.3)) == lv
    assert rp.level_up("hm-trp", 9.0) == 11 and rp.level_up("hm-trp", 25.0) == 20
    assert rp.level_up("rfd900x", 5.0) == 6 and rp.radio_level("rfd900x", 5.0) == 4
    assert rp.level_below("hm-trp", 11) == 8 and rp.level_below("hm-trp", 1) is None
    with pytest.raises(ValueError, match="unknown SiK board"):
        rp.level_up("xbee", 10.0)
    assert rp.dbm_to_w(20.0) == pytest.approx(0.1) and rp.w_to_dbm(0.001) == pytest.approx(0)


def _two_node(p_max: float) -> Plan:
    # Section V's 2-node example with SiK-like numbers: -100 dBm noise, 0.1 W budget, 310 m
    # (-102 dB): about 10 dBm needed
    ch = Channel((Band(-40.0, 0.2, 1e-13),), K=1.0, interference="paper")
    nodes = (Node(1, (0.0, 0.0), (0.0, 0.0), True, p_max),
             Node(2, (310.0, 0.0), (310.0, 0.0), False, p_max))
    return Planner(PlanRequest(nodes, (Flow(1, {2: 2.0}),), ch)).project()


def test_snapped_plan_rounds_up_and_stays_feasible():
    plan = _two_node(0.1)
    assert plan.feasible
    (lk,) = plan.links
    sp = rp.snap_plan(plan, "hm-trp")
    (slk,) = sp.plan.links
    lv = sp.levels_dbm[(lk.src, lk.dst, lk.band)]
    assert lv in SIK_TX_POWER_LEVELS_DBM["hm-trp"]
    assert rp.w_to_dbm(lk.power_w) <= lv < rp.w_to_dbm(lk.power_w) + 3.0 + 1e-9
    assert slk.power_w == pytest.approx(rp.dbm_to_w(lv))
    assert sp.feasible and sp.violations == () and sp.lowered == ()


def test_a_budget_below_the_lowest_level_is_reported():
    # 0.5 mW is below HM-TRP's 1 dBm (1.26 mW): the snapped plan breaks (10) and says so
    plan = _two_node(5e-4)
    sp = rp.snap_plan(plan, "hm-trp")
    assert not sp.feasible
    assert any(v.startswith("(10) node 2") for v in sp.violations)
    # on an RFD900X the lowest level is 0 dBm (1 mW): still above the budget
    assert not rp.snap_plan(plan, "rfd900x").feasible


def test_budget_repair_lowers_the_strongest_link_and_rechecks():
    plan = _two_node(0.1)
    (lk,) = plan.links
    # planned just under a level, budget just under the level above: rounding up breaks (10),
    # lowering one level restores it -- and then the capacity is short, which the re-check says
    lv = rp.level_up("hm-trp", rp.w_to_dbm(lk.power_w))
    tight = Plan(tuple(Node(n.id, n.position, n.target, n.fixed,
                            rp.dbm_to_w(lv) * 0.99) for n in plan.nodes),
                 plan.channel, plan.links, plan.flows, plan.objective, True, 1, 0.0, "x")
    sp = rp.snap_plan(tight, "hm-trp")
    assert sp.lowered == ((lk.src, lk.dst, lk.band),)
    assert sp.levels_dbm[(lk.src, lk.dst, lk.band)] == rp.level_below("hm-trp", lv)
    assert not sp.feasible and any(v.startswith("(8)") for v in sp.violations)
    assert not math.isnan(sp.plan.total_power())


def test_plan_cli_snaps_to_a_board(tmp_path, capsys):
    import json

    from sitl.cli import main
    from tests.conftest import REPO

    out = tmp_path / "plan.json"
    rc = main(["plan", str(REPO / "groundstation" / "examples" / "fig3.toml"), "--out",
               str(out), "--sik-board", "rfd900x"])
    rep = json.loads(capsys.readouterr().out)
    plan = json.loads(out.read_text())
    assert rep["sik_board"] == "rfd900x" and rep["ats4_dbm"]
    levels = set(SIK_TX_POWER_LEVELS_DBM["rfd900x"])
    assert all(round(rp.w_to_dbm(lk["power_w"]), 6) in levels for lk in plan["links"])
    assert set(rep["ats4_dbm"].values()) <= levels
    # the example's budgets are abstract (microwatts): below any SiK level, so reported
    assert rc == 1 and plan["feasible"] is False
    assert any(v.startswith("(10)") for v in rep["violations"])


def test_control_floor_covers_every_radio_link_both_ways():
    # 0 <- 1 <- 2 chain plus a radio link 0-2 that carries nothing: with a floor every
    # direction of every radio link is at least that level, the idle ones with capacity 0
    ch = Channel((Band(-60.0, 0.1, 1e-13),), K=5.0, interference="none")
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 0.3),
             Node(1, (60.0, 0.0), (60.0, 0.0), False, 0.3),
             Node(2, (120.0, 0.0), (120.0, 0.0), False, 0.3))
    plan = Planner(PlanRequest(nodes, (Flow(0, {1: 1.0, 2: 1.0}),), ch)).project()
    assert plan.feasible
    radio = [(0, 1), (1, 2), (0, 2)]
    sp = rp.snap_plan(plan, "hm-trp", floor_dbm=11.0, links=radio)
    assert sp.feasible and sp.violations == ()
    got = {(k[0], k[1]): lv for k, lv in sp.levels_dbm.items()}
    want = {(a, b) for x, y in radio for a, b in ((x, y), (y, x))}
    assert set(got) == want and all(lv >= 11 for lv in got.values())
    planned = {(lk.src, lk.dst) for lk in plan.links}
    for lk in sp.plan.links:
        if (lk.src, lk.dst) not in planned:
            assert lk.capacity == 0.0
    # without the floor the plan's own links only, at their planned levels
    plain = rp.snap_plan(plan, "hm-trp")
    assert {(k[0], k[1]) for k in plain.levels_dbm} == planned
    # a floor the budget (10) cannot pay (2 radios x 20 dBm > 0.15 W) yields to it: the
    # budget repair lowers those links again, and says so
    tight = Planner(PlanRequest(tuple(replace_pmax(n, 0.15) for n in nodes),
                                (Flow(0, {1: 1.0, 2: 1.0}),), ch)).project()
    sp = rp.snap_plan(tight, "hm-trp", floor_dbm=20.0, links=radio)
    assert sp.feasible and set(sp.lowered) == {(a, b, 0) for a, b in want}
    assert set(sp.levels_dbm.values()) == {17}


def replace_pmax(nd: Node, p: float) -> Node:
    from dataclasses import replace

    return replace(nd, p_max=p)


def test_capacity_lost_to_a_rounded_up_interferer_is_won_back():
    """Two links into node 0 on one band (physical, interference x 1/50, the noise at about
    the scaled interference): planned at 1.9 and 2.1 dBm, they round up to 2 and 5 dBm, and
    link 1 -> 0 (+0.1 dB against +2.9 dB of its interferer) falls short; one level up (5 dBm)
    gives it back its SINR and link 2 -> 0 keeps its own."""
    from dataclasses import replace

    from groundstation.planner import FlowPlan, LinkPlan, check_plan, exact_link_capacities

    ch = Channel((Band(-40.0, 0.2, 3e-10),), K=1.0, interference="physical",
                 interference_scale=0.02)
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 0.1),
             Node(1, (50.0, 0.0), (50.0, 0.0), False, 0.1),
             Node(2, (-50.0, 0.0), (-50.0, 0.0), False, 0.1))
    links = (LinkPlan(1, 0, 0, rp.dbm_to_w(1.9), 0.0), LinkPlan(2, 0, 0, rp.dbm_to_w(2.1), 0.0))
    draft = Plan(nodes, ch, links, (), 0.0, True, 1, 0.0, "x")
    cap = exact_link_capacities(draft)      # tight: each link planned at its exact capacity
    flows = (FlowPlan(0, {1: float(cap[0]), 2: float(cap[1])},
                      {(1, 0): float(cap[0]), (2, 0): float(cap[1])}),)
    plan = replace(draft, links=tuple(replace(lk, capacity=float(c))
                                      for lk, c in zip(links, cap, strict=True)), flows=flows)
    assert check_plan(plan) == []
    # rounded up only, link 1 -> 0 is short of its capacity
    rounded = replace(plan, links=(replace(links[0], power_w=rp.dbm_to_w(2), capacity=cap[0]),
                                   replace(links[1], power_w=rp.dbm_to_w(5), capacity=cap[1])))
    short = check_plan(rounded)
    assert len(short) == 1 and short[0].startswith("(8) link 1->0")
    sp = rp.snap_plan(plan, "hm-trp")
    assert sp.feasible and sp.violations == () and sp.lowered == ()
    assert sp.raised == ((1, 0, 0),)
    assert sp.levels_dbm == {(1, 0, 0): 5, (2, 0, 0): 5}
    # a node budget that cannot pay the raise leaves the shortfall reported
    poor = replace(plan, nodes=(nodes[0], replace(nodes[1], p_max=rp.dbm_to_w(2.5)), nodes[2]))
    sp = rp.snap_plan(poor, "hm-trp")
    assert not sp.feasible and sp.raised == () and sp.levels_dbm[(1, 0, 0)] == 2
    assert any(v.startswith("(8) link 1->0") for v in sp.violations)


def test_a_short_link_at_the_radio_maximum_gives_its_shortfall_to_another_route():
    """Link 1 -> 0 planned at 19.9 dBm (its radio's maximum is 20) and tight; its interferer
    2 -> 0 rounds up from 17.1 to 20 dBm.  1 -> 0 cannot go up: the flows are routed again at
    the snapped powers, the shortfall over 1 -> 2 -> 0; without that route the plan stays
    infeasible."""
    from dataclasses import replace

    from groundstation.planner import FlowPlan, LinkPlan, check_plan, exact_link_capacities

    ch = Channel((Band(-40.0, 0.2, 3e-10),), K=1.0, interference="physical",
                 interference_scale=0.02)
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 0.3),
             Node(1, (50.0, 0.0), (50.0, 0.0), False, 0.3),
             Node(2, (-50.0, 0.0), (-50.0, 0.0), False, 0.3))
    links = (LinkPlan(1, 0, 0, rp.dbm_to_w(19.9), 0.0), LinkPlan(2, 0, 0, rp.dbm_to_w(17.1), 0.0),
             LinkPlan(1, 2, 0, rp.dbm_to_w(11.0), 0.0))
    draft = Plan(nodes, ch, links, (), 0.0, True, 1, 0.0, "x")
    c10, c20, _ = exact_link_capacities(draft).tolist()
    a1, a2 = c10, 0.8 * c20                   # 1 -> 0 tight, 2 -> 0 with room
    plan = replace(draft, links=(replace(links[0], capacity=a1), replace(links[1], capacity=a2),
                                 links[2]),
                   flows=(FlowPlan(0, {1: a1, 2: a2}, {(1, 0): a1, (2, 0): a2}),))
    assert check_plan(plan) == []
    sp = rp.snap_plan(plan, "hm-trp")
    assert sp.levels_dbm == {(1, 0, 0): 20, (2, 0, 0): 20, (1, 2, 0): 11}
    assert sp.raised == () and sp.rerouted
    assert sp.feasible and sp.violations == () and check_plan(sp.plan) == []
    r = sp.plan.flows[0].rates
    C = exact_link_capacities(sp.plan)
    assert r[1, 0] == pytest.approx(C[0], rel=1e-5)      # as much as 1 -> 0 still carries
    assert r[1, 0] + r[1, 2] == pytest.approx(a1, rel=1e-9)
    assert r[2, 0] == pytest.approx(a2 + r[1, 2], rel=1e-9)
    assert 0.4 < r[1, 2] < 0.6                            # measured 0.525 of 4.33
    # no other route: the shortfall stays, and the re-check says where
    alone = replace(plan, links=plan.links[:2])
    sp = rp.snap_plan(alone, "hm-trp")
    assert not sp.feasible and not sp.rerouted
    assert any(v.startswith("(8) link 1->0") for v in sp.violations)


# --- the floor in the plan -----------------------------------------------------------------

#: the planner's model of sitl/scenarios/fig3_shared.toml: (19) fitted at 150 m, the SiK
#: noise floor plus the SNR gap and margin, physical (22) at 1/50 (50 hopping channels)
SHARED = Channel((Band(-92.64, 0.1013, 3.98e-13),), K=2.0, interference="physical",
                 interference_scale=0.02)
FLOOR_DBM = 17.0


def _triangle(floor_w: float | None, p_max: float = 0.2) -> tuple[Plan, list]:
    """Base 0, robot 1 at 250 m (sending 1), robot 2 at 63 m between them (sending 1), every
    pair a radio link, HM-TRP radios (100 mW each, headroom for their 2 -> 5 dBm step)."""
    from groundstation.planner import Settings

    pos = {0: (0.0, 0.0), 1: (250.0, 0.0), 2: (60.0, 20.0)}
    nodes = tuple(Node(i, pos[i], pos[i], i == 0, p_max) for i in range(3))
    radio = [(0, 1), (0, 2), (1, 2)]
    st = Settings(trust_region_m=10.0, links=tuple(radio), link_p_max_w=0.1,
                  link_p_min_w=floor_w, interference_headroom=rp.level_step_ratio("hm-trp"))
    return Planner(PlanRequest(nodes, (Flow(0, {1: 1.0, 2: 1.0}),), SHARED, st)).project(), \
        radio


def test_a_plan_made_with_the_floor_snaps_without_repair():
    from groundstation.planner import check_plan

    floored, radio = _triangle(rp.dbm_to_w(FLOOR_DBM))
    assert floored.feasible and len(floored.links) == 6
    sp = rp.snap_plan(floored, "hm-trp", floor_dbm=FLOOR_DBM, links=radio)
    assert sp.feasible and check_plan(sp.plan) == []
    # nothing to repair: no link lowered or raised, no re-routing
    assert sp.lowered == () and sp.raised == () and not sp.rerouted
    assert sp.plan.floors == pytest.approx(dict.fromkeys({k[:2] for k in sp.levels_dbm},
                                                         rp.dbm_to_w(FLOOR_DBM)))
    assert min(sp.levels_dbm.values()) == FLOOR_DBM
    # the same plan made without the floor: the floor added at snapping takes capacity from
    # the planned links, and only re-routing within the snapped capacities saves it
    plain, _ = _triangle(None)
    assert plain.feasible and len(plain.links) == 3
    late = rp.snap_plan(plain, "hm-trp", floor_dbm=FLOOR_DBM, links=radio)
    assert late.rerouted and late.plan.flows[0].rates != plain.flows[0].rates


def test_the_plans_floors_stand_and_yield_only_to_the_budget_repair():
    from dataclasses import replace

    from groundstation.planner import check_plan

    floored, radio = _triangle(rp.dbm_to_w(FLOOR_DBM))
    # a node floor the plan lowered (to 14 dBm) is not raised back to floor_dbm
    low = rp.dbm_to_w(14.0)
    plan = replace(floored, floors={**floored.floors, (2, 1): low}, links=tuple(
        replace(lk, power_w=low) if (lk.src, lk.dst) == (2, 1) else lk for lk in floored.links))
    assert check_plan(plan) == []
    sp = rp.snap_plan(plan, "hm-trp", floor_dbm=FLOOR_DBM, links=radio)
    assert sp.levels_dbm[2, 1, 0] == 14 and sp.plan.floors[2, 1] == low and sp.feasible
    # floor_dbm on a radio link the plan has no floor for: added, and verified
    sp = rp.snap_plan(replace(plan, floors={}, links=tuple(
        lk for lk in plan.links if (lk.src, lk.dst) != (0, 2))), "hm-trp",
        floor_dbm=FLOOR_DBM, links=radio)
    assert sp.levels_dbm[0, 2, 0] == 17 and sp.plan.floors[0, 2] == rp.dbm_to_w(FLOOR_DBM)
    # a budget that cannot pay the floor's levels lowers a link below it: the floor yields
    # there (and the re-check holds the rest to theirs)
    poor = replace(floored, nodes=tuple(replace(nd, p_max=0.09) if nd.id == 0 else nd
                                        for nd in floored.nodes))
    sp = rp.snap_plan(poor, "hm-trp", floor_dbm=FLOOR_DBM, links=radio)
    assert len(sp.lowered) == 1 and sp.lowered[0][0] == 0
    (k,) = sp.lowered
    assert sp.levels_dbm[k] == 14 and sp.plan.floors[k[:2]] == rp.dbm_to_w(14.0)
    assert not any(v.startswith("floor") for v in sp.violations)


def test_dropping_the_floor_puts_idle_links_at_the_lowest_level():
    from groundstation.planner import check_plan

    floored, _ = _triangle(rp.dbm_to_w(FLOOR_DBM))
    bare = rp.drop_floors(floored)
    assert bare.floors == {} and len(bare.links) == len(floored.links)
    idle = {(lk.src, lk.dst) for lk in floored.links if lk.capacity == 0.0}
    assert len(idle) == 3 and all(lk.power_w == 0.0 for lk in bare.links
                                  if (lk.src, lk.dst) in idle)
    sp = rp.snap_plan(bare, "hm-trp")
    assert sp.feasible and check_plan(sp.plan) == []
    assert {k[:2]: lv for k, lv in sp.levels_dbm.items() if k[:2] in idle} == dict.fromkeys(
        idle, 1)
