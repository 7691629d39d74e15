"""``mavswarm demo``: the end-to-end simulated run and its outputs."""

from __future__ import annotations

import csv
import json

import pytest
from pymavlink import mavutil

from sitl.cli import build_parser, main
from sitl.demo import run_demo


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return run_demo(out, seed=3, max_distance_m=120.0)


def test_demo_flies_the_mission_over_the_emulated_link(demo_run):
    d = demo_run.data
    assert d["final_state"] == "done"
    assert d["max_distance_m"] == pytest.approx(120.0, abs=3.0)
    texts = [e[1] for e in d["events"]]
    for step in ("streams accepted", "GUIDED accepted", "arm accepted", "takeoff accepted",
                 "landed and disarmed"):
        assert step in texts
    # Arming was refused until the EKF was ready, and the script retried.
    assert any(t.startswith("vehicle: PreArm") for t in texts)
    assert d["realtime_factor"] > 20.0


def test_demo_radio_status_stream_looks_like_a_sik_radio(demo_run):
    rs = demo_run.data["radio_status"]
    assert rs["reports"] == pytest.approx(demo_run.data["simulated_s"], rel=0.1)
    assert rs["interarrival_s"]["median"] == pytest.approx(1.0, abs=0.1)
    slope = rs["rssi_vs_log10d_from_10m"]["slope_per_decade"]
    assert -85.0 < slope < -45.0
    assert rs["rssi"]["count_255"] == 0


def test_demo_outputs_replay_and_parse(demo_run):
    run = demo_run.run_dir
    for name in demo_run.data["files"]:
        assert (run / name).stat().st_size > 0
    conn = mavutil.mavlink_connection(str(run / "ground.tlog"), dialect="ardupilotmega")
    kinds: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
    conn.close()
    assert kinds["RADIO_STATUS"] > 50 and kinds["GLOBAL_POSITION_INT"] > 100
    assert kinds.get("BAD_DATA", 0) == 0
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == len(json.loads((run / "metrics.json").read_text()))
    assert float(rows[-1]["t_s"]) == pytest.approx(demo_run.data["simulated_s"], abs=1.5)
    report = json.loads((run / "report.json").read_text())
    assert report["final_state"] == "done"


def test_demo_is_deterministic(demo_run, tmp_path):
    run_demo(tmp_path, seed=3, max_distance_m=120.0)
    for name in ("ground.tlog", "vehicle.tlog", "metrics.csv"):
        assert (tmp_path / name).read_bytes() == (demo_run.run_dir / name).read_bytes()
    other = run_demo(tmp_path / "other", seed=4, max_distance_m=120.0)
    assert (tmp_path / "other" / "ground.tlog").read_bytes() != \
        (demo_run.run_dir / "ground.tlog").read_bytes()
    assert other.data["final_state"] == "done"


def test_cli_lists_commands_and_runs_demo(tmp_path, capsys):
    help_text = build_parser().format_help()
    assert "demo" in help_text and "radio-stats" in help_text
    assert main(["demo", "--out", str(tmp_path), "--max-distance", "40", "--seed", "2",
                 "--periods", "3"]) == 0
    out = capsys.readouterr().out
    assert "mission: done" in out and str(tmp_path / "radio") in out
    assert "mavswarm sim rates: fig3, 3 periods" in out
    assert (tmp_path / "swarm" / "rates.png").stat().st_size > 0
    assert main(["radio-stats", str(tmp_path / "radio" / "ground.tlog")]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["reports"] > 10


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert main(["radio-stats", str(tmp_path / "missing.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(ValueError, match="max_distance_m"):
        run_demo(tmp_path, max_distance_m=-5.0)
