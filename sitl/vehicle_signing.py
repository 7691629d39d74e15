"""MAVLink 2 signing on the simulated ArduCopter, as ArduPilot does it.

What ArduPilot does, read in its sources (``libraries/GCS_MAVLink/GCS_Signing.cpp``,
``GCS_Common.cpp``, ``libraries/AP_RTC/AP_RTC.cpp``), in the MAVLink C library it builds on
(``mavlink_helpers.h``) and on ArduPilot's wiki page "MAVLink2 Signing":

* **Setting the key.**  ``GCS_MAVLINK::handle_setup_signing`` takes a ``SETUP_SIGNING``
  (32-byte key, initial timestamp) addressed to the vehicle, writes it to storage (the
  ``SigningKey`` record: magic, timestamp, key) and loads it on every link at once.  It refuses
  while armed ("ERROR: Won't setup signing when armed", sent on the link it came in on).  The
  message is an ordinary one for the link's parser, so once a key is set it is taken only where
  unsigned frames are (below) or when signed with the current key: an unsigned ``SETUP_SIGNING``
  on a radio port is dropped, on SERIAL0 it replaces the key.
* **Turning it off.**  ``GCS_MAVLINK::load_signing_key``: a stored key that is all zero *with*
  a zero timestamp removes signing from every link (an all-zero key with a non-zero timestamp is
  a key like any other).  A link whose ``MAVn_OPTIONS`` has bit 0 (``MAVLINK2_SIGNING_DISABLED``)
  skips the load altogether and keeps what it had: at boot, no signing; the option is read only
  when a key is loaded (at boot and at each ``SETUP_SIGNING``).
* **Which links, what passes unsigned.**  Every MAVLink channel is signed, each with its own
  signing state: link id = channel number (SERIAL0 is channel 0), its own timestamp.  The table
  of streams seen (link id, system, component -> last timestamp) is one for all channels, so a
  frame cannot be replayed on another link.  ``accept_unsigned_callback`` (``GCS_Signing.cpp``)
  is asked about every frame that is unsigned *or badly signed*: it says yes to anything on
  channel 0 (assumed to be USB, a secure link: "USB connections are unaffected", in the wiki's
  words), and to ``RADIO_STATUS`` and ``RADIO`` from anyone on any link (SiK radios cannot
  sign).  Everything else unsigned, wrongly signed, replayed or too old is dropped by the parser
  without an answer.  Telemetry goes out (signed) whatever a receiver holds.
* **Checking a signature** (``mavlink_signature_check``): the signature first, then the
  timestamp: a known stream must move forward; a new one is taken only if its timestamp is at
  most one minute behind the channel's own, and only while the stream table has room
  (``MAVLINK_MAX_SIGNING_STREAMS``, 16 by the C library's default: a full table refuses every
  new stream, it never forgets one).  A good frame moves the channel's timestamp up to its own.
* **Signing what it sends** (``mavlink_sign_packet``): the channel's link id and timestamp,
  then the timestamp goes up by one (10 us) per frame.
* **Timestamps and persistence.**  Loading a key sets each channel's timestamp to the stored
  one plus one minute (``load_signing_key``; with the save every 30 s this covers what a reboot
  lost).  ``GCS_MAVLINK::update_signing_timestamp`` raises every signed channel to the real time
  (whole seconds since 2015-01-01) whenever the clock is set: ``AP_RTC::set_utc_usec``, which
  the GPS calls with a 3D fix, accepts times after 2022-01-01 and, once armed, no further times
  from the same source, so the timestamp follows GPS time while disarmed.  Every such update
  also saves the timestamp, and ``save_signing_timestamp`` otherwise stores the largest
  channel timestamp at most every 30 s of boot time, when a HEARTBEAT is sent.

Here: :class:`VehicleSigning` keeps the stored record (:attr:`VehicleSigning.stored`, what a
reboot would read back: give it to a new vehicle's ``VehicleConfig.signing_key`` /
``signing_timestamp``) and each port's pymavlink state (``onboard.signing.apply_signing``, so a
forged timestamp cannot move a stream, as in the C library where the signature is checked
first).  Received bytes go through the port's ``onboard.mavio.Framer``: only whole frames with a
valid checksum are judged, so noise never costs a signed frame.  Per port,
:attr:`VehicleSigning.counters` count what signing made of each whole frame
(``onboard.signing.SigningCounters``; ``unsigned_ok`` counts the frames taken without a valid
signature: the radio's reports, anything on SERIAL0); the vehicle's ``stats`` hold the totals.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import BAD_LOG_INTERVAL_S, NOT_A_FRAME, Framer, frame_header
from onboard.signing import (
    KEY_LEN,
    SIGNING_EPOCH_UNIX,
    Signing,
    SigningCounters,
    SigningKeyError,
    apply_signing,
)

M = mavlink2
log = logging.getLogger(__name__)

#: Taken unsigned (or badly signed) on every link: the SiK radio's reports.
ACCEPT_UNSIGNED = frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_RADIO})
#: The channel that takes anything (ArduPilot's channel 0: USB on a flight controller).
SECURE_PORT = 0
#: Streams the shared table holds (the C library's MAVLINK_MAX_SIGNING_STREAMS).
MAX_STREAMS = 16
#: What a load adds to the stored timestamp: one minute in 10 us units.
LOAD_MARGIN = 60 * 100_000
#: Seconds of boot time between periodic saves of the timestamp.
SAVE_INTERVAL_S = 30.0
#: AP_RTC takes no time older than 2022-01-01 (Unix seconds).
OLDEST_RTC_UNIX = 1_640_995_200
#: MAVn_OPTIONS bit that keeps a link out of signing.
OPTION_SIGNING_DISABLED = 1
_SIG_LEN = M.MAVLINK_SIGNATURE_BLOCK_LEN
_COUNTS = ("signed_ok", "unsigned_ok", "unsigned_rejected", "bad_signature")
#: Keys of the vehicle's stats that hold the totals of :attr:`VehicleSigning.counters`.
STATS_KEYS = {"signed_ok": "signed_ok", "unsigned_ok": "unsigned_ok",
              "unsigned_rejected": "unsigned_refused", "bad_signature": "bad_signature"}


@dataclass(frozen=True)
class StoredKey:
    """ArduPilot's stored ``SigningKey`` record: the key and the last saved timestamp."""

    key: bytes = field(repr=False)
    timestamp: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"a signing key is {KEY_LEN} bytes, not {len(self.key)}")
        if not 0 <= self.timestamp < 1 << 64:
            raise ValueError(f"signing timestamp {self.timestamp} is not a uint64")

    @property
    def disables(self) -> bool:
        """All-zero key and zero timestamp: signing off on every link."""
        return self.timestamp == 0 and not any(self.key)


def _accept_anything(_mav: Any, _msgid: int) -> bool:
    return True


def _accept_radio(_mav: Any, msgid: int) -> bool:
    return msgid in ACCEPT_UNSIGNED


class VehicleSigning:
    """Signing state of one vehicle: the stored key, each port's signing, the shared streams.

    ``mavs`` are the ports' pymavlink objects (they sign what the vehicle packs once a key is
    loaded); ``option_disabled(port)`` says whether the port's ``MAVn_OPTIONS`` keeps it out of
    signing; ``stats`` is the vehicle's counter dict, which gets the totals.
    """

    def __init__(self, mavs: list[Any], stored: StoredKey | None,
                 option_disabled: Callable[[int], bool],
                 stats: MutableMapping[str, int]) -> None:
        self._mavs = mavs
        self._option_disabled = option_disabled
        self._stats = stats
        for k in STATS_KEYS.values():
            stats.setdefault(k, 0)
        self.stored = stored
        #: (link id, system, component) -> last timestamp, one table for every port.
        self.streams: dict[tuple[int, int, int], int] = {}
        self.counters = [SigningCounters() for _ in mavs]
        self.active = [False] * len(mavs)
        #: Some port signs (kept with ``active``: the vehicle asks on every poll).
        self.enabled = False
        self._prepared = [False] * len(mavs)
        self._last_save_s = 0.0
        self._logged, self._log_t = 0, -math.inf
        self.load()

    # ---- key handling
    def load(self) -> None:
        """``load_signing_key`` on every port: the stored key, or signing off."""
        s = self.stored
        if s is None:
            return
        for port, mav in enumerate(self._mavs):
            if self._option_disabled(port):
                continue        # the port keeps what it had
            sg = mav.signing
            if s.disables:
                sg.secret_key, sg.sign_outgoing, sg.allow_unsigned_callback = None, False, None
                self.active[port] = False
                continue
            if not self._prepared[port]:
                self._prepare(port, mav, s.key)
            sg.secret_key, sg.link_id, sg.sign_outgoing = s.key, port, True
            # set, not raised: ArduPilot's load can move a timestamp back
            sg.timestamp = s.timestamp + LOAD_MARGIN
            sg.allow_unsigned_callback = _accept_anything if port == SECURE_PORT else _accept_radio
            self.active[port] = True
        self.enabled = any(self.active)

    def _prepare(self, port: int, mav: Any, key: bytes) -> None:
        # once per port: apply_signing wraps the signature check (a failed check leaves the
        # stream as it was); the stream table is the vehicle's, bounded as the C library's
        apply_signing(mav, Signing(key, port), 0.0)
        mav.signing.stream_timestamps = self.streams
        check = mav.check_signature
        streams = self.streams

        def bounded(msgbuf: bytearray, system: int, component: int) -> bool:
            if len(streams) >= MAX_STREAMS and (msgbuf[-_SIG_LEN], system, component) \
                    not in streams:
                return False
            return bool(check(msgbuf, system, component))

        mav.check_signature = bounded
        self._prepared[port] = True

    def setup(self, key: bytes, initial_timestamp: int) -> None:
        """``handle_setup_signing`` once allowed: store the key and load it everywhere."""
        self.stored = StoredKey(bytes(key), initial_timestamp)
        self.load()

    def timestamp(self, port: int) -> int:
        """The port's next outgoing signature timestamp (0 when the port does not sign)."""
        return int(self._mavs[port].signing.timestamp) if self.active[port] else 0

    # ---- timestamps
    def clock_set(self, unix_s: float, boot_s: float) -> None:
        """The real-time clock set to ``unix_s`` (``update_signing_timestamp`` via AP_RTC),
        then a forced save.  ``boot_s`` is the time since boot."""
        if not self.enabled or unix_s < OLDEST_RTC_UNIX:
            return
        ts = (int(unix_s) - SIGNING_EPOCH_UNIX) * 100_000    # whole seconds, as ArduPilot
        for port, mav in enumerate(self._mavs):
            if self.active[port] and mav.signing.timestamp < ts:
                mav.signing.timestamp = ts
        self.save(boot_s, force=True)

    def save(self, boot_s: float, force: bool = False) -> None:
        """``save_signing_timestamp``: store the largest port timestamp, at most every 30 s
        unless forced."""
        if not force and boot_s - self._last_save_s < SAVE_INTERVAL_S:
            return
        self._last_save_s = boot_s
        s = self.stored
        if s is None:
            return
        top = max((self.timestamp(p) for p in range(len(self._mavs)) if self.active[p]),
                  default=0)
        if top > s.timestamp:
            self.stored = StoredKey(s.key, top)

    # ---- receiving
    def feed(self, port: int, framer: Framer, data: bytes) -> list[Any]:
        """Received bytes on a signed port: every whole frame judged as ArduPilot's parser
        judges it; the messages taken, in order."""
        mav = self._mavs[port]
        sg = mav.signing
        c = self.counters[port]
        stats = self._stats
        out: list[Any] = []

        def judge(frame: bytes) -> int:
            signed = frame_header(frame)[4]
            good = sg.goodsig_count
            try:
                m = mav.decode(bytearray(frame))
            except M.MAVError as e:
                text = str(e.message)
                if text.startswith("Invalid signature"):     # the checksum held
                    if signed:
                        c.bad_signature += 1
                        stats["bad_signature"] += 1
                        # its signature may be the start of the next frame: rescan it
                        return len(frame) - _SIG_LEN
                    c.unsigned_rejected += 1
                    stats["unsigned_refused"] += 1
                    return len(frame)
                if "CRC" in text:
                    return NOT_A_FRAME
                framer.undecodable += 1
                return len(frame)
            if signed and sg.goodsig_count > good:
                c.signed_ok += 1
                stats["signed_ok"] += 1
            else:
                c.unsigned_ok += 1
                stats["unsigned_ok"] += 1
            out.append(m)
            return len(frame)

        framer.feed(data, judge)
        return out

    @property
    def refused(self) -> int:
        """Frames refused by signing on every port."""
        return sum(c.unsigned_rejected + c.bad_signature for c in self.counters)

    def log_refusals(self, sysid: int, now: float) -> None:
        """At most one warning per BAD_LOG_INTERVAL_S about frames refused by signing."""
        refused = self.refused
        if refused > self._logged and now - self._log_t >= BAD_LOG_INTERVAL_S:
            log.warning("vehicle %d: %d frames refused by signing since the last report "
                        "(%d unsigned, %d bad, replayed or stale signatures in all)", sysid,
                        refused - self._logged, self._stats["unsigned_refused"],
                        self._stats["bad_signature"])
            self._logged, self._log_t = refused, now

    def counts(self, port: int) -> dict[str, int]:
        """The port's counters as a dict."""
        c = self.counters[port]
        return {k: getattr(c, k) for k in _COUNTS}
