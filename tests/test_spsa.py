"""Algorithm 1's arithmetic: schedules, (16)-(18) signs and bias, coverage (5), (6)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from onboard.spsa import (
    PAPER_GAMMA,
    LinkMeasurement,
    StepSchedule,
    closest,
    connectivity_step,
    coverage_step,
    gradient_estimate,
    penalty_weight,
    perturbation,
)


def l_db(xi, xj, n=3.0):
    """A known smooth path loss: log-distance, exponent n (dB, up to a constant)."""
    return -10.0 * n * math.log10(float(np.linalg.norm(np.asarray(xi) - np.asarray(xj))))


def test_paper_schedule_and_others():
    assert PAPER_GAMMA(0) == pytest.approx(0.15)
    assert PAPER_GAMMA(100) == pytest.approx(0.05 + 0.1 / 2.0)
    assert StepSchedule.from_config(2.5)(7) == 2.5
    p = StepSchedule.from_config({"kind": "power", "b": 1.0, "c": 0.0, "alpha": 0.5})
    assert p(3) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="gama"):
        StepSchedule.from_config({"gama": 1})


def test_perturbation_is_rademacher():
    rng = np.random.default_rng(0)
    d = np.array([perturbation(rng) for _ in range(20000)])
    assert set(np.unique(d)) == {-1.0, 1.0}
    assert np.abs(d.mean(axis=0)).max() < 0.02
    assert abs(np.mean(d[:, 0] * d[:, 1])) < 0.02   # independent coordinates


def test_estimate_16_is_minus_the_gradient_with_the_documented_bias():
    # docs/design.md, "Section IV as printed": a 15 m link (exponent 3, so dl/dx = +0.869),
    # eps = 5 m, both ends perturbed.  The exact mean of (16) over every combination of
    # Delta_i, Delta_j is -0.811: the sign is that of -dl/dx and the second-order bias is 6.7%.
    xi, xj, eps = np.array([0.0, 0.0]), np.array([15.0, 0.0]), 5.0
    dl_dx = 30.0 / (math.log(10) * 15.0)
    assert dl_dx == pytest.approx(0.869, abs=1e-3)
    gs = []
    for di in itertools.product((-1.0, 1.0), repeat=2):
        for dj in itertools.product((-1.0, 1.0), repeat=2):
            di_, dj_ = np.array(di), np.array(dj)
            h1 = l_db(xi - eps * di_, xj - eps * dj_)
            h2 = l_db(xi + eps * di_, xj + eps * dj_)
            gs.append(gradient_estimate(h1, h2, eps, di_))
    mean = np.mean(gs, axis=0)
    assert mean[0] == pytest.approx(-0.8105, abs=0.001)
    assert (dl_dx + mean[0]) / dl_dx == pytest.approx(0.067, abs=0.005)
    assert mean[1] == pytest.approx(0.0, abs=1e-9)


def test_spsa_estimate_unbiased_on_a_smooth_loss_with_noise():
    # Many seeded trials with 4 dB measurement noise: the mean estimate matches -grad l within
    # the second-order bias (small at eps = 2 m on a 60 m link) plus 4 standard errors.
    rng = np.random.default_rng(42)
    xi, xj, eps, sigma = np.array([10.0, 5.0]), np.array([60.0, 40.0]), 2.0, 4.0
    r = xi - xj
    grad = -30.0 / math.log(10) * r / float(r @ r)          # d l / d x_i
    trials = 40000
    est = np.empty((trials, 2))
    for k in range(trials):
        di, dj = perturbation(rng), perturbation(rng)
        h1 = l_db(xi - eps * di, xj - eps * dj) + rng.normal(0, sigma)
        h2 = l_db(xi + eps * di, xj + eps * dj) + rng.normal(0, sigma)
        est[k] = gradient_estimate(h1, h2, eps, di)
    se = est.std(axis=0) / math.sqrt(trials)
    assert np.all(np.abs(est.mean(axis=0) + grad) < 4 * se + 0.01 * np.abs(grad).max())


def test_connectivity_step_moves_up_the_gain():
    # Robot i at the origin, neighbour far east: a step should go east (towards it).
    xi, xj, eps = np.array([0.0, 0.0]), np.array([100.0, 0.0]), 3.0
    rng = np.random.default_rng(1)
    total = np.zeros(2)
    for _ in range(500):
        di, dj = perturbation(rng), perturbation(rng)
        m = LinkMeasurement(h1_out=l_db(xi - eps * di, xj - eps * dj),
                            h2_out=l_db(xi + eps * di, xj + eps * dj),
                            h1_in=l_db(xj - eps * dj, xi - eps * di),
                            h2_in=l_db(xj + eps * dj, xi + eps * di))
        total += connectivity_step([m], eps, di, gamma=0.1, kappa_1=2.0, h_1=0.0,
                                   form="printed")
    mean = total / 500
    # Expected: gamma kappa_1 (2 dl/dx) = 0.1 * 2 * 2 * 0.1303 = +0.052 east.
    assert mean[0] == pytest.approx(0.1 * 2 * 2 * 30 / (math.log(10) * 100), rel=0.1)
    assert abs(mean[1]) < 0.01


def test_penalty_forms():
    assert penalty_weight("printed", 50.0, 10.0) == 1.0
    assert penalty_weight("hinge", 50.0, 10.0) == 0.0
    assert penalty_weight("hinge", 5.0, 10.0) == 1.0
    assert penalty_weight("softplus", 10.0, 10.0) == pytest.approx(0.5)
    assert penalty_weight("softplus", 30.0, 10.0, 2.0) < 1e-4
    assert penalty_weight("hinge", None, 10.0) == 1.0
    m = LinkMeasurement(40.0, 39.0, None, None)   # strong link, above h_1: no pull with hinge
    assert np.all(connectivity_step([m], 1.0, np.ones(2), 0.1, 2.0, 10.0, "hinge") == 0)
    assert np.any(connectivity_step([m], 1.0, np.ones(2), 0.1, 2.0, 10.0, "printed") != 0)
    with pytest.raises(ValueError):
        penalty_weight("cubic", 1.0, 1.0)


def test_coverage_step_and_closest():
    u = coverage_step(np.array([10.0, 0.0]), np.array([0.0, 0.0]), gamma=0.1)
    assert u == pytest.approx([2.0, 0.0])   # quadratic cost: gamma * 2 d along the unit vector
    u = coverage_step(np.array([0.0, 10.0]), np.array([0.0, 0.0]), gamma=0.1, cost="linear")
    assert u == pytest.approx([0.0, 0.1])
    assert np.all(coverage_step(np.ones(2), np.ones(2), 0.1) == 0)
    pos = {3: np.array([0.0, 0.0]), 1: np.array([10.0, 0.0]), 2: np.array([5.0, 5.0])}
    assert closest(np.array([9.0, 0.0]), pos) == 1
    assert closest(np.array([5.0, 0.0]), {4: np.array([0.0, 0.0]), 2: np.array([10.0, 0.0])}) == 2
