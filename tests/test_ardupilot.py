"""``mavswarm sitl --autopilot arducopter``: process management, proxy and stream requests.

Without a real ``arducopter`` these run against ``tests/fake_arducopter.py`` (same flags, same
ports, waits for its first SERIAL0 client, streams nothing until asked).  With a real binary
(``$MAVSWARM_ARDUPILOT_BIN``) ``test_real_arducopter_three_instances`` flies each of three
instances; it is skipped otherwise.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from pymavlink import mavutil

from sitl.ardupilot import ENV_BIN, ArduPilotError, ArduPilotOptions, find_ardupilot_bin
from sitl.ardupilot import instance_command as ap_command
from sitl.vehicle_geo import Geodetic
from tests.conftest import real_ardupilot_bin
from tests.test_harness import (
    REPO,
    HarnessProcess,
    assert_flight,
    fly_guided,
    free_ports_base,
    home_of,
)

FAKE = Path(__file__).with_name("fake_arducopter.py")
SPEEDUP = 5.0


def make_wrapper(path: Path, body: str | None = None) -> Path:
    """An executable standing in for ``arducopter`` (the fake, run by the venv's python)."""
    path.write_text(body or f'#!/bin/sh\nexec "{sys.executable}" "{FAKE}" "$@"\n')
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def run_cli(*args: str, env: dict[str, str] | None = None, timeout: float = 60.0):
    return subprocess.run([sys.executable, "-m", "sitl.cli", "sitl", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


@pytest.fixture(scope="module")
def fake_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("ardupilot")
    wrapper = make_wrapper(d / "arducopter")
    parm = d / "extra.parm"
    parm.write_text("# extra defaults\nWPNAV_SPEED 1000\nSOME_PARAM_THE_FAKE_LACKS,3\n")
    base = free_ports_base([0, 2, 3, 10, 12, 13])
    h = HarnessProcess(d / "run", "--autopilot", "arducopter", "--ardupilot-bin", str(wrapper),
                       "--vehicles", "2", "--sitl-base-port", str(base), "--defaults",
                       str(parm), "--tcp-base", "0", "--udp-base", "0", "--link-base", "0",
                       "--speedup", str(SPEEDUP), "--stream-rate", "4")
    h.sitl_base = base
    h.parm = parm
    yield h
    h.stop()


def test_instances_started_like_sim_vehicle_py(fake_run):
    ep = fake_run.endpoints
    assert ep["autopilot"] == "arducopter"
    base = fake_run.sitl_base
    for k, v in enumerate(ep["vehicles"]):
        ap = v["autopilot"]
        home = home_of(ep, k)
        assert ap["command"][1:] == [
            "-w", "--model", "+", "--speedup", "5", "-I", str(k), "--home",
            f"{home.lat:.7f},{home.lon:.7f},80.00,0", "--sysid", str(k + 1),
            "--defaults", str(fake_run.parm), "--base-port", str(base + 10 * k)]
        assert ap["serial0"] == f"tcp:127.0.0.1:{base + 10 * k}"
        assert v["serial1"] == f"tcp:127.0.0.1:{base + 10 * k + 2}"
        wd = Path(ap["workdir"])
        assert wd == fake_run.out / "ardupilot" / f"vehicle{k + 1}"
        assert (wd / "eeprom.bin").is_file() and (wd / "logs").is_dir()
        out = (wd / "stdout.log").read_text()
        assert f"Serial port 0 on TCP port {base + 10 * k}" in out
        assert "Connection on serial port 0" in out  # the harness was its first client
        os.kill(ap["pid"], 0)  # running
        assert v["tcp"] != ap["serial0"]


def test_flights_through_the_proxies_pymavlink_and_mavsdk(fake_run):
    """pymavlink over the TCP proxy asks for no streams; MAVSDK over the UDP proxy neither.

    Both get telemetry because the harness asked the instance for it on SERIAL0.
    """
    from tests.test_harness_mavsdk import _check, mavsdk_flight

    ep = fake_run.endpoints
    with ThreadPoolExecutor(1) as pool:
        tcp = pool.submit(fly_guided, ep["vehicles"][0]["tcp"], 1, home_of(ep, 0), SPEEDUP,
                          False)
        url = ep["vehicles"][1]["udp"].replace("udpout:", "udpout://")
        res_mavsdk = asyncio.run(asyncio.wait_for(mavsdk_flight(url, home_of(ep, 1)), 40))
        res_tcp = tcp.result()
    assert_flight(res_tcp)
    _check(res_mavsdk, 2)


def test_one_client_per_serial_port_and_serial1_direct(fake_run):
    v = fake_run.endpoints["vehicles"][0]
    s0 = int(v["autopilot"]["serial0"].rsplit(":", 1)[1])
    with socket.create_connection(("127.0.0.1", s0), timeout=5) as s:
        s.settimeout(5)
        assert s.recv(100) == b""  # SERIAL0 belongs to the harness
    conn = mavutil.mavlink_connection(v["serial1"], source_system=250)
    try:
        hb = conn.wait_heartbeat(timeout=5)
        assert hb is not None and hb.get_srcSystem() == 1
        # a direct SERIAL port streams nothing until asked, as real SITL
        end = time.monotonic() + 2.0
        kinds = set()
        while time.monotonic() < end:
            m = conn.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                kinds.add(m.get_type())
        assert "GLOBAL_POSITION_INT" not in kinds
    finally:
        conn.close()


def test_shutdown_stops_instances_and_leaves_tlogs(fake_run):
    pids = [v["autopilot"]["pid"] for v in fake_run.endpoints["vehicles"]]
    assert fake_run.stop(signal.SIGTERM) == 0
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    out = fake_run.out
    conn = mavutil.mavlink_connection(str(out / "vehicle1-autopilot.tlog"))
    kinds: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    conn.close()
    assert kinds["REQUEST_DATA_STREAM"] >= 1 and kinds["GLOBAL_POSITION_INT"] > 50
    assert kinds["SET_POSITION_TARGET_GLOBAL_INT"] >= 1  # forwarded from the proxy client
    assert "BAD_DATA" not in kinds
    summary = json.loads((out / "harness.json").read_text())
    # the radio links' positions came from the instances' telemetry: both flew 20 m north
    e1, n1, u1 = summary["positions_enu"]["1"]
    e2, n2, u2 = summary["positions_enu"]["2"]
    assert abs(e1) < 0.5 and abs(n1 - 20) < 0.5 and abs(u1) < 0.3
    assert abs(e2 - 30) < 0.5 and abs(n2 - 20) < 0.5 and abs(u2) < 0.3
    for v in ("1", "2"):
        ap = summary["vehicles"][v]["autopilot"]
        assert ap["exit_status"] == 0 and ap["positions"] > 50
    assert summary["problems"] == []


def test_missing_binary_early_exit_and_busy_port(tmp_path):
    missing = tmp_path / "nope" / "arducopter"
    r = run_cli("--autopilot", "arducopter", "--ardupilot-bin", str(missing), "--vehicles", "1",
                "--out", str(tmp_path / "r1"))
    assert r.returncode == 2 and f"{missing}: no such file" in r.stderr
    env = {k: v for k, v in os.environ.items() if k != ENV_BIN}
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "sitl", "--autopilot", "arducopter",
                        "--vehicles", "1", "--out", str(tmp_path / "r0")], cwd=REPO,
                       capture_output=True, text=True, timeout=30, env=env)
    assert r.returncode == 2 and ENV_BIN in r.stderr

    wrapper = make_wrapper(tmp_path / "arducopter")
    base = free_ports_base([0, 2, 3])
    t0 = time.monotonic()
    r = run_cli("--autopilot", "arducopter", "--ardupilot-bin", str(wrapper), "--vehicles", "1",
                "--sitl-base-port", str(base), "--tcp-base", "0", "--udp-base", "0",
                "--out", str(tmp_path / "r2"), env={"FAKE_ARDUCOPTER_EXIT": "3"})
    assert r.returncode == 2, r.stderr
    assert time.monotonic() - t0 < 20
    assert f"({wrapper}) exited with status 3" in r.stderr
    assert str(tmp_path / "r2" / "ardupilot" / "vehicle1" / "stdout.log") in r.stderr
    assert "Vehicle model (+) not found" in r.stderr  # the tail of its output

    with socket.socket() as s:
        s.bind(("127.0.0.1", base))
        s.listen()
        r = run_cli("--autopilot", "arducopter", "--ardupilot-bin", str(wrapper), "--vehicles",
                    "1", "--sitl-base-port", str(base), "--tcp-base", "0", "--udp-base", "0",
                    "--out", str(tmp_path / "r3"))
    assert r.returncode == 2
    assert f"TCP port {base} (SERIAL0 of ArduPilot instance 0) is already in use" in r.stderr


def test_find_binary_and_command_line(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV_BIN, raising=False)
    with pytest.raises(ArduPilotError, match="--ardupilot-bin"):
        find_ardupilot_bin(None)
    f = tmp_path / "arducopter"
    f.write_text("")
    with pytest.raises(ArduPilotError, match="not executable"):
        find_ardupilot_bin(f)
    make_wrapper(f)
    monkeypatch.setenv(ENV_BIN, str(f))
    assert find_ardupilot_bin(None) == f.resolve()
    cmd = ap_command(ArduPilotOptions(binary=f, wipe=False), 2, Geodetic(1.5, 2.25, 80.0), 7,
                     1.0, [Path("/a/copter.parm"), Path("/b/x.parm")])
    assert cmd[1:] == ["--model", "+", "--speedup", "1", "-I", "2", "--home",
                       "1.5000000,2.2500000,80.00,0", "--sysid", "7", "--defaults",
                       "/a/copter.parm,/b/x.parm"]


# ---------------------------------------------------------------------------------------------
@pytest.mark.skipif(real_ardupilot_bin() is None,
                    reason=f"no ArduPilot SITL binary: set {ENV_BIN} to build/sitl/bin/"
                           f"arducopter of an ArduPilot checkout to run this test")
def test_real_arducopter_three_instances(tmp_path):
    """GUIDED, arm, takeoff, global setpoint 20 m away, land on each of three real instances."""
    base = free_ports_base([10 * k + o for k in range(3) for o in (0, 2, 3)])
    speedup = 5.0
    h = HarnessProcess(tmp_path / "run", "--autopilot", "arducopter", "--ardupilot-bin",
                       str(real_ardupilot_bin()), "--vehicles", "3", "--sitl-base-port", str(base),
                       "--tcp-base", "0", "--udp-base", "0", "--link-base", "0",
                       "--speedup", str(speedup), timeout=90)
    try:
        ep = h.endpoints
        with ThreadPoolExecutor(3) as pool:
            futs = [pool.submit(fly_guided, v["tcp"], v["sysid"], home_of(ep, k), speedup,
                                True, 120.0, 1.0) for k, v in enumerate(ep["vehicles"])]
            results = [f.result(timeout=240) for f in futs]
        for r in results:
            assert_flight(r, tol=1.0)
    finally:
        assert h.stop() == 0
