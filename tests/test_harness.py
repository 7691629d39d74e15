"""``mavswarm sitl``: the networked harness, driven by real pymavlink clients on loopback.

Each module-level harness runs as a subprocess (``python -m sitl.cli sitl ...``) on free ports
(every base 0), so these tests exercise the CLI, the sockets and the shutdown path as a user
would.  The flight helpers are shared with ``test_ardupilot.py``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.harness import HarnessConfig, HarnessError, port_layout, split_frames
from sitl.harness_net import pack_datagrams
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from tests.conftest import stop_process

M = mavlink2
REPO = Path(__file__).resolve().parents[1]
SPEEDUP = 5.0
POS_MASK = 0b0000_1111_1111_1000  # position only


# ---------------------------------------------------------------------------------------------
# A harness subprocess
class HarnessProcess:
    """``mavswarm sitl`` in a subprocess; ``endpoints`` once it listens; ``stop()`` by SIGINT."""

    def __init__(self, out: Path, *args: str, timeout: float = 30.0,
                 env: dict[str, str] | None = None) -> None:
        self.out = out
        self.endpoints_path = out / "endpoints.json"
        cmd = [sys.executable, "-m", "sitl.cli", "sitl", "--out", str(out),
               "--endpoints", str(self.endpoints_path), *args]
        self.log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **(env or {})})
        self.started = time.monotonic()
        deadline = self.started + timeout
        while not self.endpoints_path.exists():
            if self.proc.poll() is not None:
                self.log.flush()
                raise RuntimeError(f"harness exited with {self.proc.returncode}: "
                                   f"{self.output()}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"no endpoints after {timeout} s: {self.output()}")
            time.sleep(0.05)
        self.ready_after = time.monotonic() - self.started
        self.endpoints = json.loads(self.endpoints_path.read_text())

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()

    def vehicle_unix(self, host_unix: float | None = None) -> float:
        """The simulated vehicles' Unix time (their SYSTEM_TIME) at host time ``host_unix``
        (now): it runs ``--speedup`` times the host's from the harness's start."""
        c = self.endpoints["clock"]
        w = time.time() if host_unix is None else host_unix
        return c["unix0"] + c["speedup"] * (w - c["unix0"])

    def host_unix(self, vehicle_unix: float) -> float:
        """The host time at which the vehicles' clock reads ``vehicle_unix``."""
        c = self.endpoints["clock"]
        return c["unix0"] + (vehicle_unix - c["unix0"]) / c["speedup"]

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        rc = stop_process(self.proc, sig, timeout)
        self.log.close()
        return rc


def free_ports_base(offsets: list[int], kind: int = socket.SOCK_STREAM, tries: int = 200) -> int:
    """A base port such that base + every offset is free on loopback right now."""
    import random

    rng = random.Random(os.getpid())
    for _ in range(tries):
        base = rng.randrange(20000, 60000)
        socks = []
        try:
            for off in offsets:
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind(("127.0.0.1", base + off))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range found")


# ---------------------------------------------------------------------------------------------
# A pymavlink ground station
class Gcs:
    """A blocking pymavlink client with the waits a flight script needs (wall-clock timeouts)."""

    def __init__(self, url: str, target: int, speedup: float = 1.0) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                               dialect="ardupilotmega", autoreconnect=False)
        self.target = target
        self.speedup = speedup
        self.last: dict[str, Any] = {}
        self.texts: list[str] = []
        self._next_hb = 0.0

    def close(self) -> None:
        self.conn.close()

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self, timeout: float = 0.05) -> Any:
        """One message from the target (or None); heartbeats at 1 Hz of simulated time."""
        now = time.monotonic()
        if now >= self._next_hb:
            self.heartbeat()
            self._next_hb = now + 1.0 / self.speedup
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is None or m.get_srcSystem() != self.target:
            return None
        self.last[m.get_type()] = m
        if m.get_type() == "STATUSTEXT":
            self.texts.append(m.text)
        return m

    def wait(self, pred: Any, timeout_sim: float, what: str) -> float:
        """Pump until ``pred()``; returns the wall time it took."""
        t0 = time.monotonic()
        end = t0 + timeout_sim / self.speedup + 2.0
        while time.monotonic() < end:
            self.pump()
            try:
                if pred():
                    return time.monotonic() - t0
            except (KeyError, AttributeError):
                pass
        raise AssertionError(f"timed out waiting for {what}; last: "
                             f"{ {k: str(v) for k, v in self.last.items()} }")

    def command(self, command: int, *params: float, retry_until_ok: float = 0.0) -> int:
        """COMMAND_LONG, wait for its ack; retried while refused for ``retry_until_ok`` s."""
        p = list(params) + [0.0] * (7 - len(params))
        end = time.monotonic() + retry_until_ok / self.speedup
        while True:
            self.last.pop("COMMAND_ACK", None)
            self.conn.mav.command_long_send(self.target, 1, command, 0, *p)
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                m = self.pump()
                if m is not None and m.get_type() == "COMMAND_ACK" and m.command == command:
                    break
            else:
                continue  # lost (UDP before the first reply): send again
            ack = self.last["COMMAND_ACK"]
            if ack.result == M.MAV_RESULT_ACCEPTED or time.monotonic() > end:
                return ack.result
            time.sleep(0.5 / self.speedup)

    def set_interval(self, msg_id: int, hz: float) -> None:
        assert self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz) == \
            M.MAV_RESULT_ACCEPTED

    def position(self) -> Geodetic:
        g = self.last["GLOBAL_POSITION_INT"]
        return Geodetic(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)

    def rel_alt(self) -> float:
        return self.last["GLOBAL_POSITION_INT"].relative_alt * 1e-3

    def armed(self) -> bool:
        hb = self.last["HEARTBEAT"]
        return bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def fly_guided(url: str, sysid: int, home: Geodetic, speedup: float = SPEEDUP,
               request_streams: bool = True, arm_wait_s: float = 60.0,
               tol: float = 0.3) -> dict[str, Any]:
    """GUIDED, arm, take off to 10 m, 20 m north by SET_POSITION_TARGET_GLOBAL_INT, land.

    Returns the positions reached (metres north/east/down of ``home``) for the caller to
    assert.  Waits are in simulated seconds; ``arm_wait_s`` covers the EKF warm-up.
    """
    g = Gcs(url, sysid, speedup)
    res: dict[str, Any] = {}
    try:
        g.heartbeat()  # a UDP server answers only after it has heard from us
        g.wait(lambda: g.last["HEARTBEAT"].get_srcComponent() == 1, 30, "a heartbeat")
        res["autopilot"] = g.last["HEARTBEAT"].autopilot
        if request_streams:
            g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
            g.set_interval(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2)
        g.wait(lambda: g.last["GLOBAL_POSITION_INT"].lat != 0, max(30.0, arm_wait_s),
               "a position")

        def ned() -> tuple[float, float, float]:
            p = g.position()
            return geodetic_to_ned(home, p.lat, p.lon, p.alt)

        res["start"] = ned()
        res["mode_result"] = g.command(M.MAV_CMD_DO_SET_MODE,
                                       M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
        res["arm_result"] = g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                                      retry_until_ok=arm_wait_s)
        res["takeoff_result"] = g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10)
        g.wait(lambda: g.rel_alt() >= 9.7, 30, "10 m")
        res["climbed"] = ned()
        target = ned_to_geodetic(home, 20.0, 0.0, 0.0)
        t_end = time.monotonic() + 30 / speedup + 2
        while time.monotonic() < t_end:
            g.conn.mav.set_position_target_global_int_send(
                0, sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_MASK,
                round(target.lat * 1e7), round(target.lon * 1e7), 10.0, 0, 0, 0, 0, 0, 0, 0, 0)
            try:
                g.wait(lambda: math.dist(ned()[:2], (20.0, 0.0)) < tol, 1.0, "20 m north")
                break
            except AssertionError:
                continue
        g.wait(lambda: math.dist(ned()[:2], (20.0, 0.0)) < tol, 5, "20 m north")
        res["reached"] = ned()
        res["land_result"] = g.command(M.MAV_CMD_NAV_LAND)
        g.wait(lambda: not g.armed(), 60, "landed and disarmed")
        res["landed"] = ned()
        res["texts"] = list(g.texts)
    finally:
        g.close()
    return res


def assert_flight(res: dict[str, Any], tol: float = 0.3) -> None:
    """The flight of :func:`fly_guided` went where it was sent (``tol`` m horizontally)."""
    assert res["autopilot"] == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert math.dist(res["start"], (0.0, 0.0, 0.0)) < max(0.5, tol)
    for k in ("mode_result", "arm_result", "takeoff_result", "land_result"):
        assert res[k] == M.MAV_RESULT_ACCEPTED, k
    n, e, d = res["climbed"]
    assert abs(n) < max(0.5, tol) and abs(e) < max(0.5, tol) and -d >= 9.7
    n, e, d = res["reached"]
    assert abs(n - 20.0) < tol and abs(e) < tol and abs(-d - 10.0) < max(0.5, tol)
    n, e, d = res["landed"]
    assert abs(n - 20.0) < max(0.5, tol) and abs(e) < max(0.5, tol) and abs(d) < max(0.3, tol)


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    out = tmp_path_factory.mktemp("harness") / "run"
    h = HarnessProcess(out, "--vehicles", "3", "--tcp-base", "0", "--udp-base", "0",
                       "--link-base", "0", "--speedup", str(SPEEDUP))
    yield h
    h.stop()


def home_of(ep: dict[str, Any], k: int) -> Geodetic:
    hm = ep["vehicles"][k]["home"]
    return Geodetic(hm["lat"], hm["lon"], hm["alt"])


def test_endpoints_table(harness):
    ep = harness.endpoints
    assert harness.ready_after < 10.0
    assert [v["id"] for v in ep["vehicles"]] == [1, 2, 3]
    assert [v["sysid"] for v in ep["vehicles"]] == [1, 2, 3]
    assert [(lk["a"], lk["b"]) for lk in ep["links"]] == [(1, 2), (2, 3)]
    urls = [v[k] for v in ep["vehicles"] for k in ("tcp", "udp", "serial1", "serial2")]
    urls += [lk[k] for lk in ep["links"] for k in ("a_end", "b_end")]
    assert len(set(urls)) == len(urls) == 16
    for v in ep["vehicles"]:
        assert v["tcp"].startswith("tcp:127.0.0.1:") and v["udp"].startswith("udpout:127.0.0.1:")
    # homes: 30 m apart east of the shared origin
    o = ep["origin"]
    for k in range(3):
        n, e, _ = geodetic_to_ned(Geodetic(o["lat"], o["lon"], o["alt"]), *vars(home_of(ep, k))
                                  .values())
        assert abs(n) < 1e-6 and abs(e - 30.0 * k) < 1e-6


def test_pymavlink_flights_over_tcp_and_udp(harness):
    """Two clients fly two vehicles at once: one on SERIAL0 (TCP), one on the UDP GCS port."""
    ep = harness.endpoints
    t0 = time.monotonic()
    with ThreadPoolExecutor(2) as pool:
        tcp = pool.submit(fly_guided, ep["vehicles"][0]["tcp"], 1, home_of(ep, 0))
        # the UDP port streams at its boot stream rates already; ask anyway, as a script would
        udp = pool.submit(fly_guided, ep["vehicles"][1]["udp"], 2, home_of(ep, 1))
        r_tcp, r_udp = tcp.result(), udp.result()
    wall = time.monotonic() - t0
    assert_flight(r_tcp)
    assert_flight(r_udp)
    # about 40 simulated seconds of flight at 5x
    assert wall < 25.0


def test_tcp_serial_port_serves_one_client_at_a_time(harness):
    url = harness.endpoints["vehicles"][2]["serial1"]
    port = int(url.rsplit(":", 1)[1])
    first = socket.create_connection(("127.0.0.1", port), timeout=5)
    try:
        time.sleep(0.3)
        second = socket.create_connection(("127.0.0.1", port), timeout=5)
        second.settimeout(5)
        assert second.recv(100) == b""  # closed by the server, nothing sent
        second.close()
        first.settimeout(5)
        data = first.recv(4096)  # the first client still gets heartbeats
        assert data[:1] in (b"\xfd", b"\xfe")
    finally:
        first.close()
    # after the first leaves, the next client is served
    time.sleep(0.3)
    third = socket.create_connection(("127.0.0.1", port), timeout=5)
    third.settimeout(5)
    try:
        assert third.recv(4096)[:1] == b"\xfd"
    finally:
        third.close()


def test_udp_port_is_silent_until_someone_sends(harness):
    port = int(harness.endpoints["vehicles"][2]["udp"].rsplit(":", 1)[1])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(1.0)
    s.bind(("127.0.0.1", 0))
    try:
        # nothing before we send (a server has nobody to reply to)
        s.connect(("127.0.0.1", port))
        with pytest.raises(TimeoutError):
            s.recv(4096)
        mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        s.send(mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav))
        got = M.MAVLink(None)
        kinds: set[str] = set()
        want = {"HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS"}
        end = time.monotonic() + 3.0
        while time.monotonic() < end and not want <= kinds:
            data = s.recv(4096)
            assert len(data) <= 1400
            kinds |= {m.get_type() for m in got.parse_buffer(data) or []}
        # the GCS port streams at MAVProxy's 4 Hz without being asked
        assert want <= kinds
    finally:
        s.close()
    # tlogs are flushed at least every second while the harness runs
    time.sleep(1.2)
    conn = mavutil.mavlink_connection(str(harness.out / "vehicle3-udp.tlog"))
    seen = set()
    while (m := conn.recv_match()) is not None:
        seen.add(m.get_type())
    conn.close()
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= seen


def test_radio_link_status_and_data_end_to_end(harness):
    """Heartbeats on both ends bring RADIO_STATUS from 51/68; text sent on A arrives at B."""
    lk = harness.endpoints["links"][0]
    a = mavutil.mavlink_connection(lk["a_end"], source_system=1, source_component=191)
    b = mavutil.mavlink_connection(lk["b_end"], source_system=2, source_component=191)
    got = {"a": [], "b": []}
    texts_b: list[str] = []
    texts_a: list[str] = []
    stop = threading.Event()

    def reader(conn: Any, side: str, texts: list[str]) -> None:
        while not stop.is_set():
            m = conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "RADIO_STATUS":
                got[side].append((m.get_srcSystem(), m.get_srcComponent(), m.rssi, m.remrssi,
                                  m.noise, m.remnoise, m.txbuf))
            elif m.get_type() == "STATUSTEXT":
                texts.append(m.text)

    threads = [threading.Thread(target=reader, args=(a, "a", texts_a), daemon=True),
               threading.Thread(target=reader, args=(b, "b", texts_b), daemon=True)]
    for t in threads:
        t.start()
    try:
        sim_s = 8.0
        for i in range(int(sim_s * 2)):
            if i % 2 == 0:
                for conn in (a, b):
                    conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                            M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            a.mav.statustext_send(M.MAV_SEVERITY_INFO, f"from a {i}".encode())
            b.mav.statustext_send(M.MAV_SEVERITY_INFO, f"from b {i}".encode())
            time.sleep(0.5 / SPEEDUP)
        time.sleep(1.0)
    finally:
        stop.set()
        for t in threads:
            t.join(2)
        a.close()
        b.close()
    for side in ("a", "b"):
        reports = got[side]
        # about one report per heartbeat (1 Hz of simulated time)
        assert sim_s - 3 <= len(reports) <= sim_s + 2, (side, len(reports))
        assert all(r[0] == 51 and r[1] == 68 for r in reports)
        last = reports[-1]
        rssi, remrssi, noise, remnoise, txbuf = last[2:]
        # 30 m apart: strong signal well above a noise floor of about 19
        assert rssi > noise + 40 and 10 <= noise <= 35
        assert remrssi > remnoise + 40 and txbuf > 80
    assert [t for t in texts_b if t.startswith("from a")][:3] == ["from a 0", "from a 1",
                                                                  "from a 2"]
    assert len(texts_b) >= 14 and len(texts_a) >= 14
    assert not any(t.startswith("from b") for t in texts_b)


def test_tlogs_replay_after_sigint(harness):
    """Stops the module's harness: every tlog parses and carries Unix time stamps."""
    stopped_at = time.time()
    assert harness.stop(signal.SIGINT) == 0
    out = harness.out
    names = sorted(p.name for p in out.glob("*.tlog"))
    for expected in ("vehicle1-serial0.tlog", "vehicle2-udp.tlog", "link1-2-end1.tlog",
                     "link1-2-end2.tlog"):
        assert expected in names
    kinds: dict[str, dict[str, int]] = {}
    for name in names:
        conn = mavutil.mavlink_connection(str(out / name), dialect="ardupilotmega")
        k: dict[str, int] = {}
        first = last = None
        while (m := conn.recv_match()) is not None:
            k[m.get_type()] = k.get(m.get_type(), 0) + 1
            first = first or m._timestamp
            last = m._timestamp
        conn.close()
        kinds[name] = k
        assert "BAD_DATA" not in k, name
        assert stopped_at - 600 < first <= last <= stopped_at + 1.0, name
    v1 = kinds["vehicle1-serial0.tlog"]
    assert v1["GLOBAL_POSITION_INT"] > 100 and v1["COMMAND_LONG"] >= 5  # both directions
    assert v1["SET_POSITION_TARGET_GLOBAL_INT"] >= 1
    assert kinds["link1-2-end1.tlog"]["RADIO_STATUS"] >= 5
    assert kinds["link1-2-end2.tlog"]["STATUSTEXT"] >= 28  # sent by b, and a's delivered
    summary = json.loads((out / "harness.json").read_text())
    assert summary["virtual_s"] > 20
    assert summary["links"][0]["radios"]["a"]["packets_received"] > 10
    assert "stopped after" in harness.output()


# ---------------------------------------------------------------------------------------------
def test_duration_stops_by_itself_and_explicit_port_layout(tmp_path):
    tcp = free_ports_base([0, 2, 3, 10, 12, 13])
    udp = free_ports_base([0, 10, 1000, 1001], socket.SOCK_DGRAM)
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "sitl.cli", "sitl", "--vehicles", "2", "--duration", "4",
         "--speedup", "4", "--tcp-base", str(tcp), "--udp-base", str(udp), "--link-base",
         str(udp + 1000), "--out", str(tmp_path / "run"), "--endpoints",
         str(tmp_path / "ep.json")], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert time.monotonic() - t0 < 10
    ep = json.loads((tmp_path / "ep.json").read_text())
    v = ep["vehicles"]
    assert [x["tcp"] for x in v] == [f"tcp:127.0.0.1:{tcp}", f"tcp:127.0.0.1:{tcp + 10}"]
    assert [x["serial1"] for x in v] == [f"tcp:127.0.0.1:{tcp + 2}",
                                         f"tcp:127.0.0.1:{tcp + 12}"]
    assert [x["serial2"] for x in v] == [f"tcp:127.0.0.1:{tcp + 3}",
                                         f"tcp:127.0.0.1:{tcp + 13}"]
    assert [x["udp"] for x in v] == [f"udpout:127.0.0.1:{udp}", f"udpout:127.0.0.1:{udp + 10}"]
    assert ep["links"] == [{"a": 1, "b": 2, "a_end": f"udpout:127.0.0.1:{udp + 1000}",
                            "b_end": f"udpout:127.0.0.1:{udp + 1001}"}]
    summary = json.loads((tmp_path / "run" / "harness.json").read_text())
    assert summary["virtual_s"] == pytest.approx(4.0, abs=0.5)


def test_busy_port_is_a_clear_error(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    busy = s.getsockname()[1]
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "sitl.cli", "sitl", "--vehicles", "1", "--duration", "1",
             "--tcp-base", str(busy), "--udp-base", "0", "--link-base", "0",
             "--out", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True,
            timeout=30)
    finally:
        s.close()
    assert proc.returncode == 2
    assert f"TCP port {busy} (vehicle 1 SERIAL0) is already in use" in proc.stderr
    assert "--tcp-base" in proc.stderr


def test_port_layout_and_helpers():
    cfg = HarnessConfig(out=Path("x"))
    lay = port_layout(2, 1, cfg)
    assert lay["vehicles"] == [[5760, 5762, 5763, 14600], [5770, 5772, 5773, 14610]]
    assert lay["links"] == [[15600, 15601]]
    with pytest.raises(HarnessError, match="used twice"):
        port_layout(101, 1, cfg)  # vehicle 101's UDP port is link 1's first end
    with pytest.raises(HarnessError, match="out of range"):
        port_layout(1, 30000, cfg)
    assert port_layout(3, 2, HarnessConfig(out=Path("x"), tcp_base=0, udp_base=0,
                                           link_base=0))["links"] == [[0, 0], [0, 0]]
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [mav.heartbeat_encode(2, 3, 0, 0, 0).pack(mav) for _ in range(100)]
    assert split_frames(b"".join(frames)) == frames
    assert split_frames(b"".join(frames)[:-1]) is None
    grams = pack_datagrams(frames, 100)
    assert b"".join(grams) == b"".join(frames) and all(len(g) <= 100 for g in grams)
