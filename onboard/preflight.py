"""The autopilot's own safety: geofence and companion-loss failsafe, set and read back.

The agent's safety filter keeps every setpoint inside the workspace; if the companion computer
crashes, hangs or is wrong, the autopilot must still act.  Before it arms, the agent sets the
autopilot's own fence and failsafe, reads them back, and arms only when every row of the check
passes.  ``mavswarm agent --check`` prints the same table without arming (``--apply`` sets
first); the table goes into ``status.json`` (``preflight``) at bring-up.

PX4 (MAVSDK backend, :func:`px4_check`):

* ``COM_OF_LOSS_T`` (``offboard_loss_s``: how long without a setpoint) and ``COM_OBL_RC_ACT``
  (``offboard_loss_action``: HOLD, RTL or LAND; PX4's default, Position mode, needs a remote
  control, and without one PX4 falls back to RTL);
* the workspace, widened by ``fence_margin_m``, as an inclusion geofence (MAVSDK's geofence
  plugin), and ``GF_ACTION`` (``fence_action``);

ArduPilot (on with ``preflight = true``; the pymavlink backend's ``onboard.ardupilot_setup``,
the MAVSDK backend's ``onboard.mavsdk_driver.ardupilot_preflight``: the same parameters and
rows):

* the widened workspace as an inclusion fence (the mission protocol, ``onboard.mission_proto``),
  ``FENCE_TYPE`` polygon + max altitude, ``FENCE_ALT_MAX`` (``fence_alt_max_m``),
  ``FENCE_ACTION`` (``fence_action``), ``FENCE_MARGIN`` (``fence_avoid_margin_m``), then
  ``FENCE_ENABLE`` 1 (:func:`ardupilot_params`);
* the GCS failsafe keyed on the agent's own heartbeats: ``MAV_GCS_SYSID`` (``SYSID_MYGCS``
  before ArduCopter 4.7) = the system id the agent's heartbeats carry (the agent's own on
  pymavlink, MAVSDK's on the MAVSDK backend), ``FS_GCS_TIMEOUT`` (``gcs_loss_s``),
  ``FS_GCS_ENABLE`` (``gcs_loss_action``);

and on both the fence is downloaded again and compared by position (an autopilot hands the
items back in another frame: ArduCopter 4.7 in ``GLOBAL``, measured) to within
``FENCE_TOLERANCE_DEG``.

``fence_action`` and ``gcs_loss_action`` are names; each autopilot has its own table of them
(:data:`FENCE_ACTIONS` PX4's ``GF_ACTION``, :data:`ARDUPILOT_FENCE_ACTIONS` ArduCopter's
``FENCE_ACTION``): "rtl" is PX4's RTL and ArduCopter's RTL-or-land, "hold" PX4's hold and
ArduCopter's brake-or-land.

Config (``[autopilot]`` of the agent file; ``AutopilotSafety``)::

    preflight = false             # ArduPilot (either backend): set and check before arming
                                  # (PX4 on the mavsdk backend: on unless false)
    fence = true                  # upload the workspace as the autopilot's geofence
    fence_margin_m = 10.0         # ... widened by this (m) beyond the agent's own
    fence_action = "rtl"          # PX4 GF_ACTION: warn, hold, rtl, land; ArduPilot
                                  # FENCE_ACTION: warn, rtl, land, smart_rtl, hold,
                                  # smart_rtl_or_land
    fence_alt_max_m = 100.0       # ArduPilot FENCE_ALT_MAX
    fence_avoid_margin_m = 2.0    # ArduPilot FENCE_MARGIN (< fence_margin_m)
    gcs_loss_s = 5.0              # ArduPilot FS_GCS_TIMEOUT: no agent heartbeat this long
    gcs_loss_action = "rtl"       # ArduPilot FS_GCS_ENABLE: rtl, smart_rtl,
                                  # smart_rtl_or_land, land, land_start, hold
    offboard_loss_s = 1.0         # PX4 COM_OF_LOSS_T
    offboard_loss_action = "hold" # PX4 COM_OBL_RC_ACT: "hold", "rtl", "land"
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from onboard.geo import Geodetic, ned_to_geodetic
from onboard.safety import polygon_halfplanes

#: PX4 GF_ACTION values by name.
FENCE_ACTIONS = {"warn": 1, "hold": 2, "rtl": 3, "land": 5}
#: ArduCopter FENCE_ACTION values by name (0 report only, 1 RTL or land, 2 land, 3 SmartRTL or
#: RTL or land, 4 brake or land, 5 SmartRTL or land).
ARDUPILOT_FENCE_ACTIONS = {"warn": 0, "rtl": 1, "land": 2, "smart_rtl": 3, "hold": 4,
                           "smart_rtl_or_land": 5}
#: ArduCopter FS_GCS_ENABLE values by name (1 RTL, 3 SmartRTL or RTL, 4 SmartRTL or land,
#: 5 land, 6 DO_LAND_START or RTL, 7 brake or land; 0, off, is not offered).
GCS_LOSS_ACTIONS = {"rtl": 1, "smart_rtl": 3, "smart_rtl_or_land": 4, "land": 5,
                    "land_start": 6, "hold": 7}
#: ArduCopter FENCE_TYPE bits: max altitude, circle, polygons, min altitude.
FENCE_TYPE_ALT_MAX, FENCE_TYPE_POLYGON = 1, 4
#: The GCS system id parameter: ArduCopter 4.7's name, then older releases'.
GCS_SYSID_PARAMS = ("MAV_GCS_SYSID", "SYSID_MYGCS")
#: PX4 COM_OBL_RC_ACT values by name.
OFFBOARD_LOSS_ACTIONS = {"rtl": 3, "land": 4, "hold": 5}
#: A fence vertex read back this close (degrees, ~1 cm) is the one uploaded.
FENCE_TOLERANCE_DEG = 1e-7 * 1.5


@dataclass(frozen=True)
class AutopilotSafety:
    """What the agent sets on the autopilot before it arms (module docstring)."""

    #: set and check before arming: None is the backend's default (PX4 on the mavsdk backend
    #: yes, ArduPilot on the mavlink backend no)
    preflight: bool | None = None
    fence: bool = True
    fence_margin_m: float = 10.0
    fence_action: str = "rtl"
    fence_alt_max_m: float = 100.0
    fence_avoid_margin_m: float = 2.0
    gcs_loss_s: float = 5.0
    gcs_loss_action: str = "rtl"
    offboard_loss_s: float = 1.0
    offboard_loss_action: str = "hold"

    def __post_init__(self) -> None:
        if self.fence_action not in FENCE_ACTIONS and \
                self.fence_action not in ARDUPILOT_FENCE_ACTIONS:
            raise ValueError(f"fence_action: one of {list(ARDUPILOT_FENCE_ACTIONS)}")
        if self.gcs_loss_action not in GCS_LOSS_ACTIONS:
            raise ValueError(f"gcs_loss_action: one of {list(GCS_LOSS_ACTIONS)}")
        if not 2.0 <= self.gcs_loss_s <= 120.0:
            raise ValueError("gcs_loss_s: 2 to 120 s (FS_GCS_TIMEOUT's range)")
        if not 0.0 <= self.fence_avoid_margin_m <= 100.0:
            raise ValueError("fence_avoid_margin_m: 0 to 100 m")
        if not 10.0 <= self.fence_alt_max_m <= 1000.0:
            raise ValueError("fence_alt_max_m: 10 to 1000 m")
        if self.offboard_loss_action not in OFFBOARD_LOSS_ACTIONS:
            raise ValueError(f"offboard_loss_action: one of {list(OFFBOARD_LOSS_ACTIONS)}")
        if not self.fence_margin_m >= 0.0:
            raise ValueError("fence_margin_m: 0 or more")
        if not 0.1 <= self.offboard_loss_s <= 60.0:
            raise ValueError("offboard_loss_s: 0.1 to 60 s")


@dataclass(frozen=True)
class CheckRow:
    """One line of the pre-flight table."""

    item: str
    want: str
    got: str
    ok: bool

    def as_dict(self) -> dict[str, Any]:
        """For status.json and check.json."""
        return asdict(self)


def px4_params(s: AutopilotSafety) -> dict[str, tuple[str, float]]:
    """PX4 parameters the agent sets: name -> ("int" | "float", value)."""
    out: dict[str, tuple[str, float]] = {
        "COM_OF_LOSS_T": ("float", float(s.offboard_loss_s)),
        "COM_OBL_RC_ACT": ("int", OFFBOARD_LOSS_ACTIONS[s.offboard_loss_action]),
    }
    if s.fence:
        out["GF_ACTION"] = ("int", FENCE_ACTIONS[s.fence_action])
    return out


def preflight_on(s: AutopilotSafety, backend: str) -> bool:
    """Whether the agent sets and checks the autopilot's safety before arming on ``backend``."""
    return s.preflight if s.preflight is not None else backend == "mavsdk"


def preflight_for(s: AutopilotSafety, px4: bool) -> bool:
    """Whether the MAVSDK backend sets and checks this autopilot's safety before arming: PX4
    unless ``preflight = false``, ArduPilot only with ``preflight = true`` (as on the
    pymavlink backend)."""
    return s.preflight if s.preflight is not None else px4


def ardupilot_params(s: AutopilotSafety, gcs_sysid: int, gcs_param: str = GCS_SYSID_PARAMS[0],
                     polygon: bool = True) -> dict[str, tuple[str, float]]:
    """ArduCopter parameters the agent sets, in the order it sets them: name -> ("int" |
    "float", value).  The fence is enabled last, once its type, ceiling, action and margin
    are in; the GCS failsafe's timeout before the failsafe itself."""
    out: dict[str, tuple[str, float]] = {}
    if s.fence:
        out["FENCE_TYPE"] = ("int", FENCE_TYPE_ALT_MAX | (FENCE_TYPE_POLYGON if polygon else 0))
        out["FENCE_ALT_MAX"] = ("float", float(s.fence_alt_max_m))
        out["FENCE_ACTION"] = ("int", ARDUPILOT_FENCE_ACTIONS[s.fence_action])
        out["FENCE_MARGIN"] = ("float", float(s.fence_avoid_margin_m))
        out["FENCE_ENABLE"] = ("int", 1)
    out[gcs_param] = ("int", gcs_sysid)
    out["FS_GCS_TIMEOUT"] = ("float", float(s.gcs_loss_s))
    out["FS_GCS_ENABLE"] = ("int", GCS_LOSS_ACTIONS[s.gcs_loss_action])
    return out


def widen_polygon(polygon: np.ndarray, margin: float) -> np.ndarray:
    """A convex polygon with every edge moved ``margin`` outward (vertices where the moved
    edges meet), counter-clockwise."""
    normals, b = polygon_halfplanes(polygon)
    b = b + margin
    n = len(b)
    out = []
    for i in range(n):
        j = (i - 1) % n   # edge i-1 and edge i meet at vertex i
        a = np.array([normals[j], normals[i]])
        out.append(np.linalg.solve(a, np.array([b[j], b[i]])))
    return np.array(out)


def fence_points(workspace: np.ndarray | None, origin: Geodetic, margin: float
                 ) -> list[tuple[float, float]] | None:
    """The geofence's vertices (lat, lon degrees) for a workspace (east, north), or None when
    the agent has no workspace."""
    if workspace is None:
        return None
    pts = widen_polygon(np.asarray(workspace, dtype=float), margin)
    return [(g.lat, g.lon) for g in (ned_to_geodetic(origin, float(north), float(east), 0.0)
                                     for east, north in pts)]


def fence_rows(want: list[tuple[float, float]] | None,
               got: list[list[tuple[float, float]]] | None) -> list[CheckRow]:
    """The fence row: the one inclusion polygon read back is the one meant, vertex by vertex
    (any starting vertex: an autopilot may hand them back rotated)."""
    if want is None:
        return [CheckRow("geofence", "none (no workspace)", "-", True)]
    label = f"{len(want)}-vertex inclusion polygon"
    if got is None:
        return [CheckRow("geofence", label, "not read", False)]
    if len(got) != 1 or len(got[0]) != len(want):
        shape = ", ".join(f"{len(p)} vertices" for p in got) or "none"
        return [CheckRow("geofence", label, shape, False)]
    g = got[0]
    best = min(max(math.hypot(a[0] - g[(i + k) % len(g)][0], a[1] - g[(i + k) % len(g)][1])
                   for i, a in enumerate(want)) for k in range(len(g)))
    ok = best <= FENCE_TOLERANCE_DEG
    return [CheckRow("geofence", label, "same" if ok else f"differs by {best:.1e} deg", ok)]


def param_rows(want: dict[str, tuple[str, float]], got: dict[str, float | None]
               ) -> list[CheckRow]:
    """One row per parameter: the value read back against the one set."""
    rows = []
    for name, (kind, value) in want.items():
        v = got.get(name)
        if v is None:
            rows.append(CheckRow(name, _fmt(kind, value), "not read", False))
            continue
        ok = (round(v) == round(value)) if kind == "int" else abs(v - value) <= 1e-4
        rows.append(CheckRow(name, _fmt(kind, value), _fmt(kind, v), ok))
    return rows


def _fmt(kind: str, v: float) -> str:
    return str(round(v)) if kind == "int" else f"{v:g}"


def table_text(rows: list[CheckRow]) -> str:
    """The table as a terminal shows it, failing rows marked."""
    w = max([len(r.item) for r in rows] + [4])
    ww = max([len(r.want) for r in rows] + [4])
    lines = [f"  {'item':<{w}}  {'want':<{ww}}  got", f"  {'-' * w}  {'-' * ww}  ---"]
    for r in rows:
        lines.append(f"{'  ' if r.ok else '✗ '}{r.item:<{w}}  {r.want:<{ww}}  {r.got}"
                     + ("" if r.ok else "   FAIL"))
    return "\n".join(lines)


#: What ``--check`` reads beside the agent's own parameters (:func:`ardupilot_extra_rows`).
ARDUPILOT_EXTRA_PARAMS = ("FENCE_TOTAL", "ARMING_CHECK", "BATT_MONITOR", "BATT_FS_LOW_ACT",
                          "BATT_FS_CRT_ACT")


def ardupilot_extra_rows(params: dict[str, float | None], polygon_vertices: int | None
                         ) -> list[CheckRow]:
    """The rows of what the agent does not set but a field engineer checks before flying: the
    fence stored (ArduCopter 4.7's ``FENCE_TOTAL`` is the vertices + 2, measured), arming
    checks on, a battery monitor with battery failsafe actions."""
    def row(name: str, want: str, ok: Any) -> CheckRow:
        v = params.get(name)
        return CheckRow(name, want, "not read" if v is None else f"{v:g}",
                        v is not None and bool(ok(v)))
    rows = []
    if polygon_vertices:
        rows.append(row("FENCE_TOTAL", f">= {polygon_vertices} (the polygon stored)",
                        lambda v: v >= polygon_vertices))
    return rows + [row("ARMING_CHECK", "not 0", lambda v: round(v) != 0),
                   row("BATT_MONITOR", "not 0 (a battery monitor)", lambda v: round(v) != 0),
                   row("BATT_FS_LOW_ACT", "not 0 (an action)", lambda v: round(v) != 0),
                   row("BATT_FS_CRT_ACT", "not 0 (an action)", lambda v: round(v) != 0)]


# ---------------------------------------------------------------------------------------------
# mavswarm agent --check
def readiness_rows(gps_fix: int | None, position_ok: bool | None, home_ok: bool | None,
                   armable: bool | None) -> list[CheckRow]:
    """The vehicle's own readiness, as it reports it (None: not reported)."""
    def yes(v: bool | None) -> str:
        return "not reported" if v is None else ("yes" if v else "no")
    rows = []
    if gps_fix is not None:
        rows.append(CheckRow("GPS fix", "3D or better", str(gps_fix), gps_fix >= 3))
    rows += [CheckRow("position estimate", "yes", yes(position_ok), bool(position_ok)),
             CheckRow("home set", "yes", yes(home_ok), bool(home_ok)),
             CheckRow("pre-arm checks", "pass", yes(armable), bool(armable))]
    return rows
