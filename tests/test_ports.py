"""Port checks and fixed nodes (issue 13, item 7), without any SITL binary.

* A port whose last owner stopped, its connection left in TIME_WAIT, is free to the harness
  (SO_REUSEADDR on the probe and the listeners), so a restart within a minute works.
* A port that is really held is named with the process that holds it (from ``/proc``).
* The arducopter backend starts no SITL process for a fixed base station.
All sockets are on loopback, on ports the system picks.
"""

from __future__ import annotations

import asyncio
import errno
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from sitl.ardupilot import (
    ArduPilotError,
    ArduPilotInstance,
    ArduPilotNode,
    ArduPilotOptions,
    FixedNode,
    build_nodes,
    launch_plan,
)
from sitl.harness import Harness, HarnessConfig
from sitl.harness_net import (
    Clock,
    PortInUseError,
    TcpPort,
    UdpPort,
    held_by,
    port_holder,
    probe_tcp_port,
)
from sitl.scenario import grid_scenario

HOST = "127.0.0.1"

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads /proc, Linux only")


def _comm() -> str:
    return Path(f"/proc/{os.getpid()}/comm").read_text().strip()


def _tcp_states(port: int) -> set[str]:
    """States (hex, 06 = TIME_WAIT) of IPv4 TCP sockets on local ``port``."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if int(f[1].rsplit(":", 1)[1], 16) == port:
            out.add(f[3])
    return out


def _time_wait_port() -> int:
    """A port whose listener is closed and whose one connection the server closed first."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((HOST, 0))
    srv.listen()
    port = srv.getsockname()[1]
    cli = socket.create_connection((HOST, port), timeout=5)
    conn, _ = srv.accept()
    conn.close()   # the server side closes first: its end of the port goes to TIME_WAIT
    cli.settimeout(5)
    assert cli.recv(1) == b""
    cli.close()
    srv.close()
    deadline = time.monotonic() + 5
    while "06" not in _tcp_states(port) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert "06" in _tcp_states(port), _tcp_states(port)
    return port


def _instance(port: int) -> ArduPilotInstance:
    opts = ArduPilotOptions(binary=Path("arducopter"), sitl_base_port=port)
    return ArduPilotInstance(opts, 0, Path("unused"), ["arducopter"], HOST)


def test_time_wait_port_is_free_to_the_probe_and_the_listeners():
    port = _time_wait_port()
    # the old probe (no SO_REUSEADDR) read this port as taken
    with socket.socket() as s, pytest.raises(OSError) as e:
        s.bind((HOST, port))
    assert e.value.errno == errno.EADDRINUSE
    probe_tcp_port(HOST, port)  # the project's check passes

    async def listen() -> int:
        tp = TcpPort("t", HOST, port, Clock(asyncio.get_running_loop()), None, lambda b: None)
        await tp.start()
        tp.close()
        return tp.port

    assert asyncio.run(listen()) == port


def test_held_tcp_port_names_this_process():
    with socket.socket() as s:
        s.bind((HOST, 0))
        s.listen()
        port = s.getsockname()[1]
        pid, comm = os.getpid(), _comm()
        assert port_holder(port) == f"process {pid} ({comm})"
        with pytest.raises(ArduPilotError) as e:
            _instance(port).check_ports()
        msg = str(e.value)
        assert f"TCP port {port} (SERIAL0 of ArduPilot instance 0) is already in use" in msg
        assert f"held by process {pid} ({comm})" in msg

        async def listen() -> None:
            tp = TcpPort("t", HOST, port, Clock(asyncio.get_running_loop()), None,
                         lambda b: None, what="vehicle 1 SERIAL0")
            await tp.start()

        with pytest.raises(PortInUseError) as e2:
            asyncio.run(listen())
        assert e2.value.strerror == (f"TCP port {port} (vehicle 1 SERIAL0) is already in use, "
                                     f"held by process {pid} ({comm})")


def test_held_udp_port_names_this_process():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]

        async def bind() -> None:
            up = UdpPort("u", HOST, port, Clock(asyncio.get_running_loop()), None,
                         lambda b: None, what="radio link 1-2, end at vehicle 1")
            await up.start()

        with pytest.raises(PortInUseError) as e:
            asyncio.run(bind())
    assert f"held by process {os.getpid()} ({_comm()})" in e.value.strerror


def test_unknown_holder(tmp_path):
    with socket.socket() as s:
        s.bind((HOST, 0))
        s.listen()
        port = s.getsockname()[1]
        # /proc unreadable (here: an empty directory in its place)
        assert port_holder(port, proc=tmp_path) is None
    # nobody holds it any more
    assert port_holder(port) is None
    assert held_by(port) == "held by an unknown process"


def test_no_sitl_process_for_a_fixed_node(tmp_path):
    sc = grid_scenario(3)  # vehicle 1 is a fixed base station
    assert [v.fixed for v in sc.vehicles] == [True, False, False]
    opts = ArduPilotOptions(binary=Path("/opt/ardupilot/arducopter"), sitl_base_port=5760)
    cfg = HarnessConfig(out=tmp_path, tcp_base=0, udp_base=0, link_base=0,
                        autopilot="arducopter", ardupilot=opts, speedup=2.0)
    plan = launch_plan(sc, cfg, [])
    assert [(p.spec.id, p.instance) for p in plan] == [(2, 1), (3, 2)]
    for p in plan:
        i = p.cmd.index("-I")
        assert p.cmd[0] == str(opts.binary) and p.cmd[i + 1] == str(p.instance)
        assert p.cmd[p.cmd.index("--sysid") + 1] == str(p.spec.sysid)
        assert p.workdir == tmp_path / "ardupilot" / f"vehicle{p.spec.id}"

    # the nodes the backend would run: a mast with no autopilot and no ports, but a position
    h = Harness(sc, cfg)
    nodes = build_nodes(h, [])
    assert [type(n) for n in nodes] == [FixedNode, ArduPilotNode, ArduPilotNode]
    assert [n.sitl.cmd for n in nodes[1:]] == [p.cmd for p in plan]
    mast = nodes[0]
    assert mast.ports == []
    ep = mast.endpoint()
    assert ep["fixed"] is True and ep["autopilot"] is None
    assert ep["tcp"] is None and ep["udp"] is None
    assert ep["serial1"] is None and ep["serial2"] is None
    # it answers the same keys as the sim backend's entry (and the arducopter one's autopilot)
    assert set(ep) == set(nodes[1].endpoint())
    e, n, u = mast.position_enu()
    spec = sc.vehicles[0]
    assert e == pytest.approx(spec.east_m, abs=0.01)
    assert n == pytest.approx(spec.north_m, abs=0.01)
    assert u == pytest.approx(0.0, abs=0.01)
    # every vehicle is still a node of the radio channel, links to the mast included
    assert any(1 in lk for lk in sc.links)
    h.vehicles = nodes
    assert h.positions_enu().shape == (3, 3)
