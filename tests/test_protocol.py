"""onboard.protocol: every custom payload round-trips through real MAVLink 2 frames."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.protocol import (
    Data,
    DataAck,
    Event,
    Floodmin,
    Plan,
    PlanAck,
    ProtocolError,
    Route,
    XHat,
    decode_tunnel,
)

M = mavlink2


def _through_frame(payload):
    mav = M.MAVLink(None, srcSystem=3, srcComponent=191)
    frame = payload.to_tunnel().pack(mav)
    rx = M.MAVLink(None)
    (msg,) = rx.parse_buffer(frame)
    assert msg.get_type() == "TUNNEL" and msg.payload_type > 32767
    return decode_tunnel(msg)


@pytest.mark.parametrize("payload", [
    Floodmin(period=7, round=2, best_id=4, sender=3, best_dist=12.5, reach=2),
    Floodmin(period=7, round=2, best_id=4, sender=3, best_dist=12.5, reach=2,
             known=frozenset({0, 3, 4, 9, 255})),
    Event(period=7, east=-30.25, north=401.5),
    XHat(period=9, id=2, east=1.0, north=2.0, east_hat=3.5, north_hat=-4.25),
    Plan(period=9, id=2, feasible=True, east=10.0, north=-5.0,
         powers_dbm=((1, 17.0), (3, 20.0))),
    Plan(period=10, id=5, feasible=False, east=0.0, north=0.0),
    PlanAck(period=9, id=2, result=0),
    Route(period=9, id=2, dest=0, hops=((1, 0.5), (3, 1.25))),
    Route(period=9, id=2, dest=0),
    Data(dest=0, source=4, hop_seq=65535, seq=2**32 - 1, created_ms=77, body=b"\x00\xff" * 50),
    Data(dest=0, source=4, hop_seq=0, seq=0, created_ms=0),
    DataAck(seqs=(0, 17, 65535)),
    DataAck(),
])
def test_payloads_round_trip(payload):
    assert _through_frame(payload) == payload


@given(st.floats(allow_nan=False, allow_infinity=False, width=32),
       st.floats(allow_nan=False, allow_infinity=False, width=32))
def test_event_round_trip_any_finite_float32(e, n):
    assert _through_frame(Event(1, e, n)) == Event(1, e, n)


@given(st.frozensets(st.integers(0, 255)))
def test_floodmin_known_ids_round_trip(known):
    fm = Floodmin(period=1, round=0, best_id=2, sender=2, best_dist=1.0, known=known)
    body = fm.pack()
    # the bitmap stops at the last id's byte
    assert len(body) == 12 + (max(known) // 8 + 1 if known else 0)
    assert _through_frame(fm) == fm


def test_floodmin_without_ids_is_the_old_layout():
    """12 bytes, as agents sent before ``known``: an empty set, so such a peer's messages
    certify by reach alone; a bitmap past id 255 is malformed."""
    import struct
    old = struct.pack("<IBBBfB", 5, 1, 2, 3, 4.0, 1)
    assert Floodmin.unpack(old) == Floodmin(5, 1, 2, 3, 4.0, 1)
    assert Floodmin(5, 1, 2, 3, 4.0, 1).pack() == old
    with pytest.raises(ProtocolError):
        Floodmin.unpack(old + bytes(33))
    with pytest.raises(ProtocolError):
        Floodmin(1, 0, 1, 1, 1.0, known=frozenset({256}))


def test_bad_payloads_are_rejected():
    with pytest.raises(ProtocolError):
        Event(1, math.nan, 0.0)
    with pytest.raises(ProtocolError):
        Floodmin(1, 0, 1, 1, -1.0)
    with pytest.raises(ProtocolError):
        Plan(1, 1, True, 0.0, 0.0, tuple((k, 1.0) for k in range(40)))
    msg = Event(1, 2.0, 3.0).to_tunnel()
    msg.payload_length = 5
    with pytest.raises(ProtocolError):
        decode_tunnel(msg)
    # A NaN smuggled into the bytes is caught on decode.
    import struct
    bad = M.MAVLink_tunnel_message(0, 0, Event.TYPE, 12,
                                   list(struct.pack("<Iff", 1, math.nan, 0.0).ljust(128, b"\0")))
    with pytest.raises(ProtocolError):
        decode_tunnel(bad)
    other = M.MAVLink_tunnel_message(0, 0, 200, 3, [1, 2, 3] + [0] * 125)
    assert decode_tunnel(other) is None


def test_data_plane_payloads_reject_what_does_not_fit():
    with pytest.raises(ProtocolError):
        Data(0, 1, 0, 0, 0, b"x" * (Data.MAX_BODY + 1))
    with pytest.raises(ProtocolError):
        DataAck(tuple(range(DataAck.MAX_SEQS + 1)))
    with pytest.raises(ProtocolError):
        DataAck((2**16,))
    with pytest.raises(ProtocolError):
        Route(1, 1, 0, ((2, -1.0),))
    with pytest.raises(ProtocolError):
        Route(1, 1, 0, ((2, math.inf),))
    with pytest.raises(ProtocolError):
        Route(1, 1, 0, tuple((k, 1.0) for k in range(30)))
    # a DATA whose length byte disagrees with the payload, a DATA_ACK cut short
    with pytest.raises(ProtocolError):
        Data.unpack(Data(0, 1, 2, 3, 4, b"abc").pack()[:-1])
    with pytest.raises(ProtocolError):
        DataAck.unpack(DataAck((1, 2)).pack()[:-1])
