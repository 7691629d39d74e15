"""The SiK link's fast paths: idle windows in one piece, batched draws, report frames, deadlines.

Most checks run the same seed and inputs twice, once with the idle fast path and once stepping
every window (``link._fast = False``): both draw the same numbers in the same order, so every byte,
counter and status field must agree exactly.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from radio_sim.sik import SikLink, SikParams
from radio_sim.sik_mavlink import ReportBuilder

GOOD = -90.0
MARGINAL = -126.0


def _hb(mav: mavlink2.MAVLink) -> bytes:
    return mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)


def _pair(seed: int, a: SikParams | None = None, b: SikParams | None = None,
          ) -> tuple[SikLink, SikLink]:
    fast, slow = SikLink(a, b, seed=seed), SikLink(a, b, seed=seed)
    slow._fast = False
    return fast, slow


def _script(seed: int, gain: float | None, duration: float) -> list[tuple]:
    """Channel changes, heartbeats, bursts and polls at irregular times, with idle stretches."""
    rnd = random.Random(seed)
    ma, mb = mavlink2.MAVLink(None, 255, 190), mavlink2.MAVLink(None, 1, 1)
    acts: list[tuple] = []
    t = 0.0
    while t < duration:
        r = rnd.random()
        if r < 0.05:
            t += rnd.uniform(2.0, 12.0)       # a long idle stretch in one call
            acts.append(("advance", t))
            continue
        t += rnd.expovariate(8.0)
        if r < 0.3:
            g = None if gain is None else gain + rnd.gauss(0.0, 2.0)
            h = None if gain is None else gain + rnd.gauss(0.0, 2.0)
            acts.append(("channel", t, g, h))
        elif r < 0.45:
            acts.append(("send", t, "a", _hb(ma)))
        elif r < 0.6:
            acts.append(("send", t, "b", _hb(mb)))
        elif r < 0.7:
            acts.append(("send", t, rnd.choice("ab"), rnd.randbytes(rnd.randrange(1, 300))))
        else:
            acts.append(("poll", t))
    return acts


def _play(link: SikLink, acts: list[tuple]) -> list:
    trace: list = []
    for act in acts:
        kind, t = act[0], act[1]
        if kind == "advance":
            link.advance(t)
        elif kind == "channel":
            link.set_channel(t, act[2], act[3])
        elif kind == "send":
            trace.append(link.send(act[2], act[3], t))
        else:
            trace.append((link.receive("a", t), link.receive("b", t), link.next_deadline(),
                          link.status("a"), link.status("b")))
    link.advance(link.now + 5.0)
    trace.append((link.receive("a"), link.receive("b"),
                  vars(link.counters("a")), vars(link.counters("b"))))
    return trace


@pytest.mark.parametrize(("seed", "gain", "params"), [
    (1, GOOD, {}),
    (2, MARGINAL, {}),
    (3, -128.0, {"ecc": True}),
    (4, None, {}),
    (5, -110.0, {"fading_k_db": 3.0}),
    (6, -100.0, {"mavlink": False, "rssi_jitter_raw": 0.0, "noise_jitter_raw": 0.0}),
])
def test_idle_fast_path_gives_the_same_bytes_as_stepping(seed, gain, params):
    p = SikParams(**params)
    fast, slow = _pair(seed, p, p)
    acts = _script(seed, gain, 120.0)
    if gain is not None:
        acts.insert(0, ("channel", 0.0, gain, gain))
    assert _play(fast, acts) == _play(slow, acts)


def test_preset_link_fast_path_is_exact():
    fast = SikLink.from_preset("ubc-2018", seed=9)
    slow = SikLink.from_preset("ubc-2018", seed=9)
    slow._fast = False
    acts = [("channel", 0.0, -100.0, -101.0)] + _script(9, -100.0, 90.0)
    assert _play(fast, acts) == _play(slow, acts)


def test_inputs_inside_a_skipped_idle_stretch():
    """Long idle stretches run in one piece; data sent at any instant afterwards, inside a window
    or between windows, goes out exactly as when every window is stepped."""
    rnd = random.Random(4)
    fast, slow = _pair(4)
    for link in (fast, slow):
        link.set_channel(0.0, GOOD, GOOD)
    t = 0.0
    sent = {"a": bytearray(), "b": bytearray()}
    got = {name: {"a": bytearray(), "b": bytearray()} for name in ("fast", "slow")}
    for k in range(40):
        t += rnd.uniform(3.0, 20.0)   # far more than a round: dozens of windows skipped
        # land anywhere inside the next round, including mid-window and mid-packet
        t += rnd.uniform(0.0, fast.round_s)
        side = "ab"[k % 2]
        data = rnd.randbytes(rnd.randrange(1, 200))
        assert fast.send(side, data, t) == slow.send(side, data, t) == len(data)
        sent[side] += data
        for _ in range(10):
            t += rnd.uniform(0.0, 0.05)
            for name, link in (("fast", fast), ("slow", slow)):
                for s in "ab":
                    got[name][s] += link.receive(s, t)
    for name, link in (("fast", fast), ("slow", slow)):
        link.advance(t + 5.0)
        for s in "ab":
            got[name][s] += link.receive(s)
    assert got["fast"] == got["slow"]
    assert got["fast"]["b"] == sent["a"] and got["fast"]["a"] == sent["b"]   # lossless channel
    assert vars(fast.counters("a")) == vars(slow.counters("a"))
    assert fast.status("b") == slow.status("b")


def test_idle_link_skips_the_stepper():
    link = SikLink(seed=3)
    link.set_channel(0.0, GOOD, GOOD)
    steps = 0
    tx = link._tx

    def counting_tx(*args):
        nonlocal steps
        steps += 1
        tx(*args)

    link._tx = counting_tx
    link.advance(300.0)
    windows = 300.0 / link.round_s * 2
    # only windows with a link update inside them are stepped
    assert steps < 0.1 * windows
    assert link.counters("a").packets_sent > windows / 2   # a yield in each of its windows
    assert link.next_deadline() is None


def _long_run(link: SikLink, duration: float, gain: float) -> dict[str, float]:
    ma, mb = mavlink2.MAVLink(None, 255, 190), mavlink2.MAVLink(None, 1, 1)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    reps = []
    link.set_channel(0.0, gain, gain)
    for k in range(int(duration * 10)):
        t = 0.1 * k
        if k % 10 == 0:
            link.send("a", _hb(ma), t)
        if k % 10 == 4:
            link.send("b", _hb(mb), t)
        link.set_channel(t, gain + 1.5 * np.sin(0.05 * t), gain - 1.5 * np.sin(0.07 * t))
        for m in parser.parse_buffer(link.receive("a", t)) or []:
            if m.get_type() == "RADIO_STATUS":
                reps.append((m.rssi, m.remrssi, m.noise, m.remnoise, m.rxerrors))
        link.receive("b")
    a = np.asarray(reps, dtype=float)
    ca, cb = link.counters("a"), link.counters("b")
    return {"reports": len(reps), "rssi": a[:, 0].mean(), "remrssi": a[:, 1].mean(),
            "noise": a[:, 2].mean(), "remnoise": a[:, 3].mean(),
            "loss_at_a": ca.packets_lost / (ca.packets_lost + ca.packets_received),
            "loss_at_b": cb.packets_lost / (cb.packets_lost + cb.packets_received),
            "rxerrors": a[-1, 4]}


def test_long_run_statistics_agree_with_stepping():
    """Same seed: identical; other seeds: the same report statistics within tight bounds."""
    fast, slow = _pair(21)
    sf, ss = _long_run(fast, 300.0, MARGINAL), _long_run(slow, 300.0, MARGINAL)
    assert sf == ss
    other = SikLink(seed=22)
    other._fast = False
    so = _long_run(other, 300.0, MARGINAL)
    assert abs(sf["reports"] - so["reports"]) <= 0.05 * so["reports"]
    for k in ("rssi", "remrssi", "noise", "remnoise"):
        assert sf[k] == pytest.approx(so[k], abs=2.0), k
    for k in ("loss_at_a", "loss_at_b"):
        assert 0.02 < so[k] < 0.98 and sf[k] == pytest.approx(so[k], abs=0.04), k


def test_next_deadline_is_never_late():
    """Waking only at ``next_deadline`` delivers the same bytes as polling every 0.5 ms, and each
    serial-output chunk (a received packet, a report frame) by the time its last byte is out."""
    ma, mb = mavlink2.MAVLink(None, 255, 190), mavlink2.MAVLink(None, 1, 1)
    rnd = random.Random(8)
    inputs = []
    for k in range(30):
        inputs.append((k + 0.3, "a", _hb(ma)))
        inputs.append((k + 0.71, "b", _hb(mb)))
        if k % 3 == 0:
            inputs.append((k + rnd.random(), rnd.choice("ab"), rnd.randbytes(150)))
    inputs.sort(key=lambda x: x[0])

    def drive(link: SikLink, poll: float | None) -> tuple[dict, dict]:
        chunk_ends: dict[str, list[tuple[float, int]]] = {"a": [], "b": []}
        serial_out = link._serial_out

        def logging_serial_out(r, t, data):
            n = serial_out(r, t, data)
            if n:
                chunk_ends["ab"[r.idx]].append((r.out_free, r.c.bytes_out))
            return n

        link._serial_out = logging_serial_out
        link.set_channel(0.0, MARGINAL, MARGINAL)
        got: dict[str, list[tuple[float, int]]] = {"a": [], "b": []}
        i, t = 0, 0.0
        while t < 35.0:
            nxt_in = inputs[i][0] if i < len(inputs) else 35.0
            if poll is None:
                d = link.next_deadline()
                t = nxt_in if d is None else min(d, nxt_in)
            else:
                t = min(t + poll, nxt_in)
            while i < len(inputs) and inputs[i][0] <= t:
                link.send(inputs[i][1], inputs[i][2], inputs[i][0])
                i += 1
            for s in "ab":
                got[s] += [(t, b) for b in link.receive(s, t)]
            if i >= len(inputs) and poll is None and link.next_deadline() is None:
                break
        return got, chunk_ends

    by_deadline, chunks = drive(SikLink(seed=8), None)
    by_polling, _ = drive(SikLink(seed=8), 0.0005)
    for s in "ab":
        assert [b for _, b in by_deadline[s]] == [b for _, b in by_polling[s]]
        assert len(chunks[s]) > 60
        for end, total in chunks[s]:
            # the chunk's last byte is byte number ``total`` out of this serial port
            assert by_deadline[s][total - 1][0] <= end + 1e-9


def test_report_frames_are_pymavlinks():
    rnd = random.Random(5)
    for legacy in (True, False):
        builder = ReportBuilder(legacy)
        mav = mavlink2.MAVLink(None, srcSystem=51, srcComponent=68)
        for _ in range(600):
            version = rnd.choice((1, 2))
            byte = [rnd.choice((0, rnd.randrange(255))) for _ in range(4)]
            fields = (byte[0], byte[1], rnd.randrange(101), byte[2], byte[3],
                      rnd.choice((0, rnd.randrange(65536))), rnd.choice((0, 1, 65535)))
            msgs = [mavlink2.MAVLink_radio_status_message(*fields)]
            if legacy:
                msgs.append(mavlink2.MAVLink_radio_message(*fields))
            expect = []
            for m in msgs:
                expect.append(m.pack(mav, force_mavlink1=version == 1))
                mav.seq = (mav.seq + 1) % 256
            assert builder.frames(version, *fields) == expect


def test_same_seed_same_draws_across_batches():
    """Draws are fetched in batches; a long run (many batches) stays reproducible."""
    runs = []
    for _ in range(2):
        link = SikLink(seed=77)
        link.set_channel(0.0, MARGINAL, MARGINAL)
        link.advance(200.0)
        runs.append((link.status("a"), link.status("b"), vars(link.counters("a"))))
    assert runs[0] == runs[1]
    assert runs[0][2]["packets_lost"] > 0
