"""The planner's convex subproblem (30): one DPP cvxpy problem per candidate-link structure,
and the candidate links themselves.

Candidate links: all pairs, or (``gain``) the pairs whose gain (19) clears ``min_gain_db`` at
the current positions, plus every source's direct link to its destination and a maximum-gain
spanning tree, so that a threshold never leaves a demand without a route
(:func:`candidate_pairs`).  ``Settings.links`` restricts both rules to the radio links that
exist (each is one SiK radio pair, usable both ways); the spanning tree and the direct links
stay inside it.

Variables: positions of mobile nodes, per band-link log-power ``p~ = ln p`` and received
log-power ``q~`` (29), per band-link capacity ``c^f_ij``, per flow per link rate ``r^phi_ij``.
(9) and (12) are merged into ``sum_phi r_ij <= sum_f c^f_ij``.  Flow balance (11) is written
as an equality at every node but the flow's destination: with ``sum_i a_i = 0`` the
inequalities (11) force it anyway, and the equality keeps conservation exact to the solver's
tolerance.  A flow never leaves its own destination.  Band-link ``e = b * P + p`` is pair
``p`` on band ``b`` (:func:`band_links`).

Sequential convex approximation (26)-(30)
-----------------------------------------
Around ``c~`` the capacity constraint (26) becomes (27)-(28) with ``eta = 1/K``,
``beta = eta e^{eta c~} / (e^{eta c~} - 1)``, ``alpha = (e^{eta c~} - 1) e^{-beta c~}``.
``ln(e^{eta c} - 1)`` is concave, so its tangent is an upper bound: (28) implies (26), every
subproblem is an inner approximation and its solutions are feasible for (25).  Two ways to
write the rows (``Settings.formulation``):

* ``pairwise``, (30) as printed: per link, ``sum_t exp(z_t) <= 1`` over the noise term and one
  term per interferer, ``z = ln(alpha_ij) + beta_ij c_ij - q~_ij + {ln(sigma) - c1, q~_kl}``
  (paper) or with ``p~_kl - c2 ||x_k - x_j||`` (physical).  That is one exponential cone per
  pair of links, ``E^2`` of them.
* ``aggregate`` (default): with ``S`` the link's received power and ``I = sigma + (interference)
  + S`` the total at its receiver, (26) is the same as ``1 - e^{-eta c} <= S / I``.
  ``ln(1 - e^{-eta c}) = ln(e^{eta c} - 1) - eta c`` is concave too; its tangent has the same
  ``alpha`` and slope ``beta - eta``, so the row ``ln(alpha) + (beta - eta) c + ln I - c1 - q~
  <= 0`` is again an inner approximation, tight at ``c~``.  ``ln I`` is one variable per
  receiver group, ``t_g >= ln(sigma + sum of the group's terms)``: per band under the printed
  (22) (``I = sigma + sum of all received powers of the band``), per receiver and band
  physically (``I_j = sigma + sum_k h_kj P_k`` over transmitter totals ``P_k >= sum_l p_kl``,
  which also carry the budgets (10)).  That is ``O(E)`` cones (paper) or ``O(n^2)`` (physical)
  instead of ``E^2``: for the benchmark's 20 robots (104 links, every link on) a solve took
  0.03-0.05 s instead of 3-4 s.  Both rows are tight, with the exact slope, at ``c~``.

``physical``: the gain ``e^{c1 - c2 ||x_k - x_j||}`` of an interferer is not log-concave in ``x``;
the distance is replaced by its linear minorant ``u_kj . (x_k - x_j) <= ||x_k - x_j||`` with
``u_kj`` the unit vector at the current iterate (Cauchy-Schwarz): interference is
over-estimated, the subproblem stays an inner approximation, and it is exact at the
linearisation point.  ``none``: the noise term only (both forms coincide; ``pairwise`` is used).

The subproblem's objective is ``||x - x_hat||^2`` normalised to <= ~1 over the trust region,
plus ``slack_penalty`` per unit of unmet fraction of each demand, plus tie-breakers of 1e-8
(total power / p_max) and 1e-6 (total rate / total demand) that make the solution unique and
remove circulations; the plan reports the unnormalised ``sum ||x - x_hat||^2`` in m^2.
Positions are solved as displacements in units of the trust radius (``x = x0 + R dx``).

Solver: Clarabel, an interior-point solver with native exponential and second-order cones,
accurate to ~1e-8 (needed to re-check (8)-(12) at 1e-7), run with a step of 0.9 of the way to
the cone boundary (``_CLARABEL_RETRIES``); SCS is first-order and too inaccurate for that, ECOS
is not installed and less robust on exponential cones, OSQP cannot express them.  The
subproblem is built once per candidate-link structure as a DPP problem: every later solve (SCA
iterations, later projections) only maps new parameter values; exponents are kept
parameter-free (auxiliary variables) so that multiplying them by on/off parameters stays DPP.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from .planner_model import FORMULATIONS, Channel, Flow, Node, Settings, link_mask

SOLVER = "CLARABEL"
#: the floor of a switched-off link's received log-power, in nepers below the noise
_OFF = 80.0
#: weights, in units of the normalised move cost (<= 1 at the current positions), of the
#: tie-breakers that make the solution unique: total power relative to p_max, and total rate
#: relative to the total demand (removes circulations).  Far above the solver's 1e-8 gap, and
#: small enough not to move positions: the normalised move cost of a projection held back by
#: the rates can be ~1e-3 (20 robots, 60 m trust region); with 1e-6 and 1e-4 there the SCA
#: took 14 iterations and ended 0.03 m^2 above the optimum, with 1e-8 and 1e-6 6 iterations.
#: The power weight is in the subproblem's objective; the planner sets the rate weight per
#: projection (it is relative to that projection's total demand).
_W_POWER = 1e-8
_W_RATE = 1e-6
_CLARABEL_RETRIES = ({"max_step_fraction": 0.9},
                     {"max_step_fraction": 0.75, "equilibrate_enable": False}, {})


# ---------------------------------------------------------------------------------------------
# Candidate links

def candidate_pairs(nodes: Sequence[Node], flows: Sequence[Flow], channel: Channel,
                    settings: Settings) -> list[tuple[int, int]]:
    """Directed candidate pairs (node indices): all, or ``gain`` (below) at the current positions.

    ``gain``: pairs with l (19) >= ``min_gain_db`` on their best band, and always every source's
    direct link to its flow's destination and both directions of a maximum-gain spanning tree.
    A threshold alone can cut every route of a demand (a node 80.6 m from its nearest
    neighbour keeps no link at -56 dB, i.e. 80 m), and it can cut the one-hop routes that the
    printed (22) needs: there every active link interferes with every other, so relays cost
    capacity everywhere while direct links do not.  A node that is the destination of every
    flow and generates nothing never transmits (e.g. the base station of Fig. 3): links out of
    it are not candidates.  With ``settings.links`` only the pairs of those radio links (either
    direction) are candidates under both rules, the tree and the direct links included; where
    they leave a source without a path to its destination, its demand stays unmet.
    """
    n = len(nodes)
    pos = np.array([nd.position for nd in nodes], float).reshape(n, 2)
    idx = {nd.id: k for k, nd in enumerate(nodes)}
    dests = {f.dest for f in flows}
    sources = {i for f in flows for i, a in f.demand.items() if a > 0}
    silent = {nd.id for nd in nodes
              if nd.id in dests and nd.id not in sources and all(f.dest == nd.id for f in flows)}
    allowed = link_mask(nodes, settings.links)
    keep = allowed.copy()
    if settings.candidates == "gain" and n > 1:
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
        best = np.max([b.c1_db - b.c2_db_per_m * d for b in channel.bands], axis=0)
        # the tree of the radio links that exist (a disconnected one is a forest)
        best = np.where(allowed, best, -np.inf)
        keep = (best >= settings.min_gain_db) | _max_gain_tree(best)
        for f in flows:
            for i, a in f.demand.items():
                if a > 0:
                    keep[idx[i], idx[f.dest]] = True
        keep &= allowed
    return [(i, j) for i in range(n) if nodes[i].id not in silent
            for j in range(n) if i != j and keep[i, j]]



def _max_gain_tree(gain_db: np.ndarray) -> np.ndarray:
    """Both directions of the edges of a maximum-gain spanning tree (Prim, dense), as a mask.

    Of all spanning trees it has the largest weakest link on every path between two nodes, so it
    is the least a gain threshold must let through to leave every node a route.
    """
    n = gain_db.shape[0]
    mask = np.zeros((n, n), bool)
    inside = np.zeros(n, bool)
    inside[0] = True
    best, parent = gain_db[0].copy(), np.zeros(n, int)
    for _ in range(n - 1):
        v = int(np.argmax(np.where(inside, -np.inf, best)))
        inside[v] = True
        if best[v] > -np.inf:     # -inf: no allowed edge reaches v (a new tree of the forest)
            mask[v, parent[v]] = mask[parent[v], v] = True
        closer = ~inside & (gain_db[v] > best)
        best[closer], parent[closer] = gain_db[v][closer], v
    return mask


# ---------------------------------------------------------------------------------------------
# The DPP subproblem (30)

def band_links(pairs: Sequence[tuple[int, int]], B: int) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    """Transmitter, receiver and band of every band-link ``e = b * P + p``."""
    pi = np.array([i for i, _ in pairs], int)
    pj = np.array([j for _, j in pairs], int)
    return np.tile(pi, B), np.tile(pj, B), np.repeat(np.arange(B), len(pairs))



class Subproblem:
    """One cvxpy problem for a node set, candidate pairs, bands and flows; DPP-parametrised.

    Parameters (set per solve by :meth:`set_linearisation` and the planner): current positions
    ``x0`` and trust radius, scaled targets, ``ln(alpha)``, the coefficient of ``c`` in the
    capacity rows, the zero-link switches, the linearisation directions ``u`` (physical),
    demands and slack weights.  ``formulation`` picks the capacity rows (module docstring):
    ``aggregate`` (default) or ``pairwise`` ((28)/(30) as printed; always used without
    interference, where the two coincide).  ``vectorised=False`` builds one sum of exponentials
    per row instead of one vector expression (same problem; for the benchmark).

    A link fixed to zero is switched off by multiplying its exponential terms by 0, not by an
    offset such as -80 in the exponent, against which the tie-breakers push the cone variables
    (to values around e^-80); its variables are held in narrow boxes, so every variable stays
    bounded and no cone sits at such extreme values.

    ``floors`` (pair of node indices -> W, ``planner_check.link_floors``): those pairs'
    band-links always transmit, at least at the floor: ``p~ >= ln floor`` (what the budgets
    (10) and the physical interference count); under the printed (22), whose interference is
    the received ``q~``, ``q~ >= ln floor - c2 u.(x_i - x_j)`` instead (the distance's linear
    minorant: the power ``e^(q~ + c2 d)`` holds the floor, and through (29) so does ``p~``).
    Fixed to zero, such a link only loses its capacity row (``row`` off); its power stays in
    every sum (``on``).
    """

    def __init__(self, nodes: Sequence[Node], pairs: Sequence[tuple[int, int]],
                 flows: Sequence[Flow], channel: Channel, vectorised: bool = True,
                 formulation: str = "aggregate", link_p_max: float | None = None,
                 floors: Mapping[tuple[int, int], float] | None = None,
                 ranged: Sequence[tuple[int, int]] = ()) -> None:
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}")
        t0 = time.perf_counter()
        self.channel = channel
        self.formulation = "pairwise" if channel.heard == "none" else formulation
        #: ln of the interference scale (0 at scale 1: the rows as printed)
        self._lscale = math.log(channel.interference_scale) if channel.heard != "none" else 0.0
        n, P, B, F = len(nodes), len(pairs), len(channel.bands), len(flows)
        self.n, self.P, self.B, self.F = n, P, B, F
        self.pairs = list(pairs)
        idx = {nd.id: k for k, nd in enumerate(nodes)}
        self.mobile = np.array([k for k, nd in enumerate(nodes) if not nd.fixed], int)
        self.fixed = np.array([k for k, nd in enumerate(nodes) if nd.fixed], int)
        pi = np.array([p[0] for p in pairs], int)
        pj = np.array([p[1] for p in pairs], int)
        E = B * P
        self.E = E
        # band-link e = b * P + p
        self.tx = np.tile(pi, B)
        self.rx = np.tile(pj, B)
        self.band = np.repeat(np.arange(B), P)
        self.pair_of = np.tile(np.arange(P), B)
        c1 = np.array([channel.bands[b].c1 for b in self.band])
        c2 = np.array([channel.bands[b].c2 for b in self.band])
        self.c1e, self.c2e = c1, c2
        self.lsig_e = np.array([math.log(channel.bands[b].noise_w) for b in self.band])
        self.lpmax_e = np.log([nodes[t].p_max for t in self.tx]) if E else np.zeros(0)
        # a link's own cap: its node's budget, or its radio's maximum if that is lower
        self.lcap_e = self.lpmax_e if link_p_max is None else \
            np.minimum(self.lpmax_e, math.log(link_p_max))
        floors = floors or {}
        #: per band-link, its floor (W, 0: none)
        self.floor_e = np.array([floors.get(self.pairs[p], 0.0) for p in self.pair_of], float)
        self.floored = self.floor_e > 0
        #: the printed (22) hears q~: floors bound it too (class docstring)
        self._q_floor = channel.heard == "paper"
        # ln of the most any receiver can hear on a band, before the distance minorant (gain
        # <= e^c1); the minorant can overstate a gain by e^(4 c2 R) (set_linearisation)
        self._t_top = np.array([math.log(bd.noise_w + math.exp(bd.c1)
                                         * sum(nd.p_max for nd in nodes))
                                for bd in channel.bands])

        # variables; positions as displacements in units of the trust radius, x = x0 + R dx, so
        # that the move cost's curvature is O(1) (in metres, after normalisation, ~1e-6 per m^2)
        self.dx = cp.Variable((n, 2), name="dx")
        self.qt = cp.Variable(E, name="q_tilde")
        self.pt = cp.Variable(E, name="p_tilde")
        self.c = cp.Variable(E, nonneg=True, name="c")
        self.r = cp.Variable((F, P), nonneg=True, name="r")
        self.s = cp.Variable((F, n), nonneg=True, name="slack")
        # parameters
        self.x0 = cp.Parameter((n, 2), name="x_current")
        self.radius = cp.Parameter(nonneg=True, name="trust_region")
        # move cost: scale * (x - x_hat) = xs0 + sR dx with xs0 = scale (x0 - x_hat), sR = scale R
        self.xs0 = cp.Parameter((len(self.mobile), 2), name="x_current_to_target_scaled")
        self.sR = cp.Parameter(nonneg=True, name="trust_region_scaled")
        self.la = cp.Parameter(E, name="ln_alpha")
        self.bc = cp.Parameter(E, nonneg=True, name="c_coefficient")
        # on: the link transmits (in every sum of power); row: its capacity row is on
        self.on = cp.Parameter(E, nonneg=True, name="link_on")
        self.row = cp.Parameter(E, nonneg=True, name="row_on")
        self.cub = cp.Parameter(E, nonneg=True, name="c_bound")
        # boxes [qlo, qhi] for q~, [., phi] for p~: a switched-off link's pair is held in a box
        # 1 neper wide (free-floating variables with no cost leave the solver's final point
        # ill-defined); for a link that is on the boxes never bind
        self.qlo = cp.Parameter(E, name="q_tilde_floor")
        self.qhi = cp.Parameter(E, name="q_tilde_cap")
        self.phi = cp.Parameter(E, name="p_tilde_cap")
        self.a = cp.Parameter((F, n), nonneg=True, name="demand")
        self.ws = cp.Parameter((F, n), nonneg=True, name="slack_weight")
        self.wr = cp.Parameter(nonneg=True, name="rate_weight")
        self.u: np.ndarray | None = None        # unit vectors of the distance minorants
        self.uR: cp.Parameter | None = None
        self.ux0: cp.Parameter | None = None
        self.m: cp.Parameter | None = None      # multipliers of the capacity rows' terms
        self.v: cp.Variable | None = None       # per link ln I, scaled aggregate rows
        self.own: cp.Parameter | None = None    # multiplier of their (1 - s) S term
        self.kj: list[tuple[int, int]] = []
        self.p_rel: cp.Expression | None = None     # powers / p_max in the budgets (10)

        self.x = self.x0 + self.radius * self.dx
        cons = []
        #: node-index pairs whose distance is bounded by ``dlim`` (Settings.link_range_m)
        self.ranged = [tuple(map(int, pr)) for pr in ranged]
        self.dlim: cp.Parameter | None = None
        if self.ranged:
            L = len(self.ranged)
            Dr = sp.csr_matrix((np.r_[np.ones(L), -np.ones(L)],
                                (np.r_[np.arange(L), np.arange(L)],
                                 np.r_[[a for a, _ in self.ranged], [b for _, b in self.ranged]])),
                               shape=(L, n))
            self.dlim = cp.Parameter(L, nonneg=True, name="link_range")
            cons.append(cp.norm(Dr @ self.x, 2, axis=1) <= self.dlim)
        if len(self.fixed):
            cons.append(self.dx[self.fixed] == 0)
        if len(self.mobile):
            cons.append(cp.norm(self.dx[self.mobile], 2, axis=1) <= 1)
        # (29) relaxed: q~ + c2 ||x_i - x_j|| <= p~
        Dp = sp.csr_matrix((np.r_[np.ones(P), -np.ones(P)], (np.r_[np.arange(P), np.arange(P)],
                            np.r_[pi, pj])), shape=(P, n))
        dist = cp.norm(Dp @ self.x, 2, axis=1) if P else None
        Sel = sp.csr_matrix((np.ones(E), (np.arange(E), self.pair_of)), shape=(E, P))
        if E:
            cons.append(self.qt + cp.multiply(c2, Sel @ dist) <= self.pt)
            # bounds that keep switched-off links' variables finite; never binding otherwise
            cons += [self.pt <= self.phi, self.qt >= self.qlo, self.qt <= self.qhi]
            cons.append(self.c <= self.cub)
            # (9) + (12)
            BandSum = sp.csr_matrix((np.ones(E), (self.pair_of, np.arange(E))), shape=(P, E))
            cons.append(cp.sum(self.r, axis=0) <= BandSum @ self.c)
            self._aux: list[cp.Constraint] = []
            if self.formulation == "pairwise":
                cons += self._rows_pairwise(vectorised)
            else:
                cons += self._rows_aggregate(vectorised)
            fl = np.nonzero(self.floored)[0]
            if len(fl):
                lfl = np.log(self.floor_e[fl])
                if self._q_floor:
                    # the printed (22) has no distance minorants of its own; linear here, so
                    # no auxiliary variable (:meth:`_distance_minorants`).  It implies p~ >=
                    # ln floor through (29): p~ >= q~ + c2 d >= q~ + c2 u.(x_i - x_j)
                    w = self._distance_minorants(self.tx[fl] * n + self.rx[fl], aux=False)
                    cons.append(self.qt[fl] + cp.multiply(c2[fl], w[self._minorant_of(
                        self.tx[fl], self.rx[fl])]) >= lfl)
                else:
                    cons.append(self.pt[fl] >= lfl)
            cons += self._aux
            if self.p_rel is None:
                # (10): sum_j sum_f p_ij <= p_max, in units of p_max (e^(p~ - ln p_max)):
                # budgets of 1e-5 W stay well scaled
                txn = sorted(set(self.tx.tolist()))
                Out = sp.csr_matrix((np.ones(E), ([txn.index(t) for t in self.tx],
                                                  np.arange(E))), shape=(len(txn), E))
                self.p_rel = cp.multiply(self.on, cp.exp(self.pt - self.lpmax_e))
                cons.append(Out @ self.p_rel <= 1)
        # (11) with elastic demands; no flow leaves its own destination
        Inc = sp.csr_matrix((np.r_[np.ones(P), -np.ones(P)], (np.r_[pi, pj],
                             np.r_[np.arange(P), np.arange(P)])), shape=(n, P))
        dmask = np.ones((F, n))
        rzero = np.zeros((F, P))
        for phi, f in enumerate(flows):
            dmask[phi, idx[f.dest]] = 0.0
            rzero[phi, pi == idx[f.dest]] = 1.0
        if P:
            bal = (Inc @ self.r.T).T
            cons.append(cp.multiply(dmask, bal - self.a + self.s) == 0)
            for phi in range(F):
                # only the rates out of the destination (a masked equality would carry a
                # trivial row per rate)
                out_of_dest = np.nonzero(rzero[phi])[0]
                if len(out_of_dest):
                    cons.append(self.r[phi, out_of_dest] == 0)
        cons.append(self.s <= self.a)
        obj = cp.sum(cp.multiply(self.ws, self.s)) + self.wr * cp.sum(self.r)
        if len(self.mobile):
            obj += cp.sum_squares(self.xs0 + self.sR * self.dx[self.mobile])
        if E:
            obj += _W_POWER * cp.sum(self.p_rel)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.build_s = time.perf_counter() - t0
        self.compiled = False
        self.compile_s = 0.0
        # capacity bound of a link not fixed to zero: no link needs more than the total demand
        # (a loose bound such as 1e6 inflates the solver's residual norms)
        self.c_max = 1.0

    def _minorant_of(self, k: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Rows of :meth:`_distance_minorants`'s result for node pairs (k, j)."""
        where = {kj: m for m, kj in enumerate(self.kj)}
        return np.array([where[int(a), int(b)] for a, b in zip(k, j, strict=True)], int)

    def _distance_minorants(self, keys: np.ndarray, aux: bool = True) -> cp.Expression:
        """``u_kj . (x_k - x_j)`` for the node pairs ``keys = k * n + j`` (made unique).

        As ``u.(x0_k - x0_j) + (R u).(dx_k - dx_j)`` with both factors parameters (DPP);
        ``aux``: as a variable constrained to it (for use inside exponents).
        """
        keys = np.unique(keys)
        self.kj = [(int(k) // self.n, int(k) % self.n) for k in keys]
        M = len(self.kj)
        self.u = np.zeros((M, 2))
        self.uR = cp.Parameter((M, 2), name="u_times_radius")
        self.ux0 = cp.Parameter(M, name="u_dot_x0")
        Dk = sp.csr_matrix((np.r_[np.ones(M), -np.ones(M)],
                            (np.r_[np.arange(M), np.arange(M)],
                             np.r_[[k for k, _ in self.kj], [j for _, j in self.kj]])),
                           shape=(M, self.n))
        self._Dk = Dk
        expr = self.ux0 + cp.sum(cp.multiply(self.uR, Dk @ self.dx), axis=1)
        if not aux:
            return expr
        # a variable equal to the minorant keeps the exponents parameter-free, so that their
        # on/off multipliers (parameters) stay DPP
        w = cp.Variable(M, name="distance_minorant")
        self._aux.append(w == expr)
        return w

    def _rows_pairwise(self, vectorised: bool) -> list[cp.Constraint]:
        """(30) as printed: per link e, sum over its terms of exp(z) <= 1 (noise + interferers)."""
        E, model, c1, c2 = self.E, self.channel.heard, self.c1e, self.c2e
        # interference terms (row link e, interferer g): same band, g != e; physical: the
        # receiver's own transmissions are not heard
        mask = (self.band[:, None] == self.band[None, :]) & ~np.eye(E, dtype=bool)
        if model == "none":
            mask[:] = False
        elif model == "physical":
            mask &= self.tx[None, :] != self.rx[:, None]
        rows_a, cols_a = np.nonzero(mask)
        self._terms = (rows_a, cols_a)
        # ln(alpha) + beta c - q~ as a variable: parameter-free exponents (DPP, see above)
        za = cp.Variable(E, name="row_offset")
        self._aux.append(za == self.la + cp.multiply(self.bc, self.c) - self.qt)
        A = za
        noise = self.lsig_e - c1
        Tn = len(rows_a)
        if model == "physical" and Tn:
            # node pairs (k, j) = (transmitter of g, receiver of e) of every interference term
            uniq, term_pair = np.unique(self.tx[cols_a] * self.n + self.rx[rows_a],
                                        return_inverse=True)
            w = self._distance_minorants(uniq)
        RA = sp.csr_matrix((np.ones(E + Tn), (np.arange(E + Tn), np.r_[np.arange(E), rows_a])),
                           shape=(E + Tn, E))
        z = RA @ A + np.r_[noise, np.zeros(Tn)]
        if Tn:
            RG = sp.csr_matrix((np.ones(Tn), (E + np.arange(Tn), cols_a)), shape=(E + Tn, E))
            if model == "paper":
                z = z + RG @ self.qt
            else:
                RW = sp.csr_matrix((c2[rows_a], (E + np.arange(Tn), term_pair)),
                                   shape=(E + Tn, len(self.kj)))
                z = z + RG @ self.pt - RW @ w
            if self._lscale:
                # every interference term times the scale s
                z = z + np.r_[np.zeros(E), np.full(Tn, self._lscale)]
        # per term: ln((noise or interference) / S) of its row, for supported_capacity():
        # the exponent without ln(alpha) + beta c
        self._ratio = (z - RA @ (A + self.qt), RA)
        # an interferer fixed to zero is switched off by its on/off parameter (indexed, so
        # there are E parameters, not one per pair); a switched-off row by a very low
        # ln(alpha) (set_linearisation), its q~ being held in its box
        ez = cp.exp(z)
        if Tn:
            ez = cp.hstack([ez[:E], cp.multiply(self.on[cols_a], ez[E:])])
        if vectorised:
            return [RA.T @ ez <= 1]
        # one expression per link, the same rows
        return [cp.sum(ez[np.r_[e, E + np.nonzero(rows_a == e)[0]]]) <= 1 for e in range(E)]

    def _rows_aggregate(self, vectorised: bool) -> list[cp.Constraint]:
        """(26) as ``1 - e^{-eta c} <= S/I`` with one total ``I`` per receiver group.

        ``t_g >= ln(I_g)`` (log-sum-exp rows: noise and every received term of the group), then
        per link the linear row ``ln(alpha) + b c + t_g - c1 - q~ <= 0``.  Groups: one per band
        (paper: ``I = sigma + sum of all received powers``) or one per receiver and band
        (physical: ``I_j = sigma + sum_k h_kj P_k``, ``P_k >= sum_l p_kl`` the transmitter's
        total on the band, ``h_kj`` with the distance's linear minorant).

        With an interference scale s < 1 every heard term is scaled, the link's own signal too,
        so ``e^t_g = sigma + s (sum of the group's terms)``; the link's own received power
        counts in full in ``I = sigma + s (T - S) + S``, and a variable per link
        ``v_e >= ln(e^t_g + (1 - s) S)`` takes the place of ``t_g`` in its row (one more cone
        per link; in the high-SINR start the ``(1 - s) S`` term is off, which over-states
        ``I - S`` by ``s S``: still an inner approximation).
        """
        E, B, model, c1 = self.E, self.B, self.channel.heard, self.c1e
        ls = self._lscale
        lsig_b = np.array([math.log(bd.noise_w) for bd in self.channel.bands])
        c1_b = np.array([bd.c1 for bd in self.channel.bands])
        c2_b = np.array([bd.c2 for bd in self.channel.bands])
        cons: list[cp.Constraint] = []
        if model == "paper":
            G, grp_band, grp_of = B, np.arange(B), self.band
            self.t = cp.Variable(G, name="ln_total_received")
            GS = sp.csr_matrix((np.ones(E), (np.arange(E), grp_of)), shape=(E, G))
            # terms: G noise terms, then one received power per link, switched by m (= on;
            # 0 for the high-SINR I - S)
            term_grp = np.r_[np.arange(G), grp_of]
            z = cp.hstack([lsig_b - self.t, c1 + ls + self.qt - GS @ self.t])
            self.m = cp.Parameter(E, nonneg=True, name="received_on")
        else:
            # receiver groups (j, b) and transmitter totals (k, b)
            gkeys, grp_of = np.unique(self.rx * B + self.band, return_inverse=True)
            tkeys, tx_of = np.unique(self.tx * B + self.band, return_inverse=True)
            G, Tt = len(gkeys), len(tkeys)
            grp_node, grp_band = gkeys // B, gkeys % B
            tx_node, tx_band = tkeys // B, tkeys % B
            self.t = cp.Variable(G, name="ln_total_heard")
            self.ptot = cp.Variable(Tt, name="ln_total_sent")
            TS = sp.csr_matrix((np.ones(E), (np.arange(E), tx_of)), shape=(E, Tt))
            TR = sp.csr_matrix((np.ones(E), (tx_of, np.arange(E))), shape=(Tt, E))
            cons.append(TR @ cp.multiply(self.on, cp.exp(self.pt - TS @ self.ptot)) <= 1)
            # a floor far below any power that matters keeps a silent transmitter's total finite;
            # the cap is the budget, or the floor + 1 for a transmitter with every link off
            lp_tx = np.array([self.lpmax_e[tx_of == k].max() for k in range(Tt)])
            self._ptot_floor, self._tx_of = lp_tx - 40.0, tx_of
            self.ptot_hi = cp.Parameter(Tt, name="ln_total_sent_cap")
            cons += [self.ptot >= self._ptot_floor, self.ptot <= self.ptot_hi]
            # (10) on the totals (P_k >= sum_l p_kl): one cone per transmitter and band
            # instead of one per link
            nodes_tx = sorted(set(tx_node.tolist()))
            TB = sp.csr_matrix((np.ones(Tt), ([nodes_tx.index(k) for k in tx_node],
                                              np.arange(Tt))), shape=(len(nodes_tx), Tt))
            self.p_rel = cp.exp(self.ptot - lp_tx)
            cons.append(TB @ self.p_rel <= 1)
            # heard terms: group g = (j, b) hears every transmitter total (k, b), k != j
            hg, ht = np.nonzero((grp_band[:, None] == tx_band[None, :])
                                & (grp_node[:, None] != tx_node[None, :]))
            Th = len(hg)
            uniq, term_pair = np.unique(tx_node[ht] * self.n + grp_node[hg],
                                        return_inverse=True)
            w = self._distance_minorants(uniq)
            HG = sp.csr_matrix((np.ones(Th), (np.arange(Th), hg)), shape=(Th, G))
            HT = sp.csr_matrix((np.ones(Th), (np.arange(Th), ht)), shape=(Th, Tt))
            HW = sp.csr_matrix((c2_b[grp_band[hg]], (np.arange(Th), term_pair)),
                               shape=(Th, len(self.kj)))
            term_grp = np.r_[np.arange(G), hg]
            z = cp.hstack([lsig_b[grp_band] - self.t,
                           c1_b[grp_band[hg]] + ls + HT @ self.ptot - HW @ w - HG @ self.t])
            # (group of link e, transmitter total of link e): the own-transmitter term
            self._own_term = np.array([np.nonzero((hg == grp_of[e]) & (ht == tx_of[e]))[0][0]
                                       for e in range(E)], int)
            # heard terms are switched only for the high-SINR I - S, which is possible only on
            # a matching; elsewhere a parameter per term would just slow the compilation down
            # (scaled, the high-SINR start keeps them all: see above)
            if not ls and self.high_sinr_possible():
                self.m = cp.Parameter(Th, nonneg=True, name="heard_on")
        nt = len(term_grp)
        self._n_noise, self._grp_of = G, grp_of
        # t_g in [tlo, tmax]: tmax above anything the group can hear; a group whose links are
        # all off is held just below it (where its row always holds)
        self.tlo = cp.Parameter(G, name="ln_total_floor")
        self.tmax = cp.Parameter(G, name="ln_total_cap")
        self._lsig_g, self._grp_band = lsig_b[grp_band], grp_band
        cons += [self.t <= self.tmax, self.t >= self.tlo]
        # the noise terms (first G) are never switched
        ez = cp.exp(z)
        if self.m is not None:
            ez = cp.hstack([ez[:G], cp.multiply(self.m, ez[G:])])
        if vectorised:
            RS = sp.csr_matrix((np.ones(nt), (term_grp, np.arange(nt))), shape=(G, nt))
            cons.append(RS @ ez <= 1)
        else:
            for g in range(G):
                cons.append(cp.sum(ez[np.nonzero(term_grp == g)[0]]) <= 1)
        GE = sp.csr_matrix((np.ones(E), (np.arange(E), grp_of)), shape=(E, G))
        lt = GE @ self.t
        if ls:
            self.v = cp.Variable(E, name="ln_total_link")
            self.own = cp.Parameter(E, nonneg=True, name="own_signal_on")
            l1s = math.log1p(-self.channel.interference_scale)
            cons.append(cp.exp(lt - self.v)
                        + cp.multiply(self.own, cp.exp(c1 + l1s + self.qt - self.v)) <= 1)
            # above anything the group hears plus the link's own signal (finite when off)
            cons.append(self.v <= GE @ self.tmax + 1.0)
            lt = self.v
        cons.append(self.la + cp.multiply(self.bc, self.c) + cp.multiply(self.row, lt)
                    - c1 - self.qt <= 0)
        return cons

    def supported_capacity(self) -> np.ndarray:
        """Per link, the largest ``c`` its row allows at the solved point's powers (model units).

        The solver's own ``c`` is 0 on a link that carries nothing this iteration, although the
        link's power still supports a capacity; linearising there would fix it to zero for good
        and freeze the routing after one iteration.  At the supported capacity the solved point
        is feasible for the next subproblem with its row tight.
        """
        K = self.channel.K
        if self.formulation == "aggregate":
            # S / I = e^(c1 + q~ - t_g) (or - v_e, scaled); C = -K ln(1 - S / I)
            lt = self.t.value[self._grp_of] if self.v is None else self.v.value
            lr = self.c1e + self.qt.value - lt
            return -K * np.log1p(-np.exp(np.minimum(lr, -1e-12)))
        terms, RA = self._ratio
        cols_a = self._terms[1]
        mult = np.r_[np.ones(self.E), self.on.value[cols_a]]
        # (noise + interference) / S summed per row: 1 / SINR
        inv = RA.T @ (mult * np.exp(terms.value))
        return K * np.log1p(1.0 / np.maximum(inv, 1e-300))

    def high_sinr_possible(self) -> bool:
        """Whether the high-SINR subproblem can be feasible at all with every candidate on.

        It asks SINR >= 1 of every link (C = K ln SINR >= 0).  Under the printed (22) two links
        of a band cannot both have it; physically neither can two links of one transmitter or
        into one receiver on a band (each hears the other at its own gain).  With an
        interference scale s < 1 the start counts ``I - S`` as ``sigma + s T`` (the aggregate
        rows), and summing ``S >= sigma + s T`` over the links of a band (paper), into one
        receiver or out of one transmitter (physical) needs s times their number below 1.
        """
        model, s = self.channel.heard, self.channel.interference_scale
        if model == "none" or self.P <= 1:
            return True
        pi = [i for i, _ in self.pairs]
        pj = [j for _, j in self.pairs]
        if s < 1.0:
            if model == "paper":
                return s * self.P < 1.0
            most = max(max(pi.count(i) for i in set(pi)), max(pj.count(j) for j in set(pj)))
            return s * most < 1.0
        if model == "paper":
            return False
        return len(set(pi)) == self.P and len(set(pj)) == self.P

    def set_linearisation(self, ct: np.ndarray, active: np.ndarray, x_lin: np.ndarray,
                          high_sinr: bool = False) -> None:
        """Parameters of (27)-(28) around capacities ``ct`` and positions ``x_lin``.

        ``active`` false fixes a link to zero: its row is switched off and, unless it has a
        floor, it is removed from every sum of received or sent power.  ``high_sinr``: ``C ~ K
        ln SINR`` instead.  Needs ``x0`` and ``radius`` set.
        """
        E, eta = self.E, self.channel.eta
        if high_sinr:
            la, b = np.zeros(E), np.full(E, eta)
        else:
            y = eta * np.where(active, ct, 1.0)
            # ln(e^y - 1) and beta = eta e^y / (e^y - 1), stable for large y
            beta = eta / -np.expm1(-y)
            la = y + np.log(-np.expm1(-y)) - beta * y / eta
            # aggregate rows approximate ln(1 - e^{-eta c}) = ln(e^{eta c} - 1) - eta c
            b = beta if self.formulation == "pairwise" else eta / np.expm1(y)
        sends = active | self.floored
        on = sends.astype(float)
        # q~ floor: far below the noise, and low enough that a switched-off link's power stays
        # within its budget wherever the trust region lets the two ends go
        x0, R = self.x0.value, float(self.radius.value)
        d_far = np.linalg.norm(x0[self.tx] - x0[self.rx], axis=1) + 2 * R
        qlo = np.minimum(self.lsig_e - self.c1e - _OFF, self.lpmax_e - self.c2e * d_far - 3.0)
        self.qlo.value = qlo
        if self.formulation == "pairwise":
            # a switched-off row: every term (noise, interferer at full power and at the
            # closest the trust region allows) at most e^-OFF
            pos = x0[:, None, :] - x0[None, :, :]
            d_all = float(np.max(np.linalg.norm(pos, axis=2))) + 2 * R
            far = float(np.max(self.lpmax_e)) + float(np.max(self.c2e)) * d_all
            la_off = qlo + np.minimum(self.c1e - self.lsig_e, -far) - _OFF
        else:
            # the aggregate row of a switched-off link is its q~ floor
            la_off = qlo + self.c1e
        # a floored link's p~ (and, under the printed (22), its q~) is free above its floor
        self.qhi.value = np.where(active | (self.floored & self._q_floor), self.lcap_e,
                                  qlo + 1.0)
        self.phi.value = np.where(sends, self.lcap_e, qlo + self.c2e * d_far + 2.0)
        if self.formulation == "aggregate":
            live = np.zeros(len(self._lsig_g), bool)
            live[self._grp_of[active]] = True
            c2_b = np.array([bd.c2 for bd in self.channel.bands])
            tmax = (self._t_top + 4.0 * c2_b * R + 5.0)[self._grp_band]
            self.tmax.value = tmax
            self.tlo.value = np.where(live, self._lsig_g, tmax - 1.0)
            if self.channel.heard == "physical":
                sending = np.zeros(len(self._ptot_floor), bool)
                sending[self._tx_of[sends]] = True
                lp_tx = self._ptot_floor + 40.0
                self.ptot_hi.value = np.where(sending, lp_tx, self._ptot_floor + 1.0)
        self.la.value = np.where(active, la, la_off)
        self.bc.value = np.where(active, b, 0.0)
        self.on.value = on
        self.row.value = active.astype(float)
        self.cub.value = np.where(active, self.c_max, 0.0)
        if self.uR is not None:
            u = np.zeros((len(self.kj), 2))
            u[:, 0] = 1.0
            for m, (k, j) in enumerate(self.kj):
                v = x_lin[k] - x_lin[j]
                nv = float(np.linalg.norm(v))
                if nv > 1e-9:
                    u[m] = v / nv
            self.u = u
            self.uR.value = R * u
            self.ux0.value = np.sum(u * (self._Dk @ x0), axis=1)
        if self.own is not None:
            # scaled rows: the own signal in full, but for the high-SINR I - S (over-stated)
            self.own.value = np.full(E, 0.0 if high_sinr else 1.0)
        if self.m is not None and self.channel.heard == "paper":
            # high-SINR: I - S, with at most one link on a band that is the noise alone (or,
            # scaled, I - S over-stated as sigma + s T); floored links without a row are heard
            self.m.value = np.where(active, 0.0, on) if high_sinr and self.own is None else on
        elif self.m is not None:
            m = np.ones(self.m.shape)
            if high_sinr:
                # I - S: receiver j's group without its (only) transmitter
                m[self._own_term[active]] = 0.0
            self.m.value = m

    def is_dpp(self) -> bool:
        """Whether re-solves only map parameters (no recompilation)."""
        return self.problem.is_dcp(dpp=True)

    def solve(self) -> tuple[str, float]:
        """Solve with the current parameters: (status, seconds inside the solver).

        Each setting of ``_CLARABEL_RETRIES`` in turn until one ends "optimal"; if none does,
        the first that ended "optimal_inaccurate" is solved again and its point returned (plans
        are re-checked exactly either way).  Solver options do not touch the compiled problem.
        """
        status, spent, inaccurate = "solver_error", 0.0, None
        for options in (*_CLARABEL_RETRIES, None):
            if options is None:
                if inaccurate is None:
                    break
                options = inaccurate
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    # "solution may be inaccurate", and overflows of cvxpy evaluating the
                    # objective at a failed solve's (e.g. iteration limit) point: the status
                    # says so
                    warnings.simplefilter("ignore", UserWarning)
                    warnings.simplefilter("ignore", RuntimeWarning)
                    self.problem.solve(solver=SOLVER, ignore_dpp=False, **options)
            except cp.SolverError:
                spent += time.perf_counter() - t0
                status = "solver_error"
                continue
            finally:
                if not self.compiled and self.problem.compilation_time:
                    self.compile_s = float(self.problem.compilation_time)
                    self.compiled = True
            st = self.problem.solver_stats
            spent += float(st.solve_time if st and st.solve_time else 0.0)
            status = self.problem.status
            if status == cp.OPTIMAL or options is inaccurate:
                break
            if status == cp.OPTIMAL_INACCURATE and inaccurate is None:
                inaccurate = options
        return status, spent
