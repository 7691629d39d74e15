"""One MAVLink 2 endpoint of the ground station, sans-IO: bytes in, messages out, and back.

:class:`GcsLink` wraps a pymavlink ``MAVLink`` object that has no file: :meth:`GcsLink.feed`
takes received bytes and the time and returns the decoded messages, :meth:`GcsLink.send`
packs a message into the outgoing queue, :meth:`GcsLink.take` empties it.  The caller (the
ground-station service, driven by a real-time or a simulated runtime) moves the bytes.

Parsing never raises: pymavlink's ``robust_parsing`` turns line noise and bad checksums into
``BAD_DATA``, counted here.  A frame that fails its checksum (or names a message id the
dialect does not know) is most likely a false start marker in noise, and its announced
length would swallow the frames behind it: parsing resumes at the byte after the marker.  An
incomplete frame left at the end of the data is checked the same way (:meth:`GcsLink._resync`),
so a false marker does not hold back the frames after it until more bytes arrive.

With a key, MAVLink 2 signing (pymavlink's ``MAVLinkSigning``): every frame sent is signed
with this link's ``link_id`` and a timestamp that follows ``epoch_s + now`` (10 us units
since 2015-01-01, never running back), and only frames with a valid signature and a fresh
timestamp are accepted; unsigned, badly signed and replayed frames are counted as
rejected.  pymavlink records a stream's timestamp before it checks the signature, so one
forged frame with a far-future timestamp would make every genuine frame after it look
replayed; here a failed signature leaves the stream's timestamp as it was.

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

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

#: MAVLink signing epoch, 2015-01-01 00:00:00 UTC, in Unix seconds (MAVLink 2 signing spec).
SIGNING_EPOCH_UNIX = 1_420_070_400
KEY_LEN = 32
#: signing streams (link id, system, component) kept before those never seen valid are
#: dropped: forged frames with made-up sources must not grow the table without bound
MAX_STREAMS = 256
#: pymavlink frees its parse buffer only when it is exactly empty; a stream read in chunks that
#: always end mid-frame would grow it without bound, so consumed bytes are dropped past this
COMPACT_AT = 4096
_STX = (mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2)


def signing_timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a Unix time."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX) * 100_000))


class GcsLink:
    """A MAVLink 2 endpoint (``sysid``/``compid``) on one byte stream; see the module docstring.

    ``counters``: ``frames_in`` (accepted messages), ``frames_out``, ``bytes_in``,
    ``bytes_out``, ``bad_data`` (noise runs, bad checksums, bad lengths), ``unknown``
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
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.signed = key is not None
        if key is not None:
            s = self.mav.signing
            s.secret_key = bytes(key)
            s.link_id = link_id
            s.sign_outgoing = True
            s.allow_unsigned_callback = None
            s.timestamp = signing_timestamp(epoch_s)
            check = self.mav.check_signature

            def check_keeping_stream(msgbuf: bytearray, system: int, component: int) -> bool:
                stream = (msgbuf[-13], system, component)
                before = s.stream_timestamps.get(stream)
                ok = check(msgbuf, system, component)
                if not ok:
                    if before is None:
                        s.stream_timestamps.pop(stream, None)
                    else:
                        s.stream_timestamps[stream] = before
                return ok

            # pymavlink calls self.check_signature: an instance attribute takes its place
            self.mav.check_signature = check_keeping_stream
        # framing only (no signing): is there a valid frame at some offset?
        self._probe = mavlink2.MAVLink(None)
        self._probe.robust_parsing = True
        # streams that carried a valid signature, most recent last (bounded: a key holder can
        # still make up sources)
        self._good_streams: dict[tuple[int, int, int], None] = {}
        self._out = bytearray()
        self.counters: dict[str, int] = dict.fromkeys(
            ("frames_in", "frames_out", "bytes_in", "bytes_out", "bad_data", "unknown",
             "unsigned_rejected", "bad_signature", "tlog_errors"), 0)
        self.tlog_path = tlog_path
        self._tlog: IO[bytes] | None = None
        self._tlog_failed = False

    # -- receiving ----------------------------------------------------------------------------
    def feed(self, data: bytes, now: float) -> list[Any]:
        """Parse received bytes; the accepted messages, in order (nothing raises)."""
        self.counters["bytes_in"] += len(data)
        if self.signed:
            self._clock(now)
        out: list[Any] = []
        mav = self.mav
        m = mav.parse_char(bytes(data))
        while m is not None:
            self._classify(m, now, out)
            m = mav.parse_char(b"")
        self._resync(now, out)
        if mav.buf_index >= COMPACT_AT:
            del mav.buf[:mav.buf_index]
            mav.buf_index = 0
        if self.signed and len(mav.signing.stream_timestamps) > MAX_STREAMS:
            st = mav.signing.stream_timestamps
            for k in [k for k in st if k not in self._good_streams]:
                del st[k]
            # then the streams valid longest ago (replay protection for them restarts from
            # this link's clock, which only moves forward)
            while len(self._good_streams) > MAX_STREAMS // 2:
                old = next(iter(self._good_streams))
                del self._good_streams[old]
                st.pop(old, None)
        return out

    def _classify(self, m: Any, now: float, out: list[Any]) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            frame = bytes(m.data)
            if m.reason == "Invalid signature":
                # a complete frame with a valid checksum, refused by signing
                signed = frame[0] == mavlink2.PROTOCOL_MARKER_V2 and frame[2] & 1
                self.counters["bad_signature" if signed else "unsigned_rejected"] += 1
                self._tlog_frame(frame, now)
                # a frame cut short inside its signature was completed with the start of the
                # next one: look for that one in the refused bytes
                self._rescan(frame)
                return
            self.counters["bad_data"] += 1
            if m.reason != "Bad prefix":
                self._rescan(frame)
            return
        if kind.startswith("UNKNOWN_"):
            self.counters["unknown"] += 1
            self._rescan(bytes(m.get_msgbuf()))
            return
        self.counters["frames_in"] += 1
        if getattr(m, "_signed", False):
            key = (m._link_id, m.get_srcSystem(), m.get_srcComponent())
            self._good_streams.pop(key, None)
            self._good_streams[key] = None
        self._tlog_frame(bytes(m.get_msgbuf()), now)
        out.append(m)

    def _resync(self, now: float, out: list[Any]) -> None:
        """A false start marker near the end of the data holds everything behind it until its
        announced length (up to 280 bytes) has arrived: on a quiet link that can be many
        seconds.  If a complete frame with a valid checksum starts after the held marker, the
        marker was noise, and parsing resumes there."""
        mav = self.mav
        while mav.buf_len() > 1:
            held = bytes(mav.buf[mav.buf_index:])
            at = next((j for j in range(1, len(held))
                       if held[j] in _STX and self._frame_at(held[j:])), None)
            if at is None:
                return
            self.counters["bad_data"] += 1
            mav.buf = bytearray(held[at:])
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
            m = mav.parse_char(b"")
            while m is not None:
                self._classify(m, now, out)
                m = mav.parse_char(b"")

    def _frame_at(self, data: bytes) -> bool:
        """``data`` starts with a complete frame of a known message with a valid checksum."""
        probe = self._probe
        probe.buf, probe.buf_index = bytearray(), 0
        probe.expected_length = mavlink2.HEADER_LEN_V1 + 2
        m = probe.parse_char(data)
        return m is not None and m.get_type() != "BAD_DATA" \
            and not m.get_type().startswith("UNKNOWN_")

    def _rescan(self, frame: bytes) -> None:
        """Resume parsing at the byte after a rejected frame's start marker."""
        if len(frame) < 2 or frame[0] not in _STX:
            return
        mav = self.mav
        mav.buf = bytearray(frame[1:]) + mav.buf[mav.buf_index:]
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _clock(self, now: float) -> None:
        # signature timestamps never run back; a new stream is judged against this clock
        s = self.mav.signing
        s.timestamp = max(s.timestamp, signing_timestamp(self.epoch_s + now))

    # -- sending ------------------------------------------------------------------------------
    def send(self, msg: Any, now: float) -> None:
        """Pack ``msg`` as a MAVLink 2 frame (signed with a key) and queue it."""
        if self.signed:
            self._clock(now)
        frame = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self._out += frame
        self.counters["frames_out"] += 1
        self.counters["bytes_out"] += len(frame)
        self._tlog_frame(frame, now)

    @property
    def pending(self) -> bool:
        """Bytes are queued, waiting for :meth:`take`."""
        return bool(self._out)

    def take(self) -> bytes:
        """The queued bytes (the queue is emptied)."""
        out = bytes(self._out)
        self._out.clear()
        return out

    # -- tlog ---------------------------------------------------------------------------------
    def _tlog_frame(self, frame: bytes, now: float) -> None:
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
            self.counters["tlog_errors"] += 1
            self._tlog_failed = True
            log.error("%s: tlog %s: %s; no more frames are logged", self.name, self.tlog_path,
                      e)

    def flush(self) -> None:
        """Write the tlog's buffered frames to the file."""
        if self._tlog is not None and not self._tlog_failed:
            try:
                self._tlog.flush()
            except OSError as e:
                self.counters["tlog_errors"] += 1
                log.error("%s: tlog %s: %s", self.name, self.tlog_path, e)

    def close(self) -> None:
        """Flush and close the tlog."""
        self.flush()
        if self._tlog is not None:
            try:
                self._tlog.close()
            except OSError:
                self.counters["tlog_errors"] += 1
            self._tlog = None
