"""Fuzz rig of the ground-station service (:class:`GcsRig`).

``gcs`` (``gcs_signed``)
    The real ground-station service, ``groundstation.service.GroundStation`` (an
    ``onboard.mavio.MavPort`` per agent port), with a fixed base and three robots on a
    radio-link chain (:class:`GcsRig`): HEARTBEATs, PLAN_ACKs, and at every probe the robots'
    XHATs of the next period, which must be projected and reach every agent as PLANs.
    Hostile input goes to the agent ports (and the forward port, and an unknown port): besides
    the mutations below, XHATs with NaN/inf (refused at decode: counted), 10 km away or at
    float32 extremes, late, huge or wrapped ("negative") periods, other agents' ids and system
    ids, PLAN_ACKs of unknown periods, XHAT storms, reads that always end mid-frame, and on the
    signed station unsigned, forged, replayed and key holders' frames from other sources.
    (The planner's configuration and plan files, which the station reads at start, are fuzzed
    by hypothesis in ``tests/test_fuzz.py``.)
"""

from __future__ import annotations

import logging
import math
import random
import struct
import traceback
import warnings
from collections import Counter
from itertools import pairwise
from pathlib import Path
from typing import Any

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
from tests.fuzz.common import (
    MAX_FRAME,
    PROBE_FRAMES,
    PROBE_LIMIT,
    Check,
    Input,
    ProbeError,
    Report,
    lost_bound,
    parser_len,
    port_view,
    where,
)
from tests.fuzz.frames import WRONG_KEY, Encoder, Hostile, SigningEncoder, frames_in

M = mavlink2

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
            self.last = f"{record.getMessage()}: {type(e).__name__}: {e} [{where(e)}]"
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
        before = None if link is None else self.gs.link_counters(port)["frames_in"]
        self.gs.deliver(port, data, self.now)
        if link is not None:   # the parser's buffer right after each read (its peak)
            key = f"parser_buf.{port}"
            self._peak[key] = max(self._peak.get(key, 0), parser_len(link))
            if valid:
                n = frames_in(data)
                self.valid_sent += n
                self.valid_lost += max(0, n - (self.gs.link_counters(port)["frames_in"]
                                               - before))

    def _tables(self) -> dict[str, int]:
        return self.gs.sizes()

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
            return self.gs.link_counters(port)[name]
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
            out[f"link.{k}"] = sum(self.gs.link_counters(port)[k] for port in self.gs.links)
        return out

    def sizes(self) -> dict[str, int]:
        """Link buffers (parsers: their peak since the last check), signing streams, XHAT
        tables, deliveries, releases, planners, forward buffer, log keys (peaks since the last
        check), records."""
        gs = self.gs
        out: dict[str, int] = {}
        for port, link in gs.links.items():
            key = f"parser_buf.{port}"
            out[key] = max(self._peak.pop(key, 0), parser_len(link))
            pv = port_view(link)
            out[f"out_queue.{port}"] = pv["out_bytes"]
            if self.signed:
                out[f"signing_streams.{port}"] = len(link.mav.signing.stream_timestamps)
                out[f"good_streams.{port}"] = pv["good_streams"]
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
