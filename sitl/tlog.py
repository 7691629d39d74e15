"""Telemetry logs: ``onboard.tlog`` (one implementation for agents and simulator)."""

from onboard.tlog import TlogWriter

__all__ = ["TlogWriter"]
