"""The fast simulator: a team on the virtual clock, radio reports, determinism."""

from __future__ import annotations

import hashlib

import pytest
from pymavlink import mavutil

from sitl.fastsim import FastSim
from sitl.scenario import line_scenario, load_scenario
from tests.conftest import REPO


@pytest.fixture(scope="module")
def line3(tmp_path_factory):
    out = tmp_path_factory.mktemp("line3")
    sim = FastSim(line_scenario(3, spacing_m=40.0, seed=5), run_dir=out)
    sim.run_until(40.0)
    sim.close()
    return sim, out


def test_team_comes_up_and_hovers(line3):
    sim, _ = line3
    for vid, v in sim.vehicles.items():
        assert v.armed and v.mode_name == "GUIDED"
        assert -v.position_ned[2] == pytest.approx(20.0, abs=0.5)
        assert sim.companions[vid].hovering
    # Each vehicle hovers over its own home, 40 m apart in the shared frame.
    pos = sim.positions()
    assert pos[1, 0] - pos[0, 0] == pytest.approx(40.0, abs=0.5)
    assert pos[2, 0] - pos[1, 0] == pytest.approx(40.0, abs=0.5)


def test_every_link_end_gets_radio_status_at_the_heartbeat_rate(line3):
    sim, _ = line3
    ends = [(vid, port, st) for vid, c in sim.companions.items() for port, st in c.radio.items()]
    assert len(ends) == 4   # two links, two ends each
    for _vid, _port, st in ends:
        assert 36 <= st.reports <= 41
        # 40 m: mean path loss gives raw 112; shadowing and fading move it by tens of units.
        assert st.last["remrssi"] > 60 and st.last["rssi"] > 60


def test_tlogs_replay_with_pymavlink(line3):
    _, out = line3
    path = out / "vehicle2-autopilot.tlog"
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    counts: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    conn.close()
    # Requested at 4 Hz, streaming once the request is acked (within the first second).
    assert 150 <= counts["GLOBAL_POSITION_INT"] <= 160
    assert counts.get("BAD_DATA", 0) == 0
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "SYS_STATUS"} <= set(counts)
    radio = out / "vehicle2-link1-2.tlog"
    conn = mavutil.mavlink_connection(str(radio), dialect="ardupilotmega")
    rs = 0
    while (m := conn.recv_match(type="RADIO_STATUS")) is not None:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (51, 68)
        rs += 1
    conn.close()
    assert rs >= 36


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("*.tlog"))}


def test_same_seed_gives_byte_identical_tlogs(tmp_path):
    runs = []
    for k, seed in enumerate((11, 11, 12)):
        out = tmp_path / f"run{k}"
        sim = FastSim(line_scenario(3, spacing_m=60.0, seed=seed), run_dir=out)
        sim.run_until(15.0)
        sim.close()
        runs.append(_digest(out))
    assert len(runs[0]) == 3 + 4   # one autopilot port per vehicle, two ends per link
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_fixed_base_station_and_distance_shows_in_rssi():
    sc = load_scenario(REPO / "sitl" / "scenarios" / "fig1.toml")
    sim = FastSim(sc)
    sim.run_until(20.0)
    assert 1 not in sim.vehicles and len(sim.vehicles) == 6   # vehicle 1 is the mast
    base = sim.companions[1]
    assert all(st.reports >= 15 for st in base.radio.values())
    # Longer links read lower: compare the base's nearest and farthest neighbours.
    near = base.radio["link1-3"].last["rssi"]   # 47 m away
    far = base.radio["link1-5"].last["rssi"]    # 92 m away
    assert near > far
