"""Setting a SiK radio's transmit power from the companion computer (sans-IO).

SiK takes ``TXPOWER`` (register S4, dBm) in AT command mode, and applies it at once (SiK
``radio.c``; no ``AT&W`` or reboot needed): one second of silence on the serial line, ``+++``,
another second of silence, the radio answers ``OK``; then ``ATS4=<dBm>`` (answered ``OK``, or
``ERROR`` for a value the register refuses) and ``ATO`` back to data mode.  While the radio is
in AT mode it neither sends nor delivers air data, so the link is silent for about 2.5 s: the
agent changes a power only when the plan needs it (:func:`worth_changing`).

``PowerChange`` is one such exchange on one radio port.  Its owner stops writing MAVLink to
the port while :attr:`PowerChange.holds_port` is true, hands it every byte the port receives
meanwhile (``feed``: the radio's replies, and air data that was already on its way) and
writes what :meth:`PowerChange.poll` returns.  A reply that does not come within
``reply_timeout_s`` ends the exchange as failed (``ATO`` is sent anyway, in case the radio did
enter AT mode); the owner may try again later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: SiK's guard time before and after ``+++`` (at.c), plus a margin for the serial driver.
GUARD_S = 1.1
#: Replies (``OK``) come within a few byte times; this is generous.
REPLY_TIMEOUT_S = 1.5
#: Keep the line quiet this long after ``ATO`` before MAVLink starts again.
AFTER_ATO_S = 0.1


def worth_changing(current_dbm: float | None, planned_dbm: float,
                   lower_hysteresis_db: float = 6.0) -> bool:
    """Raise at once when the plan needs more power; lower only by ``lower_hysteresis_db`` or
    more, since each change silences the link for seconds (a level above the plan's never
    costs capacity without interference, only battery)."""
    if current_dbm is None:
        return True
    return planned_dbm > current_dbm or current_dbm - planned_dbm >= lower_hysteresis_db


@dataclass
class PowerChange:
    """``+++`` / ``ATS4=<level>`` / ``ATO`` on one radio port (see the module docstring)."""

    level_dbm: int
    start_t: float
    reply_timeout_s: float = REPLY_TIMEOUT_S
    state: str = "guard1"          # guard1, guard2, ats4, ato, done
    ok: bool | None = None         # set when done: True if the radio took the level
    error: str = ""

    def __post_init__(self) -> None:
        self._rx = bytearray()
        self._t = self.start_t + GUARD_S   # when the current step is due / times out
        self._done_t = math.inf

    @property
    def holds_port(self) -> bool:
        """The port is the exchange's: no MAVLink is written to it."""
        return self.state != "done"

    def deadline(self) -> float:
        """Next time :meth:`poll` has something to do."""
        return self._t if self.state != "done" else math.inf

    def feed(self, data: bytes) -> None:
        """Bytes received on the port while the exchange holds it."""
        self._rx += data
        if len(self._rx) > 4096:   # air data still arriving: only the tail can hold a reply
            del self._rx[:-256]

    def _got(self, word: bytes) -> bool:
        i = self._rx.find(word)
        if i < 0:
            return False
        del self._rx[:i + len(word)]
        return True

    def poll(self, now: float) -> bytes:
        """Bytes to write to the radio now (possibly none)."""
        if self.state == "guard1":
            if now < self._t:
                return b""
            self._rx.clear()
            self.state = "guard2"
            self._t = now + GUARD_S + self.reply_timeout_s
            return b"+++"
        if self.state == "guard2":
            if self._got(b"OK"):
                self.state = "ats4"
                self._t = now + self.reply_timeout_s
                return f"ATS4={self.level_dbm}\r".encode()
            if now >= self._t:
                return self._finish(now, False, "no OK after +++", send_ato=True)
            return b""
        if self.state == "ats4":
            if self._got(b"ERROR"):
                return self._finish(now, False, "ATS4 refused", send_ato=True)
            if self._got(b"OK"):
                return self._finish(now, True, "", send_ato=True)
            if now >= self._t:
                return self._finish(now, False, "no OK after ATS4", send_ato=True)
            return b""
        if self.state == "ato":
            if now >= self._t:
                self.state = "done"
            return b""
        return b""

    def _finish(self, now: float, ok: bool, error: str, send_ato: bool) -> bytes:
        self.ok, self.error = ok, error
        self.state = "ato"
        self._t = now + AFTER_ATO_S
        return b"ATO\r" if send_ato else b""
