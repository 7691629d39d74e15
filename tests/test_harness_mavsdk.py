"""A MAVSDK client (the ``mavsdk`` 4.x native binding) flies a harness-served simulated vehicle.

MAVSDK asks for no streams; as behind sim_vehicle.py, where MAVProxy has asked for them, it gets
telemetry from stream-rate parameters set at boot: the UDP GCS port's by default
(``--stream-rate``, 4 Hz), the TCP serial ports' with ``--tcp-stream-rate``.  The connection
strings are MAVSDK's: ``udpout://HOST:PORT`` (we send first, the harness replies to us) and
``tcpout://HOST:PORT``.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

pytest.importorskip("mavsdk.asyncio", reason="needs the mavsdk 4.x native binding")

from mavsdk import ComponentType
from mavsdk.asyncio import Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from tests.test_harness import HarnessProcess, home_of

SPEEDUP = 4.0


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    out = tmp_path_factory.mktemp("mavsdk") / "run"
    h = HarnessProcess(out, "--vehicles", "2", "--tcp-base", "0", "--udp-base", "0",
                       "--link-base", "0", "--speedup", str(SPEEDUP), "--tcp-stream-rate", "4")
    yield h
    h.stop()


async def _first(gen, pred, timeout: float):
    async def run():
        async for x in gen:
            if pred(x):
                return x
    return await asyncio.wait_for(run(), timeout)


async def mavsdk_flight(url: str, home: Geodetic) -> dict:
    """MAVSDK's takeoff_and_land example plus a goto_location 20 m north."""
    res: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None, f"no autopilot on {url}"
        res["sysid"] = await system.get_system_id()
        tel, act = TelemetryAsync(system), ActionAsync(system)
        t0 = time.monotonic()
        await _first(tel.subscribe_health(),
                     lambda h: h.is_global_position_ok and h.is_home_position_ok, 20)
        res["health_s"] = time.monotonic() - t0
        home_pos = await asyncio.wait_for(tel.home(), 10)
        res["home"] = geodetic_to_ned(home, home_pos.latitude_deg, home_pos.longitude_deg,
                                      home_pos.absolute_altitude_m)

        def ned(p) -> tuple[float, float, float]:
            return geodetic_to_ned(home, p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)

        res["start"] = ned(await _first(tel.subscribe_position(),
                                        lambda p: p.latitude_deg != 0.0, 10))
        await act.set_takeoff_altitude(10.0)
        # As on real SITL, health turns ok (GPS fix, home set) before the EKF is ready to arm
        # (PreArm: Need Position Estimate): retry while refused, as a careful script does.
        res["arm_refusals"] = 0
        while True:
            try:
                await act.arm()
                break
            except ActionError:
                res["arm_refusals"] += 1
                assert res["arm_refusals"] < 40
                await asyncio.sleep(0.25 / SPEEDUP)
        await act.takeoff()
        p = await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 9.7, 30)
        res["climbed"] = ned(p)
        target = ned_to_geodetic(home, 20.0, 0.0, -10.0)
        await act.goto_location(target.lat, target.lon, target.alt, 0.0)
        p = await _first(tel.subscribe_position(),
                         lambda p: math.dist(ned(p)[:2], (20.0, 0.0)) < 0.3, 30)
        # ArduCopter's position controller overshoots a 20 m move by about half a metre and
        # comes back within a few seconds (sitl.vehicle_physics): read it once settled
        await asyncio.sleep(6.0 / SPEEDUP)
        res["reached"] = ned(await tel.position())
        await act.land()
        await _first(tel.subscribe_armed(), lambda a: not a, 60)
        res["landed"] = ned(await tel.position())
        res["in_air"] = await _first(tel.subscribe_in_air(), lambda x: not x, 5)
    return res


def _check(res: dict, sysid: int) -> None:
    assert res["sysid"] == sysid
    assert math.dist(res["home"], (0, 0, 0)) < 0.1
    assert math.dist(res["start"], (0, 0, 0)) < 0.5
    n, e, d = res["climbed"]
    assert abs(n) < 0.5 and abs(e) < 0.5 and -d > 9.7
    n, e, d = res["reached"]
    assert abs(n - 20.0) < 0.3 and abs(e) < 0.3 and abs(-d - 10.0) < 0.5
    n, e, d = res["landed"]
    assert abs(n - 20.0) < 0.5 and abs(e) < 0.5 and abs(d) < 0.3
    assert res["in_air"] is False


def test_mavsdk_flight_over_udp(harness):
    ep = harness.endpoints
    url = ep["vehicles"][0]["udp"].replace("udpout:", "udpout://")
    t0 = time.monotonic()
    res = asyncio.run(asyncio.wait_for(mavsdk_flight(url, home_of(ep, 0)), 40))
    _check(res, 1)
    assert res["health_s"] < 3.0  # the default warm-up is 3 simulated seconds
    assert time.monotonic() - t0 < 30


def test_mavsdk_flight_over_tcp(harness):
    ep = harness.endpoints
    url = ep["vehicles"][1]["tcp"].replace("tcp:", "tcpout://")
    res = asyncio.run(asyncio.wait_for(mavsdk_flight(url, home_of(ep, 1)), 40))
    _check(res, 2)
