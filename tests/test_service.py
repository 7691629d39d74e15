"""The ground-station service core, driven by scripted agents over real MAVLink 2 frames."""

from __future__ import annotations

import json
import math
import random
from dataclasses import replace

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import gcs_port, port_counters, signing_timestamp
from groundstation.plan_io import read_plan
from groundstation.planner import (
    Band,
    Channel,
    Flow,
    FlowPlan,
    LinkPlan,
    Node,
    PlanRequest,
    Settings,
    check_plan,
)
from groundstation.planner import Plan as PlannerPlan
from groundstation.radio_power import dbm_to_w
from groundstation.service import RECORD_KEYS, AgentEntry, GcsConfig, GroundStation
from groundstation.station_files import METRICS_FILE, StationFiles
from onboard.protocol import AGENT_COMPID, TUNNEL_MAX, Plan, PlanAck, Route, XHat, decode_tunnel
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM

M = mavlink2
EPOCH = 1_700_000_000.0
DT = 0.125          # exact in binary: retry and heartbeat times land on steps
TRUST = 20.0
KEY = bytes(range(32))
START = {0: (0.0, 0.0), 1: (60.0, 0.0), 2: (120.0, 0.0)}
DRIFT = {1: (15.0, 5.0), 2: (20.0, 10.0)}     # x_hat - x each period (outwards)


def chain_cfg(**kw: object) -> GcsConfig:
    """0 (fixed base) - 1 - 2, radio links 0-1 and 1-2, both robots sending 1 to the base.

    Physical interference, noise -60 dBm: the planned powers snap to 5 dBm (1 -> 0, carrying
    2) and 1 dBm (2 -> 1), and the snapped plan stays feasible.
    """
    ch = Channel((Band(-60.0, 0.1, 1e-9),), K=5.0, interference="physical")
    nodes = tuple(Node(i, START[i], START[i], i == 0, 0.1) for i in range(3))
    req = PlanRequest(nodes, (Flow(0, {1: 1.0, 2: 1.0}),), ch,
                      Settings(trust_region_m=TRUST, links=((0, 1), (1, 2))))
    agents = tuple(AgentEntry(i, 10 + i, f"agent{i}") for i in range(3))
    return GcsConfig(req, agents, period_s=10.0, **kw)


class FakeAgent:
    """A scripted agent: heartbeats, XHATs, PLAN_ACKs, and what it received."""

    def __init__(self, entry: AgentEntry, key: bytes | None = None) -> None:
        self.entry = entry
        self.mav = M.MAVLink(None, srcSystem=entry.sysid, srcComponent=AGENT_COMPID)
        self.mav.robust_parsing = True
        self.key = key
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
        self.pos = START[entry.id]
        self.heartbeat = True
        self.auto_ack = True
        self.plans: list[tuple[float, Plan]] = []
        self.routes: list[tuple[float, Route]] = []
        self.frames_in = 0
        self.outbox = bytearray()

    def frame(self, msg: object, now: float) -> bytes:
        if self.key is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp(EPOCH + now))
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def hb(self, now: float) -> bytes:
        return self.frame(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                                      M.MAV_AUTOPILOT_INVALID, 0, 3,
                                                      M.MAV_STATE_ACTIVE, 3), now)

    def xhat(self, k: int, now: float) -> bytes:
        d = DRIFT.get(self.entry.id, (0.0, 0.0))
        x = XHat(k, self.entry.id, self.pos[0], self.pos[1], self.pos[0] + d[0],
                 self.pos[1] + d[1])
        return self.frame(x.to_tunnel(), now)

    def receive(self, data: bytes, now: float) -> None:
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                raise AssertionError(f"agent {self.entry.id}: bad frame from the station {m}")
            assert m.get_srcSystem() == 255 and m.get_srcComponent() == 190
            self.frames_in += 1
            if m.get_type() != "TUNNEL":
                continue
            assert (m.target_system, m.target_component) == (self.entry.sysid, AGENT_COMPID)
            p = decode_tunnel(m)
            assert p.id == self.entry.id
            if isinstance(p, Plan):
                self.plans.append((now, p))
                if self.auto_ack:
                    self.outbox += self.frame(PlanAck(p.period, p.id, 0).to_tunnel(), now)
            elif isinstance(p, Route):
                self.routes.append((now, p))

    def of(self, k: int) -> tuple[list[Plan], dict[int, Route]]:
        """The PLANs received for period k, and its last ROUTE per destination."""
        return ([p for _, p in self.plans if p.period == k],
                {r.dest: r for _, r in self.routes if r.period == k})

    def fly(self, k: int) -> None:
        """To period k's waypoint, if it was feasible (else hold)."""
        plans, _ = self.of(k)
        if plans and plans[-1].feasible:
            self.pos = (plans[-1].east, plans[-1].north)


class Sim:
    """Fixed steps of DT: agents' heartbeats at 1 Hz, the station's output to the agents, and
    their replies delivered one step later."""

    def __init__(self, cfg: GcsConfig, key: bytes | None = None, run_dir=None) -> None:
        self.cfg = cfg
        #: with a run directory the core comes with its files, as the runtimes drive it
        self.files = None if run_dir is None else StationFiles(cfg, run_dir, epoch_s=EPOCH)
        self.gs = GroundStation(cfg, epoch_s=EPOCH) if self.files is None else self.files.gs
        self.io = self.gs if self.files is None else self.files
        self.agents = {a.id: FakeAgent(a, key) for a in cfg.agents}
        self.by_port = {a.entry.port: a for a in self.agents.values()}
        self.n = 0
        self.out: dict[str, bytearray] = {}

    @property
    def t(self) -> float:
        return self.n * DT

    def step(self) -> None:
        self.n += 1
        t = self.t
        for a in self.agents.values():
            if a.outbox:
                self.gs.deliver(a.entry.port, bytes(a.outbox), t)
                a.outbox.clear()
            if a.heartbeat and self.n % round(1 / DT) == 0:
                self.gs.deliver(a.entry.port, a.hb(t), t)
        self.flush_out(t)

    def flush_out(self, t: float) -> None:
        for port, data in self.io.run(t).items():
            if port in self.by_port:
                self.by_port[port].receive(data, t)
            else:
                self.out.setdefault(port, bytearray()).extend(data)

    def until(self, t_end: float) -> None:
        while self.t < t_end - 1e-9:
            self.step()

    def report(self, k: int, ids: tuple[int, ...] = (1, 2)) -> None:
        """XHATs of period k from ``ids`` now, then the station's turn."""
        for i in ids:
            a = self.agents[i]
            self.gs.deliver(a.entry.port, a.xhat(k, self.t), self.t)
        self.flush_out(self.t)

    def period(self, k: int, ids: tuple[int, ...] = (1, 2), settle: float = 3.0) -> dict:
        self.report(k, ids)
        self.until(self.t + settle)
        for a in self.agents.values():
            a.fly(k)
        return self.gs.records[-1]


def received_plan(sim: Sim, k: int, req: PlanRequest) -> PlannerPlan:
    """The plan of period k as the agents received it: waypoints, SiK powers, ROUTE rates."""
    nodes, links, rates = [], [], {}
    for nd in req.nodes:
        plans, routes = sim.agents[nd.id].of(k)
        p = plans[-1]
        nodes.append(Node(nd.id, (p.east, p.north), (p.east, p.north), nd.fixed, nd.p_max))
        for r in routes.values():
            for j, rate in r.hops:
                rates.setdefault(r.dest, {})[(nd.id, j)] = rate
        for j, dbm in p.powers_dbm:
            used = sum(r.get((nd.id, j), 0.0) for r in rates.values())
            links.append(LinkPlan(nd.id, j, 0, dbm_to_w(dbm), used))
    flows = tuple(FlowPlan(f.dest, dict(f.demand), rates.get(f.dest, {})) for f in req.flows)
    return PlannerPlan(tuple(nodes), req.channel, tuple(links), flows, 0.0, True, 0, 0.0, "")


# --- (a) the chain: reports in, feasible plans out, checked independently --------------------

def test_chain_plans_are_feasible_routed_and_at_sik_levels(tmp_path):
    cfg = chain_cfg(forward_port="qgc")
    sim = Sim(cfg, run_dir=tmp_path)
    sim.until(2.0)
    assert sim.gs.records == [] and all(a.plans == [] for a in sim.agents.values())
    # the station's heartbeats reached every agent, at 1 Hz from t = 0.125
    assert [a.frames_in for a in sim.agents.values()] == [2, 2, 2]
    levels = set(SIK_TX_POWER_LEVELS_DBM["hm-trp"])
    seen = []
    for k in (1, 2, 3):
        before = {i: a.pos for i, a in sim.agents.items()}
        rec = sim.period(k)
        assert set(rec) == set(RECORD_KEYS)
        assert rec["period"] == k and rec["feasible"] and rec["snapped_feasible"]
        assert rec["agents_reported"] == [1, 2] and rec["agents_lost"] == []
        assert rec["sent_t"] == rec["requested_t"] == pytest.approx(2.0 + 3.0 * (k - 1))
        assert rec["acks"] == {"0": 0, "1": 0, "2": 0}
        assert rec["ack_latency_s"] == pytest.approx(DT) and rec["retries"] == 0
        assert rec["flows"] == [{"dest": 0, "demand": 2.0,
                                 "planned_in": pytest.approx(2.0, abs=1e-6)}]
        for i, a in sim.agents.items():
            plans, routes = a.of(k)
            assert len(plans) == 1 and plans[0].feasible
            moved = math.dist((plans[0].east, plans[0].north), before[i])
            assert moved <= TRUST + 1e-4 and (i != 0 or moved == 0.0)
            assert all(dbm in levels for _, dbm in plans[0].powers_dbm)
            assert list(routes) == [0]
        _, r1 = sim.agents[1].of(k)
        _, r2 = sim.agents[2].of(k)
        assert dict(r2[0].hops) == pytest.approx({1: 1.0}, abs=1e-3)
        assert dict(r1[0].hops) == pytest.approx({0: 2.0}, abs=1e-3)
        assert sim.agents[0].of(k)[1][0].hops == ()
        seen.append([p.powers_dbm for p in (sim.agents[i].of(k)[0][0] for i in range(3))])
        got = received_plan(sim, k, cfg.request)
        assert check_plan(got, before, TRUST, tol=1e-4) == []
    # only the radio links; 1 -> 0 carries 2 units and needs more power as 1 moves out
    assert seen == [[(), ((0, 5.0),), ((1, 1.0),)], [(), ((0, 8.0),), ((1, 1.0),)],
                    [(), ((0, 8.0),), ((1, 1.0),)]]
    # robots pulled outwards to their targets (2's first step is cut to the 20 m trust region)
    assert sim.agents[1].pos == pytest.approx((105.0, 15.0), abs=1e-3)
    assert sim.agents[2].pos == pytest.approx((173.666, 26.833), abs=1e-3)
    # outputs: plan files, metrics, tlogs, the forward port's copy of the agents' frames
    sim.files.close()
    plan3 = read_plan(tmp_path / "plan-3.json")
    assert plan3.feasible and {(lk.src, lk.dst) for lk in plan3.links} == {(1, 0), (2, 1)}
    assert sorted(lk.power_w for lk in plan3.links) == pytest.approx([dbm_to_w(1),
                                                                      dbm_to_w(8)])
    metrics = json.loads((tmp_path / METRICS_FILE).read_text())
    assert [r["period"] for r in metrics] == [1, 2, 3]
    assert metrics[0]["acks"] == {"0": 0, "1": 0, "2": 0}
    tlog = mavutil.mavlink_connection(str(tmp_path / "gcs-agent2.tlog"))
    kinds: dict[str, int] = {}
    first_t = None
    while (m := tlog.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        first_t = first_t or m._timestamp
    assert first_t == pytest.approx(EPOCH + DT)
    # to t = 11 s: station heartbeats at 0.125 ... 10.125 s, the agent's at 1 ... 11 s; 3
    # XHATs, 3 (PLAN + ROUTE), 3 acks
    assert kinds == {"HEARTBEAT": 11 + 11, "TUNNEL": 3 + 3 * 2 + 3}
    fwd = M.MAVLink(None)
    fwd_msgs = fwd.parse_buffer(bytes(sim.out["qgc"]))
    assert {m.get_srcSystem() for m in fwd_msgs} == {10, 11, 12}
    assert sum(m.get_type() == "TUNNEL" for m in fwd_msgs) == 2 * 3 + 3 * 3   # XHATs, acks
    st = sim.gs.status()
    assert st["in_force_period"] == 3 and st["plan"]["feasible"]
    assert st["agents"][2]["alive"] and st["agents"][2]["custom_mode"] == 3
    assert st["agents"][2]["xhat"]["period"] == 3 and st["agents"][2]["ack"]["period"] == 3


# --- (b) re-sending until acknowledged -------------------------------------------------------

def test_unacked_plans_are_resent_every_retry_s_until_acked():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    for a in sim.agents.values():
        a.auto_ack = False
    sim.report(1)
    t0 = sim.t
    assert sim.gs.deadline() == t0 + DT          # the next heartbeat, then the first retry
    sim.step()
    assert sim.gs.deadline() == t0 + 0.5
    sim.until(t0 + 1.0)
    for a in sim.agents.values():
        assert [t - t0 for t, _ in a.plans] == [0.0, 0.5, 1.0]
        assert [t - t0 for t, _ in a.routes] == [0.0, 0.5, 1.0]     # each PLAN's ROUTE too
    sim.agents[1].auto_ack = True               # acks the next copy, at t0 + 1.5
    sim.until(t0 + 3.0)
    assert [t - t0 for t, _ in sim.agents[1].plans] == [0.0, 0.5, 1.0, 1.5]
    assert [t - t0 for t, _ in sim.agents[2].plans] == [0.5 * n for n in range(7)]
    rec = sim.gs.records[-1]
    assert rec["acks"] == {"0": None, "1": 0, "2": None} and rec["ack_latency_s"] is None
    assert rec["retries"] == 3 + 6 + 6
    # the next period's plans replace the unacknowledged ones: no more copies of period 1
    sim.report(2)
    sim.until(sim.t + 1.0)
    assert [p.period for _, p in sim.agents[2].plans[7:]] == [2, 2, 2]


# --- (c) an infeasible demand: hold, the plan in force stays ---------------------------------

def test_infeasible_projection_holds_with_the_plan_in_force():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    ok = sim.period(1)
    assert ok["feasible"]
    sim.gs.set_flows((Flow(0, {1: 1.0, 2: 1000.0}),))
    rec = sim.period(2)
    assert not rec["feasible"] and not rec["snapped_feasible"]
    assert [(u["dest"], u["node"]) for u in rec["unmet"]] == [(0, 2)]
    assert 0 < rec["unmet"][0]["rate"] < 1000.0
    assert rec["flows"][0]["demand"] == 1001.0 and rec["flows"][0]["planned_in"] < 1001.0
    assert rec["acks"] == {"0": 0, "1": 0, "2": 0}
    assert sim.gs.counters["infeasible"] == 1 and sim.gs.in_force_period == 1
    for a in sim.agents.values():
        (p1,), routes1 = a.of(1)
        (p2,), routes2 = a.of(2)
        assert not p2.feasible
        # hold where it reported (the waypoint of period 1), the powers of period 1
        assert (p2.east, p2.north) == pytest.approx((p1.east, p1.north), abs=1e-4)
        assert p2.powers_dbm == p1.powers_dbm
        assert {d: r.hops for d, r in routes2.items()} == {d: r.hops for d, r in
                                                           routes1.items()}
    assert dict(sim.agents[1].of(2)[1][0].hops) == pytest.approx({0: 2.0}, abs=1e-3)
    # demands back to normal: feasible again, from where they held
    sim.gs.set_flows(chain_cfg().request.flows)
    rec = sim.period(3)
    assert rec["feasible"] and sim.gs.in_force_period == 3


# --- (d) a lost agent ------------------------------------------------------------------------

def test_lost_agent_is_left_out_and_its_demand_removed():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    sim.period(1)
    sim.agents[2].heartbeat = False      # last heartbeat at t = 5.0 (sent during period 1)
    sim.until(10.25)
    sim.report(2, ids=(1,))              # alive agent 1 is all there is: projected at once
    rec = sim.gs.records[-1]
    assert rec["period"] == 2 and rec["requested_t"] == 10.25
    assert rec["agents_lost"] == [2] and rec["agents_reported"] == [1] and rec["feasible"]
    assert rec["flows"] == [{"dest": 0, "demand": 1.0,
                             "planned_in": pytest.approx(1.0, abs=1e-6)}]
    sim.until(sim.t + 2.0)
    assert sim.agents[2].of(2) == ([], {})
    assert dict(sim.agents[1].of(2)[1][0].hops) == pytest.approx({0: 1.0}, abs=1e-3)
    assert sim.agents[1].of(2)[0][0].powers_dbm == ((0, 5.0),)
    assert rec["acks"] == {"0": 0, "1": 0}
    # back again: the full team's planner (compiled in period 1) is used again
    sim.agents[2].heartbeat = True
    for a in sim.agents.values():
        a.fly(2)
    sim.until(sim.t + 1.0)
    planners = len(sim.gs._planners)
    rec = sim.period(3)
    assert rec["agents_lost"] == [] and rec["feasible"] and rec["compile_s"] == 0.0
    assert len(sim.gs._planners) == planners == 2
    assert dict(sim.agents[2].of(3)[1][0].hops) == pytest.approx({1: 1.0}, abs=1e-3)


def test_silent_agent_is_held_after_wait_s():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    sim.period(1)
    sim.report(2, ids=(1,))               # agent 2 alive but quiet: wait_s, then held
    t0 = sim.t
    sim.until(t0 + 2.0 - DT)
    assert sim.gs.records[-1]["period"] == 1 and sim.gs.deadline() == t0 + 2.0
    sim.step()
    rec = sim.gs.records[-1]
    assert rec["period"] == 2 and rec["requested_t"] == t0 + 2.0
    assert rec["agents_reported"] == [1] and rec["agents_lost"] == [] and rec["feasible"]
    (p2,), _ = sim.agents[2].of(2)
    (p1,), _ = sim.agents[2].of(1)
    # held at its last planned position (position = target): it stays
    assert (p2.east, p2.north) == pytest.approx((p1.east, p1.north), abs=1e-3)


# --- (e) refused input -----------------------------------------------------------------------

def test_wrong_sysid_garbage_and_bad_payloads_are_counted():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    sim.period(1)
    gs, t = sim.gs, sim.t
    rogue = FakeAgent(AgentEntry(1, 99, "agent1"))
    gs.deliver("agent1", rogue.hb(t) + rogue.xhat(2, t), t)
    # agent 1 speaking for agent 2
    a1 = sim.agents[1]
    gs.deliver("agent1", a1.frame(XHat(2, 2, 0.0, 0.0, 0.0, 0.0).to_tunnel(), t), t)
    # an XHAT payload of 5 bytes, and one with a NaN
    short = M.MAVLink_tunnel_message(0, 0, XHat.TYPE, 5, [0] * TUNNEL_MAX)
    nan = M.MAVLink_tunnel_message(0, 0, XHat.TYPE, 21,
                                   list(XHat(2, 1, 0, 0, 0, 0).pack()[:17]
                                        + b"\x00\x00\xc0\x7f") + [0] * 107)
    gs.deliver("agent1", a1.frame(short, t) + a1.frame(nan, t), t)
    noise = random.Random(7).randbytes(3000)
    assert 0xFD in noise and 0xFE in noise      # false start markers
    gs.deliver("agent2", noise, t)
    gs.deliver("nowhere", b"abc", t)
    c = gs.counters
    assert (c["wrong_sysid"], c["xhat_wrong_id"], c["bad_payload"], c["unknown_port"]) == \
        (2, 1, 2, 1)
    assert port_counters(gs.links["agent2"])["bad_data"] > 10
    assert gs._xhats == {}
    # period 2 right behind the noise (in the same chunk): parsed and projected
    sim.until(sim.t + 1.0)
    a2 = sim.agents[2]
    gs.deliver("agent2", random.Random(8).randbytes(500) + a2.xhat(2, sim.t), sim.t)
    rec = sim.period(2, ids=(1,))
    assert rec["period"] == 2 and rec["agents_reported"] == [1, 2] and rec["feasible"]
    assert all(a.of(2)[0] and a.of(2)[0][0].feasible for a in sim.agents.values())
    assert c["handler_errors"] == 0 and c["solver_errors"] == 0


def test_xhat_tables_stay_bounded():
    sim = Sim(chain_cfg())
    sim.until(2.0)
    gs, a1 = sim.gs, sim.agents[1]
    # before any projection: the lowest four periods are kept (agent 2 has not reported)
    for k in (5, 6, 3, 4, 7, 2):
        gs.deliver("agent1", a1.xhat(k, sim.t), sim.t)
    assert sorted(gs._xhats) == [2, 3, 4, 5] and gs.counters["xhat_overflow"] == 1
    gs.deliver("agent2", sim.agents[2].xhat(2, sim.t), sim.t)
    sim.step()
    assert gs.records[-1]["period"] == 2 and sorted(gs._xhats) == [3, 4, 5]
    # far beyond the period clock (period 2 at t = 2 s, 10 s periods): refused
    gs.deliver("agent1", a1.xhat(10**6, sim.t), sim.t)
    assert gs.counters["xhat_implausible"] == 1
    gs.deliver("agent1", a1.xhat(1, sim.t), sim.t)
    gs.deliver("agent1", a1.xhat(3, sim.t), sim.t)
    assert gs.counters["xhat_late"] == 1 and gs.counters["xhat_repeat"] == 1


# --- (f) signing -----------------------------------------------------------------------------

def test_signed_links_reject_unsigned_and_forged_frames():
    cfg = chain_cfg(signing_key=KEY)
    sim = Sim(cfg, key=KEY)
    sim.until(2.0)
    assert all(a.frames_in == 2 for a in sim.agents.values())   # the station signs
    gs, t = sim.gs, sim.t
    plain = FakeAgent(cfg.agents[1])                             # same ids, no key
    gs.deliver("agent1", plain.xhat(1, t), t)
    assert port_counters(gs.links["agent1"])["unsigned_rejected"] == 1 and gs._xhats == {}
    # a forged frame with a far-future timestamp must not make the genuine ones look replayed
    forger = FakeAgent(cfg.agents[1], key=bytes(32))
    forger.mav.signing.timestamp = signing_timestamp(EPOCH + 1e6)
    forger.mav.signing.link_id = 1
    gs.deliver("agent1", forger.xhat(1, t), t)
    assert port_counters(gs.links["agent1"])["bad_signature"] == 1 and gs._xhats == {}
    rec = sim.period(1)
    assert rec["agents_reported"] == [1, 2] and rec["feasible"]
    assert rec["acks"] == {"0": 0, "1": 0, "2": 0}
    # a replayed XHAT (the same signed bytes again) is refused
    frame = sim.agents[2].xhat(2, sim.t)
    gs.deliver("agent2", frame + frame, sim.t)
    assert port_counters(gs.links["agent2"])["bad_signature"] == 1 and gs.counters["xhat"] == 3


def test_gcs_link_counts_and_resynchronises():
    link = gcs_port()
    other = M.MAVLink(None, srcSystem=3, srcComponent=191)
    hb = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(other))
    # a false v2 start marker announcing 200 bytes, right before two good frames: they are
    # not held back until 200 more bytes have come
    got = link.feed(b"\x01\x02\xfd\xc8\x00\x00" + hb + hb, 0.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"]
    assert port_counters(link)["frames_in"] == 2 and port_counters(link)["bad_data"] == 2
    # a frame split over two reads is not mistaken for noise
    assert link.feed(hb[:9], 1.0) == [] and len(link.feed(hb[9:], 1.0)) == 1
    # a bad checksum: counted (and the rest of that frame, as noise); the next frame is found
    bad = bytearray(hb)
    bad[-1] ^= 0xFF
    assert len(link.feed(bytes(bad) + hb, 2.0)) == 1 and port_counters(link)["bad_data"] == 4
    with pytest.raises(ValueError, match="32 bytes"):
        gcs_port(key=b"short")


def test_the_core_writes_nothing_and_hands_the_runtime_what_to_write():
    """Sans-IO: each projection's snapped plan and the metrics rows as they stood at it (a
    snapshot: the record's sent time is set later in the same run) go to the runtime."""
    sim = Sim(chain_cfg())
    sim.gs = sim.io = GroundStation(chain_cfg(), epoch_s=EPOCH, outputs=True)
    sim.until(2.0)
    assert sim.gs.take_outputs() == ([], None)
    sim.report(1)
    plans, rows = sim.gs.take_outputs()
    assert [k for k, _ in plans] == [1] and plans[0][1].feasible
    assert [r["period"] for r in rows] == [1] and rows[0]["sent_t"] is None
    assert sim.gs.records[0]["sent_t"] == 2.0 and sim.gs.rows() == sim.gs.records
    assert sim.gs.take_outputs() == ([], None)


# --- (g) virtual time: the solve's latency ---------------------------------------------------

def test_charge_solve_time_delays_the_release():
    sim = Sim(chain_cfg(charge_solve_time=True))
    sim.until(2.0)
    sim.report(1)
    rec = sim.gs.records[-1]
    assert rec["requested_t"] == 2.0 and rec["sent_t"] is None and rec["solve_s"] > 0
    assert all(a.plans == [] for a in sim.agents.values())
    release = 2.0 + rec["solve_s"]
    due = sim.gs.deadline()
    while due < release - 1e-6:
        # the station's other timers (its heartbeat, retries) may come first if the solve was slow
        sim.flush_out(due)
        assert rec["sent_t"] is None and all(a.plans == [] for a in sim.agents.values())
        due = sim.gs.deadline()
    assert due == pytest.approx(release)
    assert sim.gs.run(due - 1e-6) == {}
    sim.flush_out(due)
    assert rec["sent_t"] == due
    assert all([t for t, _ in a.plans] == [due] for a in sim.agents.values())


# --- (i) the control-traffic floor is planned --------------------------------------------------

def test_floor_is_planned_so_the_snapped_plan_holds_with_it(tmp_path):
    """At 17 dBm: robot 1's two radios (0.1 W budget) cannot both have 17 dBm (2 x 50.1 mW),
    so its floor is the level below, 14 dBm; the others keep 17.  The plan is made with those
    floors: sent with them, every period, and the agents' powers and routes pass the re-check
    with them.  The same floors added to a plan made without them fail it."""
    from groundstation.planner import Planner
    from groundstation.radio_power import snap_plan

    cfg = chain_cfg(min_level_dbm=17.0)
    sim = Sim(cfg, run_dir=tmp_path)
    assert sim.gs.floor_lowered == (1,)
    st = sim.gs._request.settings
    assert st.link_p_min_w == pytest.approx(dbm_to_w(17.0))
    assert st.node_p_min_w == ((1, pytest.approx(dbm_to_w(14.0))),)
    sim.until(2.0)
    for k in (1, 2, 3):
        before = {i: a.pos for i, a in sim.agents.items()}
        rec = sim.period(k)
        assert rec["feasible"] and rec["snapped_feasible"]
        assert rec["floor"] == "kept" and rec["floor_lowered"] == [1]
        powers = [dict(sim.agents[i].of(k)[0][0].powers_dbm) for i in range(3)]
        # every direction of every radio link, at least at its floor; 1 -> 0 carries both
        assert powers[0] == {1: 17.0} and powers[2] == {1: 17.0}
        assert powers[1][2] == 14.0 and powers[1][0] >= 14.0
        got = received_plan(sim, k, cfg.request)
        got = replace(got, floors={(0, 1): dbm_to_w(17.0), (2, 1): dbm_to_w(17.0),
                                   (1, 0): dbm_to_w(14.0), (1, 2): dbm_to_w(14.0)})
        assert check_plan(got, before, TRUST, tol=1e-4) == []
        assert sim.gs.in_force.raised == () and not sim.gs.in_force.rerouted
    assert sim.gs.counters["floor_dropped"] == 0
    sim.files.close()
    # the plan files carry the floors, and check with them
    plan3 = read_plan(tmp_path / "plan-3.json")
    assert plan3.floors[1, 2] == pytest.approx(dbm_to_w(14.0)) and check_plan(plan3) == []
    # the old order, the floor only at snapping: short of capacity on 1 -> 0
    plain = Planner(cfg.request).project()
    late = snap_plan(plain, "hm-trp", floor_dbm=17.0, links=cfg.request.settings.links)
    assert plain.feasible and not late.feasible
    assert any(v.startswith("(8) link 1->0") for v in late.violations)


def test_a_plan_that_breaks_with_the_floor_drops_it_counted_and_logged(monkeypatch, caplog):
    import groundstation.projection as projection

    real = projection.snap_plan

    def failing(plan, board, tol=1e-7, floor_dbm=None, links=None):
        sp = real(plan, board, tol, floor_dbm, links)
        if floor_dbm is None:
            return sp
        # as if rounding had broken a capacity that no repair could win back
        return replace(sp, plan=replace(sp.plan, feasible=False),
                       violations=("(8) link 1->0 band 0: short",))

    monkeypatch.setattr(projection, "snap_plan", failing)
    sim = Sim(chain_cfg(min_level_dbm=11.0))
    sim.until(2.0)
    with caplog.at_level("WARNING", logger="groundstation.service"):
        rec = sim.period(1)
    assert rec["snapped_feasible"] and rec["floor"] == "dropped"
    assert sim.gs.counters["floor_dropped"] == 1
    assert any("floor dropped" in r.message and "(8) link 1->0" in r.message
               for r in caplog.records)
    # without the floor the links that carry nothing are at the lowest level, not left out
    powers = [dict(sim.agents[i].of(1)[0][0].powers_dbm) for i in range(3)]
    assert powers[0] == {1: 1.0} and powers[1][2] == 1.0 and powers[2][1] >= 1.0
    assert sim.gs.in_force.plan.floors == {}
