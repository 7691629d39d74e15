"""The ground-station service's sans-IO core: the planner loop of Section V on MAVLink.

:class:`GroundStation` is handed bytes per port and the time (:meth:`GroundStation.deliver`)
and returns bytes per port (:meth:`GroundStation.run`), like h11's ``Connection``; a runtime
(UDP in real time, in-memory pipes on a virtual clock) moves them and calls ``run`` again at
:meth:`GroundStation.deadline`.  One port per agent (``AgentEntry.port``), each an
:class:`onboard.mavio.MavPort` (:func:`groundstation.link.gcs_port`: MAVLink 2, optionally
signed, tlogged), and an optional output port that gets a copy of every frame accepted from
an agent (QGroundControl, MAVProxy).  Its configuration is a
:class:`groundstation.station_config.GcsConfig`, checked before anything is made.

The pieces, each narrow:

* vehicle tracking (:class:`AgentTrack`): per agent its last ``HEARTBEAT`` (time,
  ``custom_mode`` = the agent's state index, ``system_status``), ``GLOBAL_POSITION_INT``,
  ``XHAT`` and ``PLAN_ACK``.  Frames from another system id than the port's agent, ``XHAT``/
  ``PLAN_ACK`` naming another agent, and malformed ``TUNNEL`` payloads are refused and counted
  (:attr:`GroundStation.counters`), never raised.  An agent with no ``HEARTBEAT`` for
  ``heartbeat_timeout_s`` is lost.
* the planner loop: the ``XHAT`` s of period ``k`` (the agent's iterate ``x_i^k`` and its
  unconstrained next position ``x_hat_i`` (24)) are collected per period (a few periods at
  most; an ``XHAT`` of a period already projected is late, one far beyond the period clock
  the station has seen is refused).  Period ``k`` is projected (25) when every alive mobile
  agent has reported, or ``wait_s`` after its first ``XHAT``, by the steps of
  :mod:`groundstation.projection` (held agents, the control-traffic floor, snapping to the SiK
  levels, the messages, the record).  Lost agents are left out and their demands removed;
  one :class:`groundstation.planner.Planner` per set of included nodes keeps its compiled
  subproblems (DPP) for the next time that set comes back.
* plan distribution (:mod:`groundstation.delivery`): a feasible snapped plan becomes the plan
  in force and each agent gets its ``PLAN`` and ``ROUTE`` s; an infeasible projection (or a
  solver error) sends nothing of itself: each agent is told to hold with the plan in force's
  powers and routes.  The messages are re-sent every ``retry_s`` until acknowledged.
* records and outputs: one record per projection (:attr:`GroundStation.records`, keys in
  :data:`RECORD_KEYS`).  The core writes no file: :meth:`GroundStation.take_outputs` hands
  the runtime each snapped plan and the metrics rows as of the newest projection, and the
  runtime's side (``groundstation.station_files``) writes ``plan-<k>.json``,
  ``gcs-metrics.json`` and the ``gcs-<port>.tlog`` s (the ports' frame sinks, made by the
  runtime and handed to the core as ``tlogs``).
* resuming (:meth:`GroundStation.restore`, before any input): a station started on the run
  directory of an earlier one (killed, crashed, stopped) keeps that run's records in front of
  its own, takes the last feasible plan that still checks against the configuration as the
  plan in force (so an infeasible first projection holds the agents with its powers and
  routes), the agents' planned positions as their estimates, and the last projected period
  as its period clock (``XHAT`` s of it and before are late).  The runtime's side reads the
  run directory, moves unreadable files aside and repairs the tlogs.
* status view: :meth:`GroundStation.status`.

The projection runs inside :meth:`GroundStation.run` (tens of ms for a few robots; the first
projection of a node set also compiles its subproblem).  Frames from the forward port are
counted and dropped: commands from QGroundControl are not relayed to the agents.
"""

from __future__ import annotations

import copy
import logging
import math
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import FrameSink
from onboard.protocol import AGENT_COMPID, PlanAck, ProtocolError, XHat, decode_tunnel

from .delivery import KEPT_DELIVERIES, Deliveries, Delivery
from .link import gcs_port, port_counters
from .planner import Flow, Node, Planner, PlanRequest, check_plan
from .planner import Plan as PlannerPlan
from .projection import (
    RECORD_KEYS,
    fill_record,
    floor_request,
    hold_msgs,
    included_flows,
    new_record,
    plan_msgs,
    projection_inputs,
    snap_with_floor,
    why_not_sent,
)
from .radio_power import SnappedPlan
from .station_config import AgentEntry, GcsConfig, check_config, check_flows

__all__ = ["FORWARD_MAX", "HEARTBEAT_HZ", "KEPT_DELIVERIES", "LOG_EVERY_S",
           "MAX_PENDING_PERIODS", "MAX_PLANNERS", "PERIODS_AHEAD", "RECORD_KEYS", "AgentEntry",
           "AgentTrack", "GcsConfig", "GroundStation"]

log = logging.getLogger(__name__)

M = mavlink2
#: HEARTBEAT rate on every agent port (MAVLink's 1 Hz convention).
HEARTBEAT_HZ = 1.0
#: periods whose XHATs are kept at once: the one being collected, agents a period or two ahead
MAX_PENDING_PERIODS = 4
#: an XHAT more periods ahead of the station's period clock than this is refused (a corrupt or
#: confused agent must not make every later period look late)
PERIODS_AHEAD = 3
#: planners kept (one per set of included nodes), least recently used dropped first
MAX_PLANNERS = 8
#: the forward port's queue, bytes; beyond it frames are dropped (nobody is reading)
FORWARD_MAX = 1 << 20
#: seconds between two log lines of one kind of refused input
LOG_EVERY_S = 10.0


@dataclass
class AgentTrack:
    """What the station knows of one agent."""

    entry: AgentEntry
    fixed: bool
    hb_t: float | None = None
    custom_mode: int | None = None
    system_status: int | None = None
    position: dict[str, float] | None = None    # last GLOBAL_POSITION_INT
    xhat: XHat | None = None
    xhat_t: float | None = None
    ack: tuple[int, int, float] | None = None   # period, MAV_RESULT, time
    estimate: tuple[float, float] | None = None  # east, north: last reported or planned
    estimate_t: float = -math.inf

    def alive(self, now: float, timeout: float) -> bool:
        return self.hb_t is not None and now - self.hb_t < timeout

    def set_estimate(self, xy: tuple[float, float], now: float) -> None:
        if now >= self.estimate_t:
            self.estimate, self.estimate_t = (float(xy[0]), float(xy[1])), now


class GroundStation:
    """The ground station's core; see the module docstring."""

    def __init__(self, cfg: GcsConfig, epoch_s: float = 0.0,
                 tlogs: Callable[[str], FrameSink] | None = None, outputs: bool = False) -> None:
        """``tlogs(port)``: the frame sink of an agent port's tlog, made and owned by the
        runtime (``groundstation.station_files``); none without.  ``outputs``: keep what is
        to be written for :meth:`take_outputs` (a runtime that writes files takes them after
        every :meth:`run`); without, nothing is kept."""
        self.cfg = cfg
        self.outputs = outputs
        self.epoch_s = epoch_s
        req = cfg.request
        check_config(cfg)
        self._nodes = {nd.id: nd for nd in req.nodes}
        self._agents = {a.id: a for a in cfg.agents}
        self._port_agent = {a.port: a for a in cfg.agents}
        self.tracks = {a.id: AgentTrack(a, self._nodes[a.id].fixed) for a in cfg.agents}
        for a in cfg.agents:
            self.tracks[a.id].set_estimate(self._nodes[a.id].position, -math.inf)
        self._mobile = [a.id for a in cfg.agents if not self._nodes[a.id].fixed]
        self.links = {a.port: gcs_port(cfg.sysid, cfg.compid, cfg.signing_key, k,
                                       None if tlogs is None else tlogs(a.port), epoch_s)
                      for k, a in enumerate(cfg.agents)}
        self._flows: tuple[Flow, ...] = tuple(req.flows)
        self._dests: list[int] = [f.dest for f in req.flows]
        #: nodes whose floor level is below ``min_level_dbm`` (their budget cannot hold it)
        self.floor_lowered: tuple[int, ...] = ()
        if cfg.min_level_dbm is not None:
            req, self.floor_lowered = floor_request(req, cfg.board, cfg.min_level_dbm)
        #: the request the planners are made from (the configuration's, with the floor)
        self._request = req
        full = Planner(req)      # validates flows and links against the nodes
        self._planners: OrderedDict[frozenset[int], Planner] = OrderedDict(
            [(frozenset(self._nodes), full)])
        self._xhats: dict[int, dict[int, XHat]] = {}
        self._first_t: dict[int, float] = {}
        self._last_k: int | None = None
        self._last_req_t = -math.inf
        self.in_force: SnappedPlan | None = None
        self.in_force_period: int | None = None
        self.records: list[dict[str, Any]] = []
        #: an earlier run's records (:meth:`restore`), written in front of :attr:`records`
        self.previous_records: list[Any] = []
        self.resumed: dict[str, Any] | None = None
        # what to write (take_outputs): the snapped plans of projections, and the rows of the
        # metrics file as they stood at the newest projection
        self._plans_out: list[tuple[int, PlannerPlan]] = []
        self._rows_out: list[Any] | None = None
        self._next_hb = -math.inf
        self._now = -math.inf
        self._fwd = bytearray()
        self._logged: dict[str, float] = {}
        self.counters: dict[str, int] = dict.fromkeys(
            ("unknown_port", "wrong_sysid", "bad_payload", "tunnel_not_for_us", "tunnel_other",
             "tunnel_ignored", "xhat", "xhat_wrong_id", "xhat_late", "xhat_repeat",
             "xhat_implausible", "xhat_overflow", "xhat_fixed", "ack", "ack_wrong_id",
             "ack_unknown", "projections", "infeasible", "solver_errors", "plans_sent",
             "resends", "forward_in_bytes", "forward_dropped", "handler_errors",
             "write_errors", "floor_dropped"), 0)
        #: the projections' messages, sent, re-sent and acknowledged
        self.deliveries = Deliveries(cfg.retry_s, self._send_to, self.counters)

    def set_flows(self, flows: Sequence[Flow]) -> None:
        """New demands (the operator's), used from the next projection on."""
        check_flows(flows, list(self._nodes))
        self._flows = tuple(flows)
        self._dests += [f.dest for f in flows if f.dest not in self._dests]

    # -- input --------------------------------------------------------------------------------
    def deliver(self, port: str, data: bytes, now: float) -> None:
        """Bytes received on ``port`` at ``now``."""
        self._now = max(self._now, now)
        if port == self.cfg.forward_port:
            self.counters["forward_in_bytes"] += len(data)
            return
        entry = self._port_agent.get(port)
        if entry is None:
            self.counters["unknown_port"] += 1
            self._warn(f"port:{port}", now, "data on unknown port %r dropped", port)
            return
        try:
            msgs = self.links[port].feed(data, now)
        except Exception:   # never expected; the station must outlive any input
            self.counters["handler_errors"] += 1
            log.exception("port %s: parsing failed", port)
            return
        for m in msgs:
            try:
                self._handle(entry, m, now)
            except Exception:
                self.counters["handler_errors"] += 1
                log.exception("port %s: handling %s failed", port, m.get_type())

    def _handle(self, entry: AgentEntry, m: Any, now: float) -> None:
        if m.get_srcSystem() != entry.sysid:
            self.counters["wrong_sysid"] += 1
            self._warn(f"sysid:{entry.port}", now, "port %s: %s from system %d refused "
                       "(agent %d is system %d)", entry.port, m.get_type(), m.get_srcSystem(),
                       entry.id, entry.sysid)
            return
        self._forward(m)
        track = self.tracks[entry.id]
        kind = m.get_type()
        if kind == "HEARTBEAT":
            track.hb_t = now
            track.custom_mode, track.system_status = int(m.custom_mode), int(m.system_status)
        elif kind == "GLOBAL_POSITION_INT":
            track.position = {"lat": m.lat * 1e-7, "lon": m.lon * 1e-7, "alt_m": m.alt * 1e-3,
                              "relative_alt_m": m.relative_alt * 1e-3, "t": now}
        elif kind == "TUNNEL":
            if m.target_system not in (0, self.cfg.sysid):
                self.counters["tunnel_not_for_us"] += 1
                return
            try:
                p = decode_tunnel(m)
            except ProtocolError as e:
                self.counters["bad_payload"] += 1
                self._warn(f"payload:{entry.port}", now, "port %s: bad TUNNEL payload: %s",
                           entry.port, e)
                return
            if p is None:
                self.counters["tunnel_other"] += 1
            elif isinstance(p, XHat):
                self._on_xhat(entry, p, now)
            elif isinstance(p, PlanAck):
                self._on_ack(entry, p, now)
            else:
                self.counters["tunnel_ignored"] += 1

    def _on_xhat(self, entry: AgentEntry, p: XHat, now: float) -> None:
        if p.id != entry.id:
            self.counters["xhat_wrong_id"] += 1
            self._warn(f"xid:{entry.port}", now, "port %s: XHAT of node %d refused (agent %d)",
                       entry.port, p.id, entry.id)
            return
        track = self.tracks[entry.id]
        if track.fixed:
            self.counters["xhat_fixed"] += 1
            return
        k = p.period
        if self._last_k is not None:
            if k <= self._last_k:
                self.counters["xhat_late"] += 1    # mostly re-sends before our PLAN arrived
                return
            # (never behind the last projected period: after restore() the last request's
            # time is a wall-clock estimate that a virtual clock may not have reached)
            clock = self._last_k + max(0.0, now - self._last_req_t) / self.cfg.period_s
            if k > clock + PERIODS_AHEAD:
                self.counters["xhat_implausible"] += 1
                self._warn(f"xk:{entry.port}", now, "port %s: XHAT of period %d refused "
                           "(station at period ~%.0f)", entry.port, k, clock)
                return
        table = self._xhats.get(k)
        if table is None:
            if len(self._xhats) >= MAX_PENDING_PERIODS:
                top = max(self._xhats)
                if k > top:
                    self.counters["xhat_overflow"] += 1
                    return
                del self._xhats[top], self._first_t[top]
            table = self._xhats[k] = {}
            self._first_t[k] = now
        if entry.id in table:
            self.counters["xhat_repeat"] += 1
            return
        self.counters["xhat"] += 1
        table[entry.id] = p
        track.xhat, track.xhat_t = p, now
        track.set_estimate((p.east, p.north), now)

    def _on_ack(self, entry: AgentEntry, p: PlanAck, now: float) -> None:
        if p.id != entry.id:
            self.counters["ack_wrong_id"] += 1
            return
        self.tracks[entry.id].ack = (p.period, p.result, now)
        self.deliveries.ack(entry.id, p.period, p.result, now)

    def _forward(self, m: Any) -> None:
        if self.cfg.forward_port is None:
            return
        frame = m.get_msgbuf()
        if len(self._fwd) + len(frame) > FORWARD_MAX:
            self.counters["forward_dropped"] += 1
            return
        self._fwd += frame

    # -- output -------------------------------------------------------------------------------
    def run(self, now: float) -> dict[str, bytes]:
        """Do what is due at ``now``; the bytes to send, per port."""
        self._now = max(self._now, now)
        if now >= self._next_hb:
            hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                             M.MAV_STATE_ACTIVE, 3)
            for link in self.links.values():
                link.send(hb, now)
            # a steady 1 Hz; after a stall (or at the start) counted from now
            nxt = self._next_hb + 1.0 / HEARTBEAT_HZ
            self._next_hb = nxt if nxt > now else now + 1.0 / HEARTBEAT_HZ
        for k in sorted(self._xhats):
            if k in self._xhats and self._ready(k, now):
                self._project(k, now)
        self.deliveries.run(now)
        out = {port: link.take() for port, link in self.links.items() if link.pending}
        if self._fwd and self.cfg.forward_port is not None:
            out[self.cfg.forward_port] = bytes(self._fwd)
            self._fwd.clear()
        return out

    def deadline(self) -> float:
        """The next time :meth:`run` has something to do."""
        if self._fwd or any(link.pending for link in self.links.values()):
            return self._now
        t = self._next_hb
        for k, first in self._first_t.items():
            if self._ready(k, self._now):
                return self._now
            if first + self.cfg.wait_s > self._now:   # past it, only input can make it ready
                t = min(t, first + self.cfg.wait_s)
            # an agent that is lost before it reports completes the period
            for i in self._mobile:
                tr = self.tracks[i]
                if i not in self._xhats[k] and tr.alive(self._now, self.cfg.heartbeat_timeout_s):
                    t = min(t, tr.hb_t + self.cfg.heartbeat_timeout_s)
        return self.deliveries.deadline(t)

    def _alive(self, i: int, now: float) -> bool:
        return self.tracks[i].alive(now, self.cfg.heartbeat_timeout_s)

    def _ready(self, k: int, now: float) -> bool:
        table = self._xhats[k]
        alive = [i for i in self._mobile if self._alive(i, now)]
        if all(i in table for i in alive):
            return True
        # After wait_s, a period goes ahead without the agents that did not report, but only
        # if at least half of the alive ones did: one agent's clock (or one forged XHAT) must
        # not set the period everybody else's reports are judged late by.
        return now >= self._first_t[k] + self.cfg.wait_s and \
            2 * sum(i in table for i in alive) >= len(alive)

    # -- the planner loop ---------------------------------------------------------------------
    def _planner(self, nodes: tuple[Node, ...], flows: tuple[Flow, ...]) -> Planner:
        key = frozenset(nd.id for nd in nodes)
        planner = self._planners.get(key)
        if planner is None:
            req = self._request
            st = req.settings
            if st.links is not None:
                st = replace(st, links=tuple((a, b) for a, b in st.links
                                             if a in key and b in key))
            planner = Planner(PlanRequest(nodes, flows, req.channel, st))
            self._planners[key] = planner
            while len(self._planners) > MAX_PLANNERS:
                self._planners.popitem(last=False)
        self._planners.move_to_end(key)
        return planner

    def _project(self, k: int, now: float) -> None:
        table = self._xhats[k]
        for j in [j for j in self._xhats if j <= k]:
            del self._xhats[j], self._first_t[j]
        self._last_k, self._last_req_t = k, now
        self.counters["projections"] += 1
        alive = {i for i in self._agents if self._alive(i, now)}
        nodes = tuple(nd for nd in self.cfg.request.nodes
                      if nd.id not in self._agents or nd.id in alive)
        included = {nd.id for nd in nodes}
        positions, targets = projection_inputs(
            nodes, table, {i: tr.estimate for i, tr in self.tracks.items()})
        flows = included_flows(self._flows, included)
        record = new_record(k, now, sorted(i for i in table if i in included),
                            sorted(i for i in self._agents if i not in alive), flows)
        snapped: SnappedPlan | None = None
        msgs: dict[int, list[Any]] | None = None
        # the planner's own measure of the projection's compute time (no clock here)
        solve_s = 0.0
        try:
            plan = self._planner(nodes, tuple(flows)).project(positions, targets, flows)
            solve_s = float(plan.solve_s)
            snapped, record["floor"] = self._snap(k, plan)
            record["floor_lowered"] = sorted(set(plan.floor_lowered)
                                             | (set(self.floor_lowered) & included))
        except Exception:
            self.counters["solver_errors"] += 1
            log.exception("period %d: projection failed", k)
            plan = None
        if snapped is not None and snapped.feasible:
            try:
                msgs = plan_msgs(k, snapped, self._agents, self._dests)
            except ProtocolError as e:   # e.g. more planned links than one PLAN carries
                log.error("period %d: plan not sendable: %s", k, e)
        record["solve_s"] = solve_s
        if plan is not None and snapped is not None:
            fill_record(record, plan, snapped, flows)
            if self.outputs:
                self._plans_out.append((k, snapped.plan))
        if msgs is not None and snapped is not None:
            self.in_force, self.in_force_period = snapped, k
            for nd in snapped.plan.nodes:
                if nd.id in self.tracks and not nd.fixed:
                    self.tracks[nd.id].set_estimate(nd.position, now)
        else:
            self.counters["infeasible"] += 1
            why = why_not_sent(plan, snapped)
            log.warning("period %d: projection infeasible (%s): agents hold, the plan of "
                        "period %s stays in force", k, why, self.in_force_period)
            msgs = hold_msgs(k, nodes, positions, self.in_force, self._agents, self._dests)
        record["acks"] = {str(i): None for i in msgs}
        self.records.append(record)
        if self.outputs:
            # a snapshot: the record's acks, retries and sent time change after this
            self._rows_out = self.previous_records + copy.deepcopy(self.records)
        release = now + solve_s if self.cfg.charge_solve_time else now
        self.deliveries.schedule(release, Delivery(k, msgs, record))

    def _snap(self, k: int, plan: Any) -> tuple[SnappedPlan, str | None]:
        """The plan at SiK levels (:func:`groundstation.projection.snap_with_floor`); a
        dropped floor is counted and logged."""
        floor = self.cfg.min_level_dbm

        def dropped(failed: SnappedPlan) -> None:
            self.counters["floor_dropped"] += 1
            log.warning("period %d: the plan does not hold at the SiK levels with every radio "
                        "link at %g dBm (%s): floor dropped", k, floor,
                        "; ".join(failed.violations[:2]) or "re-check failed")

        return snap_with_floor(plan, self.cfg.board, floor, self.cfg.request.settings.links,
                               dropped)

    # -- plan distribution --------------------------------------------------------------------
    def _send_to(self, i: int, msgs: list[Any], now: float) -> None:
        a = self._agents[i]
        link = self.links[a.port]
        for p in msgs:
            link.send(p.to_tunnel(a.sysid, AGENT_COMPID), now)

    # -- outputs ------------------------------------------------------------------------------
    def take_outputs(self) -> tuple[list[tuple[int, PlannerPlan]], list[Any] | None]:
        """What the runtime is to write since the last call (emptied): the snapped plan of
        each projection, by period (``plan-<k>.json``), and the rows of the metrics file as
        they stood at the newest projection (None if none): the earlier run's records, then
        this one's.  The rows as they stand now are :meth:`rows`."""
        plans, rows = self._plans_out, self._rows_out
        self._plans_out, self._rows_out = [], None
        return plans, rows

    def rows(self) -> list[Any]:
        """The metrics file's rows now: the earlier run's records, then this one's."""
        return self.previous_records + self.records

    # -- resuming ------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        """The station has had input, run, or been restored (too late to :meth:`restore`)."""
        return self._now != -math.inf or bool(self.records) or self.resumed is not None

    def restore(self, records: list[Any], plans: Mapping[int, Callable[[], PlannerPlan | str]],
                last_plan_t: float | None = None) -> dict[str, Any]:
        """Take up where an earlier station stopped (see the module docstring), from what the
        runtime read of its run directory; call it once, before any :meth:`deliver` or
        :meth:`run`.

        ``records``: the earlier run's rows (kept in front of this run's); ``plans``: per
        period a plan file's reader, returning the plan, or why it could not be read (it is
        called newest first, until a plan qualifies); ``last_plan_t``: when the newest plan
        file was written, on this station's clock (the period clock runs on from it).

        Returns what was restored: ``period`` (the last projected period, or None),
        ``in_force_period`` (None if no plan qualified), ``records`` (the earlier run's rows
        kept) and ``plans_skipped`` (newer plans not taken, with the reason); the same dict
        is kept as :attr:`resumed`.  RuntimeError once the station has started.
        """
        if self.started:
            raise RuntimeError("restore() is for a station that has not started yet")
        out: dict[str, Any] = {"period": None, "in_force_period": None, "records": 0,
                               "plans_skipped": []}
        self.previous_records = list(records)
        out["records"] = len(records)
        periods = [r["period"] for r in records if isinstance(r, dict)
                   and isinstance(r.get("period"), int) and not isinstance(r["period"], bool)]
        last = max([*periods, *plans], default=None)
        if last is not None:
            # the period clock: XHATs of `last` and before are late; the clock runs on from
            # the time the last plan file was written (unknown: no plausibility check until
            # the first projection, as for a fresh station)
            self._last_k = last
            if last in plans and last_plan_t is not None:
                self._last_req_t = last_plan_t
            out["period"] = last
        for k in sorted(plans, reverse=True):
            try:
                got = plans[k]()
                snapped, why = (None, got) if isinstance(got, str) else \
                    self._restore_plan(k, got)
            except Exception as e:   # a damaged plan file (links to no node, ...): not taken
                snapped, why = None, f"{type(e).__name__}: {e}"
            if snapped is None:
                out["plans_skipped"].append({"period": k, "reason": why})
                continue
            self.in_force, self.in_force_period = snapped, k
            for nd in snapped.plan.nodes:
                if nd.id in self.tracks and not nd.fixed:
                    # the waypoint it was sent; any XHAT after the restart is newer
                    self.tracks[nd.id].set_estimate(nd.position, -math.inf)
            out["in_force_period"] = k
            break
        self.resumed = out
        if last is not None or records:
            log.info("resumed from period %s: plan of period %s in force, %d earlier "
                     "record(s) kept", last, self.in_force_period, len(records))
        return out

    def _restore_plan(self, k: int, plan: PlannerPlan) -> tuple[SnappedPlan | None, str]:
        """Period ``k``'s plan as the plan in force, re-checked against the configuration (its
        channel and power budgets) and re-snapped; or None and why not."""
        if not plan.feasible:
            return None, "infeasible"
        for nd in plan.nodes:
            ref = self._nodes.get(nd.id)
            if ref is None:
                return None, f"node {nd.id} is not in the configuration"
            if ref.fixed != nd.fixed or (nd.fixed and math.dist(nd.position, ref.position)
                                         > 1e-6):
                return None, f"node {nd.id}: not the configuration's fixed node"
        if any(f.dest not in self._dests for f in plan.flows):
            return None, "a flow the configuration does not have"
        req = self.cfg.request
        plan = replace(plan, channel=req.channel, nodes=tuple(
            replace(nd, p_max=self._nodes[nd.id].p_max) for nd in plan.nodes))
        violations = check_plan(plan)
        if violations:
            return None, "; ".join(violations[:3])
        snapped, _ = snap_with_floor(plan, self.cfg.board, self.cfg.min_level_dbm,
                                     req.settings.links)
        if not snapped.feasible:
            return None, "; ".join(snapped.violations[:3]) or "infeasible at SiK levels"
        try:
            plan_msgs(k, snapped, self._agents, self._dests)
        except ProtocolError as e:
            return None, f"not sendable: {e}"
        return snapped, ""

    def status(self) -> dict[str, Any]:
        """The live view: per agent what was last heard, and the last projection."""
        now = self._now
        agents = {}
        for i, tr in self.tracks.items():
            x = tr.xhat
            agents[i] = {
                "port": tr.entry.port, "sysid": tr.entry.sysid, "fixed": tr.fixed,
                "alive": tr.alive(now, self.cfg.heartbeat_timeout_s),
                "last_heartbeat_t": tr.hb_t, "custom_mode": tr.custom_mode,
                "system_status": tr.system_status, "position": tr.position,
                "xhat": None if x is None else {
                    "period": x.period, "east": x.east, "north": x.north,
                    "east_hat": x.east_hat, "north_hat": x.north_hat, "t": tr.xhat_t},
                "ack": None if tr.ack is None else dict(zip(("period", "result", "t"), tr.ack,
                                                            strict=True)),
                "estimate": tr.estimate}
        last = self.records[-1] if self.records else None
        return {"t": now, "agents": agents,
                "plan": None if last is None else {
                    key: last[key] for key in ("period", "requested_t", "sent_t", "feasible",
                                               "snapped_feasible", "objective", "agents_lost",
                                               "ack_latency_s", "flows")},
                "in_force_period": self.in_force_period,
                "counters": dict(self.counters),
                "links": {port: port_counters(link) for port, link in self.links.items()}}

    def link_counters(self, port: str) -> dict[str, int]:
        """What agent port ``port`` has seen and sent (:func:`groundstation.link.
        port_counters`)."""
        return port_counters(self.links[port])

    def sizes(self) -> dict[str, int]:
        """The sizes of the station's tables, each bounded by a constant: periods with XHATs
        pending (``xhat_periods``, :data:`MAX_PENDING_PERIODS`) and their entries, first-XHAT
        times, kept deliveries (:data:`groundstation.delivery.KEPT_DELIVERIES`), releases due,
        compiled planners (:data:`MAX_PLANNERS`), the forward buffer (:data:`FORWARD_MAX`),
        rate-limited log keys."""
        return {"xhat_periods": len(self._xhats), "first_t": len(self._first_t),
                "xhat_entries": sum(len(t) for t in self._xhats.values()),
                **self.deliveries.sizes(),
                "planners": len(self._planners), "forward_buf": len(self._fwd),
                "log_keys": len(self._logged)}

    def _warn(self, key: str, now: float, fmt: str, *args: Any) -> None:
        # refused input is rate-limited in the log: a noisy or hostile link must not flood it
        if now - self._logged.get(key, -math.inf) >= LOG_EVERY_S:
            self._logged[key] = now
            log.warning(fmt, *args)
