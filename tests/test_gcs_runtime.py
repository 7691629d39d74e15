"""``mavswarm gcs``: configuration checks, the process against scripted agents over UDP
loopback (signed), stopping by signal, port failures, and the status view."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rich.console import Console

from groundstation import runtime
from groundstation.link import signing_timestamp
from groundstation.plan_io import ConfigError, read_plan
from groundstation.planner import check_plan
from groundstation.runtime import (
    GcsRuntime,
    load_gcs_config,
    parse_conn,
    projection_line,
    render_status,
)
from groundstation.station_files import METRICS_FILE
from onboard.protocol import AGENT_COMPID, Plan, PlanAck, Route, XHat, decode_tunnel
from sitl import cli
from tests.conftest import REPO, stop_process

M = mavlink2
PERIOD = 3.0
TRUST = 20.0
START = {0: (0.0, 0.0), 1: (60.0, 0.0), 2: (120.0, 0.0)}
DRIFT = {1: (15.0, 5.0), 2: (20.0, 10.0)}     # x_hat - x each period (outwards)
SYSID = {0: 10, 1: 11, 2: 12}
KEY = bytes(range(32))


# ---------------------------------------------------------------------------------------------
# helpers
def free_udp_ports(n: int) -> list[int]:
    """Ports free right now (bound to port 0 by the kernel, then released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def chain_toml(ports: list[int], gcs_extra: str = "", agents: str | None = None) -> str:
    """0 (fixed base) - 1 - 2 as in tests/test_service.py: feasible at SiK levels."""
    if agents is None:
        agents = "".join(f'\n[[agents]]\nid = {i}\nsysid = {SYSID[i]}\n'
                         f'conn = "udpin:127.0.0.1:{ports[i]}"\n' for i in range(3))
    nodes = "".join(f"\n[[nodes]]\nid = {i}\nposition = [{START[i][0]}, {START[i][1]}]\n"
                    f"p_max = 0.1\n{'fixed = true' if i == 0 else ''}\n" for i in range(3))
    return f"""
[channel]
c1_db = -60.0
c2_db_per_m = 0.1
noise_w = 1e-9
K = 5.0
interference = "physical"

[planner]
trust_region_m = {TRUST}
links = [[0, 1], [1, 2]]
{nodes}
[[flows]]
dest = 0
demand = {{1 = 1.0, 2 = 1.0}}

[gcs]
period_s = {PERIOD}
retry_s = 0.5
wait_s = 1.0
heartbeat_timeout_s = 3.0
{gcs_extra}
{agents}"""


class FakeAgent:
    """A scripted agent on a pymavlink ``udpout`` connection to the station's ``udpin`` port:
    HEARTBEAT at 1 Hz, XHAT when told, PLAN_ACK for every PLAN; records what it got."""

    def __init__(self, aid: int, port: int, key: bytes | None = None) -> None:
        self.id = aid
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}",
                                               source_system=SYSID[aid],
                                               source_component=AGENT_COMPID)
        self.mav = M.MAVLink(None, srcSystem=SYSID[aid], srcComponent=AGENT_COMPID)
        self.mav.robust_parsing = True
        self.key = key
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
        self.pos = START[aid]
        self.next_hb = 0.0
        self.heard = False
        self.plans: list[tuple[float, Plan]] = []
        self.routes: list[tuple[float, Route]] = []
        self.sent: dict[int, tuple[float, float]] = {}
        self.bad = 0

    def send(self, msg: Any) -> None:
        if self.key is not None:
            s = self.mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp(time.time()))
        self.conn.write(bytes(msg.pack(self.mav)))
        self.mav.seq = (self.mav.seq + 1) % 256

    def tick(self, now: float) -> None:
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                                  M.MAV_AUTOPILOT_INVALID, 0, 3,
                                                  M.MAV_STATE_ACTIVE, 3))

    def xhat(self, k: int) -> None:
        d = DRIFT[self.id]
        self.sent[k] = self.pos
        self.send(XHat(k, self.id, self.pos[0], self.pos[1], self.pos[0] + d[0],
                       self.pos[1] + d[1]).to_tunnel(255, 190))

    def readable(self, now: float) -> None:
        while data := self.conn.recv():
            for m in self.mav.parse_buffer(bytes(data)) or []:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)
                self.heard = True
                if m.get_type() != "TUNNEL":
                    continue
                assert (m.target_system, m.target_component) == (SYSID[self.id], AGENT_COMPID)
                p = decode_tunnel(m)
                assert p.id == self.id
                if isinstance(p, Plan):
                    self.plans.append((now, p))
                    self.send(PlanAck(p.period, p.id, 0).to_tunnel(255, 190))
                    if p.feasible:
                        self.pos = (p.east, p.north)
                elif isinstance(p, Route):
                    self.routes.append((now, p))

    def of(self, k: int) -> tuple[list[Plan], list[Route]]:
        return ([p for _, p in self.plans if p.period == k],
                [r for _, r in self.routes if r.period == k])


class Swarm:
    """Three fake agents on one shared period clock: it starts once every agent has heard the
    station, then each mobile agent sends XHAT k at every period start."""

    def __init__(self, ports: list[int], key: bytes | None = None,
                 forward: socket.socket | None = None) -> None:
        self.agents = {i: FakeAgent(i, ports[i], key) for i in range(3)}
        self.forward = forward
        self.forwarded = bytearray()
        self.k = 0
        self.next_period = math.inf

    def pump(self, done: Any, timeout: float) -> None:
        """Run until ``done()`` or ``timeout`` seconds."""
        end = time.monotonic() + timeout
        fds = {a.conn.port.fileno(): a for a in self.agents.values()}
        watch = list(fds) + ([self.forward.fileno()] if self.forward is not None else [])
        while not done() and time.monotonic() < end:
            now = time.monotonic()
            for a in self.agents.values():
                a.tick(now)
            if self.k == 0 and all(a.heard for a in self.agents.values()):
                self.next_period = now
            if now >= self.next_period:
                self.k += 1
                self.next_period += PERIOD
                for i in (1, 2):
                    self.agents[i].xhat(self.k)
            ready, _, _ = select.select(watch, [], [], 0.02)
            now = time.monotonic()
            for fd in ready:
                if fd in fds:
                    fds[fd].readable(now)
                else:
                    self.drain_forward()

    def drain_forward(self) -> None:
        with contextlib.suppress(BlockingIOError):
            while True:
                self.forwarded += self.forward.recv(65536, socket.MSG_DONTWAIT)

    def close(self) -> None:
        for a in self.agents.values():
            a.conn.close()


def start_gcs(config: Path, out: Path, *extra: str) -> subprocess.Popen:
    log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed by the process end
    return subprocess.Popen([sys.executable, "-m", "sitl.cli", "gcs", "--config", str(config),
                             "--out", str(out), "--no-status", *extra], cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT)


def output(out: Path) -> str:
    return (out.parent / f"{out.name}.log").read_text()


def tlog_frames(path: Path) -> tuple[list[tuple[int, bytes]], int]:
    """(stamp, frame) of every complete record of a tlog, and the bytes left over after them."""
    data = path.read_bytes()
    out, at = [], 0
    while at + 8 + 12 <= len(data):
        (stamp,) = struct.unpack(">Q", data[at:at + 8])
        f = data[at + 8:]
        assert f[0] == 0xFD, f"record at byte {at}: not a MAVLink 2 frame"
        size = 12 + f[1] + (13 if f[2] & 1 else 0)
        if len(f) < size:
            break
        out.append((stamp, f[:size]))
        at += 8 + size
    return out, len(data) - at


def tlog_types(path: Path) -> dict[str, int]:
    mlog = mavutil.mavlink_connection(str(path))
    kinds: dict[str, int] = {}
    while (m := mlog.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    mlog.close()
    return kinds


# ---------------------------------------------------------------------------------------------
# 1. configuration errors: exit status 2, the file and key named, no port opened
def _write(tmp_path: Path, text: str, name: str = "gcs.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _key(tmp_path: Path, data: bytes = KEY, mode: int = 0o600) -> Path:
    p = tmp_path / "swarm.key"
    p.write_bytes(data)
    p.chmod(mode)
    return p


def _three_agents(ids: tuple[int, ...] = (0, 1, 2), conns: tuple[str, ...] | None = None) -> str:
    conns = conns or tuple(f"udpin:127.0.0.1:{15000 + i}" for i in range(len(ids)))
    return "".join(f'\n[[agents]]\nid = {i}\nsysid = {20 + n}\nconn = "{c}"\n'
                   for n, (i, c) in enumerate(zip(ids, conns, strict=True)))


BAD_CONFIGS = {
    "unknown key": (lambda tp: chain_toml([1, 2, 3], "retries = 3"),
                    "gcs.retries", "unknown key"),
    "unknown table": (lambda tp: chain_toml([1, 2, 3]) + "\n[radio]\nx = 1\n",
                      "radio", "unknown key"),
    "no gcs table": (lambda tp: chain_toml([1, 2, 3]).split("[gcs]")[0] + _three_agents(),
                     "gcs", "required table"),
    "agent not a node": (lambda tp: chain_toml([1, 2, 3], agents=_three_agents((0, 1, 7))),
                         "agents[2].id", "no node with id 7"),
    "mobile node without agent": (lambda tp: chain_toml([1, 2, 3], agents=_three_agents((0, 1))),
                                  "agents", "mobile node 2 (nodes[2]) has no [[agents]]"),
    "duplicate conn": (lambda tp: chain_toml([1, 2, 3], agents=_three_agents(
        conns=("udpin:127.0.0.1:15000", "udpin:0.0.0.0:15000", "udpin:127.0.0.1:15002"))),
        "agents[1].conn", "same port as agents[0].conn"),
    "bad conn": (lambda tp: chain_toml([1, 2, 3], agents=_three_agents(
        conns=("udpin:127.0.0.1:15000", "udp-in:15001", "udpin:127.0.0.1:15002"))),
        "agents[1].conn", "expected udpin:HOST:PORT"),
    "forward is an agent port": (lambda tp: chain_toml([15000, 2, 3],
                                                       'forward = "udpin:0.0.0.0:15000"'),
                                 "gcs.forward", "same port as agents[0].conn"),
    "key file readable by others": (lambda tp: (_key(tp, mode=0o644), chain_toml(
        [1, 2, 3], 'key_file = "swarm.key"'))[1], "gcs.key_file", "chmod 600"),
    "key file of the wrong size": (lambda tp: (_key(tp, bytes(16)), chain_toml(
        [1, 2, 3], 'key_file = "swarm.key"'))[1], "gcs.key_file", "16 bytes"),
    "key file missing": (lambda tp: chain_toml([1, 2, 3], 'key_file = "nokey"'),
                         "gcs.key_file", "No such file"),
    "planner key": (lambda tp: chain_toml([1, 2, 3]).replace("p_max = 0.1", "p_max = -1", 1),
                    "nodes[0].p_max", "positive"),
    "station sysid": (lambda tp: chain_toml([1, 2, 3], "sysid = 11"),
                      "agents[1].sysid", "other than the station's (11)"),
}


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
def test_bad_config_exits_2_naming_file_and_key_before_any_port(case, tmp_path, monkeypatch,
                                                                capsys):
    make, key, reason = BAD_CONFIGS[case]
    cfg = _write(tmp_path, make(tmp_path))
    opened = []
    monkeypatch.setattr(mavutil, "mavlink_connection",
                        lambda *a, **kw: opened.append(a) or pytest.fail("port opened"))
    out = tmp_path / "run"
    rc = cli.main(["gcs", "--config", str(cfg), "--out", str(out), "--no-status"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and opened == [] and not out.exists()
    assert err.startswith(f"mavswarm gcs: {cfg}: {key}: ") and reason in err, err
    assert len(err.splitlines()) == 1
    with pytest.raises(ConfigError) as e:
        load_gcs_config(cfg)
    assert (e.value.source, e.value.key) == (str(cfg), key)


def test_bad_config_process_exit_status(tmp_path):
    cfg = _write(tmp_path, chain_toml([1, 2, 3], "retries = 3"))
    p = subprocess.run([sys.executable, "-m", "sitl.cli", "gcs", "--config", str(cfg),
                        "--no-status"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [
        f"mavswarm gcs: {cfg}: gcs.retries: unknown key (expected one of "
        f"{sorted(runtime.GCS_KEYS)})"]


def test_example_config_and_connection_strings():
    gf = load_gcs_config(REPO / "groundstation" / "examples" / "gcs.toml")
    c = gf.config
    assert (c.period_s, c.board, c.retry_s, c.wait_s, c.heartbeat_timeout_s, c.sysid) == \
        (13.0, "hm-trp", 0.5, 2.0, 5.0, 255)
    assert c.min_level_dbm == 17.0 and c.request.settings.links == ((0, 1), (1, 2))
    assert [(a.id, a.sysid, a.port) for a in c.agents] == [(0, 10, "agent0"), (1, 11, "agent1"),
                                                           (2, 12, "agent2")]
    assert gf.conns["agent2"] == "udpin:0.0.0.0:14652" and c.forward_port == "forward"
    assert gf.conns["forward"] == "udpout:127.0.0.1:14550" and c.signing_key is None
    assert parse_conn("/dev/ttyUSB0:115200") == ("serial", "/dev/ttyUSB0", {"baud": 115200})
    assert parse_conn("/dev/ttyUSB0,57600")[2] == {"baud": 57600}
    assert parse_conn("/dev/serial/by-id/usb-SiK") == ("serial", "/dev/serial/by-id/usb-SiK",
                                                      {"baud": 57600})
    assert parse_conn("tcpin:0.0.0.0:5760")[0] == "tcpin"
    for bad in ("udpin:14550", "tcp:host:99999", "serial0", "udpin:h:p"):
        with pytest.raises(ValueError):
            parse_conn(bad)


# ---------------------------------------------------------------------------------------------
# 2. end to end over UDP loopback, signed
def test_gcs_process_plans_for_scripted_agents_over_udp(tmp_path):
    t_start = time.monotonic()
    ports = free_udp_ports(3)
    fwd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fwd.bind(("127.0.0.1", 0))
    _key(tmp_path)
    cfg = _write(tmp_path, chain_toml(
        ports, f'key_file = "swarm.key"\nforward = "udpout:127.0.0.1:{fwd.getsockname()[1]}"'))
    out = tmp_path / "run"
    proc = start_gcs(cfg, out, "--duration", "12")
    swarm = Swarm(ports, KEY, fwd)
    try:
        swarm.pump(lambda: proc.poll() is not None, 40.0)
        rc = proc.wait(10)
        swarm.drain_forward()
    finally:
        stop_process(proc)
        swarm.close()
        fwd.close()
    log_text = output(out)
    assert rc == 0, log_text
    elapsed = time.monotonic() - t_start
    assert elapsed < 25.0
    agents = swarm.agents
    assert swarm.k >= 3, log_text
    assert all(a.bad == 0 for a in agents.values())
    # every period the agents reported in (but the last, maybe cut by --duration): one PLAN
    # (feasible) per agent and period, resends stopped by the acks, one ROUTE per PLAN
    done = [k for k in range(1, swarm.k + 1) if all(a.of(k)[0] for a in agents.values())]
    assert done[:2] == [1, 2] and len(done) >= swarm.k - 1, (done, log_text)
    for k in done:
        for i, a in agents.items():
            plans, routes = a.of(k)
            assert 1 <= len(plans) <= 2 and all(p.feasible for p in plans), (k, i, plans)
            assert len(routes) == len(plans) and all(r.dest == 0 for r in routes)
        assert dict(agents[1].of(k)[1][0].hops) == pytest.approx({0: 2.0}, abs=1e-3)
        assert dict(agents[2].of(k)[1][0].hops) == pytest.approx({1: 1.0}, abs=1e-3)
        assert agents[0].of(k)[1][0].hops == ()
        assert (agents[0].of(k)[0][0].east, agents[0].of(k)[0][0].north) == (0.0, 0.0)
    # the robots moved outwards, within the trust region each period
    assert agents[1].pos[0] > 60.0 and agents[2].pos[0] > 120.0
    # run directory: plan files that check, metrics, tlogs, status, events
    plans = sorted(out.glob("plan-*.json"))
    assert {int(p.stem.split("-")[1]) for p in plans} >= set(done)
    for path in plans:
        k = int(path.stem.split("-")[1])
        plan = read_plan(path)
        current = {0: START[0], 1: agents[1].sent[k], 2: agents[2].sent[k]}
        assert plan.feasible and check_plan(plan, current, TRUST, tol=1e-4) == [], path
    metrics = json.loads((out / METRICS_FILE).read_text())
    assert [r["period"] for r in metrics] == list(range(1, len(metrics) + 1))
    assert all(r["feasible"] and r["snapped_feasible"] for r in metrics)
    assert all(r["agents_reported"] == [1, 2] and r["agents_lost"] == [] for r in metrics)
    acked = [r for r in metrics if r["period"] in done]
    assert all(r["acks"] == {"0": 0, "1": 0, "2": 0} for r in acked)
    assert sum(r["retries"] for r in metrics) <= len(metrics)
    for i in range(3):
        kinds = tlog_types(out / f"gcs-agent{i}.tlog")
        assert kinds["HEARTBEAT"] >= 2 * 9 and kinds["TUNNEL"] >= 3 * len(done), kinds
    status = json.loads((out / "status.json").read_text())
    assert status["in_force_period"] == metrics[-1]["period"]
    assert status["projection"]["feasible"] and status["projection"]["iterations"] >= 1
    assert all(status["agents"][str(i)]["custom_mode"] == 3 for i in range(3))
    assert status["agents"]["1"]["state"] == "period"
    assert status["links"]["agent1"]["unsigned_rejected"] == 0
    assert status["links"]["agent1"]["bad_signature"] == 0
    events = json.loads((out / "events.json").read_text())
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "started" and kinds[-1] == "stopped" and events[-1]["detail"] == \
        "duration"
    assert sorted(e["detail"].split()[1] for e in events if e["kind"] == "agent_heard") == \
        ["0", "1", "2"]
    desc = json.loads((out / "gcs.json").read_text())
    assert desc["ports"]["agent1"]["local"] == f"127.0.0.1:{ports[1]}"
    assert desc["signing_key_fingerprint"] is not None
    # one line per projection on stdout
    lines = [ln for ln in log_text.splitlines() if ln.startswith("period ")]
    assert len(lines) == len(metrics) and ": feasible," in lines[0]
    # the forward port got the agents' frames: their heartbeats, XHATs and acks (signed)
    fwd_msgs = M.MAVLink(None).parse_buffer(bytes(swarm.forwarded)) or []
    hb = [m for m in fwd_msgs if m.get_type() == "HEARTBEAT"]
    assert {m.get_srcSystem() for m in hb} == {10, 11, 12} and len(hb) >= 3 * 9
    assert sum(m.get_type() == "TUNNEL" for m in fwd_msgs) >= 2 * len(done) + 3 * len(done)


# ---------------------------------------------------------------------------------------------
# 3. stopped mid-run: outputs readable
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_stopped_mid_run_leaves_readable_outputs(tmp_path, sig):
    ports = free_udp_ports(3)
    cfg = _write(tmp_path, chain_toml(ports))
    out = tmp_path / "run"
    proc = start_gcs(cfg, out)
    swarm = Swarm(ports)

    def projected() -> bool:
        try:
            return len(json.loads((out / METRICS_FILE).read_text())) >= 1 and \
                (out / "status.json").exists()
        except (OSError, ValueError):
            return proc.poll() is not None

    try:
        swarm.pump(projected, 30.0)
        swarm.pump(lambda: False, 1.2)      # past the next once-a-second flush
        assert proc.poll() is None, output(out)
        rc = stop_process(proc, sig, timeout=10)
    finally:
        stop_process(proc)
        swarm.close()
    metrics = json.loads((out / METRICS_FILE).read_text())
    assert metrics and metrics[0]["period"] == 1 and metrics[0]["feasible"]
    status = json.loads((out / "status.json").read_text())
    assert status["agents"]["1"]["xhat"]["period"] >= 1
    events = json.loads((out / "events.json").read_text())
    for i in range(3):
        frames, left = tlog_frames(out / f"gcs-agent{i}.tlog")
        assert len(frames) >= 4
        assert all(abs(stamp / 1e6 - time.time()) < 120 for stamp, _ in frames)
        parsed = M.MAVLink(None).parse_buffer(b"".join(f for _, f in frames)) or []
        assert len(parsed) == len(frames) and not any(m.get_type() == "BAD_DATA"
                                                      for m in parsed)
        kinds = tlog_types(out / f"gcs-agent{i}.tlog")
        assert kinds["HEARTBEAT"] >= 2 and kinds.get("TUNNEL", 0) >= 2
        if sig == signal.SIGTERM:
            assert left == 0
    if sig == signal.SIGTERM:
        assert rc == 0, output(out)
        assert events[-1] == {**events[-1], "kind": "stopped", "detail": "SIGTERM"}
    else:
        assert rc == -signal.SIGKILL


# ---------------------------------------------------------------------------------------------
# a failing port: logged, reopened every second, the loop goes on
def test_failed_tcp_port_is_reopened(tmp_path):
    ports = free_udp_ports(3)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        tcp = s.getsockname()[1]
    agents = _three_agents(conns=(f"udpin:127.0.0.1:{ports[0]}", f"tcp:127.0.0.1:{tcp}",
                                  f"udpin:127.0.0.1:{ports[2]}"))
    gf = load_gcs_config(_write(tmp_path, chain_toml(ports, agents=agents)))
    got = bytearray()
    stop = threading.Event()

    def server() -> None:
        time.sleep(1.3)                        # refused at first
        with socket.socket() as ls:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind(("127.0.0.1", tcp))
            ls.listen(1)
            ls.settimeout(5.0)
            c, _ = ls.accept()
            c.settimeout(0.1)
            end = time.monotonic() + 1.5
            while time.monotonic() < end:      # the station's heartbeats arrive
                with contextlib.suppress(TimeoutError):
                    got.extend(c.recv(4096))
            c.close()                          # closed by the peer: reopened again
            c, _ = ls.accept()
            stop.wait(5.0)
            c.close()

    th = threading.Thread(target=server, daemon=True)
    th.start()
    rt = GcsRuntime(gf, tmp_path / "run", duration_s=6.0)
    assert rt.serve() == 0
    stop.set()
    th.join(5)
    kinds = [(e["kind"], e["detail"].split()[0]) for e in rt.events
             if e["kind"].startswith("port")]
    assert kinds == [("port_failed", "agent1"), ("port_reopened", "agent1"),
                     ("port_failed", "agent1"), ("port_reopened", "agent1")], rt.events
    assert "ConnectionRefusedError" in rt.events[1]["detail"] or \
        "refused" in rt.events[1]["detail"].lower()
    assert "closed by the peer" in [e for e in rt.events if e["kind"] == "port_failed"][1][
        "detail"]
    hb = [m for m in (M.MAVLink(None).parse_buffer(bytes(got)) or [])
          if m.get_type() == "HEARTBEAT"]
    assert hb and all(m.get_srcSystem() == 255 for m in hb)
    st = json.loads((tmp_path / "run" / "status.json").read_text())
    assert st["ports"]["agent1"]["opened"] == 2 and st["ports"]["agent1"]["errors"] >= 2


# ---------------------------------------------------------------------------------------------
# 4. the status view: a pure function of the status dict
CANNED: dict[str, Any] = {
    "t": 100.0,
    "agents": {
        "0": {"port": "agent0", "sysid": 10, "fixed": True, "alive": True,
              "last_heartbeat_t": 99.5, "custom_mode": 3, "system_status": 4, "position": None,
              "xhat": None, "ack": {"period": 4, "result": 0, "t": 98.0},
              "estimate": [0.0, 0.0], "state": "period"},
        "1": {"port": "agent1", "sysid": 11, "fixed": False, "alive": True,
              "last_heartbeat_t": 99.8, "custom_mode": 2, "system_status": 4, "position": None,
              "xhat": {"period": 4, "east": 81.25, "north": 3.5, "east_hat": 96.25,
                       "north_hat": 8.5, "t": 97.9},
              "ack": {"period": 4, "result": 0, "t": 98.0}, "estimate": [81.25, 3.5]},
        "2": {"port": "agent2", "sysid": 12, "fixed": False, "alive": False,
              "last_heartbeat_t": 80.0, "custom_mode": 9, "system_status": 4, "position": None,
              "xhat": None, "ack": None, "estimate": [120.0, 0.0]},
    },
    "plan": {"period": 4, "requested_t": 97.9, "sent_t": 97.95, "feasible": False,
             "snapped_feasible": False, "objective": None, "agents_lost": [2],
             "ack_latency_s": 0.004, "flows": [{"dest": 0, "demand": 2.0, "planned_in": 1.5}]},
    "projection": {"period": 4, "feasible": False, "snapped_feasible": False,
                   "solve_s": 0.0421, "iterations": 7, "agents_reported": [1],
                   "agents_lost": [2], "retries": 0, "ack_latency_s": 0.004, "unmet": []},
    "in_force_period": 3,
    "ports": {"agent1": {"conn": "udpin:0.0.0.0:14651", "open": True, "bytes_in": 1234,
                         "bytes_out": 567, "errors": 0}},
    "events": [{"t": 20.0, "kind": "agent_lost", "detail": "agent 2: [Errno 1] test"}],
}


def _text(st: dict[str, Any]) -> str:
    con = Console(record=True, width=160, file=io.StringIO(), color_system=None)
    con.print(render_status(st))
    return con.export_text()


def test_status_view_renders_agents_flows_and_the_last_projection():
    text = _text(CANNED)
    rows = {ln.split("│")[1].strip(): ln for ln in text.splitlines()
            if ln.count("│") > 3 and ln.split("│")[1].strip()[:1].isdigit()}
    assert "0 (fixed)" in rows and "1" in rows and "2" in rows
    assert "alive (0.5 s)" in rows["0 (fixed)"] and "3 period" in rows["0 (fixed)"]
    assert "2 ready" in rows["1"] and "81.2, 3.5" in rows["1"] and "96.2, 8.5" in rows["1"]
    assert "k=4 accepted" in rows["1"]
    assert "LOST (20 s)" in rows["2"] and "│ 9 " in rows["2"]     # unknown state: the number
    assert "last projection" in text and "feasible" in text and "NO" in text
    assert "0.042 s" in text and "│ 7 " in text
    assert "flows" in text and "1.5" in text and "demanded" in text
    assert "udpin:0.0.0.0:14651" in text and "1234" in text
    assert "agent 2: [Errno 1] test" in text        # not read as markup
    # a fresh station (nothing heard, no projection), and the JSON as status.json has it
    empty = {"t": None, "agents": {"1": {**CANNED["agents"]["1"], "alive": False,
                                         "last_heartbeat_t": None, "custom_mode": None,
                                         "xhat": None, "ack": None}},
             "plan": None, "projection": None, "in_force_period": None}
    text = _text(json.loads(json.dumps(empty)))
    assert "never heard" in text and "none yet" in text


def test_projection_line():
    rec = {"period": 5, "feasible": True, "snapped_feasible": True, "agents_reported": [1, 2],
           "agents_lost": [], "solve_s": 0.0123, "iterations": 3,
           "flows": [{"dest": 0, "demand": 2.0, "planned_in": 2.0}]}
    assert projection_line(rec) == ("period 5: feasible, reported [1, 2], lost [], solve "
                                    "0.012 s, 3 iterations; flow to 0: 2 of 2")
    assert "INFEASIBLE (planner True, snapped False)" in projection_line(
        {**rec, "snapped_feasible": False})


def test_key_file_relative_to_the_config(tmp_path, monkeypatch):
    (tmp_path / "cfg").mkdir()
    key = tmp_path / "cfg" / "swarm.key"
    key.write_bytes(KEY)
    os.chmod(key, 0o600)
    cfg = _write(tmp_path / "cfg", chain_toml([1, 2, 3], 'key_file = "swarm.key"'))
    monkeypatch.chdir(tmp_path)
    gf = load_gcs_config(cfg)
    assert gf.config.signing_key == KEY and len(gf.key_fingerprint) == 16
