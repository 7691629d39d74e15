"""The simulated vehicle's parameters (as ``AP_Param`` keeps them) and ArduCopter's tables.

:class:`Params` is a parameter store: value and MAVLink type by name, in PARAM_VALUE index
order; :func:`copter_params` makes an ArduCopter's.  The tables: modes, parameter defaults,
stream groups.  Values are ArduCopter 4.x defaults (its parameter tables, ``AC_WPNav``,
``AP_Arming``, ``GCS_MAVLINK``'s stream groups); units as ArduPilot has them (cm, cm/s, ms).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

# ---------------------------------------------------------------------------------------------
# Flight modes (ArduCopter ``Mode::Number``)
STABILIZE = 0
ACRO = 1
ALT_HOLD = 2
AUTO = 3
GUIDED = 4
LOITER = 5
RTL = 6
CIRCLE = 7
LAND = 9
DRIFT = 11
SPORT = 13
FLIP = 14
AUTOTUNE = 15
POSHOLD = 16
BRAKE = 17
THROW = 18
AVOID_ADSB = 19
GUIDED_NOGPS = 20
SMART_RTL = 21
FLOWHOLD = 22
FOLLOW = 23
ZIGZAG = 24
SYSTEMID = 25
AUTOROTATE = 26
AUTO_RTL = 27
TURTLE = 28

MODE_NAMES: dict[int, str] = {
    STABILIZE: "STABILIZE", ACRO: "ACRO", ALT_HOLD: "ALT_HOLD", AUTO: "AUTO", GUIDED: "GUIDED",
    LOITER: "LOITER", RTL: "RTL", CIRCLE: "CIRCLE", LAND: "LAND", DRIFT: "DRIFT",
    SPORT: "SPORT", FLIP: "FLIP", AUTOTUNE: "AUTOTUNE", POSHOLD: "POSHOLD", BRAKE: "BRAKE",
    THROW: "THROW", AVOID_ADSB: "AVOID_ADSB", GUIDED_NOGPS: "GUIDED_NOGPS",
    SMART_RTL: "SMART_RTL", FLOWHOLD: "FLOWHOLD", FOLLOW: "FOLLOW", ZIGZAG: "ZIGZAG",
    SYSTEMID: "SYSTEMID", AUTOROTATE: "AUTOROTATE", AUTO_RTL: "AUTO_RTL", TURTLE: "TURTLE",
}
#: Modes this simulation flies; the others exist in ArduCopter but are refused here.
SIMULATED_MODES = frozenset({STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD,
                             BRAKE})
#: Modes whose heartbeat carries MAV_MODE_FLAG_GUIDED_ENABLED (GCS_MAVLINK_Copter::base_mode).
GUIDED_FLAG_MODES = frozenset({AUTO, RTL, LOITER, AVOID_ADSB, FOLLOW, GUIDED, CIRCLE, POSHOLD,
                               BRAKE, SMART_RTL})
#: Modes that need a position estimate (Mode::requires_GPS).
POSITION_MODES = frozenset({AUTO, GUIDED, LOITER, RTL, CIRCLE, POSHOLD, BRAKE, SMART_RTL,
                            FOLLOW, ZIGZAG, AUTO_RTL, AVOID_ADSB})
#: Modes that refuse arming (Mode::allows_arming false by default).
NOT_ARMABLE_MODES = frozenset({AUTO, RTL, LAND, BRAKE, SMART_RTL, AUTO_RTL, CIRCLE, FOLLOW,
                               AVOID_ADSB, AUTOROTATE, FLIP})
#: Modes with a user takeoff (Mode::has_user_takeoff); ALT_HOLD only when navigation by the
#: pilot is acceptable (NAV_TAKEOFF param3 != 0).
TAKEOFF_MODES = frozenset({GUIDED, LOITER, POSHOLD})
TAKEOFF_NO_NAV_MODES = frozenset({ALT_HOLD, SPORT, FLOWHOLD})


# ---------------------------------------------------------------------------------------------
# Parameters
INT8 = mavlink2.MAV_PARAM_TYPE_INT8
INT16 = mavlink2.MAV_PARAM_TYPE_INT16
INT32 = mavlink2.MAV_PARAM_TYPE_INT32
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32

_INT_RANGE = {INT8: (-128, 127), INT16: (-32768, 32767), INT32: (-(2 ** 31), 2 ** 31 - 1)}


@dataclass(frozen=True)
class ParamDef:
    """One parameter: name, MAVLink type, default value."""

    name: str
    ptype: int
    default: float


VEHICLE_PARAMS: tuple[ParamDef, ...] = (
    ParamDef("SYSID_THISMAV", INT16, 1),
    # the GCS whose heartbeats the GCS failsafe watches (4.7's name; older releases had
    # SYSID_MYGCS, which 4.7 no longer has)
    ParamDef("MAV_GCS_SYSID", INT16, 255),
    ParamDef("ARMING_CHECK", INT32, 1),
    ParamDef("DISARM_DELAY", INT8, 10),
    ParamDef("WPNAV_SPEED", REAL32, 1000.0),
    ParamDef("WPNAV_RADIUS", REAL32, 200.0),
    ParamDef("WPNAV_SPEED_UP", REAL32, 250.0),
    ParamDef("WPNAV_SPEED_DN", REAL32, 150.0),
    ParamDef("WPNAV_ACCEL", REAL32, 250.0),
    ParamDef("WPNAV_ACCEL_Z", REAL32, 100.0),
    # the horizontal position controller (AC_PosControl) and the attitude controller's input
    # time constant: the GUIDED moves' shaping, tracking and lag (sitl.vehicle_physics)
    ParamDef("PSC_JERK_XY", REAL32, 5.0),
    ParamDef("PSC_POSXY_P", REAL32, 1.0),
    ParamDef("PSC_VELXY_P", REAL32, 2.0),
    ParamDef("PSC_VELXY_I", REAL32, 1.0),
    ParamDef("PSC_VELXY_D", REAL32, 0.5),
    ParamDef("PSC_VELXY_IMAX", REAL32, 1000.0),
    ParamDef("PSC_VELXY_FLTE", REAL32, 5.0),
    ParamDef("PSC_VELXY_FLTD", REAL32, 5.0),
    ParamDef("ATC_INPUT_TC", REAL32, 0.15),
    ParamDef("PILOT_SPEED_UP", INT16, 250),
    ParamDef("PILOT_SPEED_DN", INT16, 0),
    ParamDef("LAND_SPEED", INT16, 50),
    ParamDef("LAND_SPEED_HIGH", INT16, 0),
    ParamDef("LAND_ALT_LOW", INT16, 1000),
    ParamDef("RTL_ALT", INT32, 1500),
    ParamDef("RTL_ALT_FINAL", INT32, 0),
    ParamDef("RTL_SPEED", INT16, 0),
    ParamDef("RTL_LOIT_TIME", INT32, 5000),
    ParamDef("RTL_CONE_SLOPE", REAL32, 3.0),
    ParamDef("GUID_TIMEOUT", REAL32, 3.0),
    ParamDef("FENCE_ENABLE", INT8, 0),
    ParamDef("FENCE_TYPE", INT8, 7),
    ParamDef("FENCE_ACTION", INT8, 1),
    ParamDef("FENCE_ALT_MAX", REAL32, 100.0),
    ParamDef("FENCE_RADIUS", REAL32, 150.0),
    ParamDef("FENCE_MARGIN", REAL32, 2.0),
    ParamDef("FENCE_TOTAL", INT8, 0),       # polygon points stored (none: no fence upload)
    # the fence and the GCS failsafe as the vehicle enforces them (sitl.vehicle_fence,
    # sitl.vehicle_failsafe); defaults measured on ArduCopter 4.7 SITL
    ParamDef("FENCE_ALT_MIN", REAL32, -10.0),
    ParamDef("FENCE_OPTIONS", INT16, 0),
    ParamDef("FENCE_AUTOENABLE", INT8, 0),
    ParamDef("AVOID_ENABLE", INT8, 3),
    ParamDef("FS_GCS_ENABLE", INT8, 0),     # GCS failsafe off, ArduCopter's default
    ParamDef("FS_GCS_TIMEOUT", REAL32, 5.0),
    ParamDef("FS_OPTIONS", INT32, 16),
    # the battery failsafe: stored and reported (``mavswarm agent --check`` reads it), not
    # simulated (the simulated battery never runs down); a voltage-and-current monitor is
    # fitted, both actions are ArduCopter's default "none"
    ParamDef("BATT_MONITOR", INT8, 4),
    ParamDef("BATT_FS_LOW_ACT", INT8, 0),
    ParamDef("BATT_FS_CRT_ACT", INT8, 0),
)

# ---------------------------------------------------------------------------------------------
# Stream groups (GCS_MAVLINK::all_stream_entries, reduced to the messages simulated here).
# The order is ArduPilot's streamRates[] order, so the parameter names line up.
STREAM_NAMES: tuple[str, ...] = ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION",
                                 "EXTRA1", "EXTRA2", "EXTRA3", "PARAMS", "ADSB")
STREAM_MESSAGES: dict[str, tuple[int, ...]] = {
    "RAW_SENS": (),
    # EXTENDED_SYS_STATE is not in ArduPilot's EXTENDED_STATUS list; it is added here so that a
    # client that configures only stream rates (MAVSDK) learns the landed state.
    # FENCE_STATUS is ArduPilot's too; it is sent only while the fence is enabled.
    "EXT_STAT": (mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT,
                 mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink2.MAVLINK_MSG_ID_FENCE_STATUS),
    "RC_CHAN": (),
    "RAW_CTRL": (),
    "POSITION": (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                 mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    "EXTRA1": (mavlink2.MAVLINK_MSG_ID_ATTITUDE,),
    "EXTRA2": (mavlink2.MAVLINK_MSG_ID_VFR_HUD,),
    "EXTRA3": (mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME,),
    "PARAMS": (),
    "ADSB": (),
}
MESSAGE_STREAM: dict[int, str] = {m: s for s, ms in STREAM_MESSAGES.items() for m in ms}

#: REQUEST_DATA_STREAM's req_stream_id -> stream name (GCS_MAVLINK::handle_request_data_stream)
DATA_STREAM_IDS: dict[int, str] = {
    mavlink2.MAV_DATA_STREAM_RAW_SENSORS: "RAW_SENS",
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: "EXT_STAT",
    mavlink2.MAV_DATA_STREAM_RC_CHANNELS: "RC_CHAN",
    mavlink2.MAV_DATA_STREAM_RAW_CONTROLLER: "RAW_CTRL",
    mavlink2.MAV_DATA_STREAM_POSITION: "POSITION",
    mavlink2.MAV_DATA_STREAM_EXTRA1: "EXTRA1",
    mavlink2.MAV_DATA_STREAM_EXTRA2: "EXTRA2",
    mavlink2.MAV_DATA_STREAM_EXTRA3: "EXTRA3",
}


def stream_param_name(style: str, port: int, stream: str) -> str:
    """Stream-rate parameter of ``stream`` on serial ``port``.

    ``"MAV"``: ArduPilot 4.7's ``MAVn_POSITION`` (n = port + 1); ``"SR"``: older ``SRn_POSITION``
    (n = port).
    """
    if style == "SR":
        return f"SR{port}_{stream}"
    return f"MAV{port + 1}_{stream}"


def coerce(ptype: int, value: float) -> float:
    """A value as a parameter of type ``ptype`` would store it."""
    if ptype in _INT_RANGE:
        lo, hi = _INT_RANGE[ptype]
        return float(min(max(round(value), lo), hi))
    return float(value)


def stream_interval_s(rate_hz: float) -> float:
    """Interval in s of a stream rate in Hz, as GCS_MAVLINK::get_interval_for_stream (0 = off)."""
    rate = int(rate_hz)
    if rate <= 0:
        return 0.0
    return min(1000 // rate, 60000) / 1000.0


# ---------------------------------------------------------------------------------------------
# The store
class Params:
    """Parameters by name: value (as its type stores it), MAVLink type, index order.

    ``streams`` names the stream-rate parameters: name -> (port, stream group).
    """

    def __init__(self) -> None:
        self.values: dict[str, float] = {}
        self.types: dict[str, int] = {}
        self.order: list[str] = []
        self.streams: dict[str, tuple[int, str]] = {}

    def add(self, name: str, ptype: int, value: float) -> None:
        """A new parameter, last in index order."""
        self.values[name] = float(value)
        self.types[name] = ptype
        self.order.append(name)

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __len__(self) -> int:
        return len(self.values)

    def get(self, name: str, default: float) -> float:
        """The value of ``name``, or ``default`` if there is no such parameter."""
        return self.values.get(name, default)

    def store(self, name: str, value: float) -> float:
        """Set ``name`` to ``value`` as its type stores it; the value stored."""
        v = self.values[name] = coerce(self.types[name], value)
        return v

    def lookup(self, index: int, name: str) -> str | None:
        """The parameter a PARAM_REQUEST_READ asks for: by ``index`` if >= 0, else by
        ``name``; None if there is none."""
        if index >= 0:
            return self.order[index] if index < len(self.order) else None
        return name if name in self.values else None

    def wire_value(self, name: str) -> float:
        """The value as PARAM_VALUE carries it (ArduPilot: the number as a float)."""
        return self.values[name]

    def value_message(self, mav: Any, name: str) -> Any:
        """PARAM_VALUE of ``name``, encoded with ``mav``."""
        return mav.param_value_encode(name.encode(), self.wire_value(name), self.types[name],
                                      len(self.order), self.order.index(name))


def copter_params(sysid: int, ports: int, style: str, values: Mapping[str, float]) -> Params:
    """An ArduCopter's parameters: :data:`VEHICLE_PARAMS`, each port's stream rates (and, in
    ``"MAV"`` style, ``MAVn_OPTIONS``), then ``values`` (ValueError for an unknown name or a
    SYSID_THISMAV outside 1..255)."""
    p = Params()
    for d in VEHICLE_PARAMS:
        p.add(d.name, d.ptype, d.default)
    p.values["SYSID_THISMAV"] = float(sysid)
    for i in range(ports):
        for stream in STREAM_NAMES:
            name = stream_param_name(style, i, stream)
            p.add(name, INT16, 0)
            p.streams[name] = (i, stream)
        if style == "MAV":
            # GCS_MAVLINK's options (bit 0: no signing on this link), read at key load
            p.add(f"MAV{i + 1}_OPTIONS", INT16, 0)
    for name, value in values.items():
        if name not in p:
            raise ValueError(f"unknown parameter {name!r} in VehicleConfig.params")
        p.store(name, value)
    if not 1 <= p["SYSID_THISMAV"] <= 255:
        raise ValueError("SYSID_THISMAV must be 1..255")
    return p
