"""``mavswarm agent``: configuration checks, connection strings, and the process on a harness.

The helpers here (``AgentProcess``, ``write_toml``, ``agent_config``) are shared with
``test_hil.py``, ``test_autopilot.py`` and ``test_bringup.py``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from onboard.config import ConfigError, load_agent_config, parse_agent_config
from onboard.mavsdk_util import mavsdk_url
from onboard.runtime import AgentRuntime, AgentStartError, split_serial
from tests.conftest import stop_process
from tests.test_harness import REPO, HarnessProcess

ORIGIN = {"lat": 49.2574, "lon": -123.2432, "alt": 80.0}


# ---------------------------------------------------------------------------------------------
# helpers
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    """A small TOML writer: top-level scalars, then one table per dict value."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def agent_config(aid: int, origin: dict[str, float] | None = None, **tables: Any) -> dict:
    """A config document: id, origin, and any tables/keys given."""
    return {"id": aid, **{k: v for k, v in tables.items() if not isinstance(v, dict)},
            "origin": origin or ORIGIN, **{k: v for k, v in tables.items() if isinstance(v, dict)}}


class AgentProcess:
    """``mavswarm agent`` in a subprocess; ``stop()`` sends SIGINT and waits (kills by PID)."""

    def __init__(self, out: Path, config: Path, autopilot: str, radios: list[str] = (),
                 events: str | None = None, env: dict[str, str] | None = None) -> None:
        self.out = out
        cmd = [sys.executable, "-m", "sitl.cli", "-v", "agent", "--autopilot", autopilot,
               "--config", str(config), "--out", str(out)]
        for r in radios:
            cmd += ["--radio", r]
        if events:
            cmd += ["--events", events]
        self.log = open(out.parent / f"{out.name}.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **(env or {})})

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return Path(self.log.name).read_text()

    def wait_for(self, pred: Any, timeout: float, what: str) -> None:
        """Poll ``pred()`` until true; fails with the agent's output on timeout or exit."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                if pred():
                    return
            except (OSError, ValueError, KeyError):
                pass   # a file not written yet
            if self.proc.poll() is not None:
                raise AssertionError(f"agent exited ({self.proc.returncode}) before {what}:\n"
                                     f"{self.output()[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} after {timeout} s:\n{self.output()[-3000:]}")
            time.sleep(0.1)

    def json(self, name: str) -> Any:
        return json.loads((self.out / name).read_text())

    def kinds(self) -> list[str]:
        return [e["kind"] for e in self.json("events.json")]

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int | None:
        rc = stop_process(self.proc, sig, timeout)
        if not self.log.closed:
            self.log.close()
        return rc


# ---------------------------------------------------------------------------------------------
# configuration
def test_example_config_loads_with_documented_values():
    af = load_agent_config(REPO / "onboard" / "examples" / "agent.toml")
    c = af.config
    assert (c.id, c.sysid, af.backend) == (2, 2, "mavlink")
    assert af.radio_ports == ("radio1", "radio3")
    assert dict(c.radios) == {"radio1": 1, "radio3": 3}
    assert c.timing.period_s == pytest.approx(33.5)
    assert (c.clock.reference, c.clock.interval_s, c.clock.step_s) == (1, 2.0, 0.25)
    assert c.mission_start_unix == pytest.approx(1780308000.0)   # 2026-06-01T10:00:00Z
    assert c.algorithm.gamma(0) == pytest.approx(0.15) and c.algorithm.eps(7) == 5.0
    assert c.algorithm.guard and c.algorithm.guard_level_db == c.algorithm.h_1 - 2.0
    assert c.workspace.shape == (4, 2) and c.start == (30.0, 0.0)


def test_px4_example_config_loads():
    af = load_agent_config(REPO / "onboard" / "examples" / "agent-px4.toml")
    assert af.backend == "mavsdk" and af.config.altitude_m == 15.0
    s = af.safety
    assert (s.fence, s.fence_margin_m, s.fence_action) == (True, 10.0, "rtl")
    assert (s.offboard_loss_s, s.offboard_loss_action) == (1.0, "hold")


@pytest.mark.parametrize(("doc", "key", "words"), [
    ({"id": 1}, "origin", "required"),
    ({"id": 1, "origin": ORIGIN, "autopilot": {"fence_action": "boom"}},
     "autopilot.fence_action", "one of"),
    ({"id": 1, "origin": ORIGIN, "autopilot": {"offboard_loss_s": 0.0}},
     "autopilot.offboard_loss_s", ""),
    ({"id": 1, "origin": ORIGIN, "autopilot": {"fence": "yes"}}, "autopilot.fence",
     "true or false"),
    ({"id": 1, "origin": {"lat": 95, "lon": 0}}, "origin.lat", "[-90, 90]"),
    ({"id": 1, "origin": ORIGIN, "flight": {"altitude_m": "high"}}, "flight.altitude_m",
     "finite number"),
    ({"id": 1, "origin": ORIGIN, "radios": {"neighbours": [2, 2]}}, "radios.neighbours",
     "twice"),
    ({"id": 1, "origin": ORIGIN, "radios": {"neighbours": [2], "sysids": [2, 3]}},
     "radios.sysids", "1 system ids"),
    ({"id": 1, "origin": ORIGIN, "timing": {"dwell_s": 0}}, "timing.dwell_s", "positive"),
    ({"id": 1, "origin": ORIGIN, "timing": {"dwell_s": -1, "pairs": 0, "plan_s": 3}},
     "timing.dwell_s", "[0, 3600]"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"penalty": "square"}}, "algorithm.penalty",
     "hinge"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"eps": {"kind": "wild"}}}, "algorithm.eps",
     "wild"),
    ({"id": 1, "origin": ORIGIN, "workspace": {"polygon": [[0, 0], [10, 0], [5, 1],
                                                            [10, 10], [0, 10]]}},
     "workspace.polygon", "convex"),
    ({"id": 1, "origin": ORIGIN, "flight": {"start": [500, 0]},
      "workspace": {"polygon": [[0, 0], [10, 0], [10, 10], [0, 10]]}}, "flight.start",
     "outside"),
    ({"id": 1, "origin": ORIGIN, "autopilot": {"backend": "px4"}}, "autopilot.backend",
     "mavsdk"),
    ({"id": 1, "origin": ORIGIN, "safety": {"max_stp_m": 3}}, "safety.max_stp_m",
     "unknown key"),
    ({"id": 1, "origin": ORIGIN, "extra": 1}, "extra", "unknown key"),
    ({"id": 1, "origin": ORIGIN, "rates": {"demand": {"0": 1.0}}}, "timing.plan_s",
     "plan phase"),
    ({"id": 1, "origin": ORIGIN, "timing": {"plan_s": 3}, "rates": {"demand": {"1": 1.0}}},
     "rates.demand.1", "other than this agent"),
    ({"id": 1, "origin": ORIGIN, "timing": {"plan_s": 3}, "rates": {"demand": {"0": -2}}},
     "rates.demand.0", "[0, 10000]"),
    ({"id": 1, "origin": ORIGIN, "timing": {"pairs": 0}}, "timing", "plan phase"),
    ({"id": 1, "origin": ORIGIN, "timing": {"plan_s": 3, "pairs": 0},
      "rates": {"on_ground_loss": "connectivity"}}, "rates.on_ground_loss", "pairs"),
    ({"id": 1, "origin": ORIGIN, "timing": {"plan_s": 3},
      "rates": {"on_ground_loss": "panic"}}, "rates.on_ground_loss", "hold"),
    # 3 rounds certify 3 hops at most
    ({"id": 1, "origin": ORIGIN, "algorithm": {"floodmin_diameter": 4}},
     "algorithm.floodmin_diameter", "[1, 3]"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"floodmin_team": [2, "3"]}},
     "algorithm.floodmin_team", "vehicle ids"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"floodmin_team": []}},
     "algorithm.floodmin_team", "vehicle ids"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"guard": "yes"}}, "algorithm.guard",
     "true or false"),
    ({"id": 1, "origin": ORIGIN, "algorithm": {"guard_db": float("nan")}}, "algorithm.guard_db",
     "finite"),
    ({"id": 1, "origin": ORIGIN, "clock": {"reference": "base"}}, "clock.reference", "integer"),
    ({"id": 1, "origin": ORIGIN, "clock": {"reference": 1, "slew": 2.0}}, "clock", "(0, 1)"),
    ({"id": 1, "origin": ORIGIN, "clock": {"interval_s": 0}}, "clock.interval_s", "positive"),
    ({"id": 1, "origin": ORIGIN, "clock": {"leader": 1}}, "clock.leader", "unknown key"),
])
def test_config_errors_name_file_key_and_expectation(doc, key, words):
    with pytest.raises(ConfigError) as e:
        parse_agent_config(doc, "team/agent1.toml")
    assert e.value.key == key and words in e.value.expected
    assert str(e.value).startswith(f"team/agent1.toml: {key}: ")


def test_guard_config():
    c = parse_agent_config({"id": 1, "origin": ORIGIN, "algorithm": {"h_1": 20.0}}, "a.toml")
    assert (c.config.algorithm.guard, c.config.algorithm.guard_level_db) == (False, 18.0)
    c = parse_agent_config({"id": 1, "origin": ORIGIN,
                            "algorithm": {"h_1": 20.0, "guard": True, "guard_db": 17}}, "a.toml")
    assert (c.config.algorithm.guard, c.config.algorithm.guard_level_db) == (True, 17.0)


def test_floodmin_team_config():
    c = parse_agent_config({"id": 2, "origin": ORIGIN,
                            "algorithm": {"floodmin_team": [4, 2, 3]}}, "a.toml")
    assert c.config.algorithm.floodmin_team == (2, 3, 4)
    c = parse_agent_config({"id": 2, "origin": ORIGIN}, "a.toml")
    assert c.config.algorithm.floodmin_team is None


def test_rate_mode_config():
    af = parse_agent_config({"id": 3, "origin": ORIGIN,
                             "timing": {"pairs": 0, "plan_s": 3.0, "move_s": 8.0},
                             "rates": {"demand": {"1": 1.5}, "bytes_per_unit": 250.0,
                                       "rto_s": 0.5}}, "a3.toml")
    c = af.config
    assert c.timing.period_s == pytest.approx(2.0 + 3.0 + 8.0)
    assert [p[0] for p in c.timing.phases()] == ["flood", "plan", "move3"]
    assert dict(c.rates.demand) == {1: 1.5}
    assert (c.rates.data.bytes_per_unit, c.rates.data.rto_s) == (250.0, 0.5)
    assert (c.rates.on_ground_loss, c.rates.ground_loss_periods) == ("hold", 2)
    # without --events the agent cannot reach the ground station: refused before connecting
    with pytest.raises(AgentStartError, match="needs --events"):
        AgentRuntime(af, "udpout:127.0.0.1:9", [])


def test_config_error_before_anything_connects(tmp_path):
    bad = write_toml(tmp_path / "bad.toml", {"id": 1, "origin": ORIGIN,
                                             "radios": {"neighbours": [2, 3]}})
    t0 = time.monotonic()
    # two neighbours, one --radio; the autopilot port would block if it were opened
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "agent", "--autopilot",
                        "tcp:127.0.0.1:9", "--radio", "udpout:127.0.0.1:9", "--config",
                        str(bad), "--out", str(tmp_path / "run")], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert f"{bad}: radios.neighbours lists 2 neighbour(s) but 1 --radio" in r.stderr
    assert time.monotonic() - t0 < 10
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "agent", "--autopilot", "tcp:x:1",
                        "--config", str(tmp_path / "missing.toml")], cwd=REPO,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "missing.toml: <file>: no such file" in r.stderr


def test_agent_command_never_loads_the_simulator():
    code = ("import sys; from sitl.cli import build_parser; "
            "a = build_parser().parse_args(['agent', '--autopilot', 'x', '--config', 'y']); "
            "import onboard.runtime, onboard.config; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('sitl', 'radio_sim', 'groundstation')))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    # (sitl.outputs: the run directory's name, standard library only)
    assert r.stdout.strip() == "['sitl', 'sitl.cli', 'sitl.outputs']"


def test_connection_strings():
    assert split_serial("/dev/ttyUSB0:57600") == ("/dev/ttyUSB0", 57600)
    assert split_serial("/dev/pts/7,115200") == ("/dev/pts/7", 115200)
    assert split_serial("/dev/ttyACM0") == ("/dev/ttyACM0", 57600)
    assert split_serial("udpout:127.0.0.1:14550") is None
    assert split_serial("tcp:127.0.0.1:5760") is None
    assert mavsdk_url("udpout:127.0.0.1:14550") == "udpout://127.0.0.1:14550"
    assert mavsdk_url("udpin:0.0.0.0:14540") == "udpin://0.0.0.0:14540"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    assert mavsdk_url("/dev/ttyUSB0:57600") == "serial:///dev/ttyUSB0:57600"


# ---------------------------------------------------------------------------------------------
# the process against a simulated vehicle
def test_agent_over_udp_flies_to_start_and_stops_cleanly_on_sigterm(tmp_path):
    """UDP autopilot link (the harness's GCS port replies to its last sender), no radios."""
    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--stream-rate", "0")
    try:
        ep = h.endpoints
        cfg = write_toml(tmp_path / "a.toml", agent_config(
            1, ep["origin"], flight={"altitude_m": 6.0, "start": [8.0, -6.0]},
            mission_start=time.time() + 3600.0))
        t0 = time.monotonic()
        a = AgentProcess(tmp_path / "agent", cfg, ep["vehicles"][0]["udp"])
        try:
            a.wait_for(lambda: "state to_start -> ready" in a.kinds(), 40, "start position")
            t_ready = time.monotonic() - t0
            # ArduCopter overshoots a 10 m move by ~0.35 m and comes back over seconds
            # (tests/test_moves.py): wait until the vehicle holds the start, not for the
            # moment it passes through it
            near: list[float] = []

            def holding() -> bool:
                if math.dist(a.json("status.json")["position"], (8.0, -6.0)) >= 0.1:
                    near.clear()
                    return False
                near.append(time.monotonic())
                return near[-1] - near[0] >= 2.0

            a.wait_for(holding, 30, "holding the start")
            assert a.stop(signal.SIGTERM) == 0
            time.sleep(1.0)
        finally:
            a.stop()
        st = a.json("status.json")
        ev = a.json("events.json")
        assert [e["kind"] for e in ev][-1] == "stopped" and ev[-1]["detail"] == "SIGTERM"
        # the final state at the stop, and what it stopped in
        assert st["state"] == "stopped" and "state ready -> stopped" in [e["kind"] for e in ev]
        assert st["armed"] is True and st["mode"] == 4 and st["mode_name"] == "GUIDED"
        assert math.dist(st["position"], (8.0, -6.0)) < 0.2
        assert abs(st["rel_alt"] - 6.0) < 0.5
        assert st["ports"]["autopilot"]["bytes_in"] > 1000
        agent_json = a.json("agent.json")
        assert agent_json["ports"]["autopilot"]["conn"] == ep["vehicles"][0]["udp"]
        assert t_ready < 30
        # metrics and tlogs are there and readable
        assert (tmp_path / "agent" / "agent1-autopilot.tlog").stat().st_size > 1000
        assert a.json("metrics.json") == []
    finally:
        h.stop()
    pos = json.loads((tmp_path / "sitl" / "harness.json").read_text())["positions_enu"]["1"]
    # after the stop the vehicle was neither disarmed nor sent elsewhere: it holds at start
    assert math.dist(pos[:2], (8.0, -6.0)) < 0.3 and abs(pos[2] - 6.0) < 0.3


def test_a_fixed_node_runs_without_an_autopilot(tmp_path):
    from onboard.runtime import AgentRuntime, AgentStartError

    doc = {"id": 1, "origin": ORIGIN, "flight": {"fixed": True, "start": [0.0, 0.0]},
           "radios": {"neighbours": [2]}}
    af = parse_agent_config(doc, "base.toml")
    assert af.config.fixed and not af.config.takeoff
    rt = AgentRuntime(af, None, ["udpout:127.0.0.1:9"])
    assert set(rt.ports) == {"radio2"} and rt.agent.state == "ready"
    assert rt.agent.x.tolist() == [0.0, 0.0]
    with pytest.raises(AgentStartError, match="no autopilot"):
        AgentRuntime(af, "tcp:127.0.0.1:9", ["udpout:127.0.0.1:9"])
    with pytest.raises(AgentStartError, match="--autopilot is required"):
        AgentRuntime(parse_agent_config({"id": 1, "origin": ORIGIN}, "a.toml"), None, [])
    with pytest.raises(ConfigError) as e:
        parse_agent_config({"id": 1, "origin": ORIGIN, "flight": {"fixed": True}}, "b.toml")
    assert e.value.key == "flight.start"


def _tlog_count(path: Path) -> int:
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n = 0
    try:
        while mlog.recv_match() is not None:
            n += 1
    finally:
        mlog.close()
    return n


def test_a_killed_agent_leaves_a_readable_run_and_a_restart_keeps_it(tmp_path):
    h = HarnessProcess(tmp_path / "sitl", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0", "--stream-rate", "0")
    out = tmp_path / "agent"
    try:
        ep = h.endpoints
        cfg = write_toml(tmp_path / "a.toml", agent_config(
            1, ep["origin"], flight={"altitude_m": 5.0, "start": [4.0, 3.0]},
            mission_start=time.time() + 3600.0))
        a = AgentProcess(out, cfg, ep["vehicles"][0]["udp"])
        try:
            a.wait_for(lambda: "state bringup -> to_start" in a.kinds(), 40, "takeoff")
            time.sleep(1.5)   # a tlog flush at least
            assert a.stop(signal.SIGKILL) == -signal.SIGKILL
        finally:
            a.stop()
        # killed: every file still parses (JSON written atomically, tlogs to the last frame)
        first = a.json("events.json")
        assert [e["kind"] for e in first][:2] == ["autopilot heartbeat", "armed"]
        assert a.json("status.json")["state"] in ("to_start", "ready")
        n1 = _tlog_count(out / "agent1-autopilot.tlog")
        assert n1 > 20
        b = AgentProcess(out, cfg, ep["vehicles"][0]["udp"])
        try:
            b.wait_for(lambda: b.kinds().count("autopilot heartbeat") >= 2, 30, "restart")
            assert b.stop(signal.SIGTERM) == 0
        finally:
            b.stop()
    finally:
        h.stop()
    ev = json.loads((out / "events.json").read_text())
    assert ev[:len(first)] == first                  # the killed run's events kept, in front
    assert ev[-1]["kind"] == "stopped" and ev[-1]["t_unix"] > first[-1]["t_unix"]
    assert _tlog_count(out / "agent1-autopilot.tlog") > n1   # appended, still one valid log


def test_an_unreadable_earlier_output_is_kept_aside(tmp_path):
    from onboard.runtime import AgentRuntime

    out = tmp_path / "run"
    out.mkdir()
    (out / "events.json").write_text('[{"kind": "arm')          # cut by a power loss
    (out / "metrics.json").write_text('[{"k": 0}]')
    af = parse_agent_config({"id": 1, "origin": ORIGIN, "flight": {"fixed": True,
                                                                   "start": [0.0, 0.0]}},
                            "base.toml")
    rt = AgentRuntime(af, None, [], out=out)
    aside = list(out.glob("events.json.unreadable-*"))
    assert len(aside) == 1 and aside[0].read_text() == '[{"kind": "arm'
    rt.write_outputs(force=True)
    assert json.loads((out / "metrics.json").read_text())[0] == {"k": 0}
    assert (out / "metrics.csv").read_text().splitlines()[1].startswith("0,")
