"""One shared band (``[channel] shared_band``): radio air time, interference in the fast
simulator's channel truth, and nothing changed without the key."""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from radio_sim.sik import SikLink, SikParams
from sitl.companion import HoverCompanion
from sitl.fastsim import FastSim, shared_band_interference_mw
from sitl.scenario import Scenario, ScenarioError, parse_scenario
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


# ---- the interference sum ---------------------------------------------------------------------
def test_interference_sum_by_hand():
    rng = np.random.default_rng(0)
    n = 4
    g = rng.uniform(-130.0, -80.0, (n, n))
    np.fill_diagonal(g, -np.inf)
    ends = np.array([[0, 1], [1, 2], [2, 3]])   # node 1 and node 2 each have two links
    dbm = np.array([[20.0, 17.0], [14.0, 20.0], [11.0, 5.0]])
    duty = np.array([[0.5, 0.1], [0.3, 0.0], [1.0, 0.25]])
    got = shared_band_interference_mw(g, ends, dbm, duty)
    h = 10.0 ** (g / 10.0)
    want = np.zeros((3, 2))
    for link, (i, j) in enumerate(ends):
        for side, rx in ((0, i), (1, j)):
            for other, nodes in enumerate(ends):
                for s2, k in enumerate(nodes):
                    if other != link and k != rx:
                        want[link, side] += 10.0 ** (dbm[other, s2] / 10.0) * duty[other, s2] \
                            * h[k, rx]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # at node 1 receiving on link 0, link 1's radio on node 1 itself does not count
    assert got[0, 1] == pytest.approx(10.0 ** (dbm[2, 0] / 10) * duty[2, 0] * h[2, 1]
                                      + 10.0 ** (dbm[2, 1] / 10) * duty[2, 1] * h[3, 1]
                                      + 10.0 ** (dbm[1, 1] / 10) * duty[1, 1] * h[2, 1])
    assert np.all(shared_band_interference_mw(g, ends, dbm, np.zeros((3, 2))) == 0.0)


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
               t_end: float = 60.0) -> dict[str, Any]:
    """Victim link 1-2 (200 m, idle but for heartbeats) and link 3-4 (saturated) ``offset_m``
    north of it; path loss only (exponent 3.5), so every number is the interference's doing."""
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
    sc = parse_scenario(raw)

    def factory(spec: Any, ports: dict[str, int], tlog_dir: Path | None,
                epoch: float) -> _Flood:
        return _Flood(spec.sysid, list(ports), takeoff=False, tlog_dir=tlog_dir, epoch_s=epoch,
                      flood=("link3-4",))

    sim = FastSim(sc, run_dir=run_dir, companion=factory)
    if interferer_dbm is not None:
        for side in "ab":
            sim.links[1].set_tx_power(side, interferer_dbm)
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
            "interference": sim.interference_mw, "sim": sim}


@pytest.fixture(scope="module")
def side_by_side() -> dict[str, dict[str, Any]]:
    return {"off": _two_links(350.0, False), "on": _two_links(350.0, True),
            "low_power": _two_links(350.0, True, interferer_dbm=1),
            "1km": _two_links(1000.0, True), "5km": _two_links(5000.0, True)}


def test_interferer_is_saturated(side_by_side):
    for case in side_by_side.values():
        assert all(0.45 <= d <= TDM_SHARE for d in case["duty"])   # measured 0.470, 0.470


def test_shared_band_raises_the_victims_loss_and_noise(side_by_side):
    off, on = side_by_side["off"], side_by_side["on"]
    assert off["interference"] is None
    assert off["loss"] < 0.005                      # measured 0.0
    assert 17.0 <= off["noise"] <= 18.0             # -117 dBm floor: raw 19, average ~17.4
    assert 17.0 <= off["remnoise"] <= 18.0
    # Interferers 350 m and 403 m away, on the air 47% of the time: about -102 dBm at each
    # receiver, a SINR near 10 dB for the victim's -92 dBm.  Measured: loss 0.61, noise 45.5.
    i_dbm = 10.0 * np.log10(on["interference"][0])
    assert np.all((i_dbm > -104.0) & (i_dbm < -100.0))
    assert 0.4 <= on["loss"] <= 0.8
    assert 43.0 <= on["noise"] <= 48.0 and 43.0 <= on["remnoise"] <= 48.0


def test_interferers_txpower_counts(side_by_side):
    # 19 dB less power (ATS4=1): -121 dBm of interference, 4 dB under the floor
    low = side_by_side["low_power"]
    assert low["loss"] < 0.005                      # measured 0.0
    assert 18.5 <= low["noise"] <= 22.0             # measured 20.2


def test_far_interferers(side_by_side):
    off, km1, km5 = side_by_side["off"], side_by_side["1km"], side_by_side["5km"]
    # 1 km (exponent 3.5, 20 dBm, 47% on air): -117 dBm, the noise floor itself, so the idle
    # reading rises by 3 dB (5-6 raw units) but the 200 m victim keeps 22 dB of margin.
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
    with pytest.raises(ScenarioError, match=r"channel\.shared_band"):
        parse_scenario(raw)
    assert replace(sc, channel={}).shared_band is False
