"""The period clock agreed over the radio links (onboard.timesync), on its own: nodes with
clocks off by seconds and drifting, links with unequal delays in the two directions."""

from __future__ import annotations

import math

import pytest

from onboard.protocol import ClockInfo, decode_tunnel
from onboard.timesync import MAX_STRATUM, ClockParams, ClockSync


class Net:
    """Nodes on point-to-point links; node ``i``'s raw clock reads
    ``t (1 + drift_i) + offset_i`` at true time ``t``.  A message from ``a`` to ``b`` takes
    ``delay[(a, b)]`` true seconds."""

    def __init__(self, links, offsets, drifts_ppm=None, delay=None, reference=1, **kw):
        self.offsets = offsets
        self.drift = {i: 1e-6 * (drifts_ppm or {}).get(i, 0.0) for i in offsets}
        self.delay = delay or {}
        self.links = set(links)
        self.up = set(links)
        ports = {i: {} for i in offsets}
        for a, b in links:
            ports[a][f"r{b}"] = b
            ports[b][f"r{a}"] = a
        self.sync = {i: ClockSync(i, ClockParams(reference=reference, **kw), ports[i])
                     for i in offsets}
        self.queue: list[tuple[float, int, int, object]] = []
        self.t = 0.0

    def raw(self, i, t=None):
        t = self.t if t is None else t
        return t * (1.0 + self.drift[i]) + self.offsets[i]

    def shared(self, i):
        r = self.raw(i)
        return r + self.sync[i].correction(r)

    def send(self, a, b, msg):
        if (a, b) in self.up or (b, a) in self.up:
            self.queue.append((self.t + self.delay.get((a, b), 0.05), a, b, msg))

    def run(self, until, dt=0.05, may_step=True):
        while self.t < until:
            # on to the next tick or the next arrival, whichever comes first: every message
            # takes exactly its delay
            self.t = min([self.t + dt, *(q[0] for q in self.queue)])
            due = [q for q in self.queue if q[0] <= self.t]
            self.queue = [q for q in self.queue if q[0] > self.t]
            for _, a, b, msg in sorted(due, key=lambda q: q[0]):
                s, port = self.sync[b], f"r{a}"
                if msg.get_type() == "TIMESYNC":
                    reply = s.timesync(port, msg.tc1, msg.ts1, self.raw(b))
                    if reply is not None:
                        self.send(b, a, reply)
                else:
                    s.clock_announced(port, decode_tunnel(msg), self.raw(b))
            for i, s in self.sync.items():
                for port, msgs in s.requests(self.raw(i)).items():
                    for m in msgs:
                        self.send(i, int(port[1:]), m)
                s.update(self.raw(i), may_step)


def test_a_chain_follows_the_reference_to_within_the_delays_asymmetry():
    # 1 - 2 - 3 - 4, node 1 the reference; the others seconds off and drifting 50 ppm;
    # every link 0.05 s one way and 0.15 s the other
    delay = {}
    for a, b in ((1, 2), (2, 3), (3, 4)):
        delay[(a, b)], delay[(b, a)] = 0.05, 0.15
    net = Net([(1, 2), (2, 3), (3, 4)], {1: 0.0, 2: 2.0, 3: -1.7, 4: 0.9},
              {2: 50.0, 3: -50.0, 4: 50.0}, delay)
    net.run(30.0)
    assert [net.sync[i].stratum for i in (1, 2, 3, 4)] == [0, 1, 2, 3]
    assert [net.sync[i].parent for i in (2, 3, 4)] == ["r1", "r2", "r3"]
    # each hop's error is half the asymmetry (0.05 s), in the same direction on this chain
    for i, hops in ((2, 1), (3, 2), (4, 3)):
        assert abs(net.shared(i) - net.shared(1)) <= 0.05 * hops + 0.01, i
        assert net.sync[i].counters["clock_steps"] == 1   # the first sample's, then slews
    # ten minutes on: 50 ppm is 30 ms of drift, followed
    net.run(630.0)
    for i, hops in ((2, 1), (3, 2), (4, 3)):
        assert abs(net.shared(i) - net.shared(1)) <= 0.05 * hops + 0.01, i
        assert net.sync[i].counters["clock_steps"] == 1


def test_symmetric_links_agree_to_milliseconds():
    net = Net([(1, 2), (2, 3), (1, 3)], {1: 0.0, 2: -2.0, 3: 2.0}, {2: 50.0, 3: -50.0})
    net.run(120.0)
    assert net.sync[3].parent == "r1" and net.sync[3].stratum == 1
    for i in (2, 3):
        assert abs(net.shared(i) - net.shared(1)) < 0.002


def test_the_shared_clock_never_runs_back_while_slewing():
    net = Net([(1, 2)], {1: 0.0, 2: 0.0}, {2: 400.0})
    net.run(10.0)
    last, worst = -math.inf, math.inf
    for _ in range(4000):
        net.run(net.t + 0.05)
        s = net.shared(2)
        worst = min(worst, s - last)
        last = s
    assert worst > 0.0
    assert abs(net.shared(2) - net.shared(1)) < 0.01


def test_a_step_waits_for_the_caller():
    net = Net([(1, 2)], {1: 0.0, 2: 1.5})
    net.run(10.0, may_step=False)
    s = net.sync[2]
    assert s.step_wanted and s.counters["clock_steps"] == 0
    assert s.error(net.raw(2)) == pytest.approx(-1.5, abs=0.01)
    net.run(12.0)
    assert not s.step_wanted and s.counters["clock_steps"] == 1
    assert abs(net.shared(2) - net.shared(1)) < 0.01


def test_a_lost_parent_leaves_the_clock_free_running_not_following_a_loop():
    net = Net([(1, 2), (2, 3), (3, 4), (4, 2)], {1: 0.0, 2: 1.0, 3: -1.0, 4: 0.5})
    net.run(30.0)
    assert [net.sync[i].stratum for i in (2, 3, 4)] == [1, 2, 2]
    held = {i: net.shared(i) - net.shared(1) for i in (2, 3, 4)}
    net.up.discard((1, 2))   # the reference's only link
    net.run(120.0)
    for i in (2, 3, 4):
        # the loop 2-3-4 counted up to unsynchronised, and the correction stayed
        assert net.sync[i].stratum == MAX_STRATUM and net.sync[i].parent is None
        assert abs(net.shared(i) - net.shared(1) - held[i]) < 0.01, i
    net.up.add((1, 2))
    net.run(160.0)
    assert [net.sync[i].stratum for i in (2, 3, 4)] == [1, 2, 2]


def test_replies_that_were_not_asked_for_are_refused():
    s = ClockSync(2, ClockParams(reference=1), {"r1": 1})
    assert s.timesync("r1", 123_000_000_000, 42, 100.0) is None   # no such request
    reqs = s.requests(100.0)
    ts, clock = reqs["r1"]
    assert ts.tc1 == 0 and ts.ts1 == 100_000_000_000
    assert decode_tunnel(clock) == ClockInfo(MAX_STRATUM, 1)
    assert s.timesync("r1", 10**18, ts.ts1, 100.0 + 6.0) is None   # 6 s late: stale
    assert s.counters["timesync_refused"] == 2 and s.counters["timesync_samples"] == 0
    # a request is answered with the shared time, the ts1 echoed
    reply = s.timesync("r1", 0, 777, 200.0)
    assert reply.tc1 == 200_000_000_000 and reply.ts1 == 777


def test_params_are_checked():
    with pytest.raises(ValueError, match="slew"):
        ClockParams(reference=1, slew=1.0)
    with pytest.raises(ValueError, match="node id"):
        ClockParams(reference=300)
    with pytest.raises(ValueError, match="interval_s"):
        ClockParams(reference=1, interval_s=0.0)
    # no reference: no exchange at all
    s = ClockSync(2, ClockParams(), {"r1": 1})
    assert s.synced and s.deadline() == math.inf and s.requests(5.0) == {}


def test_a_spell_of_long_delays_one_way_moves_the_clock_little_and_steps_it_never():
    # a loaded computer or a radio queue: for 20 s the replies take 1.2 s instead of 0.05 s
    # (theta's error then 0.6 s): the filter keeps the fast exchanges, and what it cannot keep
    # is within the samples' uncertainty, so slewed, not stepped
    net = Net([(1, 2)], {1: 0.0, 2: 1.0})
    net.run(30.0)
    assert net.sync[2].counters["clock_steps"] == 1
    net.delay[(1, 2)] = 1.2
    worst = 0.0
    while net.t < 50.0:
        net.run(net.t + 0.5)
        worst = max(worst, abs(net.shared(2) - net.shared(1)))
    net.delay[(1, 2)] = 0.05
    while net.t < 100.0:
        net.run(net.t + 0.5)
        worst = max(worst, abs(net.shared(2) - net.shared(1)))
    assert net.sync[2].counters["clock_steps"] == 1
    assert worst < 0.1, worst
    assert abs(net.shared(2) - net.shared(1)) < 0.01
