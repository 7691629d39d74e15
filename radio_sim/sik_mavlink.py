"""MAVLink-aware parts of the SiK emulation: air-packet framing, heartbeat detection, reports.

Follows ArduPilot/SiK ``Firmware/radio/packet.c`` (``packet_get_next``, ``mavlink_frame``,
``check_response``) and ``Firmware/radio/mavlink.c`` (``MAVLink_report``):

* With ``MAVLINK`` framing on, the radio cuts air packets at MAVLink frame boundaries: bytes before
  a start byte (0xFE v1, 0xFD v2) go out as they are; a frame whose header is in the buffer but
  whose body is not yet is held back until it is complete or until its serial time
  (length x byte time, ``serial_rate``) has passed; complete frames are packed whole, several per
  packet if they fit.
* A frame that looks like a HEARTBEAT (v1: length 9, msgid 0; v2: length <= 9 after MAVLink 2
  payload truncation, msgid bytes 0) sets ``seen_mavlink`` to 1 or 2; the radio then sends one
  status report back out of the same serial port, in that MAVLink version.  Detection happens when
  the frame is taken from the serial buffer into an air packet, so a backlog in the buffer delays
  reports (the reference flights show gaps of up to 10 s under heavy uplink traffic).
* The report is ``RADIO_STATUS`` (109) from system 51 ('3'), component 68 ('D'), optionally
  followed by the legacy ``RADIO`` (166) with the same fields; each frame is skipped when the serial
  output buffer lacks room for it.

Nothing here raises on arbitrary input bytes: the scanner only compares bytes and lengths.
"""

from __future__ import annotations

import re
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAVLINK10_STX = 0xFE
MAVLINK20_STX = 0xFD
#: SiK's report source ids (mavlink.c: RADIO_SOURCE_SYSTEM '3', RADIO_SOURCE_COMPONENT 'D').
RADIO_SOURCE_SYSTEM = ord("3")
RADIO_SOURCE_COMPONENT = ord("D")

_STX_RE = re.compile(b"[\xfd\xfe]")
# packet.c: frames with a length byte this large (or that could not fit max_xmit) are not framed.
_FRAME_SLACK = 8 + 4 + 13


def heartbeat_version(frame: bytes | bytearray) -> int:
    """1 or 2 if ``frame`` looks like a MAVLink 1 / 2 HEARTBEAT (packet.c ``check_response``)."""
    n = len(frame)
    if n >= 6 and frame[0] == MAVLINK10_STX and frame[1] == 9 and frame[5] == 0:
        return 1
    if (n >= 10 and frame[0] == MAVLINK20_STX and frame[1] <= 9
            and frame[7] == 0 and frame[8] == 0 and frame[9] == 0):
        return 2
    return 0


class MavlinkFramer:
    """``packet_get_next`` of packet.c: takes the next air packet's bytes from the serial buffer.

    ``serial_rate_s`` is the firmware's per-byte serial time used for the hold-back timeout
    (``65536 / (SERIAL_SPEED * 125) + 1`` ticks of 16 us); ``mav_max_xmit`` the largest packet a
    transmit window can carry.  ``seen_mavlink`` is 1/2 after a v1/v2 heartbeat went into a packet.
    """

    def __init__(self, framing: bool, mav_max_xmit: int, serial_rate_s: float) -> None:
        self.framing = framing
        self.mav_max_xmit = mav_max_xmit
        self.serial_rate = serial_rate_s
        self.mav_pkt_len = 0
        self.start = 0.0
        self.max_time = 0.0
        self.seen_mavlink = 0

    def get_next(self, buf: bytearray, max_xmit: int, now: float) -> bytes:
        """Remove and return the next packet's payload (possibly empty) from ``buf``."""
        slen = min(len(buf), max_xmit)
        if slen <= 0:
            return b""
        if not self.framing:
            return _take(buf, slen)
        if self.mav_pkt_len == 1:
            # waiting for the length byte after a bare start byte
            if slen == 1:
                if now - self.start > self.max_time:
                    self.mav_pkt_len = 0
                    return _take(buf, 1)
                return b""
            self.mav_pkt_len = 0
        if self.mav_pkt_len != 0:
            if slen < self.mav_pkt_len:
                if now - self.start > self.max_time:
                    # the rest of the frame is late: send what there is
                    self.mav_pkt_len = 0
                    return _take(buf, slen)
                return b""
            return self._frames(buf, max_xmit)
        pos = 0  # bytes before the next start byte, sent unframed
        while pos < slen:
            m = _STX_RE.search(buf, pos, slen)
            if m is None:
                pos = slen
                break
            i = m.start()
            pos = i
            remaining = slen - i
            if remaining == 1:
                if pos == 0:
                    self.mav_pkt_len = 1
                    self.start = now
                    self.max_time = self.serial_rate
                    return b""
                break
            length = buf[i + 1]
            if length >= 255 - _FRAME_SLACK or length + _FRAME_SLACK > self.mav_max_xmit:
                # too big to frame: the start byte goes out as plain data
                pos = i + 1
                continue
            n = length + 8
            if buf[i] == MAVLINK20_STX:
                n += 4
                if remaining > 2 and buf[i + 2] & 1:
                    n += 13  # signed frame
            self.mav_pkt_len = n
            if pos != 0:
                self.start = now
                self.max_time = n * self.serial_rate
                return _take(buf, pos)
            if n > remaining:
                self.start = now
                self.max_time = n * self.serial_rate
                return b""
            return self._frames(buf, max_xmit)
        return _take(buf, pos)

    def _frames(self, buf: bytearray, max_xmit: int) -> bytes:
        """``mavlink_frame``: as many complete frames from the head of ``buf`` as fit."""
        self.mav_pkt_len = 0
        slen = len(buf)
        p = 0
        while slen - p >= 8:
            c = buf[p]
            if c != MAVLINK10_STX and c != MAVLINK20_STX:
                break
            extra = 8
            if c == MAVLINK20_STX:
                extra += 4
                if buf[p + 2] & 1:
                    extra += 13
            length = buf[p + 1]
            n = length + extra
            if length >= 255 - extra or n > max_xmit - p or n > slen - p:
                break
            v = heartbeat_version(buf[p:p + 10])
            if v:
                self.seen_mavlink = v
            p += n
        return _take(buf, p)


def _take(buf: bytearray, n: int) -> bytes:
    out = bytes(buf[:n])
    del buf[:n]
    return out


class ReportBuilder:
    """Packs SiK status reports as pymavlink would (source 51/68), one sequence number per frame.

    The frames are built directly (header, payload with MAVLink 2 zero truncation, CRC-16/MCRF4XX
    with the message's CRC extra): byte for byte what ``MAVLink_radio_status_message.pack`` gives,
    at a fraction of the cost.
    """

    def __init__(self, legacy_radio: bool) -> None:
        self.legacy_radio = legacy_radio
        self.seq = 0
        msgs = [mavlink2.MAVLink_radio_status_message]
        if legacy_radio:
            msgs.append(mavlink2.MAVLink_radio_message)
        self._msgs = [(m.id, bytes((m.crc_extra,))) for m in msgs]

    def frames(self, version: int, rssi: int, remrssi: int, txbuf: int, noise: int,
               remnoise: int, rxerrors: int, fixed: int) -> list[bytes]:
        """``RADIO_STATUS`` (and ``RADIO`` if enabled) as MAVLink ``version`` (1 or 2) frames."""
        payload = _RADIO_PAYLOAD.pack(rxerrors, fixed, rssi, remrssi, txbuf, noise, remnoise)
        if version != 1:
            payload = payload.rstrip(b"\0") or payload[:1]
        n = len(payload)
        out = []
        for msgid, extra in self._msgs:
            if version == 1:
                head = bytes((n, self.seq, RADIO_SOURCE_SYSTEM, RADIO_SOURCE_COMPONENT, msgid))
                stx = _STX1
            else:
                head = bytes((n, 0, 0, self.seq, RADIO_SOURCE_SYSTEM, RADIO_SOURCE_COMPONENT,
                              msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
                stx = _STX2
            body = head + payload
            out.append(stx + body + _crc16(body + extra).to_bytes(2, "little"))
            self.seq = (self.seq + 1) % 256
        return out


#: RADIO_STATUS and RADIO share one payload layout (fields in wire order)
_RADIO_PAYLOAD = struct.Struct("<HHBBBBB")
_STX1 = bytes((MAVLINK10_STX,))
_STX2 = bytes((MAVLINK20_STX,))


def _crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX of ``data`` (MAVLink's X.25 checksum), with pymavlink's implementation."""
    return mavlink2.x25crc(data).crc
