"""The RADIO_STATUS analyser against the reference flights, and the tlog writer."""

from __future__ import annotations

import json

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.radiostats import radio_stats, read_radio_status
from sitl.tlog import TlogWriter


@pytest.fixture(scope="module")
def reference(radio_status_dir):
    stats = json.loads((radio_status_dir / "stats.json").read_text())
    return {s["file"]: s for s in stats}


def test_analyser_reproduces_reference_statistics(radio_status_dir, reference):
    # The same yardstick is later applied to simulated tlogs, so it must read real ones right.
    for name, ref in reference.items():
        s = radio_stats(radio_status_dir / name)
        assert s["reports"] == ref["radio_status_count"]
        assert s["interarrival_s"]["median"] == pytest.approx(ref["interarrival_median_s"],
                                                               abs=1e-3)
        assert s["gaps_over_3s"] == ref["gaps_over_3s"]
        assert s["remote_zero_reports"] == ref["remote_zero_reports"]
        for field in ("rssi", "noise", "txbuf"):
            assert s[field]["median"] == ref[field]["median"]
            assert s[field]["min"] == ref[field]["min"]
            assert s[field]["max"] == ref[field]["max"]
        for cut in ("5", "10"):
            mine = s[f"rssi_vs_log10d_from_{cut}m"]
            theirs = ref[f"rssi_vs_log10d_ge{cut}m"]
            assert mine["n"] == theirs["n"]
            assert mine["slope_per_decade"] == pytest.approx(theirs["slope_per_decade"], abs=0.1)
            assert mine["r"] == pytest.approx(theirs["pearson_r"], abs=0.01)
        assert s["rxerrors_decreases"] == 0 and s["fixed_decreases"] == 0


def test_tlog_writer_round_trips_through_pymavlink(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=51, srcComponent=68)
    path = tmp_path / "x.tlog"
    with TlogWriter(path, epoch_s=1_700_000_000.0) as w:
        for k in range(5):
            msg = mavlink2.MAVLink_radio_status_message(100 + k, 40, 90, 20, 18, k, 0)
            w.write_frame(msg.pack(mav), t_s=float(k))
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    got = []
    while (m := conn.recv_match(type="RADIO_STATUS")) is not None:
        got.append((m._timestamp, m.rssi, m.rxerrors))
    conn.close()
    assert [g[1] for g in got] == [100, 101, 102, 103, 104]
    assert got[3][0] == pytest.approx(1_700_000_003.0, abs=1e-6)
    c = read_radio_status(path)
    assert list(c["rssi"]) == [100, 101, 102, 103, 104]
