"""GUIDED mode of the simulated vehicle: setpoints, the velocity submode, speed changes.

As ArduCopter's ``mode_guided``: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT are obeyed only
in GUIDED while flying, and never acked; position, velocity and position+velocity (tracked as
position) type masks; frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED,
GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT), GLOBAL_TERRAIN_ALT(_INT) (flat terrain).  Invalid
input makes GUIDED hold where it can stop (``mode_guided.init(true)``).  Velocity commands
time out after GUID_TIMEOUT.  MAV_CMD_DO_CHANGE_SPEED and MAV_CMD_DO_REPOSITION are GUIDED's.
Acceleration-only targets are not simulated (held as a stop).  With the fence enabled
(``sitl.vehicle_fence``) a position target outside it is ignored (no ack, no text, no move;
DO_REPOSITION: FAILED) and velocity control is slowed near it (``AVOID_ENABLE``).

:class:`Guided` reads and drives the owning ``sitl.vehicle.SimVehicle``'s flight state (its
underscored members are shared with its parts).
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl import vehicle_params as vp
from sitl.vehicle_commands import Cmd, param_float, param_int, valid_lat_lon
from sitl.vehicle_geo import geodetic_to_ned
from sitl.vehicle_physics import wrap_pi

M = mavlink2

Vec3 = tuple[float, float, float]


class Guided:
    """GUIDED's state in vehicle ``v`` (a ``SimVehicle``) and its setpoint handlers."""

    def __init__(self, v: Any) -> None:
        self.v = v
        self.submode = "pos"   # "pos" | "vel"
        self.vel_target: Vec3 = (0.0, 0.0, 0.0)
        self.vel_time = 0.0
        #: DO_CHANGE_SPEED's overrides ("xy", "up", "dn" -> m/s), until the next arming
        self.speeds: dict[str, float] = {}

    def command(self, t: float) -> dict[str, Any]:
        """What GUIDED asks of the position controller at ``t``."""
        if self.submode == "vel":
            if t - self.vel_time > self.v._p("GUID_TIMEOUT"):
                self.vel_target = (0.0, 0.0, 0.0)
            vn, ve, vu = self.vel_target
            vn, ve = self.v.geofence.limit_velocity(vn, ve)
            return {"vel_xy": (vn, ve), "vel_z": vu}
        tgt = self.v._target
        return {"pos_xy": tgt[:2], "pos_z": tgt[2]}

    def _accepts(self) -> bool:
        v = self.v
        if v.mode != vp.GUIDED or not v.armed or v._landed:
            v.stats["ignored"] += 1
            return False
        return True

    def on_set_position_target_local(self, port: int, msg: Any) -> None:
        """SET_POSITION_TARGET_LOCAL_NED."""
        v = self.v
        if not v.links.for_me(msg) or not self._accepts():
            return
        frame = msg.coordinate_frame
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED):
            self.hold()
            return
        body = frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame != M.MAV_FRAME_LOCAL_NED
        c, s = math.cos(v._yaw), math.sin(v._yaw)
        pos = None
        if not msg.type_mask & 0x7:
            x, y, up = msg.x, msg.y, -msg.z
            if body:
                x, y = c * x - s * y, s * x + c * y
            if offset:
                n, e, u = v._est()
                x, y, up = x + n, y + e, up + u
            pos = (x, y, up)
        vel = None
        if not msg.type_mask & 0x38:
            vx, vy, vu = msg.vx, msg.vy, -msg.vz
            if body:
                vx, vy = c * vx - s * vy, s * vx + c * vy
            vel = (vx, vy, vu)
        yaw = None
        if not msg.type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            yaw = msg.yaw + (v._yaw if body else 0.0)
        self.set_target(msg.type_mask, pos, vel, yaw)

    def on_set_position_target_global(self, port: int, msg: Any) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT (the altitude converted by the personality)."""
        v = self.v
        if not v.links.for_me(msg) or not self._accepts():
            return
        pos = None
        if not msg.type_mask & 0x7:
            up = v._setpoint_alt_to_up(msg.coordinate_frame, msg.alt)
            if not valid_lat_lon(msg.lat_int, msg.lon_int) or up is None:
                v.stats["invalid"] += 1
                self.hold()
                return
            n, e, _ = geodetic_to_ned(v.origin, msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
            pos = (n, e, up)
        vel = None
        if not msg.type_mask & 0x38:
            vel = (msg.vx, msg.vy, -msg.vz)
        yaw = None
        if not msg.type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            yaw = msg.yaw
        self.set_target(msg.type_mask, pos, vel, yaw)

    def hold(self) -> None:
        """ModeGuided::init(true): stop where the vehicle can."""
        self.v._takeoff_active = False
        self.v._hold_here()

    def set_target(self, mask: int, pos: Vec3 | None, vel: Vec3 | None,
                   yaw: float | None) -> bool:
        """Fly to ``pos`` (north, east, up of the origin), else at ``vel``; face ``yaw``.
        False: a position outside the enabled fence, ignored (``set_destination`` refuses it)."""
        v = self.v
        acc_ignore = bool(mask & 0x1C0)
        force = bool(mask & M.POSITION_TARGET_TYPEMASK_FORCE_SET)
        if force and not acc_ignore:
            self.hold()
            return True
        bad_vel = vel is not None and not all(math.isfinite(x) and abs(x) <= 1000 for x in vel)
        if bad_vel or (pos is not None and not all(math.isfinite(x) for x in pos)):
            v.stats["invalid"] += 1
            self.hold()
            return True
        if pos is not None and not v.geofence.destination_ok(pos[0], pos[1], max(pos[2], 0.0)):
            return False
        v._takeoff_active = False
        v._settled = False
        if yaw is not None and math.isfinite(yaw):
            v._yaw_target = wrap_pi(yaw)
        if pos is not None:
            # position (+ velocity, flown as a position target)
            v._target = (pos[0], pos[1], max(pos[2], 0.0))
            self.submode = "pos"
        elif vel is not None:
            self.vel_target = vel
            self.vel_time = v.now
            self.submode = "vel"
        else:
            # acceleration-only targets are not simulated: hold
            v._hold_here()
        return True

    # ---- commands (each returns a MAV_RESULT)
    def cmd_change_speed(self, port: int, c: Cmd) -> int:
        """MAV_CMD_DO_CHANGE_SPEED: GUIDED's horizontal, climb or descent speed."""
        speed = param_float(c.param2)
        if speed <= 0.0:
            return M.MAV_RESULT_DENIED
        kind = {0: "xy", 1: "xy", 2: "up", 3: "dn"}.get(param_int(c.param1))
        if kind is None:
            return M.MAV_RESULT_DENIED
        if self.v.mode != vp.GUIDED:
            return M.MAV_RESULT_FAILED  # only GUIDED accepts speed changes outside missions
        self.speeds[kind] = speed
        return M.MAV_RESULT_ACCEPTED

    def cmd_reposition(self, port: int, c: Cmd) -> int:
        """MAV_CMD_DO_REPOSITION: fly to x, y, z in GUIDED (entered if the flags ask)."""
        v = self.v
        change_mode = param_int(c.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if v.mode != vp.GUIDED and not change_mode:
            return M.MAV_RESULT_DENIED
        if not valid_lat_lon(c.x, c.y) or (c.x == 0 and c.y == 0):
            return M.MAV_RESULT_DENIED
        up = v._alt_to_up(c.frame, c.z)
        if up is None or not math.isfinite(up):
            return M.MAV_RESULT_DENIED
        if not v.armed or v._landed:
            return M.MAV_RESULT_FAILED
        if v.mode != vp.GUIDED and not v._set_mode(vp.GUIDED):
            return M.MAV_RESULT_FAILED
        n, e, _ = geodetic_to_ned(v.origin, c.x * 1e-7, c.y * 1e-7, 0.0)
        if not self.set_target(0, (n, e, up), None, None):
            return M.MAV_RESULT_FAILED
        return M.MAV_RESULT_ACCEPTED
