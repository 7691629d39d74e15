"""The MAVSDK backend's autopilot link, relayed by the agent runtime so that it is logged.

MAVSDK opens its own connections, so with the MAVSDK backend the autopilot traffic would pass
the agent unseen and no ``.tlog`` would record it.  Instead the runtime keeps the autopilot
connection itself (any pymavlink connection string, as for the pymavlink backend) and gives
MAVSDK a loopback UDP port (``udpin://127.0.0.1:P``): bytes from the autopilot go on to MAVSDK
unchanged, datagrams from MAVSDK go on to the autopilot unchanged (a transparent relay, as
MAVProxy's ``--out`` is), and every complete frame of either direction is written to
``agent<i>-autopilot.tlog`` with its time, as a ground station logs a link.

Frames are only parsed for the log, never altered or held back: a frame pymavlink cannot parse
(a CRC error, an id outside the ardupilotmega dialect) is still relayed, and counted as
unlogged.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

from onboard.mavio import NOT_A_FRAME, Framer, crc_ok
from onboard.tlog import TlogWriter

#: Largest datagram read from MAVSDK in one call (a MAVLink 2 frame is at most 280 bytes).
DATAGRAM = 65535
#: Datagrams read per readiness callback before yielding to the loop.
READS_PER_CALL = 64
DIRECTIONS = ("from_autopilot", "to_autopilot")


class FrameLog:
    """Both directions of a relayed link: bytes in, complete frames into one tlog.

    Frames are cut by the project's framing path and checked (CRC), not decoded: the relay
    only logs them.  ``unlogged`` counts the chunks that were no frame.
    """

    def __init__(self, tlog: TlogWriter | None) -> None:
        self.tlog = tlog
        self._framers = {d: Framer() for d in DIRECTIONS}
        self.frames = dict.fromkeys(DIRECTIONS, 0)

    @property
    def unlogged(self) -> dict[str, int]:
        """Per direction, the chunks of bytes that were no frame."""
        return {d: f.bad for d, f in self._framers.items()}

    def seen(self, direction: str, data: bytes, now: float) -> None:
        """``data`` went ``direction`` at ``now`` (monotonic seconds, as the tlog's epoch)."""

        def judge(frame: bytes) -> int:
            if not crc_ok(frame):
                return NOT_A_FRAME
            self.frames[direction] += 1
            if self.tlog is not None:
                self.tlog.write_frame(frame, now)
            return len(frame)

        self._framers[direction].feed(data, judge)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody holds on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class MavsdkRelay:
    """The loopback end MAVSDK talks to; the runtime moves bytes through it."""

    def __init__(self, tlog_path: str | Path | None, epoch_s: float,
                 host: str = "127.0.0.1") -> None:
        self.host = host
        self.mavsdk_port = free_udp_port(host)
        #: what MAVSDK is given: it listens there and answers the relay's own socket
        self.url = f"udpin://{host}:{self.mavsdk_port}"
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self.log = FrameLog(TlogWriter(tlog_path, epoch_s) if tlog_path is not None else None)
        self.bytes_to_mavsdk = 0
        self.bytes_from_mavsdk = 0
        #: autopilot bytes MAVSDK could not be handed (its socket not bound yet, or gone)
        self.bytes_dropped = 0

    def fileno(self) -> int:
        """The descriptor the runtime's loop watches for MAVSDK's datagrams."""
        return self.sock.fileno()

    def to_mavsdk(self, data: bytes, now: float) -> None:
        """Bytes the autopilot sent: logged, then handed to MAVSDK."""
        self.log.seen("from_autopilot", data, now)
        try:
            self.sock.sendto(data, (self.host, self.mavsdk_port))
            self.bytes_to_mavsdk += len(data)
        except OSError:   # MAVSDK not listening yet: as a radio link would, drop them
            self.bytes_dropped += len(data)

    def from_mavsdk(self, now: float) -> bytes:
        """Everything MAVSDK sent since the last call (logged); b"" if nothing."""
        out = bytearray()
        for _ in range(READS_PER_CALL):
            try:
                data, _ = self.sock.recvfrom(DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:   # e.g. ICMP port unreachable reported on this socket
                continue
            self.log.seen("to_autopilot", data, now)
            out += data
        self.bytes_from_mavsdk += len(out)
        return bytes(out)

    def counters(self) -> dict[str, Any]:
        """For the agent's status file."""
        return {"url": self.url, "bytes_to_mavsdk": self.bytes_to_mavsdk,
                "bytes_from_mavsdk": self.bytes_from_mavsdk,
                "bytes_dropped": self.bytes_dropped, "frames_logged": dict(self.log.frames),
                "frames_unlogged": dict(self.log.unlogged)}

    def flush(self) -> None:
        """Flush the tlog."""
        if self.log.tlog is not None:
            self.log.tlog.flush()

    def close(self) -> None:
        """Close the socket and the tlog."""
        self.sock.close()
        if self.log.tlog is not None:
            self.log.tlog.close()
