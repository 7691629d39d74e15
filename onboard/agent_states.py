"""The agent's top-level states, each with the only transitions it allows.

============ =========================================================================
bringup      heartbeat seen; streams, (the autopilot's fence and failsafe set and read
             back,) GUIDED, arm (retried while pre-arm fails), takeoff; a vehicle found
             armed in another mode (a failsafe's RTL, a pilot's) is not taken: ``pilot``
to_start     climbing and flying to the configured start position (``onboard.takeoff``)
ready        waiting for the next period boundary on the shared clock
period       running a period's phases (``onboard.period``)
pilot        the vehicle left GUIDED (a pilot took over): no setpoints until GUIDED again
no_autopilot no autopilot heartbeat for ``heartbeat_timeout_s``: no setpoints
link_lost    a radio link had no valid reports for ``link_timeout_s``: retreat to where
             it was last good, hold there until it is back, then ``ready``
stopped      the runtime stopped the agent (``Agent.stop``): nothing more is sent
============ =========================================================================

The agent (``onboard.agent``) makes the transitions; this table is what it may make.
"""

from __future__ import annotations

from onboard.protocol import AGENT_STATES

__all__ = ["COMMANDING", "STATES", "TRANSITIONS", "check_transition"]

#: the states in their wire order (an agent's HEARTBEAT to the ground station carries the index)
STATES = AGENT_STATES
TRANSITIONS: dict[str, set[str]] = {
    "bringup": {"to_start", "pilot", "no_autopilot", "stopped"},
    "to_start": {"ready", "pilot", "no_autopilot", "stopped"},
    "ready": {"period", "pilot", "no_autopilot", "link_lost", "stopped"},
    "period": {"ready", "pilot", "no_autopilot", "link_lost", "stopped"},
    "pilot": {"ready", "no_autopilot", "stopped"},
    "no_autopilot": {"ready", "pilot", "bringup", "stopped"},
    "link_lost": {"ready", "pilot", "no_autopilot", "stopped"},
    "stopped": set(),
}
#: the states in which the agent commands the vehicle (its setpoints are re-sent)
COMMANDING = ("to_start", "ready", "period", "link_lost")


def check_transition(old: str, new: str) -> None:
    """Raise ``RuntimeError`` unless ``old -> new`` is allowed (``old == new`` is no move)."""
    if new != old and new not in TRANSITIONS[old]:
        raise RuntimeError(f"illegal transition {old} -> {new}")
