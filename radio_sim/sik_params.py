"""One SiK radio's settings, the firmware's fixed sizes, the calibration presets, power levels.

Follows ArduPilot/SiK ``Firmware/radio/parameters.c`` (S-register names and defaults),
``radio.c`` (``radio_configure``'s air data rates, ``radio_set_transmit_power``) and ``tdm.c``
(the packet trailer):

* Transmit power: snapped up to the board's next level (1, 2, 5, 8, 11, 14, 17, 20 dBm on
  HM-TRP/RF50 "3DR" boards; 17, 20, 27, 29, 30 on RFD900; even steps 0-30 on RFD900A/X),
  applied at once.
* Per-radio RSSI calibration (empirical, off by default): ``reading = idle + rssi_offset_raw +
  rssi_scale * (raw - idle)`` for packet readings.  The reference flights show ``remrssi`` low
  (20-50) and nearly flat with distance while the ground radio's ``rssi`` falls 55-75 raw units
  per decade; a signal that low could not be decoded, so the far radio's register reads low and
  compressed.  Preset ``"ubc-2018"`` reproduces that.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .sik_at import SERIAL_SPEEDS

#: timer2 tick of the Si1000 firmware.
TICK_S = 16e-6
#: radio.h
MAX_PACKET_LENGTH = 252
#: tdm.c ``struct tdm_trailer`` (window/flags word + CRC).
TRAILER_LEN = 4
#: tdm.c ``PACKET_OVERHEAD``
PACKET_OVERHEAD = TRAILER_LEN + 16
#: radio.c: preamble length in nibbles.
PREAMBLE_LENGTH = 16
#: radio.c: supported air data rates in kbps.
AIR_DATA_RATES = (2, 4, 8, 16, 19, 24, 32, 48, 64, 96, 128, 192, 250)

#: the calibrated RFD900A/X power levels: even steps 0-30 dBm, set by rounding down
EVEN_STEP_LEVELS = tuple(range(0, 31, 2))


def snap_tx_power(levels: tuple[int, ...], dbm: float) -> int:
    """The level SiK sets for a requested TXPOWER on a board with these ``levels`` (next level
    up, capped)."""
    if levels == EVEN_STEP_LEVELS:
        return int(min(max(int(dbm), 0), 30) // 2 * 2)
    for lv in levels:
        if dbm <= lv:
            return lv
    return levels[-1]


@dataclass(frozen=True)
class SikParams:
    """One radio's settings.  S-register names and defaults follow parameters.c.

    The air settings (``air_speed``, ``ecc``, ``netid``, ``max_window``, ``num_channels``) must
    match on both radios, as on real ones.  The rest describe the emulated hardware.
    """

    #: S1 SERIAL_SPEED, in SiK's one-byte code (57 = 57600 baud).
    serial_speed: int = 57
    #: S2 AIR_SPEED in kbps (snapped up to a supported rate).
    air_speed: int = 64
    #: S3 NETID
    netid: int = 25
    #: S4 TXPOWER in dBm (snapped to the board's levels).
    txpower: int = 20
    #: S5 ECC (Golay 24/12)
    ecc: bool = False
    #: S6 MAVLINK framing and status reports
    mavlink: bool = True
    #: S10 NUM_CHANNELS (here the 0.4 s window cap; the collision rate between pairs on a
    #: shared band is the simulator's)
    num_channels: int = 50
    #: S15 MAX_WINDOW in ms
    max_window: int = 131
    #: the board's transmit power levels, dBm, lowest first: HM-TRP's, the emulated board's
    #: (the simulator passes the row of the board a scenario names, from the one table of
    #: every board, ``onboard.sik_boards``)
    tx_power_levels: tuple[int, ...] = (1, 2, 5, 8, 11, 14, 17, 20)
    #: serial.c buffer sizes
    rx_buf_size: int = 2048
    tx_buf_size: int = 512
    #: receiver noise floor in the bit-rate bandwidth, dBm (raw about 19)
    noise_floor_dbm: float = -117.0
    #: Eb/N0 = SINR * 10^(ebn0_offset_db / 10)
    ebn0_offset_db: float = 0.0
    #: Gaussian jitter of one RSSI register reading, raw units
    rssi_jitter_raw: float = 2.0
    #: Gaussian jitter of one idle (noise) reading, raw units (reports then vary by about 1.2)
    noise_jitter_raw: float = 3.0
    #: empirical RSSI register calibration: reading = idle + offset + scale * (raw - idle)
    rssi_scale: float = 1.0
    rssi_offset_raw: float = 0.0
    #: Rician K factor in dB for per-packet fading; None = no fading inside the link
    fading_k_db: float | None = None
    #: also send the legacy RADIO (166) twin of each RADIO_STATUS (109)
    legacy_radio_report: bool = True
    #: ATI banner
    banner: str = "SiK 2.2 on HM-TRP"

    def __post_init__(self) -> None:
        if self.serial_speed not in SERIAL_SPEEDS:
            raise ValueError(f"unsupported SERIAL_SPEED {self.serial_speed}")
        levels = self.tx_power_levels
        if not levels or list(levels) != sorted(set(levels)):
            raise ValueError(f"tx_power_levels {levels!r}: distinct levels, lowest first")
        if self.rx_buf_size < 64 or self.tx_buf_size < 64:
            raise ValueError("serial buffers must hold at least 64 bytes")

    @property
    def baud(self) -> int:
        """Serial line rate in bit/s."""
        return SERIAL_SPEEDS[self.serial_speed]

    @property
    def air_rate(self) -> int:
        """Air data rate actually used, kbps (radio.c ``radio_configure``)."""
        for r in AIR_DATA_RATES:
            if r >= self.air_speed:
                return r
        return AIR_DATA_RATES[-1]


#: Empirical calibrations of radio pairs.  "ubc-2018": the reference flights' SiK RADIO_STATUS
#: logs (A = ground radio, B = vehicle radio; tests/conftest.py says where the tests find them):
#: B's RSSI register reads low and compressed (remrssi 20-50, a few raw units per decade) while
#: A reads normally.
PRESETS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "ubc-2018": (
        {"noise_floor_dbm": -117.5},
        {"noise_floor_dbm": -117.0, "rssi_scale": 0.12, "rssi_offset_raw": 0.0},
    ),
}
