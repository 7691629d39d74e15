"""A general NLP solver on the projection (25): the baseline the SCA planner is measured against.

scipy's SLSQP on the nonconvex problem itself, with the exact (19), (21), (22), started where
the planner's SCA started (:attr:`groundstation.planner.Planner.last_start`).  Variables: the
mobile nodes' positions, per band-link log-powers ``y = ln p`` (powers stay positive and well
scaled from 1e-13 p_max to p_max), capacities ``c`` and per-flow rates ``r`` on the same
candidate pairs.  Constraints, as the planner states them:
(8) ``c <= K ln(1 + SINR)``, (9)+(12) ``sum_phi r <= sum_f c``, (10) budgets, (11) flow balance
as an equality at every node but the destination, no rate out of a flow's own destination, and
the trust region.  Objective ``sum ||x - x_hat||^2``, normalised like the planner's.  Demands
are hard: there is no slack; a point that does not meet them is reported infeasible.

Gradients are analytic.  With ``M`` the interference mask (paper: every link of the band;
physical: links whose transmitter is not the receiver; none: the link itself) and ``W_eg`` the
power of ``g`` received where it counts for ``e`` (paper: ``h_g p_g``; physical:
``h(x_{tx g}, x_{rx e}) p_g``), times the channel's ``interference_scale`` for ``g != e``,
``C_e = K [ln(sigma + sum_g M_eg W_eg) - ln(sigma + sum_{g != e} M_eg W_eg)]``; each ``W_eg``
depends on ``y_g`` and on one distance.  The planner's control-traffic floors
(``Settings.link_p_min_w``) are not part of this baseline.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

from .planner import (
    Channel,
    FlowPlan,
    LinkPlan,
    Plan,
    StartPoint,
    band_links,
    check_plan,
)

#: log-power floor below p_max: 1e-13 of the budget is no power at all for any link
_Y_FLOOR = 30.0


@dataclass
class NLPResult:
    """The baseline's plan (re-checked like the planner's), and how the solver ended."""

    plan: Plan
    success: bool
    message: str
    iterations: int
    solve_s: float


class _Problem:
    """Values and Jacobians of (25)'s constraints in the stacked variable ``[x_m, y, c, r]``."""

    def __init__(self, start: StartPoint, channel: Channel, trust_region_m: float) -> None:
        nodes, pairs, flows = start.nodes, start.pairs, start.flows
        self.channel, self.R = channel, trust_region_m
        self.n, self.P, self.B, self.F = len(nodes), len(pairs), len(channel.bands), len(flows)
        self.E = self.P * self.B
        self.tx, self.rx, self.band = band_links(pairs, self.B)
        self.pi = np.array([i for i, _ in pairs], int)
        self.pj = np.array([j for _, j in pairs], int)
        self.x0 = np.array([nd.position for nd in nodes], float)
        self.xhat = np.array([nd.target for nd in nodes], float)
        self.mob = np.array([k for k, nd in enumerate(nodes) if not nd.fixed], int)
        self.nm = len(self.mob)
        self.c1 = np.array([channel.bands[b].c1 for b in self.band])
        self.c2 = np.array([channel.bands[b].c2 for b in self.band])
        self.sigma = np.array([channel.bands[b].noise_w for b in self.band])
        self.lpmax = np.log([nodes[t].p_max for t in self.tx]) if self.E else np.zeros(0)
        E = self.E
        same = self.band[:, None] == self.band[None, :]
        # the model in effect (``none`` at scale 0), every interference term times the scale
        model = channel.heard
        self.wscale = np.where(np.eye(E, dtype=bool), 1.0, channel.interference_scale)
        if model == "paper":
            self.M = same
            # W_eg depends on the distance of g's own link
            self.da, self.db = np.tile(self.tx, (E, 1)), np.tile(self.rx, (E, 1))
        elif model == "physical":
            self.M = same & (self.tx[None, :] != self.rx[:, None])
            self.da, self.db = np.tile(self.tx, (E, 1)), np.tile(self.rx[:, None], (1, E))
        else:
            self.M = np.eye(E, dtype=bool)
            self.da, self.db = np.tile(self.tx, (E, 1)), np.tile(self.rx, (E, 1))
        self.off = self.M & ~np.eye(E, dtype=bool)
        # objective normalisation of the planner: move cost <= ~1 within the trust region
        reach = np.linalg.norm(self.x0[self.mob] - self.xhat[self.mob], axis=1) + self.R
        self.scale2 = 1.0 / max(1.0, float(np.sum(reach ** 2)))
        idx = {nd.id: k for k, nd in enumerate(nodes)}
        self.a = np.zeros((self.F, self.n))
        for phi, f in enumerate(flows):
            for i, v in f.demand.items():
                self.a[phi, idx[i]] = v
        self.dest = np.array([idx[f.dest] for f in flows], int)
        self.nv = 2 * self.nm + 2 * E + self.F * self.P

    # ----- layout
    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nm2, E = 2 * self.nm, self.E
        x = self.x0.copy()
        x[self.mob] = z[:nm2].reshape(self.nm, 2)
        return x, z[nm2:nm2 + E], z[nm2 + E:nm2 + 2 * E], z[nm2 + 2 * E:].reshape(self.F, self.P)

    def pack(self, x: np.ndarray, y: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
        return np.r_[x[self.mob].ravel(), y, c, r.ravel()]

    # ----- objective
    def objective(self, z: np.ndarray) -> float:
        x = self.split(z)[0]
        return self.scale2 * float(np.sum((x[self.mob] - self.xhat[self.mob]) ** 2))

    def objective_grad(self, z: np.ndarray) -> np.ndarray:
        x = self.split(z)[0]
        g = np.zeros(self.nv)
        g[:2 * self.nm] = 2 * self.scale2 * (x[self.mob] - self.xhat[self.mob]).ravel()
        return g

    # ----- (8): K ln(1 + SINR) - c >= 0
    def _received(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray]:
        v = x[self.da] - x[self.db]
        d = np.linalg.norm(v, axis=2)
        W = np.where(self.M, self.wscale * np.exp(self.c1[None, :] - self.c2[None, :] * d
                                                  + y[None, :]), 0.0)
        return W, v, d

    def capacity(self, z: np.ndarray) -> np.ndarray:
        x, y, c, _ = self.split(z)
        W, _, _ = self._received(x, y)
        A = self.sigma + W.sum(axis=1)
        Bm = A - np.diag(W)
        return self.channel.K * (np.log(A) - np.log(Bm)) - c

    def capacity_jac(self, z: np.ndarray) -> np.ndarray:
        x, y, _, _ = self.split(z)
        E, nm2 = self.E, 2 * self.nm
        W, v, d = self._received(x, y)
        A = self.sigma + W.sum(axis=1)
        Bm = A - np.diag(W)
        kap = self.channel.K * (1.0 / A[:, None] - np.where(self.off, 1.0, 0.0) / Bm[:, None])
        KW = np.where(self.M, kap * W, 0.0)              # dC_e / dy_g
        J = np.zeros((E, self.nv))
        J[:, nm2:nm2 + E] = KW
        J[:, nm2 + E:nm2 + 2 * E] = -np.eye(E)
        # distance terms: dW_eg/dx_a = -c2 W_eg u_ab, dW_eg/dx_b = +c2 W_eg u_ab
        u = v / np.maximum(d, 1e-9)[:, :, None]
        gx = -(self.c2[None, :] * KW)[:, :, None] * u    # (E, E, 2) on node a; minus on b
        Jx = np.zeros((E, self.n, 2))
        rows = np.repeat(np.arange(E), E)
        np.add.at(Jx, (rows, self.da.ravel()), gx.reshape(-1, 2))
        np.add.at(Jx, (rows, self.db.ravel()), -gx.reshape(-1, 2))
        J[:, :nm2] = Jx[:, self.mob, :].reshape(E, nm2)
        return J

    # ----- (10): 1 - sum p / p_max >= 0
    def budgets(self, z: np.ndarray) -> np.ndarray:
        y = self.split(z)[1]
        out = np.zeros(self.n)
        np.add.at(out, self.tx, np.exp(y - self.lpmax))
        return 1.0 - out[sorted(set(self.tx.tolist()))]

    def budgets_jac(self, z: np.ndarray) -> np.ndarray:
        y = self.split(z)[1]
        txn = sorted(set(self.tx.tolist()))
        J = np.zeros((len(txn), self.nv))
        for row, t in enumerate(txn):
            mine = np.nonzero(self.tx == t)[0]
            J[row, 2 * self.nm + mine] = -np.exp(y[mine] - self.lpmax[mine])
        return J

    # ----- (9)+(12): sum_f c - sum_phi r >= 0 per pair (linear)
    def link_matrix(self) -> np.ndarray:
        nm2, E, P = 2 * self.nm, self.E, self.P
        J = np.zeros((P, self.nv))
        for e in range(E):
            J[e % P, nm2 + E + e] = 1.0
        for phi in range(self.F):
            J[np.arange(P), nm2 + 2 * E + phi * P + np.arange(P)] = -1.0
        return J

    # ----- (11): out - in = a at every node but the destination (linear)
    def balance_matrix(self) -> tuple[np.ndarray, np.ndarray]:
        nm2, E, P = 2 * self.nm, self.E, self.P
        rows, rhs = [], []
        for phi in range(self.F):
            for i in range(self.n):
                if i == self.dest[phi]:
                    continue
                row = np.zeros(self.nv)
                row[nm2 + 2 * E + phi * P + np.nonzero(self.pi == i)[0]] = 1.0
                row[nm2 + 2 * E + phi * P + np.nonzero(self.pj == i)[0]] = -1.0
                rows.append(row)
                rhs.append(self.a[phi, i])
        return np.array(rows).reshape(-1, self.nv), np.array(rhs)

    # ----- trust region: 1 - ||x - x0||^2 / R^2 >= 0
    def trust(self, z: np.ndarray) -> np.ndarray:
        x = self.split(z)[0]
        return 1.0 - np.sum((x[self.mob] - self.x0[self.mob]) ** 2, axis=1) / self.R ** 2

    def trust_jac(self, z: np.ndarray) -> np.ndarray:
        x = self.split(z)[0]
        J = np.zeros((self.nm, self.nv))
        for k, m in enumerate(self.mob):
            J[k, 2 * k:2 * k + 2] = -2.0 * (x[m] - self.x0[m]) / self.R ** 2
        return J

    def bounds(self) -> list[tuple[float | None, float | None]]:
        total = float(self.a.sum())
        b: list[tuple[float | None, float | None]] = [(None, None)] * (2 * self.nm)
        b += [(float(lp - _Y_FLOOR), float(lp)) for lp in self.lpmax]
        b += [(0.0, total)] * self.E
        for phi in range(self.F):
            # no rate out of the flow's own destination
            b += [(0.0, 0.0) if i == self.dest[phi] else (0.0, total) for i in self.pi]
        return b


def solve_nlp(start: StartPoint, channel: Channel, trust_region_m: float,
              maxiter: int = 300, ftol: float = 1e-10, feas_tol: float = 1e-7) -> NLPResult:
    """SLSQP on (25) from ``start``; the plan is re-checked with :func:`check_plan`."""
    t0 = time.perf_counter()
    pb = _Problem(start, channel, trust_region_m)
    E = pb.E
    y0 = np.clip(np.log(np.maximum(start.power, 1e-300)), pb.lpmax - _Y_FLOOR, pb.lpmax)
    total = float(pb.a.sum())
    z0 = pb.pack(start.x, y0, np.clip(start.capacity, 0.0, total),
                 np.clip(start.rates, 0.0, total))
    Aeq, beq = pb.balance_matrix()
    L = pb.link_matrix()
    cons = [{"type": "ineq", "fun": pb.capacity, "jac": pb.capacity_jac},
            {"type": "ineq", "fun": pb.budgets, "jac": pb.budgets_jac},
            {"type": "ineq", "fun": lambda z: L @ z, "jac": lambda z: L},
            {"type": "ineq", "fun": pb.trust, "jac": pb.trust_jac}]
    if len(beq):
        cons.append({"type": "eq", "fun": lambda z: Aeq @ z - beq, "jac": lambda z: Aeq})
    res = minimize(pb.objective, z0, jac=pb.objective_grad, method="SLSQP", bounds=pb.bounds(),
                   constraints=cons, options={"maxiter": maxiter, "ftol": ftol})
    x, y, c, r = pb.split(res.x)
    solve_s = time.perf_counter() - t0
    # the plan as the solver left it: powers e^y, its capacities and rates (crumbs of 1e-12 of
    # a demand dropped); infeasibility, if any, is for the re-check to report
    nodes = start.nodes
    ids = [nd.id for nd in nodes]
    a_max = max(float(pb.a.max(initial=0.0)), 1e-12)
    r = np.where(r > 1e-12 * a_max, r, 0.0)
    p = np.exp(y)
    links = tuple(LinkPlan(ids[pb.tx[e]], ids[pb.rx[e]], int(pb.band[e]), float(p[e]),
                           float(max(c[e], 0.0))) for e in range(E))
    fplans = tuple(FlowPlan(f.dest, dict(f.demand),
                            {(ids[i], ids[j]): float(r[phi, k])
                             for k, (i, j) in enumerate(start.pairs) if r[phi, k] > 0})
                   for phi, f in enumerate(start.flows))
    planned = tuple(replace(nd, position=(float(x[k, 0]), float(x[k, 1])))
                    for k, nd in enumerate(nodes))
    objective = float(np.sum((x[pb.mob] - pb.xhat[pb.mob]) ** 2))
    plan = Plan(planned, channel, links, fplans, objective, False, int(res.nit), solve_s,
                "SLSQP", start="nlp:" + start.name)
    current = {nd.id: pb.x0[k] for k, nd in enumerate(nodes)}
    viol = check_plan(plan, current, trust_region_m, feas_tol)
    plan.violations = tuple(viol)
    plan.feasible = not viol and math.isfinite(objective)
    return NLPResult(plan, bool(res.success), str(res.message), int(res.nit), solve_s)
