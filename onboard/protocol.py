"""mavswarm's own MAVLink traffic: every custom message, in one place.

Standard messages are used wherever their meaning fits: ``HEARTBEAT`` on every link (it also
makes the SiK radio report ``RADIO_STATUS``), ``GLOBAL_POSITION_INT`` for a neighbour's
position, ``SYSTEM_TIME`` for the shared period clock, ``COMMAND_ACK``-style acknowledgements
where a command was sent.  What has no standard message travels in ``TUNNEL`` (id 385), whose
``payload_type`` values above 32767 are reserved for local protocols (MAVLink Tunnel Protocol,
mavlink.io/en/services/tunnel.html).  The ground station imports this module; nothing here
imports the rest of the agent.

All payloads are little-endian ``struct`` layouts, versioned by their payload type, and every
decoder rejects a wrong length or a non-finite number with :class:`ProtocolError` (the caller
counts and logs it, and keeps running).

====== ======== ====================== ==================================================
type   name     direction              layout (after the u32 period)
====== ======== ====================== ==================================================
0x8D01 FLOODMIN agent -> neighbours    round u8, best_id u8, sender u8, best_dist f32,
                                       reach u8
0x8D02 EVENT    event source -> agents east f32, north f32
0x8D03 XHAT     agent -> ground        id u8, east, north, east_hat, north_hat f32
0x8D04 PLAN     ground -> agent        id u8, feasible u8, east, north f32, n u8,
                                       n x (neighbour id u8, power dBm f32)
0x8D05 PLAN_ACK agent -> ground        id u8, result u8 (MAV_RESULT)
0x8D06 ROUTE    ground -> agent        id u8, flow dest u8, n u8,
                                       n x (next hop id u8, rate f32)
====== ======== ====================== ==================================================

The data plane (payload traffic of the flows, Section V) and the clock exchange have no period
field:

====== ======== ====================== ==================================================
type   name     direction              layout
====== ======== ====================== ==================================================
0x8D07 DATA     agent -> next hop      flow dest u8, source u8, hop seq u16, seq u32,
                                       created ms u32, n u8, n bytes of payload
0x8D08 DATA_ACK next hop -> agent      n u8, n x hop seq u16
0x8D09 CLOCK    agent -> neighbours    stratum u8, reference id u8, epoch u8
====== ======== ====================== ==================================================

The period clock is agreed over the radio links with the standard ``TIMESYNC`` (request
``tc1 = 0, ts1 =`` the sender's time; reply ``tc1 =`` the responder's shared time, ``ts1``
echoed; nanoseconds), each request sent with a ``CLOCK`` saying which reference the sender
follows and how many hops from it it is (``onboard.timesync``).

A ROUTE gives, for one flow, the rates ``r^phi_ij`` (rate units of the plan, (11)) on the
agent's outgoing links; one ROUTE per flow follows each PLAN, and the PLAN_ACK covers them.
``seq`` numbers a source's packets of one flow (the destination measures delivery and drops
duplicates by it); ``hop seq`` numbers the packets on one radio link, and the next hop
acknowledges each with DATA_ACK (SiK does not retransmit, so the data plane does, per hop).
``created ms`` is the shared clock (Unix ms, modulo 2^32) when the source made the packet.

Positions are metres east/north of the swarm's shared geodetic origin (docs/design.md, "Frames
and the shared origin").
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2
#: Component id agents use on radio ports (MAV_COMP_ID_ONBOARD_COMPUTER).
AGENT_COMPID = 191
#: The agent's top-level states (``onboard.agent_states``); an agent's HEARTBEAT to the ground
#: station carries the index of its state here as ``custom_mode``.
AGENT_STATES = ("bringup", "to_start", "ready", "period", "pilot", "no_autopilot",
                "link_lost", "stopped")
#: TUNNEL payload capacity.
TUNNEL_MAX = 128
#: Largest finite float32.
FLT32_MAX = 3.4028234663852886e38


class ProtocolError(ValueError):
    """A TUNNEL payload that is not a valid mavswarm message."""


def _finite(*xs: float) -> None:
    for x in xs:
        if not math.isfinite(x):
            raise ProtocolError(f"non-finite value {x!r}")


def _head_and_items(name: str, data: bytes, head: str, item: str
                    ) -> tuple[tuple[Any, ...], tuple[tuple[Any, ...], ...]]:
    """A header whose last field is a count ``n``, then ``n`` items of one layout."""
    h = struct.calcsize(head)
    if len(data) < h:
        raise ProtocolError(f"{name}: truncated header")
    fields_ = struct.unpack(head, data[:h])
    n, size = fields_[-1], struct.calcsize(item)
    if len(data) != h + n * size:
        raise ProtocolError(f"{name}: {len(data)} bytes for {n} entries")
    return fields_, tuple(struct.unpack(item, data[h + k * size:h + (k + 1) * size])
                          for k in range(n))


@dataclass(frozen=True)
class _Payload:
    TYPE: ClassVar[int] = 0
    FMT: ClassVar[str] = "<"

    def pack(self) -> bytes:
        return struct.pack(self.FMT, *self._fields())

    def _fields(self) -> tuple[Any, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))

    @classmethod
    def unpack(cls, data: bytes) -> _Payload:
        size = struct.calcsize(cls.FMT)
        if len(data) != size:
            raise ProtocolError(f"{cls.__name__}: {len(data)} bytes, expected {size}")
        return cls(*struct.unpack(cls.FMT, data))

    def to_tunnel(self, target_system: int = 0, target_component: int = 0) -> Any:
        """This payload as a MAVLink TUNNEL message."""
        body = self.pack()
        return M.MAVLink_tunnel_message(target_system, target_component, self.TYPE, len(body),
                                        list(body.ljust(TUNNEL_MAX, b"\0")))


@dataclass(frozen=True)
class Floodmin(_Payload):
    """One Floodmin round (Lynch, Distributed Algorithms, 1996): the smallest (dist, id) known.

    ``reach``: the sender's best already covers every robot within that many hops of it
    (0: only itself); ``known``: the ids whose values the sender's best has folded in (itself
    and every id its neighbours' messages listed).  Either certifies a complete Floodmin
    (``onboard.floodmin``); ``known`` does so whatever path the values took, so a
    lost message on one link costs nothing where another path carried the same ids.

    Wire layout: ``<IBBBfB`` (12 bytes), then ``known`` as a bitmap, bit ``i % 8`` of byte
    ``i // 8`` for id ``i``, trailing zero bytes left out (0-32 bytes; 12 bytes alone, as
    before ``known`` existed, is an empty set).
    """

    TYPE: ClassVar[int] = 0x8D01
    FMT: ClassVar[str] = "<IBBBfB"
    period: int
    round: int
    best_id: int
    sender: int
    best_dist: float
    reach: int = 0
    known: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        _finite(self.best_dist)
        if self.best_dist < 0:
            raise ProtocolError("negative distance")
        if self.reach < 0:
            raise ProtocolError("negative reach")
        if any(not 0 <= i <= 255 for i in self.known):
            raise ProtocolError("known ids must be in [0, 255]")

    def pack(self) -> bytes:
        # A finite distance beyond float32 (to an absurd but finite event) goes as the largest
        # float32: still "farther than anything", where struct would raise.
        head = struct.pack(self.FMT, self.period, self.round, self.best_id, self.sender,
                           min(self.best_dist, FLT32_MAX), min(self.reach, 255))
        bits = bytearray((max(self.known) // 8 + 1) if self.known else 0)
        for i in self.known:
            bits[i // 8] |= 1 << (i % 8)
        return head + bytes(bits)

    @classmethod
    def unpack(cls, data: bytes) -> Floodmin:
        size = struct.calcsize(cls.FMT)
        if not size <= len(data) <= size + 32:
            raise ProtocolError(f"Floodmin: {len(data)} bytes, expected {size} to {size + 32}")
        known = frozenset(8 * b + j for b, byte in enumerate(data[size:]) for j in range(8)
                          if byte >> j & 1)
        return cls(*struct.unpack(cls.FMT, data[:size]), known=known)


@dataclass(frozen=True)
class Event(_Payload):
    """The event ``Z^k`` of period ``k`` (Section II), in the shared frame."""

    TYPE: ClassVar[int] = 0x8D02
    FMT: ClassVar[str] = "<Iff"
    period: int
    east: float
    north: float

    def __post_init__(self) -> None:
        _finite(self.east, self.north)


@dataclass(frozen=True)
class XHat(_Payload):
    """An agent's position and unconstrained next position ``x_hat_i`` (24) for the planner."""

    TYPE: ClassVar[int] = 0x8D03
    FMT: ClassVar[str] = "<IBffff"
    period: int
    id: int
    east: float
    north: float
    east_hat: float
    north_hat: float

    def __post_init__(self) -> None:
        _finite(self.east, self.north, self.east_hat, self.north_hat)


@dataclass(frozen=True)
class Plan(_Payload):
    """The ground station's projected waypoint (25) and per-link transmit powers for one agent."""

    TYPE: ClassVar[int] = 0x8D04
    HEAD: ClassVar[str] = "<IBBffB"
    LINK: ClassVar[str] = "<Bf"
    period: int
    id: int
    feasible: bool
    east: float
    north: float
    powers_dbm: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        _finite(self.east, self.north, *(p for _, p in self.powers_dbm))
        if struct.calcsize(self.HEAD) + len(self.powers_dbm) * struct.calcsize(self.LINK) \
                > TUNNEL_MAX:
            raise ProtocolError("too many links for one PLAN message")

    def pack(self) -> bytes:
        out = struct.pack(self.HEAD, self.period, self.id, int(self.feasible), self.east,
                          self.north, len(self.powers_dbm))
        return out + b"".join(struct.pack(self.LINK, j, p) for j, p in self.powers_dbm)

    @classmethod
    def unpack(cls, data: bytes) -> Plan:
        (period, vid, feasible, east, north, _), links = _head_and_items(
            "PLAN", data, cls.HEAD, cls.LINK)
        return cls(period, vid, bool(feasible), east, north, links)


@dataclass(frozen=True)
class PlanAck(_Payload):
    """An agent's answer to a PLAN: ``result`` is a MAV_RESULT."""

    TYPE: ClassVar[int] = 0x8D05
    FMT: ClassVar[str] = "<IBB"
    period: int
    id: int
    result: int


@dataclass(frozen=True)
class Route(_Payload):
    """One flow's planned rates on the agent's outgoing links: ``hops`` = (next hop, rate)."""

    TYPE: ClassVar[int] = 0x8D06
    HEAD: ClassVar[str] = "<IBBB"
    HOP: ClassVar[str] = "<Bf"
    period: int
    id: int
    dest: int
    hops: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        _finite(*(r for _, r in self.hops))
        if any(r < 0 for _, r in self.hops):
            raise ProtocolError("negative routing rate")
        if struct.calcsize(self.HEAD) + len(self.hops) * struct.calcsize(self.HOP) > TUNNEL_MAX:
            raise ProtocolError("too many hops for one ROUTE message")

    def pack(self) -> bytes:
        out = struct.pack(self.HEAD, self.period, self.id, self.dest, len(self.hops))
        return out + b"".join(struct.pack(self.HOP, j, r) for j, r in self.hops)

    @classmethod
    def unpack(cls, data: bytes) -> Route:
        (period, vid, dest, _), hops = _head_and_items("ROUTE", data, cls.HEAD, cls.HOP)
        return cls(period, vid, dest, hops)


@dataclass(frozen=True)
class Data(_Payload):
    """One packet of a flow's payload traffic on its way to ``dest``."""

    TYPE: ClassVar[int] = 0x8D07
    HEAD: ClassVar[str] = "<BBHIIB"
    dest: int
    source: int
    hop_seq: int
    seq: int
    created_ms: int
    body: bytes = b""

    #: the most payload bytes one DATA carries
    MAX_BODY: ClassVar[int] = TUNNEL_MAX - struct.calcsize("<BBHIIB")

    def __post_init__(self) -> None:
        if len(self.body) > self.MAX_BODY:
            raise ProtocolError(f"DATA body of {len(self.body)} bytes (at most {self.MAX_BODY})")

    def pack(self) -> bytes:
        return struct.pack(self.HEAD, self.dest, self.source, self.hop_seq, self.seq,
                           self.created_ms, len(self.body)) + self.body

    @classmethod
    def unpack(cls, data: bytes) -> Data:
        h = struct.calcsize(cls.HEAD)
        if len(data) < h:
            raise ProtocolError("DATA: truncated header")
        dest, source, hop_seq, seq, created, n = struct.unpack(cls.HEAD, data[:h])
        if len(data) != h + n:
            raise ProtocolError(f"DATA: {len(data)} bytes for a body of {n}")
        return cls(dest, source, hop_seq, seq, created, bytes(data[h:]))


@dataclass(frozen=True)
class DataAck(_Payload):
    """The hop seqs of DATA packets received on this link since the last DATA_ACK."""

    TYPE: ClassVar[int] = 0x8D08
    seqs: tuple[int, ...] = ()

    #: the most seqs one DATA_ACK carries
    MAX_SEQS: ClassVar[int] = (TUNNEL_MAX - 1) // 2

    def __post_init__(self) -> None:
        if len(self.seqs) > self.MAX_SEQS or any(not 0 <= s < 2**16 for s in self.seqs):
            raise ProtocolError("DATA_ACK: too many seqs or a seq out of range")

    def pack(self) -> bytes:
        return struct.pack(f"<B{len(self.seqs)}H", len(self.seqs), *self.seqs)

    @classmethod
    def unpack(cls, data: bytes) -> DataAck:
        if not data or len(data) != 1 + 2 * data[0]:
            raise ProtocolError(f"DATA_ACK: {len(data)} bytes")
        return cls(tuple(struct.unpack(f"<{data[0]}H", data[1:])))


@dataclass(frozen=True)
class ClockInfo(_Payload):
    """Sent with every ``TIMESYNC`` request on a radio link: the sender's stratum (0: it is the
    reference; 16: it follows no one), the id of the reference it follows, and its clock's
    epoch, one more at each step of its shared clock (modulo 256), so that a neighbour drops
    the samples it took of the clock before the step (``onboard.timesync``)."""

    TYPE: ClassVar[int] = 0x8D09
    FMT: ClassVar[str] = "<BBB"
    stratum: int
    reference: int
    epoch: int = 0


PAYLOADS: dict[int, type[_Payload]] = {c.TYPE: c for c in (Floodmin, Event, XHat, Plan,
                                                           PlanAck, Route, Data, DataAck,
                                                           ClockInfo)}


def decode_tunnel(msg: Any) -> _Payload | None:
    """The mavswarm payload of a TUNNEL message; None if the type is not ours.

    Raises :class:`ProtocolError` for one of our types with a malformed body.  Any other
    message (a HEARTBEAT on the events port, say) is not ours either: None.
    """
    if msg.get_type() != "TUNNEL":
        return None
    cls = PAYLOADS.get(int(msg.payload_type))
    if cls is None:
        return None
    n = int(msg.payload_length)
    if not 0 <= n <= TUNNEL_MAX:
        raise ProtocolError(f"payload_length {n}")
    try:
        return cls.unpack(bytes(msg.payload[:n]))
    except struct.error as e:
        raise ProtocolError(str(e)) from None
