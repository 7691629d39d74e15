"""Writers shared by every run directory (docs/design.md, "Outputs of a run")."""

from __future__ import annotations

import csv
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any


def write_metrics(out: Path, rows: list[dict[str, Any]]) -> None:
    """``metrics.json`` and ``metrics.csv``: one row per period (or per second)."""
    (out / "metrics.json").write_text(json.dumps(rows, indent=0))
    with (out / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["t_s"])
        w.writeheader()
        w.writerows(rows)


def default_run_dir(command: str, root: str | Path = "runs") -> Path:
    """``runs/<command>-<UTC time>``, the default place a run writes its outputs."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{command}-{stamp}"
