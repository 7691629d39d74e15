"""SiK power levels for the planner's powers, and the re-check of the snapped plan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation import radio_power as rp
from groundstation.planner import Band, Channel, Flow, Node, Plan, Planner, PlanRequest
from radio_sim.sik import BOARD_TX_POWER_LEVELS, snap_tx_power


def test_levels_are_the_radios():
    # groundstation may not import the emulation: its copy of the table must agree with it
    assert rp.SIK_TX_POWER_LEVELS_DBM == BOARD_TX_POWER_LEVELS
    for board in BOARD_TX_POWER_LEVELS:
        for req in np.arange(-5.0, 33.0, 0.5):
            assert rp.radio_level(board, req) == snap_tx_power(board, req), (board, req)
        for lv in BOARD_TX_POWER_LEVELS[board]:   # a level sent as ATS4 is kept exactly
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
    assert lv in rp.SIK_TX_POWER_LEVELS_DBM["hm-trp"]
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
    levels = set(rp.SIK_TX_POWER_LEVELS_DBM["rfd900x"])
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
