"""``mavswarm sweep``: seeds x parameters of a fast-simulator experiment, on Dask, resumable.

A sweep file (TOML, docs/sweep.md) names the experiment, one or more base scenarios, a grid
over dotted scenario keys and the seeds::

    name = "example"
    experiment = "connectivity"      # or "rates"
    scenario = "fig1_small"          # a packaged scenario, or a path (relative to this file);
                                     # scenarios = [...] for several
    seeds = 2                        # the scenario's seed + 0..N-1; or a list of seeds
    periods = 5                      # default: the scenario's
    transient = 50                   # connectivity: periods left out of the per-seed figures
    at_periods = [100, 300]          # the summary at these periods too (1-based), beside the last

    [grid]                           # the product of every key's values
    algorithm.eps = [3.0, 8.0]
    timing.pairs = [1, 2]            # the experiment's timing table (connectivity:
                                     # algorithm.timing, rates: rates.timing)
    team.n = [10, 20]                # a generated team (as connectivity.fig1_like): n nodes
                                     # on a jittered grid per seed, team.spacing_m apart

Every key is checked before anything runs (:class:`onboard.config.ConfigError` naming it):
each grid value is applied to the base scenarios and the experiment's setup is built from the
result, and a key whose values all give the same run is refused as not read by the
experiment.

A run is one (grid point, seed): one task of ``sitl.sweep_exec``.  Its result is stored in
``OUT/runs/<key>.json``, ``key`` a hash of the resolved scenario document, the seed, the
periods and the mavswarm version (:meth:`RunSpec.key`), written by this process as each run
ends; a sweep started again with the same ``OUT`` runs only the runs without a result (runs
that failed are tried again).  The report (``sitl.sweep_report``): ``table.csv`` (one row per
run and period), ``summary.csv``/``summary.json`` (pooled per grid point), ``curves.csv`` and
the plots, ``failures.json``.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from onboard.config import ConfigError, Reader, read_toml

EXPERIMENTS = ("connectivity", "rates")
SWEEP_KEYS = {"name", "experiment", "scenario", "scenarios", "seeds", "periods", "transient",
              "at_periods", "grid"}
#: ``team.*`` grid keys: a generated team replacing the base scenario's vehicles and links
TEAM_KEYS = {"n", "spacing_m"}
#: fig1_like's spacing (``sitl.connectivity.fig1_like``)
TEAM_SPACING_M = 35.0
SCENARIOS_DIR = Path(__file__).parent / "scenarios"


def mavswarm_version() -> str:
    """The installed mavswarm's version (part of every run's key)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mavswarm")
    except PackageNotFoundError:   # run from a source tree that was never installed
        return "0+unknown"


@dataclass(frozen=True)
class RunSpec:
    """Everything one run is made of; what its key hashes (small: it is sent to a worker)."""

    experiment: str
    #: the resolved scenario document (the base file's TOML with the grid point applied)
    scenario: dict[str, Any]
    seed: int
    periods: int | None = None
    #: connectivity: ``seed_figures``' transient
    transient: int | None = None
    #: a generated team (``team.n``, ``team.spacing_m``), or None
    team: dict[str, Any] | None = None
    #: where the scenario came from (labels only; not in the key)
    source: str = "<scenario>"
    version: str = field(default_factory=mavswarm_version)

    def identity(self) -> dict[str, Any]:
        """What makes two runs the same run."""
        return {"experiment": self.experiment, "scenario": self.scenario, "seed": self.seed,
                "periods": self.periods, "transient": self.transient, "team": self.team,
                "version": self.version}

    def key(self) -> str:
        """Hash of :meth:`identity` (canonical JSON): the run's file name in the store."""
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass(frozen=True)
class GridPoint:
    """One point of the grid on one base scenario."""

    index: int
    scenario: str
    values: dict[str, Any]

    def label(self) -> str:
        """Short name for tables and plot legends."""
        vals = " ".join(f"{k.split('.')[-1]}={_short(v)}" for k, v in self.values.items())
        return f"{self.scenario} {vals}".strip()


@dataclass(frozen=True)
class Run:
    """One run of a sweep: its grid point, seed and spec."""

    point: GridPoint
    spec: RunSpec

    @property
    def key(self) -> str:
        """The store key."""
        return self.spec.key()


@dataclass
class Base:
    """A base scenario: its name, file and document."""

    name: str
    path: str
    doc: dict[str, Any]


@dataclass
class Sweep:
    """A checked sweep (see the module docstring)."""

    name: str
    experiment: str
    bases: list[Base]
    grid: dict[str, list[Any]]
    #: an int N: the scenario's seed + 0..N-1; a list: those seeds
    seeds: int | list[int]
    periods: int | None = None
    transient: int | None = None
    source: str = "<sweep>"
    #: periods (1-based: 100 is the 100th) the summary reports beside the last; report only,
    #: not part of a run
    at_periods: list[int] = field(default_factory=list)

    def points(self) -> list[GridPoint]:
        """Every grid point on every base scenario, in file order."""
        keys = list(self.grid)
        combos = list(itertools.product(*(self.grid[k] for k in keys))) if keys else [()]
        return [GridPoint(i, b.name, dict(zip(keys, c, strict=True)))
                for i, (b, c) in enumerate(itertools.product(self.bases, combos))]

    def spec(self, point: GridPoint, seed: int | None = None) -> RunSpec:
        """The run of ``point`` at ``seed`` (None: its first seed)."""
        base = next(b for b in self.bases if b.name == point.scenario)
        doc, team = apply_grid(base.doc, point.values, self.experiment, self.source)
        seeds = self.seed_list(doc)
        return RunSpec(self.experiment, doc, seeds[0] if seed is None else seed, self.periods,
                       self.transient if self.experiment == "connectivity" else None,
                       team, base.path)

    def seed_list(self, doc: dict[str, Any]) -> list[int]:
        """The seeds of a resolved scenario document."""
        if isinstance(self.seeds, int):
            return [int(doc.get("seed", 0)) + s for s in range(self.seeds)]
        return list(self.seeds)

    def runs(self) -> list[Run]:
        """Every run, point by point, seed by seed."""
        out = []
        for p in self.points():
            first = self.spec(p)
            out += [Run(p, replace(first, seed=s)) for s in self.seed_list(first.scenario)]
        return out


def _short(v: Any) -> str:
    if isinstance(v, dict):
        return ",".join(f"{k}:{_short(x)}" for k, x in v.items())
    return f"{v:g}" if isinstance(v, float) else str(v)


def _flatten(grid: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``[grid]``'s dotted keys (TOML nests them) down to their lists of values."""
    out: dict[str, Any] = {}
    for k, v in grid.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def scenario_path(name: str, sweep_dir: Path) -> Path:
    """A sweep's ``scenario`` entry: a path relative to the sweep file, else a packaged
    scenario by name (``fig1`` or ``fig1.toml``)."""
    p = sweep_dir / name
    if p.is_file():
        return p
    packaged = SCENARIOS_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    return packaged if packaged.is_file() else p


def apply_grid(doc: dict[str, Any], values: dict[str, Any], experiment: str,
               source: str = "<sweep>") -> tuple[dict[str, Any], dict[str, Any] | None]:
    """A copy of the scenario document with the grid point's values set, and the generated
    team (``team.*``) if any."""
    out = copy.deepcopy(doc)
    team: dict[str, Any] | None = None
    for key, value in values.items():
        path = key.split(".")
        if path[0] == "team":
            if len(path) != 2 or path[1] not in TEAM_KEYS:
                raise ConfigError(source, f"grid.{key}",
                                  f"not a team key (expected team.one of {sorted(TEAM_KEYS)})")
            team = {"spacing_m": TEAM_SPACING_M, **(team or {}), path[1]: value}
            continue
        if path[0] == "timing":   # the experiment's own timing table
            path = ["algorithm" if experiment == "connectivity" else "rates", *path]
        if path[0] == "seed":
            raise ConfigError(source, f"grid.{key}", "not a grid key: the seeds are "
                              "`seeds` (a count, or a list)")
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(source, f"grid.{key}", f"{part} is not a table of the "
                                  "scenario")
        node[path[-1]] = copy.deepcopy(value)
    if team is not None and "n" not in team:
        raise ConfigError(source, "grid.team.spacing_m", "needs team.n too")
    return out, team


def build(spec: RunSpec) -> tuple[Any, Any]:
    """The run's scenario (seeded, with its generated team) and experiment setup; every
    error a :class:`ConfigError`."""
    from sitl.scenario import grid_scenario, inside_convex, parse_scenario

    sc = parse_scenario(spec.scenario, spec.source)
    if spec.team is not None:
        r = Reader(spec.source)
        n = r.whole(spec.team["n"], "team.n", lo=1, hi=1000)
        spacing = r.finite(spec.team["spacing_m"], "team.spacing_m", positive=True)
        g = grid_scenario(n, spacing_m=spacing, seed=spec.seed)
        pos = [v.position for v in g.vehicles]
        if not inside_convex(sc.workspace, pos).all():
            raise r.err("team.n", f"a team of {n} at {spacing:g} m leaves the workspace")
        sc = replace(sc, vehicles=g.vehicles, links=g.links, name=f"{sc.name}-n{n}")
    sc = replace(sc, seed=spec.seed)
    try:
        if spec.experiment == "connectivity":
            from sitl.connectivity import ConnectivitySetup

            setup = ConnectivitySetup.from_scenario(sc, spec.periods)
        else:
            from sitl.rates import RatesSetup

            setup = RatesSetup.from_scenario(sc, spec.periods)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:   # the setups' own checks (unknown keys, bad values)
        raise ConfigError(spec.source, spec.experiment, str(e)) from None
    return sc, setup


def _fingerprint(spec: RunSpec) -> str:
    """What a run would fly: the scenario's parsed team, area and radios and the setup (not
    the raw tables the setup was read from)."""
    import numpy as np

    sc, setup = build(spec)
    with np.printoptions(threshold=1 << 30):
        return repr((setup, sc.vehicles, sc.links, sc.workspace.tolist(), sc.events,
                     sc.channel, sc.radio, sc.origin, sc.personality, sc.periods))


def check(sweep: Sweep) -> None:
    """Fail before anything runs: each grid key's values alone, then every point."""
    for key, vals in sweep.grid.items():
        prints = set()
        # a team's spacing is checked on a team: the grid's first team size
        with_n = {"team.n": sweep.grid["team.n"][0]} \
            if key == "team.spacing_m" and "team.n" in sweep.grid else {}
        for b in sweep.bases:
            for v in vals:
                p = GridPoint(0, b.name, {**with_n, key: v})
                try:
                    prints.add(_fingerprint(sweep.spec(p)))
                except ConfigError as e:
                    if e.key.startswith("grid."):
                        raise
                    raise ConfigError(sweep.source, f"grid.{key}",
                                      f"{_short(v)} on {b.name}: {e.key}: {e.expected}"
                                      ) from None
        if len({json.dumps(v, sort_keys=True, default=str) for v in vals}) > 1 \
                and len(prints) == 1:
            raise ConfigError(sweep.source, f"grid.{key}", f"not read by a {sweep.experiment} "
                              "run (every value gives the same run)")
    for p in sweep.points():
        try:
            build(sweep.spec(p))
        except ConfigError as e:
            raise ConfigError(sweep.source, "grid", f"point {p.label()}: {e}") from None


def parse_sweep(raw: dict[str, Any], source: str = "<sweep>",
                base_dir: Path | None = None) -> Sweep:
    """A sweep document (as TOML parses it), checked completely (see :func:`check`)."""
    r = Reader(source)
    r.keys(raw, "", SWEEP_KEYS)
    base_dir = base_dir if base_dir is not None else Path(source).parent
    experiment = r.choice(raw, "experiment", "experiment", EXPERIMENTS, "connectivity")
    if "scenario" in raw and "scenarios" in raw:
        raise r.err("scenarios", "either scenario or scenarios, not both")
    names = raw.get("scenarios", [raw.get("scenario", "fig1" if experiment == "connectivity"
                                           else "fig3")])
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise r.err("scenarios", "a list of scenario files or packaged names")
    bases = []
    for n in names:
        path = scenario_path(n, base_dir)
        try:
            doc = read_toml(path)
        except ConfigError as e:
            raise r.err("scenario", f"{n}: {e.expected}") from None
        bases.append(Base(Path(n).stem if Path(n).stem not in {b.name for b in bases}
                          else str(n), str(path), doc))
    seeds = raw.get("seeds", 1)
    if isinstance(seeds, list):
        seeds = [r.whole(s, "seeds", lo=0, hi=2**31) for s in seeds]
        if not seeds or len(set(seeds)) != len(seeds):
            raise r.err("seeds", "a count, or a list of different seeds")
    else:
        seeds = r.whole(seeds, "seeds", lo=1, hi=100_000)
    periods = r.integer(raw, "periods", "periods", 0, lo=1) or None
    transient = r.integer(raw, "transient", "transient", -1, lo=0) \
        if experiment == "connectivity" else None
    if transient == -1:
        from sitl.connectivity import TRANSIENT

        transient = TRANSIENT
    at = raw.get("at_periods", [])
    if not isinstance(at, list):
        raise r.err("at_periods", "a list of periods (1-based)")
    at_periods = sorted({r.whole(k, "at_periods", lo=1) for k in at})
    grid = _flatten(r.table(raw, "grid"))
    for key, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise r.err(f"grid.{key}", "a list of values")
    sweep = Sweep(str(raw.get("name", Path(source).stem)), experiment, bases, grid, seeds,
                  periods, transient, source, at_periods)
    check(sweep)
    return sweep


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file."""
    return parse_sweep(read_toml(path), str(path), Path(path).parent)


def run_one(spec: RunSpec) -> dict[str, Any]:
    """One run, where its task lands: its per-period metrics and figures as JSON-ready data
    (the connectivity runs' ``seed_result``/``seed_figures``, the rates runs' metrics rows
    and report)."""
    import numpy as np

    sc, setup = build(spec)
    out: dict[str, Any] = {"version": mavswarm_version(), "experiment": spec.experiment,
                           "scenario": sc.name, "seed": spec.seed, "periods": setup.periods,
                           "period_s": setup.timing.period_s}
    if spec.experiment == "connectivity":
        from sitl import connectivity as cn

        res = cn._one_seed(sc, 0, setup)
        figs = cn.seed_figures(sc, res, setup, spec.transient if spec.transient is not None
                               else cn.TRANSIENT)
        out.update(
            spsa={k: np.asarray(v).tolist() for k, v in res["spsa"].items()},
            oracle={k: np.asarray(v).tolist() for k, v in res["oracle"].items()},
            wall_s=res["wall_s"], flight_s=res["flight_s"],
            floodmin_complete=res["floodmin_complete"], guard_share=res["guard_share"],
            h_1=setup.algorithm.h_1, window=setup.window, figures=figs)
        return out
    from sitl.rates import run_rates

    # The run's files (tlogs, plans, plots) stay on the worker, gone with it: the sweep keeps
    # what its report reads, sent back as the task's result.
    with tempfile.TemporaryDirectory(prefix="mavswarm-sweep-") as d:
        rep = run_rates(sc, Path(d), setup.periods, setup)
        rows = json.loads((Path(d) / "metrics.json").read_text())
    data = rep.data
    out.update(rows=rows, wall_s=data["wall_s"], flight_s=data["flight_s"],
               floodmin_complete=data["floodmin_complete"], delivered=data["delivered"],
               projections=data["projections"], constraints=data["constraints"],
               transient=data["transient"], window=setup.window)
    return out


class Store:
    """``OUT/runs/<key>.json``: one record per finished run, written atomically."""

    def __init__(self, out: Path) -> None:
        self.dir = out / "runs"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        """The record of ``key``."""
        return self.dir / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        """The record of a run, or None (none, or unreadable: a write cut short)."""
        try:
            return json.loads(self.path(key).read_text())
        except (OSError, ValueError):
            return None

    def done(self, key: str) -> bool:
        """True if the run has a result (failed runs are run again)."""
        rec = self.get(key)
        return rec is not None and bool(rec.get("ok"))

    def put(self, rec: dict[str, Any]) -> None:
        """Write a record: a temporary file renamed over the old one, so an interrupted
        sweep never leaves half a record."""
        fd, tmp = tempfile.mkstemp(dir=self.dir, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(rec, f)
        os.replace(tmp, self.path(rec["key"]))


def record(run: Run, ok: bool, result: Any = None, error: str | None = None,
           tb: str | None = None, wall_s: float = 0.0, worker: str | None = None
           ) -> dict[str, Any]:
    """The stored record of a finished run."""
    return {"key": run.key, "ok": ok, "point": run.point.index, "label": run.point.label(),
            "scenario": run.point.scenario, "values": run.point.values,
            "seed": run.spec.seed, "identity": run.spec.identity(), "result": result,
            "error": error, "traceback": tb, "wall_s": wall_s, "worker": worker,
            "finished_utc": datetime.now(UTC).isoformat(timespec="seconds")}


@dataclass
class SweepResult:
    """What a call of :func:`run_sweep` did, and the report it wrote."""

    out: Path
    runs: int
    ran: int
    skipped: int
    failed: list[dict[str, Any]]
    report: Any


def run_sweep(sweep: Sweep, out: Path, scheduler: str | None = None,
              workers: int | None = None, retries: int = 2, progress: bool = False,
              on_result: Callable[[dict[str, Any]], None] | None = None,
              quiet: bool = True) -> SweepResult:
    """Run what the store in ``out`` lacks, then write the report of every run.

    ``on_result(record)`` is called after each record is stored (e.g. to watch a sweep);
    ``quiet``: the runs log errors only (``sweep_exec.RUN_LOGGERS``).
    Without ``scheduler`` a local cluster of ``workers`` processes (default one per core, at
    most one per run to do; none if nothing is left to do)."""
    from sitl.sweep_exec import Runner, Task
    from sitl.sweep_report import write_report

    out.mkdir(parents=True, exist_ok=True)
    store = Store(out)
    runs = sweep.runs()
    (out / "sweep.json").write_text(json.dumps(
        {"name": sweep.name, "source": sweep.source, "experiment": sweep.experiment,
         "scenarios": [b.path for b in sweep.bases], "grid": sweep.grid,
         "seeds": sweep.seeds, "periods": sweep.periods, "transient": sweep.transient,
         "at_periods": sweep.at_periods,
         "version": mavswarm_version(),
         "runs": [{"key": r.key, "point": r.point.index, "label": r.point.label(),
                   "seed": r.spec.seed} for r in runs]}, indent=1, default=str))
    todo = [r for r in runs if not store.done(r.key)]
    by_key = {r.key: r for r in todo}
    local = mavswarm_version()

    def done(o: Any) -> None:
        run = by_key[o.key]
        if o.ok and o.value.get("version") != local:
            rec = record(run, False, error=f"the worker runs mavswarm {o.value.get('version')}"
                         f", this sweep {local}", wall_s=o.wall_s, worker=o.worker)
        else:
            rec = record(run, o.ok, o.value, o.error, o.traceback, o.wall_s, o.worker)
        store.put(rec)
        if on_result is not None:
            on_result(rec)

    if todo:
        n = 0 if workers == 0 else None if scheduler is not None else \
            min(workers or _default_workers(), len(todo))
        tasks = [Task(r.key, run_one, (r.spec,), f"{r.point.label()} seed {r.spec.seed}")
                 for r in todo]
        with Runner(scheduler, n, retries, quiet=quiet) as runner:
            runner.gather(runner.submit(tasks), tasks, on_done=done, progress=progress,
                          label=f"sweep {sweep.name}", already=len(runs) - len(todo),
                          total=len(runs))
    records = [store.get(r.key) for r in runs]
    failed = [rec for rec in records if rec is not None and not rec["ok"]]
    report = write_report(out, sweep, runs, records)
    return SweepResult(out, len(runs), len(todo), len(runs) - len(todo), failed, report)


def _default_workers() -> int:
    from sitl.sweep_exec import default_workers

    return default_workers()
