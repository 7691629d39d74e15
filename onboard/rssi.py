"""RSSI pipeline: SiK ``RADIO_STATUS`` in, filtered channel gains per link and direction out.

Each neighbour link has its own radio and its own serial port (docs/design.md, "Radio surface"), so
everything here is per port.  The steps, in order:

1. **Source.** Only reports built by the radio itself (system 51, component 68) are used.
2. **Twins.** SiK sends each report twice, as ``RADIO_STATUS`` (109) and the legacy ``RADIO``
   (166), within about 0.1 s; a report whose fields equal the last accepted one's and that
   arrives within ``TWIN_WINDOW_S`` of it is the twin and is dropped.  A radio that sends only
   one of the two is handled the same way.
3. **Validity.** A byte of 255 is invalid (real radios never send it, so it is corruption);
   ``remrssi = remnoise = 0`` means the far radio has not been heard (``tdm.c`` zeroes the
   remote statistics after about 3 s without a packet), so the remote direction of that report
   is invalid while the local one stays usable.
4. **Units.** A gain is in **dB above the receiving radio's noise floor**, from the radio's own
   ``rssi`` and ``noise`` bytes: ``(rssi - noise) / 1.9`` (SiK reads 1.9 units per dB).  This
   unit is independent of the day's noise level (18 to 28 raw units on the reference flights) and
   of the transmit power, so the connectivity threshold ``h_1`` of (13) means "this many dB
   above the floor" on any radio.  ``(remrssi - remnoise) / 1.9`` is the same for the far
   radio.  Following Section IV's notation, for the agent ``i`` on a link to ``j``, ``rssi``
   gives ``h_ji`` (what ``i`` receives from ``j``) and ``remrssi`` gives ``h_ij`` (what ``j``
   receives from ``i``), so no extra message exchange is needed.
5. **Filter.** A scalar Kalman filter (filterpy) per direction: random-walk state (the gain
   changes as the vehicles move), measurement noise from the radio's reading jitter and fading,
   and innovation gating (a reading more than ``gate_sigma`` standard deviations from the
   prediction is rejected and counted; after ``reinit_after`` rejections in a row the filter
   restarts from the new readings, since the channel itself has changed).  When the vehicle
   moves to a new sub-period position the filter is reset and readings are ignored for
   ``settle_s``: the radio averages its own readings per packet (``avg = (new + 7 avg) / 8``), so
   a report just after a move still describes the old position.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from onboard.mavio import worth_logging

log = logging.getLogger(__name__)

#: SiK's own MAVLink identity (Firmware/radio/mavlink.c): system '3', component 'D'.
SIK_SYSID, SIK_COMPID = 51, 68
#: SiK raw units per dB (dBm ~ raw / 1.9 - 127).
SIK_RAW_PER_DB = 1.9
#: A report equal to the previous one within this time is its legacy twin (seen: < 0.1 s).
TWIN_WINDOW_S = 0.2
#: Largest valid byte; 255 does not occur from real radios.
SIK_RAW_MAX = 254
_FIELDS = ("rssi", "remrssi", "txbuf", "noise", "remnoise", "rxerrors", "fixed")


@dataclass(frozen=True)
class RadioReport:
    """One accepted radio report with its validity per direction."""

    t: float
    rssi: int
    remrssi: int
    txbuf: int
    noise: int
    remnoise: int
    rxerrors: int
    fixed: int
    local_valid: bool
    remote_valid: bool

    @property
    def h_in_db(self) -> float | None:
        """Gain of the far radio's signal at ours, dB above our floor (``h_ji``)."""
        return (self.rssi - self.noise) / SIK_RAW_PER_DB if self.local_valid else None

    @property
    def h_out_db(self) -> float | None:
        """Gain of our signal at the far radio, dB above its floor (``h_ij``)."""
        return (self.remrssi - self.remnoise) / SIK_RAW_PER_DB if self.remote_valid else None


@dataclass
class DecoderCounters:
    """What a port's decoder did with the reports it was given."""

    accepted: int = 0
    twins: int = 0
    wrong_source: int = 0
    invalid: int = 0          # a 255 or out-of-range byte: the whole report is dropped
    remote_unheard: int = 0   # remrssi = remnoise = 0: the remote direction is not usable


class ReportDecoder:
    """Turns one radio port's ``RADIO_STATUS``/``RADIO`` messages into :class:`RadioReport`."""

    def __init__(self, name: str = "radio") -> None:
        self.name = name
        self.counters = DecoderCounters()
        self._last: tuple[int, ...] | None = None
        self._last_t = -math.inf

    def accept(self, msg: Any, t: float) -> RadioReport | None:
        """The report carried by ``msg``, or None (twin, foreign source, invalid, not a report)."""
        if msg.get_type() not in ("RADIO_STATUS", "RADIO"):
            return None
        c = self.counters
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (SIK_SYSID, SIK_COMPID):
            c.wrong_source += 1
            if worth_logging(c.wrong_source):
                log.warning("%s: radio report from %d/%d, not the radio (51/68): ignored "
                            "(%d so far)", self.name, msg.get_srcSystem(),
                            msg.get_srcComponent(), c.wrong_source)
            return None
        values = tuple(int(getattr(msg, f)) for f in _FIELDS)
        if values == self._last and t - self._last_t <= TWIN_WINDOW_S:
            c.twins += 1
            return None
        rssi, remrssi, txbuf, noise, remnoise, _, _ = values
        if any(not 0 <= v <= SIK_RAW_MAX for v in (rssi, remrssi, noise, remnoise)) \
                or not 0 <= txbuf <= 100:
            c.invalid += 1
            if worth_logging(c.invalid):
                log.warning("%s: invalid radio report %s at %.2f s: dropped (%d so far)",
                            self.name, dict(zip(_FIELDS, values, strict=True)), t, c.invalid)
            return None
        self._last, self._last_t = values, t
        remote_valid = not (remrssi == 0 and remnoise == 0)
        if not remote_valid:
            c.remote_unheard += 1
        c.accepted += 1
        return RadioReport(t, *values, local_valid=True, remote_valid=remote_valid)


@dataclass
class FilterParams:
    """Kalman filter settings for one direction of one link (dB units)."""

    #: random-walk process noise, dB^2 per second: how fast the gain may drift (2 follows a
    #: vehicle flying at a few m/s on the reference flights without visible lag)
    q_db2_per_s: float = 2.0
    #: the same while the vehicle holds a measuring position: only the channel itself drifts
    #: (shadowing is tied to positions), so the dwell's readings are averaged, not tracked
    hover_q_db2_per_s: float = 0.05
    #: measurement noise of one report, dB^2: report-to-report std on the reference flights
    #: with the vehicle at rest is 1.7-3.1 dB (reading jitter and fading after SiK's averaging)
    r_db2: float = 4.0
    #: innovation gate in standard deviations
    gate_sigma: float = 3.5
    #: restart after this many rejected readings in a row
    reinit_after: int = 3
    #: readings ignored for this long after a reset (SiK's own averaging settles)
    settle_s: float = 2.0


class GainFilter:
    """A scalar Kalman filter on a gain in dB with gating and resets (filterpy)."""

    def __init__(self, params: FilterParams | None = None) -> None:
        self.p = params or FilterParams()
        self.kf = KalmanFilter(dim_x=1, dim_z=1)
        self.kf.H = np.array([[1.0]])
        self.kf.F = np.array([[1.0]])
        self.kf.R = np.array([[self.p.r_db2]])
        self.initialised = False
        self.t = -math.inf
        self.ignore_until = -math.inf
        self.samples = 0          # accepted since the last reset
        self.rejected = 0         # total gated out
        self.reinits = 0
        self._run = 0

    def reset(self, t: float) -> None:
        """The vehicle moved: forget the estimate, ignore readings for ``settle_s``."""
        self.initialised = False
        self.samples = 0
        self._run = 0
        self.ignore_until = t + self.p.settle_s

    def update(self, z_db: float, t: float, hovering: bool = False) -> bool:
        """Feed one reading; False if it was ignored (settling, not finite) or gated out.

        ``hovering``: the vehicle holds its position, use ``hover_q_db2_per_s``.
        """
        if not math.isfinite(z_db) or t < self.ignore_until:
            return False
        kf = self.kf
        if not self.initialised:
            kf.x = np.array([[z_db]])
            kf.P = np.array([[self.p.r_db2]])
            self.initialised, self.t, self.samples, self._run = True, t, 1, 0
            return True
        q = self.p.hover_q_db2_per_s if hovering else self.p.q_db2_per_s
        kf.Q = np.array([[q * max(t - self.t, 0.0)]])
        kf.predict()
        self.t = t
        y = z_db - float(kf.x[0, 0])
        s = float(kf.P[0, 0]) + self.p.r_db2
        if y * y > self.p.gate_sigma ** 2 * s:
            self.rejected += 1
            self._run += 1
            if self._run >= self.p.reinit_after:
                self.reinits += 1
                kf.x = np.array([[z_db]])
                kf.P = np.array([[self.p.r_db2]])
                self.samples, self._run = 1, 0
                return True
            return False
        self._run = 0
        kf.update(np.array([[z_db]]))
        self.samples += 1
        return True

    @property
    def estimate(self) -> tuple[float, float] | None:
        """(mean dB, variance dB^2), or None before the first accepted reading."""
        if not self.initialised:
            return None
        return float(self.kf.x[0, 0]), float(self.kf.P[0, 0])


@dataclass
class LinkGains:
    """Both directions of one neighbour link, as seen from this agent's radio port."""

    name: str = "radio"
    params: FilterParams = field(default_factory=FilterParams)

    def __post_init__(self) -> None:
        self.decoder = ReportDecoder(self.name)
        self.h_in = GainFilter(self.params)     # h_ji: the far radio's signal at ours (rssi)
        self.h_out = GainFilter(self.params)    # h_ij: our signal at the far radio (remrssi)
        self.last_report: RadioReport | None = None
        self.last_valid_t = -math.inf           # last report with a usable remote value

    def feed(self, msg: Any, t: float, filtering: bool = True, hovering: bool = False
             ) -> RadioReport | None:
        """Give every message from this radio port; reports update the filters.

        ``filtering=False`` decodes and checks the report (validity, link liveness) without
        running the filters: while flying between measuring positions the estimate is going to
        be reset anyway, so filtering then is wasted work. ``hovering``: see
        :meth:`GainFilter.update`.
        """
        r = self.decoder.accept(msg, t)
        if r is None:
            return None
        self.last_report = r
        if r.h_in_db is not None and filtering:
            self.h_in.update(r.h_in_db, t, hovering)
        if r.h_out_db is not None:
            if filtering:
                self.h_out.update(r.h_out_db, t, hovering)
            self.last_valid_t = t
        return r

    def reset(self, t: float) -> None:
        """The vehicle moved to a new measuring position."""
        self.h_in.reset(t)
        self.h_out.reset(t)
