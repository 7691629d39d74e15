"""The ground station in real time: ``mavswarm gcs --config FILE``, one process.

A single-threaded ``select`` loop moves raw bytes between pymavlink connections (one per
agent, plus an optional forward port) and the sans-IO :class:`groundstation.service.
GroundStation`: whatever a port reads goes to ``GroundStation.deliver(port, data, now)`` at
once, ``GroundStation.run(now)`` is called after every wake-up and its output written to the
ports; the loop sleeps until ``GroundStation.deadline()``, at most :data:`MAX_SLEEP_S`.  ``now``
is ``time.monotonic()``; ``epoch_s = time.time() - time.monotonic()`` taken at start is the
core's clock base (signing timestamps).

With ``--clock CONN`` ``now`` is the swarm's clock instead, as a fixed agent's is
(``onboard.runtime``): the station listens to that MAVLink system's ``SYSTEM_TIME`` (asking
for it, never commanding) and follows its boot time at its rate (``onboard.clock.
FollowClock``), so ``wait_s``, ``retry_s`` and ``heartbeat_timeout_s`` are seconds of the
vehicles' clock, SITL's ``--speedup`` included.  Tlogs and ``t_unix`` stay in host Unix time.

With an ``[events]`` table the station is also the event source (``groundstation.events.
EventSource``): each period's ``Z^k`` from the schedule file is announced ``lead_s`` before
``mission_start_unix + k period_s`` on the swarm's Unix time (the clock source's
``SYSTEM_TIME``; without ``--clock`` this computer's) to every agent port, signed like the
rest; rate-mode agents take their events from their ground link.

The configuration file (TOML) is the planner's (``[channel]``, ``[planner]``, ``[[nodes]]``
with ``position`` = start or fixed position, ``[[flows]]``; see :mod:`groundstation.plan_io`)
plus ``[gcs]`` and one ``[[agents]]`` table per node that runs an agent;
``groundstation/examples/gcs.toml`` documents every key.  Everything is checked before a port
opens: a bad file fails with :class:`groundstation.plan_io.ConfigError` naming the file, the
key and the reason (``mavswarm gcs`` exits 2).

Connections are pymavlink connection strings used as byte pipes: ``udpin:HOST:PORT`` (a UDP
server; pymavlink sends its output to every address that has sent to it, so an agent is
reached once its first heartbeat came in), ``udpout:HOST:PORT``, ``tcp:HOST:PORT``,
``tcpin:HOST:PORT`` (one client at a time) and serial devices ``/dev/ttyUSB0:57600`` (or
``,57600``; a bare device is 57600 baud, the SiK default).  A port that fails (an ``OSError``
from a socket or a serial device, a TCP peer closing) is logged, closed and reopened every
:data:`REOPEN_S`; the loop never stops for it.

Run directory (``--out``):

===================== =========================================================================
``gcs.json``          configuration source, process id, every port's connection and local
                      address (written once the ports are open)
``plan-<k>.json``     every snapped plan (:mod:`groundstation.plan_io` schema), the core's
``gcs-metrics.json``  one record per projection (:data:`groundstation.service.RECORD_KEYS`)
``gcs-<port>.tlog``   each agent port's frames both ways (Unix time stamps)
``status.json``       :meth:`GcsRuntime.status`: the core's status plus the last projection's
                      solve time and iterations, the ports and the latest events
``events.json``       agents heard, lost and back, infeasible projections, port failures
``announced.json``    with ``[events]``: each event and the Unix times its copies went out
===================== =========================================================================

Outputs are rewritten atomically and tlogs flushed every :data:`OUTPUT_S`, so a killed process
leaves them readable; SIGINT/SIGTERM (or ``--duration``) stop the loop, flush and close
everything, exit status 0.

A station started on the run directory of an earlier one (killed, crashed or stopped) goes on
from it: the earlier events and projection records stay in front of the new ones (an
unreadable ``events.json`` or ``gcs-metrics.json`` is moved aside as
``<name>.unreadable-<n>``, never overwritten), tlogs are appended to (an incomplete last
record cut off first), and :meth:`groundstation.station_files.StationFiles.resume` restores
the plan in force, the agents' planned positions and the period clock; the event ``resumed``
and ``status.json``'s ``resumed`` say from which period.

With a terminal (or ``--status``) a ``rich`` live view shows the agents, flows and the last
projection (:func:`render_status`, a pure function of the status dict); with ``--no-status``
one line per projection goes to stdout instead.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import re
import select
import signal
import socket
import stat
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from onboard.clock import ClockSource, FollowClock
from onboard.config import ConfigError, Reader, read_toml
from onboard.files import write_json_atomic
from onboard.mavio import MavPort
from onboard.protocol import AGENT_STATES
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM

from .link import KEY_LEN
from .plan_io import parse_config
from .service import AgentEntry, GcsConfig, GroundStation
from .station_files import METRICS_FILE, PLAN_FILE, StationFiles, read_rows

log = logging.getLogger("mavswarm.gcs")

#: Longest sleep between two calls of ``GroundStation.run``.
MAX_SLEEP_S = 0.05
#: Outputs rewritten and tlogs flushed this often.
OUTPUT_S = 1.0
#: Wait between attempts to reopen a failed port.
REOPEN_S = 1.0
#: Live view refresh period.
VIEW_S = 0.5
#: Serial baud rate of a device given without one (SiK's default).
DEFAULT_BAUD = 57600
#: Bytes asked of a stream per read, and datagrams taken per wake-up from a UDP port.
READ_SIZE = 4096
MAX_DATAGRAMS = 64
#: A TCP connect (or any blocking open) gives up after this long: the loop must go on.
OPEN_TIMEOUT_S = 2.0
#: Events kept in status.json and shown in the live view.
EVENTS_SHOWN = 8
EVENTS_FILE = "events.json"
FORWARD = "forward"
#: The agent's top-level states, the index being HEARTBEAT.custom_mode.
STATE_NAMES = AGENT_STATES

_TOP = {"channel", "planner", "nodes", "flows", "gcs", "agents", "events"}
GCS_KEYS = {"period_s", "board", "retry_s", "wait_s", "heartbeat_timeout_s", "key_file",
            "forward", "sysid", "min_level_dbm"}
AGENT_KEYS = {"id", "sysid", "conn"}
EVENT_KEYS = {"schedule", "mission_start_unix", "lead_s", "repeats", "repeat_gap_s", "periods"}
#: the runtime's port to its clock source (``--clock``): listened to, never an agent
CLOCK = "clock"
#: the event source's record in the run directory (``[events]``)
ANNOUNCED_FILE = "announced.json"
#: The last record's fields the status adds to the core's ``plan`` summary.
PROJECTION_KEYS = ("period", "feasible", "snapped_feasible", "solve_s", "iterations",
                   "agents_reported", "agents_lost", "retries", "ack_latency_s", "unmet")
_SERIAL = re.compile(r"(?P<dev>/dev/[^:,\s]+|COM\d+)(?:[:,](?P<baud>\d+))?")
_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")


# ---- configuration ---------------------------------------------------------------------------
def parse_conn(conn: str) -> tuple[str, str, dict[str, int]]:
    """``(kind, pymavlink device, keywords)`` of a connection string; ValueError if unusable.

    ``kind`` is ``udp``, ``tcp``, ``tcpin`` or ``serial``.
    """
    scheme, sep, rest = conn.partition(":")
    if sep and scheme in _SCHEMES:
        host, colon, port = rest.rpartition(":")
        if not (colon and host and port.isdigit() and int(port) <= 65535):
            raise ValueError(f"{conn!r}: expected {scheme}:HOST:PORT")
        return ("udp" if scheme.startswith("udp") else scheme), conn, {}
    m = _SERIAL.fullmatch(conn)
    if m is None:
        raise ValueError(f"{conn!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                         f"tcpin:HOST:PORT or a serial device (/dev/ttyUSB0:57600)")
    return "serial", m["dev"], {"baud": int(m["baud"] or DEFAULT_BAUD)}


def _endpoint_key(conn: str) -> tuple[Any, ...]:
    """What two connection strings must not share: a local port, a remote, a device."""
    kind, dev, _ = parse_conn(conn)
    if kind == "serial":
        return ("serial", dev)
    scheme, _, rest = conn.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme.endswith("in"):
        # a listening port, whatever address it binds; port 0 is a fresh port every time
        return (scheme, int(port)) if int(port) else (conn, object())
    return (scheme, host, int(port))


def read_key_file(path: Path) -> bytes:
    """A MAVLink 2 signing key file as ``mavswarm keygen`` writes it (32 raw bytes, mode
    0600); ValueError with the reason for a missing, mis-sized or group/world-readable file."""
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{path}: not a regular file")
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror or e}") from None
    if st.st_mode & 0o077:
        raise ValueError(f"{path}: mode {stat.S_IMODE(st.st_mode):04o} lets other users read "
                         f"the key (chmod 600 {path})")
    if len(data) != KEY_LEN:
        raise ValueError(f"{path}: {len(data)} bytes; a signing key file holds {KEY_LEN} raw "
                         f"bytes (mavswarm keygen writes one)")
    return data


def _config_file(r: Reader, key: str, name: Any, what: str, base_dir: Path | None) -> Path:
    """A file the configuration names: ``~`` expanded, relative to the file's own directory
    (else the working directory)."""
    if not isinstance(name, str) or not name:
        raise r.err(key, f"expected {what}, got {name!r}")
    path = Path(name).expanduser()
    return path if path.is_absolute() else (base_dir or Path.cwd()) / path


@dataclass(frozen=True)
class EventsPlan:
    """``[events]``: the events ``Z^k`` the station announces to every agent
    (``groundstation.events.EventSource``'s arguments; times on the swarm's clock)."""

    schedule: dict[int, tuple[float, float]]
    source: str                     # the schedule file's name
    mission_start_unix: float
    lead_s: float = 3.0
    repeats: int = 3
    repeat_gap_s: float = 0.5
    periods: int | None = None


@dataclass(frozen=True)
class GcsFile:
    """A checked configuration file: the core's configuration and where each port connects."""

    source: str
    config: GcsConfig
    conns: dict[str, str]           # port name -> connection string (agents, then forward)
    key_fingerprint: str | None = None
    events: EventsPlan | None = None


def parse_gcs_config(data: dict[str, Any], source: str = "<config>",
                     base_dir: Path | None = None) -> GcsFile:
    """A :class:`GcsFile` from a parsed TOML document; :class:`ConfigError` if unusable.

    ``key_file`` is relative to ``base_dir`` (the configuration file's folder).
    """
    r = Reader(source)
    r.keys(data, "", _TOP)
    request = parse_config({k: v for k, v in data.items()
                            if k not in ("gcs", "agents", "events")},
                           source)
    if "gcs" not in data:
        raise r.err("gcs", "required table (period_s at least)")
    g = r.keys(data["gcs"], "gcs", GCS_KEYS)
    d = {f.name: f.default for f in fields(GcsConfig)}
    kw: dict[str, Any] = {"period_s": r.number(g, "period_s", "gcs.period_s", positive=True)}
    for key in ("retry_s", "wait_s", "heartbeat_timeout_s"):
        kw[key] = r.number(g, key, f"gcs.{key}", d[key], positive=True)
    kw["board"] = r.choice(g, "board", "gcs.board", tuple(SIK_TX_POWER_LEVELS_DBM), d["board"])
    if "min_level_dbm" in g:
        kw["min_level_dbm"] = r.number(g, "min_level_dbm", "gcs.min_level_dbm", lo=-10.0)
        if kw["min_level_dbm"] > 40.0:
            raise r.err("gcs.min_level_dbm", "expected a power level in dBm (SiK: 0-30)")
    sysid = kw["sysid"] = r.integer(g, "sysid", "gcs.sysid", d["sysid"], lo=1)
    if sysid > 255:
        raise r.err("gcs.sysid", f"expected a system id 1..255, got {sysid}")
    fingerprint = None
    if "key_file" in g:
        path = _config_file(r, "gcs.key_file", g["key_file"], "a file name", base_dir)
        try:
            kw["signing_key"] = read_key_file(path)
        except ValueError as e:
            raise r.err("gcs.key_file", str(e)) from None
        fingerprint = hashlib.sha256(kw["signing_key"]).hexdigest()[:16]

    ids = [nd.id for nd in request.nodes]
    raw = data.get("agents")
    if not isinstance(raw, list) or not raw:
        raise r.err("agents", "expected an array of [[agents]] tables (id, sysid, conn), one "
                              "per node that runs an agent")
    agents: list[AgentEntry] = []
    conns: dict[str, str] = {}
    taken: dict[tuple[Any, ...], str] = {}

    def conn_of(t: dict[str, Any], key: str, name: str) -> str:
        v = t.get(key)
        if not isinstance(v, str):
            raise r.err(name, f"expected a connection string, got {v!r}")
        try:
            ek = _endpoint_key(v)
        except ValueError as e:
            raise r.err(name, str(e)) from None
        if ek in taken:
            raise r.err(name, f"{v!r} is the same port as {taken[ek]}")
        taken[ek] = name
        return v

    for k, a in enumerate(raw):
        name = f"agents[{k}]"
        r.keys(a, name, AGENT_KEYS)
        aid = r.integer(a, "id", f"{name}.id")
        if aid not in ids:
            raise r.err(f"{name}.id", f"no node with id {aid} (nodes: {ids})")
        for j, other in enumerate(agents):
            if other.id == aid:
                raise r.err(f"{name}.id", f"agent {aid} is also agents[{j}]")
        sys_id = r.integer(a, "sysid", f"{name}.sysid", aid, lo=1)
        if sys_id > 255 or sys_id == sysid:
            raise r.err(f"{name}.sysid", f"expected a system id 1..255 other than the "
                                         f"station's ({sysid}), got {sys_id}")
        for j, other in enumerate(agents):
            if other.sysid == sys_id:
                raise r.err(f"{name}.sysid", f"system id {sys_id} is also agents[{j}]'s")
        if "conn" not in a:
            raise r.err(f"{name}.conn", "required")
        port = f"agent{aid}"
        conns[port] = conn_of(a, "conn", f"{name}.conn")
        agents.append(AgentEntry(aid, sys_id, port))
    with_agent = {a.id for a in agents}
    for k, nd in enumerate(request.nodes):
        if not nd.fixed and nd.id not in with_agent:
            raise r.err("agents", f"mobile node {nd.id} (nodes[{k}]) has no [[agents]] entry: "
                                  f"every robot runs an agent")
    if "forward" in g:
        conns[FORWARD] = conn_of(g, "forward", "gcs.forward")
        kw["forward_port"] = FORWARD
    cfg = GcsConfig(request, tuple(agents), **kw)
    try:
        GroundStation(cfg)      # the core's own checks (flows, ids); opens nothing
    except ValueError as e:
        raise r.err("<config>", str(e)) from None
    events = _parse_events(r, data["events"], cfg.period_s, base_dir) \
        if "events" in data else None
    return GcsFile(source, cfg, conns, fingerprint, events)


def _parse_events(r: Reader, raw: Any, period_s: float, base_dir: Path | None) -> EventsPlan:
    """``[events]``: a schedule file (as ``mavswarm events --schedule`` reads it) and when."""
    # (imported here: groundstation.events imports this module)
    from .events import EventsError, read_schedule

    e = r.keys(raw, "events", EVENT_KEYS)
    path = _config_file(r, "events.schedule", e.get("schedule"), "a schedule file name",
                        base_dir)
    try:
        schedule = read_schedule(path, period_s)
    except EventsError as err:
        raise r.err("events.schedule", str(err)) from None
    if "mission_start_unix" not in e:
        raise r.err("events.mission_start_unix", "required: period 0's start (Unix time), as "
                                                 "in the agents' [timing]")
    start = r.number(e, "mission_start_unix", "events.mission_start_unix", positive=True)
    lead = r.number(e, "lead_s", "events.lead_s", 3.0, positive=True)
    if lead >= 8 * period_s:
        raise r.err("events.lead_s", f"expected less than 8 periods ({8 * period_s:g} s)")
    periods = r.integer(e, "periods", "events.periods", lo=1) if "periods" in e else None
    return EventsPlan(schedule, path.name, start, lead,
                      r.integer(e, "repeats", "events.repeats", 3, lo=1),
                      r.number(e, "repeat_gap_s", "events.repeat_gap_s", 0.5, positive=True),
                      periods)


def gcs_document(cfg: GcsConfig, conns: Mapping[str, str], key_file: str | None = None,
                 events: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The TOML document (a dict for ``tomli_w``) that :func:`parse_gcs_config` reads back as
    ``cfg``: the inverse of the reader, for ``mavswarm configs``.

    ``conns``: each agent port's connection string (``agent<id>``), ``key_file``: where the
    signing key is (relative to the file), ``events``: the ``[events]`` table, if any.  Raises
    ValueError for what no file can hold (a key without a key file, the station's
    ``charge_solve_time``, which only a virtual clock uses)."""
    req, st = cfg.request, cfg.request.settings
    if (cfg.signing_key is None) != (key_file is None):
        raise ValueError("a signing key goes with a key file, and only with one")
    if cfg.charge_solve_time or cfg.compid != GcsConfig.compid:
        raise ValueError("charge_solve_time and compid are not configuration keys")
    ch = req.channel
    channel: dict[str, Any] = {"K": ch.K, "interference": ch.interference}
    bands = [{"c1_db": b.c1_db, "c2_db_per_m": b.c2_db_per_m, "noise_w": b.noise_w}
             for b in ch.bands]
    if len(bands) == 1:
        channel.update(bands[0])
    else:
        channel["bands"] = bands
    if ch.interference_scale != 1.0:
        channel["interference_scale"] = ch.interference_scale
    planner: dict[str, Any] = {}
    for f in fields(st):
        v = getattr(st, f.name)
        if v is None or (f.name == "min_gain_db" and not math.isfinite(v)):
            continue      # the reader's default
        if f.name == "links":
            v = [list(lk) for lk in v]
        elif f.name == "node_p_min_w":
            v = {str(i): w for i, w in v}
        planner[f.name] = v
    doc: dict[str, Any] = {
        "channel": channel, "planner": planner,
        "nodes": [{"id": nd.id, "position": [float(nd.position[0]), float(nd.position[1])],
                   "fixed": nd.fixed, "p_max": nd.p_max} for nd in req.nodes],
        "flows": [{"dest": fl.dest, "demand": {str(i): a for i, a in fl.demand.items()}}
                  for fl in req.flows]}
    g: dict[str, Any] = {"period_s": cfg.period_s, "board": cfg.board, "retry_s": cfg.retry_s,
                         "wait_s": cfg.wait_s, "heartbeat_timeout_s": cfg.heartbeat_timeout_s,
                         "sysid": cfg.sysid}
    if cfg.min_level_dbm is not None:
        g["min_level_dbm"] = cfg.min_level_dbm
    if key_file is not None:
        g["key_file"] = key_file
    if cfg.forward_port is not None:
        g["forward"] = conns[cfg.forward_port]
    doc["gcs"] = g
    if events is not None:
        doc["events"] = dict(events)
    doc["agents"] = [{"id": a.id, "sysid": a.sysid, "conn": conns[a.port]} for a in cfg.agents]
    return doc


def load_gcs_config(path: str | Path) -> GcsFile:
    """Read and check a ground-station configuration file."""
    path = Path(path)
    return parse_gcs_config(read_toml(path), str(path), path.resolve().parent)


# ---- ports -----------------------------------------------------------------------------------
@contextlib.contextmanager
def _open_timeout(seconds: float) -> Iterator[None]:
    # pymavlink connects TCP with a blocking socket and no timeout: a dead host would stall
    # the loop for minutes.  Sockets created meanwhile get this timeout (pymavlink makes them
    # non-blocking once connected).
    before = socket.getdefaulttimeout()
    socket.setdefaulttimeout(seconds)
    try:
        yield
    finally:
        socket.setdefaulttimeout(before)


class Endpoint:
    """One port of the station on a pymavlink connection, used as a byte pipe."""

    def __init__(self, name: str, conn: str, sysid: int, compid: int) -> None:
        self.name = name
        self.conn_str = conn
        self.kind, self._device, self._kw = parse_conn(conn)
        self._ids = {"source_system": sysid, "source_component": compid}
        self.conn: Any = None
        self.next_open = 0.0
        self.failing = False          # in a streak of failures (logged once)
        self.last_error: str | None = None
        self.errors = self.opened = self.bytes_in = self.bytes_out = self.dropped = 0

    @property
    def is_open(self) -> bool:
        return self.conn is not None

    def open(self) -> None:
        """Open the connection; raises (OSError, ValueError, pyserial's errors) on failure."""
        with _open_timeout(OPEN_TIMEOUT_S):
            self.conn = mavutil.mavlink_connection(self._device, retries=0, **self._kw,
                                                   **self._ids)
        self.opened += 1

    def fileno(self) -> int:
        """The descriptor to watch (a tcpin port's changes when a client is accepted)."""
        return self.conn.fd

    def read(self) -> bytes:
        """What is readable now; ConnectionError when a stream was closed by its peer."""
        c = self.conn
        if self.kind == "udp":
            chunks = []
            for _ in range(MAX_DATAGRAMS):
                data = c.recv()
                if not data:
                    break
                chunks.append(bytes(data))
            out = b"".join(chunks)
        elif self.kind == "tcp":
            # the socket itself: pymavlink's recv cannot tell "closed" from "nothing yet"
            try:
                out = c.port.recv(READ_SIZE)
            except BlockingIOError:
                return b""
            if not out:
                raise ConnectionError("closed by the peer")
        else:
            accepting = self.kind == "tcpin" and c.port is None
            out = bytes(c.recv(READ_SIZE) or b"")
            # readable and empty: the peer (tcpin) or the device (serial) is gone
            if not out and not accepting:
                raise ConnectionError("closed by the peer" if self.kind == "tcpin"
                                      else "no data from a readable device")
        self.bytes_in += len(out)
        return out

    def write(self, data: bytes) -> None:
        """Send bytes; counted as dropped while a udpin/tcpin port has no peer yet (pymavlink
        drops them)."""
        c = self.conn
        if (getattr(c, "udp_server", False) and not c.clients) or \
                (self.kind == "tcpin" and c.port is None):
            self.dropped += len(data)
            return
        c.write(data)
        self.bytes_out += len(data)

    def close(self) -> None:
        """Close the connection (never raises)."""
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

    def local_address(self) -> str | None:
        """``host:port`` of the socket, or the serial device."""
        if self.kind == "serial":
            return self._device
        sock = getattr(self.conn, "listen", None) or getattr(self.conn, "port", None)
        try:
            host, port = sock.getsockname()[:2]
        except (AttributeError, OSError):
            return None
        return f"{host}:{port}"

    def describe(self) -> dict[str, Any]:
        """The port's row in status.json."""
        return {"conn": self.conn_str, "open": self.is_open, "local": self.local_address()
                if self.is_open else None, "opened": self.opened, "errors": self.errors,
                "last_error": self.last_error, "bytes_in": self.bytes_in,
                "bytes_out": self.bytes_out, "dropped_bytes": self.dropped}


# ---- the runtime -----------------------------------------------------------------------------
class GcsRuntime:
    """The ground station on real connections; :meth:`serve` runs it until stopped."""

    def __init__(self, gf: GcsFile, out: str | Path, view: bool = False,
                 duration_s: float | None = None, clock: str | None = None) -> None:
        self.gf = gf
        self.out = Path(out)
        self.view = view
        self.duration_s = duration_s
        self.t0 = time.monotonic()
        self.epoch = time.time() - self.t0
        #: the core's clock: the host's monotonic time, or with ``clock`` the clock source's
        #: boot time followed at its rate (``onboard.clock``), as a fixed agent follows it
        self.clock = FollowClock()
        cfg = gf.config
        # the core and its files; tlogs are stamped in this computer's Unix time (as the
        # agents' are), whatever rate the core's clock runs at
        self.station = StationFiles(cfg, self.out, self.epoch, unix_of=self.unix_of)
        self.gs = self.station.gs
        self.ports = {name: Endpoint(name, conn, cfg.sysid, cfg.compid)
                      for name, conn in gf.conns.items()}
        #: the clock source: its own port, parsed here, never handed to the core
        self.clock_port: MavPort | None = None
        self.clock_source = ClockSource(self.clock, mavlink2.MAV_TYPE_GCS)
        self._next_keepalive = -math.inf
        #: the swarm's Unix time minus the core's clock (SYSTEM_TIME's time_unix_usec against
        #: its boot time); None until the clock source gave a Unix time
        self.unix_offset: float | None = None
        if clock is not None:
            if CLOCK in self.ports:
                raise ValueError(f"port name {CLOCK!r} is taken")
            self.ports[CLOCK] = Endpoint(CLOCK, clock, cfg.sysid, cfg.compid)
            self.clock_port = MavPort(cfg.sysid, cfg.compid, epoch_s=self.epoch)
        self.announcer: Any = None
        if gf.events is not None:
            from .events import EventSource

            ev = gf.events
            self.announcer = EventSource(ev.mission_start_unix, cfg.period_s, ev.schedule,
                                         source=ev.source, lead_s=ev.lead_s,
                                         repeats=ev.repeats, repeat_gap_s=ev.repeat_gap_s,
                                         periods=ev.periods)
        self.events: list[dict[str, Any]] = []
        # an earlier run in this directory (a restart after a kill or a crash): its events
        # stay in front of this run's, and the core takes up its records, plan and clock
        self.previous_events: list[Any] = []
        self.resumed: dict[str, Any] | None = None
        self._aside: list[str] = []
        if _has_earlier_outputs(self.out):
            self.previous_events, aside = read_rows(self.out / EVENTS_FILE)
            if aside is not None:
                self._aside.append(aside.name)
            self.resumed = self.station.resume()
        self.stop_reason: str | None = None
        self._events_written = -1
        self._alive: dict[int, bool | None] = dict.fromkeys(self.gs.tracks)
        self._records_seen = 0
        self._write_failed = False

    # ---- the clock -------------------------------------------------------------------------
    def now(self, mono: float | None = None) -> float:
        """The core's time (see :attr:`clock`) at host monotonic time ``mono`` (default now)."""
        return self.clock.now(time.monotonic() if mono is None else mono)

    def unix_of(self, t: float) -> float:
        """This computer's Unix time when the core's clock read ``t``."""
        return self.epoch + self.clock.mono_at(t)

    def swarm_unix(self, now: float) -> float | None:
        """The swarm's Unix time (the agents' period clock) at core time ``now``: the clock
        source's, once it sent one; without a clock source this computer's."""
        if self.clock_port is None:
            return self.unix_of(now)
        return None if self.unix_offset is None else now + self.unix_offset

    def _on_clock(self, data: bytes, mono: float) -> None:
        assert self.clock_port is not None
        now = self.now(mono)
        for m in self.clock_port.feed(data, now):
            got = self.clock_source.read(m, mono)
            if got is not None and got[0] == "source":
                self.event(now, "clock_source", f"system {got[1]}")
            elif got is not None:
                self.unix_offset = got[1] - self.now(mono)

    def _clock_keepalive(self, now: float) -> None:
        """Heartbeat to the clock source, and ask it for SYSTEM_TIME until it comes."""
        cp, p = self.clock_port, self.ports.get(CLOCK)
        if cp is None or p is None or not p.is_open or now < self._next_keepalive:
            return
        self._next_keepalive = now + 1.0
        for m in self.clock_source.keepalive(now):
            cp.send(m, now)
        try:
            p.write(cp.take())
        except Exception as e:   # as for any port: logged, reopened
            self._failed(p, e, now)

    def _announce(self, now: float) -> None:
        """The events due (``[events]``), to every agent port, through the core's links (so
        they are signed and tlogged like the rest)."""
        if self.announcer is None:
            return
        unix = self.swarm_unix(now)
        if unix is None:
            return        # no swarm time yet: nothing can be timed against the periods
        for ev in self.announcer.poll(unix):
            for link in self.gs.links.values():
                link.send(ev.to_tunnel(), now)

    # ---- events and outputs ----------------------------------------------------------------
    def event(self, now: float, kind: str, detail: str = "") -> None:
        """Record an event (events.json, status view)."""
        self.events.append({"t_unix": round(time.time(), 3), "t": round(now - self.t0, 3),
                            "kind": kind, "detail": detail})

    def status(self) -> dict[str, Any]:
        """status.json: :meth:`GroundStation.status` plus state names, the last projection's
        solve time and iterations, the ports and the latest events."""
        st = self.gs.status()
        for a in st["agents"].values():
            a["state"] = state_name(a["custom_mode"])
        rec = self.gs.records[-1] if self.gs.records else None
        st["projection"] = None if rec is None else {k: rec[k] for k in PROJECTION_KEYS}
        st.update(t_unix=time.time(), uptime_s=time.monotonic() - self.t0,
                  clock=None if self.clock_port is None else {
                      "conn": self.ports[CLOCK].conn_str, "rate": round(self.clock.rate, 4),
                      "samples": self.clock.samples, "reboots": self.clock.reboots,
                      "unix_offset": self.unix_offset},
                  announced=None if self.announcer is None else sum(
                      bool(a.sent) for a in self.announcer.events.values()),
                  config=self.gf.source, pid=os.getpid(),
                  ports={n: p.describe() for n, p in self.ports.items()},
                  events=self.events[-EVENTS_SHOWN:], resumed=self.resumed)
        return st

    def describe(self) -> dict[str, Any]:
        """gcs.json: where everything is."""
        cfg = self.gf.config
        return {"config": self.gf.source, "pid": os.getpid(), "sysid": cfg.sysid,
                "compid": cfg.compid, "signing_key_fingerprint": self.gf.key_fingerprint,
                "agents": {str(a.id): {"sysid": a.sysid, "port": a.port} for a in cfg.agents},
                "ports": {n: {"conn": p.conn_str, "local": p.local_address()}
                          for n, p in self.ports.items()}}

    def write_outputs(self) -> None:
        """status.json, events.json (when changed), the core's metrics, flushed tlogs."""
        self.station.flush()
        try:
            write_json_atomic(self.out / "status.json", self.status())
            if len(self.events) != self._events_written:
                write_json_atomic(self.out / EVENTS_FILE, self.previous_events + self.events)
                self._events_written = len(self.events)
            if self.announcer is not None:
                write_json_atomic(self.out / ANNOUNCED_FILE, self.announcer.record())
            self._write_failed = False
        except (OSError, ValueError) as e:
            if not self._write_failed:     # once per streak: a full disk must not flood
                log.error("run directory %s: %s", self.out, e)
            self._write_failed = True

    def _note_resumed(self, now: float) -> str | None:
        """Events (and a log line) for what was taken up from an earlier run; the
        ``resumed`` event's text, None if there was nothing to take up."""
        r = self.resumed
        names = self._aside + ([] if r is None else r["moved_aside"])
        for name in names:
            self.event(now, "unreadable", f"kept aside as {name}")
        if r is None or (r["period"] is None and not r["records"] and not self.previous_events):
            return None
        skipped = "".join(f"; plan of period {s['period']} not taken: {s['reason']}"
                          for s in r["plans_skipped"][:3])
        since = "no period projected yet" if r["period"] is None else \
            f"plan of period {r['in_force_period']} in force"
        detail = (f"resumed from period {r['period']}: {since}, {r['records']} record(s) and "
                  f"{len(self.previous_events)} event(s) of the earlier run kept{skipped}")
        self.event(now, "resumed", detail)
        log.info("%s", detail)
        return detail

    def _watch(self, now: float) -> None:
        """Agents heard, lost and back; new projections."""
        timeout = self.gf.config.heartbeat_timeout_s
        for i, tr in self.gs.tracks.items():
            alive = tr.alive(now, timeout)
            was = self._alive[i]          # None: never heard
            if was is None:
                if alive:
                    self._alive[i] = True
                    self.event(now, "agent_heard", f"agent {i} (system {tr.entry.sysid})")
                    log.info("agent %d heard on %s", i, tr.entry.port)
            elif alive != was:
                self._alive[i] = alive
                if alive:
                    self.event(now, "agent_back", f"agent {i}")
                    log.warning("agent %d is back", i)
                else:
                    self.event(now, "agent_lost", f"agent {i}: no HEARTBEAT for {timeout:g} s")
                    log.warning("agent %d lost: no HEARTBEAT for %g s", i, timeout)
        records = self.gs.records
        while self._records_seen < len(records):
            rec = records[self._records_seen]
            self._records_seen += 1
            if not (rec["feasible"] and rec["snapped_feasible"]):
                # the core logs the reason; the event keeps it in the run directory
                unmet = ", ".join(f"node {u['node']} to {u['dest']}: {u['rate']:.3g}"
                                  for u in rec["unmet"])
                self.event(now, "infeasible", f"period {rec['period']}: planner feasible "
                           f"{rec['feasible']}, snapped {rec['snapped_feasible']}"
                           + (f", unmet {unmet}" if unmet else ""))
            if not self.view:
                print(projection_line(rec), flush=True)

    # ---- ports -----------------------------------------------------------------------------
    def _open(self, p: Endpoint, now: float) -> None:
        try:
            p.open()
        except Exception as e:   # any failure to open is retried, the loop goes on
            self._failed(p, e, now)
            return
        if p.failing:
            p.failing = False
            self.event(now, "port_reopened", p.name)
            log.warning("port %s (%s) open again", p.name, p.conn_str)

    def _failed(self, p: Endpoint, e: BaseException, now: float) -> None:
        p.close()
        p.errors += 1
        p.last_error = f"{type(e).__name__}: {e}"
        p.next_open = now + REOPEN_S
        if not p.failing:
            p.failing = True
            self.event(now, "port_failed", f"{p.name} ({p.conn_str}): {p.last_error}")
            log.warning("port %s (%s) failed: %s; retrying every %g s", p.name, p.conn_str,
                        p.last_error, REOPEN_S)

    def _send(self, out: dict[str, bytes], now: float) -> None:
        for name, data in out.items():
            p = self.ports.get(name)
            if p is None or not p.is_open:
                if p is not None:
                    p.dropped += len(data)
                continue
            try:
                p.write(data)
            except Exception as e:   # as for reads: logged, reopened
                self._failed(p, e, now)

    def _wait(self, timeout: float) -> list[Endpoint]:
        """The open ports readable within ``timeout`` seconds."""
        fds: dict[int, Endpoint] = {}
        for p in self.ports.values():
            if p.is_open:
                try:
                    fds[p.fileno()] = p
                except Exception as e:
                    self._failed(p, e, self.now())
        if not fds:
            time.sleep(timeout)
            return []
        try:
            ready, _, _ = select.select(list(fds), [], [], timeout)
        except (OSError, ValueError):
            # one descriptor went bad under pymavlink: find it and fail just that port
            for fd, p in fds.items():
                try:
                    select.select([fd], [], [], 0)
                except (OSError, ValueError) as e:
                    self._failed(p, e, self.now())
            return []
        return [fds[fd] for fd in ready]

    # ---- main loop -------------------------------------------------------------------------
    def _step(self, now: float) -> None:
        for p in self.ports.values():
            if not p.is_open and now >= p.next_open:
                self._open(p, now)
        self._clock_keepalive(now)
        self._announce(now)
        self._send(self.station.run(now), now)
        self._watch(now)

    def _loop(self, refresh: Any = None) -> None:
        # (--duration, outputs and the view are in host seconds; the core runs on self.now)
        end = math.inf if self.duration_s is None else self.t0 + self.duration_s
        next_output = next_view = 0.0
        while self.stop_reason is None:
            mono = time.monotonic()
            if mono >= end:
                self.stop_reason = "duration"
                break
            self._step(self.now(mono))
            if mono >= next_output:
                next_output = mono + OUTPUT_S
                self.write_outputs()
            if refresh is not None and mono >= next_view:
                next_view = mono + VIEW_S
                refresh(render_status(self.status()))
            # the core's deadline is on its clock: the host time it takes to get there
            due = self.clock.mono_at(self.gs.deadline()) - time.monotonic()
            timeout = max(0.0, min(due, MAX_SLEEP_S, end - mono))
            ready = self._wait(timeout)
            mono = time.monotonic()
            for p in ready:
                try:
                    data = p.read()
                except Exception as e:   # a failing port is logged and reopened
                    self._failed(p, e, self.now(mono))
                    continue
                if not data:
                    continue
                if p.name == CLOCK and self.clock_port is not None:
                    self._on_clock(data, mono)
                else:
                    self.gs.deliver(p.name, data, self.now(mono))

    def serve(self) -> int:
        """Open the ports, run until SIGINT/SIGTERM or the duration, close; exit status."""
        installed: dict[int, Any] = {}

        def on_signal(sig: int, _frame: Any) -> None:
            self.stop_reason = signal.Signals(sig).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):     # not the main thread: no handlers
                installed[sig] = signal.signal(sig, on_signal)
        try:
            now = self.now()
            self.event(now, "started", self.gf.source)
            resumed = self._note_resumed(now)
            for p in self.ports.values():
                self._open(p, now)
            with contextlib.suppress(OSError):
                write_json_atomic(self.out / "gcs.json", self.describe())
            cfg = self.gf.config
            signed = "signed" if cfg.signing_key is not None else "unsigned"
            print(f"mavswarm gcs: {len(cfg.agents)} agent port(s), {signed}, forward "
                  f"{self.gf.conns.get(FORWARD, 'off')}, clock "
                  f"{self.ports[CLOCK].conn_str if CLOCK in self.ports else 'this computer'}"
                  + (f", {len(self.announcer.events)} events to announce"
                     if self.announcer is not None else "")
                  + f"; run directory {self.out}", flush=True)
            if resumed is not None:
                print(f"mavswarm gcs: {resumed}", flush=True)
            if self.view:
                self._loop_live()
            else:
                self._loop()
        finally:
            for sig, old in installed.items():
                signal.signal(sig, old)
            self.close()
        return 0

    def _loop_live(self) -> None:
        from rich.live import Live

        stderr = sys.stderr
        with Live(render_status(self.status()), refresh_per_second=1 / VIEW_S) as live:
            # Live redirects sys.stderr above the view; the log handlers hold the old stream
            moved = [h for h in logging.getLogger().handlers
                     if isinstance(h, logging.StreamHandler) and h.stream is stderr
                     and sys.stderr is not stderr]
            for h in moved:
                h.setStream(sys.stderr)
            try:
                self._loop(live.update)
            finally:
                for h in moved:
                    h.setStream(stderr)

    def close(self) -> None:
        """Close the ports, flush and close the core's files, write the last outputs."""
        now = self.now()
        self.event(now, "stopped", self.stop_reason or "error")
        for p in self.ports.values():
            p.close()
        self.write_outputs()
        self.station.close()
        if self.stop_reason not in (None, "duration"):
            log.info("stopped by %s", self.stop_reason)


def _has_earlier_outputs(out: Path) -> bool:
    """The run directory holds what a station wrote."""
    if not out.is_dir():
        return False
    return any(f.name in (METRICS_FILE, EVENTS_FILE, "status.json")
               or PLAN_FILE.fullmatch(f.name) or f.name.endswith(".tlog")
               for f in out.iterdir())


# ---- the live view (pure functions of the status dict) ---------------------------------------
def state_name(custom_mode: int | None) -> str | None:
    """The agent state a HEARTBEAT's ``custom_mode`` names (None if unknown)."""
    if custom_mode is None or not 0 <= custom_mode < len(STATE_NAMES):
        return None
    return STATE_NAMES[custom_mode]


def _mav_result(result: int) -> str:
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_").lower() if entry else str(result)


def _xy(e: Any, n: Any) -> str:
    return "-" if e is None or n is None else f"{e:.1f}, {n:.1f}"


def _num(v: Any, fmt: str = ".3f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def _dash(v: Any) -> Any:
    return "-" if v is None else v


def _yes(v: Any) -> Text:
    return Text("-") if v is None else Text("yes", "green") if v else Text("NO", "bold red")


def projection_line(rec: Mapping[str, Any]) -> str:
    """The log line of one projection record (``--no-status``)."""
    flows = "; ".join(f"flow to {f['dest']}: {f['planned_in']:.3g} of {f['demand']:.3g}"
                      for f in rec["flows"])
    ok = "feasible" if rec["feasible"] and rec["snapped_feasible"] else \
        f"INFEASIBLE (planner {rec['feasible']}, snapped {rec['snapped_feasible']})"
    return (f"period {rec['period']}: {ok}, reported {rec['agents_reported']}, lost "
            f"{rec['agents_lost']}, solve {rec['solve_s']:.3f} s, {rec['iterations']} "
            f"iterations; {flows}")


def render_status(st: Mapping[str, Any]) -> RenderableType:
    """The live view of a status dict (:meth:`GcsRuntime.status`, or its JSON as read back)."""
    now = st.get("t")
    agents = Table(title="agents", title_justify="left")
    for col in ("id", "sys", "link", "state", "x E,N (m)", "x_hat E,N (m)", "k", "ack"):
        agents.add_column(col, no_wrap=True)
    for key, a in sorted(st.get("agents", {}).items(), key=lambda kv: int(kv[0])):
        hb = a.get("last_heartbeat_t")
        if a.get("alive"):
            link = Text(f"alive ({now - hb:.1f} s)" if now is not None and hb is not None
                        else "alive", "green")
        elif hb is None:
            link = Text("never heard", "dim")
        else:
            link = Text(f"LOST ({now - hb:.0f} s)" if now is not None else "LOST", "bold red")
        mode = a.get("custom_mode")
        name = a.get("state") or state_name(mode)
        state = "-" if mode is None else f"{mode} {name}" if name else str(mode)
        x = a.get("xhat") or {}
        ack = a.get("ack")
        ack_s = "-" if not ack else f"k={ack['period']} {_mav_result(int(ack['result']))}"
        agents.add_row(Text(f"{key}{' (fixed)' if a.get('fixed') else ''}"),
                       Text(str(a.get("sysid", "-"))), link, Text(state),
                       Text(_xy(x.get("east"), x.get("north"))),
                       Text(_xy(x.get("east_hat"), x.get("north_hat"))),
                       Text(str(x.get("period", "-"))), Text(ack_s))

    plan = st.get("plan")
    proj = st.get("projection") or {}
    last = Table(title="last projection", title_justify="left")
    for col in ("k", "feasible", "snapped", "solve", "iter", "reported", "lost", "ack lat.",
                "in force"):
        last.add_column(col, no_wrap=True)
    if plan is None and not proj:
        last.add_row(Text("none yet", "dim"), *(Text("-") for _ in range(8)))
    else:
        src = {**(plan or {}), **proj}
        last.add_row(Text(str(src.get("period"))), _yes(src.get("feasible")),
                     _yes(src.get("snapped_feasible")), Text(_num(src.get("solve_s"),
                                                                  unit=" s")),
                     Text(str(src.get("iterations", "-"))),
                     Text(str(src.get("agents_reported", "-"))),
                     Text(str(src.get("agents_lost", "-"))),
                     Text(_num(src.get("ack_latency_s"), unit=" s")),
                     Text(str(_dash(st.get("in_force_period")))))

    flows = Table(title="flows", title_justify="left")
    for col in ("to", "demanded", "planned"):
        flows.add_column(col)
    for f in (plan or {}).get("flows", []):
        short = f["planned_in"] < f["demand"] * (1 - 1e-6)
        flows.add_row(Text(str(f["dest"])), Text(f"{f['demand']:.3g}"),
                      Text(f"{f['planned_in']:.3g}", "red" if short else "green"))

    parts: list[RenderableType] = [agents, last, flows]
    ports = st.get("ports") or {}
    if ports:
        pt = Table(title="ports", title_justify="left")
        for col in ("port", "conn", "open", "in (B)", "out (B)", "errors"):
            pt.add_column(col)
        for name, p in ports.items():
            pt.add_row(Text(name), Text(p["conn"]), _yes(p["open"]), Text(str(p["bytes_in"])),
                       Text(str(p["bytes_out"])),
                       Text(str(p["errors"]), "red" if p["errors"] else ""))
        parts.append(pt)
    resumed = st.get("resumed") or {}
    if resumed.get("period") is not None:
        parts.append(Text(f"resumed from period {resumed['period']} (plan of period "
                          f"{_dash(resumed.get('in_force_period'))} in force)", "dim"))
    events = st.get("events") or []
    if events:
        parts.append(Text("\n".join(f"{e['t']:9.1f} s  {e['kind']}: {e['detail']}"
                                    for e in events), "dim"))
    return Group(*parts)


def run_cli(args: Any) -> int:
    """``mavswarm gcs``: returns the exit status."""
    try:
        gf = load_gcs_config(args.config)
    except ConfigError as e:
        print(f"mavswarm gcs: {e}", file=sys.stderr)
        return 2
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"mavswarm gcs: --duration: expected a positive number of seconds, got "
              f"{args.duration}", file=sys.stderr)
        return 2
    view = sys.stdout.isatty() if args.status is None else args.status
    try:
        rt = GcsRuntime(gf, args.out, view=view, duration_s=args.duration,
                        clock=getattr(args, "clock", None))
    except OSError as e:
        print(f"mavswarm gcs: run directory {args.out}: {e.strerror or e}", file=sys.stderr)
        return 2
    return rt.serve()


__all__ = ["METRICS_FILE", "STATE_NAMES", "Endpoint", "GcsFile", "GcsRuntime",
           "load_gcs_config", "parse_conn", "parse_gcs_config", "projection_line",
           "read_key_file", "render_status", "run_cli", "state_name"]
