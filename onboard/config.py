"""The agent's configuration file (TOML), read and checked completely before anything connects.

A bad file fails with :class:`ConfigError` naming the file, the key and what was expected.
Positions are metres east/north of the swarm's shared geodetic ``origin`` (docs/design.md,
"Frames and the shared origin"); times are seconds; gains are dB above the receiving radio's noise
floor (``onboard.rssi``).  ``onboard/examples/agent.toml`` has every key with its default.

Only ``id`` and ``[origin]`` are required::

    id = 2                       # the agent's id (the paper's i); Floodmin compares ids
    sysid = 2                    # its autopilot's MAVLink system id (default: id)
    seed = 2                     # seed of the SPSA perturbations (default: id)
    mission_start = 1765000000.0 # Unix s, or a TOML date-time with offset; period k starts
                                 # at mission_start + k P on the autopilots' SYSTEM_TIME clock

    [origin]                     # the swarm's shared geodetic origin
    lat = 49.2574
    lon = -123.2432
    alt = 80.0

    [flight]
    altitude_m = 20.0            # deployment altitude above home
    start = [30.0, 0.0]          # where to fly after takeoff (default: where it took off)
    takeoff = true               # false: the vehicle is already flying
    fixed = false                # true: a base station (no autopilot; at start; own clock)

    [workspace]                  # convex polygon (east, north); default: unbounded
    polygon = [[-50, -50], [250, -50], [250, 150], [-50, 150]]

    [radios]                     # one entry per --radio, in the order given on the command line
    neighbours = [1, 3]          # the neighbour id each radio links to
    sysids = [1, 3]              # their autopilots' system ids (default: the neighbour ids)
    heartbeat_hz = 4.0           # HEARTBEAT rate on each radio while measuring (SiK reports
                                 # once per heartbeat)
    idle_heartbeat_hz = 1.0      # the rate otherwise

    [timing]                     # onboard.agent.PeriodTiming
    flood_s = 2.0
    move_s = 6.5
    dwell_s = 6.0
    pairs = 1                    # perturbation pairs per period, estimates averaged
                                 # (0: none; rate mode with plan_s only)
    plan_s = 0.0                 # rate mode: time to report x_hat and receive the plan

    [algorithm]                  # onboard.agent.AlgorithmParams; gamma/eps: a number or a table
    kappa_1 = 2.0                # of onboard.spsa.StepSchedule fields
    h_1 = 1.0
    penalty = "hinge"            # "printed", "hinge" or "softplus"
    gamma = {kind = "paper", a = 0.05, b = 0.1, c = 0.01}
    eps = 5.0
    floodmin_team = [2, 3]       # robots that serve events: a flood whose ids cover them is
    floodmin_lost_periods = 2    # complete; one absent this many periods is presumed lost
    guard = false                # connectivity guard: a link below guard_db is not lengthened
    guard_db = -1.0              # (default: h_1 - 2 dB)

    [filter]                     # onboard.rssi.FilterParams
    [safety]
    max_step_m = 20.0
    min_separation_m = 5.0

    [failsafe]
    heartbeat_timeout_s = 3.0
    link_timeout_s = 12.0

    [autopilot]
    backend = "mavlink"          # "mavlink" (pymavlink, ArduPilot) or "mavsdk" (PX4 style)
    # the autopilot's own fence and failsafe, set and read back before arming
    # (onboard.preflight; names per autopilot):
    preflight = false            # default: true for PX4 ("mavsdk"), false for ArduPilot
                                 # (either backend)
    fence = true                 # the workspace as the autopilot's inclusion geofence
    fence_margin_m = 10.0        # ... widened by this beyond the agent's own
    fence_action = "rtl"         # PX4 GF_ACTION: "warn", "hold", "rtl", "land"; ArduPilot
                                 # FENCE_ACTION: those and "smart_rtl", "smart_rtl_or_land"
    fence_alt_max_m = 100.0      # ArduPilot FENCE_ALT_MAX (above altitude_m + the margin)
    fence_avoid_margin_m = 2.0   # ArduPilot FENCE_MARGIN (less than fence_margin_m)
    gcs_loss_s = 5.0             # ArduPilot FS_GCS_TIMEOUT: no agent heartbeat this long
    gcs_loss_action = "rtl"      # ArduPilot FS_GCS_ENABLE: "rtl", "smart_rtl",
                                 # "smart_rtl_or_land", "land", "land_start", "hold"
    offboard_loss_s = 1.0        # PX4 COM_OF_LOSS_T
    offboard_loss_action = "hold"  # PX4 COM_OBL_RC_ACT: "hold", "rtl", "land"

    [rates]                      # rate mode (Section V, onboard.agent.RateMode); needs
                                 # timing.plan_s > 0 and --events (the ground station link)
    demand = {1 = 1.0}           # this node's a_i per flow destination id (rate units)
    bytes_per_unit = 100.0       # payload bytes per second per rate unit (onboard.dataplane)
    body_bytes = 100             # payload per DATA packet
    rto_s = 1.0                  # per-hop retransmission timeout
    max_tries = 6                # transmissions per hop before the packet tries another hop
    xhat_retry_s = 0.5           # XHAT re-sent until the PLAN comes
    on_ground_loss = "hold"      # no plan for ground_loss_periods periods: "hold", or
    ground_loss_periods = 2      # "connectivity" (Algorithm 1 on its own; needs pairs >= 1)

    [clock]                      # the period clock over the radios (onboard.timesync)
    reference = 1                # the node the swarm's clock follows (absent: every agent
                                 # on its own time source, e.g. all on GPS)
    interval_s = 2.0             # TIMESYNC exchange per radio link
    timeout_s = 8.0              # a neighbour unheard this long is no parent
    step_s = 0.25                # errors above this are stepped (between periods), below
    slew = 0.01                  # slewed at most this many seconds per second
    sync_wait_s = 60.0           # a robot waits this long for its first sync before periods

    [signing]                    # MAVLink 2 signing (onboard.signing); absent: unsigned
    key_file = "swarm.key"       # from `mavswarm keygen`; relative to this file; mode 0600
    autopilot = false            # sign the autopilot link too (the autopilot has the key)

Radio port names inside the agent (and in its tlog names) are ``radio<neighbour id>``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from onboard import spsa
from onboard.agent import (
    GROUND_LOSS_MODES,
    AgentConfig,
    AlgorithmParams,
    PeriodTiming,
    RateMode,
)
from onboard.autopilot import BACKENDS
from onboard.dataplane import DataParams
from onboard.geo import Geodetic
from onboard.keyfile import load_key
from onboard.preflight import (
    ARDUPILOT_FENCE_ACTIONS,
    FENCE_ACTIONS,
    GCS_LOSS_ACTIONS,
    OFFBOARD_LOSS_ACTIONS,
    AutopilotSafety,
    preflight_on,
)
from onboard.rssi import FilterParams
from onboard.signing import SigningKeyError
from onboard.timesync import ClockParams

_TOP = {"signing", "id", "sysid", "seed", "mission_start", "origin", "flight", "workspace",
        "radios",
        "timing", "algorithm", "filter", "safety", "failsafe", "autopilot", "rates",
        "clock"}


class ConfigError(ValueError):
    """A configuration file that cannot be used (an agent's or the ground station's, a planner
    configuration, a plan, a scenario): which file, which key, what was expected."""

    def __init__(self, source: str, key: str, expected: str) -> None:
        super().__init__(f"{source}: {key}: {expected}")
        self.source, self.key, self.expected = source, key, expected


@dataclass(frozen=True)
class AgentFile:
    """A loaded configuration: the core's config plus what the runtime needs."""

    config: AgentConfig
    backend: str
    #: agent port name of each --radio, in command-line order
    radio_ports: tuple[str, ...]
    source: str
    #: what the agent sets on the autopilot before arming (``onboard.preflight``)
    safety: AutopilotSafety = field(default_factory=AutopilotSafety)

    @property
    def ardupilot_safety(self) -> AutopilotSafety | None:
        """What the pymavlink backend sets on ArduPilot before arming (None: nothing, the
        default until ``[autopilot] preflight = true``)."""
        return self.safety if self.backend == "mavlink" and \
            preflight_on(self.safety, self.backend) else None


def radio_port_name(neighbour: int) -> str:
    """The agent's port name for the radio that links to ``neighbour``."""
    return f"radio{neighbour}"


def _finite(v: Any) -> float | None:
    """``v`` as a finite float; None for anything else (NaN, inf, a bool, an int too large)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


def short_repr(v: Any) -> str:
    """``repr(v)`` short enough for an error message."""
    try:
        r = repr(v)
    except ValueError:   # an int with more digits than str() allows
        return f"an integer of {v.bit_length()} bits"
    return r if len(r) <= 60 else r[:57] + "..."


class Reader:
    """Checks the values of one parsed configuration file (TOML or JSON) for every reader of
    the project's files (the agent's, the planner's, the ground station's, the scenarios);
    each failure is a :class:`ConfigError` naming the file and the key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, key: str, expected: str) -> ConfigError:
        """The error for ``key`` of this file."""
        return ConfigError(self.source, key, expected)

    def keys(self, d: Any, name: str, allowed: set[str] | None = None) -> dict[str, Any]:
        """``d`` if it is a table with only ``allowed`` keys (any keys if None); ``name`` is
        its key, "" for the whole file."""
        if not isinstance(d, dict):
            raise self.err(name, f"expected a table, got {type(d).__name__}")
        unknown = set(d) - allowed if allowed is not None else set()
        if unknown:
            key = sorted(unknown)[0]
            raise self.err(f"{name}.{key}" if name else key,
                           f"unknown key (expected one of {sorted(allowed)})")
        return d

    def table(self, d: dict[str, Any], key: str, allowed: set[str] | None = None
              ) -> dict[str, Any]:
        """The table ``d[key]`` (empty if absent), checked as :meth:`keys` does."""
        return self.keys(d.get(key, {}), key, allowed)

    def finite(self, v: Any, name: str, lo: float = -math.inf, hi: float = math.inf,
               positive: bool = False) -> float:
        """``v`` as a finite float in [lo, hi] (and > 0 if ``positive``)."""
        f = _finite(v)
        if f is None:
            raise self.err(name, f"expected a finite number, got {short_repr(v)}")
        if positive and not f > 0:
            raise self.err(name, f"expected a positive number, got {f!r}")
        if not lo <= f <= hi:
            raise self.err(name, f"expected a number >= {lo:g}, got {f!r}" if hi == math.inf
                           else f"expected a number in [{lo:g}, {hi:g}], got {f!r}")
        return f

    def whole(self, v: Any, name: str, lo: int = 0, hi: int | None = None) -> int:
        """``v`` as an integer in [lo, hi] (no upper bound if ``hi`` is None)."""
        if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None
                                                                       and v > hi):
            raise self.err(name, f"expected an integer >= {lo}, got {short_repr(v)}"
                           if hi is None else
                           f"expected an integer in [{lo}, {hi}], got {short_repr(v)}")
        return v

    def number(self, d: dict[str, Any], key: str, name: str, default: float | None = None,
               lo: float = -math.inf, hi: float = math.inf, positive: bool = False) -> float:
        """``d[key]`` checked as :meth:`finite` does; ``default`` if absent (required if
        None)."""
        if key not in d:
            if default is None:
                raise self.err(name, "required")
            return default
        return self.finite(d[key], name, lo, hi, positive)

    def integer(self, d: dict[str, Any], key: str, name: str, default: int | None = None,
                lo: int = 0, hi: int | None = None) -> int:
        """``d[key]`` checked as :meth:`whole` does; ``default`` if absent (required if
        None)."""
        if key not in d:
            if default is None:
                raise self.err(name, "required")
            return default
        return self.whole(d[key], name, lo, hi)

    def choice(self, d: dict[str, Any], key: str, name: str, options: tuple[str, ...],
               default: str) -> str:
        """``d[key]``, one of ``options``; ``default`` if absent."""
        v = d.get(key, default)
        if v not in options:
            raise self.err(name, f"expected one of {list(options)}, got {v!r}")
        return v

    def point(self, v: Any, name: str) -> tuple[float, float]:
        """``v`` as a finite ``[east, north]`` pair."""
        xy = [_finite(x) for x in v] if isinstance(v, list) and len(v) == 2 else [None]
        if None in xy:
            raise self.err(name, f"expected [east, north] in metres, got {short_repr(v)}")
        return xy[0], xy[1]


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's document; :class:`ConfigError` (key ``<file>``) if it cannot be read as
    UTF-8 TOML."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(p), "<file>", "no such file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(str(p), "<file>", f"not UTF-8 text: {e.reason} at byte "
                          f"{e.start}") from None
    except OSError as e:
        raise ConfigError(str(p), "<file>", f"cannot read: {e.strerror or e}") from None
    try:
        return tomllib.loads(text)
    except (ValueError, RecursionError) as e:   # TOMLDecodeError, or an int too long to read
        raise ConfigError(str(p), "<file>", f"not TOML: {e}") from None


def _convex(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool(np.all(cross > 1e-9) or np.all(cross < -1e-9))


def _inside(poly: np.ndarray, p: tuple[float, float]) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    rel = np.asarray(p) - poly
    cross = e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0]
    return bool(np.all(cross >= -1e-9) or np.all(cross <= 1e-9))


def parse_agent_config(data: dict[str, Any], source: str = "<config>") -> AgentFile:
    """An :class:`AgentFile` from a parsed TOML document; :class:`ConfigError` if unusable."""
    r = Reader(source)
    unknown = set(data) - _TOP
    if unknown:
        raise r.err(sorted(unknown)[0], f"unknown key (expected one of {sorted(_TOP)})")
    aid = r.integer(data, "id", "id", lo=0, hi=255)
    sysid = r.integer(data, "sysid", "sysid", aid, lo=1, hi=255)
    seed = r.integer(data, "seed", "seed", aid, lo=0, hi=2**31)
    mission_start = 0.0
    if "mission_start" in data:
        v = data["mission_start"]
        if isinstance(v, datetime):
            if v.tzinfo is None:
                raise r.err("mission_start", "a date-time needs a UTC offset (e.g. ...Z)")
            mission_start = v.timestamp()
        else:
            mission_start = r.number(data, "mission_start", "mission_start", lo=0.0)

    if "origin" not in data:
        raise r.err("origin", "required table with lat, lon, alt")
    o = r.table(data, "origin", {"lat", "lon", "alt"})
    origin = Geodetic(r.number(o, "lat", "origin.lat", lo=-90, hi=90),
                      r.number(o, "lon", "origin.lon", lo=-180, hi=180),
                      r.number(o, "alt", "origin.alt", 0.0))

    f = r.table(data, "flight", {"altitude_m", "start", "takeoff", "fixed"})
    altitude = r.number(f, "altitude_m", "flight.altitude_m", 20.0, lo=1.0, hi=1000.0)
    start = r.point(f["start"], "flight.start") if "start" in f else None
    takeoff = f.get("takeoff", True)
    if not isinstance(takeoff, bool):
        raise r.err("flight.takeoff", f"expected true or false, got {takeoff!r}")
    fixed = f.get("fixed", False)
    if not isinstance(fixed, bool):
        raise r.err("flight.fixed", f"expected true or false, got {fixed!r}")
    if fixed and start is None:
        raise r.err("flight.start", "a fixed node (flight.fixed) needs its position here")

    w = r.table(data, "workspace", {"polygon"})
    workspace = None
    if "polygon" in w:
        pts = w["polygon"]
        if not isinstance(pts, list) or len(pts) < 3:
            raise r.err("workspace.polygon", "expected at least 3 [east, north] points")
        workspace = np.array([r.point(p, f"workspace.polygon[{i}]")
                              for i, p in enumerate(pts)])
        if not _convex(workspace):
            raise r.err("workspace.polygon", "expected a convex polygon (the safety filter's "
                                             "fence is its half-planes)")
        if start is not None and not _inside(workspace, start):
            raise r.err("flight.start", f"{list(start)} lies outside workspace.polygon")

    rd = r.table(data, "radios", {"neighbours", "sysids", "heartbeat_hz", "idle_heartbeat_hz"})
    nbs = rd.get("neighbours", [])
    if not isinstance(nbs, list) or not all(isinstance(x, int) and not isinstance(x, bool)
                                            and 0 <= x <= 255 for x in nbs):
        raise r.err("radios.neighbours", f"expected a list of neighbour ids, got {nbs!r}")
    if len(set(nbs)) != len(nbs):
        raise r.err("radios.neighbours", f"a neighbour appears twice in {nbs}: one radio per "
                                         f"neighbour link")
    if aid in nbs:
        raise r.err("radios.neighbours", f"contains the agent's own id {aid}")
    sysids = rd.get("sysids", list(nbs))
    if not isinstance(sysids, list) or len(sysids) != len(nbs) or not all(
            isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= 255 for x in sysids):
        raise r.err("radios.sysids", f"expected {len(nbs)} system ids (one per neighbour), "
                                     f"got {sysids!r}")
    hb_hz = r.number(rd, "heartbeat_hz", "radios.heartbeat_hz", 4.0, lo=0.1, hi=50.0)
    idle_hz = r.number(rd, "idle_heartbeat_hz", "radios.idle_heartbeat_hz", 1.0, lo=0.1,
                       hi=50.0)
    ports = tuple(radio_port_name(n) for n in nbs)

    t = r.table(data, "timing", {f.name for f in fields(PeriodTiming)})
    tk = {f.name: (r.integer(t, f.name, f"timing.{f.name}", f.default, lo=0, hi=20)
                   if f.name == "pairs" else
                   r.number(t, f.name, f"timing.{f.name}", f.default, lo=0.0, hi=3600.0)
                   if f.name in ("plan_s", "dwell_s") else
                   r.number(t, f.name, f"timing.{f.name}", f.default, positive=True))
          for f in fields(PeriodTiming)}
    if tk["pairs"] > 0 and tk["dwell_s"] <= 0:
        # a dwell is where the RSSI is measured; without perturbation pairs there is none
        raise r.err("timing.dwell_s", f"expected a positive number with perturbation pairs "
                                      f"(0 only with pairs = 0), got {tk['dwell_s']!r}")
    try:
        timing = PeriodTiming(**tk)
    except ValueError as e:
        raise r.err("timing", str(e)) from None

    alg_d = r.table(data, "algorithm", {f.name for f in fields(AlgorithmParams)})
    base = AlgorithmParams()
    kw: dict[str, Any] = {}
    for key in ("kappa_1", "h_1", "softness_db"):
        kw[key] = r.number(alg_d, key, f"algorithm.{key}", getattr(base, key))
    kw["floodmin_rounds"] = r.integer(alg_d, "floodmin_rounds", "algorithm.floodmin_rounds",
                                      base.floodmin_rounds, lo=1, hi=255)
    kw["floodmin_copies"] = r.integer(alg_d, "floodmin_copies", "algorithm.floodmin_copies",
                                      base.floodmin_copies, lo=1, hi=3)
    kw["floodmin_lost_periods"] = r.integer(alg_d, "floodmin_lost_periods",
                                            "algorithm.floodmin_lost_periods",
                                            base.floodmin_lost_periods, lo=0, hi=1000)
    if "floodmin_diameter" in alg_d:
        # a reach beyond the rounds can never be certified: no period would complete
        kw["floodmin_diameter"] = r.integer(alg_d, "floodmin_diameter",
                                            "algorithm.floodmin_diameter", 1, lo=1,
                                            hi=kw["floodmin_rounds"])
    if "floodmin_team" in alg_d:
        team = alg_d["floodmin_team"]
        if not isinstance(team, list) or not team or not all(
                isinstance(i, int) and not isinstance(i, bool) and 1 <= i <= 255 for i in team):
            raise r.err("algorithm.floodmin_team",
                        f"expected a list of vehicle ids in [1, 255], got {team!r}")
        kw["floodmin_team"] = tuple(team)
    for key, choices in (("penalty", spsa.PENALTIES), ("cost", tuple(spsa.COSTS))):
        v = alg_d.get(key, getattr(base, key))
        if v not in choices:
            raise r.err(f"algorithm.{key}", f"expected one of {list(choices)}, got {v!r}")
        kw[key] = v
    for key in ("gamma", "eps"):
        if key in alg_d:
            v = alg_d[key]
            try:
                if isinstance(v, bool) or not isinstance(v, int | float | dict):
                    raise ValueError(f"expected a number or a table, got {v!r}")
                kw[key] = spsa.StepSchedule.from_config(v)
                kw[key](0)
            except (TypeError, ValueError) as e:
                raise r.err(f"algorithm.{key}", str(e)) from None
    g = alg_d.get("guard", base.guard)
    if not isinstance(g, bool):
        raise r.err("algorithm.guard", f"expected true or false, got {g!r}")
    kw["guard"] = g
    if "guard_db" in alg_d:
        kw["guard_db"] = r.number(alg_d, "guard_db", "algorithm.guard_db", kw["h_1"])
    algorithm = AlgorithmParams(**kw)

    fd = r.table(data, "filter", {f.name for f in fields(FilterParams)})
    fp: dict[str, Any] = {}
    for fl in fields(FilterParams):
        if fl.name == "reinit_after":
            fp[fl.name] = r.integer(fd, fl.name, f"filter.{fl.name}", fl.default, lo=1,
                                   hi=2**31)
        else:
            fp[fl.name] = r.number(fd, fl.name, f"filter.{fl.name}", fl.default, lo=0.0)
    filt = FilterParams(**fp)

    s = r.table(data, "safety", {"max_step_m", "min_separation_m"})
    max_step = r.number(s, "max_step_m", "safety.max_step_m", 20.0, positive=True)
    min_sep = r.number(s, "min_separation_m", "safety.min_separation_m", 5.0, lo=0.0)

    fs = r.table(data, "failsafe", {"heartbeat_timeout_s", "link_timeout_s"})
    hb_to = r.number(fs, "heartbeat_timeout_s", "failsafe.heartbeat_timeout_s", 3.0,
                     positive=True)
    link_to = r.number(fs, "link_timeout_s", "failsafe.link_timeout_s", 12.0, positive=True)

    sg = r.table(data, "signing", {"key_file", "autopilot"})
    key = None
    if "key_file" in sg:
        kf = sg["key_file"]
        if not isinstance(kf, str) or not kf:
            raise r.err("signing.key_file", f"expected a file name, got {kf!r}")
        kp = Path(kf)
        if not kp.is_absolute() and source not in ("<config>", ""):
            kp = Path(source).parent / kp
        try:
            key = load_key(kp)
        except SigningKeyError as e:
            raise r.err("signing.key_file", str(e)) from None
    sign_ap = sg.get("autopilot", False)
    if not isinstance(sign_ap, bool):
        raise r.err("signing.autopilot", f"expected true or false, got {sign_ap!r}")
    if sign_ap and key is None:
        raise r.err("signing.autopilot", "needs signing.key_file")

    rates = None
    if "rates" in data:
        rt = r.table(data, "rates", {"demand", "bytes_per_unit", "body_bytes", "rto_s",
                                     "max_tries", "xhat_retry_s", "on_ground_loss",
                                     "ground_loss_periods"})
        dem = rt.get("demand", {})
        if not isinstance(dem, dict):
            raise r.err("rates.demand", f"expected a table {{dest id = a_i}}, got {dem!r}")
        demand: dict[int, float] = {}
        for k in dem:
            try:
                dest = int(k)
            except ValueError:
                raise r.err(f"rates.demand.{k}", "expected a node id as key") from None
            if dest == aid or not 0 <= dest <= 255:
                raise r.err(f"rates.demand.{k}", "a flow destination other than this agent")
            demand[dest] = r.number(dem, k, f"rates.demand.{k}", lo=0.0, hi=1e4)
        dp = DataParams()
        try:
            data_params = DataParams(
                bytes_per_unit=r.number(rt, "bytes_per_unit", "rates.bytes_per_unit",
                                        dp.bytes_per_unit, positive=True),
                body_bytes=r.integer(rt, "body_bytes", "rates.body_bytes", dp.body_bytes,
                                     lo=1, hi=255),
                rto_s=r.number(rt, "rto_s", "rates.rto_s", dp.rto_s, positive=True),
                max_tries=r.integer(rt, "max_tries", "rates.max_tries", dp.max_tries, lo=1,
                                    hi=100))
        except ValueError as e:
            raise r.err("rates", str(e)) from None
        mode = rt.get("on_ground_loss", "hold")
        if mode not in GROUND_LOSS_MODES:
            raise r.err("rates.on_ground_loss", f"expected one of {list(GROUND_LOSS_MODES)}, "
                                                f"got {mode!r}")
        rates = RateMode(demand=demand, data=data_params,
                         xhat_retry_s=r.number(rt, "xhat_retry_s", "rates.xhat_retry_s", 0.5,
                                               positive=True),
                         on_ground_loss=mode,
                         ground_loss_periods=r.integer(rt, "ground_loss_periods",
                                                       "rates.ground_loss_periods", 2, lo=1,
                                                       hi=1000))
        if timing.plan_s <= 0:
            raise r.err("timing.plan_s", "rate mode ([rates]) needs a plan phase: plan_s > 0")
        if mode == "connectivity" and timing.pairs < 1:
            raise r.err("rates.on_ground_loss", "\"connectivity\" needs perturbation pairs "
                                                "(timing.pairs >= 1)")

    ck = r.table(data, "clock", {f.name for f in fields(ClockParams)})
    ref = ck.get("reference")
    if ref is not None:
        ref = r.integer(ck, "reference", "clock.reference", lo=0, hi=255)
    clock_kw = {f.name: r.number(ck, f.name, f"clock.{f.name}", f.default, positive=True)
                for f in fields(ClockParams) if f.name != "reference"}
    try:
        clock = ClockParams(reference=ref, **clock_kw)
    except ValueError as e:
        raise r.err("clock", str(e)) from None

    ap = r.table(data, "autopilot", {"backend", *(f.name for f in fields(AutopilotSafety))})
    backend = ap.get("backend", "mavlink")
    if backend not in BACKENDS:
        raise r.err("autopilot.backend", f"expected one of {list(BACKENDS)}, got {backend!r}")
    sd = AutopilotSafety()
    flags = {}
    for name in ("preflight", "fence"):
        flags[name] = ap.get(name, getattr(sd, name))
        if flags[name] is not None and not isinstance(flags[name], bool):
            raise r.err(f"autopilot.{name}", f"expected true or false, got "
                                             f"{short_repr(flags[name])}")
    # the action names are the autopilot's own: ArduPilot's on the pymavlink backend, PX4's
    # on MAVSDK (which sets them on PX4 only)
    ap_name = "ArduPilot FENCE_ACTION" if backend == "mavlink" else "PX4 GF_ACTION"
    for name, names in (("fence_action", ARDUPILOT_FENCE_ACTIONS if backend == "mavlink"
                         else FENCE_ACTIONS),
                        ("gcs_loss_action", GCS_LOSS_ACTIONS),
                        ("offboard_loss_action", OFFBOARD_LOSS_ACTIONS)):
        v = ap.get(name, getattr(sd, name))
        if v not in names:
            what = f" ({ap_name})" if name == "fence_action" else ""
            raise r.err(f"autopilot.{name}", f"expected one of {list(names)}{what}, got "
                                             f"{short_repr(v)}")
    margin = r.number(ap, "fence_margin_m", "autopilot.fence_margin_m", sd.fence_margin_m,
                      lo=0.0, hi=1000.0)
    avoid = r.number(ap, "fence_avoid_margin_m", "autopilot.fence_avoid_margin_m",
                     sd.fence_avoid_margin_m, lo=0.0, hi=100.0)
    alt_max = r.number(ap, "fence_alt_max_m", "autopilot.fence_alt_max_m", sd.fence_alt_max_m,
                       lo=10.0, hi=1000.0)
    safety = AutopilotSafety(
        preflight=flags["preflight"], fence=flags["fence"], fence_margin_m=margin,
        fence_action=ap.get("fence_action", sd.fence_action),
        fence_alt_max_m=alt_max, fence_avoid_margin_m=avoid,
        gcs_loss_s=r.number(ap, "gcs_loss_s", "autopilot.gcs_loss_s", sd.gcs_loss_s, lo=2.0,
                            hi=120.0),
        gcs_loss_action=ap.get("gcs_loss_action", sd.gcs_loss_action),
        offboard_loss_s=r.number(ap, "offboard_loss_s", "autopilot.offboard_loss_s",
                                 sd.offboard_loss_s, lo=0.1, hi=60.0),
        offboard_loss_action=ap.get("offboard_loss_action", sd.offboard_loss_action))
    if backend == "mavlink" and preflight_on(safety, backend) and safety.fence:
        # setpoints stay in the workspace; ArduCopter's avoidance stops FENCE_MARGIN short of
        # the fence and it ignores targets beyond it: the workspace's edge must be clear of both
        if not avoid < margin:
            raise r.err("autopilot.fence_avoid_margin_m",
                        f"less than fence_margin_m ({margin:g}): ArduCopter stops "
                        f"FENCE_MARGIN short of the fence, inside the agent's workspace")
        if not alt_max > altitude + avoid:
            raise r.err("autopilot.fence_alt_max_m",
                        f"above flight.altitude_m + fence_avoid_margin_m "
                        f"({altitude + avoid:g} m)")

    cfg = AgentConfig(
        id=aid, sysid=sysid, origin=origin, radios=dict(zip(ports, nbs, strict=True)),
        neighbour_sysids=dict(zip(nbs, sysids, strict=True)), altitude_m=altitude,
        start=start, workspace=workspace, max_step_m=max_step, min_separation_m=min_sep,
        timing=timing, algorithm=algorithm, filter=filt, mission_start_unix=mission_start,
        radio_heartbeat_hz=hb_hz, radio_idle_heartbeat_hz=idle_hz, heartbeat_timeout_s=hb_to,
        link_timeout_s=link_to,
        takeoff=takeoff and not fixed, seed=seed, signing_key=key, sign_autopilot=sign_ap,
        fixed=fixed, rates=rates, clock=clock)
    return AgentFile(cfg, backend, ports, source, safety)


def load_agent_config(path: str | Path) -> AgentFile:
    """Read and check an agent configuration file."""
    return parse_agent_config(read_toml(path), str(path))


def _schedule_doc(s: spsa.StepSchedule) -> float | dict[str, Any]:
    if s.kind == "constant":
        return s.a
    return {f.name: getattr(s, f.name) for f in fields(s)}


def agent_document(cfg: AgentConfig, backend: str = "mavlink", key_file: str | None = None,
                   safety: AutopilotSafety | None = None) -> dict[str, Any]:
    """The TOML document that :func:`parse_agent_config` reads back as ``cfg``.

    What a file cannot say is an error, not a silent loss: a signing key goes by its file
    (``key_file``, written beside the document by the caller), rate-mode data-plane settings
    outside the file's keys must be their defaults.  Radios are listed in ``cfg.radios``'s
    order, which is the order their ``--radio`` ports must be given in.  ``safety``: the
    ``[autopilot]`` keys of the autopilot's own fence and failsafe (none: the defaults).
    """
    if cfg.signing_key is not None and key_file is None:
        raise ValueError("a signed agent's document needs the key's file (key_file)")
    doc: dict[str, Any] = {"id": cfg.id, "sysid": cfg.sysid, "seed": cfg.seed}
    if cfg.mission_start_unix:
        doc["mission_start"] = cfg.mission_start_unix
    doc["origin"] = {"lat": cfg.origin.lat, "lon": cfg.origin.lon, "alt": cfg.origin.alt}
    flight: dict[str, Any] = {"altitude_m": cfg.altitude_m, "takeoff": cfg.takeoff,
                              "fixed": cfg.fixed}
    if cfg.start is not None:
        flight["start"] = [float(cfg.start[0]), float(cfg.start[1])]
    doc["flight"] = flight
    if cfg.workspace is not None:
        doc["workspace"] = {"polygon": [[float(e), float(n)] for e, n in cfg.workspace]}
    nbs = list(cfg.radios.values())
    doc["radios"] = {"neighbours": nbs,
                     "sysids": [cfg.neighbour_sysids.get(n, n) for n in nbs],
                     "heartbeat_hz": cfg.radio_heartbeat_hz,
                     "idle_heartbeat_hz": cfg.radio_idle_heartbeat_hz}
    doc["timing"] = {f.name: getattr(cfg.timing, f.name) for f in fields(cfg.timing)}
    a = cfg.algorithm
    alg: dict[str, Any] = {k: getattr(a, k) for k in (
        "kappa_1", "h_1", "penalty", "softness_db", "cost", "floodmin_rounds",
        "floodmin_copies", "floodmin_lost_periods", "guard")}
    alg["gamma"], alg["eps"] = _schedule_doc(a.gamma), _schedule_doc(a.eps)
    for k in ("floodmin_diameter", "guard_db"):
        if getattr(a, k) is not None:
            alg[k] = getattr(a, k)
    if a.floodmin_team is not None:
        alg["floodmin_team"] = list(a.floodmin_team)
    doc["algorithm"] = alg
    doc["filter"] = {f.name: getattr(cfg.filter, f.name) for f in fields(cfg.filter)}
    doc["safety"] = {"max_step_m": cfg.max_step_m, "min_separation_m": cfg.min_separation_m}
    doc["failsafe"] = {"heartbeat_timeout_s": cfg.heartbeat_timeout_s,
                       "link_timeout_s": cfg.link_timeout_s}
    doc["autopilot"] = {"backend": backend}
    if safety is not None:
        doc["autopilot"].update({f.name: getattr(safety, f.name) for f in fields(safety)
                                 if getattr(safety, f.name) is not None})
    ck = {f.name: getattr(cfg.clock, f.name) for f in fields(cfg.clock)}
    if ck["reference"] is None:
        del ck["reference"]
    doc["clock"] = ck
    if key_file is not None:
        doc["signing"] = {"key_file": key_file, "autopilot": cfg.sign_autopilot}
    if cfg.rates is not None:
        rm, dp, base = cfg.rates, cfg.rates.data, DataParams()
        odd = [k for k in ("ack_delay_s", "window", "max_queue")
               if getattr(dp, k) != getattr(base, k)]
        if odd or rm.ground_heartbeat_hz != RateMode().ground_heartbeat_hz:
            raise ValueError(f"rate mode settings no agent file can hold: "
                             f"{odd or ['ground_heartbeat_hz']}")
        doc["rates"] = {"demand": {str(d): float(v) for d, v in rm.demand.items()},
                        "bytes_per_unit": dp.bytes_per_unit, "body_bytes": dp.body_bytes,
                        "rto_s": dp.rto_s, "max_tries": dp.max_tries,
                        "xhat_retry_s": rm.xhat_retry_s, "on_ground_loss": rm.on_ground_loss,
                        "ground_loss_periods": rm.ground_loss_periods}
    return doc
