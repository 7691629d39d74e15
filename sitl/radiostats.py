"""Statistics of the SiK ``RADIO_STATUS`` stream in a tlog, real or simulated.

The same function reads a real flight's log and one the simulator wrote, so the emulation is
judged by exactly the yardstick used on the real radios.  Each report is counted once: SiK also
sends the legacy ``RADIO`` (166) twin of every ``RADIO_STATUS`` (109), which is ignored here.
Distances are from the vehicle's first valid ``GLOBAL_POSITION_INT`` (the take-off point, where
the ground radio usually is), in a flat-earth frame, 3-D using the relative altitude.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil

#: SiK's own MAVLink ids (Firmware/radio/mavlink.c): system '3', component 'D'.
SIK_SYSID, SIK_COMPID = 51, 68
EARTH_RADIUS_M = 6_378_137.0
#: Reports farther than this from any position sample get no distance.
POSITION_MATCH_S = 2.0


def _pct(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {}
    p5, p50, p95 = np.percentile(a, [5, 50, 95])
    return {"min": float(a.min()), "p5": float(p5), "median": float(p50), "p95": float(p95),
            "max": float(a.max()), "count_255": int((a == 255).sum())}


def _slope(d: np.ndarray, v: np.ndarray, d_min: float) -> dict[str, float] | None:
    m = np.isfinite(d) & (d >= d_min)
    if m.sum() < 10:
        return None
    x = np.log10(d[m])
    slope, icpt = np.polyfit(x, v[m], 1)
    r = float(np.corrcoef(x, v[m])[0, 1])
    return {"n": int(m.sum()), "slope_per_decade": float(slope), "intercept_1m": float(icpt),
            "r": r}


def read_radio_status(path: str | Path, vehicle_sysid: int | None = None) -> dict[str, np.ndarray]:
    """Columns ``t, rssi, remrssi, txbuf, noise, remnoise, rxerrors, fixed, dist_m``.

    ``dist_m`` is NaN where no vehicle position lies within ``POSITION_MATCH_S``.  The vehicle is
    the first system that sends ``GLOBAL_POSITION_INT`` unless ``vehicle_sysid`` is given.
    """
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    rows: list[tuple[float, ...]] = []
    pos_t: list[float] = []
    pos: list[tuple[float, float, float]] = []
    origin: tuple[float, float] | None = None
    try:
        while True:
            msg = conn.recv_match(type=["RADIO_STATUS", "GLOBAL_POSITION_INT"])
            if msg is None:
                break
            t = float(getattr(msg, "_timestamp", 0.0))
            if msg.get_type() == "RADIO_STATUS":
                if (msg.get_srcSystem(), msg.get_srcComponent()) == (SIK_SYSID, SIK_COMPID):
                    rows.append((t, msg.rssi, msg.remrssi, msg.txbuf, msg.noise, msg.remnoise,
                                 msg.rxerrors, msg.fixed))
                continue
            if vehicle_sysid is None:
                vehicle_sysid = msg.get_srcSystem()
            if msg.get_srcSystem() != vehicle_sysid or (msg.lat == 0 and msg.lon == 0):
                continue
            lat, lon = msg.lat * 1e-7, msg.lon * 1e-7
            if origin is None:
                origin = (lat, lon)
            north = math.radians(lat - origin[0]) * EARTH_RADIUS_M
            east = math.radians(lon - origin[1]) * EARTH_RADIUS_M * math.cos(
                math.radians(origin[0]))
            pos_t.append(t)
            pos.append((north, east, msg.relative_alt * 1e-3))
    finally:
        conn.close()
    cols = np.array(rows, dtype=float).reshape(-1, 8)
    out = {k: cols[:, i] for i, k in enumerate(
        ("t", "rssi", "remrssi", "txbuf", "noise", "remnoise", "rxerrors", "fixed"))}
    dist = np.full(len(cols), np.nan)
    if pos:
        pt, pp = np.array(pos_t), np.array(pos)
        pp[:, 2] -= pp[0, 2]
        idx = np.clip(np.searchsorted(pt, out["t"]), 0, len(pt) - 1)
        prev = np.clip(idx - 1, 0, len(pt) - 1)
        near = np.where(np.abs(pt[prev] - out["t"]) < np.abs(pt[idx] - out["t"]), prev, idx)
        ok = np.abs(pt[near] - out["t"]) <= POSITION_MATCH_S
        dist[ok] = np.linalg.norm(pp[near[ok]], axis=1)
    out["dist_m"] = dist
    return out


def radio_stats(path: str | Path, vehicle_sysid: int | None = None) -> dict[str, Any]:
    """Summary statistics of a tlog's RADIO_STATUS stream (JSON-serialisable)."""
    c = read_radio_status(path, vehicle_sysid)
    t = c["t"]
    gaps = np.diff(t)
    rem0 = (c["remrssi"] == 0) & (c["remnoise"] == 0)
    out: dict[str, Any] = {
        "file": str(path),
        "reports": len(t),
        "span_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "interarrival_s": _pct(gaps) if gaps.size else {},
        "gaps_over_3s": int((gaps > 3.0).sum()),
        "rssi": _pct(c["rssi"]),
        "remrssi": _pct(c["remrssi"][~rem0]),
        "noise": _pct(c["noise"]),
        "remnoise": _pct(c["remnoise"][~rem0]),
        "txbuf": _pct(c["txbuf"]),
        "remote_zero_reports": int(rem0.sum()),
        "rxerrors_decreases": int((np.diff(c["rxerrors"]) < 0).sum()),
        "fixed_decreases": int((np.diff(c["fixed"]) < 0).sum()),
        "max_dist_m": float(np.nanmax(c["dist_m"])) if np.isfinite(c["dist_m"]).any() else None,
    }
    for d_min in (5.0, 10.0):
        out[f"rssi_vs_log10d_from_{d_min:g}m"] = _slope(c["dist_m"], c["rssi"], d_min)
        ok = ~rem0
        out[f"remrssi_vs_log10d_from_{d_min:g}m"] = _slope(c["dist_m"][ok], c["remrssi"][ok],
                                                           d_min)
    return out
