"""The one framing path (``onboard.mavio.Framer``) under noise, on every kind of port.

A MAVLink router's parser loses no good frame to line noise: a frame is judged (signed or not,
allowed or not) only once its length and checksum say it is one, and anything else makes the
parser look for the next start marker.  These properties feed valid frames with garbage between
and around them, cut into reads at random, into the agent's signed ports (plain and radio), the
ground station's signed link, and unsigned ports (what the simulated vehicle reads through), and
require every valid frame delivered, in order, once; unsigned and replayed frames between them
refused and counted, at no valid frame's cost.
"""

from __future__ import annotations

import logging
from itertools import pairwise

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import gcs_port
from onboard.agent import RADIO_PORT_FRAMING
from onboard.mavio import MAX_STREAMS, Framer, MavPort, crc_ok
from onboard.rssi import SIK_COMPID, SIK_SYSID
from onboard.signing import Signing, passphrase_key

M = mavlink2
KEY = passphrase_key("framing tests")
EPOCH = 1.75e9
LINK = 3
SENDER = 7


@pytest.fixture(autouse=True)
def _quiet():
    # thousands of examples of deliberate noise: the ports' rate-limited warnings are not news
    logging.getLogger("onboard.mavio").setLevel(logging.ERROR)
    yield
    logging.getLogger("onboard.mavio").setLevel(logging.NOTSET)


def _pos(k: int) -> object:
    """A message every kind of port decodes, numbered by ``time_boot_ms``."""
    return M.MAVLink_global_position_int_message(k, 491_000_000, -1_230_000_000, 50_000,
                                                 20_000, 0, 0, 0, 65535)


class Sender:
    """Frames from system ``SENDER``: signed with ``KEY`` and ``LINK``, or not."""

    def __init__(self, key: bytes | None = KEY, link_id: int = LINK, sysid: int = SENDER) -> None:
        self.port = MavPort(sysid, 191, signing=Signing(key, link_id) if key else None,
                            epoch_s=EPOCH)

    def frame(self, msg: object, now: float = 100.0) -> bytes:
        self.port.send(msg, now)
        return self.port.take()


def _radio_status(k: int) -> bytes:
    radio = M.MAVLink(None, srcSystem=SIK_SYSID, srcComponent=SIK_COMPID)
    return bytes(M.MAVLink_radio_status_message(100 + k % 100, 90, 100, 20, 20, 0, 0)
                 .pack(radio))


# --- receivers: (make, delivered numbers of what it returned) --------------------------------
def _signed_port() -> MavPort:
    return MavPort(1, 191, signing=Signing(KEY, LINK), epoch_s=EPOCH)


def _signed_radio_port() -> MavPort:
    return MavPort(1, 191, signing=Signing.radio_port(KEY, LINK), epoch_s=EPOCH,
                   **RADIO_PORT_FRAMING)


def _signed_gcs_link() -> MavPort:
    return gcs_port(key=KEY, link_id=LINK, epoch_s=EPOCH)


def _counts(rx: MavPort) -> tuple[int, int]:
    """(unsigned refused, bad or replayed signatures)."""
    return rx.sig.unsigned_rejected, rx.sig.bad_signature


SIGNED = {"port": _signed_port, "radio_port": _signed_radio_port, "gcs_link": _signed_gcs_link}


# --- garbage ---------------------------------------------------------------------------------
def _garbage(kind: str, data: bytes, frame: bytes) -> bytes:
    """Something that is not a whole valid frame: noise, a fake header, or a valid ``frame``
    broken (cut short anywhere, inside its signature too; one bit flipped; a wrong CRC)."""
    if kind == "noise":
        return data
    if kind == "fake_header":      # a start marker and a header that may be possible
        return bytes([0xFD if data[:1] < b"\x80" else 0xFE]) + data[1:10]
    if kind == "cut":
        return frame[:len(data) % (len(frame) - 1) + 1]
    if kind == "flip":
        b = bytearray(frame)
        at = int.from_bytes(data[:2].ljust(2, b"\0"), "little") % (len(b) - 1) + 1
        b[at] ^= 1 << (data[2] % 8 if len(data) > 2 else 0)
        return bytes(b)
    b = bytearray(frame)          # "crc": the checksum's bytes changed
    sig = 13 if frame[0] == 0xFD and frame[2] & 1 else 0
    b[-2 - sig] ^= 0x5A
    return bytes(b)


_items = st.lists(
    st.one_of(
        st.tuples(st.just("frame")),
        st.tuples(st.just("unsigned")),
        st.tuples(st.just("replay")),
        st.tuples(st.just("garbage"),
                  st.sampled_from(["noise", "fake_header", "cut", "flip", "crc"]),
                  st.binary(min_size=1, max_size=300), st.booleans()),
    ),
    min_size=1, max_size=40)


def _stream(items: list[tuple], signed: bool) -> tuple[bytes, list[int], int, int]:
    """The bytes of ``items`` and what a receiver must make of them: the numbers of the valid
    frames in order, how many unsigned and how many replayed frames it must refuse."""
    good = Sender(KEY if signed else None)
    plain = Sender(None, sysid=SENDER + 1)
    out, want, n_unsigned, n_replay, sent = bytearray(), [], 0, 0, []
    for k, item in enumerate(items):
        if item[0] == "frame":
            f = good.frame(_pos(k), 100.0 + 0.01 * k)
            sent.append(f)
            want.append(k)
        elif item[0] == "unsigned":
            f = plain.frame(_pos(k))
            if signed:
                n_unsigned += 1
            else:
                want.append(k)
        elif item[0] == "replay":
            if not (signed and sent):
                continue
            f = sent[k % len(sent)]        # an earlier frame again: its timestamp is old
            n_replay += 1
        else:
            _, kind, data, of_signed = item
            frame = (good if of_signed else plain).frame(_pos(10_000 + k))
            f = _garbage(kind, data, frame)
        out += f
    return bytes(out), want, n_unsigned, n_replay


def _feed_in_reads(rx: MavPort, data: bytes, cuts: list[int]) -> list:
    bounds = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [m for a, b in pairwise(bounds) for m in rx.feed(data[a:b], 100.0)]


def _numbers(msgs: list) -> list[int]:
    return [m.time_boot_ms for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]


@pytest.mark.parametrize("receiver", SIGNED)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_items, st.lists(st.integers(0, 10**6), max_size=12))
def test_signed_ports_keep_every_valid_frame_amid_garbage(receiver, items, cuts):
    data, want, n_unsigned, n_replay = _stream(items, signed=True)
    rx = SIGNED[receiver]()
    got = _feed_in_reads(rx, data, cuts)
    assert _numbers(got) == want                        # all, in order, none twice
    unsigned, bad_sig = _counts(rx)
    assert unsigned == n_unsigned                       # each refused and counted
    assert bad_sig >= n_replay


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_items, st.lists(st.integers(0, 10**6), max_size=12))
def test_unsigned_ports_keep_every_valid_frame_amid_garbage(items, cuts):
    data, want, _, _ = _stream(items, signed=False)
    assert _numbers(_feed_in_reads(MavPort(1, 191), data, cuts)) == want
    # the simulated vehicle's serial ports: a Framer decoding with an unsigned pymavlink
    framer, mav = Framer(), M.MAVLink(None)
    bounds = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    got = [m for a, b in pairwise(bounds) for m in framer.messages(data[a:b], mav)]
    assert _numbers(got) == want


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=700), st.integers(0, 3))
def test_a_radio_port_takes_the_radios_reports_after_any_garbage(garbage, cut):
    # SiK cannot sign: its RADIO_STATUS (51/68) is the one unsigned frame a signed radio port
    # takes, and neighbours' heartbeats are checked but not decoded.  A false header of either
    # must not swallow what follows (it did: up to 280 bytes).
    rx = _signed_radio_port()
    rx.feed(garbage[:len(garbage) - cut], 0.0)
    hb = Sender().frame(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
    got = [m for k in range(32) for m in rx.feed(_radio_status(k) + hb, 1.0)]
    assert [m.rssi for m in got if m.get_type() == "RADIO_STATUS"] == \
        [100 + k for k in range(32)]
    assert rx.ignored >= 31 and rx.sig.unsigned_ok == 32


def test_one_fake_full_length_header_costs_no_signed_frame():
    # The defect this framing path fixed: a signed port refused an "unsigned" frame on its
    # header alone and skipped the resync, so one false start byte announcing 255 bytes
    # swallowed the next 8 of 16 heartbeats.
    fake = bytes([0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0])    # HEARTBEAT's id, 255 bytes, unsigned
    tx = Sender()
    for make in (*SIGNED.values(), lambda: MavPort(1, 191)):
        rx = make()
        rx.feed(fake, 1.0)
        got = [m for _ in range(16)
               for m in rx.feed(tx.frame(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)), 1.0)]
        ignored = rx.ignored if isinstance(rx, MavPort) else 0
        assert len(got) + ignored == 16, make
        assert _counts(rx)[0] == 0                       # noise is not an unsigned frame


def test_a_signature_cut_short_does_not_swallow_the_next_frame():
    # A signed frame that lost its last bytes: its checksum holds, its "signature" is the next
    # frame's first bytes.  It is refused; the next frame is found inside it.
    tx, rx = Sender(), _signed_port()
    first = tx.frame(_pos(1))
    second = tx.frame(_pos(2))
    assert _numbers(rx.feed(first[:-5] + second, 1.0)) == [2]
    assert rx.sig.bad_signature == 1 and rx.sig.signed_ok == 1


def test_a_forged_timestamp_does_not_lock_the_real_stream_out():
    # pymavlink records a stream's timestamp before checking its signature: one forged frame
    # from the far future would make every genuine frame after it look replayed.
    tx, rx = Sender(), _signed_port()
    assert _numbers(rx.feed(tx.frame(_pos(1)), 1.0)) == [1]
    forger = Sender(passphrase_key("not the key"))
    forger.port.mav.signing.timestamp = 10**15       # far ahead of every real clock
    assert rx.feed(forger.frame(_pos(2)), 2.0) == []
    assert _numbers(rx.feed(tx.frame(_pos(3), 101.0), 3.0)) == [3]
    assert rx.sig.bad_signature == 1


@pytest.mark.parametrize("ignored", [False, True])
def test_every_wrong_crc_is_counted_and_nothing_valid_is_lost(ignored):
    # also on a port that checks but does not decode the frames' id (radio ports' heartbeats)
    port = MavPort(1, 191, ignore=(M.MAVLINK_MSG_ID_RADIO_STATUS,) if ignored else ())
    got = 0
    for k in range(300):
        rs = _radio_status(k)
        got += len(port.feed(rs, k))
        got += len(port.feed(_garbage("crc", b"", rs), k))
    assert (port.ignored if ignored else got) == 300 and port.bad >= 300


def test_a_stream_of_identical_frames_resynchronises():
    # GET_MESSAGE_INTERVAL (510 = 0x01FE) carries a 0xFE (MAVLink 1 start) byte 6 bytes before
    # its end: once a parser is out of step, pymavlink alone never catches up on a stream of
    # these, since each false frame swallows the first bytes of the next real one.
    tx = Sender(None, sysid=255)
    cmd = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 0, 0, 0, 0,
                                         0, 0, 0)
    frames = [tx.frame(cmd) for _ in range(50)]
    plain = M.MAVLink(None)
    plain.robust_parsing = True
    plain.parse_buffer(frames[0][-6:])               # out of step, as after garbage
    lost = sum(not any(m.get_type() == "COMMAND_LONG" for m in plain.parse_buffer(f) or [])
               for f in frames)
    assert lost == 50                                # pymavlink as it is: nothing gets through
    port = MavPort(1, 1)
    port.feed(frames[0][-6:], 0.0)
    assert sum(len(port.feed(f, 1.0)) for f in frames) == 50


def test_a_stream_that_always_ends_mid_frame_holds_only_the_start_of_one():
    tx = Sender(None, sysid=11)
    frames = [tx.frame(M.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3)) for _ in range(2001)]
    for rx in (MavPort(1, 191), gcs_port()):
        got = len(rx.feed(frames[0][:5], 0.0))
        most = 0
        for a, b in pairwise(frames):
            got += len(rx.feed(a[5:] + b[:5], 1.0))
            most = max(most, rx.framer.pending)
        assert got == 2000 and most == 5


def test_impossible_headers_are_noise_at_once():
    # an unknown id, a length its message cannot have, an unknown incompatibility flag: none
    # can start a frame, so the frame right behind is not held back waiting for more bytes
    hb = Sender(None).frame(M.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3))
    for head in (bytes([0xFD, 20, 0, 0, 0, 1, 1, 0xFF, 0xFF, 0xFF]),    # id 16777215
                 bytes([0xFD, 200, 0, 0, 0, 1, 1, 0, 0, 0]),            # HEARTBEAT is 9 bytes
                 bytes([0xFD, 9, 0x02, 0, 0, 1, 1, 0, 0, 0])):         # flag 0x02
        port = MavPort(1, 191)
        assert len(port.feed(head + hb, 0.0)) == 1
        # the false marker, then the run of its header's other bytes
        assert port.bad == 2 and port.framer.pending == 0
    assert crc_ok(hb) and not crc_ok(_garbage("crc", b"", hb))


def test_signing_streams_stay_bounded_for_key_holders_from_many_sources():
    link = _signed_gcs_link()
    hb = M.MAVLink_heartbeat_message(18, 8, 0, 3, 4, 3)
    for n in range(2 * MAX_STREAMS):
        tx = Sender(KEY, link_id=2 + n // 250, sysid=1 + n % 250)
        assert len(link.feed(tx.frame(hb), 100.0)) == 1
    assert len(link.mav.signing.stream_timestamps) <= MAX_STREAMS
