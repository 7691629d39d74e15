"""The projection step of the ground station's planner loop, as functions of its inputs.

:meth:`groundstation.service.GroundStation.run` projects period ``k`` (25) with these, in order:

* the inputs (:func:`projection_inputs`, :func:`included_flows`): reported agents from their
  positions to their targets, alive ones that did not report held (position = target = the
  last reported or planned position, whichever is newer), fixed nodes at the request's
  positions; the demands of the nodes left out are removed (a flow to a left-out destination
  is dropped).
* the control-traffic floor (``min_level_dbm``, :func:`floor_request`): every direction of
  every radio link carries heartbeats, positions, Floodmin and the plans, so the projection is
  made with that level's power as the planner's floor (``Settings.link_p_min_w``, yielding to
  the budgets): the plan holds with every radio link at least there, their interference
  counted, and snapping has only the rounding of the planned links to repair.
* snapping (:func:`snap_with_floor`): the plan at the SiK levels
  (:func:`groundstation.radio_power.snap_plan`).  If the snapped plan still fails the
  re-check, the floor is dropped (:func:`groundstation.radio_power.drop_floors`: links that
  carry nothing at the board's lowest level) and the plan snapped and checked again; the
  station counts that (``floor_dropped``), logs it, and the period's record says it
  (``floor``).
* the messages (:func:`plan_msgs`, :func:`hold_msgs`): a feasible snapped plan gives each agent
  its ``PLAN`` (waypoint, ATS4 level per outgoing planned link) and one ``ROUTE`` per flow
  (its outgoing planned rates; empty when it carries nothing of the flow); an infeasible
  projection gives each agent ``PLAN(feasible=False)`` at its current position (hold) with
  the plan in force's powers and routes.
* the record (:func:`new_record`, :func:`fill_record`; keys :data:`RECORD_KEYS`), and why a
  projection is not sent (:func:`why_not_sent`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Container, Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

from onboard.protocol import Plan, Route, XHat

from .planner import Flow, Node, PlanRequest, link_mask
from .radio_power import SnappedPlan, dbm_to_w, drop_floors, level_below, level_up, snap_plan

RECORD_KEYS = ("period", "requested_t", "sent_t", "agents_reported", "agents_lost", "feasible",
               "snapped_feasible", "objective", "iterations", "solve_s", "solver_s",
               "compile_s", "start", "unmet", "acks", "retries", "ack_latency_s", "flows",
               "floor", "floor_lowered")

XY = tuple[float, float]


# -- the inputs ---------------------------------------------------------------------------------
def projection_inputs(nodes: Iterable[Node], table: Mapping[int, XHat],
                      estimates: Mapping[int, XY | None]) -> tuple[dict[int, XY], dict[int, XY]]:
    """Each included node's position and target: fixed nodes where the request puts them,
    reported agents from their ``XHAT`` (``table``), the others held at their estimate (the
    request's position if there is none)."""
    positions: dict[int, XY] = {}
    targets: dict[int, XY] = {}
    for nd in nodes:
        if nd.fixed:
            positions[nd.id] = targets[nd.id] = nd.position
        elif nd.id in table:
            x = table[nd.id]
            positions[nd.id], targets[nd.id] = (x.east, x.north), (x.east_hat, x.north_hat)
        else:
            est = estimates[nd.id]
            positions[nd.id] = targets[nd.id] = est if est is not None else nd.position
    return positions, targets


def included_flows(flows: Iterable[Flow], included: Container[int]) -> list[Flow]:
    """The flows among the ``included`` nodes: each with the demands of its included nodes,
    none to a destination left out or with no demand left."""
    out = []
    for f in flows:
        demand = {i: a for i, a in f.demand.items() if i in included}
        if f.dest in included and demand:
            out.append(Flow(f.dest, demand))
    return out


# -- the floor and the SiK levels ---------------------------------------------------------------
def floor_request(req: PlanRequest, board: str,
                  min_level_dbm: float) -> tuple[PlanRequest, tuple[int, ...]]:
    """``req`` with ``min_level_dbm`` as the planner's floor, at the power of the level the
    radios really set, and the nodes whose floor is lowered: a node whose budget cannot hold
    that level on all its radio links (every band) gets the highest level it can
    (``Settings.node_p_min_w``), as the budget repair of :func:`snap_plan` would lower it, so
    that the planned floors are levels."""
    st = req.settings
    top = level_up(board, min_level_dbm)
    bands = len(req.channel.bands)
    radio = link_mask(req.nodes, st.links)
    per = dict(st.node_p_min_w or ())
    lowered = []
    for k, nd in enumerate(req.nodes):
        n_links = bands * (int(radio[k].sum()) - int(radio[k, k]))
        lv = top
        while n_links * dbm_to_w(lv) > nd.p_max and (b := level_below(board, lv)) \
                is not None:
            lv = b
        if lv < top:
            lowered.append(nd.id)
            per[nd.id] = min(per.get(nd.id, math.inf), dbm_to_w(lv))
    return replace(req, settings=replace(
        st, link_p_min_w=max(dbm_to_w(top), st.link_p_min_w or 0.0),
        node_p_min_w=tuple(per.items()) or None)), tuple(lowered)


def snap_with_floor(plan: Any, board: str, floor_dbm: float | None,
                    links: Any = None, on_drop: Callable[[SnappedPlan], None] | None = None,
                    ) -> tuple[SnappedPlan, str | None]:
    """The plan at the SiK levels with the floor (``"kept"``), or, if that fails the
    re-check, without it (``"dropped"``; ``on_drop`` is first given the failed snap); None
    without a floor or for an infeasible plan (snapped once, with the floor)."""
    snapped = snap_plan(plan, board, floor_dbm=floor_dbm, links=links)
    if floor_dbm is None or not plan.feasible:
        return snapped, None
    if snapped.feasible:
        return snapped, "kept"
    if on_drop is not None:
        on_drop(snapped)
    return snap_plan(drop_floors(plan), board), "dropped"


# -- the messages -------------------------------------------------------------------------------
def link_powers(snapped: SnappedPlan | None, i: int) -> tuple[tuple[int, float], ...]:
    """Node ``i``'s level (dBm) per outgoing planned link; none without a plan."""
    if snapped is None:
        return ()
    # one radio pair per link: with several bands, a link's radio takes the highest level
    lv: dict[int, int] = {}
    for (src, dst, _band), level in snapped.levels_dbm.items():
        if src == i:
            lv[dst] = max(level, lv.get(dst, level))
    return tuple((j, float(v)) for j, v in sorted(lv.items()))


def routes(k: int, snapped: SnappedPlan | None, i: int, dests: Iterable[int]) -> list[Route]:
    """Node ``i``'s ``ROUTE`` per destination: its outgoing planned rates of that flow."""
    rates = {} if snapped is None else {f.dest: f.rates for f in snapped.plan.flows}
    return [Route(k, i, dest, tuple((j, float(r)) for (s, j), r in
                                    sorted(rates.get(dest, {}).items())
                                    if s == i and r > 0))
            for dest in dests]


def agent_msgs(k: int, i: int, feasible: bool, xy: XY, snapped: SnappedPlan | None,
               dests: Iterable[int]) -> list[Any]:
    """Agent ``i``'s messages of period ``k``: its ``PLAN`` to ``xy`` with the powers of
    ``snapped``, then its ``ROUTE`` s (ProtocolError for what a message cannot carry)."""
    return [Plan(k, i, feasible, xy[0], xy[1], link_powers(snapped, i)),
            *routes(k, snapped, i, dests)]


def plan_msgs(k: int, snapped: SnappedPlan, agents: Container[int],
              dests: Iterable[int]) -> dict[int, list[Any]]:
    """Each agent's messages of a feasible snapped plan: to its waypoint, with its powers and
    routes."""
    return {nd.id: agent_msgs(k, nd.id, True, nd.position, snapped, dests)
            for nd in snapped.plan.nodes if nd.id in agents}


def hold_msgs(k: int, nodes: Iterable[Node], positions: Mapping[int, XY],
              in_force: SnappedPlan | None, agents: Container[int],
              dests: Iterable[int]) -> dict[int, list[Any]]:
    """Each included agent's messages of an infeasible projection: hold at its current
    position, with the plan in force's powers and routes."""
    return {nd.id: agent_msgs(k, nd.id, False, positions[nd.id], in_force, dests)
            for nd in nodes if nd.id in agents}


# -- the record ---------------------------------------------------------------------------------
def new_record(k: int, now: float, reported: list[int], lost: list[int],
               flows: Sequence[Flow]) -> dict[str, Any]:
    """Period ``k``'s record (keys :data:`RECORD_KEYS`) as it stands before the solve."""
    return {
        "period": k, "requested_t": now, "sent_t": None,
        "agents_reported": reported, "agents_lost": lost,
        "feasible": False, "snapped_feasible": False, "objective": None, "iterations": 0,
        "solve_s": 0.0, "solver_s": 0.0, "compile_s": 0.0, "start": "", "unmet": [],
        "acks": {}, "retries": 0, "ack_latency_s": None,
        "flows": [{"dest": f.dest, "demand": float(sum(f.demand.values())),
                   "planned_in": 0.0} for f in flows],
        "floor": None, "floor_lowered": []}


def fill_record(record: dict[str, Any], plan: Any, snapped: SnappedPlan,
                flows: Sequence[Flow]) -> None:
    """What the solve and the snap give to the record: feasibility, objective, solver
    figures, unmet demand, and each flow's planned rate into its destination."""
    rates = {f.dest: f.rates for f in snapped.plan.flows}
    record.update(
        feasible=bool(plan.feasible), snapped_feasible=bool(snapped.feasible),
        objective=_finite_or_none(plan.objective), iterations=int(plan.iterations),
        solver_s=float(plan.solver_s), compile_s=float(plan.compile_s),
        start=plan.start,
        unmet=[{"dest": flows[phi].dest, "node": i, "rate": float(s)}
               for (phi, i), s in sorted(plan.unmet.items())])
    for fr in record["flows"]:
        fr["planned_in"] = float(sum(r for (_, j), r in rates.get(fr["dest"], {}).items()
                                     if j == fr["dest"]))


def why_not_sent(plan: Any, snapped: SnappedPlan | None) -> str:
    """A short reason for a projection that is not sent."""
    if plan is None or snapped is None:
        return "solver error"
    if plan.unmet:
        return "unmet demand " + ", ".join(f"flow {phi} node {i}: {s:.3g}"
                                           for (phi, i), s in sorted(plan.unmet.items()))
    if snapped.violations or plan.violations:
        return "; ".join((snapped.violations or plan.violations)[:3])
    if snapped.feasible:
        return "not sendable"
    return "infeasible"


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None
