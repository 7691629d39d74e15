"""The agent's period clock: its time source's offset, corrected to the swarm's reference.

Every agent runs its periods on its shared clock, its time source (``SYSTEM_TIME``'s Unix
time; a fixed node's host clock) corrected to follow one reference node's over the radio links
(``onboard.timesync``: ``TIMESYNC`` exchanges, NTP's strata; ``AgentConfig.clock``).  A robot
joins its first period only once it follows the reference (or after ``sync_wait_s``, then on
its own time source, logged); a correction beyond ``step_s`` and the sample's uncertainty is
stepped outside a period, and one that comes up during a period cuts that period short (state
``ready``, the next period joined on the corrected clock); smaller ones are slewed.  What is
left between neighbours is half the difference of their link's delays in the two directions
(tens of ms on SiK).  Measured in the fast simulator (fig3, 22 periods, robots' clocks 2 s
ahead and 2 s behind, drifting +-50 ppm): Floodmin complete in 100% of agent-periods
(``tests/test_faults.py``, ``bench/faults.py``).  One absurd ``SYSTEM_TIME`` does not move the
clock: a jump of the time source is taken only when the next reading confirms it.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from onboard.agent_config import AgentConfig
from onboard.timesync import ClockSync

log = logging.getLogger(__name__)
__all__ = ["CLOCK_JUMP_S", "PeriodClock"]

#: A change of the autopilot clock's offset larger than this needs a second reading.
CLOCK_JUMP_S = 5.0


class PeriodClock:
    """Raw time (the time source's: ``now + offset``) and the shared clock built on it (the
    agent's configuration, ``cfg``, read as it is when asked)."""

    def __init__(self, cfg: AgentConfig, counters: dict[str, int]) -> None:
        self.cfg = cfg
        self.counters = counters  # the agent's: the exchange counts into them too
        self.offset: float | None = None   # raw time = now + offset, once the source told it
        self.sync = ClockSync(cfg.id, cfg.clock, cfg.radios)
        counters.update(self.sync.counters)
        self.sync.counters = counters   # one set of counters in the agent's records
        self._candidate: float | None = None   # an offset jump waiting for its confirmation
        self._since: float | None = None       # raw time the clock exchange began
        self._gave_up = False                  # sync_wait_s passed without a path

    def raw(self, now: float) -> float | None:
        """The time source's Unix time (None until it has told it)."""
        return None if self.offset is None else now + self.offset

    def time(self, now: float) -> float | None:
        """Unix time on the shared clock: the raw time corrected to the reference."""
        if self.offset is None:
            return None
        raw = now + self.offset
        return raw + self.sync.correction(raw)

    def source(self, now: float, unix_s: float) -> str | None:
        """A reading of the time source (Unix time ``unix_s`` at ``now``); a jump it takes,
        confirmed, as the event's detail."""
        off = unix_s - now
        jump = None
        if self.offset is not None and abs(off - self.offset) > CLOCK_JUMP_S:
            self.counters["clock_jumps"] += 1
            if self._candidate is None or abs(off - self._candidate) > CLOCK_JUMP_S:
                self._candidate = off
                log.warning("agent %d: autopilot clock jumped by %.1f s: waiting for the next "
                            "SYSTEM_TIME to confirm", self.cfg.id, off - self.offset)
                return None
            jump = f"{off - self.offset:+.1f} s"
            self.offset = off
            self.sync.reset(now + off)   # the exchanges so far measured the old clock
        self._candidate = None
        self.offset = off
        return jump

    def exchange(self, now: float,
                 may_step: bool) -> tuple[list[tuple[str, Any]], str | None, str | None]:
        """The exchange with the neighbours: the (radio port, message) pairs to send, a step
        taken (the event's detail), and why the period under way must end (a step wanted
        while ``may_step`` is false)."""
        if self.offset is None or not self.sync.enabled:
            return [], None, None
        raw = now + self.offset
        if self._since is None:
            self._since = raw
        sends = [(port, m) for port, msgs in self.sync.requests(raw).items() for m in msgs]
        step = self.sync.update(raw, may_step=may_step)
        if step is not None:
            return sends, f"{step:+.3f} s to follow {self.parent_name()}", None
        if self.sync.step_wanted:
            err = self.sync.error(raw)
            return sends, None, f"the period clock is {err:+.2f} s off {self.parent_name()}'s"
        return sends, None, None

    def ready(self, now: float) -> tuple[bool, str | None]:
        """Whether a robot may run periods on the clock: before its first, it waits until it
        follows the reference (or ``sync_wait_s``, then goes on its own time source: the
        event's detail, once)."""
        if self.sync.synced:
            return True, None
        raw = now + self.offset
        p = self.cfg.clock
        if self._since is not None and raw - self._since > p.sync_wait_s:
            if not self._gave_up:
                self._gave_up = True
                return True, (f"no path to reference {p.reference} in {p.sync_wait_s:g} s: "
                              "periods on the own time source")
            return True, None
        return False, None

    def deadline(self) -> float:
        """Next time the exchange has something to do (on the agent's clock, not raw)."""
        if self.offset is None:
            return math.inf
        return self.sync.deadline() - self.offset

    def status(self, now: float) -> dict[str, Any]:
        """The clock's state for status views: whom it follows and how far off."""
        s = self.sync
        raw = self.raw(now)
        err = None if raw is None else s.error(raw)
        return {"reference": self.cfg.clock.reference, "stratum": s.stratum,
                "parent": None if s.parent is None else self.cfg.radios[s.parent],
                "correction_s": None if raw is None else round(s.correction(raw), 4),
                "error_s": None if err is None else round(err, 4), "synced": s.synced}

    def parent_name(self) -> str:
        """Whom the clock follows, for the log."""
        p = self.sync.parent
        return "no one" if p is None else f"node {self.cfg.radios[p]} (stratum " \
            f"{self.sync.stratum - 1})"
