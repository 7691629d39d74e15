"""The fuzz targets by name (:data:`TARGETS`), each built, run and checked in one call
(:func:`fuzz_target`, :func:`evaluate`), as the tests and ``bench/fuzz.py`` run them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from tests.fuzz.agent_rig import AgentRig
from tests.fuzz.common import Check, Report, Rig, checks, run
from tests.fuzz.gcs_rig import GcsRig
from tests.fuzz.vehicle_rig import VehicleRig

TARGETS: dict[str, Callable[[int], Rig]] = {
    "agent": AgentRig,
    "agent_signed": lambda seed: AgentRig(seed, signed=True),
    "agent_all": lambda seed: AgentRig(seed, state_spoofs=True),
    "vehicle": VehicleRig,
    "vehicle_signed": lambda seed: VehicleRig(seed, signed=True),
    "gcs": GcsRig,
    "gcs_signed": lambda seed: GcsRig(seed, signed=True)}
#: Ticks of valid traffic before the first hostile input (bring-up done, periods started; the
#: gcs rigs bring their station up themselves: heartbeats, period 1 projected).
WARMUP_TICKS = {"agent": 2500, "agent_signed": 2500, "agent_all": 2500, "vehicle": 500,
                "vehicle_signed": 500, "gcs": 0, "gcs_signed": 0}


def fuzz_target(name: str, n: int, seed: int = 0, batch: int = 1000,
                trace_memory: bool = False, hostile: bool = True) -> Report:
    """Build the rig ``name`` (a key of :data:`TARGETS`) and :func:`run` it."""
    return _run_target(name, n, seed, batch, trace_memory, hostile)[0]


def _run_target(name: str, n: int, seed: int, batch: int, trace_memory: bool = False,
                hostile: bool = True) -> tuple[Report, Rig]:
    rig = TARGETS[name](seed)
    try:
        return run(rig, n, seed, batch, WARMUP_TICKS[name], trace_memory,
                   hostile=hostile), rig
    finally:
        close = getattr(rig, "close", None)
        if close is not None:
            close()


@dataclass
class Verdict:
    """A fuzz run of one target, what it is compared with, and every check (:func:`checks`)."""

    report: Report
    baseline: Report | None
    traced: Report | None
    checks: dict[str, Check]

    @property
    def ok(self) -> bool:
        """Every check holds."""
        return all(c.ok for c in self.checks.values())


def evaluate(name: str, n: int, seed: int = 0, batch: int = 1000,
             trace_inputs: int = 0) -> Verdict:
    """Fuzz target ``name`` with ``n`` inputs; run it unfuzzed for the same steps where its
    checks need that baseline, and traced for ``trace_inputs`` inputs (0: not); check."""
    rep, rig = _run_target(name, n, seed, batch)
    base = _run_target(name, n, seed, batch, hostile=False)[0] if rig.NEEDS_BASELINE else None
    traced = _run_target(name, trace_inputs, seed, batch, trace_memory=True)[0] \
        if trace_inputs > 0 else None
    return Verdict(rep, base, traced, checks(rig, rep, base, traced))
