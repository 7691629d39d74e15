"""ArduPilot's own fence and GCS failsafe on the MAVSDK backend (``onboard.mavsdk_driver``).

1. Without MAVSDK: :func:`ardupilot_preflight` against fake ``param`` and ``geofence`` plugins
   sets the pymavlink backend's parameters in its order, uploads and downloads the fence, and
   makes the same rows (``onboard.ardupilot_setup.ardupilot_table``); a refused parameter, a
   corrupted download or a refused upload each make a failing row that says so.
2. With the MAVSDK binding, against ``mavswarm sitl``'s ArduCopter: ``--check`` fails with the
   fence off and passes after ``--apply``; a real ``mavswarm agent`` (``backend = "mavsdk"``,
   ``preflight = true``) on vehicle 2 sets, reads back and arms, the GCS failsafe keyed on
   MAVSDK's system id (1, not the agent's 2); killed, the vehicle's GCS failsafe takes it to
   RTL.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any
from unittest.mock import patch

import numpy as np
import pytest

import onboard.mavsdk_driver as drv
from onboard.geo import Geodetic
from onboard.preflight import (
    ARDUPILOT_EXTRA_PARAMS,
    AutopilotSafety,
    ardupilot_params,
    fence_points,
)

ORIGIN = Geodetic(49.2574, -123.2432, 80.0)
WORKSPACE = np.array([[-50.0, -50.0], [150.0, -50.0], [150.0, 100.0], [-50.0, 100.0]])
SAFETY = AutopilotSafety(preflight=True, gcs_loss_s=3.0)
FENCE = fence_points(WORKSPACE, ORIGIN, SAFETY.fence_margin_m)
GCS = 1   # MAVSDK's own system id as a companion computer
#: what the simulated ArduCopter leaves off (no battery failsafe action by default)
BATT_ROWS = {"BATT_MONITOR", "BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT"}


# ---------------------------------------------------------------------------------------------
# fake plugins (MAVSDK's shapes: FenceType, Point, Polygon, GeofenceData)
class FenceType(Enum):
    INCLUSION = 0
    EXCLUSION = 1


@dataclass
class Point:
    latitude_deg: float
    longitude_deg: float


@dataclass
class Polygon:
    points: list[Point]
    fence_type: FenceType


@dataclass
class GeofenceData:
    polygons: list[Polygon]
    circles: list[Any] = field(default_factory=list)


class ParamError(Exception):
    pass


#: ArduCopter 4.7's defaults for what the agent sets (types as it reports them)
DEFAULTS = {"FENCE_ENABLE": ("int", 0), "FENCE_TYPE": ("int", 7), "FENCE_ACTION": ("int", 1),
            "FENCE_ALT_MAX": ("float", 100.0), "FENCE_MARGIN": ("float", 2.0),
            "FENCE_TOTAL": ("int", 0), "MAV_GCS_SYSID": ("int", 255),
            "FS_GCS_TIMEOUT": ("float", 5.0), "FS_GCS_ENABLE": ("int", 0),
            "ARMING_CHECK": ("int", 1)}


class FakeParam:
    """MAVSDK's param plugin on an ArduCopter: a name it lacks times out; the wrong getter is
    WRONG_TYPE; a refused set keeps the value and times out (MAVSDK waits for its value)."""

    def __init__(self, params: dict[str, tuple[str, float]], refuse: set[str] = frozenset()
                 ) -> None:
        self.p = dict(params)
        self.refuse = set(refuse)
        self.sets: list[tuple[str, float]] = []

    async def _get(self, name: str, kind: str) -> float:
        if name not in self.p:
            raise ParamError("TIMEOUT")
        if self.p[name][0] != kind:
            raise ParamError("WRONG_TYPE")
        return self.p[name][1]

    async def _set(self, name: str, kind: str, value: float) -> None:
        if name not in self.p:
            raise ParamError("TIMEOUT")
        if name in self.refuse:
            raise ParamError("TIMEOUT")
        self.sets.append((name, value))
        self.p[name] = (self.p[name][0], value)

    async def get_param_int(self, name: str) -> int:
        return int(await self._get(name, "int"))

    async def get_param_float(self, name: str) -> float:
        return float(await self._get(name, "float"))

    async def set_param_int(self, name: str, value: int) -> None:
        await self._set(name, "int", value)

    async def set_param_float(self, name: str, value: float) -> None:
        await self._set(name, "float", value)


class FakeGeofence:
    def __init__(self, param: FakeParam, refuse: bool = False, corrupt_vertex: int | None = None
                 ) -> None:
        self.param = param
        self.refuse = refuse
        self.corrupt_vertex = corrupt_vertex
        self.stored: list[Polygon] = []
        self.uploads = 0

    async def upload_geofence(self, data: GeofenceData) -> None:
        if self.refuse:
            raise RuntimeError("ERROR")
        self.uploads += 1
        self.stored = list(data.polygons)
        n = sum(len(p.points) for p in self.stored)
        self.param.p["FENCE_TOTAL"] = ("int", n + 2 if n else 0)   # as ArduCopter 4.7 counts

    async def download_geofence(self) -> GeofenceData:
        polys = []
        for poly in self.stored:
            pts = [Point(p.latitude_deg, p.longitude_deg) for p in poly.points]
            if self.corrupt_vertex is not None:
                q = pts[self.corrupt_vertex]
                pts[self.corrupt_vertex] = Point(q.latitude_deg + 1e-5, q.longitude_deg)
            polys.append(Polygon(pts[1:] + pts[:1], poly.fence_type))   # (handed back rotated)
        return GeofenceData(polys)


def _fake_types() -> Any:
    return (FenceType, GeofenceData, Point, Polygon)


def _plugins(params: dict | None = None, refuse_params: set[str] = frozenset(), **fence: Any
             ) -> Any:
    from types import SimpleNamespace
    p = FakeParam(DEFAULTS if params is None else params, refuse_params)
    return SimpleNamespace(param=p, geofence=FakeGeofence(p, **fence))


def _run(plugins: Any, apply: bool = True, safety: AutopilotSafety = SAFETY, **kw: Any):
    with patch.object(drv, "_geofence_api", _fake_types):
        return asyncio.run(drv.ardupilot_preflight(plugins, safety, FENCE, GCS, apply, **kw))


def test_sets_the_pymavlink_backends_parameters_in_its_order_and_reads_them_back():
    pl = _plugins()
    rows, got = _run(pl)
    want = ardupilot_params(SAFETY, GCS)
    assert [n for n, _ in pl.param.sets] == list(want)       # FENCE_ENABLE after the fence's
    assert pl.param.sets[list(want).index("MAV_GCS_SYSID")] == ("MAV_GCS_SYSID", GCS)
    assert pl.geofence.uploads == 1
    assert [r.item for r in rows] == ["fence upload", "geofence", *want]
    assert all(r.ok for r in rows), rows
    assert {r.item: r.got for r in rows}["geofence"] == "same"
    assert got["FS_GCS_ENABLE"] == 1 and got["FENCE_ALT_MAX"] == 100.0


def test_older_releases_gcs_id_parameter():
    params = {k: v for k, v in DEFAULTS.items() if k != "MAV_GCS_SYSID"}
    params["SYSID_MYGCS"] = ("int", 255)
    pl = _plugins(params)
    rows, _ = _run(pl)
    assert ("SYSID_MYGCS", GCS) in pl.param.sets and all(r.ok for r in rows), rows


def test_neither_gcs_id_parameter_is_a_failing_row():
    pl = _plugins({k: v for k, v in DEFAULTS.items() if k != "MAV_GCS_SYSID"})
    rows, _ = _run(pl)
    bad = [r for r in rows if not r.ok]
    assert [r.item for r in bad] == ["MAV_GCS_SYSID / SYSID_MYGCS"], rows
    assert bad[0].got == "neither parameter answers"


def test_a_refused_parameter_fails_its_row_and_says_so():
    pl = _plugins(refuse_params={"FS_GCS_ENABLE"})
    rows, _ = _run(pl)
    bad = [r for r in rows if not r.ok]
    assert [r.item for r in bad] == ["FS_GCS_ENABLE"], rows
    assert bad[0].got == "0 (set refused: TIMEOUT)" and bad[0].want == "1"


def test_a_corrupted_download_fails_the_fence_row():
    rows, _ = _run(_plugins(corrupt_vertex=2))
    bad = [r for r in rows if not r.ok]
    assert [r.item for r in bad] == ["geofence"], rows
    assert bad[0].got.startswith("differs by 1.0e-05 deg")


def test_a_refused_upload_sets_nothing():
    pl = _plugins(refuse=True)
    rows, _ = _run(pl)
    assert pl.param.sets == []
    bad = {r.item: r.got for r in rows if not r.ok}
    assert bad["fence upload"] == "upload refused: ERROR"
    assert bad["geofence"] == "none" and "FENCE_ENABLE" in bad and "FS_GCS_ENABLE" in bad


def test_check_only_sets_nothing_and_reads_the_extra_parameters():
    pl = _plugins()
    rows, got = _run(pl, apply=False, extra=ARDUPILOT_EXTRA_PARAMS)
    assert pl.param.sets == [] and pl.geofence.uploads == 0
    assert "fence upload" not in {r.item for r in rows}
    bad = {r.item for r in rows if not r.ok}
    assert {"geofence", "FENCE_ENABLE", "FENCE_TYPE", "MAV_GCS_SYSID", "FS_GCS_TIMEOUT",
            "FS_GCS_ENABLE"} <= bad, rows
    assert got["ARMING_CHECK"] == 1 and got["BATT_MONITOR"] is None


def test_without_a_fence():
    s = AutopilotSafety(preflight=True, fence=False)
    pl = _plugins()
    rows, _ = _run(pl, safety=s)
    assert pl.geofence.uploads == 0
    assert [n for n, _ in pl.param.sets] == ["MAV_GCS_SYSID", "FS_GCS_TIMEOUT", "FS_GCS_ENABLE"]
    assert all(r.ok for r in rows), rows


# ---------------------------------------------------------------------------------------------
# a real MAVSDK agent against mavswarm sitl's ArduCopter
@pytest.mark.slow   # real processes on mavswarm sitl
def test_mavsdk_agent_sets_reads_back_and_arms_on_arducopter(tmp_path: Path):
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    from mavsdk import ComponentType, Configuration
    from pymavlink import mavutil

    from onboard.config import parse_agent_config
    from onboard.runtime import AgentStartError, run_check
    from tests.test_ardupilot_safety import wait_for_rtl
    from tests.test_harness import HarnessProcess
    from tests.test_runtime import AgentProcess, agent_config, write_toml

    mavsdk_sysid = Configuration.create_with_component_type(
        ComponentType.COMPANION_COMPUTER).system_id
    # vehicle 2 (system 2): MAVSDK's id is not the agent's, so the key is seen to be MAVSDK's
    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "2", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--tcp-stream-rate", "4")
    try:
        ep = h.endpoints
        v = ep["vehicles"][1]
        assert v["sysid"] == 2 != mavsdk_sysid
        doc = agent_config(2, ep["origin"], mission_start=time.time() + 3600.0,
                           flight={"altitude_m": 5.0, "start": [4.0, 3.0]},
                           workspace={"polygon": WORKSPACE.tolist()},
                           autopilot={"backend": "mavsdk", "preflight": True,
                                      "gcs_loss_s": 3.0})
        cfg = write_toml(tmp_path / "a.toml", doc)
        af = parse_agent_config(json.loads(json.dumps(doc)), str(cfg))
        tcp = v["tcp"]
        assert run_check(af, tcp, tmp_path / "check-before") == 1
        rep = json.loads((tmp_path / "check-before" / "check.json").read_text())
        assert rep["autopilot"] == "ArduPilot"
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert {"FENCE_ENABLE", "geofence", "FS_GCS_ENABLE", "MAV_GCS_SYSID"} <= failing, rep
        # --check --apply on the other vehicle, disarmed: sets, reads back, passes the rows
        run_check(af, ep["vehicles"][0]["tcp"], tmp_path / "apply", apply=True)
        rep = json.loads((tmp_path / "apply" / "check.json").read_text())
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert rep["applied"] and failing <= BATT_ROWS, rep["rows"]
        out = tmp_path / "agent"
        a = AgentProcess(out, cfg, v["udp"])
        try:
            a.wait_for(lambda: a.json("status.json")["state"] == "ready", 90, "ready")
            st = a.json("status.json")
            rows = {r["item"]: r for r in st["preflight"]}
            assert rows and all(r["ok"] for r in rows.values()), st["preflight"]
            assert rows["geofence"]["got"] == "same"
            assert rows["MAV_GCS_SYSID"]["got"] == str(mavsdk_sysid)
            assert "Fence Indexed OK" in st["autopilot_texts"], st["autopilot_texts"]
            listen = mavutil.mavlink_connection(tcp, source_system=254, dialect="ardupilotmega")
            t_kill = time.monotonic()
            assert a.stop(signal.SIGKILL) == -signal.SIGKILL
        finally:
            a.stop()
        try:   # MAVSDK's heartbeats were the GCS's: they stop, the vehicle's failsafe fires
            hb, seen, t_rtl = wait_for_rtl(listen, t_kill, sysid=2, compid=1)
        finally:
            listen.close()
        assert hb is not None and hb.custom_mode == 6 and "GCS Failsafe" in seen, (hb, seen)
        assert t_rtl <= 3.0 + 1.0 + 0.5, t_rtl
        # what the agent set is still there: --check on this backend passes its rows; --apply
        # changes nothing on an armed vehicle
        run_check(af, tcp, tmp_path / "check-after")
        rep = json.loads((tmp_path / "check-after" / "check.json").read_text())
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert failing <= BATT_ROWS, rep["rows"]
        with pytest.raises(AgentStartError, match="armed"):
            run_check(af, tcp, tmp_path / "apply-armed", apply=True)
    finally:
        h.stop()
