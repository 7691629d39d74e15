"""The ground station's files, on the runtime's side of the sans-IO core.

The core (:class:`groundstation.service.GroundStation`) opens nothing: its ports write frames
to the sinks it is handed.  This module makes them: :func:`station_tlogs`, the station's tlogs
(``<prefix><port>.tlog``, made by their first frame, kept going by a full disk, stamped with
the microsecond truncated).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from onboard.tlog import TlogFiles


def station_tlogs(directory: str | Path, prefix: str, epoch_s: float = 0.0,
                  unix_of: Callable[[float], float] | None = None) -> TlogFiles:
    """The tlogs of a station's ports, ``<directory>/<prefix><port>.tlog``: each made when its
    first frame comes; a full disk stops the file (counted in its ``errors``), not the
    station."""
    return TlogFiles(directory, prefix, epoch_s, unix_of, lazy=True, tolerant=True,
                     truncate=True)
