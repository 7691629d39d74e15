"""One MAVLink 2 endpoint of the ground station, sans-IO: bytes in, messages out, and back.

:class:`GcsLink` is an :class:`onboard.mavio.MavPort` (the project's one framing path, with
MAVLink 2 signing applied to whole frames) with the station's counters and a tlog that a full
disk cannot stop: :meth:`GcsLink.feed` takes received bytes and the time and returns the
decoded messages, :meth:`GcsLink.send` packs a message into the outgoing queue,
:meth:`GcsLink.take` empties it.  The caller (the ground-station service, driven by a
real-time or a simulated runtime) moves the bytes.

Parsing never raises.  Line noise, bad checksums, impossible headers and frames of message ids
the dialect does not know are counted, and the search for the next frame resumes at the byte
after a false start marker, so noise costs only itself (see :class:`onboard.mavio.Framer`).

With a key, MAVLink 2 signing: every frame sent is signed with this link's ``link_id`` and a
timestamp that follows ``epoch_s + now`` (10 us units since 2015-01-01, never running back),
and only whole frames with a valid signature and a fresh timestamp are accepted; unsigned,
badly signed and replayed frames are counted as rejected, and a forged frame cannot move a
stream's timestamp (:func:`onboard.signing.apply_signing`).

Tlog: with ``tlog_path``, every frame in (accepted or refused by signing) and out is appended
as MAVProxy/Mission Planner write it (8-byte big-endian Unix time in microseconds, then the
raw frame), readable by ``pymavlink.mavutil.mavlink_connection(path)``.
"""

from __future__ import annotations

import logging
import math
import struct
from pathlib import Path
from typing import IO, Any

from onboard.mavio import MAX_STREAMS, MavPort
from onboard.signing import KEY_LEN, SIGNING_EPOCH_UNIX, Signing
from onboard.signing import timestamp as signing_timestamp

__all__ = ["KEY_LEN", "MAX_STREAMS", "SIGNING_EPOCH_UNIX", "GcsLink", "signing_timestamp"]

log = logging.getLogger(__name__)


class GcsLink:
    """A MAVLink 2 endpoint (``sysid``/``compid``) on one byte stream; see the module docstring.

    ``counters``: ``frames_in`` (accepted messages), ``frames_out``, ``bytes_in``,
    ``bytes_out``, ``bad_data`` (noise runs, bad checksums, impossible headers), ``unknown``
    (message ids outside the dialect), ``unsigned_rejected`` and ``bad_signature`` (signing:
    no signature, or a wrong or replayed one), ``tlog_errors``.
    """

    def __init__(self, name: str, sysid: int = 255, compid: int = 190,
                 key: bytes | None = None, link_id: int = 0, tlog_path: Path | None = None,
                 epoch_s: float = 0.0) -> None:
        if key is not None and len(key) != KEY_LEN:
            raise ValueError(f"{name}: a signing key is {KEY_LEN} bytes, not {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"{name}: link id {link_id} is not a byte")
        self.name = name
        self.epoch_s = epoch_s
        self.signed = key is not None
        self.port = MavPort(sysid, compid, tlog=self,
                            signing=Signing(bytes(key), link_id) if key is not None else None,
                            epoch_s=epoch_s)
        self.mav = self.port.mav
        self._bytes_in = self._bytes_out = 0
        self._tlog_errors = 0
        self.tlog_path = tlog_path
        self._tlog: IO[bytes] | None = None
        self._tlog_failed = False

    @property
    def counters(self) -> dict[str, int]:
        """What this link has seen and sent (a fresh dict)."""
        p = self.port
        return {"frames_in": p.received, "frames_out": p.sent, "bytes_in": self._bytes_in,
                "bytes_out": self._bytes_out, "bad_data": p.framer.noise + p.framer.undecodable,
                "unknown": p.framer.unknown, "unsigned_rejected": p.sig.unsigned_rejected,
                "bad_signature": p.sig.bad_signature, "tlog_errors": self._tlog_errors}

    def feed(self, data: bytes, now: float) -> list[Any]:
        """Parse received bytes; the accepted messages, in order (nothing raises)."""
        self._bytes_in += len(data)
        return self.port.feed(data, now)

    def send(self, msg: Any, now: float) -> None:
        """Pack ``msg`` as a MAVLink 2 frame (signed with a key) and queue it."""
        self.port.send(msg, now)

    @property
    def pending(self) -> bool:
        """Bytes are queued, waiting for :meth:`take`."""
        return self.port.pending

    def take(self) -> bytes:
        """The queued bytes (the queue is emptied)."""
        out = self.port.take()
        self._bytes_out += len(out)
        return out

    # -- tlog ---------------------------------------------------------------------------------
    def write_frame(self, frame: bytes, now: float) -> None:
        """One frame in or out at ``now`` into the tlog (the port calls this)."""
        if self.tlog_path is None or self._tlog_failed:
            return
        us = (self.epoch_s + now) * 1e6
        stamp = int(us) if math.isfinite(us) and 0 <= us < 2**64 else 0
        try:
            if self._tlog is None:
                self._tlog = open(self.tlog_path, "ab")  # noqa: SIM115 (kept open; close())
            self._tlog.write(struct.pack(">Q", stamp) + frame)
        except OSError as e:
            # a full disk must not stop the station: the tlog stops, the link goes on
            self._tlog_errors += 1
            self._tlog_failed = True
            log.error("%s: tlog %s: %s; no more frames are logged", self.name, self.tlog_path,
                      e)

    def flush(self) -> None:
        """Write the tlog's buffered frames to the file."""
        if self._tlog is not None and not self._tlog_failed:
            try:
                self._tlog.flush()
            except OSError as e:
                self._tlog_errors += 1
                log.error("%s: tlog %s: %s", self.name, self.tlog_path, e)

    def close(self) -> None:
        """Flush and close the tlog."""
        self.flush()
        if self._tlog is not None:
            try:
                self._tlog.close()
            except OSError:
                self._tlog_errors += 1
            self._tlog = None
