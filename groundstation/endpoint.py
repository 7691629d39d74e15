"""The ground station's ports: pymavlink connections used as byte pipes.

A connection string is ``udpin:HOST:PORT`` (a UDP server; pymavlink sends its output to every
address that has sent to it, so an agent is reached once its first heartbeat came in),
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT`` (one client at a time) or a
serial device ``/dev/ttyUSB0:57600`` (or ``,57600``; a bare device is :data:`DEFAULT_BAUD`
baud, the SiK default): :func:`parse_conn` reads one, :func:`endpoint_key` says what two must
not share.  An :class:`Endpoint` opens one (a blocking open gives up after
:data:`OPEN_TIMEOUT_S`), reads what is there, writes, and raises for a failure (an
``OSError`` from a socket or a serial device, a TCP peer closing), which the runtime
(:mod:`groundstation.runtime`) logs before it closes and reopens the port.
"""

from __future__ import annotations

import contextlib
import re
import socket
from collections.abc import Iterator
from typing import Any

from pymavlink import mavutil

#: Serial baud rate of a device given without one (SiK's default).
DEFAULT_BAUD = 57600
#: Bytes asked of a stream per read, and datagrams taken per wake-up from a UDP port.
READ_SIZE = 4096
MAX_DATAGRAMS = 64
#: A TCP connect (or any blocking open) gives up after this long: the loop must go on.
OPEN_TIMEOUT_S = 2.0
_SERIAL = re.compile(r"(?P<dev>/dev/[^:,\s]+|COM\d+)(?:[:,](?P<baud>\d+))?")
_SCHEMES = ("udpin", "udpout", "tcp", "tcpin")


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


def endpoint_key(conn: str) -> tuple[Any, ...]:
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
