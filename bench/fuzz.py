"""Fuzz benchmark, as JSON: hostile input survived per target, and whether it still works.

For each target, ``--inputs`` hostile inputs (random bytes, truncated, bit-flipped, wrong-CRC,
oversize and lying-length MAVLink 2/1 frames, frames split across reads, valid frames with
absurd values; on signed targets also unsigned, wrong-key, replayed and forged-source frames)
interleaved with valid traffic, checked after every ``--batch`` inputs (``tests.fuzz.common.run``):

- ``inputs``, ``inputs_per_s``, ``seconds``;
- ``rejected_total`` and ``rejected`` (the target's own counters), ``logged_warnings``;
- ``exceptions`` and the first ``failures`` with the input that raised;
- ``max_sizes`` of every buffer, queue and table against its cap (``over_cap``),
  ``rss_growth_bytes`` (peak resident size over the run minus the size after warm-up), and a
  second, traced run of ``--trace-inputs`` inputs (same seed; ``tracemalloc`` makes Python
  about 10x slower) for ``memory_growth_bytes`` / ``memory_peak_growth_bytes``;
- ``probes``, ``max_probe_frames``: valid traffic after every batch must be reflected in the
  target's state, and ``health``;
- ``baseline`` (agent targets): the health of the same rig, seed and number of steps run
  without hostile input, in the same bench run;
- ``checks``: every figure ``all_ok`` requires, each ``{"value", "bound", "op", "ok"}``
  (``tests.fuzz.common.checks``, the same the tests apply): no exception; every probe answered
  within two valid frames and at most one valid frame of the rigs' own traffic lost per 10,000
  inputs (and one), which only a false frame passing the 16-bit CRC by chance can cost
  (``tests.fuzz.common.PROBE_FRAMES``); every size under its cap; resident growth under 64 MiB and
  traced growth under 8 MiB; the agent's periods at least the baseline's less one and its
  Floodmin-complete periods at least 90% of the baseline's, in a period or ready, the vehicle
  still GUIDED; every serial port of the vehicle answering every probe; the station projecting
  every probe's period, feasibly, with its PLAN at every agent; nothing malformed (or, signed,
  unsigned) sent by any target; every counted input (signing refusals, the station's
  counters) counted.

``all_ok``: every check of every target holds.

Targets: ``agent`` and ``agent_signed`` (MAVLink 2 signing on: the agent, its neighbours and its
event source sign; the radios' reports stay unsigned), ``agent_all`` (also the autopilot's mode
and clock spoofs: a mode other than GUIDED is a pilot taking over and ends the period by
design, so no pace is required), ``vehicle`` and ``vehicle_signed`` (the simulated vehicle,
signing as ArduPilot does), ``gcs`` and ``gcs_signed`` (the ground-station service,
``GroundStation``, on its agent ports; one probe = one projection, so ``--batch`` bounds the
projections).

    python bench/fuzz.py [--inputs 100000] [--trace-inputs 10000] [--batch 1000] [--seed 0]
                         [--targets agent,agent_signed,...] [--quick]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
# the fuzzing lives in the tests (not installed): the repository root makes them importable
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import machine

from tests.fuzz.targets import TARGETS, evaluate

KEYS = ("inputs", "inputs_per_s", "seconds", "exceptions", "rejected_total", "rejected",
        "logged_warnings", "rss_growth_bytes", "probes", "probe_failures", "max_probe_frames",
        "max_sizes", "over_cap", "health", "kinds", "failures")


def bench_target(name: str, n: int, n_traced: int, seed: int, batch: int
                 ) -> dict[str, object]:
    """One target's figures, its baseline's health and its checks."""
    v = evaluate(name, n, seed, batch, trace_inputs=n_traced)
    d = v.report.as_dict()
    out: dict[str, object] = {k: d[k] for k in KEYS}
    if v.baseline is not None:
        out["baseline"] = {"steps": v.baseline.steps, "seconds": v.baseline.seconds,
                           "health": v.baseline.health}
    if v.traced is not None:
        t = v.traced
        out["traced"] = {"inputs": t.inputs, "exceptions": t.exceptions,
                         "memory_growth_bytes": t.memory_growth_bytes,
                         "memory_peak_growth_bytes": t.memory_peak_growth_bytes}
    out["checks"] = {k: c.as_dict() for k, c in v.checks.items()}
    out["ok"] = v.ok
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--trace-inputs", type=int, default=10_000,
                    help="inputs of the traced run (0: none)")
    ap.add_argument("--quick", action="store_true", help="5000 inputs, 1000 traced")
    args = ap.parse_args()
    n, n_traced = (5000, 1000) if args.quick else (args.inputs, args.trace_inputs)
    t0 = time.perf_counter()
    targets = {name: bench_target(name, n, n_traced, args.seed, args.batch)
               for name in args.targets.split(",")}
    out = {"benchmark": "fuzz", "machine": machine(), "seed": args.seed, "batch": args.batch,
           "targets": targets, "all_ok": all(t["ok"] for t in targets.values()),
           "wall_s": time.perf_counter() - t0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
