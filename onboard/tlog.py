"""Telemetry logs (``.tlog``) in the format MAVProxy and Mission Planner write.

Each record is an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by
one raw MAVLink frame; ``pymavlink.mavutil.mavlink_connection(path)`` replays it.  The writer
takes its timestamps from the caller, so the fast simulator stamps virtual time.

The sans-IO cores never open these files: a core's MAVLink ports write frames to whatever
sink they are given (``onboard.mavio.FrameSink``), and the runtime that owns the files makes
them (:class:`TlogFiles`), flushes and closes them.

The ground station's tlogs are written with three options of :class:`TlogWriter`: made when
the first frame comes (``lazy``), kept going by a full disk (``tolerant``: the log stops, the
station does not), and stamped with the microsecond truncated (``truncate``), as they always
were.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

_STAMP = struct.Struct(">Q")
log = logging.getLogger(__name__)


class TlogWriter:
    """Append MAVLink frames with timestamps; flushed on :meth:`flush` and on close."""

    def __init__(self, path: str | Path, epoch_s: float = 0.0,
                 unix_of: Callable[[float], float] | None = None, *, lazy: bool = False,
                 tolerant: bool = False, truncate: bool = False) -> None:
        """``unix_of(t)``: the Unix time of the caller's time ``t`` (default ``epoch_s + t``);
        an agent whose clock follows a sped-up autopilot stamps host time through it.

        ``lazy``: the directory and the file are made by the first frame, not here.
        ``tolerant``: an OSError (a full disk) is counted in :attr:`errors` and logged, and no
        more frames are written, instead of raised.  ``truncate``: stamps are the microsecond
        truncated, not rounded, and a time no stamp can hold is stamped 0."""
        self.path = Path(path)
        self.epoch_s = float(epoch_s)
        self.unix_of = unix_of
        self.tolerant = tolerant
        self.truncate = truncate
        self.frames = 0
        self.errors = 0
        self._failed = False
        self._f: BinaryIO | None = None
        if not lazy:
            self._open()

    def _open(self) -> BinaryIO:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        return self._f

    def _stamp(self, unix: float) -> int:
        if not self.truncate:
            return round(unix * 1e6)
        us = unix * 1e6
        return int(us) if math.isfinite(us) and 0 <= us < 2**64 else 0

    def write_frame(self, frame: bytes, t_s: float) -> None:
        """One complete frame received or sent at time ``t_s`` (seconds, relative to epoch)."""
        if self._failed:
            return
        unix = self.unix_of(t_s) if self.unix_of is not None else self.epoch_s + t_s
        record = _STAMP.pack(self._stamp(unix)) + frame
        try:
            (self._f or self._open()).write(record)
        except OSError as e:
            if not self.tolerant:
                raise
            # the log stops, whoever writes it goes on
            self.errors += 1
            self._failed = True
            log.error("tlog %s: %s; no more frames are logged", self.path, e)
            return
        self.frames += 1

    def flush(self) -> None:
        """Push buffered records to the file."""
        if self._f is None or self._failed:
            return
        try:
            self._f.flush()
        except OSError as e:
            if not self.tolerant:
                raise
            self.errors += 1
            log.error("tlog %s: %s", self.path, e)

    def close(self) -> None:
        """Flush and close."""
        if self._f is None or self._f.closed:
            return
        try:
            self._f.close()
        except OSError:
            if not self.tolerant:
                raise
            self.errors += 1

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class TlogFiles:
    """One endpoint's tlogs, ``<directory>/<prefix><port>.tlog``, each made when its port first
    asks for it (``files("radio1")``): the factory a runtime hands a core, which keeps the files
    and flushes and closes them all."""

    def __init__(self, directory: str | Path, prefix: str, epoch_s: float = 0.0,
                 unix_of: Callable[[float], float] | None = None, **options: bool) -> None:
        """``epoch_s``, ``unix_of`` and ``options`` (``lazy``, ``tolerant``, ``truncate``) as
        for :class:`TlogWriter`."""
        self.directory = Path(directory)
        self.prefix = prefix
        self.epoch_s = epoch_s
        self.unix_of = unix_of
        self.options = options
        self.writers: dict[str, TlogWriter] = {}

    def path(self, port: str) -> Path:
        """The file of ``port``'s tlog."""
        return self.directory / f"{self.prefix}{port}.tlog"

    def __call__(self, port: str) -> TlogWriter:
        w = self.writers.get(port)
        if w is None:
            w = self.writers[port] = TlogWriter(self.path(port), self.epoch_s, self.unix_of,
                                                **self.options)
        return w

    def flush(self) -> None:
        """Push every file's buffered records."""
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        """Flush and close every file."""
        for w in self.writers.values():
            w.close()
