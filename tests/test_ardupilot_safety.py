"""ArduPilot's own fence and GCS failsafe, set by the agent before it arms (issue 16, agent side).

Against a scripted ArduCopter 4.7 (``tests.arducopter_standin``: sans-IO, virtual time,
answering as measured on ArduCopter 4.7 SITL), the agent's pymavlink backend:

1. uploads the widened workspace as an inclusion fence, sets ``FENCE_*`` and the GCS failsafe,
   downloads the fence and reads every parameter back, and only then arms; the older
   ``SYSID_MYGCS`` name is found and used;
2. does not arm with a corrupted download, an upload refused by ``MISSION_ACK`` or a refused
   parameter, and says which row failed (and tries again);
3. after a failsafe's RTL (its own heartbeats stopped: the GCS failsafe fired) does not take
   the vehicle back into GUIDED, nor does an agent restarted next to a vehicle armed in RTL;
4. logs a target the vehicle does not follow (ArduCopter ignores one outside its fence);
5. ``mavswarm agent --check`` against the stand-in over UDP loopback: the fence off fails and
   exits 1, ``--apply`` sets it and passes, a second check passes with exit 0.  (Against the
   stand-in: ``mavswarm sitl``'s ArduCopter does not store a fence yet.)
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import AUTOPILOT, Agent, AgentConfig
from onboard.config import ConfigError, agent_document, parse_agent_config
from onboard.geo import Geodetic, geodetic_to_ned
from onboard.mission_proto import MissionClient, inclusion_polygon_items
from onboard.preflight import AutopilotSafety, fence_points
from onboard.runtime import run_check
from onboard.safety import polygon_halfplanes
from onboard.setpoint_watch import SetpointWatch
from tests.arducopter_standin import GUIDED, RTL, StandIn

M = mavlink2
ORIGIN = Geodetic(49.2574, -123.2432, 80.0)
WORKSPACE = np.array([[-50.0, -50.0], [150.0, -50.0], [150.0, 100.0], [-50.0, 100.0]])
SAFETY = AutopilotSafety(preflight=True)


def config(**kw: object) -> AgentConfig:
    base = {"id": 1, "sysid": 1, "origin": ORIGIN, "radios": {}, "workspace": WORKSPACE,
            "altitude_m": 10.0, "start": (20.0, 10.0), "mission_start_unix": 1.7e9 + 3600.0}
    return AgentConfig(**{**base, **kw})


class Rig:
    """One agent and the stand-in on a virtual clock; ``hung`` stops the agent (its bytes in
    both directions wait, as in a hung process's socket buffers)."""

    def __init__(self, v: StandIn, safety: AutopilotSafety | None = SAFETY, **kw: object
                 ) -> None:
        self.v = v
        self.a = Agent(config(**kw), autopilot_safety=safety)
        self.t = 0.0
        self.hung = False
        self._held = b""

    def run(self, until: float, dt: float = 0.01, stop: Callable[[], bool] | None = None
            ) -> None:
        while self.t < until and not (stop is not None and stop()):
            if not self.hung:
                out = self.a.run(self.t).get(AUTOPILOT)
                if out:
                    self.v.feed(out, self.t)
            back = self.v.poll(self.t)
            if self.hung:
                self._held += back
            elif back or self._held:
                self.a.deliver(AUTOPILOT, self._held + back, self.t)
                self._held = b""
            self.t = round(self.t + dt, 3)

    def kinds(self) -> list[str]:
        return [k for _, k, _ in self.a.events]


def test_the_agent_sets_the_fence_and_failsafe_reads_them_back_then_arms():
    v = StandIn()
    r = Rig(v)
    r.run(40.0, stop=lambda: r.a.state == "ready")
    assert r.a.state == "ready", r.a.events
    want = fence_points(WORKSPACE, ORIGIN, SAFETY.fence_margin_m)
    got = v.polygon()
    assert len(got) == 4 and max(abs(a - b) for p, q in zip(want, got, strict=True)
                                 for a, b in zip(p, q, strict=True)) < 1e-7
    assert [m.command for m in v.fence] == [M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * 4
    # every setpoint the safety filter allows (the workspace) is fence_margin_m inside it
    local = np.array([geodetic_to_ned(ORIGIN, lat, lon, 0.0)[1::-1] for lat, lon in got])
    normals, b = polygon_halfplanes(local)
    clearance = min(float(np.min(b - normals @ w)) for w in WORKSPACE)
    assert clearance == pytest.approx(SAFETY.fence_margin_m, abs=0.05)
    assert {m.param1 for m in v.fence} == {4.0} and {m.frame for m in v.fence} == {5}
    assert "Fence Indexed OK" in v.texts and v.params["FENCE_TOTAL"] == 6
    p = v.params
    assert (p["FENCE_ENABLE"], p["FENCE_TYPE"], p["FENCE_ACTION"]) == (1, 5, 1)
    assert (p["FENCE_ALT_MAX"], p["FENCE_MARGIN"]) == (100.0, 2.0)
    assert (p["MAV_GCS_SYSID"], p["FS_GCS_ENABLE"], p["FS_GCS_TIMEOUT"]) == (1, 1, 5.0)
    # order: upload, parameters (FENCE_ENABLE after the fence's other keys), download, reads,
    # then GUIDED and arming
    sets = [m.param_id for m in v.sent("PARAM_SET")]
    assert sets == ["FENCE_TYPE", "FENCE_ALT_MAX", "FENCE_ACTION", "FENCE_MARGIN",
                    "FENCE_ENABLE", "MAV_GCS_SYSID", "FS_GCS_TIMEOUT", "FS_GCS_ENABLE"]
    kinds = [(t, m.get_type()) for t, m in v.got]
    t_arm = v.commands(M.MAV_CMD_COMPONENT_ARM_DISARM)[0]
    t_mode = v.commands(M.MAV_CMD_DO_SET_MODE)[0]
    last_read = max(t for t, k in kinds if k == "PARAM_REQUEST_READ")
    last_dl = max(t for t, k in kinds if k == "MISSION_REQUEST_INT")
    first_set = min(t for t, k in kinds if k == "PARAM_SET")
    last_item = max(t for t, k in kinds if k == "MISSION_ITEM_INT")
    assert last_item < first_set < last_dl < last_read < t_mode < t_arm
    assert len(v.sent("MISSION_ACK")) == 1          # the download's end
    rows = r.a.autopilot.preflight
    assert rows and all(row["ok"] for row in rows), rows
    assert {row["item"] for row in rows} >= {"fence upload", "geofence", "FENCE_ENABLE",
                                             "MAV_GCS_SYSID", "FS_GCS_ENABLE"}
    # the agent heartbeats the vehicle as its GCS: about 1 Hz
    hb = [t for t, m in v.got if m.get_type() == "HEARTBEAT"]
    assert 0.8 * r.t <= len(hb) <= 1.2 * r.t + 1


def test_older_releases_gcs_id_parameter_is_found_and_set():
    v = StandIn(gcs_param="SYSID_MYGCS")
    r = Rig(v)
    r.run(40.0, stop=lambda: r.a.armed)
    assert r.a.armed and v.params["SYSID_MYGCS"] == 1
    assert "MAV_GCS_SYSID" not in [m.param_id for m in v.sent("PARAM_SET")]


@pytest.mark.parametrize("fault,row,shows", [
    ("corrupt", "geofence", "differs by"),
    ("ack", "fence upload", "MISSION_ACK MAV_MISSION_ERROR"),
    ("refuse", "FS_GCS_ENABLE", "PARAM_SET refused"),
])
def test_a_bad_reply_keeps_it_from_arming_with_a_clear_message(fault, row, shows, caplog):
    v = StandIn()
    if fault == "corrupt":
        v.corrupt_vertex = 2
    elif fault == "ack":
        v.ack_error = M.MAV_MISSION_ERROR
    else:
        v.refuse = {"FS_GCS_ENABLE"}
    r = Rig(v)
    with caplog.at_level("ERROR"):
        r.run(20.0)
    assert not v.armed and not v.commands(M.MAV_CMD_COMPONENT_ARM_DISARM)
    assert not v.commands(M.MAV_CMD_DO_SET_MODE)
    rows = {x["item"]: x for x in r.a.autopilot.preflight}
    assert not rows[row]["ok"] and shows in rows[row]["got"], rows
    failing = [x["item"] for x in r.a.autopilot.preflight if not x["ok"]]
    # (after a refused upload nothing is set: the table shows the vehicle's own values)
    assert failing[0] == row and (fault == "ack" or failing == [row]), failing
    text = caplog.text
    assert "not arming" in text and row in text and "FAIL" in text
    assert r.a.counters["refused"] >= 2                # tried again, every 5 s
    assert len(v.sent("MISSION_COUNT")) >= 2
    if fault == "ack":    # nothing set on a fence the vehicle did not store
        assert not v.sent("PARAM_SET")


def test_no_answer_fails_after_the_protocols_retries():
    sent = []
    mc = MissionClient(lambda m, t: sent.append((t, m.get_type())), (1, 1), (1, 191))
    mc.upload(0.0, inclusion_polygon_items([(49.0, -123.0), (49.0, -122.9), (49.1, -122.9)]))
    vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)
    other = M.MAVLink_mission_request_message(1, 190, 0, M.MAV_MISSION_TYPE_FENCE)
    other.pack(vehicle)   # (sets its source ids)
    mc.handle(other, 0.1)                   # another client's upload: not answered
    assert [k for _, k in sent] == ["MISSION_COUNT"]
    t = 0.0
    while mc.busy:
        t = mc.deadline()
        mc.poll(t)
    assert mc.state == "failed" and "after 5 retries" in mc.error
    assert [k for _, k in sent] == ["MISSION_COUNT"] * 6
    assert [round(t, 2) for t, _ in sent] == [0.0, 1.5, 3.0, 4.5, 6.0, 7.5]


def test_after_the_gcs_failsafe_the_agent_does_not_take_guided_back():
    v = StandIn()
    r = Rig(v)
    r.run(60.0, stop=lambda: r.a.state == "ready")
    assert r.a.state == "ready" and v.mode == GUIDED
    modes_before = len(v.commands(M.MAV_CMD_DO_SET_MODE))
    r.hung = True                                      # the companion hangs: no heartbeats
    r.run(r.t + 7.0)
    assert v.mode == RTL and "GCS Failsafe" in v.texts
    r.hung = False                                     # back: heartbeats again
    r.run(r.t + 20.0)
    assert "GCS Failsafe Cleared" in v.texts and v.mode == RTL
    assert r.a.state == "pilot", r.a.events[-3:]
    assert len(v.commands(M.MAV_CMD_DO_SET_MODE)) == modes_before
    # a pilot gives it back: the agent takes it up where it is
    v.mode = GUIDED
    r.run(r.t + 3.0)
    assert r.a.state == "ready"


def test_a_restarted_agent_leaves_a_vehicle_armed_in_rtl_alone():
    v = StandIn()
    r = Rig(v)
    r.run(60.0, stop=lambda: r.a.state == "ready")
    v.mode = RTL                                       # its failsafe took it
    n = len(v.got)
    r2 = Rig(v)                                        # a new agent process
    r2.t = r.t
    r2.run(r.t + 20.0)
    new = [m for _, m in v.got[n:]]
    assert r2.a.state == "pilot" and "found armed in RTL: not taken" in \
        [d for _, _, d in r2.a.events]
    cmds = {m.command for m in new if m.get_type() == "COMMAND_LONG"}
    assert M.MAV_CMD_DO_SET_MODE not in cmds and M.MAV_CMD_COMPONENT_ARM_DISARM not in cmds
    assert M.MAV_CMD_NAV_TAKEOFF not in cmds
    # checked, not changed in flight
    kinds = {m.get_type() for m in new}
    assert "PARAM_SET" not in kinds and "MISSION_COUNT" not in kinds
    assert "MISSION_REQUEST_LIST" in kinds
    assert r2.a.autopilot.preflight and all(x["ok"] for x in r2.a.autopilot.preflight)
    assert v.mode == RTL


def test_a_target_not_followed_is_a_logged_fault(caplog):
    v = StandIn()
    r = Rig(v, safety=None)
    r.run(30.0, stop=lambda: r.a.state == "to_start")
    v.ignore_targets = True          # as ArduCopter does with a target outside its fence
    with caplog.at_level("WARNING"):
        r.run(r.t + 15.0)
    assert r.a.counters["setpoints_not_followed"] == 1
    assert "setpoint not followed" in r.kinds()
    assert "not followed" in caplog.text


def test_the_setpoint_watch():
    w = SetpointWatch(bound_s=5.0)
    w.setpoint(0.0, np.array([10.0, 0.0]), np.array([0.0, 0.0]))
    assert w.position(4.9, np.array([0.0, 0.0])) is None
    assert "not followed" in w.position(5.1, np.array([0.0, 0.0]))
    assert w.position(6.0, np.array([0.0, 0.0])) is None          # once per target
    w.setpoint(7.0, np.array([20.0, 0.0]), np.array([0.0, 0.0]))
    assert w.position(8.0, np.array([2.0, 0.0])) is None          # progress
    assert w.position(20.0, np.array([2.0, 0.0])) is None
    w.setpoint(21.0, np.array([2.5, 0.0]), np.array([2.0, 0.0]))  # too close to judge
    assert w.position(30.0, np.array([2.0, 0.0])) is None


def test_config_keys_per_autopilot_and_errors_name_the_key():
    doc = {"id": 1, "origin": {"lat": 49.0, "lon": -123.0, "alt": 0.0},
           "workspace": {"polygon": [[-50, -50], [150, -50], [150, 100], [-50, 100]]}}
    af = parse_agent_config(doc, "a.toml")
    assert af.ardupilot_safety is None                  # off unless asked on the mavlink backend
    af = parse_agent_config({**doc, "autopilot": {"preflight": True,
                                                  "fence_action": "smart_rtl",
                                                  "gcs_loss_s": 3.0,
                                                  "gcs_loss_action": "land"}}, "a.toml")
    s = af.ardupilot_safety
    assert s is not None and (s.fence_action, s.gcs_loss_s, s.gcs_loss_action) == \
        ("smart_rtl", 3.0, "land")
    assert parse_agent_config({**doc, "autopilot": {"backend": "mavsdk"}},
                              "a.toml").ardupilot_safety is None
    # a written document keeps the keys (mavswarm configs: agent_document(..., safety=))
    back = parse_agent_config(agent_document(af.config, "mavlink", safety=s), "b.toml")
    assert back.ardupilot_safety == s
    assert "preflight" not in agent_document(af.config, "mavlink")["autopilot"]
    for ap, key in (({"backend": "mavsdk", "fence_action": "smart_rtl"}, "fence_action"),
                    ({"preflight": "yes"}, "preflight"),
                    ({"gcs_loss_action": "explode"}, "gcs_loss_action"),
                    ({"gcs_loss_s": 1.0}, "gcs_loss_s"),
                    ({"preflight": True, "fence_margin_m": 1.0}, "fence_avoid_margin_m"),
                    ({"preflight": True, "fence_alt_max_m": 20.0}, "fence_alt_max_m")):
        with pytest.raises(ConfigError, match=f"autopilot.{key}"):
            parse_agent_config({**doc, "flight": {"altitude_m": 20.0}, "autopilot": ap},
                               "a.toml")


# ---------------------------------------------------------------------------------------------
# mavswarm agent --check, over UDP loopback
class UdpStandIn:
    """The stand-in behind a UDP socket on a free loopback port, in real time (a thread)."""

    def __init__(self, v: StandIn) -> None:
        self.v = v
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.peer = None
        self._stop = threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, self.peer = self.sock.recvfrom(65536)
                self.v.feed(data, time.monotonic() - self.t0)
            except TimeoutError:
                pass
            out = self.v.poll(time.monotonic() - self.t0)
            if out and self.peer is not None:
                self.sock.sendto(out, self.peer)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5.0)
        self.sock.close()


def test_agent_check_fails_with_the_fence_off_and_passes_once_applied(tmp_path: Path, capsys):
    doc = {"id": 1, "origin": {"lat": ORIGIN.lat, "lon": ORIGIN.lon, "alt": ORIGIN.alt},
           "workspace": {"polygon": WORKSPACE.tolist()}, "autopilot": {"preflight": True}}
    af = parse_agent_config(doc, "a.toml")
    srv = UdpStandIn(StandIn())
    try:
        conn = f"udpout:127.0.0.1:{srv.port}"
        t0 = time.monotonic()
        assert run_check(af, conn, tmp_path / "before") == 1
        before_s = time.monotonic() - t0
        out = capsys.readouterr().out
        rep = json.loads((tmp_path / "before" / "check.json").read_text())
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert {"FENCE_ENABLE", "geofence", "FS_GCS_ENABLE", "MAV_GCS_SYSID",
                "FENCE_TOTAL"} <= failing, out
        assert "ARMING_CHECK" not in failing and "BATT_FS_LOW_ACT" not in failing
        assert "pre-arm checks" not in failing and "GPS fix" not in failing
        assert "FAIL" in out and not rep["pass"]
        assert not srv.v.sent("PARAM_SET") and not srv.v.sent("MISSION_COUNT")   # reads only
        assert run_check(af, conn, tmp_path / "apply", apply=True) == 0, capsys.readouterr()
        assert srv.v.params["FENCE_ENABLE"] == 1 and len(srv.v.fence) == 4
        assert run_check(af, conn, tmp_path / "after") == 0
        out = capsys.readouterr().out
        assert "PASS: ready to arm" in out
        assert json.loads((tmp_path / "after" / "check.json").read_text())["pass"]
        assert before_s < 30.0
    finally:
        srv.close()


@pytest.mark.slow   # real agent processes (about 15 s): run by .ci/run after the default suite
def test_a_killed_agent_hands_the_vehicle_to_the_gcs_failsafe_and_a_restart_leaves_it(
        tmp_path: Path):
    """``mavswarm agent`` processes against the stand-in over UDP loopback, in real time: the
    agent sets everything and arms; SIGKILL; the GCS failsafe fires within ``gcs_loss_s`` and
    a heartbeat; a restarted agent finds the vehicle armed in RTL and leaves it there."""
    import signal

    from tests.test_runtime import AgentProcess, agent_config, write_toml

    v = StandIn()
    srv = UdpStandIn(v)
    doc = agent_config(1, {"lat": ORIGIN.lat, "lon": ORIGIN.lon, "alt": ORIGIN.alt},
                       mission_start=1.7e9 + 3600.0,
                       flight={"altitude_m": 5.0, "start": [8.0, 4.0]},
                       workspace={"polygon": WORKSPACE.tolist()},
                       autopilot={"preflight": True, "gcs_loss_s": 3.0})
    cfg = write_toml(tmp_path / "a.toml", doc)
    conn = f"udpout:127.0.0.1:{srv.port}"
    out = tmp_path / "agent"
    try:
        a = AgentProcess(out, cfg, conn)
        try:
            a.wait_for(lambda: a.json("status.json")["state"] == "ready", 60, "ready")
            st = a.json("status.json")
            assert st["preflight"] and all(r["ok"] for r in st["preflight"]), st["preflight"]
            assert v.params["FS_GCS_ENABLE"] == 1 and v.params["FS_GCS_TIMEOUT"] == 3.0
            assert v.mode == GUIDED and v.armed
            t_kill = time.monotonic() - srv.t0
            assert a.stop(signal.SIGKILL) == -signal.SIGKILL
        finally:
            a.stop()
        deadline = time.monotonic() + 10.0
        while v.mode != RTL and time.monotonic() < deadline:
            time.sleep(0.05)
        assert v.mode == RTL and "GCS Failsafe" in v.texts
        hbs = [t for t, m in v.got if m.get_type() == "HEARTBEAT"]
        assert hbs[-1] <= t_kill + 0.1 and max(np.diff(hbs[-5:])) < 1.2   # 1 Hz to the kill
        assert v.failsafe_at - t_kill <= 3.0 + 1.0 + 0.1     # within gcs_loss_s + a heartbeat
        n = len(v.got)
        b = AgentProcess(out, cfg, conn)
        try:
            b.wait_for(lambda: b.json("status.json")["state"] == "pilot", 30, "pilot")
            time.sleep(3.0)
            assert b.json("status.json")["state"] == "pilot"
            assert b.stop(signal.SIGTERM) == 0
        finally:
            b.stop()
        new = [m for _, m in v.got[n:]]
        assert "GCS Failsafe Cleared" in v.texts and v.mode == RTL
        assert not [m for m in new if m.get_type() == "COMMAND_LONG" and m.command in (
            M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF)]
        assert not [m for m in new if m.get_type() in ("PARAM_SET", "MISSION_COUNT")]
    finally:
        srv.close()


# ---------------------------------------------------------------------------------------------
# against mavswarm sitl's simulated ArduCopter (its fence and GCS failsafe as measured)
@pytest.mark.slow   # real processes on mavswarm sitl (about 30 s): run by .ci/run
def test_against_mavswarm_sitl_fence_failsafe_kill_and_restart(tmp_path: Path):
    """The networked harness's ArduCopter: ``--check`` fails with the fence off; the agent
    sets everything, reads it back and arms; SIGKILL: the vehicle's own GCS failsafe takes it
    to RTL; a restarted agent leaves it there; ``--check`` then passes the agent's rows."""
    import signal

    from pymavlink import mavutil

    from tests.test_harness import HarnessProcess
    from tests.test_runtime import AgentProcess, agent_config, write_toml

    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--stream-rate", "0")
    try:
        ep = h.endpoints
        doc = agent_config(1, ep["origin"], mission_start=time.time() + 3600.0,
                           flight={"altitude_m": 5.0, "start": [4.0, 3.0]},
                           workspace={"polygon": WORKSPACE.tolist()},
                           autopilot={"preflight": True, "gcs_loss_s": 3.0})
        cfg = write_toml(tmp_path / "a.toml", doc)
        af = parse_agent_config(json.loads(json.dumps(doc)), str(cfg))
        tcp = ep["vehicles"][0]["tcp"]
        assert run_check(af, tcp, tmp_path / "check-before") == 1
        rep = json.loads((tmp_path / "check-before" / "check.json").read_text())
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert {"FENCE_ENABLE", "geofence", "FS_GCS_ENABLE", "MAV_GCS_SYSID"} <= failing
        out = tmp_path / "agent"
        a = AgentProcess(out, cfg, ep["vehicles"][0]["udp"])
        try:
            a.wait_for(lambda: a.json("status.json")["state"] == "ready", 90, "ready")
            st = a.json("status.json")
            assert st["preflight"] and all(r["ok"] for r in st["preflight"]), st["preflight"]
            assert "Fence Indexed OK" in st["autopilot_texts"], st["autopilot_texts"]
            listen = mavutil.mavlink_connection(tcp, source_system=254,
                                                dialect="ardupilotmega")
            t_kill, t_kill_unix = time.monotonic(), time.time()   # (tlogs: Unix time)
            assert a.stop(signal.SIGKILL) == -signal.SIGKILL
        finally:
            a.stop()
        try:   # (a listener, not a GCS: it sends nothing)
            hb, seen, t_rtl = wait_for_rtl(listen, t_kill, sysid=1)
        finally:
            listen.close()
        assert hb is not None and hb.custom_mode == 6 and "GCS Failsafe" in seen, (hb, seen)
        assert t_rtl <= 3.0 + 1.0 + 0.5, t_rtl       # gcs_loss_s + a heartbeat (+ the sim's)
        b = AgentProcess(out, cfg, ep["vehicles"][0]["udp"])
        try:
            b.wait_for(lambda: b.json("status.json")["state"] == "pilot", 30, "pilot")
            time.sleep(3.0)
            st = b.json("status.json")
            assert st["state"] == "pilot" and st["mode_name"] == "RTL", st["state"]
            texts = st["autopilot_texts"]
            assert b.stop(signal.SIGTERM) == 0
        finally:
            b.stop()
        assert "GCS Failsafe Cleared" in texts, texts     # its heartbeats back: stays in RTL
        ev = json.loads((out / "events.json").read_text())
        assert any("found armed in RTL: not taken" in e["detail"] for e in ev)
        # the restarted run sent no mode change, arming, takeoff, parameter or fence upload
        mlog = mavutil.mavlink_connection(str(out / "agent1-autopilot.tlog"),
                                          dialect="ardupilotmega")
        after: list[str] = []
        try:
            while (m := mlog.recv_match()) is not None:
                if m.get_srcComponent() == 191 and m._timestamp >= t_kill_unix:
                    after.append(m.get_type() if m.get_type() != "COMMAND_LONG"
                                 else f"cmd{m.command}")
        finally:
            mlog.close()
        assert f"cmd{M.MAV_CMD_DO_SET_MODE}" not in after and "PARAM_SET" not in after
        assert f"cmd{M.MAV_CMD_COMPONENT_ARM_DISARM}" not in after
        assert "MISSION_COUNT" not in after and "HEARTBEAT" in after
        # what the agent set is still there: its rows pass (the sim has no BATT_* parameters)
        run_check(af, tcp, tmp_path / "check-after")
        rep = json.loads((tmp_path / "check-after" / "check.json").read_text())
        failing = {r["item"] for r in rep["rows"] if not r["ok"]}
        assert failing <= {"BATT_MONITOR", "BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT"}, failing
    finally:
        h.stop()


def test_a_vehicle_a_pilot_arms_during_a_failing_check_is_not_taken():
    v = StandIn()
    v.corrupt_vertex = 1
    r = Rig(v)
    r.run(8.0)
    assert not v.armed and r.a.counters["refused"] >= 1
    v.armed, v.mode, v.corrupt_vertex = True, 5, None     # a pilot arms it, in LOITER
    n = len(v.got)
    r.run(30.0)
    new = [m for _, m in v.got[n:]]
    assert not [m for m in new if m.get_type() in ("PARAM_SET", "MISSION_COUNT")]
    assert not [m for m in new if m.get_type() == "COMMAND_LONG" and m.command in (
        M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF)]
    assert r.a.state == "pilot" and v.mode == 5
    assert all(x["ok"] for x in r.a.autopilot.preflight)   # checked, as it is


def wait_for_rtl(listen: Any, t_kill: float, sysid: int, compid: int | None = None,
                 within_s: float = 10.0) -> tuple[Any, list[str], float]:
    """After an agent was killed at ``t_kill`` (monotonic): the vehicle's heartbeats and texts
    until it shows RTL (custom mode 6) or ``within_s`` pass; (last heartbeat, texts, seconds
    from the kill to it)."""
    hb, seen = None, []
    while time.monotonic() - t_kill < within_s and (hb is None or hb.custom_mode != 6):
        m = listen.recv_match(type=["HEARTBEAT", "STATUSTEXT"], blocking=True, timeout=1.0)
        if m is not None and m.get_type() == "STATUSTEXT":
            seen.append(m.text)
        elif m is not None and m.get_srcSystem() == sysid and \
                (compid is None or m.get_srcComponent() == compid):
            hb = m
    return hb, seen, time.monotonic() - t_kill
