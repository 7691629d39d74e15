"""The onboard agent's configuration: a period's phase lengths (``PeriodTiming``), Algorithm 1's
constants (``AlgorithmParams``), rate mode's (``RateMode``), one agent's whole configuration
(``AgentConfig``) and what a period did (``PeriodRecord``).

``onboard.agent`` re-exports them; ``onboard.config`` reads them from an agent's TOML file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from onboard import spsa
from onboard.dataplane import DataParams
from onboard.geo import Geodetic
from onboard.rssi import FilterParams
from onboard.timesync import ClockParams

__all__ = ["AUTOPILOT", "EVENTS", "GROUND_LOSS_MODES", "GUARD_MARGIN_DB", "AgentConfig",
           "AlgorithmParams", "PeriodRecord", "PeriodTiming", "RateMode"]

#: The agent's own ports besides its radios' (``AgentConfig.radios``): the flight controller,
#: and the ground station's link, where the events come (``onboard.agent``).
AUTOPILOT = "autopilot"
EVENTS = "events"

#: What a rate-mode agent does while the ground station is silent (RateMode.on_ground_loss).
GROUND_LOSS_MODES = ("hold", "connectivity")


@dataclass(frozen=True)
class PeriodTiming:
    """Lengths of a period's phases in seconds (``onboard.period``)."""

    flood_s: float = 2.0
    #: ArduCopter 4.7 at its default WPNAV_SPEED/ACCEL and PSC_JERK_XY settles a 14.1 m move
    #: (the default eps 5 m's x - eps Delta to x + eps Delta) within 1 m and below 0.5 m/s in
    #: about 6.0 s (sitl.vehicle_physics, fitted to real SITL within 6%); 6.5 s leaves margin
    move_s: float = 6.5
    dwell_s: float = 6.0   # includes the filters' settle time
    #: perturbation pairs per period: their gradient estimates are averaged (less noise per
    #: step, for 2 moves and 2 dwells more flight each); 0 in rate mode without SPSA
    pairs: int = 1
    #: rate mode (Section V): time to report x_hat and receive the projected plan
    plan_s: float = 0.0

    def __post_init__(self) -> None:
        if self.pairs < 0:
            raise ValueError(f"pairs must be at least 0, got {self.pairs}")
        if self.plan_s < 0:
            raise ValueError(f"plan_s must be at least 0, got {self.plan_s}")
        if self.pairs == 0 and self.plan_s == 0:
            raise ValueError("a period needs perturbation pairs or a plan phase (plan_s > 0)")

    @property
    def period_s(self) -> float:
        """Length of one period."""
        m = self.pairs
        return self.flood_s + (2 * m + 1) * self.move_s + 2 * m * self.dwell_s + self.plan_s

    def phases(self) -> list[tuple[str, float, float]]:
        """(name, start, end) of each phase, relative to the period start.

        Pair ``p > 0`` (0-based) has its phases named with the suffix ``#p+1``
        (``move1#2``, ``dwell1#2``, ...).
        """
        seq = [("flood", self.flood_s)]
        for p in range(self.pairs):
            sfx = f"#{p + 1}" if p else ""
            seq += [(f"move1{sfx}", self.move_s), (f"dwell1{sfx}", self.dwell_s),
                    (f"move2{sfx}", self.move_s), (f"dwell2{sfx}", self.dwell_s)]
        if self.plan_s > 0:
            seq.append(("plan", self.plan_s))
        seq.append(("move3", self.move_s))
        out, t = [], 0.0
        for name, d in seq:
            out.append((name, t, t + d))
            t += d
        return out


#: The guard's default level below ``h_1`` (dB).  A link the guard lets sag by ``m`` dB is
#: about ``10^(m / 10 n)`` longer than one held at ``h_1`` (path-loss exponent ``n``: 3.5 in
#: fig1), and issue 20 wants the longest link within 20% of the oracle's, which holds its links
#: near ``h_1``: 3 dB is 22% longer, 2 dB 14%.  fig1_chain, seeds 1-3 (docs/network.md): at
#: ``h_1 - 2`` every seed meets every goal (longest link 3-6% over the oracle's); at
#: ``h_1 - 3`` seed 3's is 23% over; at ``h_1`` itself the links are held 2-7 dB above the
#: oracle's at up to 2.7x its coverage cost.
GUARD_MARGIN_DB = 2.0


@dataclass
class AlgorithmParams:
    """Algorithm 1's constants, with the paper's symbols."""

    kappa_1: float = 2.0
    h_1: float = 1.0                      # dB above the noise floor (onboard.rssi units)
    penalty: str = "hinge"
    softness_db: float = 2.0
    gamma: spsa.StepSchedule = field(default_factory=lambda: spsa.PAPER_GAMMA)
    eps: spsa.StepSchedule = field(default_factory=lambda: spsa.StepSchedule("constant", 5.0))
    cost: str = "quadratic"
    floodmin_rounds: int = 3
    #: hops across the radio topology (``None``: ``floodmin_rounds``); with more rounds than
    #: hops, a message lost in one round is made up by the next round's (``onboard.floodmin``)
    floodmin_diameter: int | None = None
    #: ids of every robot that can serve an event (``None``: unknown).  Messages list the ids
    #: their best has folded in; a period whose folded-in ids cover the team is complete
    #: however its messages travelled, so a lost message costs nothing where another path
    #: carried the same ids (the reach test alone stops at the first lossy link's deficit)
    floodmin_team: tuple[int, ...] | None = None
    #: a robot of the team whose id reached no Floodmin of this agent's for this many
    #: periods in a row is presumed lost (it stopped, or is cut off) and no longer awaited,
    #: so the rest go on; it is awaited again as soon as its id comes back (0: never
    #: presume).  A robot cut off but alive then believes itself alone: both parts may take
    #: a coverage step for one event while the network is split
    floodmin_lost_periods: int = 2
    #: copies of each round's message, ``FLOOD_COPY_GAP`` of a round apart: SiK does not
    #: retransmit, and one lost message makes the whole period's Floodmin incomplete, so no
    #: coverage step (fig1, 4 seeds, period 100: windowed cost 1.50x the oracle's with one
    #: copy, 1.10x with two; bench/agent.py)
    floodmin_copies: int = 2
    #: the connectivity guard (issue 20): a link whose filtered gain this period is below
    #: ``guard_db`` (``None``: ``h_1 - GUARD_MARGIN_DB``), or was not measured, is not
    #: lengthened by the update: the safety filter keeps the robot no farther from that
    #: neighbour's last known position (``onboard.safety``, constraint 4).  Model-free: it needs
    #: only the agent's own RSSI and its neighbours' position messages.  The penalty starts
    #: pulling at ``h_1``; the guard is the hard stop below it
    guard: bool = False
    guard_db: float | None = None

    @property
    def guard_level_db(self) -> float:
        """The gain below which a link is guarded."""
        return self.h_1 - GUARD_MARGIN_DB if self.guard_db is None else self.guard_db

    def __post_init__(self) -> None:
        d = self.floodmin_diameter
        if d is not None and not 1 <= d <= self.floodmin_rounds:
            # R rounds certify at most R hops: a larger diameter would never complete
            raise ValueError(f"floodmin_diameter must be in [1, floodmin_rounds = "
                             f"{self.floodmin_rounds}], got {d}")
        if self.floodmin_team is not None:
            self.floodmin_team = tuple(sorted(set(int(i) for i in self.floodmin_team)))
            if not self.floodmin_team or not all(1 <= i <= 255 for i in self.floodmin_team):
                raise ValueError(f"floodmin_team must list ids in [1, 255], got "
                                 f"{list(self.floodmin_team)}")


@dataclass(frozen=True)
class RateMode:
    """Rate-constrained deployment (Section V): the ground station projects ``x_hat``."""

    #: this node's own rates a_i, flow destination id -> rate units of the plan
    demand: Mapping[int, float] = field(default_factory=dict)
    data: DataParams = field(default_factory=DataParams)
    xhat_retry_s: float = 0.5      # re-send XHAT until the PLAN comes
    ground_heartbeat_hz: float = 1.0
    #: without a plan for ``ground_loss_periods`` periods in a row: "hold" where it is, or
    #: "connectivity": fly Algorithm 1's own update (needs perturbation pairs: the SPSA
    #: connectivity step of Section IV keeps the links while the station is away)
    on_ground_loss: str = "hold"
    ground_loss_periods: int = 2

    def __post_init__(self) -> None:
        if self.on_ground_loss not in GROUND_LOSS_MODES:
            raise ValueError(f"on_ground_loss must be one of {GROUND_LOSS_MODES}, got "
                             f"{self.on_ground_loss!r}")
        if self.ground_loss_periods < 1:
            raise ValueError("ground_loss_periods must be at least 1")
        for dest, a in self.demand.items():
            if not (math.isfinite(a) and a >= 0):
                raise ValueError(f"demand to {dest}: a_i must be finite and >= 0, got {a}")
        if not self.xhat_retry_s > 0 or not self.ground_heartbeat_hz > 0:
            raise ValueError("xhat_retry_s and ground_heartbeat_hz must be positive")


@dataclass
class AgentConfig:
    """One agent's configuration (keys documented in README, Configuration)."""

    id: int
    sysid: int
    origin: Geodetic
    radios: Mapping[str, int]                  # radio port name -> neighbour id
    neighbour_sysids: Mapping[int, int] = field(default_factory=dict)
    altitude_m: float = 20.0
    start: tuple[float, float] | None = None   # east, north; None: where it takes off
    workspace: np.ndarray | None = None        # convex polygon, east/north
    max_step_m: float = 20.0
    min_separation_m: float = 5.0
    timing: PeriodTiming = field(default_factory=PeriodTiming)
    algorithm: AlgorithmParams = field(default_factory=AlgorithmParams)
    filter: FilterParams = field(default_factory=FilterParams)
    mission_start_unix: float = 0.0
    radio_heartbeat_hz: float = 4.0            # while measuring (a dwell)
    radio_idle_heartbeat_hz: float = 1.0       # otherwise: keeps the link and its reports alive
    heartbeat_timeout_s: float = 3.0
    link_timeout_s: float = 12.0
    takeoff: bool = True
    seed: int = 0
    #: the swarm's MAVLink 2 signing key (onboard.signing); None: links unsigned
    signing_key: bytes | None = field(default=None, repr=False)
    sign_autopilot: bool = False   # the autopilot link too (the autopilot must hold the key)
    #: a fixed node (a base station's radio mast): no autopilot, at ``start``, on the runtime's
    #: own clock (``epoch_s``: GPS/NTP-disciplined at a base station); it runs the periods to
    #: relay Floodmin and measure its links, never serves an event and never moves
    fixed: bool = False
    #: rate mode (Section V); needs ``timing.plan_s > 0``
    rates: RateMode | None = None
    #: the period clock agreed over the radio links (``onboard.timesync``)
    clock: ClockParams = field(default_factory=ClockParams)


@dataclass
class PeriodRecord:
    """What one period did, for the run's metrics."""

    k: int
    x: list[float]
    event: list[float] | None
    i_star: int | None
    floodmin_complete: bool
    u1: list[float]
    u2: list[float]
    new_x: list[float]
    safety: str
    links: dict[int, dict[str, float | None]]
    #: rate mode: the reported x_hat and what became of the plan ("applied", "infeasible",
    #: "timeout", "fallback": Algorithm 1's own update while the station is away)
    x_hat: list[float] | None = None
    plan: str | None = None
    #: neighbours whose weak links the connectivity guard held this period
    guarded: list[int] = field(default_factory=list)
    #: perturbation pairs (1-based, as the phase names count them) whose estimate was dropped
    #: because a move arrived too late to measure (``onboard.perturbation``, Arrival)
    late: list[int] = field(default_factory=list)
    #: the period clock at the update: whom it followed, its correction (Agent.clock_status)
    clock: dict[str, Any] | None = None
