"""The projection (25): targets ``x_hat`` onto the end-to-end rate constraints (8)-(12).

Model (Section V)
-----------------
* Path loss (19) per band, in dB: ``l = c1_db - c2_db_per_m * d`` and ``h = 10^(l/10)``.
  In the natural-log form of (26) the same gain is ``h = exp(c1 - c2 d)`` with
  ``c1 = c1_db ln(10)/10`` and ``c2 = c2_db_per_m ln(10)/10`` (nepers of power per metre);
  :class:`Band` converts once, everything below (26) uses the natural-log constants.
* Capacity (21) ``C = K ln(1 + SINR)`` (``K`` in rate units per nat, demands ``a_i`` in the
  same rate units) and SINR (22) with the receiver noise ``sigma = noise_w`` (W), powers in W.
  Interference, per band, over every other candidate link ``(k, l)`` of that band:
  ``paper`` sums ``h_kl p_kl`` as printed; ``physical`` sums ``h_kj p_kl`` (what receiver ``j``
  hears), skipping ``j``'s own transmissions (a node does not receive while it sends on a
  band); ``none`` has no interference.
* Variables: positions of mobile nodes, per band-link log-power ``p~ = ln p`` and received
  log-power ``q~`` (29), per band-link capacity ``c^f_ij``, per flow per link rate ``r^phi_ij``.
  (9) and (12) are merged into ``sum_phi r_ij <= sum_f c^f_ij``.  Flow balance (11) is written
  as an equality at every node but the flow's destination: with ``sum_i a_i = 0`` the
  inequalities (11) force it anyway, and the equality keeps conservation exact to the solver's
  tolerance.  A flow never leaves its own destination.

Sequential convex approximation (26)-(30)
-----------------------------------------
Around ``c~`` the capacity constraint (26) becomes (27)-(28) with ``eta = 1/K``,
``beta = eta e^{eta c~} / (e^{eta c~} - 1)``, ``alpha = (e^{eta c~} - 1) e^{-beta c~}``.
``ln(e^{eta c} - 1)`` is concave, so its tangent is an upper bound: (28) implies (26), every
subproblem is an inner approximation and its solutions are feasible for (25).  The relaxed (30)
is written exponentiated, ``sum_t exp(z_t) <= 1`` per link, with all rows in one vector
expression ``z`` and a sparse row sum (cvxpy canonicalises ``log_sum_exp(z_row) <= 0`` into
the same exponential cones); one cvxpy expression per link is 3-7x slower to build.

* ``paper``: ``z = ln(alpha_ij) + beta_ij c_ij - q~_ij + {ln(sigma) - c1, q~_kl}``.
* ``physical``: the interferer's term is ``p~_kl - c2 ||x_k - x_j||``, concave in ``x``.  The
  distance is replaced by its linear minorant ``u_kj . (x_k - x_j) <= ||x_k - x_j||`` with
  ``u_kj`` the unit vector at the current iterate (Cauchy-Schwarz): interference is
  over-estimated, the subproblem stays an inner approximation, and it is exact at the
  linearisation point, so the previous iterate stays feasible and the objective never rises.
* ``none``: the noise term only.

The high-SINR problem (``C ~ K ln SINR``) is the same subproblem with ``alpha = 1``,
``beta = eta`` (the limit of (27) for large ``c~``); it is an inner approximation too.  It is
the start where it meets every demand; otherwise (DESIGN.md, "Interference": under the printed
(22) at most one link can have SINR >= 1) the start is the current configuration with each
node's ``p_max`` split evenly over its links, whose exact capacities satisfy (28) with
equality.  Demands are elastic (``a_i - s_i``, ``s_i >= 0`` penalised), so every subproblem is
feasible; slack left at convergence is unmet demand.  Links whose capacity falls below a
threshold are fixed to zero for the rest of the projection (the approximation is not valid at
``c~ = 0``): parameters switch their row off and remove them as interferers, so the problem
structure never changes.  Stopping rule: relative change of the subproblem objective below
``tolerance``, or ``max_iterations``.  Then up to two polishing re-solves fix to zero the links
that carry less than 1% of the largest demand (the interior point leaves such trickles of
split flow), each kept only if the objective does not get worse.

The subproblem's objective is ``||x - x_hat||^2`` normalised to <= ~1 over the trust region,
plus ``slack_penalty`` per unit of unmet fraction of each demand, plus tie-breakers of 1e-6
(total power / p_max) and 1e-4 (total rate / total demand) that make the solution unique and
remove circulations; the plan reports the unnormalised ``sum ||x - x_hat||^2`` in m^2.

After the last subproblem powers are tightened: first (30)'s relaxation (``p = e^{q~ + c2 d}``),
then, at the planned positions, to the componentwise least powers that give every link exactly
the capacity its flows use (the linear system of SINR targets; it exists because the solution
is a feasible point and it is below it, so budgets (10) still hold).  Links that carry nothing
are switched off.  Finally every constraint is re-checked numerically with the exact (19),
(21), (22) (:func:`check_plan`); a plan is ``feasible`` only if that check passes and no demand
is unmet.  :class:`Planner` keeps :attr:`Planner.last_feasible`; callers apply that, never an
infeasible projection.

Solver: Clarabel, an interior-point solver with native exponential and second-order cones,
accurate to ~1e-8 (needed to re-check (8)-(12) at 1e-7; if it stalls it is retried with
shorter steps, then without equilibration); SCS is first-order and too inaccurate
for that, ECOS is not installed and less robust on exponential cones, OSQP cannot express them.
The subproblem is built once per candidate-link structure as a DPP problem: every later solve
(SCA iterations, later projections) only maps new parameter values.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

INTERFERENCE_MODELS = ("paper", "physical", "none")
CANDIDATE_RULES = ("all", "gain")
STARTS = ("auto", "high_sinr", "split")
SOLVER = "CLARABEL"
#: ln(10)/10: a power ratio in dB times this is its natural log, h = 10^(l/10) = e^(l ln10/10)
DB_TO_NEPER = math.log(10.0) / 10.0
#: log-domain offset that removes a link fixed to zero from its row and from others' rows:
#: e^-80 ~ 2e-35, far below any term that matters, and well inside the solver's range
_OFF = 80.0
#: capacity bound of a link not fixed to zero (never binding: capacities are O(K ln SNR))
_C_FREE = 1e6
#: weights, in units of the normalised move cost (<= 1 at the current positions), of the
#: tie-breakers that make the solution unique: total power relative to p_max, and total rate
#: relative to the total demand (removes circulations).  Small enough not to move positions.
_W_POWER = 1e-6
_W_RATE = 1e-4
#: after convergence, links carrying less than this fraction of the largest demand are pruned
#: (a re-solve per round)
_PRUNE = 1e-2
_PRUNE_ROUNDS = 2
_CLARABEL_RETRIES = ({}, {"max_step_fraction": 0.9}, {"equilibrate_enable": False})


@dataclass(frozen=True)
class Band:
    """One frequency band of the exponential path loss (19); dB constants as configured."""

    c1_db: float
    c2_db_per_m: float
    noise_w: float

    @property
    def c1(self) -> float:
        """c1 of (26), natural log."""
        return self.c1_db * DB_TO_NEPER

    @property
    def c2(self) -> float:
        """c2 of (26), natural log per metre."""
        return self.c2_db_per_m * DB_TO_NEPER

    def gain(self, d: np.ndarray | float) -> np.ndarray:
        """h = 10^(l/10) with l from (19)."""
        return 10.0 ** ((self.c1_db - self.c2_db_per_m * np.asarray(d, float)) / 10.0)


@dataclass(frozen=True)
class Channel:
    """The planner's channel: bands, K of (21), the interference model of (22)."""

    bands: tuple[Band, ...]
    K: float
    interference: str = "paper"

    def __post_init__(self) -> None:
        if self.interference not in INTERFERENCE_MODELS:
            raise ValueError(f"interference must be one of {INTERFERENCE_MODELS}")
        if not self.bands or self.K <= 0:
            raise ValueError("a channel needs at least one band and K > 0")

    @property
    def eta(self) -> float:
        """eta = 1/K of (26)."""
        return 1.0 / self.K


@dataclass(frozen=True)
class Node:
    """A node: ``position`` (current, or planned in a :class:`Plan`), ``target`` x_hat."""

    id: int
    position: tuple[float, float]
    target: tuple[float, float]
    fixed: bool
    p_max: float


@dataclass(frozen=True)
class Flow:
    """Flow phi: destination and the rates a_i > 0 generated at its sources."""

    dest: int
    demand: Mapping[int, float]


@dataclass(frozen=True)
class Settings:
    """How the projection is solved (config table ``[planner]``)."""

    trust_region_m: float = 20.0     # motion bound around the current positions, m
    max_iterations: int = 30         # SCA iterations (the paper's stopping rule, second part)
    tolerance: float = 1e-4          # relative change of the objective between iterations
    candidates: str = "all"          # "all" pairs, or "gain": pairs with l (19) >= min_gain_db
    min_gain_db: float = -math.inf   # at the current positions, on the best band
    slack_penalty: float = 1e3       # per unit of fractional unmet demand, vs move cost <= 1
    zero_capacity: float = 1e-3      # c~ below this times the largest demand: fixed to zero
    start: str = "auto"              # "auto": high-SINR where it meets the demand, else split
    feas_tol: float = 1e-7           # relative tolerance of the exact re-check

    def __post_init__(self) -> None:
        if self.candidates not in CANDIDATE_RULES:
            raise ValueError(f"candidates must be one of {CANDIDATE_RULES}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}")


@dataclass(frozen=True)
class PlanRequest:
    """Everything one projection needs."""

    nodes: tuple[Node, ...]
    flows: tuple[Flow, ...]
    channel: Channel
    settings: Settings = field(default_factory=Settings)


@dataclass(frozen=True)
class LinkPlan:
    """Power and planned capacity c^f_ij of one link on one band."""

    src: int
    dst: int
    band: int
    power_w: float
    capacity: float


@dataclass(frozen=True)
class FlowPlan:
    """A flow's demand and its rates r^phi_ij per link (only links that carry it)."""

    dest: int
    demand: Mapping[int, float]
    rates: Mapping[tuple[int, int], float]


@dataclass
class Plan:
    """A projection's result.  The file (``plan_io``) holds all fields up to ``solver``."""

    nodes: tuple[Node, ...]          # position = planned waypoint, target = x_hat
    channel: Channel
    links: tuple[LinkPlan, ...]
    flows: tuple[FlowPlan, ...]
    objective: float                 # sum ||x - x_hat||^2 over mobile nodes, m^2 (25)
    feasible: bool
    iterations: int
    solve_s: float
    solver: str
    unmet: dict[tuple[int, int], float] = field(default_factory=dict)  # (flow, node) -> a - sent
    violations: tuple[str, ...] = ()
    start: str = ""                  # "high_sinr" or "split"
    compile_s: float = 0.0           # cvxpy canonicalisation (first solve of a structure)
    solver_s: float = 0.0            # inside Clarabel, summed over the subproblems
    subproblems: int = 0
    initial: Plan | None = None      # the high-SINR solution, when it was the start

    def total_power(self) -> float:
        """Sum of all transmit powers, W."""
        return float(sum(lk.power_w for lk in self.links))


# ---------------------------------------------------------------------------------------------
# Exact channel: (19), (21), (22)

def _interference_matrix(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                         channel: Channel) -> np.ndarray:
    """G with interference (22) at link e = (G p)_e, for band-links (tx, rx, band)."""
    E = len(tx)
    G = np.zeros((E, E))
    if channel.interference == "none" or E == 0:
        return G
    same = (band[:, None] == band[None, :]) & ~np.eye(E, dtype=bool)
    if channel.interference == "paper":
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
    return G


def _own_gain(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
              channel: Channel) -> np.ndarray:
    d = np.linalg.norm(pos[tx] - pos[rx], axis=1)
    return np.array([channel.bands[b].gain(d[e]) for e, b in enumerate(band)])


def exact_capacities(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                     power: np.ndarray, channel: Channel) -> np.ndarray:
    """C^f_ij (21) with SINR (22) under ``channel.interference``, exact (19) gains."""
    h = _own_gain(pos, tx, rx, band, channel)
    G = _interference_matrix(pos, tx, rx, band, channel)
    sigma = np.array([channel.bands[b].noise_w for b in band])
    sinr = h * power / (sigma + G @ power)
    return channel.K * np.log1p(sinr)


def _least_powers(pos: np.ndarray, tx: np.ndarray, rx: np.ndarray, band: np.ndarray,
                  gamma: np.ndarray, channel: Channel) -> np.ndarray | None:
    """Componentwise least p with SINR_e >= gamma_e: (I - diag(gamma/h) G) p = gamma sigma/h."""
    h = _own_gain(pos, tx, rx, band, channel)
    G = _interference_matrix(pos, tx, rx, band, channel)
    sigma = np.array([channel.bands[b].noise_w for b in band])
    on = gamma > 0
    p = np.zeros(len(tx))
    if not on.any():
        return p
    g, hh = gamma[on], h[on]
    A = np.eye(int(on.sum())) - (g / hh)[:, None] * G[np.ix_(on, on)]
    try:
        sol = np.linalg.solve(A, g * sigma[on] / hh)
    except np.linalg.LinAlgError:
        return None
    # a negative entry means the targets are out of reach (spectral radius >= 1)
    if not np.all(np.isfinite(sol)) or np.any(sol < 0):
        return None
    p[on] = sol
    return p


def check_plan(plan: Plan, current: Mapping[int, Sequence[float]] | None = None,
               trust_region_m: float | None = None, tol: float = 1e-7) -> list[str]:
    """Every violated constraint of ``plan``, recomputed from its positions and powers alone.

    (8)/(21)/(22): capacity <= exact C^f_ij; (10): budgets; (9)+(12): sum of flow rates <=
    sum over bands of capacities; (11): flow balance against the demands; rates and powers
    non-negative; and, given ``current``, fixed nodes unmoved and motion within the trust region.
    Tolerances are relative (``tol``) with an absolute floor of ``tol`` times the largest
    demand or power budget.
    """
    out: list[str] = []
    idx = {nd.id: k for k, nd in enumerate(plan.nodes)}
    pos = np.array([nd.position for nd in plan.nodes], float)
    links = plan.links
    a_ref = max([1.0] + [abs(v) for f in plan.flows for v in f.demand.values()])
    if links:
        tx = np.array([idx[lk.src] for lk in links])
        rx = np.array([idx[lk.dst] for lk in links])
        band = np.array([lk.band for lk in links])
        p = np.array([lk.power_w for lk in links])
        cap = np.array([lk.capacity for lk in links])
        C = exact_capacities(pos, tx, rx, band, p, plan.channel)
        for k, lk in enumerate(links):
            if p[k] < 0 or cap[k] < 0:
                out.append(f"link {lk.src}->{lk.dst} band {lk.band}: negative power/capacity")
            if cap[k] > C[k] * (1 + tol) + tol * a_ref:
                out.append(f"(8) link {lk.src}->{lk.dst} band {lk.band}: capacity {cap[k]:.9g}"
                           f" > exact C {C[k]:.9g}")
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


# ---------------------------------------------------------------------------------------------
# Candidate links

def candidate_pairs(nodes: Sequence[Node], flows: Sequence[Flow], channel: Channel,
                    settings: Settings) -> list[tuple[int, int]]:
    """Directed candidate pairs (node indices): all, or l (19) >= min_gain_db on a band.

    A node that is the destination of every flow and generates nothing never transmits
    (e.g. the base station of Fig. 3): links out of it are not candidates.
    """
    n = len(nodes)
    pos = np.array([nd.position for nd in nodes], float)
    dests = {f.dest for f in flows}
    sources = {i for f in flows for i, a in f.demand.items() if a > 0}
    silent = {nd.id for nd in nodes
              if nd.id in dests and nd.id not in sources and all(f.dest == nd.id for f in flows)}
    pairs = []
    for i in range(n):
        if nodes[i].id in silent:
            continue
        for j in range(n):
            if i == j:
                continue
            if settings.candidates == "gain":
                d = float(np.linalg.norm(pos[i] - pos[j]))
                best = max(b.c1_db - b.c2_db_per_m * d for b in channel.bands)
                if best < settings.min_gain_db:
                    continue
            pairs.append((i, j))
    return pairs


# ---------------------------------------------------------------------------------------------
# The DPP subproblem (30)

class Subproblem:
    """One cvxpy problem for a node set, candidate pairs, bands and flows; DPP-parametrised.

    Parameters (set per solve): current positions ``x0`` and trust radius, scaled targets,
    ``ln(alpha)``, ``beta``, the zero-link switches, the linearisation directions ``u``
    (physical), demands and slack weights.  ``vectorised=False`` builds one ``log_sum_exp`` per
    link instead (same problem; for the benchmark).
    """

    def __init__(self, nodes: Sequence[Node], pairs: Sequence[tuple[int, int]],
                 flows: Sequence[Flow], channel: Channel, vectorised: bool = True) -> None:
        t0 = time.perf_counter()
        self.channel = channel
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
        lsig = np.array([math.log(channel.bands[b].noise_w) for b in self.band])
        self.c2e = c2

        # variables
        self.x = cp.Variable((n, 2), name="x")
        self.qt = cp.Variable(E, name="q_tilde")
        self.pt = cp.Variable(E, name="p_tilde")
        self.c = cp.Variable(E, nonneg=True, name="c")
        self.r = cp.Variable((F, P), nonneg=True, name="r")
        self.s = cp.Variable((F, n), nonneg=True, name="slack")
        # parameters
        self.x0 = cp.Parameter((n, 2), name="x_current")
        self.radius = cp.Parameter(nonneg=True, name="trust_region")
        self.scale = cp.Parameter(nonneg=True, name="position_scale")
        self.xhs = cp.Parameter((len(self.mobile), 2), name="x_hat_scaled")
        self.la = cp.Parameter(E, name="ln_alpha")
        self.beta = cp.Parameter(E, nonneg=True, name="beta")
        self.off = cp.Parameter(E, nonpos=True, name="zero_link_offset")
        self.cub = cp.Parameter(E, nonneg=True, name="c_bound")
        self.a = cp.Parameter((F, n), nonneg=True, name="demand")
        self.ws = cp.Parameter((F, n), nonneg=True, name="slack_weight")
        self.wr = cp.Parameter(nonneg=True, name="rate_weight")

        cons = []
        if len(self.fixed):
            cons.append(self.x[self.fixed] == self.x0[self.fixed])
        if len(self.mobile):
            cons.append(cp.norm(self.x[self.mobile] - self.x0[self.mobile], 2, axis=1)
                        <= self.radius)
        # (29) relaxed: q~ + c2 ||x_i - x_j|| <= p~
        Dp = sp.csr_matrix((np.r_[np.ones(P), -np.ones(P)], (np.r_[np.arange(P), np.arange(P)],
                            np.r_[pi, pj])), shape=(P, n))
        dist = cp.norm(Dp @ self.x, 2, axis=1) if P else None
        Sel = sp.csr_matrix((np.ones(E), (np.arange(E), self.pair_of)), shape=(E, P))
        if E:
            cons.append(self.qt + cp.multiply(c2, Sel @ dist) <= self.pt)
            # (10): sum_j sum_f p_ij <= p_max
            txn = sorted(set(self.tx.tolist()))
            Out = sp.csr_matrix((np.ones(E), ([txn.index(t) for t in self.tx], np.arange(E))),
                                shape=(len(txn), E))
            # in units of p_max (e^(p~ - ln p_max)): budgets of 1e-5 W stay well scaled
            lpmax = np.log([nodes[t].p_max for t in self.tx])
            self.p_rel = cp.exp(self.pt - lpmax)
            cons.append(Out @ self.p_rel <= 1)
            cons.append(self.c <= self.cub)
            # (9) + (12)
            BandSum = sp.csr_matrix((np.ones(E), (self.pair_of, np.arange(E))), shape=(P, E))
            cons.append(cp.sum(self.r, axis=0) <= BandSum @ self.c)
            cons += self._capacity_rows(vectorised, c1, c2, lsig)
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
            if rzero.any():
                cons.append(cp.multiply(rzero, self.r) == 0)
        cons.append(self.s <= self.a)
        obj = cp.sum(cp.multiply(self.ws, self.s)) + self.wr * cp.sum(self.r)
        if len(self.mobile):
            obj += cp.sum_squares(self.scale * self.x[self.mobile] - self.xhs)
        if E:
            obj += _W_POWER * cp.sum(self.p_rel)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.build_s = time.perf_counter() - t0
        self.compiled = False
        self.compile_s = 0.0

    def _capacity_rows(self, vectorised: bool, c1: np.ndarray, c2: np.ndarray,
                       lsig: np.ndarray) -> list[cp.Constraint]:
        """(30): per link e, sum over its terms of exp(z) <= 1 (noise term + interferers)."""
        E, model = self.E, self.channel.interference
        # interference terms (row link e, interferer g): same band, g != e; physical: the
        # receiver's own transmissions are not heard
        mask = (self.band[:, None] == self.band[None, :]) & ~np.eye(E, dtype=bool)
        if model == "none":
            mask[:] = False
        elif model == "physical":
            mask &= self.tx[None, :] != self.rx[:, None]
        rows_a, cols_a = np.nonzero(mask)
        rows, cols = rows_a.tolist(), cols_a.tolist()
        A = self.la + cp.multiply(self.beta, self.c) - self.qt
        noise = lsig - c1
        self.u = None
        if model == "physical":
            # node pairs (k, j) = (transmitter of g, receiver of e) of every interference term
            keys = self.tx[cols_a] * self.n + self.rx[rows_a]
            uniq, term_pair = np.unique(keys, return_inverse=True)
            self.kj = [(int(k) // self.n, int(k) % self.n) for k in uniq]
            M = len(self.kj)
            self.u = cp.Parameter((max(M, 1), 2), name="u")
            if M:
                Dk = sp.csr_matrix((np.r_[np.ones(M), -np.ones(M)],
                                    (np.r_[np.arange(M), np.arange(M)],
                                     np.r_[[k for k, _ in self.kj], [j for _, j in self.kj]])),
                                   shape=(M, self.n))
                w = cp.sum(cp.multiply(self.u[:M], Dk @ self.x), axis=1)
        if vectorised:
            Tn = len(rows)
            RA = sp.csr_matrix((np.ones(E + Tn), (np.arange(E + Tn), np.r_[np.arange(E),
                                rows_a])), shape=(E + Tn, E))
            z = RA @ A + np.r_[noise, np.zeros(Tn)]
            if Tn:
                RG = sp.csr_matrix((np.ones(Tn), (E + np.arange(Tn), cols_a)),
                                   shape=(E + Tn, E))
                if model == "paper":
                    z = z + RG @ (self.qt + self.off)
                else:
                    RW = sp.csr_matrix((c2[rows_a], (E + np.arange(Tn), term_pair)),
                                       shape=(E + Tn, len(self.kj)))
                    z = z + RG @ (self.pt + self.off) - RW @ w
            return [RA.T @ cp.exp(z) <= 1]
        # one expression per link, the same rows
        out = []
        by_row: dict[int, list[int]] = {}
        for t, e in enumerate(rows):
            by_row.setdefault(e, []).append(t)
        for e in range(E):
            terms = [A[e] + noise[e]]
            for t in by_row.get(e, []):
                g = cols[t]
                if model == "paper":
                    terms.append(A[e] + self.qt[g] + self.off[g])
                else:
                    terms.append(A[e] + self.pt[g] + self.off[g] - c2[e] * w[term_pair[t]])
            out.append(cp.log_sum_exp(cp.hstack(terms)) <= 0)
        return out

    def is_dpp(self) -> bool:
        """Whether re-solves only map parameters (no recompilation)."""
        return self.problem.is_dcp(dpp=True)

    def solve(self) -> tuple[str, float]:
        """Solve with the current parameters: (status, seconds inside the solver).

        Clarabel's defaults first; if it stalls (exponential cones with very unequal scales
        can end in "insufficient progress"), again with shorter steps, then without
        equilibration.  Solver options do not touch the compiled DPP problem.
        """
        status, spent = "solver_error", 0.0
        for options in _CLARABEL_RETRIES:
            t0 = time.perf_counter()
            try:
                with warnings.catch_warnings():
                    # "solution may be inaccurate": the status says so; plans are re-checked
                    warnings.simplefilter("ignore", UserWarning)
                    self.problem.solve(solver=SOLVER, ignore_dpp=False, **options)
            except cp.SolverError:
                spent += time.perf_counter() - t0
                continue
            finally:
                if not self.compiled and self.problem.compilation_time:
                    self.compile_s = float(self.problem.compilation_time)
                    self.compiled = True
            st = self.problem.solver_stats
            spent += float(st.solve_time if st and st.solve_time else 0.0)
            status = self.problem.status
            if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                break
        return status, spent


# ---------------------------------------------------------------------------------------------
# The planner

@dataclass
class _Iterate:
    x: np.ndarray
    qt: np.ndarray
    pt: np.ndarray
    c: np.ndarray
    r: np.ndarray
    s: np.ndarray
    value: float


class Planner:
    """Repeated projections (25) for one team; keeps the last feasible plan.

    ``project()`` always returns the new projection.  If it is infeasible (a demand cannot be
    met within the trust region, or the exact re-check fails) it says so (``feasible`` false,
    ``unmet``, ``violations``) and :attr:`last_feasible` is left unchanged: that is the plan a
    caller applies.  Subproblems are cached per candidate-link structure and re-solved with new
    parameter values (DPP), so only the first projection of a structure compiles.
    """

    def __init__(self, request: PlanRequest, vectorised: bool = True) -> None:
        self.request = request
        self.vectorised = vectorised
        self.last_feasible: Plan | None = None
        self.cache: dict[tuple, Subproblem] = {}
        ids = [nd.id for nd in request.nodes]
        if len(set(ids)) != len(ids):
            raise ValueError("node ids must be unique")
        self._check_flows(request.flows)

    def _check_flows(self, flows: Sequence[Flow]) -> None:
        ids = [nd.id for nd in self.request.nodes]
        for f in flows:
            if f.dest not in ids or any(i not in ids for i in f.demand):
                raise ValueError(f"flow to {f.dest}: unknown node")
            if f.dest in f.demand or any(a < 0 for a in f.demand.values()):
                raise ValueError(f"flow to {f.dest}: demands are a_i >= 0 of its sources")

    def subproblem(self, pairs: Sequence[tuple[int, int]], nodes: Sequence[Node],
                   flows: Sequence[Flow] | None = None) -> Subproblem:
        """The cached subproblem of a candidate-pair structure (built on first use)."""
        flows = self.request.flows if flows is None else flows
        key = (tuple(pairs), tuple(f.dest for f in flows))
        sub = self.cache.get(key)
        if sub is None:
            sub = Subproblem(nodes, pairs, flows, self.request.channel, self.vectorised)
            self.cache[key] = sub
        return sub

    def project(self, positions: Mapping[int, Sequence[float]] | None = None,
                targets: Mapping[int, Sequence[float]] | None = None,
                flows: Sequence[Flow] | None = None) -> Plan:
        """Project ``targets`` from ``positions`` (current), for ``flows``.

        Each defaults to the request's.  New positions, targets and demand values only set
        parameters of the cached subproblem; a new candidate-link set builds a new one.
        """
        t_start = time.perf_counter()
        req = self.request
        if flows is not None:
            self._check_flows(flows)
            req = replace(req, flows=tuple(flows))
        st = req.settings
        ch = req.channel
        nodes = tuple(replace(nd,
                              position=tuple(map(float, positions[nd.id])) if positions
                              and nd.id in positions else nd.position,
                              target=tuple(map(float, targets[nd.id])) if targets
                              and nd.id in targets else nd.target)
                      for nd in req.nodes)
        nodes = tuple(replace(nd, target=nd.position) if nd.fixed else nd for nd in nodes)
        idx = {nd.id: k for k, nd in enumerate(nodes)}
        pairs = candidate_pairs(nodes, req.flows, ch, st)
        sub = self.subproblem(pairs, nodes, req.flows)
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
        sub.scale.value = scale
        sub.xhs.value = scale * xhat[mob]
        sub.a.value = a
        sub.ws.value = np.where(a > 0, st.slack_penalty / np.where(a > 0, a, 1.0), 0.0)
        sub.wr.value = _W_RATE / max(a.sum(), 1e-12)
        eta = ch.eta
        solver_s = 0.0
        nsub = 0

        def set_linearisation(ct: np.ndarray, active: np.ndarray, x_lin: np.ndarray,
                              high_sinr: bool = False) -> None:
            if high_sinr:
                la, beta = np.zeros(E), np.full(E, eta)
            else:
                cs = np.where(active, ct, 1.0)
                beta = eta / -np.expm1(-eta * cs)
                la = np.log(np.expm1(eta * cs)) - beta * cs
            sub.la.value = np.where(active, la, -_OFF)
            sub.beta.value = np.where(active, beta, 0.0)
            sub.off.value = np.where(active, 0.0, -_OFF)
            sub.cub.value = np.where(active, _C_FREE, 0.0)
            if sub.u is not None:
                u = np.zeros(sub.u.shape)
                u[:, 0] = 1.0
                for m, (k, j) in enumerate(sub.kj):
                    v = x_lin[k] - x_lin[j]
                    nv = float(np.linalg.norm(v))
                    if nv > 1e-9:
                        u[m] = v / nv
                sub.u.value = u

        def run() -> tuple[str, _Iterate | None]:
            nonlocal solver_s, nsub
            status, ts = sub.solve()
            solver_s += ts
            nsub += 1
            if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                return status, None
            return status, _Iterate(sub.x.value.copy(), sub.qt.value.copy(),
                                    sub.pt.value.copy(), sub.c.value.copy(),
                                    sub.r.value.copy(), sub.s.value.copy(),
                                    float(sub.problem.value))

        # initial point
        initial: Plan | None = None
        it: _Iterate | None = None
        start = "split"
        ct = np.zeros(E)
        active = np.ones(E, bool)
        if E and st.start in ("auto", "high_sinr"):
            set_linearisation(ct, active, x0, high_sinr=True)
            _, hs = run()
            if hs is not None and (st.start == "high_sinr" or float(
                    np.max(hs.s / np.where(a > 0, a, 1.0), initial=0.0)) <= st.feas_tol):
                it, start = hs, "high_sinr"
                initial = self._finish(sub, nodes, x0, hs, "high_sinr", 0, t_start, 0.0,
                                       nsub, None, req.flows, high_sinr=True)
        if it is None:
            # DESIGN.md start: current positions, p_max split evenly over each node's links
            p_split = np.zeros(E)
            for t in set(sub.tx.tolist()):
                mine = sub.tx == t
                p_split[mine] = nodes[t].p_max / mine.sum()
            ct = exact_capacities(x0, sub.tx, sub.rx, sub.band, p_split, ch) if E else ct
            x_lin = x0
        else:
            ct, x_lin = it.c, it.x
        active = ct > c_zero
        # the zero-link set the current iterate was solved with (high-SINR: all links on)
        used_active = np.ones(E, bool) if it is not None else active.copy()
        prev = math.inf if it is None else it.value
        iterations = 0
        for _ in range(st.max_iterations if E else 0):
            set_linearisation(ct, active, x_lin)
            _, new = run()
            if new is None:
                break
            iterations += 1
            it, used_active = new, active.copy()
            ct, x_lin = it.c, it.x
            # fixed to zero for the rest of the projection: (27) is not valid at c~ = 0
            active &= ct > c_zero
            if abs(prev - it.value) <= st.tolerance * (1.0 + abs(it.value)):
                break
            prev = it.value
        for _ in range(_PRUNE_ROUNDS if it is not None and E and iterations else 0):
            # links left carrying a negligible rate are split-off trickles of flow (the
            # interior point never quite zeroes them): fix them to zero and re-route; kept
            # only if the objective (with the unmet-demand penalty) does not get worse
            carried = np.maximum(it.r, 0.0).sum(axis=0)[sub.pair_of]
            small = used_active & (carried < _PRUNE * a_max)
            if not small.any():
                break
            trial = used_active & ~small
            set_linearisation(it.c, trial, it.x)
            _, new = run()
            if new is None or new.value > it.value + st.tolerance * (1.0 + abs(it.value)):
                break
            it, used_active = new, trial
            iterations += 1
        if it is None and E == 0:
            it = _Iterate(x0.copy(), np.zeros(0), np.zeros(0), np.zeros(0),
                          np.zeros((F, 0)), a.copy(), math.nan)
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
        ch, st = self.request.channel, self.request.settings
        if it is None:
            # nothing solved: stay where we are, send nothing
            mob = [k for k, nd in enumerate(nodes) if not nd.fixed]
            stay = float(sum(np.sum((np.asarray(nodes[k].position) -
                                     np.asarray(nodes[k].target)) ** 2) for k in mob))
            plan = Plan(nodes, ch, (),
                        tuple(FlowPlan(f.dest, dict(f.demand), {}) for f in flows),
                        stay, False, iterations, time.perf_counter() - t_start, SOLVER,
                        {(phi, i): v for phi, f in enumerate(flows)
                         for i, v in f.demand.items()},
                        ("no subproblem solved",), start, compile_s, 0.0, nsub)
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
            # (30) tightened: the power that delivers the received power q~
            p_tight = np.where(on, np.minimum(np.exp(it.qt + sub.c2e * d), np.exp(it.pt)), 0.0)
            used = r.sum(axis=0)                          # per pair
            csum = np.zeros(sub.P)
            np.add.at(csum, sub.pair_of, np.where(on, it.c, 0.0))
            frac = np.where(csum > 0, np.minimum(1.0, used / np.where(csum > 0, csum, 1.0)), 0.)
            c_t = np.where(on, it.c, 0.0) * frac[sub.pair_of]
            gamma = np.exp(ch.eta * c_t) if high_sinr else np.expm1(ch.eta * c_t)
            gamma = np.where(c_t > 0, gamma, 0.0)
            p_least = _least_powers(x, sub.tx, sub.rx, sub.band, gamma, ch)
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
        plan = Plan(planned, ch, links, tuple(fplans), objective, False, iterations,
                    time.perf_counter() - t_start, SOLVER, unmet, (), start, compile_s, 0.0,
                    nsub)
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
