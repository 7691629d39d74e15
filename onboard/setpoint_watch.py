"""Whether the vehicle follows the agent's setpoint: a target not followed is a fault.

ArduCopter silently ignores a GUIDED position target outside an enabled fence: no ack, no
text, no move (measured on ArduCopter 4.7 SITL).  The safety filter keeps every setpoint inside
the workspace, which lies inside the fence by ``fence_margin_m``, so this should never happen;
if it does (a fence not the agent's, a wrong origin, an autopilot ignoring the agent for a
reason of its own), nothing else would say so.  :class:`SetpointWatch` notices: a new target
more than ``min_distance_m`` away must see the vehicle come ``progress_m`` closer (or arrive)
within ``bound_s`` while the agent commands; otherwise it reports once per target.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["NOT_FOLLOWED_S", "SetpointWatch"]

#: Time (s) a new target has to show progress: a reversing copter brakes for about 2 s first.
NOT_FOLLOWED_S = 5.0


class SetpointWatch:
    """See the module docstring."""

    def __init__(self, bound_s: float = NOT_FOLLOWED_S, progress_m: float = 1.0,
                 min_distance_m: float = 2.0) -> None:
        self.bound_s = bound_s
        self.progress_m = progress_m
        self.min_distance_m = min_distance_m
        self.target: np.ndarray | None = None
        self.since = math.inf
        self.start_d = math.inf
        self.faults = 0

    def setpoint(self, now: float, target: np.ndarray, position: np.ndarray | None) -> None:
        """A setpoint was sent (a repeat of the same target changes nothing)."""
        if self.target is not None and np.allclose(self.target, target):
            return
        self.target = np.array(target, dtype=float)
        d = math.inf if position is None else float(np.linalg.norm(position - self.target))
        self.since, self.start_d = (now, d) if d > self.min_distance_m else (math.inf, d)

    def stop(self) -> None:
        """The agent no longer commands (a pilot, a failsafe, a stop): nothing to watch."""
        self.target, self.since = None, math.inf

    def position(self, now: float, position: np.ndarray) -> str | None:
        """A position report; a description of the fault the first time the target is found
        not followed, else None."""
        if self.target is None or math.isinf(self.since):
            return None
        d = float(np.linalg.norm(position - self.target))
        if math.isinf(self.start_d):
            self.start_d = d          # the first position since the target was set
        if d <= self.min_distance_m or d <= self.start_d - min(self.progress_m,
                                                               0.5 * self.start_d):
            self.since = math.inf     # followed
            return None
        if now - self.since < self.bound_s:
            return None
        self.since = math.inf
        self.faults += 1
        return (f"target ({self.target[0]:.1f}, {self.target[1]:.1f}) not followed: "
                f"{d:.1f} m away after {self.bound_s:g} s (was {self.start_d:.1f} m); an "
                f"autopilot ignores targets outside its fence")
