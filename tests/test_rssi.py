"""The onboard RSSI pipeline: decoding, validity, twins, filtering; and over the real flights."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.rssi import FilterParams, GainFilter, LinkGains, ReportDecoder
from sitl.radiostats import read_radio_status

M = mavlink2


def _report(rssi=120, remrssi=100, txbuf=100, noise=20, remnoise=19, rxerrors=0, fixed=0,
            src=(51, 68), kind="RADIO_STATUS"):
    mav = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    cls = M.MAVLink_radio_status_message if kind == "RADIO_STATUS" else M.MAVLink_radio_message
    frame = cls(rssi, remrssi, txbuf, noise, remnoise, rxerrors, fixed).pack(mav)
    rx = M.MAVLink(None)
    return rx.parse_buffer(frame)[0]


def test_units_twins_validity_and_sources():
    dec = ReportDecoder("link1-2")
    r = dec.accept(_report(rssi=120, noise=20, remrssi=100, remnoise=19), 10.0)
    assert r.h_in_db == pytest.approx(100 / 1.9) and r.h_out_db == pytest.approx(81 / 1.9)
    # The legacy twin 0.05 s later is dropped; the same values a second later are a new report.
    assert dec.accept(_report(kind="RADIO", rssi=120, noise=20, remrssi=100, remnoise=19),
                      10.05) is None
    assert dec.accept(_report(rssi=120, noise=20, remrssi=100, remnoise=19), 11.0) is not None
    # Far radio unheard: remote direction invalid, local still used.
    r = dec.accept(_report(remrssi=0, remnoise=0), 12.0)
    assert r.h_out_db is None and r.h_in_db is not None
    assert dec.accept(_report(rssi=255), 13.0) is None
    assert dec.accept(_report(src=(1, 1)), 14.0) is None
    assert dec.accept(_report(txbuf=150), 15.0) is None
    hb = M.MAVLink(None).parse_buffer(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(
        M.MAVLink(None, 51, 68)))[0]
    assert dec.accept(hb, 16.0) is None
    c = dec.counters
    assert (c.accepted, c.twins, c.remote_unheard, c.invalid, c.wrong_source) == (3, 1, 1, 2, 1)


def test_filter_converges_gates_outliers_and_resets():
    rng = np.random.default_rng(3)
    f = GainFilter(FilterParams(q_db2_per_s=0.1, r_db2=4.0, settle_s=2.0))
    for k in range(60):
        z = 30.0 + rng.normal(0, 2.0)
        if k == 30:
            assert not f.update(80.0, float(k))   # one corrupted reading is gated out
            continue
        f.update(z, float(k))
    mean, var = f.estimate
    assert mean == pytest.approx(30.0, abs=1.0) and var < 1.5
    assert 1 <= f.rejected <= 3 and f.reinits == 0
    # A real change (a move) shows up as a run of rejections and a restart at the new level.
    for k in range(60, 70):
        f.update(10.0 + rng.normal(0, 2.0), float(k))
    assert f.estimate[0] == pytest.approx(10.0, abs=2.0) and f.reinits == 1
    # After a reset, readings during the settle time are ignored.
    f.reset(100.0)
    assert f.estimate is None
    assert not f.update(50.0, 101.0)
    assert f.update(50.0, 102.5) and f.estimate[0] == 50.0
    assert not f.update(float("nan"), 103.0)


def _pipeline_over(path):
    """Every RADIO_STATUS and RADIO of a real tlog through LinkGains, in log order."""
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    link = LinkGains(name=path.name)
    rows = []
    while (m := conn.recv_match(type=["RADIO_STATUS", "RADIO"])) is not None:
        r = link.feed(m, m._timestamp)
        if r is not None:
            rows.append((r.t, link.h_in.estimate[0], r.h_in_db, r.remote_valid))
    conn.close()
    return link, np.array(rows, dtype=float)


def _slope(d, v, d_min):
    m = np.isfinite(d) & (d >= d_min)
    return float(np.polyfit(np.log10(d[m]), v[m], 1)[0])


def test_pipeline_over_the_real_flights(radio_status_dir):
    """The filtered gain falls with distance as the logs do.

    The logs' range is taken in the pipeline's own unit from the raw reports ((rssi - noise) /
    1.9 against log10 distance, both flights, cut-offs 5 and 10 m: about -30.2 to -40.6 dB per
    decade).  The filter's lag on a vehicle flying at several m/s flattens a slope by up to
    1.3 dB/decade (first flight, 10 m cut-off), so the bounds carry a 1.5 dB/decade margin, and
    each flight's filtered slope must also stay within 1.5 dB/decade of its raw one.
    """
    results = []
    for path in sorted(radio_status_dir.glob("*.tlog")):
        link, rows = _pipeline_over(path)
        cols = read_radio_status(path)
        idx = np.clip(np.searchsorted(cols["t"], rows[:, 0]), 0, len(cols["t"]) - 1)
        d = cols["dist_m"][idx]
        c = link.decoder.counters
        assert c.accepted == len(cols["t"]) and c.twins >= c.accepted - 1
        # 0/0 outages flagged: 47 on the first flight, none on the second (stats.json).
        assert c.remote_unheard == int((rows[:, 3] == 0).sum())
        results.append((path.name, c.remote_unheard,
                        [(_slope(d, rows[:, 1], dm), _slope(d, rows[:, 2], dm)) for dm in (5, 10)]))
    assert [r[1] for r in results] == [47, 0]
    raw = [s[1] for r in results for s in r[2]]
    lo, hi = min(raw), max(raw)
    assert -42.0 < lo < -38.0 and -32.0 < hi < -28.0   # the logs' own range, as documented
    for _name, _outages, slopes in results:
        for filtered, unfiltered in slopes:
            assert lo - 1.5 <= filtered <= hi + 1.5
            assert abs(filtered - unfiltered) <= 1.5
