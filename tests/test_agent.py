"""The onboard agent on the fast simulator: bring-up, periods, Floodmin, safety, failsafes."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent import AUTOPILOT, Agent, AgentConfig, AlgorithmParams, PeriodTiming
from onboard.geo import Geodetic
from onboard.spsa import StepSchedule
from sitl.fastsim import FastSim
from sitl.scenario import line_scenario, parse_scenario

M = mavlink2
START = 40.0   # virtual seconds after which periods begin


def _team(sc, alg=None, timing=None, fixed_ids=(), **kw):
    agents = {}

    def factory(spec, radios, tlogs, epoch):
        cfg = AgentConfig(id=spec.id, sysid=spec.sysid, origin=sc.origin, radios=radios,
                          start=spec.position, workspace=sc.workspace,
                          mission_start_unix=epoch + START, seed=spec.id,
                          algorithm=alg or AlgorithmParams(), timing=timing or PeriodTiming(),
                          takeoff=not spec.fixed, fixed=spec.id in fixed_ids, **kw)
        agents[spec.id] = Agent(cfg, epoch_s=epoch)
        return agents[spec.id]

    sim = FastSim(sc, companion=factory)
    return sim, agents


def _announce(sim, agents, events):
    P = next(iter(agents.values())).cfg.timing.period_s
    for k, z in enumerate(events):
        sim.at(START + k * P - 1.0,
               lambda now, k=k, z=z: [a.set_event(k, z) for a in agents.values()])
    return P


def test_team_brings_up_runs_periods_and_only_the_closest_covers():
    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc)
    events = [np.array([150.0, 10.0])] * 6
    P = _announce(sim, agents, events)
    sim.run_until(START + 5 * P + 1.0)
    for a in agents.values():
        assert [e[1] for e in a.events][:3] == ["autopilot heartbeat", "armed",
                                                "state bringup -> to_start"]
        assert a.state == "period" and len(a.records) == 5
        for r in a.records:
            assert r.floodmin_complete and r.i_star == 3   # vehicle 3 is nearest (80 m east)
            assert np.linalg.norm(np.subtract(r.new_x, r.x)) <= a.cfg.max_step_m + 1e-6
    far = agents[3]
    assert all(np.linalg.norm(r.u1) > 0 for r in far.records)
    assert all(np.linalg.norm(r.u1) == 0 for r in agents[1].records + agents[2].records)
    # It moved towards the event.
    assert far.x[0] > 80.0 + 10.0
    # The vehicle followed its setpoints (the true position is near the iterate).
    v = sim.vehicles[3]
    assert np.linalg.norm(sim.positions()[2, :2] - far._setpoint) < 3.0
    assert v.mode_name == "GUIDED"


def test_printed_penalty_pulls_a_stretched_pair_together():
    # No events: only the connectivity term acts.  With (13) as printed every neighbour pulls,
    # so a pair 150 m apart closes in (the direction test of (16)-(18) on the real pipeline).
    sc = parse_scenario({"seed": 4, "vehicles": [{"position": [0, 0]}, {"position": [150, 0]}],
                         "workspace": {"polygon": [[-100, -100], [300, -100], [300, 100],
                                                   [-100, 100]]}})
    alg = AlgorithmParams(kappa_1=20.0, penalty="printed",
                          gamma=StepSchedule("constant", 0.5),
                          eps=StepSchedule("constant", 5.0))
    sim, agents = _team(sc, alg)
    P = agents[1].cfg.timing.period_s
    sim.run_until(START + 8 * P + 1.0)
    d0 = 150.0
    d = float(np.linalg.norm(agents[1].x - agents[2].x))
    assert len(agents[1].records) == 8
    assert d < d0 - 15.0


def test_two_perturbation_pairs_average_their_estimates():
    # The same stretched pair with two perturbation pairs per period: four dwells, two Deltas,
    # and the update is the mean of the two pairs' estimates of (16)-(18).
    timing = PeriodTiming(pairs=2)
    assert timing.period_s == 2.0 + 5 * 6.5 + 4 * 6.0
    assert [n for n, _, _ in timing.phases()] == [
        "flood", "move1", "dwell1", "move2", "dwell2", "move1#2", "dwell1#2", "move2#2",
        "dwell2#2", "move3"]
    with pytest.raises(ValueError):
        PeriodTiming(pairs=0)
    sc = parse_scenario({"seed": 4, "vehicles": [{"position": [0, 0]}, {"position": [150, 0]}],
                         "workspace": {"polygon": [[-100, -100], [300, -100], [300, 100],
                                                   [-100, 100]]}})
    alg = AlgorithmParams(kappa_1=20.0, penalty="printed", gamma=StepSchedule("constant", 0.5),
                          eps=StepSchedule("constant", 5.0))
    sim, agents = _team(sc, alg, timing)
    seen: list = []
    orig = Agent._pair_estimate

    def spy(self, h2, log_links):
        orig(self, h2, log_links)
        seen.append((self.cfg.id, self.period, self.pairs.delta.copy(), self.pairs.u2s[-1].copy()))

    Agent._pair_estimate = spy
    try:
        sim.run_until(START + 5 * timing.period_s + 1.0)
    finally:
        Agent._pair_estimate = orig
    a = agents[1]
    assert len(a.records) == 5
    for r in a.records:
        pairs = [(d, u) for vid, k, d, u in seen if vid == 1 and k == r.k]
        assert len(pairs) == 2
        np.testing.assert_allclose(r.u2, (pairs[0][1] + pairs[1][1]) / 2)
        # each estimate is (16)-(18) for its own Delta: its sign pattern follows 1/Delta
        for d, u in pairs:
            assert np.all((u == 0) | (np.sign(u) == np.sign(u[0] / d[0]) * np.sign(1 / d)))
    # the pair still closes in
    assert float(np.linalg.norm(agents[1].x - agents[2].x)) < 150.0 - 10.0


def test_a_fixed_base_station_relays_floodmin_and_never_moves():
    # A base station's agent (no autopilot, on its own clock) runs the periods: its
    # neighbours' Floodmin completes, it is never i*, and it sends no setpoints.
    sc = parse_scenario({"seed": 5, "vehicles": [
        {"position": [0, 0], "fixed": True, "altitude": 3.0}, {"position": [40, 0]},
        {"position": [80, 0]}]})
    sim, agents = _team(sc, fixed_ids={1})
    events = [np.array([200.0, 0.0])] * 4
    P = _announce(sim, agents, events)
    sim.run_until(START + 4 * P + 1.0)
    base = agents[1]
    assert base.state == "period" and len(base.records) == 4
    assert base.counters["setpoints"] == 0 and base.counters["floodmin_sent"] >= 12
    assert all(r.new_x == [0.0, 0.0] and r.i_star == 3 for r in base.records)
    for vid in (2, 3):
        assert all(r.floodmin_complete and r.i_star == 3 for r in agents[vid].records)
    assert all(np.linalg.norm(r.u1) > 0 for r in agents[3].records)
    with pytest.raises(ValueError, match="start"):
        Agent(AgentConfig(id=9, sysid=9, origin=sc.origin, radios={}, fixed=True))


def test_floodmin_copies_survive_a_lost_message():
    """Each round's message goes twice; a loss of one copy no longer spoils the period."""
    from onboard.protocol import Floodmin

    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc, alg=AlgorithmParams(floodmin_copies=2))
    P = _announce(sim, agents, [np.array([150.0, 10.0])] * 5)
    # the middle agent drops the first copy of every round from vehicle 3
    mid = agents[2]
    orig = mid._tunnel
    seen: set[tuple[int, int]] = set()

    def lossy(m, now, port):
        if m.get_type() == "TUNNEL" and m.payload_type == Floodmin.TYPE and \
                m.get_srcSystem() == 3:
            p = Floodmin.unpack(bytes(m.payload[:m.payload_length]))
            if (p.period, p.round) not in seen:
                seen.add((p.period, p.round))
                return
        orig(m, now, port)

    mid._tunnel = lossy
    sim.run_until(START + 4 * P + 1.0)
    assert len(seen) >= 12
    for a in agents.values():
        # 2 copies x 3 rounds per period, and 4 of period 4's 6 in its first second
        assert a.counters["floodmin_sent"] == 2 * 3 * len(a.records) + 4
        assert all(r.floodmin_complete and r.i_star == 3 for r in a.records)


@pytest.mark.parametrize("diameter", [2, None])
def test_a_spare_round_makes_up_for_a_lost_floodmin_message(diameter):
    """A chain of 3 (2 hops), 3 rounds, one copy; the middle agent never hears vehicle 3's
    round 1.  Its later round carries the same knowledge, with the reach that says so: with
    the diameter configured (2) every period completes; with the default (reach = rounds)
    the chain's ends cannot certify 3 hops and vehicle 3 takes no coverage step."""
    from onboard.protocol import Floodmin

    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc, alg=AlgorithmParams(floodmin_copies=1,
                                                floodmin_diameter=diameter))
    P = _announce(sim, agents, [np.array([150.0, 10.0])] * 5)
    mid = agents[2]
    orig = mid._tunnel
    dropped: set[int] = set()

    def lossy(m, now, port):
        if m.get_type() == "TUNNEL" and m.payload_type == Floodmin.TYPE and \
                m.get_srcSystem() == 3:
            p = Floodmin.unpack(bytes(m.payload[:m.payload_length]))
            if p.round == 1:
                dropped.add(p.period)
                return
        orig(m, now, port)

    mid._tunnel = lossy
    sim.run_until(START + 4 * P + 1.0)
    assert len(dropped) >= 4
    for vid, a in agents.items():
        assert len(a.records) == 4
        if diameter == 2 or vid == 2:
            assert all(r.floodmin_complete and r.i_star == 3 for r in a.records), vid
        else:
            # the ends heard the middle's reach 1 in the last round: 2 hops certified, not 3
            assert not any(r.floodmin_complete for r in a.records), vid
            assert all(np.linalg.norm(r.u1) == 0 for r in a.records)
    if diameter == 2:
        assert all(np.linalg.norm(r.u1) > 0 for r in agents[3].records)


def _deaf_to_floodmin(agent: Agent) -> None:
    """``agent`` hears no Floodmin message from now on (its neighbours hear it)."""
    from onboard.protocol import Floodmin

    orig = agent._tunnel

    def deaf(m, now, port):
        if m.get_type() == "TUNNEL" and m.payload_type == Floodmin.TYPE:
            return
        orig(m, now, port)

    agent._tunnel = deaf


def test_floodmin_ids_certify_what_reach_cannot():
    """The chain of 3 with vehicle 1 deaf to Floodmin, as above, but the agents know the
    team: the middle agent has folded in 1's, 3's and its own values, so it and vehicle 3
    (which hears the middle's ids) complete every period, where the reach rule certified
    neither the middle nor, without a diameter, vehicle 3; vehicle 1, which heard nobody,
    still never completes.  And a spare round is not needed: the ids lost in round 1 arrive in
    round 2."""

    sc = line_scenario(3, spacing_m=40.0, seed=2)
    team = (1, 2, 3)
    sim, agents = _team(sc, alg=AlgorithmParams(floodmin_copies=1, floodmin_team=team,
                                                floodmin_lost_periods=0))
    P = _announce(sim, agents, [np.array([150.0, 10.0])] * 4)
    end = agents[1]
    _deaf_to_floodmin(end)
    sim.run_until(START + 3 * P + 1.0)
    assert len(end.records) == 3
    assert not any(r.floodmin_complete for r in end.records)
    for vid in (2, 3):
        assert all(r.floodmin_complete and r.i_star == 3 for r in agents[vid].records), vid
    assert all(np.linalg.norm(r.u1) > 0 for r in agents[3].records)


def test_a_robot_gone_silent_is_presumed_lost_and_the_rest_go_on():
    """A chain of 3; from period 1 on, vehicle 3's companion is gone (nothing it sends
    arrives; its radio still reports).  Its neighbour logs it silent; after
    floodmin_lost_periods = 2 periods without its id the others presume it lost and complete
    Floodmin again (vehicle 2 now serves the event), and when it speaks again it is awaited
    again."""
    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc, alg=AlgorithmParams(floodmin_copies=1, floodmin_team=(2, 3)))
    P = _announce(sim, agents, [np.array([150.0, 10.0])] * 9)
    mid = agents[2]
    gone = {"on": False}
    for a in (agents[1], mid):
        orig = a._radio

        def muted(port, m, now, orig=orig, a=a):
            if gone["on"] and m.get_srcSystem() == 3 and m.get_type() not in (
                    "RADIO_STATUS", "RADIO"):
                return
            orig(port, m, now)

        a._radio = muted
    sim.run_until(START + P)                    # period 0 runs with everyone
    gone["on"] = True
    sim.run_until(START + 6 * P + 1.0)
    kinds = [e[1] for e in mid.events]
    assert "neighbour silent" in kinds and mid.counters["neighbour_silent"] == 1
    assert 3 in mid.presumed_lost and 3 in agents[1].presumed_lost
    recs = {r.k: r for r in mid.records}
    # period 1 waits for vehicle 3 (incomplete); in period 2, the second without its id, it
    # is presumed lost
    assert not recs[1].floodmin_complete
    assert all(recs[k].floodmin_complete and recs[k].i_star == 2 for k in (2, 3, 4, 5))
    assert np.linalg.norm(recs[4].u1) > 0      # vehicle 2 now serves the event
    gone["on"] = False
    sim.run_until(START + 9 * P + 1.0)
    assert "robot back" in [e[1] for e in mid.events] and not mid.presumed_lost
    assert recs[0].i_star == 3 and {r.k: r for r in mid.records}[8].i_star == 3


def test_floodmin_team_must_be_ids():
    assert AlgorithmParams(floodmin_team=(3, 2, 3)).floodmin_team == (2, 3)
    for team in ((), (0, 2), (2, 256)):
        with pytest.raises(ValueError, match="floodmin_team"):
            AlgorithmParams(floodmin_team=team)


def test_floodmin_diameter_must_fit_the_rounds():
    assert AlgorithmParams(floodmin_rounds=4, floodmin_diameter=4).floodmin_diameter == 4
    for d in (0, 5):
        with pytest.raises(ValueError, match="floodmin_diameter"):
            AlgorithmParams(floodmin_rounds=4, floodmin_diameter=d)


def test_floodmin_reach_never_certifies_what_was_not_heard():
    """Reach is 1 + the least reach among the neighbours: a neighbour that only ever sent
    reach 0 (it heard nobody) caps this agent at 1 hop, whatever else arrives."""

    sc = line_scenario(3, spacing_m=40.0, seed=2)
    sim, agents = _team(sc, alg=AlgorithmParams(floodmin_copies=1, floodmin_diameter=2))
    P = _announce(sim, agents, [np.array([150.0, 10.0])] * 4)
    # vehicle 1 hears nothing from the middle: its messages all say reach 0
    end = agents[1]
    _deaf_to_floodmin(end)
    sim.run_until(START + 3 * P + 1.0)
    assert not any(r.floodmin_complete for r in end.records)
    # the middle agent's reach: 1 + min(reach of 1 = 0, reach of 3) = 1 < 2
    assert not any(r.floodmin_complete for r in agents[2].records)
    # vehicle 3 hears the middle's reach 1 at most: 2 hops, which is the diameter
    assert all(r.floodmin_complete and r.i_star == 3 for r in agents[3].records)


def test_pilot_taking_over_stops_setpoints_until_guided_again():
    sc = line_scenario(2, spacing_m=30.0, seed=1)
    sim, agents = _team(sc)
    P = _announce(sim, agents, [np.array([10.0, 0.0])] * 4)
    sim.run_until(START + P)
    a, v = agents[1], sim.vehicles[1]
    gcs = M.MAVLink(None, 255, 190)
    v.receive_bytes(0, M.MAVLink_set_mode_message(1, 1, 5).pack(gcs), sim.now)   # LOITER
    sim.run_until(sim.now + 3.0)
    assert a.state == "pilot" and v.mode_name == "LOITER"
    n = a.counters["setpoints"]
    sim.run_until(sim.now + 20.0)
    assert a.counters["setpoints"] == n            # nothing sent while the pilot has it
    v.receive_bytes(0, M.MAVLink_set_mode_message(1, 1, 4).pack(gcs), sim.now)   # GUIDED
    sim.run_until(sim.now + P + 2.0)
    assert a.state in ("ready", "period") and a.counters["setpoints"] > n
    kinds = [e[1] for e in a.events]
    assert "state period -> pilot" in kinds and "state pilot -> ready" in kinds


def _hb(sysid=1, mode=4, armed=True):
    mav = M.MAVLink(None, sysid, 1)
    return M.MAVLink_heartbeat_message(2, 3, 217 if armed else 89, mode, 4, 3).pack(mav)


def test_heartbeat_loss_stops_commanding():
    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={},
                      heartbeat_timeout_s=3.0)
    a = Agent(cfg)
    a.state, a.x, a._setpoint, a._next_setpoint = "ready", np.zeros(2), np.zeros(2), 0.0
    a.deliver(AUTOPILOT, _hb(), 0.0)
    out = a.run(1.0)
    assert AUTOPILOT in out   # the setpoint is re-sent while the autopilot is there
    a.run(4.5)
    assert a.state == "no_autopilot"
    assert not any(m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
                   for m in M.MAVLink(None).parse_buffer(a.run(7.0).get(AUTOPILOT, b"")) or [])
    a.deliver(AUTOPILOT, _hb(), 8.0)
    a.run(8.0)
    assert a.state == "ready"


def _radio_status(remrssi, remnoise=20):
    mav = M.MAVLink(None, 51, 68)
    return M.MAVLink_radio_status_message(120, remrssi, 100, 20, remnoise, 0, 0).pack(mav)


def test_link_loss_retreats_to_the_last_good_position_and_holds():
    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r": 2},
                      link_timeout_s=10.0, max_step_m=50.0)
    a = Agent(cfg)
    a.state, a.x, a._setpoint = "ready", np.array([0.0, 0.0]), np.array([0.0, 0.0])
    a.deliver(AUTOPILOT, _hb(), 0.0)
    a.position = np.array([5.0, 5.0])
    a.deliver("r", _radio_status(100), 0.5)          # good link here
    a.position = np.array([30.0, 5.0])
    for t in np.arange(1.0, 14.0, 1.0):
        a.deliver(AUTOPILOT, _hb(), t)
        a.deliver("r", _radio_status(0, 0), t)       # far radio unheard from now on
        a.run(t)
    assert a.state == "link_lost"
    assert a._setpoint == pytest.approx([5.0, 5.0])
    a.deliver("r", _radio_status(90), 14.5)
    a.deliver(AUTOPILOT, _hb(), 14.5)
    a.run(14.6)
    assert a.state == "ready"


def test_the_guard_holds_weak_unmeasured_links_and_only_with_a_known_neighbour():
    # Issue 20's connectivity guard, as the agent decides it: a link below the guard level over
    # the period's dwells, or never measured, is guarded, if the neighbour's position is known.
    alg = AlgorithmParams(kappa_1=200.0, h_1=20.0, guard=True)
    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0),
                      radios={"radio2": 2, "radio3": 3, "radio4": 4, "radio5": 5},
                      algorithm=alg, workspace=np.array([[-500.0, -500.0], [500.0, -500.0],
                                                         [500.0, 500.0], [-500.0, 500.0]]))
    a = Agent(cfg)
    assert alg.guard_level_db == 18.0
    a.x = np.array([0.0, 0.0])
    a.neighbour_pos = {2: np.array([-100.0, 0.0]), 3: np.array([0.0, -100.0]),
                       4: np.array([100.0, 100.0])}
    # 2: 16.5 dB over two pairs (weak); 3: never measured; 4: 18 dB (at the level, not below);
    # 5: weak, position unknown
    a.pairs.levels = {2: [16.0, 17.0], 3: [None, None], 4: [18.0], 5: [10.0]}
    assert a._weak_links() == [2, 3]
    # Desired: 10 m east and north; the guard allows no move away from 2 (west) or 3 (south).
    res = a._move_to(0.0, np.array([10.0, 10.0]), a._weak_links())
    assert res.x == pytest.approx([0.0, 0.0], abs=1e-3)
    a.x = np.array([0.0, 0.0])
    res = a._move_to(0.0, np.array([10.0, 10.0]))        # unguarded: the move goes through
    assert res.x == pytest.approx([10.0, 10.0], abs=1e-3)
    # Off (the default): nothing is guarded.
    a.cfg.algorithm = AlgorithmParams(kappa_1=200.0, h_1=20.0)
    assert a._weak_links() == []
