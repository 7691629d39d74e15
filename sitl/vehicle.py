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

Behaviour (ArduCopter sources followed: ``ArduCopter/GCS_MAVLink_Copter.cpp``,
``ArduCopter/mode_guided.cpp``, ``ArduCopter/takeoff.cpp``, ``ArduCopter/mode.cpp``,
``libraries/GCS_MAVLink/GCS_Common.cpp``, ``libraries/AP_Arming``):

* Ports are ArduPilot's SERIAL0..n: each has its own parser, its own outgoing sequence numbers,
  its own stream-rate parameters and message intervals.  Replies go out of the port the request
  came in on; STATUSTEXT and PARAM_VALUE after a PARAM_SET go out of every port, as
  ``GCS::send_text`` / ``send_parameter_value`` do.  Output is always MAVLink 2.
* HEARTBEAT at 1 Hz on every port; **no other stream until asked** (real SITL's default):
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` (per message and port; -1 stops, 0 restores the stream-rate
  default), ``MAV_CMD_REQUEST_MESSAGE``, legacy ``REQUEST_DATA_STREAM`` (ArduPilot's stream
  groups) and the ``MAVn_*`` (or older ``SRn_*``) stream-rate parameters.  Stream-rate
  parameters take effect when set; ArduPilot applies a changed value at the next boot, so set
  them through ``VehicleConfig.params`` (as ``--defaults`` does) to be exact.
* Warm-up: GPS found, EKF origin (and home) set, EKF ready, at ``Warmup`` times after boot; arming
  before ready is refused with ``MAV_RESULT_FAILED`` and a "PreArm: ..." STATUSTEXT.
  ``REALISTIC_WARMUP`` reproduces real SITL's timeline (2 s, 11 s, 21 s, 43 s); the default is
  short so tests stay fast.
* COMMAND_LONG and COMMAND_INT always get a COMMAND_ACK (target = the sender) with ArduPilot's
  result: takeoff while disarmed / flying / in a mode without user takeoff -> FAILED, a
  COMMAND_INT takeoff in another frame than GLOBAL_RELATIVE_ALT -> DENIED, an unknown command
  -> UNSUPPORTED.  COMMAND_LONG is converted to COMMAND_INT as ArduPilot does
  (``convert_COMMAND_LONG_to_COMMAND_INT``).  SET_MODE is acked with command 11, as ArduPilot
  does.
* SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT are obeyed only in GUIDED while flying, and never
  acked; position, velocity and position+velocity (tracked as position) type masks; frames
  LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED, GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT),
  GLOBAL_TERRAIN_ALT(_INT) (flat terrain).  Invalid input makes GUIDED hold where it can stop
  (``mode_guided.init(true)``).  Velocity commands time out after GUID_TIMEOUT.
* LAND descends at LAND_SPEED below LAND_ALT_LOW (WPNAV_SPEED_DN or LAND_SPEED_HIGH above) and
  disarms one second (the land detector) after touchdown; RTL climbs to RTL_ALT (cone-limited),
  flies home, loiters RTL_LOIT_TIME and lands; landed and armed without a takeoff, the vehicle
  disarms after DISARM_DELAY.  STABILIZE and ALT_HOLD without RC input descend, as SITL does
  with its throttle stick low.
* Kinematics: see ``sitl.vehicle_physics`` (point mass; horizontal position control is
  ArduCopter 4.7's GUIDED position controller, from WPNAV_SPEED, WPNAV_ACCEL, PSC_JERK_XY,
  PSC_POSXY_P, PSC_VELXY_*, ATC_INPUT_TC, with a rotor-drag airframe, so that moves of 5-50 m
  take real ArduCopter's time; fixed physics step ``physics_hz``).  The physics only runs while
  something moves: a vehicle at rest (on the ground, or hovering exactly at its target without
  noise or gusts) costs nothing between its telemetry messages.  Everything happens on the
  physics tick grid, streams included (a message due between ticks goes out at the next one).
* Frames: each vehicle has its own EKF origin (its configured home), so ``LOCAL_POSITION_NED``
  of two vehicles is not comparable; the geodetic conversion is ``sitl.vehicle_geo``'s flat earth.
* Optional GPS noise (Gauss-Markov; the controller flies its estimate, so the true position
  wanders by the estimate's error) and wind (mean, for airspeed and attitude; gusts as an
  uncompensated Gauss-Markov velocity).  All randomness comes from ``random.Random(seed)``: the
  same configuration, seed and inputs produce identical bytes.
* MAVLink 2 signing as ArduPilot does it (``sitl.vehicle_signing``): a key from SETUP_SIGNING
  (refused while armed) or already stored (``VehicleConfig.signing_key``); once keyed every port
  signs what it sends (link id = port) and takes only frames signed with the key, except
  RADIO_STATUS / RADIO from anyone and anything on SERIAL0 (ArduPilot's USB channel);
  ``MAVn_OPTIONS`` bit 0 keeps a port out of signing.  An all-zero key and timestamp turn it
  off.  ``stats`` count what signing took and refused.

Not simulated: missions (AUTO cannot be entered armed), fences (FENCE_* are parameters only),
RC input, batteries draining, failsafes, acceleration-only GUIDED targets (held as a
stop), modes other than ``SIMULATED_MODES`` (refused with MAV_RESULT_FAILED).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import BAD_LOG_INTERVAL_S, Framer
from sitl import vehicle_params as vp
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from sitl.vehicle_physics import GaussMarkov, Limits, PointMass, wrap_pi
from sitl.vehicle_signing import OPTION_SIGNING_DISABLED, StoredKey, VehicleSigning
from sitl.vehicle_telemetry import SUPPORTED_MESSAGES, Telemetry

M = mavlink2
log = logging.getLogger(__name__)

#: ArduPilot SITL's default location (CMAC, Canberra).
DEFAULT_HOME = Geodetic(-35.363262, 149.165237, 584.0)

#: ArduPilot's "force arm" / "force disarm" magic values in COMMAND_LONG param2.
FORCE_ARM_MAGIC = 2989.0
FORCE_DISARM_MAGIC = 21196.0

_LAND_DETECT_S = 1.0  # LAND_DETECTOR_TRIGGER_SEC
_YAW_RATE = math.radians(60.0)  # ATC_SLEW_YAW default, 6000 cdeg/s

# COMMAND_LONG commands whose param5/param6 hold a latitude/longitude
# (GCS_MAVLINK::command_long_stores_location).
_LOCATION_COMMANDS = frozenset({M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_SET_ROI,
                                M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_REPOSITION})


@dataclass(frozen=True)
class Warmup:
    """Seconds after boot at which the autopilot reaches each start-up milestone."""

    boot: float = 0.0    #: first HEARTBEAT; input before it is lost
    gps: float = 1.0     #: GPS detected with a 3D fix
    origin: float = 2.0  #: EKF origin and home set
    ready: float = 3.0   #: EKF using GPS; pre-arm checks pass


#: Real ArduCopter SITL at speedup 1 (docs/design.md, "Real ArduCopter SITL, as measured").
REALISTIC_WARMUP = Warmup(boot=2.0, gps=11.0, origin=21.0, ready=43.0)


@dataclass
class VehicleConfig:
    """Everything that makes one simulated vehicle (and its random stream) what it is."""

    sysid: int = 1
    home: Geodetic = DEFAULT_HOME
    heading_deg: float = 0.0
    ports: int = 3
    warmup: Warmup = field(default_factory=Warmup)
    boot_time: float = 0.0
    #: Unix time (s) at caller time 0: SYSTEM_TIME.time_unix_usec = epoch + now, once GPS is up.
    epoch_unix: float = 1_704_067_200.0
    #: SYSTEM_TIME's Unix time runs this much fast (ppm): a clock whose crystal drifts
    clock_drift_ppm: float = 0.0
    physics_hz: float = 50.0
    #: Longest run of physics ticks ``next_deadline`` lets pass unobserved while nothing is due
    #: (0: wake the caller every tick). Callers reading the true state in between must
    #: ``advance`` first; outputs are unaffected, they are all due at a deadline.
    batch_s: float = 0.0
    seed: int = 0
    #: Horizontal position error of the EKF (GPS), m (1-sigma), and its correlation time.
    gps_noise_m: float = 0.0
    gps_noise_tau_s: float = 20.0
    #: Height error (the EKF's height source is the barometer), m (1-sigma).
    baro_noise_m: float = 0.0
    baro_noise_tau_s: float = 20.0
    wind_speed: float = 0.0
    wind_from_deg: float = 0.0
    wind_gust: float = 0.0
    wind_gust_tau_s: float = 2.0
    #: Arming-to-lift-off time of a user takeoff (motor spool-up and throttle ramp).
    takeoff_delay_s: float = 2.0
    #: "MAV" (ArduPilot 4.7 MAVn_*, n = port + 1) or "SR" (older SRn_*, n = port).
    stream_param_style: str = "MAV"
    #: Parameter values at boot, like SITL's --defaults files.
    params: dict[str, float] = field(default_factory=dict)
    #: MAVLink 2 signing key already in storage (32 bytes; None: no key stored), and the
    #: timestamp stored with it (10 us units since 2015-01-01), as a reboot reads them back
    #: (``SimVehicle.signing.stored``).  Set at run time by SETUP_SIGNING.
    signing_key: bytes | None = field(default=None, repr=False)
    signing_timestamp: int = 0


@dataclass
class _Cmd:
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


class _Port:
    __slots__ = ("due", "framer", "intervals", "mav", "out")

    def __init__(self, sysid: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.framer = Framer()
        self.out = bytearray()
        self.intervals: dict[int, float] = {}
        self.due: dict[int, float] = {}


def _f(x: float) -> float:
    """NaN (MAVSDK's "unused") as 0, as ArduPilot reads unused params."""
    return 0.0 if math.isnan(x) else x


_I32_MIN, _I32_MAX = -(2 ** 31), 2 ** 31 - 1
#: What a multirotor's motors can reach, m/s.  ArduPilot takes any WPNAV_* or LAND_* speed a
#: PARAM_SET gives it and asks for it; the airframe, not the autopilot, is what stops short.
AIRFRAME_SPEED_MAX = 30.0
#: The same for a horizontal acceleration, m/s^2 (an absurd WPNAV_ACCEL would also make the
#: shaping's gain PSC_JERK_XY / WPNAV_ACCEL vanish, and the vehicle never start).
AIRFRAME_ACCEL_MAX = 20.0
#: Position controller parameters the physics reads, each held to the range ArduPilot documents
#: (a PARAM_SET beyond it is stored and reported, but a point mass with, say, a negative gain
#: would fly off to infinity where a real copter would crash): name -> (least, most, scale).
_PSC_RANGES: dict[str, tuple[float, float, float]] = {
    "PSC_JERK_XY": (1.0, 20.0, 1.0),
    "PSC_POSXY_P": (0.5, 2.0, 1.0),
    "PSC_VELXY_P": (0.1, 6.0, 1.0),
    "PSC_VELXY_I": (0.02, 1.0, 1.0),
    "PSC_VELXY_D": (0.0, 1.0, 1.0),
    "PSC_VELXY_IMAX": (0.0, 4500.0, 0.01),   # cm/s/s
    "PSC_VELXY_FLTE": (0.0, 100.0, 1.0),
    "PSC_VELXY_FLTD": (0.0, 100.0, 1.0),
    "ATC_INPUT_TC": (0.0, 1.0, 1.0),
}


def _airframe(speed: float, least: float) -> float:
    """A commanded speed (m/s) as the airframe flies it: at least ``least``, at most
    :data:`AIRFRAME_SPEED_MAX` (NaN as ``least``)."""
    return min(max(speed, least), AIRFRAME_SPEED_MAX) if speed == speed else least


def _within(x: float, least: float, most: float) -> float:
    """``x`` held to [least, most] (NaN as ``least``)."""
    return min(max(x, least), most) if x == x else least


def _i(x: float, scale: float = 1.0, rounding: bool = False) -> int:
    """A float param cast to an integer: NaN as 0, and saturated to int32 like ARM's VCVT.

    Python's ``int(inf)`` raises where ArduPilot's cast just gives a useless number, which its
    range checks then refuse.
    """
    v = _f(x) * scale
    if not _I32_MIN <= v <= _I32_MAX:
        return _I32_MIN if v < 0 else _I32_MAX
    return round(v) if rounding else int(v)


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

        self._init_params(cfg)
        self._ports = [_Port(self.sysid) for _ in range(cfg.ports)]
        stored = None if cfg.signing_key is None else \
            StoredKey(bytes(cfg.signing_key), cfg.signing_timestamp)
        self.signing = VehicleSigning([p.mav for p in self._ports], stored,
                                      self._signing_option_disabled, self.stats)
        for i, port in enumerate(self._ports):
            port.intervals[M.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
            port.due[M.MAVLINK_MSG_ID_HEARTBEAT] = self._t0 + cfg.warmup.boot
            for stream in vp.STREAM_NAMES:
                self._apply_stream_rate(i, stream, self._boot_time_rate(i, stream))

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
        self._submode = "pos"  # GUIDED: "pos" | "vel"
        self._vel_target = (0.0, 0.0, 0.0)
        self._vel_time = 0.0
        self._guided_speeds: dict[str, float] = {}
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
        self._after_ack: list[tuple[int, int]] = []

        self._handlers: dict[int, Callable[[int, Any], None]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: lambda port, msg: None,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self._on_request_data_stream,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_set_position_target_global,
            M.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
        }
        self._commands: dict[int, Callable[[int, _Cmd], int]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda port, c: self._mode_result(vp.RTL),
            M.MAV_CMD_NAV_LAND: lambda port, c: self._mode_result(vp.LAND),
            M.MAV_CMD_NAV_LOITER_UNLIM: lambda port, c: self._mode_result(vp.LOITER),
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_autopilot_capabilities,
            M.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            M.MAV_CMD_DO_SET_HOME: self._cmd_do_set_home,
            M.MAV_CMD_DO_CHANGE_SPEED: self._cmd_do_change_speed,
            M.MAV_CMD_CONDITION_YAW: self._cmd_condition_yaw,
            M.MAV_CMD_DO_REPOSITION: self._cmd_do_reposition,
        }

    # =========================================================================================
    # Driving interface
    def receive_bytes(self, port: int, data: bytes, now: float) -> None:
        """Bytes that arrived on serial ``port`` at time ``now``; replies are queued on it."""
        self.advance(now)
        if now < self._t0 + self.config.warmup.boot:
            self.stats["before_boot"] += len(data)
            return
        p = self._ports[port]
        sg = self.signing
        if sg.enabled:
            self._signing_clock()
        bad = p.framer.bad
        # a signed port judges each whole frame by ArduPilot's policy (sitl.vehicle_signing)
        msgs = sg.feed(port, p.framer, data) if sg.active[port] else \
            p.framer.messages(data, p.mav)
        self.stats["bad_data"] += p.framer.bad - bad
        for msg in msgs:
            self._dispatch(port, msg)
        if sg.enabled:
            sg.log_refusals(self.sysid, now)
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
        p = self._ports[port]
        data = bytes(p.out)
        p.out.clear()
        return data

    def poll(self, now: float) -> dict[int, bytes]:
        """Advance to ``now`` and return the frames due per port (ports with none are left out)."""
        self.advance(now)
        if self.signing.enabled:
            self._signing_clock()
        return {i: self.outgoing(i) for i, p in enumerate(self._ports) if p.out}

    def next_deadline(self) -> float:
        """Earliest time at which the vehicle has something to do or to send (inf: nothing)."""
        if any(p.out for p in self._ports):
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
        return len(self._ports)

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
        return list(self._param_order)

    # =========================================================================================
    # Parameters
    def _init_params(self, cfg: VehicleConfig) -> None:
        self._params: dict[str, float] = {}
        self._ptypes: dict[str, int] = {}
        self._param_order: list[str] = []
        self._stream_param: dict[str, tuple[int, str]] = {}
        for d in vp.VEHICLE_PARAMS:
            self._add_param(d.name, d.ptype, d.default)
        self._params["SYSID_THISMAV"] = float(cfg.sysid)
        for i in range(cfg.ports):
            for stream in vp.STREAM_NAMES:
                name = vp.stream_param_name(cfg.stream_param_style, i, stream)
                self._add_param(name, vp.INT16, 0)
                self._stream_param[name] = (i, stream)
            if cfg.stream_param_style == "MAV":
                # GCS_MAVLINK's options (bit 0: no signing on this link), read at key load
                self._add_param(f"MAV{i + 1}_OPTIONS", vp.INT16, 0)
        for name, value in cfg.params.items():
            if name not in self._params:
                raise ValueError(f"unknown parameter {name!r} in VehicleConfig.params")
            self._params[name] = vp.coerce(self._ptypes[name], value)
        if not 1 <= self._params["SYSID_THISMAV"] <= 255:
            raise ValueError("SYSID_THISMAV must be 1..255")

    def _add_param(self, name: str, ptype: int, value: float) -> None:
        self._params[name] = float(value)
        self._ptypes[name] = ptype
        self._param_order.append(name)

    def _signing_option_disabled(self, port: int) -> bool:
        v = self._params.get(f"MAV{port + 1}_OPTIONS", 0.0)
        return bool(int(v) & OPTION_SIGNING_DISABLED)

    def _boot_time_rate(self, port: int, stream: str) -> float:
        return self._params[vp.stream_param_name(self.config.stream_param_style, port, stream)]

    def _p(self, name: str) -> float:
        return self._params[name]

    def _set_param(self, name: str, value: float) -> None:
        self._params[name] = vp.coerce(self._ptypes[name], value)
        if name == "SYSID_THISMAV":
            for p in self._ports:
                p.mav.srcSystem = self.sysid
        elif name in self._stream_param:
            port, stream = self._stream_param[name]
            self._apply_stream_rate(port, stream, self._params[name])

    def _apply_stream_rate(self, port: int, stream: str, rate: float) -> None:
        iv = vp.stream_interval_s(rate)
        for msgid in vp.STREAM_MESSAGES[stream]:
            self._set_interval(port, msgid, iv)

    def _set_interval(self, port: int, msgid: int, interval: float) -> None:
        p = self._ports[port]
        if interval <= 0.0:
            p.intervals.pop(msgid, None)
            p.due.pop(msgid, None)
            return
        if p.intervals.get(msgid) == interval:
            return  # unchanged: keep the phase
        p.intervals[msgid] = interval
        # first one at the next tick; the phase follows from there
        p.due[msgid] = max(self._tick_time(self._tick + 1), self._t0 + self.config.warmup.boot)
        self._due_min = -math.inf

    # =========================================================================================
    # Scheduler
    def _tick_time(self, k: int) -> float:
        return self._t0 + k * self._dt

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
        return t

    def _next_due(self) -> float:
        """The earliest timer, scheduled event or stream message (inf: none)."""
        t = self._timer()
        if self._events:
            t = min(t, self._events[0][0])
        for p in self._ports:
            if p.due:
                t = min(t, min(p.due.values()))
        return t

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
        self._emit_streams(t)

    # The earliest stream due time (-inf: recompute); most ticks have nothing due.
    _due_min = -math.inf

    def _emit_streams(self, t: float) -> None:
        if t + 1e-9 < self._due_min:
            return
        for i, p in enumerate(self._ports):
            if not p.due:
                continue
            for msgid, due in list(p.due.items()):
                if due > t + 1e-9:
                    continue
                iv = p.intervals[msgid]
                nxt = due + iv
                p.due[msgid] = nxt if nxt > t + 1e-9 else t + iv
                self._send(i, msgid, t)
        self._due_min = min((min(p.due.values()) for p in self._ports if p.due),
                            default=math.inf)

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
        for i in range(len(self._ports)):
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
            speed_xy = self._guided_speeds.get("xy", speed_xy)
            speed_up = self._guided_speeds.get("up", speed_up)
            speed_dn = self._guided_speeds.get("dn", speed_dn)
        elif self.mode == vp.RTL and p["RTL_SPEED"] > 0:
            speed_xy = p["RTL_SPEED"] / 100.0
        g = {name: _within(p[name], lo, hi) * scale
             for name, (lo, hi, scale) in _PSC_RANGES.items()}
        return Limits(speed_xy=_airframe(speed_xy, 0.2),
                      accel_xy=_within(p["WPNAV_ACCEL"] / 100.0, 0.5, AIRFRAME_ACCEL_MAX),
                      speed_up=_airframe(speed_up, 0.1), speed_down=_airframe(speed_dn, 0.1),
                      accel_z=max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0,
                      kp_xy=g["PSC_POSXY_P"], jerk_xy=g["PSC_JERK_XY"], vel_p=g["PSC_VELXY_P"],
                      vel_i=g["PSC_VELXY_I"], vel_d=g["PSC_VELXY_D"],
                      vel_imax=g["PSC_VELXY_IMAX"], vel_flte_hz=g["PSC_VELXY_FLTE"],
                      vel_fltd_hz=g["PSC_VELXY_FLTD"], input_tc=g["ATC_INPUT_TC"])

    def _land_speed(self, alt: float) -> float:
        p = self._params
        if alt * 100.0 > p["LAND_ALT_LOW"]:
            high = p["LAND_SPEED_HIGH"] if p["LAND_SPEED_HIGH"] > 0 else p["WPNAV_SPEED_DN"]
            return _airframe(high / 100.0, 0.3)
        return _airframe(p["LAND_SPEED"] / 100.0, 0.3)

    def _stopping_point(self) -> tuple[float, float, float]:
        lim = self._limits()
        n, e, u = self.body.stopping_point(lim.accel_xy, lim.accel_z)
        g = self._err
        return n + g[0], e + g[1], u + g[2]

    def _hold_here(self) -> None:
        self._target = self._stopping_point() if not self._landed else self._est()
        self.body.reset_xy()   # a mode's init starts the position controller afresh
        self._submode = "pos"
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

    def _lift_off(self) -> None:
        self._spool_until = None
        self._landed = False
        self._land_maybe_since = None
        n, e, _ = self._est()
        self._target = (n, e, self._home_u + self._takeoff_alt)
        self._takeoff_active = True
        self._submode = "pos"
        self._settled = False

    def _command(self, t: float) -> dict[str, Any]:
        """What the current mode asks of the position controller."""
        mode, tgt = self.mode, self._target
        if self._takeoff_active:
            return {"pos_xy": tgt[:2], "pos_z": tgt[2]}
        if mode == vp.GUIDED:
            if self._submode == "vel":
                if t - self._vel_time > self._p("GUID_TIMEOUT"):
                    self._vel_target = (0.0, 0.0, 0.0)
                vn, ve, vu = self._vel_target
                return {"vel_xy": (vn, ve), "vel_z": vu}
            return {"pos_xy": tgt[:2], "pos_z": tgt[2]}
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
        self._guided_speeds.clear()
        # ArduCopter moves home to where it arms (home is not locked)
        est = self._est()
        self._home = ned_to_geodetic(self.origin, est[0], est[1], -est[2])
        self._home_u = est[2]
        self._text(M.MAV_SEVERITY_INFO, "Arming motors")
        self._broadcast_home()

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

    def _mode_result(self, mode: int) -> int:
        return M.MAV_RESULT_ACCEPTED if self._set_mode(mode) else M.MAV_RESULT_FAILED

    def _set_mode_common(self, base_mode: int, custom_mode: int) -> int:
        # GCS_MAVLINK::_set_mode_common: only custom modes are understood
        if int(base_mode) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._mode_result(int(custom_mode))
        return M.MAV_RESULT_DENIED

    # =========================================================================================
    # Incoming messages
    def _dispatch(self, port: int, msg: Any) -> None:
        mid = msg.get_msgId()
        if mid < 0 or msg.get_type() == "BAD_DATA":
            self.stats["bad_data"] += 1
            return
        self.stats["frames"] += 1
        handler = self._handlers.get(mid)
        # Only our own frames echoed back are dropped (MAVLink_routing::check_and_forward): a
        # companion computer shares the vehicle's sysid with its own component id.
        if handler is None or (msg.get_srcSystem(), msg.get_srcComponent()) == (self.sysid, 1):
            self.stats["ignored"] += 1
            return
        handler(port, msg)

    def _for_me(self, msg: Any, with_component: bool = True) -> bool:
        ts = msg.target_system
        ok = ts in (0, self.sysid) and (not with_component or msg.target_component in (0, 1))
        if not ok:
            self.stats["not_for_us"] += 1
        return ok

    def _on_command_long(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        command = msg.command
        if command in _LOCATION_COMMANDS:
            x, y = _i(msg.param5, 1e7, True), _i(msg.param6, 1e7, True)
        else:
            x, y = _i(msg.param5), _i(msg.param6)
        frame = M.MAV_FRAME_GLOBAL
        if command in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_VTOL_TAKEOFF,
                       M.MAV_CMD_DO_SET_ROI_LOCATION):
            frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
        cmd = _Cmd(command, frame, msg.param1, msg.param2, msg.param3, msg.param4, x, y,
                   msg.param7)
        self._run_command(port, msg, cmd)

    def _on_command_int(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        cmd = _Cmd(msg.command, msg.frame, msg.param1, msg.param2, msg.param3, msg.param4,
                   msg.x, msg.y, msg.z)
        self._run_command(port, msg, cmd)

    def _run_command(self, port: int, msg: Any, cmd: _Cmd) -> None:
        self._after_ack = []
        handler = self._commands.get(cmd.command)
        result = M.MAV_RESULT_UNSUPPORTED if handler is None else handler(port, cmd)
        if result not in (M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS):
            self.stats["refused"] += 1
        ack = self._ports[port].mav.command_ack_encode(cmd.command, result, 0, 0,
                                                        msg.get_srcSystem(),
                                                        msg.get_srcComponent())
        self._queue(port, ack)
        pending, self._after_ack = self._after_ack, []
        for p, msgid in pending:
            self._send(p, msgid, self._now)

    def _on_set_mode(self, port: int, msg: Any) -> None:
        if not self._for_me(msg, with_component=False):
            return
        result = self._set_mode_common(msg.base_mode, msg.custom_mode)
        # ArduPilot acks SET_MODE with a COMMAND_ACK whose command is the message id (11)
        ack = self._ports[port].mav.command_ack_encode(M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                                                        msg.get_srcSystem(),
                                                        msg.get_srcComponent())
        self._queue(port, ack)

    def _on_setup_signing(self, port: int, msg: Any) -> None:
        # GCS_MAVLINK::handle_setup_signing; it got here past this port's signing policy
        if not self._for_me(msg):
            return
        if self.armed:
            p = self._ports[port]
            self._queue(port, p.mav.statustext_encode(
                M.MAV_SEVERITY_WARNING, b"ERROR: Won't setup signing when armed"))
            self.stats["refused"] += 1
            return
        self.signing.setup(bytes(msg.secret_key), msg.initial_timestamp)

    def _on_request_data_stream(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        if msg.start_stop == 0:
            freq = 0
        elif msg.start_stop == 1:
            freq = msg.req_message_rate
        else:
            return
        if msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
            streams = [s for s in vp.STREAM_NAMES if s != "PARAMS"]
        elif msg.req_stream_id in vp.DATA_STREAM_IDS:
            streams = [vp.DATA_STREAM_IDS[msg.req_stream_id]]
        else:
            return
        for stream in streams:
            name = vp.stream_param_name(self.config.stream_param_style, port, stream)
            self._params[name] = vp.coerce(vp.INT16, freq)
            self._apply_stream_rate(port, stream, freq)

    # ---- parameters
    def _param_value(self, port: int, name: str) -> None:
        idx = self._param_order.index(name)
        msg = self._ports[port].mav.param_value_encode(
            name.encode(), self._params[name], self._ptypes[name], len(self._param_order), idx)
        self._queue(port, msg)

    def _on_param_request_list(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        for name in self._param_order:
            self._param_value(port, name)

    def _on_param_request_read(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_order):
                return
            name = self._param_order[msg.param_index]
        else:
            name = msg.param_id
            if name not in self._params:
                return
        self._param_value(port, name)

    def _on_param_set(self, port: int, msg: Any) -> None:
        if not self._for_me(msg):
            return
        name, value = msg.param_id, msg.param_value
        if name not in self._params or math.isnan(value) or math.isinf(value) or \
                (name == "SYSID_THISMAV" and not 1 <= round(value) <= 255):
            self.stats["invalid"] += 1
            return
        self._set_param(name, value)
        for i in range(len(self._ports)):
            self._param_value(i, name)

    # ---- GUIDED targets
    def _guided_accepts(self) -> bool:
        if self.mode != vp.GUIDED or not self.armed or self._landed:
            self.stats["ignored"] += 1
            return False
        return True

    def _on_set_position_target_local(self, port: int, msg: Any) -> None:
        if not self._for_me(msg) or not self._guided_accepts():
            return
        frame = msg.coordinate_frame
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED,
                         M.MAV_FRAME_BODY_OFFSET_NED):
            self._guided_hold()
            return
        body = frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame != M.MAV_FRAME_LOCAL_NED
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        pos = None
        if not msg.type_mask & 0x7:
            x, y, up = msg.x, msg.y, -msg.z
            if body:
                x, y = c * x - s * y, s * x + c * y
            if offset:
                n, e, u = self._est()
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
            yaw = msg.yaw + (self._yaw if body else 0.0)
        self._guided_target(msg.type_mask, pos, vel, yaw)

    def _on_set_position_target_global(self, port: int, msg: Any) -> None:
        if not self._for_me(msg) or not self._guided_accepts():
            return
        pos = None
        if not msg.type_mask & 0x7:
            up = self._setpoint_alt_to_up(msg.coordinate_frame, msg.alt)
            if abs(msg.lat_int) > 90 * 10 ** 7 or abs(msg.lon_int) > 180 * 10 ** 7 or up is None:
                self.stats["invalid"] += 1
                self._guided_hold()
                return
            n, e, _ = geodetic_to_ned(self.origin, msg.lat_int * 1e-7, msg.lon_int * 1e-7, 0.0)
            pos = (n, e, up)
        vel = None
        if not msg.type_mask & 0x38:
            vel = (msg.vx, msg.vy, -msg.vz)
        yaw = None
        if not msg.type_mask & M.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
            yaw = msg.yaw
        self._guided_target(msg.type_mask, pos, vel, yaw)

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

    def _guided_hold(self) -> None:
        # ModeGuided::init(true): stop where the vehicle can
        self._takeoff_active = False
        self._hold_here()

    def _guided_target(self, mask: int, pos: tuple[float, float, float] | None,
                       vel: tuple[float, float, float] | None, yaw: float | None) -> None:
        acc_ignore = bool(mask & 0x1C0)
        force = bool(mask & M.POSITION_TARGET_TYPEMASK_FORCE_SET)
        if force and not acc_ignore:
            self._guided_hold()
            return
        bad_vel = vel is not None and not all(math.isfinite(v) and abs(v) <= 1000 for v in vel)
        if bad_vel or (pos is not None and not all(math.isfinite(v) for v in pos)):
            self.stats["invalid"] += 1
            self._guided_hold()
            return
        self._takeoff_active = False
        self._settled = False
        if yaw is not None and math.isfinite(yaw):
            self._yaw_target = wrap_pi(yaw)
        if pos is not None:
            # position (+ velocity, flown as a position target)
            self._target = (pos[0], pos[1], max(pos[2], 0.0))
            self._submode = "pos"
        elif vel is not None:
            self._vel_target = vel
            self._vel_time = self._now
            self._submode = "vel"
        else:
            # acceleration-only targets are not simulated: hold
            self._hold_here()

    # ---- commands (each returns a MAV_RESULT)
    def _cmd_arm_disarm(self, port: int, c: _Cmd) -> int:
        if c.param1 == 1.0:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            failure = self._prearm_failure(force=c.param2 == FORCE_ARM_MAGIC)
            if failure:
                self._text(M.MAV_SEVERITY_CRITICAL, failure)
                return M.MAV_RESULT_FAILED
            self._arm()
            return M.MAV_RESULT_ACCEPTED
        if c.param1 == 0.0:
            if not self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self._landed and c.param2 != FORCE_DISARM_MAGIC:
                return M.MAV_RESULT_FAILED  # no GCS disarm in flight unless forced
            self._disarm()
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _prearm_failure(self, force: bool) -> str | None:
        t = self._now - self._t0
        w = self.config.warmup
        if self.mode in vp.NOT_ARMABLE_MODES:
            return "Arm: Mode not armable"
        checks = self._p("ARMING_CHECK") != 0 and not force
        if checks and t < w.ready:
            if t < w.gps:
                return "PreArm: GPS 1: was not found"
            if t < w.origin:
                return "PreArm: AHRS: waiting for home"
            return "PreArm: Need Position Estimate"
        if self.mode in vp.POSITION_MODES and t < w.ready:
            return "PreArm: Need Position Estimate"
        return None

    def _cmd_takeoff(self, port: int, c: _Cmd) -> int:
        if c.frame != M.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            return M.MAV_RESULT_DENIED
        alt = c.z
        must_navigate = _f(c.param3) == 0.0
        ok_mode = self.mode in vp.TAKEOFF_MODES or \
            (self.mode in vp.TAKEOFF_NO_NAV_MODES and not must_navigate)
        current = self._est()[2] - self._home_u
        if not (self.armed and self._landed and ok_mode and math.isfinite(alt)) or \
                alt <= current:
            return M.MAV_RESULT_FAILED
        self._takeoff_alt = alt
        if self._spool_until is None:
            self._spool_until = self._now + self.config.takeoff_delay_s
        return M.MAV_RESULT_ACCEPTED

    def _cmd_do_set_mode(self, port: int, c: _Cmd) -> int:
        return self._set_mode_common(_i(c.param1), _i(c.param2))

    def _cmd_set_message_interval(self, port: int, c: _Cmd) -> int:
        msgid, interval_us = _i(c.param1), _i(c.param2)
        if msgid not in SUPPORTED_MESSAGES:
            return M.MAV_RESULT_FAILED
        if interval_us == 0:
            # "default rate": the message's stream-group rate (HEARTBEAT: 1 Hz)
            if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
                interval = 1.0
            elif msgid in vp.MESSAGE_STREAM:
                interval = vp.stream_interval_s(self._boot_time_rate(port,
                                                                     vp.MESSAGE_STREAM[msgid]))
            else:
                return M.MAV_RESULT_FAILED
        elif interval_us == -1:
            interval = 0.0
        elif interval_us < 1000:
            interval = 0.001
        else:
            interval = min(interval_us // 1000, 60000) / 1000.0
        self._set_interval(port, msgid, interval)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, port: int, c: _Cmd) -> int:
        msgid = _i(c.param1)
        if msgid not in SUPPORTED_MESSAGES:
            interval_us = 0
        else:
            iv = self._ports[port].intervals.get(msgid, 0.0)
            interval_us = round(iv * 1e6) if iv > 0 else -1
        p = self._ports[port]
        # the field is uint16: ArduPilot's C call truncates the id it was asked about
        self._queue(port, p.mav.message_interval_encode(msgid & 0xFFFF, interval_us))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, port: int, c: _Cmd) -> int:
        msgid = _i(c.param1)
        if msgid not in SUPPORTED_MESSAGES:
            return M.MAV_RESULT_FAILED
        self._after_ack.append((port, msgid))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_autopilot_capabilities(self, port: int, c: _Cmd) -> int:
        if _f(c.param1) != 1.0:
            return M.MAV_RESULT_FAILED
        self._after_ack.append((port, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, port: int, c: _Cmd) -> int:
        if not self._home_set:
            return M.MAV_RESULT_FAILED
        self._after_ack.append((port, M.MAVLINK_MSG_ID_HOME_POSITION))
        self._after_ack.append((port, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_do_set_home(self, port: int, c: _Cmd) -> int:
        if _f(c.param1) == 1.0:
            if not self._origin_set:
                return M.MAV_RESULT_FAILED
            n, e, u = self._est()
            self._home = ned_to_geodetic(self.origin, n, e, -u)
            self._home_u = u
        else:
            if c.x == 0 and c.y == 0:
                return M.MAV_RESULT_FAILED
            if abs(c.x) > 90 * 10 ** 7 or abs(c.y) > 180 * 10 ** 7:
                return M.MAV_RESULT_FAILED
            up = self._alt_to_up(c.frame, c.z)
            if up is None or not math.isfinite(up):
                # a NaN home would reach every HOME_POSITION and relative altitude sent
                return M.MAV_RESULT_DENIED
            self._home = Geodetic(c.x * 1e-7, c.y * 1e-7, self.origin.alt + up)
            self._home_u = up
        self._home_set = True
        self._broadcast_home()
        return M.MAV_RESULT_ACCEPTED

    def _cmd_do_change_speed(self, port: int, c: _Cmd) -> int:
        speed = _f(c.param2)
        if speed <= 0.0:
            return M.MAV_RESULT_DENIED
        kind = {0: "xy", 1: "xy", 2: "up", 3: "dn"}.get(_i(c.param1))
        if kind is None:
            return M.MAV_RESULT_DENIED
        if self.mode != vp.GUIDED:
            return M.MAV_RESULT_FAILED  # only GUIDED accepts speed changes outside missions
        self._guided_speeds[kind] = speed
        return M.MAV_RESULT_ACCEPTED

    def _cmd_condition_yaw(self, port: int, c: _Cmd) -> int:
        angle, direction, relative = _f(c.param1), _f(c.param3), _f(c.param4)
        if not (0.0 <= angle <= 360.0 and relative in (0.0, 1.0)):
            return M.MAV_RESULT_FAILED
        if relative:
            sign = -1.0 if direction < 0 else 1.0
            self._yaw_target = wrap_pi(self._yaw + sign * math.radians(angle))
        else:
            self._yaw_target = wrap_pi(math.radians(angle))
        self._settled = False
        return M.MAV_RESULT_ACCEPTED

    def _cmd_do_reposition(self, port: int, c: _Cmd) -> int:
        change_mode = _i(c.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode != vp.GUIDED and not change_mode:
            return M.MAV_RESULT_DENIED
        if abs(c.x) > 90 * 10 ** 7 or abs(c.y) > 180 * 10 ** 7 or (c.x == 0 and c.y == 0):
            return M.MAV_RESULT_DENIED
        up = self._alt_to_up(c.frame, c.z)
        if up is None or not math.isfinite(up):
            return M.MAV_RESULT_DENIED
        if not self.armed or self._landed:
            return M.MAV_RESULT_FAILED
        if self.mode != vp.GUIDED and not self._set_mode(vp.GUIDED):
            return M.MAV_RESULT_FAILED
        n, e, _ = geodetic_to_ned(self.origin, c.x * 1e-7, c.y * 1e-7, 0.0)
        self._guided_target(0, (n, e, up), None, None)
        return M.MAV_RESULT_ACCEPTED

    # =========================================================================================
    # Outgoing messages
    def _queue(self, port: int, msg: Any) -> None:
        p = self._ports[port]
        p.out += msg.pack(p.mav)
        p.mav.seq = (p.mav.seq + 1) % 256  # as MAVLink.send() does; pack() alone does not

    def _send(self, port: int, msgid: int, t: float) -> None:
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT and self.signing.stored is not None:
            self.signing.save(t - self._t0)     # GCS_MAVLINK::send_message(MSG_HEARTBEAT)
        msg = self._build(port, msgid, t)
        if msg is not None:
            self._queue(port, msg)

    def _text(self, severity: int, text: str) -> None:
        if self._now < self._t0 + self.config.warmup.boot:
            return
        for i, p in enumerate(self._ports):
            self._queue(i, p.mav.statustext_encode(severity, text[:50].encode()))

    def _boot_ms(self, t: float) -> int:
        return int((t - self._t0) * 1000.0) & 0xFFFFFFFF

    def _build(self, port: int, msgid: int, t: float) -> Any:
        return self.build(self._ports[port].mav, msgid, t)
