"""SPSA's perturbation pairs within a period: their ``Delta``, the dwells' arrival and link
snapshots, the pairs' estimates (16)-(18), and the links the connectivity guard holds.

Arrival: a dwell measures only where the vehicle has arrived, never en route.  Its settling
(the filters' reset, after which ``FilterParams.settle_s`` of readings are ignored) starts
when the vehicle is within ``ARRIVAL_TOLERANCE_M`` of the setpoint and slower than
``ARRIVAL_SPEED_MPS`` (the speed from its positions, ``SPEED_WINDOW_S`` apart): at the dwell's
start if the move took less than ``move_s``, later if it took more (``moves_slow``).  A
vehicle that has not arrived when the rest of the dwell could no longer give
``MIN_DWELL_READINGS`` reports after the settle (at ``radio_heartbeat_hz``) has its dwell's
measurement dropped: the event ``move late``, ``moves_late`` counted, and that perturbation
pair gives no estimate this period (``PeriodRecord.late``).  The update then averages the other
pairs' estimates, or has no connectivity step; the coverage step is taken as ever, and the
guard treats a link measured in no pair as unmeasured.  A fixed node has always arrived.  (A
neighbour's own late arrival is not known here: its link's readings in this agent's dwell may
still include its last metre.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from onboard import spsa
from onboard.agent_config import AgentConfig
from onboard.rssi import LinkGains

__all__ = ["ARRIVAL_SPEED_MPS", "ARRIVAL_TOLERANCE_M", "MIN_DWELL_READINGS",
           "POSITION_STALE_S", "SPEED_WINDOW_S", "Arrival", "Perturbations"]

#: Arrival at a dwell's setpoint (module docstring): within this distance, m.  The settle time
#: that follows (2 s) covers the last metre of a braking copter, and 1 m is small beside the
#: perturbations (2-5 m, sqrt(2) eps from x).
ARRIVAL_TOLERANCE_M = 1.0
#: ... and slower than this, m/s (horizontal): braking, no longer passing through.
ARRIVAL_SPEED_MPS = 0.5
#: The speed is taken over positions at least this far apart (s): GLOBAL_POSITION_INT comes
#: at 4 Hz and is quantised to ~1 cm, so one interval alone would be noisy.
SPEED_WINDOW_S = 0.4
#: Positions older than this say nothing about arrival (s): no arrival without telemetry.
POSITION_STALE_S = 2.0
#: Reports a dwell must still have time for after its settle (1 s at the dwell's 4 Hz): a
#: later arrival drops the dwell's measurement.
MIN_DWELL_READINGS = 4

#: a link's two directions' gains (dB), None where not measured
Gains = tuple[float | None, float | None]


class Arrival:
    """The vehicle's recent positions, and the arrival of the dwell under way."""

    def __init__(self) -> None:
        self.track: list[tuple[float, float, float]] = []   # recent (now, east, north)
        #: "" (not in a dwell), "wait" (not arrived yet), "settle" (arrived, the filters
        #: reset then), "late" (not arrived in time: the dwell's measurement is dropped)
        self.state = ""
        self.t0 = 0.0            # when the dwell began
        self.by = math.inf       # arrival after this drops the dwell

    def position(self, now: float, east: float, north: float) -> None:
        """A position report."""
        tr = self.track
        tr.append((now, east, north))
        while len(tr) > 2 and now - tr[1][0] > POSITION_STALE_S + SPEED_WINDOW_S:
            del tr[0]

    def speed(self, now: float) -> float | None:
        """Horizontal speed (m/s) from the vehicle's recent positions (None: unknown)."""
        tr = self.track
        if len(tr) < 2 or now - tr[-1][0] > POSITION_STALE_S:
            return None
        t1, e1, n1 = tr[-1]
        for t0, e0, n0 in reversed(tr):
            if t1 - t0 >= SPEED_WINDOW_S:
                return math.hypot(e1 - e0, n1 - n0) / (t1 - t0)
        return None

    def at(self, now: float, position: np.ndarray,
           setpoint: np.ndarray) -> tuple[bool, float, float | None]:
        """Whether the vehicle is at ``setpoint`` (module docstring); its distance and speed."""
        d = float(np.linalg.norm(position - setpoint))
        v = self.speed(now)
        ok = v is not None and d <= ARRIVAL_TOLERANCE_M and v < ARRIVAL_SPEED_MPS
        return ok, d, v

    def start(self, now: float, left_s: float, settle_s: float, report_hz: float) -> None:
        """A dwell begins with ``left_s`` of it to go."""
        self.state, self.t0 = "wait", now
        self.by = now + left_s - settle_s - MIN_DWELL_READINGS / report_hz

    def end(self) -> bool:
        """The dwell ends: whether it measured (it settled)."""
        settled = self.state == "settle"
        self.state = ""
        return settled


class Perturbations:
    """One period's perturbation pairs and what their dwells measured (the agent's
    configuration, ``cfg``, read as it is when asked)."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.deltas: list[np.ndarray] = []
        self.delta = np.zeros(2)   # the pair under way's
        self.eps = 0.0
        self.h1: dict[str, Gains] = {}    # the first dwell's snapshot, per radio port
        self.u2s: list[np.ndarray] = []   # each measured pair's connectivity step
        self.late: set[int] = set()       # pairs (0-based) with a dwell dropped as late
        self.levels: dict[int, list[float | None]] = {}   # neighbour -> level per pair
        self.link_log: dict[int, dict[str, float | None]] = {}

    def begin(self, k: int, rng: np.random.Generator) -> None:
        """Period ``k`` begins: one ``Delta`` per pair (the first drawn as with one pair)."""
        self.deltas = [spsa.perturbation(rng) for _ in range(self.cfg.timing.pairs)]
        self.delta = self.deltas[0] if self.deltas else np.zeros(2)
        self.u2s = []
        self.late = set()
        self.levels = {}
        self.link_log = {}
        self.eps = self.cfg.algorithm.eps(k)

    def target(self, kind: str, pair: int, x: np.ndarray) -> np.ndarray:
        """Where ``move1`` (``x - eps Delta``, the pair's ``Delta`` from now) or ``move2``
        (``x + eps Delta``) flies."""
        if kind == "move1":
            self.delta = self.deltas[pair]
            return x - self.eps * self.delta
        return x + self.eps * self.delta

    @staticmethod
    def snapshot(link: LinkGains) -> Gains:
        """A link's filtered gains now."""
        e_out, e_in = link.h_out.estimate, link.h_in.estimate
        return (e_out[0] if e_out else None, e_in[0] if e_in else None)

    def gains(self, links: Mapping[str, LinkGains], measured: bool) -> dict[str, Gains]:
        """The ending dwell's snapshot of each link (None both ways if it was dropped)."""
        return {p: self.snapshot(link) if measured else (None, None)
                for p, link in links.items()}

    def log_links(self, h2: Mapping[str, Gains]) -> None:
        """The period's record of its links: the first pair's two snapshots."""
        for port, (h2_out, h2_in) in h2.items():
            h1_out, h1_in = self.h1.get(port, (None, None))
            self.link_log[self.cfg.radios[port]] = {"h1_out": h1_out, "h2_out": h2_out,
                                                "h1_in": h1_in, "h2_in": h2_in}

    def estimate(self, k: int, h2: Mapping[str, Gains], log_links: bool) -> None:
        """(16)-(18) from one perturbation pair's two dwells."""
        alg = self.cfg.algorithm
        meas = []
        for port, (h2_out, h2_in) in h2.items():
            h1_out, h1_in = self.h1.get(port, (None, None))
            meas.append(spsa.LinkMeasurement(h1_out, h2_out, h1_in, h2_in))
            self.levels.setdefault(self.cfg.radios[port], []).append(meas[-1].level())
        if log_links:
            self.log_links(h2)
        self.u2s.append(spsa.connectivity_step(meas, self.eps, self.delta, alg.gamma(k),
                                               alg.kappa_1, alg.h_1, alg.penalty,
                                               alg.softness_db))

    def u2(self) -> np.ndarray:
        """The pairs' estimates averaged: same expectation, variance over the number of pairs
        (a pair dropped as late has none: the others' mean, or no connectivity step)."""
        return np.mean(self.u2s, axis=0) if self.u2s else np.zeros(2)

    def late_pairs(self) -> list[int]:
        """The pairs dropped as late, 1-based as the phase names count them."""
        return sorted(p + 1 for p in self.late)

    def weak(self, known: Mapping[int, np.ndarray]) -> list[int]:
        """Neighbours the connectivity guard holds: the guard is on, the link's level over
        this period's dwells is below the guard level or was never measured, and the
        neighbour's position is ``known``."""
        alg = self.cfg.algorithm
        if not alg.guard:
            return []
        level = alg.guard_level_db
        weak = []
        for nb, levels in self.levels.items():
            got = [v for v in levels if v is not None and math.isfinite(v)]
            if (not got or float(np.mean(got)) < level) and nb in known:
                weak.append(nb)
        return sorted(weak)
