"""The serial side of a SiK pair: each radio's UART buffers, its reports, AT command mode.

Follows ArduPilot/SiK ``Firmware/radio/serial.c`` (``serial_write_buf``, ``serial_read_space``),
``mavlink.c`` (``MAVLink_report``), ``at.c`` and ``tdm.c`` (``handle_at_command``):

* Serial (serial.c): input buffer 2048 bytes, output buffer 512 bytes, both at the baud rate
  (10 bits per byte).  Air data that does not fit the output buffer is cut off (counted).
  ``txbuf`` = ``serial_read_space()`` = percent free of the input buffer, in 8-byte units.
* MAVLink framing and reports (packet.c, mavlink.c): see ``radio_sim.sik_mavlink``.
* AT command mode: see ``radio_sim.sik_at``.  While a radio is in AT mode it neither delivers
  received air data nor sends reports, and its input goes to the command parser.

:class:`SerialPorts` is a part of ``radio_sim.sik.SikLink``: its methods run on the link's
radios and input events.
"""

from __future__ import annotations

import heapq
from typing import Any

from .sik_at import AT_CMD_MAXLEN, crlf
from .sik_radio import Radio, arrived

# input events (the TDM schedule and the link updates are kept outside the heap)
EV_WIRE, EV_AT = range(2)


class SerialPorts:
    """The serial part of ``SikLink``: what each endpoint writes in and reads out, AT mode."""

    # the link's state these methods run on (set by SikLink.__init__)
    _r: list[Radio]
    _heap: list[tuple[float, int, int, Any]]   # input events: (time, seq, EV_*, data)
    _seq: int
    _due: float                  # earliest pending event of any kind
    _deadline: float | None      # cached next_deadline (None: stale)

    def _push(self, t: float, kind: int, data: Any) -> None:
        """An input event (``EV_WIRE``/``EV_AT``) at ``t``."""
        self._seq += 1
        heapq.heappush(self._heap, (t, self._seq, kind, data))
        self._deadline = None
        if t < self._due:
            self._due = t

    # ---- buffers and reports -----------------------------------------------------------------
    def _txbuf(self, r: Radio) -> int:
        """serial.c ``serial_read_space``"""
        size = r.p.rx_buf_size
        return (100 * ((size - len(r.rx_buf)) // 8)) // (size // 8)

    def _ingest(self, r: Radio, t: float) -> None:
        """Serial bytes that reached the radio by ``t`` go into its input buffer (or overflow)."""
        for data, taken, n in arrived(r.wire, t, r.byte_time):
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

    def _serial_out(self, r: Radio, t: float, data: bytes) -> int:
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

    def _report(self, r: Radio, t: float) -> None:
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

    # ---- serial input and AT mode ------------------------------------------------------------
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
            self._push(fire, EV_AT, (idx, r.at_token))
        r.wire.append([t, data, 0])

    def _at_timer(self, t: float, idx: int, token: int) -> None:
        r = self._r[idx]
        if token == r.at_token and r.at_pending is not None:
            self._enter_at(r, t)

    def _enter_at(self, r: Radio, t: float) -> None:
        r.at_pending = None
        r.at_token += 1
        r.plus.fired()
        r.at.mode_active = True
        r.at.cmd.clear()
        self._serial_out(r, t, crlf("OK\n"))

    def _at_bytes(self, r: Radio, t: float, data: bytes) -> None:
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

    def _handle_at_command(self, r: Radio, t: float, payload: bytes) -> None:
        """tdm.c ``handle_at_command``: run a remote's ``RT`` command, or print its reply."""
        if len(payload) < 2 or len(payload) > AT_CMD_MAXLEN or payload[:2] != b"RT":
            self._serial_out(r, t, payload)
            return
        reply, _ = r.at.execute("AT" + payload[2:].decode("ascii", "replace"))
        if reply:
            r.injected = crlf(reply)
