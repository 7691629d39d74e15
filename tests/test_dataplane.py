"""onboard.dataplane: flows over lossy links, every message through a real MAVLink 2 frame."""

from __future__ import annotations

import hashlib
import heapq
import json
import math
import tracemalloc

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.dataplane import (
    ACK_PENDING_MAX,
    IGNORED_COUNTERS,
    SEEN_MAX,
    DataParams,
    DataPlane,
)
from onboard.protocol import AGENT_COMPID, Data, DataAck, decode_tunnel

M = mavlink2
UNIX0 = 1_700_000_000.0


class Net:
    """DataPlanes on in-memory links with a delay and seeded random loss, over MAVLink 2."""

    def __init__(self, edges, delay=0.05, loss=0.0, seed=0, params=None, lossy=None):
        self.ports: dict[int, dict[str, int]] = {}
        for a, b in edges:
            self.ports.setdefault(a, {})[f"r{b}"] = b
            self.ports.setdefault(b, {})[f"r{a}"] = a
        self.dp = {n: DataPlane(n, self.ports[n], params or DataParams())
                   for n in sorted(self.ports)}
        self.loss = {(a, b): loss for a, b in edges} | {(b, a): loss for a, b in edges}
        self.loss.update(lossy or {})
        self.delay = delay
        self.tx = {n: M.MAVLink(None, srcSystem=n + 1, srcComponent=AGENT_COMPID)
                   for n in self.dp}
        self.rx = {(n, port): M.MAVLink(None) for n in self.dp for port in self.ports[n]}
        self.rng = np.random.default_rng(seed)
        self.heap: list = []
        self.n = 0
        self.t = 0.0
        self.digest = hashlib.sha256()
        self.arrived: dict[int, list[Data]] = {n: [] for n in self.dp}   # DATA for each node

    def send(self, a, port, msg):
        mav = self.tx[a]
        frame = msg.to_tunnel().pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.digest.update(f"{self.t!r} {a} {port} ".encode() + frame)
        b = self.ports[a][port]
        if self.rng.random() < self.loss[(a, b)]:
            return
        heapq.heappush(self.heap, (self.t + self.delay, self.n, b, f"r{a}", frame))
        self.n += 1

    def run(self, t_end):
        same = 0
        while True:
            t = min([self.heap[0][0] if self.heap else math.inf]
                    + [d.deadline() for d in self.dp.values()])
            if t > t_end:
                self.t = t_end
                return
            t = max(t, self.t)
            same = same + 1 if t == self.t else 0
            assert same < 10_000, f"no progress at t={t}"
            self.t = t
            while self.heap and self.heap[0][0] <= t:
                _, _, b, port, frame = heapq.heappop(self.heap)
                for m in self.rx[(b, port)].parse_buffer(frame):
                    p = decode_tunnel(m)
                    assert isinstance(p, Data | DataAck)
                    if isinstance(p, Data) and p.dest == b:
                        self.arrived[b].append(p)
                    self.dp[b].deliver(port, p, t)
            for n, d in self.dp.items():
                if d.deadline() <= t:
                    for port, msg in d.poll(t, UNIX0 + t):
                        self.send(n, port, msg)
                    assert d.deadline() > t   # poll did everything due by t

    def stats(self):
        return {n: d.stats() for n, d in self.dp.items()}

    def held_bytes(self, body=100):
        """Payload bytes still queued or unacknowledged anywhere (an over-estimate in flight)."""
        total = 0
        for d in self.dp.values():
            s = d.stats()
            total += sum(p["queued"] + p["in_flight"] for p in s["ports"].values())
            total += sum(f["queued"] for f in s["flows"].values())
        return total * body


def chain(loss=0.2, seed=1, params=None):
    net = Net([(2, 1), (1, 0)], loss=loss, seed=seed, params=params)
    net.dp[2].set_routes(0, {1: 1.0})
    net.dp[1].set_routes(0, {0: 1.0})
    net.dp[2].set_demand(0, 1.0)
    net.dp[1].set_demand(0, 1.0)
    return net


# -- the scenarios ------------------------------------------------------------------------------
def test_chain_with_loss_delivers_the_demand_once():
    net = chain(loss=0.2)
    net.run(200.0)
    s = net.stats()
    got = net.dp[0].delivered(0)
    expected = 1.0 * 100.0 * 200.0   # demand x bytes_per_unit x time
    held = net.held_bytes()
    for src in (1, 2):
        flow = s[src]["flows"]["0"]
        assert flow["generated_packets"] == 200 and flow["generated_bytes"] == expected
        assert expected * 0.98 - held <= got[src] <= expected
        d = s[0]["delivered"]["0"][str(src)]
        assert d["bytes"] == got[src] == 100 * d["packets"]
        unique = {p.seq for p in net.arrived[0] if p.source == src}
        assert d["packets"] == len(unique)            # each packet counted once, none missed
        assert d["duplicates"] > 0                    # retransmissions reached the destination
        assert 0.1 < d["mean_latency_s"] < 3.0
    assert got[2] >= 0.97 * expected and got[1] >= 0.97 * expected
    for n, port in ((2, "r1"), (1, "r0")):
        p = s[n]["ports"][port]
        assert p["retransmitted"] > 0
        assert p["acked"] + p["given_up"] + p["in_flight"] == p["sent"]
        assert p["given_up"] <= 0.02 * p["sent"]
    # node 1 forwards 2's packets, never back to 2
    assert s[1]["ports"]["r0"]["sent"] >= 380 and s[1]["ports"]["r2"]["sent"] == 0
    assert s[1]["ports"]["r2"]["received"] > s[1]["ports"]["r2"]["duplicates_received"] > 0
    assert s[1]["ports"]["r2"]["acks_sent"] > 0
    json.dumps(s)


def test_split_follows_the_planned_rates():
    net = Net([(3, 1), (3, 2), (1, 0), (2, 0)], loss=0.1, seed=2)
    net.dp[3].set_routes(0, {1: 0.75, 2: 0.25})
    net.dp[1].set_routes(0, {0: 1.0})
    net.dp[2].set_routes(0, {0: 1.0})
    net.dp[3].set_demand(0, 4.0)
    net.run(100.0)
    s = net.stats()
    p1, p2 = s[3]["ports"]["r1"], s[3]["ports"]["r2"]
    assert p1["bytes_sent"] + p2["bytes_sent"] == 400 * 100
    assert p1["bytes_sent"] / p2["bytes_sent"] == pytest.approx(3.0, rel=0.05)
    # what the relays took in (unique) and passed on has the same split
    r1 = s[1]["ports"]["r3"]["received"] - s[1]["ports"]["r3"]["duplicates_received"]
    r2 = s[2]["ports"]["r3"]["received"] - s[2]["ports"]["r3"]["duplicates_received"]
    assert r1 / r2 == pytest.approx(3.0, rel=0.05)
    assert s[1]["ports"]["r0"]["bytes_sent"] / s[2]["ports"]["r0"]["bytes_sent"] \
        == pytest.approx(3.0, rel=0.05)
    assert net.dp[0].delivered(0)[3] >= 0.97 * 40_000 - net.held_bytes()


def test_zero_rate_and_unknown_hops_are_never_used():
    net = Net([(3, 1), (3, 2), (1, 0), (2, 0)], seed=3)
    net.dp[3].set_routes(0, {1: 1.0, 2: 0.0, 9: 5.0, 3: 1.0})
    net.dp[1].set_routes(0, {0: 1.0})
    net.dp[3].set_demand(0, 2.0)
    net.run(20.0)
    s = net.stats()
    assert s[3]["ports"]["r2"]["sent"] == 0 and s[3]["ports"]["r1"]["sent"] == 40
    assert s[3]["ignored"]["unknown_hop"] == 2        # 9 is not a neighbour, 3 is itself
    assert s[3]["flows"]["0"]["hops"] == {"1": 1.0}
    p1 = s[3]["ports"]["r1"]
    assert 100 * (p1["sent"] - p1["in_flight"]) <= net.dp[0].delivered(0)[3] <= 4000


@pytest.mark.parametrize("max_queue", [512, 16])
def test_packets_wait_for_routes(max_queue):
    net = chain(loss=0.1, seed=4, params=DataParams(max_queue=max_queue))
    net.dp[1].set_routes(0, {})                       # the relay has no route yet
    net.run(30.0)
    s = net.stats()
    assert net.dp[0].delivered(0) == {}
    waiting = s[1]["flows"]["0"]
    assert waiting["queued"] == min(max_queue, 30 + s[1]["ports"]["r2"]["received"]
                                    - s[1]["ports"]["r2"]["duplicates_received"])
    assert s[1]["ports"]["r2"]["acks_sent"] > 0       # acked though not forwarded yet
    net.dp[1].set_demand(0, 0.0)
    net.dp[2].set_demand(0, 0.0)
    net.dp[1].set_routes(0, {0: 1.0})
    net.run(90.0)
    s = net.stats()
    generated = s[1]["flows"]["0"]["generated_packets"] + s[2]["flows"]["0"]["generated_packets"]
    assert generated == 60
    dropped = s[1]["flows"]["0"]["queue_dropped"]
    assert (dropped > 0) == (max_queue < 60)
    got = net.dp[0].delivered(0)
    assert sum(got.values()) == 100 * (generated - dropped)
    assert net.held_bytes() == 0
    for d in net.dp.values():
        assert d.deadline() == math.inf             # nothing left to do


def test_dead_link_gives_up_stays_bounded_then_reroutes():
    params = DataParams(max_queue=64)
    net = Net([(2, 1), (2, 3), (1, 0), (3, 0)], loss=0.0, seed=5, params=params,
              lossy={(2, 1): 1.0, (1, 2): 1.0})
    for relay in (1, 3):
        net.dp[relay].set_routes(0, {0: 1.0})
    net.dp[2].set_routes(0, {1: 1.0})
    net.dp[2].set_demand(0, 10.0)                     # 10 packets/s into a dead link
    sizes = []
    for t in (50.0, 100.0):
        net.run(t)
        p = net.stats()[2]["ports"]["r1"]
        assert p["queued"] + p["in_flight"] <= params.max_queue + params.window
        assert p["in_flight"] <= params.window and p["queued"] <= params.max_queue
        sizes.append(net.dp[2]._footprint())
    assert max(sizes) <= params.max_queue + params.window + 5   # packets, a flow, a hop
    p = net.stats()[2]["ports"]["r1"]
    assert p["acked"] == 0 and p["given_up"] + p["in_flight"] == p["sent"]
    # 32 packets per 6 tries x 1 s: about 5 given up a second
    assert 450 <= p["given_up"] <= 560
    assert 5 * p["given_up"] <= p["retransmitted"] <= 5 * (p["given_up"] + p["in_flight"])
    assert p["queue_dropped"] == 1000 - p["sent"] - p["queued"]
    assert net.dp[0].delivered(0) == {}
    queued = p["queued"]
    net.dp[2].set_routes(0, {3: 1.0})                 # switch to the working hop
    assert net.stats()[2]["ports"]["r3"]["queued"] == queued
    net.run(160.0)
    s = net.stats()
    p1, p3 = s[2]["ports"]["r1"], s[2]["ports"]["r3"]
    assert p1["sent"] == p["sent"] and p1["queued"] == 0 and p1["in_flight"] == 0
    # the packets in flight on the dead hop at the switch are given up there and rerouted
    assert p["rerouted"] == 0 and p1["rerouted"] == p["in_flight"] > 0
    assert p3["sent"] == queued + 600 + p1["rerouted"] and p3["given_up"] == 0
    assert 100 * (p3["sent"] - p3["in_flight"]) <= net.dp[0].delivered(0)[2] <= 100 * p3["sent"]


def test_hostile_input_is_counted_and_bounded():
    params = DataParams(max_queue=32)
    dp = DataPlane(0, {"a": 1, "b": 2}, params)
    dp.set_routes(5, {1: 1.0})
    rng = np.random.default_rng(6)
    mav_tx = M.MAVLink(None, srcSystem=9, srcComponent=AGENT_COMPID)
    mav_rx = M.MAVLink(None)
    dup = Data(0, 7, 5, 5, 5, b"x" * 50)

    def wire(msg):
        (m,) = mav_rx.parse_buffer(msg.to_tunnel().pack(mav_tx))
        return decode_tunnel(m)

    def bypass(cls, **kw):   # a message object no decoder would make
        o = object.__new__(cls)
        for k, v in kw.items():
            object.__setattr__(o, k, v)
        return o

    odd = [None, "junk", 42, b"\x00" * 20, bypass(DataAck, seqs=(1, "x", 2**20, -1)),
           bypass(DataAck, seqs="abc"), Data(10**9, 1, 2, 3, 4), Data(0, 1, -1, 3, 4),
           Data(0, 1, 2, 2**40, 4), bypass(Data, dest=0, source=1, hop_seq=2, seq=3,
                                           created_ms=4, body=b"y" * 500),
           bypass(Data, dest=0, source=1, hop_seq=2, seq=3, created_ms=4, body="str")]
    now = 0.0
    footprints = []
    tracemalloc.start()
    try:
        for rnd in range(4):
            for _ in range(2000):
                now += float(rng.exponential(0.01))
                port = ("a", "b", "zz")[int(rng.integers(3))]
                kind = int(rng.integers(6))
                if kind == 0:
                    msg = Data(int(rng.integers(256)), int(rng.integers(256)),
                               int(rng.integers(2**16)), int(rng.integers(2**32)),
                               int(rng.integers(2**32)), bytes(int(rng.integers(116))))
                    if rng.random() < 0.2:
                        msg = wire(msg)
                elif kind == 1:
                    msg = DataAck(tuple(int(s) for s in rng.integers(0, 2**16,
                                                                     DataAck.MAX_SEQS)))
                elif kind == 2:
                    msg = dup                     # a storm of one packet
                elif kind == 3:
                    msg = Data(5, int(rng.integers(256)), int(rng.integers(2**16)),
                               int(rng.integers(2**32)), 0, b"z")   # forwarded, back to 1
                elif kind == 4:
                    msg = odd[int(rng.integers(len(odd)))]
                else:
                    msg = Data(0, 3, int(rng.integers(2**16)), int(rng.integers(10)), 0, b"q")
                t = now if rng.random() > 0.05 else (math.nan, math.inf, -1e9, "t", None)[
                    int(rng.integers(5))]
                dp.deliver(port, msg, t)
                dp.deliver(["unhashable"], msg, now)
                if rng.random() < 0.3:
                    dp.poll(now if rng.random() > 0.05 else math.nan,
                            (UNIX0 + now, None, math.nan, "x")[int(rng.integers(4))])
                d = dp.deadline()
                assert not math.isnan(d) and d > -math.inf
            dp.set_routes(5, {1: math.nan, 2: -1.0, 99: 1.0, "x": 1.0})
            dp.set_routes(5, "junk")
            dp.set_routes(300, {1: 1.0})
            dp.set_routes(0, {1: 1.0})           # routes for a flow to itself
            dp.set_demand(0, 1.0)
            dp.set_demand(1, math.nan)
            dp.set_demand(1, -1.0)
            dp.set_demand(1, 1e12)
            dp.set_demand(-1, 1.0)
            dp.set_routes(5, {1: 1.0})
            dp.poll(now + 100.0, UNIX0)           # a jump: retransmissions given up
            now += 100.0
            footprints.append(dp._footprint())
            if rnd == 1:
                mem1 = tracemalloc.get_traced_memory()[0]
        mem3 = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    bound = (2 * (params.max_queue + params.window + SEEN_MAX + 1 + ACK_PENDING_MAX)
             + 256 * (params.max_queue + 3) + 256)
    assert max(footprints) <= bound
    assert mem3 - mem1 < 2_000_000
    s = dp.stats()
    json.dumps(s)
    for k in IGNORED_COUNTERS:
        assert s["ignored"][k] > 0, k
    a = s["ports"]["a"]
    assert a["duplicates_received"] > 400 and a["acks_unknown"] > 1000 and a["sent_back"] > 0
    assert a["in_flight"] <= params.window and a["queued"] <= params.max_queue
    assert s["delivered"]["0"]["7"]["packets"] == 1      # the storm counted once
    assert s["delivered"]["0"]["3"]["packets"] == 10     # seqs 0..9, every other copy a dup
    d = dp.deadline()
    assert d == math.inf or math.isfinite(d)


def test_identical_runs_identical_output():
    def run(seed):
        net = chain(loss=0.2, seed=seed)
        net.run(60.0)
        return json.dumps(net.stats(), sort_keys=True), net.digest.hexdigest()

    a, b = run(11), run(11)
    assert a == b
    assert run(12) != a


# -- details ------------------------------------------------------------------------------------
@pytest.mark.parametrize(("field", "value"), [
    ("bytes_per_unit", 0.0), ("bytes_per_unit", math.inf), ("body_bytes", 0),
    ("body_bytes", Data.MAX_BODY + 1), ("body_bytes", 1.5), ("ack_delay_s", -0.1),
    ("ack_delay_s", 2.0), ("rto_s", 0.0), ("max_tries", 0), ("window", 0),
    ("window", 2**15), ("max_queue", 0), ("max_queue", True),
])
def test_params_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        DataParams(**{field: value})


def test_bad_configuration_raises():
    with pytest.raises(ValueError):
        DataPlane(0, {"a": 0})            # itself as a neighbour
    with pytest.raises(ValueError):
        DataPlane(0, {"a": 1, "b": 1})    # two ports to one neighbour
    with pytest.raises(ValueError):
        DataPlane(256, {})


def test_acks_are_batched_and_duplicates_acked_again():
    dp = DataPlane(0, {"a": 1})
    for hs in range(100):
        dp.deliver("a", Data(0, 1, hs, hs, 0, b"x"), 0.0)
    assert dp.deadline() == 0.0               # MAX_SEQS accumulated: ack now
    out = dp.poll(0.0)
    assert [len(m.seqs) for _, m in out] == [DataAck.MAX_SEQS, 100 - DataAck.MAX_SEQS]
    assert [s for _, m in out for s in m.seqs] == list(range(100))
    for hs in (200, 201, 3):
        dp.deliver("a", Data(0, 1, hs, hs, 0, b"x"), 1.0)
    assert dp.poll(1.05) == [] and dp.deadline() == pytest.approx(1.1)
    assert dp.poll(1.1) == [("a", DataAck((200, 201, 3)))]
    s = dp.stats()
    assert s["ports"]["a"]["duplicates_received"] == 1 and s["ports"]["a"]["acks_sent"] == 3
    assert s["delivered"]["0"]["1"] == {"bytes": 102, "packets": 102, "duplicates": 1,
                                        "stale": 0, "mean_latency_s": None}
    assert dp.deadline() == math.inf


def test_retransmit_schedule_and_hop_seq_wrap():
    dp = DataPlane(1, {"a": 0}, DataParams(rto_s=1.0, max_tries=3))
    dp.set_routes(0, {0: 1.0})
    dp._links["a"].next_hop_seq = 65534
    for seq in range(4):
        dp.deliver("a", Data(0, 9, seq, seq, 0, b"x"), 0.0)   # from 0, only hop 0: sent back
    out = [m for _, m in dp.poll(0.0) if isinstance(m, Data)]
    assert [m.hop_seq for m in out] == [65534, 65535, 0, 1]
    assert dp.stats()["ports"]["a"]["sent_back"] == 4
    dp.deliver("a", DataAck((65535, 0, 77)), 0.5)
    times = []
    t = dp.deadline()
    while t < math.inf:
        if any(isinstance(m, Data) for _, m in dp.poll(t)):
            times.append(t)
        t = dp.deadline()
    assert times == [1.0, 2.0]
    p = dp.stats()["ports"]["a"]
    assert (p["acked"], p["acks_unknown"], p["retransmitted"], p["given_up"]) == (2, 1, 4, 2)


def test_source_schedule_stamps_and_rate_change():
    dp = DataPlane(1, {"a": 0}, DataParams(body_bytes=50))
    dp.set_routes(0, {0: 1.0})
    dp.set_demand(0, 1.0)                     # 100 B/s = 2 packets/s of 50 B
    assert dp.deadline() == -math.inf         # to apply at the first poll
    dp.poll(0.0, UNIX0)
    assert dp.deadline() == 0.5
    (_, m), = dp.poll(0.5, UNIX0 + 0.5)
    assert (m.source, m.seq, len(m.body), m.created_ms) == (1, 0, 50,
                                                            int((UNIX0 + 0.5) * 1000) % 2**32)
    dp.deliver("a", DataAck((0,)), 0.6)
    dp.set_demand(0, 2.0)                     # at 0.75: half a packet done, 4 packets/s now
    dp.poll(0.75)
    assert dp.deadline() == pytest.approx(0.875)
    out = dp.poll(2.0)                        # late poll, no clock: stamps 0
    assert [m.seq for _, m in out] == [1, 2, 3, 4, 5]
    assert {m.created_ms for _, m in out} == {0}
    dp.set_demand(0, 0.0)
    dp.poll(2.0)
    f = dp.stats()["flows"]["0"]
    assert (f["generated_packets"], f["generated_bytes"], f["demand"]) == (6, 300, 0.0)
    dp.deliver("a", DataAck(tuple(range(6))), 2.1)
    assert dp.deadline() == math.inf


def test_long_gap_generates_no_more_than_a_queue():
    dp = DataPlane(1, {"a": 0}, DataParams(max_queue=10, window=4))
    dp.set_demand(0, 1.0)
    dp.poll(0.0)
    dp.poll(1e6)                              # no route, a million seconds late
    f = dp.stats()["flows"]["0"]
    assert f["generated_packets"] == 10**6 and f["queued"] == 10
    assert f["queue_dropped"] == 10**6 - 10
    dp.set_routes(0, {0: 1.0})
    out = dp.poll(1e6)
    assert [m.seq for _, m in out] == list(range(10**6 - 10, 10**6 - 6))


def test_destination_dedup_window_and_source_restart():
    dp = DataPlane(0, {"a": 1})
    for hs, seq in enumerate([5, 3, 4, 3, 5, 9000, 6000, 2**32 - 1]):
        dp.deliver("a", Data(0, 1, hs, seq, 0, b"x"), 0.0)
    d = dp.stats()["delivered"]["0"]["1"]
    assert (d["packets"], d["duplicates"], d["stale"]) == (5, 2, 1)   # 2**32 - 1 is behind
    # the source restarts at seq 0, far behind its newest: stale until it resynchronises
    for k in range(20):
        dp.deliver("a", Data(0, 1, 100 + k, 4_000_000 + k, 0, b"x"), 0.0)
    for k in range(20):
        dp.deliver("a", Data(0, 1, 200 + k, k, 0, b"x"), 0.0)
    d = dp.stats()["delivered"]["0"]["1"]
    assert d["stale"] == 1 + 7 and d["packets"] == 5 + 20 + 13


def test_route_change_reassigns_only_queued_packets():
    dp = DataPlane(1, {"a": 0, "b": 2, "c": 3}, DataParams(window=2))
    dp.set_routes(0, {0: 1.0})
    dp.set_routes(5, {0: 1.0})
    for seq in range(5):
        dp.deliver("b", Data(0, 2, seq, seq, 0, b"x"), 0.0)
        dp.deliver("b", Data(5, 2, 10 + seq, seq, 0, b"x"), 0.0)
    dp.poll(0.0)
    a = dp.stats()["ports"]["a"]
    assert (a["in_flight"], a["queued"]) == (2, 8)
    dp.set_routes(0, {3: 1.0, 2: 1.0})       # flow 0 leaves link a, never back to 2
    s = dp.stats()["ports"]
    assert (s["a"]["queued"], s["c"]["queued"], s["b"]["queued"]) == (4, 4, 0)
    dp.set_routes(0, {3: 1.0, 2: 1.0})       # the same plan again changes nothing
    dp.set_routes(5, {})                     # flow 5 loses its route: back to waiting
    s = dp.stats()
    assert s["ports"]["a"]["queued"] == 0 and s["flows"]["5"]["queued"] == 4
    assert s["ports"]["a"]["in_flight"] == 2         # what is in flight stays


def test_packet_given_up_on_one_hop_goes_by_another():
    """A hop in a deep fade costs the flow time, not packets, when the route has another."""
    params = DataParams(max_tries=3)
    net = Net([(2, 1), (2, 3), (1, 0), (3, 0)], loss=0.0, seed=8, params=params,
              lossy={(2, 1): 1.0, (1, 2): 1.0})
    for relay in (1, 3):
        net.dp[relay].set_routes(0, {0: 1.0})
    net.dp[2].set_routes(0, {1: 0.5, 3: 0.5})
    net.dp[2].set_demand(0, 1.0)
    net.run(120.0)
    p1 = net.stats()[2]["ports"]["r1"]
    assert p1["given_up"] > 0 and p1["rerouted"] == p1["given_up"]
    generated = net.stats()[2]["flows"]["0"]["generated_bytes"]
    got = net.dp[0].delivered(0)[2]
    # all but what is still queued or in flight arrives (at most ~2 rto of traffic)
    assert generated - 1000 <= got <= generated
