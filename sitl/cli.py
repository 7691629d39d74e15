"""The ``mavswarm`` command.

Subcommands import their implementation lazily, so ``mavswarm agent`` on a companion computer
never loads the simulator and ``mavswarm --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

log = logging.getLogger("mavswarm")


def default_run_dir(command: str, root: str | Path = "runs") -> Path:
    """``runs/<command>-<UTC time>``, the default place a run writes its outputs."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{command}-{stamp}"


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    out = Path(args.out) if args.out else default_run_dir("demo")
    report = run_demo(out, seed=args.seed, max_distance_m=args.max_distance,
                      duration_s=args.duration)
    print(report.text())
    return 0


def _cmd_radio_stats(args: argparse.Namespace) -> int:
    from .radiostats import radio_stats

    result = []
    for path in args.tlog:
        if not Path(path).is_file():
            print(f"mavswarm radio-stats: {path}: no such file", file=sys.stderr)
            return 2
        result.append(radio_stats(path, args.vehicle_sysid))
    print(json.dumps(result if len(result) > 1 else result[0], indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    p = argparse.ArgumentParser(
        prog="mavswarm",
        description="MAVLink swarm controller: adaptive coverage under communication "
                    "constraints (simulator, onboard agent, ground station).")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="simulated run: a vehicle flying over an emulated SiK "
                                    "link, with tlogs, metrics, plots and a report")
    d.add_argument("--out", help="run directory (default runs/demo-<UTC time>)")
    d.add_argument("--seed", type=int, default=1, help="seed of every random process")
    d.add_argument("--max-distance", type=float, default=450.0,
                   help="how far the vehicle flies from the ground radio, m")
    d.add_argument("--duration", type=float, default=None,
                   help="simulated seconds (default: out and back once)")
    d.set_defaults(func=_cmd_demo)

    r = sub.add_parser("radio-stats", help="statistics of the SiK RADIO_STATUS stream in tlogs "
                                           "(rate, rssi vs distance, outages) as JSON")
    r.add_argument("tlog", nargs="+", help="telemetry log(s), real or simulated")
    r.add_argument("--vehicle-sysid", type=int, default=None,
                   help="system whose GLOBAL_POSITION_INT gives the distance (default: first)")
    r.set_defaults(func=_cmd_radio_stats)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mavswarm`` console command."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
