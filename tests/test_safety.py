"""The setpoint safety filter: fence, step limit, separation, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.safety import SafetyFilter, polygon_halfplanes

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
TRI = np.array([[0.0, 0.0], [0.0, 80.0], [120.0, 0.0]])   # clockwise on purpose


def test_halfplanes_either_orientation():
    A, b = polygon_halfplanes(TRI)
    assert np.all(A @ np.array([10.0, 10.0]) <= b)
    assert not np.all(A @ np.array([100.0, 60.0]) <= b)


def test_inside_target_within_step_passes_unchanged():
    f = SafetyFilter(SQUARE, max_step=10.0)
    r = f.filter(np.array([52.0, 53.0]), np.array([50.0, 50.0]))
    assert r.status == "ok" and r.x == pytest.approx([52.0, 53.0], abs=1e-5)


def test_step_limit_and_fence_clamp():
    f = SafetyFilter(SQUARE, max_step=10.0)
    r = f.filter(np.array([90.0, 50.0]), np.array([50.0, 50.0]))
    assert r.status == "clamped"
    assert np.linalg.norm(r.x - [50.0, 50.0]) <= 10.0 + 1e-6
    # Due east is a vertex of the inscribed 16-gon, which lies on the 10 m circle.
    assert r.x == pytest.approx([60.0, 50.0], abs=1e-3)
    r = f.filter(np.array([150.0, 95.0]), np.array([97.0, 95.0]))
    assert r.x[0] <= 100.0 + 1e-6 and r.x == pytest.approx([100.0, 95.0], abs=1e-4)


def test_separation_is_kept():
    f = SafetyFilter(SQUARE, max_step=20.0, min_separation=8.0)
    nb = np.array([60.0, 50.0])
    r = f.filter(np.array([60.0, 50.0]), np.array([45.0, 50.0]), [nb])
    assert np.linalg.norm(r.x - nb) >= 8.0 - 1e-5
    assert r.x[0] == pytest.approx(52.0, abs=1e-3)


def test_infeasible_separation_falls_back_and_outside_vehicle_is_brought_in():
    f = SafetyFilter(SQUARE, max_step=5.0, min_separation=30.0)
    nbs = [np.array([20.0, 2.0]), np.array([2.0, 20.0])]
    # Crowded in a corner by two neighbours: 30 m from both needs x < -10 and y < -10, outside
    # the fence. The documented first fallback drops separation and keeps fence + step, so
    # the setpoint is the desired corner itself (2.8 m away, within the step).
    r = f.filter(np.array([0.0, 0.0]), np.array([2.0, 2.0]), nbs)
    assert r.status == "no_separation" and f.fallbacks == 1
    assert r.x == pytest.approx([0.0, 0.0], abs=1e-4)
    assert min(np.linalg.norm(r.x - p) for p in nbs) < 30.0      # separation really dropped
    # Same crowding, desired beyond the step: fence + step still bind in the fallback (the
    # 16-gon's vertex on the diagonal lies on the 5 m circle).
    r = f.filter(np.array([10.0, 10.0]), np.array([2.0, 2.0]), nbs)
    assert r.status == "no_separation" and f.fallbacks == 2
    assert r.x == pytest.approx([2.0 + 5.0 / np.sqrt(2.0)] * 2, abs=1e-3)
    assert f.inside_fence(r.x) and np.linalg.norm(r.x - [2.0, 2.0]) <= 5.0 + 1e-9
    # Blown outside the fence: no point within the step is inside, so the filter holds
    # ("hold") and the setpoint is the nearest fence point, beyond the step limit.
    r = f.filter(np.array([130.0, 50.0]), np.array([120.0, 50.0]))
    assert r.status == "hold" and f.fallbacks == 3
    assert f.inside_fence(r.x, 1e-4) and r.x == pytest.approx([100.0, 50.0], abs=1e-3)
    # NaN desired: hold where it is (logged; the QP itself is feasible, so no fallback).
    r = f.filter(np.array([np.nan, 1.0]), np.array([40.0, 40.0]))
    assert r.x == pytest.approx([40.0, 40.0], abs=1e-4) and f.fallbacks == 3


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(0, 120), st.floats(0, 80),
       st.floats(0.5, 50))
def test_never_outside_fence_nor_beyond_step(xd, yd, x0, y0, step):
    f = SafetyFilter(TRI, max_step=step)
    start = np.array([x0, y0])
    r = f.filter(np.array([xd, yd]), start)
    assert f.inside_fence(r.x, 1e-4)
    if f.inside_fence(start):
        assert np.linalg.norm(r.x - start) <= step + 1e-9


def test_guard_keeps_a_weak_link_from_lengthening():
    f = SafetyFilter(SQUARE, max_step=20.0)
    g = np.array([20.0, 50.0])
    x0 = np.array([50.0, 50.0])
    # Desired straight away from the guarded neighbour: held on the tangent line x = 50.
    r = f.filter(np.array([70.0, 50.0]), x0, guard=[g])
    assert r.status == "clamped" and r.x == pytest.approx([50.0, 50.0], abs=1e-4)
    # Away and sideways: the sideways part passes, the outward part does not.
    r = f.filter(np.array([60.0, 60.0]), x0, guard=[g])
    assert r.x == pytest.approx([50.0, 60.0], abs=1e-4)
    # Towards the neighbour: unhindered.
    r = f.filter(np.array([40.0, 52.0]), x0, guard=[g])
    assert r.status == "ok" and r.x == pytest.approx([40.0, 52.0], abs=1e-4)
    # Without the guard the same move goes through (so the rows above did the holding).
    assert f.filter(np.array([70.0, 50.0]), x0).x == pytest.approx([70.0, 50.0], abs=1e-4)


def test_guard_gives_way_to_separation_first():
    # Crowded: the neighbour 3 m east must be left (separation 8 m) by moving west, which the
    # guarded link to the west allows; a guarded link to the far east does not, and then
    # separation wins (the documented order).
    f = SafetyFilter(SQUARE, max_step=20.0, min_separation=8.0)
    west, east = np.array([10.0, 50.0]), np.array([53.0, 50.0])
    r = f.filter(np.array([50.0, 50.0]), np.array([50.0, 50.0]), [east], guard=[west])
    assert r.status == "clamped" and r.x == pytest.approx([45.0, 50.0], abs=1e-3)
    r = f.filter(np.array([50.0, 50.0]), np.array([50.0, 50.0]), [east],
                 guard=[np.array([90.0, 50.0]), west])
    assert r.status == "no_guard" and f.fallbacks == 1
    assert np.linalg.norm(r.x - east) >= 8.0 - 1e-5


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(0, 100), st.floats(0, 100),
       st.lists(st.tuples(st.floats(-50, 150), st.floats(-50, 150)), min_size=0, max_size=4),
       st.lists(st.tuples(st.floats(-50, 150), st.floats(-50, 150)), min_size=0, max_size=4),
       st.floats(0.0, 10.0))
def test_guard_never_breaks_fence_step_or_separation(xd, yd, x0, y0, guards, nbs, sep):
    """Issue 20: the guard never puts a setpoint outside the workspace or closer than the
    minimum separation (when the separation is feasible at all) nor beyond the step."""
    f = SafetyFilter(SQUARE, max_step=20.0, min_separation=sep)
    start = np.array([x0, y0])
    nb = [np.array(p) for p in nbs]
    r = f.filter(np.array([xd, yd]), start, nb, guard=[np.array(p) for p in guards])
    assert f.inside_fence(r.x, 1e-4)
    assert np.linalg.norm(r.x - start) <= 20.0 + 1e-9
    if r.status in ("ok", "clamped", "no_guard") and sep > 0:
        # the linearised half-planes exclude the discs: the true separation holds
        assert all(np.linalg.norm(r.x - p) >= sep - 1e-3 for p in nb)
    if r.status in ("ok", "clamped"):
        for p in guards:
            p = np.array(p)
            d0 = np.linalg.norm(start - p)
            if d0 > 1e-6:   # the tangent half-plane holds
                assert (start - p) @ (r.x - p) / d0 <= d0 + 1e-3


def test_rows_with_exact_zeros_reuse_the_cached_solver_correctly():
    # Same row count, different zero pattern: a guarded neighbour due west (normal (1, 0)) then
    # one to the south-west.  The second solve must use its own rows, not the cached ones.
    f = SafetyFilter(SQUARE, max_step=20.0)
    x0 = np.array([50.0, 50.0])
    r = f.filter(np.array([60.0, 50.0]), x0, guard=[np.array([20.0, 50.0])])
    assert r.x == pytest.approx([50.0, 50.0], abs=1e-4)
    g = np.array([30.0, 30.0])
    r = f.filter(np.array([60.0, 60.0]), x0, guard=[g])
    n = (x0 - g) / np.linalg.norm(x0 - g)
    assert n @ (r.x - g) <= np.linalg.norm(x0 - g) + 1e-4
    assert r.x == pytest.approx([50.0, 50.0], abs=1e-3)     # straight away from it: held
    r = f.filter(np.array([60.0, 40.0]), x0, guard=[g])     # sideways passes
    assert r.x == pytest.approx([60.0, 40.0], abs=1e-3)
