"""SiK radio pair emulation (radio_sim.sik): reports, loss, buffers, ordering, AT mode."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.sik_boards import board_levels
from radio_sim.sik import SikLink, SikParams, snap_tx_power
from radio_sim.sik_mavlink import MavlinkFramer, heartbeat_version
from radio_sim.units import dbm_to_sik_raw, sik_raw_to_dbm

GOOD_GAIN = -90.0   # -70 dBm at 20 dBm TXPOWER: loss-free


def _mav(sysid: int) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _hb(mav: mavlink2.MAVLink, v1: bool = False) -> bytes:
    return mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav, force_mavlink1=v1)


def _att(mav: mavlink2.MAVLink) -> bytes:
    return mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)


def _parse(buf: bytes) -> list:
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    return [m for m in (p.parse_buffer(buf) or []) if m.get_type() != "BAD_DATA"]


def _drive(link: SikLink, duration: float, step: float = 0.05, hb_a: bool = True,
           hb_b: bool = False, v1: bool = False, att_a: int = 0, att_b: int = 0,
           t0: float = 0.0) -> tuple[list, list, bytes, bytes]:
    """Heartbeats at 1 Hz and ``att_*`` ATTITUDE frames per step; returns timed reports + bytes."""
    ma, mb = _mav(255), _mav(1)
    out_a, out_b, reps_a, reps_b = bytearray(), bytearray(), [], []
    n = round(duration / step)
    per_s = round(1.0 / step)
    for k in range(n):
        t = t0 + k * step
        if k % per_s == 0:
            if hb_a:
                link.send("a", _hb(ma, v1), t)
            if hb_b:
                link.send("b", _hb(mb, v1), t)
        for _ in range(att_a):
            link.send("a", _att(ma), t)
        for _ in range(att_b):
            link.send("b", _att(mb), t)
        for side, buf, reps in (("a", out_a, reps_a), ("b", out_b, reps_b)):
            chunk = link.receive(side, t)
            buf += chunk
            reps += [(t, m) for m in _parse(chunk) if m.get_srcSystem() == 51]
    return reps_a, reps_b, bytes(out_a), bytes(out_b)


def _link(gain: float | None = GOOD_GAIN, seed: int = 1, **kw) -> SikLink:
    link = SikLink(SikParams(**kw), seed=seed)
    link.set_channel(0.0, gain, gain)
    return link


def test_tdm_timing_matches_firmware_formulas():
    link = SikLink()
    # tdm.c at 64 kbps, no ECC: 9 ticks/byte, window 3*(130+248*9), silence 2*130
    assert (link.ticks_per_byte, link.tx_window_width, link.silence_period) == (9, 7086, 260)
    assert link.max_data_packet_length == 248
    ecc = SikLink(SikParams(ecc=True))
    assert ecc.max_data_packet_length == 116 and ecc.ticks_per_byte == 18


def test_reports_parse_with_sik_ids_and_twin():
    reps, reps_b, _, _ = _drive(_link(), 12.0)
    status = [m for _, m in reps if m.get_msgId() == 109]
    legacy = [m for _, m in reps if m.get_msgId() == 166]
    assert 10 <= len(status) <= 13 and len(legacy) == len(status)
    for m in status + legacy:
        assert (m.get_srcSystem(), m.get_srcComponent()) == (51, 68)
    for s, r in zip(status, legacy, strict=True):
        assert (s.rssi, s.remrssi, s.txbuf, s.noise, s.remnoise, s.rxerrors, s.fixed) == (
            r.rssi, r.remrssi, r.txbuf, r.noise, r.remnoise, r.rxerrors, r.fixed)
    assert status[-1].txbuf == 100
    assert reps_b == []  # B sent no heartbeat: its radio reports nothing


def test_units_round_trip_through_the_radio():
    link = _link(gain=-90.0)   # received power -70 dBm both ways
    reps, _, _, _ = _drive(link, 10.0)
    last = [m for _, m in reps if m.get_msgId() == 109][-1]
    expect = dbm_to_sik_raw(-70.0)
    # the firmware's integer average sits at most 7 units below the reading
    assert expect - 9 <= last.rssi <= expect + 3
    assert expect - 9 <= last.remrssi <= expect + 3
    assert sik_raw_to_dbm(last.rssi) == pytest.approx(-70.0, abs=5.0)
    assert abs(last.noise - dbm_to_sik_raw(-117.0)) <= 4
    assert abs(last.remnoise - dbm_to_sik_raw(-117.0)) <= 4


def test_no_report_before_heartbeat_then_one_per_heartbeat():
    link = _link()
    reps, _, _, _ = _drive(link, 5.0, hb_a=False, att_a=1)
    assert reps == []
    reps, _, _, _ = _drive(link, 10.0, hb_a=True, att_a=1, t0=5.0)
    status = [t for t, m in reps if m.get_msgId() == 109]
    assert len(status) in (9, 10)
    assert min(status) >= 5.0
    # one report per heartbeat; SiK's hold-back timeout (160 us per byte against 174 us at
    # 57600 baud) can split a heartbeat that is still arriving, which costs that one report
    gaps = np.diff(status)
    assert np.all(np.minimum(np.abs(gaps - 1.0), np.abs(gaps - 2.0)) <= 0.15)
    assert float(np.median(gaps)) == pytest.approx(1.0, abs=0.1)


def test_mavlink1_heartbeat_gets_mavlink1_report():
    _, _, out_a, _ = _drive(_link(), 5.0, v1=True)
    frames = [m for m in _parse(out_a) if m.get_srcSystem() == 51]
    assert frames and all(m.get_msgbuf()[0] == 0xFE for m in frames)
    _, _, out_a, _ = _drive(_link(), 5.0, v1=False)
    frames = [m for m in _parse(out_a) if m.get_srcSystem() == 51]
    assert frames and all(m.get_msgbuf()[0] == 0xFD for m in frames)


def test_heartbeat_detection_rules():
    assert heartbeat_version(_hb(_mav(1), v1=True)) == 1
    assert heartbeat_version(_hb(_mav(1))) == 2
    assert heartbeat_version(_att(_mav(1))) == 0
    assert heartbeat_version(b"\xfe") == 0


def _delivered_fraction(gain: float, seed: int = 3) -> float:
    link = _link(gain=gain, seed=seed)
    data = bytes(range(100))
    t = 0.0
    for _ in range(60):
        link.send("a", data, t)
        t += 0.1
    link.advance(t + 3.0)
    return len(link.receive("b")) / (60 * len(data))


def test_loss_rises_as_snr_falls():
    gains = [-110, -120, -124, -125, -126, -127, -128, -130, -140]
    frac = [_delivered_fraction(g) for g in gains]
    assert all(a >= b for a, b in itertools.pairwise(frac)), frac
    assert frac[0] == 1.0 and frac[1] >= 0.99
    assert frac[-2] <= 0.01 and frac[-1] == 0.0


def test_txbuf_falls_and_overflow_is_counted_when_load_exceeds_air_rate():
    link = _link()
    # 4 ATTITUDE frames (4 x 40 B) every 25 ms each way: 6.4 kB/s offered vs about 3 kB/s on air
    reps, _, _, _ = _drive(link, 8.0, step=0.025, att_a=4, att_b=4)
    txbuf = [m.txbuf for _, m in reps if m.get_msgId() == 109]
    assert txbuf and min(txbuf) < 20
    link.advance(10.0)
    link.receive("a", 10.5)   # the serial line has caught up
    c = link.counters("a")
    assert c.bytes_dropped_in > 0
    assert c.bytes_accepted + c.bytes_dropped_in == c.bytes_in
    light = _link()
    reps, _, _, _ = _drive(light, 8.0, att_a=1, att_b=1)
    assert min(m.txbuf for _, m in reps if m.get_msgId() == 109) >= 95
    assert light.counters("a").bytes_dropped_in == 0


def _is_subsequence(small: bytes, big: bytes) -> bool:
    it = iter(big)
    return all(b in it for b in small)


_chunks = st.lists(
    st.tuples(st.binary(min_size=1, max_size=300).filter(lambda b: b.strip(b"+")),
              st.floats(min_value=0.0, max_value=0.4)),
    min_size=1, max_size=15)


def _push_chunks(link: SikLink, chunks: list[tuple[bytes, float]]) -> bytes:
    t = 0.0
    sent = bytearray()
    for data, gap in chunks:
        link.send("a", data, t)
        sent += data
        t += max(gap, len(data) / 2500.0)  # stay under the air rate: no input overflow
    link.advance(t + 5.0)
    return bytes(sent)


@settings(max_examples=25, deadline=None)
@given(chunks=_chunks, seed=st.integers(0, 2**16))
def test_lossless_link_delivers_every_byte_in_order(chunks, seed):
    link = _link(seed=seed)
    sent = _push_chunks(link, chunks)
    assert link.receive("b") == sent


@settings(max_examples=25, deadline=None)
@given(chunks=_chunks, seed=st.integers(0, 2**16))
def test_lossy_link_delivers_an_ordered_subsequence(chunks, seed):
    link = _link(gain=-126.0, seed=seed)
    sent = _push_chunks(link, chunks)
    got = link.receive("b")
    assert len(got) <= len(sent)
    assert _is_subsequence(got, sent)


def test_remote_values_zero_while_far_end_unheard():
    link = _link()
    reps, _, _, _ = _drive(link, 10.0)
    before = [m for _, m in reps if m.get_msgId() == 109][-1]
    assert before.remrssi > 0 and before.remnoise > 0
    link.set_channel(10.0, None, None)
    reps, _, _, _ = _drive(link, 12.0, t0=10.0)
    late = [m for t, m in reps if m.get_msgId() == 109 and t > 14.0]
    assert len(late) >= 7
    assert all(m.remrssi == 0 and m.remnoise == 0 for m in late)
    assert all(m.rssi > 0 for m in late)  # local rssi is still reported
    link.set_channel(22.0, GOOD_GAIN, GOOD_GAIN)
    reps, _, _, _ = _drive(link, 6.0, t0=22.0)
    assert [m for _, m in reps if m.get_msgId() == 109][-1].remrssi > 0


def test_rxerrors_and_fixed_are_monotone_and_fixed_needs_ecc():
    for ecc in (True, False):
        link = _link(gain=-128.0, ecc=ecc)
        reps, _, _, _ = _drive(link, 20.0, att_a=1, att_b=1)
        st_ = [m for _, m in reps if m.get_msgId() == 109]
        rxe = np.array([m.rxerrors for m in st_])
        fixed = np.array([m.fixed for m in st_])
        assert np.all(np.diff(rxe) >= 0) and np.all(np.diff(fixed) >= 0)
        if ecc:
            assert fixed[-1] > 0
        else:
            assert np.all(fixed == 0) and rxe[-1] > 0


def test_garbage_bytes_do_not_crash_and_are_carried():
    rng = np.random.default_rng(7)
    link = _link()
    ma = _mav(255)
    t = 0.0
    for k in range(40):
        junk = rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8)
        junk[rng.random(junk.size) < 0.2] = 0xFE
        junk[rng.random(junk.size) < 0.2] = 0xFD
        link.send("a", junk.tobytes(), t)
        if k % 4 == 0:
            link.send("a", _hb(ma), t + 0.05)
        t += 0.25
    link.advance(t + 3.0)
    assert len(link.receive("b")) == link.counters("a").bytes_in
    link.receive("a")
    # garbage can swallow a heartbeat into a bogus frame (as on SiK); clean ones count again
    for k in range(5):
        link.send("a", _hb(ma), t + 3.0 + k)
    reps = [m for m in _parse(link.receive("a", t + 9.0)) if m.get_msgId() == 109]
    assert len(reps) >= 4


def test_framer_never_crashes_on_random_buffers():
    rng = np.random.default_rng(11)
    fr = MavlinkFramer(True, 248, 160e-6)
    buf = bytearray()
    for k in range(2000):
        buf += rng.integers(0, 256, size=int(rng.integers(0, 60)), dtype=np.uint8).tobytes()
        n0 = len(buf)
        out = fr.get_next(buf, int(rng.integers(1, 249)), k * 1e-3)
        assert len(out) + len(buf) == n0


def _scenario(seed: int) -> tuple[bytes, bytes]:
    link = _link(gain=-126.0, seed=seed)
    _, _, out_a, out_b = _drive(link, 10.0, att_a=1, att_b=1, hb_b=True)
    return out_a, out_b


def test_same_seed_same_bytes_different_seed_different_bytes():
    assert _scenario(5) == _scenario(5)
    assert _scenario(5) != _scenario(6)


def test_tx_power_snapping():
    hm_trp, rfd900, rfd900x = (board_levels(b) for b in ("hm-trp", "rfd900", "rfd900x"))
    assert [snap_tx_power(hm_trp, p) for p in (0, 1, 3, 13, 20, 25)] == [1, 1, 5, 14, 20, 20]
    assert [snap_tx_power(rfd900, p) for p in (10, 21, 28, 31)] == [17, 27, 29, 30]
    assert [snap_tx_power(rfd900x, p) for p in (7, 30, 35)] == [6, 30, 30]
    link = _link()
    _drive(link, 6.0)
    high = link.status("b")["rssi"]
    assert link.set_tx_power("a", 4) == 5
    _drive(link, 6.0, t0=6.0)
    low = link.status("b")["rssi"]
    assert (high - low) == pytest.approx(15 * 1.9, abs=6)


def _type(link: SikLink, side: str, text: bytes, t: float,
          wait: float = 0.3) -> tuple[bytes, float]:
    link.send(side, text, t)
    t += wait
    return link.receive(side, t), t


def test_at_command_mode_local_and_remote():
    link = _link()
    link.send("b", b"x" * 10, 0.0)
    link.advance(1.5)
    link.receive("a")
    out, t = _type(link, "a", b"+++", 2.0, wait=0.5)
    assert out == b"" and not link.in_at_mode("a")  # second guard second not over yet
    out = link.receive("a", 3.2)
    assert out == b"OK\r\n" and link.in_at_mode("a")
    out, t = _type(link, "a", b"ATS4?\r", 3.3)
    assert out == b"ATS4?\r\n20\r\n"
    out, t = _type(link, "a", b"ats4=11\r", t)
    assert out.endswith(b"OK\r\n") and link.tx_power("a") == 11
    out, t = _type(link, "a", b"ATS4=25\r", t)
    assert out.endswith(b"ERROR\r\n") and link.tx_power("a") == 11
    out, t = _type(link, "a", b"ATI\r", t)
    assert b"SiK" in out
    # link silent in AT mode: B's data is not delivered to A
    link.send("b", b"hello", t)
    out, t = _type(link, "a", b"RTS4=4\r", t, wait=1.0)
    assert out == b"RTS4=4\r\nOK\r\n" and link.tx_power("b") == 5
    out, t = _type(link, "a", b"ATO\r", t)
    assert out == b"ATO\r\n" and not link.in_at_mode("a")
    link.send("b", b"world", t)
    assert link.receive("a", t + 1.0) == b"world"
    # the +++ went over the air as data, as on a real radio
    assert link.receive("b", t + 1.0) == b"+++"


def test_plus_without_guard_time_is_data():
    link = _link()
    link.send("a", b"abc", 0.0)
    link.send("a", b"+++", 0.2)   # less than 1 s after the last byte
    link.advance(3.0)
    assert not link.in_at_mode("a")
    assert link.receive("b") == b"abc+++"


def test_next_deadline_drives_delivery_and_idles_to_none():
    link = _link()
    data = bytes(range(256)) * 4
    link.send("a", data, 0.0)
    got = bytearray()
    t = link.next_deadline()
    steps = 0
    while t is not None and steps < 10_000:
        got += link.receive("b", t)
        link.receive("a", t)
        t = link.next_deadline()
        steps += 1
    assert bytes(got) == data
    assert link.next_deadline() is None


def test_full_output_buffer_cuts_data_and_skips_reports():
    link = SikLink(SikParams(tx_buf_size=64), SikParams(), seed=2)
    link.set_channel(0.0, GOOD_GAIN, GOOD_GAIN)
    mb = _mav(1)
    big = mavlink2.MAVLink_statustext_message(6, b"x" * 50).pack(mb)
    _drive(link, 6.0, step=0.02)
    t = 6.0
    ma = _mav(255)
    for k in range(300):
        link.send("b", big * 3, t)
        if k % 50 == 0:
            link.send("a", _hb(ma), t)
        t += 0.02
        link.receive("a", t)
    c = link.counters("a")
    assert c.bytes_dropped_out > 0
    assert c.reports_skipped > 0
