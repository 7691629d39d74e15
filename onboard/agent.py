"""The onboard agent's sans-IO core: Algorithm 1 on one vehicle.

``Agent`` is handed bytes per port and the time, and returns bytes per port, like h11's
``Connection``; a runtime (``onboard.runtime`` in real time, ``sitl.fastsim`` on a virtual
clock) moves the bytes.  Ports: ``"autopilot"`` (the flight controller), one port per
neighbour link (its SiK radio; ``AgentConfig.radios`` maps port names to neighbour ids), and
``"events"`` (where the events ``Z^k`` are announced, e.g. by the ground station).  The
vehicle sits behind ``onboard.autopilot.Autopilot``: by default the pymavlink backend on the
``"autopilot"`` port; with the MAVSDK backend there is no such port, and the runtime hands the
core the backend's events through :meth:`Agent.on_vehicle`.

Its top-level states (``STATES``) and the transitions each allows are ``onboard.agent_states``'s:
bring-up, the flight to the start position, the periods, and the failsafes (a pilot taking
over, the autopilot or a radio link lost).  The agent owns one part per concern and moves the
bytes, messages and events between them:

- ``schedule`` (``onboard.period``): which period and phase, on the shared clock ``clock``
  (``onboard.period_clock``);
- ``flood`` (``onboard.floodmin``): Floodmin's agreement on ``i*``;
- ``pairs`` and ``arrival`` (``onboard.perturbation``): SPSA's perturbation pairs, the dwells'
  arrival and what they measured;
- ``neighbours`` (``onboard.neighbours``): the radio links and the neighbours at their ends;
- ``takeoff`` (``onboard.takeoff``): when the takeoff is over and the start reached;
- ``strategy`` (``onboard.rate_mode``): what a period's update becomes, flown by the agent
  itself or, in rate mode (``AgentConfig.rates``), reported to the ground station, whose plan
  is flown instead.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard import spsa
from onboard.agent_config import (
    AUTOPILOT,
    EVENTS,
    GROUND_LOSS_MODES,
    GUARD_MARGIN_DB,
    AgentConfig,
    AlgorithmParams,
    PeriodRecord,
    PeriodTiming,
    RateMode,
)
from onboard.agent_states import COMMANDING, STATES, check_transition
from onboard.autopilot import (
    GUIDED,
    STREAMS,
    Autopilot,
    Bringup,
    Clock,
    Heartbeat,
    Landed,
    MavlinkAutopilot,
    Position,
    Refused,
    VehicleEvent,
)
from onboard.dataplane import DataPlane
from onboard.floodmin import FloodminState
from onboard.geo import ned_to_geodetic
from onboard.mavio import FrameSink, MavPort, worth_logging
from onboard.neighbours import RADIO_PORT_FRAMING, Neighbours
from onboard.period import PeriodSchedule, split_phase
from onboard.period_clock import PeriodClock
from onboard.perturbation import ARRIVAL_SPEED_MPS, ARRIVAL_TOLERANCE_M, Arrival, Perturbations
from onboard.preflight import AutopilotSafety, fence_points
from onboard.protocol import (
    AGENT_COMPID,
    ClockInfo,
    Data,
    DataAck,
    Event,
    Floodmin,
    Plan,
    ProtocolError,
    Route,
    decode_tunnel,
)
from onboard.rate_mode import strategy_for
from onboard.safety import SafetyFilter
from onboard.setpoint_watch import SetpointWatch
from onboard.signing import Signing
from onboard.takeoff import Takeoff
from onboard.timesync import ClockSync

log = logging.getLogger(__name__)
M = mavlink2
__all__ = ["ARRIVAL_SPEED_MPS", "ARRIVAL_TOLERANCE_M", "AUTOPILOT", "EVENTS", "GROUND_LOSS_MODES",
           "GUARD_MARGIN_DB", "GUIDED", "RADIO_PORT_FRAMING", "STATES", "STREAMS", "Agent",
           "AgentConfig", "AlgorithmParams", "PeriodRecord", "PeriodTiming", "RateMode"]

#: Events are kept for at most this many periods ahead, and at most this many in all.
EVENT_HORIZON = 8
MAX_EVENTS = 64


class Agent:
    """See the module docstring."""

    def __init__(self, cfg: AgentConfig, tlogs: Callable[[str], FrameSink] | None = None,
                 epoch_s: float = 0.0, autopilot: Autopilot | None = None,
                 autopilot_safety: AutopilotSafety | None = None) -> None:
        """``autopilot``: the vehicle's backend; by default pymavlink on the "autopilot" port,
        which with ``autopilot_safety`` sets ArduPilot's own fence (the workspace widened by
        ``fence_margin_m``) and GCS failsafe before arming (``onboard.ardupilot_setup``).
        ``tlogs(port)``: where that port records its frames (the runtime's
        ``onboard.tlog.TlogFiles``, which it flushes and closes); none by default.

        Another backend (``onboard.autopilot.MavsdkAutopilot``) has no port here: its driver
        hands the core its events through :meth:`on_vehicle`.
        """
        self.cfg = cfg
        self.state = "bringup"
        self.events: list[tuple[float, str, str]] = []
        self.records: list[PeriodRecord] = []
        self.rng = np.random.default_rng(cfg.seed)
        names = [*([AUTOPILOT] if autopilot is None else []), EVENTS, *cfg.radios]
        # (a fixed node never talks to an autopilot: no empty tlog for that port)
        self.ports = {n: MavPort(cfg.sysid, AGENT_COMPID,
                                 tlogs(n)
                                 if tlogs is not None and not (cfg.fixed and n == AUTOPILOT)
                                 else None,
                                 **(RADIO_PORT_FRAMING if n in cfg.radios else {}),
                                 signing=self._signing(n, link_id), epoch_s=epoch_s)
                      for link_id, n in enumerate(names)}
        eps0 = cfg.algorithm.eps(0)
        if 2.0 * math.sqrt(2.0) * eps0 > cfg.max_step_m:
            # The move from x - eps Delta to x + eps Delta is 2 sqrt(2) eps long; the step limit
            # would cut it short and (16) would divide by a displacement never flown.
            log.warning("agent %d: eps %.1f m needs max_step_m >= %.1f m for its perturbation "
                        "moves (max_step_m is %.1f): the gradient estimate will be biased",
                        cfg.id, eps0, 2.0 * math.sqrt(2.0) * eps0, cfg.max_step_m)
        if cfg.signing_key is None:
            log.warning("agent %d: MAVLink signing is off: anyone on the radio band can send "
                        "this agent Floodmin, events and positions ([signing] key_file)", cfg.id)
        # the radio links and the neighbours at their ends (onboard.neighbours)
        self.neighbours = Neighbours(cfg)
        self.links = self.neighbours.links
        self.last_good_pos = self.neighbours.last_good_pos
        self.silent = self.neighbours.silent
        s = autopilot_safety
        self.autopilot: Autopilot = autopilot if autopilot is not None else \
            MavlinkAutopilot(self.ports[AUTOPILOT], cfg.sysid, cfg.origin, s,
                             fence_points(cfg.workspace, cfg.origin, s.fence_margin_m)
                             if s is not None and s.fence else None)
        # a target the vehicle does not follow (ArduCopter ignores one outside its fence)
        self.watch = SetpointWatch()
        ws = cfg.workspace if cfg.workspace is not None else np.array(
            [[-1e4, -1e4], [1e4, -1e4], [1e4, 1e4], [-1e4, 1e4]])
        self.safety = SafetyFilter(ws, cfg.max_step_m, cfg.min_separation_m)
        self.position: np.ndarray | None = None     # east, north (true, from telemetry)
        self.arrival = Arrival()   # recent positions, a dwell's arrival (onboard.perturbation)
        self.rel_alt: float | None = None
        self.x: np.ndarray | None = None             # the iterate x_i^k
        self.event_z: dict[int, np.ndarray] = {}
        self.armed = False
        self.mode = -1
        self.mode_name = ""
        self.autopilot_type: int | None = None       # the heartbeat's MAV_AUTOPILOT
        self.takeoff = Takeoff(cfg)   # when the takeoff is over, the start reached
        self.last_hb = -math.inf
        self.retreat_to: np.ndarray | None = None
        # the period schedule: which period and phase (onboard.period)
        self.schedule = PeriodSchedule(cfg)
        # the period's perturbation pairs and what they measured (onboard.perturbation)
        self.pairs = Perturbations(cfg)
        self.flood = FloodminState(cfg)
        # the robots no Floodmin has heard of for a while (the same set as Floodmin's)
        self.presumed_lost: set[int] = self.flood.presumed_lost
        self._next_setpoint = math.inf
        self._setpoint: np.ndarray | None = None
        self.counters = {"bad_tunnel": 0, "setpoints": 0, "floodmin_sent": 0, "refused": 0,
                         "foreign_source": 0, "not_for_us": 0, "bad_position": 0,
                         "event_out_of_range": 0, "clock_jumps": 0, "neighbour_silent": 0,
                         "presumed_lost": 0, "moves_slow": 0, "moves_late": 0,
                         "setpoints_not_followed": 0}
        # the period clock: the time source's offset, corrected over the radio links
        self.clock = PeriodClock(cfg, self.counters)
        # what the update becomes: flown, or in rate mode the station's (onboard.rate_mode)
        self.strategy = strategy_for(self)
        self.data: DataPlane | None = self.strategy.data
        if cfg.fixed:
            if cfg.start is None:
                raise ValueError(f"agent {cfg.id}: a fixed node needs its position (start)")
            self.x = np.asarray(cfg.start, dtype=float)
            self.position = self.x.copy()
            self.clock.offset = epoch_s
            self.state = "ready"

    # -- helpers ------------------------------------------------------------------------------
    def _event(self, now: float, kind: str, detail: str = "") -> None:
        self.events.append((round(now, 3), kind, detail))
        log.info("agent %d: %s %s", self.cfg.id, kind, detail)

    def note(self, now: float, kind: str, detail: str = "") -> None:
        """Log an event of the runtime's (a port failing, a stop) with the agent's own."""
        self._event(now, kind, detail)

    def stop(self, now: float, why: str = "stop requested") -> None:
        """The runtime stops: the final state is ``stopped`` (logged, with why), and the agent
        sends nothing more.  What the vehicle does then is the backend's and the autopilot's
        (docs/design.md, "Autopilots")."""
        if self.state == "stopped":
            return
        self._go(now, "stopped", why)
        self._event(now, "stopped", why)
        self._next_setpoint = math.inf

    def _go(self, now: float, state: str, why: str = "") -> None:
        if state == self.state:
            return
        check_transition(self.state, state)
        self._event(now, f"state {self.state} -> {state}", why)
        self.state = state

    @property
    def unix_offset(self) -> float | None:
        """The time source's Unix time less the runtime's (None until the autopilot told it)."""
        return self.clock.offset

    @unix_offset.setter
    def unix_offset(self, off: float | None) -> None:
        self.clock.offset = off

    @property
    def sync(self) -> ClockSync:
        """The period clock's exchange with the neighbours (``onboard.timesync``)."""
        return self.clock.sync

    def shared_time(self, now: float) -> float | None:
        """Unix time on the shared clock, once the autopilot has told it: the time source's
        (``unix_offset``) corrected to the swarm's reference (``onboard.period_clock``)."""
        return self.clock.time(now)

    @property
    def landed_state(self) -> int | None:
        """The autopilot's landed state (``EXTENDED_SYS_STATE``), once it has sent one."""
        return self.takeoff.landed_state

    @property
    def neighbour_pos(self) -> dict[int, np.ndarray]:
        """Each neighbour's last known position (east, north), from its radio."""
        return self.neighbours.positions

    @neighbour_pos.setter
    def neighbour_pos(self, pos: dict[int, np.ndarray]) -> None:
        self.neighbours.positions = pos

    def _signing(self, port: str, link_id: int) -> Signing | None:
        """Each port signs with its own link id; radio ports also take the radio's reports."""
        key = self.cfg.signing_key
        if key is None or (port == AUTOPILOT and not self.cfg.sign_autopilot):
            return None
        if port in self.cfg.radios:
            return Signing.radio_port(key, link_id)
        return Signing(key, link_id)

    def _setpoint_to(self, now: float, en: np.ndarray) -> None:
        """Command a position (east, north) at the deployment altitude, re-sent every second."""
        if self.cfg.fixed:
            return   # nothing to command: a fixed node stays where it is
        self._setpoint = np.asarray(en, dtype=float)
        self.watch.setpoint(now, self._setpoint, self.position)
        self.autopilot.goto(now, float(en[0]), float(en[1]), self.cfg.altitude_m)
        self.counters["setpoints"] += 1
        self._next_setpoint = now + 1.0

    def _commanding(self) -> bool:
        return self.state in COMMANDING

    # -- input --------------------------------------------------------------------------------
    def deliver(self, port: str, data: bytes, now: float) -> None:
        """Bytes received on ``port``."""
        self._now = max(self._now, now)
        p = self.ports.get(port)
        if p is None:
            log.warning("agent %d: data on unknown port %r dropped", self.cfg.id, port)
            return
        if port == AUTOPILOT and isinstance(self.autopilot, MavlinkAutopilot):
            for ev in self.autopilot.feed(data, now):
                self.on_vehicle(ev, now)
            return
        if self.strategy.holds_port(port, data):
            return   # a radio power exchange's (onboard.rate_mode)
        for m in p.feed(data, now):
            if port == EVENTS:
                if m.get_type() == "TUNNEL":   # a ground station's heartbeats etc. come too
                    self._tunnel(m, now, port)
            else:
                self._radio(port, m, now)

    def on_vehicle(self, ev: VehicleEvent, now: float) -> None:
        """An event from the autopilot backend (``onboard.autopilot``)."""
        if isinstance(ev, Heartbeat):
            self.last_hb = now
            self.armed = ev.armed
            self.mode = ev.mode
            self.mode_name = ev.name or f"mode {ev.mode}"
            self.autopilot_type = ev.autopilot
            if self.state == "stopped":
                return   # (still recorded: what the vehicle did after the stop)
            if self.state == "bringup" and not self._bringup_started:
                if ev.armed and not ev.guided:
                    # flying in a mode the agent did not choose (a failsafe's RTL, a pilot's):
                    # not taken back; a pilot gives it back by switching to GUIDED
                    self._bringup_started = True
                    self._event(now, "autopilot heartbeat")
                    self._go(now, "pilot", f"found armed in {self.mode_name}: not taken")
                    self.autopilot.start_bringup(now, self.cfg.altitude_m, False)
                else:
                    self._start_bringup(now)
            elif self.state == "no_autopilot":
                if self.x is None:
                    self._bringup_started = False
                    self._go(now, "bringup", "heartbeat back before start")
                else:
                    self._go(now, "ready" if ev.guided else "pilot", "heartbeat back")
            if self._commanding() and not ev.guided:
                self._go(now, "pilot", f"mode {self.mode_name}")
                self.watch.stop()
            elif self.state == "pilot" and ev.guided and self.armed:
                self.x = self.position.copy() if self.position is not None else self.x
                self._go(now, "ready", f"{self.mode_name} again")
                if self.x is not None:
                    # hold where the pilot left it, at the agent's own altitude (the pilot's
                    # hold point is the pilot's, and the old setpoint is stale)
                    self._setpoint_to(now, self.x)
        elif isinstance(ev, Position):
            self.position = np.array([ev.east, ev.north])
            self.rel_alt = ev.rel_alt
            self.takeoff.position()
            self.arrival.position(now, ev.east, ev.north)
            self._arrival(now)
            fault = self.watch.position(now, self.position) if self._commanding() else None
            if fault is not None:
                self.counters["setpoints_not_followed"] += 1
                log.warning("agent %d: %s", self.cfg.id, fault)
                self._event(now, "setpoint not followed", fault)
            if self.state == "to_start":
                self._now = max(self._now, now)
                self._check_start()
        elif isinstance(ev, Clock):
            jump = self.clock.source(now, ev.unix_s)
            if jump is not None:
                self._event(now, "clock jump", jump)
        elif isinstance(ev, Landed):
            self.takeoff.landed(ev.state)
        elif isinstance(ev, Bringup):
            if ev.step == "armed":
                self._event(now, "armed")
            elif ev.step == "takeoff accepted":
                self._go(now, "to_start", "takeoff accepted")
            elif ev.step == "no takeoff" and self.state == "bringup":
                self._go(now, "to_start", "no takeoff configured")
            elif ev.step == "not taken" and self.state == "bringup":
                self._go(now, "pilot", f"armed in {self.mode_name} by another: not taken")
        elif isinstance(ev, Refused):
            self.counters["refused"] += 1
            log.info("agent %d: %s refused (result %d); retrying", self.cfg.id, ev.command,
                     ev.result)

    _bringup_started = False

    def _start_bringup(self, now: float) -> None:
        self._bringup_started = True
        self._event(now, "autopilot heartbeat")
        self.autopilot.start_bringup(now, self.cfg.altitude_m, self.cfg.takeoff)

    def _radio(self, port: str, m: Any, now: float) -> None:
        kind = m.get_type()
        if kind in ("RADIO_STATUS", "RADIO"):
            self.neighbours.report(port, m, now, self._measuring(), self.position)
            return
        nb = self.cfg.radios[port]
        if m.get_srcSystem() != self.cfg.neighbour_sysids.get(nb, nb):
            # Only the neighbour this radio links to speaks on it (and the radio, above).
            self._refuse(now, "foreign_source", port, m)
            return
        if self.neighbours.heard_from(port, now):
            self._event(now, "neighbour back", f"{nb} on {port}")
        if kind == "GLOBAL_POSITION_INT" and (m.lat != 0 or m.lon != 0):
            if not self.neighbours.position(nb, m):
                self._refuse(now, "bad_position", port, m)
        elif kind == "TUNNEL":
            self._tunnel(m, now, port)
        elif kind == "TIMESYNC" and (raw := self.clock.raw(now)) is not None:
            reply = self.sync.timesync(port, int(m.tc1), int(m.ts1), raw)
            if reply is not None:
                self.ports[port].send(reply, now)

    def _refuse(self, now: float, counter: str, port: str, m: Any) -> None:
        self.counters[counter] += 1
        n = self.counters[counter]
        if worth_logging(n):
            log.warning("agent %d: %s from %d/%d on %s refused (%s, %d so far)", self.cfg.id,
                        m.get_type(), m.get_srcSystem(), m.get_srcComponent(), port, counter, n)

    def _tunnel(self, m: Any, now: float, port: str) -> None:
        if m.target_system not in (0, self.cfg.sysid):
            self._refuse(now, "not_for_us", port, m)
            return
        try:
            p = decode_tunnel(m)
        except ProtocolError as e:
            self.counters["bad_tunnel"] += 1
            n = self.counters["bad_tunnel"]
            if worth_logging(n):
                log.warning("agent %d: bad TUNNEL on %s: %s (%d so far)", self.cfg.id, port, e,
                            n)
            return
        if isinstance(p, Event):
            # Only the coming periods' events are kept: a table for every u32 period would grow
            # without bound (before the first period, the newest few are kept).
            ahead = (p.period - self.schedule.k) % 2**32 if self.schedule.k >= 0 else 0
            if ahead > EVENT_HORIZON:
                self.counters["event_out_of_range"] += 1
                return
            self.event_z[p.period] = np.array([p.east, p.north])
            while len(self.event_z) > MAX_EVENTS:
                del self.event_z[next(iter(self.event_z))]
        elif isinstance(p, Floodmin) and port in self.cfg.radios \
                and p.sender == self.cfg.radios[port]:
            self.flood.receive(port, p)
        elif isinstance(p, ClockInfo) and port in self.cfg.radios:
            if (raw := self.clock.raw(now)) is not None:
                self.sync.clock_announced(port, p, raw)
        elif isinstance(p, (Data, DataAck)) and port in self.cfg.radios:
            self.strategy.on_data(port, p, now)
        elif isinstance(p, Plan) and port == EVENTS:
            self.strategy.on_plan(p, now)
        elif isinstance(p, Route) and port == EVENTS:
            self.strategy.on_route(p, now)

    # -- the update -------------------------------------------------------------------------
    def _weak_links(self) -> list[int]:
        """Neighbours the connectivity guard holds this period: the guard is on, the link's
        level over this period's dwells is below the guard level or was never measured, and
        the neighbour's position is known."""
        return [] if self.cfg.fixed else self.pairs.weak(self.neighbour_pos)

    def _move_to(self, now: float, desired: np.ndarray, guard: Sequence[int] = ()) -> Any:
        """The new iterate: ``desired`` through the safety filter, recorded and commanded;
        ``guard``: neighbours whose links must not be lengthened (``_weak_links``)."""
        res = self.safety.filter(desired, self.x, list(self.neighbour_pos.values()),
                                 [self.neighbour_pos[nb] for nb in guard])
        if res.status not in ("ok", "clamped"):
            self._event(now, "safety fallback", res.status)
        self.x = res.x
        self._setpoint_to(now, self.x)
        return res

    def set_event(self, k: int, z: Sequence[float]) -> None:
        """Announce ``Z^k`` directly (an event source wired to the agent)."""
        self.event_z[k] = np.asarray(z, dtype=float)

    # -- time ---------------------------------------------------------------------------------
    @property
    def period(self) -> int:
        """The period the agent is in (-1 before the first)."""
        return self.schedule.k

    def sizes(self) -> dict[str, int]:
        """How much the agent holds of what grows with its input (the fuzzing rigs compare
        these with their caps)."""
        commands = getattr(self.autopilot, "commands", None)
        return {"flood_messages": self.flood.size(),
                "queued_commands": len(commands) if commands is not None else 0,
                "events": len(self.events), "event_periods": len(self.event_z)}

    def deadline(self) -> float:
        """Next time the agent has something to do."""
        if any(p.pending for p in self.ports.values()):
            return self._now   # a reply queued while handling input (e.g. the next command)
        t = min(self.neighbours.next_hb, self.autopilot.deadline(), self._next_setpoint,
                self._phase_deadline, self.strategy.deadline())
        t = min(t, self.clock.deadline())
        if self.arrival.state == "wait" and self._dwelling():
            t = min(t, self.arrival.by)   # to drop the dwell even if no position comes
        return min(t, self.last_hb + self.cfg.heartbeat_timeout_s
                   if self.last_hb > -math.inf else math.inf)

    def _next_phase_time(self) -> float:
        if self.state not in ("ready", "period") or self.unix_offset is None:
            return math.inf
        _, into = self.schedule.locate(self.shared_time(self._now))
        return self._now + self.schedule.to_next_edge(into)

    # Recomputed at the end of every run(); the shared clock only moves then.
    _phase_deadline = math.inf

    _now = 0.0

    def run(self, now: float) -> dict[str, bytes]:
        """Advance to ``now``; returns the bytes to send per port."""
        self._now = now
        if self.state == "stopped":
            return {}
        if self.last_hb > -math.inf and now - self.last_hb > self.cfg.heartbeat_timeout_s \
                and self.state not in ("no_autopilot", "bringup"):
            self._go(now, "no_autopilot", f"no heartbeat for {now - self.last_hb:.1f} s")
            self._next_setpoint = math.inf
            self.watch.stop()
        self.autopilot.poll(now)
        self._radio_chatter(now)
        self._clock_exchange(now)
        self.strategy.chatter(now)
        if self.state == "to_start":
            self._to_start(now)
        elif self.state in ("ready", "period"):
            self._check_neighbours(now)
            if not self.cfg.fixed:   # a fixed node cannot retreat
                self._check_links(now)
            if self.state in ("ready", "period"):
                self._periods(now)
                self._arrival(now)
        elif self.state == "link_lost":
            self._link_lost(now)
        if self._commanding() and now >= self._next_setpoint and self._setpoint is not None:
            self._setpoint_to(now, self._setpoint)
        elif not self._commanding():
            self._next_setpoint = math.inf
        self.strategy.poll(now)
        self._phase_deadline = self._next_phase_time()
        return {n: d for n, p in self.ports.items() if (d := p.take())}

    def _clock_exchange(self, now: float) -> None:
        """The period clock's exchange with the neighbours (``onboard.period_clock``)."""
        sends, stepped, cut = self.clock.exchange(now, may_step=self.state != "period")
        for port, m in sends:
            self.ports[port].send(m, now)
        if stepped is not None:
            self._event(now, "clock stepped", stepped)
        elif cut is not None:
            self._go(now, "ready", f"period {self.schedule.k} cut short: {cut}")

    def clock_status(self, now: float) -> dict[str, Any]:
        """The period clock's state for status views: whom it follows and how far off."""
        return self.clock.status(now)

    def _radio_chatter(self, now: float) -> None:
        msgs = self.neighbours.chatter(now, self._dwelling(), None if self.position is None
                                       else functools.partial(self._position_msg, now))
        for name in self.cfg.radios:
            for m in msgs:
                self.ports[name].send(m, now)

    def _position_msg(self, now: float) -> Any:
        """GLOBAL_POSITION_INT of where the vehicle is (its neighbours' and the station's view)."""
        g = ned_to_geodetic(self.cfg.origin, float(self.position[1]), float(self.position[0]),
                            0.0)
        return M.MAVLink_global_position_int_message(
            int(now * 1000) & 0xFFFFFFFF, round(g.lat * 1e7), round(g.lon * 1e7), 0,
            round((self.rel_alt or 0.0) * 1000), 0, 0, 0, 65535)

    def _dwelling(self) -> bool:
        return self.state == "period" and self.schedule.phase.startswith("dwell")

    def _measuring(self) -> bool:
        """In a dwell, arrived: the filters take the readings (after their settle)."""
        return self.arrival.state == "settle" and self._dwelling()

    def speed(self, now: float) -> float | None:
        """Horizontal speed (m/s) from the vehicle's recent positions (None: unknown)."""
        return self.arrival.speed(now)

    def _arrived(self, now: float) -> tuple[bool, float | None, float | None]:
        """Whether the vehicle is at its setpoint (``onboard.perturbation``, Arrival); its
        distance and speed."""
        if self.cfg.fixed:
            return True, 0.0, 0.0
        if self.position is None or self._setpoint is None:
            return False, None, None
        return self.arrival.at(now, self.position, self._setpoint)

    def _arrival(self, now: float) -> None:
        """While a dwell waits: start its settling on arrival, or drop it once too late."""
        arr = self.arrival
        if arr.state != "wait" or not self._dwelling():
            return
        ok, d, v = self._arrived(now)
        if ok:
            for link in self.links.values():
                link.reset(now)
            arr.state = "settle"
            if now > arr.t0 + 1e-6:
                self.counters["moves_slow"] += 1
        elif now >= arr.by - 1e-9:
            arr.state = "late"
            _, pair = split_phase(self.schedule.phase)
            self.pairs.late.add(pair)
            self.counters["moves_late"] += 1
            where = "no position" if d is None else \
                f"{d:.1f} m from the setpoint at " + ("?" if v is None else f"{v:.1f}") + " m/s"
            sch = self.schedule
            self._event(now, "move late", f"period {sch.k} {sch.phase}: {where}; pair "
                                          f"{pair + 1} gives no estimate")

    def _to_start(self, now: float) -> None:
        if self.position is None or self.rel_alt is None:
            return
        if self._setpoint is None and not self.takeoff.airborne(now, self.rel_alt,
                                                               self.mode_name):
            return
        target = np.asarray(self.cfg.start if self.cfg.start is not None else self.position,
                            dtype=float)
        if self._setpoint is None or not np.allclose(self._setpoint, target):
            self._setpoint_to(now, self.safety.filter(target, target).x)
            self.takeoff.restart()

    def _check_start(self) -> None:
        """A position report in ``to_start``: at the start when two in a row are there."""
        if self._setpoint is None or self.position is None or self.rel_alt is None:
            return
        if self.takeoff.at_start(self.position, self._setpoint, self.rel_alt):
            self.x = self._setpoint.copy()
            self._go(self._now, "ready", "at start position")

    def _check_links(self, now: float) -> None:
        lost = self.neighbours.lost(now)
        if lost is None:
            return
        port, silent_s = lost
        self.retreat_to = self.last_good_pos.get(port, self.x)
        self._lost_port = port
        self._go(now, "link_lost", f"{port}: no valid report for {silent_s:.0f} s")
        if self.retreat_to is not None:
            self._setpoint_to(now, self.safety.filter(
                self.retreat_to, self.position if self.position is not None
                else self.retreat_to).x)

    _lost_port = ""

    def _check_neighbours(self, now: float) -> None:
        """Neighbours gone silent (``onboard.neighbours``) are logged."""
        for port, quiet_s in self.neighbours.newly_silent(now):
            self.counters["neighbour_silent"] += 1
            self._event(now, "neighbour silent", f"{self.cfg.radios[port]} on {port}: nothing "
                                                 f"for {quiet_s:.0f} s")

    def _link_lost(self, now: float) -> None:
        link = self.links[self._lost_port]
        if now - link.last_valid_t <= 2.0:
            self.x = self._setpoint.copy() if self._setpoint is not None else self.x
            self._go(now, "ready", f"{self._lost_port} back")
        elif self.retreat_to is not None and self.position is not None and \
                self._setpoint is not None and \
                np.linalg.norm(self._setpoint - self.retreat_to) > 0.5:
            # Retreat in safe steps towards the last good position, then hold there.
            self._setpoint_to(now, self.safety.filter(self.retreat_to, self.position).x)

    # -- periods ------------------------------------------------------------------------------
    def _periods(self, now: float) -> None:
        unix = self.shared_time(now)
        if unix is None or self.x is None:
            return
        sch = self.schedule
        k, into = sch.locate(unix)
        if self.state == "ready":
            if not sch.may_join(k, into):
                return   # the mission has begun; join at a new period's start, never halfway
            if not self._clock_ready(now):
                return
            self._go(now, "period", f"period {k}")
            self._begin_period(now, k)
        for step, phase in sch.advance(k, into):
            if step == "cut":
                self._go(now, "ready", f"period {sch.k} cut short at {phase}")
                return
            if step == "leave":
                self._leave_phase(now, phase)
            elif step == "begin":
                self._begin_period(now, k)
            else:
                self._enter_phase(now, phase)
        if sch.phase == "flood":
            self._flood_round(now, into)

    def _clock_ready(self, now: float) -> bool:
        """Whether the period clock follows the reference, or has waited long enough."""
        ok, gave_up = self.clock.ready(now)
        if gave_up is not None:
            self._event(self._now, "clock unsynchronised", gave_up)
        return ok

    def _begin_period(self, now: float, k: int) -> None:
        self.strategy.begin_period(now)
        self.schedule.begin(k)
        self.pairs.begin(k, self.rng)
        self.arrival.state = ""
        z = self.event_z.get(k)
        # A fixed node relays Floodmin but is never a candidate for i*.
        d = float(np.linalg.norm(z - self.x)) if z is not None and not self.cfg.fixed \
            else math.inf
        self.flood.begin(k, d, z is not None)

    def _flood_round(self, now: float, into: float) -> None:
        r, c = self.schedule.flood_slot(into)
        m = self.flood.due(self.schedule.k, r, c, self.silent)
        if m is None:
            return
        msg = m.to_tunnel()
        for name in self.cfg.radios:
            self.ports[name].send(msg, now)
        self.counters["floodmin_sent"] += 1

    def _note_seen(self, now: float) -> None:
        for kind, detail in self.flood.note_seen(self.schedule.k):
            if kind == "robot presumed lost":
                self.counters["presumed_lost"] += 1
            self._event(now, kind, detail)

    def _enter_phase(self, now: float, phase: str) -> None:
        kind, pair = split_phase(phase)
        x = self.x
        here = self.position if self.position is not None else x
        if kind in ("move1", "move2"):
            self._setpoint_to(now, self.safety.filter(self.pairs.target(kind, pair, x), here).x)
        elif kind in ("dwell1", "dwell2"):
            # the settling starts on arrival (_arrival), at once if the vehicle is there
            _, into = self.schedule.locate(self.shared_time(now))
            self.arrival.start(now, self.schedule.end_of(phase) - into, self.cfg.filter.settle_s,
                               self.cfg.radio_heartbeat_hz)
            nbs = self.neighbours
            nbs.next_hb = min(nbs.next_hb, now)   # fast reports from now
            self._arrival(now)
        elif kind == "plan":
            if self.cfg.timing.pairs == 0:
                self._update(now)
            self.strategy.enter_plan(now)

    def _leave_phase(self, now: float, phase: str) -> None:
        kind, pair = split_phase(phase)
        if kind == "flood":
            self.flood.fold(self.schedule.k, self.silent)
            self._note_seen(now)
            if not self.flood.certified():
                self.flood.complete = False
        elif kind == "dwell1":
            self.pairs.h1 = self._dwell_gains()
        elif kind == "dwell2":
            h2 = self._dwell_gains()
            if pair not in self.pairs.late:
                self._pair_estimate(h2, pair == 0)
            elif pair == 0:
                self.pairs.log_links(h2)   # what was measured, None where a dwell was dropped
            if pair == self.cfg.timing.pairs - 1:
                self._update(now)
        elif kind == "plan":
            self.strategy.leave_plan(now)

    def _dwell_gains(self) -> dict[str, tuple[float | None, float | None]]:
        """The ending dwell's snapshot of each link (None both ways if it was dropped)."""
        return self.pairs.gains(self.links, self.arrival.end())

    def _pair_estimate(self, h2: dict[str, tuple[float | None, float | None]],
                       log_links: bool) -> None:
        """(16)-(18) from one perturbation pair's two dwells."""
        self.pairs.estimate(self.schedule.k, h2, log_links)

    def _update(self, now: float) -> None:
        alg = self.cfg.algorithm
        k, x = self.schedule.k, self.x
        gamma = alg.gamma(k)
        link_log = self.pairs.link_log
        u2 = self.pairs.u2()
        late = self.pairs.late_pairs()
        z = self.event_z.get(k)
        i_star = self.flood.best[1] if self.flood.complete else None
        u1 = np.zeros(2)
        if z is not None and i_star == self.cfg.id and not self.cfg.fixed:
            u1 = spsa.coverage_step(z, x, gamma, alg.cost)
        if self.cfg.fixed:
            u2 = np.zeros(2)   # measured and recorded; a mast does not move
        desired = x + u1 + u2
        record = PeriodRecord(k, x.tolist(), None if z is None else z.tolist(), i_star,
                              self.flood.complete, u1.tolist(), u2.tolist(), x.tolist(), "held",
                              link_log, late=late, clock=self.clock_status(now))
        self.strategy.conclude(now, record, desired)
        self.event_z.pop(k, None)
        for old in [kk for kk in self.event_z if kk < k]:
            del self.event_z[old]
