"""SiK radios' transmit power levels per board, in dBm (SiK's ``radio.c`` power tables).

A SiK radio told ``ATS4=n`` sets the next level of its board's table at or above ``n``
(capped at the highest); the calibrated RFD900A/X take even steps 0-30.  The ground station
plans powers at these levels (``groundstation.radio_power``), the simulator hands a board's
row to the radio emulation (``radio_sim.sik.SikParams.tx_power_levels``, which may import
nothing of ours), and the command line offers the boards by name: this table is the one copy.
"""

from __future__ import annotations

#: board -> its power levels (dBm), lowest first
SIK_TX_POWER_LEVELS_DBM: dict[str, tuple[int, ...]] = {
    "hm-trp": (1, 2, 5, 8, 11, 14, 17, 20),
    "rf50": (1, 2, 5, 8, 11, 14, 17, 20),
    "3dr": (1, 2, 5, 8, 11, 14, 17, 20),
    "rfd900": (17, 20, 27, 29, 30),
    "rfd900a": tuple(range(0, 31, 2)),
    "rfd900x": tuple(range(0, 31, 2)),
}
#: the boards by name, for command-line choices and config checks
SIK_BOARDS: tuple[str, ...] = tuple(SIK_TX_POWER_LEVELS_DBM)


def board_levels(board: str) -> tuple[int, ...]:
    """``board``'s levels; ``ValueError`` naming the boards for an unknown one."""
    try:
        return SIK_TX_POWER_LEVELS_DBM[board]
    except KeyError:
        raise ValueError(f"unknown SiK board {board!r}; expected one of "
                         f"{sorted(SIK_TX_POWER_LEVELS_DBM)}") from None
