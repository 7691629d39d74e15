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
    data, commands, statistics, yields; each for the firmware's flight-time estimate below, the
    part of a packet still on the air not yet counted).  Other radios on a shared band see it
    as interference (``sitl.fastsim``); reading it changes nothing.

Models (and where they come from)
---------------------------------
* TDM (tdm.c ``tdm_init``/``tdm_serial_loop``): the two radios alternate transmit windows of
  ``tx_window_width`` ticks (16 us) separated by ``silence_period``; with the defaults (64 kbps,
  no ECC) 7086 ticks (113 ms) and 260 ticks, one round 235 ms.  Timing per byte
  ``ticks_per_byte = (8 + 8e6/(air_rate*1000))/16 + 1``, per packet ``packet_latency``; each
  packet occupies ``packet_latency + (len + 4) * ticks_per_byte`` (the firmware's flight time
  estimate) and arrives at its end.  Payloads are at most ``MAX_PACKET_LENGTH - 4`` = 248 bytes
  (116 with ECC, which also doubles the time per byte).  A radio with nothing to send in its
  window sends its 4-byte statistics packet (when due, every 0.52 s) and then a zero-length packet
  that yields the rest of the window; if the other radio decodes it, that one may send in the rest
  of the window (``bonus_transmit``).  The pair is assumed synchronised at all times: its own
  frequency hopping (50 channels) changes nothing for one pair and is not modelled here; what
  hopping does between pairs on one band (collisions with probability ``1 / num_channels``) is
  the caller's, as interference given to :meth:`SikLink.set_channel` (the fast simulator's
  ``sitl.shared_band``).  Listen-before-talk and duty-cycle limits (defaults off) are not
  modelled, nor is lock loss and re-scanning after long outages.
* Serial (serial.c): input buffer 2048 bytes, output buffer 512 bytes, both at the baud rate
  (10 bits per byte).  Air data that does not fit the output buffer is cut off (counted).
  ``txbuf`` = ``serial_read_space()`` = percent free of the input buffer, in 8-byte units.
* MAVLink framing and reports (packet.c, mavlink.c): see ``radio_sim.sik_mavlink``.
* PHY and loss (radio.c ``radio_receive_packet``, the receive ISR): per packet, SINR =
  S / (N + I) with S the received power (TXPOWER + gain, times a small-scale fading draw if
  ``fading_k_db`` is set), N the radio's noise floor, I the interference.  The bit error rate is
  that of non-coherent binary FSK, ``0.5 exp(-Eb/N0 / 2)``, with ``Eb/N0 = SINR * 10^(ebn0_offset_db
  /10)`` (offset 0: the noise floor is taken in the bit-rate bandwidth, so Eb/N0 equals the SINR;
  a 128-byte packet then has 50% loss near 11 dB, i.e. about -106 dBm with the -117 dBm floor,
  which is the Si1000's sensitivity class at 64 kbps).  A packet is detected if its 32 sync and
  header bits are right; a detected packet updates the RSSI reading and, if any of its
  ``(1 + len + 4 + 2) * 8`` remaining bits is wrong, fails its CRC (``rxerrors`` += 1).  With ECC
  (Golay 24/12, up to 3 bit errors per 24-bit word corrected) a packet fails if any word has more
  than 3 errors (``rxerrors``) and counts as ``fixed`` if it needed a correction.  Undetected
  packets count nowhere, so ``rxerrors`` rises at intermediate SNR (the far end of the reference
  flights), not during a deep outage.  Lost packets are not retransmitted (OPPRESEND is 0 and
  removed in current firmware), bytes are never reordered or duplicated.
* Small-scale fading: off by default (``fading_k_db=None``: the caller's gain already includes
  whatever fading it wants, e.g. from ``radio_sim.fading``).  With ``fading_k_db`` = K each packet
  draws an independent Rician power factor (K = -inf: Rayleigh); successive packets hop
  frequency, so independence is a fair model.  The RSSI average below then averages the fades.
* Cost: a window whose owner has nothing to send (statistics packet when due, yield, the far
  radio's bonus opportunity) runs in one piece, with the same draws in the same order as stepping
  it, so an idle link costs a few microseconds per window; the stepper handles windows with data,
  commands or reports, and those with a link update inside.
* RSSI and noise (tdm.c, radio.c): the register reads total power (signal + noise +
  interference) as ``(dBm + 127) * 1.9`` clipped to 0..254 (``radio_sim.units``), plus Gaussian
  jitter ``rssi_jitter_raw``; it is latched when a packet's preamble is detected.  Per decoded
  packet ``average_rssi = (last_rssi + 7 * average_rssi) // 8``; every 0.524 s without a packet
  ``average_rssi = (last_rssi + 3 * average_rssi) // 4`` (so it stays flat in an outage).  Noise is
  the idle reading (N + I, jitter ``noise_jitter_raw``) sampled at each transmit opportunity,
  ``average_noise = (reading + 3 * average_noise) // 4``.  Each radio sends its averages in its
  statistics packet; the far radio reports them as ``remrssi``/``remnoise``.  After more than 5
  link updates (about 3 s) without any packet the remote values are zeroed, so reports carry
  ``remrssi = remnoise = 0`` while the far end is not heard.
* Per-radio RSSI calibration (empirical, off by default): ``reading = idle + rssi_offset_raw +
  rssi_scale * (raw - idle)`` for packet readings.  The reference flights show ``remrssi`` low
  (20-50) and nearly flat with distance while the ground radio's ``rssi`` falls 55-75 raw units
  per decade; a signal that low could not be decoded, so the far radio's register reads low and
  compressed.  Preset ``"ubc-2018"`` reproduces that.
* Transmit power (radio.c ``radio_set_transmit_power``): snapped up to the board's next level
  (1, 2, 5, 8, 11, 14, 17, 20 dBm on HM-TRP/RF50 "3DR" boards; 17, 20, 27, 29, 30 on RFD900;
  even steps 0-30 on RFD900A/X), applied at once.
* AT command mode: see ``radio_sim.sik_at``.  While a radio is in AT mode it neither delivers
  received air data nor sends reports, and its input goes to the command parser.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from itertools import chain, repeat
from typing import Any

import numpy as np

from .sik_at import AT_CMD_MAXLEN, PARAM_INDEX, SERIAL_SPEEDS, AtEngine, PlusDetector, crlf
from .sik_mavlink import MavlinkFramer, ReportBuilder
from .units import SIK_DBM_OFFSET, SIK_RAW_MAX, SIK_RAW_PER_DB

#: timer2 tick of the Si1000 firmware.
TICK_S = 16e-6
#: radio.h
MAX_PACKET_LENGTH = 252
#: tdm.c ``struct tdm_trailer`` (window/flags word + CRC).
TRAILER_LEN = 4
#: tdm.c ``PACKET_OVERHEAD``
PACKET_OVERHEAD = TRAILER_LEN + 16
#: radio.c: supported air data rates in kbps.
AIR_DATA_RATES = (2, 4, 8, 16, 19, 24, 32, 48, 64, 96, 128, 192, 250)
#: radio.c: preamble length in nibbles.
PREAMBLE_LENGTH = 16
#: tdm.c: link_update() runs every 32768 ticks.
LINK_UPDATE_S = 32768 * TICK_S
#: tdm.c: the regulatory 0.4 s cap on a window with frequency hopping.
REGULATORY_MAX_WINDOW = (1_000_000 // 16) * 4 // 10
#: packet.c: injected packets (AT replies) go out at most 32 bytes at a time.
INJECT_MAX = 32
#: sync word and hardware header (NETID) bits that must be right for a packet to be seen.
DETECT_BITS = 32

#: the calibrated RFD900A/X power levels: even steps 0-30 dBm, set by rounding down
EVEN_STEP_LEVELS = tuple(range(0, 31, 2))

SIDES = ("a", "b")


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


@dataclass
class SikCounters:
    """Per-radio counters (the radio on that side)."""

    bytes_in: int = 0            # written by the endpoint into the serial port
    bytes_refused: int = 0       # not taken: the endpoint's serial driver buffer was full
    bytes_accepted: int = 0      # taken into the serial input buffer
    bytes_dropped_in: int = 0    # lost to a full input buffer (SiK serial_rx_overflow)
    bytes_air_sent: int = 0      # endpoint bytes sent over the air
    packets_sent: int = 0        # all air packets, including statistics and yield packets
    data_packets_sent: int = 0
    packets_received: int = 0    # decoded packets from the far radio
    packets_lost: int = 0        # far radio's packets not decoded (missed or failed)
    rx_errors: int = 0           # packets seen but failed (reported as rxerrors, saturating)
    fixed: int = 0               # packets repaired by ECC (reported as fixed)
    bytes_out: int = 0           # put into the serial output for the endpoint (data + reports)
    bytes_dropped_out: int = 0   # air data or AT output that found the output buffer full
    reports_sent: int = 0        # status frames written (RADIO_STATUS and RADIO each count)
    reports_skipped: int = 0     # status frames skipped for lack of output room


@dataclass
class _Radio:
    idx: int
    p: SikParams
    byte_time: float
    txpower: int = 20
    framing: bool = True
    rx_buf: bytearray = field(default_factory=bytearray)
    wire: deque = field(default_factory=deque)       # [start, data, taken] host -> radio
    wire_free: float = float("-inf")
    out: deque = field(default_factory=deque)        # [start, data, delivered] radio -> host
    out_free: float = float("-inf")
    average_rssi: int = 0
    average_noise: int = 0
    receive_count: int = 0
    remote_rssi: int = 0
    remote_noise: int = 0
    last_rssi: int = 0
    received_packet: bool = False
    unlock_count: int = 10
    send_statistics: bool = False
    rx_errors: int = 0
    corrected_packets: int = 0
    noise_mw: float = 0.0
    interference_mw: float = 0.0
    rssi_jitter: float = 0.0
    #: idle register reading (noise + interference), unclipped and without jitter
    idle_raw: float = 0.0
    #: reception constants for packets from the far radio under the current channel (None: stale)
    rxc: tuple | None = None
    #: idle (noise) register readings at the current idle level, jittered and clipped, from
    #: normal draws fetched ahead from noise_rng
    noise_rng: np.random.Generator | None = None
    noise_reads: Iterator[int] | None = None
    #: ticks spent transmitting (packets started so far) and the tick the last one ends
    air_ticks: int = 0
    air_end: int = 0
    remote_cmd: bytes | None = None
    injected: bytes = b""
    at_token: int = 0
    at_pending: float | None = None
    framer: MavlinkFramer | None = None
    reports: ReportBuilder | None = None
    plus: PlusDetector = field(default_factory=PlusDetector)
    at: AtEngine | None = None
    c: SikCounters = field(default_factory=SikCounters)

    def out_used(self, t: float) -> int:
        if self.out_free <= t:
            return 0
        return math.ceil((self.out_free - t) / self.byte_time - 1e-9)

    def out_space(self, t: float) -> int:
        return self.p.tx_buf_size - 1 - self.out_used(t)

    def has_work(self) -> bool:
        """Whether this radio has anything to send or report (else its windows are all idle)."""
        return bool(self.rx_buf or self.wire or self.remote_cmd is not None or self.injected
                    or (self.framer.seen_mavlink and self.framing and not self.at.mode_active))


# input events (the TDM schedule and the link updates are kept outside the heap)
_EV_WIRE, _EV_AT = range(2)
# steps queued inside a transmit window
_ST_TX, _ST_RX = range(2)
# packet kinds
_PK_DATA, _PK_STATS, _PK_YIELD, _PK_CMD = range(4)
_INF = float("inf")
# reception constants when the far radio is not heard at all / fades per packet
_NO_SIGNAL = ("no signal",)
_FADING = ("fading",)
#: random draws fetched from numpy per call
_BATCH = 256


def _mw(dbm: float | None) -> float:
    return 0.0 if dbm is None else 10.0 ** (dbm / 10.0)


def _raw(mw: float) -> float:
    """Unclipped SiK register value of a power in mW."""
    if mw <= 0.0:
        return 0.0
    return (10.0 * math.log10(mw) + SIK_DBM_OFFSET) * SIK_RAW_PER_DB


def _clip_raw(x: float) -> int:
    v = math.floor(x + 0.5)
    return 0 if v < 0 else (SIK_RAW_MAX if v > SIK_RAW_MAX else v)


def _stream(draw: Callable[[int], np.ndarray]) -> Iterator[float]:
    """Endless Python floats from ``draw``, fetched ``_BATCH`` at a time."""
    return chain.from_iterable(iter(lambda: draw(_BATCH).tolist(), None))


class SikLink:
    """One SiK radio pair; see the module docstring for the API and the models."""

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
        self._normal = _stream(normal.standard_normal)
        self._uniform = _stream(uniform.random)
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
            self._set_idle(r, 0.0)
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
    def _setup_tdm(self, p: SikParams) -> None:
        """tdm.c ``tdm_init`` with radio.c's preamble length."""
        air_rate = p.air_rate
        tpb = (8 + 8_000_000 // (air_rate * 1000)) // 16 + 1
        latency = (8 + 10 // 2) * tpb + 13
        if p.ecc:
            max_data = MAX_PACKET_LENGTH // 2 - (6 + TRAILER_LEN)
            tpb *= 2
            latency += 4 * tpb
        else:
            max_data = MAX_PACKET_LENGTH - TRAILER_LEN
        silence = 2 * latency
        window = 3 * (latency + max_data * tpb)
        if window >= REGULATORY_MAX_WINDOW and p.num_channels > 1:
            window = REGULATORY_MAX_WINDOW
        window = min(window, p.max_window * (1000 // 16), 0x1FFF)
        latency += ((PREAMBLE_LENGTH - 10) // 2) * tpb
        self.ticks_per_byte = tpb
        self.packet_latency = latency
        self.silence_period = silence
        self.tx_window_width = window
        self.max_data_packet_length = max_data
        self.mav_max_xmit = min((window - latency) // tpb, max_data)
        self.round_ticks = 2 * (window + silence)
        self.round_s = self.round_ticks * TICK_S
        self._ecc = p.ecc
        self._air_yield = latency + TRAILER_LEN * tpb
        self._air_stats = latency + (4 + TRAILER_LEN) * tpb
        # An idle window runs in one piece only if every opportunity in it is a real one (always
        # so unless MAX_WINDOW is tiny): the last is the bonus after statistics and yield.
        self._idle_ok = self._max_xmit(window - self._air_stats - self._air_yield) >= 4

    def _max_xmit(self, remaining: int) -> int:
        """Bytes a packet may carry with ``remaining`` ticks left in the window; -1: no packet."""
        if remaining < self.packet_latency:
            return -1
        max_xmit = (remaining - self.packet_latency) // self.ticks_per_byte
        if max_xmit < PACKET_OVERHEAD:
            return -1
        return min(max_xmit - (TRAILER_LEN + 1), self.max_data_packet_length)

    def _make_radio(self, idx: int, p: SikParams) -> _Radio:
        r = _Radio(idx=idx, p=p, byte_time=10.0 / p.baud)
        r.txpower = snap_tx_power(p.tx_power_levels, p.txpower)
        r.framing = p.mavlink
        serial_rate = (65536 // (p.serial_speed * 125) + 1) * TICK_S
        r.framer = MavlinkFramer(p.mavlink, self.mav_max_xmit, serial_rate)
        r.reports = ReportBuilder(p.legacy_radio_report)
        r.noise_mw = _mw(p.noise_floor_dbm)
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

    def _ati(self, r: _Radio, n: int) -> str:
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
            mw = 0.0 if dbm is None else 10.0 ** (dbm / 10.0)
            if mw != r.interference_mw:
                self._set_idle(r, mw)

    def send(self, side: str, data: bytes, now: float) -> int:
        """The endpoint on ``side`` writes ``data`` to its radio's serial port at ``now``."""
        self.advance(now)
        r = self._radio(side)
        data = bytes(data)
        backlog = 0
        if r.wire_free > now:
            backlog = math.ceil((r.wire_free - now) / r.byte_time - 1e-9)
        room = max(0, self._host_buffer - backlog)
        if len(data) > room:
            r.c.bytes_refused += len(data) - room
            data = data[:room]
        if not data:
            return 0
        start = max(now, r.wire_free)
        r.wire_free = start + len(data) * r.byte_time
        r.c.bytes_in += len(data)
        self._push(start, _EV_WIRE, (r.idx, data))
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
                    if step[1] == _ST_TX:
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
                if kind == _EV_WIRE:
                    self._wire(t, *data)
                else:
                    self._at_timer(t, *data)
        if now > self._now:
            self._now = now

    def receive(self, side: str, now: float | None = None) -> bytes:
        """Bytes the radio on ``side`` has sent out of its serial port so far, in order."""
        if now is not None:
            self.advance(now)
        try:
            r = self._sides[side]
        except (KeyError, TypeError):
            raise ValueError(f"side must be 'a' or 'b', not {side!r}") from None
        out = r.out
        if not out:
            return b""
        now = self._now
        bt = r.byte_time
        parts = []
        while out:
            ch = out[0]
            start, data, done = ch
            n = min(len(data), int((now - start) / bt + 1e-6))
            if n <= done:
                break
            parts.append(data[done:n])
            if n == len(data):
                out.popleft()
                self._deadline = None
            else:
                ch[2] = n
                break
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
                if step[1] == _ST_RX:
                    if step[3] == _PK_DATA:
                        # its bytes, if it is decoded, are all out no earlier than this
                        t = step[0] + len(step[4]) * self._r[step[2]].byte_time
                    elif step[3] == _PK_CMD:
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
    def _radio(self, side: str) -> _Radio:
        try:
            return self._sides[side]
        except (KeyError, TypeError):
            raise ValueError(f"side must be 'a' or 'b', not {side!r}") from None

    def _push(self, t: float, kind: int, data: Any) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (t, self._seq, kind, data))
        self._deadline = None
        if t < self._due:
            self._due = t

    def _t(self, ticks: int) -> float:
        return self._epoch + ticks * TICK_S

    def _set_txpower(self, r: _Radio, level: int) -> None:
        if level != r.txpower:
            r.txpower = level
            self._r[1 - r.idx].rxc = None

    def _next_opportunity(self, idx: int) -> float:
        """Earliest time radio ``idx`` may get a transmit opportunity."""
        for step in self._q:
            if step[1] == _ST_TX:
                if step[2] == idx:
                    return step[0]
                # the other radio's next packet (a yield, at best) lands no earlier
                return self._t(step[3] + self._air_yield)
            if step[2] == idx and step[3] == _PK_YIELD and not step[7]:
                return step[0]   # the bonus opportunity after the other radio's yield
        if self._win_idx == idx:
            return self._win_t
        return self._t(self._win_tick + self._air_yield)

    def _txbuf(self, r: _Radio) -> int:
        """serial.c ``serial_read_space``"""
        size = r.p.rx_buf_size
        return (100 * ((size - len(r.rx_buf)) // 8)) // (size // 8)

    def _ingest(self, r: _Radio, t: float) -> None:
        """Serial bytes that reached the radio by ``t`` go into its input buffer (or overflow)."""
        wire = r.wire
        bt = r.byte_time
        while wire:
            ch = wire[0]
            start, data, taken = ch
            n = min(len(data), int((t - start) / bt + 1e-6))
            if n <= taken:
                break
            chunk_len = n - taken
            free = r.p.rx_buf_size - 1 - len(r.rx_buf)
            if chunk_len <= free:
                r.rx_buf += data[taken:n]
                r.c.bytes_accepted += chunk_len
            else:
                if free > 0:
                    r.rx_buf += data[taken:taken + free]
                    r.c.bytes_accepted += free
                r.c.bytes_dropped_in += chunk_len - max(free, 0)
            if n == len(data):
                wire.popleft()
            else:
                ch[2] = n
                break

    def _serial_out(self, r: _Radio, t: float, data: bytes) -> int:
        """serial.c ``serial_write_buf``: queue what fits, drop the rest."""
        space = r.out_space(t)
        if space <= 0:
            r.c.bytes_dropped_out += len(data)
            return 0
        if len(data) > space:
            r.c.bytes_dropped_out += len(data) - space
            data = data[:space]
        start = max(t, r.out_free)
        r.out_free = start + len(data) * r.byte_time
        r.out.append([start, data, 0])
        r.c.bytes_out += len(data)
        return len(data)

    def _noise_sample(self, r: _Radio) -> None:
        r.average_noise = (next(r.noise_reads) + 3 * r.average_noise) // 4

    def _set_idle(self, r: _Radio, interference_mw: float) -> None:
        """Interference at ``r`` changed: new idle level (and noise readings at that level)."""
        r.interference_mw = interference_mw
        r.idle_raw = _raw(r.noise_mw + interference_mw)
        r.rxc = None
        jitter = r.p.noise_jitter_raw
        if jitter <= 0.0:
            r.noise_reads = repeat(_clip_raw(r.idle_raw))
        elif r.noise_reads is None:
            # Each reading uses the idle level when it is read, so a new level (a shared band
            # changes it at every channel step) keeps the normal draws: no batch is discarded,
            # and a negligible interferer leaves the readings as they were.
            draw = r.noise_rng.standard_normal

            def readings() -> Iterator[int]:
                while True:
                    for z in draw(_BATCH).tolist():
                        v = math.floor(r.idle_raw + jitter * z + 0.5)
                        yield 0 if v < 0 else (SIK_RAW_MAX if v > SIK_RAW_MAX else v)

            r.noise_reads = readings()

    def _report(self, r: _Radio, t: float) -> None:
        """mavlink.c ``MAVLink_report``"""
        version = r.framer.seen_mavlink
        r.framer.seen_mavlink = 0
        frames = r.reports.frames(version, r.average_rssi, r.remote_rssi, self._txbuf(r),
                                  r.average_noise, r.remote_noise, min(r.rx_errors, 0xFFFF),
                                  min(r.corrected_packets, 0xFFFF))
        for f in frames:
            if r.out_space(t) < len(f):
                r.c.reports_skipped += 1
                continue
            self._serial_out(r, t, f)
            r.c.reports_sent += 1

    # TDM: the next window starts; it belongs to radio _win_idx.
    def _window(self) -> None:
        idx, tick, t = self._win_idx, self._win_tick, self._win_t
        end = tick + self.tx_window_width
        nxt = end + self.silence_period
        self._win_idx, self._win_tick, self._win_t = 1 - idx, nxt, self._t(nxt)
        self._tx(t, _ST_TX, idx, tick, end, False)

    def _idle_windows(self, limit: float) -> bool:
        """Run whole windows whose owner has nothing to send, and the link updates between them,
        while they end by ``limit``; returns whether it ran anything.

        Each window does what ``_tx``/``_rx`` would do step by step, in the same order and with
        the same draws: the owner samples noise and sends its statistics packet if due (the far
        radio receives it), samples noise again, yields; if the far radio decodes the yield it
        samples noise at its bonus opportunity, or, if it has something to send, the bonus
        opportunity is left to the stepper.  A link update inside a window (it may re-arm the
        statistics) leaves that window to the stepper.
        """
        r0, r1 = self._r
        busy = (False, False)
        if not self._quiet:
            busy = (r0.has_work(), r1.has_work())
            self._quiet = busy == (False, False)
        link_t = self._link_t
        air_yield = self._air_yield
        air_both = air_yield + self._air_stats
        width = self.tx_window_width
        step = width + self.silence_period
        epoch = self._epoch
        recv = self._receive
        ran = False
        t = self._win_t
        while t <= limit:
            la, lb = link_t
            tl = la if la <= lb else lb
            if tl < t:
                self._link_update(tl, 0 if la <= lb else 1)
                ran = True
                continue
            i = self._win_idx
            if busy[i]:
                break
            r, far = (r0, r1) if i == 0 else (r1, r0)
            tick = self._win_tick
            stats = r.send_statistics
            air = air_both if stats else air_yield
            last = tick + air
            t_last = epoch + last * TICK_S
            if t_last > limit or tl <= t_last:
                break
            end = tick + width
            tick += step
            t = epoch + tick * TICK_S
            self._win_idx, self._win_tick, self._win_t = 1 - i, tick, t
            r.average_noise = (next(r.noise_reads) + 3 * r.average_noise) // 4
            r.air_ticks += air
            r.air_end = last
            c = r.c
            if stats:
                r.send_statistics = False
                c.packets_sent += 1
                rssi, noise = r.average_rssi, r.average_noise
                if recv(far, 4):
                    far.remote_rssi, far.remote_noise = rssi, noise
                    far.receive_count -= 1
                r.average_noise = (next(r.noise_reads) + 3 * r.average_noise) // 4
            c.packets_sent += 1
            ran = True
            if recv(far, 0):
                if busy[1 - i]:
                    self._q.append((t_last, _ST_TX, far.idx, last, end, True))
                    break
                far.average_noise = (next(far.noise_reads) + 3 * far.average_noise) // 4
        return ran

    # TDM: one transmit opportunity of radio ``idx`` at ``tick``; the window ends at ``end``.
    def _tx(self, t: float, _step: int, idx: int, tick: int, end: int, bonus: bool) -> None:
        max_xmit = self._max_xmit(end - tick)
        if max_xmit < 0:
            return
        r = self._r[idx]
        self._noise_sample(r)
        kind = _PK_DATA
        if r.remote_cmd is not None and max_xmit >= len(r.remote_cmd):
            payload = r.remote_cmd
            r.remote_cmd = None
            kind = _PK_CMD
        elif r.injected:
            n = min(max_xmit, INJECT_MAX)
            payload, r.injected = r.injected[:n], r.injected[n:]
            kind = _PK_CMD
        else:
            if r.wire:
                self._ingest(r, t)
            payload = r.framer.get_next(r.rx_buf, max_xmit, t) if r.rx_buf else b""
            if r.framer.seen_mavlink and r.framing and not r.at.mode_active:
                self._report(r, t)
        if not payload and kind == _PK_DATA:
            if bonus:
                return  # nothing to send in the other radio's window
            if r.send_statistics and max_xmit >= 4:
                r.send_statistics = False
                rc = r.receive_count & 0xFFFF
                payload = bytes((r.average_rssi, r.average_noise, rc & 0xFF, rc >> 8))
                kind = _PK_STATS
            else:
                kind = _PK_YIELD
        arrive = tick + self.packet_latency + (len(payload) + TRAILER_LEN) * self.ticks_per_byte
        ta = self._epoch + arrive * TICK_S
        r.air_ticks += arrive - tick
        r.air_end = arrive
        r.c.packets_sent += 1
        if kind == _PK_DATA:
            r.c.data_packets_sent += 1
            r.c.bytes_air_sent += len(payload)
        if kind in (_PK_DATA, _PK_CMD):
            self._inflight += 1
        self._q.append((ta, _ST_RX, 1 - idx, kind, payload, arrive, end, bonus))
        if kind != _PK_YIELD:
            self._q.append((ta, _ST_TX, idx, arrive, end, bonus))

    def _rx(self, t: float, _step: int, idx: int, kind: int, payload: bytes, tick: int, end: int,
            bonus: bool) -> None:
        if kind in (_PK_DATA, _PK_CMD):
            self._inflight -= 1
        r = self._r[idx]
        if not self._receive(r, len(payload)):
            return
        if kind == _PK_DATA:
            if not r.at.mode_active:
                self._serial_out(r, t, payload)
        elif kind == _PK_STATS:
            r.remote_rssi, r.remote_noise = payload[0], payload[1]
            r.receive_count -= 1
        elif kind == _PK_CMD:
            self._handle_at_command(r, t, payload)
        elif not bonus:
            # the far radio yielded the rest of its window
            self._q.append((t, _ST_TX, idx, tick, end, True))

    def _reception(self, r: _Radio) -> tuple:
        """Constants for receiving the far radio at ``r`` under the current channel."""
        gain = self._gain_db[1 - r.idx]
        if gain is None:
            return _NO_SIGNAL
        if r.p.fading_k_db is not None:
            return _FADING
        return self._link_budget(r, 10.0 ** ((self._r[1 - r.idx].txpower + gain) / 10.0))

    def _link_budget(self, r: _Radio, s_mw: float) -> tuple:
        """(bit error rate, log P(bit ok), P(detect), RSSI reading without jitter, P(word ok),
        P(word fixable)) for a received power ``s_mw``."""
        p = r.p
        n_mw = r.noise_mw + r.interference_mw
        ebn0 = s_mw / n_mw * 10.0 ** (p.ebn0_offset_db / 10.0)
        ber = 0.5 * math.exp(-0.5 * ebn0)
        reading = _raw(s_mw + n_mw)
        if p.rssi_scale != 1.0 or p.rssi_offset_raw != 0.0:
            reading = r.idle_raw + p.rssi_offset_raw + p.rssi_scale * (reading - r.idle_raw)
        if ber <= 0.0:
            return (0.0, 0.0, 1.0, reading, 1.0, 1.0)
        log_ok_bit = math.log1p(-ber)
        p0 = p3 = 1.0
        if self._ecc:
            p0 = math.exp(24 * log_ok_bit)
            q = 1.0 - ber
            p3 = sum(math.comb(24, j) * ber ** j * q ** (24 - j) for j in range(4))
        return (ber, log_ok_bit, math.exp(DETECT_BITS * log_ok_bit), reading, p0, p3)

    def _faded_budget(self, r: _Radio) -> tuple:
        """Link budget of one packet with its own Rician fade (K = ``fading_k_db``)."""
        s_mw = 10.0 ** ((self._r[1 - r.idx].txpower + self._gain_db[1 - r.idx]) / 10.0)
        k_db = r.p.fading_k_db
        k = 0.0 if k_db == float("-inf") else 10.0 ** (k_db / 10.0)
        x = next(self._normal)
        y = next(self._normal)
        los = math.sqrt(k / (k + 1.0))
        sc = math.sqrt(0.5 / (k + 1.0))
        return self._link_budget(r, s_mw * ((los + sc * x) ** 2 + (sc * y) ** 2))

    def _receive(self, r: _Radio, length: int) -> bool:
        """radio.c ``radio_receive_packet`` for a ``length``-byte payload from the far radio:
        detection, RSSI latch, CRC (or Golay repair); True if the packet was decoded."""
        c = r.rxc
        if c is None:
            c = r.rxc = self._reception(r)
        if c is _NO_SIGNAL:
            r.c.packets_lost += 1
            return False
        if c is _FADING:
            c = self._faded_budget(r)
        ber, log_ok_bit, p_detect, reading, p0, p3 = c
        if ber > 0.0 and next(self._uniform) >= p_detect:
            r.c.packets_lost += 1
            return False
        # preamble seen: the RSSI register is latched
        if r.rssi_jitter > 0.0:
            reading += r.rssi_jitter * next(self._normal)
        v = math.floor(reading + 0.5)
        last = r.last_rssi = 0 if v < 0 else (SIK_RAW_MAX if v > SIK_RAW_MAX else v)
        if ber > 0.0:
            u = next(self._uniform)
            n = length + TRAILER_LEN
            if not self._ecc:
                ok = u < math.exp((n + 3) * 8 * log_ok_bit)
            else:
                words = (((n + 2) // 3) * 3 + 6) * 2 * 8 // 24
                ok = u < p3 ** words
                if ok and u >= p0 ** words:
                    r.corrected_packets += 1
                    r.c.fixed += 1
            if not ok:
                r.rx_errors += 1
                r.c.rx_errors += 1
                r.c.packets_lost += 1
                return False
        r.received_packet = True
        r.average_rssi = (last + 7 * r.average_rssi) // 8
        r.receive_count += 1
        r.c.packets_received += 1
        return True

    def _link_update(self, t: float, idx: int) -> None:
        """tdm.c ``link_update``"""
        r = self._r[idx]
        if r.received_packet:
            r.unlock_count = 0
            r.received_packet = False
        else:
            r.unlock_count = min(r.unlock_count + 1, 255)
        if r.unlock_count > 40:
            r.unlock_count = 5
        if r.unlock_count != 0:
            r.average_rssi = (r.last_rssi + 3 * r.average_rssi) // 4
            r.receive_count = 0
        if r.unlock_count > 5:
            r.remote_rssi = r.remote_noise = 0
        r.send_statistics = True
        self._link_t[idx] = t + LINK_UPDATE_S

    # ---- serial input and AT mode --------------------------------------------------------------
    def _wire(self, t: float, idx: int, data: bytes) -> None:
        """A chunk from the endpoint starts arriving at ``t`` (one byte per byte time)."""
        r = self._r[idx]
        bt = r.byte_time
        if r.at_pending is not None and r.at_pending <= t + bt:
            self._enter_at(r, r.at_pending)
        if r.at.mode_active:
            self._at_bytes(r, t, data)
            return
        fire = r.plus.feed(data, t + bt, t + len(data) * bt)
        r.at_token += 1
        r.at_pending = fire
        if fire is not None:
            self._push(fire, _EV_AT, (idx, r.at_token))
        r.wire.append([t, data, 0])

    def _at_timer(self, t: float, idx: int, token: int) -> None:
        r = self._r[idx]
        if token == r.at_token and r.at_pending is not None:
            self._enter_at(r, t)

    def _enter_at(self, r: _Radio, t: float) -> None:
        r.at_pending = None
        r.at_token += 1
        r.plus.fired()
        r.at.mode_active = True
        r.at.cmd.clear()
        self._serial_out(r, t, crlf("OK\n"))

    def _at_bytes(self, r: _Radio, t: float, data: bytes) -> None:
        """``at_input`` for a chunk; bytes after ``ATO`` (or an overflow) are data again."""
        bt = r.byte_time
        for j, c in enumerate(data):
            tj = t + (j + 1) * bt
            echo, line = r.at.input(c)
            if echo:
                self._serial_out(r, tj, echo)
            if line is not None:
                reply, remote = r.at.execute(line)
                if reply:
                    self._serial_out(r, tj, crlf(reply))
                if remote is not None:
                    r.remote_cmd = remote.encode("ascii")
            if not r.at.mode_active:
                # ATO (or an overflow) restarts the +++ idle timer
                r.plus.fired()
                r.plus.last_arrival = tj
                rest = data[j + 1:]
                if rest:
                    self._wire(tj, r.idx, rest)
                return

    def _handle_at_command(self, r: _Radio, t: float, payload: bytes) -> None:
        """tdm.c ``handle_at_command``: run a remote's ``RT`` command, or print its reply."""
        if len(payload) < 2 or len(payload) > AT_CMD_MAXLEN or payload[:2] != b"RT":
            self._serial_out(r, t, payload)
            return
        reply, _ = r.at.execute("AT" + payload[2:].decode("ascii", "replace"))
        if reply:
            r.injected = crlf(reply)
