"""The agent's bring-up follows real ArduCopter SITL (docs/design.md, "Real ArduCopter SITL,
as measured").

Against the simulated vehicle in its realistic warm-up (first HEARTBEAT at 2 s, GPS at 11 s,
EKF origin at 21 s, arming possible from 43 s) on the fast simulator: no stream until the
agent asks, arming refused (``COMMAND_ACK`` failed + "PreArm: ..." STATUSTEXT) and retried
until the EKF is ready, then GUIDED takeoff to the deployment altitude.  Then the same
bring-up through ``mavswarm sitl --autopilot arducopter``: with a real ``arducopter`` when
``$MAVSWARM_ARDUPILOT_BIN`` names one (skipped otherwise), and always with the stand-in
binary of ``tests/fake_arducopter.py`` (same process handling and proxy, short warm-up).
"""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import Agent, AgentConfig
from onboard.autopilot import MavlinkAutopilot
from sitl.ardupilot import ENV_BIN
from sitl.fastsim import FastSim
from sitl.scenario import line_scenario
from sitl.vehicle import REALISTIC_WARMUP
from tests.conftest import real_ardupilot_bin
from tests.test_ardupilot import make_wrapper
from tests.test_harness import HarnessProcess, free_ports_base
from tests.test_runtime import AgentProcess, agent_config, write_toml

M = mavlink2
ALT = 15.0


def _fast_bringup(tmp_path, warmup):
    sc = line_scenario(1, seed=3)
    agents: dict[int, Agent] = {}

    def factory(spec, radios, tlogs, epoch):
        cfg = AgentConfig(id=spec.id, sysid=spec.sysid, origin=sc.origin, radios=radios,
                          altitude_m=ALT, start=(10.0, 5.0), mission_start_unix=epoch + 1e6)
        agents[spec.id] = Agent(cfg, tlogs=tlogs and tlogs(f"agent{spec.id}-"), epoch_s=epoch)
        return agents[spec.id]

    sim = FastSim(sc, run_dir=tmp_path, companion=factory, warmup=warmup)
    return sim, agents[1]


def _tlog(path, epoch):
    """(t, from_agent, message) of every frame in an agent's autopilot tlog."""
    out = []
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (m := mlog.recv_match()) is not None:
            out.append((m._timestamp - epoch, m.get_srcComponent() == 191, m))
    finally:
        mlog.close()
    return out


def test_bringup_through_realistic_warmup_on_the_fast_simulator(tmp_path):
    t0 = time.monotonic()
    sim, a = _fast_bringup(tmp_path, REALISTIC_WARMUP)
    sim.run_until(80.0)
    sim.close()
    wall = time.monotonic() - t0
    t = {kind: tt for tt, kind, _ in reversed(a.events)}   # first time of each kind

    # first heartbeat at boot (2 s); bring-up starts there
    assert 2.0 <= t["autopilot heartbeat"] < 2.1
    # arming refused until the EKF is ready at 43 s, retried about once a second
    ap = a.autopilot
    assert isinstance(ap, MavlinkAutopilot)
    arm_refusals = [r for c, r in ap.commands.refused if c == M.MAV_CMD_COMPONENT_ARM_DISARM]
    # one attempt a second from 2 s to 43 s (40 here; deterministic)
    assert 36 <= len(arm_refusals) <= 42, len(arm_refusals)
    assert set(arm_refusals) == {M.MAV_RESULT_FAILED}
    assert a.counters["refused"] == len(ap.commands.refused)
    assert 43.0 <= t["armed"] < 45.0
    texts = list(ap.texts)
    # the refusal reasons follow the warm-up: no GPS (< 11 s), no home (< 21 s), no EKF
    prearm = [s for s in texts if s.startswith("PreArm: ")]
    first = sorted(set(prearm), key=prearm.index)
    assert first == ["PreArm: GPS 1: was not found", "PreArm: AHRS: waiting for home",
                     "PreArm: Need Position Estimate"]
    assert len(prearm) == len(arm_refusals)
    # GUIDED takeoff accepted right after arming; climbed; flew to start
    assert t["state bringup -> to_start"] - t["armed"] < 3.0
    assert t["state to_start -> ready"] < t["armed"] + 25.0
    v = sim.vehicles[1]
    assert v.mode_name == "GUIDED" and v.armed
    assert abs(a.rel_alt - ALT) < 0.3 and math.dist(a.position, (10.0, 5.0)) < 1.0
    assert a.state == "ready"

    # Nothing but HEARTBEAT (and STATUSTEXT) came from the vehicle before the agent asked
    # for streams; positions came after.
    frames = _tlog(tmp_path / "agent1-autopilot.tlog", sim.epoch_s)
    i_ask = next(i for i, (_, mine, m) in enumerate(frames) if mine
                 and m.get_type() == "COMMAND_LONG"
                 and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL)
    t_ask = frames[i_ask][0]
    before = {m.get_type() for _, mine, m in frames[:i_ask] if not mine}
    assert before <= {"HEARTBEAT", "STATUSTEXT"} and "HEARTBEAT" in before
    t_pos = next(tt for tt, mine, m in frames if not mine
                 and m.get_type() == "GLOBAL_POSITION_INT")
    assert t_ask < t_pos < t_ask + 1.0
    # every arming attempt got its ack; the last one was accepted
    acks = [m.result for tt, mine, m in frames if not mine and m.get_type() == "COMMAND_ACK"
            and m.command == M.MAV_CMD_COMPONENT_ARM_DISARM]
    assert acks[-1] == M.MAV_RESULT_ACCEPTED
    assert acks.count(M.MAV_RESULT_FAILED) == len(arm_refusals)
    assert wall < 20.0, wall


def test_default_warmup_arms_at_once():
    """The short default warm-up (ready at 3 s) is what the other tests fly with."""
    sim, a = _fast_bringup(None, None)
    sim.run_until(25.0)   # (the climb to 15 m ends at 15 s, then the 11 m to the start)
    t = {kind: tt for tt, kind, _ in reversed(a.events)}
    assert t["armed"] < 4.0 and a.state == "ready"


@pytest.mark.parametrize("backend", ["mavlink", "mavsdk"])
def test_agent_process_retries_arming_through_realistic_warmup(tmp_path, backend):
    """The same bring-up over the network: ``mavswarm sitl --realistic-warmup`` at speedup 4
    (arming possible 43 / 4 = 10.75 s after the harness starts), a real agent process."""
    if backend == "mavsdk":
        pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    speedup = 4.0
    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--realistic-warmup", "--speedup", str(speedup))
    t_harness = time.time() - h.ready_after
    try:
        ep = h.endpoints
        cfg = write_toml(tmp_path / "agent.toml", agent_config(
            1, ep["origin"], flight={"altitude_m": ALT}, autopilot={"backend": backend},
            mission_start=time.time() + 3600.0))
        a = AgentProcess(tmp_path / "agent", cfg, ep["vehicles"][0]["tcp"])
        try:
            a.wait_for(lambda: "state to_start -> ready" in a.kinds(), 40, "altitude")
            assert a.stop() == 0
        finally:
            a.stop()
    finally:
        h.stop()
    st = a.json("status.json")
    t = {e["kind"]: e["t_unix"] for e in reversed(a.json("events.json"))}
    armed_virtual = (t["armed"] - t_harness) * speedup
    assert 43.0 <= armed_virtual < 43.0 + 3 * speedup, armed_virtual
    if backend == "mavsdk":
        # MAVSDK's driver retries on host time: about once a wall second until 10.75 s
        assert 5 <= st["counters"]["refused"] <= 15, st["counters"]
    else:
        # the agent's own timers run on the vehicle's clock: about once a vehicle second,
        # from its first heartbeat (a few vehicle seconds after the harness, the process's
        # start times the speed-up) to 43 s
        assert 20 <= st["counters"]["refused"] <= 43, st["counters"]
    if backend == "mavsdk":
        assert st["mavsdk"]["arm_refused"] == st["counters"]["refused"]
    else:
        assert any(s.startswith("PreArm: ") for s in st["autopilot_texts"])
    assert st["armed"] and abs(st["rel_alt"] - ALT) < 1.0


# ---------------------------------------------------------------------------------------------
def _bringup_via_arducopter_backend(tmp_path, binary, speedup, timeout):
    base = free_ports_base([0, 2, 3])
    h = HarnessProcess(tmp_path / "sitl", "--autopilot", "arducopter", "--ardupilot-bin",
                       str(binary), "--vehicles", "1", "--sitl-base-port", str(base),
                       "--tcp-base", "0", "--udp-base", "0", "--link-base", "0",
                       "--speedup", str(speedup), timeout=90)
    try:
        ep = h.endpoints
        cfg = write_toml(tmp_path / "agent.toml", agent_config(
            1, ep["origin"], flight={"altitude_m": 10.0, "start": [12.0, 6.0]},
            mission_start=time.time() + 3600.0))
        a = AgentProcess(tmp_path / "agent", cfg, ep["vehicles"][0]["tcp"])
        try:
            a.wait_for(lambda: "state to_start -> ready" in a.kinds(), timeout, "start position")
            a.wait_for(lambda: math.dist(a.json("status.json")["position"], (12.0, 6.0)) < 0.5,
                       30, "arrival")
            assert a.stop() == 0
        finally:
            a.stop()
        return a.json("status.json"), a.kinds()
    finally:
        assert h.stop() == 0


@pytest.mark.skipif(real_ardupilot_bin() is None,
                    reason=f"no ArduPilot SITL binary: set {ENV_BIN} to build/sitl/bin/"
                           f"arducopter of an ArduPilot checkout to run this test")
def test_bringup_against_real_arducopter(tmp_path):
    # speedup 5: the EKF is ready after about 9 s wall (docs/design.md, "Real ArduCopter SITL,
    # as measured"); the agent retries on wall time, about every 1-1.5 s
    st, kinds = _bringup_via_arducopter_backend(tmp_path, real_ardupilot_bin(), 5.0, 120)
    assert st["counters"]["refused"] >= 1   # real SITL refuses arming while the EKF warms up
    assert any(s.startswith("PreArm") for s in st["autopilot_texts"])
    assert st["armed"] and st["mode"] == 4 and abs(st["rel_alt"] - 10.0) < 1.0
    assert kinds.index("armed") < kinds.index("state bringup -> to_start")


def test_bringup_through_the_arducopter_backend_with_the_stand_in(tmp_path):
    wrapper = make_wrapper(tmp_path / "arducopter")
    t0 = time.monotonic()
    st, kinds = _bringup_via_arducopter_backend(tmp_path, wrapper, 2.0, 40)
    assert st["armed"] and st["mode"] == 4 and abs(st["rel_alt"] - 10.0) < 0.5
    assert math.dist(st["position"], (12.0, 6.0)) < 0.5
    assert kinds[:3] == ["autopilot heartbeat", "armed", "state bringup -> to_start"]
    assert time.monotonic() - t0 < 45
