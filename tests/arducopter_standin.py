"""A scripted ArduCopter 4.7 for the agent's pre-flight tests: sans-IO, virtual time.

Only what the agent's fence and failsafe set-up and a short flight touch, answered as measured
on ArduCopter 4.7 SITL (``../shared/DESIGN.md``, "Fence and failsafes, as measured"):

* parameters by name (``PARAM_REQUEST_READ``, ``PARAM_SET`` answered with ``PARAM_VALUE``;
  nothing for a name it lacks), with ``MAV_GCS_SYSID`` or, as older releases, ``SYSID_MYGCS``;
* the fence by the mission protocol: the upload asks for each item with ``MISSION_REQUEST``
  (not ``_INT``), ends with ``MISSION_ACK`` and "Fence Indexed OK", ``FENCE_TOTAL`` = vertices +
  2; the download gives the items back in frame ``GLOBAL``, z 0;
* a GUIDED position target outside an enabled fence is ignored (no ack, no text, no move);
* the GCS failsafe keyed on the heartbeats of ``MAV_GCS_SYSID``'s system: "GCS Failsafe",
  RTL, in GUIDED; "GCS Failsafe Cleared" when they come back, staying in RTL;
* GUIDED, arming, takeoff, positions at 4 Hz, heartbeats, SYSTEM_TIME, EXTENDED_SYS_STATE.

Faults to script: ``corrupt_vertex`` (a downloaded vertex moved), ``ack_error`` (the upload's
``MISSION_ACK`` type), ``refuse`` (parameter names whose ``PARAM_SET`` is answered with the old
value), ``ignore_targets``.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from onboard.mavio import MavPort

M = mavlink2
GUIDED, RTL, LOITER, STABILIZE = 4, 6, 5, 0
FENCE = M.MAV_MISSION_TYPE_FENCE


def inside(poly: list[tuple[float, float]], lat: float, lon: float) -> bool:
    """Point in polygon (ray casting, degrees)."""
    c = False
    for (y1, x1), (y2, x2) in zip(poly, poly[1:] + poly[:1], strict=True):
        if (y1 > lat) != (y2 > lat) and lon < (x2 - x1) * (lat - y1) / (y2 - y1) + x1:
            c = not c
    return c


class StandIn:
    """See the module docstring.  ``feed(data, now)`` takes the agent's bytes; ``poll(now)``
    returns the vehicle's."""

    def __init__(self, sysid: int = 1, home: Geodetic | None = None,
                 gcs_param: str = "MAV_GCS_SYSID") -> None:
        self.sysid = sysid
        self.home = home or Geodetic(49.2574, -123.2432, 80.0)
        self.port = MavPort(sysid, 1)
        self.params: dict[str, float] = {
            "FENCE_ENABLE": 0, "FENCE_TYPE": 7, "FENCE_ACTION": 1, "FENCE_ALT_MAX": 100.0,
            "FENCE_MARGIN": 2.0, "FENCE_TOTAL": 0, gcs_param: 255, "FS_GCS_ENABLE": 0,
            "FS_GCS_TIMEOUT": 5.0, "ARMING_CHECK": 1, "BATT_MONITOR": 4, "BATT_FS_LOW_ACT": 2,
            "BATT_FS_CRT_ACT": 1}
        self.gcs_param = gcs_param
        self.int_params = {n for n in self.params if n not in
                           ("FENCE_ALT_MAX", "FENCE_MARGIN", "FS_GCS_TIMEOUT")}
        self.fence: list[Any] = []      # MISSION_ITEM_INT messages as stored
        self._upload: list[Any] | None = None
        self._upload_n = 0
        self.mode = STABILIZE
        self.armed = False
        self.n = self.e = 0.0           # metres from home
        self.alt = 0.0                  # above home
        self.target: tuple[float, float, float] | None = None
        self.got: list[tuple[float, Any]] = []    # everything the agent sent, with its time
        self.texts: list[str] = []
        self.gcs_seen = -math.inf
        self.gcs_failsafe = False
        self.failsafe_at: float | None = None    # when the GCS failsafe last fired
        self._next = {"hb": 0.0, "pos": 0.0, "slow": 0.0}
        self._t = 0.0
        # scripted faults
        self.corrupt_vertex: int | None = None
        self.ack_error: int | None = None
        self.refuse: set[str] = set()
        self.ignore_targets = False

    # -- what the tests read ------------------------------------------------------------------
    def sent(self, kind: str) -> list[Any]:
        """The agent's messages of a type, in order."""
        return [m for _, m in self.got if m.get_type() == kind]

    def commands(self, command: int) -> list[float]:
        """When each COMMAND_LONG ``command`` came."""
        return [t for t, m in self.got if m.get_type() == "COMMAND_LONG" and
                m.command == command]

    def polygon(self) -> list[tuple[float, float]]:
        """The stored fence's vertices (degrees)."""
        return [(m.x * 1e-7, m.y * 1e-7) for m in self.fence]

    def fence_on(self) -> bool:
        """Enabled with a polygon to enforce."""
        return bool(self.params["FENCE_ENABLE"]) and int(self.params["FENCE_TYPE"]) & 4 != 0 \
            and len(self.fence) >= 3

    # -- the wire -----------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        self.port.send(msg, self._t)

    def _text(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self.texts.append(text)
        self._send(M.MAVLink_statustext_message(severity, text.encode()))

    def _value(self, name: str) -> None:
        t = M.MAV_PARAM_TYPE_INT32 if name in self.int_params else M.MAV_PARAM_TYPE_REAL32
        self._send(M.MAVLink_param_value_message(name.encode(), float(self.params[name]), t,
                                                 len(self.params), 0))

    def feed(self, data: bytes, now: float) -> None:
        """The agent's bytes."""
        self._t = now
        for m in self.port.feed(data, now):
            self.got.append((now, m))
            self._handle(m, now)

    def _handle(self, m: Any, now: float) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if m.get_srcSystem() == round(self.params[self.gcs_param]):
                self.gcs_seen = now
                if self.gcs_failsafe:
                    self.gcs_failsafe = False
                    self._text("GCS Failsafe Cleared", M.MAV_SEVERITY_CRITICAL)
            return
        if getattr(m, "target_system", self.sysid) not in (0, self.sysid):
            return
        if kind == "PARAM_REQUEST_READ":
            if m.param_id in self.params:
                self._value(m.param_id)
        elif kind == "PARAM_SET":
            name = m.param_id
            if name not in self.params:
                return                  # ArduPilot answers nothing for a name it lacks
            if name not in self.refuse:
                v = float(m.param_value)
                self.params[name] = float(round(v)) if name in self.int_params else v
            self._value(name)
        elif kind == "MISSION_COUNT" and m.mission_type == FENCE:
            self._upload, self._upload_n = [], int(m.count)
            self._send(M.MAVLink_mission_request_message(m.get_srcSystem(),
                                                         m.get_srcComponent(), 0, FENCE))
        elif kind == "MISSION_ITEM_INT" and m.mission_type == FENCE and \
                self._upload is not None and m.seq == len(self._upload):
            self._upload.append(m)
            src = (m.get_srcSystem(), m.get_srcComponent())
            if len(self._upload) < self._upload_n:
                self._send(M.MAVLink_mission_request_message(*src, len(self._upload), FENCE))
                return
            if self.ack_error is not None:
                self._send(M.MAVLink_mission_ack_message(*src, self.ack_error, FENCE))
            else:
                self.fence, self._upload = self._upload, None
                self.params["FENCE_TOTAL"] = len(self.fence) + 2
                self._send(M.MAVLink_mission_ack_message(*src, M.MAV_MISSION_ACCEPTED, FENCE))
                self._text("Fence Indexed OK", M.MAV_SEVERITY_DEBUG)
        elif kind == "MISSION_REQUEST_LIST" and m.mission_type == FENCE:
            self._send(M.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(),
                                                       len(self.fence), FENCE))
        elif kind == "MISSION_REQUEST_INT" and m.mission_type == FENCE and \
                m.seq < len(self.fence):
            it = self.fence[m.seq]
            x = it.x + (2000 if m.seq == self.corrupt_vertex else 0)
            self._send(M.MAVLink_mission_item_int_message(
                m.get_srcSystem(), m.get_srcComponent(), m.seq, M.MAV_FRAME_GLOBAL, it.command,
                0, 0, it.param1, 0, 0, 0, x, it.y, 0.0, FENCE))
        elif kind == "COMMAND_LONG":
            self._command(m)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT" and self.mode == GUIDED and self.armed:
            lat, lon = m.lat_int * 1e-7, m.lon_int * 1e-7
            if self.ignore_targets or (self.fence_on() and not inside(self.polygon(), lat, lon)):
                return                  # silently ignored, as ArduCopter does
            n, e, _ = geodetic_to_ned(self.home, lat, lon, 0.0)
            self.target = (n, e, float(m.alt))

    def _command(self, m: Any) -> None:
        c = m.command
        result = M.MAV_RESULT_ACCEPTED
        if c == M.MAV_CMD_DO_SET_MODE:
            self.mode = round(m.param2)
        elif c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if self.fence_on() and not inside(self.polygon(), *self._latlon()):
                result = M.MAV_RESULT_FAILED
                self._text("Arm: Vehicle breaching Polygon fence", M.MAV_SEVERITY_CRITICAL)
            else:
                self.armed = m.param1 == 1
        elif c == M.MAV_CMD_NAV_TAKEOFF:
            if self.armed and self.mode == GUIDED and self.alt < 0.5:
                self.target = (self.n, self.e, float(m.param7))
            else:
                result = M.MAV_RESULT_FAILED
        elif c == M.MAV_CMD_REQUEST_MESSAGE:
            self._after = round(m.param1)
        self._send(M.MAVLink_command_ack_message(c, result))
        if c == M.MAV_CMD_REQUEST_MESSAGE:
            self._message(self._after)

    def _message(self, mid: int) -> None:
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            ok = M.MAV_SYS_STATUS_PREARM_CHECK | M.MAV_SYS_STATUS_AHRS
            self._send(M.MAVLink_sys_status_message(ok, ok, ok, 100, 12000, -1, -1, 0, 0, 0, 0,
                                                    0, 0))
        elif mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon = self._latlon()
            self._send(M.MAVLink_gps_raw_int_message(int(self._t * 1e6), 3, round(lat * 1e7),
                                                     round(lon * 1e7), 0, 100, 100, 0, 0, 12))
        elif mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            self._send(M.MAVLink_system_time_message(int((1.7e9 + self._t) * 1e6),
                                                     int(self._t * 1000)))

    def _latlon(self) -> tuple[float, float]:
        g = ned_to_geodetic(self.home, self.n, self.e, 0.0)
        return g.lat, g.lon

    # -- time -----------------------------------------------------------------------------
    def poll(self, now: float) -> bytes:
        """Advance to ``now``; the vehicle's bytes."""
        dt, self._t = max(now - self._t, 0.0), now
        if self.target is not None and self.mode in (GUIDED, RTL):
            n, e, a = self.target if self.mode == GUIDED else (0.0, 0.0, max(self.alt, 15.0))
            dn, de = n - self.n, e - self.e
            d = math.hypot(dn, de)
            step = min(d, 5.0 * dt)
            if d > 1e-9:
                self.n, self.e = self.n + dn / d * step, self.e + de / d * step
            self.alt += max(min(a - self.alt, 2.5 * dt), -2.5 * dt)
        fs = self.params["FS_GCS_ENABLE"]
        if fs and self.armed and self.mode == GUIDED and not self.gcs_failsafe and \
                now - self.gcs_seen > self.params["FS_GCS_TIMEOUT"] and \
                math.isfinite(self.gcs_seen):
            self.gcs_failsafe, self.failsafe_at = True, now
            self._text("GCS Failsafe", M.MAV_SEVERITY_WARNING)
            self.mode = RTL
        if now >= self._next["hb"]:
            self._next["hb"] = now + 1.0
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | \
                (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self._send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR,
                                                   M.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                                   self.mode, M.MAV_STATE_STANDBY, 3))
        if now >= self._next["pos"]:
            self._next["pos"] = now + 0.25
            lat, lon = self._latlon()
            self._send(M.MAVLink_global_position_int_message(
                int(now * 1000), round(lat * 1e7), round(lon * 1e7),
                round((self.home.alt + self.alt) * 1000), round(self.alt * 1000), 0, 0, 0,
                65535))
        if now >= self._next["slow"]:
            self._next["slow"] = now + 1.0
            self._message(M.MAVLINK_MSG_ID_SYSTEM_TIME)
            landed = M.MAV_LANDED_STATE_IN_AIR if self.alt > 0.5 else \
                M.MAV_LANDED_STATE_ON_GROUND
            self._send(M.MAVLink_extended_sys_state_message(0, landed))
        return self.port.take()
