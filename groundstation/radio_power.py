"""The planner's powers as SiK radios take them, and the re-check of the snapped plan.

A SiK radio sets its transmit power with ``ATS4=<dBm>`` from its board's table (SiK
``radio.c``): 1, 2, 5, 8, 11, 14, 17, 20 dBm on HM-TRP/RF50/3DR boards; 17, 20, 27, 29, 30 on
the RFD900; even steps 0-30 dBm on the RFD900A/X (their power is calibrated). A request between
levels gets the next level up (capped at the board's maximum; the RFD900A/X round down to an
even value). Each neighbour link has its own
radio pair here, so a link's power is its transmitting radio's ATS4.

The planner's powers are continuous. Before a plan goes out, :func:`snap_plan` replaces each
link's power by the level its radio will really use, rounding up (a link keeps at least the
signal it was planned with); a link planned at zero power is set to the board's lowest level,
because the radio stays on for control traffic and so keeps interfering. Rounding up can break
a power budget (10) or, through interference, another link's capacity (8): where a node's
budget breaks, its links are lowered to the level below, largest first, until the budget
holds. Where a capacity then falls short (the planner's powers are the least that give every
link its capacity, so an interferer rounded up by more than its victim takes some of it), the
short links are raised one level at a time, each only while its node's budget allows, until
none is short or none can go up (powers only rise, so this ends; it is the discrete form of
the least-power fixed point). A link still short (already at its radio's maximum, or its node's
budget spent) gives its shortfall to other routes: the flows are routed again, as close to the
plan's rates as possible (least total change, a linear program), within the exact capacities
(21)-(22) of the snapped powers; the powers and positions stay. The snapped plan is then
re-checked with :func:`groundstation.planner.check_plan` from positions and powers alone; it
is feasible only if the original was and nothing is violated.

Control traffic (heartbeats, positions, Floodmin, the plans themselves) crosses every radio
link, whether the plan routes data over it or not, and the lowest level leaves a long link
deaf. ``floor_dbm`` with ``links`` (the radio links, undirected pairs of node ids) sets every
direction of every radio link (on every band) to at least that level, adding the links the
plan left out (carrying no flow, capacity 0), before budgets are repaired and the plan
re-checked. A plan made with the floor (``groundstation.planner.Settings.link_p_min_w``)
carries it (``Plan.floors``) and already has every radio link at it, its interference
accounted for, so only the rounding of the planned links is left to repair here; a floor added
to a plan made without it takes capacity from the planned links, which the re-check may then
find short. The snapped plan's floors are the plan's (which already yielded to the budgets)
and ``floor_dbm``'s on the radio links the plan has none for, lowered where the budget repair
lowered a link below them (the floor yields to the budget, as in the planner); the re-check
verifies them. :func:`drop_floors` is the last resort when a plan does not hold with its
floors: links that carry nothing go to the board's lowest level.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np
from scipy.optimize import linprog

from onboard.sik_boards import board_levels

from .planner import (
    FlowPlan,
    LinkPlan,
    Plan,
    capacity_reference,
    check_plan,
    exact_link_capacities,
)

#: rerouted links keep this fraction of their exact capacity unused, so that the linear
#: program's tolerance (1e-7 absolute) cannot put a rate above it in the exact re-check
_REROUTE_SHRINK = 1e-6

def dbm_to_w(dbm: float) -> float:
    """dBm -> W."""
    return 10.0 ** (dbm / 10.0) / 1000.0


def w_to_dbm(w: float) -> float:
    """W -> dBm (-inf for zero)."""
    return 10.0 * math.log10(w * 1000.0) if w > 0 else -math.inf


def radio_level(board: str, requested_dbm: float) -> int:
    """The level a SiK radio on ``board`` sets for ``ATS4=requested_dbm``: the next level up
    from its table (capped); the calibrated RFD900A/X take even values, rounding down."""
    levels = board_levels(board)
    if levels == tuple(range(0, 31, 2)):
        return int(min(max(int(requested_dbm), 0), 30) // 2 * 2)
    return next((lv for lv in levels if requested_dbm <= lv), levels[-1])


def level_up(board: str, dbm: float) -> int:
    """The lowest level of ``board`` at or above ``dbm`` (its maximum if none): sent as ATS4,
    a radio keeps a level exactly."""
    levels = board_levels(board)
    return next((lv for lv in levels if dbm <= lv + 1e-9), levels[-1])


def level_below(board: str, level: int) -> int | None:
    """The next lower level, or None at the lowest."""
    lower = [lv for lv in board_levels(board) if lv < level]
    return lower[-1] if lower else None


def level_above(board: str, level: int) -> int | None:
    """The next higher level, or None at the highest."""
    return next((lv for lv in board_levels(board) if lv > level), None)


def level_step_ratio(board: str) -> float:
    """The largest power ratio between two neighbouring levels of ``board`` (hm-trp: 2 to
    5 dBm, 2.0): the most a request at or above the lowest level is raised by rounding up."""
    lv = board_levels(board)
    return max(dbm_to_w(b) / dbm_to_w(a) for a, b in pairwise(lv))


@dataclass(frozen=True)
class SnappedPlan:
    """A plan with SiK power levels: what to send, and what the re-check found."""

    plan: Plan                                   # powers = the levels, in W
    levels_dbm: dict[tuple[int, int, int], int]  # (src, dst, band) -> ATS4 value
    lowered: tuple[tuple[int, int, int], ...]    # links set below their planned power
    violations: tuple[str, ...]
    #: links raised above their rounded-up level to win back capacity lost to interference
    raised: tuple[tuple[int, int, int], ...] = ()
    #: the flows were routed again within the snapped powers' capacities
    rerouted: bool = False

    @property
    def feasible(self) -> bool:
        """The snapped plan may be sent."""
        return self.plan.feasible


def snap_plan(plan: Plan, board: str | Mapping[int, str] = "hm-trp",
              tol: float = 1e-7, floor_dbm: float | None = None,
              links: Sequence[tuple[int, int]] | None = None) -> SnappedPlan:
    """``plan`` with every link at its SiK level, re-checked (see the module docstring).

    ``board``: one board for every node, or per transmitting node id; ``floor_dbm`` and
    ``links``: the control-traffic floor on every radio link.
    """
    def board_of(node: int) -> str:
        return board if isinstance(board, str) else board[node]

    p_max = {nd.id: nd.p_max for nd in plan.nodes}
    present = {nd.id for nd in plan.nodes}
    # floors per directed pair, W: the plan's own (they already yielded to its budgets), and
    # floor_dbm's on the radio links it has none for
    floors = {pq: f for pq, f in plan.floors.items() if set(pq) <= present}
    if floor_dbm is not None:
        pairs = {(lk.src, lk.dst) for lk in plan.links} if links is None else {
            (i, j) for a, b in links for i, j in ((a, b), (b, a)) if {i, j} <= present}
        for pq in pairs - set(floors):
            floors[pq] = dbm_to_w(floor_dbm)
    if floors:
        have = {(lk.src, lk.dst, lk.band) for lk in plan.links}
        extra = [LinkPlan(i, j, b, 0.0, 0.0) for (i, j) in sorted(floors)
                 for b in range(len(plan.channel.bands)) if (i, j, b) not in have]
        plan = replace(plan, links=(*plan.links, *extra))
    key = [(lk.src, lk.dst, lk.band) for lk in plan.links]
    lv = {k: level_up(board_of(k[0]), w_to_dbm(lk.power_w))
          for k, lk in zip(key, plan.links, strict=True)}
    for k in key:
        if k[:2] in floors:
            lv[k] = max(lv[k], level_up(board_of(k[0]), w_to_dbm(floors[k[:2]])))
    lowered: list[tuple[int, int, int]] = []
    for node, budget in p_max.items():
        mine = sorted((k for k in key if k[0] == node), key=lambda k: -lv[k])
        while sum(dbm_to_w(lv[k]) for k in mine) > budget * (1 + tol):
            # lower the strongest link that can still go down; give up when none can
            down = next(((k, b) for k in mine
                         if (b := level_below(board_of(node), lv[k])) is not None), None)
            if down is None:
                break
            lv[down[0]] = down[1]
            if down[0] not in lowered:
                lowered.append(down[0])
            mine.sort(key=lambda k: -lv[k])

    # the floor yields to the budget repair
    for k in lowered:
        if k[:2] in floors:
            floors[k[:2]] = min(floors[k[:2]], dbm_to_w(lv[k]))

    def at_levels() -> Plan:
        return replace(plan, floors=floors,
                       links=tuple(replace(lk, power_w=dbm_to_w(lv[k]))
                                   for k, lk in zip(key, plan.links, strict=True)))

    snapped = at_levels()
    raised: list[tuple[int, int, int]] = []
    cap = [lk.capacity for lk in plan.links]
    slack = tol * capacity_reference(plan)
    # each round raises at least one link by one level: at most as many rounds as levels
    for _ in range(sum(len(board_levels(board_of(k[0]))) for k in key) + 1):
        C = exact_link_capacities(snapped)
        short = [k for k, c, cc in zip(key, cap, C.tolist(), strict=True)
                 if c > cc * (1 + tol) + slack]
        up = False
        for k in short:
            nxt = level_above(board_of(k[0]), lv[k])
            if nxt is None:
                continue
            used = sum(dbm_to_w(lv[m]) for m in key if m[0] == k[0])
            if used - dbm_to_w(lv[k]) + dbm_to_w(nxt) <= p_max[k[0]] * (1 + tol):
                lv[k], up = nxt, True
                if k not in raised:
                    raised.append(k)
        if not up:
            break
        snapped = at_levels()
    rerouted = False
    if short and plan.feasible:
        again = reroute(snapped)
        if again is not None:
            snapped, rerouted = again, True
    violations = check_plan(snapped, tol=tol)
    snapped = replace(snapped, feasible=plan.feasible and not violations,
                      violations=tuple(violations) or plan.violations)
    return SnappedPlan(snapped, lv, tuple(lowered), tuple(violations), tuple(raised), rerouted)


def drop_floors(plan: Plan) -> Plan:
    """``plan`` without its control-traffic floors: the links that carry nothing (capacity 0)
    at zero power, so that :func:`snap_plan` puts their radios at the board's lowest level (in
    the plan and its re-check, rather than left at whatever they last had); the others keep
    their powers.  Lowering interferers only raises the other links' capacities."""
    return replace(plan, floors={}, links=tuple(
        replace(lk, power_w=0.0) if lk.capacity <= 0.0 else lk for lk in plan.links))


def reroute(plan: Plan) -> Plan | None:
    """``plan`` with its flows routed again within the exact capacities of its powers.

    Over the plan's links (either band), rates ``r^phi_ij >= 0`` with flow balance (11) at
    every node but each flow's destination (which a flow never leaves) and ``sum_phi r_ij <=
    sum_b C^b_ij`` (9)+(12) at the exact (21)-(22) capacities of the plan's powers (less
    ``_REROUTE_SHRINK``), the least sum of ``|r - r_planned|``; each link's capacity becomes
    what its rates use, split over the bands in proportion to their capacities.  None if the
    demands do not fit.
    """
    C = exact_link_capacities(plan)
    pairs = sorted({(lk.src, lk.dst) for lk in plan.links})
    pidx = {pq: k for k, pq in enumerate(pairs)}
    cap = np.zeros(len(pairs))
    for lk, c in zip(plan.links, C.tolist(), strict=True):
        cap[pidx[lk.src, lk.dst]] += c * (1.0 - _REROUTE_SHRINK)
    F, P = len(plan.flows), len(pairs)
    ids = [nd.id for nd in plan.nodes]
    # variables: r (F x P), then u >= |r - r0| (F x P)
    n = 2 * F * P
    r0 = np.array([[f.rates.get(pq, 0.0) for pq in pairs] for f in plan.flows]).reshape(-1)
    eye = np.eye(F * P)
    a_ub = [np.hstack([eye, -eye]), np.hstack([-eye, -eye])]
    b_ub = [r0, -r0]
    share = np.zeros((P, n))
    for phi in range(F):
        share[np.arange(P), phi * P + np.arange(P)] = 1.0
    a_ub.append(share)
    b_ub.append(cap)
    a_eq, b_eq = [], []
    bounds = [(0.0, None)] * n
    for phi, f in enumerate(plan.flows):
        for p, (i, _) in enumerate(pairs):
            if i == f.dest:
                bounds[phi * P + p] = (0.0, 0.0)
        for i in ids:
            if i == f.dest:
                continue
            row = np.zeros(n)
            for p, (a, b) in enumerate(pairs):
                row[phi * P + p] += (a == i) - (b == i)
            a_eq.append(row)
            b_eq.append(f.demand.get(i, 0.0))
    # least total change; a tiny weight on the total rate removes circulations
    cost = np.r_[np.full(F * P, 1e-6), np.ones(F * P)]
    res = linprog(cost, A_ub=np.vstack(a_ub), b_ub=np.concatenate(b_ub),
                  A_eq=np.array(a_eq) if a_eq else None, b_eq=np.array(b_eq) if b_eq else None,
                  bounds=bounds, method="highs")
    if res.status != 0:
        return None
    r = np.maximum(res.x[:F * P].reshape(F, P), 0.0)
    r[r < 1e-12] = 0.0
    flows = tuple(FlowPlan(f.dest, dict(f.demand),
                           {pq: float(r[phi, p]) for p, pq in enumerate(pairs) if r[phi, p] > 0})
                  for phi, f in enumerate(plan.flows))
    used = r.sum(axis=0)
    total = np.zeros(P)
    for lk, c in zip(plan.links, C.tolist(), strict=True):
        total[pidx[lk.src, lk.dst]] += c
    links = tuple(replace(lk, capacity=float(used[pidx[lk.src, lk.dst]] * c
                                             / total[pidx[lk.src, lk.dst]]))
                  if total[pidx[lk.src, lk.dst]] > 0 else replace(lk, capacity=0.0)
                  for lk, c in zip(plan.links, C.tolist(), strict=True))
    return replace(plan, links=links, flows=flows)
