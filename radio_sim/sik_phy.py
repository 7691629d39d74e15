"""Packet reception on a SiK pair: SINR, bit errors, detection, CRC or Golay repair, fading.

Follows ArduPilot/SiK ``Firmware/radio/radio.c`` (``radio_receive_packet``, the receive ISR):

* PHY and loss: per packet, SINR = S / (N + I) with S the received power (TXPOWER + gain, times a
  small-scale fading draw if ``fading_k_db`` is set), N the radio's noise floor, I the
  interference.  The bit error rate is that of non-coherent binary FSK, ``0.5 exp(-Eb/N0 / 2)``,
  with ``Eb/N0 = SINR * 10^(ebn0_offset_db/10)`` (offset 0: the noise floor is taken in the
  bit-rate bandwidth, so Eb/N0 equals the SINR; a 128-byte packet then has 50% loss near 11 dB,
  i.e. about -106 dBm with the -117 dBm floor, which is the Si1000's sensitivity class at
  64 kbps).  A packet is detected if its 32 sync and header bits are right; a detected packet
  updates the RSSI reading and, if any of its ``(1 + len + 4 + 2) * 8`` remaining bits is wrong,
  fails its CRC (``rxerrors`` += 1).  With ECC (Golay 24/12, up to 3 bit errors per 24-bit word
  corrected) a packet fails if any word has more than 3 errors (``rxerrors``) and counts as
  ``fixed`` if it needed a correction.  Undetected packets count nowhere, so ``rxerrors`` rises
  at intermediate SNR (the far end of the reference flights), not during a deep outage.  Lost
  packets are not retransmitted (OPPRESEND is 0 and removed in current firmware), bytes are never
  reordered or duplicated.
* Small-scale fading: off by default (``fading_k_db=None``: the caller's gain already includes
  whatever fading it wants, e.g. from ``radio_sim.fading``).  With ``fading_k_db`` = K each packet
  draws an independent Rician power factor (K = -inf: Rayleigh); successive packets hop
  frequency, so independence is a fair model.  The RSSI average (``radio_sim.sik_radio``) then
  averages the fades.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from itertools import chain

import numpy as np

from .sik_params import TRAILER_LEN
from .sik_radio import BATCH, Radio, clip_raw, raw

#: sync word and hardware header (NETID) bits that must be right for a packet to be seen.
DETECT_BITS = 32
# reception constants when the far radio is not heard at all / fades per packet
NO_SIGNAL = ("no signal",)
FADING = ("fading",)


def stream(draw: Callable[[int], np.ndarray]) -> Iterator[float]:
    """Endless Python floats from ``draw``, fetched ``BATCH`` at a time."""
    return chain.from_iterable(iter(lambda: draw(BATCH).tolist(), None))


class Receiver:
    """Reception of the far radio's packets at either radio of a pair.

    ``radios`` and ``gains`` (dB, [A->B, B->A], ``None``: no signal) are the link's own lists,
    read when a packet arrives; ``normal`` and ``uniform`` are the link's per-packet draws.
    """

    def __init__(self, radios: list[Radio], gains: list[float | None], normal: Iterator[float],
                 uniform: Iterator[float], ecc: bool) -> None:
        self._r = radios
        self._gain_db = gains
        self._normal = normal
        self._uniform = uniform
        self._ecc = ecc

    def _signal_mw(self, r: Radio) -> float:
        """Received power at ``r`` of the far radio, mW, before any fade."""
        return 10.0 ** ((self._r[1 - r.idx].txpower + self._gain_db[1 - r.idx]) / 10.0)

    def _reception(self, r: Radio) -> tuple:
        """Constants for receiving the far radio at ``r`` under the current channel."""
        if self._gain_db[1 - r.idx] is None:
            return NO_SIGNAL
        if r.p.fading_k_db is not None:
            return FADING
        return self._link_budget(r, self._signal_mw(r))

    def _link_budget(self, r: Radio, s_mw: float) -> tuple:
        """(bit error rate, log P(bit ok), P(detect), RSSI reading without jitter, P(word ok),
        P(word fixable)) for a received power ``s_mw``."""
        p = r.p
        n_mw = r.noise_mw + r.interference_mw
        ebn0 = s_mw / n_mw * 10.0 ** (p.ebn0_offset_db / 10.0)
        ber = 0.5 * math.exp(-0.5 * ebn0)
        reading = raw(s_mw + n_mw)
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

    def _faded_budget(self, r: Radio) -> tuple:
        """Link budget of one packet with its own Rician fade (K = ``fading_k_db``)."""
        s_mw = self._signal_mw(r)
        k_db = r.p.fading_k_db
        k = 0.0 if k_db == float("-inf") else 10.0 ** (k_db / 10.0)
        x = next(self._normal)
        y = next(self._normal)
        los = math.sqrt(k / (k + 1.0))
        sc = math.sqrt(0.5 / (k + 1.0))
        return self._link_budget(r, s_mw * ((los + sc * x) ** 2 + (sc * y) ** 2))

    def receive(self, r: Radio, length: int) -> bool:
        """radio.c ``radio_receive_packet`` for a ``length``-byte payload from the far radio:
        detection, RSSI latch, CRC (or Golay repair); True if the packet was decoded."""
        c = r.rxc
        if c is None:
            c = r.rxc = self._reception(r)
        if c is NO_SIGNAL:
            r.c.packets_lost += 1
            return False
        if c is FADING:
            c = self._faded_budget(r)
        ber, log_ok_bit, p_detect, reading, p0, p3 = c
        if ber > 0.0 and next(self._uniform) >= p_detect:
            r.c.packets_lost += 1
            return False
        # preamble seen: the RSSI register is latched
        if r.rssi_jitter > 0.0:
            reading += r.rssi_jitter * next(self._normal)
        last = r.last_rssi = clip_raw(reading)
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
