"""MAVLink 2 signing: key files, the keygen command, and what a signed port accepts."""

from __future__ import annotations

import hashlib
import os
import stat

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard import keyfile, signing
from onboard.agent import EVENTS, Agent, AgentConfig
from onboard.geo import Geodetic, geodetic_to_ned
from onboard.mavio import MavPort
from onboard.protocol import AGENT_COMPID, Event, Floodmin
from onboard.signing import Signing, SigningCounters, SigningKeyError
from sitl.cli import main

M = mavlink2

KEY = signing.passphrase_key("correct horse battery staple")
EPOCH = 1_765_000_000.0


def _hb() -> object:
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                       0, 0, M.MAV_STATE_ACTIVE, 3)


def _tunnel(n: int) -> object:
    return M.MAVLink_tunnel_message(0, 0, 0x8D01, 4, bytes([n, 1, 2, 3]) + bytes(124))


def _frames(port: MavPort, msgs: list, now: float) -> bytes:
    for m in msgs:
        port.send(m, now)
    return port.take()


def _signed_flags(data: bytes) -> list[bool]:
    """Whether each MAVLink 2 frame in ``data`` (frames only, back to back) carries a signature,
    walked by the header's length so a missing or extra signature shows as a broken walk."""
    flags, i = [], 0
    while i < len(data):
        assert data[i] == 0xFD, f"byte {i} is not a MAVLink 2 start"
        signed = bool(data[i + 2] & 1)
        flags.append(signed)
        i += 12 + data[i + 1] + (13 if signed else 0)
    assert i == len(data)
    return flags


def test_key_files_are_private_and_checked(tmp_path):
    p = keyfile.write_key(tmp_path / "k", KEY)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert keyfile.load_key(p) == KEY
    with pytest.raises(SigningKeyError, match="exists"):
        keyfile.write_key(p, KEY)
    os.chmod(p, 0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        keyfile.load_key(p)
    short = tmp_path / "short"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="31 bytes"):
        keyfile.load_key(short)
    with pytest.raises(SigningKeyError, match=r"(?i)no such file"):
        keyfile.load_key(tmp_path / "missing")
    # The passphrase derivation is MAVProxy's: SHA-256 of the ASCII passphrase.
    assert hashlib.sha256(b"correct horse battery staple").digest() == KEY
    with pytest.raises(SigningKeyError):
        signing.passphrase_key("")


def test_keygen_command(tmp_path, capsys, monkeypatch):
    out = tmp_path / "swarm.key"
    assert main(["keygen", str(out)]) == 0
    text = capsys.readouterr().out
    key = keyfile.load_key(out)
    assert stat.S_IMODE(out.stat().st_mode) == 0o600 and len(key) == 32
    phrase = text.split("passphrase (shown once; it is the key): ")[1].split()[0]
    assert signing.passphrase_key(phrase) == key
    assert signing.fingerprint(key) in text and "key_file" in text
    assert main(["keygen", str(out)]) == 2                     # never overwrites silently
    assert "exists" in capsys.readouterr().err
    assert main(["keygen", "--fingerprint", str(out)]) == 0
    assert capsys.readouterr().out.strip() == signing.fingerprint(key)
    import io
    monkeypatch.setattr("sys.stdin", io.StringIO("hello\n"))
    assert main(["keygen", "--passphrase-stdin", "--force", str(out)]) == 0
    assert keyfile.load_key(out) == hashlib.sha256(b"hello").digest()
    assert "hello" not in capsys.readouterr().out               # a given passphrase is not echoed


def _pair(radio: bool = False) -> tuple[MavPort, MavPort]:
    tx = MavPort(2, 191, signing=Signing(KEY, 1), epoch_s=EPOCH)
    rx_sig = Signing.radio_port(KEY, 3) if radio else Signing(KEY, 3)
    return tx, MavPort(1, 191, signing=rx_sig, epoch_s=EPOCH)


def test_signed_traffic_flows_and_everything_else_is_rejected():
    tx, rx = _pair()
    data = _frames(tx, [_hb(), _tunnel(1), _tunnel(2)], 10.0)
    assert _signed_flags(data) == [True, True, True]
    got = rx.feed(data, 10.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "TUNNEL", "TUNNEL"]
    assert [m.payload[0] for m in got[1:]] == [1, 2]
    assert rx.sig == SigningCounters(signed_ok=3)

    # Unsigned, from anyone (the signed sender's own ids, or a stranger's): rejected and counted,
    # nothing decoded.
    for src in ((2, 191), (77, 1)):
        plain = _frames(MavPort(*src), [_tunnel(3), _hb()], 11.0)
        assert _signed_flags(plain) == [False, False]
        assert rx.feed(plain, 11.0) == []
    assert rx.sig == SigningCounters(signed_ok=3, unsigned_rejected=4)

    # Signed with another key: rejected, as a bad signature.
    other = MavPort(2, 191, signing=Signing(signing.passphrase_key("wrong"), 1), epoch_s=EPOCH)
    assert rx.feed(_frames(other, [_tunnel(4)], 12.0), 12.0) == []
    assert rx.sig == SigningCounters(signed_ok=3, unsigned_rejected=4, bad_signature=1)

    # A replay of frames already seen (same link id, system, component; old timestamps).
    assert rx.feed(data, 13.0) == []
    assert rx.sig == SigningCounters(signed_ok=3, unsigned_rejected=4, bad_signature=1 + 3)

    # Valid traffic still flows after all that.
    got = rx.feed(_frames(tx, [_tunnel(5)], 14.0), 14.0)
    assert len(got) == 1 and got[0].payload[0] == 5
    assert rx.sig == SigningCounters(signed_ok=4, unsigned_rejected=4, bad_signature=4)


def test_stale_new_stream_is_rejected():
    _, rx = _pair()
    # a current frame on another stream, fed at 500 s: the receiver's clock is EPOCH + 500 s
    got = rx.feed(_frames(MavPort(9, 1, signing=Signing(KEY, 0), epoch_s=EPOCH), [_hb()], 500.0),
                  500.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT"] and rx.sig == SigningCounters(signed_ok=1)
    late = MavPort(2, 191, signing=Signing(KEY, 7), epoch_s=EPOCH)
    # a stream never seen, stamped 100 s behind the receiver's clock: a recorded one replayed
    assert rx.feed(_frames(late, [_tunnel(1)], 400.0), 500.0) == []
    assert rx.sig == SigningCounters(signed_ok=1, bad_signature=1)
    # ... while one within the minute pymavlink allows is taken (same key and stream: only the
    # timestamp differed)
    got = rx.feed(_frames(late, [_tunnel(2)], 470.0), 500.0)
    assert len(got) == 1 and got[0].payload[0] == 2
    assert rx.sig == SigningCounters(signed_ok=2, bad_signature=1)


def _report(src: tuple[int, int], legacy: bool = False) -> bytes:
    radio = MavPort(*src)
    cls = M.MAVLink_radio_message if legacy else M.MAVLink_radio_status_message
    return _frames(radio, [cls(180, 170, 100, 40, 38, 0, 0)], 1.0)


def test_radio_port_takes_only_the_radios_own_unsigned_reports():
    _, rx = _pair(radio=True)
    got = rx.feed(_report((51, 68)) + _report((51, 68), legacy=True), 1.0)
    assert [m.get_type() for m in got] == ["RADIO_STATUS", "RADIO"]
    assert rx.sig == SigningCounters(unsigned_ok=2)
    # spoofed reports (wrong system, wrong component), and the radio's ids on anything but
    # a report: refused
    assert rx.feed(_report((5, 68)) + _report((51, 1)), 1.0) == []
    assert rx.feed(_frames(MavPort(51, 68), [_tunnel(1)], 1.0), 1.0) == []
    assert rx.sig == SigningCounters(unsigned_ok=2, unsigned_rejected=3)
    _, plain_rx = _pair(radio=False)
    assert plain_rx.feed(_report((51, 68)), 1.0) == []      # not a radio port: no exceptions
    assert plain_rx.sig == SigningCounters(unsigned_rejected=1)


def test_signing_rejects_bad_link_ids_and_keys():
    for link_id in (256, -1):
        with pytest.raises(ValueError, match="not a byte"):
            Signing(KEY, link_id)
    assert Signing(KEY, 255).link_id == 255 and Signing(KEY, 0).link_id == 0
    with pytest.raises(SigningKeyError, match="not 5"):
        Signing(b"short", 1)


def _signed_agent() -> Agent:
    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r2": 2},
                      signing_key=KEY)
    return Agent(cfg, epoch_s=EPOCH)


def test_agent_takes_floodmin_and_events_only_signed():
    a = _signed_agent()
    fm = Floodmin(period=0, round=0, best_id=2, sender=2, best_dist=12.5).to_tunnel()
    forged = MavPort(2, AGENT_COMPID)
    a.deliver("r2", _frames(forged, [fm], 5.0), 5.0)
    assert a.flood.messages == {} and a.ports["r2"].sig.unsigned_rejected == 1
    ev = Event(period=3, east=10.0, north=20.0).to_tunnel()
    a.deliver(EVENTS, _frames(MavPort(250, 190), [ev], 5.0), 5.0)
    assert 3 not in a.event_z and a.ports[EVENTS].sig.unsigned_rejected == 1

    nb = MavPort(2, AGENT_COMPID, signing=Signing.radio_port(KEY, 1), epoch_s=EPOCH)
    a.deliver("r2", _frames(nb, [fm], 6.0), 6.0)
    assert a.flood.messages[0]["r2"].best_dist == pytest.approx(12.5)
    gcs = MavPort(250, 190, signing=Signing(KEY, 0), epoch_s=EPOCH)
    a.deliver(EVENTS, _frames(gcs, [ev], 6.0), 6.0)
    assert a.event_z[3].tolist() == [10.0, 20.0]
    # what the agent sends is signed: a receiver with the key takes it, one with another key
    # refuses it
    out = a.run(7.0)["r2"]
    n = len(_signed_flags(out))
    assert n >= 1 and all(_signed_flags(out))
    keyed = MavPort(2, AGENT_COMPID, signing=Signing.radio_port(KEY, 1), epoch_s=EPOCH)
    assert len(keyed.feed(out, 7.0)) == n and keyed.sig == SigningCounters(signed_ok=n)
    wrong = MavPort(2, AGENT_COMPID, epoch_s=EPOCH,
                    signing=Signing.radio_port(signing.passphrase_key("wrong"), 1))
    assert wrong.feed(out, 7.0) == [] and wrong.sig == SigningCounters(bad_signature=n)
    # (a receiver that does not sign at all ignores signatures, as MAVLink 2 lets it: signing
    # authenticates, it does not hide)
    assert len(MavPort(2, AGENT_COMPID).feed(out, 7.0)) == n


def test_agent_refuses_foreign_sources_and_frames_for_others():
    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r2": 2})
    a = Agent(cfg)
    fm = Floodmin(period=0, round=0, best_id=9, sender=2, best_dist=1.0)
    a.deliver("r2", _frames(MavPort(7, AGENT_COMPID), [fm.to_tunnel()], 1.0), 1.0)
    a.deliver("r2", _frames(MavPort(2, AGENT_COMPID), [fm.to_tunnel(target_system=5)], 1.0),
              1.0)
    assert a.flood.messages == {}
    assert (a.counters["foreign_source"], a.counters["not_for_us"]) == (1, 1)
    a.deliver("r2", _frames(MavPort(2, AGENT_COMPID), [fm.to_tunnel(target_system=1)], 2.0),
              2.0)
    assert a.flood.messages[0]["r2"].best_id == 9


# -- refusal through Agent.deliver with signing on ----------------------------------------------
# Each port gets three batches: the first (kept for the replay), a second that supersedes it,
# then the bad batch, then a valid one. A batch's content is new each time, so a refused batch
# taken by mistake shows in the state, and so does a replay of the first batch.

def _radio_batch(n: int, target: int = 0) -> list:
    fm = Floodmin(period=0, round=0, best_id=2, sender=2, best_dist=n + 0.5)
    lat, lon = 49.0 + 1e-4 * (n + 1), -123.0
    pos = M.MAVLink_global_position_int_message(1000 * n, round(lat * 1e7), round(lon * 1e7),
                                                20_000, 20_000, 0, 0, 0, 0)
    return [fm.to_tunnel(target_system=target), pos]


def _radio_took(a: Agent, n: int) -> bool:
    north, east, _ = geodetic_to_ned(a.cfg.origin, 49.0 + 1e-4 * (n + 1), -123.0, 0.0)
    return a.flood.messages[0]["r2"].best_dist == pytest.approx(n + 0.5) and \
        a.neighbour_pos[2] == pytest.approx([east, north], abs=0.05)


def _events_batch(n: int, target: int = 0) -> list:
    return [Event(period=3, east=10.0 * n, north=20.0 + n).to_tunnel(target_system=target)]


def _events_took(a: Agent, n: int) -> bool:
    return a.event_z[3].tolist() == [10.0 * n, 20.0 + n]


#: port -> (sender's system, component, its Signing for a key, batch, whether the agent took it)
_PORTS = {
    "r2": (2, AGENT_COMPID, lambda key: Signing.radio_port(key, 1), _radio_batch, _radio_took),
    EVENTS: (250, 190, lambda key: Signing(key, 0), _events_batch, _events_took),
}


def _view(a: Agent) -> tuple:
    """The agent's state that a delivered frame could change (counters apart)."""
    return (a.state, list(a.events), {r: dict(g) for r, g in a.flood.messages.items()},
            {k: v.tolist() for k, v in a.event_z.items()},
            {k: v.tolist() for k, v in a.neighbour_pos.items()})


@pytest.mark.parametrize("port, case", [
    ("r2", "wrong_key"), ("r2", "replay"), ("r2", "old_timestamp"), ("r2", "forged_sysid"),
    (EVENTS, "wrong_key"), (EVENTS, "replay"), (EVENTS, "old_timestamp"),
    (EVENTS, "not_for_us"),
])
def test_agent_refuses_validly_framed_bad_signed_traffic(port, case):
    sysid, compid, sig, batch, took = _PORTS[port]
    a = _signed_agent()
    peer = MavPort(sysid, compid, signing=sig(KEY), epoch_s=EPOCH)
    first = _frames(peer, batch(0), 5.0)
    a.deliver(port, first, 5.0)
    a.deliver(port, _frames(peer, batch(1), 6.0), 6.0)
    k = len(batch(0))
    assert took(a, 1) and a.ports[port].sig == SigningCounters(signed_ok=2 * k)

    before, counters = _view(a), dict(a.counters)
    sig_after, refused_by = SigningCounters(signed_ok=2 * k, bad_signature=k), None
    if case == "wrong_key":
        other = MavPort(sysid, compid, signing=sig(signing.passphrase_key("wrong")),
                        epoch_s=EPOCH)
        bad = _frames(other, batch(2), 7.0)
    elif case == "replay":
        bad = first                         # recorded and sent again, byte for byte
    elif case == "old_timestamp":
        # new content on the peer's stream (same system, component, link id) stamped 0.5 s
        # before the newest frame seen on it: a clock set back, or a forger replaying the
        # stream's timing
        bad = _frames(MavPort(sysid, compid, signing=sig(KEY), epoch_s=EPOCH), batch(2), 5.5)
    elif case == "forged_sysid":
        # holds the key but is not the neighbour this radio links to
        bad = _frames(MavPort(7, compid, signing=sig(KEY), epoch_s=EPOCH), batch(2), 7.0)
        sig_after, refused_by = SigningCounters(signed_ok=3 * k), "foreign_source"
    else:
        bad = _frames(peer, batch(2, target=5), 7.0)   # signed, but addressed to system 5
        sig_after, refused_by = SigningCounters(signed_ok=3 * k), "not_for_us"
    assert all(_signed_flags(bad))
    a.deliver(port, bad, 7.0)
    assert _view(a) == before and took(a, 1)
    assert a.ports[port].sig == sig_after
    if refused_by is not None:
        counters[refused_by] += k if refused_by == "foreign_source" else 1
    assert a.counters == counters

    # the peer's next valid frames are still taken
    a.deliver(port, _frames(peer, batch(3), 8.0), 8.0)
    assert took(a, 3)
    assert a.ports[port].sig == SigningCounters(
        signed_ok=sig_after.signed_ok + k, bad_signature=sig_after.bad_signature)
