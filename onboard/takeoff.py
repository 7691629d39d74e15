"""From the takeoff to the start position: when the takeoff is over, and when the vehicle is
at the start.

Bring-up ends (state ``to_start``) when the autopilot accepts the takeoff; the agent then waits
for the takeoff to be over by the autopilot's own state (``EXTENDED_SYS_STATE``: in the air, no
longer taking off, and on PX4 out of AUTO.TAKEOFF, in two reports in a row; without that
message, within a metre of the altitude in two position reports half a second apart) before it
sends the start point, and is at the start when two position reports in a row are within 2 m
of it and within ``ALTITUDE_TOLERANCE_M`` of the altitude.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent_config import AgentConfig

M = mavlink2
__all__ = ["ALTITUDE_TOLERANCE_M", "Takeoff"]

#: At the start point: the height above home within this of ``altitude_m`` (m).
ALTITUDE_TOLERANCE_M = 0.5


class Takeoff:
    """The reports that say the takeoff is over and the start reached (module docstring; the
    agent's configuration, ``cfg``, read as it is when asked)."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.landed_state: int | None = None    # EXTENDED_SYS_STATE's, when it comes
        self._landed_reports = 0
        self._positions = 0
        self._airborne_since: tuple[int, float] | None = None   # (reports, now) when first so
        self._at_start = 0                       # position reports in a row at the start

    def landed(self, state: int) -> None:
        """An ``EXTENDED_SYS_STATE``'s landed state."""
        self.landed_state = state
        self._landed_reports += 1

    def position(self) -> None:
        """A position report came."""
        self._positions += 1

    def airborne(self, now: float, rel_alt: float | None, mode_name: str) -> bool:
        """Whether the takeoff is over, by the autopilot's own state."""
        if self.landed_state is not None:
            ok = self.landed_state == M.MAV_LANDED_STATE_IN_AIR and mode_name != "AUTO.TAKEOFF"
            mark, need = self._landed_reports, 1
        else:
            ok = rel_alt is not None and rel_alt >= self.cfg.altitude_m - 1.0
            mark, need = self._positions, 1
        if not ok:
            self._airborne_since = None
            return False
        if self._airborne_since is None:
            self._airborne_since = (mark, now)
        first, t0 = self._airborne_since
        return mark - first >= need and (self.landed_state is not None or now - t0 >= 0.5)

    def restart(self) -> None:
        """A new start point was sent: count the reports there afresh."""
        self._at_start = 0

    def at_start(self, position: np.ndarray, start: np.ndarray, rel_alt: float) -> bool:
        """A position report in ``to_start``: at the start when two in a row are there."""
        there = np.linalg.norm(position - start) < 2.0 and \
            abs(rel_alt - self.cfg.altitude_m) <= ALTITUDE_TOLERANCE_M
        self._at_start = self._at_start + 1 if there else 0
        return self._at_start >= 2
