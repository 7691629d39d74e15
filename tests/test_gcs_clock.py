"""``mavswarm gcs --clock CONN`` and ``[events]``: the station on the swarm's clock.

A scripted clock source (a MAVLink system 1 sending HEARTBEAT and SYSTEM_TIME over UDP) runs
five times as fast as the host, as SITL at ``--speedup 5`` does.  The station must follow it:
its heartbeat timeout (3 s of the swarm's clock) notices a silent agent after 0.6 host
seconds, and the event of ``[events]`` is announced ``lead_s`` before its period on the
swarm's Unix time (2.4 host seconds in), not on the host's (it would be 12 s).  Its tlogs stay
in host time.  About 5 s.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.runtime import GcsRuntime, load_gcs_config
from onboard.protocol import Event, decode_tunnel
from tests.test_gcs_runtime import SYSID, chain_toml, free_udp_ports

M = mavlink2
SPEEDUP = 5.0
BOOT0_S = 10.0          # the source's boot time when the test starts
RUN_S = 5.0             # host seconds the station runs


class ClockSource:
    """System 1 on a UDP server: HEARTBEAT and SYSTEM_TIME every 0.1 host s to whoever sent
    to it last; its clock runs SPEEDUP times the host's from ``unix0``."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        self.t0 = time.time()
        self.unix0 = self.t0
        self.peer: tuple[str, int] | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def swarm_unix(self, host: float) -> float:
        return self.unix0 + SPEEDUP * (host - self.t0)

    def run(self) -> None:
        while not self.stop.is_set():
            with contextlib.suppress(TimeoutError):
                _, self.peer = self.sock.recvfrom(4096)
            if self.peer is None:
                continue
            now = time.time()
            boot_s = BOOT0_S + SPEEDUP * (now - self.t0)
            for msg in (M.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3),
                        M.MAVLink_system_time_message(int(self.swarm_unix(now) * 1e6),
                                                      int(boot_s * 1000))):
                self.sock.sendto(msg.pack(self.mav), self.peer)
            time.sleep(0.1)


def test_station_follows_a_sped_up_clock_source(tmp_path: Path) -> None:
    clock = ClockSource()
    ports = free_udp_ports(3)
    sched = tmp_path / "events.csv"
    sched.write_text("period,east,north\n0,5.0,6.0\n")
    # period 0 at 15 s of the swarm's clock, announced 3 s before: 2.4 host s in
    start = clock.swarm_unix(clock.t0) + 15.0
    toml = chain_toml(ports) + (f'\n[events]\nschedule = "{sched.name}"\n'
                                f"mission_start_unix = {start!r}\nlead_s = 3.0\n")
    cfg = tmp_path / "gcs.toml"
    cfg.write_text(toml)
    gf = load_gcs_config(cfg)
    assert gf.events is not None and gf.events.schedule == {0: (5.0, 6.0)}

    # agent 1: heartbeats for 1.5 host s, then silent; it records the events it gets
    agent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    agent.settimeout(0.05)
    amav = M.MAVLink(None, srcSystem=SYSID[1], srcComponent=191)
    got: list[tuple[float, Event]] = []
    last_hb = [0.0]

    def run_agent() -> None:
        end = time.time() + RUN_S
        next_hb = 0.0
        while time.time() < end:
            now = time.time()
            if now >= next_hb and now < clock.t0 + 1.5:
                agent.sendto(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(amav),
                             ("127.0.0.1", ports[1]))
                last_hb[0] = now
                next_hb = now + 0.2
            try:
                data = agent.recv(4096)
            except (TimeoutError, ConnectionRefusedError):
                continue
            for m in M.MAVLink(None).parse_buffer(data) or []:
                if m.get_type() == "TUNNEL":
                    p = decode_tunnel(m)
                    if isinstance(p, Event):
                        got.append((time.time(), p))

    clock.thread.start()
    th = threading.Thread(target=run_agent, daemon=True)
    th.start()
    rt = GcsRuntime(gf, tmp_path / "run", duration_s=RUN_S,
                    clock=f"udpout:127.0.0.1:{clock.port}")
    try:
        assert rt.serve() == 0
    finally:
        clock.stop.set()
        th.join(RUN_S + 2)
        clock.thread.join(2)
        agent.close()
        clock.sock.close()
    t_end = time.time()

    st = json.loads((tmp_path / "run" / "status.json").read_text())
    assert abs(st["clock"]["rate"] - SPEEDUP) < 0.5, st["clock"]
    # the event, on the swarm's clock: about 2.4 host s in (on the host's it would be 12 s)
    assert got and got[0][1] == Event(0, 5.0, 6.0), got
    assert 1.5 < got[0][0] - clock.t0 < 3.5, got[0][0] - clock.t0
    rec = json.loads((tmp_path / "run" / "announced.json").read_text())
    assert rec[0]["period"] == 0 and len(rec[0]["sent_unix"]) == 3
    # the heartbeat timeout is 3 s of the swarm's clock: 0.6 host s
    ev = json.loads((tmp_path / "run" / "events.json").read_text())
    lost = [e for e in ev if e["kind"] == "agent_lost" and e["detail"].startswith("agent 1")]
    assert lost, ev
    assert lost[0]["t_unix"] - last_hb[0] < 1.5, (lost[0], last_hb[0])
    # tlogs in host Unix time, whatever the station's clock
    data = (tmp_path / "run" / "gcs-agent1.tlog").read_bytes()
    stamps = []
    while len(data) >= 8 + 12:
        (us,) = struct.unpack(">Q", data[:8])
        stamps.append(us * 1e-6)
        n = data[9] + 12 + (13 if data[10] & 1 else 0)   # MAVLink 2 frame length
        data = data[8 + n:]
    assert stamps and clock.t0 - 1 < min(stamps) and max(stamps) < t_end + 1, \
        (min(stamps) - clock.t0, max(stamps) - t_end)
