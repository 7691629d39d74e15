"""What becomes of a period's update: flown by the agent itself, or, in rate mode, reported to
the ground station, whose plan is flown instead.

The agent (``onboard.agent``) owns one strategy and hands it what differs between the modes:
the update's result, the plan phase, the ground station's messages, and the data plane's and
radio power's polling.  ``Connectivity`` flies the update (Algorithm 1 of Section IV);
``RatePlans`` is rate mode.

Rate mode (Section V, ``AgentConfig.rates``): the update of (14) is not flown but reported as
the unconstrained next position ``x_hat`` (24) to the ground station (``XHAT`` on the
``"events"`` port, which is the link to the ground station), re-sent every
``RateMode.xhat_retry_s`` until the station's ``PLAN`` for the period arrives.  The agent
acknowledges every ``PLAN`` (``PLAN_ACK``), flies to a feasible plan's waypoint through its
safety filter, and holds its position on an infeasible one or when none comes before the
plan phase ends (the routes in force stay).  After ``RateMode.ground_loss_periods`` periods
in a row without a plan it either keeps holding (``on_ground_loss = "hold"``) or flies its own
update through the safety filter (``"connectivity"``: Algorithm 1 with its SPSA connectivity
step, so it needs perturbation pairs), until the station's plans come again.  ``ROUTE``
messages give each flow's rates on the agent's outgoing links; the data plane
(``onboard.dataplane``) generates the agent's own demand and forwards the flows' packets over
the radio links.  A plan's powers are set on the radios by AT exchanges
(``onboard.txpower``), each holding its radio's port while it lasts.  With ``pairs = 0`` there
are no perturbation moves and ``x_hat = x + u1`` (the coverage step (5) of ``i*``); with pairs
the SPSA connectivity step is added as well.  On the ground port the agent also sends a 1 Hz
``HEARTBEAT`` (``custom_mode`` = index of its state in ``STATES``) and its
``GLOBAL_POSITION_INT``, so the station can track it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent_config import EVENTS, PeriodRecord, RateMode
from onboard.agent_states import STATES
from onboard.dataplane import DataPlane
from onboard.mavio import worth_logging
from onboard.protocol import AGENT_COMPID, Data, DataAck, Plan, PlanAck, Route, XHat
from onboard.txpower import PowerChange, worth_changing

M = mavlink2
__all__ = ["Connectivity", "RatePlans", "UpdateStrategy", "strategy_for"]


class UpdateStrategy:
    """The interface, and what is common: nothing to do outside the update.

    ``agent`` is the ``onboard.agent.Agent`` that owns the strategy (typed loosely: that
    module imports this one).  The strategy is a part of the agent: it uses the agent's event
    log (``_event``), its safety-filtered move (``_move_to``) and the guard (``_weak_links``).
    """

    #: the data plane (rate mode only)
    data: DataPlane | None = None

    def __init__(self, agent: Any) -> None:
        self.agent = agent

    def conclude(self, now: float, record: PeriodRecord, desired: np.ndarray) -> None:
        """The period's update is ``desired`` (``x + u1 + u2``); ``record`` holds the rest,
        with the position held (``new_x = x``, safety ``"held"``)."""
        raise NotImplementedError

    def holds_port(self, port: str, data: bytes) -> bool:
        """Whether ``data`` received on ``port`` was taken by an exchange holding the port."""
        return False

    def on_plan(self, p: Plan, now: float) -> None:
        """A ``PLAN`` from the ground station."""
        self.agent.counters["not_for_us"] += 1

    def on_route(self, p: Route, now: float) -> None:
        """A ``ROUTE`` from the ground station."""
        self.agent.counters["not_for_us"] += 1

    def on_data(self, port: str, p: Data | DataAck, now: float) -> None:
        """A data-plane packet (or its acknowledgement) on a radio port."""

    def begin_period(self, now: float) -> None:
        """A period begins (before the agent's own start of period)."""

    def enter_plan(self, now: float) -> None:
        """The plan phase begins (after a plan-only period's update)."""

    def leave_plan(self, now: float) -> None:
        """The plan phase ends."""

    def chatter(self, now: float) -> None:
        """What is due to the ground station, each run before the period's work."""

    def poll(self, now: float) -> None:
        """The data plane and radio exchanges, each run after the period's work."""

    def deadline(self) -> float:
        """Next time the strategy has something to do."""
        return math.inf


class Connectivity(UpdateStrategy):
    """Algorithm 1 on its own: the update is flown through the safety filter and its guard."""

    def conclude(self, now: float, record: PeriodRecord, desired: np.ndarray) -> None:
        a = self.agent
        guard = a._weak_links()
        res = a._move_to(now, desired, guard)
        record.new_x, record.safety, record.guarded = res.x.tolist(), res.status, guard
        a.records.append(record)


class RatePlans(UpdateStrategy):
    """Rate mode (module docstring): the update is the ``x_hat`` the station projects."""

    def __init__(self, agent: Any) -> None:
        super().__init__(agent)
        cfg = agent.cfg
        rm: RateMode = cfg.rates
        if cfg.timing.plan_s <= 0:
            raise ValueError(f"agent {cfg.id}: rate mode needs a plan phase "
                             "(timing.plan_s > 0)")
        if rm.on_ground_loss == "connectivity" and cfg.timing.pairs < 1:
            raise ValueError(f"agent {cfg.id}: on_ground_loss = \"connectivity\" needs "
                             "perturbation pairs (timing.pairs >= 1)")
        self.data = DataPlane(cfg.id, cfg.radios, rm.data)
        agent.counters.update({"xhat_sent": 0, "plans": 0, "plans_infeasible": 0,
                               "plan_timeouts": 0, "plans_stale": 0, "routes": 0,
                               "power_changes": 0, "power_change_failed": 0,
                               "at_suppressed_bytes": 0, "ground_loss_moves": 0})
        self.powers_dbm: dict[int, float] = {}     # planned ATS4 level per neighbour
        self.tx_power_dbm: dict[str, int] = {}     # level each radio took (ATS4 answered OK)
        self._at: dict[str, PowerChange] = {}      # AT exchanges holding a radio port
        self._port_of = {nb: port for port, nb in cfg.radios.items()}
        self._plan_k = -1                          # period of the last PLAN applied
        self._route_k: dict[int, int] = {}         # flow dest -> period of its routes
        self._xhat: np.ndarray | None = None
        self._pending: PeriodRecord | None = None  # this period's record, until its plan
        self._next_xhat = math.inf
        self._next_ground_hb = 0.0
        self._plans_missed = 0
        self._sending = False

    @property
    def rm(self) -> RateMode:
        """The agent's rate mode configuration (as it is now)."""
        return self.agent.cfg.rates

    # -- the period ---------------------------------------------------------------------------
    def conclude(self, now: float, record: PeriodRecord, desired: np.ndarray) -> None:
        # Section V: x_hat (24) goes to the ground station; x moves only by its plan.
        self._xhat = desired
        record.x_hat = desired.tolist()
        self._pending = record
        self.agent.records.append(record)

    def begin_period(self, now: float) -> None:
        if not self._sending:
            # The flows start with the mission: before it there is no route to carry them.
            self._sending = True
            for dest, a in self.rm.demand.items():
                self.data.set_demand(dest, a)

    def enter_plan(self, now: float) -> None:
        if not self.agent.cfg.fixed:   # a fixed node's position is the station's to know
            self._send_xhat(now)

    def leave_plan(self, now: float) -> None:
        a = self.agent
        self._next_xhat = math.inf
        if self._plan_k == a.schedule.k:
            self._plans_missed = 0
        else:
            self._plans_missed += 1
            a.counters["plan_timeouts"] += 1
            self._outcome("timeout")
            rm = self.rm
            if rm.on_ground_loss == "connectivity" and \
                    self._plans_missed >= rm.ground_loss_periods:
                self._ground_loss_move(now)
            elif worth_logging(a.counters["plan_timeouts"]):
                a._event(now, "plan timeout", f"period {a.schedule.k}: holding position")
        self._pending = None

    def _outcome(self, what: str) -> None:
        """What became of this period's plan, in its record at once (a runtime writes the
        record out as it changes, so it must not wait for the plan phase to end)."""
        if self._pending is not None:
            self._pending.plan = what

    def _move_to(self, now: float, desired: np.ndarray, guard: list[int] | None = None) -> None:
        res = self.agent._move_to(now, desired, guard or ())
        if self._pending is not None:
            self._pending.new_x = res.x.tolist()
            self._pending.safety = res.status

    def _ground_loss_move(self, now: float) -> None:
        """No station for a while: Algorithm 1's own update (its x_hat) through the safety
        filter, as in connectivity mode; the routes and powers in force stay."""
        a = self.agent
        if a.cfg.fixed or a.x is None or self._xhat is None:
            return
        if self._plans_missed == self.rm.ground_loss_periods:
            a._event(now, "ground station lost", f"period {a.schedule.k}: flying Algorithm 1 "
                                                 "on its own until a plan comes")
        self._outcome("fallback")
        guard = a._weak_links()
        if self._pending is not None:
            self._pending.guarded = guard
        self._move_to(now, self._xhat, guard)
        a.counters["ground_loss_moves"] += 1

    # -- the ground station's messages --------------------------------------------------------
    def on_plan(self, p: Plan, now: float) -> None:
        a = self.agent
        if p.id != a.cfg.id:
            a.counters["not_for_us"] += 1
            return
        ak = a.schedule.k
        k = ak % 2**32
        # Every PLAN is answered, so the station stops re-sending; only the current period's
        # first one, while its waypoint can still be flown, is applied.
        current = p.period == k and a.state == "period" and a.schedule.phase == "plan"
        a.ports[EVENTS].send(PlanAck(p.period, a.cfg.id,
                                     M.MAV_RESULT_ACCEPTED if current
                                     else M.MAV_RESULT_DENIED).to_tunnel(), now)
        if not current:
            if p.period != k or self._plan_k != ak:
                a.counters["plans_stale"] += 1
            return
        if self._plan_k == ak:
            return   # a re-sent copy
        self._plan_k = ak
        self._next_xhat = math.inf
        a.counters["plans"] += 1
        if self._plans_missed >= self.rm.ground_loss_periods:
            a._event(now, "ground station back", f"period {ak}")
        self.powers_dbm = {int(j): float(dbm) for j, dbm in p.powers_dbm}
        self._apply_powers(now)
        if not p.feasible:
            a.counters["plans_infeasible"] += 1
            self._outcome("infeasible")
            return   # hold: x stays, the routes in force stay
        self._outcome("applied")
        if a.cfg.fixed or a.x is None:
            return
        self._move_to(now, np.array([p.east, p.north]))

    def on_route(self, p: Route, now: float) -> None:
        a = self.agent
        if p.id != a.cfg.id:
            a.counters["not_for_us"] += 1
            return
        if p.dest == a.cfg.id and not p.hops:
            return   # the flow ends here: nothing to forward
        # Routes of an older period than those in force are late copies.
        age = (self._route_k.get(p.dest, p.period) - p.period) % 2**32
        if 0 < age < 2**31:
            return
        self._route_k[p.dest] = p.period
        self.data.set_routes(p.dest, dict(p.hops))
        a.counters["routes"] += 1

    def on_data(self, port: str, p: Data | DataAck, now: float) -> None:
        self.data.deliver(port, p, now)

    # -- output -------------------------------------------------------------------------------
    def _send_xhat(self, now: float) -> None:
        a = self.agent
        x, xh = a.x, self._xhat
        if x is None or xh is None:
            return
        a.ports[EVENTS].send(XHat(a.schedule.k % 2**32, a.cfg.id, float(x[0]), float(x[1]),
                                  float(xh[0]), float(xh[1])).to_tunnel(), now)
        a.counters["xhat_sent"] += 1
        self._next_xhat = now + self.rm.xhat_retry_s

    def chatter(self, now: float) -> None:
        """Heartbeat and position to the ground station; ``XHAT`` again until the plan."""
        a = self.agent
        if now >= self._next_ground_hb:
            self._next_ground_hb = now + 1.0 / self.rm.ground_heartbeat_hz
            port = a.ports[EVENTS]
            port.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                                  M.MAV_AUTOPILOT_INVALID, 0,
                                                  STATES.index(a.state),
                                                  M.MAV_STATE_ACTIVE, 3), now)
            if a.position is not None:
                port.send(a._position_msg(now), now)
        if now >= self._next_xhat:
            self._send_xhat(now)

    def poll(self, now: float) -> None:
        a = self.agent
        for port, msg in self.data.poll(now, a.shared_time(now)):
            nb = a.cfg.radios[port]
            a.ports[port].send(msg.to_tunnel(a.cfg.neighbour_sysids.get(nb, nb),
                                             AGENT_COMPID), now)
        if self._at:
            self._at_exchanges(now)

    def deadline(self) -> float:
        t = min(self._next_xhat, self._next_ground_hb, self.data.deadline())
        for pc in self._at.values():
            t = min(t, pc.deadline())
        return t

    # -- radio power --------------------------------------------------------------------------
    def holds_port(self, port: str, data: bytes) -> bool:
        at = self._at.get(port)
        if at is None or not at.holds_port:
            return False
        at.feed(data)   # the radio's AT replies (and air data already under way)
        return True

    def _apply_powers(self, now: float) -> None:
        """Start an AT exchange on each radio whose planned level is worth the silence."""
        for nb, dbm in self.powers_dbm.items():
            port = self._port_of.get(nb)
            if port is None or port in self._at or not math.isfinite(dbm):
                continue
            level = round(dbm)
            if worth_changing(self.tx_power_dbm.get(port), level):
                self._at[port] = PowerChange(int(level), now)

    def _at_exchanges(self, now: float) -> None:
        a = self.agent
        for port, pc in list(self._at.items()):
            p = a.ports[port]
            # The port is the exchange's: what the agent queued for it meanwhile is dropped
            # (the data plane retransmits; heartbeats and Floodmin are not worth the delay).
            a.counters["at_suppressed_bytes"] += len(p.take())
            out = pc.poll(now)
            if out:
                p.write_raw(out)
            if pc.holds_port:
                continue
            del self._at[port]
            if pc.ok:
                self.tx_power_dbm[port] = pc.level_dbm
                a.counters["power_changes"] += 1
                a._event(now, "tx power", f"{port}: {pc.level_dbm} dBm")
            else:
                a.counters["power_change_failed"] += 1
                a._event(now, "tx power failed", f"{port}: {pc.error}")


def strategy_for(agent: Any) -> UpdateStrategy:
    """The strategy ``agent``'s configuration asks for."""
    return RatePlans(agent) if agent.cfg.rates is not None else Connectivity(agent)
