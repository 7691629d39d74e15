"""Reproducible random teams for the planner's tests and benchmark.

A base station at (0, 0) and ``n_mobile`` robots scattered around it, each with a target x_hat
half again as far out (plus noise), every robot sending a_i = 1 to the base on one band.
"""

from __future__ import annotations

import numpy as np

from .planner import Band, Channel, Flow, Node, PlanRequest, Settings


def random_team(n_mobile: int, interference: str = "paper", candidates: str = "gain",
                seed: int = 0, min_gain_db: float = -56.0, trust_region_m: float = 60.0
                ) -> PlanRequest:
    """A base station and ``n_mobile`` robots (``n_mobile + 1`` nodes), seeded."""
    n = n_mobile + 1
    rng = np.random.default_rng(seed)
    radius = 30.0 * np.sqrt(n)
    nodes = [Node(0, (0.0, 0.0), (0.0, 0.0), True, 1e-4)]
    for i in range(1, n):
        r, th = radius * np.sqrt(rng.uniform(0.05, 1.0)), rng.uniform(0, 2 * np.pi)
        p = np.array([r * np.cos(th), r * np.sin(th)])
        t = p * 1.5 + rng.normal(0, 10, 2)
        nodes.append(Node(i, (float(p[0]), float(p[1])), (float(t[0]), float(t[1])), False,
                          1e-4))
    ch = Channel((Band(-40.0, 0.2, 1e-10),), K=2.0 * n, interference=interference)
    st = Settings(trust_region_m=trust_region_m, candidates=candidates, min_gain_db=min_gain_db)
    return PlanRequest(tuple(nodes), (Flow(0, dict.fromkeys(range(1, n), 1.0)),), ch, st)
