"""Fuzz benchmark, as JSON: hostile input survived per target (``sitl.fuzz``).

For each target, ``--inputs`` hostile inputs (random bytes, truncated, bit-flipped, wrong-CRC,
oversize and lying-length MAVLink 2/1 frames, frames split across reads, valid frames with
absurd values) interleaved with valid traffic, checked after every ``--batch`` inputs:

- ``inputs``, ``inputs_per_s``;
- ``rejected_total`` and ``rejected`` (the target's own counters), ``logged_warnings``;
- ``exceptions`` (must be 0) and the first ``failures`` with the input that raised;
- memory: ``max_sizes`` of every buffer, queue and table against its cap (``over_cap`` must be
  empty), ``rss_growth_bytes`` (peak resident size over the run minus the size after warm-up),
  and a second, traced run of ``--trace-inputs`` inputs (same seed; ``tracemalloc`` makes
  Python about 10x slower) for ``memory_growth_bytes`` / ``memory_peak_growth_bytes``;
- ``flowing``: every probe of valid traffic after a batch was reflected in the target's state
  (``max_probe_frames``: the most valid frames one probe needed), plus ``health``.

Targets: ``agent`` (without the inputs of its open issues: autopilot mode and clock spoofs,
non-TUNNEL messages on the events port; see ``tests/test_fuzz.py``), ``agent_all`` (with them),
``vehicle``, ``gcs`` (the ground-station service, ``GroundStation``, on its agent ports; one
probe = one projection, so ``--batch`` bounds the projections) and ``gcs_signed`` (the same
with MAVLink 2 signing).

    python bench/fuzz.py [--inputs 100000] [--trace-inputs 10000] [--batch 1000] [--seed 0]
                         [--targets agent,agent_all,vehicle,gcs,gcs_signed] [--quick]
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
from _common import machine

from sitl import fuzz

RIGS = {
    "agent": lambda seed: fuzz.AgentRig(seed, state_spoofs=False, foreign_events=False),
    "agent_all": lambda seed: fuzz.AgentRig(seed, state_spoofs=True, foreign_events=True),
    "vehicle": fuzz.VehicleRig,
    "gcs": fuzz.GcsRig,
    "gcs_signed": lambda seed: fuzz.GcsRig(seed, signed=True),
}
WARMUP = {"agent": fuzz.WARMUP_TICKS["agent"], "agent_all": fuzz.WARMUP_TICKS["agent"],
          "vehicle": fuzz.WARMUP_TICKS["vehicle"], "gcs": fuzz.WARMUP_TICKS["gcs"],
          "gcs_signed": fuzz.WARMUP_TICKS["gcs_signed"]}


def _run(name: str, n: int, seed: int, batch: int, trace: bool) -> fuzz.Report:
    rig = RIGS[name](seed)
    try:
        return fuzz.run(rig, n, seed, batch, WARMUP[name], trace_memory=trace)
    finally:
        if hasattr(rig, "close"):
            rig.close()


def bench_target(name: str, n: int, n_traced: int, seed: int, batch: int
                 ) -> dict[str, object]:
    d = _run(name, n, seed, batch, trace=False).as_dict()
    keys = ("inputs", "inputs_per_s", "seconds", "exceptions", "rejected_total", "rejected",
            "logged_warnings", "rss_growth_bytes", "probes", "probe_failures",
            "max_probe_frames", "max_sizes", "over_cap", "health", "kinds", "failures")
    out = {k: d[k] for k in keys}
    out["flowing"] = d["probes"] > 0 and d["probe_failures"] == 0
    if n_traced > 0:
        t = _run(name, n_traced, seed, batch, trace=True)
        out["traced"] = {"inputs": t.inputs, "exceptions": t.exceptions,
                         "memory_growth_bytes": t.memory_growth_bytes,
                         "memory_peak_growth_bytes": t.memory_peak_growth_bytes}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--targets", default=",".join(RIGS))
    ap.add_argument("--trace-inputs", type=int, default=10_000,
                    help="inputs of the traced run (0: none)")
    ap.add_argument("--quick", action="store_true", help="5000 inputs, 1000 traced")
    args = ap.parse_args()
    n, n_traced = (5000, 1000) if args.quick else (args.inputs, args.trace_inputs)
    t0 = time.perf_counter()
    targets = {name: bench_target(name, n, n_traced, args.seed, args.batch)
               for name in args.targets.split(",")}
    out = {"benchmark": "fuzz", "machine": machine(), "seed": args.seed, "batch": args.batch,
           "targets": targets,
           "all_ok": all(t["exceptions"] == 0 and t["flowing"] and not t["over_cap"]
                         and t.get("traced", {}).get("exceptions", 0) == 0
                         for t in targets.values()),
           "wall_s": time.perf_counter() - t0}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
