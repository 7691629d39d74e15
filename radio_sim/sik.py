"""Sans-IO emulation of one SiK telemetry radio pair (the link between endpoint A and endpoint B).

Modelled on the ArduPilot/SiK firmware (``Firmware/radio/``: ``tdm.c``, ``packet.c``,
``mavlink.c``, ``serial.c``, ``radio.c``, ``at.c``, ``parameters.c``).  No sockets, no clock:
time is passed in (seconds, any origin, never decreasing) and every random draw comes from
``seed`` (the TDM and link-update phases from ``numpy.random.default_rng(seed)``, per-packet draws
from streams spawned from it and fetched in batches), so the same seed and inputs give
byte-identical outputs, however often ``advance`` is called.

API
---
``link = SikLink(a=SikParams(), b=SikParams(), seed=0, t0=0.0, host_buffer=4096)``
    (``SikLink.from_preset("ubc-2018", seed)`` for the reference flights' calibration).
``link.set_channel(now, gain_ab_db, gain_ba_db, interference_a_dbm=None, interference_b_dbm=None)``
    channel truth from ``now`` on: power gain A->B and B->A in dB (received power = the sending
    radio's TXPOWER dBm + gain) and optional interference power at each receiver.  ``None`` gain
    means no signal.  Until the first call there is no signal.
``link.send(side, data, now) -> int``
    bytes the endpoint on ``side`` ("a"/"b") writes to its radio's serial port; returns how many
    were taken.  They cross the UART at the baud rate; the endpoint's own serial driver holds at
    most ``host_buffer`` bytes not yet on the line (a non-blocking write takes no more, the rest
    is counted in ``bytes_refused``).  Bytes that find the radio's serial input buffer full are
    dropped and counted (``bytes_dropped_in``), as with a UART overrun and no RTS/CTS.
``link.advance(now)``
    runs both radios up to ``now``.
``link.receive(side, now=None) -> bytes``
    bytes the radio on ``side`` has put out of its serial port by ``now`` (air data and its own
    reports), in order.  With ``now`` it advances first.
``link.next_deadline() -> float | None``
    when to call again: the earliest time more output may be complete (the end of the next
    pending serial-output chunk, of the chunk an in-flight packet would make, or a transmit
    opportunity of a radio with something to send or report); ``None`` when nothing can come out
    without new input.  Calling ``advance`` earlier or later is always correct.
``link.set_tx_power(side, dbm) -> int``
    TXPOWER of that radio, snapped to the board's levels (as ``ATS4=n`` does); returns the level.
``link.counters(side) -> SikCounters``, ``link.status(side) -> dict``
    metrics, and the fields the next status report would carry.
``link.airtime_s(side) -> float``
    seconds the radio on ``side`` has spent transmitting up to ``link.now`` (every packet:
    data, commands, statistics, yields; each for the firmware's flight-time estimate, see
    ``radio_sim.sik_tdm``; the part of a packet still on the air not yet counted).  Other radios
    on a shared band see it as interference (``sitl.fastsim``); reading it changes nothing.

Models (and where they come from)
---------------------------------
Each concern has its module, whose docstring gives the model and the firmware source it follows:

* ``radio_sim.sik_params``: the S registers (``SikParams``), the firmware's fixed sizes, the
  calibration presets (``PRESETS``) and the boards' transmit power levels (``snap_tx_power``).
* ``radio_sim.sik_tdm``: the TDM windows, transmit opportunities and packets on the air, and how
  idle windows run in one piece.
* ``radio_sim.sik_phy``: reception of each packet (SINR, bit errors, detection, CRC or Golay
  repair, small-scale fading).
* ``radio_sim.sik_radio``: one radio's state, counters and its RSSI and noise registers.
* ``radio_sim.sik_serial``: the serial buffers, status reports into them and AT command mode
  (with ``radio_sim.sik_mavlink``, the MAVLink framing and reports, and ``radio_sim.sik_at``,
  the command parser).
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np

from .sik_at import PARAM_INDEX, AtEngine
from .sik_mavlink import MavlinkFramer, ReportBuilder
from .sik_params import (
    AIR_DATA_RATES,
    EVEN_STEP_LEVELS,
    MAX_PACKET_LENGTH,
    PACKET_OVERHEAD,
    PREAMBLE_LENGTH,
    PRESETS,
    TICK_S,
    TRAILER_LEN,
    SikParams,
    snap_tx_power,
)
from .sik_phy import DETECT_BITS, Receiver, stream
from .sik_radio import Radio, SikCounters, arrived, dbm_to_mw, line_backlog
from .sik_serial import EV_WIRE, SerialPorts
from .sik_tdm import (
    INJECT_MAX,
    LINK_UPDATE_S,
    PK_CMD,
    PK_DATA,
    REGULATORY_MAX_WINDOW,
    ST_RX,
    ST_TX,
    TdmSchedule,
)

__all__ = [
    "AIR_DATA_RATES",
    "DETECT_BITS",
    "EVEN_STEP_LEVELS",
    "INJECT_MAX",
    "LINK_UPDATE_S",
    "MAX_PACKET_LENGTH",
    "PACKET_OVERHEAD",
    "PREAMBLE_LENGTH",
    "PRESETS",
    "REGULATORY_MAX_WINDOW",
    "SIDES",
    "TICK_S",
    "TRAILER_LEN",
    "SikCounters",
    "SikLink",
    "SikParams",
    "snap_tx_power",
]

SIDES = ("a", "b")
_INF = float("inf")


class SikLink(TdmSchedule, SerialPorts):
    """One SiK radio pair; see the module docstring for the API and the models.

    The TDM schedule (``TdmSchedule``) and the serial side (``SerialPorts``) are written in
    their own modules and run on this object's state; the reception model is ``self._phy``.
    """

    #: run idle windows in one piece (same draws, same results as stepping them); tests turn it off
    _fast = True

    def __init__(self, a: SikParams | None = None, b: SikParams | None = None, seed: int = 0,
                 t0: float = 0.0, host_buffer: int = 4096) -> None:
        a = a or SikParams()
        b = b or a
        for name in ("air_speed", "ecc", "netid", "max_window", "num_channels"):
            if getattr(a, name) != getattr(b, name):
                raise ValueError(f"radios disagree on {name}: they would never link")
        # The TDM and link-update phases come from default_rng(seed) as they always have; the
        # per-packet draws from two child streams, each fetched in batches.
        init = np.random.default_rng(seed)
        normal, uniform, *noise = (np.random.default_rng(s)
                                   for s in np.random.SeedSequence(seed).spawn(4))
        self._host_buffer = host_buffer
        self._now = t0
        self._heap: list[tuple[float, int, int, Any]] = []   # input events
        self._seq = 0
        self._q: deque[tuple] = deque()   # steps of the current window, in time order
        self._inflight = 0  # data/command packets on the air
        self._gain_db: list[float | None] = [None, None]  # [A->B, B->A]
        self._setup_tdm(a)
        self._r = [self._make_radio(0, a), self._make_radio(1, b)]
        for r, rng in zip(self._r, noise, strict=True):
            r.noise_rng = rng
            r.set_idle(0.0)
        self._phy = Receiver(self._r, self._gain_db, stream(normal.standard_normal),
                             stream(uniform.random), a.ecc)
        self._sides = {"a": self._r[0], "b": self._r[1]}
        # TDM phase and link-update phases are arbitrary on real radios
        self._epoch = t0 + float(init.uniform(0.0, self.round_s))
        self._win_idx = 0      # whose window starts next, at tick _win_tick (time _win_t)
        self._win_tick = 0
        self._win_t = self._epoch
        self._link_t = [t0 + float(init.uniform(0.0, LINK_UPDATE_S)) for _ in self._r]
        self._due = min(self._win_t, *self._link_t)   # earliest pending event
        self._quiet = False   # True: known that neither radio has anything to send
        self._deadline: float | None = None           # cached next_deadline (None: stale)

    @classmethod
    def from_preset(cls, name: str, seed: int = 0, t0: float = 0.0, **common: Any) -> SikLink:
        """A link whose radios carry the named empirical calibration (see ``PRESETS``)."""
        pa, pb = PRESETS[name]
        base = SikParams(**common)
        return cls(replace(base, **pa), replace(base, **pb), seed=seed, t0=t0)

    # ---- setup -------------------------------------------------------------------------------
    def _make_radio(self, idx: int, p: SikParams) -> Radio:
        r = Radio(idx=idx, p=p, byte_time=10.0 / p.baud)
        r.txpower = snap_tx_power(p.tx_power_levels, p.txpower)
        r.framing = p.mavlink
        serial_rate = (65536 // (p.serial_speed * 125) + 1) * TICK_S
        r.framer = MavlinkFramer(p.mavlink, self.mav_max_xmit, serial_rate)
        r.reports = ReportBuilder(p.legacy_radio_report)
        r.noise_mw = dbm_to_mw(p.noise_floor_dbm)
        r.rssi_jitter = p.rssi_jitter_raw
        values = {"SERIAL_SPEED": p.serial_speed, "AIR_SPEED": p.air_rate, "NETID": p.netid,
                  "TXPOWER": r.txpower, "ECC": int(p.ecc), "MAVLINK": int(p.mavlink),
                  "NUM_CHANNELS": p.num_channels, "MAX_WINDOW": p.max_window}

        def set_txpower(dbm: int) -> int:
            self._set_txpower(r, snap_tx_power(p.tx_power_levels, dbm))
            return r.txpower

        def set_framing(on: bool) -> None:
            r.framing = on
            r.framer.framing = on

        r.at = AtEngine(values, max(p.tx_power_levels), set_txpower, set_framing,
                        lambda n: self._ati(r, n))
        return r

    def _ati(self, r: Radio, n: int) -> str:
        if n == 0:
            return r.p.banner
        if n == 1:
            return r.p.banner.split(" on ")[0]
        if n == 2:
            return "130"
        if n == 3:
            return "145"
        if n == 4:
            return "0"
        if n == 6:
            return (f"silence_period: {self.silence_period}\n"
                    f"tx_window_width: {self.tx_window_width}\n"
                    f"max_data_packet_length: {self.max_data_packet_length}")
        return (f"L/R RSSI: {r.average_rssi}/{r.remote_rssi}  L/R noise: {r.average_noise}/"
                f"{r.remote_noise} pkts: {r.receive_count}  txe=0 rxe={min(r.rx_errors, 65535)}"
                f" stx={r.c.bytes_dropped_out} srx={r.c.bytes_dropped_in}"
                f" ecc=0/{min(r.corrected_packets, 65535)} temp=25 dco=0")

    # ---- public API --------------------------------------------------------------------------
    def set_channel(self, now: float, gain_ab_db: float | None, gain_ba_db: float | None,
                    interference_a_dbm: float | None = None,
                    interference_b_dbm: float | None = None) -> None:
        """Channel truth from ``now`` on (gains in dB, interference at each receiver in dBm)."""
        self.advance(now)
        ra, rb = self._r
        gains = self._gain_db
        if gain_ab_db != gains[0]:
            gains[0] = gain_ab_db
            rb.rxc = None
        if gain_ba_db != gains[1]:
            gains[1] = gain_ba_db
            ra.rxc = None
        if (interference_a_dbm is None and interference_b_dbm is None
                and ra.interference_mw == 0.0 and rb.interference_mw == 0.0):
            return
        for r, dbm in ((ra, interference_a_dbm), (rb, interference_b_dbm)):
            mw = dbm_to_mw(dbm)
            if mw != r.interference_mw:
                r.set_idle(mw)

    def send(self, side: str, data: bytes, now: float) -> int:
        """The endpoint on ``side`` writes ``data`` to its radio's serial port at ``now``."""
        self.advance(now)
        r = self._radio(side)
        data = bytes(data)
        room = max(0, self._host_buffer - line_backlog(r.wire_free, now, r.byte_time))
        if len(data) > room:
            r.c.bytes_refused += len(data) - room
            data = data[:room]
        if not data:
            return 0
        start = max(now, r.wire_free)
        r.wire_free = start + len(data) * r.byte_time
        r.c.bytes_in += len(data)
        self._push(start, EV_WIRE, (r.idx, data))
        return len(data)

    def advance(self, now: float) -> None:
        """Run both radios up to ``now``."""
        if now < self._due:
            if now > self._now:
                self._now = now
            elif now < self._now - 1e-12:
                raise ValueError(f"time went backwards: {now} < {self._now}")
            return
        if now < self._now - 1e-12:
            raise ValueError(f"time went backwards: {now} < {self._now}")
        self._deadline = None
        heap = self._heap
        q = self._q
        link_t = self._link_t
        # Three sources in time order (ties: window steps, then link updates, then input).
        while True:
            t = q[0][0] if q else self._win_t
            la, lb = link_t
            tl = la if la <= lb else lb
            ti = heap[0][0] if heap else _INF
            if t <= tl and t <= ti:
                if t > now:
                    self._due = t
                    break
                if q:
                    self._quiet = False
                    step = q.popleft()
                    if step[1] == ST_TX:
                        self._tx(*step)
                    else:
                        self._rx(*step)
                elif not (self._fast and self._idle_ok
                          and self._idle_windows(now if now < ti else ti)):
                    self._quiet = False
                    self._window()
            elif tl <= ti:
                if tl > now:
                    self._due = tl
                    break
                self._link_update(tl, 0 if la <= lb else 1)
            else:
                if ti > now:
                    self._due = ti
                    break
                self._quiet = False
                t, _, kind, data = heapq.heappop(heap)
                if kind == EV_WIRE:
                    self._wire(t, *data)
                else:
                    self._at_timer(t, *data)
        if now > self._now:
            self._now = now

    def receive(self, side: str, now: float | None = None) -> bytes:
        """Bytes the radio on ``side`` has sent out of its serial port so far, in order."""
        if now is not None:
            self.advance(now)
        r = self._radio(side)
        out = r.out
        if not out:
            return b""
        parts = []
        for data, done, n in arrived(out, self._now, r.byte_time):
            parts.append(data[done:n])
            if n == len(data):
                self._deadline = None   # that chunk's end was a deadline
        return b"".join(parts)

    def next_deadline(self) -> float | None:
        """Next time more bytes may be complete at either serial port; ``None`` if only new
        input can cause it.  A lower bound: waking earlier finds nothing new and asks again."""
        best = self._deadline
        if best is None:
            best = self._deadline = self._next_output()
        if best == _INF:
            return None
        return best if best > self._now else self._now

    def _next_output(self) -> float:
        best = _INF
        now = self._now
        quiet = self._quiet
        for r in self._r:
            if r.out:
                start, data, _ = r.out[0]
                end = start + len(data) * r.byte_time
                if end < best:
                    best = end
            if r.at_pending is not None and r.at_pending < best:
                best = r.at_pending
            if r.wire_free > now or (not quiet and r.has_work()):
                if r.at.mode_active and self._heap and self._heap[0][0] < best:
                    best = self._heap[0][0]   # typed bytes are echoed
                t = self._next_opportunity(r.idx)
                if t < best:
                    best = t
        if self._inflight:
            for step in self._q:
                if step[1] == ST_RX:
                    if step[3] == PK_DATA:
                        # its bytes, if it is decoded, are all out no earlier than this
                        t = step[0] + len(step[4]) * self._r[step[2]].byte_time
                    elif step[3] == PK_CMD:
                        t = step[0]
                    else:
                        continue
                    if t < best:
                        best = t
        return best

    def set_tx_power(self, side: str, dbm: float) -> int:
        """Set TXPOWER on one radio (snapped to its board's levels); returns the level in dBm."""
        self.advance(self._now)
        r = self._radio(side)
        level = snap_tx_power(r.p.tx_power_levels, dbm)
        self._set_txpower(r, level)
        r.at.values[PARAM_INDEX["TXPOWER"]] = level
        return level

    def airtime_s(self, side: str) -> float:
        """Seconds the radio on ``side`` has been transmitting, up to ``now``."""
        r = self._radio(side)
        ticks = float(r.air_ticks)
        if ticks:
            now_tick = (self._now - self._epoch) / TICK_S
            if r.air_end > now_tick:
                ticks -= r.air_end - now_tick   # the packet on the air now: its part so far
        return ticks * TICK_S

    def tx_power(self, side: str) -> int:
        """Current TXPOWER of the radio on ``side`` in dBm."""
        return self._radio(side).txpower

    def in_at_mode(self, side: str) -> bool:
        """Whether the radio on ``side`` is in AT command mode."""
        return self._radio(side).at.mode_active

    def counters(self, side: str) -> SikCounters:
        """A copy of the counters of the radio on ``side``."""
        return replace(self._radio(side).c)

    def status(self, side: str) -> dict[str, int]:
        """The fields the radio on ``side`` would put in a status report now."""
        r = self._radio(side)
        return {"rssi": r.average_rssi, "remrssi": r.remote_rssi, "txbuf": self._txbuf(r),
                "noise": r.average_noise, "remnoise": r.remote_noise,
                "rxerrors": min(r.rx_errors, 0xFFFF), "fixed": min(r.corrected_packets, 0xFFFF)}

    @property
    def now(self) -> float:
        """Time the link has been advanced to."""
        return self._now

    # ---- internals ---------------------------------------------------------------------------
    def _radio(self, side: str) -> Radio:
        try:
            return self._sides[side]
        except (KeyError, TypeError):
            raise ValueError(f"side must be 'a' or 'b', not {side!r}") from None

    def _set_txpower(self, r: Radio, level: int) -> None:
        if level != r.txpower:
            r.txpower = level
            self._r[1 - r.idx].rxc = None
