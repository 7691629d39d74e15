"""What the ground station writes: strict JSON, replaced in one step."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any


def json_safe(v: Any) -> Any:
    """``v`` with every non-finite float as None (strict JSON has no NaN or infinity)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


def write_json_atomic(path: Path, data: Any) -> None:
    """Strict JSON (non-finite numbers as null), replaced in one step: a reader never sees
    half a file."""
    text = json.dumps(json_safe(data), indent=1, allow_nan=False) + "\n"
    part = path.with_suffix(path.suffix + ".part")
    part.write_text(text)
    os.replace(part, path)
