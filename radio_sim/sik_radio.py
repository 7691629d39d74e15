"""One emulated SiK radio: its state, its counters and its RSSI and noise registers.

Follows ArduPilot/SiK ``Firmware/radio/tdm.c`` (the statistics averages, updated by the TDM
loop's ``link_update`` in ``radio_sim.sik_tdm``) and ``radio.c`` (the RSSI register):

* RSSI and noise: the register reads total power (signal + noise + interference) as
  ``(dBm + 127) * 1.9`` clipped to 0..254 (``radio_sim.units``), plus Gaussian jitter
  ``rssi_jitter_raw``; it is latched when a packet's preamble is detected (``radio_sim.sik_phy``).
  Per decoded packet ``average_rssi = (last_rssi + 7 * average_rssi) // 8``; every 0.524 s without
  a packet ``average_rssi = (last_rssi + 3 * average_rssi) // 4`` (so it stays flat in an outage).
  Noise is the idle reading (N + I, jitter ``noise_jitter_raw``) sampled at each transmit
  opportunity, ``average_noise = (reading + 3 * average_noise) // 4``.  Each radio sends its
  averages in its statistics packet; the far radio reports them as ``remrssi``/``remnoise``.
  After more than 5 link updates (about 3 s) without any packet the remote values are zeroed, so
  reports carry ``remrssi = remnoise = 0`` while the far end is not heard.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import repeat

import numpy as np

from .sik_at import AtEngine, PlusDetector
from .sik_mavlink import MavlinkFramer, ReportBuilder
from .sik_params import SikParams
from .units import SIK_DBM_OFFSET, SIK_RAW_MAX, SIK_RAW_PER_DB

#: random draws fetched from numpy per call
BATCH = 256


def dbm_to_mw(dbm: float | None) -> float:
    """Power in mW of ``dbm`` (``None``: nothing)."""
    return 0.0 if dbm is None else 10.0 ** (dbm / 10.0)


def raw(mw: float) -> float:
    """Unclipped SiK register value of a power in mW."""
    if mw <= 0.0:
        return 0.0
    return (10.0 * math.log10(mw) + SIK_DBM_OFFSET) * SIK_RAW_PER_DB


def clip_raw(x: float) -> int:
    """A register reading: ``x`` rounded and clipped to the register's range."""
    v = math.floor(x + 0.5)
    return 0 if v < 0 else (SIK_RAW_MAX if v > SIK_RAW_MAX else v)


def line_backlog(free_at: float, t: float, byte_time: float) -> int:
    """Bytes a serial line that is free again at ``free_at`` has still to send at ``t``."""
    if free_at <= t:
        return 0
    # the slack keeps a float just above a whole byte count from rounding up to one more
    return math.ceil((free_at - t) / byte_time - 1e-9)


def arrived(chunks: deque, t: float, byte_time: float) -> Iterator[tuple[bytes, int, int]]:
    """The bytes of a serial queue complete by ``t`` (one each ``byte_time`` from a chunk's start).

    ``chunks`` holds ``[start, data, done]``; for each chunk with new bytes this yields ``(data,
    done, n)``, ``data[done:n]`` being the new ones, then marks them done (a chunk whose bytes
    are all done leaves the queue).  The caller takes each before the next is looked at.
    """
    while chunks:
        ch = chunks[0]
        start, data, done = ch
        # the slack keeps a byte whose end is at ``t`` but a float below it from being missed
        n = min(len(data), int((t - start) / byte_time + 1e-6))
        if n <= done:
            return
        yield data, done, n
        if n == len(data):
            chunks.popleft()
        else:
            ch[2] = n
            return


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
class Radio:
    """The state of one radio of the pair (``idx`` 0: A, 1: B) and what it does on its own."""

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
        """Bytes in the serial output buffer not yet on the line at ``t``."""
        return line_backlog(self.out_free, t, self.byte_time)

    def out_space(self, t: float) -> int:
        """Free room in the serial output buffer at ``t`` (a ring buffer: one slot stays empty)."""
        return self.p.tx_buf_size - 1 - self.out_used(t)

    def has_work(self) -> bool:
        """Whether this radio has anything to send or report (else its windows are all idle)."""
        return bool(self.rx_buf or self.wire or self.remote_cmd is not None or self.injected
                    or (self.framer.seen_mavlink and self.framing and not self.at.mode_active))

    def noise_sample(self) -> None:
        """One idle reading into ``average_noise`` (at each transmit opportunity)."""
        self.average_noise = (next(self.noise_reads) + 3 * self.average_noise) // 4

    def set_idle(self, interference_mw: float) -> None:
        """Interference here changed: new idle level (and noise readings at that level)."""
        self.interference_mw = interference_mw
        self.idle_raw = raw(self.noise_mw + interference_mw)
        self.rxc = None
        jitter = self.p.noise_jitter_raw
        if jitter <= 0.0:
            self.noise_reads = repeat(clip_raw(self.idle_raw))
        elif self.noise_reads is None:
            # Each reading uses the idle level when it is read, so a new level (a shared band
            # changes it at every channel step) keeps the normal draws: no batch is discarded,
            # and a negligible interferer leaves the readings as they were.
            draw = self.noise_rng.standard_normal

            def readings() -> Iterator[int]:
                while True:
                    for z in draw(BATCH).tolist():
                        # clip_raw inlined: a reading per transmit opportunity, idle ones too
                        v = math.floor(self.idle_raw + jitter * z + 0.5)
                        yield 0 if v < 0 else (SIK_RAW_MAX if v > SIK_RAW_MAX else v)

            self.noise_reads = readings()
