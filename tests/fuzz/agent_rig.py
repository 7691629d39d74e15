"""Fuzz rig of the onboard agent (:class:`AgentRig`).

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
"""

from __future__ import annotations

import math
import random
import struct
from collections import Counter
from collections.abc import Callable
from typing import Any, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard import protocol as proto
from onboard.agent import AUTOPILOT, EVENT_HORIZON, EVENTS, Agent, AgentConfig, PeriodTiming
from onboard.geo import geodetic_to_ned, ned_to_geodetic
from onboard.rssi import SIK_COMPID, SIK_SYSID
from onboard.signing import RADIO_REPORT_IDS
from sitl.vehicle import SimVehicle, VehicleConfig
from tests.fuzz.common import (
    EPOCH,
    HOME,
    MAX_FRAME,
    PROBE_FRAMES,
    PROBE_LIMIT,
    Check,
    Input,
    ProbeError,
    Report,
    frames_taken,
    lost_bound,
    parse_all,
    parser_len,
    port_view,
)
from tests.fuzz.frames import Encoder, Hostile, SignedPeers, frames_in

M = mavlink2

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
        for m in parse_all(self.rx, data):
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


def _agent_view(a: Agent) -> dict[str, int]:
    """What the rig reads of the agent: its period (``period``, -1 before the first), the
    Floodmin messages it keeps (``flood_messages``, over its rounds), and the commands queued
    for its autopilot (``queued_commands``)."""
    sizes = a.sizes()
    return {"period": a.period, "flood_messages": sizes["flood_messages"],
            "queued_commands": sizes["queued_commands"]}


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
        before = frames_taken(p)
        self.agent.deliver(port, data, now)
        n = frames_in(data)
        self.valid_sent[port] += n
        self.valid_lost[port] += max(0, n - (frames_taken(p) - before))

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
                                           for m in parse_all(self.tap, d))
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
            period = max(_agent_view(a)["period"], 0) % 2 ** 32
            msg = h.pick((M.MAVLink_global_position_int_message(
                0, self.neighbours[port].lat, self.neighbours[port].lon, 0, 0, 0, 0, 0, 0),
                proto.Floodmin(period, 0, nb, nb, 1.0).to_tunnel()))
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
        k = (max(_agent_view(a)["period"], 0) + EVENT_HORIZON) % 2**32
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
        view = _agent_view(a)
        out = {f"parser_buf.{n}": parser_len(p) for n, p in a.ports.items()}
        out.update({f"out_queue.{n}": port_view(p)["out_bytes"] for n, p in a.ports.items()})
        out["event_z"] = len(a.event_z)
        out["flood_rounds"] = view["flood_messages"]
        out["neighbour_pos"] = len(a.neighbour_pos)
        out["last_good_pos"] = len(a.last_good_pos)
        ap = a.autopilot
        out["autopilot_texts"] = len(ap.texts)
        out["command_queue"] = view["queued_commands"]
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
