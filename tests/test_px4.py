"""The MAVSDK backend against PX4's semantics, and the same against ArduCopter's.

One real ``mavswarm agent`` (``backend = "mavsdk"``) flies one vehicle of ``mavswarm sitl``
with the PX4 personality (``sitl.vehicle_px4``; a mode change takes effect 0.9 s after its
acks, so a heartbeat from before the OFFBOARD switch mostly comes after them; the sans-IO test
below makes sure of one) or ArduCopter's.  The
fixture flies the whole story once; each test reads one part of it:

1. bring-up to the altitude within 0.5 m, without the stale heartbeat read as a pilot's;
2. periods with both probing moves visited;
3. a pilot takes the vehicle (HOLD / LOITER from another link), the agent stops commanding and
   does not fight it, the pilot gives it back (OFFBOARD / GUIDED, accepted on PX4 because the
   agent kept a hold setpoint streaming) and the periods resume;
4. SIGINT: the vehicle is left holding where it is (PX4 in HOLD, ArduCopter in GUIDED), with
   no failsafe, and no parameter left changed.

The PX4 story is ``slow`` (CI runs it); the ArduCopter one is ``campaign`` (by hand).
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.modes import ARDUCOPTER_GUIDED, PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, mode_name
from tests.test_autopilot import _track
from tests.test_harness import HarnessProcess
from tests.test_runtime import AgentProcess, agent_config, write_toml

# (about a minute of real time per personality: in the slow run, which CI runs too)
pytestmark = pytest.mark.slow
M = mavlink2
ALT = 12.0
START = (15.0, 10.0)
EPS = 3.0
# (real PX4 SIH settles a 5 m move within 0.3 m in about 3.3 s: 4.5 s leaves it braked)
TIMING = {"flood_s": 1.0, "move_s": 4.5, "dwell_s": 1.0}
HOLD = {"px4": (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_AUTO, PX4_AUTO_LOITER),
        "arducopter": (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5, 0)}           # LOITER
BACK = {"px4": (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD, 0),
        "arducopter": (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_GUIDED, 0)}


class Pilot:
    """Another link to the vehicle (its SERIAL1 / TELEM port), as a pilot's ground station."""

    def __init__(self, conn: str, sysid: int) -> None:
        self.sysid = sysid
        self.m = mavutil.mavlink_connection(conn, source_system=250, source_component=190,
                                            dialect="ardupilotmega")

    def _hb(self) -> None:
        self.m.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def drain(self) -> None:
        """Forget what is buffered: the next message read is a fresh one."""
        while self.m.recv_match(blocking=False) is not None:
            pass

    def set_mode(self, base: int, main: int, sub: int, px4: bool, timeout: float = 5.0
                 ) -> int:
        """DO_SET_MODE; its result (PX4: the second ack, commander's; the first is always
        ACCEPTED)."""
        self._hb()
        self.drain()
        self.m.mav.command_long_send(self.sysid, 1, M.MAV_CMD_DO_SET_MODE, 0, base, main, sub,
                                     0, 0, 0, 0)
        acks = []
        for _ in range(2 if px4 else 1):
            ack = self.m.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout,
                                    condition=f"COMMAND_ACK.command=={M.MAV_CMD_DO_SET_MODE}")
            assert ack is not None, f"no COMMAND_ACK for DO_SET_MODE after {acks}"
            acks.append(ack.result)
        if px4:
            assert acks[0] == M.MAV_RESULT_ACCEPTED
        return acks[-1]

    def heartbeat(self, timeout: float = 3.0):
        self._hb()
        self.drain()
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hb = self.m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.get_srcSystem() == self.sysid and \
                    hb.get_srcComponent() == 1:
                return hb
        raise AssertionError("no heartbeat from the vehicle")

    def texts(self, seconds: float) -> list[str]:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.m.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
            if m is not None:
                out.append(m.text)
        return out

    def close(self) -> None:
        self.m.close()


def story_agent(d: Path, origin: dict, conn: str, lead_s: float) -> AgentProcess:
    """The stories' agent (MAVSDK backend, with a workspace: PX4's fence is set too) on
    ``conn``, its period 0 ``lead_s`` from now."""
    cfg = write_toml(d / "agent1.toml", agent_config(
        1, origin, mission_start=time.time() + lead_s, timing=TIMING,
        flight={"altitude_m": ALT, "start": list(START)}, algorithm={"eps": EPS},
        workspace={"polygon": [[-40, -40], [80, -40], [80, 60], [-40, 60]]},
        autopilot={"backend": "mavsdk"}))
    return AgentProcess(d / "agent1", cfg, conn)


def takeover_and_stop(a: AgentProcess, pilot: Pilot, personality: str, res: dict,
                      period_timeout: float = 60.0) -> None:
    """The story after the first period, into ``res``: a pilot takes the vehicle, the agent
    must not fight it, the pilot gives it back and a period runs; then SIGINT."""
    px4 = personality == "px4"
    res["pilot_unix"] = time.time()
    res["hold_ack"] = pilot.set_mode(*HOLD[personality], px4=px4)
    a.wait_for(lambda: a.json("status.json")["state"] == "pilot", 10, "the pilot state")
    time.sleep(3.0)
    res["mode_in_pilot"] = pilot.heartbeat()
    res["status_pilot"] = a.json("status.json")
    n = len(a.json("metrics.json"))
    res["back_ack"] = pilot.set_mode(*BACK[personality], px4=px4)
    a.wait_for(lambda: len(a.json("metrics.json")) >= n + 1, period_timeout, "a period after")
    # SIGINT: the vehicle holds where it is
    res["sigint_unix"] = time.time()
    assert a.stop() == 0
    time.sleep(2.0)
    res["mode_after"] = pilot.heartbeat()
    res["texts_after"] = pilot.texts(3.0)
    res["status"] = a.json("status.json")
    res["kinds"] = a.kinds()
    res["events"] = a.json("events.json")
    res["records"] = a.json("metrics.json")
    res["log"] = a.output()


# The same story on the ArduCopter personality (about 75 s) is run by hand (``-m campaign``):
# CI's 30 minutes on 2 cores have no room left for it; tests/test_harness_mavsdk.py flies
# MAVSDK against the simulated ArduCopter in the default run.
@pytest.fixture(scope="module", params=["px4", pytest.param("arducopter",
                                                            marks=pytest.mark.campaign)])
def story(request, tmp_path_factory):
    pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")
    personality = request.param
    d = tmp_path_factory.mktemp(f"px4-{personality}")
    args = ["--vehicles", "1", "--tcp-base", "0", "--udp-base", "0", "--link-base", "0",
            "--personality", personality]
    if personality == "px4":
        args += ["--px4-mode-delay", "0.9"]
    h = HarnessProcess(d / "sitl", *args)
    res: dict = {"personality": personality, "dir": d}
    a = pilot = None
    try:
        ep = h.endpoints
        v = ep["vehicles"][0]
        res["origin"] = ep["origin"]
        a = story_agent(d, ep["origin"], v["udp"], lead_s=20.0)
        a.wait_for(lambda: len(a.json("metrics.json")) >= 1, 60, "one period")
        res["status_flying"] = a.json("status.json")
        # a pilot takes it, gives it back; SIGINT
        pilot = Pilot(v["serial1"], v["sysid"])
        takeover_and_stop(a, pilot, personality, res)
    finally:
        if pilot is not None:
            pilot.close()
        if a is not None:
            a.stop()
        h.stop()
    res["track"] = _track(d / "sitl" / "vehicle1-udp.tlog", 1, res["origin"])
    return res


def _name(hb) -> str:
    return mode_name(hb.autopilot, hb.custom_mode)


def check_bringup_order(kinds: list[str]) -> None:
    """Armed, taken off, at the start, a period; no pilot before the one the story made."""
    i_ready = kinds.index("state to_start -> ready")
    assert "armed" in kinds and i_ready > kinds.index("state bringup -> to_start")
    first_pilot = next(i for i, k in enumerate(kinds) if k.endswith("-> pilot"))
    assert first_pilot > kinds.index("state ready -> period"), kinds


def check_px4_preflight(story: dict) -> None:
    """PX4's own fence (the workspace + 10 m) and failsafe were set and read back before the
    agent armed, and the offboard switch was confirmed."""
    st = story["status_flying"]
    assert st["autopilot_type"] == M.MAV_AUTOPILOT_PX4
    assert st["mavsdk"]["mode_confirmed"]
    rows = {r["item"]: r for r in st["preflight"]}
    assert all(r["ok"] for r in rows.values()), rows
    assert rows["geofence"]["got"] == "same" and rows["GF_ACTION"]["got"] == "3"
    assert rows["COM_OBL_RC_ACT"]["got"] == "5"
    assert "not arming" not in story["log"]


def test_bringup_reaches_the_altitude_and_a_stale_heartbeat_is_no_pilot(story):
    check_bringup_order(story["kinds"])
    st = story["status_flying"]
    assert abs(st["rel_alt"] - ALT) < 0.5, st["rel_alt"]
    track = story["track"]
    # once at the start, the height held within 0.5 m of the altitude above home
    at_start = np.flatnonzero(np.linalg.norm(track[:, :2] - START, axis=1) < 0.5)
    assert at_start.size and np.all(np.abs(track[at_start[0]:, 2] - ALT) < 0.5), \
        track[at_start[0]:, 2].min()
    if story["personality"] == "px4":
        check_px4_preflight(story)


def test_periods_with_probing_moves(story):
    rec = story["records"][0]
    assert rec["x"] == pytest.approx(list(START), abs=1e-4)
    x = np.array(START)
    track = story["track"]
    best = min(max(np.linalg.norm(track[:, :2] - p, axis=1).min()
                   for p in (x - EPS * np.array(dd), x + EPS * np.array(dd)))
               for dd in itertools.product((-1, 1), repeat=2))
    assert best < 0.5, best


def test_a_pilot_takes_over_and_gives_back(story):
    p = story["personality"]
    assert story["hold_ack"] == M.MAV_RESULT_ACCEPTED
    hold = "AUTO.LOITER" if p == "px4" else "LOITER"
    # the agent does not fight the pilot: after 3 s the vehicle is still in the pilot's mode
    assert _name(story["mode_in_pilot"]) == hold
    sp = story["status_pilot"]
    assert sp["state"] == "pilot" and sp["mode_name"] == hold
    if p == "px4":
        assert sp["mavsdk"]["hold_setpoints"] >= 5   # streaming on, so OFFBOARD is possible
    assert story["back_ack"] == M.MAV_RESULT_ACCEPTED
    ev = [e for e in story["events"] if e["kind"] == "state pilot -> ready"]
    assert ev and ev[0]["detail"] == ("OFFBOARD again" if p == "px4" else "GUIDED again")
    assert len(story["records"]) >= 2


def test_sigint_leaves_the_vehicle_holding(story):
    p = story["personality"]
    hb = story["mode_after"]
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert _name(hb) == ("AUTO.LOITER" if p == "px4" else "GUIDED")
    assert not any("Failsafe" in t for t in story["texts_after"]), story["texts_after"]
    st = story["status"]
    assert st["state"] == "stopped" and story["kinds"][-1] == "stopped"
    assert st["mavsdk"]["params_changed"] == {}
    # it holds: still over its last two seconds; ArduCopter at the last target (GUIDED holds
    # it), PX4 where it could stop (HOLD)
    track = story["track"]
    assert np.ptp(track[-8:, :2], axis=0).max() < 0.5
    if p == "px4":
        assert math.dist(track[-1, :2], st["position"]) < 3.0
    else:
        assert math.dist(track[-1, :2], st["setpoint"]) < 1.0
