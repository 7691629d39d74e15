"""Shared test fixtures."""

from __future__ import annotations

import os
import signal
import subprocess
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


def real_ardupilot_bin() -> Path | None:
    """The real ArduCopter SITL binary named by ``$MAVSWARM_ARDUPILOT_BIN``, if usable."""
    from sitl.ardupilot import ENV_BIN, ArduPilotError, find_ardupilot_bin

    p = os.environ.get(ENV_BIN)
    if not p:
        return None
    try:
        return find_ardupilot_bin(p)
    except ArduPilotError:
        return None


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 10.0
                 ) -> int | None:
    """Signal a process this test started, wait for it, kill it if it does not stop."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode
