"""The autopilot's own safety (``onboard.preflight``): PX4's geofence and offboard-loss failsafe
set and read back before arming, and ``mavswarm agent --check``.  (ArduPilot's, set by the
pymavlink backend, in ``tests/test_ardupilot_safety.py``.)

1. The pieces: the widened workspace, the rows that compare what was set with what came back,
   ArduPilot's parameters by name.
2. The PX4 personality's geofence (``sitl.vehicle_fence``), raw MAVLink: upload and download
   by the mission protocol, and ``GF_ACTION`` on leaving it.
3. ``mavswarm agent --check`` against ``mavswarm sitl``: PX4 as it boots fails (PX4's defaults
   are not the agent's), ``--check --apply`` sets and passes, and the pymavlink backend reports
   an ArduCopter with its fence off as failing.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.modes import PX4_OFFBOARD
from onboard.preflight import (
    AutopilotSafety,
    CheckRow,
    ardupilot_extra_rows,
    ardupilot_params,
    fence_points,
    fence_rows,
    param_rows,
    px4_params,
    widen_polygon,
)
from sitl.vehicle_geo import Geodetic
from tests.conftest import REPO
from tests.test_harness import HarnessProcess
from tests.test_runtime import agent_config, write_toml
from tests.test_vehicle_px4 import HOME, airborne

M = mavlink2


def test_the_fence_is_the_workspace_widened_by_the_margin():
    square = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0], [0.0, 50.0]])
    w = widen_polygon(square, 10.0)
    assert sorted(map(tuple, np.round(w, 9))) == sorted(
        [(-10.0, -10.0), (110.0, -10.0), (110.0, 60.0), (-10.0, 60.0)])
    pts = fence_points(square, Geodetic(49.0, -123.0, 80.0), 10.0)
    assert len(pts) == 4 and all(abs(lat - 49.0) < 0.01 for lat, _ in pts)
    assert fence_points(None, Geodetic(49.0, -123.0, 80.0), 10.0) is None


def test_rows_compare_what_was_set_with_what_came_back():
    want = [(49.0, -123.0), (49.001, -123.0), (49.001, -122.999)]
    assert fence_rows(want, [want[1:] + want[:1]])[0].ok          # rotated: the same polygon
    assert not fence_rows(want, [[(49.0, -123.0), (49.001, -123.0), (49.002, -122.999)]])[0].ok
    assert not fence_rows(want, [])[0].ok and not fence_rows(want, None)[0].ok
    p = px4_params(AutopilotSafety(fence_action="hold", offboard_loss_action="land"))
    assert p == {"COM_OF_LOSS_T": ("float", 1.0), "COM_OBL_RC_ACT": ("int", 4),
                 "GF_ACTION": ("int", 2)}
    rows = param_rows(p, {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "GF_ACTION": None})
    assert [r.ok for r in rows] == [True, False, False]
    assert rows[2] == CheckRow("GF_ACTION", "2", "not read", False)
    with pytest.raises(ValueError, match="fence_action"):
        AutopilotSafety(fence_action="explode")


def test_ardupilot_parameters_by_name_in_the_order_they_are_set():
    s = AutopilotSafety(fence_action="hold", gcs_loss_action="land", gcs_loss_s=3.0,
                        fence_alt_max_m=60.0)
    p = ardupilot_params(s, 7)
    assert list(p) == ["FENCE_TYPE", "FENCE_ALT_MAX", "FENCE_ACTION", "FENCE_MARGIN",
                       "FENCE_ENABLE", "MAV_GCS_SYSID", "FS_GCS_TIMEOUT", "FS_GCS_ENABLE"]
    assert p["FENCE_TYPE"] == ("int", 5) and p["FENCE_ACTION"] == ("int", 4)   # brake or land
    assert p["FS_GCS_ENABLE"] == ("int", 5) and p["MAV_GCS_SYSID"] == ("int", 7)
    assert p["FENCE_ALT_MAX"] == ("float", 60.0) and p["FS_GCS_TIMEOUT"] == ("float", 3.0)
    assert ardupilot_params(AutopilotSafety(), 7, polygon=False)["FENCE_TYPE"] == ("int", 1)
    assert "SYSID_MYGCS" in ardupilot_params(AutopilotSafety(), 7, "SYSID_MYGCS")
    assert list(ardupilot_params(AutopilotSafety(fence=False), 7)) == [
        "MAV_GCS_SYSID", "FS_GCS_TIMEOUT", "FS_GCS_ENABLE"]
    assert AutopilotSafety().fence_action == "rtl" and \
        ardupilot_params(AutopilotSafety(), 1)["FENCE_ACTION"] == ("int", 1)   # RTL or land
    rows = ardupilot_extra_rows({"FENCE_TOTAL": 6, "ARMING_CHECK": 1, "BATT_MONITOR": 4,
                                 "BATT_FS_LOW_ACT": 0}, 4)
    assert [(r.item, r.ok) for r in rows] == [
        ("FENCE_TOTAL", True), ("ARMING_CHECK", True), ("BATT_MONITOR", True),
        ("BATT_FS_LOW_ACT", False), ("BATT_FS_CRT_ACT", False)]
    assert rows[-1].got == "not read"
    with pytest.raises(ValueError, match="gcs_loss_action"):
        AutopilotSafety(gcs_loss_action="off")


def _upload(c, pts) -> int:
    c.send(c.mav.mission_count_encode(2, 1, len(pts), M.MAV_MISSION_TYPE_FENCE))
    for _ in range(len(pts) + 1):
        c.run(0.05)
        req = c.last("MISSION_REQUEST_INT")
        ack = c.last("MISSION_ACK")
        if ack is not None:
            return ack.type
        i = req.seq
        c.send(c.mav.mission_item_int_encode(
            2, 1, i, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 0,
            len(pts), 0, 0, 0, round(pts[i][0] * 1e7), round(pts[i][1] * 1e7), 0.0,
            M.MAV_MISSION_TYPE_FENCE))
        c.got = [(t, m) for t, m in c.got if m.get_type() != "MISSION_REQUEST_INT"]
    c.run(0.05)
    return c.last("MISSION_ACK").type


@pytest.mark.parametrize("action,expect", [(1, "OFFBOARD"), (2, "AUTO.LOITER"),
                                           (3, "AUTO.RTL")])
def test_px4_fence_upload_download_and_breach(action, expect):
    c = airborne()
    o = Geodetic(HOME.lat, HOME.lon, HOME.alt)
    pts = fence_points(np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]]),
                       o, 0.0)
    assert _upload(c, pts) == M.MAV_MISSION_ACCEPTED
    assert c.v.fence.stats["uploads"] == 1
    # download: the same points back
    c.send(c.mav.mission_request_list_encode(2, 1, M.MAV_MISSION_TYPE_FENCE))
    c.run(0.05)
    assert c.last("MISSION_COUNT").count == 4
    back = []
    for i in range(4):
        c.send(c.mav.mission_request_int_encode(2, 1, i, M.MAV_MISSION_TYPE_FENCE))
        c.run(0.05)
        m = c.last("MISSION_ITEM_INT")
        back.append((m.x * 1e-7, m.y * 1e-7))
    assert fence_rows(pts, [back])[0].ok
    c.send(c.mav.param_set_encode(2, 1, b"GF_ACTION", _int(action), M.MAV_PARAM_TYPE_INT32))
    c.run(0.1)

    def out(cl):   # fly out to the north, 60 m
        cl.setpoint(60.0, 0.0, 2.5)
    c.run(0.5, each=out)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    c.run(14.0 if action == 3 else 10.0, each=out)
    assert "Geofence: approaching or outside geofence" in c.texts()
    assert c.v.mode_name == expect, c.texts()[-4:]


def _int(v: int) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<i", v))[0]


def _check(tmp_path, name: str, conn: str, *extra: str, backend: str = "mavsdk",
           workspace: bool = True):
    doc = agent_config(1, ORIGIN, autopilot={"backend": backend})
    if workspace:
        doc["workspace"] = {"polygon": [[-50, -50], [150, -50], [150, 100], [-50, 100]]}
    cfg = write_toml(tmp_path / f"{name}.toml", doc)
    p = subprocess.run([sys.executable, "-m", "sitl.cli", "agent", "--check", "--config",
                        str(cfg), "--autopilot", conn, "--out", str(tmp_path / name), *extra],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout + p.stderr, json.loads((tmp_path / name / "check.json")
                                                         .read_text())


ORIGIN = {"lat": 49.2574, "lon": -123.2432, "alt": 80.0}


def test_agent_check_against_px4_and_arducopter(tmp_path):
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    h = HarnessProcess(tmp_path / "px4", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--personality", "px4")
    try:
        conn = h.endpoints["vehicles"][0]["tcp"]
        rc, text, rep = _check(tmp_path, "before", conn)
        assert rc == 1 and not rep["pass"], text
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        # PX4's own defaults: GF_ACTION 2 (hold), COM_OBL_RC_ACT 0, no fence
        assert {"GF_ACTION", "COM_OBL_RC_ACT", "geofence"} <= failing, text
        assert "FAIL" in text and "GF_ACTION" in text
        rc, text, rep = _check(tmp_path, "apply", conn, "--apply")
        assert rc == 0 and rep["pass"] and rep["autopilot"] == "PX4", text
        rc, text, rep = _check(tmp_path, "after", conn)   # (kept by the vehicle)
        assert rc == 0, text
        assert "PASS: ready to arm" in text
    finally:
        h.stop()
    h = HarnessProcess(tmp_path / "ac", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0")
    try:
        rc, text, rep = _check(tmp_path, "ardupilot", h.endpoints["vehicles"][0]["tcp"],
                               backend="mavlink")
        assert rc == 1 and rep["autopilot"] == "ArduPilot", text
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert {"FENCE_ENABLE", "FENCE_TOTAL", "FS_GCS_ENABLE"} <= failing, text
        assert "ARMING_CHECK" not in failing and "pre-arm checks" not in failing, text
    finally:
        h.stop()
