"""``mavswarm sitl --autopilot px4``: a real PX4 SITL (SIH) instance behind the harness.

The story of ``tests/test_px4.py``, flown by a real ``mavswarm agent`` (``backend = "mavsdk"``)
on PX4's own onboard link (``udpout:127.0.0.1:14580``), against real PX4 instead of the PX4
personality:

1. bring-up to the altitude within 0.5 m;
2. periods with both probing moves visited;
3. a pilot takes the vehicle (DO_SET_MODE AUTO.LOITER) through the harness's proxy of its GCS
   link (PX4 answers only the last sender on a link, so the pilot cannot have 18570 itself
   without taking it from the harness), the agent does not fight it, the pilot gives it back
   (DO_SET_MODE OFFBOARD: PX4 sends two acks, the second is commander's) and periods resume;
4. SIGINT: the vehicle is left in AUTO.LOITER, holding, with no failsafe.

Skipped unless ``$MAVSWARM_PX4_DIR`` names a PX4 SITL build directory (CI has none); the checks
of the backend's refusals run everywhere.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from sitl.px4 import ENV_DIR, Px4Error, find_px4_dir
from tests.test_ardupilot import run_cli
from tests.test_autopilot import _track
from tests.test_harness import HarnessProcess
from tests.test_px4 import (
    ALT,
    START,
    M,
    Pilot,
    _name,
    check_bringup_order,
    check_px4_preflight,
    story_agent,
    takeover_and_stop,
)
from tests.test_px4 import test_periods_with_probing_moves as _periods_with_probing_moves

PX4_DIR = os.environ.get(ENV_DIR)
real_px4 = pytest.mark.skipif(not PX4_DIR, reason=f"needs a PX4 SITL build (${ENV_DIR})")


# ---------------------------------------------------------------------------------------------
# without PX4
def test_a_missing_build_dir_names_what_to_set(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV_DIR, raising=False)
    with pytest.raises(Px4Error, match="--px4-dir DIR or set MAVSWARM_PX4_DIR"):
        find_px4_dir()
    with pytest.raises(Px4Error, match="no such directory"):
        find_px4_dir(tmp_path / "nope")
    with pytest.raises(Px4Error, match="no executable bin/px4"):
        find_px4_dir(tmp_path)
    r = run_cli("--autopilot", "px4", "--vehicles", "1", "--out", str(tmp_path / "run"),
                env={ENV_DIR: ""})
    assert r.returncode == 2 and "MAVSWARM_PX4_DIR" in r.stderr, r.stderr


# ---------------------------------------------------------------------------------------------
# with PX4
def _amsl(path: Path, sysid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times and AMSL altitudes of the GLOBAL_POSITION_INTs (the rows of ``_track``), and the
    HOME_POSITION altitudes, in order."""
    t, alt, home = [], [], []
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (m := mlog.recv_match(type=["GLOBAL_POSITION_INT", "HOME_POSITION"])) is not None:
            if m.get_srcSystem() != sysid:
                continue
            if m.get_type() == "GLOBAL_POSITION_INT":
                t.append(m._timestamp)
                alt.append(m.alt * 1e-3)
            else:
                home.append(m.altitude * 1e-3)
    finally:
        mlog.close()
    return np.array(t), np.array(alt), np.array(home)


def _first_setpoint_alt(path: Path) -> float:
    """AMSL altitude of the agent's first offboard setpoint (its latched home + ALT)."""
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        m = mlog.recv_match(type="SET_POSITION_TARGET_GLOBAL_INT")
    finally:
        mlog.close()
    assert m is not None and m.coordinate_frame == M.MAV_FRAME_GLOBAL_INT
    return float(m.alt)


@pytest.fixture(scope="module")
def story(tmp_path_factory):
    if not PX4_DIR:
        pytest.skip(f"needs a PX4 SITL build (${ENV_DIR})")
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    d = tmp_path_factory.mktemp("px4-sih")
    h = HarnessProcess(d / "sitl", "--vehicles", "1", "--autopilot", "px4", "--tcp-base", "0",
                       "--udp-base", "0", "--link-base", "0", timeout=60.0)
    res: dict = {"personality": "px4", "dir": d, "harness_ready_s": h.ready_after}
    a = pilot = None
    t0 = time.monotonic()
    try:
        ep = h.endpoints
        v = ep["vehicles"][0]
        res["endpoint"] = v
        res["origin"] = ep["origin"]
        a = story_agent(d, ep["origin"], v["udp"], lead_s=30.0)
        a.wait_for(lambda: len(a.json("metrics.json")) >= 1, 120, "one period")
        res["first_period_s"] = time.monotonic() - t0
        res["status_flying"] = a.json("status.json")
        # a pilot takes it, through the harness's proxy of the GCS link ...
        pilot = Pilot(v["gcs"], v["sysid"])
        takeover_and_stop(a, pilot, "px4", res, period_timeout=90.0)
        # PX4's AUTO.LOITER brakes, overshoots and creeps back for several seconds
        time.sleep(6.0)
    finally:
        if pilot is not None:
            pilot.close()
        if a is not None:
            a.stop()
        res["harness_rc"] = h.stop()
    tlog = d / "sitl" / "vehicle1-autopilot.tlog"
    res["track"] = _track(tlog, 1, res["origin"])
    res["t"], res["amsl"], res["home_alt"] = _amsl(tlog, 1)
    res["setpoint_amsl"] = _first_setpoint_alt(d / "agent1" / "agent1-autopilot.tlog")
    return res


@real_px4
def test_the_harness_serves_real_px4(story):
    v = story["endpoint"]
    assert v["personality"] == "px4" and v["tcp"] is None and v["serial1"] is None
    assert v["udp"] == "udpout:127.0.0.1:14580" and v["udp_remote"] == "udpin:127.0.0.1:14540"
    assert v["autopilot"]["command"][1:] == ["-i", "0", "-d"]
    assert v["autopilot"]["env"]["PX4_PARAM_MAV_SYS_ID"] == "1"
    assert story["harness_rc"] == 0
    # the agent flew real PX4: its own autopilot type
    assert story["status_flying"]["autopilot_type"] == M.MAV_AUTOPILOT_PX4


@real_px4
def test_bringup_reaches_the_altitude(story):
    check_bringup_order(story["kinds"])
    check_px4_preflight(story)
    st = story["status_flying"]
    assert abs(st["rel_alt"] - ALT) < 0.5, st["rel_alt"]
    # The agent flies AMSL setpoints from the home it latched after arming; PX4 SIH moves its
    # HOME_POSITION (and relative_alt with it) by up to ~2 m for 120 s after takeoff
    # (docs/design.md, "Autopilots"), so the height is judged AMSL, above that latched home: from
    # arriving at the start until the pilot takes over, and over the last 5 s before the
    # SIGINT.  (In between the vehicle settles back from the pilot's hold point, which PX4's
    # AUTO.LOITER may have put some decimetres higher, to the agent's altitude.)
    home = story["setpoint_amsl"] - ALT
    homes = story["home_alt"]
    assert homes.min() - 0.01 <= home <= homes.max() + 0.01, (home, homes.min(), homes.max())
    track, t, amsl = story["track"], story["t"], story["amsl"]
    at_start = np.flatnonzero(np.linalg.norm(track[:, :2] - START, axis=1) < 0.5)
    assert at_start.size
    after = np.arange(len(t)) >= at_start[0]
    sigint = story["sigint_unix"]
    for window in (after & (t < story["pilot_unix"]), (t > sigint - 5.0) & (t < sigint)):
        held = amsl[window] - home
        assert held.size and np.all(np.abs(held - ALT) < 0.5), (held.min(), held.max())


@real_px4
def test_periods_with_probing_moves(story):
    _periods_with_probing_moves(story)


@real_px4
def test_a_pilot_takes_over_and_gives_back(story):
    assert story["hold_ack"] == M.MAV_RESULT_ACCEPTED
    assert _name(story["mode_in_pilot"]) == "AUTO.LOITER"
    sp = story["status_pilot"]
    assert sp["state"] == "pilot" and sp["mode_name"] == "AUTO.LOITER"
    assert sp["mavsdk"]["hold_setpoints"] >= 5   # streaming on, so OFFBOARD is possible
    assert story["back_ack"] == M.MAV_RESULT_ACCEPTED
    ev = [e for e in story["events"] if e["kind"] == "state pilot -> ready"]
    assert ev and ev[0]["detail"] == "OFFBOARD again"
    assert len(story["records"]) >= 2


@real_px4
def test_sigint_leaves_the_vehicle_holding(story):
    hb = story["mode_after"]
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert _name(hb) == "AUTO.LOITER"
    assert not any("Failsafe" in t for t in story["texts_after"]), story["texts_after"]
    st = story["status"]
    assert st["state"] == "stopped" and story["kinds"][-1] == "stopped"
    assert st["mavsdk"]["params_changed"] == {}
    track, t = story["track"], story["t"]
    # still over its last two seconds, some 13 s after the SIGINT
    assert np.ptp(track[t > t[-1] - 2.0, :2], axis=0).max() < 0.5
    assert math.dist(track[-1, :2], st["position"]) < 3.0


@real_px4
def test_check_and_apply_against_real_px4(tmp_path):
    """``mavswarm agent --check`` on PX4 as it boots fails (its defaults are not the agent's),
    ``--check --apply`` sets the fence and failsafe and passes, on PX4's offboard link as a
    companion takes it (``udpin`` on 14540 + i: PX4 answers only its first sender)."""
    from tests.test_preflight import _check

    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "1", "--autopilot", "px4",
                       "--tcp-base", "0", "--udp-base", "0", "--link-base", "0", timeout=60.0)
    try:
        conn = h.endpoints["vehicles"][0]["udp_remote"]
        rc, text, rep = _check(tmp_path, "before", conn)
        assert rc == 1 and rep["autopilot"] == "PX4", text
        assert {r["item"] for r in rep["rows"] if not r["ok"]} == \
            {"COM_OBL_RC_ACT", "GF_ACTION", "geofence"}, text
        rc, text, rep = _check(tmp_path, "apply", conn, "--apply")
        assert rc == 0 and rep["pass"], text
        assert {r["item"]: r["got"] for r in rep["rows"]}["geofence"] == "same"
    finally:
        h.stop()
