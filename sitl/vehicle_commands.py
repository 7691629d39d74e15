"""The simulated vehicle's command table: COMMAND_LONG, COMMAND_INT and SET_MODE.

As ArduCopter's ``GCS_MAVLINK_Copter`` handles them: COMMAND_LONG is converted to COMMAND_INT
(``convert_COMMAND_LONG_to_COMMAND_INT``), each command goes to its handler in
:attr:`Commands.handlers` (a personality replaces some), and every one gets a COMMAND_ACK
(target = the sender) with ArduPilot's result: takeoff while disarmed / flying / in a mode
without user takeoff -> FAILED, a COMMAND_INT takeoff in another frame than
GLOBAL_RELATIVE_ALT -> DENIED, an unknown command -> UNSUPPORTED.  Messages a command asks
for go out after its ack.  SET_MODE is acked with command 11, as ArduPilot does.

The handlers read and drive the owning ``sitl.vehicle.SimVehicle``'s flight state (its
underscored members are shared with its parts).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl import vehicle_params as vp
from sitl.vehicle_geo import Geodetic, ned_to_geodetic
from sitl.vehicle_physics import wrap_pi
from sitl.vehicle_telemetry import SUPPORTED_MESSAGES

M = mavlink2

#: ArduPilot's "force arm" / "force disarm" magic values in COMMAND_LONG param2.
FORCE_ARM_MAGIC = 2989.0
FORCE_DISARM_MAGIC = 21196.0

# COMMAND_LONG commands whose param5/param6 hold a latitude/longitude
# (GCS_MAVLINK::command_long_stores_location).
_LOCATION_COMMANDS = frozenset({M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_SET_ROI,
                                M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_REPOSITION})

_I32_MIN, _I32_MAX = -(2 ** 31), 2 ** 31 - 1


@dataclass
class Cmd:
    """A command in COMMAND_INT form."""

    command: int
    frame: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


#: A command handler: (port, command) -> MAV_RESULT.
CommandHandler = Callable[[int, Cmd], int]


def param_float(x: float) -> float:
    """NaN (MAVSDK's "unused") as 0, as ArduPilot reads unused params."""
    return 0.0 if math.isnan(x) else x


def param_int(x: float, scale: float = 1.0, rounding: bool = False) -> int:
    """A float param cast to an integer: NaN as 0, and saturated to int32 like ARM's VCVT.

    Python's ``int(inf)`` raises where ArduPilot's cast just gives a useless number, which its
    range checks then refuse.
    """
    v = param_float(x) * scale
    if not _I32_MIN <= v <= _I32_MAX:
        return _I32_MIN if v < 0 else _I32_MAX
    return round(v) if rounding else int(v)


def valid_lat_lon(x: int, y: int) -> bool:
    """Whether degrees * 1e7 are a latitude and a longitude."""
    return abs(x) <= 90 * 10 ** 7 and abs(y) <= 180 * 10 ** 7


class Commands:
    """The command table of vehicle ``v`` (a ``SimVehicle``) and ArduCopter's handlers."""

    def __init__(self, v: Any) -> None:
        self.v = v
        #: (port, message id) to send once the current command is acked
        self.after_ack: list[tuple[int, int]] = []
        g = v.guided
        self.handlers: dict[int, CommandHandler] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self.arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self.takeoff,
            M.MAV_CMD_DO_SET_MODE: self.do_set_mode,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda port, c: self.mode_result(vp.RTL),
            M.MAV_CMD_NAV_LAND: lambda port, c: self.mode_result(vp.LAND),
            M.MAV_CMD_NAV_LOITER_UNLIM: lambda port, c: self.mode_result(vp.LOITER),
            M.MAV_CMD_SET_MESSAGE_INTERVAL: lambda port, c: v.links.cmd_set_message_interval(
                port, param_int(c.param1), param_int(c.param2)),
            M.MAV_CMD_GET_MESSAGE_INTERVAL:
                lambda port, c: v.links.cmd_get_message_interval(port, param_int(c.param1)),
            M.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.request_autopilot_capabilities,
            M.MAV_CMD_GET_HOME_POSITION: self.get_home_position,
            M.MAV_CMD_DO_SET_HOME: self.do_set_home,
            M.MAV_CMD_DO_CHANGE_SPEED: g.cmd_change_speed,
            M.MAV_CMD_CONDITION_YAW: self.condition_yaw,
            M.MAV_CMD_DO_REPOSITION: g.cmd_reposition,
        }

    # ---- messages
    def on_command_long(self, port: int, msg: Any) -> None:
        """COMMAND_LONG, converted to COMMAND_INT form."""
        if not self.v.links.for_me(msg):
            return
        command = msg.command
        if command in _LOCATION_COMMANDS:
            x, y = param_int(msg.param5, 1e7, True), param_int(msg.param6, 1e7, True)
        else:
            x, y = param_int(msg.param5), param_int(msg.param6)
        frame = M.MAV_FRAME_GLOBAL
        if command in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_VTOL_TAKEOFF,
                       M.MAV_CMD_DO_SET_ROI_LOCATION):
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
        cmd = Cmd(command, frame, msg.param1, msg.param2, msg.param3, msg.param4, x, y,
                  msg.param7)
        self.run(port, msg, cmd)

    def on_command_int(self, port: int, msg: Any) -> None:
        """COMMAND_INT."""
        if not self.v.links.for_me(msg):
            return
        cmd = Cmd(msg.command, msg.frame, msg.param1, msg.param2, msg.param3, msg.param4,
                  msg.x, msg.y, msg.z)
        self.run(port, msg, cmd)

    def run(self, port: int, msg: Any, cmd: Cmd) -> None:
        """Run ``cmd`` (from ``msg`` on ``port``), ack it, then send what it asked for."""
        v = self.v
        self.after_ack = []
        handler = self.handlers.get(cmd.command)
        result = M.MAV_RESULT_UNSUPPORTED if handler is None else handler(port, cmd)
        if result not in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS):
            v.stats["refused"] += 1
        v.links.ack(port, cmd.command, result, (msg.get_srcSystem(), msg.get_srcComponent()))
        pending, self.after_ack = self.after_ack, []
        for p, msgid in pending:
            v._send(p, msgid, v.now)

    def on_set_mode(self, port: int, msg: Any) -> None:
        """SET_MODE, acked as a command."""
        links = self.v.links
        if not links.for_me(msg, with_component=False):
            return
        result = self.set_mode_common(msg.base_mode, msg.custom_mode)
        # ArduPilot acks SET_MODE with a COMMAND_ACK whose command is the message id (11)
        links.ack(port, M.MAVLINK_MSG_ID_SET_MODE, result,
                  (msg.get_srcSystem(), msg.get_srcComponent()))

    def mode_result(self, mode: int) -> int:
        """Switch to ``mode``; the MAV_RESULT."""
        return M.MAV_RESULT_ACCEPTED if self.v._set_mode(mode) else M.MAV_RESULT_FAILED

    def set_mode_common(self, base_mode: int, custom_mode: int) -> int:
        """GCS_MAVLINK::_set_mode_common: only custom modes are understood."""
        if int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self.mode_result(int(custom_mode))
        return M.MAV_RESULT_DENIED

    def prearm_failure(self, force: bool) -> str | None:
        """Why arming would be refused now (None: it would not), as AP_Arming says it."""
        v = self.v
        t = v.now - v._t0
        w = v.config.warmup
        if v.mode in vp.NOT_ARMABLE_MODES:
            return "Arm: Mode not armable"
        checks = v._p("ARMING_CHECK") != 0 and not force
        if checks and t < w.ready:
            if t < w.gps:
                return "PreArm: GPS 1: was not found"
            if t < w.origin:
                return "PreArm: AHRS: waiting for home"
            return "PreArm: Need Position Estimate"
        if v.mode in vp.POSITION_MODES and t < w.ready:
            return "PreArm: Need Position Estimate"
        # the fence's checks are run at arming, so ArduCopter says "Arm:" (measured)
        fence = None if force else v.geofence.prearm_failure()
        return None if fence is None else f"Arm: {fence}"

    # ---- commands (each returns a MAV_RESULT)
    def arm_disarm(self, port: int, c: Cmd) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM (pre-arm checks unless forced; no disarm in flight)."""
        v = self.v
        if c.param1 == 1.0:
            if v.armed:
                return M.MAV_RESULT_ACCEPTED
            failure = self.prearm_failure(force=c.param2 == FORCE_ARM_MAGIC)
            if failure:
                v._text(M.MAV_SEVERITY_CRITICAL, failure)
                return M.MAV_RESULT_FAILED
            v._arm()
            return M.MAV_RESULT_ACCEPTED
        if c.param1 == 0.0:
            if not v.armed:
                return M.MAV_RESULT_ACCEPTED
            if not v._landed and c.param2 != FORCE_DISARM_MAGIC:
                return M.MAV_RESULT_FAILED  # no GCS disarm in flight unless forced
            v._disarm()
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def takeoff(self, port: int, c: Cmd) -> int:
        """MAV_CMD_NAV_TAKEOFF: a user takeoff to ``z`` above home."""
        v = self.v
        if c.frame != M.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            return M.MAV_RESULT_DENIED
        alt = c.z
        must_navigate = param_float(c.param3) == 0.0
        ok_mode = v.mode in vp.TAKEOFF_MODES or \
            (v.mode in vp.TAKEOFF_NO_NAV_MODES and not must_navigate)
        current = v._est()[2] - v._home_u
        if not (v.armed and v._landed and ok_mode and math.isfinite(alt)) or alt <= current:
            return M.MAV_RESULT_FAILED
        v._start_takeoff(alt)
        return M.MAV_RESULT_ACCEPTED

    def do_set_mode(self, port: int, c: Cmd) -> int:
        """MAV_CMD_DO_SET_MODE (param1 base mode, param2 custom mode)."""
        return self.set_mode_common(param_int(c.param1), param_int(c.param2))

    def request_message(self, port: int, c: Cmd) -> int:
        """MAV_CMD_REQUEST_MESSAGE: the message, after the ack."""
        msgid = param_int(c.param1)
        if msgid not in SUPPORTED_MESSAGES:
            return M.MAV_RESULT_FAILED
        self.after_ack.append((port, msgid))
        return M.MAV_RESULT_ACCEPTED

    def request_autopilot_capabilities(self, port: int, c: Cmd) -> int:
        """MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: AUTOPILOT_VERSION, after the ack."""
        if param_float(c.param1) != 1.0:
            return M.MAV_RESULT_FAILED
        self.after_ack.append((port, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        return M.MAV_RESULT_ACCEPTED

    def get_home_position(self, port: int, c: Cmd) -> int:
        """MAV_CMD_GET_HOME_POSITION: HOME_POSITION and GPS_GLOBAL_ORIGIN, after the ack."""
        if not self.v._home_set:
            return M.MAV_RESULT_FAILED
        self.after_ack.append((port, M.MAVLINK_MSG_ID_HOME_POSITION))
        self.after_ack.append((port, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
        return M.MAV_RESULT_ACCEPTED

    def do_set_home(self, port: int, c: Cmd) -> int:
        """MAV_CMD_DO_SET_HOME: here (param1 1) or at x, y, z; sent to every GCS."""
        v = self.v
        if param_float(c.param1) == 1.0:
            if not v._origin_set:
                return M.MAV_RESULT_FAILED
            n, e, u = v._est()
            v._home = ned_to_geodetic(v.origin, n, e, -u)
            v._home_u = u
        else:
            if c.x == 0 and c.y == 0:
                return M.MAV_RESULT_FAILED
            if not valid_lat_lon(c.x, c.y):
                return M.MAV_RESULT_FAILED
            up = v._alt_to_up(c.frame, c.z)
            if up is None or not math.isfinite(up):
                # a NaN home would reach every HOME_POSITION and relative altitude sent
                return M.MAV_RESULT_DENIED
            v._home = Geodetic(c.x * 1e-7, c.y * 1e-7, v.origin.alt + up)
            v._home_u = up
        v._home_set = True
        v._broadcast_home()
        v.geofence.changed()   # the circle and the altitudes are home's
        return M.MAV_RESULT_ACCEPTED

    def condition_yaw(self, port: int, c: Cmd) -> int:
        """MAV_CMD_CONDITION_YAW: an absolute or relative heading to turn to."""
        v = self.v
        angle, direction, relative = param_float(c.param1), param_float(c.param3), \
            param_float(c.param4)
        if not (0.0 <= angle <= 360.0 and relative in (0.0, 1.0)):
            return M.MAV_RESULT_FAILED
        if relative:
            sign = -1.0 if direction < 0 else 1.0
            v._yaw_target = wrap_pi(v._yaw + sign * math.radians(angle))
        else:
            v._yaw_target = wrap_pi(math.radians(angle))
        v._settled = False
        return M.MAV_RESULT_ACCEPTED
