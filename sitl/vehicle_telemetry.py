"""Telemetry of the simulated ArduCopter: how each outgoing MAVLink message is filled in.

A mixin of ``sitl.vehicle.SimVehicle`` (it reads the vehicle's state); kept apart so that the
vehicle module holds behaviour and this one holds ArduPilot's message contents
(``GCS_MAVLINK::send_*`` in ``libraries/GCS_MAVLink/GCS_Common.cpp`` and
``ArduCopter/GCS_MAVLink_Copter.cpp``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl import vehicle_params as vp
from sitl.vehicle_geo import ned_to_geodetic
from sitl.vehicle_physics import attitude_for

M = mavlink2

_HOVER_THROTTLE = 35  # VFR_HUD throttle in hover, percent

_FIRMWARE_VERSION = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0, FIRMWARE_VERSION_TYPE_DEV

_CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                 | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                 | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                 | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)

# SYS_STATUS sensor bits, as ArduCopter SITL reports them.
_SENSORS_PRESENT = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
                    | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY
                    | M.MAV_SYS_STATUS_LOGGING | M.MAV_SYS_STATUS_PREARM_CHECK)


class Telemetry:
    """Message builders; each returns a pymavlink message, or None when it cannot be sent."""

    def build(self, mav: Any, msgid: int, t: float) -> Any:
        """The message ``msgid`` as it stands at time ``t``, encoded with ``mav`` (or None)."""
        fn = _BUILDERS.get(msgid)
        # (by name, so that a personality's override of a builder is the one called)
        return None if fn is None else getattr(self, fn.__name__)(mav, t)

    def _b_heartbeat(self, mav: Any, t: float) -> Any:
        base = M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | \
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode in vp.GUIDED_FLAG_MODES:
            base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_STANDBY if self._landed else M.MAV_STATE_ACTIVE
        return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                    self.mode, status)

    def _b_sys_status(self, mav: Any, t: float) -> Any:
        present = _SENSORS_PRESENT
        enabled = present
        if not self.armed:
            enabled &= ~M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        health = present & ~(M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
                             | M.MAV_SYS_STATUS_PREARM_CHECK)
        if self._gps_ok():
            health |= M.MAV_SYS_STATUS_SENSOR_GPS
        if self._origin_set:
            health |= M.MAV_SYS_STATUS_AHRS
        if self.armed or self.commands.prearm_failure(force=False) is None:
            health |= M.MAV_SYS_STATUS_PREARM_CHECK
        current = 1500 if self.armed and not self._landed else (200 if self.armed else 0)
        return mav.sys_status_encode(present, enabled, health, 200, 12600, current, 100,
                                     0, 0, 0, 0, 0, 0)

    def _b_system_time(self, mav: Any, t: float) -> Any:
        unix = self.config.epoch_unix + t * (1.0 + 1e-6 * self.config.clock_drift_ppm)
        unix_us = round(unix * 1e6) if self._gps_ok() else 0
        return mav.system_time_encode(unix_us, self._boot_ms(t))

    def _b_gps_raw_int(self, mav: Any, t: float) -> Any:
        if not self._gps_ok():
            return mav.gps_raw_int_encode(int((t - self._t0) * 1e6), M.GPS_FIX_TYPE_NO_GPS,
                                          0, 0, 0, 65535, 65535, 0, 65535, 0)
        n, e, u = self._est()
        g = ned_to_geodetic(self.origin, n, e, -u)
        b = self.body
        vel = math.hypot(b.vn, b.ve)
        cog = round(math.degrees(math.atan2(b.ve, b.vn)) % 360.0 * 100) % 36000 if vel > 0.2 \
            else 0
        return mav.gps_raw_int_encode(int((t - self._t0) * 1e6), M.GPS_FIX_TYPE_3D_FIX,
                                      round(g.lat * 1e7), round(g.lon * 1e7),
                                      round(g.alt * 1000), 121, 200, round(vel * 100), cog, 10,
                                      round(g.alt * 1000), 300, 500, 100, 0, 0)

    def _b_global_position_int(self, mav: Any, t: float) -> Any:
        if not self._origin_set:
            return mav.global_position_int_encode(self._boot_ms(t), 0, 0, 0, 0, 0, 0, 0,
                                                  65535)
        n, e, u = self._est()
        g = ned_to_geodetic(self.origin, n, e, -u)
        b = self.body
        hdg = round(math.degrees(self._yaw) % 360.0 * 100) % 36000
        return mav.global_position_int_encode(
            self._boot_ms(t), round(g.lat * 1e7), round(g.lon * 1e7), round(g.alt * 1000),
            round((u - self._home_u) * 1000), round(b.vn * 100), round(b.ve * 100),
            round(-b.vu * 100), hdg)

    def _b_local_position_ned(self, mav: Any, t: float) -> Any:
        if not self._origin_set:
            return None
        n, e, u = self._est()
        b = self.body
        return mav.local_position_ned_encode(self._boot_ms(t), n, e, -u, b.vn, b.ve, -b.vu)

    def _b_attitude(self, mav: Any, t: float) -> Any:
        b = self.body
        flying = self.armed and not self._landed
        wind = (0.0, 0.0)
        if flying:
            # lean into the wind: drag ~ 0.02 (m/s^2)/(m/s)^2 of relative air speed
            wn, we = self._wind[0] - b.vn, self._wind[1] - b.ve
            w = math.hypot(wn, we)
            wind = (-0.02 * w * wn, -0.02 * w * we)
        an, ae = (b.an, b.ae) if flying else (0.0, 0.0)
        roll, pitch = attitude_for(an, ae, self._yaw, wind)
        return mav.attitude_encode(self._boot_ms(t), roll, pitch, self._yaw, 0.0, 0.0, 0.0)

    def _b_vfr_hud(self, mav: Any, t: float) -> Any:
        b = self.body
        ground = math.hypot(b.vn, b.ve)
        air = math.hypot(b.vn - self._wind[0], b.ve - self._wind[1]) \
            if not self._landed else ground
        throttle = _HOVER_THROTTLE if self.armed and not self._landed else 0
        u = self._est()[2]
        alt = self.origin.alt + u if self._origin_set else 0.0
        return mav.vfr_hud_encode(air, ground, round(math.degrees(self._yaw)) % 360, throttle,
                                  alt, b.vu)

    def _b_extended_sys_state(self, mav: Any, t: float) -> Any:
        if self._landed:
            state = M.MAV_LANDED_STATE_ON_GROUND
        elif self._takeoff_active:
            state = M.MAV_LANDED_STATE_TAKEOFF
        elif self.mode == vp.LAND or (self.mode == vp.RTL and self._rtl_stage == "land"):
            state = M.MAV_LANDED_STATE_LANDING
        else:
            state = M.MAV_LANDED_STATE_IN_AIR
        return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, state)

    def _b_home_position(self, mav: Any, t: float) -> Any:
        if not self._home_set:
            return None
        h = self._home
        return mav.home_position_encode(round(h.lat * 1e7), round(h.lon * 1e7),
                                        round(h.alt * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                        0.0, 0.0, 0.0, int((t - self._t0) * 1e6))

    def _b_gps_global_origin(self, mav: Any, t: float) -> Any:
        if not self._origin_set:
            return None
        o = self.origin
        return mav.gps_global_origin_encode(round(o.lat * 1e7), round(o.lon * 1e7),
                                            round(o.alt * 1000), int((t - self._t0) * 1e6))

    def _b_fence_status(self, mav: Any, t: float) -> Any:
        return self.geofence.status_message(mav, t)   # (none while the fence is disabled)

    def _b_autopilot_version(self, mav: Any, t: float) -> Any:
        return mav.autopilot_version_encode(_CAPABILITIES, _FIRMWARE_VERSION, 0, 0, 0,
                                            [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                            0x5349_4D00 + self.sysid)


_BUILDERS: dict[int, Callable[[Telemetry, Any, float], Any]] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: Telemetry._b_heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: Telemetry._b_sys_status,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: Telemetry._b_system_time,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: Telemetry._b_gps_raw_int,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: Telemetry._b_global_position_int,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: Telemetry._b_local_position_ned,
    M.MAVLINK_MSG_ID_ATTITUDE: Telemetry._b_attitude,
    M.MAVLINK_MSG_ID_VFR_HUD: Telemetry._b_vfr_hud,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: Telemetry._b_extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: Telemetry._b_home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: Telemetry._b_gps_global_origin,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: Telemetry._b_autopilot_version,
    M.MAVLINK_MSG_ID_FENCE_STATUS: Telemetry._b_fence_status,
}

#: Messages the vehicle can send (by interval, by request, or in a stream group).
SUPPORTED_MESSAGES = frozenset(_BUILDERS)
