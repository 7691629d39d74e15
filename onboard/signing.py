"""MAVLink 2 message signing for the swarm's links: keys, policy, per-link counters.

Every agent <-> agent (radio) and ground station <-> agent link is signed with the swarm's
32-byte secret key (MAVLink 2 signing: a 6-byte SHA-256 signature over the frame, a 48-bit
timestamp in 10 us units since 2015-01-01 and a link id per link). pymavlink checks the
signature and rejects replays (a timestamp not newer than the last one seen on the same
(link id, system, component) stream, or a new stream more than a minute behind our clock).

On a radio port the only frames accepted unsigned are the radio's own reports: ``RADIO_STATUS``
(109) and its legacy twin ``RADIO`` (166), from the radio's ids 51/68 -- SiK firmware cannot
sign. Everything else unsigned is rejected, counted and logged.

Key files (``onboard.keyfile``) hold the 32 raw key bytes; this module does no I/O.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

KEY_LEN = 32
#: MAVLink signing epoch: 2015-01-01 00:00:00 UTC, in Unix seconds.
SIGNING_EPOCH_UNIX = 1_420_070_400
#: SiK's report source ids and messages, the only unsigned traffic a radio port accepts.
RADIO_SOURCE = (51, 68)
RADIO_REPORT_IDS = frozenset({109, 166})


class SigningKeyError(ValueError):
    """A key file that cannot be used (missing, wrong size, readable by others)."""


def passphrase_key(passphrase: str) -> bytes:
    """The key of a passphrase: SHA-256 of its ASCII bytes, as MAVProxy's ``signing`` module
    and Mission Planner derive it, so the same passphrase gives those tools the swarm's key."""
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SigningKeyError("a signing passphrase must be ASCII (as MAVProxy takes it)") from None
    if not raw:
        raise SigningKeyError("empty passphrase")
    return hashlib.sha256(raw).digest()


def generate_passphrase() -> str:
    """A fresh random passphrase with 192 bits of entropy (the operating system's CSPRNG)."""
    return secrets.token_urlsafe(24)


def fingerprint(key: bytes) -> str:
    """A short public name for a key (first 8 bytes of its SHA-256), safe to print and log."""
    return hashlib.sha256(key).hexdigest()[:16]


def timestamp(unix_s: float) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a Unix time."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX) * 100_000))


@dataclass(frozen=True)
class Signing:
    """How one port signs and what it accepts unsigned.

    ``link_id`` goes into every signature this port sends (one id per link, so replay
    protection is kept per link); ``unsigned_ok`` lists (message id, system, component) that
    may arrive unsigned -- the radio's reports on a radio port, nothing elsewhere.
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    unsigned_ok: frozenset[tuple[int, int, int]] = frozenset()

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"a signing key is {KEY_LEN} bytes, not {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"link id {self.link_id} is not a byte")

    @classmethod
    def radio_port(cls, key: bytes, link_id: int) -> Signing:
        """A radio port: signed traffic, plus the radio's own unsigned reports."""
        return cls(key, link_id, frozenset((m, *RADIO_SOURCE) for m in RADIO_REPORT_IDS))


@dataclass
class SigningCounters:
    """Frames per link by what signing made of them."""

    signed_ok: int = 0          # signature valid, timestamp new
    unsigned_ok: int = 0        # accepted unsigned (the radio's reports)
    unsigned_rejected: int = 0  # unsigned and not allowed
    bad_signature: int = 0      # signature wrong, or a replayed / stale timestamp


def apply_signing(mav: Any, s: Signing, unix_now: float) -> None:
    """Set up a pymavlink ``MAVLink`` object to sign with ``s`` and check what it receives.

    pymavlink checks signatures and timestamps; the unsigned frames it may take are the
    ``unsigned_ok`` message ids (the caller checks their source before handing them over).
    pymavlink records a stream's timestamp before it checks the signature, so one forged frame
    with a far-future timestamp would make every genuine frame after it look replayed: here a
    failed check leaves the stream's timestamp as it was.
    """
    ids = frozenset(m for m, _, _ in s.unsigned_ok)
    sg = mav.signing
    sg.secret_key = s.key
    sg.link_id = s.link_id
    sg.sign_outgoing = True
    sg.allow_unsigned_callback = lambda _mav, msgid: msgid in ids
    sg.timestamp = max(sg.timestamp, timestamp(unix_now))
    check = mav.check_signature

    def check_keeping_stream(msgbuf: bytearray, system: int, component: int) -> bool:
        stream = (msgbuf[-13], system, component)
        before = sg.stream_timestamps.get(stream)
        ok = check(msgbuf, system, component)
        if not ok:
            if before is None:
                sg.stream_timestamps.pop(stream, None)
            else:
                sg.stream_timestamps[stream] = before
        return bool(ok)

    # pymavlink calls self.check_signature: an instance attribute takes its place
    mav.check_signature = check_keeping_stream
