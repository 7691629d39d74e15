"""Simulated ArduCopter vehicle: a sans-IO MAVLink core driven by bytes and time.

``SimVehicle`` imitates the MAVLink surface of one ArduCopter 4.x SITL instance closely enough
that a client (pymavlink, MAVSDK, the onboard agent) cannot tell it from the real one in the
ways docs/design.md lists ("Real ArduCopter SITL, as measured").  Like h11 for HTTP it owns
no socket and reads no clock: the caller hands it the bytes that arrived on one of its serial
ports with the current time, and asks it for the bytes due out of each port up to a time.

Driving it::

    v = SimVehicle(VehicleConfig(sysid=1, home=Geodetic(-35.36, 149.16, 584.0)))
    v.receive_bytes(0, data, now)       # bytes from a client on SERIAL0
    out = v.poll(now)                   # {port: MAVLink 2 frames due, in order}
    t_next = v.next_deadline()          # when it next has something to do

Time is in seconds on the caller's clock; the vehicle boots at ``config.boot_time``.

This module is the vehicle itself: the tick scheduler, warm-up, arming, modes and flight
logic.  Its parts, one concern each: ``sitl.vehicle_link`` (the serial ports, as ArduPilot's
``GCS_MAVLINK``: dispatch, replies, streams, the parameter protocol, signing through
``sitl.vehicle_signing``), ``sitl.vehicle_params`` (the parameters), ``sitl.vehicle_commands``
(the command table), ``sitl.vehicle_guided`` (GUIDED), ``sitl.vehicle_fence`` (the fence: its
upload and ArduCopter's enforcement), ``sitl.vehicle_failsafe`` (the GCS failsafe),
``sitl.vehicle_telemetry`` (what each message sent says), ``sitl.vehicle_physics`` (point mass
and position controller), ``sitl.vehicle_config`` (``VehicleConfig``).

* Warm-up: GPS found, EKF origin (and home) set, EKF ready, at ``Warmup`` times after boot; arming
  before ready is refused with ``MAV_RESULT_FAILED`` and a "PreArm: ..." STATUSTEXT.
  ``REALISTIC_WARMUP`` reproduces real SITL's timeline (2 s, 11 s, 21 s, 43 s); the default is
  short so tests stay fast.
* LAND descends at LAND_SPEED below LAND_ALT_LOW (WPNAV_SPEED_DN or LAND_SPEED_HIGH above) and
  disarms one second (the land detector) after touchdown; RTL climbs to RTL_ALT (cone-limited),
  flies home, loiters RTL_LOIT_TIME and lands; landed and armed without a takeoff, the vehicle
  disarms after DISARM_DELAY.  STABILIZE and ALT_HOLD without RC input descend, as SITL does
  with its throttle stick low.
* The physics only runs while something moves: a vehicle at rest (on the ground, or hovering
  exactly at its target without noise or gusts) costs nothing between its telemetry messages.
  Everything happens on the physics tick grid (``physics_hz``), streams included (a message
  due between ticks goes out at the next one).
* Frames: each vehicle has its own EKF origin (its configured home), so ``LOCAL_POSITION_NED``
  of two vehicles is not comparable; the geodetic conversion is ``sitl.vehicle_geo``'s flat earth.
* Optional GPS noise (Gauss-Markov; the controller flies its estimate, so the true position
  wanders by the estimate's error) and wind (mean, for airspeed and attitude; gusts as an
  uncompensated Gauss-Markov velocity).  All randomness comes from ``random.Random(seed)``: the
  same configuration, seed and inputs produce identical bytes.

* The fence (``FENCE_*``, uploaded with the mission protocol) and the GCS failsafe
  (``FS_GCS_*``, ``MAV_GCS_SYSID``) as ArduCopter 4.7 enforces them (their modules' docstrings);
  both are off by default and then change nothing.

Not simulated: missions (AUTO cannot be entered armed), RC input, batteries draining, the
other failsafes (radio, battery, EKF), acceleration-only GUIDED targets (held as a stop),
modes other than ``SIMULATED_MODES`` (refused with MAV_RESULT_FAILED).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import BAD_LOG_INTERVAL_S
from sitl import vehicle_params as vp
from sitl.vehicle_commands import Commands
from sitl.vehicle_config import DEFAULT_HOME, REALISTIC_WARMUP, VehicleConfig, Warmup
from sitl.vehicle_failsafe import GCS_MESSAGES, GcsFailsafe
from sitl.vehicle_fence import CopterFence
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from sitl.vehicle_guided import Guided
from sitl.vehicle_link import Links
from sitl.vehicle_physics import (
    GaussMarkov,
    Limits,
    PointMass,
    airframe_speed,
    copter_limits,
    wrap_pi,
)
from sitl.vehicle_signing import StoredKey
from sitl.vehicle_telemetry import Telemetry

M = mavlink2
log = logging.getLogger(__name__)

# (the configuration is importable from here, where it always was)
__all__ = ["DEFAULT_HOME", "REALISTIC_WARMUP", "SimVehicle", "VehicleConfig", "Warmup"]

_LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC
_YAW_RATE = math.radians(60.0)  # ATC_SLEW_YAW default, 6000 cdeg/s


class SimVehicle(Telemetry):
    """One simulated ArduCopter: feed it bytes and time, collect MAVLink 2 frames per port."""

    def __init__(self, config: VehicleConfig | None = None, **overrides: Any) -> None:
        cfg = config or VehicleConfig()
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        if cfg.stream_param_style not in ("MAV", "SR"):
            raise ValueError(f"stream_param_style must be 'MAV' or 'SR', not "
                             f"{cfg.stream_param_style!r}")
        if cfg.ports < 1:
            raise ValueError("a vehicle needs at least one port")
        self.config = cfg
        self._dt = 1.0 / cfg.physics_hz
        self._t0 = cfg.boot_time
        self._tick = -1
        self._now = cfg.boot_time
        self._rng = random.Random(cfg.seed)
        # invalid: setpoints and parameter values refused (NaN, out of range); refused:
        # commands answered with anything but ACCEPTED / IN_PROGRESS, SETUP_SIGNING while armed.
        # The signing counters (signed_ok, unsigned_ok, unsigned_refused, bad_signature) are
        # added by VehicleSigning; per port in self.signing.counters.
        self.stats: dict[str, int] = {"frames": 0, "bad_data": 0, "ignored": 0,
                                      "not_for_us": 0, "before_boot": 0, "invalid": 0,
                                      "refused": 0}
        self._bad_logged, self._bad_log_t = 0, -math.inf

        self._params = vp.copter_params(cfg.sysid, cfg.ports, cfg.stream_param_style,
                                        cfg.params)
        stored = None if cfg.signing_key is None else \
            StoredKey(bytes(cfg.signing_key), cfg.signing_timestamp)
        #: the serial ports: framing, dispatch, replies, streams, the parameter protocol
        self.links = Links(cfg.ports, self._params, cfg.stream_param_style, stored,
                           self._first_due, self.stats)
        self.signing = self.links.signing
        self.links.schedule_boot(self._t0 + cfg.warmup.boot)

        # geography: the EKF origin is the configured home, as SITL's --home sets both
        self.origin = cfg.home
        self._home = cfg.home
        self._home_u = 0.0
        self._origin_set = False
        self._home_set = False

        # state
        self.body = PointMass()
        self._yaw = wrap_pi(math.radians(cfg.heading_deg))
        self._yaw_target: float | None = None
        self.armed = False
        self.mode = vp.STABILIZE
        self._landed = True
        self._landed_since = cfg.boot_time
        self._land_maybe_since: float | None = None
        self._settled = True
        self._spool_until: float | None = None
        self._takeoff_alt = 0.0
        self._takeoff_active = False
        self._disarm_pending = False
        self._target = (0.0, 0.0, 0.0)  # hold/position target (north, east, up), estimate frame
        self.guided = Guided(self)
        self._rtl_stage = ""
        self._rtl_alt = 0.0
        self._rtl_until = 0.0

        self._noise = cfg.gps_noise_m > 0.0 or cfg.baro_noise_m > 0.0 or cfg.wind_gust > 0.0
        self._gps = GaussMarkov(cfg.gps_noise_m, cfg.gps_noise_tau_s, self._rng, dims=2)
        self._baro = GaussMarkov(cfg.baro_noise_m, cfg.baro_noise_tau_s, self._rng, dims=1)
        self._err = (0.0, 0.0, 0.0)
        self._gust = GaussMarkov(cfg.wind_gust, cfg.wind_gust_tau_s, self._rng, dims=2)
        wfrom = math.radians(cfg.wind_from_deg)
        self._wind = (-cfg.wind_speed * math.cos(wfrom), -cfg.wind_speed * math.sin(wfrom))

        w = cfg.warmup
        self._events: list[tuple[float, Callable[[float], None]]] = sorted(
            [(self._t0 + w.boot, self._ev_boot), (self._t0 + w.gps, self._ev_gps),
             (self._t0 + w.origin, self._ev_origin), (self._t0 + w.ready, self._ev_ready)],
            key=lambda e: e[0])
        self.commands = Commands(self)
        #: ArduCopter's fence (the uploaded fence in ``geofence.store``) and GCS failsafe
        self.geofence = CopterFence(self)
        self.gcs_failsafe = GcsFailsafe(self)
        links, g = self.links, self.guided
        links.param_changed = self._param_changed
        links.handlers.update({
            M.MAVLINK_MSG_ID_HEARTBEAT: self.gcs_failsafe.on_message,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self.commands.on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self.commands.on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self.commands.on_set_mode,
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: links.on_request_data_stream,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: links.on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: links.on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: links.on_param_set,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: g.on_set_position_target_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: g.on_set_position_target_global,
            M.MAVLINK_MSG_ID_SETUP_SIGNING: lambda port, msg: links.on_setup_signing(port, msg,
                                                                                 self.armed),
        })
        for mid in GCS_MESSAGES[1:]:
            links.handlers[mid] = self.gcs_failsafe.on_message   # (RC input is not simulated)
        for mid in (M.MAVLINK_MSG_ID_MISSION_COUNT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT,
                    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
                    M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_ACK,
                    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL):
            links.handlers[mid] = self._on_fence_mission

    # =========================================================================================
    # Driving interface
    def receive_bytes(self, port: int, data: bytes, now: float) -> None:
        """Bytes that arrived on serial ``port`` at time ``now``; replies are queued on it."""
        self.advance(now)
        if now < self._t0 + self.config.warmup.boot:
            self.stats["before_boot"] += len(data)
            return
        if self.signing.enabled:
            self._signing_clock()
        self.links.receive(port, data, now)
        bad = self.stats["bad_data"]
        if bad > self._bad_logged and now - self._bad_log_t >= BAD_LOG_INTERVAL_S:
            log.warning("vehicle %d: %d bad MAVLink chunks since the last report (%d in all)",
                        self.sysid, bad - self._bad_logged, bad)
            self._bad_logged, self._bad_log_t = bad, now

    def advance(self, now: float) -> None:
        """Run physics, timers and stream schedulers up to ``now`` (time never runs back)."""
        while True:
            k = self._next_tick()
            if k is None or self._tick_time(k) > now + 1e-9:
                break
            self._run_tick(k)
        if now > self._now:
            self._now = now
            kf = math.floor((now - self._t0) / self._dt + 1e-9)
            if kf > self._tick:
                self._tick = kf

    def outgoing(self, port: int) -> bytes:
        """The bytes queued on ``port`` (MAVLink 2 frames, in order); the queue is emptied."""
        return self.links.outgoing(port)

    def poll(self, now: float) -> dict[int, bytes]:
        """Advance to ``now`` and return the frames due per port (ports with none are left out)."""
        self.advance(now)
        if self.signing.enabled:
            self._signing_clock()
        return {i: self.outgoing(i) for i, p in enumerate(self.links.ports) if p.out}

    def next_deadline(self) -> float:
        """Earliest time at which the vehicle has something to do or to send (inf: nothing)."""
        if self.links.pending():
            return self._now
        batch = self.config.batch_s
        if batch > 0.0 and self._physics_running():
            t = min(self._next_due(), self._now + batch)
            return self._tick_time(max(self._ceil_tick(t), self._tick + 1))
        k = self._next_tick()
        return math.inf if k is None else self._tick_time(k)

    # =========================================================================================
    # Properties for the harness
    @property
    def sysid(self) -> int:
        """MAVLink system id (SYSID_THISMAV)."""
        return int(self._params["SYSID_THISMAV"])

    @property
    def now(self) -> float:
        """Time the vehicle has been advanced to."""
        return self._now

    @property
    def ports(self) -> int:
        """Number of serial ports."""
        return len(self.links.ports)

    @property
    def mode_name(self) -> str:
        """Name of the current flight mode."""
        return vp.MODE_NAMES.get(self.mode, str(self.mode))

    @property
    def landed(self) -> bool:
        """ArduCopter's land_complete: on the ground."""
        return self._landed

    @property
    def ekf_ready(self) -> bool:
        """True once the EKF uses GPS and pre-arm checks can pass."""
        return self._now >= self._t0 + self.config.warmup.ready

    @property
    def home(self) -> Geodetic:
        """Home location (where RTL returns and relative altitudes refer to)."""
        return self._home

    @property
    def position_ned(self) -> tuple[float, float, float]:
        """True position, metres north/east/down of this vehicle's EKF origin (initial home)."""
        b = self.body
        return b.n, b.e, -b.u

    @property
    def position(self) -> Geodetic:
        """True geodetic position."""
        b = self.body
        return ned_to_geodetic(self.origin, b.n, b.e, -b.u)

    @property
    def velocity_ned(self) -> tuple[float, float, float]:
        """True velocity, m/s north/east/down."""
        b = self.body
        return b.vn, b.ve, -b.vu

    @property
    def estimated_position_ned(self) -> tuple[float, float, float]:
        """What the EKF believes (true position + GPS error), north/east/down of the origin."""
        n, e, u = self._est()
        return n, e, -u

    @property
    def yaw_deg(self) -> float:
        """Heading in degrees, 0..360."""
        return math.degrees(self._yaw) % 360.0

    def get_param(self, name: str) -> float:
        """Current value of a parameter (KeyError if the vehicle has none of that name)."""
        return self._params[name]

    def param_names(self) -> list[str]:
        """All parameter names, in PARAM_VALUE index order."""
        return list(self._params.order)

    # ---- views for test rigs
    def message_ids(self) -> list[int]:
        """The MAVLink message ids the vehicle handles (the others are ignored), in table
        order."""
        return list(self.links.handlers)

    def command_ids(self) -> list[int]:
        """The MAV_CMD ids in its command table (the others are UNSUPPORTED), in table order."""
        return list(self.commands.handlers)

    def sizes(self) -> dict[str, int]:
        """How much each buffer, queue, schedule and table that input could grow holds:
        per port ``parser_buf.i`` (bytes), ``out_queue.i`` (bytes), ``intervals.i`` (entries);
        ``params``, ``timers`` (events and messages due after an ack), ``guided_speeds``,
        ``signing_streams``."""
        out: dict[str, int] = {}
        for i, p in enumerate(self.links.ports):
            out[f"parser_buf.{i}"] = int(p.framer.pending)
            out[f"out_queue.{i}"] = len(p.out)
            out[f"intervals.{i}"] = len(p.intervals) + len(p.due)
        out["params"] = len(self._params)
        out["timers"] = len(self._events) + len(self.commands.after_ack)
        out["guided_speeds"] = len(self.guided.speeds)
        out["signing_streams"] = len(self.signing.streams)
        out.update(self.geofence.store.sizes())
        return out

    def _p(self, name: str) -> float:
        return self._params[name]

    # =========================================================================================
    # Scheduler
    def _tick_time(self, k: int) -> float:
        return self._t0 + k * self._dt

    def _first_due(self) -> float:
        # a newly scheduled message: at the next tick, not before boot
        return max(self._tick_time(self._tick + 1), self._t0 + self.config.warmup.boot)

    def _ceil_tick(self, t: float) -> int:
        return math.ceil((t - self._t0) / self._dt - 1e-9)

    def _physics_running(self) -> bool:
        if self._noise:
            return True
        if not self.armed:
            b = self.body
            return not self._landed or b.u > 0.0 or b.vn != 0.0 or b.ve != 0.0
        if self._landed:
            return False
        return not self._settled

    def _timer(self) -> float:
        t = math.inf
        if self._disarm_pending:
            return self._now
        if self.armed and self._landed:
            if self._spool_until is not None:
                t = self._spool_until
            elif self._p("DISARM_DELAY") > 0:
                t = self._landed_since + self._p("DISARM_DELAY")
        if self.armed and not self._landed and self.mode == vp.RTL and self._rtl_stage == "loiter":
            t = min(t, self._rtl_until)
        return min(t, self.geofence.next_time(), self.gcs_failsafe.next_time())

    def _next_due(self) -> float:
        """The earliest timer, scheduled event or stream message (inf: none)."""
        t = self._timer()
        if self._events:
            t = min(t, self._events[0][0])
        return min(t, self.links.next_due())

    def _next_tick(self) -> int | None:
        if self._physics_running():
            return self._tick + 1
        t = self._next_due()
        if t == math.inf:
            return None
        return max(self._ceil_tick(t), self._tick + 1)

    def _run_tick(self, k: int) -> None:
        t = self._tick_time(k)
        running = self._physics_running()
        self._tick = k
        self._now = max(self._now, t)
        while self._events and self._events[0][0] <= t + 1e-9:
            _, fn = self._events.pop(0)
            fn(t)
        self._flight_logic(t)
        if running:
            self._physics(t, self._dt)
        self.geofence.tick(t)
        self.gcs_failsafe.tick(t)
        self._emit_streams(t)

    def _emit_streams(self, t: float) -> None:
        for port, msgid in self.links.due_streams(t):
            self._send(port, msgid, t)

    # =========================================================================================
    # Warm-up milestones
    def _ev_boot(self, t: float) -> None:
        self._text(M.MAV_SEVERITY_INFO, "ArduCopter V4.7.0-dev (simulated)")
        self._text(M.MAV_SEVERITY_INFO, "Frame: QUAD/PLUS")

    def _ev_gps(self, t: float) -> None:
        self._text(M.MAV_SEVERITY_INFO, "GPS 1: detected u-blox")
        self._signing_clock()

    def _ev_origin(self, t: float) -> None:
        self._origin_set = True
        self._home_set = True
        self._text(M.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        self._text(M.MAV_SEVERITY_INFO, "EKF3 IMU1 origin set")
        self._broadcast_home()

    def _ev_ready(self, t: float) -> None:
        self._text(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS")
        self._text(M.MAV_SEVERITY_INFO, "EKF3 IMU1 is using GPS")

    def _gps_ok(self) -> bool:
        return self._now >= self._t0 + self.config.warmup.gps

    def _signing_clock(self) -> None:
        # AP_RTC takes GPS time while disarmed (once armed, none from the same source), and
        # each time raises the signing timestamps
        if self._gps_ok() and not self.armed:
            self.signing.clock_set(self.config.epoch_unix + self._now, self._now - self._t0)

    def _broadcast_home(self) -> None:
        # Copter::set_home sends HOME_POSITION and GPS_GLOBAL_ORIGIN to every GCS
        for i in range(len(self.links.ports)):
            self._send(i, M.MAVLINK_MSG_ID_HOME_POSITION, self._now)
            self._send(i, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, self._now)

    # =========================================================================================
    # Flight
    def _est(self) -> tuple[float, float, float]:
        b, g = self.body, self._err
        return b.n + g[0], b.e + g[1], b.u + g[2]

    def _limits(self) -> Limits:
        p = self._params
        speed_xy = p["WPNAV_SPEED"] / 100.0
        speed_up = p["WPNAV_SPEED_UP"] / 100.0
        speed_dn = p["WPNAV_SPEED_DN"] / 100.0
        if self.mode == vp.GUIDED:
            gs = self.guided.speeds
            speed_xy = gs.get("xy", speed_xy)
            speed_up = gs.get("up", speed_up)
            speed_dn = gs.get("dn", speed_dn)
        elif self.mode == vp.RTL and p["RTL_SPEED"] > 0:
            speed_xy = p["RTL_SPEED"] / 100.0
        return copter_limits(p.values, speed_xy, speed_up, speed_dn)

    def _land_speed(self, alt: float) -> float:
        p = self._params
        if alt * 100.0 > p["LAND_ALT_LOW"]:
            high = p["LAND_SPEED_HIGH"] if p["LAND_SPEED_HIGH"] > 0 else p["WPNAV_SPEED_DN"]
            return airframe_speed(high / 100.0, 0.3)
        return airframe_speed(p["LAND_SPEED"] / 100.0, 0.3)

    def _stopping_point(self) -> tuple[float, float, float]:
        lim = self._limits()
        n, e, u = self.body.stopping_point(lim.accel_xy, lim.accel_z)
        g = self._err
        return n + g[0], e + g[1], u + g[2]

    def _hold_here(self) -> None:
        self._target = self._stopping_point() if not self._landed else self._est()
        self.body.reset_xy()   # a mode's init starts the position controller afresh
        self.guided.submode = "pos"
        self._settled = False

    def _flight_logic(self, t: float) -> None:
        """Timers and transitions that do not need the physics step."""
        if self._disarm_pending:
            self._disarm_pending = False
            if self.armed:
                self._disarm()
        if not self.armed:
            return
        if self._landed:
            if self._spool_until is not None:
                if t + 1e-9 >= self._spool_until:
                    self._lift_off()
            elif self._p("DISARM_DELAY") > 0 and \
                    t + 1e-9 >= self._landed_since + self._p("DISARM_DELAY"):
                self._disarm()
            return
        if self.mode == vp.RTL and self._rtl_stage == "loiter" and t + 1e-9 >= self._rtl_until:
            self._rtl_stage = "land"
            self._settled = False

    def _start_takeoff(self, alt: float) -> None:
        # a user takeoff: lift-off to ``alt`` above home once the motors have spooled up
        self._takeoff_alt = alt
        if self._spool_until is None:
            self._spool_until = self._now + self.config.takeoff_delay_s

    def _lift_off(self) -> None:
        self._spool_until = None
        self._landed = False
        self._land_maybe_since = None
        n, e, _ = self._est()
        self._target = (n, e, self._home_u + self._takeoff_alt)
        self._takeoff_active = True
        self.guided.submode = "pos"
        self._settled = False

    def _command(self, t: float) -> dict[str, Any]:
        """What the current mode asks of the position controller."""
        mode, tgt = self.mode, self._target
        if self._takeoff_active:
            return {"pos_xy": tgt[:2], "pos_z": tgt[2]}
        if mode == vp.GUIDED:
            return self.guided.command(t)
        if mode in (vp.LOITER, vp.POSHOLD, vp.BRAKE, vp.AUTO):
            return {"pos_xy": tgt[:2], "pos_z": tgt[2]}
        if mode == vp.LAND:
            return {"pos_xy": tgt[:2], "vel_z": -self._land_speed(self._est()[2] - self._home_u)}
        if mode == vp.RTL:
            home = self._home_xy()
            if self._rtl_stage == "climb":
                return {"pos_xy": tgt[:2], "pos_z": self._rtl_alt}
            if self._rtl_stage in ("return", "loiter"):
                return {"pos_xy": home, "pos_z": self._rtl_alt}
            return {"pos_xy": home, "vel_z": -self._land_speed(self._est()[2] - self._home_u)}
        # STABILIZE, ALT_HOLD: sticks centred, throttle low
        pilot_dn = self._p("PILOT_SPEED_DN") or self._p("PILOT_SPEED_UP")
        return {"vel_xy": (0.0, 0.0), "vel_z": -pilot_dn / 100.0}

    def _home_xy(self) -> tuple[float, float]:
        n, e, _ = geodetic_to_ned(self.origin, self._home.lat, self._home.lon, self._home.alt)
        return n, e

    def _physics(self, t: float, dt: float) -> None:
        if self._noise:
            gn, ge = self._gps.step(dt)
            self._err = (gn, ge, self._baro.step(dt)[0])
        gps = self._err
        b = self.body
        if not self.armed:
            if not self._landed or b.u > 0.0 or b.vn or b.ve:
                b.step_free(dt)
                if b.u <= 0.0 and (b.vu == 0.0):
                    b.stop()
                    self._landed = True
                    self._landed_since = t
            return
        if self._landed:
            return
        cmd = self._command(t)
        gust = (self._gust.step(dt) if self.config.wind_gust > 0 else (0.0, 0.0))
        b.step(dt, self._limits(), est_offset=(gps[0], gps[1], gps[2]),
               disturbance=(gust[0], gust[1]), **cmd)
        self._update_yaw(dt, cmd)
        self._after_step(t, cmd)

    def _update_yaw(self, dt: float, cmd: dict[str, Any]) -> None:
        target = self._yaw_target
        if target is None and "pos_xy" in cmd and self.mode in (vp.GUIDED, vp.RTL):
            # WP_YAW_BEHAVIOR 2: face the next waypoint (except RTL's final descent)
            n, e, _ = self._est()
            dn, de = cmd["pos_xy"][0] - n, cmd["pos_xy"][1] - e
            if dn * dn + de * de > 4.0:
                target = math.atan2(de, dn)
        if target is None:
            return
        err = wrap_pi(target - self._yaw)
        step = _YAW_RATE * dt
        self._yaw = wrap_pi(self._yaw + max(-step, min(step, err)))

    def _after_step(self, t: float, cmd: dict[str, Any]) -> None:
        b = self.body
        n, e, u = self._est()
        if self._takeoff_active and abs(self._target[2] - u) < 0.1:
            self._takeoff_active = False
        if self.mode == vp.RTL:
            if self._rtl_stage == "climb" and abs(self._rtl_alt - u) < 0.1:
                self._rtl_stage = "return"
            elif self._rtl_stage == "return":
                hn, he = self._home_xy()
                if math.hypot(hn - n, he - e) < 0.2 and b.speed() < 0.1:
                    self._rtl_stage = "loiter"
                    self._rtl_until = t + self._p("RTL_LOIT_TIME") / 1000.0
        # land detector: on the ground with the controller pushing down, for a second
        wants_down = cmd.get("vel_z", 0.0) < 0.0 or cmd.get("pos_z", 1.0) <= 0.05
        if b.u <= 0.0 and wants_down:
            if self._land_maybe_since is None:
                self._land_maybe_since = t
            elif t - self._land_maybe_since >= _LAND_DETECT_S - 1e-9:
                self._touchdown(t)
                return
        else:
            self._land_maybe_since = None
        # settle: at rest on a position target, nothing moves until the next command
        if self._noise or self._takeoff_active:
            return
        if "pos_xy" in cmd and "pos_z" in cmd:
            tn, te = cmd["pos_xy"]
            tu = cmd["pos_z"]
            if abs(tn - n) < 1e-3 and abs(te - e) < 1e-3 and abs(tu - u) < 1e-3 and \
                    b.speed() < 1e-3 and self._yaw_settled():
                b.snap(tn, te, tu)
                self._settled = True
        elif "vel_xy" in cmd and cmd["vel_xy"] == (0.0, 0.0) and cmd.get("vel_z") == 0.0 and \
                b.speed() < 1e-3 and self._yaw_settled():
            b.stop()
            self._settled = True

    def _yaw_settled(self) -> bool:
        return self._yaw_target is None or abs(wrap_pi(self._yaw_target - self._yaw)) < 1e-6

    def _touchdown(self, t: float) -> None:
        self.body.stop()
        self._landed = True
        self._landed_since = t
        self._land_maybe_since = None
        self._takeoff_active = False
        self._settled = True
        if self.mode == vp.LAND or (self.mode == vp.RTL and self._rtl_stage == "land"):
            self._disarm()  # ModeLand / ModeRTL disarm as soon as the land detector triggers

    def _arm(self) -> None:
        self.armed = True
        self._landed_since = self._now
        self.guided.speeds.clear()
        # ArduCopter moves home to where it arms (home is not locked)
        est = self._est()
        self._home = ned_to_geodetic(self.origin, est[0], est[1], -est[2])
        self._home_u = est[2]
        self._text(M.MAV_SEVERITY_INFO, "Arming motors")
        self._broadcast_home()
        self.geofence.changed()

    def _disarm(self) -> None:
        self.armed = False
        self._spool_until = None
        self._takeoff_active = False
        self._text(M.MAV_SEVERITY_INFO, "Disarming motors")

    # =========================================================================================
    # Modes
    def _set_mode(self, mode: int) -> bool:
        name = vp.MODE_NAMES.get(mode)
        if name is None:
            self._text(M.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return False
        if mode == self.mode:
            return True
        if mode not in vp.SIMULATED_MODES:
            self._text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: not simulated")
            return False
        if self.armed:
            # checks are skipped while disarmed (Copter::set_mode: ignore_checks)
            if mode in vp.POSITION_MODES and not self.ekf_ready:
                self._text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: requires "
                           "position")
                return False
            if mode == vp.AUTO:
                self._text(M.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: init failed")
                return False
        self._enter_mode(mode)
        return True

    def _enter_mode(self, mode: int) -> None:
        self.mode = mode
        self._spool_until = None
        self._takeoff_active = False
        self._yaw_target = None
        self._hold_here()
        if mode == vp.RTL and not self._landed:
            n, e, u = self._est()
            hn, he = self._home_xy()
            alt = self._p("RTL_ALT") / 100.0
            cone = self._p("RTL_CONE_SLOPE")
            if cone > 0:
                alt = min(alt, max(math.hypot(hn - n, he - e) * cone, 2.5))
            self._rtl_alt = max(self._home_u + alt, u)
            self._rtl_stage = "climb"
        if mode == vp.LAND and self._landed and self.armed:
            self._disarm_pending = True
        self.geofence.mode_changed()

    # =========================================================================================
    # Fence transfers, parameters the fence reads
    def _on_fence_mission(self, port: int, msg: Any) -> None:
        store = self.geofence.store
        if store.handles(msg):
            store.handle(port, msg)
        else:
            self.stats["ignored"] += 1   # missions (mission_type 0) and rally points: none here

    def _param_changed(self, name: str) -> None:
        if name.startswith(("FENCE_", "AVOID_")):
            self.geofence.changed()

    # =========================================================================================
    # Positions
    def _alt_to_up(self, frame: int, alt: float) -> float | None:
        """Height above the EKF origin of an altitude in a MAVLink global frame (None: bad)."""
        if frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            return alt - self.origin.alt
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return self._home_u + alt
        if frame in (M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            return alt  # flat terrain at the origin's altitude
        return None

    def _setpoint_alt_to_up(self, frame: int, alt: float) -> float | None:
        """A position target's altitude as height above the EKF origin (a personality may
        convert it its own way)."""
        return self._alt_to_up(frame, alt)

    # =========================================================================================
    # Outgoing messages
    def _send(self, port: int, msgid: int, t: float) -> None:
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT and self.signing.stored is not None:
            self.signing.save(t - self._t0)     # GCS_MAVLINK::send_message(MSG_HEARTBEAT)
        msg = self._build(port, msgid, t)
        if msg is not None:
            self.links.queue(port, msg)

    def _text(self, severity: int, text: str) -> None:
        if self._now < self._t0 + self.config.warmup.boot:
            return
        self.links.text(severity, text)

    def _boot_ms(self, t: float) -> int:
        return int((t - self._t0) * 1000.0) & 0xFFFFFFFF

    def _build(self, port: int, msgid: int, t: float) -> Any:
        return self.build(self.links.ports[port].mav, msgid, t)
