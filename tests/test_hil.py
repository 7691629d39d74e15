"""Hardware-in-loop with mocked links: real ``mavswarm agent`` processes on serial radio ports.

``mavswarm sitl`` serves three simulated vehicles in a line (1 - 2 - 3, 30 m apart) and one
SiK radio pair per link as UDP ends.  Each agent's radio is a pseudo-terminal: the test owns
the master side and bridges it to the harness's UDP link end (``PtyBridge``), and the agent
opens the slave as a serial port (``/dev/pts/N:57600``), so its serial code path (pyserial
through pymavlink) runs as with a SiK radio on a USB serial adapter.  The autopilot link is
the harness's SERIAL0 TCP port.  Events ``Z^k`` are announced by the test on each agent's
``--events`` UDP port (a free port the agent reports in ``agent.json``).

Timing: the harness runs at speed-up 3; every agent's timers follow its vehicle's clock
(``onboard.clock``), the period clock is the vehicles' SYSTEM_TIME, and the mission start is
on that clock.  Short periods (2 + 3 x 4.5 + 2 x 3 = 21.5 vehicle seconds: moves as long as
ArduCopter's take) keep the test near 30 s.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import selectors
import socket
import threading
import time
import tty
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.geo import Geodetic, geodetic_to_ned
from onboard.protocol import Event
from tests.test_harness import HarnessProcess
from tests.test_runtime import AgentProcess, agent_config, write_toml

# pymavlink opens serial ports with pyserial, a dependency of the agent on hardware
pytest.importorskip("serial", reason="serial radio ports need pyserial (pip install pyserial)")

M = mavlink2
EVENT = (100.0, 0.0)          # east of vehicle 3 (at 60 m): vehicle 3 serves every event
ALTITUDES = {1: 8.0, 2: 10.0, 3: 12.0}
# move_s: the 5.7 m move2 (2 sqrt(2) eps) takes ArduCopter's time, about 4.3 s to arrive
# (within 1 m, below 0.5 m/s; tests/test_moves.py); a dwell measures only once its vehicle has
# arrived, at most 1 s into the dwell here (dwell_s - settle_s - 4 reports), so the 2.5 s of
# mission_small's timing would drop every dwell2
TIMING = {"flood_s": 2.0, "move_s": 4.5, "dwell_s": 3.0}
TIMING_EPS = 2.0   # the perturbation eps, m
PERIOD_S = 21.5
PERIODS = 2                   # periods every agent must have run together
LEAD_S = 15.0                 # from launching the agents to period 0 (bring-up takes ~11 s)
SPEEDUP = 3.0
START_WALL_S = 5.0            # host seconds for the agent processes to start


class PtyBridge:
    """Pseudo-terminal pairs whose master sides are bridged to UDP ports, in one thread.

    Bytes the agent writes to its serial port go to the radio's UDP end as datagrams; bytes
    from the radio go into the master (dropped if its buffer is full, as a UART overflows).
    """

    def __init__(self) -> None:
        self.sel = selectors.DefaultSelector()
        self.pairs: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add(self, udp_target: tuple[str, int]) -> str:
        """A new pty bridged to ``udp_target``; returns the slave's device path."""
        master, slave = os.openpty()
        tty.setraw(slave)   # no echo or line editing before the agent configures the port
        os.set_blocking(master, False)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        p = {"master": master, "slave": slave, "sock": sock, "target": udp_target,
             "to_radio": 0, "from_radio": 0, "dropped": 0, "path": os.ttyname(slave)}
        self.pairs.append(p)
        self.sel.register(master, selectors.EVENT_READ, ("pty", p))
        self.sel.register(sock, selectors.EVENT_READ, ("udp", p))
        return p["path"]

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for key, _ in self.sel.select(0.05):
                kind, p = key.data
                try:
                    if kind == "pty":
                        data = os.read(p["master"], 4096)
                        p["sock"].sendto(data, p["target"])
                        p["to_radio"] += len(data)
                    else:
                        data = p["sock"].recv(65536)
                        try:
                            os.write(p["master"], data)
                            p["from_radio"] += len(data)
                        except BlockingIOError:
                            p["dropped"] += len(data)
                except OSError as e:
                    # EIO: nobody has the slave open (the agent not started yet, or gone)
                    if e.errno not in (errno.EIO, errno.EAGAIN, errno.ECONNREFUSED):
                        raise

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        for p in self.pairs:
            for fd in (p["master"], p["slave"]):
                with contextlib.suppress(OSError):
                    os.close(fd)
            p["sock"].close()
        self.sel.close()


def _udp(url: str) -> tuple[str, int]:
    host, port = url.split(":")[-2:]
    return host, int(port)


def _count_radio_status(path: Path) -> int:
    """RADIO_STATUS frames from the radio (51/68) in a tlog."""
    n = 0
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    try:
        while (m := mlog.recv_match(type="RADIO_STATUS")) is not None:
            n += (m.get_srcSystem(), m.get_srcComponent()) == (51, 68)
    finally:
        mlog.close()
    return n


def _vehicle_view(url: str, sysid: int, origin: Geodetic, timeout: float = 10.0) -> dict:
    """HEARTBEAT and position of a vehicle through its UDP GCS port (a pymavlink client)."""
    c = mavutil.mavlink_connection(url, source_system=255, source_component=190,
                                   dialect="ardupilotmega")
    got: dict = {}
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= set(got):
            c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = c.recv_match(blocking=True, timeout=0.3)
            if m is not None and m.get_srcSystem() == sysid:
                got[m.get_type()] = m
    finally:
        c.close()
    hb, gp = got["HEARTBEAT"], got["GLOBAL_POSITION_INT"]
    n, e, _ = geodetic_to_ned(origin, gp.lat * 1e-7, gp.lon * 1e-7, 0.0)
    return {"armed": bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED), "mode": hb.custom_mode,
            "en": (e, n), "alt": gp.relative_alt * 1e-3}


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals (POSIX)")
def test_three_agents_on_serial_radio_ports_fly_two_periods(tmp_path):
    t_start = time.monotonic()
    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "3", "--spacing", "30", "--tcp-base",
                       "0", "--udp-base", "0", "--link-base", "0", "--speedup", str(SPEEDUP))
    bridge = PtyBridge()
    agents: dict[int, AgentProcess] = {}
    try:
        ep = h.endpoints
        og = ep["origin"]
        origin = Geodetic(og["lat"], og["lon"], og["alt"])
        polygon = [[-50.0, -50.0], [110.0, -50.0], [110.0, 50.0], [-50.0, 50.0]]
        radios: dict[int, list[tuple[int, str]]] = {1: [], 2: [], 3: []}
        for lk in ep["links"]:
            for vid, other, end in ((lk["a"], lk["b"], "a_end"), (lk["b"], lk["a"], "b_end")):
                radios[vid].append((other, bridge.add(_udp(lk[end]))))
        bridge.start()
        mission_start = h.vehicle_unix() + LEAD_S + START_WALL_S * SPEEDUP
        for v in ep["vehicles"]:
            vid = v["id"]
            doc = agent_config(
                vid, og, mission_start=mission_start,
                flight={"altitude_m": ALTITUDES[vid], "start": [30.0 * (vid - 1), 0.0]},
                workspace={"polygon": polygon},
                radios={"neighbours": [nb for nb, _ in radios[vid]]},
                timing=TIMING, algorithm={"eps": TIMING_EPS, "gamma": 0.1},
                filter={"settle_s": 1.0}, safety={"max_step_m": 10.0})
            cfg = write_toml(tmp_path / f"agent{vid}.toml", doc)
            agents[vid] = AgentProcess(tmp_path / f"agent{vid}", cfg, v["tcp"],
                                       [f"{path}:57600" for _, path in radios[vid]],
                                       events="udpin:127.0.0.1:0")

        # Announce Z^0, Z^1 on each agent's events port once it is open (sent 3 times: UDP).
        ev_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gs = M.MAVLink(None, 255, 190)
        for a in agents.values():
            a.wait_for(lambda a=a: (a.out / "agent.json").exists(), 20, "agent.json")
            addr = _udp(a.json("agent.json")["ports"]["events"]["local"])
            for _ in range(3):
                for k in range(PERIODS + 2):   # one spare: a slow start joins period 1
                    ev_sock.sendto(Event(k, *EVENT).to_tunnel().pack(gs), addr)
        ev_sock.close()

        def common() -> set[int]:
            return set.intersection(*({r["k"] for r in a.json("metrics.json")}
                                      for a in agents.values()))

        t_end = h.host_unix(mission_start + (PERIODS + 1) * PERIOD_S) + 5.0
        agents[1].wait_for(lambda: len(common()) >= PERIODS, t_end - time.time(),
                           f"{PERIODS} periods run by every agent")
        ks = sorted(common())
        time.sleep(TIMING["move_s"] / SPEEDUP)   # move3 of the last period: to the new iterate
        for a in agents.values():
            assert a.stop() == 0, a.output()[-2000:]
        statuses = {vid: a.json("status.json") for vid, a in agents.items()}   # at the stop
        # After the stop GUIDED holds the last target: let each vehicle settle on it (the
        # machine may be loaded, so poll rather than sleep a fixed time).
        views = {}
        for v in ep["vehicles"]:
            target = statuses[v["id"]]["setpoint"]
            until = time.monotonic() + 15.0
            while True:
                views[v["id"]] = _vehicle_view(v["udp"], v["sysid"], origin)
                if math.dist(views[v["id"]]["en"], target) < 0.5 or time.monotonic() > until:
                    break
                time.sleep(0.5)
    finally:
        for a in agents.values():
            a.stop()
        bridge.close()
        h.stop()
    elapsed = time.monotonic() - t_start

    for vid, a in agents.items():
        kinds = a.kinds()
        for k in ("autopilot heartbeat", "armed", "state bringup -> to_start",
                  "state to_start -> ready", "state ready -> period", "stopped"):
            assert k in kinds, (vid, kinds)
        assert not any(k.startswith(("state period -> ready", "state ready -> link_lost",
                                     "port failed")) for k in kinds), (vid, kinds)
        recs = [r for r in a.json("metrics.json") if r["k"] in ks]
        assert [r["k"] for r in recs] == list(range(ks[0], ks[0] + len(ks)))
        assert ks[0] <= 1   # period 0, or 1 after a slow start
        for r in recs:
            assert r["floodmin_complete"] and r["i_star"] == 3, (vid, r)
            assert r["event"] == list(EVENT)
            assert math.dist(r["new_x"], r["x"]) <= 10.0 + 1e-6
            assert set(r["links"]) == {str(nb) for nb, _ in radios[vid]}
            for g in r["links"].values():   # every dwell had a filtered gain both ways
                assert all(g[key] is not None for key in ("h1_out", "h2_out", "h1_in",
                                                          "h2_in")), (vid, r)
        moved = [math.hypot(*r["u1"]) for r in recs]
        assert all(u > 0 for u in moved) if vid == 3 else all(u == 0 for u in moved)

        # RADIO_STATUS came in over each serial radio port: counted in the agent's own tlog,
        # by its decoder, and equal to what the harness's radio end put out
        st = statuses[vid]
        for nb, _ in radios[vid]:
            port = f"radio{nb}"
            n_agent = _count_radio_status(a.out / f"agent{vid}-{port}.tlog")
            lo, hi = sorted((vid, nb))
            n_radio = _count_radio_status(tmp_path / "sitl" / f"link{lo}-{hi}-end{vid}.tlog")
            # one report per agent heartbeat: 4 Hz in the dwells (6 s of each 21.5 s period),
            # 1 Hz otherwise: well over 50 seen here
            assert n_agent >= 50, (vid, port, n_agent)
            assert n_radio - 5 <= n_agent <= n_radio, (vid, port, n_agent, n_radio)
            assert st["radios"][port]["accepted"] >= 0.95 * n_agent
            assert st["radios"][port]["invalid"] == 0 and st["radios"][port]["wrong_source"] == 0

        # the vehicle ends where the agent's log says, still armed and in GUIDED, at altitude
        # (the last command is the last update's new x, or a perturbed point of the period
        # that had begun when the agent was stopped: within eps * sqrt(2) of it)
        view = views[vid]
        last = a.json("metrics.json")[-1]["new_x"]
        assert math.dist(view["en"], st["setpoint"]) < 0.5, (vid, view, st["setpoint"])
        # (both perturbed points are exactly that far: 1e-3 for the safety filter's QP, which
        # solves to ~1e-5 m; where the stop falls in the period depends on its length)
        assert math.dist(st["setpoint"], last) < TIMING_EPS * math.sqrt(2) + 1e-3
        assert view["armed"] and view["mode"] == 4 and abs(view["alt"] - ALTITUDES[vid]) < 0.5

    # vehicle 3 moved towards the event, the others did not take coverage steps
    assert agents[3].json("metrics.json")[-1]["new_x"][0] > 60.0
    for p in bridge.pairs:
        assert p["to_radio"] > 1000 and p["from_radio"] > 1000 and p["dropped"] == 0
    assert elapsed < 80, elapsed   # about 50 s; a slow start costs one period more


def test_pty_bridge_carries_bytes_both_ways(tmp_path):
    """The bridge alone: a serial client on the slave and a UDP peer."""
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    bridge = PtyBridge()
    try:
        path = bridge.add(peer.getsockname())
        bridge.start()
        conn = mavutil.mavlink_connection(path, baud=57600, source_system=7)
        try:
            conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0,
                                    0, 0)
            data, addr = peer.recvfrom(1024)
            assert M.MAVLink(None).parse_buffer(data)[0].get_type() == "HEARTBEAT"
            peer.sendto(M.MAVLink_radio_status_message(120, 40, 90, 20, 22, 0, 0).pack(
                M.MAVLink(None, 51, 68)), addr)
            m = conn.recv_match(type="RADIO_STATUS", blocking=True, timeout=2.0)
            assert m is not None and (m.rssi, m.remrssi, m.get_srcSystem()) == (120, 40, 51)
        finally:
            conn.close()
    finally:
        bridge.close()
        peer.close()


