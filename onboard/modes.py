"""Flight modes of the two autopilots the agent flies, by number and by name.

A ``HEARTBEAT``'s ``custom_mode`` means different things on ArduPilot and on PX4:

* ArduCopter numbers its modes (``Mode::Number``: GUIDED = 4, LOITER = 5, ...).
* PX4 packs a main mode and a sub mode into it (``px4_custom_mode.h``): the main mode in bits
  16-23, the sub mode in bits 24-31.  OFFBOARD is main mode 6; HOLD is main mode AUTO (4) with
  sub mode LOITER (3), which PX4's own tools print as ``AUTO.LOITER``.

:func:`mode_name` gives the autopilot's own name for either, so that logs and ``status.json``
say ``GUIDED`` or ``OFFBOARD``, never a bare number.
"""

from __future__ import annotations

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2

#: ArduCopter's mode names by number (pymavlink's table).
ARDUCOPTER_MODES: dict[int, str] = dict(mavutil.mode_mapping_acm)
#: ArduCopter GUIDED: the mode the agent commands in.
ARDUCOPTER_GUIDED = 4

# PX4's main modes and AUTO's sub modes (px4_custom_mode.h).
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD, PX4_STABILIZED = \
    1, 2, 3, 4, 5, 6, 7
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, \
    PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6
_PX4_MAIN = {PX4_MANUAL: "MANUAL", PX4_ALTCTL: "ALTCTL", PX4_POSCTL: "POSCTL",
             PX4_AUTO: "AUTO", PX4_ACRO: "ACRO", PX4_OFFBOARD: "OFFBOARD",
             PX4_STABILIZED: "STABILIZED", 8: "RATTITUDE", 9: "TERMINATION"}
_PX4_AUTO_SUB = {PX4_AUTO_READY: "READY", PX4_AUTO_TAKEOFF: "TAKEOFF",
                 PX4_AUTO_LOITER: "LOITER", PX4_AUTO_MISSION: "MISSION", PX4_AUTO_RTL: "RTL",
                 PX4_AUTO_LAND: "LAND", 7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND",
                 10: "VTOL_TAKEOFF"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's ``custom_mode`` for a main mode and (AUTO's) sub mode."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def px4_modes(custom_mode: int) -> tuple[int, int]:
    """(main mode, sub mode) of a PX4 ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


#: PX4 OFFBOARD as a ``custom_mode``: the mode the agent commands in on PX4.
PX4_OFFBOARD_MODE = px4_custom_mode(PX4_OFFBOARD)


def is_px4(autopilot: int) -> bool:
    """Whether a HEARTBEAT's ``autopilot`` field is PX4's."""
    return autopilot == M.MAV_AUTOPILOT_PX4


def mode_name(autopilot: int, custom_mode: int) -> str:
    """The autopilot's own name of ``custom_mode`` (``GUIDED``, ``AUTO.LOITER``, ...).

    ``autopilot`` is the HEARTBEAT's ``MAV_AUTOPILOT``; anything but PX4 reads as ArduCopter.
    An unknown number is named by its value (``mode 99``).
    """
    if is_px4(autopilot):
        main, sub = px4_modes(custom_mode)
        name = _PX4_MAIN.get(main)
        if name is None:
            return f"mode 0x{custom_mode:08x}"
        if main == PX4_AUTO:
            return f"AUTO.{_PX4_AUTO_SUB.get(sub, str(sub))}"
        return name
    return ARDUCOPTER_MODES.get(custom_mode, f"mode {custom_mode}")


def commanded_mode(autopilot: int) -> int:
    """The ``custom_mode`` the agent commands in: ArduCopter GUIDED, or PX4 OFFBOARD."""
    return PX4_OFFBOARD_MODE if is_px4(autopilot) else ARDUCOPTER_GUIDED


def is_commanded_mode(autopilot: int, custom_mode: int) -> bool:
    """Whether ``custom_mode`` is the mode the agent commands in (PX4: any OFFBOARD sub mode)."""
    if is_px4(autopilot):
        return px4_modes(custom_mode)[0] == PX4_OFFBOARD
    return custom_mode == ARDUCOPTER_GUIDED
