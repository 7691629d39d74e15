"""The one way runs of the simulator are spread over processes: tasks on a Dask cluster.

``mavswarm sweep``, ``mavswarm sim connectivity --seeds N`` and the benchmarks hand
:class:`Runner` a list of :class:`Task` (a module-level function and its arguments, each an
independent, seeded run) and get one :class:`Outcome` per task back, in the tasks' order.

- ``workers=0`` runs the tasks one after the other in this process (no cluster: for one
  process a cluster only adds its start-up); otherwise a ``LocalCluster`` of ``workers``
  single-threaded worker processes on loopback (default: one per core), or, with
  ``scheduler="tcp://HOST:8786"``, an existing cluster whose workers have the same mavswarm
  installed (docs/sweep.md).
- A task that raises is an :class:`Outcome` with ``ok=False`` and its traceback; the others
  go on.  A task whose worker process dies is run again on another worker by the scheduler,
  at most ``retries`` times (the scheduler's ``allowed-failures``; ``retries=`` of each
  submission covers a task that fails outside the run itself, e.g. its arguments cannot be
  unpickled); after that it is a failed outcome too.
- Results do not depend on the number of workers: each task is a whole seeded run.
"""

from __future__ import annotations

import logging
import os
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

#: How often the progress display asks the scheduler what is running (s).
POLL_S = 0.5


@dataclass(frozen=True)
class Task:
    """One independent run: ``fn(*args)`` with ``fn`` importable by the workers."""

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    #: what the progress display and the failure report call it
    label: str = ""


@dataclass
class Outcome:
    """What became of one task."""

    key: str
    ok: bool
    value: Any = None
    #: ``Type: message`` of the exception, and its traceback (from the worker)
    error: str | None = None
    traceback: str | None = None
    #: the run's own wall time on its worker (s) and the worker (host:pid)
    wall_s: float = 0.0
    worker: str | None = None
    label: str = ""


def call(fn: Callable[..., Any], args: tuple[Any, ...]) -> dict[str, Any]:
    """Run one task where it lands (a worker, or this process) and never raise: a run that
    raises is a result too (recorded, not retried: a seeded run fails the same way again)."""
    t0 = time.perf_counter()
    where = f"{socket.gethostname()}:{os.getpid()}"
    try:
        value = fn(*args)
    except Exception as e:   # every failure of the run itself, reported with its traceback
        return {"ok": False, "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0,
                "worker": where}
    return {"ok": True, "value": value, "wall_s": time.perf_counter() - t0, "worker": where}


def default_workers() -> int:
    """One worker process per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:   # not on Linux
        return max(1, os.cpu_count() or 1)


class Progress:
    """The rich display of a batch: runs done / running / failed, elapsed and ETA."""

    def __init__(self, total: int, label: str = "runs", enabled: bool = True) -> None:
        self.total, self.done, self.failed, self.running = total, 0, 0, 0
        self._bar: Any = None
        if not enabled or total == 0:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as Bar

        self._bar = Bar(TextColumn("[progress.description]{task.description}"), BarColumn(),
                        MofNCompleteColumn(), TextColumn("{task.fields[state]}"),
                        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                        console=Console(stderr=True))
        self._task = self._bar.add_task(label, total=total, state=self._state())
        self._bar.start()

    def _state(self) -> str:
        return f"running {self.running}, failed {self.failed}"

    def update(self, done: int | None = None, failed: int | None = None,
               running: int | None = None) -> None:
        """Set the counts given; redraw."""
        if done is not None:
            self.done = done
        if failed is not None:
            self.failed = failed
        if running is not None:
            self.running = running
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, state=self._state())

    def close(self) -> None:
        """Leave the last frame on the terminal."""
        if self._bar is not None:
            self._bar.stop()


#: the project's loggers, quieted to errors in the runs of a sweep (``Runner(quiet=True)``):
#: a warning per agent and run (a biased perturbation, a bad chunk on a link) would bury the
#: progress display; the runs' own records keep what they count
RUN_LOGGERS = ("onboard", "groundstation", "radio_sim", "sitl")


def _quiet(level: int = logging.ERROR) -> dict[str, int]:
    """Set the run loggers to ``level``; their levels before."""
    old = {n: logging.getLogger(n).level for n in RUN_LOGGERS}
    for n in RUN_LOGGERS:
        logging.getLogger(n).setLevel(level)
    return old


class QuietRuns:
    """A worker plugin: the run loggers at errors only on every worker, restarted ones too."""

    name = "mavswarm-quiet-runs"

    def setup(self, worker: Any) -> None:
        """On each worker as it starts (or when registered)."""
        _quiet()


class Runner:
    """A cluster for the life of a ``with`` block (see the module docstring).

    Usage: ``with Runner(workers=2) as r: futures = r.submit(tasks); ...;
    outcomes = r.gather(futures, tasks)``; between the two this process is free (e.g. to run a seed
    itself with its tlogs).  ``run(tasks)`` does both.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None,
                 retries: int = 2, quiet: bool = False) -> None:
        if workers is not None and workers < 0:
            raise ValueError("workers must be at least 0")
        self.scheduler, self.retries, self.quiet = scheduler, retries, quiet
        self._levels: dict[str, int] | None = None
        self.workers = default_workers() if workers is None and scheduler is None else workers
        self.client: Any = None
        self._cluster: Any = None

    @property
    def inline(self) -> bool:
        """True: no cluster, the tasks run here one after the other."""
        return self.scheduler is None and self.workers == 0

    def __enter__(self) -> Runner:
        if self.inline:
            if self.quiet:
                self._levels = _quiet()
            return self
        import dask
        from distributed import Client, LocalCluster

        if not logging.getLogger("sitl").isEnabledFor(logging.INFO):
            # the cluster's start and stop, at INFO, only with mavswarm -v
            logging.getLogger("distributed").setLevel(logging.WARNING)
        if self.scheduler is not None:
            self.client = Client(self.scheduler)
            try:
                self._plugins()
            except BaseException:
                self.close()
                raise
            return self
        # Worker deaths before a task is given up: the scheduler reads this when it starts.
        with dask.config.set({"distributed.scheduler.allowed-failures": self.retries}):
            # Loopback, free ports, no dashboards (the scheduler's status page on a free
            # loopback port): nothing listens beyond this machine, and two sweeps (or a test)
            # side by side never collide.
            self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                         processes=True, host="127.0.0.1",
                                         dashboard_address="127.0.0.1:0",
                                         worker_dashboard_address=None)
        try:
            self.client = Client(self._cluster)
            self._plugins()
        except BaseException:
            self.close()
            raise
        return self

    def _plugins(self) -> None:
        if self.quiet:
            from distributed.diagnostics.plugin import WorkerPlugin

            # a WorkerPlugin subclass made here: the class Dask wants, imported with Dask
            plugin = type("QuietRunsPlugin", (QuietRuns, WorkerPlugin), {})()
            self.client.register_plugin(plugin)

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the client, and the local cluster with its worker processes."""
        if self._levels is not None:
            for n, level in self._levels.items():
                logging.getLogger(n).setLevel(level)
            self._levels = None
        try:
            if self.client is not None:
                self.client.close()
        finally:
            self.client = None
            if self._cluster is not None:
                self._cluster.close()
                self._cluster = None

    def submit(self, tasks: Sequence[Task]) -> list[Any]:
        """Start the tasks (inline: keep them for :meth:`gather`)."""
        if self.inline:
            return list(tasks)
        # One Dask key per run (its store key): resubmitting the same run is the same task.
        return [self.client.submit(call, t.fn, t.args, key=f"run-{t.key}", pure=False,
                                   retries=self.retries) for t in tasks]

    def gather(self, handles: Sequence[Any], tasks: Sequence[Task],
               on_done: Callable[[Outcome], None] | None = None, progress: bool = False,
               label: str = "runs", already: int = 0, total: int | None = None
               ) -> list[Outcome]:
        """Wait for every task; ``on_done(outcome)`` as each ends (in the order they end:
        e.g. to store it at once); the outcomes in the tasks' order.  ``already``/``total``:
        runs done before this batch, for the display."""
        total = len(tasks) + already if total is None else total
        bar = Progress(total, label, progress)
        outcomes: dict[str, Outcome] = {}
        try:
            if self.inline:
                for t in tasks:
                    bar.update(running=1)
                    self._finish(t, call(t.fn, t.args), outcomes, on_done)
                    bar.update(done=already + len(outcomes), running=0,
                               failed=sum(not o.ok for o in outcomes.values()))
            else:
                self._wait(handles, tasks, outcomes, on_done, bar, already)
        finally:
            bar.close()
        return [outcomes[t.key] for t in tasks]

    def run(self, tasks: Sequence[Task], on_done: Callable[[Outcome], None] | None = None,
            progress: bool = False, label: str = "runs") -> list[Outcome]:
        """:meth:`submit` then :meth:`gather`."""
        return self.gather(self.submit(tasks), tasks, on_done, progress, label)

    @staticmethod
    def _finish(t: Task, raw: dict[str, Any], outcomes: dict[str, Outcome],
                on_done: Callable[[Outcome], None] | None) -> None:
        o = Outcome(key=t.key, ok=raw["ok"], value=raw.get("value"), error=raw.get("error"),
                    traceback=raw.get("traceback"), wall_s=raw.get("wall_s", 0.0),
                    worker=raw.get("worker"), label=t.label)
        outcomes[t.key] = o
        if on_done is not None:
            on_done(o)

    def _wait(self, futures: Sequence[Any], tasks: Sequence[Task],
              outcomes: dict[str, Outcome], on_done: Callable[[Outcome], None] | None,
              bar: Progress, already: int) -> None:
        from distributed import wait

        by_key = {f.key: (f, t) for f, t in zip(futures, tasks, strict=True)}
        pending = set(futures)
        polled = 0.0
        while pending:
            try:
                done, pending = wait(pending, timeout=POLL_S, return_when="FIRST_COMPLETED")
            except TimeoutError:   # nothing ended in POLL_S: redraw, wait again
                done = set()
            for f in done:
                _, t = by_key[f.key]
                try:
                    raw = f.result()
                except Exception as e:   # the task itself failed: its workers died, or it
                    # could not be sent; Dask has retried it as far as allowed
                    raw = {"ok": False, "error": f"{type(e).__name__}: {e}",
                           "traceback": "".join(traceback.format_exception(e))}
                f.release()
                self._finish(t, raw, outcomes, on_done)
            now = time.monotonic()
            if bar._bar is not None and now - polled >= POLL_S:
                polled = now
                bar.update(running=self._running(pending))
            bar.update(done=already + len(outcomes),
                       failed=sum(not o.ok for o in outcomes.values()),
                       running=None if pending else 0)

    def _running(self, pending: set[Any]) -> int:
        """Tasks of ours being run now: on each worker, at most its threads of ours."""
        try:
            processing = self.client.processing()
            threads = self.client.nthreads()
        except Exception:   # a display figure only: never fail a sweep on it
            return 0
        keys = {f.key for f in pending}
        return sum(min(len(keys.intersection(ks)), threads.get(w, 1))
                   for w, ks in processing.items())


def run_tasks(tasks: Sequence[Task], scheduler: str | None = None, workers: int | None = None,
              retries: int = 2, on_done: Callable[[Outcome], None] | None = None,
              progress: bool = False, label: str = "runs") -> list[Outcome]:
    """Run ``tasks`` on a cluster started (and closed) for them, or on ``scheduler``'s."""
    with Runner(scheduler, workers, retries) as r:
        return r.run(tasks, on_done, progress, label)


class TasksFailedError(RuntimeError):
    """Some tasks of a batch failed (their outcomes, tracebacks included)."""

    def __init__(self, failed: list[Outcome]) -> None:
        self.failed = failed
        super().__init__("; ".join(f"{o.label or o.key}: {o.error}" for o in failed) + "\n"
                         + "\n".join(o.traceback or "" for o in failed))


def values(outcomes: Sequence[Outcome]) -> list[Any]:
    """Every outcome's value; :class:`TasksFailedError` if any failed (for callers whose report
    needs every run, e.g. ``sim connectivity``)."""
    failed = [o for o in outcomes if not o.ok]
    if failed:
        raise TasksFailedError(failed)
    return [o.value for o in outcomes]
