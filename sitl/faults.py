"""Faults in flight, injected into the rate-constrained mission (``sitl.rates``).

Each :class:`Fault` starts at the beginning of period ``at_period`` and lasts ``periods``
periods (a lost vehicle stays lost):

==================  ==========================================================================
``vehicle_lost``    the agent of ``node`` stops dead (process killed): no input read, nothing
                    sent; its vehicle hovers where it was (GUIDED without new setpoints), its
                    radios stay on and keep reporting to the neighbours
``link_outage``     the radio link ``link`` = (a, b) gets no signal in either direction (a
                    deep fade or a blocked line of sight): the SiK pair loses each other
``gcs_outage``      the ground station stops (crash, laptop asleep): reads nothing, sends
                    nothing, then resumes with the state it had
``solver_failure``  every projection in the window raises (a solver crash)
``clock_offset``    the autopilot clock (``SYSTEM_TIME``) of ``node`` runs ``offset_s`` ahead
                    for the whole run, and ``drift_ppm`` fast (GPS time wrong, a companion
                    clock without GPS or NTP); a fixed node's own clock only takes an offset
==================  ==========================================================================

:func:`score` turns a run into what ``bench/faults.py`` reports: when the system noticed and
recovered (in periods and seconds), what it refused, and whether any constraint broke (a
vehicle outside the workspace or two closer than the minimum separation, sampled every second
from the true positions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

FAULT_KINDS = ("vehicle_lost", "link_outage", "gcs_outage", "solver_failure", "clock_offset")
#: true positions may leave the fence or close in by this much (GPS-grade tracking error of
#: the simulated position controller) before it counts as a violation
POSITION_TOLERANCE_M = 1.0


@dataclass(frozen=True)
class Fault:
    """One fault (see the module docstring)."""

    kind: str
    at_period: int = 0
    periods: int = 1
    node: int | None = None
    link: tuple[int, int] | None = None
    offset_s: float = 0.0
    drift_ppm: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if self.at_period < 0 or self.periods < 1:
            raise ValueError("at_period >= 0 and periods >= 1")
        if self.kind in ("vehicle_lost", "clock_offset") and self.node is None:
            raise ValueError(f"{self.kind} needs a node")
        if self.kind == "link_outage" and self.link is None:
            raise ValueError("link_outage needs a link")
        if not (math.isfinite(self.offset_s) and math.isfinite(self.drift_ppm)):
            raise ValueError("offset_s and drift_ppm must be finite")

    def window(self, start_s: float, period_s: float) -> tuple[float, float]:
        """(from, to) virtual time of the fault."""
        t0 = start_s + self.at_period * period_s
        if self.kind == "vehicle_lost":
            return t0, math.inf
        if self.kind == "clock_offset":
            return -math.inf, math.inf
        return t0, t0 + self.periods * period_s


class Switchable:
    """A sans-IO endpoint that can be switched off: then it reads and sends nothing."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.on = True
        self.dropped_bytes = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def deadline(self) -> float:
        return self.inner.deadline() if self.on else math.inf

    def deliver(self, port: str, data: bytes, now: float) -> None:
        if self.on:
            self.inner.deliver(port, data, now)
        else:
            self.dropped_bytes += len(data)

    def run(self, now: float) -> dict[str, bytes]:
        return self.inner.run(now) if self.on else {}

    def flush(self) -> None:
        self.inner.flush()

    def close(self) -> None:
        self.inner.close()


class OutageChannel:
    """The channel truth with some links cut (no signal) during their windows."""

    #: a gain no SiK radio decodes, and below its noise floor by far
    CUT_DB = -250.0

    def __init__(self, inner: Any, cuts: list[tuple[int, int, float, float]]) -> None:
        self.inner = inner
        self.cuts = cuts   # (node index a, node index b, from, to)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def gains_db(self, now: float, positions: Any) -> np.ndarray:
        g = self.inner.gains_db(now, positions)
        for a, b, t0, t1 in self.cuts:
            if t0 <= now < t1:
                g = g.copy()
                g[:, a, b] = g[:, b, a] = self.CUT_DB
        return g


class FailingProjections:
    """Makes the ground station's projections of some periods raise (a solver crash)."""

    def __init__(self, gcs: Any, periods: list[tuple[int, int]]) -> None:
        self.periods = periods   # [from, to) period windows
        self.raised = 0
        inner = gcs._planner   # the station's planner factory (one Planner per node set)

        def planner(*args: Any, **kw: Any) -> Any:
            k = gcs._last_k   # set by the station before it asks for the planner
            if any(a <= k < b for a, b in self.periods):
                self.raised += 1
                return _Broken()
            return inner(*args, **kw)

        gcs._planner = planner


class _Broken:
    def project(self, *args: Any, **kw: Any) -> Any:
        raise RuntimeError("injected solver failure")


def constraint_violations(positions: np.ndarray, mobile: np.ndarray, workspace: np.ndarray,
                          min_separation_m: float) -> tuple[int, int, float]:
    """(outside the fence, pairs too close, smallest separation) of one sample."""
    from sitl.scenario import inside_convex

    xy = positions[:, :2]
    m = xy[mobile]
    # grow the fence by the tolerance: a point within it of the polygon counts as inside
    c = workspace.mean(axis=0)
    grown = c + (workspace - c) * (1.0 + POSITION_TOLERANCE_M /
                                   max(float(np.linalg.norm(workspace - c, axis=1).min()), 1.0))
    outside = int((~inside_convex(grown, m)).sum())
    d = np.linalg.norm(m[:, None, :] - m[None, :, :], axis=2)
    iu = np.triu_indices(len(m), 1)
    sep = float(d[iu].min()) if len(iu[0]) else math.inf
    close = int((d[iu] < min_separation_m - POSITION_TOLERANCE_M).sum())
    return outside, close, sep


def score(fault: Fault, data: dict[str, Any], rows: list[dict[str, Any]],
          records: list[dict[str, Any]], period_s: float) -> dict[str, Any]:
    """Detection and recovery of one fault from a rates run's per-period rows and the
    ground station's records (see the module docstring)."""
    p = fault.at_period
    end = p + fault.periods if fault.kind != "vehicle_lost" else p
    demand = data["demand"]
    sources = [int(s) for s in data["delivered"]["per_source"]]
    live = [s for s in sources if not (fault.kind == "vehicle_lost" and s == fault.node)]
    want = demand * len(live)
    recs = {r["period"]: r for r in records}
    out: dict[str, Any] = {"kind": fault.kind, "at_period": p}
    if fault.kind == "vehicle_lost":
        seen = next((k for k in sorted(recs) if k >= p and fault.node in
                     recs[k].get("agents_lost", [])), None)
        out["replanned_without_it_after_periods"] = None if seen is None else seen - p
    # recovery: the first period from the fault's end on whose delivered rate of the live
    # sources is back within 5% of their demand and stays there for 3 periods
    rec = None
    for k in range(end, len(rows) - 2):
        if all(abs(sum(rows[j].get(f"delivered_{s}", 0.0) for s in live) - want)
               <= 0.05 * want for j in range(k, k + 3)):
            rec = k
            break
    out["recovered_after_periods"] = None if rec is None else rec - end
    out["recovered_after_s"] = None if rec is None else (rec - end) * period_s
    out["delivered_during"] = [round(sum(rows[j].get(f"delivered_{s}", 0.0) for s in live), 3)
                               for j in range(p, min(len(rows), end + 3))]
    out["infeasible_projections"] = sum(not r.get("snapped_feasible") for r in records)
    win = rows[p:end] if end > p else rows[p:p + 1]
    # agents that held their position (no plan, or an infeasible one) during the fault
    out["held_during"] = [r["plans_held"] for r in win]
    # the first period from the fault's end whose feasible plan every agent acknowledged
    back = next((k for k in sorted(recs) if k >= end and recs[k].get("snapped_feasible")
                 and recs[k].get("ack_latency_s") is not None), None)
    out["plans_resumed_after_periods"] = None if back is None else back - end
    if fault.kind == "clock_offset":
        agents = [r["agents_in_period"] for r in rows]
        out["offset_s"] = fault.offset_s
        out["floodmin_complete_fraction"] = round(
            sum(r["floodmin_complete"] for r in rows) / max(1, sum(agents)), 3)
        out["plans_applied_fraction"] = round(
            sum(r["plans_applied"] for r in rows) / max(1, sum(agents)), 3)
    return out
