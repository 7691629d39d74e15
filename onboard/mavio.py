"""Small sans-IO MAVLink client pieces: framing one byte stream, and commands with retries.

:class:`Framer` cuts a byte stream into whole frames (length, header and checksum checked
before anything else is judged); it is the one framing path of the project, used by
:class:`MavPort` here (the agent's ports and the ground station's) and by the simulated vehicle.
``MavPort`` packs and parses MAVLink 2 frames on one byte stream (advancing the sequence
number, which pymavlink's ``pack`` alone does not), applies MAVLink 2 signing to whole frames
and hands both directions to a frame sink (a tlog, which the runtime owns).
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
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.signing import Signing, SigningCounters, apply_signing
from onboard.signing import timestamp as signing_timestamp

M = mavlink2
_STX1, _STX2 = 0xFE, 0xFD
log = logging.getLogger(__name__)


class FrameSink(Protocol):
    """Where a port records every frame it sends or takes: ``onboard.tlog.TlogWriter``
    (made, flushed and closed by the runtime), or anything with the same method."""

    def write_frame(self, frame: bytes, t_s: float) -> None: ...

#: At most one warning about bad input per port in this many seconds (of the caller's clock).
BAD_LOG_INTERVAL_S = 10.0
#: Signing streams (link id, system, component) a port keeps before those never seen valid are
#: dropped: a key holder making up sources must not grow the table without bound.
MAX_STREAMS = 256


def worth_logging(n: int) -> bool:
    """Whether the ``n``-th input of one kind of bad input is logged: the first few, then every
    thousandth, so a storm of them cannot flood the log (the counters keep exact numbers)."""
    return n <= 3 or n % 1000 == 0


#: Per message id of the dialect: (CRC extra, largest payload).  A start marker followed by an
#: id outside this table, or by a length its message cannot have, starts no frame.
_MSG_INFO: dict[int, tuple[int, int]] = {
    mid: (cls.crc_extra, cls.unpacker.size) for mid, cls in M.mavlink_map.items()}
_SIG_LEN = M.MAVLINK_SIGNATURE_BLOCK_LEN
#: A verdict on a frame (:meth:`Framer.feed`): how far to move on from its first byte.
NOT_A_FRAME = 1


def frame_header(frame: bytes | bytearray) -> tuple[int, int, int, int, bool]:
    """(message id, header length, system, component, signed) of a whole frame."""
    if frame[0] == _STX2:
        return (frame[7] | frame[8] << 8 | frame[9] << 16, 10, frame[5], frame[6],
                bool(frame[2] & 1))
    return frame[5], 6, frame[3], frame[4], False


def crc_ok(frame: bytes | bytearray) -> bool:
    """The frame's checksum holds (CRC-16/MCRF4XX over header and payload, then CRC extra)."""
    msgid, hlen = frame_header(frame)[:2]
    info = _MSG_INFO.get(msgid)
    if info is None:
        return False
    end = hlen + frame[1]
    crc = M.x25crc(bytes(frame[1:end]) + bytes((info[0],))).crc
    return len(frame) >= end + 2 and frame[end] | frame[end + 1] << 8 == crc


class Framer:
    """One byte stream cut into whole MAVLink frames, as a MAVLink router's parser cuts it.

    This is the one framing path of the project: the agent's ports (:class:`MavPort`), the
    ground station's links and the simulated vehicle's serial ports all read through it.  As
    in ArduPilot's ``mavlink_parse_char``, nothing is judged before it is known to be a frame:

    * a candidate starts at a start marker (0xFD MAVLink 2, 0xFE MAVLink 1) whose header is
      possible: a message id the dialect knows (a CRC cannot be checked without its CRC extra),
      a payload no longer than that message's, no incompatibility flag but signing.  A header
      that is not possible is noise at once, so a false marker does not hold back what follows
      until its announced length has arrived;
    * a candidate is handed to the caller's ``judge`` only when all of it is there.  The judge
      checks the CRC (by decoding, or :func:`crc_ok`), then applies its own policy (signing,
      ids it does not read), and says how far to move on: the frame's length (consumed, taken
      or refused), :data:`NOT_A_FRAME` (the checksum failed: the marker was a byte of
      something else, so the search resumes at the next byte, and the frames inside the false
      frame's span are found), or the length less the signature block (a signed frame refused
      by its signature, which may have been cut short and completed with the start of the
      next frame: the signature's bytes are searched again);
    * a candidate still incomplete at the end of the data is held, but if a whole frame with
      a valid checksum starts after its marker, the held marker was noise and the search goes
      on from there.  (A frame carried inside another's payload would be taken for such a
      frame; this project tunnels no MAVLink inside MAVLink.)

    Counters: ``noise`` (chunks of bytes that were no frame: a run of bytes without a start
    marker, or one false marker), ``unknown`` (markers followed by an id outside the dialect,
    counted apart from ``noise``), ``undecodable`` (whole frames whose checksum held but that
    pymavlink could not decode), ``frames`` (whole frames: taken, refused or skipped).  Only
    the bytes of an incomplete candidate are kept between calls (less than one frame).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.noise = 0
        self.unknown = 0
        self.frames = 0
        self.undecodable = 0    # whole frames with a valid checksum that pymavlink refused

    @property
    def bad(self) -> int:
        """Chunks of received bytes that were no frame, or no frame pymavlink could decode."""
        return self.noise + self.unknown + self.undecodable

    @property
    def pending(self) -> int:
        """Bytes held: the start of a frame that has not all arrived."""
        return len(self._buf)

    def _span(self, buf: bytearray, i: int, n: int) -> int:
        """Length of the candidate frame at ``buf[i]`` (a start marker): 0 when more bytes are
        needed to tell, -1 when no frame can start there, -2 for an unknown message id."""
        if buf[i] == _STX2:
            if n - i < 10:
                return 0
            flags = buf[i + 2]
            if flags & ~1:
                return -1
            msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            flen = 12 + buf[i + 1] + (_SIG_LEN if flags else 0)
        else:
            if n - i < 6:
                return 0
            msgid, flen = buf[i + 5], 8 + buf[i + 1]
        info = _MSG_INFO.get(msgid)
        if info is None:
            return -2
        return -1 if buf[i + 1] > info[1] else flen

    def _next_marker(self, buf: bytearray, i: int, n: int) -> int:
        a, b = buf.find(_STX2, i), buf.find(_STX1, i)
        if a < 0:
            return n if b < 0 else b
        return a if b < 0 else min(a, b)

    def _whole_frame_after(self, buf: bytearray, i: int, n: int) -> int:
        """The first marker after ``i`` that starts a whole frame with a valid checksum."""
        j = self._next_marker(buf, i + 1, n)
        while j < n:
            flen = self._span(buf, j, n)
            if flen > 0 and j + flen <= n and crc_ok(buf[j:j + flen]):
                return j
            j = self._next_marker(buf, j + 1, n)
        return -1

    def feed(self, data: bytes | bytearray, judge: Callable[[bytes], int]) -> None:
        """Add received bytes; ``judge(frame)`` is called on each whole candidate, in order, and
        returns how far to move on from its first byte (see the class docstring)."""
        buf = self._buf
        buf += data
        i, n = 0, len(buf)
        while i < n:
            c = buf[i]
            if c != _STX2 and c != _STX1:
                self.noise += 1
                i = self._next_marker(buf, i + 1, n)
                continue
            flen = self._span(buf, i, n)
            if flen < 0:
                if flen == -2:
                    self.unknown += 1
                else:
                    self.noise += 1
                i += 1
                continue
            if flen == 0 or n - i < flen:
                j = self._whole_frame_after(buf, i, n)
                if j < 0:
                    break
                self.noise += 1
                i = j
                continue
            step = judge(bytes(buf[i:i + flen]))
            if step == NOT_A_FRAME:
                self.noise += 1
            else:
                self.frames += 1
            i += step if 0 < step <= flen else flen
        del buf[:i]

    def messages(self, data: bytes | bytearray, mav: Any) -> list[Any]:
        """Add received bytes and decode every whole frame with ``mav`` (pymavlink, which
        checks the CRC and, if ``mav`` has a key, the signature): the messages, in order."""
        out: list[Any] = []

        def judge(frame: bytes) -> int:
            try:
                out.append(mav.decode(bytearray(frame)))
            except M.MAVError as e:
                if "CRC" in str(e.message):
                    return NOT_A_FRAME
                self.undecodable += 1
            return len(frame)

        self.feed(data, judge)
        return out


class MavPort:
    """One MAVLink byte stream seen from a client: frames out, messages in.

    Received bytes go through a :class:`Framer`; each whole frame is then judged here:

    * with ``signing``, an unsigned frame from a source it does not allow is refused first
      (``sig.unsigned_rejected``);
    * ``ignore`` lists message ids the consumer never reads: their frames are checked (CRC) and
      logged, but not decoded, nor their signatures checked (``ignored`` counts them);
    * ``twins`` maps a message id to the id it duplicates (SiK's legacy ``RADIO`` after each
      ``RADIO_STATUS``): a frame whose payload equals the frame just before it, of the id it
      twins, is checked and logged and counted in ``twins_dropped`` instead of decoded;
    * ``signing`` (:class:`onboard.signing.Signing`) signs every frame sent and accepts only
      frames signed with the key, plus the unsigned (id, system, component) it allows; ``sig``
      counts what signing made of each whole frame.  Frames refused by signing are logged as
      they arrived.  ``epoch_s`` is the Unix time at the caller's time 0 (signature
      timestamps follow the caller's clock);
    * everything else is decoded by pymavlink (``received``).

    ``bad`` counts the chunks that were no frame (noise, bad checksums, impossible headers,
    unknown ids); ``bytes_in`` and ``bytes_out`` the bytes fed and taken.
    """

    def __init__(self, sysid: int, compid: int, tlog: FrameSink | None = None,
                 ignore: Iterable[int] = (), twins: Mapping[int, int] | None = None,
                 signing: Signing | None = None, epoch_s: float = 0.0) -> None:
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.framer = Framer()
        self.signing = signing
        self.epoch_s = epoch_s
        self.sig = SigningCounters()
        self._sig_logged, self._sig_log_t = 0, -math.inf
        self._unsigned_pass = False
        # streams that carried a valid signature, most recent last (see _bound_streams)
        self._good_streams: dict[tuple[int, int, int], None] = {}
        if signing is not None:
            apply_signing(self.mav, signing, epoch_s)
            # pymavlink asks this for every frame without a valid signature: only the frame
            # being decoded, already allowed by its source in _judge, passes
            self.mav.signing.allow_unsigned_callback = lambda _mav, _msgid: self._unsigned_pass
        self.tlog = tlog
        self._out = bytearray()
        self.ignore = frozenset(ignore)
        self.twins = dict(twins or {})
        self._prev: tuple[int, bytes] = (-1, b"")
        self._now = 0.0
        self._got: list[Any] = []
        self.sent = 0
        self.received = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self._bad_logged, self._bad_log_t = 0, -math.inf
        self.ignored = 0
        self.twins_dropped = 0

    @property
    def bad(self) -> int:
        """Chunks of received bytes that were no frame, or no frame pymavlink could decode."""
        return self.framer.bad

    def sizes(self) -> dict[str, int]:
        """What the port holds that grows with its input: the bytes queued to send (drained by
        :meth:`take`), the received bytes kept for a frame not yet whole, and the signed
        streams it trusts (bounded, see ``_bound_streams``)."""
        return {"out_bytes": len(self._out), "parser_bytes": self.framer.pending,
                "good_streams": len(self._good_streams)}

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
        self.bytes_out += len(out)
        return out

    def feed(self, data: bytes, now: float) -> list[Any]:
        """Parse received bytes; returns the valid messages (bad data is counted, not raised)."""
        self.bytes_in += len(data)
        if self.signing is not None:
            self._clock(now)
        self._now = now
        self._got = got = []
        self.framer.feed(data, self._judge)
        self._got = []
        self.received += len(got)
        if self.signing is not None:
            self._bound_streams()
        rejected = self.sig.unsigned_rejected + self.sig.bad_signature
        if rejected > self._sig_logged and now - self._sig_log_t >= BAD_LOG_INTERVAL_S:
            log.warning("port %d/%d: %d frames rejected by signing since the last report "
                        "(%d unsigned, %d bad or replayed signatures in all)",
                        self.mav.srcSystem, self.mav.srcComponent, rejected - self._sig_logged,
                        self.sig.unsigned_rejected, self.sig.bad_signature)
            self._sig_logged, self._sig_log_t = rejected, now
        bad = self.bad
        if bad > self._bad_logged and now - self._bad_log_t >= BAD_LOG_INTERVAL_S:
            # rate-limited: a noisy or hostile link must not flood the log
            log.warning("port %d/%d: %d bad MAVLink chunks since the last report (%d in all)",
                        self.mav.srcSystem, self.mav.srcComponent, bad - self._bad_logged, bad)
            self._bad_logged, self._bad_log_t = bad, now
        return got

    def _log(self, frame: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write_frame(frame, self._now)

    def _judge(self, frame: bytes) -> int:
        """One whole candidate frame: checked, then taken, refused or skipped (Framer.feed)."""
        msgid, hlen, sysid, compid, signed = frame_header(frame)
        s = self.signing
        if s is not None and not signed and (msgid, sysid, compid) not in s.unsigned_ok:
            if not crc_ok(frame):
                return NOT_A_FRAME
            self.sig.unsigned_rejected += 1
            self._prev = (-1, b"")
            self._log(frame)                # what arrived, even if refused
            return len(frame)
        if msgid in self.ignore:
            if not crc_ok(frame):
                return NOT_A_FRAME
            self.ignored += 1
            self._log(frame)
            return len(frame)
        payload = frame[hlen:hlen + frame[1]]
        twin_of = self.twins.get(msgid)
        if twin_of is not None and self._prev == (twin_of, payload):
            if not crc_ok(frame):
                return NOT_A_FRAME
            self.twins_dropped += 1
            self._log(frame)
            return len(frame)
        if s is not None and not signed:
            self._unsigned_pass = True      # allowed above, by its source
        try:
            m = self.mav.decode(bytearray(frame))
        except M.MAVError as e:
            if str(e.message).startswith("Invalid signature"):
                # a whole frame (its checksum held), refused by its signature
                self.sig.bad_signature += 1
                self._prev = (-1, b"")
                self._log(frame)
                return len(frame) - _SIG_LEN
            if "CRC" in str(e.message):
                return NOT_A_FRAME
            self.framer.undecodable += 1
            self._prev = (-1, b"")
            return len(frame)
        finally:
            self._unsigned_pass = False
        if s is not None:
            if signed:
                self.sig.signed_ok += 1
                key = (frame[-_SIG_LEN], sysid, compid)
                self._good_streams.pop(key, None)
                self._good_streams[key] = None
            else:
                self.sig.unsigned_ok += 1
        self._prev = (msgid, payload)
        self._log(frame)
        self._got.append(m)
        return len(frame)

    def _bound_streams(self) -> None:
        st = self.mav.signing.stream_timestamps
        if len(st) <= MAX_STREAMS:
            return
        for k in [k for k in st if k not in self._good_streams]:
            del st[k]
        # then the streams valid longest ago (replay protection for them restarts from this
        # port's clock, which only moves forward)
        while len(self._good_streams) > MAX_STREAMS // 2:
            old = next(iter(self._good_streams))
            del self._good_streams[old]
            st.pop(old, None)

    def _clock(self, now: float) -> None:
        # Signature timestamps never run back, and a new stream is judged against this clock.
        s = self.mav.signing
        s.timestamp = max(s.timestamp, signing_timestamp(self.epoch_s + now))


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

    def __len__(self) -> int:
        """Commands waiting (the one in flight included)."""
        return len(self._queue)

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
