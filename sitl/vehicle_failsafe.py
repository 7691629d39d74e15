"""ArduCopter's GCS failsafe on the simulated vehicle, as measured on ArduCopter 4.7 SITL.

The GCS is whoever sends as system ``MAV_GCS_SYSID`` (255 by default; ArduCopter 4.7 has no
``SYSID_MYGCS``): its HEARTBEAT (of any ``type``, any component), RC_CHANNELS_OVERRIDE or
MANUAL_CONTROL resets the timer.  With ``FS_GCS_ENABLE`` set and the GCS seen once, a check in
ArduCopter's 3.3 Hz loop (``Copter::failsafe_gcs_check``) finds it silent for more than
``FS_GCS_TIMEOUT`` s: "GCS Failsafe" (WARNING) and the action, in the same tick:

* disarmed: the text only; landed (or in STABILIZE, throttle low): a disarm ("GCS Failsafe:
  Disarming");
* landing with ``FS_OPTIONS`` bit 3: "GCS Failsafe: Continuing Landing"; in AUTO with bit 1:
  "... Continuing Auto Mode"; in a mode that is not an autopilot's (STABILIZE, ALT_HOLD, LOITER,
  POSHOLD, BRAKE) with bit 4 (the default 16): "... Continuing Pilot Control"; nothing changes;
* else ``FS_GCS_ENABLE``: 1 (and the old 2) RTL, else LAND; 3 SmartRTL or RTL; 4 SmartRTL or
  LAND; 5 LAND; 6 DO_LAND_START or RTL; 7 BRAKE or LAND.  SmartRTL and DO_LAND_START are not
  simulated: RTL is flown for them.  It fires in GUIDED.

Heard again within the timeout: "GCS Failsafe Cleared" (WARNING) at the next check; the vehicle
stays in the mode the failsafe chose.  Measured: 3.25-3.33 s after the last heartbeat with a 3 s
timeout (the sim: 3.0-3.3 s, on its 3.3 Hz grid), RTL 30-40 ms after the text (the sim: the same
tick), cleared ~0.2 s after the heartbeats return (the sim: within 0.3 s).

Not imitated: the RC overrides themselves (cleared by the failsafe in ArduCopter; the sim has no
RC), the land-with-pause before LAND, ``MAV_GCS_SYSID_HI``, the other failsafes (radio, battery,
EKF).  Sans-IO: the vehicle hands it messages and times.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl import vehicle_params as vp

M = mavlink2

#: Copter::three_hz_loop, where failsafe_gcs_check runs: 3.3 Hz of its 400 Hz loop
CHECK_PERIOD_S = 1.0 / 3.3
#: Mode::is_autopilot
_AUTOPILOT_MODES = frozenset({vp.AUTO, vp.GUIDED, vp.RTL, vp.LAND, vp.SMART_RTL, vp.AUTO_RTL,
                              vp.CIRCLE, vp.FOLLOW, vp.AVOID_ADSB, vp.GUIDED_NOGPS})
_OPT_CONTINUE_AUTO = 1 << 1
_OPT_CONTINUE_LANDING = 1 << 3
_OPT_CONTINUE_PILOT = 1 << 4
#: messages from the GCS that reset its timer (GCS_MAVLINK: sysid_mygcs_seen)
GCS_MESSAGES = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE,
                M.MAVLINK_MSG_ID_MANUAL_CONTROL)


class GcsFailsafe:
    """The GCS failsafe of vehicle ``v`` (a ``SimVehicle``; module docstring)."""

    def __init__(self, v: Any) -> None:
        self.v = v
        self.last_seen: float | None = None   # the GCS's latest message (None: never)
        self.active = False
        self._slot = -1                       # the 3.3 Hz check last run
        self.stats = {"failsafes": 0, "cleared": 0}

    def _p(self, name: str) -> float:
        return self.v._params[name]

    def on_message(self, port: int, msg: Any) -> None:
        """A HEARTBEAT, RC_CHANNELS_OVERRIDE or MANUAL_CONTROL: the GCS's, if from its system."""
        if msg.get_srcSystem() == int(self._p("MAV_GCS_SYSID")):
            self.last_seen = self.v.now

    def _timeout(self) -> float:
        return max(self._p("FS_GCS_TIMEOUT"), 0.0)

    def _slot_time(self, k: int) -> float:
        return self.v._t0 + k * CHECK_PERIOD_S

    def _slot_after(self, t: float) -> int:
        return math.floor((t - self.v._t0) / CHECK_PERIOD_S + 1e-9) + 1

    def next_time(self) -> float:
        """The next check that could change something (inf: none)."""
        if self._p("FS_GCS_ENABLE") == 0 or self.last_seen is None:
            return math.inf
        quiet_until = self.last_seen + self._timeout()
        if not self.active:
            return self._slot_time(self._slot_after(quiet_until))
        if quiet_until > self.v.now:
            return self._slot_time(max(self._slot_after(self.v.now - 1e-9), self._slot + 1))
        return math.inf

    def tick(self, t: float) -> None:
        """At a vehicle tick: run the check if a 3.3 Hz slot has begun since the last one."""
        if self._p("FS_GCS_ENABLE") == 0 or self.last_seen is None:
            return
        k = self._slot_after(t) - 1
        if k <= self._slot:
            return
        self._slot = k
        silent = t - self.last_seen
        timeout = self._timeout()
        if self.active and silent < timeout:
            self.active = False
            self.stats["cleared"] += 1
            self.v._text(M.MAV_SEVERITY_WARNING, "GCS Failsafe Cleared")
        elif not self.active and silent > timeout:
            self.active = True
            self.stats["failsafes"] += 1
            self._on_event()

    def _on_event(self) -> None:
        # Copter::failsafe_gcs_on_event
        v = self.v
        opts = int(self._p("FS_OPTIONS"))
        landing = v.mode == vp.LAND or (v.mode == vp.RTL and v._rtl_stage == "land")

        def announce(action: str = "") -> None:
            v._text(M.MAV_SEVERITY_WARNING, "GCS Failsafe" + (f": {action}" if action else ""))

        if not v.armed:
            announce()
            return
        if v._landed or v.mode in (vp.STABILIZE, vp.ACRO):
            v._disarm()
            announce("Disarming")
            return
        if landing and opts & _OPT_CONTINUE_LANDING:
            announce("Continuing Landing")
            return
        if v.mode == vp.AUTO and opts & _OPT_CONTINUE_AUTO:
            announce("Continuing Auto Mode")
            return
        if opts & _OPT_CONTINUE_PILOT and v.mode not in _AUTOPILOT_MODES:
            announce("Continuing Pilot Control")
            return
        announce()
        action = int(self._p("FS_GCS_ENABLE"))
        if action == 5:
            v._set_mode(vp.LAND)
        elif action == 7:
            if not v._set_mode(vp.BRAKE):
                v._set_mode(vp.LAND)
        elif action == 4:
            if not v._set_mode(vp.RTL):    # (for SmartRTL, not simulated)
                v._set_mode(vp.LAND)
        elif action in (1, 2, 3, 6):
            if not v._set_mode(vp.RTL):
                v._set_mode(vp.LAND)
        else:
            v._set_mode(vp.LAND)
