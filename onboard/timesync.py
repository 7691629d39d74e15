"""One period clock for the swarm, agreed over the radio links with MAVLink ``TIMESYNC``.

Every agent runs its periods on its *shared clock*, ``raw + correction``: ``raw`` is its own
time source (the autopilot's ``SYSTEM_TIME``, or a base station's host clock) and
``correction`` is kept here so that every shared clock follows one reference node's
(``[clock] reference``; ``mavswarm configs`` names the base station).  Time sources disagree
by more than Floodmin tolerates (about 0.3 s, ``onboard.period``): SITL's ``SYSTEM_TIME`` is
0.4-2 s behind the host clock, a companion computer's clock without GPS or NTP can be off by
seconds, and crystals drift by tens of ppm.  The scheme is NTP's (RFC 5905: strata, a clock
filter keeping the sample of least delay) cut down to point-to-point radio links:

* **Exchange**, per radio link every ``interval_s`` (the reference sends its ``CLOCK``
  alone): a request ``TIMESYNC(tc1 = 0, ts1 = the
  sender's raw time)`` with a ``CLOCK`` (``onboard.protocol``: the sender's stratum and
  reference); the neighbour answers at once with ``TIMESYNC(tc1 = its shared time, ts1 = the
  request's ts1)``, both in nanoseconds as MAVLink defines them.  A reply read at raw time
  ``t4`` gives the neighbour's shared clock against this agent's raw clock,
  ``theta = tc1 - (ts1 + t4) / 2``, to within half the difference of the two directions'
  delays; ``delay = t4 - ts1``.  A reply whose ``ts1`` this agent did not send on that link
  (another node's, a duplicate, a stale one) is refused.
* **Clock filter**: per link, the sample of least delay among the last ``FILTER`` (queues in
  the radio add delay to one direction more than the other, so the fastest exchange is the
  most symmetric).  The ``CLOCK`` carries the sender's *epoch*, one more at each of its steps:
  a new epoch voids that link's samples.
* **Strata**: the reference is stratum 0; every other agent is one more than the lowest
  stratum among its neighbours heard within ``timeout_s`` (same reference, a sample in the
  filter) and follows that neighbour (ties: the lower id), its *parent*.  Without one it is
  ``MAX_STRATUM`` (unsynchronised) and keeps its correction (it free-runs: 50 ppm is 1 ms in
  20 s).  A parent that dies leaves a loop counting up to ``MAX_STRATUM`` within a few
  intervals, as in distance-vector routing; meanwhile the two follow each other and hold still.
* **Correction**: the parent's filtered ``theta``.  An error above ``step_s`` plus the
  sample's uncertainty (half its delay) is stepped (the caller says when a step is allowed: not
  in the middle of a period); a smaller one is slewed
  at most ``slew`` seconds per second, continuously, so the shared clock never runs back and a
  phase boundary never comes twice.

Sans-IO: messages and raw times in, messages and corrections out.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.protocol import ClockInfo

M = mavlink2
#: stratum of an agent that follows no one (NTP's "unsynchronized")
MAX_STRATUM = 16
#: samples kept per link for the clock filter
FILTER = 8
#: a reply later than this after its request is refused (a stale echo)
MAX_DELAY_S = 5.0
NS = 1e9


@dataclass(frozen=True)
class ClockParams:
    """``[clock]`` of an agent's configuration (module docstring)."""

    #: the node whose clock the swarm follows; None: every agent keeps its own time source
    reference: int | None = None
    interval_s: float = 2.0
    #: a neighbour heard from less recently than this is no parent
    timeout_s: float = 8.0
    step_s: float = 0.25
    slew: float = 0.01
    #: a robot joins its first period only once synchronised, or after this long trying
    sync_wait_s: float = 60.0

    def __post_init__(self) -> None:
        if self.reference is not None and not 0 <= self.reference <= 255:
            raise ValueError(f"clock reference must be a node id in [0, 255], got "
                             f"{self.reference}")
        for name in ("interval_s", "timeout_s", "step_s", "sync_wait_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"clock {name} must be positive")
        if not 0 < self.slew < 1:
            raise ValueError("clock slew must be in (0, 1): the shared clock must not run back")


@dataclass
class _Link:
    neighbour: int
    sent: deque[int]                       # ts1 of the requests in flight (ns)
    samples: deque[tuple[float, float, float]]   # (raw at reply, theta, delay)
    stratum: int = MAX_STRATUM
    reference: int | None = None
    epoch: int | None = None
    heard: float = -math.inf               # raw time of the last CLOCK or reply


class ClockSync:
    """The correction of one agent's shared clock (module docstring)."""

    def __init__(self, my_id: int, params: ClockParams, ports: Mapping[str, int]) -> None:
        self.id = my_id
        self.params = params
        self.links = {p: _Link(nb, deque(maxlen=4), deque(maxlen=FILTER))
                      for p, nb in ports.items()}
        self.is_reference = params.reference == my_id
        self.enabled = params.reference is not None
        self.stratum = 0 if self.is_reference else MAX_STRATUM
        self.parent: str | None = None
        # the correction is c_a at raw r_a, moving towards c_a + err at `slew` s/s
        self._c_a = 0.0
        self._r_a = 0.0
        self._err = 0.0
        self._next = -math.inf
        # a sample, a CLOCK or a request round since the last update (only those change it)
        self._dirty = True
        self.synced = self.is_reference or not self.enabled
        self.counters = {"timesync_sent": 0, "timesync_answered": 0, "timesync_samples": 0,
                         "timesync_refused": 0, "clock_steps": 0, "parent_changes": 0}

    # -- the correction -------------------------------------------------------------------
    def correction(self, raw: float) -> float:
        """Seconds to add to raw time ``raw`` for the shared clock."""
        move = min(abs(self._err), self.params.slew * max(0.0, raw - self._r_a))
        return self._c_a + math.copysign(move, self._err)

    def error(self, raw: float) -> float | None:
        """The parent's clock less this shared clock now (None: no parent)."""
        if self.parent is None:
            return None
        best = self._best(self.links[self.parent])
        return None if best is None else best[0] - self.correction(raw)

    def reset(self, raw: float) -> None:
        """The raw clock jumped (a confirmed ``SYSTEM_TIME`` jump): every sample is void."""
        for lk in self.links.values():
            lk.samples.clear()
            lk.sent.clear()
        self._c_a, self._r_a, self._err = self.correction(raw), raw, 0.0
        self._dirty = True

    # -- messages -------------------------------------------------------------------------
    def deadline(self) -> float:
        """Raw time of the next requests (inf: nothing to ask)."""
        return self._next if self.enabled and self.links else math.inf

    def requests(self, raw: float) -> dict[str, list[Any]]:
        """The messages to send per port at raw time ``raw`` (empty before the deadline)."""
        if raw < self.deadline():
            return {}
        self._next = raw + self.params.interval_s
        self._dirty = True   # neighbours may have timed out since
        ts1 = int(raw * NS)
        out = {}
        clock = ClockInfo(min(self.stratum, 255), self.params.reference,
                          self.counters["clock_steps"] % 256).to_tunnel()
        for port, lk in self.links.items():
            if self.is_reference:
                out[port] = [clock]   # it asks no one: it only says it is the reference
                continue
            lk.sent.append(ts1)
            out[port] = [M.MAVLink_timesync_message(0, ts1), clock]
            self.counters["timesync_sent"] += 1
        return out

    def clock_announced(self, port: str, msg: ClockInfo, raw: float) -> None:
        """A neighbour's ``CLOCK``: its stratum and reference."""
        lk = self.links[port]
        if msg.epoch != lk.epoch:
            # its clock stepped since (or this is the first word): what was measured of it
            # before is void, and so are the replies still on their way
            lk.samples.clear()
            lk.sent.clear()
        lk.stratum, lk.reference, lk.heard, lk.epoch = msg.stratum, msg.reference, raw, \
            msg.epoch
        self._dirty = True

    def timesync(self, port: str, tc1: int, ts1: int, raw: float) -> Any | None:
        """A ``TIMESYNC`` read on ``port`` at raw time ``raw``: the reply to send to a
        request, None otherwise."""
        if tc1 == 0:
            self.counters["timesync_answered"] += 1
            shared = raw + self.correction(raw)
            return M.MAVLink_timesync_message(int(shared * NS), ts1)
        lk = self.links[port]
        if ts1 not in lk.sent:
            self.counters["timesync_refused"] += 1
            return None
        lk.sent.remove(ts1)
        t1 = ts1 / NS
        delay = raw - t1
        if not 0.0 <= delay <= MAX_DELAY_S:
            self.counters["timesync_refused"] += 1
            return None
        lk.samples.append((raw, tc1 / NS - (t1 + raw) / 2.0, delay))
        lk.heard = raw
        self.counters["timesync_samples"] += 1
        self._dirty = True
        return None

    # -- following the parent -------------------------------------------------------------
    def _best(self, lk: _Link) -> tuple[float, float] | None:
        """(theta, delay) of the link's sample of least delay (ties: the newest)."""
        if not lk.samples:
            return None
        _, theta, delay = min(lk.samples, key=lambda s: (s[2], -s[0]))
        return theta, delay

    def update(self, raw: float, may_step: bool) -> float | None:
        """Choose the parent and steer the correction at raw time ``raw``.  Returns the step
        taken (seconds), or None; with ``may_step`` False an error beyond ``step_s`` is left
        for the caller (:attr:`step_wanted`).  Only a sample, a ``CLOCK`` or a request round
        (timeouts) changes the outcome: between those it returns at once, unless a step is
        wanted."""
        if not self.enabled or self.is_reference or not (self._dirty or self.step_wanted):
            return None
        self._dirty = False
        self.step_wanted = False
        p = self.params
        best: tuple[int, int, str] | None = None
        for port, lk in self.links.items():
            fresh = raw - lk.heard <= p.timeout_s and lk.samples \
                and raw - lk.samples[-1][0] <= p.timeout_s
            if fresh and lk.reference == p.reference and lk.stratum < MAX_STRATUM - 1:
                cand = (lk.stratum, lk.neighbour, port)
                best = cand if best is None or cand < best else best
        if best is None:
            self.stratum, self.parent = MAX_STRATUM, None
            return None
        if best[2] != self.parent:
            self.counters["parent_changes"] += 1
        self.stratum, self.parent = best[0] + 1, best[2]
        theta, delay = self._best(self.links[self.parent])
        c = self.correction(raw)
        err = theta - c
        # theta is uncertain by up to half its exchange's delay: only an error beyond that
        # is stepped (a loaded computer or a queue in the radio must not make the clock jump
        # back and forth); the rest is slewed
        if abs(err) > p.step_s + delay / 2.0:
            if not may_step:
                self.step_wanted = True
                return None
            self._c_a, self._r_a, self._err = theta, raw, 0.0
            self.counters["clock_steps"] += 1
            self.synced = True
            return err
        self._c_a, self._r_a, self._err = c, raw, err
        self.synced = True
        return None

    step_wanted = False
