"""SiK radio units <-> dBm <-> channel gain.

The Si1000-based SiK radios report ``rssi``, ``remrssi``, ``noise`` and ``remnoise`` as bytes on
the radio's own scale.  The usual conversion (SiK documentation, ArduPilot wiki "SiK Radio --
Advanced Configuration") is ``dBm ~= raw / 1.9 - 127``; it is an approximation, not a
calibration.  255 is never reported by real radios (the reference flights' SiK RADIO_STATUS
logs; ``tests/conftest.py`` says where the tests find them), so values are clipped to 0..254.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

#: dBm = raw / SIK_RAW_PER_DB - SIK_DBM_OFFSET
SIK_RAW_PER_DB = 1.9
SIK_DBM_OFFSET = 127.0
#: Largest byte value a radio is seen to report (255 never appears in real logs).
SIK_RAW_MAX = 254


def sik_raw_to_dbm(raw: ArrayLike) -> np.ndarray | float:
    """Received power in dBm from a SiK rssi/noise byte."""
    out = np.asarray(raw, dtype=float) / SIK_RAW_PER_DB - SIK_DBM_OFFSET
    return float(out) if out.ndim == 0 else out


def dbm_to_sik_raw(dbm: ArrayLike) -> np.ndarray | int:
    """SiK rssi/noise byte for a received power in dBm (rounded, clipped to 0..254)."""
    raw = np.clip(np.rint((np.asarray(dbm, dtype=float) + SIK_DBM_OFFSET) * SIK_RAW_PER_DB),
                  0, SIK_RAW_MAX).astype(int)
    return int(raw) if raw.ndim == 0 else raw


def gain_db_from_sik_raw(raw: ArrayLike, tx_power_dbm: ArrayLike) -> np.ndarray | float:
    """Channel gain in dB (``h|_dB`` of (7)) from an rssi byte and the far transmit power."""
    out = np.asarray(sik_raw_to_dbm(raw)) - np.asarray(tx_power_dbm, dtype=float)
    return float(out) if out.ndim == 0 else out


def sik_raw_from_gain_db(gain_db: ArrayLike, tx_power_dbm: ArrayLike) -> np.ndarray | int:
    """rssi byte a radio would report for a channel gain in dB and a far transmit power in dBm."""
    return dbm_to_sik_raw(np.asarray(gain_db, dtype=float) + np.asarray(tx_power_dbm, dtype=float))


def dbm_to_watt(dbm: ArrayLike) -> np.ndarray | float:
    """Power in W from dBm."""
    out = 10.0 ** ((np.asarray(dbm, dtype=float) - 30.0) / 10.0)
    return float(out) if out.ndim == 0 else out


def watt_to_dbm(watt: ArrayLike) -> np.ndarray | float:
    """Power in dBm from W."""
    out = 10.0 * np.log10(np.asarray(watt, dtype=float)) + 30.0
    return float(out) if out.ndim == 0 else out
