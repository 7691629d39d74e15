"""The rate-constrained mission (Section V) end to end with real processes in real time.

``mavswarm sitl`` serves a fixed base station (vehicle 1 at the origin) and two robots in a
line (2 at 30 m, 3 at 60 m east), with one emulated SiK radio pair per link (1-2, 2-3) as UDP
ends.  One ``mavswarm agent`` per node runs in rate mode (``[rates]``, ``timing.plan_s``,
``pairs = 0``): the robots on the harness's SERIAL0 TCP ports, the base station without
``--autopilot`` (``flight.fixed``, on this computer's clock); each agent's radios are the
harness's link ends (``--radio udpout:...``), and its ``--events`` port is its link to one
``mavswarm gcs`` process, which projects the robots' ``x_hat`` each period with the planner of
Section V, snaps the powers to the HM-TRP's levels (at least 17 dBm on every radio link) and
sends PLAN/ROUTE until acknowledged.  Every link (radio and ground) is signed with a key file
the test writes.

Both ground-link layouts of ``groundstation/examples/gcs.toml`` are used: the base station
connects out to the station's ``udpin`` port (the layout of the example), the robots listen
(``--events udpin:...``) and the station connects out to them (``udpout``), so the test can
also announce the events ``Z^k`` on the robots' ground links (the station does not announce
events; every event is east of robot 3, which serves them all).

Each robot sends 1 rate unit (100 payload bytes/s) to node 1: robot 3's packets are forwarded
by robot 2.  The delivered bytes are counted from the base station agent's own tlog of its
radio port (the unique ``(source, seq)`` DATA payloads that arrived for node 1) and checked
against what its data plane says in ``status.json``.

Timing: flood 2 s + plan 3 s + move 4 s = 9 s periods, the harness at speedup 1 (the agents'
period clock is the vehicles' SYSTEM_TIME, see ``tests/test_hil.py``): about 50 s in all,
as ``tests/test_hil.py``, so it runs with the default suite.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.plan_io import read_plan
from groundstation.planner import check_plan
from onboard.protocol import Data, Event, decode_tunnel
from onboard.signing import timestamp as signing_timestamp
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM
from sitl.rates import RatesSetup, planner_channel
from sitl.scenario import load_scenario
from tests.conftest import REPO, stop_process
from tests.test_harness import HarnessProcess
from tests.test_runtime import AgentProcess, agent_config, write_toml

M = mavlink2
START = {1: (0.0, 0.0), 2: (30.0, 0.0), 3: (60.0, 0.0)}
ALTITUDE = {2: 10.0, 3: 12.0}
LINKS = ((1, 2), (2, 3))
EVENT = (100.0, 0.0)               # east of robot 3: it serves every event
TIMING = {"flood_s": 2.0, "plan_s": 3.0, "move_s": 4.0, "pairs": 0}
PERIOD_S = 9.0
TRUST_M = 20.0
BYTES_PER_UNIT = 100.0
BOARD = "hm-trp"
MIN_LEVEL_DBM = 17.0
GOOD_PERIODS = 4                   # periods wanted planned, acked and applied by everyone
MIN_GOOD = 3                       # asserted
LEAD_S = 15.0                      # launch to period 0 (robot bring-up takes about 11 s)
POLYGON = [[-50.0, -50.0], [150.0, -50.0], [150.0, 50.0], [-50.0, 50.0]]

SCENARIO = f"""
name = "rates-live"
seed = 3

[workspace]
polygon = {json.dumps(POLYGON)}

[[vehicles]]          # the base station: the flows' destination
position = [0, 0]
altitude = 3.0
fixed = true

[[vehicles]]
position = [30, 0]

[[vehicles]]
position = [60, 0]

[topology]
kind = "explicit"
links = [[1, 2], [2, 3]]

[channel]
bands = [{{ name = "915MHz", pathloss = {{ model = "log_distance", exponent = 3.5 }} }}]
shadowing = {{ sigma_db = 4.0, decorrelation_m = 20.0 }}
fading = {{ coherence_s = 0.2 }}

[radio]
txpower = 20
"""


# ---------------------------------------------------------------------------------------------
# helpers
def free_udp_ports(n: int) -> list[int]:
    """Loopback UDP ports free right now (bound to port 0, then released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def write_key(path: Path) -> bytes:
    """A fresh 32-byte signing key file, mode 0600."""
    key = secrets.token_bytes(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return key


class FixedAgentProcess(AgentProcess):
    """``mavswarm agent`` of a fixed node: no ``--autopilot`` (a base station's mast)."""

    def __init__(self, out: Path, config: Path, radios: list[str], events: str) -> None:
        self.out = out
        cmd = [sys.executable, "-m", "sitl.cli", "-v", "agent", "--config", str(config),
               "--out", str(out), "--events", events]
        for r in radios:
            cmd += ["--radio", r]
        self.log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT)


class GcsProcess:
    """``mavswarm gcs --no-status`` in a subprocess; ``stop()`` by SIGINT (kill after a wait)."""

    def __init__(self, config: Path, out: Path) -> None:
        self.out = out
        self.log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "sitl.cli", "gcs", "--config",
                                      str(config), "--out", str(out), "--no-status"], cwd=REPO,
                                     stdout=self.log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()

    def json(self, name: str) -> Any:
        return json.loads((self.out / name).read_text())

    def stop(self, timeout: float = 10.0) -> int | None:
        rc = stop_process(self.proc, signal.SIGINT, timeout)
        if not self.log.closed:
            self.log.close()
        return rc


def gcs_toml(channel: Any, key_file: Path, conns: dict[int, str]) -> str:
    """The station's config: the planner's tables, [gcs] and one [[agents]] per node."""
    band = channel.bands[0]
    degree = {i: sum(i in lk for lk in LINKS) for i in START}
    radio_max_w = 10 ** (max(SIK_TX_POWER_LEVELS_DBM[BOARD]) / 10) / 1000
    nodes = "".join(f"\n[[nodes]]\nid = {i}\nposition = [{x}, {y}]\n"
                    f"p_max = {radio_max_w * degree[i]!r}\n{'fixed = true' if i == 1 else ''}\n"
                    for i, (x, y) in START.items())
    agents = "".join(f'\n[[agents]]\nid = {i}\nsysid = {i}\nconn = "{c}"\n'
                     for i, c in conns.items())
    return f"""
[channel]
c1_db = {band.c1_db!r}
c2_db_per_m = {band.c2_db_per_m!r}
noise_w = {band.noise_w!r}
K = {channel.K!r}
interference = "{channel.interference}"

[planner]
trust_region_m = {TRUST_M}
links = {json.dumps([list(lk) for lk in LINKS])}
link_p_max_w = {radio_max_w!r}
{nodes}
[[flows]]
dest = 1
demand = {{2 = 1.0, 3 = 1.0}}

[gcs]
period_s = {PERIOD_S}
board = "{BOARD}"
min_level_dbm = {MIN_LEVEL_DBM}
retry_s = 0.5
wait_s = 1.5
heartbeat_timeout_s = 5.0
key_file = "{key_file}"
{agents}"""


def send_events(port: int, key: bytes, periods: range, sock: socket.socket) -> None:
    """Announce Z^k for ``periods`` on a robot's ground link, signed (3 copies: UDP)."""
    mav = M.MAVLink(None, srcSystem=250, srcComponent=190)   # its own signing stream
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 7
    for _ in range(3):
        for k in periods:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(time.time()))
            sock.sendto(bytes(Event(k, *EVENT).to_tunnel().pack(mav)), ("127.0.0.1", port))
            mav.seq = (mav.seq + 1) % 256


def read_tlog(path: Path) -> list[Any]:
    """Every message of a tlog, parsed by pymavlink (BAD_DATA included, to be counted)."""
    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    try:
        while (m := mlog.recv_match()) is not None:
            out.append(m)
    finally:
        mlog.close()
    return out


def delivered_at_base(path: Path) -> dict[int, dict[str, Any]]:
    """From the base station agent's radio tlog: per flow source, the unique DATA payloads
    that arrived for node 1 (bytes, packets, first and last arrival, Unix s)."""
    got: dict[int, dict[tuple[int, int], tuple[float, int]]] = {}
    for m in read_tlog(path):
        if m.get_type() != "TUNNEL" or m.get_srcSystem() == 1:
            continue   # the base's own frames (its acks) are in the same log
        p = decode_tunnel(m)
        if isinstance(p, Data) and p.dest == 1:
            got.setdefault(p.source, {}).setdefault((p.source, p.seq),
                                                    (m._timestamp, len(p.body)))
    return {s: {"bytes": sum(n for _, n in pk.values()), "packets": len(pk),
                "first": min(t for t, _ in pk.values()), "last": max(t for t, _ in pk.values())}
            for s, pk in got.items()}


# ---------------------------------------------------------------------------------------------
# ~50 s in real time: with CI's slow tests (the default run has the rate-mode mission at
# speed-up 5, tests/test_mission.py)
@pytest.mark.slow
def test_rate_mission_with_real_processes_in_real_time(tmp_path):
    t_start = time.monotonic()
    key_file = tmp_path / "swarm.key"
    key = write_key(key_file)
    scenario = tmp_path / "rates-live.toml"
    scenario.write_text(SCENARIO)
    # the planner's model of the harness's channel truth, as sitl.rates computes it
    channel = planner_channel(load_scenario(scenario), RatesSetup(board=BOARD))
    g1, a2, a3 = free_udp_ports(3)
    ground = {1: (f"udpout:127.0.0.1:{g1}", f"udpin:127.0.0.1:{g1}"),     # (agent, station)
              2: (f"udpin:127.0.0.1:{a2}", f"udpout:127.0.0.1:{a2}"),
              3: (f"udpin:127.0.0.1:{a3}", f"udpout:127.0.0.1:{a3}")}
    gcs_cfg = tmp_path / "gcs.toml"
    gcs_cfg.write_text(gcs_toml(channel, key_file, {i: s for i, (_, s) in ground.items()}))

    h = HarnessProcess(tmp_path / "sitl", str(scenario), "--tcp-base", "0", "--udp-base", "0",
                       "--link-base", "0")
    gcs: GcsProcess | None = None
    agents: dict[int, AgentProcess] = {}
    ev_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ev_sock.bind(("127.0.0.1", 0))
    ev_sock.setblocking(False)
    rcs: dict[str, int | None] = {}
    try:
        ep = h.endpoints
        og = ep["origin"]
        radios: dict[int, list[tuple[int, str]]] = {i: [] for i in START}
        for lk in ep["links"]:
            radios[lk["a"]].append((lk["b"], lk["a_end"]))
            radios[lk["b"]].append((lk["a"], lk["b_end"]))
        gcs = GcsProcess(gcs_cfg, tmp_path / "gcs")
        mission_start = time.time() + LEAD_S
        for v in ep["vehicles"]:
            vid = v["id"]
            doc = agent_config(
                vid, og, mission_start=mission_start,
                flight=({"fixed": True, "start": list(START[vid])} if vid == 1 else
                        {"altitude_m": ALTITUDE[vid], "start": list(START[vid])}),
                workspace={"polygon": POLYGON},
                radios={"neighbours": [nb for nb, _ in radios[vid]]},
                timing=TIMING, safety={"max_step_m": TRUST_M},
                algorithm={"floodmin_copies": 2},
                rates={"demand": {} if vid == 1 else {"1": 1.0},
                       "bytes_per_unit": BYTES_PER_UNIT},
                signing={"key_file": str(key_file)})
            cfg = write_toml(tmp_path / f"agent{vid}.toml", doc)
            conns = [c for _, c in radios[vid]]
            out = tmp_path / f"agent{vid}"
            agents[vid] = (FixedAgentProcess(out, cfg, conns, ground[vid][0]) if vid == 1 else
                           AgentProcess(out, cfg, v["tcp"], conns, events=ground[vid][0]))
        n_events = GOOD_PERIODS + 4
        for vid in (2, 3):
            a = agents[vid]
            a.wait_for(lambda a=a: (a.out / "agent.json").exists(), 20, "agent.json")
            send_events({2: a2, 3: a3}[vid], key, range(n_events), ev_sock)

        def good_periods() -> list[int]:
            """Periods projected feasible and accepted (MAV_RESULT_ACCEPTED) by every agent."""
            return [r["period"] for r in gcs.json("gcs-metrics.json")
                    if r["feasible"] and r["snapped_feasible"] and r["ack_latency_s"] is not None
                    and r["acks"] == {"1": 0, "2": 0, "3": 0}]

        deadline = mission_start + (GOOD_PERIODS + 1) * PERIOD_S + 5.0 - time.time()
        agents[2].wait_for(lambda: len(good_periods()) >= GOOD_PERIODS, deadline,
                           f"{GOOD_PERIODS} periods planned and acknowledged by every agent\n"
                           f"gcs:\n{gcs.output()[-3000:]}")
        # Stop once the plan phase of the period under way is over, so that every agent's
        # record of it says what became of its plan (set in place as the phase ends; the
        # agent's metrics.json shows it only with the next period's record, or at the stop).
        into = (time.time() - mission_start) % PERIOD_S
        plan_end = TIMING["flood_s"] + TIMING["plan_s"]
        if into < plan_end + 0.5:
            time.sleep(plan_end + 0.5 - into)
        for vid, a in agents.items():
            rcs[f"agent{vid}"] = a.stop()
        rcs["gcs"] = gcs.stop()
    finally:
        for a in agents.values():
            a.stop()
        if gcs is not None:
            gcs.stop()
        h.stop()
        ev_sock.close()
    elapsed = time.monotonic() - t_start
    assert rcs == {"agent1": 0, "agent2": 0, "agent3": 0, "gcs": 0}, rcs

    # ---- the ground station: at least MIN_GOOD periods projected feasible, acknowledged ----
    recs = json.loads((tmp_path / "gcs" / "gcs-metrics.json").read_text())
    metrics = {vid: a.json("metrics.json") for vid, a in agents.items()}
    by_k = {vid: {r["k"]: r for r in m} for vid, m in metrics.items()}
    good = [r for r in recs if r["feasible"] and r["snapped_feasible"]
            and r["ack_latency_s"] is not None and r["acks"] == {"1": 0, "2": 0, "3": 0}]
    assert len(good) >= MIN_GOOD, recs
    for r in good:
        assert r["agents_reported"] == [2, 3] and r["agents_lost"] == [], r
        assert r["unmet"] == [] and r["flows"][0]["planned_in"] == pytest.approx(2.0, rel=1e-3)
        assert 0 <= r["ack_latency_s"] < TIMING["plan_s"], r
        # ---- every agent applied it: its metrics record of that period says so ----
        for vid in agents:
            assert by_k[vid][r["period"]]["plan"] == "applied", (vid, by_k[vid][r["period"]])
    assert len(good) == len(recs), recs    # every projection of the run

    # ---- every plan file checks: constraints, fixed node unmoved, within the trust region ----
    plans = sorted((tmp_path / "gcs").glob("plan-*.json"))
    assert {int(p.stem.split("-")[1]) for p in plans} >= {r["period"] for r in good}
    for path in plans:
        k = int(path.stem.split("-")[1])
        plan = read_plan(path)
        current = {1: START[1], **{vid: tuple(by_k[vid][k]["x"]) for vid in (2, 3)}}
        assert plan.feasible, path
        assert check_plan(plan, current, TRUST_M, tol=1e-4) == [], path
        levels = {(lk.src, lk.dst): 10 * math.log10(lk.power_w * 1000) for lk in plan.links}
        assert set(levels) >= {(1, 2), (2, 1), (2, 3), (3, 2)}, (path, levels)
        assert all(lv >= MIN_LEVEL_DBM - 1e-6 for lv in levels.values()), (path, levels)

    # ---- robot 3 served the events and moved towards them by the plans; 2 held ----
    for r in good:
        r3, r2 = by_k[3][r["period"]], by_k[2][r["period"]]
        assert r3["i_star"] == 3 and r3["floodmin_complete"] and r3["event"] == list(EVENT)
        assert r3["x_hat"][0] > r3["x"][0] and r3["new_x"][0] > r3["x"][0], r3
        assert math.dist(r3["new_x"], r3["x"]) <= TRUST_M + 1e-6
        assert r2["i_star"] == 3 and r2["u1"] == [0.0, 0.0]
        assert math.dist(r2["new_x"], r2["x"]) < 1.0, r2

    # ---- radio powers: set on every radio in AT command mode, levels of the HM-TRP table ----
    levels_ok = set(SIK_TX_POWER_LEVELS_DBM[BOARD])
    for vid, a in agents.items():
        events = a.json("events.json")
        kinds = [e["kind"] for e in events]
        assert "tx power failed" not in kinds, (vid, events)
        assert not any(k.startswith(("port failed", "state period -> ready", "plan timeout"))
                       or k.endswith("-> link_lost") for k in kinds), (vid, kinds)
        set_to: dict[str, list[int]] = {}
        for e in events:
            if e["kind"] == "tx power":
                port, dbm = e["detail"].split(": ")
                set_to.setdefault(port, []).append(int(dbm.removesuffix(" dBm")))
        assert set(set_to) == {f"radio{nb}" for nb, _ in radios[vid]}, (vid, events)
        for port, lv in set_to.items():
            assert all(x in levels_ok and x >= MIN_LEVEL_DBM for x in lv), (vid, port, lv)
        st = a.json("status.json")
        c = st["counters"]
        assert c["power_changes"] == sum(map(len, set_to.values())), (vid, c)
        assert c["power_change_failed"] == 0 and c["plans"] >= len(good), (vid, c)
        for port in set_to:
            s = st["ports"][port]["signing"]
            assert s["signed_ok"] > 0 and s["unsigned_ok"] > 0, (vid, port, s)
            assert s["unsigned_rejected"] == 0 and s["bad_signature"] == 0, (vid, port, s)
        g = st["ports"]["events"]["signing"]
        assert g["signed_ok"] > 0 and g["unsigned_rejected"] == 0 and g["bad_signature"] == 0

    # ---- ... and on the radio side: each emulated SiK radio took exactly its exchanges'
    # command bytes ("ATS4=nn\r", "ATO\r") out of its serial input in AT mode, none as air
    # data ("+++" is passed on as data, as the firmware does)
    harness = json.loads((tmp_path / "sitl" / "harness.json").read_text())
    assert harness["problems"] == []
    for lk in harness["links"]:
        for side, vid, nb in (("a", lk["a"], lk["b"]), ("b", lk["b"], lk["a"])):
            c = lk["radios"][side]
            n = sum(e["kind"] == "tx power" and e["detail"].startswith(f"radio{nb}:")
                    for e in agents[vid].json("events.json"))
            assert c["bytes_refused"] == 0 and c["bytes_dropped_in"] == 0, (lk, side)
            assert c["bytes_in"] - c["bytes_accepted"] == n * len(b"ATS4=17\rATO\r"), (lk, side)

    # ---- data plane: both robots' flows reached the base station ----
    # The sources generate 100 B/s from period 0 on (queued until the first ROUTE, 2 s in);
    # what arrived, counted once per (source, seq), until the base station's agent stopped.
    got = delivered_at_base(tmp_path / "agent1" / "agent1-radio2.tlog")
    stopped = {vid: max(e["t_unix"] for e in a.json("events.json") if e["kind"] == "stopped")
               for vid, a in agents.items()}
    window = stopped[1] - mission_start
    assert set(got) == {2, 3}, got
    for src, d in got.items():
        generated = BYTES_PER_UNIT * (stopped[src] - mission_start)
        assert 0.85 * BYTES_PER_UNIT * window <= d["bytes"] <= generated + 100, \
            (src, d, window, generated)
        assert d["bytes"] == 100 * d["packets"] and d["first"] > mission_start
    # the base station's own account (status.json, written each second): the same, up to
    # what arrived after its last write
    base_status = agents[1].json("status.json")["data"]["delivered"]["1"]
    for src, d in got.items():
        assert d["bytes"] - 300 <= base_status[str(src)]["bytes"] <= d["bytes"], \
            (src, base_status, d)

    # ---- every tlog parses with pymavlink, without bad data ----
    tlogs = [*(tmp_path / "sitl").glob("*.tlog"), *(tmp_path / "gcs").glob("*.tlog"),
             *(p for vid in agents for p in (tmp_path / f"agent{vid}").glob("*.tlog"))]
    names = {p.name for p in tlogs}
    assert {"gcs-agent1.tlog", "gcs-agent2.tlog", "gcs-agent3.tlog", "link1-2-end1.tlog",
            "link1-2-end2.tlog", "link2-3-end2.tlog", "link2-3-end3.tlog",
            "agent1-radio2.tlog", "agent2-radio1.tlog", "agent2-radio3.tlog",
            "agent3-radio2.tlog", "agent2-events.tlog", "agent1-events.tlog"} <= names, names
    assert "agent1-autopilot.tlog" not in names   # the fixed node has no autopilot link
    for p in tlogs:
        msgs = read_tlog(p)
        assert msgs and not any(m.get_type() == "BAD_DATA" for m in msgs), p
    print(f"rates live: {len(recs)} projections, {len(good)} good, delivered "
          f"{ {s: d['bytes'] for s, d in got.items()} } B in {window:.0f} s; {elapsed:.0f} s")
    assert elapsed < 150, elapsed
