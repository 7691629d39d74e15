"""A simulated vehicle with PX4's personality: ``SimVehicle``'s flight model behind PX4's MAVLink.

``Px4Vehicle`` flies like ``sitl.vehicle.SimVehicle`` (the same point mass and position
controller, with PX4's speed limits) but speaks as a PX4 multicopter does, in the ways a MAVSDK
or pymavlink client depends on:

* HEARTBEAT with ``MAV_AUTOPILOT_PX4`` and PX4's custom modes (``onboard.modes``: main mode in
  bits 16-23, sub mode in 24-31).  It boots in AUTO.LOITER (HOLD), the mode PX4 sits in on
  the ground without a remote control.  Modes are changed with ``MAV_CMD_DO_SET_MODE``
  (param2 main, param3 sub) or ``SET_MODE``; the manual modes need a remote control and are
  refused (there is none).
* Telemetry streams without being asked, as PX4's MAVLink instances do (:data:`PX4_STREAMS`),
  and ``SYSTEM_TIME`` carries the host's Unix time from boot (PX4 SITL takes it from the
  computer's clock, not from GPS).
* OFFBOARD needs a setpoint stream: a switch is refused unless a ``SET_POSITION_TARGET_*``
  arrived within ``COM_OF_LOSS_T``; in OFFBOARD the latest setpoint is flown; when the stream
  stops for ``COM_OF_LOSS_T`` the vehicle leaves OFFBOARD ("Failsafe activated") for the mode
  ``COM_OBL_RC_ACT`` names, where the modes that need a remote control fall back to RTL (what
  PX4 SIH without one did when its companion was killed).  Setpoints sent in another mode are
  not flown but keep the stream alive, so a pilot can give the vehicle back to OFFBOARD.
* ``MAV_CMD_NAV_TAKEOFF`` (armed): AUTO.TAKEOFF to ``param7`` (AMSL) or ``MIS_TAKEOFF_ALT``
  above home, then AUTO.LOITER at that height; ``NAV_LAND`` AUTO.LAND (disarms on touchdown),
  ``NAV_RETURN_TO_LAUNCH`` AUTO.RTL (climb to ``RTL_RETURN_ALT``, return, land).
* A relative-altitude position target is converted as PX4 (main, 2025) does it, with the gap
  between home and the estimator's reference altitude taken with the wrong sign: the vehicle
  holds ``2 * ref_alt_gap_m`` below the target (:class:`Px4Options`; measured on PX4 SIH: home
  490.015 m, reference 489.05 m, 15 m held at 13.1 m).  AMSL targets are flown right.
* Parameters are PX4's names (:data:`PX4_PARAMS`) with PX4's bytewise encoding of integers in
  ``PARAM_VALUE`` (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``).
* A companion computer's heartbeat (``MAV_TYPE_ONBOARD_CONTROLLER``) lost for
  ``COM_OBC_LOSS_T`` gives "Connection to mission computer lost" and nothing else.

* A geofence uploaded with the mission protocol (``sitl.vehicle_fence``; inclusion polygons
  enforced): leaving it takes ``GF_ACTION`` as PX4 SIH does: 1 a warning ("Geofence:
  approaching or outside geofence") and nothing else, 2 HOLD, 3 HOLD for 5 s then RTL, 4
  termination, 5 LAND ("Failsafe activated").

Not simulated: PX4's own trajectory generator and controller (moves take the ArduCopter
controller's time at PX4's speed limits), PX4's correction of its home altitude in the two
minutes after takeoff, missions, remote control.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.modes import (
    PX4_ACRO,
    PX4_ALTCTL,
    PX4_AUTO,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MANUAL,
    PX4_OFFBOARD,
    PX4_POSCTL,
    PX4_STABILIZED,
    mode_name,
    px4_custom_mode,
    px4_modes,
)
from sitl import vehicle_params as vp
from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_commands import Cmd
from sitl.vehicle_fence import FenceStore, inclusion_polygons, point_in_polygon
from sitl.vehicle_geo import geodetic_to_ned

M = mavlink2

#: Messages PX4 streams on a MAVLink instance without being asked (Hz).  PX4's "onboard"
#: instance sends most of them faster; these keep the simulator cheap and a client's
#: ``SET_MESSAGE_INTERVAL`` changes them as on PX4.
PX4_STREAMS = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
               M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
               M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
               M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0, M.MAVLINK_MSG_ID_ATTITUDE: 5.0,
               M.MAVLINK_MSG_ID_VFR_HUD: 4.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0}

#: PX4 parameters: name -> (type, default).  Those in :data:`_INTERNAL` also set the flight
#: model's ArduPilot-named limit (value times scale).
PX4_PARAMS: dict[str, tuple[int, float]] = {
    "MAV_SYS_ID": (vp.INT32, 1),
    "MIS_TAKEOFF_ALT": (vp.REAL32, 2.5),
    "COM_OF_LOSS_T": (vp.REAL32, 1.0),
    "COM_OBL_RC_ACT": (vp.INT32, 0),
    "COM_OBC_LOSS_T": (vp.REAL32, 5.0),
    "COM_DISARM_LAND": (vp.REAL32, 2.0),
    "COM_DISARM_PRFLT": (vp.REAL32, 10.0),
    "COM_RC_IN_MODE": (vp.INT32, 1),
    "NAV_DLL_ACT": (vp.INT32, 0),
    "NAV_RCL_ACT": (vp.INT32, 2),
    "GF_ACTION": (vp.INT32, 2),
    "GF_MAX_HOR_DIST": (vp.REAL32, 0.0),
    "GF_MAX_VER_DIST": (vp.REAL32, 0.0),
    "MPC_XY_CRUISE": (vp.REAL32, 5.0),
    "MPC_ACC_HOR": (vp.REAL32, 3.0),
    "MPC_Z_VEL_MAX_UP": (vp.REAL32, 3.0),
    "MPC_Z_VEL_MAX_DN": (vp.REAL32, 1.5),
    "MPC_LAND_SPEED": (vp.REAL32, 0.7),
    "RTL_RETURN_ALT": (vp.REAL32, 60.0),
}
#: PX4 parameter -> (the flight model's ArduCopter parameter, scale)
_INTERNAL = {"MAV_SYS_ID": ("SYSID_THISMAV", 1.0), "MPC_XY_CRUISE": ("WPNAV_SPEED", 100.0),
             "MPC_ACC_HOR": ("WPNAV_ACCEL", 100.0),
             "MPC_Z_VEL_MAX_UP": ("WPNAV_SPEED_UP", 100.0),
             "MPC_Z_VEL_MAX_DN": ("WPNAV_SPEED_DN", 100.0),
             "MPC_LAND_SPEED": ("LAND_SPEED", 100.0), "RTL_RETURN_ALT": ("RTL_ALT", 100.0),
             "COM_DISARM_PRFLT": ("DISARM_DELAY", 1.0)}

#: What a refused mode change is answered with (commander's second ack; the first is always
#: ACCEPTED, sent by PX4's MAVLink receiver as it passes the command on).
MODE_REFUSED = M.MAV_RESULT_TEMPORARILY_REJECTED
#: COM_OBL_RC_ACT -> PX4 mode on offboard loss (0-2 need a remote control: RTL instead).
_OBL_ACTION = {0: (PX4_AUTO, PX4_AUTO_RTL), 1: (PX4_AUTO, PX4_AUTO_RTL),
               2: (PX4_AUTO, PX4_AUTO_RTL), 3: (PX4_AUTO, PX4_AUTO_RTL),
               4: (PX4_AUTO, PX4_AUTO_LAND), 5: (PX4_AUTO, PX4_AUTO_LOITER)}
#: PX4 modes the simulation flies -> the flight model's mode
_FLOWN = {(PX4_AUTO, PX4_AUTO_LOITER): vp.LOITER, (PX4_AUTO, PX4_AUTO_TAKEOFF): vp.LOITER,
          (PX4_AUTO, PX4_AUTO_LAND): vp.LAND, (PX4_AUTO, PX4_AUTO_RTL): vp.RTL,
          (PX4_OFFBOARD, 0): vp.GUIDED}
_NEEDS_RC = frozenset({PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_ACRO, PX4_STABILIZED})
_CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                 | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)
_PX4_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 0xFF   # 1.16.0, FIRMWARE_VERSION_TYPE_OFFICIAL


@dataclass(frozen=True)
class Px4Options:
    """What sets this PX4 apart from a perfect one (module docstring)."""

    #: home above the estimator's reference altitude, m (PX4 SIH: 490.015 - 489.05)
    ref_alt_gap_m: float = 0.965
    #: convert relative-altitude targets with that gap's sign wrong, as PX4 main does
    rel_alt_sign_bug: bool = True
    #: a commanded mode change takes effect this long after its COMMAND_ACK (PX4's
    #: commander and navigator run after the ack; a heartbeat in between shows the old mode)
    mode_delay_s: float = 0.0
    #: the simulation's speed-up: PX4 SITL multiplies its link-loss timeouts (COM_OF_LOSS_T,
    #: COM_OBC_LOSS_T) by PX4_SIM_SPEED_FACTOR, since its clients stream on host time
    speed_factor: float = 1.0


def _int_as_float(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _float_as_int(x: float) -> int:
    return struct.unpack("<i", struct.pack("<f", x))[0]


class Px4Params(vp.Params):
    """PX4's parameters, its integers sent bytewise (their bits as the float's)."""

    def __init__(self) -> None:
        super().__init__()
        for name, (ptype, default) in PX4_PARAMS.items():
            self.add(name, ptype, default)

    def wire_value(self, name: str) -> float:
        """The value as PX4's PARAM_VALUE carries it."""
        v = self.values[name]
        return _int_as_float(int(v)) if self.types[name] == vp.INT32 else v

    def from_wire(self, name: str, value: float) -> float:
        """A PARAM_SET's value as the number it stands for."""
        return float(_float_as_int(value)) if self.types[name] == vp.INT32 else value


class Px4Vehicle(SimVehicle):
    """One simulated PX4 multicopter (module docstring)."""

    personality = "px4"

    def __init__(self, config: VehicleConfig | None = None, px4: Px4Options | None = None,
                 **overrides: Any) -> None:
        super().__init__(config, **overrides)
        self.px4 = px4 or Px4Options()
        self.px4_params = Px4Params()
        self.px4_params.values["MAV_SYS_ID"] = float(self.sysid)
        for name, (internal, scale) in _INTERNAL.items():
            if name != "MAV_SYS_ID":
                self._params.store(internal, self.px4_params[name] * scale)
        links = self.links
        links.served = self.px4_params   # the flight model's ArduPilot names stay inside
        self.px4_mode = (PX4_AUTO, PX4_AUTO_LOITER)
        self.mode = vp.LOITER
        self._sp_time = -math.inf       # the latest offboard setpoint's arrival
        self._sp_last: Any = None       # ... and the message
        self._failsafe = False
        self._obc_seen = -math.inf       # the latest companion-computer heartbeat
        self._obc_lost = False
        self.px4_stats = {"offboard_refused": 0, "offboard_losses": 0}
        self._pending: tuple[tuple[int, int], float] | None = None   # a delayed mode change
        self._applying = False
        for i in range(self.ports):
            for msgid, hz in PX4_STREAMS.items():
                links.set_interval(i, msgid, 1.0 / hz)
        links.handlers.update({
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_set_position_target_global,
        })
        self.fence = FenceStore(lambda: self.sysid, links.queue)
        for mid in (M.MAVLINK_MSG_ID_MISSION_COUNT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT,
                    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
                    M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_ACK,
                    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL):
            links.handlers[mid] = self._on_mission
        self._fence_ne: list[list[tuple[float, float]]] = []   # inclusion polygons, N/E m
        self._fence_items: list[Any] = []
        self._breached = False
        self._breach_rtl_at: float | None = None
        self.commands.handlers.update({
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: lambda port, c: self._px4_set_mode(PX4_AUTO, PX4_AUTO_LAND),
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                lambda port, c: self._px4_set_mode(PX4_AUTO, PX4_AUTO_RTL),
            M.MAV_CMD_NAV_LOITER_UNLIM:
                lambda port, c: self._px4_set_mode(PX4_AUTO, PX4_AUTO_LOITER),
        })

    # ---- what the harness and tests read
    @property
    def mode_name(self) -> str:
        """PX4's name of the current mode (``OFFBOARD``, ``AUTO.LOITER``, ...)."""
        return mode_name(M.MAV_AUTOPILOT_PX4, px4_custom_mode(*self.px4_mode))

    @property
    def custom_mode(self) -> int:
        """The HEARTBEAT's ``custom_mode``."""
        return px4_custom_mode(*self.px4_mode)

    def get_param(self, name: str) -> float:
        """A PX4 parameter's value (KeyError if PX4 has none of that name here)."""
        return self.px4_params[name]

    def param_names(self) -> list[str]:
        """PX4 parameter names, in PARAM_VALUE index order."""
        return list(self.px4_params.order)

    def sizes(self) -> dict[str, int]:
        """``SimVehicle.sizes`` and the geofence's (stored, being uploaded)."""
        return {**super().sizes(), **self.fence.sizes()}

    # ---- modes
    def _px4_set_mode(self, main: int, sub: int) -> int:
        """Switch to PX4 mode (main, sub); the MAV_RESULT."""
        key = (main, sub if main == PX4_AUTO else 0)
        name = mode_name(M.MAV_AUTOPILOT_PX4, px4_custom_mode(*key))
        if key == self.px4_mode:
            return M.MAV_RESULT_ACCEPTED
        if main in _NEEDS_RC:
            self._text(M.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not "
                       "available: no manual control")
            return MODE_REFUSED
        if key not in _FLOWN:
            self._text(M.MAV_SEVERITY_CRITICAL, f"Switching to {name} is currently not "
                       "available")
            return MODE_REFUSED
        if main == PX4_OFFBOARD and self.armed and not self._offboard_signal():
            self.px4_stats["offboard_refused"] += 1
            self._text(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not "
                       "available: no offboard signal")
            return MODE_REFUSED
        if key == (PX4_AUTO, PX4_AUTO_TAKEOFF):
            if not (self.armed and self._landed):
                return MODE_REFUSED
            self._enter_px4(key)
            self._start_takeoff(self.px4_params["MIS_TAKEOFF_ALT"])
            return M.MAV_RESULT_ACCEPTED
        if self.px4.mode_delay_s > 0.0 and not self._applying:
            self._pending = (key, self._now + self.px4.mode_delay_s)
            return M.MAV_RESULT_ACCEPTED
        self._enter_px4(key)
        if main == PX4_OFFBOARD and self._sp_last is not None and self.armed \
                and not self._landed:
            # the stream's latest setpoint is flown at once
            self.guided.on_set_position_target_global(0, self._sp_last) \
                if self._sp_last.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" else \
                self.guided.on_set_position_target_local(0, self._sp_last)
        return M.MAV_RESULT_ACCEPTED

    def _enter_px4(self, key: tuple[int, int]) -> None:
        self.px4_mode = key
        self._failsafe = False
        self._enter_mode(_FLOWN[key])

    def _loss_t(self, name: str) -> float:
        return self.px4_params[name] * max(self.px4.speed_factor, 1.0)

    def _offboard_signal(self) -> bool:
        return self._now - self._sp_time <= self._loss_t("COM_OF_LOSS_T")

    def _cmd_do_set_mode(self, port: int, c: Cmd) -> int:
        # PX4 answers DO_SET_MODE twice: ACCEPTED at once from its MAVLink receiver, then
        # commander's own result (measured on PX4 SIH, main 2026)
        self.links.ack(port, M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED, (0, 0))
        if not int(c.param1) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_DENIED
        return self._px4_set_mode(int(c.param2), int(c.param3) if c.param3 == c.param3 else 0)

    def _cmd_arm_disarm(self, port: int, c: Cmd) -> int:
        result = self.commands.arm_disarm(port, c)
        if result == M.MAV_RESULT_FAILED and c.param1 == 1.0:
            self._text(M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health "
                       "failures first")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        return result

    def _on_set_mode(self, port: int, msg: Any) -> None:
        if not self.links.for_me(msg, with_component=False):
            return
        main, sub = px4_modes(msg.custom_mode)
        result = self._px4_set_mode(main, sub) \
            if msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else M.MAV_RESULT_DENIED
        self.links.ack(port, M.MAV_CMD_DO_SET_MODE, result,
                       (msg.get_srcSystem(), msg.get_srcComponent()))

    def _cmd_takeoff(self, port: int, c: Cmd) -> int:
        if not self.armed:
            return M.MAV_RESULT_DENIED
        if not self._landed:
            return M.MAV_RESULT_ACCEPTED if self.px4_mode[1] == PX4_AUTO_TAKEOFF else \
                M.MAV_RESULT_TEMPORARILY_REJECTED
        alt = self.px4_params["MIS_TAKEOFF_ALT"]
        if math.isfinite(c.z):
            alt = c.z - self._home.alt   # param7 is AMSL on PX4
        if not alt > 0.0:
            return M.MAV_RESULT_DENIED
        self._enter_px4((PX4_AUTO, PX4_AUTO_TAKEOFF))
        self._start_takeoff(alt)
        return M.MAV_RESULT_ACCEPTED

    # ---- flight logic
    def _timer(self) -> float:
        t = super()._timer()
        if self._breach_rtl_at is not None:
            t = min(t, self._breach_rtl_at)
        if self._pending is not None:
            t = min(t, self._pending[1])
        if self.px4_mode[0] == PX4_OFFBOARD and self._sp_time > -math.inf:
            t = min(t, self._sp_time + self._loss_t("COM_OF_LOSS_T") + 1e-6)
        if self._obc_seen > -math.inf and not self._obc_lost:
            t = min(t, self._obc_seen + self._loss_t("COM_OBC_LOSS_T") + 1e-6)
        return t

    def _flight_logic(self, t: float) -> None:
        super()._flight_logic(t)
        if self._breach_rtl_at is not None and t + 1e-9 >= self._breach_rtl_at:
            self._check_fence(t)
        if self._pending is not None and t + 1e-9 >= self._pending[1]:
            (main, sub), _ = self._pending
            self._pending = None
            self._applying = True
            try:
                self._px4_set_mode(main, sub)   # (checked again: the signal may be gone)
            finally:
                self._applying = False
        if self.px4_mode[0] == PX4_OFFBOARD and not self._offboard_signal():
            self.px4_stats["offboard_losses"] += 1
            action = int(self.px4_params["COM_OBL_RC_ACT"])
            if self.armed and not self._landed:
                self._text(M.MAV_SEVERITY_CRITICAL, "Failsafe activated: offboard signal lost")
                if action in (6, 7):
                    self._disarm()   # terminate / disarm: the motors stop
                    self._enter_px4((PX4_AUTO, PX4_AUTO_LOITER))
                else:
                    self._enter_px4(_OBL_ACTION.get(action, (PX4_AUTO, PX4_AUTO_RTL)))
                self._failsafe = True
            else:
                self._enter_px4((PX4_AUTO, PX4_AUTO_LOITER))
        if not self._obc_lost and self._obc_seen > -math.inf and \
                t - self._obc_seen > self._loss_t("COM_OBC_LOSS_T"):
            self._obc_lost = True
            self._text(M.MAV_SEVERITY_CRITICAL, "Connection to mission computer lost")

    def _after_step(self, t: float, cmd: dict[str, Any]) -> None:
        super()._after_step(t, cmd)
        self._check_fence(t)
        if self.px4_mode == (PX4_AUTO, PX4_AUTO_TAKEOFF) and not self._takeoff_active \
                and not self._landed and self._spool_until is None:
            target = self._target
            self._enter_px4((PX4_AUTO, PX4_AUTO_LOITER))   # takeoff done: hold there
            self._target = target

    def _touchdown(self, t: float) -> None:
        super()._touchdown(t)
        if not self.armed and self.px4_mode != (PX4_AUTO, PX4_AUTO_LOITER):
            self.px4_mode = (PX4_AUTO, PX4_AUTO_LOITER)
            self.mode = vp.LOITER

    # ---- geofence (GF_ACTION on leaving every inclusion polygon)
    def _on_mission(self, port: int, msg: Any) -> None:
        if self.fence.handles(msg):
            self.fence.handle(port, msg)

    def _inside_fence(self) -> bool:
        if self.fence.items is not self._fence_items:   # a new fence: into this vehicle's frame
            self._fence_items = self.fence.items
            self._fence_ne = [[geodetic_to_ned(self.origin, lat, lon, 0.0)[:2] for lat, lon in p]
                              for p in inclusion_polygons(self.fence.items)]
        if not self._fence_ne:
            return True
        n, e, _ = self._est()
        return any(point_in_polygon(n, e, p) for p in self._fence_ne)

    def _check_fence(self, t: float) -> None:
        if self._breach_rtl_at is not None and t + 1e-9 >= self._breach_rtl_at:
            self._breach_rtl_at = None
            if self.px4_mode == (PX4_AUTO, PX4_AUTO_LOITER):
                self._enter_px4((PX4_AUTO, PX4_AUTO_RTL))
                self._failsafe = True
        if not self.armed or self._landed or (self.px4_mode[1] in (PX4_AUTO_RTL, PX4_AUTO_LAND) \
                and self.px4_mode[0] == PX4_AUTO):
            return
        inside = self._inside_fence()
        if inside:
            self._breached = False
            return
        if self._breached:
            return
        self._breached = True
        action = int(self.px4_params["GF_ACTION"])
        if action == 0:
            return
        self._text(M.MAV_SEVERITY_CRITICAL, "Geofence: approaching or outside geofence")
        if action == 1:
            return
        if action == 4:
            self._text(M.MAV_SEVERITY_EMERGENCY, "Failsafe activated: flight termination")
            self._disarm()
            return
        if action == 3:
            # PX4 holds for COM_FAIL_ACT_T (5 s) before its Return (measured on SIH)
            self._text(M.MAV_SEVERITY_CRITICAL, "Failsafe activated: entering Hold for 5 "
                       "seconds")
            self._enter_px4((PX4_AUTO, PX4_AUTO_LOITER))
            self._breach_rtl_at = t + 5.0
        else:
            self._text(M.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            self._enter_px4((PX4_AUTO, PX4_AUTO_LAND) if action == 5
                            else (PX4_AUTO, PX4_AUTO_LOITER))
        self._failsafe = True

    # ---- incoming
    def _on_heartbeat(self, port: int, msg: Any) -> None:
        if msg.type == M.MAV_TYPE_ONBOARD_CONTROLLER:
            if self._obc_lost:
                self._text(M.MAV_SEVERITY_INFO, "Mission computer regained")
            self._obc_seen, self._obc_lost = self._now, False

    def _note_setpoint(self, msg: Any) -> bool:
        if not self.links.for_me(msg):
            return False
        self._sp_time, self._sp_last = self._now, msg
        return self.px4_mode[0] == PX4_OFFBOARD

    def _on_set_position_target_global(self, port: int, msg: Any) -> None:
        if self._note_setpoint(msg):
            self.guided.on_set_position_target_global(port, msg)

    def _on_set_position_target_local(self, port: int, msg: Any) -> None:
        if self._note_setpoint(msg):
            self.guided.on_set_position_target_local(port, msg)

    def _setpoint_alt_to_up(self, frame: int, alt: float) -> float | None:
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            if self.px4.rel_alt_sign_bug:
                # z = -(alt + ref - home) where -(alt + home - ref) is right
                return alt - self._home_u - 2.0 * self.px4.ref_alt_gap_m
            return self._home_u + alt
        return self._alt_to_up(frame, alt)

    # ---- parameters (PX4's names; integers encoded bytewise)
    def _on_param_set(self, port: int, msg: Any) -> None:
        if not self.links.for_me(msg):
            return
        name, params = msg.param_id, self.px4_params
        if name not in params:
            self.stats["invalid"] += 1
            return
        value = params.from_wire(name, msg.param_value)
        if not math.isfinite(value) or (name == "MAV_SYS_ID" and not 1 <= value <= 255):
            self.stats["invalid"] += 1
            return
        params.values[name] = value
        if name in _INTERNAL:
            internal, scale = _INTERNAL[name]
            self.links.set_param(internal, value * scale)
        self.links.param_value_all(name)

    # ---- telemetry
    def _b_heartbeat(self, mav: Any, t: float) -> Any:
        name = mode_name(M.MAV_AUTOPILOT_PX4, self.custom_mode)
        flags = mavutil.px4_map.get(name.removeprefix("AUTO."),
                                    (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,))[0]
        if self.px4_mode[0] == PX4_OFFBOARD:   # (PX4 main: custom mode + stabilize, 0x11)
            flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            flags |= M.MAV_MODE_FLAG_SAFETY_ARMED
        if self._failsafe:
            status = M.MAV_STATE_CRITICAL
        else:
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, flags,
                                    self.custom_mode, status)

    def _b_system_time(self, mav: Any, t: float) -> Any:
        # PX4 SITL: the computer's clock from boot, GPS or not
        unix = self.config.epoch_unix + t * (1.0 + 1e-6 * self.config.clock_drift_ppm)
        return mav.system_time_encode(round(unix * 1e6), self._boot_ms(t))

    def _b_gps_global_origin(self, mav: Any, t: float) -> Any:
        if not self._origin_set:
            return None
        o = self.origin
        return mav.gps_global_origin_encode(round(o.lat * 1e7), round(o.lon * 1e7),
                                            round((o.alt - self.px4.ref_alt_gap_m) * 1000),
                                            int((t - self._t0) * 1e6))

    def _b_local_position_ned(self, mav: Any, t: float) -> Any:
        if not self._origin_set:
            return None
        n, e, u = self._est()
        b = self.body
        return mav.local_position_ned_encode(self._boot_ms(t), n, e,
                                             -(u + self.px4.ref_alt_gap_m), b.vn, b.ve, -b.vu)

    def _b_autopilot_version(self, mav: Any, t: float) -> Any:
        return mav.autopilot_version_encode(_CAPABILITIES, _PX4_VERSION, 0, 0, 0,
                                            [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                            0x5058_3400 + self.sysid)


def make_vehicle(config: VehicleConfig, personality: str = "arducopter",
                 px4: Px4Options | None = None) -> SimVehicle:
    """A simulated vehicle of the given personality ("arducopter" or "px4")."""
    if personality == "px4":
        return Px4Vehicle(config, px4)
    if personality == "arducopter":
        return SimVehicle(config)
    raise ValueError(f"unknown vehicle personality {personality!r}: 'arducopter' or 'px4'")


PERSONALITIES = ("arducopter", "px4")
