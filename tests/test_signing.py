"""MAVLink 2 signing: key files, the keygen command, and what a signed port accepts."""

from __future__ import annotations

import hashlib
import os
import stat

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard import signing
from onboard.mavio import MavPort
from onboard.signing import Signing, SigningKeyError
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


def test_key_files_are_private_and_checked(tmp_path):
    p = signing.write_key(tmp_path / "k", KEY)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert signing.load_key(p) == KEY
    with pytest.raises(SigningKeyError, match="exists"):
        signing.write_key(p, KEY)
    os.chmod(p, 0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        signing.load_key(p)
    short = tmp_path / "short"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="31 bytes"):
        signing.load_key(short)
    with pytest.raises(SigningKeyError, match=r"(?i)no such file"):
        signing.load_key(tmp_path / "missing")
    # The passphrase derivation is MAVProxy's: SHA-256 of the ASCII passphrase.
    assert hashlib.sha256(b"correct horse battery staple").digest() == KEY
    with pytest.raises(SigningKeyError):
        signing.passphrase_key("")


def test_keygen_command(tmp_path, capsys, monkeypatch):
    out = tmp_path / "swarm.key"
    assert main(["keygen", str(out)]) == 0
    text = capsys.readouterr().out
    key = signing.load_key(out)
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
    assert signing.load_key(out) == hashlib.sha256(b"hello").digest()
    assert "hello" not in capsys.readouterr().out               # a given passphrase is not echoed


def _pair(radio: bool = False) -> tuple[MavPort, MavPort]:
    tx = MavPort(2, 191, signing=Signing(KEY, 1), epoch_s=EPOCH)
    rx_sig = Signing.radio_port(KEY, 3) if radio else Signing(KEY, 3)
    return tx, MavPort(1, 191, signing=rx_sig, epoch_s=EPOCH)


def test_signed_traffic_flows_and_everything_else_is_rejected():
    tx, rx = _pair()
    data = _frames(tx, [_hb(), _tunnel(1), _tunnel(2)], 10.0)
    assert all(data[i] == 0xFD for i in (0,))
    got = rx.feed(data, 10.0)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "TUNNEL", "TUNNEL"]
    assert rx.sig.signed_ok == 3 and rx.sig.bad_signature == 0

    # Unsigned, from anyone: rejected and counted, nothing decoded.
    plain = MavPort(2, 191)
    got = rx.feed(_frames(plain, [_tunnel(3), _hb()], 11.0), 11.0)
    assert got == [] and rx.sig.unsigned_rejected == 2

    # Signed with another key: rejected.
    other = MavPort(2, 191, signing=Signing(signing.passphrase_key("wrong"), 1), epoch_s=EPOCH)
    assert rx.feed(_frames(other, [_tunnel(4)], 12.0), 12.0) == []
    assert rx.sig.bad_signature == 1

    # A replay of frames already seen (same link id, system, component; old timestamps).
    assert rx.feed(data, 13.0) == []
    assert rx.sig.bad_signature == 1 + 3

    # Valid traffic still flows after all that.
    got = rx.feed(_frames(tx, [_tunnel(5)], 14.0), 14.0)
    assert len(got) == 1 and got[0].payload[0] == 5 and rx.sig.signed_ok == 4


def test_stale_new_stream_is_rejected():
    _, rx = _pair()
    rx.feed(_frames(MavPort(9, 1, signing=Signing(KEY, 0), epoch_s=EPOCH), [_hb()], 500.0),
            500.0)   # brings the receiver's clock to EPOCH + 500 s
    late = MavPort(2, 191, signing=Signing(KEY, 7), epoch_s=EPOCH)
    # a stream never seen, stamped 100 s behind the receiver's clock: a recorded one replayed
    assert rx.feed(_frames(late, [_tunnel(1)], 400.0), 500.0) == []
    assert rx.sig.bad_signature == 1
    # ... while one within the minute pymavlink allows is taken
    assert len(rx.feed(_frames(late, [_tunnel(2)], 470.0), 500.0)) == 1


def _report(src: tuple[int, int]) -> bytes:
    radio = MavPort(*src)
    return _frames(radio, [M.MAVLink_radio_status_message(180, 170, 100, 40, 38, 0, 0)], 1.0)


def test_radio_port_takes_only_the_radios_own_unsigned_reports():
    _, rx = _pair(radio=True)
    got = rx.feed(_report((51, 68)), 1.0)
    assert [m.get_type() for m in got] == ["RADIO_STATUS"] and rx.sig.unsigned_ok == 1
    assert rx.feed(_report((5, 68)), 1.0) == []            # a spoofed report: wrong source
    assert rx.sig.unsigned_rejected == 1
    _, plain_rx = _pair(radio=False)
    assert plain_rx.feed(_report((51, 68)), 1.0) == []      # not a radio port: no exceptions
    assert plain_rx.sig.unsigned_rejected == 1


def test_signing_rejects_bad_link_ids_and_keys():
    with pytest.raises(ValueError):
        Signing(KEY, 256)
    with pytest.raises(SigningKeyError):
        Signing(b"short", 1)


def test_agent_takes_floodmin_and_events_only_signed():
    from onboard.agent import EVENTS, Agent, AgentConfig
    from onboard.geo import Geodetic
    from onboard.protocol import AGENT_COMPID, Event, Floodmin

    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r2": 2},
                      signing_key=KEY)
    a = Agent(cfg, epoch_s=EPOCH)
    fm = Floodmin(period=0, round=0, best_id=2, sender=2, best_dist=12.5).to_tunnel()
    forged = MavPort(2, AGENT_COMPID)
    a.deliver("r2", _frames(forged, [fm], 5.0), 5.0)
    assert a._flood == {} and a.ports["r2"].sig.unsigned_rejected == 1
    ev = Event(period=3, east=10.0, north=20.0).to_tunnel()
    a.deliver(EVENTS, _frames(MavPort(250, 190), [ev], 5.0), 5.0)
    assert 3 not in a.event_z and a.ports[EVENTS].sig.unsigned_rejected == 1

    nb = MavPort(2, AGENT_COMPID, signing=Signing.radio_port(KEY, 1), epoch_s=EPOCH)
    a.deliver("r2", _frames(nb, [fm], 6.0), 6.0)
    assert a._flood[0]["r2"].best_dist == pytest.approx(12.5)
    gcs = MavPort(250, 190, signing=Signing(KEY, 0), epoch_s=EPOCH)
    a.deliver(EVENTS, _frames(gcs, [ev], 6.0), 6.0)
    assert a.event_z[3].tolist() == [10.0, 20.0]
    # what the agent sends is signed: a receiver with the key takes it, one without refuses
    out = a.run(7.0)
    assert out["r2"][0] == 0xFD and out["r2"][2] & 1


def test_agent_refuses_foreign_sources_and_frames_for_others():
    from onboard.agent import Agent, AgentConfig
    from onboard.geo import Geodetic
    from onboard.protocol import AGENT_COMPID, Floodmin

    cfg = AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r2": 2})
    a = Agent(cfg)
    fm = Floodmin(period=0, round=0, best_id=9, sender=2, best_dist=1.0)
    a.deliver("r2", _frames(MavPort(7, AGENT_COMPID), [fm.to_tunnel()], 1.0), 1.0)
    a.deliver("r2", _frames(MavPort(2, AGENT_COMPID), [fm.to_tunnel(target_system=5)], 1.0),
              1.0)
    assert a._flood == {}
    assert (a.counters["foreign_source"], a.counters["not_for_us"]) == (1, 1)
    a.deliver("r2", _frames(MavPort(2, AGENT_COMPID), [fm.to_tunnel(target_system=1)], 2.0),
              2.0)
    assert a._flood[0]["r2"].best_id == 9
