"""Real ArduPilot SITL behind the harness: ``mavswarm sitl --autopilot arducopter``.

Each mobile vehicle of the scenario is one ``arducopter`` process, started as sim_vehicle.py
starts it (docs/design.md, "Real ArduCopter SITL, as measured")::

    arducopter -w --model + --speedup S -I k --home LAT,LON,ALT,0 --sysid N \\
        --defaults copter.parm[,more.parm] [--base-port P]

in its own working directory ``<run dir>/ardupilot/vehicle<id>/`` (``eeprom.bin``, ``logs/``,
and the process's ``stdout.log``/``stderr.log``).  ``-w`` wipes the eeprom so every run starts
from the defaults files; ``--sysid`` gives each instance its own ``SYSID_THISMAV``; each has its
own home and EKF origin.  The defaults are ``--defaults`` files given by the user, or else
``Tools/autotest/default_params/copter.parm`` of the source tree the binary was built in, when
it can be found.

The simulation does not start until its first client connects to SERIAL0 (TCP 5760+10k) and
each TCP serial port serves one client, so the harness is that client, as MAVProxy is behind
sim_vehicle.py.  It asks for the streams a ground station needs the way MAVProxy does
(``REQUEST_DATA_STREAM`` for all groups at ``stream_rate``, 4 Hz by default), plus
``SET_MESSAGE_INTERVAL`` for ``GLOBAL_POSITION_INT`` at ``POSITION_RATE_HZ`` for the radio
channel, and asks again whenever positions stop coming (an instance that was slow to boot or
rebooted).  Positions for the radio links are read from that stream.

Outside clients (MAVSDK, MAVProxy, QGC, an onboard agent) use the harness's proxy ports listed in
``--endpoints``: TCP ``tcp_base + 10k`` (6760 by default, since 5760+10k belong to the
instances) and UDP ``udp_base + 10k``.  Bytes from a client go to the instance's SERIAL0 as they
are; every frame from the instance goes to every connected client, except replies addressed to
the harness itself.  Clients share the streams the harness asked for, so MAVSDK, which asks for
none, gets telemetry.  SERIAL1/SERIAL2 (5762/5763+10k) stay free for direct connections.

Processes are ended by PID on shutdown (SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``), and on
Linux also if the harness itself dies (``PR_SET_PDEATHSIG``).  A missing binary, an instance
that exits before listening, or a port already taken is an :class:`ArduPilotError` naming the
path, the port (and the process holding it) and the log file.

A fixed base station (``VehicleSpec.fixed``: a radio mast, no autopilot) gets no process and no
proxy ports: its endpoints entry has ``tcp``/``udp``/``serial1``/``serial2``/``autopilot`` null.
Its radio link ends are served as for every node, at its home on the ground, where a simulated
vehicle that never takes off would be.  Instance numbers stay the vehicles' places in the
scenario, so a mobile vehicle's ports do not depend on where the masts are listed.
:func:`launch_plan` is what would be started, without starting it.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.harness_net import FrameTap, LazyTlog, TcpPort, UdpPort, held_by, probe_tcp_port
from sitl.harness_node import (
    PORT_STRIDE,
    SERIAL_OFFSETS,
    HarnessError,
    VehicleNode,
    geodetic_enu,
    shared_enu,
)
from sitl.vehicle_geo import Geodetic

M = mavlink2
ENV_BIN = "MAVSWARM_ARDUPILOT_BIN"
#: GLOBAL_POSITION_INT rate the harness asks for (the channel is sampled at 10 Hz).
POSITION_RATE_HZ = 10.0
#: Ask for the streams again after this long (wall s) without a position.
STREAM_RETRY_S = 3.0
STOP_TIMEOUT_S = 5.0
#: The harness's own MAVLink identity on SERIAL0 (MAV_COMP_ID_UDP_BRIDGE).
HARNESS_SYSID = 255
HARNESS_COMPID = 240


class ArduPilotError(HarnessError):
    """An ArduPilot SITL instance cannot be started or reached."""


@dataclass
class ArduPilotOptions:
    """How to start the instances."""

    binary: Path
    model: str = "+"
    defaults: list[Path] = field(default_factory=list)
    #: SERIAL0 port of instance 0; instance k uses base + 10k (SITL's 5760 by default)
    sitl_base_port: int = 5760
    #: seconds to wait for an instance to listen on SERIAL0
    start_timeout_s: float = 60.0
    wipe: bool = True


def find_ardupilot_bin(path: str | os.PathLike[str] | None = None) -> Path:
    """The binary from ``path`` or ``$MAVSWARM_ARDUPILOT_BIN``; ArduPilotError if unusable."""
    given = path or os.environ.get(ENV_BIN)
    if not given:
        raise ArduPilotError(f"no ArduPilot SITL binary: pass --ardupilot-bin PATH or set "
                             f"{ENV_BIN} (build one with ./waf configure --board sitl && "
                             f"./waf copter; it is build/sitl/bin/arducopter)")
    p = Path(given).expanduser()
    if not p.is_file():
        raise ArduPilotError(f"ArduPilot SITL binary {p}: no such file")
    if not os.access(p, os.X_OK):
        raise ArduPilotError(f"ArduPilot SITL binary {p}: not executable")
    return p.resolve()


def default_param_files(binary: Path) -> list[Path]:
    """``copter.parm`` of the ArduPilot tree ``binary`` was built in (build/sitl/bin/...)."""
    for root in list(binary.resolve().parents)[:5]:
        p = root / "Tools" / "autotest" / "default_params" / "copter.parm"
        if p.is_file():
            return [p]
    return []


def instance_command(opts: ArduPilotOptions, instance: int, home: Geodetic, sysid: int,
                     speedup: float, defaults: list[Path]) -> list[str]:
    """The command line of instance ``instance``."""
    cmd = [str(opts.binary)]
    if opts.wipe:
        cmd.append("-w")
    cmd += ["--model", opts.model, "--speedup", f"{speedup:g}", "-I", str(instance),
            "--home", f"{home.lat:.7f},{home.lon:.7f},{home.alt:.2f},0", "--sysid", str(sysid)]
    if defaults:
        cmd += ["--defaults", ",".join(str(p) for p in defaults)]
    if opts.sitl_base_port != 5760:
        # after -I, so that it wins over the instance offset
        cmd += ["--base-port", str(opts.sitl_base_port + PORT_STRIDE * instance)]
    return cmd


@dataclass
class PlannedInstance:
    """One ``arducopter`` process that the backend starts for a vehicle."""

    spec: Any
    #: the vehicle's place in the scenario: ``-I``, the port offset and the proxy ports
    instance: int
    workdir: Path
    cmd: list[str]


def launch_plan(scenario: Any, cfg: Any, defaults: list[Path]) -> list[PlannedInstance]:
    """The instances to start for ``scenario`` under HarnessConfig ``cfg``: one per mobile
    vehicle, none for fixed base stations (nothing would ever talk to their autopilot)."""
    opts: ArduPilotOptions = cfg.ardupilot
    return [PlannedInstance(spec, k, cfg.out / "ardupilot" / f"vehicle{spec.id}",
                            instance_command(opts, k, scenario.home_of(spec.id), spec.sysid,
                                             cfg.speedup, defaults))
            for k, spec in enumerate(scenario.vehicles) if not spec.fixed]


def _die_with_parent() -> None:
    """In the child: SIGTERM when the harness dies, so no SITL outlives it."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _tail(path: Path, n: int = 8) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return ""
    return "\n    ".join(lines)


async def stop_process(p: subprocess.Popen[Any] | None, timeout_s: float) -> int | None:
    """End a process we started, by PID: SIGTERM, then SIGKILL after ``timeout_s``; its exit
    status (None: never started)."""
    if p is None:
        return None
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while p.poll() is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            await asyncio.to_thread(p.wait, 5)
    return p.returncode


class ArduPilotInstance:
    """One ``arducopter`` process: started, watched, connected to, stopped by PID."""

    def __init__(self, opts: ArduPilotOptions, instance: int, workdir: Path, cmd: list[str],
                 host: str) -> None:
        self.opts = opts
        self.instance = instance
        self.workdir = workdir
        self.cmd = cmd
        self.host = host
        self.serial0 = opts.sitl_base_port + PORT_STRIDE * instance
        self.proc: subprocess.Popen[bytes] | None = None
        self.stdout_path = workdir / "stdout.log"
        self.stderr_path = workdir / "stderr.log"

    @property
    def pid(self) -> int | None:
        """PID of the running process."""
        return self.proc.pid if self.proc is not None else None

    def check_ports(self) -> None:
        """ArduPilotError if one of this instance's TCP serial ports is taken."""
        for k, off in enumerate(SERIAL_OFFSETS):
            port = self.serial0 + off
            what = f"TCP port {port} (SERIAL{k} of ArduPilot instance {self.instance})"
            try:
                probe_tcp_port(self.host, port)
            except OSError as e:
                if e.errno != errno.EADDRINUSE:
                    raise ArduPilotError(f"{what} on {self.host}: {e.strerror}") from None
                raise ArduPilotError(
                    f"{what} is already in use, {held_by(port)}: is another SITL running? "
                    f"Stop it or move the instances with --sitl-base-port") from None

    def start(self) -> None:
        """Start the process (its output into its working directory)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        (self.workdir / "cmdline.txt").write_text(" ".join(self.cmd) + "\n")
        with self.stdout_path.open("wb") as out, self.stderr_path.open("wb") as err:
            try:
                self.proc = subprocess.Popen(
                    self.cmd, cwd=self.workdir, stdin=subprocess.DEVNULL, stdout=out,
                    stderr=err, start_new_session=True,  # Ctrl-C reaches the harness only
                    preexec_fn=_die_with_parent if sys.platform == "linux" else None)
            except OSError as e:
                raise ArduPilotError(f"cannot start {self.cmd[0]}: {e}") from None

    def _exited_error(self) -> ArduPilotError:
        assert self.proc is not None
        return ArduPilotError(
            f"ArduPilot SITL instance {self.instance} ({self.cmd[0]}) exited with status "
            f"{self.proc.returncode} before serving TCP {self.serial0}; its output is in "
            f"{self.stdout_path} and {self.stderr_path}:\n    "
            f"{_tail(self.stdout_path)}\n    {_tail(self.stderr_path)}".rstrip())

    async def connect(self, protocol_factory: Any) -> asyncio.Transport:
        """Connect to SERIAL0 (retrying until it listens); the instance then starts."""
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + self.opts.start_timeout_s
        while True:
            if self.proc is not None and self.proc.poll() is not None:
                raise self._exited_error()
            try:
                transport, _ = await loop.create_connection(protocol_factory, "127.0.0.1",
                                                            self.serial0)
                return transport  # type: ignore[return-value]
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise ArduPilotError(
                    f"ArduPilot SITL instance {self.instance} ({self.cmd[0]}) did not listen "
                    f"on TCP {self.serial0} within {self.opts.start_timeout_s:g} s; see "
                    f"{self.stdout_path}:\n    {_tail(self.stdout_path)}")
            await asyncio.sleep(0.05)

    async def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after STOP_TIMEOUT_S; returns the exit status."""
        return await stop_process(self.proc, STOP_TIMEOUT_S)


class _AutopilotProtocol(asyncio.Protocol):
    def __init__(self, node: ArduPilotNode) -> None:
        self.node = node

    def data_received(self, data: bytes) -> None:
        self.node._from_autopilot(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.node._autopilot_lost()


class ProcessNode(VehicleNode):
    """A real SITL process behind the harness: the harness's own session with it (a task, a
    transport, a tlog) and the proxy ports in front of it; ``sitl`` ends it by PID."""

    sitl: Any
    tlog: Any
    mav: Any
    _enu: tuple[float, float, float]
    _task: asyncio.Task[None] | None = None
    _transport: Any = None

    def __init__(self, harness: Any, spec: Any, instance: int) -> None:
        """What every real instance's node has: its place, home, the tlog of the harness's
        own session with it (both directions), its MAVLink identity, its counters."""
        self.h = harness
        self.spec = spec
        self.index = instance
        self.home = harness.scenario.home_of(spec.id)
        self.tlog = LazyTlog(harness.config.out / f"vehicle{spec.id}-autopilot.tlog",
                             harness.clock)
        self.tap_in = FrameTap(self.tlog.write)   # instance -> harness
        self.tap_out = FrameTap(self.tlog.write)  # harness and clients -> instance
        self.mav = M.MAVLink(None, srcSystem=HARNESS_SYSID, srcComponent=HARNESS_COMPID)
        self.heartbeats = 0
        self.positions = 0
        self._task = None

    async def connect(self) -> None:
        """Open the harness's own session with the started instance."""
        raise NotImplementedError

    def _to_autopilot(self, data: bytes) -> None:
        raise NotImplementedError

    def _on_heartbeat(self) -> None:
        """The instance's heartbeat came (before it is counted)."""

    def _on_position(self) -> None:
        """A position of the instance came (before it is counted)."""

    def _from_autopilot(self, data: bytes) -> None:
        """The instance's frames: its heartbeats and positions read, every frame but the
        answers to the harness's own requests sent on to the proxy ports' clients."""
        frames = []
        for m in self.tap_in.feed(data):
            kind = m.get_type()
            if m.get_srcSystem() == self.spec.sysid:
                if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self._on_heartbeat()
                    self.heartbeats += 1
                elif kind == "GLOBAL_POSITION_INT" and (m.lat or m.lon):
                    self._enu = geodetic_enu(self.h.scenario.origin, m.lat * 1e-7,
                                             m.lon * 1e-7, m.alt * 1e-3)
                    self._on_position()
                    self.positions += 1
            if (kind == "COMMAND_ACK" and m.target_system == HARNESS_SYSID
                    and m.target_component == HARNESS_COMPID):
                continue  # the answer to the harness's own request
            frames.append(bytes(m.get_msgbuf()))
        for p in self.ports:
            p.send_frames(frames)

    def position_enu(self) -> tuple[float, float, float]:
        """The last position the instance reported, in the shared frame."""
        return self._enu

    def _send(self, msg: Any) -> None:
        """A message of the harness's own (its ``mav``) to the instance."""
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256   # as MAVLink.send() does; pack() alone not
        self._to_autopilot(frame)

    def flush(self) -> None:
        """Flush the tlogs."""
        super().flush()
        self.tlog.flush()

    async def close(self) -> None:
        """Proxies, the harness's session, then the process (by PID)."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await super().close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self.exit_status = await self.sitl.stop()
        self.tlog.close()


class ArduPilotNode(ProcessNode):
    """One ArduPilot SITL instance, its SERIAL0 session and the proxy ports in front of it."""

    def __init__(self, harness: Any, plan: PlannedInstance, ports: list[int]) -> None:
        super().__init__(harness, plan.spec, plan.instance)
        spec = plan.spec
        cfg = harness.config
        self.sitl = ArduPilotInstance(cfg.ardupilot, plan.instance, plan.workdir, plan.cmd,
                                      cfg.host)
        clock = harness.clock
        self.ports = [
            TcpPort(f"vehicle{spec.id}-tcp", cfg.host, ports[0], clock,
                    cfg.out / f"vehicle{spec.id}-tcp.tlog", self._to_autopilot,
                    what=f"vehicle {spec.id} proxy"),
            UdpPort(f"vehicle{spec.id}-udp", cfg.host, ports[3], clock,
                    cfg.out / f"vehicle{spec.id}-udp.tlog", self._to_autopilot,
                    what=f"vehicle {spec.id} UDP proxy"),
        ]
        self._transport: asyncio.Transport | None = None
        self._enu = (spec.east_m, spec.north_m, 0.0)
        self._last_position = -1e9
        self._last_request = -1e9
        self.stream_requests = 0

    # ---- bring-up ----------------------------------------------------------------------------
    async def connect(self) -> None:
        """Connect to the (already started) instance and keep its streams coming."""
        self._transport = await self.sitl.connect(lambda: _AutopilotProtocol(self))
        self._task = asyncio.create_task(self._keep_streams())

    async def _keep_streams(self) -> None:
        while True:
            now = time.monotonic()
            if (self.heartbeats and now - self._last_position > STREAM_RETRY_S
                    and now - self._last_request > STREAM_RETRY_S):
                self.request_streams()
            await asyncio.sleep(0.25)

    def request_streams(self) -> None:
        """MAVProxy's request for every stream group, and the position rate the radios need."""
        sysid = self.spec.sysid
        rate = max(1, round(self.h.config.stream_rate))
        self._send(self.mav.request_data_stream_encode(sysid, 1, M.MAV_DATA_STREAM_ALL, rate, 1))
        self._send(self.mav.command_long_encode(
            sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            1e6 / POSITION_RATE_HZ, 0, 0, 0, 0, 0))
        self._last_request = time.monotonic()
        self.stream_requests += 1

    # ---- data paths --------------------------------------------------------------------------
    def _to_autopilot(self, data: bytes) -> None:
        t = self._transport
        if t is None or t.is_closing():
            return
        self.tap_out.feed(data)
        t.write(data)

    def _on_heartbeat(self) -> None:
        if not self.heartbeats:
            self.request_streams()

    def _on_position(self) -> None:
        self._last_position = time.monotonic()

    def _autopilot_lost(self) -> None:
        self._transport = None
        if not self.h._closed:
            self.h.log_problem(f"vehicle {self.spec.id}: ArduPilot SITL closed SERIAL0 "
                               f"(see {self.sitl.stdout_path})")

    # ---- VehicleNode -------------------------------------------------------------------------
    def endpoint(self) -> dict[str, Any]:
        """Proxy ports, plus the instance's own free serial ports."""
        s0 = self.sitl.serial0
        return {"id": self.spec.id, "sysid": self.spec.sysid, "fixed": self.spec.fixed,
                "instance": self.index, "tcp": self.ports[0].url(), "udp": self.ports[1].url(),
                "serial1": f"tcp:127.0.0.1:{s0 + 2}", "serial2": f"tcp:127.0.0.1:{s0 + 3}",
                "home": {"lat": self.home.lat, "lon": self.home.lon, "alt": self.home.alt},
                "autopilot": {"pid": self.sitl.pid, "serial0": f"tcp:127.0.0.1:{s0}",
                              "workdir": str(self.sitl.workdir), "command": self.sitl.cmd}}

    def summary(self) -> dict[str, Any]:
        """Counters plus what the instance did."""
        s = super().summary()
        s["autopilot"] = {"pid": self.sitl.pid, "exit_status": getattr(self, "exit_status", None),
                          "heartbeats": self.heartbeats, "positions": self.positions,
                          "stream_requests": self.stream_requests,
                          "frames_in": self.tap_in.frames, "frames_out": self.tap_out.frames}
        return s


class FixedNode(VehicleNode):
    """A fixed base station: no autopilot, no ports; it stands at its home for the radios."""

    def __init__(self, harness: Any, spec: Any, index: int) -> None:
        self.h = harness
        self.spec = spec
        self.index = index
        self.ports = []
        self.home = harness.scenario.home_of(spec.id)
        # where the sim backend's vehicle for it stays: at home, on the ground
        self._enu = shared_enu(harness.scenario.origin, self.home, (0.0, 0.0, 0.0))

    def position_enu(self) -> tuple[float, float, float]:
        """Its home, in the shared frame."""
        return self._enu

    def endpoint(self) -> dict[str, Any]:
        """The sim backend's keys, with no MAVLink port and no autopilot."""
        return {"id": self.spec.id, "sysid": self.spec.sysid, "fixed": True,
                "instance": self.index, "tcp": None, "udp": None, "serial1": None,
                "serial2": None,
                "home": {"lat": self.home.lat, "lon": self.home.lon, "alt": self.home.alt},
                "autopilot": None}

    def summary(self) -> dict[str, Any]:
        """No ports, no autopilot."""
        return {"autopilot": None}


def build_nodes(harness: Any, defaults: list[Path]) -> list[VehicleNode]:
    """One node per scenario vehicle, in scenario order (the channel's node index); nothing is
    started or bound."""
    plan = {p.spec.id: p for p in launch_plan(harness.scenario, harness.config, defaults)}
    nodes: list[VehicleNode] = []
    for k, spec in enumerate(harness.scenario.vehicles):
        p = plan.get(spec.id)
        nodes.append(FixedNode(harness, spec, k) if p is None
                     else ArduPilotNode(harness, p, harness.layout["vehicles"][k]))
    return nodes


async def start_process_nodes(harness: Any, nodes: list[VehicleNode]) -> list[VehicleNode]:
    """Check the real instances' ports, start them, connect to each (all at once), then open
    the proxy ports; ``harness.vehicles`` holds them first, so a failure still stops what was
    started."""
    harness.vehicles = nodes
    real = [n for n in nodes if isinstance(n, ProcessNode)]
    for n in real:
        n.sitl.check_ports()
    for n in real:
        n.sitl.start()
    results = await asyncio.gather(*(n.connect() for n in real), return_exceptions=True)
    for r in results:
        if isinstance(r, BaseException):
            raise r
    for n in real:
        for port in n.ports:
            await port.start()
    return nodes


async def start_ardupilot_nodes(harness: Any) -> list[VehicleNode]:
    """Start every planned instance, connect to each, then open the proxy ports."""
    cfg = harness.config
    opts: ArduPilotOptions = cfg.ardupilot
    if opts is None:
        raise ArduPilotError("--autopilot arducopter needs ArduPilotOptions (the binary)")
    defaults = [Path(p).resolve() for p in opts.defaults] or default_param_files(opts.binary)
    for p in defaults:
        if not p.is_file():
            raise ArduPilotError(f"defaults file {p}: no such file")
    return await start_process_nodes(harness, build_nodes(harness, defaults))
