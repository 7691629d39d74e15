"""Hostile-input fuzzing of the agent, the ground station and the simulated vehicle.

Three targets, each behind a *rig* that owns the object under test and the valid traffic around
it, each also run with MAVLink 2 signing on where the target signs (``*_signed``):

``agent`` (``agent_signed``; ``agent_all``: with the autopilot's mode and clock spoofs)
    ``onboard.agent.Agent`` flying a ``SimVehicle`` (its ``"autopilot"`` port), with two
    scripted neighbours on its radio ports (SiK ``RADIO_STATUS`` at 1 Hz, their position, and a
    Floodmin reply to every round, so periods complete) and an event source on ``"events"``.
    Hostile input goes to any of its ports.  Signed (:class:`AgentRig` ``signed=True``): the
    agent holds the swarm's key, the neighbours and the event source sign with the link ids
    their own ports would use, the radios' reports stay unsigned from 51/68 (SiK cannot sign),
    the autopilot link stays unsigned (as ArduPilot's by default); hostile frames are signed by
    key holders (absurd content), or unsigned, signed with a wrong key, replayed, or signed
    with the key from a source that is not the port's neighbour, and each of those must move
    its counter.
``vehicle`` (``vehicle_signed``)
    ``sitl.vehicle.SimVehicle`` with a ground station on SERIAL0 and a companion on SERIAL2
    (heartbeats, streams, bring-up, setpoints).  Hostile input goes to any serial port.
    Signed: the vehicle holds the key as ArduPilot stores it, its peers sign with the port as
    the link id, and on SERIAL1/2 (SERIAL0 takes anything, as ArduPilot's channel 0) hostile
    frames also include unsigned, wrong-key and replayed ones.
``gcs`` (``gcs_signed``)
    The real ground-station service, ``groundstation.service.GroundStation`` (its
    ``groundstation.link.GcsLink`` per agent port), with a fixed base and three robots on a
    radio-link chain (:class:`GcsRig`): HEARTBEATs, PLAN_ACKs, and at every probe the robots'
    XHATs of the next period, which must be projected and reach every agent as PLANs.
    Hostile input goes to the agent ports (and the forward port, and an unknown port): besides
    the mutations below, XHATs with NaN/inf (refused at decode: counted), 10 km away or at
    float32 extremes, late, huge or wrapped ("negative") periods, other agents' ids and system
    ids, PLAN_ACKs of unknown periods, XHAT storms, reads that always end mid-frame, and on the
    signed station unsigned, forged, replayed and key holders' frames from other sources.
    (The planner's configuration and plan files, which the station reads at start, are fuzzed
    by hypothesis in ``tests/test_fuzz.py``.)

Hostile inputs (:class:`Hostile`): random bytes; valid MAVLink 2 and 1 frames truncated,
bit-flipped, with a wrong CRC, with a length byte that lies or an oversize payload (CRC
recomputed, so only the length is wrong), with random incompat flags or a garbage signature,
with an unknown message id, with random field bytes under a correct CRC; valid frames split
across reads; and valid frames with absurd values (extreme and out-of-range lat/lon, NaN and
inf where a field is a float, ``RADIO_STATUS`` 255 storms and 0/0, setpoints 10 km or
10,000 km away or NaN, our TUNNEL payloads with NaN, negative or huge numbers, unknown types
and wrong lengths, commands with NaN/inf parameters).  ``GLOBAL_POSITION_INT`` carries int32
degrees*1e7 and millimetres, so NaN cannot travel in it: a C autopilot casting NaN to int32
sends INT32_MIN, which the generators send instead, with the other int32 extremes.

:func:`run` feeds ``n`` inputs, one per step of valid traffic, and after every batch checks:

* no exception escaped (each is kept with the input that raised it, for a reproducer);
* memory: every buffer, queue, dict and log list the rig names in ``sizes()`` is compared with
  its cap in ``caps()``; optionally ``tracemalloc`` measures the growth after warm-up;
* valid traffic still flows: ``probe()`` sends fresh valid frames until one is reflected in the
  target's state (a heartbeat's time, a position, a radio report, an event, a command's
  ``COMMAND_ACK``, a projection and its ``PLAN`` s at every agent); it fails after
  ``PROBE_LIMIT`` frames, and the report keeps the most one probe needed;
* invalid input is counted (the targets' own counters, in ``rejected()``) and logged (warnings
  from the project's loggers, counted by :class:`LogCounter` while the run lasts).

``run(..., hostile=False)`` runs the same rig, seed, steps and probes without hostile input:
the baseline a rig's :meth:`~AgentRig.checks` compares the fuzzed run's health with.
:func:`checks` gives every figure that must hold beside its bound (:class:`Check`), for the
tests and ``bench/fuzz.py`` alike.

Everything is seeded: the same seed gives the same inputs and the same report (but wall time).
"""

from __future__ import annotations

import hashlib
import logging
import math
import operator
import random
import struct
import time
import traceback
import tracemalloc
import warnings
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any, ClassVar, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import MAX_STREAMS, signing_timestamp
from groundstation.planner import Band, Channel, Flow, Node, PlanRequest, Settings
from groundstation.service import (
    FORWARD_MAX,
    KEPT_DELIVERIES,
    LOG_EVERY_S,
    MAX_PENDING_PERIODS,
    MAX_PLANNERS,
    PERIODS_AHEAD,
    AgentEntry,
    GcsConfig,
    GroundStation,
)
from onboard import protocol as proto
from onboard.agent import AUTOPILOT, EVENT_HORIZON, EVENTS, Agent, AgentConfig, PeriodTiming
from onboard.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from onboard.rssi import SIK_COMPID, SIK_SYSID
from onboard.signing import RADIO_REPORT_IDS
from sitl import vehicle_params as vp
from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_signing import MAX_STREAMS as VEHICLE_MAX_STREAMS

M = mavlink2
log = logging.getLogger(__name__)

#: Longest MAVLink frame: 10 header + 255 payload + 2 CRC + 13 signature bytes.
MAX_FRAME = 280
#: Valid frames a probe may send before the target must have reflected one.
PROBE_LIMIT = 64
#: Loggers whose warnings count as "invalid input logged".
PROJECT_LOGGERS = ("onboard", "sitl", "groundstation", "radio_sim")
#: Home of the rigs' vehicles and origin of their shared frame (ArduPilot SITL's CMAC).
HOME = Geodetic(-35.363262, 149.165237, 584.0)
EPOCH = 1_765_000_000.0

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


def _taken(port: Any) -> int:
    """Frames a MavPort has taken: decoded, or delimited as ones it does not read."""
    return port.received + port.ignored + port.twins_dropped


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


# ---------------------------------------------------------------------------------------------
# Logging and reports
class LogCounter(logging.Handler):
    """Counts WARNING-and-above records per logger name, and prints nothing."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.counts: Counter[str] = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        """Count one record."""
        self.counts[record.name] += 1

    def install(self) -> Callable[[], None]:
        """Capture the project's loggers (not propagated while the run lasts); returns undo."""
        saved = []
        for name in PROJECT_LOGGERS:
            lg = logging.getLogger(name)
            saved.append((lg, lg.propagate))
            lg.addHandler(self)
            lg.propagate = False

        def undo() -> None:
            for lg, prop in saved:
                lg.removeHandler(self)
                lg.propagate = prop
        return undo


@dataclass
class Failure:
    """An exception that escaped a target, with the input that raised it."""

    kind: str
    port: str
    error: str
    data_hex: str
    where: str = ""


@dataclass
class Report:
    """What one fuzz run fed and found."""

    target: str
    seed: int
    inputs: int = 0      # hostile inputs fed (0 in a run without them)
    steps: int = 0       # steps of valid traffic after the warm-up, one per input
    batch: int = 0       # steps between checks (each with a probe)
    kinds: dict[str, int] = field(default_factory=dict)
    exceptions: int = 0
    failures: list[Failure] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    rejected_total: int = 0
    logged_warnings: int = 0
    probes: int = 0
    probe_failures: int = 0
    max_probe_frames: int = 0
    max_sizes: dict[str, int] = field(default_factory=dict)
    caps: dict[str, int] = field(default_factory=dict)
    over_cap: dict[str, int] = field(default_factory=dict)
    health: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    rss_growth_bytes: int | None = None
    memory_growth_bytes: int | None = None
    memory_peak_growth_bytes: int | None = None

    @property
    def ok(self) -> bool:
        """No exception, every probe answered, every size under its cap."""
        return not self.exceptions and not self.probe_failures and not self.over_cap

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        d = asdict(self)
        d["failures"] = d["failures"][:5]
        d["ok"] = self.ok
        d["inputs_per_s"] = self.inputs / self.seconds if self.seconds > 0 else None
        return d


#: Valid frames lost to framing.  Nothing valid is lost to noise, with one exception no MAVLink
#: parser escapes (ArduPilot's, pymavlink's): the CRC is 16 bits, so a false start in noise
#: passes it about once in 65,536 candidates, and the false frame swallows what it spans,
#: valid frames included.  Measured over 100,000 inputs (agents and vehicles, signed and not;
#: the stations over 20,000): one probe of 100 needed a second frame (the signed vehicle's),
#: no valid frame of the rigs' own traffic was lost.  So a probe may need one frame more, and
#: one valid frame per 10,000 inputs (and one) may be lost; the framing before the one Framer
#: lost 27% of the agent's (signed or not) and its probes needed 6-12 frames, over 3000 inputs.
PROBE_FRAMES = 2
LOST_PER_INPUTS = 10_000


def lost_bound(inputs: int) -> int:
    """Valid frames a run of ``inputs`` hostile inputs may lose (:data:`LOST_PER_INPUTS`)."""
    return 1 + inputs // LOST_PER_INPUTS


#: The comparisons a :class:`Check` makes.
_OPS: dict[str, Callable[[Any, Any], bool]] = {">=": operator.ge, "<=": operator.le,
                                               "==": operator.eq}


@dataclass(frozen=True)
class Check:
    """One figure of a run beside its bound: ``value op bound`` must hold."""

    value: Any
    op: str
    bound: Any

    @property
    def ok(self) -> bool:
        """The figure is within its bound."""
        return self.value is not None and bool(_OPS[self.op](self.value, self.bound))

    def as_dict(self) -> dict[str, Any]:
        """``{"value", "bound", "op", "ok"}``."""
        return {"value": self.value, "bound": self.bound, "op": self.op, "ok": self.ok}


#: Growth of the resident size over a run after warm-up (``Report.rss_growth_bytes``), and of
#: Python's traced memory (``memory_growth_bytes``), allowed: see :func:`checks`.  What grows
#: at all is bounded (caps) or one record per period; measured, the most was the station's
#: (compiled planners for new node sets, its records): 4.6 MB resident over 20,000 inputs,
#: 2.9 MB traced over 10,000 (the agent: 12 kB resident over 100,000, 0.2 MB traced over
#: 10,000).  The bounds are about three times the station's growth extrapolated to the bench's
#: 100,000 and 10,000 inputs, and a leak of 1 kB per input exceeds them.
RSS_GROWTH_BOUND = 64 * 2**20
TRACED_GROWTH_BOUND = 8 * 2**20


def checks(rig: Rig, rep: Report, baseline: Report | None = None,
           traced: Report | None = None) -> dict[str, Check]:
    """Every figure of ``rep`` (a run of ``rig``) that must hold, beside its bound.

    For every target: no exception, every probe answered within ``rig.PROBE_FRAMES`` valid
    frames, every size under its cap, memory growth under :data:`RSS_GROWTH_BOUND` (when
    measured) and, for a ``traced`` run of the same rig, :data:`TRACED_GROWTH_BOUND`; then the
    rig's own health figures (``rig.checks``), against ``baseline`` (the same rig and seed
    run with ``hostile=False``) where the rig needs one.
    """
    out = {"exceptions": Check(rep.exceptions, "==", 0),
           "probes": Check(rep.probes, "==", -(-rep.steps // max(rep.batch, 1))),
           "probe_failures": Check(rep.probe_failures, "==", 0),
           "max_probe_frames": Check(rep.max_probe_frames, "<=", rig.PROBE_FRAMES),
           "sizes_over_cap": Check(len(rep.over_cap), "==", 0)}
    if rep.rss_growth_bytes is not None:
        out["rss_growth_bytes"] = Check(rep.rss_growth_bytes, "<=", RSS_GROWTH_BOUND)
    if traced is not None:
        out["traced.exceptions"] = Check(traced.exceptions, "==", 0)
        out["traced.memory_growth_bytes"] = Check(traced.memory_growth_bytes, "<=",
                                                  TRACED_GROWTH_BOUND)
    out.update(rig.checks(rep, baseline))
    return out


def failed(cs: dict[str, Check]) -> dict[str, dict[str, Any]]:
    """The checks that do not hold (for an assertion's message)."""
    return {k: c.as_dict() for k, c in cs.items() if not c.ok}


@dataclass
class Input:
    """One hostile input: its kind, where it goes, and what (byte chunks, or a document)."""

    kind: str
    port: str
    chunks: list[Any]


class ProbeError(AssertionError):
    """Valid traffic was not reflected within :data:`PROBE_LIMIT` frames."""


class Rig(Protocol):
    """A target with its valid traffic (see the module docstring)."""

    name: str
    #: Most valid frames one probe may need (:func:`checks`).
    PROBE_FRAMES: ClassVar[int]
    #: :meth:`checks` compares with a run of the same rig and seed without hostile input.
    NEEDS_BASELINE: ClassVar[bool]

    def next_input(self, h: Hostile) -> Input:
        """The next hostile input."""

    def feed(self, inp: Input) -> None:
        """Hand the input to the target."""

    def tick(self) -> None:
        """One step of valid traffic (and of time)."""

    def probe(self) -> int:
        """Valid frames needed until one was reflected; raises :class:`ProbeError`."""

    def rejected(self) -> dict[str, int]:
        """The target's counters of rejected input."""

    def sizes(self) -> dict[str, int]:
        """Current lengths of everything that could grow."""

    def caps(self) -> dict[str, int]:
        """Upper bounds for :meth:`sizes`."""

    def health(self) -> dict[str, Any]:
        """A few numbers that show the target still works (periods run, vehicle answers)."""

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """The health figures of ``rep`` (a run of this rig) that must hold."""


def run(rig: Rig, n: int, seed: int = 0, batch: int = 1000, warmup_ticks: int = 0,
        trace_memory: bool = False, keep_failures: int = 20, hostile: bool = True) -> Report:
    """Feed ``n`` hostile inputs into ``rig``, checking after every ``batch`` (module docstring).

    ``hostile=False``: the same ``n`` steps of valid traffic and the same probes, without the
    inputs: what the rig does unfuzzed (the baseline of :func:`checks`).
    """
    h = Hostile(seed)
    idle = Input("none", "", [])
    rep = Report(rig.name, seed, batch=batch)
    counter = LogCounter()
    undo = counter.install()
    kinds: Counter[str] = Counter()
    try:
        for _ in range(warmup_ticks):
            rig.tick()
        mem0 = None
        if trace_memory:
            tracemalloc.start()
            mem0 = tracemalloc.get_traced_memory()[0]
        rss0 = rss_peak = _rss()
        t0 = time.perf_counter()
        for i in range(n):
            inp = rig.next_input(h) if hostile else idle
            kinds[inp.kind] += hostile
            stages = (lambda inp=inp: rig.feed(inp), rig.tick) if hostile else (rig.tick,)
            for stage in stages:
                try:
                    stage()
                except Exception as e:   # the whole point: keep going and keep the input
                    rep.exceptions += 1
                    if len(rep.failures) < keep_failures:
                        rep.failures.append(_failure(inp, e))
            if (i + 1) % batch == 0 or i + 1 == n:
                _check(rig, rep)
                rss_peak = max(rss_peak, _rss()) if rss0 is not None else None
        rep.seconds = time.perf_counter() - t0
        if rss0 is not None:
            rep.rss_growth_bytes = rss_peak - rss0
        rep.inputs, rep.steps = (n if hostile else 0), n
        if trace_memory and mem0 is not None:
            cur, peak = tracemalloc.get_traced_memory()
            rep.memory_growth_bytes = cur - mem0
            rep.memory_peak_growth_bytes = peak - mem0
    finally:
        if trace_memory and tracemalloc.is_tracing():
            tracemalloc.stop()
        undo()
    rep.kinds = {k: v for k, v in sorted(kinds.items()) if v}
    rep.rejected = rig.rejected()
    rep.rejected_total = sum(rep.rejected.values())
    rep.logged_warnings = sum(counter.counts.values())
    rep.caps = rig.caps()
    rep.health = rig.health()
    return rep


def _rss() -> int | None:
    """Resident set size of this process in bytes (Linux), None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _failure(inp: Input, e: BaseException) -> Failure:
    data = b"".join(c for c in inp.chunks if isinstance(c, bytes | bytearray))
    text = data.hex() if data else repr(inp.chunks)[:2000]
    return Failure(inp.kind, inp.port, f"{type(e).__name__}: {e}", text, _where(e))


def _where(e: BaseException) -> str:
    """Innermost frame of the project's own code in the traceback."""
    root = str(Path(__file__).resolve().parents[1])
    last = ""
    for fs in traceback.extract_tb(e.__traceback__):
        # (the virtualenv may live inside the repository: its packages are not ours)
        if fs.filename.startswith(root) and not fs.filename.endswith("fuzz.py") \
                and "site-packages" not in fs.filename:
            last = f"{Path(fs.filename).relative_to(root)}:{fs.lineno} {fs.name}"
    return last


def _check(rig: Rig, rep: Report) -> None:
    for k, v in rig.sizes().items():
        rep.max_sizes[k] = max(rep.max_sizes.get(k, 0), v)
    for k, cap in rig.caps().items():
        if rep.max_sizes.get(k, 0) > cap:
            rep.over_cap[k] = rep.max_sizes[k]
    rep.probes += 1
    try:
        rep.max_probe_frames = max(rep.max_probe_frames, rig.probe())
    except ProbeError as e:
        rep.probe_failures += 1
        if len(rep.failures) < 20:
            rep.failures.append(Failure("probe", "", str(e), ""))
    except Exception as e:
        rep.exceptions += 1
        rep.probe_failures += 1
        if len(rep.failures) < 20:
            rep.failures.append(Failure("probe", "", f"{type(e).__name__}: {e}", ""))


def _parser_len(port: Any) -> int:
    """Bytes a port's framer holds (a MavPort, a GcsLink or a vehicle port): at most the start
    of one frame."""
    return int(getattr(port, "port", port).framer.pending)


def _parse(rx: Any, data: bytes) -> list[Any]:
    return rx.parse_buffer(data) or []


# ---------------------------------------------------------------------------------------------
# Agent
#: Link ids the agent's peers sign with, as their own ports would: an agent numbers its ports
#: autopilot 0, events 1, then its radios (a leaf's one radio: 2); the ground station numbers
#: its links to the agents from 0.
NEIGHBOUR_LINK_ID = 2
EVENT_LINK_ID = 0
#: The event source's identity (a ground station's companion component).
EVENT_SOURCE = (200, 1)


class _Neighbour:
    """A scripted neighbour behind a SiK radio: reports, its position, Floodmin replies.

    With ``peers`` (a signed swarm) it signs what it sends and checks the agent's signatures;
    its radio's reports stay unsigned (SiK cannot sign).
    """

    def __init__(self, nid: int, east_north: tuple[float, float], seed: int, port: str,
                 peers: SignedPeers | None = None) -> None:
        self.id = nid
        self.port = port
        self.peers = peers
        self.enc = Encoder()
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        if peers is not None:
            self.rx.signing.secret_key = peers.key   # unsigned or forged from the agent: bad
        self.rng = random.Random(seed)
        g = _geo(east_north)
        self.lat, self.lon = round(g[0] * 1e7), round(g[1] * 1e7)
        self.next_report = 0.0
        self.next_pos = 0.5
        self.bad_from_agent = 0
        self.floodmin_heard = 0

    def frame(self, msg: Any, now: float) -> bytes:
        """``msg`` as this neighbour sends it (signed in a signed swarm)."""
        if self.peers is None:
            return self.enc(msg, self.id, proto.AGENT_COMPID)
        f = self.peers.signed(msg, self.id, proto.AGENT_COMPID, NEIGHBOUR_LINK_ID, now)
        self.peers.delivered(self.port, f)      # the caller hands it to the agent at once
        return f

    def hear(self, data: bytes, now: float) -> bytes:
        """The agent's bytes on this link; the replies."""
        out = b""
        for m in _parse(self.rx, data):
            if m.get_type() == "BAD_DATA":
                self.bad_from_agent += 1
            elif m.get_type() == "TUNNEL":
                p = proto.decode_tunnel(m)
                if isinstance(p, proto.Floodmin):
                    self.floodmin_heard += 1
                    # a leaf: the agent is its one neighbour, so its minimum covers one hop
                    # more than the agent's message did
                    best_dist, best_id = min((1.0e6, self.id), (p.best_dist, p.best_id))
                    reply = proto.Floodmin(p.period, p.round, best_id, self.id, best_dist,
                                           p.reach + 1)
                    out += self.frame(reply.to_tunnel(), now)
        return out

    def tick(self, now: float) -> bytes:
        """What this neighbour's side sends by ``now``."""
        out = b""
        if now >= self.next_report:
            self.next_report = now + 1.0
            r = self.rng
            out += self.enc(M.MAVLink_radio_status_message(
                r.randint(110, 130), r.randint(90, 110), 100, r.randint(18, 24),
                r.randint(18, 24), 0, 0), SIK_SYSID, SIK_COMPID)
        if now >= self.next_pos:
            self.next_pos = now + 1.0
            out += self.frame(M.MAVLink_global_position_int_message(
                int(now * 1000) & 0xFFFFFFFF, self.lat, self.lon, 0, 20000, 0, 0, 0, 65535),
                now)
        return out


def _geo(east_north: tuple[float, float]) -> tuple[float, float]:
    g = ned_to_geodetic(HOME, east_north[1], east_north[0], 0.0)
    return g.lat, g.lon


class AgentRig:
    """The onboard agent flying a simulated vehicle, with two neighbours and an event source.

    ``signed``: the swarm signs (module docstring); hostile frames then also include the
    :data:`SignedPeers.KINDS`, each of which must move its counter (``health()``'s
    ``counted_inputs`` and ``uncounted``, as :class:`GcsRig`).
    """

    RADIOS: ClassVar[dict[str, int]] = {"link1-2": 2, "link1-3": 3}
    KEY = bytes(range(100, 132))            # the fuzzed swarm's signing key
    PROBE_FRAMES = PROBE_FRAMES
    NEEDS_BASELINE = True
    #: The fuzzed run must reach at least this share of the unfuzzed run's Floodmin-complete
    #: periods (:meth:`checks`).  Hostile Floodmin messages in a neighbour's name (valid
    #: frames with an absurd reach or round) may spoil a period's round; measured, none did:
    #: 70 of 70 complete over 100,000 inputs (seed 0, signed and not), 15 of 15 over 20,000
    #: (seeds 0-3), as unfuzzed.  0.9 leaves one spoiled period in ten, and still fails the
    #: framing that lost frames after garbage (2 of 3 complete over 3000 signed inputs).
    FLOODMIN_SHARE = 0.9

    def __init__(self, seed: int = 0, dt: float = 0.02, state_spoofs: bool = False,
                 signed: bool = False) -> None:
        """``state_spoofs``: also send what a (broken) autopilot could say about its state:
        heartbeats in other modes and absurd ``SYSTEM_TIME`` clocks.  A mode other than GUIDED
        is obeyed as a pilot taking over, which ends the period (by design, so such a run does
        not keep pace with an unfuzzed one); one absurd clock alone is ignored
        (``test_agent_periods_survive_one_absurd_clock``).  Messages other than TUNNEL on the
        events port (a ground station's heartbeat) are always sent: the agent ignores them
        (``test_agent_survives_a_heartbeat_on_the_events_port``)."""
        self.name = "agent" + ("_all" if state_spoofs else "") + ("_signed" if signed else "")
        self.dt = dt
        self.now = 0.0
        self.state_spoofs = state_spoofs
        self.signed = signed
        self.peers = SignedPeers(self.KEY, EPOCH) if signed else None
        self.vehicle = SimVehicle(VehicleConfig(sysid=1, home=HOME, seed=seed, ports=3,
                                                epoch_unix=EPOCH))
        # the autopilot link stays unsigned (sign_autopilot off), as ArduPilot's by default
        self.cfg = AgentConfig(id=1, sysid=1, origin=HOME, radios=dict(self.RADIOS),
                               start=(0.0, 0.0), mission_start_unix=EPOCH + 20.0, seed=seed,
                               altitude_m=10.0, signing_key=self.KEY if signed else None,
                               # the 29 s periods the rig's run lengths were set for
                               timing=PeriodTiming(move_s=5.0))
        self.agent = Agent(self.cfg, epoch_s=EPOCH)   # signature timestamps: the shared clock
        self.neighbours = {"link1-2": _Neighbour(2, (40.0, 0.0), seed + 2, "link1-2",
                                                 self.peers),
                           "link1-3": _Neighbour(3, (0.0, 40.0), seed + 3, "link1-3",
                                                 self.peers)}
        self.enc = Encoder()
        self.tap = M.MAVLink(None)           # checks what the agent sends its autopilot
        self.tap.robust_parsing = True
        self.bad_to_vehicle = 0
        self._last_k: int | None = None
        self._probe_no = 0
        self.valid_events = 0
        self.expected: Counter[str] = Counter()
        self.uncounted: Counter[str] = Counter()
        self._expect: Callable[[], int] | None = None
        self.valid_sent: Counter[str] = Counter()
        self.valid_lost: Counter[str] = Counter()

    def _signs(self, port: str) -> bool:
        return self.signed and port != AUTOPILOT

    def frame(self, port: str, msg: Any, sysid: int, compid: int, v1: bool = False) -> bytes:
        """``msg`` from ``sysid``/``compid`` as sent on ``port``: signed by a key holder on a
        signed port, except MAVLink 1 (which cannot be) and the radio's own reports."""
        if not self._signs(port) or v1 or ((sysid, compid) == (SIK_SYSID, SIK_COMPID)
                                            and msg.id in RADIO_REPORT_IDS):
            return self.enc(msg, sysid, compid, v1=v1)
        link_id = EVENT_LINK_ID if port == EVENTS else NEIGHBOUR_LINK_ID
        return self.peers.signed(msg, sysid, compid, link_id, self.now)

    # -- valid traffic
    def _deliver_valid(self, port: str, data: bytes, now: float) -> None:
        """The rig's own valid traffic: every frame of it must be taken, whatever hostile input
        came before (a parser holding a false start must resync and lose nothing)."""
        p = self.agent.ports[port]
        before = _taken(p)
        self.agent.deliver(port, data, now)
        n = frames_in(data)
        self.valid_sent[port] += n
        self.valid_lost[port] += max(0, n - (_taken(p) - before))

    def tick(self) -> None:
        """Advance by ``dt``: vehicle, neighbours, event source, agent."""
        self.now += self.dt
        now, a = self.now, self.agent
        data = self.vehicle.poll(now).get(2)
        if data:
            self._deliver_valid(AUTOPILOT, data, now)
        for port, nb in self.neighbours.items():
            d = nb.tick(now)
            if d:
                self._deliver_valid(port, d, now)
        self._announce(now)
        for port, d in a.run(now).items():
            if port == AUTOPILOT:
                self.bad_to_vehicle += sum(m.get_type() == "BAD_DATA"
                                           for m in _parse(self.tap, d))
                self.vehicle.receive_bytes(2, d, now)
            elif port in self.neighbours:
                reply = self.neighbours[port].hear(d, now)
                if reply:
                    self._deliver_valid(port, reply, now)

    def _announce(self, now: float) -> None:
        unix = self.agent.shared_time(now)
        if unix is None:
            return
        p = self.cfg.timing.period_s
        k = math.floor((unix - self.cfg.mission_start_unix) / p)
        if k != self._last_k:
            self._last_k = k
            ev = proto.Event((k + 1) % 2 ** 32, 30.0, 20.0).to_tunnel()
            f = self.frame(EVENTS, ev, *EVENT_SOURCE)
            if self.peers is not None:
                self.peers.delivered(EVENTS, f)
            self._deliver_valid(EVENTS, f, now)
            self.valid_events += 1

    # -- hostile input
    def next_input(self, h: Hostile) -> Input:
        """A hostile input for one of the agent's ports."""
        r = h.rng
        self._expect = None
        x = r.random()
        port = AUTOPILOT if x < 0.35 else EVENTS if x < 0.55 else h.pick(list(self.RADIOS))
        roll = r.random()
        if roll < 0.15:
            return Input("random", port, [h.random_bytes()])
        if self._signs(port) and roll >= 0.9:
            return self._counted(h, port)
        frame, v1 = self._valid_frame(h, port)
        if roll < 0.55:
            kind, data = h.mutate(frame)
            return Input(kind, port, [data])
        if roll < 0.65:
            return Input("fragmented", port, h.fragments(frame + self._valid_frame(h, port)[0]))
        if roll < 0.72:
            sys_, comp = self._identity(port, h)
            data = h.random_fields(h.pick(self._msgids(port)), sys_, comp)
            if self._signs(port) and (sys_, comp) != (SIK_SYSID, SIK_COMPID):
                data = self.peers.signer.sign_frame(data, NEIGHBOUR_LINK_ID, self.now)
            return Input("random_fields", port, [data])
        return Input("absurd_v1" if v1 else "absurd", port, [frame])

    def _counted(self, h: Hostile, port: str) -> Input:
        """A whole frame that signing refuses (or, ``forged_source``, the agent's source check),
        and the counter it must move."""
        a, r = self.agent, h.rng
        sig = a.ports[port].sig
        kinds = [k for k in SignedPeers.KINDS
                 if (k != "forged_source" or port != EVENTS)   # the events port takes any
                 and (k != "replay" or port in self.peers.last)]  # key holder's source
        kind = h.pick(kinds)
        if port == EVENTS:
            msg, (sysid, compid), link_id = h.tunnel(), EVENT_SOURCE, EVENT_LINK_ID
        else:
            nb, link_id = self.RADIOS[port], NEIGHBOUR_LINK_ID
            sysid, compid = nb, proto.AGENT_COMPID
            msg = h.pick((M.MAVLink_global_position_int_message(
                0, self.neighbours[port].lat, self.neighbours[port].lon, 0, 0, 0, 0, 0, 0),
                proto.Floodmin(max(a._k, 0) % 2 ** 32, 0, nb, nb, 1.0).to_tunnel()))
            if kind == "unsigned" and r.random() < 0.3:
                # a report from a source that is not the radio's: only 51/68 may be unsigned
                msg = M.MAVLink_radio_status_message(200, 200, 100, 10, 10, 0, 0)
                sysid, compid = h.pick(((SIK_SYSID, 1), (SIK_SYSID + 1, SIK_COMPID),
                                        (nb, SIK_COMPID)))
            if kind == "forged_source":   # the other neighbour, or anyone, with the key
                sysid = h.pick([s for s in (*self.RADIOS.values(), 1, 99, SIK_SYSID, 255)
                                if s != nb])
        if kind == "unsigned":
            self._expect = lambda: sig.unsigned_rejected
        elif kind == "forged_source":
            self._expect = lambda: a.counters["foreign_source"]
        else:
            self._expect = lambda: sig.bad_signature
        return Input(kind, port, [self.peers.hostile(kind, port, msg, sysid, compid, link_id,
                                                     self.now)])

    def _identity(self, port: str, h: Hostile) -> tuple[int, int]:
        if port == AUTOPILOT:
            return 1, 1
        if port == EVENTS:
            return EVENT_SOURCE
        return (SIK_SYSID, SIK_COMPID) if h.rng.random() < 0.5 else \
            (self.RADIOS[port], proto.AGENT_COMPID)

    def _msgids(self, port: str) -> tuple[int, ...]:
        if port == AUTOPILOT:
            state = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYSTEM_TIME) \
                if self.state_spoofs else ()
            return (*state, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_COMMAND_ACK,
                    M.MAVLINK_MSG_ID_STATUSTEXT)
        if port == EVENTS:
            return (M.MAVLINK_MSG_ID_TUNNEL, M.MAVLINK_MSG_ID_HEARTBEAT)
        return (M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_RADIO,
                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_TUNNEL)

    def _valid_frame(self, h: Hostile, port: str) -> tuple[bytes, bool]:
        """A valid frame with absurd content, as its port's peer would send it."""
        msg, sysid, compid = self._absurd_message(h, port)
        v1 = msg.id < 256 and h.rng.random() < 0.15
        return self.frame(port, msg, sysid, compid, v1=v1), v1

    def _absurd_message(self, h: Hostile, port: str) -> tuple[Any, int, int]:
        r, u = h.rng, h.uint
        if port == AUTOPILOT:
            c = r.random()
            if c < 0.02:   # absurd heartbeat fields; the mode only with state spoofs
                mode = h.pick((0, 4, 5, 2 ** 32 - 1, u(32))) if self.state_spoofs else 4
                base = u(8) if self.state_spoofs else 0x80 | u(7)
                return M.MAVLink_heartbeat_message(u(8), u(8), base, mode, u(8), 3), 1, 1
            if c < 0.45 or (c < 0.48 and not self.state_spoofs):
                return M.MAVLink_global_position_int_message(
                    u(32), h.i32(), h.i32(), h.i32(), h.i32(), r.randint(-32768, 32767),
                    r.randint(-32768, 32767), r.randint(-32768, 32767), u(16)), 1, 1
            if c < 0.48:   # a clock jump cuts the period short: rare too
                return M.MAVLink_system_time_message(h.pick(
                    (0, 1, 2 ** 64 - 1, 2 ** 63, int(EPOCH * 1e6) + r.randint(-10**15, 10**15),
                     u(64))), u(32)), 1, 1
            if c < 0.8:
                return M.MAVLink_command_ack_message(h.pick(
                    (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_DO_SET_MODE,
                     M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, u(16))),
                    h.pick((M.MAV_RESULT_FAILED, M.MAV_RESULT_DENIED, M.MAV_RESULT_IN_PROGRESS,
                            u(8))), u(8), h.i32(), 1, 191), 1, 1
            if c < 0.9:
                return M.MAVLink_statustext_message(u(8), r.randbytes(50)), 1, 1
            return M.MAVLink_local_position_ned_message(u(32), *(h.f32() for _ in range(6))), 1, 1
        if port == EVENTS:
            if r.random() < 0.1:      # a ground station's heartbeat: not for the agent
                return M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190
            if self._last_k is not None and r.random() < 0.3:
                # this period's or the next one's event, absurdly far (finite: accepted)
                body = struct.pack(proto.Event.FMT, (self._last_k + r.randint(0, 1)) % 2 ** 32,
                                   h.pick((3.4e38, -3.4e38, 1e7, 1e-45)), h.f32())
                return M.MAVLink_tunnel_message(0, 0, proto.Event.TYPE, len(body),
                                                list(body.ljust(128, b"\0"))), *EVENT_SOURCE
            return h.tunnel(), *EVENT_SOURCE
        nb = self.RADIOS[port]
        c = r.random()
        if c < 0.45:
            style = r.random()
            if style < 0.35:
                vals = [255] * 5                               # a 255 storm
            elif style < 0.6:
                vals = [r.randint(0, 254), 0, r.randint(0, 100), r.randint(0, 254), 0]  # 0/0
            else:
                vals = [h.pick((0, 255, r.randint(0, 255))) for _ in range(5)]
            rssi, remrssi, txbuf, noise, remnoise = vals
            cls = M.MAVLink_radio_status_message if r.random() < 0.7 else M.MAVLink_radio_message
            sysid, compid = (SIK_SYSID, SIK_COMPID) if r.random() < 0.9 else (u(8), u(8))
            return cls(rssi, remrssi, txbuf, noise, remnoise, u(16), u(16)), sysid, compid
        if c < 0.65:
            return M.MAVLink_global_position_int_message(
                u(32), h.i32(), h.i32(), h.i32(), h.i32(), 0, 0, 0, u(16)), \
                nb if r.random() < 0.8 else u(8), proto.AGENT_COMPID
        return h.tunnel(), nb, proto.AGENT_COMPID

    def feed(self, inp: Input) -> None:
        """Deliver the input's chunks on its port; a counted kind must move its counter."""
        expect, self._expect = self._expect, None
        before = None if expect is None else expect()
        for c in inp.chunks:
            self.agent.deliver(inp.port, c, self.now)
        if expect is not None:
            self.expected[inp.kind] += 1
            if expect() <= before:
                self.uncounted[inp.kind] += 1

    # -- checks
    def probe(self) -> int:
        """A heartbeat and a position on the autopilot port, a report per radio, an event."""
        a, v = self.agent, self.vehicle
        worst = 0
        armed = 128 if v.armed else 0
        hb = M.MAVLink_heartbeat_message(2, 3, 89 | armed, v.mode, 4, 3)
        worst = max(worst, self._until(AUTOPILOT, lambda: self.enc(hb, 1, 1),
                                       lambda t: a.last_hb == t, "autopilot heartbeat"))
        pos = v.position
        lat, lon = round(pos.lat * 1e7), round(pos.lon * 1e7)
        gpi = M.MAVLink_global_position_int_message(
            int(self.now * 1000) & 0xFFFFFFFF, lat, lon, round(pos.alt * 1000),
            round((pos.alt - v.home.alt) * 1000), 0, 0, 0, 65535)
        n, e, _ = geodetic_to_ned(HOME, lat * 1e-7, lon * 1e-7, 0.0)
        worst = max(worst, self._until(
            AUTOPILOT, lambda: self.enc(gpi, 1, 1),
            lambda t: a.position is not None and abs(a.position[0] - e) < 1e-6
            and abs(a.position[1] - n) < 1e-6, "autopilot position"))
        for port in self.RADIOS:
            self._probe_no += 1
            rssi = 60 + self._probe_no % 100   # differs from the last one: never a twin
            rs = M.MAVLink_radio_status_message(rssi, 100, 100, 20, 20, 0, 0)
            worst = max(worst, self._until(
                port, lambda rs=rs: self.enc(rs, SIK_SYSID, SIK_COMPID),
                lambda t, port=port, rssi=rssi: (lr := a.links[port].last_report) is not None
                and lr.t == t and lr.rssi == rssi, f"{port} report"))
        # The farthest period the agent keeps events for: the probe's event is taken back
        # before that period comes, so it has no effect on the flight.
        k = (max(a._k, 0) + EVENT_HORIZON) % 2**32
        saved = a.event_z.get(k)
        ev = proto.Event(k, 12.5, -7.25).to_tunnel()
        worst = max(worst, self._until(
            EVENTS, lambda: self.frame(EVENTS, ev, *EVENT_SOURCE),
            lambda t: (z := a.event_z.get(k)) is not None and list(z) == [12.5, -7.25],
            "event"))
        a.event_z.pop(k, None)
        if saved is not None:
            a.event_z[k] = saved
        return worst

    def _until(self, port: str, frame: Callable[[], bytes], seen: Callable[[float], bool],
               what: str) -> int:
        for k in range(1, PROBE_LIMIT + 1):
            t = self.now + 1e-4 * k
            self.agent.deliver(port, frame(), t)
            if seen(t):
                return k
        raise ProbeError(f"agent: {what} not reflected after {PROBE_LIMIT} valid frames")

    def rejected(self) -> dict[str, int]:
        """Bad frames per port, bad TUNNEL payloads, rejected radio reports, and (signed) the
        frames each port's signing refused."""
        a = self.agent
        out = {f"bad_frames.{n}": p.bad for n, p in a.ports.items()}
        out["bad_tunnel"] = a.counters["bad_tunnel"]
        # and whatever else the agent counts as refused input (not its own actions)
        out.update({f"agent.{k}": v for k, v in a.counters.items()
                    if k not in ("bad_tunnel", "setpoints", "floodmin_sent", "refused")})
        for n, lk in a.links.items():
            c = lk.decoder.counters
            out[f"radio_invalid.{n}"] = c.invalid
            out[f"radio_wrong_source.{n}"] = c.wrong_source
            out[f"radio_remote_unheard.{n}"] = c.remote_unheard
            out[f"gain_gated.{n}"] = lk.h_in.rejected + lk.h_out.rejected
        for n, p in a.ports.items():
            if p.signing is not None:
                out[f"unsigned_rejected.{n}"] = p.sig.unsigned_rejected
                out[f"bad_signature.{n}"] = p.sig.bad_signature
        return out

    def sizes(self) -> dict[str, int]:
        """Parser buffers, send queues, the agent's dicts and logs."""
        a = self.agent
        out = {f"parser_buf.{n}": _parser_len(p) for n, p in a.ports.items()}
        out.update({f"out_queue.{n}": len(p._out) for n, p in a.ports.items()})
        out["event_z"] = len(a.event_z)
        out["flood_rounds"] = sum(len(v) for v in a._flood.values())
        out["neighbour_pos"] = len(a.neighbour_pos)
        out["last_good_pos"] = len(a.last_good_pos)
        ap = a.autopilot
        out["autopilot_texts"] = len(ap.texts)
        out["command_queue"] = len(ap.commands._queue)
        out["commands_refused"] = len(ap.commands.refused)
        out["agent_events"] = len(a.events)
        out["records"] = len(a.records)
        return out

    def caps(self) -> dict[str, int]:
        """Bounds that hold whatever the input (logs: a generous rate per virtual minute)."""
        minutes = max(self.now / 60.0, 1.0)
        out = {f"parser_buf.{n}": MAX_FRAME for n in self.agent.ports}
        out.update({f"out_queue.{n}": 0 for n in self.agent.ports})   # after run(): drained
        out.update({"event_z": 64, "flood_rounds": 256 * len(self.RADIOS),
                    "neighbour_pos": len(self.RADIOS), "last_good_pos": len(self.RADIOS),
                    "autopilot_texts": 100, "command_queue": 16, "commands_refused": 1000,
                    "agent_events": int(200 * minutes), "records": int(3 * minutes) + 2})
        return out

    def health(self) -> dict[str, Any]:
        """Periods run, floodmin completeness, state, the vehicle's view of the agent's output,
        and (signed) what signing took and the counted kinds no counter counted."""
        a = self.agent
        out = {"virtual_s": round(self.now, 1), "state": a.state, "periods": len(a.records),
               "floodmin_complete": sum(r.floodmin_complete for r in a.records),
               "setpoints": a.counters["setpoints"], "vehicle_mode": self.vehicle.mode_name,
               "bad_frames_from_agent": self.bad_to_vehicle + sum(
                   nb.bad_from_agent for nb in self.neighbours.values()),
               "valid_events_sent": self.valid_events,
               "valid_frames": sum(self.valid_sent.values()),
               "valid_frames_lost": dict(sorted((k, v) for k, v in self.valid_lost.items()
                                                if v))}
        if self.signed:
            sigs = [p.sig for p in a.ports.values() if p.signing is not None]
            out.update({"signed_ok": sum(s.signed_ok for s in sigs),
                        "unsigned_ok": sum(s.unsigned_ok for s in sigs),
                        "counted_inputs": sum(self.expected.values()),
                        "uncounted": dict(sorted(self.uncounted.items()))})
        return out

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """The agent still flies as an unfuzzed run of the same rig and seed does: at most one
        period fewer (a period cut short by hostile input is one period, and the runs end at
        the same time), Floodmin complete in at least :data:`FLOODMIN_SHARE` of the baseline's
        periods, still in a period or ready for one in GUIDED, and nothing it sends malformed
        or unsigned; signed, every counted kind counted.  With ``state_spoofs`` the spoofed
        mode changes end periods by design: no pace is required."""
        h = rep.health
        out = {"valid_frames_lost": Check(sum(h["valid_frames_lost"].values()), "<=",
                                          lost_bound(rep.inputs)),
               "bad_frames_from_agent": Check(h["bad_frames_from_agent"], "==", 0)}
        if not self.state_spoofs:
            if baseline is None:
                raise ValueError(f"{self.name}: the checks need the unfuzzed baseline")
            b = baseline.health
            out.update({
                "periods": Check(h["periods"], ">=", b["periods"] - 1),
                "floodmin_complete": Check(h["floodmin_complete"], ">=",
                                           math.ceil(self.FLOODMIN_SHARE
                                                     * b["floodmin_complete"])),
                "in_period_or_ready": Check(int(h["state"] in ("period", "ready")), "==", 1),
                "vehicle_guided": Check(int(h["vehicle_mode"] == "GUIDED"), "==", 1)})
        if self.signed:
            out["uncounted"] = Check(sum(h["uncounted"].values()), "==", 0)
            # about one input in twenty is a counted kind: a run of 100 has some
            out["counted_inputs"] = Check(h["counted_inputs"], ">=", int(rep.inputs >= 100))
        return out


# ---------------------------------------------------------------------------------------------
# Simulated vehicle
class VehicleRig:
    """A simulated ArduCopter with a ground station on SERIAL0 and a companion on SERIAL2.

    Every frame the rig sends goes through :meth:`frame`.  ``signed``: the vehicle holds the
    key as stored (``sitl.vehicle_signing``, ArduPilot's policy: every port signed, unsigned
    frames taken only on SERIAL0 and for the radio's reports), the ground station and the
    companion sign with the port's number as the link id (ArduPilot's convention), the
    receivers check the vehicle's signatures, and on SERIAL1/2 hostile frames also include the
    :data:`SignedPeers.KINDS` but ``forged_source`` (the vehicle takes commands from any
    source), each of which must move the port's signing counter.
    """

    GCS, COMPANION = (255, 190), (1, 191)
    KEY = bytes(range(132, 164))            # the fuzzed vehicle's signing key
    PROBE_FRAMES = PROBE_FRAMES
    NEEDS_BASELINE = False

    def __init__(self, seed: int = 0, dt: float = 0.02, signed: bool = False) -> None:
        self.name = "vehicle_signed" if signed else "vehicle"
        self.dt = dt
        self.now = 0.0
        self.signed = signed
        self.peers = SignedPeers(self.KEY, EPOCH) if signed else None
        # signed: a key stored a minute before the rig's epoch, so that the ports' timestamps
        # start at the peers' clock (loading adds a minute; GPS time then keeps them on it)
        keyed = {"signing_key": self.KEY, "signing_timestamp": signing_timestamp(EPOCH - 60.0),
                 "epoch_unix": EPOCH} if signed else {}
        self.v = SimVehicle(VehicleConfig(sysid=1, home=HOME, seed=seed, ports=3, **keyed))
        self.enc = Encoder()
        self.rx = [M.MAVLink(None) for _ in range(self.v.ports)]
        for r in self.rx:
            r.robust_parsing = True
            if signed:
                r.signing.secret_key = self.KEY   # unsigned or forged from the vehicle: bad
        self.bad_out = 0
        self.acks: list[tuple[int, Any]] = []
        self.next_hb = 0.0
        self.next_bringup = 4.0
        self.next_setpoint = 20.0
        self.takeoffs = 0
        self.setpoints = 0
        self.param_names = self.v.param_names()
        # SETUP_SIGNING is left out: a new key is what it is for, and ArduPilot takes one while
        # disarmed from anyone on SERIAL0 (or on an unsigned vehicle) and from key holders;
        # tests/test_vehicle_signing.py covers it
        self._fuzzed_ids = [i for i in self.v._handlers if i != M.MAVLINK_MSG_ID_SETUP_SIGNING]
        self.answers = [0] * self.v.ports      # probes each port answered
        self.valid_sent = self.valid_lost = 0
        self.probes_done = 0
        self.expected: Counter[str] = Counter()
        self.uncounted: Counter[str] = Counter()
        self._expect: Callable[[], int] | None = None

    def frame(self, port: int, msg: Any, who: tuple[int, int], v1: bool = False) -> bytes:
        """``msg`` from ``who`` (system, component) as sent on serial port ``port`` (signed,
        with the port as the link id, by a signed rig's senders; MAVLink 1 cannot be)."""
        if self.peers is None or v1:
            return self.enc(msg, *who, v1=v1)
        return self.peers.signed(msg, *who, port, self.now)

    # -- valid traffic
    def _send(self, port: int, msg: Any, who: tuple[int, int] | None = None) -> None:
        """One valid frame, which the vehicle must take once it has booted (``stats``'
        ``frames``), whatever hostile input came before."""
        s = self.v.stats
        before = (s["frames"], s["before_boot"])
        f = self.frame(port, msg, who or self.GCS)
        self.v.receive_bytes(port, f, self.now)
        if self.peers is not None:
            self.peers.delivered(str(port), f)
        if s["before_boot"] == before[1]:
            self.valid_sent += 1
            self.valid_lost += s["frames"] == before[0]

    def _collect(self, out: dict[int, bytes]) -> None:
        for port, data in out.items():
            for m in _parse(self.rx[port], data):
                t = m.get_type()
                if t == "BAD_DATA":
                    self.bad_out += 1
                elif t == "COMMAND_ACK":
                    self.acks.append((port, m))
        if len(self.acks) > 256:
            del self.acks[:-64]

    def tick(self) -> None:
        """Heartbeats, streams, bring-up when on the ground, setpoints when flying."""
        self.now += self.dt
        now, v = self.now, self.v
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            # signed, on every port: the probes' streams are in the vehicle's table (16,
            # never forgotten, as ArduPilot's) before key holders' made-up sources fill it
            for port in range(self.v.ports) if self.signed else (0,):
                self._send(port, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            self._send(2, M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), self.COMPANION)
        if now >= self.next_bringup:
            self.next_bringup = now + 10.0
            sysid = v.sysid
            self._send(2, M.MAVLink_command_long_message(
                sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250000, 0, 0, 0, 0, 0), self.COMPANION)
            if v.landed or not v.armed:
                for cmd, p in ((M.MAV_CMD_DO_SET_MODE, (1, vp.GUIDED)),
                               (M.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                               (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 20.0))):
                    pp = [*p, *([0.0] * (7 - len(p)))]
                    self._send(0, M.MAVLink_command_long_message(sysid, 1, cmd, 0, *pp))
                self.takeoffs += 1
        if now >= self.next_setpoint and v.mode == vp.GUIDED and not v.landed:
            self.next_setpoint = now + 10.0
            g = v.home
            self._send(2, M.MAVLink_set_position_target_global_int_message(
                0, v.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b0000_1101_1111_1000,
                round(g.lat * 1e7) + (int(now) % 7 - 3) * 100,
                round(g.lon * 1e7), 20.0, 0, 0, 0, 0, 0, 0, 0, 0), self.COMPANION)
            self.setpoints += 1
        self._collect(v.poll(now))

    # -- hostile input
    def next_input(self, h: Hostile) -> Input:
        """A hostile input for one of the vehicle's serial ports."""
        r = h.rng
        self._expect = None
        port = r.randrange(self.v.ports)
        roll = r.random()
        if roll < 0.15:
            return Input("random", str(port), [h.random_bytes()])
        if self.signed and port > 0 and roll >= 0.9:
            return self._counted(h, port)
        msg, who = self._absurd_message(h)
        v1 = msg.id < 256 and r.random() < 0.15
        frame = self.frame(port, msg, who, v1=v1)
        if roll < 0.55:
            kind, data = h.mutate(frame)
            return Input(kind, str(port), [data])
        if roll < 0.62:
            m2, w2 = self._absurd_message(h)
            return Input("fragmented", str(port), h.fragments(frame + self.frame(port, m2, w2)))
        if roll < 0.72:
            msgid = h.pick(self._fuzzed_ids)
            data = h.random_fields(msgid, *who)
            if self.peers is not None:
                data = self.peers.signer.sign_frame(data, port, self.now)
            return Input("random_fields", str(port), [data])
        return Input("absurd_v1" if v1 else "absurd", str(port), [frame])

    def _counted(self, h: Hostile, port: int) -> Input:
        """A whole frame that the port's signing refuses, and the counter it must move."""
        c = self.v.signing.counters[port]
        kinds = [k for k in SignedPeers.KINDS if k != "forged_source"
                 and (k != "replay" or str(port) in self.peers.last)]
        kind = h.pick(kinds)
        msg = h.pick((M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                      M.MAVLink_command_long_message(self.v.sysid, 1, M.MAV_CMD_DO_SET_MODE,
                                                     0, 1, vp.LAND, 0, 0, 0, 0, 0)))
        self._expect = (lambda: c.unsigned_rejected) if kind == "unsigned" else \
            (lambda: c.bad_signature)
        return Input(kind, str(port), [self.peers.hostile(kind, str(port), msg, *self.GCS,
                                                          port, self.now)])

    def _absurd_message(self, h: Hostile) -> tuple[Any, tuple[int, int]]:
        r, f, u, v = h.rng, h.f32, h.uint, self.v
        who = self.GCS if r.random() < 0.8 else (u(8), u(8))
        tgt = v.sysid if r.random() < 0.85 else h.pick((0, u(8)))
        tc = h.pick((1, 1, 1, 0, u(8)))
        c = r.random()
        if c < 0.3:
            cmd = h.pick(list(v._commands)) if r.random() < 0.8 else u(16)
            params = [f() for _ in range(7)]
            if r.random() < 0.5:   # mostly plausible, one parameter absurd
                params = [0.0] * 7
                params[r.randrange(7)] = h.pick(F_ABSURD)
            if r.random() < 0.5:
                return M.MAVLink_command_long_message(tgt, tc, cmd, u(8), *params), who
            return M.MAVLink_command_int_message(tgt, tc, u(8), cmd, u(8), u(8), *params[:4],
                                                 h.i32(), h.i32(), params[6]), who
        if c < 0.5:
            g = v.home
            style = r.random()
            if style < 0.3:     # 10 km away: valid, ArduCopter flies there
                lat, lon = round((g.lat + h.pick((0.09, -0.09))) * 1e7), round(g.lon * 1e7)
            elif style < 0.5:   # 10,000 km away
                lat, lon = round(h.pick((89.9, -89.9, 0.0)) * 1e7), round(g.lon * 1e7)
            else:
                lat, lon = h.i32(), h.i32()
            return M.MAVLink_set_position_target_global_int_message(
                u(32), tgt, tc, h.pick((5, 6, 11, 0, u(8))),
                h.pick((0b0000_1101_1111_1000, 0b0000_1101_1100_0111, 0, u(16))),
                lat, lon, f(), f(), f(), f(), f(), f(), f(), f(), f()), who
        if c < 0.6:
            return M.MAVLink_set_position_target_local_ned_message(
                u(32), tgt, tc, h.pick((1, 7, 8, 9, u(8))),
                h.pick((0b0000_1101_1111_1000, 0b0000_1101_1100_0111, 0, u(16))),
                *(f() for _ in range(11))), who
        if c < 0.7:
            return M.MAVLink_set_mode_message(tgt, h.pick((1, 0, u(8))),
                                              h.pick((4, 6, 9, 3, 99, u(32)))), who
        if c < 0.85:
            name = h.pick(self.param_names).encode() if r.random() < 0.8 else r.randbytes(16)
            return M.MAVLink_param_set_message(tgt, tc, name, h.pick(
                (*F_ABSURD, 255.0, 256.0, -1.0, 65535.0, 1e6, 0.0)), u(8)), who
        if c < 0.92:
            if r.random() < 0.5:
                return M.MAVLink_param_request_read_message(
                    tgt, tc, r.randbytes(16), r.randint(-32768, 32767)), who
            return M.MAVLink_param_request_list_message(tgt, tc), who
        return M.MAVLink_request_data_stream_message(tgt, tc, u(8), u(16), u(8)), who

    def feed(self, inp: Input) -> None:
        """Bytes on the input's serial port; whatever the vehicle answers is collected; a
        counted kind must move its counter."""
        expect, self._expect = self._expect, None
        before = None if expect is None else expect()
        port = int(inp.port)
        for c in inp.chunks:
            self.v.receive_bytes(port, c, self.now)
        self._collect(self.v.poll(self.now))
        if expect is not None:
            self.expected[inp.kind] += 1
            if expect() <= before:
                self.uncounted[inp.kind] += 1

    # -- checks
    def probe(self) -> int:
        """Every port must answer a COMMAND_LONG (GET_MESSAGE_INTERVAL) with its COMMAND_ACK."""
        worst, silent = 0, []
        self.probes_done += 1
        for port in range(self.v.ports):
            for k in range(1, PROBE_LIMIT + 1):
                self.acks.clear()
                self._send(port, M.MAVLink_command_long_message(
                    self.v.sysid, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                    M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
                self._collect(self.v.poll(self.now))
                if any(p == port and m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL
                       and m.result == M.MAV_RESULT_ACCEPTED and m.target_system == 255
                       for p, m in self.acks):
                    worst = max(worst, k)
                    self.answers[port] += 1
                    break
            else:
                silent.append(port)
        if silent:
            raise ProbeError(f"vehicle: ports {silent} gave no COMMAND_ACK after "
                             f"{PROBE_LIMIT} valid commands")
        n, e, d = self.v.position_ned
        vn, ve, vd = self.v.velocity_ned
        if not all(math.isfinite(x) for x in (n, e, d, vn, ve, vd)):
            raise ProbeError(f"vehicle: state not finite: {(n, e, d, vn, ve, vd)}")
        return worst

    def rejected(self) -> dict[str, int]:
        """The vehicle's own counters (signed: and what each port's signing refused)."""
        s = self.v.stats
        out = {k: s.get(k, 0) for k in ("bad_data", "not_for_us", "ignored", "invalid",
                                        "refused", "before_boot")}
        if self.signed:
            for i, c in enumerate(self.v.signing.counters):
                out[f"unsigned_rejected.{i}"] = c.unsigned_rejected
                out[f"bad_signature.{i}"] = c.bad_signature
        return out

    def sizes(self) -> dict[str, int]:
        """Parser buffers, output queues, schedules and tables of every port."""
        v = self.v
        out: dict[str, int] = {}
        for i, p in enumerate(v._ports):
            out[f"parser_buf.{i}"] = _parser_len(p)
            out[f"out_queue.{i}"] = len(p.out)
            out[f"intervals.{i}"] = len(p.intervals) + len(p.due)
        out["params"] = len(v._params)
        out["timers"] = len(v._events) + len(v._after_ack)
        out["guided_speeds"] = len(v._guided_speeds)
        if self.signed:
            out["signing_streams"] = len(v.signing.streams)
        return out

    def caps(self) -> dict[str, int]:
        """Bounds that hold whatever the input."""
        from sitl.vehicle_telemetry import SUPPORTED_MESSAGES
        out: dict[str, int] = {}
        for i in range(self.v.ports):
            out[f"parser_buf.{i}"] = MAX_FRAME
            out[f"out_queue.{i}"] = 0          # drained by every poll
            out[f"intervals.{i}"] = 2 * len(SUPPORTED_MESSAGES)
        out.update({"params": len(self.param_names), "timers": 8, "guided_speeds": 3})
        if self.signed:
            out["signing_streams"] = VEHICLE_MAX_STREAMS
        return out

    def health(self) -> dict[str, Any]:
        """Mode, armed, position, the valid bring-ups and setpoints it was sent, the ports that
        answered every probe, and (signed) what signing took and the counted kinds uncounted."""
        v, s = self.v, self.v.stats
        n, e, d = v.position_ned
        return {"virtual_s": round(self.now, 1), "mode": v.mode_name, "armed": v.armed,
                "distance_from_home_m": round(math.hypot(n, e), 1), "alt_m": round(-d, 1),
                "bringups_sent": self.takeoffs, "setpoints_sent": self.setpoints,
                "bad_frames_from_vehicle": self.bad_out, "probes": self.probes_done,
                "valid_frames": self.valid_sent, "valid_frames_lost": self.valid_lost,
                "ports_answering_every_probe": sum(n == self.probes_done
                                                   for n in self.answers),
                **({"signed_ok": s["signed_ok"], "unsigned_ok": s["unsigned_ok"],
                    "counted_inputs": sum(self.expected.values()),
                    "uncounted": dict(sorted(self.uncounted.items()))}
                   if self.signed else {})}

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """Every serial port answered every probe, no valid frame lost, nothing the vehicle sent
        malformed."""
        h = rep.health
        return {"ports_answering_every_probe": Check(h["ports_answering_every_probe"], "==",
                                                     self.v.ports),
                "valid_frames_lost": Check(h["valid_frames_lost"], "<=",
                                           lost_bound(rep.inputs)),
                "bad_frames_from_vehicle": Check(h["bad_frames_from_vehicle"], "==", 0),
                **({"uncounted": Check(sum(h["uncounted"].values()), "==", 0),
                    "counted_inputs": Check(h["counted_inputs"], ">=", int(rep.inputs >= 100))}
                   if self.signed else {})}


# ---------------------------------------------------------------------------------------------
# Ground-station service: a real GroundStation, hostile input on its agent ports
GCS_KEY = bytes(range(32))
GCS_EPOCH = 1_700_000_000.0
#: Fixed base 0 and three robots on the radio-link chain 0-1-2-3, each sending one unit to the
#: base: feasible at SiK levels (the channel of ``tests/test_service.py``).
GCS_START = {0: (0.0, 0.0), 1: (60.0, 0.0), 2: (120.0, 0.0), 3: (180.0, 0.0)}
GCS_PERIOD_S = 10.0
GCS_FORWARD = "qgc"
GCS_UNKNOWN_PORT = "nowhere"
#: Signing link ids a key holder other than the agents sends with (the agents use 1).
INSIDER_LINK_IDS = (0, *range(2, 256))
#: Station counters of refused input (``rejected()``), and its link counters (summed).
GCS_REFUSED = ("unknown_port", "wrong_sysid", "bad_payload", "tunnel_not_for_us", "tunnel_other",
               "tunnel_ignored", "xhat_wrong_id", "xhat_late", "xhat_repeat", "xhat_implausible",
               "xhat_overflow", "xhat_fixed", "ack_wrong_id", "ack_unknown", "forward_dropped")
GCS_LINK_REFUSED = ("bad_data", "unknown", "unsigned_rejected", "bad_signature")
#: Kinds of the station's rate-limited warnings (``GroundStation._warn`` keys, per port).
GCS_WARN_KINDS = 5


def gcs_config(signed: bool = False) -> GcsConfig:
    """The fuzzed station's configuration (agents ``agent<i>``, system ids 10 + i)."""
    ids = sorted(GCS_START)
    ch = Channel((Band(-60.0, 0.1, 1e-9),), K=5.0, interference="physical")
    nodes = tuple(Node(i, GCS_START[i], GCS_START[i], i == 0, 0.1) for i in ids)
    req = PlanRequest(nodes, (Flow(0, dict.fromkeys(ids[1:], 1.0)),), ch,
                      Settings(trust_region_m=20.0, links=tuple(pairwise(ids))))
    agents = tuple(AgentEntry(i, 10 + i, f"agent{i}") for i in ids)
    return GcsConfig(req, agents, period_s=GCS_PERIOD_S, forward_port=GCS_FORWARD,
                     signing_key=GCS_KEY if signed else None)


class _StationLog(logging.Handler):
    """The station's WARNING-and-above records: counted, the tracebacks of logged exceptions
    kept (the station catches what its handlers and the solver raise, and logs it)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0
        self.last = ""                    # the last logged exception, in one line
        self.tracebacks: list[str] = []   # the first 10, in full

    def emit(self, record: logging.LogRecord) -> None:
        """Count one record, keep its exception."""
        self.count += 1
        if record.exc_info and record.exc_info[1] is not None:
            e = record.exc_info[1]
            self.last = f"{record.getMessage()}: {type(e).__name__}: {e} [{_where(e)}]"
            if len(self.tracebacks) < 10:
                self.tracebacks.append(self.last + "\n"
                                       + "".join(traceback.format_exception(e))[-3000:])


class StationError(RuntimeError):
    """The station caught an exception of its own (``handler_errors``/``solver_errors``), or
    its output or ``deadline()`` made no sense."""


class _GcsAgent:
    """A scripted agent on one station port: HEARTBEAT at 1 Hz, its XHAT when the rig reports a
    period, a PLAN_ACK for every PLAN; counts what it receives and anything malformed."""

    def __init__(self, entry: AgentEntry, fixed: bool, key: bytes | None,
                 epoch_s: float) -> None:
        self.entry, self.id, self.fixed = entry, entry.id, fixed
        self.epoch_s = epoch_s
        self.tx = M.MAVLink(None, srcSystem=entry.sysid, srcComponent=proto.AGENT_COMPID)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        if key is not None:
            s = self.tx.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, 1
            self.rx.signing.secret_key = key      # the station's signatures are checked
        self.pos = GCS_START[entry.id]
        self.next_hb = 0.0
        self.silent = False                       # radio off: sends nothing
        # messages to send at the next tick: framed (signed) then, so that this agent's frames
        # reach the station in the order it signs them, as on a real link
        self.outbox: list[Any] = []
        self.last_hb = b""                       # the last heartbeat the station took
        self.plans = 0
        self.routes = 0
        self.last_plan: proto.Plan | None = None
        self.bad_from_station = 0

    def frame(self, msg: Any, now: float) -> bytes:
        """``msg`` as this agent sends it (signed with a key)."""
        s = self.tx.signing
        if s.secret_key is not None:
            s.timestamp = max(s.timestamp, signing_timestamp(self.epoch_s + now))
        data = bytes(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256
        return data

    def heartbeat(self, now: float) -> bytes:
        """This agent's HEARTBEAT (custom_mode 3: in a period)."""
        return self.frame(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 3, M.MAV_STATE_ACTIVE,
            3), now)

    def xhat(self, k: int, now: float) -> tuple[proto.XHat, bytes]:
        """Its XHAT of period ``k`` (x_hat 5 m east or west of where it stays)."""
        x = proto.XHat(k % 2 ** 32, self.id, self.pos[0], self.pos[1],
                       self.pos[0] + (5.0 if k % 2 else -5.0), self.pos[1])
        return x, self.frame(x.to_tunnel(), now)

    def receive(self, data: bytes, now: float) -> None:
        """The station's bytes: PLANs (acknowledged unless silent), ROUTEs, heartbeats."""
        e = self.entry
        for m in self.rx.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "BAD_DATA" or (m.get_srcSystem(), m.get_srcComponent()) != (255, 190):
                self.bad_from_station += 1
                continue
            if kind != "TUNNEL":
                continue
            try:
                p = proto.decode_tunnel(m)
            except proto.ProtocolError:
                p = None
            if p is None or (m.target_system, m.target_component) != (e.sysid,
                                                                       proto.AGENT_COMPID) \
                    or getattr(p, "id", None) != self.id:
                self.bad_from_station += 1
            elif isinstance(p, proto.Plan):
                self.plans += 1
                self.last_plan = p
                if not self.silent:
                    self.outbox.append(proto.PlanAck(p.period, p.id, 0).to_tunnel())
            elif isinstance(p, proto.Route):
                self.routes += 1
            else:
                self.bad_from_station += 1


class GcsRig:
    """A real :class:`groundstation.service.GroundStation` (one port per agent, and a forward
    port) with four scripted agents: a fixed base and three robots (:func:`gcs_config`).

    The agents' period clock runs from t = 0 (period ``k`` starts at ``k * period_s``); every
    probe reports the next period (all HEARTBEATs, then the robots' XHATs), which must be
    projected and its PLANs reach every agent.  Between probes the agents only send
    heartbeats (some are silent for a batch, so smaller node sets are planned too) and acks.

    Hostile XHATs name periods already projected, absurd ones (huge, "negative" as u32) or the
    agents' current period (accepted: a projection with their values, 10 km away, say).
    ``ahead``: also periods up to the station's tolerance ahead of the agents' clock, which
    makes the station project ahead and refuse the agents' own XHATs as late.  ``cold``: no
    projection before the hostile input (the station has no period clock yet).  ``signed``:
    MAVLink 2 signing on every port; hostile frames are unsigned, forged (wrong key), replayed,
    or signed with the key from other links and sources (a key holder).

    What the station catches of its own (``handler_errors``, ``solver_errors``: logged with a
    traceback) is raised as :class:`StationError`, so it counts as an exception of the input.
    Counted kinds (clean frames that one counter must move: ``xhat_nonfinite`` ->
    ``bad_payload``, ``wrong_sysid``, ``ack_unknown`` ...) are tallied in ``health()``'s
    ``counted_inputs`` and ``uncounted``.
    """

    PROBE_FRAMES = PROBE_FRAMES
    NEEDS_BASELINE = False

    def __init__(self, seed: int = 0, signed: bool = False, ahead: bool = False,
                 cold: bool = False, dt: float = 0.05) -> None:
        self.name = "gcs_signed" if signed else "gcs"
        self.signed, self.ahead, self.dt = signed, ahead, dt
        self.cfg = gcs_config(signed)
        self.gs = GroundStation(self.cfg, epoch_s=GCS_EPOCH)
        key = GCS_KEY if signed else None
        nodes = {nd.id: nd for nd in self.cfg.request.nodes}
        self.agents = {a.id: _GcsAgent(a, nodes[a.id].fixed, key, GCS_EPOCH)
                       for a in self.cfg.agents}
        self.by_port = {a.entry.port: a for a in self.agents.values()}
        self.mobile = [i for i, a in self.agents.items() if not a.fixed]
        self.enc = Encoder()
        self.insider = SigningEncoder(GCS_KEY, GCS_EPOCH)
        self.forger = SigningEncoder(WRONG_KEY, GCS_EPOCH)
        self.rng = random.Random(seed + 1)      # valid traffic's choices (silent agents)
        self.now = 0.0
        self.forwarded = 0
        self.valid_sent = self.valid_lost = 0
        self.probes_ok = self.feasible_probes = 0
        self.expected: Counter[str] = Counter()
        self.uncounted: Counter[str] = Counter()
        self._expect: tuple[str, str] | None = None
        self._peak: dict[str, int] = {}
        self._errors = (0, 0)
        self.runtime_warnings: Counter[str] = Counter()
        self.log = _StationLog()
        logging.getLogger("groundstation").addHandler(self.log)
        if not cold:      # bring-up: heartbeats, then period 1 projected (planner compiled)
            while self.now < 2.0:
                self.tick()
            self.probe()

    # -- valid traffic
    def period_clock(self) -> int:
        """The agents' current period."""
        return math.floor(self.now / GCS_PERIOD_S)

    def _last_projected(self) -> int | None:
        return self.gs.records[-1]["period"] if self.gs.records else None

    def _deliver(self, port: str, data: bytes, valid: bool = False) -> None:
        """``valid``: the agents' own traffic, every frame of which the link must take."""
        link = self.gs.links.get(port)
        before = None if link is None else link.counters["frames_in"]
        self.gs.deliver(port, data, self.now)
        if link is not None:   # the parser's buffer right after each read (its peak)
            key = f"parser_buf.{port}"
            self._peak[key] = max(self._peak.get(key, 0), _parser_len(link))
            if valid:
                n = frames_in(data)
                self.valid_sent += n
                self.valid_lost += max(0, n - (link.counters["frames_in"] - before))

    def _tables(self) -> dict[str, int]:
        gs = self.gs
        return {"xhat_periods": len(gs._xhats), "first_t": len(gs._first_t),
                "xhat_entries": sum(len(t) for t in gs._xhats.values()),
                "deliveries": len(gs._deliveries), "releases": len(gs._releases),
                "planners": len(gs._planners), "forward_buf": len(gs._fwd),
                "log_keys": len(gs._logged)}

    def _measure(self) -> None:
        """Keep the peak of every station table (they shrink again within a batch)."""
        peak = self._peak
        for k, v in self._tables().items():
            if v > peak.get(k, 0):
                peak[k] = v

    def _pump(self) -> None:
        """The station's turn: its output to the agents, its deadline checked; numpy's
        RuntimeWarnings (the planner on absurd positions) are counted, not printed."""
        self._measure()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            out = self.gs.run(self.now)
        for w in caught:
            self.runtime_warnings[f"{Path(w.filename).name}:{w.lineno} {w.message}"] += 1
        due = self.gs.deadline()
        if math.isnan(due):
            raise StationError("deadline() is NaN")
        for port, data in out.items():
            a = self.by_port.get(port)
            if a is not None:
                a.receive(data, self.now)
            elif port == GCS_FORWARD:
                self.forwarded += len(data)
            else:
                raise StationError(f"output on port {port!r}")

    def _station_errors(self) -> None:
        c = self.gs.counters
        errors = (c["handler_errors"], c["solver_errors"])
        if errors != self._errors:
            self._errors = errors
            raise StationError(f"station caught its own exception (handler_errors, "
                               f"solver_errors = {errors}): {self.log.last or '?'}")

    def tick(self) -> None:
        """Advance by ``dt``: the agents' heartbeats (1 Hz) and acks, then the station."""
        self.now += self.dt
        for a in self.agents.values():
            if a.silent:
                a.outbox.clear()
                continue
            if a.outbox:
                self._deliver(a.entry.port, b"".join(a.frame(m, self.now) for m in a.outbox),
                              valid=True)
                a.outbox.clear()
            if self.now >= a.next_hb:
                a.next_hb = self.now + 1.0
                a.last_hb = a.heartbeat(self.now)
                self._deliver(a.entry.port, a.last_hb, valid=True)
        self._pump()
        self._station_errors()

    # -- hostile input
    def next_input(self, h: Hostile) -> Input:
        """A hostile input for an agent port (or the forward port, or an unknown one)."""
        r = h.rng
        self._expect = None
        x = r.random()
        if x < 0.02:
            self._expect = ("gs", "unknown_port")
            return Input("unknown_port", GCS_UNKNOWN_PORT, [h.random_bytes()])
        if x < 0.04:
            return Input("forward_port", GCS_FORWARD, [h.random_bytes()])
        # a silent agent's radio is off: nothing arrives on its port, it is lost
        a = h.pick([b for b in self.agents.values() if not b.silent] or list(self.agents))
        port = a.entry.port
        roll = r.random()
        if roll < 0.12:
            return Input("random", port, [h.random_bytes()])
        if roll < 0.42:
            kind, data = h.mutate(self._absurd_frame(h, a)[0])
            return Input(kind, port, [data])
        if roll < 0.49:
            return Input("fragmented", port, h.fragments(self._absurd_frame(h, a)[0]
                                                         + a.heartbeat(self.now)))
        if roll < 0.54:
            msgid = h.pick((M.MAVLINK_MSG_ID_TUNNEL, M.MAVLINK_MSG_ID_HEARTBEAT,
                            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT))
            return Input("random_fields", port,
                         [h.random_fields(msgid, self._sysid(h, a), proto.AGENT_COMPID)])
        if roll < 0.58:
            return Input("xhat_storm", port, self._storm(h, a))
        if roll < 0.59:
            return Input("mid_frame_reads", port, self._mid_frame_reads(h, a))
        if roll < 0.72:
            return self._counted(h, a)
        frame, v1 = self._absurd_frame(h, a)
        return Input("absurd_v1" if v1 else "absurd", port, [frame])

    def _sysid(self, h: Hostile, a: _GcsAgent) -> int:
        """Mostly the port's agent, else another agent's or any system id."""
        x = h.rng.random()
        if x < 0.8:
            return a.entry.sysid
        if x < 0.9:
            return h.pick([b.entry.sysid for b in self.agents.values()])
        return h.uint(8)

    def _encode(self, h: Hostile, a: _GcsAgent, msg: Any, sysid: int,
                v1: bool = False) -> bytes:
        """As sent on ``a``'s port: plain, or on a signed station by the agent itself or by
        another holder of the key (its own link id; from any source)."""
        if not self.signed or v1:
            return self.enc(msg, sysid, proto.AGENT_COMPID, v1=v1)
        if sysid == a.entry.sysid and h.rng.random() < 0.5:
            return a.frame(msg, self.now)
        return self.insider(msg, sysid, proto.AGENT_COMPID, h.pick(INSIDER_LINK_IDS), self.now)

    def _period(self, h: Hostile) -> int:
        """An XHAT's or PLAN_ACK's period: late, the agents' current one, (ahead,) absurd."""
        r = h.rng
        k, last = self.period_clock(), self._last_projected() or 0
        x = r.random()
        if x < 0.3:
            return max(0, last - r.randint(0, 5))
        if x < 0.5:
            return k
        if self.ahead and x < 0.6:
            return k + r.randint(1, PERIODS_AHEAD + 1)
        return h.pick((k + 10 ** 4, k + r.randint(10 ** 4, 10 ** 6), 2 ** 31, 2 ** 32 - 1,
                       2 ** 32 - r.randint(1, 100), r.randrange(2 ** 32))) % 2 ** 32

    def _xhat_values(self, h: Hostile, a: _GcsAgent, finite: bool = True) -> list[float]:
        """East, north, east_hat, north_hat: 10 km away, float32 extremes, tiny, plausible,
        or (``finite=False``) NaN/inf in one of them."""
        r = h.rng
        e, n = a.pos
        vals = [e + r.uniform(-30, 30), n + r.uniform(-30, 30), e + r.uniform(-30, 30),
                n + r.uniform(-30, 30)]
        x = r.random()
        if not finite:
            vals[r.randrange(4)] = h.pick((math.nan, math.inf, -math.inf))
        elif x < 0.3:      # 10 km away: the position, the target, or both
            off = h.pick((1e4, -1e4))
            for j in h.pick(((0, 1), (2, 3), (0, 1, 2, 3), (2,))):
                vals[j] += off
        elif x < 0.45:
            vals[r.randrange(4)] = h.pick((3.4e38, -3.4e38, 1e38, -1e38, 1e7, -1e7))
        elif x < 0.55:
            vals = [h.pick((1e-45, -0.0, 0.0)) for _ in range(4)]
        return vals

    def _xhat_msg(self, period: int, vid: int, vals: list[float], target: int = 0) -> Any:
        """A TUNNEL of type XHAT packed by hand (the constructor would refuse NaN)."""
        body = struct.pack(proto.XHat.FMT, period % 2 ** 32, vid & 0xFF, *vals)
        return M.MAVLink_tunnel_message(target, 0, proto.XHat.TYPE, len(body),
                                        list(body.ljust(proto.TUNNEL_MAX, b"\0")))

    def _ack_msg(self, period: int, vid: int, result: int) -> Any:
        body = struct.pack(proto.PlanAck.FMT, period % 2 ** 32, vid & 0xFF, result & 0xFF)
        return M.MAVLink_tunnel_message(0, 0, proto.PlanAck.TYPE, len(body),
                                        list(body.ljust(proto.TUNNEL_MAX, b"\0")))

    def _vid(self, h: Hostile, a: _GcsAgent) -> int:
        x = h.rng.random()
        return a.id if x < 0.8 else h.pick(list(self.agents)) if x < 0.9 else h.uint(8)

    def _target(self, h: Hostile) -> int:
        x = h.rng.random()
        return 0 if x < 0.65 else 255 if x < 0.9 else h.uint(8)

    def _absurd_message(self, h: Hostile, a: _GcsAgent) -> Any:
        r, u = h.rng, h.uint
        c = r.random()
        if c < 0.1:
            return M.MAVLink_heartbeat_message(u(8), u(8), u(8), u(32), u(8),
                                               h.pick((3, 1, 2, u(8))))
        if c < 0.2:
            return M.MAVLink_global_position_int_message(
                u(32), h.i32(), h.i32(), h.i32(), h.i32(), r.randint(-32768, 32767),
                r.randint(-32768, 32767), r.randint(-32768, 32767), u(16))
        if c < 0.5:
            return self._xhat_msg(self._period(h), self._vid(h, a),
                                  self._xhat_values(h, a, finite=r.random() < 0.85),
                                  self._target(h))
        if c < 0.62:
            d = self.gs.records[-1]["period"] if self.gs.records else 0
            period = d if r.random() < 0.3 else self._period(h)
            return self._ack_msg(period, self._vid(h, a), u(8))
        if c < 0.77:
            msg = h.tunnel()
            msg.target_system = self._target(h)
            return msg
        if c < 0.85:     # our other payloads, well formed: not for the station
            k = self.period_clock()
            p = h.pick((proto.Plan(k, a.id, True, 1.0, 2.0, ((0, 5.0),)),
                        proto.Route(k, a.id, 0, ((0, 1.0),)), proto.Floodmin(k, 0, 1, 2, 3.0),
                        proto.Event(k, 1.0, 2.0), proto.Data(0, 1, 2, 3, 4, b"x" * 20),
                        proto.DataAck((1, 2, 3))))
            return p.to_tunnel(self._target(h))
        if c < 0.9:
            return M.MAVLink_tunnel_message(0, 0, h.pick((0, 1, 0x8000, 0x8D00, 0x8D09, u(16))),
                                            r.randint(0, 128), list(r.randbytes(128)))
        return h.pick((
            M.MAVLink_statustext_message(u(8), r.randbytes(50)),
            M.MAVLink_command_long_message(255, 190, u(16), 0, *(h.f32() for _ in range(7))),
            M.MAVLink_radio_status_message(u(8), u(8), u(8), u(8), u(8), u(16), u(16)),
            M.MAVLink_system_time_message(u(64), u(32))))

    def _absurd_frame(self, h: Hostile, a: _GcsAgent) -> tuple[bytes, bool]:
        msg = self._absurd_message(h, a)
        v1 = msg.id < 256 and h.rng.random() < 0.15
        return self._encode(h, a, msg, self._sysid(h, a), v1), v1

    def _storm(self, h: Hostile, a: _GcsAgent) -> list[bytes]:
        """20 to 80 XHATs of the port's agent, any periods and values, in one or a few reads."""
        r = h.rng
        frames = [self._encode(h, a, self._xhat_msg(self._period(h), a.id,
                                                    self._xhat_values(h, a)), a.entry.sysid)
                  for _ in range(r.randint(20, 80))]
        data = b"".join(frames)
        return [data] if r.random() < 0.5 else h.fragments(data)

    def _mid_frame_reads(self, h: Hostile, a: _GcsAgent) -> list[bytes]:
        """The agent's own heartbeats in reads that each end mid-frame (a busy serial link)."""
        frames = [a.heartbeat(self.now) for _ in range(h.rng.randint(40, 300))]
        cut = h.rng.randint(1, len(frames[0]) - 1)
        return [frames[0][:cut], *(f[cut:] + g[:cut] for f, g in pairwise(frames)),
                frames[-1][cut:]]

    def _counted(self, h: Hostile, a: _GcsAgent) -> Input:
        """A clean frame that one counter must count (kept in ``expected``/``uncounted``)."""
        r, port = h.rng, a.entry.port
        kinds = ["xhat_nonfinite", "wrong_sysid", "xhat_wrong_id", "xhat_implausible",
                 "ack_unknown", "ack_wrong_id", "tunnel_not_for_us"]
        if self.signed:
            kinds += ["unsigned", "forged", "replay"]
        kind = h.pick(kinds)
        k, sysid = self.period_clock(), a.entry.sysid
        counter = kind
        if kind == "xhat_nonfinite":
            counter = "bad_payload"
            msg = self._xhat_msg(self._period(h), a.id, self._xhat_values(h, a, finite=False))
        elif kind == "wrong_sysid":
            sysid = h.pick([s for s in (*(b.entry.sysid for b in self.agents.values()),
                                        1, 99, 254, 0) if s != a.entry.sysid])
            msg = h.pick((M.MAVLink_heartbeat_message(18, 8, 0, 3, 4, 3),
                          self._xhat_msg(k, a.id, self._xhat_values(h, a))))
        elif kind == "xhat_wrong_id":
            msg = self._xhat_msg(k, h.pick([i for i in (*self.agents, 200, 255) if i != a.id]),
                                 self._xhat_values(h, a))
        elif kind == "xhat_implausible":
            if a.fixed:
                counter = "xhat_fixed"
            msg = self._xhat_msg(max(k, self._last_projected() or 0) + r.randint(10 ** 4, 10 ** 9),
                                 a.id, self._xhat_values(h, a))
        elif kind == "ack_unknown":
            msg = self._ack_msg(h.pick((2 ** 32 - 1, k + 10 ** 5, r.randrange(2 ** 31, 2 ** 32))),
                                a.id, h.uint(8))
        elif kind == "ack_wrong_id":
            msg = self._ack_msg(k, h.pick([i for i in (*self.agents, 200) if i != a.id]), 0)
        elif kind == "tunnel_not_for_us":
            msg = self._xhat_msg(k, a.id, self._xhat_values(h, a), target=r.randint(1, 254))
        else:
            msg = self._xhat_msg(self._period(h), a.id, self._xhat_values(h, a))
        if kind == "unsigned":
            counter, data = "link.unsigned_rejected", self.enc(msg, sysid, proto.AGENT_COMPID)
        elif kind == "forged":
            counter = "link.bad_signature"
            data = self.forger(msg, sysid, proto.AGENT_COMPID, h.pick((1, 2, 0)), self.now)
        elif kind == "replay":
            counter, data = "link.bad_signature", a.last_hb
        elif self.signed:
            data = a.frame(msg, self.now) if sysid == a.entry.sysid else \
                self.insider(msg, sysid, proto.AGENT_COMPID, h.pick(INSIDER_LINK_IDS), self.now)
        else:
            data = self.enc(msg, sysid, proto.AGENT_COMPID)
        self._expect = ("link", counter[5:]) if counter.startswith("link.") else ("gs", counter)
        return Input(kind, port, [data])

    def _count_of(self, port: str, expect: tuple[str, str]) -> int:
        scope, name = expect
        if scope == "link":
            return self.gs.links[port].counters[name]
        return self.gs.counters[name]

    def feed(self, inp: Input) -> None:
        """Deliver the input's reads on its port; a counted kind must move its counter."""
        expect, self._expect = self._expect, None
        before = None if expect is None else self._count_of(inp.port, expect)
        for c in inp.chunks:
            self._deliver(inp.port, c)
        if expect is not None:
            self.expected[inp.kind] += 1
            if self._count_of(inp.port, expect) <= before:
                self.uncounted[inp.kind] += 1
        self._measure()
        self._station_errors()

    # -- checks
    def probe(self) -> int:
        """The next period of the agents' clock: every HEARTBEAT, then every robot's XHAT,
        until it is projected; every agent must then have its PLAN of that period."""
        gs = self.gs
        k = self.period_clock() + 1
        self.now = max(self.now, k * GCS_PERIOD_S) + 1e-3
        t_start, n0 = self.now, len(gs.records)
        for a in self.agents.values():
            a.silent = False
        worst = 0
        for attempt in range(1, PROBE_LIMIT + 1):   # alive first: none is planned without
            for a in self.agents.values():
                hb_t = gs.tracks[a.id].hb_t
                if hb_t is None or hb_t < t_start:
                    self._deliver(a.entry.port, a.heartbeat(self.now))
            self._station_errors()
            if all((t := gs.tracks[i].hb_t) is not None and t >= t_start for i in self.agents):
                worst = attempt
                break
            self.now += 1e-3
        else:
            raise ProbeError(f"gcs: heartbeats not taken after {PROBE_LIMIT} valid frames")
        want = {i: self.agents[i].xhat(k, self.now)[0] for i in self.mobile}
        for attempt in range(1, PROBE_LIMIT + 1):
            for i in self.mobile:
                if gs.tracks[i].xhat != want[i]:
                    self._deliver(self.agents[i].entry.port, self.agents[i].xhat(k, self.now)[1])
            self._pump()
            self._station_errors()
            rec = next((r for r in gs.records[n0:] if r["period"] == k), None)
            if rec is not None:
                worst = max(worst, attempt)
                break
            self.now += 1e-3
        else:
            raise ProbeError(f"gcs: period {k} not projected after {PROBE_LIMIT} valid XHATs "
                             f"per robot (last projected: {self._last_projected()}, "
                             f"late XHATs: {gs.counters['xhat_late']})")
        missing = [i for i, a in self.agents.items()
                   if a.last_plan is None or a.last_plan.period != k]
        if missing:
            raise ProbeError(f"gcs: no PLAN of period {k} reached agents {missing}")
        self.probes_ok += 1
        self.feasible_probes += bool(rec["snapped_feasible"])
        gs.status()
        if self.probes_ok % 2 == 0:      # every other batch: one or two agents silent
            for i in self.rng.sample(sorted(self.agents), self.rng.randint(1, 2)):
                self.agents[i].silent = True
        return worst

    def rejected(self) -> dict[str, int]:
        """The station's counters of refused input, and its links' (summed over ports)."""
        c = self.gs.counters
        out = {k: c[k] for k in GCS_REFUSED}
        for k in GCS_LINK_REFUSED:
            out[f"link.{k}"] = sum(link.counters[k] for link in self.gs.links.values())
        return out

    def sizes(self) -> dict[str, int]:
        """Link buffers (parsers: their peak since the last check), signing streams, XHAT
        tables, deliveries, releases, planners, forward buffer, log keys (peaks since the last
        check), records."""
        gs = self.gs
        out: dict[str, int] = {}
        for port, link in gs.links.items():
            key = f"parser_buf.{port}"
            out[key] = max(self._peak.pop(key, 0), _parser_len(link))
            out[f"out_queue.{port}"] = len(link.port._out)
            if self.signed:
                out[f"signing_streams.{port}"] = len(link.mav.signing.stream_timestamps)
                out[f"good_streams.{port}"] = len(link.port._good_streams)
        for k, v in self._tables().items():
            out[k] = max(self._peak.pop(k, 0), v)
        out.update({"records": len(gs.records), "log_records": self.log.count})
        return out

    def caps(self) -> dict[str, int]:
        """The station's own bounds; records one per period of the agents' clock (or per
        ``wait_s`` with ``ahead``); warnings per key and ``LOG_EVERY_S``, one per projection."""
        ports = len(self.gs.links)
        out: dict[str, int] = {}
        for port in self.gs.links:
            out[f"parser_buf.{port}"] = MAX_FRAME
            out[f"out_queue.{port}"] = 0                  # drained by every run()
            if self.signed:
                out[f"signing_streams.{port}"] = MAX_STREAMS
                out[f"good_streams.{port}"] = MAX_STREAMS
        step = self.cfg.wait_s if self.ahead else GCS_PERIOD_S
        records = int(self.now / step) + 2
        out.update({
            "xhat_periods": MAX_PENDING_PERIODS, "first_t": MAX_PENDING_PERIODS,
            "xhat_entries": MAX_PENDING_PERIODS * len(self.mobile),
            "deliveries": KEPT_DELIVERIES, "releases": 0, "planners": MAX_PLANNERS,
            "forward_buf": FORWARD_MAX, "log_keys": GCS_WARN_KINDS * (ports + 1),
            "records": records,
            "log_records": int(GCS_WARN_KINDS * (ports + 1) * (self.now / LOG_EVERY_S + 1))
            + records})
        return out

    def health(self) -> dict[str, Any]:
        """Projections (probes' and hostile XHATs'), plans out and back, what was counted."""
        c, agents = self.gs.counters, self.agents.values()
        return {"virtual_s": round(self.now, 1), "period_clock": self.period_clock(),
                "projections": c["projections"], "probe_projections": self.probes_ok,
                "feasible_probes": self.feasible_probes, "infeasible": c["infeasible"],
                "in_force_period": self.gs.in_force_period, "xhat_accepted": c["xhat"],
                "plans_sent": c["plans_sent"], "resends": c["resends"], "acks": c["ack"],
                "plans_received": sum(a.plans for a in agents),
                "routes_received": sum(a.routes for a in agents),
                "bad_frames_from_station": sum(a.bad_from_station for a in agents),
                "forwarded_bytes": self.forwarded, "forward_in_bytes": c["forward_in_bytes"],
                "handler_errors": c["handler_errors"], "solver_errors": c["solver_errors"],
                "counted_inputs": sum(self.expected.values()),
                "uncounted": dict(sorted(self.uncounted.items())),
                "valid_frames": self.valid_sent, "valid_frames_lost": self.valid_lost,
                "planner_runtime_warnings": dict(self.runtime_warnings.most_common(5)),
                "station_tracebacks": self.log.tracebacks[:3]}

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """The station projects and plans: every probe's period projected, feasible, and its
        PLAN at every agent; nothing it sent malformed, none of its own exceptions, every
        counted kind counted."""
        h = rep.health
        return {
            "probe_projections": Check(h["probe_projections"], ">=", rep.probes),
            "feasible_probes": Check(h["feasible_probes"], "==", h["probe_projections"]),
            "plans_received": Check(h["plans_received"], ">=",
                                    h["probe_projections"] * len(self.agents)),
            "valid_frames_lost": Check(h["valid_frames_lost"], "<=", lost_bound(rep.inputs)),
            "bad_frames_from_station": Check(h["bad_frames_from_station"], "==", 0),
            "station_errors": Check(h["handler_errors"] + h["solver_errors"], "==", 0),
            "uncounted": Check(sum(h["uncounted"].values()), "==", 0)}

    def close(self) -> None:
        """Detach the log handler."""
        logging.getLogger("groundstation").removeHandler(self.log)


# ---------------------------------------------------------------------------------------------
TARGETS: dict[str, Callable[[int], Rig]] = {
    "agent": AgentRig,
    "agent_signed": lambda seed: AgentRig(seed, signed=True),
    "agent_all": lambda seed: AgentRig(seed, state_spoofs=True),
    "vehicle": VehicleRig,
    "vehicle_signed": lambda seed: VehicleRig(seed, signed=True),
    "gcs": GcsRig,
    "gcs_signed": lambda seed: GcsRig(seed, signed=True)}
#: Ticks of valid traffic before the first hostile input (bring-up done, periods started; the
#: gcs rigs bring their station up themselves: heartbeats, period 1 projected).
WARMUP_TICKS = {"agent": 2500, "agent_signed": 2500, "agent_all": 2500, "vehicle": 500,
                "vehicle_signed": 500, "gcs": 0, "gcs_signed": 0}


def fuzz_target(name: str, n: int, seed: int = 0, batch: int = 1000,
                trace_memory: bool = False, hostile: bool = True) -> Report:
    """Build the rig ``name`` (a key of :data:`TARGETS`) and :func:`run` it."""
    return _run_target(name, n, seed, batch, trace_memory, hostile)[0]


def _run_target(name: str, n: int, seed: int, batch: int, trace_memory: bool = False,
                hostile: bool = True) -> tuple[Report, Rig]:
    rig = TARGETS[name](seed)
    try:
        return run(rig, n, seed, batch, WARMUP_TICKS[name], trace_memory,
                   hostile=hostile), rig
    finally:
        close = getattr(rig, "close", None)
        if close is not None:
            close()


@dataclass
class Verdict:
    """A fuzz run of one target, what it is compared with, and every check (:func:`checks`)."""

    report: Report
    baseline: Report | None
    traced: Report | None
    checks: dict[str, Check]

    @property
    def ok(self) -> bool:
        """Every check holds."""
        return all(c.ok for c in self.checks.values())


def evaluate(name: str, n: int, seed: int = 0, batch: int = 1000,
             trace_inputs: int = 0) -> Verdict:
    """Fuzz target ``name`` with ``n`` inputs; run it unfuzzed for the same steps where its
    checks need that baseline, and traced for ``trace_inputs`` inputs (0: not); check."""
    rep, rig = _run_target(name, n, seed, batch)
    base = _run_target(name, n, seed, batch, hostile=False)[0] if rig.NEEDS_BASELINE else None
    traced = _run_target(name, trace_inputs, seed, batch, trace_memory=True)[0] \
        if trace_inputs > 0 else None
    return Verdict(rep, base, traced, checks(rig, rep, base, traced))
