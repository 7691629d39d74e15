"""The field kit (``mavswarm configs``) and the event source (``mavswarm events``)."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from dataclasses import fields

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.events import EventsError, EventSource, read_schedule, serve
from onboard.agent import AgentConfig
from onboard.config import load_agent_config
from onboard.keyfile import load_key
from onboard.mavio import MavPort
from onboard.protocol import Event, decode_tunnel
from onboard.signing import Signing
from sitl.connectivity import draw_events
from sitl.kit import agent_command, write_kit
from sitl.scenario import load_scenario
from tests.conftest import REPO

M = mavlink2
SCENARIOS = REPO / "sitl" / "scenarios"


def _same_config(a: AgentConfig, b: AgentConfig) -> list[str]:
    """Fields where two configurations differ (radio port names aside: only their order and
    neighbours matter; of the sysids, only the radio neighbours' are ever used)."""
    diff = []
    for f in fields(AgentConfig):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "neighbour_sysids":
            x, y = ({n: m.get(n, n) for n in a.radios.values()} for m in (x, y))
        if f.name == "radios":
            same = list(x.values()) == list(y.values())
        elif f.name == "workspace":
            same = (x is None) == (y is None) and (x is None or np.array_equal(x, y))
        else:
            same = x == y
        if not same:
            diff.append(f"{f.name}: {x!r} != {y!r}")
    return diff


@pytest.mark.parametrize("name", ["fig1", "fig1_chain", "fig1_team20"])
def test_kit_files_read_back_as_the_fast_simulators_agents(tmp_path, name):
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    kit = write_kit(sc, tmp_path, mission_start=1.8e9, periods=12)
    assert sorted(kit.agents) == sorted(v.id for v in sc.vehicles)
    for vid, path in kit.agents.items():
        af = load_agent_config(path)
        assert _same_config(af.config, kit.configs[vid]) == [], vid
        assert af.config.mission_start_unix == 1.8e9
    assert (tmp_path / "swarm.key").stat().st_mode & 0o777 == 0o600
    assert load_key(tmp_path / "swarm.key") == kit.configs[sc.vehicles[0].id].signing_key
    # the fast simulator's events for the scenario's seed
    ev = read_schedule(kit.events, kit.period_s)
    draw = draw_events(sc, 12, sc.seed)
    assert sorted(ev) == list(range(12))
    assert np.array_equal(np.array([ev[k] for k in range(12)]), draw)


def test_wiring_gives_every_radio_its_link_end_in_order(tmp_path):
    sc = load_scenario(SCENARIOS / "fig1_chain.toml")
    links = [{"a": a, "b": b, "a_end": f"udpout:127.0.0.1:{20000 + 2 * i}",
              "b_end": f"udpout:127.0.0.1:{20001 + 2 * i}"} for i, (a, b) in enumerate(sc.links)]
    vehicles = [{"id": v.id, "tcp": f"tcp:127.0.0.1:{5760 + 10 * v.id}",
                 "serial1": f"tcp:127.0.0.1:{5762 + 10 * v.id}"} for v in sc.vehicles]
    kit = write_kit(sc, tmp_path, 1.8e9, periods=3,
                    endpoints={"links": links, "vehicles": vehicles},
                    events={v.id: "udpout:127.0.0.1:14560" for v in sc.vehicles})
    rows = json.loads((tmp_path / "wiring.json").read_text())
    assert rows == kit.wiring
    for row in rows:
        v = next(s for s in sc.vehicles if s.id == row["id"])
        assert (row["autopilot"] is None) == v.fixed
        # the agent file's neighbours are the --radio order, each on its own link's end
        nbs = load_agent_config(kit.agents[v.id]).config.radios.values()
        assert [r["neighbour"] for r in row["radios"]] == list(nbs)
        for r in row["radios"]:
            i = next(i for i, lk in enumerate(sc.links) if set(lk) == {v.id, r["neighbour"]})
            end = "a_end" if sc.links[i][0] == v.id else "b_end"
            assert r["connection"] == links[i][end]
        cmd = agent_command(row, kit.agents[v.id])
        assert cmd.count("--radio") == len(row["radios"])
        assert ("--autopilot" in cmd) != v.fixed
        # a fixed node keeps the harness's time through its mast's spare port
        assert row["clock"] == (f"tcp:127.0.0.1:{5762 + 10 * v.id}" if v.fixed else None)
        assert ("--clock" in cmd) == v.fixed
    assert "| 1 |" in (tmp_path / "wiring.md").read_text()


def test_schedule_files(tmp_path):
    p = tmp_path / "ev.csv"
    p.write_text("# a comment\nperiod,east,north\n0,10,20\n2,-5.5,3\n")
    assert read_schedule(p, 30.0) == {0: (10.0, 20.0), 2: (-5.5, 3.0)}
    p.write_text("t_s,east,north\n0,1,1\n29.9,2,2\n30,3,3\n")
    with pytest.raises(EventsError, match="second event for period 0"):
        read_schedule(p, 30.0)
    p.write_text("t_s,east,north\n0,1,1\n30,3,3\n95,4,4\n")
    assert read_schedule(p, 30.0) == {0: (1.0, 1.0), 1: (3.0, 3.0), 3: (4.0, 4.0)}
    for bad, words in (("period,east\n0,1\n", "header"), ("period,east,north\n0,x,1\n", "row 2"),
                       ("period,east,north\n0,nan,1\n", "non-finite"),
                       ("period,east,north\n1.5,1,1\n", "not an integer")):
        p.write_text(bad)
        with pytest.raises(EventsError, match=words):
            read_schedule(p, 30.0)
    with pytest.raises(EventsError, match=r"No such file|no such"):
        read_schedule(tmp_path / "missing.csv", 30.0)


def test_event_source_announces_each_event_ahead_of_its_period():
    src = EventSource(1000.0, 30.0, {0: (1.0, 2.0), 1: (3.0, 4.0)}, lead_s=3.0, repeats=3,
                      repeat_gap_s=0.5, periods=3)
    assert src.deadline() == 997.0
    assert src.poll(996.9) == []
    assert src.poll(997.0) == [Event(0, 1.0, 2.0)]
    assert src.poll(997.2) == []
    assert src.poll(997.5) == [Event(0, 1.0, 2.0)]
    assert src.poll(998.1) == [Event(0, 1.0, 2.0)]
    assert src.deadline() == 1027.0            # period 1's first copy
    # an operator event goes to the first period whose announcement has not begun (2)
    a = src.operator(b'{"x": 7, "y": -8}', 1010.0)
    assert (a.period, a.dropped) == (2, None)
    late = src.operator('{"x": 1, "y": 1, "period": 0}', 1010.0)
    assert late.dropped and "already" in late.dropped
    past = src.operator('{"x": 1, "y": 1, "period": 5}', 1010.0)
    assert past.dropped and "past" in past.dropped
    for bad in (b"not json", b'{"x": 1}', b'{"x": "a", "y": 2}', b'{"x": NaN, "y": 1}'):
        with pytest.raises(EventsError):
            src.operator(bad, 1010.0)
    # a copy due after its period began is never sent (the agents started without it)
    assert src.poll(1100.0) == []
    rec = src.record()
    assert [r["period"] for r in rec] == [0, 1, 2, 0, 5]
    assert rec[1]["sent_unix"] == [None] * 3 and len(rec[0]["sent_unix"]) == 3
    assert src.done(1090.0) and not src.done(1089.9)


def test_event_service_sends_signed_events_to_every_agent_it_hears(tmp_path):
    key = bytes(range(32))
    start = time.time() + 1.5
    src = EventSource(start, 2.0, {0: (5.0, 6.0)}, lead_s=1.0, repeats=2, repeat_gap_s=0.2,
                      periods=1)
    addrs: dict = {}
    got = threading.Event()
    t = threading.Thread(target=lambda: addrs.update(serve(
        src, "udpin:127.0.0.1:0", tmp_path, key=key, operator="udpin:127.0.0.1:0",
        duration=6.0, ready=lambda a: (addrs.update(a), got.set()), handle_signals=False)))
    t.start()
    try:
        assert got.wait(5.0)
        port = int(addrs["agents"].rsplit(":", 1)[1])
        agents = []
        # one agent signs its heartbeats, one does not (it must get nothing)
        for sysid in (2, 3, 4):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.settimeout(4.0)
            port_ = MavPort(sysid, 191, signing=Signing(key, 1) if sysid != 4 else None)
            port_.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), time.time())
            s.sendto(port_.take(), ("127.0.0.1", port))
            agents.append((s, MavPort(sysid, 191, signing=Signing(key, 1))))
        # operator: an event for period 1 is past the mission (1 period): dropped
        op = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        op.sendto(b'{"x": 1, "y": 2}', ("127.0.0.1", int(addrs["operator"].rsplit(":", 1)[1])))
        op.close()
        for s, rx in agents[:2]:
            # accepted by a port holding the key: signed with it
            msgs: list = []
            while not any(m.get_type() == "TUNNEL" for m in msgs):
                msgs += rx.feed(s.recv(4096), time.time())
            assert next(decode_tunnel(m) for m in msgs if m.get_type() == "TUNNEL") == \
                Event(0, 5.0, 6.0)
        s4 = agents[2][0]
        s4.settimeout(1.0)
        with pytest.raises(TimeoutError):
            s4.recv(4096)
        for s, _ in agents:
            s.close()
    finally:
        t.join(10.0)
    rec = json.loads((tmp_path / "events.json").read_text())
    assert rec[0]["period"] == 0 and len(rec[0]["sent_unix"]) == 2
    assert rec[1]["dropped"] and "past" in rec[1]["dropped"]
    st = json.loads((tmp_path / "status.json").read_text())
    assert sorted(p["sysid"] or 0 for p in st["peers"].values()) == [0, 2, 3]
    assert max(p["unsigned_rejected"] for p in st["peers"].values()) == 1
    assert list(tmp_path.glob("events-*.tlog"))
    assert not math.isnan(rec[0]["sent_unix"][0])


class _BuiltError(Exception):
    """Raised once the fast simulator has built its agents and its ground station."""


def _fast_simulators_rate_configs(sc, tmp, monkeypatch, periods):
    """The agent and ground-station configurations ``sitl.rates.run_rates`` builds for
    ``sc`` (caught as it builds them; nothing is flown)."""
    from sitl import rates

    agents, station = {}, {}
    build = rates.sim_agent_config

    def agent_config(sc_, spec, *a, **kw):
        agents[spec.id] = cfg = build(sc_, spec, *a, **kw)
        return cfg

    def ground_station(cfg, *a, **kw):
        station["cfg"] = cfg
        raise _BuiltError

    monkeypatch.setattr(rates, "sim_agent_config", agent_config)
    monkeypatch.setattr(rates, "StationFiles", ground_station)
    with pytest.raises(_BuiltError):
        rates.run_rates(sc, tmp, periods=periods)
    return agents, station["cfg"]


@pytest.mark.parametrize("name", ["mission_rates_small", "fig3"])
def test_rate_kit_reads_back_as_the_fast_simulators_agents_and_station(tmp_path, monkeypatch,
                                                                       name):
    from dataclasses import replace

    from groundstation.runtime import load_gcs_config

    sc = load_scenario(SCENARIOS / f"{name}.toml")
    kit = write_kit(sc, tmp_path / "kit", mission_start=1.8e9, periods=12)
    fast, station = _fast_simulators_rate_configs(sc, tmp_path / "fast", monkeypatch, 12)
    assert sorted(kit.agents) == sorted(fast)
    for vid, path in kit.agents.items():
        got = load_agent_config(path).config
        want = fast[vid]
        assert got.rates is not None and got.rates == want.rates, vid
        # the fast simulator's epoch is its own
        assert got.mission_start_unix == 1.8e9
        got = replace(got, mission_start_unix=want.mission_start_unix)
        assert _same_config(got, want) == [], vid
    gf = load_gcs_config(kit.gcs)
    # the station: the fast simulator's, but for charging the solve time to a virtual clock
    assert gf.config == replace(station, charge_solve_time=False)
    assert gf.config.signing_key == kit.configs[sc.vehicles[0].id].signing_key
    # each agent's ground link: its --events port is the station's [[agents]] conn
    rows = json.loads((tmp_path / "kit" / "wiring.json").read_text())
    for i, row in enumerate(rows):
        port = 14650 + i
        assert row["events"] == f"udpout:GROUND_STATION:{port}"
        assert row["ground"] == gf.conns[f"agent{row['id']}"] == f"udpin:0.0.0.0:{port}"
    # the station announces the kit's events (the fast simulator's draw) on the ground links
    assert gf.events is not None and gf.events.mission_start_unix == 1.8e9
    assert np.array_equal(np.array([gf.events.schedule[k] for k in range(12)]),
                          draw_events(sc, 12, sc.seed))
    assert "mavswarm gcs --config" in (tmp_path / "kit" / "wiring.md").read_text()
