"""``mavswarm sitl``: the vehicles and radio links of a scenario, in real time on loopback sockets.

One process, one asyncio event loop.  The sans-IO cores (``sitl.vehicle.SimVehicle``,
``radio_sim.sik.SikLink``) are driven with the loop's clock: virtual time is seconds since the
harness started, times ``--speedup``.  Bytes from a socket go into a core at once, and each core
has one timer at its ``next_deadline()``; whatever it puts out goes back to its client.  Every
``CHANNEL_STEP_S`` of virtual time the channel truth (``radio_sim.channel``) is sampled at the
vehicles' true positions, converted from each vehicle's own home frame to the scenario's shared
frame (east, north, up of the origin), and handed to every radio link.

Port layout (instance k = 0, 1, ... is the vehicle's place in the scenario, vehicle id k + 1):

=========================  ==========================  ====================================
what                       port                        like
=========================  ==========================  ====================================
SERIAL0, TCP               ``tcp_base + 10k``  (5760)  ArduPilot SITL ``-I k`` SERIAL0
SERIAL1 / SERIAL2, TCP     ``tcp_base + 10k + 2 / 3``  SITL's 5762 / 5763
GCS port, UDP (SERIAL3)    ``udp_base + 10k`` (14600)  sim_vehicle.py's MAVProxy ``--out``
radio link j, end a / b    ``link_base + 2j / +1``     one SiK radio's serial port
                           (15600)
=========================  ==========================  ====================================

TCP ports serve one client at a time (a second connection is closed, as SITL does); UDP ports
reply to whoever sent to them last and are silent until someone does, so clients connect with
``udpout:127.0.0.1:P`` (pymavlink) or ``udpout://127.0.0.1:P`` (MAVSDK).  A base of 0 puts every
socket of that kind on a free port chosen by the system (tests); ``--endpoints`` says where.  The
UDP GCS port sits at 14600, not 14550, so QGroundControl and MAVProxy keep their own port.

Streams.  The simulated vehicle behaves like real SITL: a serial port streams nothing but
HEARTBEAT until asked.  Behind sim_vehicle.py, MAVProxy asks for every stream group at 4 Hz on
SERIAL0 and forwards them to its UDP outputs, which is why a GCS or MAVSDK there gets telemetry.
Here the UDP GCS port plays that part: its stream-rate parameters (``MAV4_*``) are set at boot to
``stream_rate`` (default 4 Hz, MAVProxy's ``streamrate``), as a ``--defaults`` file would set
them; the TCP serial ports keep SITL's default (``tcp_stream_rate`` = 0, nothing until asked).

Radio links.  Link (a, b) of the scenario is one SiK pair: bytes arriving on end a go into radio
a's serial port (``SikLink.send("a", ...)``), what radio a puts out (the far side's data and its
own ``RADIO_STATUS``, sent after it sees a HEARTBEAT) goes back to the last sender on end a; an
onboard agent connects with ``--radio udpout:127.0.0.1:P``.

Outputs in the run directory: one ``.tlog`` per served port with both directions
(``vehicle<id>-serial0.tlog``, ``-serial1``, ``-serial2``, ``-udp``; ``link<a>-<b>-end<v>.tlog``
for the end used by vehicle v), stamped with Unix time and flushed every second; files appear
with their first frame.  ``harness.json`` summarises the run on exit.  ``--endpoints FILE`` is
written atomically once every socket listens.

With ``autopilot="arducopter"`` the vehicles are real ArduPilot SITL processes instead
(``sitl.ardupilot``); the radio links and outputs are the same.

CPU: 50 idle simulated vehicles with their links take about 5% of a core.  Run with one BLAS
thread (``mavswarm sitl`` sets ``OPENBLAS_NUM_THREADS=1``): OpenBLAS's workers spin-wait between
the channel's small matrix products and would otherwise hold a whole core.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import resource
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.files import write_json_atomic
from radio_sim.sik import SikLink
from sitl.harness_net import Clock, PortInUseError, TcpPort, Timer, UdpPort
from sitl.harness_node import (
    PORT_STRIDE,
    SERIAL_OFFSETS,
    HarnessError,
    VehicleNode,
    shared_enu,
    split_frames,
)
from sitl.vehicle import REALISTIC_WARMUP, SimVehicle, VehicleConfig, Warmup
from sitl.vehicle_params import STREAM_NAMES, stream_param_name
from sitl.vehicle_px4 import PERSONALITIES, make_vehicle

log = logging.getLogger("mavswarm.harness")

#: How often (virtual s) the channel is re-sampled at the vehicles' positions.
CHANNEL_STEP_S = 0.1
#: How often (wall s) tlogs are flushed.
FLUSH_S = 1.0
DEFAULT_TCP_BASE = 5760
DEFAULT_UDP_BASE = 14600
DEFAULT_LINK_BASE = 15600
#: Serial port of the simulated vehicle behind the UDP GCS port.
UDP_SERIAL = 3
#: PX4 SITL's offboard link of instance i: local UDP port 14580 + i, partner 14540 + i.
PX4_UDP_BASE = 14580
PX4_REMOTE_BASE = 14540


@dataclass
class HarnessConfig:
    """Everything ``mavswarm sitl`` takes besides the scenario."""

    out: Path
    host: str = "127.0.0.1"
    tcp_base: int = DEFAULT_TCP_BASE
    udp_base: int = DEFAULT_UDP_BASE
    link_base: int = DEFAULT_LINK_BASE
    speedup: float = 1.0
    #: stop after this many virtual seconds (None: until stopped)
    duration: float | None = None
    realistic_warmup: bool = False
    #: stream-rate parameters of the UDP GCS port at boot, Hz (MAVProxy's default 4)
    stream_rate: float = 4.0
    #: stream-rate parameters of the TCP serial ports at boot, Hz (SITL's default 0)
    tcp_stream_rate: float = 0.0
    endpoints: Path | None = None
    #: "sim" (simulated vehicles), "arducopter" or "px4" (real SITL processes,
    #: ``sitl.ardupilot``, ``sitl.px4``)
    autopilot: str = "sim"
    #: options of the ArduPilot backend (``sitl.ardupilot.ArduPilotOptions``)
    ardupilot: Any = None
    #: extra VehicleConfig fields for every simulated vehicle (gps_noise_m, wind_speed, ...)
    vehicle_overrides: dict[str, Any] = field(default_factory=dict)
    #: the simulated vehicles' personality: "arducopter" or "px4" (``sitl.vehicle_px4``);
    #: None: the scenario's (``[vehicles] personality``, default arducopter)
    personality: str | None = None
    #: PX4 personality: where each vehicle's UDP port sends before a client speaks
    #: (``px4_remote_base + k``, PX4 SITL's 14540 + i; 0: nowhere)
    px4_remote_base: int = PX4_REMOTE_BASE
    #: PX4 personality: what sets the simulated PX4 apart (``sitl.vehicle_px4.Px4Options``)
    px4: Any = None
    #: options of the real PX4 SITL backend (``sitl.px4.Px4SitlOptions``)
    px4_sitl: Any = None





def port_layout(n_vehicles: int, n_links: int, cfg: HarnessConfig) -> dict[str, list[Any]]:
    """Requested ports: per vehicle (serial0, serial1, serial2, udp), per link (a_end, b_end).

    A base of 0 yields 0 for every port of that kind (any free port).  Raises
    :class:`HarnessError` if two ports coincide or a port is out of range.
    """
    def at(base: int, off: int) -> int:
        return 0 if base == 0 else base + off

    # a PX4 instance's UDP ports are one apart (14580 + i), ArduPilot's ten (sim_vehicle.py)
    stride = 1 if cfg.personality == "px4" else PORT_STRIDE
    vehicles = [[at(cfg.tcp_base, PORT_STRIDE * k + o) for o in SERIAL_OFFSETS]
                + [at(cfg.udp_base, stride * k)] for k in range(n_vehicles)]
    links = [[at(cfg.link_base, 2 * j), at(cfg.link_base, 2 * j + 1)] for j in range(n_links)]
    tcp = [p for v in vehicles for p in v[:3] if p]
    udp = [v[3] for v in vehicles if v[3]] + [p for lk in links for p in lk if p]
    for kind, ports in (("TCP", tcp), ("UDP", udp)):
        bad = [p for p in ports if not 0 < p < 65536]
        if bad:
            raise HarnessError(f"{kind} port {bad[0]} is out of range: lower the port bases")
        if len(set(ports)) != len(ports):
            dup = next(p for p in ports if ports.count(p) > 1)
            raise HarnessError(f"{kind} port {dup} would be used twice: move --udp-base or "
                               f"--link-base apart (vehicles use udp_base + 10k, links "
                               f"link_base + 2j)")
    return {"vehicles": vehicles, "links": links}


class SimVehicleNode(VehicleNode):
    """A ``SimVehicle`` behind three TCP serial ports and a UDP GCS port."""

    def __init__(self, harness: Harness, spec: Any, index: int, ports: list[int]) -> None:
        self.h = harness
        self.spec = spec
        self.index = index
        cfg = harness.config
        sc = harness.scenario
        self.home = sc.home_of(spec.id)
        self.personality = harness.personality
        params: dict[str, float] = {}
        for serial in range(4):
            rate = cfg.stream_rate if serial == UDP_SERIAL else cfg.tcp_stream_rate
            if rate > 0 and self.personality == "arducopter":   # (PX4 streams unasked)
                for s in STREAM_NAMES:
                    params[stream_param_name("MAV", serial, s)] = rate
        vc = VehicleConfig(sysid=spec.sysid, home=self.home, ports=4,
                           warmup=REALISTIC_WARMUP if cfg.realistic_warmup else Warmup(),
                           epoch_unix=harness.clock.unix0, seed=sc.seed * 1000 + spec.id,
                           params=params, **cfg.vehicle_overrides)
        px4 = cfg.px4
        if self.personality == "px4":
            from sitl.vehicle_px4 import Px4Options

            px4 = dataclasses.replace(px4 or Px4Options(), speed_factor=cfg.speedup)
        self.vehicle: SimVehicle = make_vehicle(vc, self.personality, px4)
        self.timer = Timer(harness.clock, self.service)
        names = ("serial0", "serial1", "serial2")
        self.ports = [TcpPort(f"vehicle{spec.id}-{names[s]}", cfg.host, ports[s], harness.clock,
                              cfg.out / f"vehicle{spec.id}-{names[s]}.tlog",
                              self._input(s), what=f"vehicle {spec.id} {names[s].upper()}")
                      for s in range(3)]
        remote = None
        if self.personality == "px4" and cfg.px4_remote_base and ports[3]:
            remote = (cfg.host, cfg.px4_remote_base + index)
        self.ports.append(UdpPort(f"vehicle{spec.id}-udp", cfg.host, ports[3], harness.clock,
                                  cfg.out / f"vehicle{spec.id}-udp.tlog", self._input(3),
                                  what=f"vehicle {spec.id} UDP", remote=remote,
                                  first_peer=self.personality == "px4"))

    def _input(self, serial: int) -> Any:
        def on_bytes(data: bytes) -> None:
            now = self.h.clock.now()
            self.vehicle.receive_bytes(serial, data, now)
            self.service(now)
        return on_bytes

    def service(self, now: float) -> None:
        """Run the vehicle to ``now``, send what it put out, set its next timer."""
        for serial, data in self.vehicle.poll(now).items():
            port = self.ports[serial]
            if not port.connected:
                continue
            frames = split_frames(data)
            if frames is None:
                port.send(data)
            else:
                port.send_frames(frames)
        self.timer.set(self.vehicle.next_deadline())

    async def start(self) -> None:
        """Listen, then boot the vehicle (its clock started with the harness)."""
        await super().start()
        self.service(self.h.clock.now())

    def position_enu(self) -> tuple[float, float, float]:
        """True position in the shared frame."""
        return shared_enu(self.h.scenario.origin, self.home, self.vehicle.position_ned)

    def endpoint(self) -> dict[str, Any]:
        """Connection strings of this vehicle."""
        return {"id": self.spec.id, "sysid": self.spec.sysid, "fixed": self.spec.fixed,
                "instance": self.index, "tcp": self.ports[0].url(), "udp": self.ports[3].url(),
                "serial1": self.ports[1].url(), "serial2": self.ports[2].url(),
                "personality": self.personality,
                "udp_remote": None if self.ports[3].remote is None else
                f"udpin:{self.ports[3].remote[0]}:{self.ports[3].remote[1]}",
                "home": {"lat": self.home.lat, "lon": self.home.lon, "alt": self.home.alt}}

    async def close(self) -> None:
        """Stop the timer and the ports."""
        self.timer.cancel()
        await super().close()


class LinkNode:
    """One SiK radio pair between two vehicles' agents, each end a UDP port."""

    def __init__(self, harness: Harness, j: int, a: int, b: int, ports: list[int]) -> None:
        self.h = harness
        self.a, self.b = a, b
        sc = harness.scenario
        cfg = harness.config
        self.ia, self.ib = sc.index(a), sc.index(b)
        self.link = SikLink(sc.sik_params("a"), sc.sik_params("b"),
                            seed=sc.seed * 100_003 + a * 1009 + b, t0=0.0)
        self.timer = Timer(harness.clock, self.service)
        self.ends: dict[str, UdpPort] = {}
        for side, vid, port in (("a", a, ports[0]), ("b", b, ports[1])):
            name = f"link{a}-{b}-end{vid}"
            self.ends[side] = UdpPort(name, cfg.host, port, harness.clock,
                                      cfg.out / f"{name}.tlog", self._input(side),
                                      what=f"radio link {a}-{b}, end at vehicle {vid}")

    def _input(self, side: str) -> Any:
        def on_bytes(data: bytes) -> None:
            now = self.h.clock.now()
            self.link.send(side, data, now)
            self.service(now)
        return on_bytes

    def service(self, now: float) -> None:
        """Run the radios to ``now``, deliver their output, set the next timer."""
        self.link.advance(now)
        for side, end in self.ends.items():
            data = self.link.receive(side)
            if data:
                end.send(data)
        self.timer.set(self.link.next_deadline())

    def set_channel(self, now: float, gains: np.ndarray) -> None:
        """Channel truth at ``now`` from the all-pairs gain matrix (dB, [from, to])."""
        self.link.set_channel(now, float(gains[self.ia, self.ib]), float(gains[self.ib, self.ia]))
        self.service(now)

    async def start(self) -> None:
        """Bind both ends."""
        for e in self.ends.values():
            await e.start()

    def endpoint(self) -> dict[str, Any]:
        """This link's entry in the endpoints file."""
        return {"a": self.a, "b": self.b, "a_end": self.ends["a"].url(),
                "b_end": self.ends["b"].url()}

    def close(self) -> None:
        """Stop the timer and the sockets."""
        self.timer.cancel()
        for e in self.ends.values():
            e.close()

    def flush(self) -> None:
        """Flush both tlogs."""
        for e in self.ends.values():
            if e.tlog is not None:
                e.tlog.flush()

    def summary(self) -> dict[str, Any]:
        """Counters for ``harness.json``."""
        return {"a": self.a, "b": self.b,
                "ends": {s: {"port": e.port, "bytes_in": e.bytes_in, "bytes_out": e.bytes_out}
                         for s, e in self.ends.items()},
                "radios": {s: vars(self.link.counters(s)) for s in ("a", "b")}}


def _raise_fd_limit(needed: int) -> None:
    """Sockets plus tlogs of a big team exceed the usual soft limit of 1024 descriptors."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(hard, max(soft, needed))
    if want > soft:
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))


class Harness:
    """The running harness: ``await start()``, then ``await run(stop)`` or ``await close()``."""

    def __init__(self, scenario: Any, config: HarnessConfig) -> None:
        if config.autopilot not in ("sim", "arducopter", "px4"):
            raise HarnessError(f"unknown autopilot {config.autopilot!r} (sim, arducopter or "
                               f"px4)")
        if not config.speedup > 0:
            raise HarnessError(f"--speedup must be positive, got {config.speedup}")
        if config.autopilot != "sim":
            # real SITL processes are what they are: a scenario's personality names which
            # autopilot it was written for, and must not contradict the one started
            real = "px4" if config.autopilot == "px4" else "arducopter"
            wanted = config.personality or getattr(scenario, "personality", real)
            if real == "px4" and config.personality is None:
                wanted = real   # (a scenario says "px4" only when it means it)
            if wanted != real:
                raise HarnessError(f"the vehicles' personality {wanted!r} is not "
                                   f"--autopilot {config.autopilot}'s")
            self.personality = real
        else:
            self.personality = config.personality or getattr(scenario, "personality",
                                                             "arducopter")
        if self.personality not in PERSONALITIES:
            raise HarnessError(f"unknown vehicle personality {self.personality!r} "
                               f"(one of {', '.join(PERSONALITIES)})")
        self.scenario = scenario
        self.config = dataclasses.replace(config, personality=self.personality)
        config = self.config
        self.layout = port_layout(len(scenario.vehicles), len(scenario.links), config)
        self.clock: Clock = None  # type: ignore[assignment]  # set in start(), on the loop
        self.vehicles: list[VehicleNode] = []
        self.links: list[LinkNode] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._started = False
        self._closed = False
        self.problems: list[str] = []

    def log_problem(self, text: str) -> None:
        """Something went wrong while running; logged and kept for the summary."""
        log.warning("%s", text)
        self.problems.append(text)

    # ---- lifecycle ---------------------------------------------------------------------------
    async def start(self) -> None:
        """Start every vehicle and link, then write the endpoints file."""
        cfg = self.config
        sc = self.scenario
        cfg.out.mkdir(parents=True, exist_ok=True)
        _raise_fd_limit(64 + 12 * len(sc.vehicles) + 4 * len(sc.links))
        self.clock = Clock(asyncio.get_running_loop(), cfg.speedup)
        self._started = True
        try:
            if cfg.autopilot == "sim":
                self.vehicles = [SimVehicleNode(self, spec, k, self.layout["vehicles"][k])
                                 for k, spec in enumerate(sc.vehicles)]
                for v in self.vehicles:
                    await v.start()
            elif cfg.autopilot == "px4":
                from sitl.px4 import start_px4_nodes

                self.vehicles = await start_px4_nodes(self)
            else:
                from sitl.ardupilot import start_ardupilot_nodes

                self.vehicles = await start_ardupilot_nodes(self)
            self.links = [LinkNode(self, j, a, b, self.layout["links"][j])
                          for j, (a, b) in enumerate(sc.links)]
            for lk in self.links:
                await lk.start()
            self._channel = sc.channel_model()
            self._update_channel()
            self._tasks = [asyncio.create_task(self._channel_loop()),
                           asyncio.create_task(self._flush_loop())]
            if cfg.endpoints is not None:
                write_json_atomic(cfg.endpoints, self.endpoints())
        except PortInUseError as e:
            await self.close()
            raise HarnessError(f"{e.strerror}: pick other ports with --tcp-base/--udp-base/"
                               f"--link-base (0 = any free port)") from None
        except BaseException:
            await self.close()
            raise

    async def run(self, stop: asyncio.Event | None = None) -> dict[str, Any]:
        """Start (if needed), serve until ``stop`` is set or the duration is over, then close."""
        if not self._started:
            await self.start()
        stop = stop or asyncio.Event()
        timeout = None
        if self.config.duration is not None:
            timeout = max(0.0, self.config.duration / self.config.speedup
                          - (self.clock.loop.time() - self.clock.t0))
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout)
        finally:
            await self.close()
        return self.summary()

    async def close(self) -> None:
        """Stop everything this harness started; tlogs flushed and closed."""
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        for lk in self.links:
            lk.close()
        for v in self.vehicles:
            try:
                await v.close()
            except Exception:
                log.exception("closing vehicle %s failed", getattr(v.spec, "id", "?"))
        if self._started and self.clock is not None:
            with contextlib.suppress(OSError):
                write_json_atomic(self.config.out / "harness.json", self.summary())

    # ---- periodic work -----------------------------------------------------------------------
    def positions_enu(self) -> np.ndarray:
        """n x 3 positions (east, north, up) of every vehicle, in scenario order."""
        return np.array([v.position_enu() for v in self.vehicles], dtype=float)

    def _update_channel(self) -> None:
        if not self.links:
            return
        now = self.clock.now()
        gains = self._channel.gains_db(now, self.positions_enu())[0]
        for lk in self.links:
            lk.set_channel(now, gains)

    async def _channel_loop(self) -> None:
        step = CHANNEL_STEP_S / self.config.speedup
        k = 1
        while True:
            # on a fixed grid, so a slow step does not shift the later ones
            await asyncio.sleep(max(0.0, self.clock.t0 + k * step - self.clock.loop.time()))
            k = max(k + 1, math.floor((self.clock.loop.time() - self.clock.t0) / step) + 1)
            try:
                self._update_channel()
            except Exception:
                log.exception("channel update failed")

    async def _flush_loop(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_S)
            self.flush()

    def flush(self) -> None:
        """Flush every tlog."""
        for v in self.vehicles:
            v.flush()
        for lk in self.links:
            lk.flush()

    # ---- reporting ---------------------------------------------------------------------------
    def endpoints(self) -> dict[str, Any]:
        """The endpoints table (see the module docstring)."""
        sc = self.scenario
        return {
            "scenario": getattr(sc, "name", None), "autopilot": self.config.autopilot,
            "speedup": self.config.speedup, "pid": os.getpid(),
            "run_dir": str(self.config.out.resolve()),
            # the simulated vehicles' Unix time (SYSTEM_TIME) is unix0 + speedup x (host
            # time - unix0); real SITL keeps its own (read its SYSTEM_TIME)
            "clock": {"unix0": self.clock.unix0 if self.clock else None,
                      "speedup": self.config.speedup}
            if self.config.autopilot == "sim" else None,
            "origin": {"lat": sc.origin.lat, "lon": sc.origin.lon, "alt": sc.origin.alt},
            "vehicles": [v.endpoint() for v in self.vehicles],
            "links": [lk.endpoint() for lk in self.links],
        }

    def summary(self) -> dict[str, Any]:
        """What ran and how much went through each port and radio."""
        return {
            "scenario": getattr(self.scenario, "name", None),
            "autopilot": self.config.autopilot, "speedup": self.config.speedup,
            "virtual_s": round(self.clock.now(), 3) if self.clock else 0.0,
            "run_dir": str(self.config.out),
            "vehicles": {str(v.spec.id): v.summary() for v in self.vehicles},
            "positions_enu": {str(v.spec.id): [round(x, 3) for x in v.position_enu()]
                              for v in self.vehicles},
            "links": [lk.summary() for lk in self.links],
            "problems": self.problems,
        }


async def serve(scenario: Any, config: HarnessConfig, handle_signals: bool = True,
                announce: Any = None) -> dict[str, Any]:
    """Run the harness until SIGINT/SIGTERM or the duration; returns the summary.

    ``announce(harness)`` is called once everything listens (the CLI prints the ports).
    """
    import signal

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed = []
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
                installed.append(sig)
    h = Harness(scenario, config)
    try:
        await h.start()
        if announce is not None:
            announce(h)
        return await h.run(stop)
    finally:
        await h.close()
        for sig in installed:
            loop.remove_signal_handler(sig)


def _announce(h: Harness) -> None:
    ep = h.endpoints()
    kind = h.config.autopilot if h.config.autopilot != "sim" else f"sim, {h.personality}"
    lines = [f"mavswarm sitl: {len(ep['vehicles'])} vehicle(s) ({kind}), "
             f"{len(ep['links'])} radio link(s), speedup {h.config.speedup:g}; "
             f"run directory {h.config.out}"]
    for v in ep["vehicles"]:
        # the arducopter backend serves a fixed base station no MAVLink port (no autopilot)
        if not (v.get("tcp") or v.get("udp")):
            where = "fixed, no autopilot"
        else:   # (real PX4: its offboard link, and the harness's proxy of its GCS link)
            where = "  ".join(str(v[k]) for k in ("tcp", "udp", "gcs") if v.get(k))
        lines.append(f"  vehicle {v['id']} (sysid {v['sysid']}): {where}")
    for lk in ep["links"]:
        lines.append(f"  link {lk['a']}-{lk['b']}: {lk['a_end']}  {lk['b_end']}")
    if h.config.endpoints is not None:
        lines.append(f"  endpoints: {h.config.endpoints}")
    lines.append("  Ctrl-C to stop" if h.config.duration is None
                 else f"  running for {h.config.duration:g} s")
    print("\n".join(lines), flush=True)


def config_from_args(args: Any, scenario: Any = None) -> HarnessConfig:
    """A ``HarnessConfig`` from the parsed ``mavswarm sitl`` arguments (and the scenario,
    whose ``personality`` is the default of ``--personality``)."""
    from sitl.outputs import default_run_dir

    out = Path(args.out) if args.out else default_run_dir("sitl")
    ap = None
    if args.autopilot == "arducopter":
        from sitl.ardupilot import ArduPilotOptions, find_ardupilot_bin

        ap = ArduPilotOptions(binary=find_ardupilot_bin(args.ardupilot_bin), model=args.model,
                              defaults=[Path(p) for p in args.defaults or []],
                              sitl_base_port=args.sitl_base_port)
    px4_sitl = None
    if args.autopilot == "px4":
        from sitl.px4 import Px4SitlOptions, find_px4_dir

        px4_sitl = Px4SitlOptions(build_dir=find_px4_dir(getattr(args, "px4_dir", None)))
    tcp_base = args.tcp_base
    if tcp_base is None:
        # real instances own 5760 + 10k themselves; the harness's proxies sit 1000 above
        tcp_base = DEFAULT_TCP_BASE + (1000 if args.autopilot == "arducopter" else 0)
    personality = getattr(args, "personality", None)
    if personality is None and args.autopilot == "sim":
        personality = getattr(scenario, "personality", None)
    udp_base = args.udp_base
    if udp_base is None:
        udp_base = PX4_UDP_BASE if personality == "px4" else DEFAULT_UDP_BASE
    px4 = None
    if getattr(args, "px4_mode_delay", None):
        from sitl.vehicle_px4 import Px4Options

        px4 = Px4Options(mode_delay_s=args.px4_mode_delay)
    return HarnessConfig(out=out, host=args.host, tcp_base=tcp_base, udp_base=udp_base,
                         personality=personality, px4=px4,
                         link_base=args.link_base, speedup=args.speedup,
                         duration=args.duration, realistic_warmup=args.realistic_warmup,
                         stream_rate=args.stream_rate, tcp_stream_rate=args.tcp_stream_rate,
                         endpoints=Path(args.endpoints) if args.endpoints else None,
                         autopilot=args.autopilot, ardupilot=ap, px4_sitl=px4_sitl)


def run_cli(args: Any) -> int:
    """``mavswarm sitl``: returns the exit status."""
    import sys

    from onboard.config import ConfigError
    from sitl.scenario import line_scenario, load_scenario

    try:
        if args.scenario and args.vehicles:
            raise HarnessError("give a scenario file or --vehicles N, not both")
        if args.scenario:
            sc = load_scenario(args.scenario)
        else:
            sc = line_scenario(args.vehicles or 1, spacing_m=args.spacing, seed=args.seed)
        cfg = config_from_args(args, sc)
        summary = asyncio.run(serve(sc, cfg, announce=_announce))
    except (HarnessError, ConfigError) as e:
        print(f"mavswarm sitl: {e}", file=sys.stderr)
        return 2
    print(f"mavswarm sitl: stopped after {summary['virtual_s']:.1f} s; tlogs in {cfg.out}",
          flush=True)
    return 0
