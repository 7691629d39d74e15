"""Small sans-IO MAVLink client pieces: framing one byte stream, and commands with retries.

``MavPort`` packs and parses MAVLink 2 frames on one byte stream (advancing the sequence
number, which pymavlink's ``pack`` alone does not) and can log both directions to a tlog.
Parsing goes through :func:`parse_stream`: pymavlink's robust parser with two repairs for
noisy or hostile links (see its docstring); the simulated vehicle parses the same way.
``CommandQueue`` sends ``COMMAND_LONG``s one at a time and retries each until its
``COMMAND_ACK`` arrives, as a ground station must over a lossy radio link; a refused command
(pre-arm checks failing while the EKF warms up) is retried after a pause.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.signing import Signing, SigningCounters, apply_signing
from onboard.signing import timestamp as signing_timestamp
from onboard.tlog import TlogWriter

M = mavlink2
_STX1, _STX2 = 0xFE, 0xFD
log = logging.getLogger(__name__)

#: Consumed bytes a parser may keep before its buffer is compacted.
COMPACT_AT = 4096
#: At most one warning about bad input per port in this many seconds (of the caller's clock).
BAD_LOG_INTERVAL_S = 10.0


def worth_logging(n: int) -> bool:
    """Whether the ``n``-th input of one kind of bad input is logged: the first few, then every
    thousandth, so a storm of them cannot flood the log (the counters keep exact numbers)."""
    return n <= 3 or n % 1000 == 0


def _wire_size(msgid: int) -> int:
    """Largest payload of ``msgid`` (all extension fields), 255 for ids the dialect lacks."""
    cls = M.mavlink_map.get(msgid)
    return 255 if cls is None else cls.unpacker.size


def _rescan(mav: Any, data: bytes | bytearray) -> None:
    """Put ``data`` back in front of the parser's unread bytes, to be parsed again."""
    mav.buf = bytearray(data) + mav.buf[mav.buf_index:]
    mav.buf_index = 0
    mav.expected_length = M.HEADER_LEN_V1 + 2


def parse_stream(mav: Any, data: bytes | bytearray, rescan: bool = True) -> list[Any]:
    """The messages in ``data``: ``mav.parse_buffer`` (robust parsing) with two repairs.

    * Resynchronisation (``rescan``).  pymavlink drops a frame that fails its CRC (or flags,
      or signature) whole, but its start marker was most likely a byte of something else and
      the true start of the next frame lies inside the dropped bytes: the valid frames in the
      next 280 bytes are lost, and a stream of near-identical frames (heartbeats, one command
      retried) can stay out of step for ever.  Here the bytes after the false marker are parsed
      again.  A frame of an id the dialect lacks cannot have its CRC checked at all, so it is
      treated the same way and returned as BAD_DATA: nothing in this project uses such ids.
    * Compaction.  pymavlink frees its buffer only when it is exactly empty, so a stream that
      always ends mid-frame (a serial port read in arbitrary chunks, or garbage) grows it
      without bound; consumed bytes are dropped once there are ``COMPACT_AT`` of them.
    """
    out = []
    m = mav.parse_char(data)
    while m is not None:
        if isinstance(m, M.MAVLink_unknown):
            m = M.MAVLink_bad_data(m.get_msgbuf(), f"unknown message id {m.get_msgId()}")
            if rescan:
                _rescan(mav, m.get_msgbuf()[1:])
        elif rescan and m.get_type() == "BAD_DATA" and not m.reason.startswith("Bad prefix"):
            _rescan(mav, m.get_msgbuf()[1:])
        out.append(m)
        m = mav.parse_char(b"")
    if mav.buf_index >= COMPACT_AT:
        del mav.buf[:mav.buf_index]
        mav.buf_index = 0
    return out


class MavPort:
    """One MAVLink byte stream seen from a client: frames out, messages in.

    ``ignore`` lists message ids the consumer never reads: their frames are delimited by the
    header's length and logged, but not decoded (``ignored`` counts them). ``twins`` maps a
    message id to the id it duplicates (SiK's legacy ``RADIO`` after each ``RADIO_STATUS``):
    a frame whose payload equals the frame just before it, of the id it twins, is logged and
    counted in ``twins_dropped`` instead of decoded. Everything else goes through pymavlink
    frame by frame, so checksums, signing and its counters apply as usual.

    ``signing`` (:class:`onboard.signing.Signing`) signs every frame sent and accepts only
    frames signed with the key, plus the unsigned (id, system, component) it allows; ``sig``
    counts what signing made of each frame. ``epoch_s`` is the Unix time at the caller's time
    0 (signature timestamps follow the caller's clock).
    """

    def __init__(self, sysid: int, compid: int, tlog: TlogWriter | None = None,
                 ignore: Iterable[int] = (), twins: Mapping[int, int] | None = None,
                 signing: Signing | None = None, epoch_s: float = 0.0) -> None:
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.signing = signing
        self.epoch_s = epoch_s
        self.sig = SigningCounters()
        self._sig_logged, self._sig_log_t = 0, -math.inf
        if signing is not None:
            apply_signing(self.mav, signing, epoch_s)
        self.tlog = tlog
        self._out = bytearray()
        self._in = bytearray()
        self.ignore = frozenset(ignore)
        self.twins = dict(twins or {})
        self._prev: tuple[int, bytes] = (-1, b"")
        self.sent = 0
        self.received = 0
        self.bad = 0            # BAD_DATA chunks: noise, bad CRCs, unknown ids, ...
        self._bad_logged, self._bad_log_t = 0, -math.inf
        self.ignored = 0
        self.twins_dropped = 0

    def send(self, msg: Any, now: float) -> None:
        """Queue one message as a MAVLink 2 frame."""
        if self.signing is not None:
            self._clock(now)
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._out += frame
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write_frame(frame, now)

    def write_raw(self, data: bytes) -> None:
        """Queue bytes that are not MAVLink (AT commands to the radio on this port)."""
        self._out += data

    @property
    def pending(self) -> bool:
        """Frames are queued, waiting for :meth:`take`."""
        return bool(self._out)

    def take(self) -> bytes:
        """The queued bytes (the queue is emptied)."""
        out = bytes(self._out)
        self._out.clear()
        return out

    def feed(self, data: bytes, now: float) -> list[Any]:
        """Parse received bytes; returns the valid messages (bad data is counted, not raised)."""
        if self.signing is not None:
            self._clock(now)
        out = self._feed_framed(data, now) if self.ignore or self.twins or self.signing \
            else self._parse(data, now)
        rejected = self.sig.unsigned_rejected + self.sig.bad_signature
        if rejected > self._sig_logged and now - self._sig_log_t >= BAD_LOG_INTERVAL_S:
            log.warning("port %d/%d: %d frames rejected by signing since the last report "
                        "(%d unsigned, %d bad or replayed signatures in all)",
                        self.mav.srcSystem, self.mav.srcComponent, rejected - self._sig_logged,
                        self.sig.unsigned_rejected, self.sig.bad_signature)
            self._sig_logged, self._sig_log_t = rejected, now
        if self.bad > self._bad_logged and now - self._bad_log_t >= BAD_LOG_INTERVAL_S:
            # rate-limited: a noisy or hostile link must not flood the log
            log.warning("port %d/%d: %d bad MAVLink chunks since the last report (%d in all)",
                        self.mav.srcSystem, self.mav.srcComponent, self.bad - self._bad_logged,
                        self.bad)
            self._bad_logged, self._bad_log_t = self.bad, now
        return out

    def _parse(self, data: bytes | bytearray, now: float, rescan: bool = True) -> list[Any]:
        good = []
        for m in parse_stream(self.mav, data, rescan):
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            good.append(m)
            if self.tlog is not None:
                self.tlog.write_frame(bytes(m.get_msgbuf()), now)
        self.received += len(good)
        return good

    def _clock(self, now: float) -> None:
        # Signature timestamps never run back, and a new stream is judged against this clock.
        s = self.mav.signing
        s.timestamp = max(s.timestamp, signing_timestamp(self.epoch_s + now))

    def _signed(self, frame: bytes, stx: int, msgid: int, now: float) -> list[Any] | None:
        """One complete frame through the signing policy; None: rejected before decoding."""
        assert self.signing is not None
        if stx == _STX2 and frame[2] & 1:
            before = self.mav.signing.badsig_count
            got = self._parse(frame, now, rescan=False)
            if got:
                self.sig.signed_ok += 1
            elif self.mav.signing.badsig_count > before:
                self.sig.bad_signature += 1
                self.bad -= 1           # counted here, not as line noise
                if self.tlog is not None:
                    self.tlog.write_frame(frame, now)
                return None             # a whole frame, refused: no resynchronisation
            return got
        src = (frame[3], frame[4]) if stx == _STX1 else (frame[5], frame[6])
        if (msgid, *src) not in self.signing.unsigned_ok:
            self.sig.unsigned_rejected += 1
            if self.tlog is not None:
                self.tlog.write_frame(frame, now)   # what arrived, even if refused
            return None
        got = self._parse(frame, now, rescan=False)
        if got:
            self.sig.unsigned_ok += 1
        return got

    def _feed_framed(self, data: bytes, now: float) -> list[Any]:
        buf = self._in
        buf += data
        out: list[Any] = []
        i, n = 0, len(buf)
        while i < n:
            stx = buf[i]
            if stx == _STX2:
                if n - i < 10:
                    break
                flen = 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
                msgid, hlen = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16, 10
            elif stx == _STX1:
                if n - i < 6:
                    break
                flen, msgid, hlen = 8 + buf[i + 1], buf[i + 5], 6
            else:
                # Not a frame start: pymavlink reports the run of garbage as bad data.
                j = i + 1
                while j < n and buf[j] != _STX2 and buf[j] != _STX1:
                    j += 1
                out += self._parse(buf[i:j], now)
                i = j
                continue
            if msgid in self.ignore and buf[i + 1] > _wire_size(msgid):
                # An undecoded frame goes unchecked too: a length no such message has means a
                # false start marker, which would swallow up to 280 bytes of what follows.
                self.bad += 1
                i += 1
                continue
            if n - i < flen:
                break
            frame = bytes(buf[i:i + flen])
            i += flen
            payload = frame[hlen:hlen + frame[1]]
            twin_of = self.twins.get(msgid)
            if msgid in self.ignore or (twin_of is not None
                                        and self._prev == (twin_of, payload)):
                if msgid in self.ignore:
                    self.ignored += 1
                else:
                    self.twins_dropped += 1
                if self.tlog is not None:
                    self.tlog.write_frame(frame, now)
                continue
            if self.signing is not None:
                got = self._signed(frame, stx, msgid, now)
                if got is None:
                    continue
            else:
                got = self._parse(frame, now, rescan=False)
            if not got:
                # Most likely a false start marker: look for the true frame from the next byte.
                i -= flen - 1
            self._prev = (msgid, payload) if got else (-1, b"")
            out += got
        # What is left is shorter than the frame its header announces (at most 280 bytes).
        del buf[:i]
        return out


@dataclass
class _Command:
    command: int
    params: tuple[float, ...]
    on_done: Callable[[float], None] | None
    sent_at: float = -math.inf
    tries: int = 0


class CommandQueue:
    """COMMAND_LONGs to one target, one in flight at a time, each retried until acknowledged."""

    def __init__(self, port: MavPort, target_sysid: int, target_compid: int = 1,
                 retry_s: float = 1.5, refused_pause_s: float = 1.0) -> None:
        self.port = port
        self.target = (target_sysid, target_compid)
        self.retry_s = retry_s
        self.refused_pause_s = refused_pause_s
        self._queue: deque[_Command] = deque()
        self.refused: list[tuple[int, int]] = []  # (command, result) of every refusal

    def push(self, command: int, *params: float,
             on_done: Callable[[float], None] | None = None) -> None:
        """Queue a command; ``on_done(now)`` runs when it is accepted."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self._queue.append(_Command(command, p, on_done))

    @property
    def idle(self) -> bool:
        """No command waiting or in flight."""
        return not self._queue

    def next_deadline(self) -> float:
        """When the command in flight is due to be (re)sent."""
        return self._queue[0].sent_at + self.retry_s if self._queue else math.inf

    def poll(self, now: float) -> None:
        """Send or re-send the command in flight when due."""
        if self._queue and now >= self._queue[0].sent_at + self.retry_s:
            c = self._queue[0]
            self.port.send(M.MAVLink_command_long_message(*self.target, c.command,
                                                          min(c.tries, 255), *c.params), now)
            c.sent_at, c.tries = now, c.tries + 1

    def handle(self, msg: Any, now: float) -> None:
        """Feed every received message; acks for the command in flight are consumed."""
        if not self._queue or msg.get_type() != "COMMAND_ACK":
            return
        c = self._queue[0]
        if msg.command != c.command or msg.get_srcSystem() != self.target[0]:
            return
        if msg.result == M.MAV_RESULT_ACCEPTED:
            self._queue.popleft()
            if c.on_done is not None:
                c.on_done(now)
            self.poll(now)
        elif msg.result != M.MAV_RESULT_IN_PROGRESS:
            self.refused.append((c.command, msg.result))
            c.sent_at = now + self.refused_pause_s - self.retry_s
