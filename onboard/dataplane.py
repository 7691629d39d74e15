"""The data plane: the flows' payload packets (Section V), generated, forwarded, acknowledged.

Each flow ``phi`` has a destination node.  A source makes packets at its own rate ``a_i``; every
node sends the packets of a flow to the flow's next hops in proportion to the planned rates
``r_ij`` of its ``ROUTE`` (a weighted-fair-queueing choice: the hop whose bytes-per-rate would be
smallest after the packet, so the split is exact to a packet and needs no random numbers).

SiK telemetry radios lose packets and never retransmit, so reliability is per hop: each radio
link numbers its DATA packets (``hop_seq``, u16), keeps at most ``window`` of them unacknowledged,
retransmits one after ``rto_s`` without its DATA_ACK and gives it up after ``max_tries``
transmissions.  A packet given up on one hop goes to another next hop of its flow, if there is
one, up to ``MAX_REROUTES`` times (counted as ``rerouted``): a link in a deep fade should cost
the flow time, not packets, while the rest of the routing carries on.  The receiver
acknowledges every DATA, batching the hop seqs for at most
``ack_delay_s``; it remembers recent hop seqs per link so a retransmission whose ack was lost is
acknowledged again but not forwarded again.  The destination also drops duplicates end to end
by ``(source, seq)`` (a sliding bitmap per source), which catches what hop memory cannot (a
packet re-sent after a route change, a neighbour that restarted its numbering).

The module is sans-IO, like h11: no sockets, no clock.  The caller passes messages in with
:meth:`DataPlane.deliver`, takes the messages to send from :meth:`DataPlane.poll`, and calls
``poll`` again at :meth:`DataPlane.deadline`.  Times are seconds on the caller's monotonic clock
(a time earlier than one already seen counts as that one); ``unix_s`` (the shared clock) only
stamps and measures latency.  Every container is bounded whatever the neighbours send: queues by
``max_queue``, in-flight packets by ``window``, hop-seq memory, pending acks and the dedup
bitmaps by the constants below, and flows and sources by the u8 node ids.  Bad input is counted
and ignored, never raised.
"""

from __future__ import annotations

import logging
import math
import operator
from collections import OrderedDict, deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from onboard.mavio import worth_logging
from onboard.protocol import Data, DataAck

log = logging.getLogger(__name__)

_U16 = 1 << 16
_U32 = 1 << 32
#: Packets of one source behind its newest that the destination tells apart from duplicates.
DEDUP_WINDOW = 4096
_WINDOW_MASK = (1 << DEDUP_WINDOW) - 1
#: Packets in a row from farther behind than that mean the source restarted its numbering.
RESYNC_AFTER = 8
#: Hop seqs remembered per link for duplicate detection (besides their age limit).
SEEN_MAX = 4096
#: Hop seqs waiting to be acknowledged per link (a flood beyond it drops the oldest).
ACK_PENDING_MAX = 4 * DataAck.MAX_SEQS
#: Times one packet may be handed to another next hop after a hop gave it up.
MAX_REROUTES = 2
#: Most packets per second one source may be asked to generate.
MAX_PACKET_RATE = 10_000.0

PORT_COUNTERS = ("sent", "bytes_sent", "retransmitted", "acked", "given_up", "queue_dropped",
                 "sent_back", "received", "duplicates_received", "acks_sent", "acks_unknown",
                 "acks_dropped", "rerouted")
IGNORED_COUNTERS = ("unknown_port", "invalid_message", "bad_time", "bad_demand", "bad_route",
                    "unknown_hop", "bad_rate")

_NEW, _DUP, _STALE = 0, 1, 2


@dataclass(frozen=True)
class DataParams:
    """Data-plane settings (the same on every node of a swarm)."""

    bytes_per_unit: float = 100.0   # payload bytes per second per rate unit of the plan
    body_bytes: int = 100           # payload bytes per DATA packet (<= Data.MAX_BODY)
    ack_delay_s: float = 0.1        # a receiver batches its acks for at most this long
    rto_s: float = 1.0              # retransmit an unacknowledged packet after this
    max_tries: int = 6              # transmissions of one packet on one hop before giving up
    window: int = 32                # unacknowledged packets in flight per link at most
    max_queue: int = 512            # packets queued per link and per flow; oldest dropped

    def __post_init__(self) -> None:
        def number(name: str, positive: bool = True) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v < 0 or (positive and v == 0):
                raise ValueError(f"DataParams.{name} must be a finite "
                                 f"{'positive' if positive else 'non-negative'} number, "
                                 f"not {v!r}")
            return float(v)

        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"DataParams.{name} must be an integer in [{lo}, {hi}], "
                                 f"not {v!r}")

        number("bytes_per_unit")
        integer("body_bytes", 1, Data.MAX_BODY)
        # An ack may be immediate, but not later than the sender's retransmission.
        if number("ack_delay_s", positive=False) >= number("rto_s"):
            raise ValueError(f"DataParams.ack_delay_s ({self.ack_delay_s}) must be shorter "
                             f"than rto_s ({self.rto_s})")
        integer("max_tries", 1, 1000)
        # Less than half the hop-seq space, so a seq in flight is never reused.
        integer("window", 1, _U16 // 2 - 1)
        integer("max_queue", 1, 1 << 20)


class _Pkt:
    """A packet held by this node; ``prev`` is the neighbour it came from (None: made here)."""

    __slots__ = ("body", "created_ms", "dest", "prev", "reroutes", "seq", "source")

    def __init__(self, dest: int, source: int, seq: int, created_ms: int, body: bytes,
                 prev: int | None) -> None:
        self.dest, self.source, self.seq = dest, source, seq
        self.created_ms, self.body, self.prev = created_ms, body, prev
        self.reroutes = 0


class _Flight:
    __slots__ = ("due", "msg", "pkt", "tries")

    def __init__(self, msg: Data, due: float, pkt: _Pkt) -> None:
        self.msg, self.due, self.tries, self.pkt = msg, due, 1, pkt


class _Link:
    """One radio port: the sender side (queue, window) and the receiver side (seen, acks)."""

    def __init__(self, port: str, nbr: int) -> None:
        self.port, self.nbr = port, nbr
        self.next_hop_seq = 0
        self.queue: deque[_Pkt] = deque()
        # Ordered by retransmission time: every (re)send goes to the end with now + rto_s.
        self.in_flight: OrderedDict[int, _Flight] = OrderedDict()
        # hop seq -> (dest, source, seq) and when first seen, oldest first
        self.seen: OrderedDict[int, tuple[tuple[int, int, int], float]] = OrderedDict()
        self.pending_acks: dict[int, None] = {}
        self.ack_due: float | None = None
        self.c = dict.fromkeys(PORT_COUNTERS, 0)


class _Flow:
    def __init__(self, dest: int) -> None:
        self.dest = dest
        self.hops: dict[int, float] = {}       # next hop -> planned rate (> 0), by id
        self.assigned: dict[int, float] = {}   # bytes given to each hop under these hops
        self.waiting: deque[_Pkt] = deque()    # no route yet
        self.demand = 0.0
        self.pending: float | None = None      # set_demand awaiting the next poll's time
        # Source schedule: packet k (1, 2, ...) since the last rate change is due at t0 + k I.
        self.interval = math.inf
        self.t0 = 0.0
        self.k = 0
        self.next_seq = 0
        self.generated_packets = 0
        self.generated_bytes = 0
        self.queue_dropped = 0

    def next_due(self) -> float:
        return self.t0 + (self.k + 1) * self.interval


class _Source:
    """What the destination knows of one source: a dedup bitmap and delivery counters."""

    def __init__(self) -> None:
        self.hi: int | None = None   # newest seq; bit b of mask is seq hi - b
        self.mask = 0
        self.stale_run = 0
        self.bytes = self.packets = self.duplicates = self.stale = 0
        self.latency_sum = 0.0
        self.latency_n = 0

    def accept(self, seq: int) -> int:
        if self.hi is None:
            self.hi, self.mask = seq, 1
            return _NEW
        ahead = (seq - self.hi) % _U32
        if 0 < ahead < _U32 // 2:
            self.mask = ((self.mask << ahead) | 1) & _WINDOW_MASK if ahead < DEDUP_WINDOW else 1
            self.hi, self.stale_run = seq, 0
            return _NEW
        behind = (self.hi - seq) % _U32
        if behind < DEDUP_WINDOW:
            self.stale_run = 0
            bit = 1 << behind
            if self.mask & bit:
                return _DUP
            self.mask |= bit
            return _NEW
        self.stale_run += 1
        if self.stale_run >= RESYNC_AFTER:
            self.hi, self.mask, self.stale_run = seq, 1, 0
            return _NEW
        return _STALE


def _u(v: Any, bits: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < (1 << bits)


def _valid_data(m: Data) -> bool:
    return (_u(m.dest, 8) and _u(m.source, 8) and _u(m.hop_seq, 16) and _u(m.seq, 32)
            and _u(m.created_ms, 32) and isinstance(m.body, bytes)
            and len(m.body) <= Data.MAX_BODY)


class DataPlane:
    """One node's data plane; ``ports`` maps each radio port to the neighbour at its far end."""

    def __init__(self, me: int, ports: Mapping[str, int],
                 params: DataParams = DataParams()) -> None:
        if not _u(me, 8):
            raise ValueError(f"node id {me!r} is not a u8")
        self.me = me
        self.p = params
        self._links: dict[str, _Link] = {}
        self._by_nbr: dict[int, _Link] = {}
        for port, nbr in ports.items():
            if not isinstance(port, str) or not _u(nbr, 8) or nbr == me or nbr in self._by_nbr:
                raise ValueError(f"port {port!r} -> {nbr!r}: one str port per neighbour u8 id "
                                 f"other than {me}")
            self._links[port] = self._by_nbr[nbr] = _Link(port, nbr)
        self._flows: dict[int, _Flow] = {}
        self._sources: dict[int, _Flow] = {}     # flows with demand > 0
        self._pending: dict[int, _Flow] = {}     # flows with a set_demand to apply
        self._delivered: dict[int, _Source] = {}
        self._now = -math.inf
        self._unix_offset: float | None = None   # unix - now, from the last poll that had it
        # A retransmission comes at most (max_tries - 1) rto after the first copy; one more
        # rto covers the link's delay.
        self._seen_horizon = (params.max_tries + 1) * params.rto_s
        self._body = bytes(params.body_bytes)
        self.ignored = dict.fromkeys(IGNORED_COUNTERS, 0)

    # -- input ----------------------------------------------------------------------------------
    def set_demand(self, dest: int, rate_units: float) -> None:
        """This node's own rate ``a_i`` (rate units) for the flow to ``dest``; 0 stops it.

        It takes effect at the next :meth:`poll` (its ``now``), keeping the fraction of a packet
        already accumulated."""
        try:
            rate = float(rate_units)
        except (TypeError, ValueError):
            rate = math.nan
        if not _u(dest, 8) or dest == self.me or not math.isfinite(rate) or rate < 0 \
                or rate * self.p.bytes_per_unit / self.p.body_bytes > MAX_PACKET_RATE:
            self._ignore("bad_demand", "demand %r for flow %r ignored", rate_units, dest)
            return
        flow = self._flow(dest)
        flow.pending = rate
        self._pending[dest] = flow

    def set_routes(self, dest: int, hops: Mapping[int, float] | Iterable[tuple[int, float]]
                   ) -> None:
        """The flow's next hops and planned rates, replacing the old ones.

        Hops that are not neighbours are ignored (counted), as are rates of 0 (never used).
        Packets queued on a link that is no longer a hop of the flow are routed again."""
        if not _u(dest, 8) or dest == self.me:
            self._ignore("bad_route", "routes for flow %r ignored", dest)
            return
        new: dict[int, float] = {}
        try:
            items = list(hops.items() if isinstance(hops, Mapping) else hops)
        except (TypeError, ValueError):
            self._ignore("bad_route", "routes %r for flow %d ignored", hops, dest)
            return
        for item in items:
            try:
                nbr, rate = item
                nbr, rate = operator.index(nbr), float(rate)
            except (TypeError, ValueError):
                self._ignore("bad_route", "hop %r of flow %d ignored", item, dest)
                continue
            if not math.isfinite(rate) or rate < 0:
                self._ignore("bad_rate", "rate %r to %r for flow %d ignored", rate, nbr, dest)
            elif nbr not in self._by_nbr:
                self._ignore("unknown_hop", "hop %r of flow %d is not a neighbour", nbr, dest)
            elif rate > 0:
                new[nbr] = rate
        new = dict(sorted(new.items()))
        flow = self._flow(dest)
        if new == flow.hops:
            return   # the same plan again: keep the split's history
        flow.hops = new
        flow.assigned = dict.fromkeys(new, 0.0)
        moved: list[_Pkt] = []
        for link in self._links.values():
            if link.nbr not in new and any(pkt.dest == dest for pkt in link.queue):
                keep: deque[_Pkt] = deque()
                for pkt in link.queue:
                    (moved if pkt.dest == dest else keep).append(pkt)
                link.queue = keep
        waiting, flow.waiting = flow.waiting, deque()
        for pkt in (*waiting, *moved):
            self._route(pkt)

    def deliver(self, port: str, msg: Data | DataAck, now: float) -> None:
        """A DATA or DATA_ACK received on ``port`` at ``now``."""
        now = self._clock(now)
        link = self._links.get(port) if isinstance(port, str) else None
        if link is None:
            self._ignore("unknown_port", "data-plane message on unknown port %r", port)
        elif isinstance(msg, Data) and _valid_data(msg):
            self._on_data(link, msg, now)
        elif isinstance(msg, DataAck) and isinstance(msg.seqs, tuple):
            self._on_ack(link, msg)
        else:
            self._ignore("invalid_message", "invalid data-plane message on %s", port)

    # -- output ---------------------------------------------------------------------------------
    def poll(self, now: float, unix_s: float | None = None) -> list[tuple[str, Data | DataAck]]:
        """Everything due by ``now``, as (port, message): acks, new packets, retransmissions.

        ``unix_s`` is the shared clock at ``now`` (None if not known yet): it stamps the
        packets made here (``created_ms``, 0 without it) and times deliveries here."""
        now = self._clock(now)
        if unix_s is not None:
            try:
                unix_s = float(unix_s)
            except (TypeError, ValueError):
                unix_s = None
        if unix_s is not None and math.isfinite(unix_s):
            self._unix_offset = unix_s - now
        else:
            unix_s = None
        out: list[tuple[str, Data | DataAck]] = []
        for link in self._links.values():
            if link.ack_due is not None and link.ack_due <= now:
                self._flush_acks(link, out)
        for flow in list(self._sources.values()):
            self._generate(flow, now, unix_s)
        if self._pending:
            for flow in self._pending.values():
                self._apply_demand(flow, now)
            self._pending.clear()
        for link in self._links.values():
            self._transmit(link, now, out)
        return out

    def deadline(self) -> float:
        """The next time :meth:`poll` has something to do (``math.inf``: nothing until input)."""
        t = self._now if self._pending else math.inf
        for flow in self._sources.values():
            t = min(t, flow.next_due())
        for link in self._links.values():
            if link.ack_due is not None:
                t = min(t, link.ack_due)
            if link.in_flight:
                t = min(t, next(iter(link.in_flight.values())).due)
                if link.queue and len(link.in_flight) < self.p.window:
                    t = min(t, self._now)
            elif link.queue:
                t = min(t, self._now)
        return t

    def stats(self) -> dict:
        """JSON-serialisable counters: per port, per flow, deliveries here, ignored input."""
        ports = {}
        for port, link in self._links.items():
            ports[port] = {"neighbour": link.nbr, **link.c, "in_flight": len(link.in_flight),
                           "queued": len(link.queue)}
        flows = {str(d): {"demand": f.demand, "hops": {str(j): r for j, r in f.hops.items()},
                          "generated_packets": f.generated_packets,
                          "generated_bytes": f.generated_bytes, "queued": len(f.waiting),
                          "queue_dropped": f.queue_dropped}
                 for d, f in sorted(self._flows.items())}
        here = {str(s): {"bytes": v.bytes, "packets": v.packets, "duplicates": v.duplicates,
                         "stale": v.stale,
                         "mean_latency_s": v.latency_sum / v.latency_n if v.latency_n else None}
                for s, v in sorted(self._delivered.items())}
        return {"ports": ports, "flows": flows,
                "delivered": {str(self.me): here} if here else {}, "ignored": dict(self.ignored)}

    def delivered(self, dest: int) -> dict[int, int]:
        """At this node as ``dest``: source id -> unique payload bytes received."""
        if dest != self.me:
            return {}
        return {s: v.bytes for s, v in sorted(self._delivered.items())}

    # -- internals ------------------------------------------------------------------------------
    def _ignore(self, counter: str, fmt: str, *args: Any) -> None:
        self.ignored[counter] += 1
        n = self.ignored[counter]
        if worth_logging(n):
            log.warning("data plane %d: " + fmt + " (%s, %d so far)", self.me, *args, counter, n)

    def _clock(self, now: Any) -> float:
        try:
            t = float(now)
        except (TypeError, ValueError):
            t = math.nan
        if not math.isfinite(t):
            self._ignore("bad_time", "time %r ignored", now)
        elif t > self._now:
            self._now = t
        return self._now

    def _flow(self, dest: int) -> _Flow:
        flow = self._flows.get(dest)
        if flow is None:
            flow = self._flows[dest] = _Flow(dest)
        return flow

    def _on_data(self, link: _Link, m: Data, now: float) -> None:
        c = link.c
        c["received"] += 1
        acks = link.pending_acks
        if m.hop_seq not in acks:
            acks[m.hop_seq] = None
            if len(acks) > ACK_PENDING_MAX:
                del acks[next(iter(acks))]
                c["acks_dropped"] += 1
        if link.ack_due is None:
            link.ack_due = now + self.p.ack_delay_s
        if len(acks) >= DataAck.MAX_SEQS:
            link.ack_due = min(link.ack_due, now)
        seen = link.seen
        while seen:
            hs, (_, t) = next(iter(seen.items()))
            if t >= now - self._seen_horizon and len(seen) <= SEEN_MAX:
                break
            del seen[hs]
        ident = (m.dest, m.source, m.seq)
        before = seen.get(m.hop_seq)
        # A remembered hop seq carrying another packet: the sender restarted its numbering.
        if before is not None and before[0] == ident:
            c["duplicates_received"] += 1
            if m.dest == self.me:
                self._source(m.source).duplicates += 1
            return
        seen[m.hop_seq] = (ident, now)
        seen.move_to_end(m.hop_seq)
        if m.dest == self.me:
            self._arrive(m, now)
        else:
            self._route(_Pkt(m.dest, m.source, m.seq, m.created_ms, m.body, link.nbr))

    def _source(self, source: int) -> _Source:
        s = self._delivered.get(source)
        if s is None:
            s = self._delivered[source] = _Source()
        return s

    def _arrive(self, m: Data, now: float) -> None:
        s = self._source(m.source)
        verdict = s.accept(m.seq)
        if verdict == _DUP:
            s.duplicates += 1
            return
        if verdict == _STALE:
            s.stale += 1
            return
        s.packets += 1
        s.bytes += len(m.body)
        if self._unix_offset is not None and m.created_ms:
            d = (math.floor((now + self._unix_offset) * 1000) - m.created_ms) % _U32
            s.latency_sum += (d - _U32 if d >= _U32 // 2 else d) / 1000
            s.latency_n += 1

    def _on_ack(self, link: _Link, m: DataAck) -> None:
        for hs in m.seqs:
            if isinstance(hs, int) and link.in_flight.pop(hs, None) is not None:
                link.c["acked"] += 1
            else:
                link.c["acks_unknown"] += 1

    def _route(self, pkt: _Pkt) -> None:
        """Queue ``pkt`` on the flow's next hop due the most bytes, or wait for a route."""
        flow = self._flow(pkt.dest)
        hops = flow.hops
        best, best_v = None, math.inf
        size = len(pkt.body) or 1
        for nbr, rate in hops.items():
            if nbr == pkt.prev and len(hops) > 1:
                continue
            v = (flow.assigned[nbr] + size) / rate
            if v < best_v:
                best, best_v = nbr, v
        if best is None:
            if len(flow.waiting) >= self.p.max_queue:
                flow.waiting.popleft()
                flow.queue_dropped += 1
            flow.waiting.append(pkt)
            return
        if best == pkt.prev:
            self._by_nbr[best].c["sent_back"] += 1
        self._enqueue(flow, best, pkt)

    def _enqueue(self, flow: _Flow, nbr: int, pkt: _Pkt) -> None:
        """``pkt`` into the queue of the link to ``nbr`` (bounded: the oldest goes), counted
        against that hop's share of the flow."""
        flow.assigned[nbr] += len(pkt.body) or 1
        link = self._by_nbr[nbr]
        if len(link.queue) >= self.p.max_queue:
            link.queue.popleft()
            link.c["queue_dropped"] += 1
        link.queue.append(pkt)

    def _generate(self, flow: _Flow, now: float, unix_s: float | None) -> None:
        t0, k, dt = flow.t0, flow.k, flow.interval
        if t0 + (k + 1) * dt > now:
            return
        j = max(k + 1, math.floor((now - t0) / dt))
        for _ in range(4):   # the float quotient may be off by one either way
            if t0 + (j + 1) * dt <= now:
                j += 1
            elif j > k + 1 and t0 + j * dt > now:
                j -= 1
            else:
                break
        # After a long gap only the newest max_queue packets could survive the queue anyway.
        skip = max(0, j - k - self.p.max_queue)
        flow.next_seq = (flow.next_seq + skip) % _U32
        flow.generated_packets += skip
        flow.generated_bytes += skip * len(self._body)
        flow.queue_dropped += skip
        for i in range(k + skip + 1, j + 1):
            created = 0 if unix_s is None else \
                math.floor((unix_s - (now - (t0 + i * dt))) * 1000) % _U32
            self._route(_Pkt(flow.dest, self.me, flow.next_seq, created, self._body, None))
            flow.next_seq = (flow.next_seq + 1) % _U32
            flow.generated_packets += 1
            flow.generated_bytes += len(self._body)
        flow.k = j

    def _apply_demand(self, flow: _Flow, now: float) -> None:
        rate, flow.pending = flow.pending, None
        if rate is None or rate == flow.demand:
            return
        done = 0.0   # fraction of the next packet accumulated at the old rate
        if flow.demand > 0:
            done = min(max((now - (flow.t0 + flow.k * flow.interval)) / flow.interval, 0.0),
                       1.0)
        flow.demand = rate
        if rate > 0:
            dt = self.p.body_bytes / (rate * self.p.bytes_per_unit)
            flow.interval, flow.t0, flow.k = dt, now + (1.0 - done) * dt - dt, 0
            self._sources[flow.dest] = flow
        else:
            flow.interval = math.inf
            self._sources.pop(flow.dest, None)

    def _transmit(self, link: _Link, now: float, out: list[tuple[str, Data | DataAck]]) -> None:
        p, flights, c = self.p, link.in_flight, link.c
        while flights:
            hs, f = next(iter(flights.items()))
            if f.due > now:
                break
            if f.tries >= p.max_tries:
                del flights[hs]
                c["given_up"] += 1
                self._reroute(f.pkt, link)
                continue
            f.tries += 1
            f.due = now + p.rto_s
            flights.move_to_end(hs)
            c["retransmitted"] += 1
            out.append((link.port, f.msg))
        while link.queue and len(flights) < p.window:
            pkt = link.queue.popleft()
            hs = link.next_hop_seq
            link.next_hop_seq = (hs + 1) % _U16
            msg = Data(pkt.dest, pkt.source, hs, pkt.seq, pkt.created_ms, pkt.body)
            flights[hs] = _Flight(msg, now + p.rto_s, pkt)
            c["sent"] += 1
            c["bytes_sent"] += len(pkt.body)
            out.append((link.port, msg))

    def _reroute(self, pkt: _Pkt, failed: _Link) -> None:
        """Hand a packet given up on ``failed`` to another next hop of its flow, if any."""
        flow = self._flows.get(pkt.dest)
        if flow is None or pkt.reroutes >= MAX_REROUTES or pkt.dest == self.me:
            return
        others = [nbr for nbr in flow.hops if nbr != failed.nbr and nbr != pkt.prev]
        if not others:
            return
        pkt.reroutes += 1
        failed.c["rerouted"] += 1
        best = min(others, key=lambda nbr: ((flow.assigned[nbr] + len(pkt.body)) / flow.hops[nbr],
                                            nbr))
        self._enqueue(flow, best, pkt)

    def _flush_acks(self, link: _Link, out: list[tuple[str, Data | DataAck]]) -> None:
        seqs = list(link.pending_acks)
        link.pending_acks.clear()
        link.ack_due = None
        for i in range(0, len(seqs), DataAck.MAX_SEQS):
            out.append((link.port, DataAck(tuple(seqs[i:i + DataAck.MAX_SEQS]))))
            link.c["acks_sent"] += 1

    def _footprint(self) -> int:
        """Items held in every container (for tests of boundedness)."""
        n = len(self._flows) + len(self._delivered) + len(self._pending)
        for link in self._links.values():
            n += len(link.queue) + len(link.in_flight) + len(link.seen) + len(link.pending_acks)
        for flow in self._flows.values():
            n += len(flow.waiting) + len(flow.hops)
        return n
