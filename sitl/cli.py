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
from pathlib import Path
from typing import Any

from onboard.sik_boards import SIK_BOARDS
from sitl.outputs import default_run_dir

log = logging.getLogger("mavswarm")


def _cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else default_run_dir("demo")
    # The simulated links' rate-limited warnings (bad chunks from AT-mode bytes, refused
    # frames) are counted in the run directory; on the demo's terminal they are noise.
    quiet = {} if args.verbose else {
        name: logging.getLogger(name).level
        for name in ("onboard", "groundstation", "radio_sim", "sitl")}
    for name in quiet:
        logging.getLogger(name).setLevel(logging.ERROR)
    try:
        return _demo(args, out)
    finally:
        for name, level in quiet.items():
            logging.getLogger(name).setLevel(level)


def _demo(args: argparse.Namespace, out: Path) -> int:
    from dataclasses import replace

    from .demo import run_demo
    from .scenario import load_scenario

    report = run_demo(out / "radio", seed=args.seed, max_distance_m=args.max_distance,
                      duration_s=args.duration)
    print(report.text())
    if args.periods > 0:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        from .rates import run_rates

        sc = load_scenario(Path(__file__).parent / "scenarios" / "fig3.toml")
        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeElapsedColumn(), transient=True) as bar:
            task = bar.add_task("swarm mission (periods)", total=args.periods)
            swarm = run_rates(replace(sc, seed=args.seed), out / "swarm", args.periods,
                              progress=lambda done, total: bar.update(task, completed=done))
        print(swarm.text())
    return 0


def _sim_scenario(args: argparse.Namespace, name: str, default: str, setup_cls: Any
                  ) -> tuple[Any, Any] | None:
    """The scenario (given, or the packaged ``default``) and its setup; None after printing
    why it cannot run."""
    from onboard.config import ConfigError

    from .scenario import load_scenario

    path = Path(args.scenario) if args.scenario else Path(__file__).parent / "scenarios" / \
        default
    try:
        sc = load_scenario(path)
        return sc, setup_cls.from_scenario(sc, args.periods)
    except (ConfigError, ValueError) as e:
        print(f"mavswarm sim {name}: {e}", file=sys.stderr)
        return None


def _cmd_sim_connectivity(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from .connectivity import TRANSIENT, ConnectivitySetup, run_connectivity

    got = _sim_scenario(args, "connectivity", "fig1.toml", ConnectivitySetup)
    if got is None:
        return 2
    sc, setup = got
    if args.paper_constants:
        setup = replace(setup, algorithm=replace(setup.algorithm, kappa_1=2.0, h_1=1.0))
    if args.guard is not None:
        setup = replace(setup, algorithm=replace(setup.algorithm, guard=args.guard == "on"))
    transient = TRANSIENT if args.transient is None else args.transient
    if transient < 0:
        print("mavswarm sim connectivity: --transient must be at least 0", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else default_run_dir("connectivity")
    if args.jobs < 1 or args.seeds < 1:
        print("mavswarm sim connectivity: --jobs and --seeds must be at least 1", file=sys.stderr)
        return 2
    report = run_connectivity(sc, out, args.periods, args.seeds, setup, jobs=args.jobs,
                              transient=transient, scheduler=args.scheduler,
                              progress=sys.stderr.isatty())
    print(report.text())
    return 0


def _cmd_sim_rates(args: argparse.Namespace) -> int:
    from .rates import RatesSetup, run_rates

    got = _sim_scenario(args, "rates", "fig3.toml", RatesSetup)
    if got is None:
        return 2
    sc, setup = got
    out = Path(args.out) if args.out else default_run_dir("rates")
    report = run_rates(sc, out, args.periods, setup)
    print(report.text())
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from onboard.config import ConfigError

    # Dask is imported by the sweep's runner, only once there is something to run.
    from .sweep import Store, load_sweep, run_sweep

    try:
        sweep = load_sweep(args.sweep)
    except ConfigError as e:
        print(f"mavswarm sweep: {e}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("mavswarm sweep: --workers must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{sweep.name}"
    runs = sweep.runs()
    if args.dry_run:
        store = Store(out) if out.exists() else None
        done = sum(store is not None and store.done(r.key) for r in runs)
        print(f"mavswarm sweep {sweep.name}: {sweep.experiment}, {len(sweep.points())} grid "
              f"points x seeds = {len(runs)} runs, {done} already in {out}/runs/")
        for p in sweep.points():
            print(f"  {p.index}: {p.label()}")
        return 0
    import signal

    def _stop(signum: int, frame: object) -> None:
        # a batch system's SIGTERM at the end of its wall time stops the sweep as Ctrl-C
        # does: the runs done are kept, the local cluster's workers are closed
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    try:
        res = run_sweep(sweep, out, scheduler=args.scheduler, workers=args.workers,
                        retries=args.retries, progress=True, quiet=not args.verbose)
    except KeyboardInterrupt:
        done = sum(Store(out).done(r.key) for r in runs)
        print(f"mavswarm sweep {sweep.name}: stopped; {done} of {len(runs)} runs done in "
              f"{out}/runs/ (run it again to go on)", file=sys.stderr)
        return 130
    print(f"mavswarm sweep {sweep.name}: {sweep.experiment}, {res.runs} runs: ran {res.ran}, "
          f"{res.skipped} already done, {len(res.failed)} failed")
    print(res.report.text())
    return 1 if res.failed else 0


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


def _cmd_keygen(args: argparse.Namespace) -> int:
    from onboard import keyfile, signing

    try:
        if args.passphrase_stdin:
            phrase = sys.stdin.readline().rstrip("\r\n")
        else:
            phrase = signing.generate_passphrase()
        key = signing.passphrase_key(phrase)
        path = keyfile.write_key(args.out, key, overwrite=args.force)
    except (signing.SigningKeyError, OSError) as e:
        print(f"mavswarm keygen: {e}", file=sys.stderr)
        return 2
    fp = signing.fingerprint(key)
    print(f"wrote {path} (32-byte MAVLink 2 signing key, mode 0600, fingerprint {fp})")
    if not args.passphrase_stdin:
        print(f"passphrase (shown once; it is the key): {phrase}")
    print(f"""
Install it:
  agents (every companion computer) and the ground station: copy it readable by the
    service user only, e.g.  install -m 600 {path} /etc/mavswarm/swarm.key
    and name it in the config:  [signing]  key_file = "/etc/mavswarm/swarm.key"
  SiK radios need nothing: they forward signed frames; their own RADIO_STATUS/RADIO
    reports are the only unsigned frames the agents accept on a radio port.
  ArduPilot autopilots (to sign the companion <-> autopilot link too): over USB with
    MAVProxy,  signing setup <passphrase>  (SETUP_SIGNING), or Mission Planner's
    "MAVLink Signing" dialog with the same passphrase; the autopilot then ignores
    unsigned commands on its non-USB MAVLink 2 ports (ArduPilot wiki, MAVLink2 Signing).
  To watch with MAVProxy:  signing key <passphrase>
Check a copy with:  mavswarm keygen --fingerprint FILE   (prints {fp})""")
    return 0


def _cmd_key_fingerprint(path: str) -> int:
    from onboard import keyfile, signing

    try:
        print(signing.fingerprint(keyfile.load_key(path)))
    except signing.SigningKeyError as e:
        print(f"mavswarm keygen: {e}", file=sys.stderr)
        return 2
    return 0


def _cmd_sitl(args: argparse.Namespace) -> int:
    import os

    # BLAS worker threads spin-wait between the channel's small matrix products and would take
    # a whole core from the real-time loop; one thread is plenty (set before numpy loads).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from .harness import run_cli

    return run_cli(args)


def _cmd_agent(args: argparse.Namespace) -> int:
    import os

    # As for sitl: spinning BLAS workers would take a core of the companion computer.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    # Field code only: the agent on a companion computer never loads the simulator.
    from onboard.runtime import run_cli

    if not args.out:
        args.out = str(default_run_dir("agent"))
    return run_cli(args)


def _add_agent_parser(sub: argparse._SubParsersAction) -> None:
    a = sub.add_parser(
        "agent", help="the onboard agent in real time: its autopilot, one radio port per "
                      "neighbour link, events from the ground station",
        description="CONN is a pymavlink connection string: udpout:HOST:PORT, udpin:HOST:PORT, "
                    "tcp:HOST:PORT, or a serial device /dev/ttyUSB0:57600. Stops cleanly on "
                    "Ctrl-C/SIGTERM (no more commands; the vehicle is not disarmed).")
    a.add_argument("--autopilot", metavar="CONN",
                   help="the flight controller (required unless the config's flight.fixed)")
    a.add_argument("--radio", action="append", metavar="CONN",
                   help="one SiK radio port per neighbour, in the order of the config's "
                        "radios.neighbours (repeatable)")
    a.add_argument("--config", required=True, metavar="FILE", help="agent configuration (TOML)")
    a.add_argument("--events", metavar="CONN", help="where events are announced (TUNNEL)")
    a.add_argument("--clock", metavar="CONN",
                   help="a fixed node only: keep step with this MAVLink system's SYSTEM_TIME "
                        "(listened to, never commanded), e.g. a simulated mast or a SITL "
                        "autopilot at a speed-up; default: this computer's clock")
    a.add_argument("--out", metavar="DIR", help="run directory (default runs/agent-<UTC time>)")
    a.add_argument("--check", action="store_true",
                   help="pre-flight report: connect, read the autopilot's fence, failsafes "
                        "and readiness, print a pass/fail table and exit (0: all pass); "
                        "never arms")
    a.add_argument("--apply", action="store_true",
                   help="with --check: first set the fence and failsafe the agent would "
                        "set before arming (ArduPilot's FENCE_*/FS_GCS_*, PX4's GF_*/COM_*); "
                        "refused on an armed vehicle")
    a.set_defaults(func=_cmd_agent)


def _add_sitl_parser(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "sitl", help="a scenario's vehicles and radio links in real time on loopback ports "
                     "(simulated ArduCopter, or real ArduPilot SITL), until Ctrl-C",
        description="Serve each vehicle like ArduPilot SITL -I k (TCP 5760+10k SERIAL0, "
                    "5762/5763+10k SERIAL1/2, UDP 14600+10k for a GCS) and each radio link "
                    "end as a UDP port; UDP ports reply to whoever sent to them last. "
                    "A port base of 0 picks free ports; --endpoints says where everything is.")
    s.add_argument("scenario", nargs="?", help="scenario file (TOML)")
    s.add_argument("--vehicles", type=int, help="instead of a file: N vehicles on a line")
    s.add_argument("--spacing", type=float, default=30.0, help="line spacing, m (--vehicles)")
    s.add_argument("--seed", type=int, default=0, help="seed of the line scenario")
    s.add_argument("--out", help="run directory (default runs/sitl-<UTC time>)")
    s.add_argument("--duration", type=float, help="stop after S simulated seconds")
    s.add_argument("--speedup", type=float, default=1.0,
                   help="simulated time runs S times wall time (SITL's --speedup)")
    s.add_argument("--realistic-warmup", action="store_true",
                   help="real SITL's start-up timeline (arming possible after 43 s)")
    s.add_argument("--endpoints", help="write the JSON table of connection strings here")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    s.add_argument("--tcp-base", "--base-port", dest="tcp_base", type=int, default=None,
                   help="SERIAL0 TCP port of the first vehicle (default 5760; 6760 for the "
                        "harness's proxies with --autopilot arducopter)")
    s.add_argument("--udp-base", type=int, default=None,
                   help="UDP port of the first vehicle (default 14600, the GCS port; with "
                        "--personality px4 14580 + i, PX4 SITL's offboard link, which sends "
                        "to 14540 + i until a client speaks)")
    s.add_argument("--personality", choices=("arducopter", "px4"), default=None,
                   help="what the simulated vehicles speak (default: the scenario's, else "
                        "arducopter)")
    s.add_argument("--px4-mode-delay", type=float, default=0.0, metavar="S",
                   help="PX4 personality: a commanded mode change takes effect S seconds "
                        "after its ack (default 0)")
    s.add_argument("--link-base", type=int, default=15600,
                   help="UDP port of the first radio link's first end (default 15600)")
    s.add_argument("--stream-rate", type=float, default=4.0,
                   help="stream rate of the UDP GCS ports, Hz, as MAVProxy's (default 4)")
    s.add_argument("--tcp-stream-rate", type=float, default=0.0,
                   help="stream rate of the TCP serial ports at boot, Hz (default 0: "
                        "nothing until asked, like SITL)")
    s.add_argument("--autopilot", choices=("sim", "arducopter", "px4"), default="sim",
                   help="simulated vehicles (default) or real ArduCopter / PX4 SIH SITL "
                        "processes")
    s.add_argument("--ardupilot-bin",
                   help="arducopter binary (default $MAVSWARM_ARDUPILOT_BIN)")
    s.add_argument("--px4-dir", metavar="DIR",
                   help="PX4 SITL build directory, with bin/px4 (default $MAVSWARM_PX4_DIR)")
    s.add_argument("--model", default="+", help="SITL frame model (default +)")
    s.add_argument("--defaults", action="append",
                   help="SITL parameter defaults file (repeatable; default copter.parm "
                        "from the binary's source tree when found)")
    s.add_argument("--sitl-base-port", type=int, default=5760,
                   help="SERIAL0 port of the first SITL instance (passed as --base-port "
                        "when not 5760)")
    s.set_defaults(func=_cmd_sitl)


def _cmd_plan(args: argparse.Namespace) -> int:
    # Ground-station code only: the planner never loads the simulator.
    from groundstation.plan_io import load_config, write_plan
    from groundstation.planner import Planner
    from onboard.config import ConfigError

    try:
        request = load_config(args.config)
    except ConfigError as e:
        print(f"mavswarm plan: {e}", file=sys.stderr)
        return 2
    plan = Planner(request).project()
    snapped = None
    if args.sik_board:
        from groundstation.radio_power import snap_plan

        # the powers the radios will really use, and the plan re-checked with them
        snapped = snap_plan(plan, args.sik_board)
        plan = snapped.plan
    write_plan(plan, args.out)
    if args.plot:
        from groundstation.plot import plot_plan

        plot_plan(plan, args.plot)
    print(json.dumps({"out": str(args.out), "feasible": plan.feasible,
                      "objective_m2": plan.objective, "iterations": plan.iterations,
                      "start": plan.start, "solve_s": round(plan.solve_s, 4),
                      "solver": plan.solver, "total_power_w": plan.total_power(),
                      "unmet": [{"flow": phi, "node": i, "rate": s}
                                for (phi, i), s in plan.unmet.items()],
                      "violations": list(plan.violations),
                      **({"sik_board": args.sik_board,
                          "ats4_dbm": {f"{a}->{b}/{band}": lv
                                       for (a, b, band), lv in snapped.levels_dbm.items()}}
                         if snapped is not None else {})}, indent=1))
    # 1: the file is written but says feasible: false (keep flying the last feasible plan)
    return 0 if plan.feasible else 1


def _add_plan_parser(sub: argparse._SubParsersAction) -> None:
    pl = sub.add_parser(
        "plan", help="one projection (25) of a configuration onto the rate constraints: "
                     "waypoints, per-link powers, per-flow routing rates (plan JSON)",
        description="Reads CONFIG (TOML: channel, planner, nodes, flows; see "
                    "groundstation/examples/fig3.toml), writes the plan file. Exit status 0 "
                    "when the plan is feasible, 1 when it is written with feasible: false, "
                    "2 for a bad configuration.")
    pl.add_argument("config", help="planner configuration (TOML)")
    pl.add_argument("--out", required=True, help="plan file to write (JSON)")
    pl.add_argument("--plot", help="also draw the plan as in the paper's Fig. 3 (PNG)")
    pl.add_argument("--sik-board", choices=SIK_BOARDS,
                    help="snap the powers to this SiK board's ATS4 levels and re-check")
    pl.set_defaults(func=_cmd_plan)


def _cmd_gcs(args: argparse.Namespace) -> int:
    # Ground-station code only: the station never loads the simulator.
    from groundstation.runtime import run_cli

    args.out = args.out or str(default_run_dir("gcs"))
    return run_cli(args)


def _add_gcs_parser(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser(
        "gcs", help="the ground-station service in real time: collects the agents' x_hat, "
                    "projects them (25), sends each agent its PLAN and ROUTEs",
        description="Reads CONFIG (TOML: the planner's channel, planner, nodes and flows, plus "
                    "[gcs] and one [[agents]] table per agent with its pymavlink connection "
                    "string; see groundstation/examples/gcs.toml). Exit status 0 when stopped "
                    "(Ctrl-C, SIGTERM, --duration), 2 for a bad configuration.")
    g.add_argument("--config", required=True, metavar="FILE",
                   help="ground-station configuration (TOML)")
    g.add_argument("--out", metavar="DIR", help="run directory (default runs/gcs-<UTC time>)")
    view = g.add_mutually_exclusive_group()
    view.add_argument("--status", dest="status", action="store_true", default=None,
                      help="the live status view even when stdout is not a terminal "
                           "(rich then prints the last view at exit)")
    view.add_argument("--no-status", dest="status", action="store_false",
                      help="no live view: one line per projection on stdout")
    g.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    g.add_argument("--clock", metavar="CONN",
                   help="follow this MAVLink system's SYSTEM_TIME (e.g. a simulated mast's or "
                        "an SITL's spare serial port): the station's timers run on the "
                        "swarm's clock, at SITL's --speedup too (default: this computer's)")
    g.set_defaults(func=_cmd_gcs)


def _cmd_configs(args: argparse.Namespace) -> int:
    import json
    import time

    from .connectivity import ConnectivitySetup
    from .kit import is_rates, write_kit
    from .rates import RatesSetup

    class _Setup:   # a [rates] scenario is flown in rate mode, with the ground station
        @staticmethod
        def from_scenario(sc: Any, periods: int | None) -> Any:
            return (RatesSetup if is_rates(sc) else ConnectivitySetup).from_scenario(sc, periods)

    got = _sim_scenario(args, "configs", "fig1.toml", _Setup)
    if got is None:
        return 2
    sc, setup = got
    endpoints = None
    if args.endpoints:
        try:
            endpoints = json.loads(Path(args.endpoints).read_text())
        except (OSError, ValueError) as e:
            print(f"mavswarm configs: {args.endpoints}: {e}", file=sys.stderr)
            return 2
    start = args.mission_start if args.mission_start is not None else \
        float(int(time.time()) + 120)
    try:
        kit = write_kit(sc, Path(args.out), start, args.periods, setup, endpoints)
    except ValueError as e:
        print(f"mavswarm configs: {e}", file=sys.stderr)
        return 2
    print(f"configs: {len(kit.agents)} agent files, "
          + (f"{kit.gcs.name} (the ground station), " if kit.gcs is not None else "")
          + f"{kit.key.name}, events.csv, wiring.md in {kit.dir}; period {kit.period_s:g} s, "
          f"mission start {kit.mission_start:.0f} (Unix)")
    return 0


def _add_configs_parser(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser(
        "configs", help="the field kit of a scenario: one agent.toml per vehicle, the ground "
                        "station's gcs.toml (rate scenarios), the swarm key, the seeded events "
                        "and a wiring table",
        description="Writes agent<id>.toml (the fast simulator's agents, read back by "
                    "mavswarm agent), for a scenario with [rates] gcs.toml (the fast "
                    "simulator's ground station, read back by mavswarm gcs --config), "
                    "swarm.key, events.csv (the scenario's seeded draw), wiring.json and "
                    "wiring.md (ports in --radio order, ground links, commands). Where each "
                    "scenario key goes: sitl/kit.py.")
    c.add_argument("scenario", nargs="?", help="scenario file (default: the packaged fig1)")
    c.add_argument("--out", required=True, metavar="DIR", help="where to write the kit")
    c.add_argument("--periods", type=int, help="events for this many periods (default: the "
                                               "file's)")
    c.add_argument("--mission-start", type=float, metavar="UNIX",
                   help="period 0's start, Unix time (default: 2 minutes from now)")
    c.add_argument("--endpoints", metavar="FILE",
                   help="a running mavswarm sitl's endpoints table: wire its ports")
    c.set_defaults(func=_cmd_configs)


def _cmd_mission(args: argparse.Namespace) -> int:
    from onboard.config import ConfigError

    from .mission import MissionError, MissionOptions, report_text, run_mission

    path = Path(args.scenario) if args.scenario else \
        Path(__file__).parent / "scenarios" / "mission_small.toml"
    out = Path(args.out) if args.out else default_run_dir("mission")
    opts = MissionOptions(autopilot=args.autopilot, ardupilot_bin=args.ardupilot_bin,
                          personality=args.personality,
                          speedup=args.speedup, periods=args.periods,
                          lead_s=args.lead if args.lead is not None else
                          90.0 if args.autopilot == "arducopter" else 30.0,
                          at_end=args.at_end, live=args.live, transient=args.transient)
    try:
        data = run_mission(path, out, opts)
    except (MissionError, ConfigError, ValueError) as e:
        print(f"mavswarm mission: {e}", file=sys.stderr)
        return 2
    print(report_text(data))
    return 1 if data["exited_early"] or (data.get("ground_station") or {}).get("exited_early") \
        else 0


def _add_mission_parser(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser(
        "mission", help="the whole swarm in real time from one scenario file: harness, event "
                        "source (or, for a [rates] scenario, the ground station) and one "
                        "agent process per node, then the report",
        description="Starts mavswarm sitl, writes the field kit (mavswarm configs) into the "
                    "run directory, starts mavswarm events (a scenario with [rates]: mavswarm "
                    "gcs, which plans and announces the events on the ground links) and one "
                    "mavswarm agent per node, waits for them and runs the periods; Ctrl-C "
                    "stops everything cleanly. Exit status 0, 1 if an agent (or the ground "
                    "station) exited early, 2 if the mission could not start.")
    m.add_argument("scenario", nargs="?",
                   help="scenario file (default: the packaged mission_small, a base and "
                        "three robots)")
    m.add_argument("--autopilot", choices=("sim", "arducopter"), default="sim",
                   help="simulated ArduCopters (default) or real ArduPilot SITL")
    m.add_argument("--ardupilot-bin", metavar="PATH",
                   help="the arducopter SITL binary (default $MAVSWARM_ARDUPILOT_BIN)")
    m.add_argument("--personality", choices=("arducopter", "px4"), default=None,
                   help="what the simulated vehicles speak (default: the scenario's); a PX4 "
                        "team is flown with the MAVSDK backend")
    m.add_argument("--speedup", type=float, default=1.0, help="simulation speed-up")
    m.add_argument("--periods", type=int, help="periods to run (default: the file's)")
    m.add_argument("--lead", type=float, default=None, metavar="S",
                   help="bring-up time before period 0, vehicle seconds (default 30; 90 with "
                        "--autopilot arducopter, whose EKF takes about 43 s before arming)")
    m.add_argument("--at-end", choices=("hold", "land"), default="hold",
                   help="leave the vehicles holding (default) or land them")
    m.add_argument("--transient", type=int, default=0, metavar="N",
                   help="periods left out of the report's per-seed gain figures")
    view = m.add_mutually_exclusive_group()
    view.add_argument("--live", dest="live", action="store_true", default=None,
                      help="the live view even when stdout is not a terminal")
    view.add_argument("--no-live", dest="live", action="store_false", help="no live view")
    m.add_argument("--out", metavar="DIR", help="run directory (default runs/mission-<UTC>)")
    m.set_defaults(func=_cmd_mission)


def _cmd_events(args: argparse.Namespace) -> int:
    from groundstation.events import run_cli

    args.out = args.out or str(default_run_dir("events"))
    return run_cli(args)


def _add_events_parser(sub: argparse._SubParsersAction) -> None:
    e = sub.add_parser(
        "events", help="the event source in real time: announces each period's event Z^k to "
                       "the agents (a schedule file and/or an operator's UDP port)",
        description="Agents connect with --events udpout:HOST:PORT (their heartbeats say "
                    "where they are); Z^k goes to each of them --lead seconds before period k "
                    "(groundstation/events.py). Exit status 0 at the mission's end or when "
                    "stopped, 2 for bad input.")
    e.add_argument("--config", metavar="AGENT_TOML",
                   help="an agent's configuration: the mission start and period length")
    e.add_argument("--mission-start", type=float, metavar="UNIX", help="instead of --config")
    e.add_argument("--period", type=float, metavar="S", help="instead of --config")
    e.add_argument("--schedule", metavar="CSV",
                   help="period,east,north (or t_s,east,north) rows, e.g. a kit's events.csv")
    e.add_argument("--operator", metavar="CONN",
                   help='also take {"x": east, "y": north} JSON lines on this UDP port '
                        "(udpin:HOST:PORT)")
    e.add_argument("--listen", default="udpin:127.0.0.1:14560", metavar="CONN",
                   help="where agents connect (default udpin:127.0.0.1:14560; port 0: any)")
    e.add_argument("--key", metavar="FILE", help="the swarm's signing key (mavswarm keygen)")
    e.add_argument("--lead", type=float, default=3.0, metavar="S",
                   help="announce Z^k this long before period k starts (default 3)")
    e.add_argument("--periods", type=int, metavar="N", help="stop after N periods")
    e.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    e.add_argument("--out", metavar="DIR", help="run directory (default runs/events-<UTC time>)")
    e.set_defaults(func=_cmd_events)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    p = argparse.ArgumentParser(
        prog="mavswarm",
        description="MAVLink swarm controller: adaptive coverage under communication "
                    "constraints (simulator, onboard agent, ground station).")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="simulated runs with reports: a vehicle flying over an "
                                    "emulated SiK link (radio/), then the full swarm mission: "
                                    "coverage with end-to-end rates to a base station (swarm/)")
    d.add_argument("--periods", type=int, default=40,
                   help="periods of the swarm mission (0: radio flight only)")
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

    sim = sub.add_parser("sim", help="simulated experiments on the fast simulator")
    simsub = sim.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    c = simsub.add_parser("connectivity", help="the paper's Fig. 1/2 experiment: SPSA agents "
                                              "(Algorithm 1) against the model-based oracle")
    c.add_argument("scenario", nargs="?", help="scenario file (default: the packaged fig1)")
    c.add_argument("--periods", type=int, default=None, help="periods (default: the file's)")
    c.add_argument("--seeds", type=int, default=1, help="seeds to pool the curves over")
    c.add_argument("--jobs", type=int, default=1,
                   help="local Dask worker processes sharing the seeds (default 1: none, the "
                        "seeds run here; results do not depend on it)")
    c.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the seeds on an existing Dask cluster (tcp://HOST:8786; "
                        "docs/sweep.md)")
    c.add_argument("--out", help="run directory (default runs/connectivity-<UTC time>)")
    c.add_argument("--paper-constants", action="store_true",
                   help="kappa_1 = 2, h_1 = 1 as printed (units as in onboard.rssi)")
    c.add_argument("--guard", choices=("on", "off"), default=None,
                   help="the connectivity guard on or off whatever the file says (the "
                        "scenario's [algorithm] guard; level guard_db, default h_1 - 2 dB)")
    c.add_argument("--transient", type=int, default=None,
                   help="periods left out of the per-seed network figures while the team "
                        "flies out (default 50)")
    c.set_defaults(func=_cmd_sim_connectivity)
    rt = simsub.add_parser("rates", help="the paper's Fig. 3 experiment: coverage with end-to-end "
                                         "rates held by the ground station's projection (25)")
    rt.add_argument("scenario", nargs="?",
                    help="scenario file (default: the packaged fig3, a band per link; "
                         "sitl/scenarios/fig3_shared.toml: one shared band, as in the paper)")
    rt.add_argument("--periods", type=int, default=None, help="periods (default: the file's)")
    rt.add_argument("--out", help="run directory (default runs/rates-<UTC time>)")
    rt.set_defaults(func=_cmd_sim_rates)

    sw = sub.add_parser("sweep", help="seeds x parameters of a simulated experiment on a Dask "
                                      "cluster (local or not), resumable; pooled report",
                        description="Run every (grid point, seed) of SWEEP.toml "
                                    "(docs/sweep.md) as one task; results are kept in "
                                    "OUT/runs/, so running it again runs only what is "
                                    "missing. Exit 1 if a run failed (listed).")
    sw.add_argument("sweep", metavar="SWEEP.toml", help="sweep file (e.g. the packaged "
                                                        "sitl/sweeps/example.toml)")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="an existing Dask cluster's scheduler, tcp://HOST:8786 (default: a "
                         "local cluster on loopback)")
    sw.add_argument("--workers", type=int, default=None, metavar="N",
                    help="local worker processes (default: one per core)")
    sw.add_argument("--out", metavar="DIR",
                    help="sweep directory (default runs/sweep-<name>: the same one each time, "
                         "so that a sweep resumes)")
    sw.add_argument("--retries", type=int, default=2,
                    help="times a run is started again after its worker died (default 2)")
    sw.add_argument("--dry-run", action="store_true",
                    help="list the grid points and how many runs are done; run nothing")
    sw.set_defaults(func=_cmd_sweep)

    k = sub.add_parser("keygen", help="write a MAVLink 2 signing key for the swarm (mode 0600) "
                                      "and print how to install it")
    k.add_argument("out", nargs="?", default="swarm.key", help="key file (default swarm.key)")
    k.add_argument("--force", action="store_true", help="overwrite an existing file")
    k.add_argument("--passphrase-stdin", action="store_true",
                   help="derive the key from a passphrase read from stdin (as MAVProxy does)")
    k.add_argument("--fingerprint", metavar="FILE", help="print a key file's fingerprint")
    k.set_defaults(func=lambda a: _cmd_key_fingerprint(a.fingerprint) if a.fingerprint
                   else _cmd_keygen(a))

    _add_sitl_parser(sub)
    _add_agent_parser(sub)
    _add_plan_parser(sub)
    _add_gcs_parser(sub)
    _add_events_parser(sub)
    _add_configs_parser(sub)
    _add_mission_parser(sub)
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
