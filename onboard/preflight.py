"""The autopilot's own safety on PX4: geofence and offboard-loss failsafe, set and read back.

The agent's safety filter keeps every setpoint inside the workspace; if the companion computer
crashes, hangs or is wrong, the autopilot must still act.  With the MAVSDK backend on PX4 the
agent, before it arms:

* sets PX4's offboard-loss failsafe: ``COM_OF_LOSS_T`` (``offboard_loss_s``: how long without a
  setpoint) and ``COM_OBL_RC_ACT`` (``offboard_loss_action``: HOLD, RTL or LAND; PX4's default,
  Position mode, needs a remote control, and without one PX4 falls back to RTL);
* uploads the workspace, widened by ``fence_margin_m``, as an inclusion geofence (MAVSDK's
  geofence plugin: the mission protocol, ``MAV_MISSION_TYPE_FENCE``), and sets ``GF_ACTION``
  (``fence_action``: warn, HOLD, RTL, LAND; with "warn" PX4 only says so and flies on);
* reads every parameter back and downloads the fence again, comparing positions (not the
  frame the items come back in) to within ``FENCE_TOLERANCE_DEG``;

and arms only when every row of the check passes (:func:`px4_check`).  ``mavswarm agent
--check`` prints the same table without arming (``--apply`` sets first).  ArduPilot's
counterparts (FENCE_*, the GCS failsafe) are not set by the agent yet: on the pymavlink
backend the table reports what the autopilot has (:func:`ardupilot_rows`).

Config (``[autopilot]`` of the agent file; ``AutopilotSafety``)::

    fence = true                  # upload the workspace as the autopilot's geofence
    fence_margin_m = 10.0         # ... widened by this (m) beyond the agent's own
    fence_action = "rtl"          # GF_ACTION: "warn", "hold", "rtl", "land"
    offboard_loss_s = 1.0         # COM_OF_LOSS_T
    offboard_loss_action = "hold" # COM_OBL_RC_ACT: "hold", "rtl", "land"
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
#: PX4 COM_OBL_RC_ACT values by name.
OFFBOARD_LOSS_ACTIONS = {"rtl": 3, "land": 4, "hold": 5}
#: A fence vertex read back this close (degrees, ~1 cm) is the one uploaded.
FENCE_TOLERANCE_DEG = 1e-7 * 1.5


@dataclass(frozen=True)
class AutopilotSafety:
    """What the agent sets on the autopilot before it arms (module docstring)."""

    fence: bool = True
    fence_margin_m: float = 10.0
    fence_action: str = "rtl"
    offboard_loss_s: float = 1.0
    offboard_loss_action: str = "hold"

    def __post_init__(self) -> None:
        if self.fence_action not in FENCE_ACTIONS:
            raise ValueError(f"fence_action: one of {list(FENCE_ACTIONS)}")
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


def ardupilot_rows(params: dict[str, float | None]) -> list[CheckRow]:
    """What an ArduCopter has set of its own fence and failsafes (read, not set by the agent)."""
    def row(name: str, want: str, ok: Any) -> CheckRow:
        v = params.get(name)
        return CheckRow(name, want, "not read" if v is None else f"{v:g}",
                        v is not None and bool(ok(v)))
    return [row("FENCE_ENABLE", "1", lambda v: round(v) == 1),
            row("FENCE_TYPE", "polygon (bit 2)", lambda v: int(v) & 4),
            row("FENCE_ACTION", "not 0 (report only)", lambda v: round(v) != 0),
            row("FENCE_TOTAL", "a polygon stored (>= 3)", lambda v: v >= 3),
            row("FS_GCS_ENABLE", "not 0", lambda v: round(v) != 0),
            row("ARMING_CHECK", "not 0", lambda v: round(v) != 0)]


ARDUPILOT_PARAMS = ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION", "FENCE_TOTAL",
                    "FS_GCS_ENABLE", "ARMING_CHECK")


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
