"""The agent's clock follows its autopilot's (onboard.clock)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard.clock import FollowClock


def _run(rate: float, jitter_s: float = 0.0, seconds: float = 30.0, hz: float = 4.0,
         seed: int = 0) -> tuple[FollowClock, list[tuple[float, float, float]]]:
    """An autopilot whose boot time runs ``rate`` x the host's, sampled at ``hz`` (host), each
    sample read ``jitter_s`` late at most; returns the clock and (mono, now, boot) triples."""
    rng = np.random.default_rng(seed)
    c = FollowClock()
    out = []
    boot0, mono0 = 12.0, 1000.0
    for i in range(int(seconds * hz)):
        m = mono0 + i / hz
        read = m + rng.uniform(0, jitter_s)
        c.sample(read, boot0 + rate * (m - mono0))
        probe = read + 0.5 / hz
        out.append((probe, c.now(probe), boot0 + rate * (probe - mono0)))
    return c, out


@pytest.mark.parametrize("rate", [1.0, 1.00005, 3.0, 5.0])
def test_now_runs_at_the_autopilots_rate(rate):
    c, out = _run(rate)
    assert c.rate == pytest.approx(rate, rel=1e-3)
    # after the fit settles, now - boot stays constant: no drift against the autopilot
    gaps = [now - boot for _, now, boot in out[8:]]
    assert max(gaps) - min(gaps) < 0.02 * rate
    # and the first sample did not make now jump
    assert out[0][1] == pytest.approx(out[0][0], abs=0.5 * rate)


def test_jitter_never_runs_the_clock_back():
    c, out = _run(5.0, jitter_s=0.05)
    nows = [now for _, now, _ in out]
    assert all(b >= a for a, b in itertools.pairwise(nows))
    assert c.rate == pytest.approx(5.0, rel=0.02)
    gaps = [now - boot for _, now, boot in out[8:]]
    assert max(gaps) - min(gaps) < 0.5


def test_a_reboot_keeps_now_and_follows_the_new_boot_time():
    c = FollowClock()
    for i in range(20):
        c.sample(100.0 + i * 0.25, 50.0 + i * 0.25)
    before = c.now(105.0)
    c.sample(105.0, 0.1)            # rebooted: boot time back to 0
    assert c.reboots == 1
    assert c.now(105.0) >= before
    for i in range(1, 20):
        c.sample(105.0 + i * 0.25, 0.1 + i * 0.25)
    assert c.now(110.0) == pytest.approx(before + 5.0, abs=0.3)


def test_mono_at_inverts_now():
    c, _ = _run(4.0)
    m = 1100.0
    assert c.mono_at(c.now(m)) == pytest.approx(m, abs=1e-6)
    # before any sample: host time
    assert FollowClock().mono_at(7.0) == 7.0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1e4), st.floats(-1e6, 1e6)), max_size=60))
def test_any_samples_keep_now_finite_and_monotonic(samples):
    c = FollowClock()
    last = -np.inf
    for m, b in sorted(samples):
        c.sample(m, b)
        t = c.now(m)
        assert np.isfinite(t) and t >= last
        assert 0.05 <= c.rate <= 50.0
        last = t
