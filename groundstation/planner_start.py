"""The planner's starting points at the current positions: the powers (and, routed, the rates)
the SCA linearises at first.

``split``: each node's ``p_max`` split evenly over its band-links (:func:`split_powers`), at
their exact capacities (a feasible linearisation point).  ``route``: each demand routed evenly
over three shortest-path routings at the least powers that carry it (:func:`route_powers`), a
start that meets every demand.  :func:`_fit_floors` fits either to the budgets once the
control-traffic floors are added.  Which start a projection uses is the planner's choice
(``groundstation.planner``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from .planner_check import _least_powers
from .planner_model import Channel, Flow, Node
from .planner_sub import band_links


def split_powers(nodes: Sequence[Node], pairs: Sequence[tuple[int, int]], B: int) -> np.ndarray:
    """The split start (docs/design.md, "The planner's start"): each node's p_max split evenly
    over its band-links."""
    tx, _, _ = band_links(pairs, B)
    p = np.zeros(len(tx))
    for t in set(tx.tolist()):
        mine = tx == t
        p[mine] = nodes[t].p_max / mine.sum()
    return p


def route_powers(nodes: Sequence[Node], pairs: Sequence[tuple[int, int]], flows: Sequence[Flow],
                 channel: Channel) -> tuple[np.ndarray, np.ndarray] | None:
    """Powers and rates, at the current positions, of a start that meets every demand.

    Three routings send each demand along one path to its destination (fewest hops, then
    shortest; shortest; least sum of squared distances); the start routes each demand evenly
    over its three paths, or, if that does not fit the budgets (10), along the single routing
    with the most headroom.  Each link's load is split evenly over the bands, and powers are
    the least that give every used link exactly its load (``planner_check._least_powers``);
    links off the paths get no power.  None if no routing fits.
    """
    n, P, B, F = len(nodes), len(pairs), len(channel.bands), len(flows)
    if not P:
        return None
    x0 = np.array([nd.position for nd in nodes], float)
    idx = {nd.id: k for k, nd in enumerate(nodes)}
    pi = np.array([i for i, _ in pairs], int)
    pj = np.array([j for _, j in pairs], int)
    tx, rx, band = band_links(pairs, B)
    d = np.linalg.norm(x0[pi] - x0[pj], axis=1)
    dn = d / max(float(d.max()), 1e-9)
    routes = []
    for w in (1.0 + 1e-3 * dn, dn + 1e-6, dn ** 2 + 1e-9):
        r = np.zeros((F, P))
        ok = True
        for phi, f in enumerate(flows):
            dest = idx[f.dest]
            nxt = _next_hops(n, pi, pj, w, dest)
            for i, a in f.demand.items():
                k, hops = idx[i], 0
                while a > 0 and k != dest and ok:
                    p = nxt[k]
                    ok = p >= 0 and hops < n
                    if ok:
                        r[phi, p] += a
                        k, hops = int(pj[p]), hops + 1
        if ok:
            routes.append(r)
    if not routes:
        return None
    # first the even mix of the routings (a flow too, on the union of their links, so the SCA
    # can shift each demand between paths; on the benchmark's 20-robot team it ends 3x closer to
    # the targets than one tree), then each routing alone, the one with the most headroom
    best: tuple[float, np.ndarray, np.ndarray] | None = None
    for k, r in enumerate([sum(routes) / len(routes)] + routes):
        load = np.tile(r.sum(axis=0), B) / B
        gamma = np.where(load > 0, np.expm1(channel.eta * load), 0.0)
        p0 = _least_powers(x0, tx, rx, band, gamma, channel)
        if p0 is None:
            continue
        use = max(float(p0[tx == t].sum() / nodes[t].p_max) for t in set(tx.tolist()))
        if use <= 1.0 - 1e-6:
            if k == 0:
                return p0, r
            if best is None or use < best[0]:
                best = (use, p0, r)
    return None if best is None else (best[1], best[2])


def _fit_floors(p: np.ndarray, floor: np.ndarray, tx: np.ndarray,
                nodes: Sequence[Node]) -> np.ndarray:
    """``p`` (>= ``floor``) with each node's power above its floors scaled down to fit its
    budget (10); the floors themselves fit (``planner_check.link_floors``)."""
    p = p.copy()
    for t in set(tx.tolist()):
        mine = tx == t
        extra = float(np.sum(p[mine] - floor[mine]))
        room = nodes[t].p_max - float(np.sum(floor[mine]))
        if extra > 0 and float(np.sum(p[mine])) > nodes[t].p_max:
            p[mine] = floor[mine] + (p[mine] - floor[mine]) * max(room, 0.0) / extra
    return p


def _next_hops(n: int, pi: np.ndarray, pj: np.ndarray, w: np.ndarray, dest: int) -> np.ndarray:
    """Per node, the candidate pair of its first hop on a least-``w`` path to ``dest`` (-1: none).

    Links out of ``dest`` are not used (a flow never leaves its destination).
    """
    use = pi != dest
    rev = sp.csr_matrix((w[use], (pj[use], pi[use])), shape=(n, n))
    _, pred = csgraph.dijkstra(rev, indices=dest, return_predecessors=True)
    pair = {(int(i), int(j)): p for p, (i, j) in enumerate(zip(pi, pj, strict=True))}
    return np.array([pair.get((v, int(pred[v])), -1) if pred[v] >= 0 else -1
                     for v in range(n)], int)
