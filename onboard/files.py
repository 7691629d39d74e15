"""The run files' writers: strict JSON, replaced in one step.

One writer for every program of the project (the agent, the ground station, the harness), so
that every run file reads the same way: any strict JSON parser accepts it (no ``NaN`` or
``Infinity``; a number that is not finite is written as ``null``), and a reader polling the
file while it is rewritten sees the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import threading
from pathlib import Path
from typing import Any


def json_safe(v: Any) -> Any:
    """``v`` as strict JSON can hold it: every non-finite float as None, numpy arrays and
    scalars as lists and numbers, tuples as lists, and any other object as its ``str``."""
    if v is None or isinstance(v, str | bool | int):
        return v
    if isinstance(v, float):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {_key(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if hasattr(v, "tolist"):       # numpy arrays and scalars
        return json_safe(v.tolist())
    return str(v)


def _key(k: Any) -> Any:
    """A dict key as JSON writes it: str, int, bool, None and finite floats as the encoder
    spells them, anything else (numpy scalars included) as its ``str``."""
    if hasattr(k, "tolist") and not isinstance(k, str | int | float):
        k = k.tolist()
    if k is None or isinstance(k, str | bool | int):
        return k
    if isinstance(k, float) and math.isfinite(k):
        return k
    return str(k)


def write_json_atomic(path: Path | str, data: Any) -> None:
    """Write ``data`` to ``path`` as strict JSON (see :func:`json_safe`), replaced in one step.

    The parent directory is made if missing. The temporary file is named for this process and
    thread, so two writers of the same file never write into each other's half-file.
    """
    path = Path(path)
    # serialised before any file is touched: a value that cannot be written leaves no debris
    text = json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
