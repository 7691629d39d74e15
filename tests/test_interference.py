"""One shared band (``[channel] shared_band``): radio air time, SiK's frequency hopping in the
fast simulator's channel truth (``sitl.shared_band``), and nothing changed without the key."""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.config import ConfigError
from radio_sim.sik import SikLink, SikParams
from sitl.companion import HoverCompanion
from sitl.fastsim import FastSim, TlogOpener
from sitl.scenario import Scenario, parse_scenario
from sitl.shared_band import HoppingBand, mean_interference_mw, received_mw
from tests.conftest import REPO

GOOD_GAIN = -90.0
#: tdm.c at 64 kbps: window 7086 ticks, silence 260; each radio owns one window per round
TDM_SHARE = 7086 / (2 * (7086 + 260))


# ---- (a) air time of one SiK pair -------------------------------------------------------------
def _drive(link: SikLink, duration: float, flood: str = "", read: bool = False,
           step: float = 0.05) -> tuple[bytes, bytes, list[tuple[float, float]]]:
    """Push 300 bytes per step into the flooded sides (an endpoint faster than the air)."""
    data = bytes(range(256)) + bytes(44)
    out_a, out_b, reads = bytearray(), bytearray(), []
    for k in range(round(duration / step)):
        t = k * step
        for side in flood:
            link.send(side, data, t)
        out_a += link.receive("a", t)
        out_b += link.receive("b", t)
        if read:
            reads.append((link.airtime_s("a"), link.airtime_s("b")))
    return bytes(out_a), bytes(out_b), reads


@pytest.mark.parametrize(("flood", "lo_a", "hi_a", "lo_b", "hi_b"), [
    ("", 0.015, 0.025, 0.015, 0.025),        # statistics and yields only: about 2%
    ("ab", 0.45, 0.49, 0.45, 0.49),         # both saturated: each its own windows (0.482)
    ("a", 0.90, 0.97, 0.015, 0.025),          # A also takes B's yielded windows
])
def test_airtime_grows_with_traffic(flood, lo_a, hi_a, lo_b, hi_b):
    t_end = 30.0
    link = SikLink(SikParams(), seed=3)
    link.set_channel(0.0, GOOD_GAIN, GOOD_GAIN)
    _, _, reads = _drive(link, t_end, flood, read=True)
    r = np.array(reads)
    assert np.all(np.diff(r, axis=0) >= 0.0)   # cumulative, the packet on the air pro rata
    assert np.all(r <= np.arange(1, len(r) + 1)[:, None] * 0.05)
    frac_a, frac_b = link.airtime_s("a") / link.now, link.airtime_s("b") / link.now
    assert lo_a <= frac_a <= hi_a and lo_b <= frac_b <= hi_b
    # measured: idle 0.0201/0.0199, both saturated 0.482/0.479, A saturated 0.940/0.020


def test_reading_airtime_changes_nothing_and_idle_windows_count_the_same():
    runs = []
    for read, fast in ((False, True), (True, True), (True, False)):
        link = SikLink(SikParams(), seed=7)
        link._fast = fast   # stepping every window instead of running idle ones in one piece
        link.set_channel(0.0, -100.0, -101.0)
        out_a, out_b, reads = _drive(link, 20.0, "a", read=read)
        runs.append((out_a, out_b, link.counters("a"), link.counters("b"),
                     link.status("a"), link.status("b"), reads[-1] if reads else None,
                     link.airtime_s("a"), link.airtime_s("b")))
    assert runs[0][:6] == runs[1][:6] == runs[2][:6]
    assert runs[0][7:] == runs[1][7:] == runs[2][7:]
    assert runs[1][6] == runs[2][6]


# ---- the interference sums and the hopping draws ------------------------------------------
def _four_nodes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    g = rng.uniform(-130.0, -80.0, (4, 4))
    np.fill_diagonal(g, -np.inf)
    ends = np.array([[0, 1], [1, 2], [2, 3]])   # node 1 and node 2 each have two links
    dbm = np.array([[20.0, 17.0], [14.0, 20.0], [11.0, 5.0]])
    return g, ends, dbm


def test_mean_interference_by_hand():
    g, ends, dbm = _four_nodes()
    duty = np.array([[0.5, 0.1], [0.3, 0.0], [1.0, 0.25]])
    h = 10.0 ** (g / 10.0)
    want = np.zeros((3, 2))
    for link, (i, j) in enumerate(ends):
        for side, rx in ((0, i), (1, j)):
            for other, nodes in enumerate(ends):
                for s2, k in enumerate(nodes):
                    if other != link and k != rx:
                        want[link, side] += 10.0 ** (dbm[other, s2] / 10.0) * duty[other, s2] \
                            * h[k, rx]
    got = mean_interference_mw(g, ends, dbm, duty)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # at node 1 receiving on link 0, link 1's radio on node 1 itself does not count
    assert got[0, 1] == pytest.approx(10.0 ** (dbm[2, 0] / 10) * duty[2, 0] * h[2, 1]
                                      + 10.0 ** (dbm[2, 1] / 10) * duty[2, 1] * h[3, 1]
                                      + 10.0 ** (dbm[1, 1] / 10) * duty[1, 1] * h[2, 1])
    # hopping over C channels: another pair is on the receiver's channel 1/C of the time
    np.testing.assert_allclose(mean_interference_mw(g, ends, dbm, duty, num_channels=50),
                               want / 50.0, rtol=1e-12)
    assert np.all(mean_interference_mw(g, ends, dbm, np.zeros((3, 2))) == 0.0)
    # full powers: radio 2 (link 1, side a, node 1) at radio 5 (link 2, side b, node 3)
    full = received_mw(g, ends, dbm)
    assert full[2, 5] == pytest.approx(10.0 ** ((14.0 + g[1, 3]) / 10.0), rel=1e-12)
    assert full[0, 1] == 0.0 and full[2, 1] == 0.0   # same link; radio 2 is on node 1 too


def test_hopping_draws_by_hand():
    """Two links, C = 5: each receiver hears another link's radio at full power or not at all,
    with probability d / C, a and b never together, and the mean is the mean interference."""
    g = np.full((4, 4), -100.0)
    np.fill_diagonal(g, -np.inf)
    g[2, 0], g[3, 0] = -90.0, -95.0
    ends = np.array([[0, 1], [2, 3]])
    dbm = np.array([[20.0, 20.0], [17.0, 11.0]])
    duty = np.array([[0.5, 0.3], [0.4, 0.2]])
    C, N = 5, 20000
    band = HoppingBand(ends, C, seed=9)
    full = received_mw(g, ends, dbm)
    got = np.array([band.interference_mw(g, dbm, duty) for _ in range(N)])
    # at node 0 (link 0, side a): 17 dBm - 90 dB from node 2, 11 dBm - 95 dB from node 3
    a_mw, b_mw = 10.0 ** ((17.0 - 90.0) / 10.0), 10.0 ** ((11.0 - 95.0) / 10.0)
    assert full[2, 0] == pytest.approx(a_mw) and full[3, 0] == pytest.approx(b_mw)
    at0 = got[:, 0, 0]
    assert set(np.unique(at0).tolist()) == {0.0, full[2, 0], full[3, 0]}
    for level, d in ((full[2, 0], 0.4), (full[3, 0], 0.2)):
        p = d / C
        sd = math.sqrt(p * (1 - p) / N)
        assert abs(np.mean(at0 == level) - p) < 4 * sd     # 0.08 and 0.04, within 4 sigma
    assert np.array_equal(band.hits[0], [np.sum(got[:, 0, 0] > 0), np.sum(got[:, 0, 1] > 0)])
    assert band.steps == N
    # the same channel is one event for both links: with every radio always on the air a
    # step hits both links' receivers or neither
    ones = HoppingBand(ends, C, seed=9)
    both = np.array([ones.interference_mw(g, dbm, np.ones((2, 2))) > 0 for _ in range(4000)])
    assert np.all(both == both[:, :1, :1])
    assert abs(both[:, 0, 0].mean() - 1 / C) < 4 * math.sqrt(0.16 / 4000)
    # the expectation is the mean interference p h d / C
    np.testing.assert_allclose(got.mean(axis=0),
                               mean_interference_mw(g, ends, dbm, duty, num_channels=C),
                               rtol=0.08)
    # seeded: the same seed draws the same steps, another seed others
    again = HoppingBand(ends, C, seed=9)
    assert all(np.array_equal(again.interference_mw(g, dbm, duty), got[k]) for k in range(50))
    other = HoppingBand(ends, C, seed=10)
    assert not all(np.array_equal(other.interference_mw(g, dbm, duty), got[k])
                   for k in range(50))
    with pytest.raises(ValueError, match="num_channels"):
        HoppingBand(ends, 0, seed=0)


# ---- (b) two links side by side in the fast simulator -----------------------------------------
class _Flood(HoverCompanion):
    """A hovering companion that also saturates its ports in ``flood`` with ATTITUDE frames
    (195 bytes per 50 ms, about the air's share) and records every RADIO_STATUS it gets."""

    def __init__(self, *args: Any, flood: tuple[str, ...] = (), **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.flood = [p for p in flood if p in self.radio]
        self.reports: dict[str, list[tuple[int, int]]] = {p: [] for p in self.radio}
        self._next_flood = 0.0

    def deadline(self) -> float:
        d = super().deadline()
        return min(d, self._next_flood) if self.flood else d

    def run(self, now: float) -> dict[str, bytes]:
        if self.flood and now >= self._next_flood:
            msg = mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
            for port in self.flood:
                for _ in range(5):
                    self.ports[port].send(msg, now)
            self._next_flood = now + 0.05
        return super().run(now)

    def deliver(self, port: str, data: bytes, now: float) -> None:
        st = self.radio.get(port)
        before = st.reports if st is not None else 0
        super().deliver(port, data, now)
        if st is not None and st.reports > before:
            self.reports[port].append((st.last["noise"], st.last["remnoise"]))


def _two_links(offset_m: float, shared: bool | None, seed: int = 4,
               interferer_dbm: int | None = None, run_dir: Path | None = None,
               t_end: float = 60.0, num_channels: int | None = None) -> dict[str, Any]:
    """Victim link 1-2 (200 m, idle but for heartbeats) and link 3-4 (saturated) ``offset_m``
    north of it; path loss only (exponent 3.5), so every number is the interference's doing.
    ``num_channels``: the radios' S10 (default SiK's 50)."""
    span = 200.0
    raw: dict[str, Any] = {
        "seed": seed,
        "vehicles": [{"position": p, "fixed": True}
                     for p in ([0, 0], [span, 0], [0, offset_m], [span, offset_m])],
        "workspace": {"polygon": [[-50, -50], [span + 50, -50], [span + 50, offset_m + 50],
                                  [-50, offset_m + 50]]},
        "topology": {"kind": "explicit", "links": [[1, 2], [3, 4]]},
        "channel": {"bands": [{"pathloss": {"model": "log_distance", "exponent": 3.5}}],
                    "shadowing": False, "fading": False},
    }
    if shared is not None:
        raw["channel"]["shared_band"] = shared
    if num_channels is not None:
        raw["radio"] = {"num_channels": num_channels}
    sc = parse_scenario(raw)

    def factory(spec: Any, ports: dict[str, int], tlogs: TlogOpener | None,
                epoch: float) -> _Flood:
        return _Flood(spec.sysid, list(ports), takeoff=False,
                      tlogs=tlogs and tlogs(f"vehicle{spec.sysid}-"), flood=("link3-4",))

    sim = FastSim(sc, run_dir=run_dir, companion=factory)
    if interferer_dbm is not None:
        for side in "ab":
            sim.links[1].set_tx_power(side, interferer_dbm)
    steps: list[np.ndarray] = []   # the interference of every channel step
    if sim.band is not None:
        draw = sim.band.interference_mw

        def recorded(*args: Any) -> np.ndarray:
            steps.append(draw(*args))
            return steps[-1]

        sim.band.interference_mw = recorded
    sim.run_until(t_end)
    sim.close()
    victim = sim.links[0]
    lost = sum(victim.counters(s).packets_lost for s in "ab")
    got = sum(victim.counters(s).packets_received for s in "ab")
    reps = np.array(sim.companions[1].reports["link1-2"][5:]
                    + sim.companions[2].reports["link1-2"][5:], dtype=float)
    rem = reps[:, 1][reps[:, 1] > 0]   # 0: the far radio not heard, no remote value
    return {"loss": lost / (lost + got), "received": got, "noise": reps[:, 0].mean(),
            "remnoise": rem.mean() if len(rem) else 0.0,
            "duty": [sim.links[1].airtime_s(s) / t_end for s in "ab"],
            "interference": sim.interference_mw, "steps": np.array(steps),
            "hit": sim.band.hits / sim.band.steps if sim.band is not None else None, "sim": sim}


@pytest.fixture(scope="module")
def side_by_side() -> dict[str, dict[str, Any]]:
    # "on": SiK's 50 channels; the others on one channel (no hopping): collisions in time
    # only, so the interferer's power and distance show in every other step
    return {"off": _two_links(350.0, False), "on": _two_links(350.0, True),
            "one_channel": _two_links(350.0, True, num_channels=1),
            "low_power": _two_links(350.0, True, interferer_dbm=1, num_channels=1),
            "1km": _two_links(1000.0, True, num_channels=1),
            "5km": _two_links(5000.0, True, num_channels=1)}


def test_interferer_is_saturated(side_by_side):
    for case in side_by_side.values():
        assert all(0.45 <= d <= TDM_SHARE for d in case["duty"])   # measured 0.470, 0.470


def test_interference_comes_at_full_power_or_not_at_all(side_by_side):
    off, one = side_by_side["off"], side_by_side["one_channel"]
    assert off["interference"] is None and off["hit"] is None
    assert off["loss"] < 0.005                      # measured 0.0
    assert 17.0 <= off["noise"] <= 18.0             # -117 dBm floor: raw 19, average ~17.4
    assert 17.0 <= off["remnoise"] <= 18.0
    # At node 1 (0, 0) the interferers are node 3 (350 m, 20 dBm - 120.7 dB) and node 4
    # (403 m, -122.9 dB), each on the air in its own TDM windows: every step hears one of
    # them at full power, or nothing.
    levels = one["steps"][:, 0, 0]
    heard = np.unique(np.round(10.0 * np.log10(levels[levels > 0]), 6))
    assert heard.tolist() == pytest.approx([-102.866139, -100.718587], abs=1e-5)
    assert 0.90 <= one["hit"][0, 0] <= 0.97    # d_a + d_b = 0.94; measured 0.94
    # link 3-4 hears the victim's radios, on the air only for statistics and yields (2% each)
    assert 0.03 <= one["hit"][1, 0] <= 0.08   # measured 0.055
    # a victim at -92 dBm: SINR 8.5 or 10.7 dB in a hit step, where most of its short packets
    # (yields, statistics, heartbeats) fail.  Measured: loss 0.645, noise 43.4.
    assert 0.45 <= one["loss"] <= 0.8
    assert 40.0 <= one["noise"] <= 47.0 and 38.0 <= one["remnoise"] <= 45.0


def test_hopping_makes_collisions_rare(side_by_side):
    off, on, one = side_by_side["off"], side_by_side["on"], side_by_side["one_channel"]
    # 50 channels: link 3-4 is on the victim's channel in 1 step of 50, and on the air then
    # in 94% of those: 1.9% of the steps (600 steps: sd 0.55%).  Measured 2.0%.
    d = sum(on["duty"])
    assert abs(on["hit"][0, 0] - d / 50) <= 3 * math.sqrt(d / 50 * (1 - d / 50) / 600)
    assert on["hit"][0, 0] == on["hit"][0, 1]   # a and b of the victim share its channel
    # the loss per hit step is the collision's, whatever the number of channels: the loss
    # scales with the hit rate (measured 1.05% against 64.5%, hit rates 2.0% and 94%)
    assert 0.003 <= on["loss"] <= 0.03
    ratio = (on["loss"] / one["loss"]) / (on["hit"][0, 0] / one["hit"][0, 0])
    assert 0.5 <= ratio <= 1.5                  # measured 0.77
    # the idle reading only rises in the few hit steps (measured +0.5 raw)
    assert on["noise"] - off["noise"] <= 1.5


def test_interferers_txpower_counts(side_by_side):
    # 19 dB less power (ATS4=1): -120 dBm of interference when on the air, 3 dB under the floor
    low = side_by_side["low_power"]
    assert low["loss"] < 0.005                      # measured 0.0
    assert 18.5 <= low["noise"] <= 22.0             # measured 20.2


def test_far_interferers(side_by_side):
    off, km1, km5 = side_by_side["off"], side_by_side["1km"], side_by_side["5km"]
    # 1 km (exponent 3.5, 20 dBm, one of the pair on the air 94% of the time): -117 dBm, the
    # noise floor itself, so the idle reading rises by 3 dB (5-6 raw units) but the 200 m
    # victim keeps 22 dB of margin.
    assert km1["loss"] == off["loss"] == 0.0
    assert km1["received"] == pytest.approx(off["received"], abs=2)
    assert 4.0 <= km1["noise"] - off["noise"] <= 7.0   # measured +5.6
    # 5 km: -142 dBm, nothing measurable.
    assert km5["loss"] == 0.0 and km5["received"] == off["received"]
    assert abs(km5["noise"] - off["noise"]) <= 0.2     # measured +0.03
    assert abs(km5["remnoise"] - off["remnoise"]) <= 0.2


# ---- (c) and (d): tlogs -----------------------------------------------------------------------
def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("*.tlog"))}


def _fig1(shared: bool | None) -> Scenario:
    raw = tomllib.loads((REPO / "sitl" / "scenarios" / "fig1.toml").read_text())
    if shared is not None:
        raw["channel"]["shared_band"] = shared
    return parse_scenario(raw, "fig1.toml")


def _run(sc: Scenario, out: Path, t_end: float = 12.0) -> dict[str, str]:
    sim = FastSim(sc, run_dir=out)
    sim.run_until(t_end)
    sim.close()
    return _digest(out)


def test_without_the_key_nothing_changes(tmp_path):
    absent = _run(_fig1(None), tmp_path / "absent")
    off = _run(_fig1(False), tmp_path / "false")
    assert len(absent) == 33 and absent == off
    assert not _fig1(None).shared_band and not _fig1(False).shared_band


def test_deterministic_with_the_key_on(tmp_path):
    on1 = _run(_fig1(True), tmp_path / "on1")
    on2 = _run(_fig1(True), tmp_path / "on2")
    off = _run(_fig1(False), tmp_path / "off")
    assert on1 == on2
    assert on1 != off
    # the two-link run too, with a companion that floods
    a = _two_links(350.0, True, t_end=20.0, run_dir=tmp_path / "two1")
    b = _two_links(350.0, True, t_end=20.0, run_dir=tmp_path / "two2")
    assert _digest(tmp_path / "two1") == _digest(tmp_path / "two2")
    assert a["loss"] == b["loss"] and np.array_equal(a["interference"], b["interference"])


def test_scenario_key_is_checked():
    sc = _fig1(True)
    assert sc.shared_band and sc.channel["shared_band"] is True
    assert sc.channel_model().n_nodes == 7   # the gain model does not see the key
    raw = tomllib.loads((REPO / "sitl" / "scenarios" / "fig1.toml").read_text())
    raw["channel"]["shared_band"] = "yes"
    with pytest.raises(ConfigError, match=r"channel\.shared_band"):
        parse_scenario(raw)
    assert replace(sc, channel={}).shared_band is False
