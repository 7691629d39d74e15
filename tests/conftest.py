"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    """The project's ``shared/`` folder: ``$MAVSWARM_SHARED`` or ``../shared`` beside the repo."""
    env = os.environ.get("MAVSWARM_SHARED")
    return Path(env) if env else REPO.parent / "shared"


@pytest.fixture(scope="session")
def radio_status_dir() -> Path:
    """Real flights' SiK RADIO_STATUS logs; read in place, never copied into the repo."""
    d = shared_dir() / "data" / "radio-status"
    if not d.is_dir():
        pytest.skip(f"reference radio logs not found at {d} (set MAVSWARM_SHARED)")
    return d
