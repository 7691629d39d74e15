"""The agent in real time: ``mavswarm agent``, one process per vehicle.

One asyncio loop moves raw bytes between pymavlink connections and the sans-IO
``onboard.agent.Agent``: each port's descriptor is watched by the loop (``add_reader``),
whatever arrives goes to ``Agent.deliver(port, data, now)`` at once, and ``Agent.run(now)`` is
called whenever something arrived or its ``deadline()`` is due (at least every
``MAX_SLEEP_S``, so the period clock is checked often whatever its offset does).  ``now`` is
the autopilot's own clock followed from ``time.monotonic()`` (``onboard.clock``: its boot time,
at whatever rate it runs, SITL's ``--speedup`` included; a fixed node without one runs on
the host's); the shared period clock comes from the autopilot's ``SYSTEM_TIME`` inside the
agent, so a runtime never needs the wall clock to agree with other vehicles.  A fixed node
may follow a clock source instead (``--clock CONN``: any MAVLink system whose
``SYSTEM_TIME`` it should keep step with, e.g. the simulated mast of ``mavswarm sitl``, or a
neighbour's autopilot in SITL at a speed-up); it only listens there and asks for
``SYSTEM_TIME``, and never commands it.

Connections (``CONN``) are pymavlink connection strings: ``udpout:HOST:PORT``,
``udpin:HOST:PORT`` (port 0: any free port, reported in ``agent.json``), ``tcp:HOST:PORT``, and
serial ports as ``/dev/ttyUSB0:57600`` (or pymavlink's own ``/dev/ttyUSB0,57600``; a bare
device is 57600 baud, the SiK default).  pymavlink would read ``DEV:BAUD`` as a UDP address,
so the runtime splits the baud rate off itself.  A port that fails (a TCP peer closing, a
serial device unplugged) is logged as an event and reopened every ``REOPEN_S``.

On a ``udpout`` autopilot or events port the runtime sends a HEARTBEAT (onboard controller) at
1 Hz through the agent's own port, as a companion computer does: a UDP server that replies to
its last sender (MAVProxy's ``--out``, ``mavswarm sitl``'s GCS port) learns where the agent is.

Run directory (``--out``):

=================== ============================================================================
``agent.json``      configuration source, backend, every port's connection string and local
                    address, process id; written once everything is open
``agent<i>-*.tlog`` both directions of each port (the agent's own tlogs; Unix time stamps);
                    with the MAVSDK backend the autopilot's is written by the runtime's relay
                    (``onboard.mavsdk_relay``: MAVSDK gets a loopback port, the runtime keeps
                    the autopilot connection)
``events.json``     every logged agent event (state changes, failsafes), Unix time
``metrics.json``    one record per period (``onboard.agent.PeriodRecord``); ``metrics.csv`` too
``status.json``     state, position, counters, per-radio report counters, bytes per port
=================== ============================================================================

Outputs are rewritten (atomically) within a second of a change and tlogs flushed every
second, so a run directory is readable while the agent flies.  SIGINT/SIGTERM stop the agent
cleanly: no further commands go to the autopilot (ArduCopter in GUIDED holds its last target;
the vehicle is never disarmed), outputs are written, ports closed, exit status 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import io
import json
import logging
import math
import os
import signal
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import AUTOPILOT, EVENTS, Agent
from onboard.ardupilot_setup import ArdupilotSetup
from onboard.autopilot import Clock, MavsdkAutopilot
from onboard.clock import ClockSource, FollowClock
from onboard.config import AgentFile
from onboard.files import write_json_atomic
from onboard.mavio import MavPort
from onboard.mavsdk_driver import check_mavsdk, run_mavsdk
from onboard.mavsdk_relay import MavsdkRelay
from onboard.modes import is_px4
from onboard.preflight import (
    ARDUPILOT_EXTRA_PARAMS,
    AutopilotSafety,
    CheckRow,
    ardupilot_extra_rows,
    fence_points,
    readiness_rows,
    table_text,
)
from onboard.protocol import AGENT_COMPID
from onboard.tlog import TlogFiles

log = logging.getLogger("mavswarm.agent")
M = mavlink2
#: Longest time between two calls of ``Agent.run``.
MAX_SLEEP_S = 0.05
#: the runtime's port to a fixed node's clock source (``--clock``)
CLOCK = "clock"
#: How often outputs are checked for changes and tlogs flushed.
OUTPUT_S = 1.0
#: Wait between attempts to reopen a failed port.
REOPEN_S = 1.0
#: Serial baud rate when a device is given without one (SiK's default).
DEFAULT_BAUD = 57600
#: Bytes asked of a stream (TCP, serial) per read.
READ_SIZE = 4096


class AgentStartError(RuntimeError):
    """The agent cannot start: the message says why and what to change."""


def split_serial(conn: str) -> tuple[str, int] | None:
    """``(device, baud)`` if ``conn`` names a serial device, else None."""
    if conn.startswith(("udp", "tcp", "uds:", "unix:", "ws", "mcast:")):
        return None
    dev, sep, baud = conn.replace(",", ":").rpartition(":")
    if sep and baud.isdigit() and dev:
        return dev, int(baud)
    if conn.startswith("/dev/") or conn.upper().startswith("COM"):
        return conn, DEFAULT_BAUD
    return None


def open_connection(conn: str, sysid: int) -> Any:
    """A pymavlink connection for ``conn`` (see the module docstring for the forms)."""
    serial = split_serial(conn)
    kw = {"source_system": sysid, "source_component": AGENT_COMPID, "dialect": "ardupilotmega"}
    if serial is not None:
        dev, baud = serial
        return mavutil.mavlink_connection(dev, baud=baud, **kw)
    if not conn.startswith(("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")):
        raise ValueError(f"{conn!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, "
                         f"tcp:HOST:PORT or a serial device /dev/...:BAUD")
    return mavutil.mavlink_connection(conn, **kw)


class Port:
    """One agent port on one pymavlink connection."""

    def __init__(self, name: str, conn: str, sysid: int) -> None:
        self.name = name
        self.conn_str = conn
        self.sysid = sysid
        self.conn: Any = None
        self.stream = False
        self.udpout = conn.startswith("udpout:")
        self.bytes_in = 0
        self.bytes_out = 0
        self.errors = 0
        self.opened = 0

    def open(self) -> None:
        """Open (or reopen) the connection; raises OSError/ValueError on failure."""
        self.conn = open_connection(self.conn_str, self.sysid)
        self.stream = not self.conn_str.startswith("udp")
        self.opened += 1

    @property
    def fd(self) -> int:
        """The descriptor the loop watches."""
        return self.conn.port.fileno()

    def local_address(self) -> str | None:
        """``host:port`` of a socket, or the device of a serial port."""
        try:
            host, port = self.conn.port.getsockname()[:2]
            return f"{host}:{port}"
        except (AttributeError, OSError):
            return getattr(self.conn, "device", None)

    def read(self) -> bytes:
        """Everything readable now (b"" if nothing); raises EOFError when a stream closed."""
        out = bytearray()
        for _ in range(64):
            data = self.conn.recv(READ_SIZE) if self.stream else self.conn.recv()
            if not data:
                if self.stream and not out and self.conn_str.startswith("tcp"):
                    raise EOFError(f"{self.conn_str}: connection closed")
                break
            out += data
            if self.stream and len(data) < READ_SIZE:
                break
        self.bytes_in += len(out)
        return bytes(out)

    def write(self, data: bytes) -> None:
        """Send bytes (a UDP server with no client yet drops them, as on a real link)."""
        self.conn.write(data)
        self.bytes_out += len(data)

    def close(self) -> None:
        """Close the connection."""
        if self.conn is not None:
            with contextlib.suppress(Exception):
                self.conn.close()
            self.conn = None


def _metrics_csv(records: list[dict[str, Any]]) -> str:
    """One CSV row per period record (as in metrics.json)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["k", "x_east", "x_north", "event_east", "event_north", "i_star",
                "floodmin_complete", "u1_east", "u1_north", "u2_east", "u2_north",
                "new_east", "new_north", "safety", "min_h_out_db", "mean_h_out_db"])
    for r in records:
        h = [v for lk in (r.get("links") or {}).values()
             for v in (lk.get("h1_out"), lk.get("h2_out")) if v is not None]
        ev = r.get("event") or [None, None]
        w.writerow([r.get("k"), *r.get("x", [None, None]), *ev, r.get("i_star"),
                    int(bool(r.get("floodmin_complete"))), *r.get("u1", [None, None]),
                    *r.get("u2", [None, None]), *r.get("new_x", [None, None]),
                    r.get("safety"), min(h) if h else "", sum(h) / len(h) if h else ""])
    return buf.getvalue()


class AgentRuntime:
    """One agent on real connections; ``await run(stop)`` until ``stop`` is set."""

    def __init__(self, af: AgentFile, autopilot: str | None, radios: list[str],
                 events: str | None = None, out: str | Path | None = None,
                 clock: str | None = None) -> None:
        if clock is not None and not af.config.fixed:
            raise AgentStartError(f"{af.source}: --clock is for a fixed node; an agent with an "
                                  f"autopilot follows its autopilot's clock")
        if (autopilot is None) != af.config.fixed:
            raise AgentStartError(
                f"{af.source}: a fixed node (flight.fixed) has no autopilot; any other agent "
                f"needs --autopilot" if af.config.fixed else
                f"{af.source}: --autopilot is required (or flight.fixed = true)")
        if len(radios) != len(af.radio_ports):
            raise AgentStartError(
                f"{af.source}: radios.neighbours lists {len(af.radio_ports)} neighbour(s) but "
                f"{len(radios)} --radio given: give one --radio per neighbour, in the same order")
        self.af = af
        self.cfg = af.config
        self.out = Path(out) if out is not None else None
        # tlog stamps and outputs in Unix time; the agent runs on its autopilot's clock, which
        # starts as monotonic time (so epoch + now is Unix time until the autopilot speaks)
        self.epoch = time.time() - time.monotonic()
        self.clock = FollowClock()
        self._boot_seen = 0
        # (a fixed node has no autopilot, so no backend to drive)
        self.mavsdk = MavsdkAutopilot(
            af.config.sysid, af.config.origin, safety=af.safety,
            fence=fence_points(af.config.workspace, af.config.origin,
                               af.safety.fence_margin_m) if af.safety.fence else None) \
            if af.backend == "mavsdk" and autopilot is not None else None
        #: MAVSDK's autopilot link goes through this relay, so it is logged like any other
        self.relay: MavsdkRelay | None = None
        self._hello = M.MAVLink(None, srcSystem=af.config.sysid, srcComponent=AGENT_COMPID)
        # What an earlier run in the same directory wrote (a restart after a crash or a kill):
        # kept in front of this run's rows, so a restart never loses them.
        self._prev_events: list[Any] = []
        self._prev_records: list[Any] = []
        if self.out is not None:
            self.out.mkdir(parents=True, exist_ok=True)
            self._prev_events = self._load_previous("events.json")
            self._prev_records = self._load_previous("metrics.json")
        # the agent's tlogs, stamped in host time (unix_of); this runtime flushes and closes them
        self.tlogs = (TlogFiles(self.out, f"agent{self.cfg.id}-", self.epoch, self.unix_of)
                      if self.out is not None else None)
        self.agent = Agent(self.cfg, tlogs=self.tlogs, epoch_s=self.epoch, autopilot=self.mavsdk,
                           autopilot_safety=af.ardupilot_safety if autopilot is not None
                           else None)
        self.autopilot_conn = autopilot
        self.ports: dict[str, Port] = {}
        if autopilot is not None:
            self.ports[AUTOPILOT] = Port(AUTOPILOT, autopilot, self.cfg.sysid)
            if self.mavsdk is not None:
                self.relay = MavsdkRelay(
                    self.out / f"agent{self.cfg.id}-{AUTOPILOT}.tlog"
                    if self.out is not None else None, self.epoch)
        for name, conn in zip(af.radio_ports, radios, strict=True):
            self.ports[name] = Port(name, conn, self.cfg.sysid)
        #: a fixed node's clock source: listened to for SYSTEM_TIME only, never commanded
        self.clock_port: MavPort | None = None
        self.clock_source = ClockSource(self.clock, M.MAV_TYPE_ONBOARD_CONTROLLER)
        if clock is not None:
            self.ports[CLOCK] = Port(CLOCK, clock, self.cfg.sysid)
            self.clock_port = MavPort(self.cfg.sysid, AGENT_COMPID,
                                      self.tlogs(CLOCK) if self.tlogs is not None else None,
                                      epoch_s=self.epoch)
        if events is not None:
            self.ports[EVENTS] = Port(EVENTS, events, self.cfg.sysid)
        elif self.cfg.rates is not None:
            raise AgentStartError(f"{af.source}: rate mode ([rates]) needs --events, the link "
                                  f"to the ground station")
        self._wake = asyncio.Event()
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._written: tuple[Any, ...] = (-1, -1)
        self._described: dict[str, Any] | None = None
        self._next_output = 0.0
        self._next_keepalive = 0.0
        self.stopped_by: str | None = None
        self.loop_runs = 0

    def now(self) -> float:
        """The agent's time: its autopilot's clock (see the module docstring)."""
        return self.clock.now(time.monotonic())

    def unix_of(self, t: float) -> float:
        """This computer's Unix time when the agent's clock read ``t``: outputs and tlogs are
        stamped in host time, as the harness's and MAVProxy's are, at any speed-up."""
        return self.epoch + self.clock.mono_at(t)

    # ---- ports -------------------------------------------------------------------------------
    def _watch(self, p: Port) -> None:
        assert self._loop is not None
        self._loop.add_reader(p.fd, self._on_readable, p)

    def _on_readable(self, p: Port) -> None:
        try:
            data = p.read()
        except Exception as e:   # any port failure is logged and retried
            self._port_failed(p, e)
            return
        if not data:
            return
        mono = time.monotonic()
        if self.relay is not None and p.name == AUTOPILOT:
            self.relay.to_mavsdk(data, mono)   # (host time: tlog stamps only)
            # ... and read here too: the core's telemetry and clock come from the same frames
            assert self.mavsdk is not None
            for ev in self.mavsdk.feed(data, self.clock.now(mono)):
                self.agent.on_vehicle(ev, self.clock.now(mono))
        elif p.name == CLOCK:
            self._on_clock(data, mono)
            return
        else:
            self.agent.deliver(p.name, data, self.clock.now(mono))
        if p.name == AUTOPILOT:
            ap = self.agent.autopilot
            n = getattr(ap, "boot_samples", 0)
            if n != self._boot_seen and ap.boot_s is not None:
                self._boot_seen = n
                self.clock.sample(mono, ap.boot_s)
        self._wake.set()

    def _on_clock(self, data: bytes, mono: float) -> None:
        assert self.clock_port is not None
        now = self.clock.now(mono)
        for m in self.clock_port.feed(data, now):
            got = self.clock_source.read(m, mono)
            if got is not None and got[0] == "source":
                self.agent.note(now, "clock source", f"system {got[1]}")
            elif got is not None:
                self.agent.on_vehicle(Clock(got[1]), self.clock.now(mono))
        self._wake.set()

    def _clock_keepalive(self, now: float) -> None:
        """Heartbeat to the clock source, and ask it for SYSTEM_TIME until it comes."""
        cp, p = self.clock_port, self.ports.get(CLOCK)
        if cp is None or p is None or p.conn is None:
            return
        for m in self.clock_source.keepalive(now):
            cp.send(m, now)
        try:
            p.write(cp.take())
        except Exception as e:
            self._port_failed(p, e)

    def _on_relay(self) -> None:
        assert self.relay is not None
        data = self.relay.from_mavsdk(time.monotonic())
        p = self.ports[AUTOPILOT]
        if data and p.conn is not None:
            try:
                p.write(data)
            except Exception as e:
                self._port_failed(p, e)

    def _port_failed(self, p: Port, e: BaseException) -> None:
        p.errors += 1
        self.agent.note(self.now(), "port failed", f"{p.name}: {e}")
        if self._loop is not None and p.conn is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(p.fd)
        p.close()
        if self._loop is not None:
            self._loop.create_task(self._reopen(p))

    async def _reopen(self, p: Port) -> None:
        assert self._loop is not None
        while not self._stop.is_set():
            await asyncio.sleep(REOPEN_S)
            try:
                await self._loop.run_in_executor(None, p.open)
            except Exception as e:
                log.debug("reopen %s failed: %s", p.name, e)
                continue
            self._watch(p)
            self.agent.note(self.now(), "port reopened", p.name)
            return

    def _write(self, out: dict[str, bytes]) -> None:
        for name, data in out.items():
            p = self.ports.get(name)
            if p is None or p.conn is None:
                continue
            try:
                p.write(data)
            except Exception as e:
                self._port_failed(p, e)

    def _keepalive(self, now: float) -> None:
        if now < self._next_keepalive:
            return
        self._next_keepalive = now + 1.0
        self._clock_keepalive(now)
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                         0, 0, M.MAV_STATE_ACTIVE, 3)
        # In rate mode the agent heartbeats on its ground link itself; with ArduPilot's GCS
        # failsafe set, the backend heartbeats the autopilot itself.
        names = [AUTOPILOT] if not getattr(self.agent.autopilot, "heartbeats", False) else []
        for name in names + ([EVENTS] if self.cfg.rates is None else []):
            p = self.ports.get(name)
            if p is not None and p.udpout and name in self.agent.ports:
                self.agent.ports[name].send(hb, now)
        p = self.ports.get(AUTOPILOT)
        if self.relay is not None and p is not None and p.udpout and p.bytes_in == 0 \
                and p.conn is not None:
            # MAVSDK listens on its relay and speaks only once it hears the autopilot, which
            # on udpout hears no one until someone sends: the runtime says hello (logged)
            data = hb.pack(self._hello)
            self.relay.log.seen("to_autopilot", data, time.monotonic())
            try:
                p.write(data)
            except Exception as e:
                self._port_failed(p, e)

    # ---- outputs -----------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """``agent.json``: where everything is."""
        return {"id": self.cfg.id, "sysid": self.cfg.sysid, "config": self.af.source,
                "backend": self.af.backend, "pid": os.getpid(),
                "autopilot": self.autopilot_conn,
                "mavsdk_url": None if self.relay is None else self.relay.url,
                "ports": {n: {"conn": p.conn_str, "local": p.local_address()}
                          for n, p in self.ports.items()},
                "radios": dict(self.cfg.radios)}

    def status(self) -> dict[str, Any]:
        """``status.json``: what the agent is doing and what went through each port."""
        a = self.agent
        ap = a.autopilot
        st: dict[str, Any] = {
            "t_unix": time.time(), "state": a.state, "armed": a.armed, "mode": a.mode,
            "mode_name": a.mode_name, "autopilot_type": a.autopilot_type,
            "position": None if a.position is None else [float(v) for v in a.position],
            "rel_alt": a.rel_alt, "x": None if a.x is None else [float(v) for v in a.x],
            "setpoint": None if a._setpoint is None else [float(v) for v in a._setpoint],
            "shared_time": a.shared_time(self.now()), "periods": len(a.records),
            "clock": {"rate": round(self.clock.rate, 4), "samples": self.clock.samples,
                      "reboots": self.clock.reboots},
            "period_clock": a.clock_status(self.now()),
            "counters": dict(a.counters), "loop_runs": self.loop_runs,
            "silent_neighbours": sorted(a.silent), "presumed_lost": sorted(a.presumed_lost),
            "autopilot_texts": list(getattr(ap, "texts", [])),
            "radios": {n: {"neighbour": a.cfg.radios[n], **asdict(lk.decoder.counters),
                           "h_in_rejected": lk.h_in.rejected, "h_out_rejected": lk.h_out.rejected,
                           "last_valid_unix": (self.unix_of(lk.last_valid_t)
                                               if math.isfinite(lk.last_valid_t) else None)}
                       for n, lk in a.links.items()},
            "ports": {n: {"bytes_in": p.bytes_in, "bytes_out": p.bytes_out, "errors": p.errors,
                          "frames_in": a.ports[n].received if n in a.ports else None,
                          "frames_out": a.ports[n].sent if n in a.ports else None,
                          "frames_bad": a.ports[n].bad if n in a.ports else None,
                          "frames_ignored": a.ports[n].ignored if n in a.ports else None,
                          "twins_dropped": a.ports[n].twins_dropped if n in a.ports else None,
                          "signing": (asdict(a.ports[n].sig) if n in a.ports
                                      and a.ports[n].signing is not None else None)}
                      for n, p in self.ports.items()},
        }
        if a.data is not None:   # rate mode: the data plane (sent, delivered per source, ...)
            st["data"] = a.data.stats()
        if isinstance(ap, MavsdkAutopilot):
            st["mavsdk"] = {**ap.counters, "offboard_started": ap.offboard_started,
                            "mode_confirmed": ap.reader.handshake.confirmed,
                            "params_changed": dict(ap.params_changed)}
            st["preflight"] = list(ap.preflight)
            if self.relay is not None:
                st["mavsdk"]["relay"] = self.relay.counters()
        else:
            st["refused"] = [list(r) for r in ap.commands.refused]
            st["preflight"] = list(ap.preflight)
        return st

    def _load_previous(self, name: str) -> list[Any]:
        assert self.out is not None
        path = self.out / name
        if not path.exists():
            return []
        try:
            data = json.loads(path.read_text())
            if not isinstance(data, list):
                raise ValueError("not a list")
        except (OSError, ValueError) as e:
            # never overwrite what cannot be read: move it aside, keep it for a human
            aside = path.with_name(f"{name}.unreadable-{int(time.time())}")
            os.replace(path, aside)
            log.warning("%s: unreadable (%s): kept as %s", path, e, aside.name)
            return []
        log.info("%s: %d rows of an earlier run kept", path, len(data))
        return data

    def write_outputs(self, force: bool = False) -> None:
        """Rewrite the run directory's JSON/CSV files if something changed; flush tlogs."""
        if self.out is None:
            return
        a = self.agent
        # The current period's record is completed after it is added (its new position when
        # a plan comes, what became of the plan): the last record is part of the key.
        last = a.records[-1] if a.records else None
        key = (len(a.events), len(a.records),
               None if last is None else (tuple(last.new_x), last.safety, last.plan))
        if force or key != self._written:
            self._written = key
            write_json_atomic(self.out / "events.json", self._prev_events +
                              [{"t_unix": round(self.unix_of(t), 3), "t": t, "kind": k,
                                "detail": d} for t, k, d in a.events])
            rows = self._prev_records + [asdict(r) for r in a.records]
            write_json_atomic(self.out / "metrics.json", rows)
            tmp = self.out / ".metrics.csv.tmp"
            tmp.write_text(_metrics_csv(rows))
            os.replace(tmp, self.out / "metrics.csv")
        write_json_atomic(self.out / "status.json", self.status())
        desc = self.describe()
        if desc != self._described:   # a udpout port has its local address after its first send
            self._described = desc
            write_json_atomic(self.out / "agent.json", desc)
        if self.tlogs is not None:
            self.tlogs.flush()
        if self.relay is not None:
            self.relay.flush()

    # ---- main loop ---------------------------------------------------------------------------
    async def open(self) -> None:
        """Open every port (blocking opens run in a worker thread)."""
        self._loop = asyncio.get_running_loop()
        for p in self.ports.values():
            try:
                await self._loop.run_in_executor(None, p.open)
            except Exception as e:   # reported with the port name
                for q in self.ports.values():
                    q.close()
                raise AgentStartError(f"cannot open {p.name} port {p.conn_str!r}: {e}") from None
        for p in self.ports.values():
            self._watch(p)
        if self.relay is not None:
            self._loop.add_reader(self.relay.fileno(), self._on_relay)
        if self.out is not None:
            self._described = self.describe()
            write_json_atomic(self.out / "agent.json", self._described)

    def _sink(self, ev: Any) -> None:
        self.agent.on_vehicle(ev, self.now())
        self._wake.set()

    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set; then stop commanding and close."""
        self._stop = stop
        if self._loop is None:
            await self.open()
        driver = None
        if self.mavsdk is not None:
            assert self.relay is not None
            driver = asyncio.create_task(run_mavsdk(self.mavsdk, self.relay.url,
                                                    self.cfg.origin, self._sink, stop))
        stopper = asyncio.create_task(stop.wait())
        try:
            while not stop.is_set():
                now = self.now()
                self._keepalive(now)
                self._write(self.agent.run(now))
                self.loop_runs += 1
                if now >= self._next_output:
                    self._next_output = now + OUTPUT_S
                    self.write_outputs()
                if driver is not None and driver.done():
                    if driver.exception() is not None:
                        raise AgentStartError(f"MAVSDK backend: {driver.exception()}")
                    break
                # the deadline is on the agent's clock: sleep the host time it takes to get there
                sleep = min(max(self.clock.mono_at(self.agent.deadline()) - time.monotonic(),
                                0.0), MAX_SLEEP_S)
                self._wake.clear()
                waker = asyncio.create_task(self._wake.wait())
                await asyncio.wait({waker, stopper}, timeout=sleep,
                                   return_when=asyncio.FIRST_COMPLETED)
                waker.cancel()
        finally:
            stopper.cancel()
            self.agent.stop(self.now(), self.stopped_by or "stop requested")
            if driver is not None:
                stop.set()
                with contextlib.suppress(Exception, asyncio.CancelledError):
                    await asyncio.wait_for(driver, 5.0)
            await self.close()

    async def close(self) -> None:
        """Write the outputs, close the tlogs and ports."""
        for p in self.ports.values():
            if self._loop is not None and p.conn is not None:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(p.fd)
            p.close()
        with contextlib.suppress(OSError):
            self.write_outputs(force=True)
        if self.relay is not None:
            if self._loop is not None:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(self.relay.fileno())
            self.relay.close()
        if self.tlogs is not None:
            self.tlogs.close()


async def serve(af: AgentFile, autopilot: str | None, radios: list[str], events: str | None,
                out: Path | None, handle_signals: bool = True, clock: str | None = None
                ) -> AgentRuntime:
    """Run an agent until SIGINT/SIGTERM; returns the stopped runtime."""
    rt = AgentRuntime(af, autopilot, radios, events, out, clock)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    installed = []
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            def on_signal(sig: signal.Signals = sig) -> None:
                rt.stopped_by = sig.name
                stop.set()
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, on_signal)
                installed.append(sig)
    try:
        await rt.open()
        where = "fixed node (no autopilot)" if autopilot is None else \
            f"{af.backend} autopilot {autopilot}"
        print(f"mavswarm agent {af.config.id}: {where}, "
              f"{len(radios)} radio(s); run directory {out}", flush=True)
        await rt.run(stop)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
    return rt


def run_cli(args: Any) -> int:
    """``mavswarm agent``: returns the exit status."""
    import sys

    from onboard.config import ConfigError, load_agent_config

    try:
        af = load_agent_config(args.config)
        out = Path(args.out) if args.out else None
        if getattr(args, "check", False):
            return run_check(af, args.autopilot, out, apply=getattr(args, "apply", False))
        if getattr(args, "apply", False):
            raise AgentStartError("--apply goes with --check")
        asyncio.run(serve(af, args.autopilot, list(args.radio or []), args.events, out,
                          clock=getattr(args, "clock", None)))
    except (ConfigError, AgentStartError) as e:
        print(f"mavswarm agent: {e}", file=sys.stderr)
        return 2
    return 0


def run_check(af: AgentFile, autopilot: str | None, out: Path | None, apply: bool = False
              ) -> int:
    """``mavswarm agent --check``: the pre-flight table on stdout (and ``check.json`` in the
    run directory); 0 when every row passes, 1 when one fails.  Never arms.  The table is
    against the file's ``[autopilot]`` values whether or not ``preflight`` is on (a vehicle
    set by hand is judged as the agent would set it); ``apply`` sets them first, as the
    agent does before arming (never on an armed ArduPilot)."""
    if autopilot is None:
        raise AgentStartError(f"{af.source}: --check needs --autopilot")
    s = af.safety
    fence = fence_points(af.config.workspace, af.config.origin, s.fence_margin_m) \
        if s.fence else None
    try:
        if af.backend == "mavsdk":
            kind, rows = asyncio.run(check_mavsdk(autopilot, s, fence, apply))
        else:
            kind, rows = check_pymavlink(autopilot, af.config.sysid, s, fence, apply)
    except RuntimeError as e:
        raise AgentStartError(f"--check: {e}") from None
    failed = [r for r in rows if not r.ok]
    print(f"mavswarm agent {af.config.id} --check: {kind} (system {af.config.sysid}) on "
          f"{autopilot}, backend {af.backend}" + (", after --apply" if apply else ""))
    print(table_text(rows))
    print("PASS: ready to arm" if not failed else
          f"FAIL: {len(failed)} of {len(rows)} rows ({', '.join(r.item for r in failed)})")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "check.json", {
            "t_unix": time.time(), "autopilot": kind, "conn": autopilot, "applied": apply,
            "rows": [r.as_dict() for r in rows], "pass": not failed})
    return 0 if not failed else 1


def check_pymavlink(conn: str, sysid: int, safety: AutopilotSafety | None = None,
                    fence: list[tuple[float, float]] | None = None, apply: bool = False,
                    timeout_s: float = 30.0, settle_s: float = 10.0
                    ) -> tuple[str, list[CheckRow]]:
    """The pymavlink backend's table (``mavswarm agent --check``): ArduPilot's fence (downloaded
    and compared with ``fence``, the widened workspace) and failsafes against what the agent
    sets (``onboard.ardupilot_setup``; with ``apply`` set first, as the agent does before it
    arms), what else a field engineer checks (``BATT_FS_*``, ``ARMING_CHECK``), and the
    vehicle's readiness (GPS, EKF, pre-arm)."""
    safety = safety or AutopilotSafety()
    c = mavutil.mavlink_connection(conn, source_system=sysid, source_component=AGENT_COMPID,
                                   dialect="ardupilotmega")
    try:
        end = time.monotonic() + timeout_s
        hb = None
        while hb is None and time.monotonic() < end:
            c.mav.heartbeat_send(18, 8, 0, 0, 0)   # (a udpout link hears nothing until then)
            m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
            if m is not None and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
                hb = m
        if hb is None:
            raise RuntimeError(f"no autopilot (system {sysid}) on {conn} within {timeout_s:g} s")
        if is_px4(hb.autopilot):
            return "PX4", [CheckRow("backend", "mavsdk for PX4", "mavlink", False)]
        if apply and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
            raise RuntimeError("--apply: the vehicle is armed; the fence and failsafe are not "
                               "changed in flight")
        setup = ArdupilotSetup(lambda msg, _now: c.mav.send(msg), (sysid, 1),
                               (sysid, AGENT_COMPID), safety, fence, sysid, apply=apply,
                               extra=ARDUPILOT_EXTRA_PARAMS)
        setup.start(time.monotonic())
        next_hb = time.monotonic() + 1.0
        while not setup.done and time.monotonic() < end + timeout_s:
            m = c.recv_match(blocking=True, timeout=0.02)
            now = time.monotonic()
            if m is not None:
                setup.handle(m, now)
            setup.poll(now)
            if now >= next_hb:   # as the agent does: its GCS failsafe is keyed on these
                next_hb = now + 1.0
                c.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0,
                                     0, M.MAV_STATE_ACTIVE)
        if not setup.done:
            raise RuntimeError(f"the autopilot on {conn} stopped answering the check")
        prearm = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
        ahrs = mavutil.mavlink.MAV_SYS_STATUS_AHRS
        # the vehicle's readiness settles over its first seconds: ask each second, up to
        # settle_s, for the first report that is all good (else the last one)
        ss = gps = None
        settle_end = time.monotonic() + settle_s
        while time.monotonic() < settle_end:
            for mid in (mavutil.mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                        mavutil.mavlink.MAVLINK_MSG_ID_GPS_RAW_INT):
                c.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                        mid, 0, 0, 0, 0, 0, 0)
            ss = c.recv_match(type="SYS_STATUS", blocking=True, timeout=1.0) or ss
            gps = c.recv_match(type="GPS_RAW_INT", blocking=True, timeout=1.0) or gps
            if ss is not None and gps is not None and gps.fix_type >= 3 and \
                    ss.onboard_control_sensors_health & prearm:
                break
        rows = setup.rows + ardupilot_extra_rows(
            setup.got, len(fence) if fence is not None and safety.fence else None)
        rows += readiness_rows(
            None if gps is None else int(gps.fix_type),
            None if ss is None else bool(ss.onboard_control_sensors_health & ahrs),
            None, None if ss is None else bool(ss.onboard_control_sensors_health & prearm))
        # (ArduPilot has no "home set" bit: a home is set with the EKF origin, the row above)
        return "ArduPilot", [r for r in rows if r.item != "home set"]
    finally:
        c.close()
