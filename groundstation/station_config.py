"""The ground station's configuration, as the sans-IO core takes it, and its checks.

:class:`GcsConfig` is what :class:`groundstation.service.GroundStation` is made from: the
planner's request, one :class:`AgentEntry` per node that runs an agent (its MAVLink system id
and the station's port to it), the period, the SiK board, the control-traffic floor, the
retry, wait and heartbeat times, signing and the forward port.  :func:`check_config` refuses
what the station cannot run with (ValueError, before a port or a planner is made) and
:func:`check_flows` the demands, the configuration's or the operator's new ones.  The file
that holds a configuration is read and written by :mod:`groundstation.gcs_file`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .planner import Flow, PlanRequest
from .radio_power import radio_level


@dataclass(frozen=True)
class AgentEntry:
    """A node that runs an agent: its node id, MAVLink system id and the station's port to it."""

    id: int
    sysid: int
    port: str


@dataclass
class GcsConfig:
    """The ground station's configuration."""

    request: PlanRequest              # nodes (ids, fixed, p_max, start positions), flows,
    #                                   channel, settings (incl. links)
    agents: tuple[AgentEntry, ...]    # every node that runs an agent (mobile and fixed)
    period_s: float                   # the agents' period length (the station's period
    #                                   clock, against which XHATs far ahead are refused)
    board: str = "hm-trp"             # SiK board for snap_plan
    #: lowest level of every radio link (request.settings.links), for control traffic: the
    #: planner's floor (its level's power); a plan that does not hold with it at the SiK
    #: levels is re-snapped without it (counted in ``floor_dropped``)
    min_level_dbm: float | None = None
    retry_s: float = 0.5              # resend an unacknowledged PLAN (+ its ROUTEs)
    wait_s: float = 2.0               # after the first XHAT of period k, wait at most this
    heartbeat_timeout_s: float = 5.0  # an agent with no HEARTBEAT for this long is lost
    signing_key: bytes | None = None
    sysid: int = 255
    compid: int = 190
    charge_solve_time: bool = False   # release a period's plans solve_s (wall) after the request
    forward_port: str | None = None   # gets a copy of every frame received from agents


def check_config(cfg: GcsConfig) -> None:
    """ValueError naming what in ``cfg`` the station cannot run with."""
    req = cfg.request
    ids = [nd.id for nd in req.nodes]
    if any(not 0 <= i <= 255 for i in ids):
        raise ValueError("node ids must be 0..255 (they travel as u8 in PLAN and ROUTE)")
    for name in ("period_s", "retry_s", "wait_s", "heartbeat_timeout_s"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    radio_level(cfg.board, 0.0)     # an unknown board raises here, not at the first plan
    seen_ids, seen_ports, seen_sys = set(), set(), set()
    for a in cfg.agents:
        if a.id not in ids:
            raise ValueError(f"agent {a.id}: no such node in the request")
        if not 1 <= a.sysid <= 255 or a.sysid == cfg.sysid:
            raise ValueError(f"agent {a.id}: system id {a.sysid} (1..255, not the "
                             f"station's {cfg.sysid})")
        for v, seen, what in ((a.id, seen_ids, "id"), (a.port, seen_ports, "port"),
                              (a.sysid, seen_sys, "system id")):
            if v in seen:
                raise ValueError(f"agent {a.id}: {what} {v!r} used twice")
            seen.add(v)
    if len(cfg.agents) > 256:
        raise ValueError("at most 256 agent ports (one signing link id each)")
    for nd in req.nodes:
        if not nd.fixed and nd.id not in seen_ids:
            raise ValueError(f"mobile node {nd.id} has no agent")
    if cfg.forward_port is not None and cfg.forward_port in seen_ports:
        raise ValueError(f"forward port {cfg.forward_port!r} is an agent port")
    check_flows(req.flows, ids)


def check_flows(flows: Sequence[Flow], ids: Sequence[int]) -> None:
    """ValueError unless ``flows`` have one destination each, among the nodes ``ids``, and
    finite demands >= 0 from nodes among them."""
    dests = [f.dest for f in flows]
    if len(set(dests)) != len(dests):
        raise ValueError("one flow per destination (ROUTE messages are per destination)")
    for f in flows:
        if f.dest not in ids or any(i not in ids for i in f.demand):
            raise ValueError(f"flow to {f.dest}: unknown node")
        if any(not (math.isfinite(a) and a >= 0) for a in f.demand.values()):
            raise ValueError(f"flow to {f.dest}: demands must be finite and >= 0")
