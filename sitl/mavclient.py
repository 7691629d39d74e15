"""MAVLink client pieces: ``onboard.mavio`` (one implementation for agents and simulator)."""

from onboard.mavio import CommandQueue, MavPort

__all__ = ["CommandQueue", "MavPort"]
