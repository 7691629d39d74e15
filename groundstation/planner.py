"""The projection (25): targets ``x_hat`` onto the end-to-end rate constraints (8)-(12), by
sequential convex approximation; the driver that runs it.

The parts, one module each (every name below is importable from here as well):

* ``planner_model``: nodes, flows, the channel of Section V, the settings and the plan;
* ``planner_check``: the exact channel (19), (21), (22), least powers, floors, the re-check;
* ``planner_sub``: the candidate links and the DPP subproblem (30);
* ``planner_start``: the split and routed starting points;
* this module: :class:`Planner`, which runs the SCA from its starts and keeps the last
  feasible plan.

The SCA loop
------------
The next linearisation point is not the solver's ``c`` but the capacity the solved powers
support in the model (:meth:`Subproblem.supported_capacity`, >= ``c``): a link that carries
nothing in one iteration comes back with ``c = 0`` although its power is still there, and
fixing it to zero then would freeze the routing after one iteration.  The solved point is
feasible for the next subproblem, so the objective only rises when links are fixed to zero.
Links whose supported capacity falls below ``zero_capacity`` times the largest demand are
fixed to zero for the rest of the projection (the approximation is not valid at ``c~ = 0``):
parameters switch them off (their exponential terms are multiplied by 0, their variables held
in narrow boxes), so the problem structure never changes.  Stopping rule: change of the
subproblem objective below ``tolerance`` times max(|objective|, 1e-4), or ``max_iterations``.
Then up to two polishing re-solves fix to zero the links that carry less than 1% of the largest
demand (the interior point leaves such trickles of split flow), each kept only if the
objective does not get worse.

Starts (``Settings.start``).  The high-SINR problem (``C ~ K ln SINR``: ``alpha = 1``,
``beta = eta``, and ``I - S`` instead of ``I``) is the paper's start, used where it meets every
demand; with every candidate link on it asks SINR >= 1 of every link, which needs at most one
link per band under the printed (22) and a matching physically
(:meth:`Subproblem.high_sinr_possible`), so elsewhere it is not even tried.  ``split``
(docs/design.md, "The planner's start"): the current positions, each node's ``p_max`` split evenly
over its links, at their exact capacities (a feasible linearisation point).  ``route``: each demand
routed evenly over three shortest-path routings at the least powers that carry it, a start that
meets every demand (:func:`route_powers`); links off those paths start switched off, so the routing
can only shrink.  ``auto``: high-SINR where possible, else in a later projection of the same
candidate-link structure the last SCA iterate before pruning (warm start, if it lies in the new
trust region; links only drop out of a warm start, so every ``_WARM_RUN``-th projection starts
afresh), else ``split``, and ``route`` as well only if ``split`` leaves demand unmet (the better
result is kept).  Demands are elastic (``a_i - s_i``, ``s_i >= 0`` penalised), so every
subproblem is feasible from any of these; slack left at convergence is unmet demand.

After the last subproblem powers are tightened: first (30)'s relaxation (``p = e^{q~ + c2 d}``),
then, at the planned positions, to the componentwise least powers that give every link exactly
the capacity its flows use (the linear system of SINR targets; it exists because the solution
is a feasible point and it is below it, so budgets (10) still hold; with floors, the least
fixed point above them).  Links that carry nothing are switched off, floored ones kept at their
floor.  Finally every constraint is re-checked numerically with the exact (19), (21), (22)
(:func:`check_plan`); a plan is ``feasible`` only if that check passes and no demand is unmet.
:class:`Planner` keeps :attr:`Planner.last_feasible`; callers apply that, never an infeasible
projection.

Each candidate-link structure's subproblem is compiled once and cached; a structure that covers
a later candidate set is reused with its other links switched off (:meth:`Planner._structure`).
:mod:`groundstation.nlp_baseline` solves the same (25) with SLSQP, for comparison.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np

from .planner_check import (
    _least_powers,
    capacity_reference,
    check_plan,
    exact_capacities,
    exact_link_capacities,
    link_floors,
)
from .planner_model import (
    CANDIDATE_RULES,
    DB_TO_NEPER,
    FORMULATIONS,
    INTERFERENCE_MODELS,
    STARTS,
    Band,
    Channel,
    Flow,
    FlowPlan,
    LinkPlan,
    Node,
    Plan,
    PlanRequest,
    Settings,
    link_mask,
)
from .planner_start import _fit_floors, route_powers, split_powers
from .planner_sub import _W_RATE, SOLVER, Subproblem, band_links, candidate_pairs

__all__ = [
    "CANDIDATE_RULES",
    "DB_TO_NEPER",
    "FORMULATIONS",
    "INTERFERENCE_MODELS",
    "SOLVER",
    "STARTS",
    "Band",
    "Channel",
    "Flow",
    "FlowPlan",
    "LinkPlan",
    "Node",
    "Plan",
    "PlanRequest",
    "Planner",
    "Settings",
    "StartPoint",
    "Subproblem",
    "band_links",
    "candidate_pairs",
    "capacity_reference",
    "check_plan",
    "exact_capacities",
    "exact_link_capacities",
    "link_floors",
    "link_mask",
    "plan_once",
    "route_powers",
    "split_powers",
]

#: after convergence, links carrying less than this fraction of the largest demand are pruned
#: (a re-solve per round)
_PRUNE = 1e-2
_PRUNE_ROUNDS = 2
#: the stopping rule's change is relative to max(|objective|, this), in normalised units
_TOL_FLOOR = 1e-4
#: a warm start can only drop links (those fixed to zero stay so); every this many warm
#: projections of a structure the next one starts from the split start again
_WARM_RUN = 10


@dataclass
class _Iterate:
    x: np.ndarray
    qt: np.ndarray
    pt: np.ndarray
    c: np.ndarray
    r: np.ndarray
    s: np.ndarray
    value: float
    cs: np.ndarray                   # the next linearisation point (supported capacity)


@dataclass
class StartPoint:
    """Where a projection's SCA started (:attr:`Planner.last_start`), enough to start another
    solver there: the projection's nodes (current positions, targets x_hat), flows and candidate
    pairs (node indices); positions (node order), powers (W) and capacities per band-link
    ``e = b * P + p``, per-flow rates per pair."""

    name: str                        # "high_sinr", "previous", "route" or "split"
    nodes: tuple[Node, ...]
    flows: tuple[Flow, ...]
    pairs: list[tuple[int, int]]
    x: np.ndarray
    power: np.ndarray
    capacity: np.ndarray
    rates: np.ndarray



class Planner:
    """Repeated projections (25) for one team; keeps the last feasible plan.

    ``project()`` always returns the new projection.  If it is infeasible (a demand cannot be
    met within the trust region, or the exact re-check fails) it says so (``feasible`` false,
    ``unmet``, ``violations``) and :attr:`last_feasible` is left unchanged: that is the plan a
    caller applies.  Subproblems are cached per candidate-link structure and re-solved with new
    parameter values (DPP), so only the first projection of a structure compiles.
    :attr:`last_start` is the point the last projection's kept SCA run started from,
    :attr:`last_starts` every start it tried.
    """

    def __init__(self, request: PlanRequest, vectorised: bool = True) -> None:
        self.request = request
        self.vectorised = vectorised
        self.last_feasible: Plan | None = None
        self.last_start: StartPoint | None = None
        self.last_starts: list[StartPoint] = []
        self.cache: dict[tuple, Subproblem] = {}
        # per structure: the last projection's final iterate, for the warm start, and how many
        # projections in a row started from it
        self._warm: dict[tuple, _Iterate] = {}
        self._warm_run: dict[tuple, int] = {}
        ch = request.channel
        #: the channel the projection is solved with: the request's, its interference scale
        #: times the headroom (Settings.interference_headroom); plans carry the request's
        self.model = replace(ch, interference_scale=min(
            1.0, ch.interference_scale * request.settings.interference_headroom))
        ids = [nd.id for nd in request.nodes]
        if len(set(ids)) != len(ids):
            raise ValueError("node ids must be unique")
        link_mask(request.nodes, request.settings.links)
        self._check_flows(request.flows)
        #: control-traffic floors by node-index pair (Settings.link_p_min_w, link_floors)
        self.floors, self.floor_lowered = link_floors(request.nodes, request.settings,
                                                      len(ch.bands))
        self._floors_by_id = {(ids[i], ids[j]): f for (i, j), f in self.floors.items()}
        #: radio links under Settings.link_range_m, node-index pairs (i < j)
        self.ranged: list[tuple[int, int]] = []
        if request.settings.link_range_m is not None:
            m = link_mask(request.nodes, request.settings.links)
            m = m | m.T
            self.ranged = [(i, j) for i in range(len(ids)) for j in range(i + 1, len(ids))
                           if m[i, j]]
        self._ranges_by_id: dict[tuple[int, int], float] = {}

    def _check_flows(self, flows: Sequence[Flow]) -> None:
        ids = [nd.id for nd in self.request.nodes]
        for f in flows:
            if f.dest not in ids or any(i not in ids for i in f.demand):
                raise ValueError(f"flow to {f.dest}: unknown node")
            if f.dest in f.demand or any(a < 0 for a in f.demand.values()):
                raise ValueError(f"flow to {f.dest}: demands are a_i >= 0 of its sources")

    @staticmethod
    def _key(pairs: Sequence[tuple[int, int]], flows: Sequence[Flow]) -> tuple:
        return (tuple(pairs), tuple(f.dest for f in flows))

    def subproblem(self, pairs: Sequence[tuple[int, int]], nodes: Sequence[Node],
                   flows: Sequence[Flow] | None = None) -> Subproblem:
        """The cached subproblem of a candidate-pair structure (built on first use)."""
        flows = self.request.flows if flows is None else flows
        key = self._key(pairs, flows)
        sub = self.cache.get(key)
        if sub is None:
            sub = Subproblem(nodes, pairs, flows, self.model, self.vectorised,
                             self.request.settings.formulation,
                             self.request.settings.link_p_max_w, self.floors, self.ranged)
            self.cache[key] = sub
        return sub

    def _structure(self, cand: Sequence[tuple[int, int]], nodes: Sequence[Node],
                   flows: Sequence[Flow]) -> Subproblem:
        """A compiled subproblem whose links include ``cand``, or a new one.

        Candidate sets move as the nodes do (a link crosses the gain threshold, the spanning
        tree swaps an edge), and each new set would compile anew and lose the warm start.  A
        cached structure with every candidate link is reused, its other links switched off
        (parameters); a new one takes the union with the latest structure of these flows
        (while that adds at most a quarter and 4 links), so links that come and go stop
        recompiling.
        """
        dests = tuple(f.dest for f in flows)
        mine = [sub for k, sub in self.cache.items() if k[1] == dests]
        want = set(cand)
        for sub in reversed(mine):
            if want <= set(sub.pairs):
                return sub
        pairs = list(cand)
        if mine:
            union = sorted(want | set(mine[-1].pairs))
            if len(union) <= 1.25 * len(pairs) + 4:
                pairs = union
        return self.subproblem(pairs, nodes, flows)

    def project(self, positions: Mapping[int, Sequence[float]] | None = None,
                targets: Mapping[int, Sequence[float]] | None = None,
                flows: Sequence[Flow] | None = None) -> Plan:
        """Project ``targets`` from ``positions`` (current), for ``flows``.

        Each defaults to the request's.  New positions, targets and demand values only set
        parameters of the cached subproblem; a candidate-link set that no cached structure
        covers builds a new one (:meth:`_structure`).
        """
        t_start = time.perf_counter()
        req = self.request
        if flows is not None:
            self._check_flows(flows)
            req = replace(req, flows=tuple(flows))
        st = req.settings
        nodes = tuple(replace(nd,
                              position=tuple(map(float, positions[nd.id])) if positions
                              and nd.id in positions else nd.position,
                              target=tuple(map(float, targets[nd.id])) if targets
                              and nd.id in targets else nd.target)
                      for nd in req.nodes)
        nodes = tuple(replace(nd, target=nd.position) if nd.fixed else nd for nd in nodes)
        idx = {nd.id: k for k, nd in enumerate(nodes)}
        cand = candidate_pairs(nodes, req.flows, req.channel, st)
        # floored radio links transmit whether candidates or not (e.g. out of the base
        # station); structures stay sorted, so their candidate links are in ``cand``'s order
        in_cand = set(cand)
        sub = self._structure(sorted(in_cand | set(self.floors)), nodes, req.flows)
        pairs, key = sub.pairs, self._key(sub.pairs, req.flows)
        # the structure's links that are candidates now; the others stay switched off
        allowed_pair = np.array([p in in_cand for p in pairs], bool)
        allowed = np.tile(allowed_pair, sub.B)
        compiled_before = sub.compiled
        x0 = np.array([nd.position for nd in nodes], float)
        xhat = np.array([nd.target for nd in nodes], float)
        n, F, E = len(nodes), len(req.flows), sub.E
        a = np.zeros((F, n))
        for phi, f in enumerate(req.flows):
            for i, v in f.demand.items():
                a[phi, idx[i]] = v
        a_max = float(a.max()) if a.size and a.max() > 0 else 1.0
        c_zero = st.zero_capacity * a_max
        # objective normalised so the move cost is at most ~1 within the trust region
        mob = sub.mobile
        reach = np.linalg.norm(x0[mob] - xhat[mob], axis=1) + st.trust_region_m
        scale = 1.0 / math.sqrt(max(1.0, float(np.sum(reach ** 2))))
        sub.x0.value = x0
        sub.radius.value = st.trust_region_m
        sub.xs0.value = scale * (x0[mob] - xhat[mob])
        sub.sR.value = scale * st.trust_region_m
        sub.a.value = a
        if sub.dlim is not None:
            # no radio link longer than its range, or than it is now if it already is; the
            # solver's bound a millimetre inside, so its tolerance cannot break the check
            lim = np.array([max(st.link_range_m, float(np.linalg.norm(x0[i] - x0[j])))
                            for i, j in sub.ranged])
            sub.dlim.value = np.maximum(lim - 1e-3, 0.0)
            self._ranges_by_id = {(nodes[i].id, nodes[j].id): float(v)
                                  for (i, j), v in zip(sub.ranged, lim, strict=True)}
        sub.ws.value = np.where(a > 0, st.slack_penalty / np.where(a > 0, a, 1.0), 0.0)
        sub.wr.value = _W_RATE / max(a.sum(), 1e-12)
        sub.c_max = float(max(a.sum(), 1e-12))
        solver_s = 0.0
        nsub = 0

        def run() -> tuple[str, _Iterate | None]:
            nonlocal solver_s, nsub
            status, ts = sub.solve()
            solver_s += ts
            nsub += 1
            if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                return status, None
            c = sub.c.value.copy()
            # linearise next at what the powers support (>= the solver's c; see
            # Subproblem.supported_capacity), capped like c
            cs = np.clip(np.maximum(c, sub.supported_capacity()), 0.0, sub.c_max)
            return status, _Iterate(sub.x.value.copy(), sub.qt.value.copy(),
                                    sub.pt.value.copy(), c, sub.r.value.copy(),
                                    sub.s.value.copy(), float(sub.problem.value), cs)

        def sca(it: _Iterate | None, ct: np.ndarray, x_lin: np.ndarray,
                all_on: bool) -> tuple[_Iterate | None, np.ndarray, int, _Iterate | None]:
            """(26)-(30) from linearisation point (c~, x_lin), then the pruning re-solves.

            Also returns the last iterate before pruning, with its links' supported capacities
            (0 where fixed to zero): the warm start of the next projection.  Pruned trickle
            links are no use to this plan but may be to the next one, and links only ever drop
            out of a warm start.
            """
            active = (ct > c_zero) & allowed
            # the zero-link set the current iterate was solved with (high-SINR: all allowed on)
            used_active = allowed.copy() if all_on else active.copy()
            prev = math.inf if it is None or not all_on else it.value
            iterations = 0
            for _ in range(st.max_iterations):
                sub.set_linearisation(ct, active, x_lin)
                _, new = run()
                if new is None:
                    break
                iterations += 1
                it, used_active = new, active.copy()
                ct, x_lin = it.cs, it.x
                # fixed to zero for the rest of the projection: (27) is not valid at c~ = 0
                active &= ct > c_zero
                if abs(prev - it.value) <= st.tolerance * max(abs(it.value), _TOL_FLOOR):
                    break
                prev = it.value
            unpruned = None if it is None else replace(it, cs=np.where(used_active, it.cs, 0.0))
            for _ in range(_PRUNE_ROUNDS if it is not None and iterations else 0):
                # links left carrying a negligible rate are split-off trickles of flow (the
                # interior point never quite zeroes them): fix them to zero and re-route; kept
                # only if the objective (with the unmet-demand penalty) does not get worse
                carried = np.maximum(it.r, 0.0).sum(axis=0)[sub.pair_of]
                small = used_active & (carried < _PRUNE * a_max)
                if not small.any():
                    break
                trial = used_active & ~small
                sub.set_linearisation(it.cs, trial, it.x)
                _, new = run()
                if new is None or new.value > it.value + st.tolerance * max(abs(it.value),
                                                                           _TOL_FLOOR):
                    break
                it, used_active = new, trial
                iterations += 1
            return it, used_active, iterations, unpruned

        # starting points: (name, iterate to start from, c~, x_lin, powers, rates)
        initial: Plan | None = None
        starts: list[tuple[str, _Iterate | None, np.ndarray, np.ndarray, np.ndarray,
                           np.ndarray]] = []
        if E and st.start in ("auto", "high_sinr") and sub.high_sinr_possible():
            sub.set_linearisation(np.zeros(E), allowed, x0, high_sinr=True)
            _, hs = run()
            if hs is not None and (st.start == "high_sinr" or float(
                    np.max(hs.s / np.where(a > 0, a, 1.0), initial=0.0)) <= st.feas_tol):
                initial = self._finish(sub, nodes, x0, hs, "high_sinr", 0, t_start, 0.0,
                                       nsub, allowed, req.flows, high_sinr=True)
                starts.append(("high_sinr", hs, hs.c, hs.x, np.exp(hs.pt), hs.r))
        warm = self._warm.get(key)
        if self._warm_run.get(key, 0) >= _WARM_RUN:
            warm = None
        if not starts and E and st.start == "auto" and warm is not None and np.all(
                np.linalg.norm(warm.x[mob] - x0[mob], axis=1)
                <= st.trust_region_m * (1 + 1e-6)) and np.allclose(warm.x[sub.fixed],
                                                                   x0[sub.fixed]):
            # later periods: linearise around the last projection's solution, feasible for
            # this subproblem as long as it lies inside the new trust region
            starts.append(("previous", warm, np.where(allowed, warm.cs, 0.0), warm.x,
                           np.exp(warm.pt), warm.r))

        def route_start() -> tuple | None:
            route = route_powers(nodes, cand, req.flows, self.model)
            if route is None:
                return None
            p0, r0 = np.zeros(E), np.zeros((F, sub.P))
            p0[allowed], r0[:, allowed_pair] = route
            on_path = p0 > 0
            if sub.floored.any():
                # the routed loads again at the least powers that also hold the floors
                load = np.tile(r0.sum(axis=0), sub.B) / sub.B
                gamma = np.where(on_path, np.expm1(self.model.eta * load), 0.0)
                pf = _least_powers(x0, sub.tx, sub.rx, sub.band, gamma, self.model,
                                   sub.floor_e)
                p0 = _fit_floors(np.maximum(p0, sub.floor_e) if pf is None else pf,
                                 sub.floor_e, sub.tx, nodes)
            p0 = np.minimum(p0, np.exp(sub.lcap_e))   # a radio gives no more than its maximum
            # links off the paths start switched off (floored ones still transmit)
            ct = np.where(on_path, exact_capacities(x0, sub.tx, sub.rx, sub.band, p0,
                                                    self.model), 0.0)
            return ("route", None, ct, x0, p0, r0)

        def split_start() -> tuple:
            p0 = np.zeros(E)
            p0[allowed] = split_powers(nodes, cand, sub.B)
            if sub.floored.any():
                p0 = _fit_floors(np.maximum(p0, sub.floor_e), sub.floor_e, sub.tx, nodes)
            p0 = np.minimum(p0, np.exp(sub.lcap_e))
            return ("split", None, exact_capacities(x0, sub.tx, sub.rx, sub.band, p0,
                                                    self.model), x0, p0, np.zeros((F, sub.P)))

        if not starts and E:
            # "auto": the split start first (docs/design.md, "The planner's start"; every link
            # on, so the SCA chooses the routing); the routed start, which meets every demand,
            # only if that leaves demand unmet.  On 48 benchmark teams (8-20 robots, both
            # models, trust regions 20-100 m) the split start never ended worse, and in 6
            # closer to the targets (e.g. 342 m^2 to 0, 971 to 500, 66 to 7).
            first = route_start() if st.start == "route" else split_start()
            starts.append(first if first is not None else split_start())
        it: _Iterate | None = None
        used_active = np.ones(E, bool)
        iterations, start, tried, warm_next = 0, "split", [], None

        def unmet(x: _Iterate) -> float:
            return float(np.max(x.s / np.where(a > 0, a, 1.0), initial=0.0))

        while starts:
            name, it0, ct0, xl0, p0, r0 = starts.pop(0)
            # in the candidate links' own layout (what another solver would be given)
            tried.append(StartPoint(name, nodes, req.flows, list(cand), xl0.copy(),
                                    p0[allowed], ct0[allowed], r0[:, allowed_pair]))
            res, ua, its, unpruned = sca(it0, ct0, xl0, name == "high_sinr")
            if res is not None and (it is None or res.value < it.value):
                it, used_active, iterations, start, warm_next = res, ua, its, name, unpruned
                self.last_start = tried[-1]
            if (st.start == "auto" and name in ("split", "previous", "high_sinr")
                    and (it is None or unmet(it) > st.feas_tol)
                    and not any(t.name == "route" for t in tried)):
                fallback = route_start()
                if fallback is not None:
                    starts.append(fallback)
        self.last_starts = tried
        if it is None and E == 0:
            it = _Iterate(x0.copy(), np.zeros(0), np.zeros(0), np.zeros(0),
                          np.zeros((F, 0)), a.copy(), math.nan, np.zeros(0))
        if warm_next is not None:
            self._warm[key] = warm_next
            self._warm_run[key] = self._warm_run.get(key, 0) + 1 if start == "previous" else 0
        plan = self._finish(sub, nodes, x0, it, start, iterations, t_start,
                            sub.compile_s if not compiled_before else 0.0, nsub,
                            used_active if E else None, req.flows)
        plan.solver_s = solver_s
        plan.initial = initial
        if plan.feasible:
            self.last_feasible = plan
        return plan

    def _finish(self, sub: Subproblem, nodes: tuple[Node, ...], x0: np.ndarray,
                it: _Iterate | None, start: str, iterations: int, t_start: float,
                compile_s: float, nsub: int, active: np.ndarray | None,
                flows: tuple[Flow, ...], high_sinr: bool = False) -> Plan:
        """Tighten powers, build the plan, re-check it exactly."""
        # powers and capacities under the planning model; the plan carries the request's
        # channel, and the re-check uses it
        ch, st = self.model, self.request.settings
        true_ch = self.request.channel
        if it is None:
            # nothing solved: stay where we are, send nothing
            mob = [k for k, nd in enumerate(nodes) if not nd.fixed]
            stay = float(sum(np.sum((np.asarray(nodes[k].position) -
                                     np.asarray(nodes[k].target)) ** 2) for k in mob))
            plan = Plan(nodes, true_ch, (),
                        tuple(FlowPlan(f.dest, dict(f.demand), {}) for f in flows),
                        stay, False, iterations, time.perf_counter() - t_start, SOLVER,
                        {(phi, i): v for phi, f in enumerate(flows)
                         for i, v in f.demand.items()},
                        ("no subproblem solved",), start, compile_s, 0.0, nsub,
                        floors=dict(self._floors_by_id), floor_lowered=self.floor_lowered,
                        ranges=dict(self._ranges_by_id))
            return plan
        x = it.x.copy()
        x[sub.fixed] = x0[sub.fixed]
        # trust region exactly (solver tolerance can put a node 1e-9 m outside)
        for k in sub.mobile:
            dx = x[k] - x0[k]
            nd_ = float(np.linalg.norm(dx))
            if nd_ > st.trust_region_m:
                x[k] = x0[k] + dx * (st.trust_region_m / nd_)
        E = sub.E
        r = np.maximum(it.r, 0.0)
        a_max = max([1e-12] + [v for f in flows for v in f.demand.values()])
        # solver-tolerance crumbs: rates of 1e-10 of a demand, rates on links fixed to zero
        r[r < 1e-10 * a_max] = 0.0
        if E:
            on = np.ones(E, bool) if active is None else active.copy()
            pair_on = np.zeros(sub.P, bool)
            np.logical_or.at(pair_on, sub.pair_of, on)
            r[:, ~pair_on] = 0.0
            d = np.linalg.norm(x[sub.tx] - x[sub.rx], axis=1)
            # (30) tightened: the power that delivers the received power q~; floored links
            # transmit, at least at their floor (<= e^p~, which the budgets count)
            p_tight = np.where(on | sub.floored, np.maximum(sub.floor_e, np.minimum(
                np.exp(it.qt + sub.c2e * d), np.exp(it.pt))), 0.0)
            used = r.sum(axis=0)                          # per pair
            csum = np.zeros(sub.P)
            np.add.at(csum, sub.pair_of, np.where(on, it.c, 0.0))
            frac = np.where(csum > 0, np.minimum(1.0, used / np.where(csum > 0, csum, 1.0)), 0.)
            c_t = np.where(on, it.c, 0.0) * frac[sub.pair_of]
            gamma = np.exp(ch.eta * c_t) if high_sinr else np.expm1(ch.eta * c_t)
            gamma = np.where(c_t > 0, gamma, 0.0)
            p_least = _least_powers(x, sub.tx, sub.rx, sub.band, gamma, ch, sub.floor_e)
            budget_ok = p_least is not None and all(
                p_least[sub.tx == t].sum() <= nodes[t].p_max * (1 + st.feas_tol)
                for t in set(sub.tx.tolist()))
            if budget_ok:
                power, cap = p_least, c_t
            else:
                power = p_tight
                cap = np.minimum(np.where(on, it.c, 0.0),
                                 exact_capacities(x, sub.tx, sub.rx, sub.band, power, ch))
        else:
            power = cap = np.zeros(0)
        ids = [nd.id for nd in nodes]
        links = tuple(LinkPlan(ids[sub.tx[e]], ids[sub.rx[e]], int(sub.band[e]),
                               float(power[e]), float(cap[e]))
                      for e in range(E) if power[e] > 0)
        fplans = []
        unmet: dict[tuple[int, int], float] = {}
        for phi, f in enumerate(flows):
            rates = {(ids[i], ids[j]): float(r[phi, p]) for p, (i, j) in enumerate(sub.pairs)
                     if r[phi, p] > 0}
            fplans.append(FlowPlan(f.dest, dict(f.demand), rates))
            for i, v in f.demand.items():
                s = float(it.s[phi, ids.index(i)])
                if s > st.feas_tol * max(v, 1e-12):
                    unmet[phi, i] = s
        planned = tuple(replace(nd, position=(float(x[k, 0]), float(x[k, 1])))
                        for k, nd in enumerate(nodes))
        mob = sub.mobile
        xhat = np.array([nd.target for nd in nodes], float)
        objective = float(np.sum((x[mob] - xhat[mob]) ** 2))
        plan = Plan(planned, true_ch, links, tuple(fplans), objective, False, iterations,
                    time.perf_counter() - t_start, SOLVER, unmet, (), start, compile_s, 0.0,
                    nsub, floors=dict(self._floors_by_id), floor_lowered=self.floor_lowered,
                    ranges=dict(self._ranges_by_id))
        if high_sinr:
            # the high-SINR solution is judged by its own model, C = K ln SINR <= (21)
            plan.feasible = not unmet
            return plan
        current = {nd.id: x0[k] for k, nd in enumerate(nodes)}
        viol = check_plan(plan, current, st.trust_region_m, st.feas_tol)
        plan.violations = tuple(viol)
        plan.feasible = not viol and not unmet
        plan.solve_s = time.perf_counter() - t_start
        return plan


def plan_once(request: PlanRequest) -> Plan:
    """One projection of ``request`` (current positions and targets as given)."""
    return Planner(request).project()
