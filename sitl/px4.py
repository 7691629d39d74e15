"""Real PX4 SITL (SIH) behind the harness: ``mavswarm sitl --autopilot px4``.

Each mobile vehicle of the scenario is one ``bin/px4`` process of a PX4 SITL build directory
(``--px4-dir`` or ``$MAVSWARM_PX4_DIR``, e.g. ``PX4-Autopilot/build/px4_sitl_default``), started
the way ``make px4_sitl sihsim_quadx`` starts it::

    cd BUILD_DIR && PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \\
        PX4_HOME_LAT=.. PX4_HOME_LON=.. PX4_HOME_ALT=.. PX4_PARAM_MAV_SYS_ID=N bin/px4 -i k -d

The simulation (SIH) is inside the process and runs at wall-clock speed, so ``--speedup`` must
be 1.  PX4 runs instance k in ``rootfs/k`` of the build directory; its ``parameters*.bson`` and
``dataman`` are deleted before the start, so every run boots from the airframe's defaults (as
ArduPilot's ``-w``).  rcS sets ``MAV_SYS_ID`` to k + 1 and then applies ``PX4_PARAM_<NAME>``
from the environment, so the scenario's sysid wins; ``PX4_HOME_*`` set ``SIH_LOC_*``.  The
process's ``stdout.log``/``stderr.log`` (and ``cmdline.txt``) go to
``<run dir>/px4/vehicle<id>/``.

PX4's own MAVLink ports for instance k (``px4-rc.mavlink``):

* onboard/API link: binds UDP 14580 + k, sends to 14540 + k (14549 for k > 9).  This is the
  agent's (MAVSDK's) link, untouched by the harness: ``udpout:127.0.0.1:14580+k`` or
  ``udpin:0.0.0.0:14540+k``, the endpoints' ``udp`` and ``udp_remote``.
* GCS link: binds 18570 + k, sends to 14550 until someone speaks to it, then to that sender.
  The harness is that GCS: it sends a HEARTBEAT there at 1 Hz from its own socket, so PX4
  streams to the harness (GLOBAL_POSITION_INT at 50 Hz unasked), and the radio channel reads
  the vehicle's position from that stream.

Since PX4 answers only the last sender on a link, a second ground station (a pilot taking the
vehicle) would steal the GCS link from the harness.  So the harness serves a UDP proxy of its
GCS session, ``udp_base + 10k`` (14600 by default), the endpoints' ``gcs``: bytes a client sends
there go to PX4 as they are; every frame from PX4 goes to the client, except the answers to the
harness's own requests.  It is the role MAVProxy plays behind sim_vehicle.py.

Processes are ended by PID (SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``) and on Linux also if
the harness dies (``PR_SET_PDEATHSIG``).  A missing build directory, a UDP port PX4 would bind
that is already taken, or an instance that exits or stays silent after its start is a
:class:`Px4Error` naming what to set or where to look.  Fixed base stations get no process (as
with ``--autopilot arducopter``).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.ardupilot import (
    FixedNode,
    ProcessNode,
    _die_with_parent,
    _tail,
    start_process_nodes,
    stop_process,
)
from sitl.harness_net import UdpPort, held_by
from sitl.harness_node import HarnessError, VehicleNode, shared_enu
from sitl.vehicle_geo import Geodetic

M = mavlink2
ENV_DIR = "MAVSWARM_PX4_DIR"
#: PX4 SITL's UDP ports of instance k (px4-rc.mavlink): local ports it binds ...
ONBOARD_LOCAL_BASE = 14580
GCS_LOCAL_BASE = 18570
PAYLOAD_LOCAL_BASE = 14280
GIMBAL_LOCAL_BASE = 13030
SIH_DISPLAY_LOCAL_BASE = 19450
#: ... and where its onboard link sends before anyone speaks to it.
ONBOARD_REMOTE_BASE = 14540
STOP_TIMEOUT_S = 5.0
#: The harness's HEARTBEAT to the GCS link: 1 Hz, as a ground station's.
HEARTBEAT_S = 1.0
#: Before PX4's first answer the harness knocks more often (it binds ~1 s after its start).
KNOCK_S = 0.25


class Px4Error(HarnessError):
    """A PX4 SITL instance cannot be started or reached."""


@dataclass
class Px4SitlOptions:
    """How to start the instances."""

    build_dir: Path
    #: PX4_SIM_MODEL, an airframe of etc/init.d-posix/airframes (``<n>_<model>``)
    model: str = "sihsim_quadx"
    #: seconds to wait for an instance's first HEARTBEAT
    start_timeout_s: float = 30.0
    #: delete parameters*.bson and dataman of rootfs/k before the start
    clean: bool = True


def find_px4_dir(path: str | os.PathLike[str] | None = None) -> Path:
    """The build directory from ``path`` or ``$MAVSWARM_PX4_DIR``; Px4Error if unusable."""
    given = path or os.environ.get(ENV_DIR)
    hint = ("pass --px4-dir DIR or set MAVSWARM_PX4_DIR to a PX4 SITL build directory (make "
            "px4_sitl_default in PX4-Autopilot; it is build/px4_sitl_default, with bin/px4 "
            "and etc/)")
    if not given:
        raise Px4Error(f"no PX4 build directory: {hint}")
    d = Path(given).expanduser()
    if not d.is_dir():
        raise Px4Error(f"PX4 build directory {d}: no such directory; {hint}")
    px4 = d / "bin" / "px4"
    if not px4.is_file() or not os.access(px4, os.X_OK):
        raise Px4Error(f"PX4 build directory {d}: no executable bin/px4; {hint}")
    if not (d / "etc" / "init.d-posix" / "rcS").is_file():
        raise Px4Error(f"PX4 build directory {d}: no etc/init.d-posix/rcS (not a SITL "
                       f"build?); {hint}")
    return d.resolve()


def onboard_remote_port(instance: int) -> int:
    """Where PX4's onboard link sends first (px4-rc.mavlink shares 14549 beyond 9)."""
    return ONBOARD_REMOTE_BASE + instance if instance <= 9 else ONBOARD_REMOTE_BASE + 9


def bound_ports(instance: int) -> dict[int, str]:
    """The UDP ports PX4 instance ``instance`` binds, with what each is."""
    return {ONBOARD_LOCAL_BASE + instance: "onboard/API link",
            GCS_LOCAL_BASE + instance: "GCS link",
            PAYLOAD_LOCAL_BASE + instance: "payload link",
            GIMBAL_LOCAL_BASE + instance: "gimbal link",
            SIH_DISPLAY_LOCAL_BASE + instance: "SIH display link"}


def instance_command(opts: Px4SitlOptions, instance: int) -> list[str]:
    """The command line of instance ``instance`` (run in the build directory)."""
    return [str(opts.build_dir / "bin" / "px4"), "-i", str(instance), "-d"]


def instance_env(opts: Px4SitlOptions, home: Geodetic, sysid: int) -> dict[str, str]:
    """What the instance's environment adds to the harness's."""
    return {"PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": opts.model,
            "PX4_HOME_LAT": f"{home.lat:.8f}", "PX4_HOME_LON": f"{home.lon:.8f}",
            "PX4_HOME_ALT": f"{home.alt:.2f}", "PX4_PARAM_MAV_SYS_ID": str(sysid)}


@dataclass
class PlannedPx4:
    """One ``bin/px4`` process that the backend starts for a vehicle."""

    spec: Any
    #: the vehicle's place in the scenario: ``-i``, PX4's port offset
    instance: int
    logdir: Path
    cmd: list[str]
    env: dict[str, str]


def launch_plan(scenario: Any, cfg: Any) -> list[PlannedPx4]:
    """The instances to start for ``scenario`` under HarnessConfig ``cfg``: one per mobile
    vehicle, none for fixed base stations."""
    opts: Px4SitlOptions = cfg.px4_sitl
    return [PlannedPx4(spec, k, cfg.out / "px4" / f"vehicle{spec.id}",
                       instance_command(opts, k),
                       instance_env(opts, scenario.home_of(spec.id), spec.sysid))
            for k, spec in enumerate(scenario.vehicles) if not spec.fixed]


def probe_udp_port(host: str, port: int) -> None:
    """Bind UDP ``host:port`` and let go; OSError (EADDRINUSE if taken) when that fails."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, port))


class Px4Instance:
    """One ``bin/px4`` process: started, watched, stopped by PID."""

    def __init__(self, opts: Px4SitlOptions, plan: PlannedPx4) -> None:
        self.opts = opts
        self.instance = plan.instance
        self.cmd = plan.cmd
        self.env = plan.env
        self.logdir = plan.logdir
        self.rootfs = opts.build_dir / "rootfs" / str(plan.instance)
        self.proc: subprocess.Popen[bytes] | None = None
        self.stdout_path = plan.logdir / "stdout.log"
        self.stderr_path = plan.logdir / "stderr.log"

    @property
    def pid(self) -> int | None:
        """PID of the running process."""
        return self.proc.pid if self.proc is not None else None

    def check_ports(self) -> None:
        """Px4Error if a UDP port this instance would bind is taken (PX4 itself only logs it)."""
        for port, what in bound_ports(self.instance).items():
            try:
                probe_udp_port("127.0.0.1", port)
            except OSError as e:
                desc = f"UDP port {port} ({what} of PX4 instance {self.instance})"
                if e.errno != errno.EADDRINUSE:
                    raise Px4Error(f"{desc}: {e.strerror}") from None
                raise Px4Error(f"{desc} is already in use, {held_by(port, 'udp')}: is another "
                               f"PX4 SITL running? Stop it first") from None

    def clean(self) -> None:
        """Factory defaults at the next boot: no saved parameters, no stored missions."""
        if not self.rootfs.is_dir():
            return
        for p in [*self.rootfs.glob("parameters*.bson"), self.rootfs / "dataman"]:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    def start(self) -> None:
        """Start the process, its output into its log directory."""
        if self.opts.clean:
            self.clean()
        self.logdir.mkdir(parents=True, exist_ok=True)
        env_text = " ".join(f"{k}={v}" for k, v in self.env.items())
        (self.logdir / "cmdline.txt").write_text(
            f"cd {self.opts.build_dir} && {env_text} {' '.join(self.cmd)}\n")
        with self.stdout_path.open("wb") as out, self.stderr_path.open("wb") as err:
            try:
                self.proc = subprocess.Popen(
                    self.cmd, cwd=self.opts.build_dir, env={**os.environ, **self.env},
                    stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                    start_new_session=True,  # Ctrl-C reaches the harness only
                    preexec_fn=_die_with_parent if sys.platform == "linux" else None)
            except OSError as e:
                raise Px4Error(f"cannot start {self.cmd[0]}: {e}") from None

    def exited_error(self, what: str) -> Px4Error:
        """The error for an instance that ended, or never answered."""
        rc = None if self.proc is None else self.proc.poll()
        how = "is still running" if rc is None else f"exited with status {rc}"
        return Px4Error(
            f"PX4 SITL instance {self.instance} ({self.cmd[0]}) {how} {what}; its output is in "
            f"{self.stdout_path} and {self.stderr_path}:\n    "
            f"{_tail(self.stdout_path)}\n    {_tail(self.stderr_path)}".rstrip())

    async def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after STOP_TIMEOUT_S; returns the exit status."""
        return await stop_process(self.proc, STOP_TIMEOUT_S)


class _GcsProtocol(asyncio.DatagramProtocol):
    def __init__(self, node: Px4Node) -> None:
        self.node = node

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if addr[1] == self.node.gcs_port:   # only PX4's GCS link speaks to this socket
            self.node._from_autopilot(data)

    def error_received(self, exc: Exception) -> None:
        pass   # ICMP port unreachable while PX4 has not bound yet: keep knocking


class Px4Node(ProcessNode):
    """One PX4 SITL instance, the harness's GCS session with it and the proxy of that session."""

    def __init__(self, harness: Any, plan: PlannedPx4, ports: list[int]) -> None:
        super().__init__(harness, plan.spec, plan.instance)
        spec = plan.spec
        cfg = harness.config
        self.sitl = Px4Instance(cfg.px4_sitl, plan)
        self.gcs_port = GCS_LOCAL_BASE + plan.instance
        self.onboard_port = ONBOARD_LOCAL_BASE + plan.instance
        self.ports = [UdpPort(f"vehicle{spec.id}-gcs", cfg.host, ports[3], harness.clock,
                              cfg.out / f"vehicle{spec.id}-gcs.tlog", self._to_autopilot,
                              what=f"vehicle {spec.id} GCS proxy")]
        self._transport: asyncio.DatagramTransport | None = None
        self._enu = shared_enu(harness.scenario.origin, self.home, (0.0, 0.0, 0.0))
        self._first_heartbeat = asyncio.Event()

    # ---- bring-up ----------------------------------------------------------------------------
    async def connect(self) -> None:
        """Open the harness's GCS socket and knock until PX4 (already started) answers."""
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _GcsProtocol(self), local_addr=("127.0.0.1", 0))
        self._task = asyncio.create_task(self._heartbeats())
        deadline = time.monotonic() + self.sitl.opts.start_timeout_s
        while not self._first_heartbeat.is_set():
            p = self.sitl.proc
            if p is not None and p.poll() is not None:
                raise self.sitl.exited_error(f"before its first HEARTBEAT on UDP "
                                             f"{self.gcs_port}")
            if time.monotonic() > deadline:
                raise self.sitl.exited_error(
                    f"but sent no HEARTBEAT on UDP {self.gcs_port} within "
                    f"{self.sitl.opts.start_timeout_s:g} s")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._first_heartbeat.wait(), 0.1)

    async def _heartbeats(self) -> None:
        while True:
            self._send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                 0, 0, 0))
            await asyncio.sleep(HEARTBEAT_S if self.heartbeats else KNOCK_S)

    # ---- data paths --------------------------------------------------------------------------
    def _to_autopilot(self, data: bytes) -> None:
        t = self._transport
        if t is None or t.is_closing():
            return
        self.tap_out.feed(data)
        t.sendto(data, ("127.0.0.1", self.gcs_port))

    def _on_heartbeat(self) -> None:
        self._first_heartbeat.set()

    # ---- VehicleNode -------------------------------------------------------------------------
    def endpoint(self) -> dict[str, Any]:
        """PX4's own onboard link for the agent, the harness's GCS proxy for anyone else."""
        return {"id": self.spec.id, "sysid": self.spec.sysid, "fixed": self.spec.fixed,
                "instance": self.index, "personality": "px4", "tcp": None,
                "udp": f"udpout:127.0.0.1:{self.onboard_port}",
                "udp_remote": f"udpin:127.0.0.1:{onboard_remote_port(self.index)}",
                "gcs": self.ports[0].url(), "serial1": None, "serial2": None,
                "home": {"lat": self.home.lat, "lon": self.home.lon, "alt": self.home.alt},
                "autopilot": {"pid": self.sitl.pid, "gcs_link": f"udp:127.0.0.1:{self.gcs_port}",
                              "build_dir": str(self.sitl.opts.build_dir),
                              "rootfs": str(self.sitl.rootfs), "logdir": str(self.sitl.logdir),
                              "command": self.sitl.cmd, "env": self.sitl.env}}

    def summary(self) -> dict[str, Any]:
        """Counters plus what the instance did."""
        s = super().summary()
        s["autopilot"] = {"pid": self.sitl.pid, "exit_status": getattr(self, "exit_status", None),
                          "heartbeats": self.heartbeats, "positions": self.positions,
                          "frames_in": self.tap_in.frames, "frames_out": self.tap_out.frames}
        return s


class Px4FixedNode(FixedNode):
    """A fixed base station of a PX4 team: ArduPilot backend's, with the PX4 keys null."""

    def endpoint(self) -> dict[str, Any]:
        """No MAVLink port and no autopilot."""
        return {**super().endpoint(), "gcs": None, "udp_remote": None, "personality": None}


def build_nodes(harness: Any) -> list[VehicleNode]:
    """One node per scenario vehicle, in scenario order; nothing is started or bound."""
    plan = {p.spec.id: p for p in launch_plan(harness.scenario, harness.config)}
    nodes: list[VehicleNode] = []
    for k, spec in enumerate(harness.scenario.vehicles):
        p = plan.get(spec.id)
        nodes.append(Px4FixedNode(harness, spec, k) if p is None
                     else Px4Node(harness, p, harness.layout["vehicles"][k]))
    return nodes


async def start_px4_nodes(harness: Any) -> list[VehicleNode]:
    """Check the ports, start every planned instance, wait for each one's HEARTBEAT, then open
    the proxy ports."""
    cfg = harness.config
    if cfg.px4_sitl is None:
        raise Px4Error("--autopilot px4 needs Px4SitlOptions (the build directory)")
    if cfg.speedup != 1.0:
        raise Px4Error("PX4 SIH runs at wall-clock speed: --speedup must be 1 with "
                       "--autopilot px4")
    return await start_process_nodes(harness, build_nodes(harness))
