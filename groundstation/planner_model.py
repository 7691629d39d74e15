"""The planner's model: nodes, flows, the channel and the settings of the projection (25), and
the plan a projection returns.  Plain frozen data with their checks; no solving here.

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

Radio links (``Settings.links``): the node pairs that have one SiK radio pair each, usable both
ways (:func:`link_mask`); without it every pair.

Control-traffic floors (``Settings.link_p_min_w``, per node ``node_p_min_w``): every radio
link carries heartbeats, positions, Floodmin and the plans themselves whether or not a flow is
routed over it, so each direction of each radio link (``Settings.links``; every pair without
it) is planned on the air at least at the floor.  Floored links are in every subproblem,
candidates or not (links out of a node that sends no data too); fixing one to zero only
switches off its capacity row, its power stays in the budgets (10) and in every interference
sum; the floor is a lower bound on ``p~`` (under the printed (22), which hears the received
``q~``, on ``q~ + c2 d`` through the distance's linear minorant, which implies it); the least
powers keep it (``planner_check._least_powers``), and ``planner_check.check_plan`` verifies
it (``Plan.floors``).  So a plan holds with every radio at its floor, where a floor added
after planning takes capacity from the planned links.  Where a node's budget cannot hold its
floors, or a floor is above ``link_p_max_w``, the floor yields: to the node's even share of
its budget over its floored band-links, or to the radio's maximum
(``planner_check.link_floors``; the nodes are listed in ``Plan.floor_lowered``).

A floor keeps a link's radios on the air, not in range of each other: that is the link range
(``Settings.link_range_m``), the distance up to which a radio link's two radios hear each
other at the floor.  Every radio link is planned no longer than its range, or no longer than
it is now where it already is (a second-order cone row per link on the positions, with the
bound a parameter, so the structure stays DPP and staying put always satisfies it);
``planner_check.check_plan`` verifies it (``Plan.ranges``).  Without it a link no flow uses
can be stretched until it drops, and the robot at its end goes into the link-loss failsafe
against the plan.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

INTERFERENCE_MODELS = ("paper", "physical", "none")
CANDIDATE_RULES = ("all", "gain")
STARTS = ("auto", "high_sinr", "route", "split")
FORMULATIONS = ("aggregate", "pairwise")
#: ln(10)/10: a power ratio in dB times this is its natural log, h = 10^(l/10) = e^(l ln10/10)
DB_TO_NEPER = math.log(10.0) / 10.0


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
    start: str = "auto"              # STARTS; "auto": see groundstation.planner
    feas_tol: float = 1e-7           # relative tolerance of the exact re-check
    formulation: str = "aggregate"   # capacity rows: "aggregate", or "pairwise" (30) as printed
    #: undirected node-id pairs that have a radio link (one SiK pair each); None: every pair
    links: tuple[tuple[int, int], ...] | None = None
    #: most power one link may use, W (each link is its own radio, whose maximum this is);
    #: None: only the node budgets (10)
    link_p_max_w: float | None = None
    #: least power on every direction of every radio link (``links``; None: every pair), W,
    #: for the control traffic each link carries with or without a flow; lowered where a
    #: node's budget or ``link_p_max_w`` cannot hold it (planner_check.link_floors).
    #: None: no floor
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
    #: link_p_min_w as it yields to the budgets); planner_check.check_plan verifies it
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
