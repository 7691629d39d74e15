"""MAVLink frames for the fuzz rigs: built by hand (a lying length, a wrong CRC), encoded for
any sender, signed by key holders and forgers, and the seeded generator of hostile inputs
(:class:`Hostile`)."""

from __future__ import annotations

import hashlib
import math
import random
import struct
from collections.abc import Iterable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import signing_timestamp
from onboard import protocol as proto

M = mavlink2

I32_MIN, I32_MAX = -(2 ** 31), 2 ** 31 - 1
#: int32 values a broken or hostile autopilot can put in a degrees*1e7 field.
I32_EXTREMES = (I32_MIN, I32_MAX, I32_MIN + 1, 0, 1, -1, 90 * 10 ** 7 + 1, -90 * 10 ** 7 - 1,
                180 * 10 ** 7 + 1, -180 * 10 ** 7 - 1, 10 ** 9, -10 ** 9)
#: float32 values that break arithmetic: NaN, infinities, the largest finite, tiny, -0.
F_ABSURD = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e38, -1e38, 1e-45, -0.0, 1e7,
            -1e7, 2989.0, 21196.0)
#: Message ids with no definition in the dialect (pymavlink hands them on as UNKNOWN_<id>).
UNKNOWN_IDS = (255, 1000, 9999, 43000, 0xFFFFFF)


# ---------------------------------------------------------------------------------------------
# Framing helpers
def crc_extra(msgid: int) -> int | None:
    """The dialect's CRC extra byte of ``msgid`` (None: not in the dialect)."""
    cls = M.mavlink_map.get(msgid)
    return None if cls is None else cls.crc_extra


def frame_v2(msgid: int, payload: bytes, sysid: int = 1, compid: int = 1, seq: int = 0,
             incompat: int = 0, compat: int = 0, length: int | None = None,
             crc: int | None = None) -> bytes:
    """A MAVLink 2 frame built by hand: ``length`` may lie, ``crc`` may be wrong.

    The CRC defaults to the right one over what is sent (the dialect's CRC extra; 0 for ids the
    dialect does not have).
    """
    n = len(payload) if length is None else length
    head = struct.pack("<BBBBBBBHB", 0xFD, n & 0xFF, incompat & 0xFF, compat & 0xFF, seq & 0xFF,
                       sysid & 0xFF, compid & 0xFF, msgid & 0xFFFF, (msgid >> 16) & 0xFF)
    if crc is None:
        crc = M.x25crc(bytearray(head[1:] + payload + bytes([crc_extra(msgid) or 0]))).crc
    return head + payload + struct.pack("<H", crc & 0xFFFF)


def frames_in(data: bytes | bytearray) -> int:
    """How many frames ``data`` holds: whole MAVLink 2/1 frames end to end, as a rig's own valid
    traffic is (anything else is a bug of the rig: ValueError)."""
    i = n = 0
    while i < len(data):
        if data[i] == 0xFD and i + 2 < len(data):
            i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif data[i] == 0xFE and i + 1 < len(data):
            i += 8 + data[i + 1]
        else:
            raise ValueError(f"not a frame at byte {i}")
        n += 1
    if i != len(data):
        raise ValueError("the last frame is cut short")
    return n


def split_v2(frame: bytes) -> tuple[int, bytes] | None:
    """(msgid, payload) of a well-formed MAVLink 2 frame, None for anything else."""
    if len(frame) < 12 or frame[0] != 0xFD or len(frame) < 12 + frame[1]:
        return None
    return frame[7] | frame[8] << 8 | frame[9] << 16, bytes(frame[10:10 + frame[1]])


class Encoder:
    """Packs messages as MAVLink 2 or 1 frames for any (sysid, compid), advancing the sequence.

    One pymavlink encoder for every sender, one sequence number per sender (65536 at most): a
    fuzz run sends from random identities, and must not itself be what grows.
    """

    def __init__(self) -> None:
        self._mav = M.MAVLink(None)
        self._seq: dict[int, int] = {}

    def __call__(self, msg: Any, sysid: int, compid: int, v1: bool = False) -> bytes:
        """``msg`` framed as sent by ``sysid``/``compid``."""
        mav, key = self._mav, sysid << 8 | compid
        mav.srcSystem, mav.srcComponent, mav.seq = sysid, compid, self._seq.get(key, 0)
        frame = msg.pack(mav, force_mavlink1=v1)
        self._seq[key] = (mav.seq + 1) % 256
        return frame


class SigningEncoder:
    """Packs MAVLink 2 frames signed with ``key`` for any (sysid, compid, link id): what a holder
    of the key can send (timestamps follow ``epoch_s + now``; a wrong key makes forgeries).

    One timestamp for every stream it signs, which only moves forward: so no frame it signs is
    older than one it signed before on the same stream, however the senders interleave.
    """

    def __init__(self, key: bytes, epoch_s: float) -> None:
        self._mav = M.MAVLink(None)
        s = self._mav.signing
        s.secret_key, s.sign_outgoing = key, True
        self.epoch_s = epoch_s
        self._seq: dict[int, int] = {}

    def __call__(self, msg: Any, sysid: int, compid: int, link_id: int, now: float) -> bytes:
        """``msg`` framed and signed as sent by ``sysid``/``compid`` on ``link_id``."""
        mav, key = self._mav, sysid << 8 | compid
        mav.srcSystem, mav.srcComponent, mav.seq = sysid, compid, self._seq.get(key, 0)
        self._stamp(link_id, now)
        frame = bytes(msg.pack(mav))
        self._seq[key] = (mav.seq + 1) % 256
        return frame

    def sign_frame(self, frame: bytes, link_id: int, now: float) -> bytes:
        """An unsigned MAVLink 2 frame built by hand (:func:`frame_v2`, random fields, say)
        signed: its flags and CRC redone, the signature block appended."""
        got = split_v2(frame)
        if got is None:
            return frame
        s = self._stamp(link_id, now)
        head = frame_v2(got[0], got[1], frame[5], frame[6], frame[4], incompat=1)
        block = struct.pack("<BQ", link_id, s.timestamp)[:7]
        sig = hashlib.sha256(s.secret_key + head + block).digest()[:6]
        s.timestamp += 1
        return head + block + sig

    def _stamp(self, link_id: int, now: float) -> Any:
        s = self._mav.signing
        s.link_id = link_id
        s.timestamp = max(s.timestamp, signing_timestamp(self.epoch_s + now))
        return s


#: A key that is not the swarm's: what a forger signs with.
WRONG_KEY = bytes(32)


class SignedPeers:
    """What everyone around a signed target sends: key holders (one :class:`SigningEncoder`
    for all of them, so their streams' timestamps never run back), a forger with
    :data:`WRONG_KEY`, senders that do not sign, and each port's last valid frame (to replay).

    A rig signs its valid traffic with :meth:`signed` and records what it delivered intact
    with :meth:`delivered`; :meth:`hostile` makes the frames each of which one signing counter
    must count (:data:`KINDS`).
    """

    #: ``unsigned``, ``wrong_key``, ``replay`` (the port's last delivered valid frame again),
    #: ``forged_source`` (signed with the key, from a source the port does not take).
    KINDS = ("unsigned", "wrong_key", "replay", "forged_source")

    def __init__(self, key: bytes, epoch_s: float) -> None:
        self.key = key
        self.signer = SigningEncoder(key, epoch_s)
        self.forger = SigningEncoder(WRONG_KEY, epoch_s)
        self.plain = Encoder()
        self.last: dict[str, bytes] = {}

    def signed(self, msg: Any, sysid: int, compid: int, link_id: int, now: float) -> bytes:
        """``msg`` signed by a key holder."""
        return self.signer(msg, sysid, compid, link_id, now)

    def delivered(self, port: str, frame: bytes) -> None:
        """``frame`` (valid, signed) was handed to the target on ``port``."""
        self.last[port] = frame

    def hostile(self, kind: str, port: str, msg: Any, sysid: int, compid: int, link_id: int,
                now: float) -> bytes:
        """A frame of ``kind`` (:data:`KINDS`) carrying ``msg`` (``replay``: the port's last
        valid frame; ``forged_source``: the caller gives the source the port refuses)."""
        if kind == "unsigned":
            return self.plain(msg, sysid, compid)
        if kind == "wrong_key":
            return self.forger(msg, sysid, compid, link_id, now)
        if kind == "replay":
            return self.last[port]
        if kind == "forged_source":
            return self.signer(msg, sysid, compid, link_id, now)
        raise ValueError(f"unknown signing kind {kind!r}")


# ---------------------------------------------------------------------------------------------
# Hostile input generators
class Hostile:
    """Seeded source of hostile byte strings and absurd values."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def pick(self, seq: Iterable[Any]) -> Any:
        """One element of ``seq``."""
        s = seq if isinstance(seq, list | tuple) else list(seq)
        return s[self.rng.randrange(len(s))]

    def f32(self) -> float:
        """An absurd float32 half the time, else an ordinary one."""
        r = self.rng
        return self.pick(F_ABSURD) if r.random() < 0.5 else r.uniform(-1e4, 1e4)

    def i32(self) -> int:
        """An int32 extreme half the time, else a random int32."""
        r = self.rng
        return self.pick(I32_EXTREMES) if r.random() < 0.5 else r.randint(I32_MIN, I32_MAX)

    def uint(self, bits: int) -> int:
        """0, the maximum or a random value of an unsigned field of ``bits`` bits."""
        r, top = self.rng, (1 << bits) - 1
        return self.pick((0, top, top - 1, 1)) if r.random() < 0.4 else r.randint(0, top)

    def random_bytes(self, max_len: int = 300) -> bytes:
        """Noise, often starting with (or sprinkled with) a MAVLink start marker."""
        r = self.rng
        data = bytearray(r.randbytes(r.randint(1, max_len)))
        if r.random() < 0.6:
            data[0] = self.pick((0xFD, 0xFE))
        for _ in range(r.randint(0, 3)):
            data[r.randrange(len(data))] = self.pick((0xFD, 0xFE))
        return bytes(data)

    # -- mutations of one valid frame (MAVLink 2 unless it starts with 0xFE)
    def truncated(self, frame: bytes) -> bytes:
        """The frame cut short."""
        return frame[:self.rng.randrange(1, len(frame))]

    def bit_flipped(self, frame: bytes) -> bytes:
        """One to four bits flipped anywhere."""
        b = bytearray(frame)
        for _ in range(self.rng.randint(1, 4)):
            b[self.rng.randrange(len(b))] ^= 1 << self.rng.randrange(8)
        return bytes(b)

    def wrong_crc(self, frame: bytes) -> bytes:
        """Header and payload intact, checksum wrong."""
        crc = struct.unpack("<H", frame[-2:])[0]
        bad = (crc + self.rng.randint(1, 0xFFFF)) & 0xFFFF
        return frame[:-2] + struct.pack("<H", bad)

    def length_lie(self, frame: bytes) -> bytes:
        """The length byte claims more than the frame holds: the parser waits and swallows."""
        b = bytearray(frame)
        b[1] = self.rng.randint(min(b[1] + 1, 255), 255)
        return bytes(b)

    def oversize(self, frame: bytes) -> bytes:
        """MAVLink 2 with a payload padded to up to 255 bytes, CRC right: only the size is odd."""
        got = split_v2(frame)
        if got is None:
            return self.length_lie(frame)
        msgid, payload = got
        extra = self.rng.randbytes(self.rng.randint(1, 255 - len(payload))) \
            if len(payload) < 255 else b""
        return frame_v2(msgid, payload + extra, frame[5], frame[6], frame[4])

    def flags(self, frame: bytes) -> bytes:
        """Random incompat flags (unknown bits, or 'signed' with a garbage signature)."""
        got = split_v2(frame)
        if got is None:
            return self.bit_flipped(frame)
        msgid, payload = got
        if self.rng.random() < 0.5:
            return frame_v2(msgid, payload, frame[5], frame[6], frame[4], incompat=1) + \
                self.rng.randbytes(13)
        return frame_v2(msgid, payload, frame[5], frame[6], frame[4],
                        incompat=self.rng.randint(2, 255))

    def unknown_id(self, frame: bytes) -> bytes:
        """The same payload under a message id the dialect does not define."""
        got = split_v2(frame)
        payload = got[1] if got else frame[6:-2]
        return frame_v2(self.pick(UNKNOWN_IDS), payload, frame[5], frame[6])

    def random_fields(self, msgid: int, sysid: int, compid: int) -> bytes:
        """A frame of ``msgid`` whose payload bytes are random, under a correct CRC."""
        size = M.mavlink_map[msgid].unpacker.size
        return frame_v2(msgid, self.rng.randbytes(self.rng.randint(1, size)), sysid, compid,
                        self.rng.randrange(256))

    def mutate(self, frame: bytes) -> tuple[str, bytes]:
        """One random mutation of a valid frame, with its kind."""
        kind = self.pick(MUTATIONS)
        return kind, getattr(self, kind)(frame)

    def fragments(self, data: bytes) -> list[bytes]:
        """Valid bytes split at random points, as a serial port delivers them."""
        cuts = sorted(self.rng.sample(range(1, len(data)), min(len(data) - 1,
                                                               self.rng.randint(1, 4))))
        return [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]

    # -- our TUNNEL payloads (onboard.protocol), bypassing the constructors' checks
    def tunnel(self, ours: bool = True) -> Any:
        """A TUNNEL message with an absurd payload of one of our types, or of another type."""
        r = self.rng
        ptype = self.pick(list(proto.PAYLOADS)) if ours and r.random() < 0.85 else \
            self.pick((0, 1, 32767, 32768, 0x8D00, 0x8D06, 0xFFFF, r.randrange(65536)))
        body = self._payload_body(ptype)
        length = len(body)
        roll = r.random()
        if roll < 0.15:
            length = r.randint(0, 255)             # the length field lies (up to 255 > 128)
        elif roll < 0.25:
            body, length = r.randbytes(r.randint(0, 128)), r.randint(0, 128)
        return M.MAVLink_tunnel_message(r.randrange(256), r.randrange(256), ptype,
                                        length & 0xFF, list(body[:128].ljust(128, b"\0")))

    def _payload_body(self, ptype: int) -> bytes:
        r, f, u = self.rng, self.f32, self.uint
        if ptype == proto.Floodmin.TYPE:
            return struct.pack(proto.Floodmin.FMT, u(32), u(8), u(8), u(8),
                               self.pick((-1.0, -1e-30, 0.0, 3.0e38, math.nan, math.inf, f())),
                               u(8))
        if ptype == proto.Event.TYPE:
            return struct.pack(proto.Event.FMT, u(32), f(), f())
        if ptype == proto.XHat.TYPE:
            return struct.pack(proto.XHat.FMT, u(32), u(8), f(), f(), f(), f())
        if ptype == proto.Plan.TYPE:
            n = r.randint(0, 30)
            links = b"".join(struct.pack(proto.Plan.LINK, u(8),
                                         self.pick((-100.0, -1.0, math.nan, -math.inf, f())))
                             for _ in range(n))
            claimed = n if r.random() < 0.6 else u(8)   # the count may lie
            return struct.pack(proto.Plan.HEAD, u(32), u(8), u(8), f(), f(), claimed) + links
        if ptype == proto.PlanAck.TYPE:
            return struct.pack(proto.PlanAck.FMT, u(32), u(8), u(8))
        return r.randbytes(r.randint(0, 128))


MUTATIONS = ("truncated", "bit_flipped", "wrong_crc", "length_lie", "oversize", "flags",
             "unknown_id")
