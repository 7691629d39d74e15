"""The autopilot interface and its two backends (``onboard.autopilot``).

1. The pymavlink backend alone (sans-IO) against a ``SimVehicle``: command order, events in
   the shared frame, a global setpoint flown to.
2. The core with a MAVSDK-style backend: events in, bring-up and targets out.
3. Both backends in real ``mavswarm agent`` processes against ``mavswarm sitl`` (one vehicle
   each, at the same time): bring-up, the start point, then one period whose two SPSA
   perturbation points the vehicle must visit; positions from the harness's own tlog.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import Agent, AgentConfig
from onboard.autopilot import (
    STREAMS,
    Bringup,
    Clock,
    Heartbeat,
    Landed,
    MavlinkAutopilot,
    MavsdkAutopilot,
    ModeHandshake,
    Position,
    Refused,
    VehicleReader,
)
from onboard.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from onboard.mavio import MavPort
from sitl.vehicle import SimVehicle, VehicleConfig
from tests.test_harness import HarnessProcess
from tests.test_runtime import AgentProcess, agent_config, write_toml

M = mavlink2
ORIGIN = Geodetic(49.2574, -123.2432, 80.0)


def test_mavlink_backend_brings_a_vehicle_up_and_flies_it_to_a_point():
    home = ned_to_geodetic(ORIGIN, 20.0, 40.0, 0.0)    # its own EKF origin, 40 m E, 20 m N
    v = SimVehicle(VehicleConfig(sysid=3, home=home, epoch_unix=1.7e9))
    port = MavPort(3, 191)
    ap = MavlinkAutopilot(port, 3, ORIGIN)
    events: list[tuple[float, object]] = []
    sent: list[object] = []
    parser = M.MAVLink(None)
    started = went = False
    t = 0.0
    while t < 60.0:
        for data in v.poll(t).values():
            for ev in ap.feed(data, t):
                events.append((t, ev))
                if isinstance(ev, Heartbeat) and not started:
                    ap.start_bringup(t, 12.0, True)
                    started = True
        ap.poll(t)
        if not went and any(isinstance(e, Position) and e.rel_alt > 11.0 for _, e in events):
            ap.goto(t, 55.0, 10.0, 12.0)
            went = True
        out = port.take()
        if out:
            sent += parser.parse_buffer(out) or []
            v.receive_bytes(0, out, t)
        t = round(t + 0.05, 2)
    cmds = [m.command for m in sent if m.get_type() == "COMMAND_LONG"]
    order = list(dict.fromkeys(cmds))
    assert order == [M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_DO_SET_MODE,
                     M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF]
    intervals = [(m.param1, m.param2) for m in sent if m.get_type() == "COMMAND_LONG"
                 and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert sorted(set(intervals)) == sorted((float(k), 1e6 / hz) for k, hz in STREAMS.items())
    steps = [e.step for _, e in events if isinstance(e, Bringup)]
    assert steps == ["armed", "takeoff accepted"]
    refused = [e for _, e in events if isinstance(e, Refused)]
    assert all(r.command == "arm" and r.result == M.MAV_RESULT_FAILED for r in refused)
    assert len(refused) == len([c for c in ap.commands.refused])
    hbs = [e for _, e in events if isinstance(e, Heartbeat)]
    assert not hbs[0].guided and hbs[-1].guided and hbs[-1].armed and hbs[-1].mode == 4
    clocks = [(t, e.unix_s) for t, e in events if isinstance(e, Clock)]
    assert clocks and all(abs(u - (1.7e9 + tt)) < 0.06 for tt, u in clocks)
    # positions in the shared frame: it took off at its home, 40 m E / 20 m N of the origin
    # (ArduPilot sends lat = lon = 0 until its EKF has a position; those are not positions)
    pos = [e for _, e in events if isinstance(e, Position)]
    assert all(math.hypot(e.east, e.north) < 1e4 for e in pos)
    assert len(pos) > 100
    assert math.dist((pos[0].east, pos[0].north), (40.0, 20.0)) < 0.01
    assert math.dist((pos[-1].east, pos[-1].north), (55.0, 10.0)) < 0.1
    assert abs(pos[-1].rel_alt - 12.0) < 0.1
    n, e, d = geodetic_to_ned(ORIGIN, v.position.lat, v.position.lon, v.position.alt)
    assert math.dist((e, n), (55.0, 10.0)) < 0.1 and abs(-d - 12.0) < 0.1
    sp = [m for m in sent if m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"]
    assert len(sp) == 1 and sp[0].coordinate_frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    g = ned_to_geodetic(ORIGIN, 10.0, 55.0, 0.0)
    assert (sp[0].lat_int, sp[0].lon_int) == (round(g.lat * 1e7), round(g.lon * 1e7))


def test_core_on_a_mavsdk_style_backend():
    ap = MavsdkAutopilot(1, ORIGIN)
    cfg = AgentConfig(id=1, sysid=1, origin=ORIGIN, radios={}, altitude_m=9.0,
                      start=(5.0, 5.0))
    a = Agent(cfg, autopilot=ap)
    assert "autopilot" not in a.ports
    a.on_vehicle(Heartbeat(False, 13, False), 0.0)   # STABILIZE: bring-up starts anyway
    assert ap.bringup == (9.0, True) and a.state == "bringup"
    a.on_vehicle(Refused("arm", M.MAV_RESULT_FAILED), 0.5)
    a.on_vehicle(Bringup("armed"), 1.0)
    a.on_vehicle(Heartbeat(True, 4, True, "GUIDED"), 1.1)
    a.on_vehicle(Bringup("takeoff accepted"), 1.2)
    a.on_vehicle(Clock(1.7e9), 1.2)
    assert a.state == "to_start" and a.counters["refused"] == 1
    assert a.shared_time(2.2) == pytest.approx(1.7e9 + 1.0)
    # the takeoff is over by the autopilot's landed state, in two reports, never one
    a.on_vehicle(Landed(M.MAV_LANDED_STATE_TAKEOFF), 1.5)
    a.on_vehicle(Position(0.0, 0.0, 9.0), 2.0)
    a.on_vehicle(Landed(M.MAV_LANDED_STATE_IN_AIR), 2.0)
    a.run(2.0)
    assert ap.target is None
    a.on_vehicle(Landed(M.MAV_LANDED_STATE_IN_AIR), 2.1)
    a.run(2.1)
    assert ap.target == pytest.approx((5.0, 5.0, 9.0)) and ap.target_seq == 1
    a.run(3.5)   # re-sent each second by the core; the backend sends only changes
    assert a.counters["setpoints"] == 2 and ap.target_seq == 1
    # at the start: two position reports in a row within 2 m and 0.5 m of the altitude
    a.on_vehicle(Position(5.0, 5.0, 8.2), 4.0)
    a.on_vehicle(Position(5.0, 5.0, 8.9), 4.2)
    assert a.state == "to_start"
    a.on_vehicle(Position(5.0, 5.0, 9.0), 4.4)
    assert a.state == "ready"
    a.on_vehicle(Heartbeat(True, 5, False, "LOITER"), 5.0)   # a pilot switched to LOITER
    assert a.state == "pilot" and a.mode_name == "LOITER"
    assert a.run(5.1) == {}                            # nothing on any port (none exist)
    a.on_vehicle(Heartbeat(True, 4, True, "GUIDED"), 6.0)   # ... and gave it back
    assert a.state == "ready"
    a.stop(7.0, "SIGINT")
    assert a.state == "stopped" and a.run(8.0) == {}
    assert [e[1] for e in a.events[-2:]] == ["state ready -> stopped", "stopped"]


def test_mode_handshake_a_stale_heartbeat_is_not_a_pilot():
    hs = ModeHandshake(confirm_s=5.0)
    assert not hs.guided(False, 0.0)          # nothing asked for: another mode is a pilot's
    hs.begin()
    assert hs.guided(False, 1.0)              # bring-up: PX4's own TAKEOFF, LOITER
    hs.request(10.0)                          # offboard asked for ...
    assert hs.guided(False, 10.3)             # ... a heartbeat from before the switch
    assert hs.guided(True, 10.8) and hs.confirmed
    assert not hs.guided(False, 20.0)         # after the switch: a pilot's
    assert hs.guided(True, 30.0)              # given back
    hs2 = ModeHandshake(confirm_s=5.0)
    hs2.begin()
    hs2.request(40.0)                         # asked and acked (PX4 acks ACCEPTED first) ...
    assert hs2.guided(False, 45.5) and not hs2.overdue(44.0)
    assert hs2.overdue(45.5)                  # ... never seen in 5 s: the backend asks again


def test_reader_names_modes_of_both_autopilots():
    from onboard.modes import PX4_AUTO, PX4_AUTO_LOITER, px4_custom_mode
    r = VehicleReader(2, ORIGIN)
    mav = M.MAVLink(None, srcSystem=2, srcComponent=1)

    def hb(autopilot, custom):
        m = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, 0, custom, 3, 3)
        m.pack(mav)
        return r.handle(mav.decode(bytearray(m.pack(mav))), 0.0)[0]

    assert hb(M.MAV_AUTOPILOT_ARDUPILOTMEGA, 4).name == "GUIDED"
    ev = hb(M.MAV_AUTOPILOT_PX4, px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER))
    assert ev.name == "AUTO.LOITER" and not ev.guided and r.px4


# ---------------------------------------------------------------------------------------------
# both backends against the networked simulated vehicle
TIMING = {"flood_s": 1.0, "move_s": 3.0, "dwell_s": 1.0}
EPS = 3.0
START = {1: (12.0, 8.0), 2: (40.0, -6.0)}
BACKEND = {1: "mavlink", 2: "mavsdk"}


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    d = tmp_path_factory.mktemp("autopilot")
    h = HarnessProcess(d / "sitl", "--vehicles", "2", "--spacing", "30", "--tcp-base", "0",
                       "--udp-base", "0", "--link-base", "0")
    agents: dict[int, AgentProcess] = {}
    t0 = time.monotonic()
    try:
        ep = h.endpoints
        mission_start = time.time() + 16.0
        for v in ep["vehicles"]:
            vid = v["id"]
            cfg = write_toml(d / f"agent{vid}.toml", agent_config(
                vid, ep["origin"], mission_start=mission_start, timing=TIMING,
                flight={"altitude_m": 8.0 + 2 * vid, "start": list(START[vid])},
                algorithm={"eps": EPS}, autopilot={"backend": BACKEND[vid]}))
            agents[vid] = AgentProcess(d / f"agent{vid}", cfg, v["tcp"])
        for a in agents.values():
            a.wait_for(lambda a=a: len(a.json("metrics.json")) >= 1, 50, "one period")
        # then the move to the new iterate (a loaded machine stretches it beyond move_s)
        for a in agents.values():
            a.wait_for(lambda a=a: _settled(a), 20, "at the new iterate")
        for a in agents.values():
            assert a.stop() == 0
    finally:
        for a in agents.values():
            a.stop()
        h.stop()
    res = {"elapsed": time.monotonic() - t0, "dir": d, "origin": ep["origin"]}
    for vid, a in agents.items():
        res[vid] = {"status": a.json("status.json"), "kinds": a.kinds(),
                    "records": a.json("metrics.json"), "log": a.output()}
    return res


def _settled(a: AgentProcess) -> bool:
    st, rec = a.json("status.json"), a.json("metrics.json")
    return bool(rec) and st.get("position") is not None and \
        math.dist(st["position"], rec[0]["new_x"]) < 0.3


def _track(path, sysid, origin) -> np.ndarray:
    """(east, north, rel_alt) of every GLOBAL_POSITION_INT the vehicle sent on a port."""
    o = Geodetic(origin["lat"], origin["lon"], origin["alt"])
    out = []
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (m := mlog.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            if m.get_srcSystem() == sysid:
                n, e, _ = geodetic_to_ned(o, m.lat * 1e-7, m.lon * 1e-7, 0.0)
                out.append((e, n, m.relative_alt * 1e-3))
    finally:
        mlog.close()
    return np.array(out)


@pytest.mark.parametrize("vid", [1, 2], ids=["mavlink", "mavsdk"])
def test_backend_brings_up_flies_to_start_and_through_a_period(flights, vid):
    r = flights[vid]
    st, kinds = r["status"], r["kinds"]
    for k in ("autopilot heartbeat", "armed", "state bringup -> to_start",
              "state to_start -> ready", "state ready -> period"):
        assert k in kinds, (BACKEND[vid], kinds, r["log"][-2000:])
    assert "state period -> pilot" not in kinds and "state to_start -> pilot" not in kinds
    # the final state is written at the stop, with the state it stopped in
    assert st["armed"] and st["state"] == "stopped" and "state period -> stopped" in kinds
    if BACKEND[vid] == "mavsdk":
        assert st["mavsdk"]["offboard_started"] and st["mavsdk"]["setpoints_sent"] >= 4
        assert st["mavsdk"]["mode_confirmed"] and st["mavsdk"]["params_changed"] == {}
    # both backends give the autopilot's own mode, by number and name
    assert st["mode"] == 4 and st["mode_name"] == "GUIDED"
    rec = r["records"][0]
    assert rec["x"] == pytest.approx(list(START[vid]), abs=1e-6)
    track = _track(flights["dir"] / "sitl" / f"vehicle{vid}-serial0.tlog", vid,
                   flights["origin"])
    alt = 8.0 + 2 * vid
    # it reached the start point at its altitude ...
    at_start = np.linalg.norm(track[:, :2] - START[vid], axis=1)
    assert at_start.min() < 0.3
    assert abs(track[-1, 2] - alt) < 0.3 and track[:, 2].max() < alt + 0.5
    # ... and visited both perturbation points x -/+ eps Delta for one Delta in {-1, 1}^2
    x = np.array(START[vid])
    best = min(max(np.linalg.norm(track[:, :2] - p, axis=1).min()
                   for p in (x - EPS * np.array(d), x + EPS * np.array(d)))
               for d in itertools.product((-1, 1), repeat=2))
    assert best < 0.5, best
    # it ends at the new iterate (no radios, no event: the iterate stays where it was)
    assert rec["new_x"] == pytest.approx(rec["x"], abs=1e-6)
    # (within the agent's arrival tolerance: ArduCopter's controller overshoots a move by
    # about half a metre before it settles, and the run stops as it first comes near)
    assert math.dist(st["position"], rec["new_x"]) < 1.0
    assert flights["elapsed"] < 60


@pytest.mark.parametrize("vid", [1, 2], ids=["mavlink", "mavsdk"])
def test_backend_logs_the_autopilot_link(flights, vid):
    # Both backends leave a replayable tlog of the autopilot link in the agent's run
    # directory; with MAVSDK it is the runtime's relay that writes it.
    path = flights["dir"] / f"agent{vid}" / f"agent{vid}-autopilot.tlog"
    assert path.exists() and path.stat().st_size > 0
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    seen: dict[tuple[bool, str], int] = {}
    try:
        while (m := mlog.recv_match()) is not None:
            assert m.get_type() != "BAD_DATA"
            key = ((m.get_srcSystem(), m.get_srcComponent()) == (vid, 1), m.get_type())
            seen[key] = seen.get(key, 0) + 1
    finally:
        mlog.close()
    # the vehicle's side (its autopilot, component 1): heartbeats and the position stream
    assert seen.get((True, "HEARTBEAT"), 0) >= 5
    assert seen.get((True, "GLOBAL_POSITION_INT"), 0) >= 5
    # the agent's side: its setpoints, in the backend's own form
    setpoints = sum(n for (vehicle, t), n in seen.items() if not vehicle
                    and t.startswith("SET_POSITION_TARGET"))
    assert setpoints >= 4, seen
    # the agent's own track in its log matches the vehicle's
    track = _track(path, vid, flights["origin"])
    assert np.linalg.norm(track[-1, :2] - np.array(flights[vid]["status"]["position"])) < 1.0
    if BACKEND[vid] == "mavsdk":
        # MAVSDK's own lines go through the agent's logging, not coloured onto stdout
        assert "\x1b[" not in flights[vid]["log"] and " mavsdk " in flights[vid]["log"]
        relay = flights[vid]["status"]["mavsdk"]["relay"]
        assert relay["frames_logged"]["from_autopilot"] >= seen[(True, "HEARTBEAT")]
        assert relay["frames_logged"]["to_autopilot"] >= setpoints
        assert relay["bytes_from_mavsdk"] > 0 and relay["bytes_to_mavsdk"] > 0
