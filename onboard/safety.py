"""The safety filter every setpoint passes through: a small QP solved with OSQP.

Given the desired next position ``x_des``, the current position ``x0`` and neighbours' last known
positions ``p_j``, it returns the point closest to ``x_des`` that

1. lies inside the workspace / geofence polygon (convex, as the paper's W): ``A x <= b``;
2. is within the per-period step limit of ``x0``: the disc of radius ``max_step`` is replaced by
   the inscribed regular polygon with ``STEP_SIDES`` sides, so the constraint is linear and never
   allows more than ``max_step``;
3. keeps ``min_separation`` from each neighbour, linearised at ``x0``: with ``n_j`` the unit
   vector from ``p_j`` to ``x0``, ``n_j . (x - p_j) >= min_separation`` (a half-plane that
   excludes the disc around ``p_j``, so the true separation is at least as large);
4. the connectivity guard (issue 20), for each neighbour ``g`` whose link the caller judges
   weak: no farther from ``g``'s last known position than ``x0`` is, linearised at ``x0``:
   ``n_g . (x - g) <= |x0 - g|`` with ``n_g`` the unit vector from ``g`` to ``x0`` (the
   tangent half-plane: a move along it lengthens the link only to second order, by
   ``t^2 / (2 |x0 - g|)`` for a sideways move ``t``, a metre for 20 m at 200 m).

    minimise ||x - x_des||^2  subject to 1-4.

OSQP keeps its factorisation between calls when the sparsity pattern is the same (same number
of rows), and is warm-started from the last solution.  ``x0`` itself meets 1, 2 and 4 when it is
inside the fence, so only the separation rows can make the QP infeasible (a neighbour crowding
a robot against the fence or against a guarded link).  Fallback, in order, when the QP is
infeasible or the solver fails: drop the guard rows and keep the separation (a collision is
worse than a weak link; status ``"no_guard"``); then drop the separation constraints too and
keep fence + step (``"no_separation"``); if even that fails, hold at ``x0`` if it is
inside the fence; a vehicle outside the fence (pushed by wind, or a fence changed under it) is
sent to the nearest point of the fence, the fence taking precedence over the step limit (the
autopilot's own speed limits still apply).  Every fallback is
reported in :attr:`SafetyResult.status` and logged by the caller.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

log = logging.getLogger(__name__)

#: Sides of the polygon that stands in for the step-limit disc (inscribed: conservative).
STEP_SIDES = 16


@dataclass(frozen=True)
class SafetyResult:
    """A filtered setpoint and how it was obtained."""

    x: np.ndarray
    status: str          # "ok", "clamped", "no_guard", "no_separation", "hold"
    moved_from_desired: float


def polygon_halfplanes(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A, b`` with ``A x <= b`` exactly inside a convex polygon (either orientation)."""
    p = np.asarray(polygon, dtype=float)
    area2 = float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    if area2 < 0:
        p = p[::-1]
    e = np.roll(p, -1, axis=0) - p
    normals = np.column_stack([e[:, 1], -e[:, 0]])       # outward for counter-clockwise
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals, np.einsum("ij,ij->i", normals, p)


class SafetyFilter:
    """Projects desired setpoints onto the safe set (see module docstring)."""

    def __init__(self, polygon: np.ndarray, max_step: float, min_separation: float = 0.0,
                 margin: float = 0.0) -> None:
        if max_step <= 0:
            raise ValueError("max_step must be positive")
        self.A_fence, b = polygon_halfplanes(polygon)
        self.b_fence = b - margin   # keep `margin` metres inside the fence
        self.max_step = float(max_step)
        self.min_separation = float(min_separation)
        ang = 2 * math.pi * (np.arange(STEP_SIDES) + 0.5) / STEP_SIDES
        self.A_step = np.column_stack([np.cos(ang), np.sin(ang)])
        # Inscribed polygon of the disc: apothem = r cos(pi / sides).
        self.apothem = self.max_step * math.cos(math.pi / STEP_SIDES)
        self._solver: osqp.OSQP | None = None
        self._rows = -1
        self.solves = 0
        self.fallbacks = 0

    def inside_fence(self, x: np.ndarray, tol: float = 1e-6) -> bool:
        """Whether ``x`` satisfies the fence (with margin)."""
        return bool(np.all(self.A_fence @ x <= self.b_fence + tol))

    def _qp(self, x_des: np.ndarray, x0: np.ndarray, neighbours: Sequence[np.ndarray],
            step: bool = True, guard: Sequence[np.ndarray] = ()) -> np.ndarray | None:
        rows = [self.A_fence]
        upper = [self.b_fence]
        lower = [np.full(len(self.b_fence), -np.inf)]
        if step:
            rows.append(self.A_step)
            upper.append(self.A_step @ x0 + self.apothem)
            lower.append(np.full(STEP_SIDES, -np.inf))
        for p in neighbours:
            d = x0 - p
            dist = float(np.linalg.norm(d))
            n = d / dist if dist > 1e-6 else np.array([1.0, 0.0])
            rows.append(n[None, :])
            lower.append(np.array([n @ p + self.min_separation]))
            upper.append(np.array([np.inf]))
        for g in guard:
            d = x0 - g
            dist = float(np.linalg.norm(d))
            if dist < 1e-6:
                continue   # on top of it: no direction to hold (separation handles this)
            n = d / dist
            rows.append(n[None, :])
            lower.append(np.array([-np.inf]))
            upper.append(np.array([n @ g + dist]))
        # Every entry stored, zeros too: OSQP's cached factorisation is reused when the row
        # count is the same, and a normal with an exact zero (a neighbour due north, positions
        # quantised to 1e-7 degrees) must not change the sparsity pattern under it (OSQP
        # refuses the update and would solve with the old rows).
        dense = np.vstack(rows)
        m = dense.shape[0]
        A = sp.csc_matrix((dense.T.ravel(), np.tile(np.arange(m), 2), [0, m, 2 * m]),
                          shape=(m, 2))
        lo, up = np.concatenate(lower), np.concatenate(upper)
        q = -2.0 * np.asarray(x_des, dtype=float)
        if not step:
            return self._solve_once(A, q, lo, up)
        if self._solver is None or A.shape[0] != self._rows:
            self._solver = osqp.OSQP()
            self._solver.setup(P=sp.csc_matrix(2.0 * np.eye(2)), q=q, A=A, l=lo, u=up,
                               verbose=False, eps_abs=1e-7, eps_rel=1e-7, polishing=False,
                               max_iter=4000)
            self._rows = A.shape[0]
        else:
            self._solver.update(q=q, Ax=A.data, l=lo, u=up)
            self._solver.warm_start(x=np.asarray(x0, dtype=float))
        res = self._solver.solve(raise_error=False)
        self.solves += 1
        status = str(res.info.status).lower()
        if "solved" not in status or "inaccurate" in status or res.x is None \
                or not np.all(np.isfinite(res.x)):
            return None
        x = np.asarray(res.x, dtype=float)
        # Verify: the solver's tolerance must not let a setpoint out of the safe set.
        if not self.inside_fence(x, 1e-4) or \
                np.any(self.A_step @ (x - x0) > self.apothem + 1e-4):
            return None
        return self._tighten(x, x0)

    def _tighten(self, x: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Make fence and step hold exactly despite the solver's tolerance: first push ``x``
        back across each fence edge it overshoots (by the overshoot, along the edge's normal,
        so a point on the fence stays where it is rather than collapsing onto ``x0``), then
        pull it towards ``x0`` until the step holds (which keeps the fence when ``x0`` is
        inside: the fence is convex)."""
        x = np.array(x, dtype=float)
        for _ in range(4):
            over = self.A_fence @ x - self.b_fence
            if not (over > 0).any():
                break
            x -= (np.maximum(over, 0.0) * (1.0 + 1e-9) + 1e-12 * (over > 0)) @ self.A_fence
        d = x - x0
        reach = float((self.A_step @ d).max())
        if reach > self.apothem:
            x = x0 + self.apothem / reach * (1.0 - 1e-12) * d
        return x

    def _solve_once(self, A: sp.csc_matrix, q: np.ndarray, lo: np.ndarray, up: np.ndarray
                    ) -> np.ndarray | None:
        solver = osqp.OSQP()
        solver.setup(P=sp.csc_matrix(2.0 * np.eye(2)), q=q, A=A, l=lo, u=up, verbose=False,
                     eps_abs=1e-7, eps_rel=1e-7, polishing=False, max_iter=4000)
        res = solver.solve(raise_error=False)
        self.solves += 1
        if res.x is None or not np.all(np.isfinite(res.x)) or not self.inside_fence(res.x, 1e-4):
            return None
        return np.asarray(res.x, dtype=float)

    def filter(self, x_des: np.ndarray, x0: np.ndarray,
               neighbours: Sequence[np.ndarray] = (),
               guard: Sequence[np.ndarray] = ()) -> SafetyResult:
        """The safe setpoint nearest ``x_des`` (see the module docstring for the fallbacks).

        ``neighbours``: positions to keep ``min_separation`` from; ``guard``: positions of the
        neighbours whose links are weak, not to be moved away from (constraint 4).
        """
        x_des = np.asarray(x_des, dtype=float)
        x0 = np.asarray(x0, dtype=float)
        if not np.all(np.isfinite(x_des)):
            log.warning("non-finite desired setpoint %s: holding", x_des)
            x_des = x0.copy()
        nb = [np.asarray(p, dtype=float) for p in neighbours
              if np.all(np.isfinite(p))] if self.min_separation > 0 else []
        gd = [np.asarray(g, dtype=float) for g in guard if np.all(np.isfinite(g))]
        x = self._qp(x_des, x0, nb, guard=gd)
        status = "ok"
        if x is None and gd:
            self.fallbacks += 1
            status = "no_guard"
            x = self._qp(x_des, x0, nb)
        if x is None and nb:
            self.fallbacks += 1
            status = "no_separation"
            x = self._qp(x_des, x0, [])
        if x is None:
            self.fallbacks += 1
            status = "hold"
            x = x0.copy() if self.inside_fence(x0) else self._qp(x0, x0, [], step=False)
            if x is None:
                # Only a degenerate fence gets here; stay put rather than send garbage.
                x = x0.copy()
        moved = float(np.linalg.norm(x - x_des))
        if status == "ok" and moved > 1e-6:
            status = "clamped"
        return SafetyResult(x, status, moved)
