"""The event source: ``Z^k`` announced to the agents in real time (``mavswarm events``).

Algorithm 1's coverage step needs each period's event ``Z^k`` (Section II) at every agent
before period ``k`` starts.  In the fast simulator the harness hands it to the agents
in-process; in the field and against SITL this service announces it as the ``Event`` TUNNEL
payload (``onboard.protocol``) on each agent's ``--events`` link.

Where events come from (one or more at once):

* a schedule: ``period,east,north`` rows, or ``t_s,east,north`` rows timed in seconds after
  the mission start (the period that contains ``t_s``) -- ``mavswarm configs`` writes the
  scenario's seeded draw as ``events.csv``, the same events the fast simulator uses for that
  seed;
* an operator: JSON lines on a UDP port, ``{"x": 120, "y": 40}`` (east, north in metres of the
  shared frame; ``"period": k`` to aim at one period), each for the first period whose
  announcement has not begun and that has no event yet.

One event per period: a second one for a period already given is logged as dropped, never
silently replaced (an event already announced cannot be taken back from the agents).

Timing: ``Z^k`` is announced ``lead_s`` before period ``k`` starts (``mission_start + k P``),
``repeats`` times ``repeat_gap_s`` apart, because UDP and radios lose datagrams and an
agent keeps the first copy and ignores the rest.  The lead covers clock offsets between this
computer and the autopilots' ``SYSTEM_TIME`` (the agents' period clock; real SITL's runs up
to 2 s behind the host), and stays well inside the agents' window (``EVENT_HORIZON`` periods
ahead).

:class:`EventSource` is the sans-IO core (time in, payloads out); :func:`serve` is its
runtime: one UDP socket that agents connect to with ``--events udpout:HOST:PORT``.  The agents'
1 Hz HEARTBEAT on that link tells the service where each agent is (by source address, one
MAVLink stream per peer, signed with the swarm key when there is one: with a key, only a
heartbeat that passed signing makes an address a peer); every event goes to every peer.
Outputs in ``--out``: ``events.json`` (each event: period, position, source, when announced;
the dropped ones too), ``events-<host>-<port>.tlog`` per agent link, ``status.json``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import selectors
import signal
import socket
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import gcs_port, port_counters
from groundstation.station_files import station_tlogs
from onboard.files import write_json_atomic
from onboard.mavio import MavPort
from onboard.protocol import Event

log = logging.getLogger(__name__)
M = mavlink2

#: the service's MAVLink identity: a ground station's sysid, its own component
EVENTS_SYSID = 255
EVENTS_COMPID = 191


class EventsError(ValueError):
    """An event schedule or operator message that cannot be used."""


@dataclass
class Announced:
    """One period's event and what became of it."""

    period: int
    east: float
    north: float
    source: str                     # "schedule", "operator" or a file name
    sent: list[float] = field(default_factory=list)   # Unix times of each copy
    dropped: str | None = None      # why it was never announced


def read_schedule(path: str | Path, period_s: float) -> dict[int, tuple[float, float]]:
    """``period,east,north`` or ``t_s,east,north`` rows (a header names the columns).

    Raises :class:`EventsError` naming the file, row and problem: a schedule with a bad row is
    refused whole, so a typo cannot silently leave periods without events."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise EventsError(f"{p}: {e.strerror or e}") from None
    rows = list(csv.reader(line for line in text.splitlines() if line.strip()
                           and not line.lstrip().startswith("#")))
    if not rows:
        raise EventsError(f"{p}: no rows")
    head = [c.strip().lower() for c in rows[0]]
    if head[:1] not in (["period"], ["t_s"]) or head[1:3] != ["east", "north"]:
        raise EventsError(f"{p}: the header must be period,east,north or t_s,east,north, "
                          f"got {','.join(rows[0])}")
    timed = head[0] == "t_s"
    out: dict[int, tuple[float, float]] = {}
    for n, row in enumerate(rows[1:], start=2):
        try:
            when, east, north = (float(c) for c in row[:3])
        except ValueError:
            raise EventsError(f"{p}: row {n}: expected three numbers, got {row}") from None
        if not all(math.isfinite(v) for v in (when, east, north)) or when < 0:
            raise EventsError(f"{p}: row {n}: non-finite or negative value in {row}")
        if not timed and when != int(when):
            raise EventsError(f"{p}: row {n}: period {row[0]} is not an integer")
        k = int(when // period_s) if timed else int(when)
        if k in out:
            raise EventsError(f"{p}: row {n}: a second event for period {k} (one per period)")
        out[k] = (east, north)
    return out


def write_schedule(path: Path, events: Iterable[Iterable[float]]) -> None:
    """Events of periods 0, 1, ... as ``period,east,north`` rows."""
    lines = ["period,east,north"]
    lines += [f"{k},{float(e)!r},{float(n)!r}" for k, (e, n) in enumerate(events)]
    path.write_text("\n".join(lines) + "\n")


class EventSource:
    """Which event to announce when (sans-IO: Unix time in, ``Event`` payloads out)."""

    def __init__(self, mission_start_unix: float, period_s: float,
                 schedule: Mapping[int, tuple[float, float]] | None = None,
                 source: str = "schedule", lead_s: float = 3.0, repeats: int = 3,
                 repeat_gap_s: float = 0.5, periods: int | None = None) -> None:
        if not period_s > 0 or not math.isfinite(mission_start_unix):
            raise EventsError("a positive period and a finite mission start are needed")
        if not 0 < lead_s < 8 * period_s or repeats < 1:
            raise EventsError(f"lead_s must be in (0, 8 periods) and repeats >= 1 "
                              f"(lead {lead_s}, repeats {repeats})")
        self.mission_start = mission_start_unix
        self.period_s = period_s
        self.lead_s, self.repeats, self.gap = lead_s, repeats, repeat_gap_s
        self.periods = periods
        self.events: dict[int, Announced] = {}
        self.dropped: list[Announced] = []
        for k, (e, n) in (schedule or {}).items():
            if periods is None or k < periods:
                self.events[k] = Announced(k, float(e), float(n), source)

    def announce_at(self, k: int) -> float:
        """Unix time of period ``k``'s first announcement."""
        return self.mission_start + k * self.period_s - self.lead_s

    def open_period(self, now: float) -> int:
        """The first period whose announcement has not begun at ``now``."""
        return max(0, math.floor((now - self.mission_start + self.lead_s) / self.period_s) + 1)

    def _free_period(self, now: float) -> int:
        k = self.open_period(now)
        while k in self.events:
            k += 1
        return k

    def operator(self, line: bytes | str, now: float) -> Announced:
        """One operator JSON line; the event it became (``dropped`` says if it was not
        taken).  Raises :class:`EventsError` for a line that is not an event."""
        try:
            msg = json.loads(line)
            east, north = float(msg["x"]), float(msg["y"])
            k = int(msg["period"]) if "period" in msg else self._free_period(now)
        except (ValueError, TypeError, KeyError) as e:
            raise EventsError(f"operator: expected {{\"x\": east, \"y\": north}}, got "
                              f"{line!r} ({e})") from None
        if not (math.isfinite(east) and math.isfinite(north)):
            raise EventsError(f"operator: non-finite position in {line!r}")
        a = Announced(k, east, north, "operator")
        if k in self.events:
            a.dropped = f"period {k} already has an event"
        elif now >= self.announce_at(k):
            a.dropped = f"period {k}'s announcement has begun"
        elif self.periods is not None and k >= self.periods:
            a.dropped = f"period {k} is past the mission's {self.periods} periods"
        if a.dropped:
            self.dropped.append(a)
            log.warning("events: operator event (%g, %g) for period %d dropped: %s", east,
                        north, k, a.dropped)
        else:
            self.events[k] = a
        return a

    def _next_copy(self, a: Announced) -> float:
        return self.announce_at(a.period) + len(a.sent) * self.gap \
            if len(a.sent) < self.repeats else math.inf

    def deadline(self) -> float:
        """The next Unix time :meth:`poll` has something to send."""
        return min((self._next_copy(a) for a in self.events.values()), default=math.inf)

    def poll(self, now: float) -> list[Event]:
        """The copies due at ``now`` (each event's copies are counted as sent)."""
        due = []
        for a in self.events.values():
            if self._next_copy(a) <= now:
                # a copy past its period's start is late: the agents have begun without it
                if now > self.mission_start + (a.period + 1) * self.period_s:
                    a.sent += [math.nan] * (self.repeats - len(a.sent))
                    continue
                a.sent.append(now)
                due.append(Event(a.period % 2**32, a.east, a.north))
        return due

    def done(self, now: float) -> bool:
        """Every period of the mission is over (only with ``periods``)."""
        return self.periods is not None and \
            now >= self.mission_start + self.periods * self.period_s

    def record(self) -> list[dict[str, Any]]:
        """``events.json``: every event, in period order, then the dropped ones."""
        def row(a: Announced) -> dict[str, Any]:
            return {"period": a.period, "east": a.east, "north": a.north, "source": a.source,
                    "sent_unix": [None if math.isnan(t) else round(t, 3) for t in a.sent],
                    "dropped": a.dropped}
        return [row(self.events[k]) for k in sorted(self.events)] + \
            [row(a) for a in self.dropped]


def _udp_addr(conn: str) -> tuple[str, int]:
    kind, _, rest = conn.partition(":")
    host, _, port = rest.rpartition(":")
    if kind not in ("udpin", "udp") or not host or not port.isdigit():
        raise EventsError(f"expected udpin:HOST:PORT, got {conn!r}")
    return host, int(port)


def serve(source: EventSource, listen: str, out: Path, key: bytes | None = None,
          operator: str | None = None, duration: float | None = None,
          ready: Any = None, handle_signals: bool = True) -> dict[str, Any]:
    """Run ``source`` on UDP until its mission is over, ``duration`` s, or SIGINT/SIGTERM.

    ``ready(addresses)`` is called once the sockets are bound (their real ports).  Returns the
    status written to ``status.json``."""
    out.mkdir(parents=True, exist_ok=True)
    sel = selectors.DefaultSelector()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(_udp_addr(listen))
    sock.setblocking(False)
    sel.register(sock, selectors.EVENT_READ, "agents")
    op = None
    if operator is not None:
        op = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        op.bind(_udp_addr(operator))
        op.setblocking(False)
        sel.register(op, selectors.EVENT_READ, "operator")
    def conn(s: socket.socket) -> str:
        host, port = s.getsockname()[:2]
        return f"udpin:{host}:{port}"

    addresses = {"agents": conn(sock), "operator": None if op is None else conn(op)}
    peers: dict[tuple[str, int], MavPort] = {}
    tlogs = station_tlogs(out, "events-")
    sysids: dict[tuple[str, int], int] = {}
    stop = []
    old = {s: signal.signal(s, lambda *_: stop.append(1))
           for s in ((signal.SIGINT, signal.SIGTERM) if handle_signals else ())}
    status: dict[str, Any] = {}

    def write_status(now: float) -> None:
        status.update({
            "time_unix": round(now, 3), "listen": addresses,
            "peers": {f"{h}:{p}": {"sysid": sysids.get((h, p)), **port_counters(link)}
                      for (h, p), link in peers.items()},
            "announced": sum(1 for a in source.events.values() if a.sent),
            "dropped": len(source.dropped), "bad_operator_lines": bad_op})
        write_json_atomic(out / "status.json", status)
        write_json_atomic(out / "events.json", source.record())

    bad_op = 0
    t_end = time.time() + duration if duration is not None else math.inf
    if ready is not None:
        ready(addresses)
    next_status = 0.0
    try:
        while not stop:
            now = time.time()
            if now >= t_end or source.done(now):
                break
            for payload in source.poll(now):
                for addr in sysids:
                    peers[addr].send(payload.to_tunnel(), now)
                    sock.sendto(peers[addr].take(), addr)
                log.info("events: Z^%d = (%.1f, %.1f) to %d agent(s)", payload.period,
                         payload.east, payload.north, len(sysids))
            if now >= next_status:
                write_status(now)
                tlogs.flush()
                next_status = now + 1.0
            wait = max(0.0, min(source.deadline(), next_status, t_end) - time.time())
            for sk, _ in sel.select(timeout=min(wait, 0.5)):
                s = sk.fileobj
                try:
                    data, addr = s.recvfrom(65536)   # type: ignore[union-attr]
                except OSError:
                    continue
                now = time.time()
                if sk.data == "operator":
                    try:
                        source.operator(data, now)
                    except EventsError as e:
                        bad_op += 1
                        log.warning("%s", e)
                    continue
                link = peers.get(addr)
                if link is None:
                    link = peers[addr] = gcs_port(
                        EVENTS_SYSID, EVENTS_COMPID, key=key, link_id=len(peers) % 256,
                        tlog=tlogs(f"{addr[0]}-{addr[1]}"))
                for m in link.feed(data, now):
                    # an agent is a peer once one of its heartbeats passed signing
                    if m.get_type() != "HEARTBEAT" or addr in sysids:
                        continue
                    sysids[addr] = m.get_srcSystem()
                    log.info("events: agent %d at %s:%d", sysids[addr], *addr)
                    # a late joiner gets the events already being announced
                    for a in source.events.values():
                        if a.sent and now < source.mission_start + (a.period + 1) * \
                                source.period_s:
                            link.send(Event(a.period % 2**32, a.east, a.north).to_tunnel(),
                                      now)
                    if link.pending:
                        sock.sendto(link.take(), addr)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        write_status(time.time())
        tlogs.close()
        sel.close()
        sock.close()
        if op is not None:
            op.close()
    return status


def run_cli(args: Any) -> int:
    """``mavswarm events``: exit status 0 when the mission is over or stopped, 2 for bad
    input (named on stderr)."""
    import sys

    from onboard.config import ConfigError, load_agent_config
    from onboard.keyfile import load_key
    from onboard.signing import SigningKeyError

    try:
        if args.config is not None:
            cfg = load_agent_config(args.config).config
            mission_start, period_s = cfg.mission_start_unix, cfg.timing.period_s
        else:
            mission_start, period_s = args.mission_start, args.period
        if mission_start is None or period_s is None:
            raise EventsError("give --config AGENT_TOML, or --mission-start and --period")
        schedule = read_schedule(args.schedule, period_s) if args.schedule else None
        if schedule is None and args.operator is None:
            raise EventsError("nothing to announce: give --schedule FILE and/or --operator")
        key = load_key(Path(args.key)) if args.key else None
        src = EventSource(mission_start, period_s, schedule,
                          source=Path(args.schedule).name if args.schedule else "operator",
                          lead_s=args.lead, periods=args.periods)
    except (EventsError, ConfigError, SigningKeyError) as e:
        print(f"mavswarm events: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)

    def ready(addrs: dict[str, Any]) -> None:
        print(f"events: agents connect to {addrs['agents']}"
              + (f"; operator events to {addrs['operator']}" if addrs["operator"] else ""),
              flush=True)
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "events_service.json", {**addrs, "pid": os.getpid()})

    try:
        st = serve(src, args.listen, out, key=key, operator=args.operator,
                   duration=args.duration, ready=ready)
    except (OSError, EventsError) as e:
        print(f"mavswarm events: {e}", file=sys.stderr)
        return 2
    print(f"events: {st['announced']} announced, {st['dropped']} dropped; {out}")
    return 0
