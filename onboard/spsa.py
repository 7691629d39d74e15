"""Algorithm 1's arithmetic: step sizes, perturbations, gradient estimates (16)-(18), coverage (5).

Pure functions and small value objects, no I/O, so each equation can be checked on its own.

Signs (docs/design.md, "Section IV as printed"): the gain ``h^1`` is measured at ``x - eps Delta``
and ``h^2`` at ``x + eps Delta``, so (16) ``g = (h^1 - h^2) / (2 eps Delta)`` estimates
``-dl/dx_i``.  The penalty of (13), ``kappa_1 sum(-l + h_1)``, has gradient
``-kappa_1 sum dl/dx_i``; descending it gives ``u_2 = +gamma kappa_1 sum dl/dx_i``
``= -gamma kappa_1 sum (g_ij + g^_ij)``, which is (18) with ``kappa_1`` applied (the printed
(15) and (18) omit it) and moves a robot up the gain.  Three penalty forms are offered:

- ``"printed"``: (13) as printed, linear in ``l``: every neighbour pulls at any distance;
- ``"hinge"``: ``kappa_1 sum max(0, h_1 - l)``: a neighbour pulls only while the (filtered)
  gain is below ``h_1``;
- ``"softplus"``: ``kappa_1 sum s log(1 + exp((h_1 - l) / s))``, the hinge smoothed over
  ``s`` dB (weight ``sigmoid((h_1 - l) / s)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

PENALTIES = ("printed", "hinge", "softplus")


@dataclass(frozen=True)
class StepSchedule:
    """A step-size sequence ``a_k``.

    ``kind = "paper"``: ``a + b / (1 + c k)`` (Fig. 1: ``gamma^k = 0.05 + 0.1 / (1 + 0.01 k)``);
    ``"constant"``: ``a``; ``"power"``: ``b / (k + 1 + c)^alpha`` (Spall's form, decaying to 0 as
    Theorem 1 needs).
    """

    kind: str = "paper"
    a: float = 0.05
    b: float = 0.1
    c: float = 0.01
    alpha: float = 0.602

    def __call__(self, k: int) -> float:
        if self.kind == "paper":
            return self.a + self.b / (1.0 + self.c * k)
        if self.kind == "constant":
            return self.a
        if self.kind == "power":
            return self.b / (k + 1.0 + self.c) ** self.alpha
        raise ValueError(f"unknown step schedule {self.kind!r}")

    @classmethod
    def from_config(cls, cfg: dict[str, Any] | float) -> StepSchedule:
        """A number is a constant step; a table gives the fields."""
        if isinstance(cfg, int | float):
            return cls("constant", a=float(cfg))
        unknown = set(cfg) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown step schedule key(s) {sorted(unknown)}")
        s = cls(**cfg)
        if s.kind not in ("paper", "constant", "power"):
            raise ValueError(f"unknown step schedule kind {s.kind!r}")
        return s


#: gamma^k of Fig. 1.
PAPER_GAMMA = StepSchedule("paper", 0.05, 0.1, 0.01)


def perturbation(rng: np.random.Generator, dim: int = 2) -> np.ndarray:
    """``Delta_i^k``: independent +-1 entries with probability 1/2 each (Section IV)."""
    return rng.integers(0, 2, size=dim) * 2.0 - 1.0


def gradient_estimate(h1_db: float, h2_db: float, eps: float, delta: np.ndarray) -> np.ndarray:
    """Eq. (16)/(17): ``(h^1 - h^2) / (2 eps Delta)``, an estimate of ``-dl/dx_i``."""
    return (h1_db - h2_db) / (2.0 * eps * np.asarray(delta, dtype=float))


def penalty_weight(form: str, gain_db: float | None, h_1: float, softness_db: float = 2.0
                   ) -> float:
    """d(penalty)/d(-l) per link: 1 (printed), 1{l < h_1} (hinge) or a sigmoid (softplus)."""
    if form == "printed":
        return 1.0
    if gain_db is None or not math.isfinite(gain_db):
        return 1.0  # no usable level: pull, the safe direction
    if form == "hinge":
        return 1.0 if gain_db < h_1 else 0.0
    if form == "softplus":
        z = (h_1 - gain_db) / softness_db
        return 1.0 / (1.0 + math.exp(-z)) if z > -50 else 0.0
    raise ValueError(f"unknown penalty {form!r}; expected one of {PENALTIES}")


@dataclass(frozen=True)
class LinkMeasurement:
    """One neighbour link's gains at the two perturbed positions, both directions (dB)."""

    h1_out: float | None   # h_ij at x - eps Delta (our signal at the neighbour: remrssi)
    h2_out: float | None   # h_ij at x + eps Delta
    h1_in: float | None    # h_ji at x - eps Delta (the neighbour's signal at us: rssi)
    h2_in: float | None    # h_ji at x + eps Delta

    def level(self) -> float | None:
        """The link's gain level for the penalty gate: the mean of what was measured."""
        vals = [v for v in (self.h1_out, self.h2_out, self.h1_in, self.h2_in) if v is not None]
        return float(np.mean(vals)) if vals else None


def connectivity_step(links: Sequence[LinkMeasurement], eps: float, delta: np.ndarray,
                      gamma: float, kappa_1: float, h_1: float, form: str = "hinge",
                      softness_db: float = 2.0) -> np.ndarray:
    """Eq. (18) with ``kappa_1``: ``u_2 = -gamma kappa_1 sum_j w_j (g_ij + g^_ij)``.

    A direction whose two measurements are not both available contributes nothing (no
    estimate is better than a biased one).
    """
    u = np.zeros(len(delta))
    for m in links:
        w = penalty_weight(form, m.level(), h_1, softness_db)
        if w == 0.0:
            continue
        if m.h1_out is not None and m.h2_out is not None:
            u += w * gradient_estimate(m.h1_out, m.h2_out, eps, delta)
        if m.h1_in is not None and m.h2_in is not None:
            u += w * gradient_estimate(m.h1_in, m.h2_in, eps, delta)
    return -gamma * kappa_1 * u


#: Service cost functions c(d) of (2) and their derivatives c'(d).
COSTS: dict[str, tuple[Callable[[float], float], Callable[[float], float]]] = {
    "linear": (lambda d: d, lambda d: 1.0),
    "quadratic": (lambda d: d * d, lambda d: 2.0 * d),
}


def coverage_step(z: np.ndarray, x: np.ndarray, gamma: float, cost: str = "quadratic"
                  ) -> np.ndarray:
    """Eq. (5): ``u_1 = gamma c'(|Z - x|) (Z - x) / |Z - x|`` (zero at the event itself)."""
    diff = np.asarray(z, dtype=float) - np.asarray(x, dtype=float)
    d = float(np.linalg.norm(diff))
    if d < 1e-9:
        return np.zeros_like(diff)
    return gamma * COSTS[cost][1](d) * diff / d


def closest(z: np.ndarray, positions: dict[int, np.ndarray]) -> int:
    """Eq. (6): the id of the robot closest to ``z``, ties to the smaller id."""
    return min(positions, key=lambda i: (float(np.linalg.norm(np.asarray(z) - positions[i])),
                                         i))
