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
  band); ``none`` has no interference.  ``Channel.interference_scale`` s multiplies every
  interference term, in the subproblems and in the exact re-check alike (default 1: (22) as
  printed; 1/C for radios hopping independently over C channels, as SiK pairs with their own
  NETIDs do, each interferer taken as always on the air; 0: ``none``).
* Headroom for the radios' power levels (``Settings.interference_headroom`` rho >= 1): the
  plan's powers are the least that give every link its capacity, so when a radio rounds an
  interferer's power up to its next level and the victim is already at its maximum, the victim
  falls short.  With rho the largest ratio between two neighbouring levels, the projection is
  solved (subproblems, least powers, planned capacities) with the interference scale
  ``min(1, rho s)``, and the plan keeps ``s``: every interferer rounded up by at most rho then
  takes no planned capacity away (signal >= planned, interference <= rho times planned).  Not
  covered: powers planned below a board's lowest level, and s = 1 (no room above it).
* Variables: positions of mobile nodes, per band-link log-power ``p~ = ln p`` and received
  log-power ``q~`` (29), per band-link capacity ``c^f_ij``, per flow per link rate ``r^phi_ij``.
  (9) and (12) are merged into ``sum_phi r_ij <= sum_f c^f_ij``.  Flow balance (11) is written
  as an equality at every node but the flow's destination: with ``sum_i a_i = 0`` the
  inequalities (11) force it anyway, and the equality keeps conservation exact to the solver's
  tolerance.  A flow never leaves its own destination.

Candidate links: all pairs, or (``gain``) the pairs whose gain (19) clears ``min_gain_db`` at
the current positions, plus every source's direct link to its destination and a maximum-gain
spanning tree, so that a threshold never leaves a demand without a route
(:func:`candidate_pairs`).  ``Settings.links`` restricts both rules to the radio links that
exist (each is one SiK radio pair, usable both ways); the spanning tree and the direct links
stay inside it.

Control-traffic floors (``Settings.link_p_min_w``, per node ``node_p_min_w``): every radio
link carries heartbeats, positions, Floodmin and the plans themselves whether or not a flow is
routed over it, so each direction of each radio link (``Settings.links``; every pair without
it) is planned on the air at least at the floor.  Floored links are in every subproblem,
candidates or not (links out of a node that sends no data too); fixing one to zero only
switches off its capacity row, its power stays in the budgets (10) and in every interference
sum; the floor is a lower bound on ``p~`` (under the printed (22), which hears the received
``q~``, on ``q~ + c2 d`` through the distance's linear minorant, which implies it); the least
powers keep it (:func:`_least_powers`), and :func:`check_plan` verifies it (``Plan.floors``).
So a plan holds with every radio at its floor, where a floor added after planning takes
capacity from the planned links.  Where a node's budget cannot hold its floors, or a floor is
above ``link_p_max_w``, the floor yields: to the node's even share of its budget over its
floored band-links, or to the radio's maximum (:func:`link_floors`; the nodes are listed in
``Plan.floor_lowered``).

A floor keeps a link's radios on the air, not in range of each other: that is the link range
(``Settings.link_range_m``), the distance up to which a radio link's two radios hear each
other at the floor.  Every radio link is planned no longer than its range, or no longer than
it is now where it already is (a second-order cone row per link on the positions, with the
bound a parameter, so the structure stays DPP and staying put always satisfies it);
:func:`check_plan` verifies it (``Plan.ranges``).  Without it a link no flow uses can be
stretched until it drops, and the robot at its end goes into the link-loss failsafe against
the plan.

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

The subproblem's objective is ``||x - x_hat||^2`` normalised to <= ~1 over the trust region,
plus ``slack_penalty`` per unit of unmet fraction of each demand, plus tie-breakers of 1e-8
(total power / p_max) and 1e-6 (total rate / total demand) that make the solution unique and
remove circulations; the plan reports the unnormalised ``sum ||x - x_hat||^2`` in m^2.
Positions are solved as displacements in units of the trust radius (``x = x0 + R dx``).

After the last subproblem powers are tightened: first (30)'s relaxation (``p = e^{q~ + c2 d}``),
then, at the planned positions, to the componentwise least powers that give every link exactly
the capacity its flows use (the linear system of SINR targets; it exists because the solution
is a feasible point and it is below it, so budgets (10) still hold; with floors, the least
fixed point above them).  Links that carry nothing are switched off, floored ones kept at their
floor.  Finally every constraint is re-checked numerically with the exact (19), (21), (22)
(:func:`check_plan`); a plan is ``feasible`` only if that check passes and no demand is unmet.
:class:`Planner` keeps :attr:`Planner.last_feasible`; callers apply that, never an infeasible
projection.

Solver: Clarabel, an interior-point solver with native exponential and second-order cones,
accurate to ~1e-8 (needed to re-check (8)-(12) at 1e-7), run with a step of 0.9 of the way to
the cone boundary (``_CLARABEL_RETRIES``); SCS is first-order and too inaccurate for that, ECOS
is not installed and less robust on exponential cones, OSQP cannot express them.  The
subproblem is built once per candidate-link structure as a DPP problem: every later solve (SCA
iterations, later projections) only maps new parameter values; exponents are kept
parameter-free (auxiliary variables) so that multiplying them by on/off parameters stays DPP.
A structure that covers a later candidate set is reused with its other links switched off
(:meth:`Planner._structure`).
:mod:`groundstation.nlp_baseline` solves the same (25) with SLSQP, for comparison.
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
from scipy.sparse import csgraph

INTERFERENCE_MODELS = ("paper", "physical", "none")
CANDIDATE_RULES = ("all", "gain")
STARTS = ("auto", "high_sinr", "route", "split")
FORMULATIONS = ("aggregate", "pairwise")
SOLVER = "CLARABEL"
#: ln(10)/10: a power ratio in dB times this is its natural log, h = 10^(l/10) = e^(l ln10/10)
DB_TO_NEPER = math.log(10.0) / 10.0
#: the floor of a switched-off link's received log-power, in nepers below the noise
_OFF = 80.0
#: weights, in units of the normalised move cost (<= 1 at the current positions), of the
#: tie-breakers that make the solution unique: total power relative to p_max, and total rate
#: relative to the total demand (removes circulations).  Far above the solver's 1e-8 gap, and
#: small enough not to move positions: the normalised move cost of a projection held back by
#: the rates can be ~1e-3 (20 robots, 60 m trust region); with 1e-6 and 1e-4 there the SCA
#: took 14 iterations and ended 0.03 m^2 above the optimum, with 1e-8 and 1e-6 6 iterations.
_W_POWER = 1e-8
_W_RATE = 1e-6
#: after convergence, links carrying less than this fraction of the largest demand are pruned
#: (a re-solve per round)
_PRUNE = 1e-2
_PRUNE_ROUNDS = 2
#: the stopping rule's change is relative to max(|objective|, this), in normalised units
_TOL_FLOOR = 1e-4
#: a warm start can only drop links (those fixed to zero stay so); every this many warm
#: projections of a structure the next one starts from the split start again
_WARM_RUN = 10
#: a floor that yields to a budget or a radio's maximum is set this far below it (relative)
_FLOOR_MARGIN = 1e-4
#: Clarabel settings, tried in turn until one ends "optimal".  Its default step, 0.99 of the way
#: to the cone boundary, leaves these exponential-cone subproblems "almost solved" or stalled:
#: of 74 subproblems of the benchmark's teams (9 and 19 robots, both interference models, trust
#: regions of 20 and 200 m, routed and split starts) 7 came back "optimal" more than 1% above
#: the best value any setting found (one 174x) and 7 failed or ended "almost solved"; with 0.9
#: all 74 were within 7e-4 of it, in half the solver time.
_CLARABEL_RETRIES = ({"max_step_fraction": 0.9},
                     {"max_step_fraction": 0.75, "equilibrate_enable": False}, {})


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
    """The planner's channel: bands, K of (21), the interference model of (22).

    ``interference_scale`` s in [0, 1] multiplies every interference term of (22): 1 is (22)
    as printed; radios that hop independently over C channels (SiK's FHSS) meet another pair
    on their channel a fraction 1/C of the time, so s = 1/C is their mean interference with
    every interferer always on the air.  s = 0 is the ``none`` model.
    """

    bands: tuple[Band, ...]
    K: float
    interference: str = "paper"
    interference_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.interference not in INTERFERENCE_MODELS:
            raise ValueError(f"interference must be one of {INTERFERENCE_MODELS}")
        if not self.bands or self.K <= 0:
            raise ValueError("a channel needs at least one band and K > 0")
        s = self.interference_scale
        if isinstance(s, bool) or not isinstance(s, int | float) or not 0.0 <= s <= 1.0:
            raise ValueError(f"interference_scale must be a number in [0, 1], got {s!r}")
        object.__setattr__(self, "interference_scale", float(s))

    @property
    def heard(self) -> str:
        """The interference model in effect: ``interference``, or ``none`` at scale 0."""
        return "none" if self.interference_scale == 0.0 else self.interference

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
    start: str = "auto"              # STARTS; "auto": see the module docstring
    feas_tol: float = 1e-7           # relative tolerance of the exact re-check
    formulation: str = "aggregate"   # capacity rows: "aggregate", or "pairwise" (30) as printed
    #: undirected node-id pairs that have a radio link (one SiK pair each); None: every pair
    links: tuple[tuple[int, int], ...] | None = None
    #: most power one link may use, W (each link is its own radio, whose maximum this is);
    #: None: only the node budgets (10)
    link_p_max_w: float | None = None
    #: least power on every direction of every radio link (``links``; None: every pair), W,
    #: for the control traffic each link carries with or without a flow; lowered where a
    #: node's budget or ``link_p_max_w`` cannot hold it (:func:`link_floors`).  None: no floor
    link_p_min_w: float | None = None
    #: (node id, W) pairs: the floor of that node's radio links in place of ``link_p_min_w``
    #: (e.g. the highest radio level its budget holds on all of them); other ids are ignored
    node_p_min_w: tuple[tuple[int, float], ...] | None = None
    #: the longest a radio link (``links``; None: every pair) may be planned, m: where its
    #: radios still hear each other at their floor, for the control traffic (heartbeats,
    #: positions, Floodmin) a link carries with or without a flow.  A link already longer is
    #: not planned any longer than it is.  None: no limit
    link_range_m: float | None = None
    #: rho >= 1: the projection counts interference at ``min(1, rho * interference_scale)``
    #: while the plan keeps the channel's own scale (what it is checked with), so that powers
    #: rounded up to the radios' next level (at most rho times the planned power) cannot take
    #: a planned capacity away (module docstring)
    interference_headroom: float = 1.0

    def __post_init__(self) -> None:
        if self.links is not None:
            try:
                links = tuple((int(a), int(b)) for a, b in self.links)
            except (TypeError, ValueError):
                raise ValueError(f"links must be pairs of node ids, got {self.links!r}") from None
            for a, b in links:
                if a == b:
                    raise ValueError(f"link ({a}, {b}): a link joins two different nodes")
            # normalised to a tuple, so that Settings stays hashable whatever was passed
            object.__setattr__(self, "links", links)
        if self.link_p_max_w is not None and not (math.isfinite(self.link_p_max_w)
                                                  and self.link_p_max_w > 0):
            raise ValueError(f"link_p_max_w must be positive, got {self.link_p_max_w!r}")
        if self.link_range_m is not None and not _positive(self.link_range_m):
            raise ValueError(f"link_range_m must be a positive number, got "
                             f"{self.link_range_m!r}")
        f = self.link_p_min_w
        if f is not None and not _positive(f):
            raise ValueError(f"link_p_min_w must be a positive number, got {f!r}")
        if self.node_p_min_w is not None:
            items = self.node_p_min_w.items() if isinstance(self.node_p_min_w, Mapping) \
                else self.node_p_min_w
            try:
                per = tuple(sorted((int(i), w) for i, w in items))
            except (TypeError, ValueError):
                raise ValueError("node_p_min_w must be (node id, W) pairs, got "
                                 f"{self.node_p_min_w!r}") from None
            for i, w in per:
                if not _positive(w):
                    raise ValueError(f"node_p_min_w of node {i} must be a positive number, "
                                     f"got {w!r}")
            # a tuple, so that Settings stays hashable whatever was passed
            object.__setattr__(self, "node_p_min_w", tuple((i, float(w)) for i, w in per))
        if self.candidates not in CANDIDATE_RULES:
            raise ValueError(f"candidates must be one of {CANDIDATE_RULES}")
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}")
        h = self.interference_headroom
        if isinstance(h, bool) or not isinstance(h, int | float) or not 1.0 <= h < math.inf:
            raise ValueError(f"interference_headroom must be a number >= 1, got {h!r}")


def _positive(v: object) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v) and v > 0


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
    start: str = ""                  # "high_sinr", "previous", "route" or "split"
    compile_s: float = 0.0           # cvxpy canonicalisation (first solve of a structure)
    solver_s: float = 0.0            # inside Clarabel, summed over the subproblems
    subproblems: int = 0
    initial: Plan | None = None      # the high-SINR solution, when it was the start
    #: (src, dst) -> least power of each of that radio link's band-links, W (Settings.
    #: link_p_min_w as it yields to the budgets); :func:`check_plan` verifies it
    floors: dict[tuple[int, int], float] = field(default_factory=dict)
    #: nodes whose floor was lowered to fit their budget or their radios' maximum
    floor_lowered: tuple[int, ...] = ()
    #: (id, id) of each radio link -> the longest it may be in this plan, m (Settings.
    #: link_range_m, or its length before the projection if that was longer); check_plan
    #: verifies it
    ranges: dict[tuple[int, int], float] = field(default_factory=dict)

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


def link_mask(nodes: Sequence[Node], links: Sequence[tuple[int, int]] | None) -> np.ndarray:
    """Node-index mask of the directed pairs allowed by ``Settings.links`` (both directions).

    ``None`` allows every pair.  :class:`ValueError` names a pair with an unknown node id.
    """
    n = len(nodes)
    if links is None:
        return np.ones((n, n), bool)
    idx = {nd.id: k for k, nd in enumerate(nodes)}
    mask = np.zeros((n, n), bool)
    for a, b in links:
        if a not in idx or b not in idx:
            raise ValueError(f"link ({a}, {b}): no node with id {a if a not in idx else b}")
        mask[idx[a], idx[b]] = mask[idx[b], idx[a]] = True
    return mask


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

    ``floors`` (pair of node indices -> W, :func:`link_floors`): those pairs' band-links always
    transmit, at least at the floor: ``p~ >= ln floor`` (what the budgets (10) and the physical
    interference count); under the printed (22), whose interference is the received ``q~``,
    ``q~ >= ln floor - c2 u.(x_i - x_j)`` instead (the distance's linear minorant: the power
    ``e^(q~ + c2 d)`` holds the floor, and through (29) so does ``p~``).  Fixed to zero, such a
    link only loses its capacity row (``row`` off); its power stays in every sum (``on``).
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


def band_links(pairs: Sequence[tuple[int, int]], B: int) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    """Transmitter, receiver and band of every band-link ``e = b * P + p``."""
    pi = np.array([i for i, _ in pairs], int)
    pj = np.array([j for _, j in pairs], int)
    return np.tile(pi, B), np.tile(pj, B), np.repeat(np.arange(B), len(pairs))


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
    the least that give every used link exactly its load (:func:`_least_powers`); links off
    the paths get no power.  None if no routing fits.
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
    budget (10); the floors themselves fit (:func:`link_floors`)."""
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
