"""Sockets and clocks of the real-time harness (``sitl.harness``): asyncio, loopback, no protocol.

* :class:`Clock` maps the event loop's monotonic clock to the harness's virtual time (seconds
  since start, running ``speedup`` times wall time) and to Unix time for tlog stamps.  Virtual
  time never runs backwards, even when a timer fires a little early.
* :class:`Timer` keeps one pending ``loop.call_at`` for a sans-IO core's ``next_deadline()``.
* :class:`ServedPort` is one MAVLink port the harness serves to an outside client:
  ``TcpPort`` accepts one client at a time (a second connection is closed at once, as an
  ArduPilot SITL TCP serial port serves a single client) and takes the next one after the first
  leaves; ``UdpPort`` replies to the address that last sent to it, as ArduPilot's UDP ports do,
  and sends nothing before anyone has.  Each port records both directions in its own ``.tlog``
  (frames split by pymavlink's parser, stamped with Unix time, file opened on the first frame).
* :func:`probe_tcp_port` and :func:`held_by` say whether a port can be taken and, if not, which
  process holds it (from ``/proc``, best effort).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import os
import socket
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.tlog import TlogWriter

log = logging.getLogger("mavswarm.harness")

#: Largest UDP datagram the harness sends.  MAVSDK and ArduPilot read datagrams into buffers of
#: about 2 KB, so frames are packed into datagrams no larger than an Ethernet MTU's payload.
UDP_DATAGRAM_MAX = 1400
#: A TCP client that stops reading loses output beyond this much buffered data, as bytes written
#: to a full serial port are lost on a real autopilot.
TCP_WRITE_BUFFER_MAX = 256 * 1024
#: A timer that fires this early (wall seconds) counts as on time: asyncio may run a callback up
#: to its clock resolution before the requested time.
_EARLY_FIRE_S = 0.005


class PortInUseError(OSError):
    """A port the harness needs is taken; the message names it and the option that moves it."""


#: /proc/net files per socket kind; TCP state 0A is LISTEN.
_PROC_NET = {"tcp": ("tcp", "tcp6"), "udp": ("udp", "udp6")}
_TCP_LISTEN = "0A"


def _socket_inodes(port: int, kind: str, proc: Path) -> list[str]:
    """Inodes of the sockets bound to local ``port``; for TCP the listeners, else any."""
    listening: list[str] = []
    other: list[str] = []
    for name in _PROC_NET[kind]:
        try:
            lines = (proc / "net" / name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) < 10 or f[9] == "0":  # inode 0: TIME_WAIT, owned by no process
                continue
            try:
                local_port = int(f[1].rsplit(":", 1)[1], 16)
            except (IndexError, ValueError):
                continue
            if local_port == port:
                (listening if kind == "tcp" and f[3] == _TCP_LISTEN else other).append(f[9])
    # a TCP port is held by its listener; a bound or connected socket only if none listens
    return listening or other


def port_holder(port: int, kind: str = "tcp", *, proc: str | os.PathLike[str] = "/proc"
                ) -> str | None:
    """``"process PID (comm)"`` of whoever holds local ``port`` (``kind`` tcp or udp).

    Read from ``/proc/net`` (the socket's inode) and ``/proc/*/fd`` (who has that inode open);
    None if that cannot be told: no such socket, ``/proc`` unreadable, or the holder is another
    user's process (its fds are not ours to list).
    """
    root = Path(proc)
    inodes = {f"socket:[{i}]" for i in _socket_inodes(port, kind, root)}
    if not inodes:
        return None
    holders: list[str] = []
    try:
        pids = sorted((d for d in os.listdir(root) if d.isdigit()), key=int)
    except OSError:
        return None
    for pid in pids:
        fd_dir = root / pid / "fd"
        try:
            fds = os.listdir(fd_dir)
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(fd_dir / fd)
            except OSError:
                continue
            if target in inodes:
                try:
                    comm = (root / pid / "comm").read_text().strip()
                except OSError:
                    comm = "?"
                holders.append(f"process {pid} ({comm})")
                break
        if len(holders) == 3:  # a forked server shares its socket; a few names are enough
            break
    return ", ".join(holders) or None


def held_by(port: int, kind: str = "tcp") -> str:
    """``"held by process PID (comm)"``, or ``"held by an unknown process"``: for messages."""
    return f"held by {port_holder(port, kind) or 'an unknown process'}"


def probe_tcp_port(host: str, port: int) -> None:
    """Bind ``host:port`` and let go; OSError (EADDRINUSE if taken) when that fails.

    With SO_REUSEADDR, as the harness's and SITL's own listeners set it: a port whose last
    owner stopped, its connections left in TIME_WAIT, is free to them, so it is free here.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))


class Clock:
    """Virtual time (s since start, ``speedup`` x wall) on an event loop's monotonic clock."""

    def __init__(self, loop: asyncio.AbstractEventLoop, speedup: float = 1.0) -> None:
        if not speedup > 0:
            raise ValueError(f"speedup must be positive, got {speedup}")
        self.loop = loop
        self.speedup = float(speedup)
        self.t0 = loop.time()
        self.unix0 = time.time()
        self._last = 0.0

    def now(self) -> float:
        """Current virtual time; never less than any value returned before."""
        t = (self.loop.time() - self.t0) * self.speedup
        if t > self._last:
            self._last = t
        return self._last

    def now_at_least(self, t: float) -> float:
        """Virtual time for a timer due at ``t``: ``t`` itself if it fired only a little early."""
        now = self.now()
        if now < t <= now + _EARLY_FIRE_S * self.speedup:
            self._last = t
            return t
        return now

    def loop_time_at(self, t: float) -> float:
        """Loop time at which virtual time reaches ``t``."""
        return self.t0 + t / self.speedup

    def unix(self) -> float:
        """Unix time now (wall clock; the tlog stamp)."""
        return self.unix0 + (self.loop.time() - self.t0)


class Timer:
    """One pending call of ``fn(now)`` at a core's next deadline (virtual time)."""

    __slots__ = ("_clock", "_fn", "_handle", "_when")

    def __init__(self, clock: Clock, fn: Callable[[float], None]) -> None:
        self._clock = clock
        self._fn = fn
        self._handle: asyncio.TimerHandle | None = None
        self._when = math.inf

    def set(self, deadline: float | None) -> None:
        """Call ``fn`` at virtual time ``deadline`` (``None``/inf: never); replaces the last."""
        if deadline is None or deadline == math.inf:
            self.cancel()
            return
        if self._handle is not None:
            if deadline == self._when:
                return
            self._handle.cancel()
        self._when = deadline
        self._handle = self._clock.loop.call_at(self._clock.loop_time_at(deadline), self._fire)

    def cancel(self) -> None:
        """Drop the pending call, if any."""
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
        self._when = math.inf

    def _fire(self) -> None:
        when = self._when
        self._handle = None
        self._when = math.inf
        try:
            self._fn(self._clock.now_at_least(when))
        except Exception:  # one core's failure must not stop the others
            log.exception("timer callback failed")


class FrameTap:
    """Splits one direction of a byte stream into MAVLink frames and records them in a tlog."""

    __slots__ = ("_mav", "frames", "sink")

    def __init__(self, sink: Callable[[bytes], None] | None) -> None:
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self.sink = sink
        self.frames = 0

    def feed(self, data: bytes) -> list[Any]:
        """Parse ``data``; record complete frames; return the parsed messages."""
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # a frame pymavlink cannot even flag as bad: skip it
            return []
        good = [m for m in msgs if m.get_type() != "BAD_DATA"]
        if self.sink is not None:
            for m in good:
                self.sink(bytes(m.get_msgbuf()))
        self.frames += len(good)
        return good


class LazyTlog:
    """A tlog opened on its first frame (a run with many idle ports keeps few files open)."""

    def __init__(self, path: Path, clock: Clock) -> None:
        self.path = path
        self._clock = clock
        self._w: TlogWriter | None = None

    def write(self, frame: bytes) -> None:
        """Record ``frame`` at the current Unix time."""
        if self._w is None:
            self._w = TlogWriter(self.path, epoch_s=0.0)
        self._w.write_frame(frame, self._clock.unix())

    @property
    def frames(self) -> int:
        """Frames written so far."""
        return 0 if self._w is None else self._w.frames

    def flush(self) -> None:
        """Push buffered records to the file."""
        if self._w is not None:
            self._w.flush()

    def close(self) -> None:
        """Flush and close."""
        if self._w is not None:
            self._w.close()


def pack_datagrams(frames: Iterable[bytes], limit: int = UDP_DATAGRAM_MAX) -> list[bytes]:
    """Whole frames packed into datagrams of at most ``limit`` bytes (a bigger frame alone)."""
    out: list[bytes] = []
    cur = bytearray()
    for f in frames:
        if cur and len(cur) + len(f) > limit:
            out.append(bytes(cur))
            cur.clear()
        cur += f
    if cur:
        out.append(bytes(cur))
    return out


class ServedPort:
    """A MAVLink port served to one outside client; subclasses bind TCP or UDP."""

    kind = "?"

    def __init__(self, name: str, host: str, port: int, clock: Clock, tlog: Path | None,
                 on_bytes: Callable[[bytes], None], what: str = "") -> None:
        self.name = name
        self.host = host
        self.requested_port = port
        self.port = port
        self.what = what or name
        self.on_bytes = on_bytes
        self.tlog = LazyTlog(tlog, clock) if tlog is not None else None
        sink = self.tlog.write if self.tlog is not None else None
        self.tap_in = FrameTap(sink)   # client -> harness
        self.tap_out = FrameTap(sink)  # harness -> client
        self.bytes_in = 0
        self.bytes_out = 0
        self.bytes_dropped = 0

    @property
    def connected(self) -> bool:
        """Whether there is a client to send to."""
        raise NotImplementedError

    def url(self) -> str:
        """What a pymavlink user passes to ``mavutil.mavlink_connection``."""
        raise NotImplementedError

    def _received(self, data: bytes) -> None:
        self.bytes_in += len(data)
        if self.tlog is not None:
            self.tap_in.feed(data)
        try:
            self.on_bytes(data)
        except Exception:
            log.exception("%s: input handler failed", self.name)

    def send(self, data: bytes) -> None:
        """Bytes from the harness side to the client (a byte stream: any split is fine)."""
        if not data or not self.connected:
            return
        if self.tlog is not None:
            self.tap_out.feed(data)
        self._write([data])

    def send_frames(self, frames: list[bytes]) -> None:
        """Whole MAVLink frames to the client (UDP packs them into datagrams at frame ends)."""
        if not frames or not self.connected:
            return
        if self.tlog is not None:
            for f in frames:
                self.tlog.write(f)
            self.tap_out.frames += len(frames)
        self._write(pack_datagrams(frames))

    def _write(self, chunks: list[bytes]) -> None:
        raise NotImplementedError

    async def start(self) -> None:
        """Bind and listen; raises :class:`PortInUseError` naming the port if it is taken."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop serving and close the tlog."""
        if self.tlog is not None:
            self.tlog.close()

    def _busy(self, e: OSError) -> OSError:
        if e.errno == errno.EADDRINUSE:
            return PortInUseError(e.errno, f"{self.kind.upper()} port {self.requested_port} "
                                           f"({self.what}) is already in use, "
                                           f"{held_by(self.requested_port, self.kind)}")
        return e


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, owner: TcpPort) -> None:
        self.owner = owner
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.owner._attach(self)

    def data_received(self, data: bytes) -> None:
        if self.owner._client is self:
            self.owner._received(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._detach(self)


class TcpPort(ServedPort):
    """TCP server for one client at a time, like an ArduPilot SITL serial port."""

    kind = "tcp"

    def __init__(self, *args: Any, on_connect: Callable[[], None] | None = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._server: asyncio.base_events.Server | None = None
        self._client: _TcpProtocol | None = None
        self.on_connect = on_connect
        self.clients_served = 0
        self.clients_refused = 0

    @property
    def connected(self) -> bool:
        """Whether a client is connected."""
        return self._client is not None

    def url(self) -> str:
        """``tcp:HOST:PORT``."""
        return f"tcp:{self.host}:{self.port}"

    async def start(self) -> None:
        """Listen on ``host:port`` (port 0: any free port)."""
        loop = asyncio.get_running_loop()
        try:
            # SO_REUSEADDR: the port is free again as soon as the last run's listener closed
            self._server = await loop.create_server(lambda: _TcpProtocol(self), self.host,
                                                    self.requested_port, reuse_address=True)
        except OSError as e:
            raise self._busy(e) from None
        self.port = self._server.sockets[0].getsockname()[1]

    def _attach(self, proto: _TcpProtocol) -> None:
        assert proto.transport is not None
        if self._client is not None:
            # one client per TCP serial port: the newcomer is closed at once
            self.clients_refused += 1
            proto.transport.close()
            return
        self._client = proto
        self.clients_served += 1
        peer = proto.transport.get_extra_info("peername")
        log.info("%s: client %s connected", self.name, peer)
        if self.on_connect is not None:
            self.on_connect()

    def _detach(self, proto: _TcpProtocol) -> None:
        if self._client is proto:
            self._client = None
            log.info("%s: client left", self.name)

    def _write(self, chunks: list[bytes]) -> None:
        c = self._client
        if c is None or c.transport is None or c.transport.is_closing():
            return
        for chunk in chunks:
            if c.transport.get_write_buffer_size() > TCP_WRITE_BUFFER_MAX:
                self.bytes_dropped += len(chunk)
                continue
            c.transport.write(chunk)
            self.bytes_out += len(chunk)

    def close(self) -> None:
        """Close the listening socket and the client."""
        if self._client is not None and self._client.transport is not None:
            self._client.transport.close()
        self._client = None
        if self._server is not None:
            self._server.close()
        super().close()


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpPort) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        o = self.owner
        if not o._peer_fixed:
            o.peer = addr
            o._peer_fixed = o.first_peer
        o._received(data)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable after the client went away: keep serving
        log.debug("%s: %s", self.owner.name, exc)


class UdpPort(ServedPort):
    """UDP server that replies to the address that last sent to it.

    With ``remote`` (host, port) it sends there until someone sends to it, as a PX4 SITL
    MAVLink instance sends to its partner port (14540 + i) before any client has spoken; with
    ``first_peer`` it then answers only that first sender, as PX4 does (a second client on
    another port hears nothing: clients of PX4 SITL listen on 14540 + i instead).
    """

    kind = "udp"

    def __init__(self, *args: Any, remote: tuple[str, int] | None = None,
                 first_peer: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._transport: asyncio.DatagramTransport | None = None
        self.remote = remote
        self.first_peer = first_peer
        self.peer: Any = remote
        self._peer_fixed = False

    @property
    def connected(self) -> bool:
        """Whether anyone has sent to this port yet."""
        return self.peer is not None and self._transport is not None

    def url(self) -> str:
        """``udpout:HOST:PORT`` (the client sends first; replies come back to it)."""
        return f"udpout:{self.host}:{self.port}"

    async def start(self) -> None:
        """Bind ``host:port`` (port 0: any free port)."""
        loop = asyncio.get_running_loop()
        try:
            # no SO_REUSEADDR: UDP has no TIME_WAIT, and it would let two sockets share a port
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self), local_addr=(self.host, self.requested_port))
        except OSError as e:
            raise self._busy(e) from None
        self._transport = transport
        self.port = transport.get_extra_info("sockname")[1]

    def _write(self, chunks: list[bytes]) -> None:
        t = self._transport
        if t is None or self.peer is None:
            return
        for chunk in chunks:
            for i in range(0, len(chunk), 65000):
                t.sendto(chunk[i:i + 65000], self.peer)
            self.bytes_out += len(chunk)

    def close(self) -> None:
        """Close the socket."""
        if self._transport is not None:
            self._transport.close()
        super().close()
