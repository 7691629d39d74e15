"""Channel truth: path loss, shadowing, fading, SINR and capacity, with numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from radio_sim.channel import Band, ChannelModel, FadingParams, ShadowingParams
from radio_sim.fading import TimeCorrelatedFading
from radio_sim.pathloss import (
    DEFAULT_GAIN_1M_DB,
    DiscPathLoss,
    ExponentialPathLoss,
    LogDistancePathLoss,
    free_space_gain_db,
    pathloss_from_config,
)
from radio_sim.shadowing import CorrelatedShadowing
from radio_sim.sinr import capacity, sinr

EULER_GAMMA = 0.5772156649015329


def test_free_space_reference_gain():
    # 20 log10(c / (4 pi f)) at 915 MHz, 1 m.
    assert free_space_gain_db(1.0) == pytest.approx(-31.67, abs=0.01)
    assert pytest.approx(free_space_gain_db(1.0)) == DEFAULT_GAIN_1M_DB
    assert free_space_gain_db(10.0) == pytest.approx(free_space_gain_db(1.0) - 20.0)


def test_pathloss_models_exact_values():
    exp = ExponentialPathLoss(c1_db=-30.0, c2_db_per_m=0.5)
    np.testing.assert_allclose(exp.gain_db([0.0, 10.0, 40.0]), [-30.0, -35.0, -50.0])
    ld = LogDistancePathLoss(gain_d0_db=-40.0, exponent=3.0, d0_m=1.0)
    np.testing.assert_allclose(ld.gain_db([0.1, 1.0, 10.0, 100.0]), [-40, -40, -70, -100])
    disc = DiscPathLoss(radius_m=50.0, inside_db=-60.0)
    g = disc.gain_db([10.0, 50.0, 50.1])
    assert g[0] == -60.0 and g[1] == -60.0 and g[2] == -math.inf


def test_exponential_tangent_is_conservative():
    ld = LogDistancePathLoss(exponent=3.5)
    tan = ExponentialPathLoss.tangent_to(ld, 50.0)
    d = np.linspace(1.0, 300.0, 300)
    assert float(tan.gain_db(50.0)) == pytest.approx(float(ld.gain_db(50.0)))
    assert np.all(tan.gain_db(d) <= ld.gain_db(d) + 1e-9)


def test_pathloss_config_errors_name_the_key():
    assert isinstance(pathloss_from_config({"model": "disc", "radius_m": 10}), DiscPathLoss)
    with pytest.raises(ValueError, match="exponnent"):
        pathloss_from_config({"model": "log_distance", "exponnent": 3})
    with pytest.raises(ValueError, match="unknown path-loss model"):
        pathloss_from_config({"model": "okumura"})


def test_pathloss_slope_and_intercept_recovered_from_samples():
    # Many nodes scattered over 3 km: the fitted line of gain (dB) against 10 log10(d) recovers
    # the exponent and the 1 m gain despite 6 dB of correlated shadowing.
    rng = np.random.default_rng(7)
    n = 300
    pos = rng.uniform(0.0, 3000.0, (n, 2))
    ch = ChannelModel(n, [Band(pathloss=LogDistancePathLoss(-31.7, 3.5))],
                      ShadowingParams(sigma_db=6.0, decorrelation_m=20.0), None, seed=3)
    g = ch.gains_db(0.0, pos)[0]
    d = ch.distances(pos)
    iu = np.triu_indices(n, 1)
    x, y = 10.0 * np.log10(d[iu]), g[iu]
    slope, intercept = np.polyfit(x, y, 1)
    assert slope == pytest.approx(-3.5, abs=0.1)
    assert intercept == pytest.approx(-31.7, abs=2.5)
    resid = y - (slope * x + intercept)
    assert resid.std() == pytest.approx(6.0, rel=0.1)


def test_shadowing_mean_and_std_over_seeds():
    # One fixed long link, many independent field realisations.
    vals = np.array([CorrelatedShadowing(5.0, 20.0, seed=s).pairs_db([[0, 0]], [[300, 40]])[0]
                     for s in range(3000)])
    se = 5.0 / math.sqrt(len(vals))
    assert abs(vals.mean()) < 4 * se
    assert vals.std() == pytest.approx(5.0, rel=0.06)


def test_shadowing_is_reciprocal_and_a_function_of_position():
    sh = CorrelatedShadowing(6.0, 15.0, seed=11)
    a, b = np.array([[3.0, 4.0]]), np.array([[120.0, -50.0]])
    assert sh.pairs_db(a, b)[0] == pytest.approx(sh.pairs_db(b, a)[0])
    # Leaving and coming back gives the same value (a field, not a random walk).
    before = sh.pairs_db(a, b)[0]
    sh.pairs_db(a + 30.0, b)
    assert sh.pairs_db(a, b)[0] == before
    pos = np.vstack([a, b, [[60.0, 60.0]]])
    m = sh.matrix_db(pos)
    np.testing.assert_allclose(m, m.T)
    assert m[0, 1] == pytest.approx(before, abs=1e-4)


@pytest.mark.parametrize("moved", [5.0, 20.0, 40.0])
def test_shadowing_correlation_at_distance(moved):
    dc = 20.0
    a, b = np.array([[0.0, 0.0]]), np.array([[250.0, 0.0]])
    a2 = a + np.array([[0.0, moved]])
    s1, s2 = [], []
    for s in range(4000):
        sh = CorrelatedShadowing(4.0, dc, seed=1000 + s)
        s1.append(sh.pairs_db(a, b)[0])
        s2.append(sh.pairs_db(a2, b)[0])
    rho = np.corrcoef(s1, s2)[0, 1]
    assert rho == pytest.approx(math.exp(-moved / dc), abs=0.05)


def test_both_ends_moving_multiplies_correlation():
    dc = 20.0
    a, b = np.array([[0.0, 0.0]]), np.array([[250.0, 0.0]])
    s1, s2 = [], []
    for s in range(4000):
        sh = CorrelatedShadowing(4.0, dc, seed=9000 + s)
        s1.append(sh.pairs_db(a, b)[0])
        s2.append(sh.pairs_db(a + [[0.0, 10.0]], b + [[0.0, -10.0]])[0])
    assert np.corrcoef(s1, s2)[0, 1] == pytest.approx(math.exp(-20.0 / dc), abs=0.05)


def test_rayleigh_mean_power_one_and_db_bias():
    fd = TimeCorrelatedFading(200_000, coherence_s=0.1, seed=5)
    p = fd.power(0.0)
    assert p.mean() == pytest.approx(1.0, abs=0.01)
    assert p.var() == pytest.approx(1.0, abs=0.03)  # exponential distribution
    # E[10 log10 |h|^2] = -10 log10(e) * Euler's gamma for Rayleigh.
    assert fd.power_db().mean() == pytest.approx(-10 * math.log10(math.e) * EULER_GAMMA, abs=0.05)


def test_rician_mean_power_one_and_variance():
    K = 10.0
    p = TimeCorrelatedFading(200_000, 0.1, k_factor=K, seed=6).power(0.0)
    assert p.mean() == pytest.approx(1.0, abs=0.005)
    assert p.var() == pytest.approx((1 + 2 * K) / (1 + K) ** 2, rel=0.05)


def test_fading_time_correlation_matches_coherence_time():
    tc, lag = 0.2, 0.1
    fd = TimeCorrelatedFading(100_000, coherence_s=tc, seed=8)
    p0 = fd.power(0.0).copy()
    p1 = fd.power(lag)
    # For Rayleigh the power autocorrelation is |rho|^2 = exp(-2 lag / Tc).
    assert np.corrcoef(p0, p1)[0, 1] == pytest.approx(math.exp(-2 * lag / tc), abs=0.02)
    # Irregular steps compose: two steps of lag/2 equal one of lag in distribution.
    fd2 = TimeCorrelatedFading(100_000, coherence_s=tc, seed=8)
    q0 = fd2.power(0.0).copy()
    fd2.advance(lag / 2)
    q1 = fd2.power(lag)
    assert np.corrcoef(q0, q1)[0, 1] == pytest.approx(math.exp(-2 * lag / tc), abs=0.02)


def test_same_seed_identical_different_seed_different():
    pos = np.random.default_rng(0).uniform(0, 500, (20, 2))

    def run(seed):
        ch = ChannelModel(20, seed=seed)
        return np.stack([ch.gains_db(t, pos) for t in (0.0, 0.5, 1.0)])

    a, b, c = run(42), run(42), run(43)
    np.testing.assert_array_equal(a, b)
    off = ~np.isinf(a)
    assert np.abs(a[off] - c[off]).mean() > 1.0


def test_channel_gains_shape_diagonal_and_bands():
    bands = [Band("433MHz", 433e6, LogDistancePathLoss(-25.0, 3.0)),
             Band("915MHz", 915e6, LogDistancePathLoss(-31.7, 3.5))]
    ch = ChannelModel(5, bands, ShadowingParams(4.0), FadingParams(0.2), seed=1)
    pos = np.array([[0, 0], [50, 0], [0, 80], [100, 100], [10, 5]], float)
    g = ch.gains_db(0.0, pos)
    assert g.shape == (2, 5, 5)
    assert np.all(np.isinf(np.diagonal(g, axis1=1, axis2=2)))
    # Shadowing is shared by the bands, fading is not.
    off = ~np.eye(5, dtype=bool)
    mean = ch.mean_gain_db(pos)
    diff = (g[1][off] - g[0][off]) - (mean[1][off] - mean[0][off])
    assert np.abs(diff).max() > 0.1
    with pytest.raises(ValueError, match="finite"):
        ch.gains_db(1.0, np.full((5, 2), np.nan))
    with pytest.raises(ValueError, match="expected 5 positions"):
        ch.gains_db(1.0, pos[:3])


def test_channel_from_config_rejects_unknown_keys():
    ch = ChannelModel.from_config(3, {"bands": [{"pathloss": {"model": "exponential"}}],
                                      "fading": False, "shadowing": {"sigma_db": 2.0}})
    assert ch.fading is None and ch.shadowing is not None
    with pytest.raises(ValueError, match="sigma"):
        ChannelModel.from_config(3, {"shadowing": {"sigma": 2.0}})
    with pytest.raises(ValueError, match="colour"):
        ChannelModel.from_config(3, {"colour": "blue"})


# A hand-worked example: 4 nodes, 3 links on one band.
#   L1: 0 -> 1, p = 0.10 W, h = 1e-6  ->  S1 = 1e-7
#   L2: 2 -> 3, p = 0.05 W, h = 2e-6  ->  S2 = 1e-7
#   L3: 1 -> 2, p = 0.02 W, h = 4e-6  ->  S3 = 8e-8
# Cross gains: h01..: h[0,2] = 1e-8, h[0,3] = 1e-9, h[1,3] = 1e-7, h[2,1] = 2e-7.
_G = np.zeros((4, 4))
_G[0, 1], _G[2, 3], _G[1, 2] = 1e-6, 2e-6, 4e-6
_G[0, 2], _G[0, 3], _G[1, 3], _G[2, 1] = 1e-8, 1e-9, 1e-7, 2e-7
_LINKS = [(0, 1), (2, 3), (1, 2)]
_P = [0.10, 0.05, 0.02]
_NOISE = 1e-9


def test_sinr_hand_worked_paper_model():
    # (22) as printed: I_ij = sum of the other links' own received powers.
    #   I1 = S2 + S3 = 1.8e-7 -> 1e-7 / 1.81e-7;  I2 = S1 + S3 = 1.8e-7;  I3 = 2e-7.
    s = sinr(_G, _LINKS, _P, _NOISE, "paper")
    np.testing.assert_allclose(s, [1e-7 / 1.81e-7, 1e-7 / 1.81e-7, 8e-8 / 2.01e-7])
    np.testing.assert_allclose(capacity(s, K=2.0), 2.0 * np.log1p(s))


def test_sinr_hand_worked_physical_model():
    # Interference at receiver j is h_kj p_kl:
    #   rx 1: node 2 at 0.05 W via h[2,1] = 2e-7 -> 1e-8 (node 1's own L3 does not count)
    #   rx 3: node 0 at 0.10 W via 1e-9 -> 1e-10, node 1 at 0.02 W via 1e-7 -> 2e-9
    #   rx 2: node 0 at 0.10 W via 1e-8 -> 1e-9
    s = sinr(_G, _LINKS, _P, _NOISE, "physical")
    np.testing.assert_allclose(s, [1e-7 / 1.1e-8, 1e-7 / 3.1e-9, 8e-8 / 2e-9])
    np.testing.assert_allclose(capacity(s), np.log([1 + 1e-7 / 1.1e-8, 1 + 1e-7 / 3.1e-9,
                                                    41.0]))


def test_sinr_no_interference_and_bands():
    s = sinr(_G, _LINKS, _P, _NOISE, "none")
    np.testing.assert_allclose(s, [100.0, 100.0, 80.0])
    # Putting L2 on its own band removes it from the others' interference (paper model).
    g2 = np.stack([_G, _G])
    s = sinr(g2, _LINKS, _P, [_NOISE, _NOISE], "paper", band=[0, 1, 0])
    np.testing.assert_allclose(s, [1e-7 / 8.1e-8, 100.0, 8e-8 / 1.01e-7])


def test_paper_model_at_most_one_link_above_unit_sinr():
    # docs/design.md, "Interference": under (22) as printed, two links with SINR >= 1 would
    # need 2T >= 2 sigma + 2T.
    rng = np.random.default_rng(1)
    for _ in range(200):
        n = 8
        g = rng.uniform(1e-9, 1e-6, (n, n))
        links = [(i, (i + 1) % n) for i in range(n)]
        s = sinr(g, links, rng.uniform(0.01, 1.0, n), 1e-12, "paper")
        assert (s >= 1.0).sum() <= 1


def test_sinr_rejects_bad_input():
    with pytest.raises(ValueError, match="interference model"):
        sinr(_G, _LINKS, _P, _NOISE, "cochannel")
    with pytest.raises(ValueError, match="finite"):
        sinr(_G, _LINKS, [0.1, np.nan, 0.1], _NOISE)
    with pytest.raises(ValueError, match="one entry per link"):
        sinr(_G, _LINKS, [0.1], _NOISE)
