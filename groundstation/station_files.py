"""The ground station's run directory, on the runtime's side of the sans-IO core.

The core (:class:`groundstation.service.GroundStation`) opens nothing: its ports write frames
to the sinks it is handed, it returns the plans and metrics rows to write
(:meth:`~groundstation.service.GroundStation.take_outputs`), and it takes an earlier run's
state as arguments (:meth:`~groundstation.service.GroundStation.restore`).  This module does
the files, for the real-time runtime (``groundstation.runtime``) and the fast simulator
(``sitl.rates``):

* :func:`station_tlogs`: the station's tlogs (``<prefix><port>.tlog``, made by their first
  frame, kept going by a full disk, stamped with the microsecond truncated);
* :class:`StationFiles`: the core with its run directory, an endpoint as the runtimes drive
  one (``deliver``, ``run``, ``deadline``, ``flush``, ``close``): ``gcs-<port>.tlog`` per
  agent port (appended), ``plan-<k>.json`` of every snapped plan (replaced in one step), and
  :data:`METRICS_FILE` (the records, replaced in one step at each new record and at
  :meth:`StationFiles.flush`); :meth:`StationFiles.resume` reads an earlier run back;
* :func:`read_rows` (an unreadable file is moved aside, ``<name>.unreadable-<n>``, never
  overwritten) and :func:`repair_tlog` (an incomplete last record, the trace of a kill
  mid-write, is cut off so the frames appended after it parse).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.files import write_json_atomic
from onboard.tlog import TlogFiles

from .plan_io import ConfigError, read_plan, write_plan
from .planner import Plan
from .service import GroundStation
from .station_config import GcsConfig

log = logging.getLogger(__name__)

METRICS_FILE = "gcs-metrics.json"
#: the plan files of a run directory, by period
PLAN_FILE = re.compile(r"plan-(\d+)\.json")
#: the tlogs' names: ``gcs-<port>.tlog``
TLOG_PREFIX = "gcs-"


def station_tlogs(directory: str | Path, prefix: str, epoch_s: float = 0.0,
                  unix_of: Callable[[float], float] | None = None) -> TlogFiles:
    """The tlogs of a station's ports, ``<directory>/<prefix><port>.tlog``: each made when its
    first frame comes; a full disk stops the file (counted in its ``errors``), not the
    station."""
    return TlogFiles(directory, prefix, epoch_s, unix_of, lazy=True, tolerant=True,
                     truncate=True)


class StationFiles:
    """A ground station (:attr:`gs`, made here) with its run directory; see the module
    docstring.  ``unix_of(t)``: the Unix time of the core's time ``t`` for the tlogs' stamps
    (default ``epoch_s + t``)."""

    def __init__(self, cfg: GcsConfig, run_dir: str | Path, epoch_s: float = 0.0,
                 unix_of: Callable[[float], float] | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.tlogs = station_tlogs(self.run_dir, TLOG_PREFIX, epoch_s, unix_of)
        self.gs = GroundStation(cfg, epoch_s=epoch_s, tlogs=self.tlogs, outputs=True)
        # (after the core's checks: a configuration it refuses leaves no directory)
        self.run_dir.mkdir(parents=True, exist_ok=True)

    # -- the endpoint ---------------------------------------------------------------------------
    def deliver(self, port: str, data: bytes, now: float) -> None:
        """Bytes received on ``port`` at ``now`` (:meth:`GroundStation.deliver`)."""
        self.gs.deliver(port, data, now)

    def run(self, now: float) -> dict[str, bytes]:
        """:meth:`GroundStation.run`, then what it gave to write written."""
        out = self.gs.run(now)
        self.write_outputs()
        return out

    def deadline(self) -> float:
        """:meth:`GroundStation.deadline`."""
        return self.gs.deadline()

    def flush(self) -> None:
        """Write the tlogs' buffered frames and the metrics file."""
        plans, _ = self.gs.take_outputs()     # (the rows as they stand now are written)
        for k, plan in plans:
            self._write_plan(k, plan)
        self.tlogs.flush()
        self._write_metrics(self.gs.rows())

    def close(self) -> None:
        """Flush and close every file."""
        self.flush()
        self.tlogs.close()

    # -- outputs -------------------------------------------------------------------------------
    def write_outputs(self) -> None:
        """The plan files and the metrics file the core gave since the last call."""
        plans, rows = self.gs.take_outputs()
        for k, plan in plans:
            self._write_plan(k, plan)
        if rows is not None:
            self._write_metrics(rows)

    def _write_plan(self, k: int, plan: Plan) -> None:
        path = self.run_dir / f"plan-{k}.json"
        tmp = path.with_name(f".{path.name}.tmp")   # a kill mid-write leaves no half plan
        try:
            write_plan(plan, tmp)
            os.replace(tmp, path)
        except (OSError, ValueError) as e:
            self.gs.counters["write_errors"] += 1
            log.error("period %d: plan file not written: %s", k, e)

    def _write_metrics(self, rows: list[Any]) -> None:
        path = self.run_dir / METRICS_FILE
        try:
            write_json_atomic(path, rows)
        except (OSError, ValueError) as e:
            self.gs.counters["write_errors"] += 1
            log.error("%s not written: %s", path, e)

    # -- resuming ------------------------------------------------------------------------------
    def resume(self) -> dict[str, Any]:
        """Take up where an earlier station on this run directory stopped: its records, its
        newest plan that still holds, its period clock (:meth:`GroundStation.restore`); call
        it once, before any :meth:`deliver` or :meth:`run`.

        Returns what :meth:`GroundStation.restore` does, and ``moved_aside`` (file names of
        unreadable outputs kept aside) and ``tlog_bytes_dropped`` (per port, the incomplete
        last record cut off).  RuntimeError once the station has started; OSError if an
        unreadable file cannot be moved aside.
        """
        gs = self.gs
        if gs.started:      # checked before any file is moved
            raise RuntimeError("resume() is for a station that has not started yet")
        rows, aside = read_rows(self.run_dir / METRICS_FILE)
        plans = {int(m[1]): f for f in self.run_dir.iterdir()
                 if (m := PLAN_FILE.fullmatch(f.name)) is not None}
        last_plan_t = None
        if plans:
            # when the newest plan file was written, on the core's clock
            with contextlib.suppress(OSError):
                last_plan_t = plans[max(plans)].stat().st_mtime - gs.epoch_s
        out = gs.restore(rows, {k: (lambda f=f: _plan_or_why(f)) for k, f in plans.items()},
                         last_plan_t)
        out["moved_aside"] = [] if aside is None else [aside.name]
        out["tlog_bytes_dropped"] = {}
        for port in gs.links:
            path = self.tlogs.path(port)
            if not path.exists():
                continue
            try:
                dropped = repair_tlog(path)
            except OSError as e:     # appending will fail too: the tlog logs it
                log.warning("%s: not checked: %s", path, e)
                continue
            if dropped:
                out["tlog_bytes_dropped"][port] = dropped
                log.warning("%s: incomplete last record (%d bytes) cut off", path, dropped)
        return out


def _plan_or_why(path: Path) -> Plan | str:
    try:
        return read_plan(path)
    except ConfigError as e:
        return f"unreadable: {e}"


def read_rows(path: Path) -> tuple[list[Any], Path | None]:
    """The JSON array an earlier run left at ``path`` (``[]`` if there is no file), and where
    the file was moved if it could not be read: ``<name>.unreadable-<n>`` (the first free
    ``n``), so it is never overwritten.  OSError if it cannot be moved."""
    if not path.exists():
        return [], None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, list):
            raise ValueError(f"a JSON {type(data).__name__}, not an array")
    except (OSError, ValueError, RecursionError) as e:   # UnicodeDecodeError: a ValueError
        n = 1
        while (aside := path.with_name(f"{path.name}.unreadable-{n}")).exists():
            n += 1
        os.replace(path, aside)
        log.warning("%s: unreadable (%s): kept as %s", path, e, aside.name)
        return [], aside
    return data, None


def repair_tlog(path: Path) -> int:
    """Cut off an incomplete last record of a tlog (8-byte stamp, then a MAVLink 1 or 2
    frame), the trace of a process killed mid-write; the bytes dropped.  A file that does not
    parse as records up to its end (not a tlog, damaged inside) is left as it is."""
    with open(path, "r+b") as f:
        data = f.read()
        at = 0
        while at < len(data):
            rest = len(data) - at
            if rest < 8 + 3:
                break                               # a stamp, or a frame's first bytes
            stx, n, flags = data[at + 8], data[at + 9], data[at + 10]
            if stx == mavlink2.PROTOCOL_MARKER_V2:
                size = 12 + n + (13 if flags & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
            elif stx == mavlink2.PROTOCOL_MARKER_V1:
                size = 8 + n
            else:
                log.warning("%s: byte %d is not a tlog record; left as it is", path, at)
                return 0
            if rest < 8 + size:
                break
            at += 8 + size
        if at == len(data):
            return 0
        f.truncate(at)
        return len(data) - at
