"""The period schedule: which period and phase the agent is in, and when the next edge comes.

A period (``PeriodTiming``) has a fixed schedule on the clock all vehicles share (the
autopilot's GPS-derived ``SYSTEM_TIME``; period ``k`` starts at ``mission_start + k P``):

======= ===================================================================================
flood   Floodmin over the radio links (``floodmin_rounds`` rounds) to agree on ``i*`` (6)
move1   fly to ``x - eps Delta``
dwell1  once arrived (``onboard.perturbation``), filters reset; after their settle time,
        collect RSSI; snapshot ``h^1`` at the end
move2   fly to ``x + eps Delta``
dwell2  same, snapshot ``h^2``; compute (16)-(18), add (5) if ``i*``, safety filter, set
        the new ``x``
plan    rate mode only (``onboard.rate_mode``): report ``x_hat``, receive the projected
        waypoint
move3   fly to the new ``x`` (the next period starts from there)
======= ===================================================================================

With ``PeriodTiming.pairs = m > 1`` the four phases move1..dwell2 repeat ``m`` times with a
fresh ``Delta`` each (``move1#2`` ...), and the update uses the mean of the ``m`` estimates.

A period normally runs into the next from its ``move3``; one that ends in any other phase (the
shared clock moved, say) is cut short, and the agent joins a later period at its start.

The period clock the schedule runs on is ``onboard.period_clock``'s.

Without the exchange (no ``[clock] reference``, e.g. every vehicle on GPS time), a
neighbour's message for round ``r`` must arrive before the receiver folds round ``r`` in, at
the start of its round ``r + 1`` (messages that come before the receiver's period has begun
are kept).  The tolerance is about one round (``flood_s / floodmin_rounds``) less the radio's
latency (0.1-0.3 s on SiK) and, with copies, less the copies' spacing: about 0.3 s with the
defaults of ``sitl.rates``.  A spare round (``floodmin_diameter`` below the rounds) makes up
for some of the messages a larger offset makes late.  Measured there (fig3, 30 periods, one
vehicle's clock off): Floodmin complete in 100% of agent-periods at 0.3 s, 98% at 0.45 s, 96%
at 0.6 s and 82% at 1.0 s.  Beyond the tolerance only coverage steps are lost; the plan phase
(seconds long) and the safety filter are unaffected.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator

from onboard.agent_config import AgentConfig

__all__ = ["FLOOD_COPY_GAP", "PeriodSchedule", "split_phase"]

#: Spacing of a Floodmin round's copies, as a fraction of the round (a copy must still arrive,
#: after the radio's ~0.1-0.3 s of TDM latency, before the round ends).
FLOOD_COPY_GAP = 0.3


def split_phase(phase: str) -> tuple[str, int]:
    """``"dwell2#3"`` -> ``("dwell2", 2)``: the phase kind and its 0-based pair."""
    kind, _, p = phase.partition("#")
    return kind, int(p) - 1 if p else 0


class PeriodSchedule:
    """The period ``k`` the agent is in and its phase, on the shared clock's Unix time.

    It knows the schedule only; what a phase does is the agent's (``advance`` says which
    phases to leave and enter, in order).  It reads the agent's configuration (``cfg``) as
    it is when asked, the phases' table when first asked.
    """

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.k = -1          # the period the agent is in (-1 before the first)
        self.phase = ""      # its phase ("" between a period's start and its first phase)

    @functools.cached_property
    def phases(self) -> list[tuple[str, float, float]]:
        """(name, start, end) of each phase (``PeriodTiming.phases``)."""
        return self.cfg.timing.phases()

    @functools.cached_property
    def edges(self) -> list[float]:
        """Phase boundaries and Floodmin round (and copy) starts within a period, sorted: the
        times the agent must wake up at."""
        tm, rounds = self.cfg.timing, self.cfg.algorithm.floodmin_rounds
        edges = {s for _, s, _ in self.phases} | {tm.period_s}
        step = tm.flood_s / rounds
        copies = self.cfg.algorithm.floodmin_copies
        edges |= {(r + c * FLOOD_COPY_GAP) * step for r in range(rounds) for c in range(copies)}
        return sorted(edges)

    def locate(self, unix: float) -> tuple[int, float]:
        """The period a shared-clock time falls in, and how far into it (s)."""
        p = self.cfg.timing.period_s
        k = math.floor((unix - self.cfg.mission_start_unix) / p)
        return k, unix - (self.cfg.mission_start_unix + k * p)

    def phase_at(self, into: float) -> str:
        """The phase ``into`` seconds into a period."""
        return next((n for n, s, e in self.phases if s <= into < e), "move3")

    def end_of(self, phase: str) -> float:
        """When ``phase`` ends, from the period's start."""
        return next(e for n, _s, e in self.phases if n == phase)

    def to_next_edge(self, into: float) -> float:
        """Seconds from ``into`` to the next phase boundary or Floodmin slot."""
        for edge in self.edges:
            if edge > into + 1e-9:
                return edge - into
        return self.cfg.timing.period_s - into

    def flood_slot(self, into: float) -> tuple[int, int]:
        """The Floodmin round and the copy within it due ``into`` seconds into the flood."""
        alg = self.cfg.algorithm
        rounds = alg.floodmin_rounds
        step = self.cfg.timing.flood_s / rounds
        r = min(int(into / step), rounds - 1)
        c = min(int((into - r * step) / (FLOOD_COPY_GAP * step) + 1e-9), alg.floodmin_copies - 1)
        return r, c

    def may_join(self, k: int, into: float) -> bool:
        """Whether a period the agent is not yet in may be joined: a new one, at its start."""
        return not (k < 0 or k <= self.k or into > self.cfg.timing.flood_s * 0.5)

    def begin(self, k: int) -> None:
        """Period ``k`` begins (before its first phase)."""
        self.k = k
        self.phase = ""

    def advance(self, k: int, into: float) -> Iterator[tuple[str, str]]:
        """The steps from where the schedule is to ``into`` seconds into period ``k``, each
        taken by the caller before the next is computed:

        - ``("cut", phase)``: the period ended in ``phase``, not ``move3`` (nothing follows);
        - ``("leave", phase)``, then, into a new period, ``("begin", "")``, on which the
          caller calls :meth:`begin`;
        - ``("leave", phase)`` and ``("enter", phase)`` at a phase change.
        """
        if k != self.k:
            if self.phase != "move3":
                yield "cut", self.phase
                return
            yield "leave", "move3"
            yield "begin", ""   # the normal case: straight into the next one
        phase = self.phase_at(into)
        if phase != self.phase:
            yield "leave", self.phase
            self.phase = phase
            yield "enter", phase
