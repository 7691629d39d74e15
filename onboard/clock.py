"""The agent's clock: the autopilot's own time, followed from the host's monotonic clock.

Every timer of the agent core runs on the ``now`` its runtime hands it.  In the field and
against SITL that is the autopilot's clock, never the host's: SITL at ``--speedup 5`` runs
five simulated seconds per wall second, and its radios, physics and ``SYSTEM_TIME`` with it,
so an agent timing its dwells and heartbeats on the host clock would measure a fifth of each
dwell and fall out of the period schedule.  :class:`FollowClock` maps the host's monotonic
time onto the autopilot's boot time (``time_boot_ms``, which ``SYSTEM_TIME``,
``GLOBAL_POSITION_INT`` and the other streams carry), so that ``now`` advances at the
autopilot's rate, whatever it is, and stays continuous and non-decreasing:

* before the first sample, ``now`` is the host's monotonic time (rate 1);
* the first sample fixes the offset (``now`` does not jump); then each sample re-anchors the
  mapping at the sample's arrival, with the rate a least-squares fit of boot time against
  arrival time over the last ``window_s`` host seconds, nudged by the gap between ``now`` and
  the autopilot's time so that rounding and jitter do not accumulate;
* ``now`` never runs back: ahead of the autopilot it slows down, behind by more than
  ``STEP_S`` it steps forward (the first second, before a rate is fitted, or a host that
  stalled); an autopilot that reboots (boot time back by more than a second) keeps
  ``now`` where it is and follows the new boot time from there.

At speed-up 1 the rate is 1 within the crystals' drift (50 ppm); a fixed node without an
autopilot stays on the host clock.  Sans-IO: samples and host times in, times out.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2

#: host seconds of samples the rate is fitted over
WINDOW_S = 10.0
#: a gap between ``now`` and the autopilot's time is closed over about this many seconds
CATCH_UP_S = 2.0
#: ``now`` this far behind the autopilot (its seconds) steps forward at once (the first
#: second's samples, before a rate is fitted, or a host that stalled)
STEP_S = 0.25
#: the rate is kept within these bounds (a bad sample cannot stop or race the clock)
RATE_MIN, RATE_MAX = 0.05, 50.0


class FollowClock:
    """``now(mono)``: the autopilot's time on the host's monotonic clock (module docstring)."""

    def __init__(self, window_s: float = WINDOW_S) -> None:
        self.window_s = window_s
        self.rate = 1.0
        self._a_mono = 0.0     # the mapping: now = a_now + rate (mono - a_mono)
        self._a_now = 0.0
        self._offset: float | None = None    # now - boot time, fixed at the first sample
        self._samples: deque[tuple[float, float]] = deque()
        self._last_boot = -math.inf
        self._last_out = -math.inf
        self.samples = 0
        self.reboots = 0
        self.steps = 0

    def now(self, mono: float) -> float:
        """The agent's time at host monotonic time ``mono``."""
        t = mono if self._offset is None else self._a_now + self.rate * (mono - self._a_mono)
        self._last_out = max(self._last_out, t)
        return self._last_out

    def mono_at(self, t: float) -> float:
        """Host monotonic time at which ``now`` reaches ``t`` (for sleeping until a
        deadline)."""
        if self._offset is None:
            return t
        return self._a_mono + (t - self._a_now) / self.rate

    def sample(self, mono: float, boot_s: float) -> None:
        """The autopilot said its boot time was ``boot_s`` in a message read at ``mono``."""
        if not math.isfinite(boot_s) or not math.isfinite(mono):
            return
        self.samples += 1
        cur = self.now(mono)
        if self._offset is None or boot_s < self._last_boot - 1.0:
            # first contact, or a reboot: follow the (new) boot time from where now is
            if self._offset is not None:
                self.reboots += 1
            self._samples.clear()
            self._offset = cur - boot_s
            self._a_mono, self._a_now = mono, cur
        elif cur < self._offset + boot_s - STEP_S:
            # behind: step forward (never back), so the agent's timers catch up at once
            self.steps += 1
            cur = self._offset + boot_s
            self._last_out = cur
        self._last_boot = boot_s
        self._samples.append((mono, boot_s))
        while self._samples and self._samples[0][0] < mono - self.window_s:
            self._samples.popleft()
        rate = self._fit()
        if rate is not None:
            # now ahead of the autopilot: a little slower; behind: a little faster
            gap = cur - (self._offset + boot_s)
            rate *= 1.0 - max(-0.2, min(0.2, gap / (CATCH_UP_S * rate)))
            self.rate = max(RATE_MIN, min(RATE_MAX, rate))
        self._a_mono, self._a_now = mono, cur

    def _fit(self) -> float | None:
        s = self._samples
        if len(s) < 3 or s[-1][0] - s[0][0] < 1.0:
            return None
        m0, b0 = s[0]
        xs = [m - m0 for m, _ in s]
        ys = [b - b0 for _, b in s]
        mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
        sxx = sum((x - mx) ** 2 for x in xs)
        if sxx <= 0:
            return None
        slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx
        return slope if RATE_MIN <= slope <= RATE_MAX else None


class ClockSource:
    """The MAVLink system a node without an autopilot of its own takes its time from
    (``--clock CONN``: a base station's agent, the ground station).

    Sans-IO: :meth:`read` takes a message read on the clock port and feeds the
    :class:`FollowClock`; :meth:`keepalive` gives what to send there: a heartbeat every call
    (so the source streams to this port) and, while no ``SYSTEM_TIME`` has come for 3 s, a
    ``SET_MESSAGE_INTERVAL`` asking for it at 1 Hz.  The source is the first system whose
    heartbeat comes from component 1 (an autopilot).
    """

    QUIET_S = 3.0

    def __init__(self, clock: FollowClock, mav_type: int) -> None:
        self.clock = clock
        self.mav_type = mav_type
        self.source: tuple[int, int] | None = None
        self._last = -math.inf

    def read(self, m: Any, mono: float) -> tuple[str, Any] | None:
        """One message read at host time ``mono``: ``("source", sysid)`` when it names the
        source, ``("unix", seconds)`` for a ``SYSTEM_TIME`` with a Unix time (0 until the
        source's GPS has given one), else None.  Any ``SYSTEM_TIME`` of the source's is a
        sample of its boot time."""
        src = (m.get_srcSystem(), m.get_srcComponent())
        kind = m.get_type()
        if kind == "HEARTBEAT" and self.source is None and src[1] == 1:
            self.source = src
            return "source", src[0]
        if kind == "SYSTEM_TIME" and src == self.source:
            self.clock.sample(mono, m.time_boot_ms * 1e-3)
            self._last = self.clock.now(mono)
            if m.time_unix_usec > 0:
                return "unix", m.time_unix_usec * 1e-6
        return None

    def keepalive(self, now: float) -> list[Any]:
        """The messages to send the source at clock time ``now`` (call about once a second)."""
        out = [M.MAVLink_heartbeat_message(self.mav_type, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                           M.MAV_STATE_ACTIVE, 3)]
        if self.source is not None and now - self._last > self.QUIET_S:
            out.append(M.MAVLink_command_long_message(
                *self.source, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                M.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6, 0, 0, 0, 0, 0))
        return out
