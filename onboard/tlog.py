"""Telemetry logs (``.tlog``) in the format MAVProxy and Mission Planner write.

Each record is an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by
one raw MAVLink frame; ``pymavlink.mavutil.mavlink_connection(path)`` replays it.  The writer
takes its timestamps from the caller, so the fast simulator stamps virtual time.

The sans-IO cores never open these files: a core's MAVLink ports write frames to whatever
sink they are given (``onboard.mavio.FrameSink``), and the runtime that owns the files makes
them (:class:`TlogFiles`), flushes and closes them.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames with timestamps; flushed on :meth:`flush` and on close."""

    def __init__(self, path: str | Path, epoch_s: float = 0.0,
                 unix_of: Callable[[float], float] | None = None) -> None:
        """``unix_of(t)``: the Unix time of the caller's time ``t`` (default ``epoch_s + t``);
        an agent whose clock follows a sped-up autopilot stamps host time through it."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.epoch_s = float(epoch_s)
        self.unix_of = unix_of
        self._f: BinaryIO = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self.frames = 0

    def write_frame(self, frame: bytes, t_s: float) -> None:
        """One complete frame received or sent at time ``t_s`` (seconds, relative to epoch)."""
        unix = self.unix_of(t_s) if self.unix_of is not None else self.epoch_s + t_s
        usec = round(unix * 1e6)
        self._f.write(_STAMP.pack(usec) + frame)
        self.frames += 1

    def flush(self) -> None:
        """Push buffered records to the file."""
        self._f.flush()

    def close(self) -> None:
        """Flush and close."""
        if not self._f.closed:
            self._f.close()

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
                 unix_of: Callable[[float], float] | None = None) -> None:
        """``epoch_s`` and ``unix_of`` as for :class:`TlogWriter`."""
        self.directory = Path(directory)
        self.prefix = prefix
        self.epoch_s = epoch_s
        self.unix_of = unix_of
        self.writers: dict[str, TlogWriter] = {}

    def __call__(self, port: str) -> TlogWriter:
        w = self.writers.get(port)
        if w is None:
            w = self.writers[port] = TlogWriter(self.directory / f"{self.prefix}{port}.tlog",
                                                self.epoch_s, self.unix_of)
        return w

    def flush(self) -> None:
        """Push every file's buffered records."""
        for w in self.writers.values():
            w.flush()

    def close(self) -> None:
        """Flush and close every file."""
        for w in self.writers.values():
            w.close()
