"""The exact channel and the planner's re-check: (19), (21), (22) evaluated at given positions
and powers, with no approximation.

:func:`exact_capacities` gives every band-link's capacity (21) under the SINR (22);
:func:`_least_powers` the componentwise least powers that reach given SINR targets (the linear
system of those targets, with floors its least fixed point above them), which the planner uses
to tighten a solved plan's powers and to power its routed start; :func:`link_floors` the
control-traffic floors as they yield to the budgets.  :func:`check_plan` re-checks every
constraint of a plan from its positions and powers alone: a plan is feasible only if it passes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from .planner_model import Channel, Node, Plan, Settings, link_mask

#: a floor that yields to a budget or a radio's maximum is set this far below it (relative)
_FLOOR_MARGIN = 1e-4


def _interference_matrix(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                         channel: Channel) -> np.ndarray:
    """G with interference (22) at link e = (G p)_e, for band-links (tx, rx, band)."""
    E = len(tx)
    G = np.zeros((E, E))
    if channel.heard == "none" or E == 0:
        return G
    same = (band[:, None] == band[None, :]) & ~np.eye(E, dtype=bool)
    if channel.heard == "paper":
        d = np.linalg.norm(pos[tx] - pos[rx], axis=1)
        h_own = np.array([channel.bands[b].gain(d[e]) for e, b in enumerate(band)])
        G = np.where(same, h_own[None, :], 0.0)
    else:
        # receiver of row e hears the transmitter of column g
        d = np.linalg.norm(pos[tx][None, :, :] - pos[rx][:, None, :], axis=2)
        for b, bd in enumerate(channel.bands):
            rows = band == b
            G[rows] = bd.gain(d[rows])
        G = np.where(same & (tx[None, :] != rx[:, None]), G, 0.0)
    if channel.interference_scale != 1.0:
        G = G * channel.interference_scale
    return G


def _own_gain(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
              channel: Channel) -> np.ndarray:
    d = np.linalg.norm(pos[tx] - pos[rx], axis=1)
    return np.array([channel.bands[b].gain(d[e]) for e, b in enumerate(band)])


def exact_capacities(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                     power: np.ndarray, channel: Channel) -> np.ndarray:
    """C^f_ij (21) with SINR (22) under ``channel.interference`` (its terms times
    ``channel.interference_scale``), exact (19) gains."""
    h = _own_gain(pos, tx, rx, band, channel)
    G = _interference_matrix(pos, tx, rx, band, channel)
    sigma = np.array([channel.bands[b].noise_w for b in band])
    sinr = h * power / (sigma + G @ power)
    return channel.K * np.log1p(sinr)


def _least_powers(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                  gamma: np.ndarray, channel: Channel,
                  floor: np.ndarray | None = None) -> np.ndarray | None:
    """Componentwise least p with SINR_e >= gamma_e: (I - diag(gamma/h) G) p = gamma sigma/h.

    With ``floor`` (W per link, 0: none) also ``p >= floor``: the least fixed point of
    ``p = max(floor, gamma/h (sigma + G p))``, links without a target held at their floor.
    Active set: a link below its floor is held there, a held link whose target needs more is
    released; each step only raises powers and stays below the fixed point, so a link is held
    and released at most once.
    """
    h = _own_gain(pos, tx, rx, band, channel)
    G = _interference_matrix(pos, tx, rx, band, channel)
    sigma = np.array([channel.bands[b].noise_w for b in band])
    E = len(tx)
    fl = np.zeros(E) if floor is None else np.asarray(floor, float)
    need = gamma > 0
    held = ~need & (fl > 0)
    p = np.zeros(E)
    for _ in range(2 * E + 1):
        free = need & ~held
        p = np.where(held, fl, 0.0)
        if free.any():
            g, hh = gamma[free], h[free]
            A = np.eye(int(free.sum())) - (g / hh)[:, None] * G[np.ix_(free, free)]
            try:
                sol = np.linalg.solve(A, g * (sigma[free] + G[np.ix_(free, held)] @ fl[held])
                                      / hh)
            except np.linalg.LinAlgError:
                return None
            # a negative entry means the targets are out of reach (spectral radius >= 1)
            if not np.all(np.isfinite(sol)) or np.any(sol < 0):
                return None
            p[free] = sol
        # relative slack against rounding cycling a link in and out at its floor
        low = free & (p < fl * (1 - 1e-12))
        want = np.where(need, gamma / h * (sigma + G @ p), 0.0)
        high = held & need & (want > fl * (1 + 1e-12))
        if not low.any() and not high.any():
            return np.maximum(p, fl)
        held = (held | low) & ~high
    return None


def exact_link_capacities(plan: Plan) -> np.ndarray:
    """Exact C^f_ij (21)/(22) of every link of ``plan`` (in its order) at its positions and
    powers, under its channel (interference scale included)."""
    if not plan.links:
        return np.zeros(0)
    idx = {nd.id: k for k, nd in enumerate(plan.nodes)}
    pos = np.array([nd.position for nd in plan.nodes], float)
    links = plan.links
    return exact_capacities(pos, np.array([idx[lk.src] for lk in links]),
                            np.array([idx[lk.dst] for lk in links]),
                            np.array([lk.band for lk in links]),
                            np.array([lk.power_w for lk in links]), plan.channel)


def link_floors(nodes: Sequence[Node], settings: Settings, bands: int = 1
                ) -> tuple[dict[tuple[int, int], float], tuple[int, ...]]:
    """The control-traffic floor of every directed radio link (node-index pairs), W, and the
    ids of the nodes whose floor had to be lowered.

    Every direction of every radio link (``settings.links``; None: every pair) gets
    ``link_p_min_w`` (or its transmitter's ``node_p_min_w``) on each of its ``bands``
    band-links; where that does not fit, the floor yields: to the node's even share of its
    budget (10) over its floored band-links, and to ``link_p_max_w``.  A floor that yields is
    set ``_FLOOR_MARGIN`` below the bound it meets, so that the subproblem keeps an interior (a
    floor equal to a cap would pin the power).
    """
    per = dict(settings.node_p_min_w or ())
    if settings.link_p_min_w is None and not per:
        return {}, ()
    mask = link_mask(nodes, settings.links)
    np.fill_diagonal(mask, False)
    cap = math.inf if settings.link_p_max_w is None else settings.link_p_max_w
    out: dict[tuple[int, int], float] = {}
    lowered = []
    for t, nd in enumerate(nodes):
        mine = np.nonzero(mask[t])[0]
        f = per.get(nd.id, settings.link_p_min_w)
        if not len(mine) or f is None:
            continue
        bound = min(cap, nd.p_max / (bands * len(mine)))
        ft = f if f <= bound * (1 - _FLOOR_MARGIN) else bound * (1 - _FLOOR_MARGIN)
        if ft < f:
            lowered.append(nd.id)
        for j in mine:
            out[t, int(j)] = ft
    return out, tuple(lowered)


def capacity_reference(plan: Plan) -> float:
    """The absolute scale of :func:`check_plan`'s tolerances on rates and capacities: the
    largest demand (at least 1)."""
    return max([1.0] + [abs(v) for f in plan.flows for v in f.demand.values()])


def check_plan(plan: Plan, current: Mapping[int, Sequence[float]] | None = None,
               trust_region_m: float | None = None, tol: float = 1e-7) -> list[str]:
    """Every violated constraint of ``plan``, recomputed from its positions and powers alone.

    (8)/(21)/(22): capacity <= exact C^f_ij; (10): budgets; (9)+(12): sum of flow rates <=
    sum over bands of capacities; (11): flow balance against the demands; rates and powers
    non-negative; ``plan.floors``: every band-link of a floored radio link at least at its
    floor; ``plan.ranges``: every radio link no longer than its range; and, given
    ``current``, fixed nodes unmoved and motion within the trust region.
    Tolerances are relative (``tol``) with an absolute floor of ``tol`` times the largest
    demand or power budget.
    """
    out: list[str] = []
    idx = {nd.id: k for k, nd in enumerate(plan.nodes)}
    links = plan.links
    a_ref = capacity_reference(plan)
    if links:
        p = np.array([lk.power_w for lk in links])
        cap = np.array([lk.capacity for lk in links])
        C = exact_link_capacities(plan)
        for k, lk in enumerate(links):
            if p[k] < 0 or cap[k] < 0:
                out.append(f"link {lk.src}->{lk.dst} band {lk.band}: negative power/capacity")
            if cap[k] > C[k] * (1 + tol) + tol * a_ref:
                out.append(f"(8) link {lk.src}->{lk.dst} band {lk.band}: capacity {cap[k]:.9g}"
                           f" > exact C {C[k]:.9g}")
    if plan.floors:
        power = {(lk.src, lk.dst, lk.band): lk.power_w for lk in links}
        for (i, j), f in sorted(plan.floors.items()):
            if i not in idx or j not in idx:
                continue
            for b in range(len(plan.channel.bands)):
                pw = power.get((i, j, b), 0.0)
                if pw < f * (1 - tol):
                    out.append(f"floor link {i}->{j} band {b}: power {pw:.9g} W < floor "
                               f"{f:.9g} W")
    for (i, j), lim in sorted(plan.ranges.items()):
        if i in idx and j in idx:
            d = math.dist(plan.nodes[idx[i]].position, plan.nodes[idx[j]].position)
            if d > lim * (1 + tol) + 1e-6:
                out.append(f"range link {i}-{j}: {d:.9g} m > {lim:.9g} m")
    for nd in plan.nodes:
        used = sum(lk.power_w for lk in links if lk.src == nd.id)
        if used > nd.p_max * (1 + tol):
            out.append(f"(10) node {nd.id}: power {used:.9g} W > p_max {nd.p_max:.9g} W")
    capsum: dict[tuple[int, int], float] = {}
    for lk in links:
        capsum[lk.src, lk.dst] = capsum.get((lk.src, lk.dst), 0.0) + lk.capacity
    ratesum: dict[tuple[int, int], float] = {}
    for phi, f in enumerate(plan.flows):
        bal = dict.fromkeys(idx, 0.0)
        for (i, j), r in f.rates.items():
            if r < -tol * a_ref:
                out.append(f"flow {phi}: negative rate on {i}->{j}")
            ratesum[i, j] = ratesum.get((i, j), 0.0) + r
            bal[i] += r
            bal[j] -= r
        total = sum(f.demand.values())
        for i, b in bal.items():
            a = f.demand.get(i, 0.0) if i != f.dest else -total
            if b < a - tol * max(1.0, abs(total)):
                out.append(f"(11) flow {phi} node {i}: out - in = {b:.9g} < a = {a:.9g}")
    for key, r in ratesum.items():
        if r > capsum.get(key, 0.0) * (1 + tol) + tol * a_ref:
            out.append(f"(12) link {key[0]}->{key[1]}: rates {r:.9g} > capacity "
                       f"{capsum.get(key, 0.0):.9g}")
    if current is not None:
        for nd in plan.nodes:
            x0 = np.asarray(current[nd.id], float)
            dx = float(np.linalg.norm(np.asarray(nd.position) - x0))
            if nd.fixed and dx > 1e-9:
                out.append(f"fixed node {nd.id} moved {dx:.3g} m")
            if trust_region_m is not None and dx > trust_region_m * (1 + 1e-6) + 1e-6:
                out.append(f"node {nd.id} moved {dx:.6g} m > trust region {trust_region_m} m")
    return out
