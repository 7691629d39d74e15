"""The SiK emulation against the two real reference flights' RADIO_STATUS logs (conftest.py).

Endpoint B flies the real flight's distance profile (``dist_3d_m`` of each CSV row, at the
CSV's times); the channel is ``radio_sim.channel.ChannelModel`` with its defaults (log-distance
path loss, correlated shadowing, Rayleigh fading), sampled every ``STEP_S``; endpoint A (the
ground side) sends HEARTBEATs at 1 Hz, B sends its own heartbeat and a position stream.  The
RADIO_STATUS stream that A's radio emits is compared with the real one.  The CSVs are read in
place.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from radio_sim.channel import ChannelModel
from radio_sim.sik import SikLink

STEP_S = 0.25
OUTAGE = (300.0, 330.0)  # seconds after the start of the flight, gain far too low


def _flight(path: Path) -> tuple[np.ndarray, np.ndarray]:
    t, d = [], []
    last = 1.0
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row["dist_3d_m"]:
                last = float(row["dist_3d_m"])
            t.append(float(row["time_unix_s"]))
            d.append(last)
    t_arr = np.asarray(t)
    return t_arr - t_arr[0], np.maximum(np.asarray(d), 1.0)


def _simulate(t_rows: np.ndarray, d_rows: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    channel = ChannelModel(2, seed=seed)
    link = SikLink.from_preset("ubc-2018", seed=seed)
    mav_a = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav_b = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    rows: list[tuple[float, ...]] = []
    i = 0
    k = 0
    t = 0.0
    d_now = d_rows[0]
    end = t_rows[-1]
    while t <= end:
        while i < t_rows.size and t_rows[i] <= t:
            d_now = d_rows[i]
            i += 1
        g = channel.gains_db(t, [[0.0, 0.0], [d_now, 0.0]])[0]
        if OUTAGE[0] <= t < OUTAGE[1]:
            link.set_channel(t, -200.0, -200.0)
        else:
            link.set_channel(t, g[0, 1], g[1, 0])
        if k % 4 == 0:
            link.send("a", mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav_a), t)
            link.send("b", mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav_b), t)
        link.send("b", mavlink2.MAVLink_global_position_int_message(
            int(t * 1000), 0, 0, 0, 0, 0, 0, 0, 0).pack(mav_b), t)
        for m in parser.parse_buffer(link.receive("a", t)) or []:
            if m.get_type() == "RADIO_STATUS":
                rows.append((t, d_now, m.rssi, m.remrssi, m.noise, m.remnoise, m.txbuf,
                             m.rxerrors, m.fixed))
        t += STEP_S
        k += 1
    a = np.asarray(rows, dtype=float)
    names = ("t", "d", "rssi", "remrssi", "noise", "remnoise", "txbuf", "rxerrors", "fixed")
    return {n: a[:, j] for j, n in enumerate(names)}


def _slope(d: np.ndarray, v: np.ndarray, d_min: float) -> float:
    m = d >= d_min
    return float(np.polyfit(np.log10(d[m]), v[m], 1)[0])


@pytest.fixture(scope="module")
def flights(radio_status_dir: Path) -> list[dict]:
    stats = json.loads((radio_status_dir / "stats.json").read_text())
    out = []
    for k, csv_path in enumerate(sorted(radio_status_dir.glob("*.radio_status.csv"))):
        t, d = _flight(csv_path)
        real = next(s for s in stats if csv_path.name.startswith(s["file"].removesuffix(".tlog")))
        out.append({"real": real, "sim": _simulate(t, d, seed=100 + k), "t": t})
    assert len(out) == 2
    return out


def _outside_outage(s: dict[str, np.ndarray]) -> np.ndarray:
    return (s["t"] < OUTAGE[0]) | (s["t"] > OUTAGE[1] + 5.0)


def test_report_rate_is_the_heartbeat_rate(flights):
    for f in flights:
        gaps = np.diff(f["sim"]["t"])
        assert 0.9 <= float(np.median(gaps)) <= 1.1
        assert abs(float(np.median(gaps)) - f["real"]["interarrival_median_s"]) < 0.1
        # one report per heartbeat over the whole flight
        assert f["sim"]["t"].size == pytest.approx(f["t"][-1], rel=0.02)


def test_rssi_falls_like_the_real_radio_per_decade(flights):
    real = [f["real"][k]["slope_per_decade"] for f in flights
            for k in ("rssi_vs_log10d_ge5m", "rssi_vs_log10d_ge10m")]
    lo, hi = min(real) - 5.0, max(real) + 5.0   # -81 .. -51.5 raw units per decade
    for f in flights:
        s = f["sim"]
        m = _outside_outage(s)
        for d_min in (5.0, 10.0):
            slope = _slope(s["d"][m], s["rssi"][m], d_min)
            assert lo <= slope <= hi, (d_min, slope)


def test_noise_within_the_real_range(flights):
    lo = min(f["real"]["noise"]["min"] for f in flights)
    hi = max(f["real"]["noise"]["max"] for f in flights)
    for f in flights:
        s = f["sim"]
        m = _outside_outage(s)
        noise = s["noise"][m]
        assert lo <= float(np.median(noise)) <= hi
        assert lo <= float(np.percentile(noise, 5)) and float(np.percentile(noise, 95)) <= hi
        remnoise = s["remnoise"][m & (s["remnoise"] > 0)]
        assert lo <= float(np.median(remnoise)) <= hi


def test_preset_reproduces_the_rssi_remrssi_asymmetry(flights):
    for f in flights:
        s = f["sim"]
        m = _outside_outage(s) & (s["remrssi"] > 0)
        assert 20 <= float(np.median(s["remrssi"][m])) <= 50
        rem_slope = _slope(s["d"][m], s["remrssi"][m], 5.0)
        assert -15.0 <= rem_slope <= 0.0   # real: -2.5 .. -12.6 per decade
        assert float(np.median(s["rssi"][m])) > float(np.median(s["remrssi"][m])) + 30


def test_outage_reports_zero_remote_values_and_keep_local_rssi(flights):
    for f in flights:
        s = f["sim"]
        during = (s["t"] > OUTAGE[0] + 4.0) & (s["t"] < OUTAGE[1])
        assert during.sum() >= 20
        assert np.all(s["remrssi"][during] == 0) and np.all(s["remnoise"][during] == 0)
        assert np.all(s["rssi"][during] > 0)
        # flat: the radio keeps its last reading while it hears nothing
        assert float(np.ptp(s["rssi"][during][3:])) <= 2.0
        after = s["t"] > OUTAGE[1] + 5.0
        assert np.all(s["remrssi"][after][:50] > 0)


def test_counters_and_byte_range_like_real_radios(flights):
    for f in flights:
        s = f["sim"]
        for k in ("rssi", "remrssi", "noise", "remnoise"):
            assert np.all(s[k] != 255)
        assert np.all(np.diff(s["rxerrors"]) >= 0) and np.all(np.diff(s["fixed"]) >= 0)
        assert np.all(s["fixed"] == 0)   # ECC is off by default
        assert float(np.median(s["txbuf"])) == 100.0
