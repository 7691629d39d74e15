"""The TDM air schedule of a SiK pair: window timing, transmit opportunities, packets on the air.

Follows ArduPilot/SiK ``Firmware/radio/tdm.c`` (``tdm_init``, ``tdm_serial_loop``,
``link_update``) and ``packet.c`` (injected packets):

* TDM: the two radios alternate transmit windows of ``tx_window_width`` ticks (16 us) separated
  by ``silence_period``; with the defaults (64 kbps, no ECC) 7086 ticks (113 ms) and 260 ticks,
  one round 235 ms.  Timing per byte ``ticks_per_byte = (8 + 8e6/(air_rate*1000))/16 + 1``, per
  packet ``packet_latency``; each packet occupies ``packet_latency + (len + 4) * ticks_per_byte``
  (the firmware's flight time estimate) and arrives at its end.  Payloads are at most
  ``MAX_PACKET_LENGTH - 4`` = 248 bytes (116 with ECC, which also doubles the time per byte).  A
  radio with nothing to send in its window sends its 4-byte statistics packet (when due, every
  0.52 s) and then a zero-length packet that yields the rest of the window; if the other radio
  decodes it, that one may send in the rest of the window (``bonus_transmit``).  The pair is
  assumed synchronised at all times: its own frequency hopping (50 channels) changes nothing for
  one pair and is not modelled here; what hopping does between pairs on one band (collisions
  with probability ``1 / num_channels``) is the caller's, as interference given to
  ``SikLink.set_channel`` (the fast simulator's ``sitl.shared_band``).  Listen-before-talk and
  duty-cycle limits (defaults off) are not modelled, nor is lock loss and re-scanning after long
  outages.
* Cost: a window whose owner has nothing to send (statistics packet when due, yield, the far
  radio's bonus opportunity) runs in one piece, with the same draws in the same order as stepping
  it, so an idle link costs a few microseconds per window; the stepper handles windows with data,
  commands or reports, and those with a link update inside.

:class:`TdmSchedule` is a part of ``radio_sim.sik.SikLink``: its methods run on the link's state
(the radios, the step queue, the window and link-update clocks), annotated below; what a packet
does at a serial port is ``radio_sim.sik_serial``'s (``_ingest``, ``_report``, ``_serial_out``,
``_handle_at_command``).
"""

from __future__ import annotations

from collections import deque

from .sik_params import (
    MAX_PACKET_LENGTH,
    PACKET_OVERHEAD,
    PREAMBLE_LENGTH,
    TICK_S,
    TRAILER_LEN,
    SikParams,
)
from .sik_phy import Receiver
from .sik_radio import Radio

#: tdm.c: link_update() runs every 32768 ticks.
LINK_UPDATE_S = 32768 * TICK_S
#: tdm.c: the regulatory 0.4 s cap on a window with frequency hopping.
REGULATORY_MAX_WINDOW = (1_000_000 // 16) * 4 // 10
#: packet.c: injected packets (AT replies) go out at most 32 bytes at a time.
INJECT_MAX = 32
# steps queued inside a transmit window
ST_TX, ST_RX = range(2)
# packet kinds
PK_DATA, PK_STATS, PK_YIELD, PK_CMD = range(4)


class TdmSchedule:
    """The TDM part of ``SikLink``: window timing, transmit opportunities, air packets."""

    # the link's state these methods run on (set by SikLink.__init__)
    _r: list[Radio]
    _phy: Receiver
    _q: deque[tuple]          # steps of the current window, in time order
    _inflight: int            # data/command packets on the air
    _epoch: float             # time of tick 0
    _win_idx: int             # whose window starts next, at tick _win_tick (time _win_t)
    _win_tick: int
    _win_t: float
    _link_t: list[float]      # each radio's next link update
    _quiet: bool              # True: known that neither radio has anything to send

    # ---- timing ------------------------------------------------------------------------------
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

    def _t(self, ticks: int) -> float:
        """Time of TDM tick ``ticks``."""
        return self._epoch + ticks * TICK_S

    def _next_opportunity(self, idx: int) -> float:
        """Earliest time radio ``idx`` may get a transmit opportunity."""
        for step in self._q:
            if step[1] == ST_TX:
                if step[2] == idx:
                    return step[0]
                # the other radio's next packet (a yield, at best) lands no earlier
                return self._t(step[3] + self._air_yield)
            if step[2] == idx and step[3] == PK_YIELD and not step[7]:
                return step[0]   # the bonus opportunity after the other radio's yield
        if self._win_idx == idx:
            return self._win_t
        return self._t(self._win_tick + self._air_yield)

    # ---- the schedule ------------------------------------------------------------------------
    # TDM: the next window starts; it belongs to radio _win_idx.
    def _window(self) -> None:
        idx, tick, t = self._win_idx, self._win_tick, self._win_t
        end = tick + self.tx_window_width
        nxt = end + self.silence_period
        self._win_idx, self._win_tick, self._win_t = 1 - idx, nxt, self._t(nxt)
        self._tx(t, ST_TX, idx, tick, end, False)

    def _idle_windows(self, limit: float) -> bool:
        """Run whole windows whose owner has nothing to send, and the link updates between them,
        while they end by ``limit``; returns whether it ran anything.

        Each window does what ``_tx``/``_rx`` would do step by step, in the same order and with
        the same draws (``Radio.noise_sample`` is written out here: this loop is the idle link's
        whole cost): the owner samples noise and sends its statistics packet if due (the far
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
        recv = self._phy.receive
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
                    self._q.append((t_last, ST_TX, far.idx, last, end, True))
                    break
                far.average_noise = (next(far.noise_reads) + 3 * far.average_noise) // 4
        return ran

    # TDM: one transmit opportunity of radio ``idx`` at ``tick``; the window ends at ``end``.
    def _tx(self, t: float, _step: int, idx: int, tick: int, end: int, bonus: bool) -> None:
        max_xmit = self._max_xmit(end - tick)
        if max_xmit < 0:
            return
        r = self._r[idx]
        r.noise_sample()
        kind = PK_DATA
        if r.remote_cmd is not None and max_xmit >= len(r.remote_cmd):
            payload = r.remote_cmd
            r.remote_cmd = None
            kind = PK_CMD
        elif r.injected:
            n = min(max_xmit, INJECT_MAX)
            payload, r.injected = r.injected[:n], r.injected[n:]
            kind = PK_CMD
        else:
            if r.wire:
                self._ingest(r, t)
            payload = r.framer.get_next(r.rx_buf, max_xmit, t) if r.rx_buf else b""
            if r.framer.seen_mavlink and r.framing and not r.at.mode_active:
                self._report(r, t)
        if not payload and kind == PK_DATA:
            if bonus:
                return  # nothing to send in the other radio's window
            if r.send_statistics and max_xmit >= 4:
                r.send_statistics = False
                rc = r.receive_count & 0xFFFF
                payload = bytes((r.average_rssi, r.average_noise, rc & 0xFF, rc >> 8))
                kind = PK_STATS
            else:
                kind = PK_YIELD
        arrive = tick + self.packet_latency + (len(payload) + TRAILER_LEN) * self.ticks_per_byte
        ta = self._epoch + arrive * TICK_S
        r.air_ticks += arrive - tick
        r.air_end = arrive
        r.c.packets_sent += 1
        if kind == PK_DATA:
            r.c.data_packets_sent += 1
            r.c.bytes_air_sent += len(payload)
        if kind in (PK_DATA, PK_CMD):
            self._inflight += 1
        self._q.append((ta, ST_RX, 1 - idx, kind, payload, arrive, end, bonus))
        if kind != PK_YIELD:
            self._q.append((ta, ST_TX, idx, arrive, end, bonus))

    def _rx(self, t: float, _step: int, idx: int, kind: int, payload: bytes, tick: int, end: int,
            bonus: bool) -> None:
        if kind in (PK_DATA, PK_CMD):
            self._inflight -= 1
        r = self._r[idx]
        if not self._phy.receive(r, len(payload)):
            return
        if kind == PK_DATA:
            if not r.at.mode_active:
                self._serial_out(r, t, payload)
        elif kind == PK_STATS:
            r.remote_rssi, r.remote_noise = payload[0], payload[1]
            r.receive_count -= 1
        elif kind == PK_CMD:
            self._handle_at_command(r, t, payload)
        elif not bonus:
            # the far radio yielded the rest of its window
            self._q.append((t, ST_TX, idx, tick, end, True))

    def _link_update(self, t: float, idx: int) -> None:
        """tdm.c ``link_update`` at ``t`` on radio ``idx``: lock count, averages, statistics due."""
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

