"""Moves: the simulated vehicle's GUIDED moves against real ArduCopter's, and the agent's
dwells, which measure only once the vehicle has arrived (issue 13, item 6).

The table is real ArduCopter 4.7 SITL's (speed-up 1, from a 20 m hover, default WPNAV_SPEED
1000 cm/s, WPNAV_ACCEL 250 cm/s/s, PSC_JERK_XY 5, PSC_POSXY_P 1, PSC_VELXY_P 2, GUID_OPTIONS
0; altitude held within 2 cm).  The simulated vehicle flies each move from a hover, driven
only by MAVLink, and its true state is sampled at every physics tick.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import (
    ARRIVAL_SPEED_MPS,
    ARRIVAL_TOLERANCE_M,
    Agent,
    AlgorithmParams,
    PeriodTiming,
)
from onboard.rssi import LinkGains
from onboard.spsa import StepSchedule
from sitl.scenario import line_scenario, parse_scenario
from tests.test_agent import START, _announce, _team
from tests.test_vehicle import POS_MASK, Gcs, ready_vehicle

M = mavlink2
#: move (m) -> (time to within 0.5 m, time to settled: within 0.5 m and below 0.3 m/s (s),
#: peak speed (m/s), overshoot (m)), real ArduCopter 4.7 SITL
REAL = {5: (2.90, 3.74, 2.52, 0.23), 10: (4.11, 5.07, 3.76, 0.32), 14: (4.85, 5.82, 4.49, 0.43),
        20: (5.81, 7.77, 5.45, 0.55), 27: (6.76, 9.00, 6.43, 0.64), 50: (9.37, 12.21, 8.50, 0.80)}
TOLERANCE = 0.10
TICK = 0.02   # the vehicle's physics step (50 Hz)
ALT = 20.0


def _hover(params: dict[str, float] | None = None) -> tuple[object, Gcs]:
    v, g = ready_vehicle(params=params or {})
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, ALT) == M.MAV_RESULT_ACCEPTED
    g.run_until(lambda: v.position_ned[2] < -(ALT - 0.05), 40)
    g.run_for(10.0)
    return v, g


def _fly(v, g: Gcs, d: float, watch_s: float = 25.0) -> dict[str, float]:
    """Fly ``d`` metres north from a hover; times from the setpoint, from the true state."""
    n0, e0, _ = v.position_ned
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_MASK,
                                                     n0 + d, e0, -ALT, 0, 0, 0, 0, 0, 0, 0,
                                                     0))
    t0 = g.t
    t_in = t_first_settled = None
    last_unsettled = 0.0
    peak = over = alt_err = 0.0
    while g.t - t0 < watch_s - 1e-9:
        g.run_for(TICK)
        t = g.t - t0
        n, e, down = v.position_ned
        vn, ve, _ = v.velocity_ned
        dist, speed = math.hypot(n0 + d - n, e0 - e), math.hypot(vn, ve)
        peak, over = max(peak, speed), max(over, n - (n0 + d))
        alt_err = max(alt_err, abs(down + ALT))
        if t_in is None and dist < 0.5:
            t_in = t
        settled = dist < 0.5 and speed < 0.3
        if settled and t_first_settled is None:
            t_first_settled = t
        if not settled:
            last_unsettled = t
    # settled for good: from the tick after the last one that was not
    return {"within": t_in, "settled": last_unsettled + TICK, "first_settled": t_first_settled,
            "peak": peak, "overshoot": over, "alt_err": alt_err}


@pytest.fixture(scope="module")
def flown() -> dict[int, dict[str, float]]:
    v, g = _hover()
    return {d: _fly(v, g, d) for d in REAL}


@pytest.mark.parametrize("d", list(REAL))
def test_a_guided_move_takes_real_arducopters_time(flown, d):
    got, (within, settled, peak, overshoot) = flown[d], REAL[d]
    assert got["within"] == pytest.approx(within, rel=TOLERANCE)
    assert got["settled"] == pytest.approx(settled, rel=TOLERANCE)
    # once settled it stays so: the first settled tick is the last one's
    assert got["first_settled"] == pytest.approx(got["settled"], abs=TICK + 1e-9)
    assert got["peak"] == pytest.approx(peak, rel=TOLERANCE)
    # the overshoot is what sets the settling (it is modelled, not fitted row by row): within
    # 20% of real ArduCopter's, and past the 0.5 m window from 20 m on, as there
    assert got["overshoot"] == pytest.approx(overshoot, rel=0.20)
    assert (got["overshoot"] > 0.5) == (overshoot > 0.5)
    assert got["alt_err"] < 0.02


def test_wpnav_speed_set_by_param_set_changes_the_50m_move():
    v, g = _hover()
    n = len(g.log)
    g.send(g.tx.param_set_encode(1, 1, b"WPNAV_SPEED", 500.0, M.MAV_PARAM_TYPE_REAL32))
    assert next(m.param_value for _, _, m in g.log[n:] if m.get_type() == "PARAM_VALUE"
                and m.param_id == "WPNAV_SPEED") == 500.0
    slow = _fly(v, g, 50.0, watch_s=30.0)
    # cruises at WPNAV_SPEED (the tracking lag overshoots it by a few per cent)
    assert slow["peak"] == pytest.approx(5.0, rel=0.05)
    assert slow["within"] > REAL[50][0] * 1.2
    # and back: the shaping is read from the parameters at every step
    g.send(g.tx.param_set_encode(1, 1, b"WPNAV_SPEED", 1000.0, M.MAV_PARAM_TYPE_REAL32))
    fast = _fly(v, g, 50.0)
    assert fast["peak"] == pytest.approx(REAL[50][2], rel=TOLERANCE)


def test_the_shaping_follows_psc_jerk_xy():
    # a softer jerk limit lengthens the move: the model is ArduPilot's shaping, not a table
    v, g = _hover({"PSC_JERK_XY": 2.0})
    soft = _fly(v, g, 14.0)
    assert soft["within"] > REAL[14][0] * 1.15


# ---------------------------------------------------------------------------------------------
# the agent: a dwell's settling starts on arrival
def _param_set(sim, vid: int, name: str, value: float):
    """A PARAM_SET to vehicle ``vid`` as a ground station on SERIAL0 would send it."""
    mav = M.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(now: float) -> None:
        v = sim.vehicles[vid]
        v.receive_bytes(0, mav.param_set_encode(v.sysid, 1, name.encode(), value,
                                                M.MAV_PARAM_TYPE_REAL32).pack(mav), now)
    return send


class _Spy:
    """When each agent's links were reset and which readings went to their filters."""

    def __init__(self, monkeypatch, agents: dict[int, Agent]) -> None:
        self.agents = agents
        self.resets: list[tuple[int, float, bool, float, float | None]] = []
        self.filtered: list[tuple[int, float]] = []
        reset, feed = LinkGains.reset, LinkGains.feed
        spy = self

        def on_reset(link, t):
            a = spy._owner(link)
            ok, d, v = a._arrived(t)
            spy.resets.append((a.cfg.id, t, ok, d, v))
            reset(link, t)

        def on_feed(link, msg, t, filtering=True, hovering=False):
            if filtering:
                spy.filtered.append((spy._owner(link).cfg.id, t))
            return feed(link, msg, t, filtering, hovering)

        monkeypatch.setattr(LinkGains, "reset", on_reset)
        monkeypatch.setattr(LinkGains, "feed", on_feed)

    def _owner(self, link) -> Agent:
        return next(a for a in self.agents.values() if any(lk is link for lk in
                                                            a.links.values()))


def _dwell_starts(a: Agent, periods: int, kind: str) -> list[tuple[float, float]]:
    P = a.cfg.timing.period_s
    return [(START + k * P + s, START + k * P + e) for k in range(periods)
            for n, s, e in a.cfg.timing.phases() if n == kind]


def _finite(r) -> bool:
    vals = [*r.x, *r.u1, *r.u2, *r.new_x,
            *(v for lk in r.links.values() for v in lk.values() if v is not None)]
    return all(math.isfinite(v) for v in vals)


def test_a_slow_move_settles_from_its_arrival_not_from_the_dwell_start(monkeypatch):
    # Vehicle 2 at WPNAV_SPEED 250 cm/s takes ~7 s for its 14 m move2 (the phase is 5 s): its
    # dwell2 settles from its arrival, 2-3 s into the dwell, and no reading before it is
    # filtered; the others' moves arrive within about a second of the dwell's start.  (5 s
    # moves: the default before it was raised to fit ArduCopter's 6 s for this move.)
    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc, timing=PeriodTiming(move_s=5.0))
    spy = _Spy(monkeypatch, agents)
    sim.at(START - 3.0, _param_set(sim, 2, "WPNAV_SPEED", 250.0))
    _announce(sim, agents, [np.array([150.0, 10.0])] * 3)
    periods = 3
    sim.run_until(START + periods * agents[1].cfg.timing.period_s + 1.0)
    slow = agents[2]
    for start, end in _dwell_starts(slow, periods, "dwell2"):
        got = [r for r in spy.resets if r[0] == 2 and start - 1e-6 <= r[1] < end]
        assert len(got) == len(slow.links)      # each link reset once, all at one time
        assert len({r[1] for r in got}) == 1
        _, t, ok, d, v = got[0]
        assert 1.5 < t - start < slow.cfg.timing.dwell_s - slow.cfg.filter.settle_s - 1.0
        assert ok and d <= ARRIVAL_TOLERANCE_M and v < ARRIVAL_SPEED_MPS
        assert not [f for f in spy.filtered if f[0] == 2 and start <= f[1] < t]
        assert [f for f in spy.filtered if f[0] == 2 and t <= f[1] < end]
    assert slow.counters["moves_slow"] >= periods and slow.counters["moves_late"] == 0
    for a in agents.values():
        assert len(a.records) == periods
        assert all(r.late == [] and _finite(r) for r in a.records)
        # every reset of every agent came with the vehicle arrived
        assert all(ok for vid, _, ok, _, _ in spy.resets if vid == a.cfg.id)
        for start, end in _dwell_starts(a, periods, "dwell1"):
            # the 7 m move1 always arrives in its 5 s: its dwell settles from its start
            assert {round(t, 6) for vid, t, *_ in spy.resets if vid == a.cfg.id
                    and start - 1e-6 <= t < end} == {round(start, 6)}


def _stretched_pair(timing: PeriodTiming | None = None):
    # No events; the printed penalty pulls the pair together, so each robot's connectivity
    # step u2 is non-zero whenever it has an estimate (test_agent's stretched pair).
    sc = parse_scenario({"seed": 4, "vehicles": [{"position": [0, 0]}, {"position": [150, 0]}],
                         "workspace": {"polygon": [[-100, -100], [300, -100], [300, 100],
                                                   [-100, 100]]}})
    alg = AlgorithmParams(kappa_1=20.0, penalty="printed", gamma=StepSchedule("constant", 0.5),
                          eps=StepSchedule("constant", 5.0))
    return _team(sc, alg, timing)


def test_a_move_too_slow_drops_its_measurement_and_logs_it():
    # Vehicle 2 at WPNAV_SPEED 100 cm/s cannot reach its dwells' setpoints in time: each
    # dwell's measurement is dropped ("move late"), the pair gives no estimate, so the robot
    # takes no connectivity step, without NaN; vehicle 1's moves are on time and it steps.
    sim, agents = _stretched_pair()
    sim.at(START - 3.0, _param_set(sim, 2, "WPNAV_SPEED", 100.0))
    periods = 3
    sim.run_until(START + periods * agents[1].cfg.timing.period_s + 1.0)
    slow, fine = agents[2], agents[1]
    late = [e for e in slow.events if e[1] == "move late"]
    assert late and slow.counters["moves_late"] == len(late)
    assert all("gives no estimate" in e[2] for e in late)
    assert len(slow.records) == periods
    for r in slow.records:
        assert r.late == [1]
        assert r.u2 == [0.0, 0.0] and _finite(r)
        np.testing.assert_allclose(r.new_x, r.x, atol=1e-3)   # no event, no estimate: holds
    assert fine.counters["moves_late"] == 0
    assert all(r.late == [] and _finite(r) and np.linalg.norm(r.u2) > 0 for r in fine.records)


def test_a_late_pair_leaves_the_update_to_the_other_pairs(monkeypatch):
    # Two pairs; vehicle 2 is slowed (WPNAV_SPEED 100) for its second pair's moves only: that
    # pair is dropped and the update is the first pair's estimate alone, not a mean with zero.
    timing = PeriodTiming(pairs=2)
    sim, agents = _stretched_pair(timing)
    P = timing.period_s
    phases = {n: (s, e) for n, s, e in timing.phases()}
    seen: list = []
    orig = Agent._pair_estimate

    def spy(self, h2, log_links):
        orig(self, h2, log_links)
        seen.append((self.cfg.id, self.period, self.pairs.u2s[-1].copy()))

    monkeypatch.setattr(Agent, "_pair_estimate", spy)
    periods = 2
    for k in range(periods):
        sim.at(START + k * P + phases["move1#2"][0], _param_set(sim, 2, "WPNAV_SPEED", 100.0))
        sim.at(START + k * P + phases["dwell2#2"][1], _param_set(sim, 2, "WPNAV_SPEED", 1000.0))
    sim.run_until(START + periods * P + 1.0)
    slow = agents[2]
    assert len(slow.records) == periods
    for r in slow.records:
        assert r.late == [2]
        got = [u for vid, k, u in seen if vid == 2 and k == r.k]
        assert len(got) == 1 and np.linalg.norm(got[0]) > 0
        np.testing.assert_allclose(r.u2, got[0])
        assert r.links and _finite(r)
    assert all(r.late == [] for r in agents[1].records)
