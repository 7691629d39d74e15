"""ArduPilot's own fence and GCS failsafe on the fast simulator (issue 16's first test, its
fast-simulator half; the networked harness's is in ``tests/test_ardupilot_safety.py``).

The agent core (``onboard.agent.Agent``, pymavlink backend, ``autopilot_safety`` on) against
``sitl.vehicle.SimVehicle`` on the virtual clock: it uploads the widened workspace as the
vehicle's inclusion fence, downloads it back, sets and reads back the FENCE_* and GCS-failsafe
parameters, then arms and takes off.  A corrupted reply (one downloaded ``MISSION_ITEM_INT``'s
``x`` changed, the frame re-packed with a good CRC) or a refused ``PARAM_SET`` (the vehicle
answers with the value it kept) keeps it from arming with the failing row's message.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import AUTOPILOT, Agent, AgentConfig
from onboard.preflight import AutopilotSafety, ardupilot_params, fence_points, fence_rows
from sitl.fastsim import FastSim
from sitl.scenario import line_scenario
from sitl.vehicle_fence import inclusion_polygons

M = mavlink2
ALT = 10.0
WORKSPACE = np.array([[-40.0, -40.0], [60.0, -40.0], [60.0, 50.0], [-40.0, 50.0]])
SAFETY = AutopilotSafety(preflight=True, gcs_loss_s=3.0, fence_action="rtl")


def _sim(wrap: Callable[[Agent], None] | None = None) -> tuple[FastSim, Agent]:
    sc = line_scenario(1, seed=5)
    agents: dict[int, Agent] = {}

    def factory(spec: Any, radios: dict[str, int], tlogs: Any, epoch: float) -> Agent:
        cfg = AgentConfig(id=spec.id, sysid=spec.sysid, origin=sc.origin, radios=radios,
                          altitude_m=ALT, start=(10.0, 5.0), mission_start_unix=epoch + 1e6,
                          workspace=WORKSPACE)
        a = Agent(cfg, epoch_s=epoch, autopilot_safety=SAFETY)
        if wrap is not None:
            wrap(a)
        agents[spec.id] = a
        return a

    sim = FastSim(sc, companion=factory)
    return sim, agents[1]


def _first(a: Agent) -> dict[str, float]:
    return {kind: t for t, kind, _ in reversed(a.events)}


def test_uploads_downloads_sets_reads_back_then_arms():
    t0 = time.monotonic()
    sim, a = _sim()
    sim.run_until(25.0)
    sim.close()
    v = sim.vehicles[1]
    assert v.armed and v.mode_name == "GUIDED" and a.state == "ready"
    assert abs(a.rel_alt - ALT) < 0.5
    # the vehicle stores the widened workspace (positions, whatever the frame)
    fence = fence_points(WORKSPACE, sim.scenario.origin, SAFETY.fence_margin_m)
    assert fence_rows(fence, inclusion_polygons(v.geofence.store.items))[0].ok
    assert v.geofence.store.stats["uploads"] == 1 and v.geofence.store.stats["downloads"] >= 1
    # and the parameters as the agent sets them, keyed on its own system id
    want = ardupilot_params(SAFETY, 1)
    for name, (_, value) in want.items():
        assert v._params[name] == pytest.approx(value), name
    assert v._params["FENCE_ENABLE"] == 1 and v._params["MAV_GCS_SYSID"] == 1
    assert v._params["FS_GCS_ENABLE"] == 1 and v._params["FS_GCS_TIMEOUT"] == 3.0
    # the agent's table: every row passed, the fence row "same"
    rows = {r["item"]: r for r in a.autopilot.preflight}
    assert list(rows) == ["fence upload", "geofence", *want]
    assert all(r["ok"] for r in rows.values()) and rows["geofence"]["got"] == "same"
    t = _first(a)
    assert t["armed"] < 8.0
    assert "Fence Indexed OK" in a.autopilot.texts
    assert time.monotonic() - t0 < 10.0


def _corrupt_download(a: Agent, seq: int) -> None:
    """The vehicle's replies to the agent with the download's item ``seq`` moved ~1 m north
    (re-packed: a good frame with a wrong position)."""
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    deliver = a.deliver

    def corrupted(port: str, data: bytes, now: float) -> Any:
        if port != AUTOPILOT:
            return deliver(port, data, now)
        out = bytearray()
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "MISSION_ITEM_INT" and m.seq == seq:
                enc = M.MAVLink(None, srcSystem=m.get_srcSystem(),
                                srcComponent=m.get_srcComponent())
                enc.seq = m.get_seq()
                m.x += 90
                out += m.pack(enc)
            elif m.get_type() != "BAD_DATA":
                out += m.get_msgbuf()
        return deliver(port, bytes(out), now)

    a.deliver = corrupted   # type: ignore[method-assign]


def test_a_corrupted_download_keeps_it_from_arming(caplog):
    caplog.set_level("ERROR", logger="onboard.autopilot")
    sim, a = _sim(lambda ag: _corrupt_download(ag, 2))
    sim.run_until(15.0)
    sim.close()
    v = sim.vehicles[1]
    assert not v.armed and a.state == "bringup"
    rows = {r["item"]: r for r in a.autopilot.preflight}
    bad = [r for r in rows.values() if not r["ok"]]
    assert [r["item"] for r in bad] == ["geofence"], rows
    assert bad[0]["got"].startswith("differs by 9.0e-06 deg")
    # retried (every 5 s), refused each time with the table: never armed, no arm command sent
    assert a.counters["refused"] >= 2 and a.autopilot.commands.refused == []
    msgs = [r.getMessage() for r in caplog.records if "not arming" in r.getMessage()]
    assert len(msgs) >= 2 and "✗ geofence" in msgs[0] and "differs by 9.0e-06 deg" in msgs[0]
    assert "armed" not in _first(a) and a.counters["refused"] >= 2


def test_a_refused_parameter_keeps_it_from_arming():
    # the vehicle keeps FS_GCS_ENABLE and answers with the value it kept, as ArduPilot does
    # for a value it will not take
    sim, a = _sim()
    links = sim.vehicles[1].links
    setter = links.handlers[M.MAVLINK_MSG_ID_PARAM_SET]

    def param_set(port: int, msg: Any) -> None:
        if msg.param_id == "FS_GCS_ENABLE":
            links.param_value_all(msg.param_id)
        else:
            setter(port, msg)

    links.handlers[M.MAVLINK_MSG_ID_PARAM_SET] = param_set
    sim.run_until(15.0)
    sim.close()
    assert not sim.vehicles[1].armed and a.state == "bringup"
    bad = [r for r in a.autopilot.preflight if not r["ok"]]
    assert [(r["item"], r["got"]) for r in bad] == [("FS_GCS_ENABLE", "0 (PARAM_SET refused)")]
    assert sim.vehicles[1]._params["FENCE_ENABLE"] == 1   # the rest was set
    assert "armed" not in _first(a) and a.counters["refused"] >= 2
