"""MAVLink 2 signing on the simulated ArduCopter (sitl.vehicle_signing), as ArduPilot does it:
keyed by SETUP_SIGNING or from storage, signed output per port, what it takes unsigned."""

from __future__ import annotations

import itertools
import logging
import random

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.signing import SIGNING_EPOCH_UNIX, passphrase_key, timestamp
from sitl.vehicle import SimVehicle, VehicleConfig, Warmup
from sitl.vehicle_geo import Geodetic
from sitl.vehicle_signing import LOAD_MARGIN, MAX_STREAMS

M = mavlink2
HOME = Geodetic(-35.363262, 149.165237, 584.0)
KEY = passphrase_key("vehicle signing test")
OTHER = passphrase_key("not the vehicle's key")
EPOCH = VehicleConfig().epoch_unix
ACCEPTED = M.MAV_RESULT_ACCEPTED
MINUTE = 60 * 100_000


class Station:
    """A MAVLink peer (default: a ground station, 255/190) on the vehicle's ports, running the
    vehicle's discrete-event loop; it signs with ``key`` once given one."""

    def __init__(self, v: SimVehicle, key: bytes | None = None, link_id: int = 0,
                 sysid: int = 255, compid: int = 190) -> None:
        self.v = v
        self.tx = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = [M.MAVLink(None) for _ in range(v.ports)]    # no key: takes every frame
        for r in self.rx:
            r.robust_parsing = True
        self.t = v.now
        self.log: list[tuple[float, int, object]] = []
        self.raw = {i: bytearray() for i in range(v.ports)}
        if key is not None:
            self.sign_with(key, link_id)

    def sign_with(self, key: bytes | None, link_id: int = 0) -> None:
        s = self.tx.signing
        s.secret_key, s.link_id, s.sign_outgoing = key, link_id, key is not None

    def frame(self, msg: object) -> bytes:
        s = self.tx.signing
        if s.sign_outgoing:      # the station's clock, never back
            s.timestamp = max(s.timestamp, timestamp(EPOCH + self.t))
        f = bytes(msg.pack(self.tx))
        self.tx.seq = (self.tx.seq + 1) % 256
        return f

    def _collect(self, out: dict[int, bytes], t: float) -> None:
        for port, data in out.items():
            self.raw[port] += data
            for m in self.rx[port].parse_buffer(data) or []:
                self.log.append((t, port, m))

    def run(self, until: float) -> None:
        while (d := self.v.next_deadline()) <= until:
            self._collect(self.v.poll(d), d)
        self._collect(self.v.poll(until), until)
        self.t = until

    def send_bytes(self, data: bytes, port: int) -> None:
        self.v.receive_bytes(port, data, self.t)
        self._collect(self.v.poll(self.t), self.t)

    def send(self, msg: object, port: int) -> bytes:
        f = self.frame(msg)
        self.send_bytes(f, port)
        return f

    def cmd(self, command: int = M.MAV_CMD_GET_MESSAGE_INTERVAL, *params: float,
            target: int = 1) -> object:
        p = [*params, *([0.0] * (7 - len(params)))] if params else \
            [M.MAVLINK_MSG_ID_HEARTBEAT, *([0.0] * 6)]
        return self.tx.command_long_encode(target, 1, command, 0, *p)

    def acks_since(self, n: int, port: int) -> list:
        return [m for _, p, m in self.log[n:] if p == port and m.get_type() == "COMMAND_ACK"]

    def command(self, port: int, command: int = M.MAV_CMD_GET_MESSAGE_INTERVAL,
                *params: float) -> int | None:
        """A COMMAND_LONG on ``port``: its COMMAND_ACK's result, None when unanswered."""
        n = len(self.log)
        self.send(self.cmd(command, *params), port)
        acks = self.acks_since(n, port)
        assert len(acks) <= 1
        return acks[0].result if acks else None

    def setup_signing(self, port: int, key: bytes, initial: int | None = None) -> None:
        ts = timestamp(EPOCH + self.t) if initial is None else initial
        self.send(self.tx.setup_signing_encode(self.v.sysid, 1, list(key), ts), port)


def keyed_vehicle(**kw) -> tuple[SimVehicle, Station]:
    """A ready vehicle keyed with KEY by an unsigned SETUP_SIGNING on SERIAL1, a second later,
    and a station that signs with KEY on link 1.

    (The vehicle's timestamps start a minute past the SETUP_SIGNING's: a new stream from a
    clock that reads the same time is just inside the minute ArduPilot allows, and falls out
    of it with the first frame the vehicle sends; a second later it is well inside.)"""
    v = SimVehicle(VehicleConfig(home=HOME, **kw))
    g = Station(v)
    g.run(v.config.warmup.ready + 0.5)
    g.setup_signing(1, KEY)
    g.sign_with(KEY, 1)
    g.run(g.t + 1.0)
    return v, g


def signatures(data: bytes, key: bytes | None, clock: int = 0) -> tuple[list, int]:
    """Frames in ``data`` parsed by a receiver holding ``key`` (None: a receiver without a key)
    whose signing clock reads ``clock``: the messages it took and the number it refused."""
    r = M.MAVLink(None)
    r.robust_parsing = True
    if key is not None:
        r.signing.secret_key = key      # no unsigned callback: unsigned frames are refused
        r.signing.timestamp = clock
    taken, refused = [], 0
    for m in r.parse_buffer(data) or []:
        if m.get_type() == "BAD_DATA":
            refused += 1
        else:
            taken.append(m)
    return taken, refused


def frame_timestamps(data: bytes) -> list[tuple[int, int]]:
    """(link id, timestamp) of every signed MAVLink 2 frame in ``data`` (whole frames, in
    order: the vehicle's own output, so no resync is needed)."""
    out, i = [], 0
    while i < len(data):
        assert data[i] == 0xFD
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        f = data[i:i + n]
        if f[2] & 1:
            sig = f[-13:]
            out.append((sig[0], int.from_bytes(sig[1:7], "little")))
        i += n
    return out


# ---------------------------------------------------------------------------------------------
def test_setup_signing_turns_signing_on_then_only_signed_commands_are_answered():
    v = SimVehicle(VehicleConfig(home=HOME))
    g = Station(v)
    g.run(v.config.warmup.ready + 0.5)
    assert not v.signing.enabled and g.command(1) == ACCEPTED     # no key: open, as ArduPilot
    t0 = timestamp(EPOCH + g.t)
    g.setup_signing(1, KEY, t0)
    assert v.signing.active == [True, True, True]
    # every port starts at the stored timestamp + 1 minute, which the next clock update
    # (GPS, disarmed) saves
    assert v.signing.stored.key == KEY and v.signing.stored.timestamp == t0 + LOAD_MARGIN
    assert all(t0 + LOAD_MARGIN <= v.signing.timestamp(p) < t0 + LOAD_MARGIN + 10
               for p in range(3))

    for port in (1, 2):
        assert g.command(port) is None                      # unsigned: no COMMAND_ACK
        assert v.signing.counters[port].unsigned_rejected == 1
    assert v.stats["unsigned_refused"] == 2

    g.sign_with(KEY, 1)
    for port in (1, 2):
        assert g.command(port) == ACCEPTED
        assert v.signing.counters[port].signed_ok == 1
    assert v.stats["signed_ok"] == 2 and v.stats["bad_signature"] == 0


def test_replayed_wrong_key_stale_and_forged_timestamp_frames_are_refused_and_counted():
    v, g = keyed_vehicle()
    n = len(g.log)
    f = g.send(g.cmd(), 1)
    assert len(g.acks_since(n, 1)) == 1
    n = len(g.log)
    g.send_bytes(f, 1)                          # replay on the same port
    g.send_bytes(f, 2)                          # and on another: the stream table is shared
    assert g.acks_since(n, 1) == [] and g.acks_since(n, 2) == []
    assert v.signing.counters[1].bad_signature == 1 and v.signing.counters[2].bad_signature == 1

    forger = Station(v, OTHER, link_id=1)
    forger.t = g.t
    assert forger.command(1) is None
    assert v.signing.counters[1].bad_signature == 2

    # a new stream more than a minute behind the port's timestamp
    old = Station(v, KEY, link_id=7)
    old.t = g.t
    old.tx.signing.timestamp = v.signing.timestamp(1) - MINUTE - 100
    n = len(old.log)
    old.send_bytes(old.tx.command_long_encode(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                              0, 0, 0, 0, 0, 0, 0).pack(old.tx), 1)
    assert old.acks_since(n, 1) == [] and v.signing.counters[1].bad_signature == 3

    # a wrong-key frame far in the future on the station's own stream does not make its next
    # genuine frames look replayed
    forger.tx.signing.timestamp = g.tx.signing.timestamp + 10 ** 9
    assert forger.command(1) is None and v.signing.counters[1].bad_signature == 4
    g.t = forger.t = g.t + 0.1
    assert g.command(1) == ACCEPTED
    assert v.signing.counters[1].signed_ok == 2 and v.stats["bad_signature"] == 5


def test_radio_status_is_taken_unsigned_from_anyone_and_nothing_else_is():
    v, g = keyed_vehicle()
    radio = Station(v, sysid=51, compid=68)
    stranger = Station(v, sysid=42, compid=7)      # ArduPilot does not check the source
    for who in (radio, stranger):
        who.t = g.t
        for port in (1, 2):
            frames = v.stats["frames"]
            who.send(who.tx.radio_status_encode(200, 190, 100, 60, 50, 0, 0), port)
            who.send(who.tx.radio_encode(200, 190, 100, 60, 50, 0, 0), port)
            assert v.stats["frames"] == frames + 2          # both reached the vehicle
            who.send(who.tx.heartbeat_encode(6, 8, 0, 0, 4, 3), port)
            assert v.stats["frames"] == frames + 2
    for port in (1, 2):
        c = v.signing.counters[port]
        assert (c.unsigned_ok, c.unsigned_rejected) == (4, 2)


def test_serial0_takes_anything_but_still_signs():
    v, g = keyed_vehicle()
    g.sign_with(None)
    assert g.command(0) == ACCEPTED                          # unsigned
    forger = Station(v, OTHER)
    forger.t = g.t
    assert forger.command(0) == ACCEPTED                     # wrong key
    assert v.signing.counters[0].unsigned_ok == 2 and v.signing.counters[0].signed_ok == 0
    taken, refused = signatures(bytes(forger.raw[0]), KEY)      # its answer, signed
    assert refused == 0 and [m.get_type() for m in taken] == ["MESSAGE_INTERVAL", "COMMAND_ACK"]
    assert all(m.get_signed() and m.get_link_id() == 0 for m in taken)

    # an unsigned SETUP_SIGNING: dropped on SERIAL1, taken on SERIAL0 (as real SITL does)
    g.setup_signing(1, OTHER)
    assert v.signing.stored.key == KEY
    g.setup_signing(0, OTHER)
    assert v.signing.stored.key == OTHER
    g.sign_with(OTHER, 1)
    assert g.command(1) == ACCEPTED


def test_every_frame_the_vehicle_sends_is_signed_with_its_port_as_link_id():
    _, g = keyed_vehicle()
    for port in range(3):   # streams on every port
        assert g.command(port, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE,
                         100_000) == ACCEPTED
    for r in g.raw.values():
        r.clear()
    g.run(g.t + 3.0)
    for port in range(3):
        data = bytes(g.raw[port])
        taken, refused = signatures(data, KEY)
        types = {m.get_type() for m in taken}
        assert refused == 0 and {"HEARTBEAT", "ATTITUDE"} <= types and len(taken) > 30
        assert all(m.get_signed() and m.get_link_id() == port for m in taken)
        assert signatures(data, OTHER) == ([], len(taken))   # another key refuses every one
        stamps = frame_timestamps(data)
        assert len(stamps) == len(taken) and {lk for lk, _ in stamps} == {port}
        ts = [t for _, t in stamps]
        assert all(b > a for a, b in itertools.pairwise(ts))


def test_all_zero_key_and_timestamp_turn_signing_off_a_zero_key_alone_does_not():
    v, g = keyed_vehicle()
    g.setup_signing(1, bytes(32), initial=5)         # zero key, non-zero timestamp: a key
    assert v.signing.enabled and v.signing.stored.key == bytes(32)
    g.sign_with(bytes(32), 1)
    g.setup_signing(1, bytes(32), initial=0)         # signed with that key: off
    assert not v.signing.enabled
    g.sign_with(None)
    for port in range(3):
        assert g.command(port) == ACCEPTED
    for r in g.raw.values():
        r.clear()
    g.run(g.t + 2.0)
    assert frame_timestamps(bytes(g.raw[1])) == [] and len(g.raw[1]) > 0  # sent unsigned


def test_setup_signing_is_refused_while_armed():
    v, g = keyed_vehicle()
    assert g.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED and v.armed
    n = len(g.log)
    g.setup_signing(1, OTHER)
    texts = [(p, m.text) for _, p, m in g.log[n:] if m.get_type() == "STATUSTEXT"]
    assert texts == [(1, "ERROR: Won't setup signing when armed")]   # on that link only
    assert v.signing.stored.key == KEY and g.command(2) == ACCEPTED


def test_stored_key_timestamps_and_what_a_reboot_reads_back():
    stored = timestamp(EPOCH - 3600.0)           # saved an hour before the caller's time 0
    w = Warmup(gps=5.0, origin=6.0, ready=7.0)
    v = SimVehicle(VehicleConfig(home=HOME, warmup=w, signing_key=KEY, signing_timestamp=stored,
                                 params={"DISARM_DELAY": 0}))
    g = Station(v, KEY, link_id=1)
    g.run(4.0)                                   # before GPS: stored + 1 minute, +1 per frame
    before = frame_timestamps(bytes(g.raw[1]))
    assert before[0] == (1, stored + LOAD_MARGIN)
    assert [t for _, t in before] == list(range(stored + LOAD_MARGIN,
                                                stored + LOAD_MARGIN + len(before)))
    # a receiver whose clock is right takes that for a stream more than a minute old and
    # refuses it, as it would real ArduPilot's output until the autopilot's clock is set
    assert signatures(bytes(g.raw[1]), KEY, timestamp(EPOCH + 4.0)) == ([], len(before))
    assert len(signatures(bytes(g.raw[1]), KEY)[0]) == len(before)   # with its clock at 0

    g.run(5.5)                                   # GPS at 5 s: real time, in whole seconds
    gps = (int(EPOCH + 5.0) - SIGNING_EPOCH_UNIX) * 100_000
    after = [t for _, t in frame_timestamps(bytes(g.raw[1]))[len(before):]]
    assert after[0] == before[-1][1] + 1         # "GPS 1: detected", then the clock is set
    assert gps <= after[1] < gps + 100_000
    assert v.signing.stored.timestamp >= gps     # saved when the clock was set
    g.t = 8.0
    assert g.command(1) == ACCEPTED

    # armed, the clock no longer raises it: +1 per frame sent (and up to what it receives)
    assert g.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    saved_at_arming = v.signing.stored.timestamp
    mark = len(frame_timestamps(bytes(g.raw[2])))
    g.run(30.0)
    armed = [t for _, t in frame_timestamps(bytes(g.raw[2]))[mark:]]
    assert v.armed and len(armed) > 20 and armed[-1] - armed[0] == len(armed) - 1
    assert v.signing.stored.timestamp == saved_at_arming      # no save before 30 s of boot

    g.run(70.0)                                  # saved at a HEARTBEAT every 30 s of boot time
    saved = v.signing.stored
    assert saved.key == KEY and saved.timestamp > saved_at_arming
    assert saved.timestamp <= max(v.signing.timestamp(p) for p in range(3))
    # a reboot starts a minute past the save: past everything sent before it
    last_sent = max(t for _, t in frame_timestamps(bytes(g.raw[1])))
    v2 = SimVehicle(VehicleConfig(home=HOME, signing_key=saved.key,
                                  signing_timestamp=saved.timestamp))
    g2 = Station(v2)
    g2.run(0.5)
    assert frame_timestamps(bytes(g2.raw[1]))[0][1] == saved.timestamp + LOAD_MARGIN > last_sent


def test_mav_options_bit0_keeps_a_port_out_of_signing_from_the_next_key_load():
    v = SimVehicle(VehicleConfig(home=HOME, signing_key=KEY, params={"MAV2_OPTIONS": 1}))
    g = Station(v)
    g.run(v.config.warmup.ready + 0.5)
    assert v.signing.active == [True, False, True]
    assert g.command(1) == ACCEPTED and g.command(2) is None
    assert frame_timestamps(bytes(g.raw[1])) == []          # port 1 sends unsigned
    # set at run time it changes nothing until a key is loaded, and a port that has a key
    # keeps it (load_signing_key returns before touching it)
    g.sign_with(KEY, 1)
    g.send(g.tx.param_set_encode(1, 1, b"MAV3_OPTIONS", 1, M.MAV_PARAM_TYPE_INT16), 2)
    assert v.get_param("MAV3_OPTIONS") == 1 and v.signing.active[2]
    g.setup_signing(2, OTHER)
    assert v.signing.active == [True, False, True] and v.signing.stored.key == OTHER
    g.sign_with(OTHER, 1)
    assert g.command(0) == ACCEPTED and g.command(2) is None   # port 2 kept the old key
    g.sign_with(KEY, 1)
    assert g.command(2) == ACCEPTED
    g.sign_with(None)
    assert g.command(2) is None and g.command(1) == ACCEPTED
    # after a reboot the option holds
    v2 = SimVehicle(VehicleConfig(home=HOME, signing_key=OTHER,
                                  params={"MAV2_OPTIONS": 1, "MAV3_OPTIONS": 1}))
    assert v2.signing.active == [True, False, False]


def test_a_full_stream_table_refuses_new_streams_and_keeps_the_known_ones():
    v, g = keyed_vehicle()
    assert g.command(1) == ACCEPTED
    known = len(v.signing.streams)
    peers = []
    for comp in range(MAX_STREAMS - known + 1):
        p = Station(v, KEY, link_id=9, sysid=200, compid=comp)
        p.t = g.t
        peers.append(p)
    ok = v.signing.counters[1].signed_ok
    for p in peers[:-1]:
        p.send(p.tx.heartbeat_encode(6, 8, 0, 0, 4, 3), 1)
    assert len(v.signing.streams) == MAX_STREAMS
    assert v.signing.counters[1].signed_ok == ok + len(peers) - 1
    last = peers[-1]
    last.send(last.tx.heartbeat_encode(6, 8, 0, 0, 4, 3), 1)
    assert v.signing.counters[1].bad_signature == 1 and len(v.signing.streams) == MAX_STREAMS
    g.t += 0.1
    assert g.command(1) == ACCEPTED and g.command(2) == ACCEPTED


def test_noise_between_signed_frames_costs_none_of_them():
    v, g = keyed_vehicle()
    rng = random.Random(7)
    plain = M.MAVLink(None, srcSystem=255, srcComponent=190)
    sent = 0
    data = bytearray()
    for i in range(60):
        g.t += 0.01
        noise = bytearray(rng.randbytes(rng.randint(0, 40)))
        for _ in range(rng.randint(0, 3)):      # false start markers, a fake 255-byte header
            if noise:
                noise[rng.randrange(len(noise))] = rng.choice((0xFD, 0xFE))
        if i % 7 == 0:
            noise += bytes((0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0))
        data += noise
        if i % 5 == 0:   # an unsigned command between them: refused, costs nothing
            data += plain.command_long_encode(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                              M.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0
                                              ).pack(plain)
        data += g.frame(g.cmd(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, i))
        sent += 1
    n = len(g.log)
    cut = sorted(rng.sample(range(1, len(data)), 25))
    for a, b in zip([0, *cut], [*cut, len(data)], strict=True):   # as a serial port delivers
        g.send_bytes(bytes(data[a:b]), 2)
    acks = g.acks_since(n, 2)
    assert len(acks) == sent and all(m.result == ACCEPTED for m in acks)
    assert v.signing.counters[2].signed_ok == sent
    assert v.signing.counters[2].unsigned_rejected == 12 and v.stats["bad_data"] > 0


def test_refusals_are_logged_rate_limited(caplog):
    v, g = keyed_vehicle()
    g.sign_with(None)
    with caplog.at_level(logging.WARNING, logger="sitl.vehicle_signing"):
        for _ in range(50):
            g.t += 0.1
            assert g.command(1) is None
        g.t += 6.0
        g.command(1)
    warnings = [r.getMessage() for r in caplog.records if "refused by signing" in r.getMessage()]
    assert len(warnings) == 2
    assert warnings[0].startswith("vehicle 1: 1 frames") and "50 frames" in warnings[1]
    assert v.stats["unsigned_refused"] == 51


def test_signed_vehicle_bytes_are_deterministic():
    def run() -> bytes:
        _, g = keyed_vehicle(seed=3, gps_noise_m=1.0)
        g.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e5)
        g.run(g.t + 5.0)
        return b"".join(bytes(g.raw[p]) for p in range(3))
    a = run()
    assert a == run() and len(frame_timestamps(a)) > 30
