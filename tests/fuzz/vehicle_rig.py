"""Fuzz rig of the simulated vehicle (:class:`VehicleRig`).

``vehicle`` (``vehicle_signed``)
    ``sitl.vehicle.SimVehicle`` with a ground station on SERIAL0 and a companion on SERIAL2
    (heartbeats, streams, bring-up, setpoints).  Hostile input goes to any serial port.
    Signed: the vehicle holds the key as ArduPilot stores it, its peers sign with the port as
    the link id, and on SERIAL1/2 (SERIAL0 takes anything, as ArduPilot's channel 0) hostile
    frames also include unsigned, wrong-key and replayed ones.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import signing_timestamp
from sitl import vehicle_params as vp
from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_signing import MAX_STREAMS as VEHICLE_MAX_STREAMS
from tests.fuzz.common import (
    EPOCH,
    HOME,
    MAX_FRAME,
    PROBE_FRAMES,
    PROBE_LIMIT,
    Check,
    Input,
    ProbeError,
    Report,
    lost_bound,
    parse_all,
)
from tests.fuzz.frames import F_ABSURD, Encoder, Hostile, SignedPeers

M = mavlink2

class VehicleRig:
    """A simulated ArduCopter with a ground station on SERIAL0 and a companion on SERIAL2.

    Every frame the rig sends goes through :meth:`frame`.  ``signed``: the vehicle holds the
    key as stored (``sitl.vehicle_signing``, ArduPilot's policy: every port signed, unsigned
    frames taken only on SERIAL0 and for the radio's reports), the ground station and the
    companion sign with the port's number as the link id (ArduPilot's convention), the
    receivers check the vehicle's signatures, and on SERIAL1/2 hostile frames also include the
    :data:`SignedPeers.KINDS` but ``forged_source`` (the vehicle takes commands from any
    source), each of which must move the port's signing counter.
    """

    GCS, COMPANION = (255, 190), (1, 191)
    KEY = bytes(range(132, 164))            # the fuzzed vehicle's signing key
    PROBE_FRAMES = PROBE_FRAMES
    NEEDS_BASELINE = False

    def __init__(self, seed: int = 0, dt: float = 0.02, signed: bool = False) -> None:
        self.name = "vehicle_signed" if signed else "vehicle"
        self.dt = dt
        self.now = 0.0
        self.signed = signed
        self.peers = SignedPeers(self.KEY, EPOCH) if signed else None
        # signed: a key stored a minute before the rig's epoch, so that the ports' timestamps
        # start at the peers' clock (loading adds a minute; GPS time then keeps them on it)
        keyed = {"signing_key": self.KEY, "signing_timestamp": signing_timestamp(EPOCH - 60.0),
                 "epoch_unix": EPOCH} if signed else {}
        self.v = SimVehicle(VehicleConfig(sysid=1, home=HOME, seed=seed, ports=3, **keyed))
        self.enc = Encoder()
        self.rx = [M.MAVLink(None) for _ in range(self.v.ports)]
        for r in self.rx:
            r.robust_parsing = True
            if signed:
                r.signing.secret_key = self.KEY   # unsigned or forged from the vehicle: bad
        self.bad_out = 0
        self.acks: list[tuple[int, Any]] = []
        self.next_hb = 0.0
        self.next_bringup = 4.0
        self.next_setpoint = 20.0
        self.takeoffs = 0
        self.setpoints = 0
        self.param_names = self.v.param_names()
        # SETUP_SIGNING is left out: a new key is what it is for, and ArduPilot takes one while
        # disarmed from anyone on SERIAL0 (or on an unsigned vehicle) and from key holders;
        # tests/test_vehicle_signing.py covers it
        self._fuzzed_ids = [i for i in self.v.message_ids()
                            if i != M.MAVLINK_MSG_ID_SETUP_SIGNING]
        self._command_ids = self.v.command_ids()   # fixed at construction
        self.answers = [0] * self.v.ports      # probes each port answered
        self.valid_sent = self.valid_lost = 0
        self.probes_done = 0
        self.expected: Counter[str] = Counter()
        self.uncounted: Counter[str] = Counter()
        self._expect: Callable[[], int] | None = None

    def frame(self, port: int, msg: Any, who: tuple[int, int], v1: bool = False) -> bytes:
        """``msg`` from ``who`` (system, component) as sent on serial port ``port`` (signed,
        with the port as the link id, by a signed rig's senders; MAVLink 1 cannot be)."""
        if self.peers is None or v1:
            return self.enc(msg, *who, v1=v1)
        return self.peers.signed(msg, *who, port, self.now)

    # -- valid traffic
    def _send(self, port: int, msg: Any, who: tuple[int, int] | None = None) -> None:
        """One valid frame, which the vehicle must take once it has booted (``stats``'
        ``frames``), whatever hostile input came before."""
        s = self.v.stats
        before = (s["frames"], s["before_boot"])
        f = self.frame(port, msg, who or self.GCS)
        self.v.receive_bytes(port, f, self.now)
        if self.peers is not None:
            self.peers.delivered(str(port), f)
        if s["before_boot"] == before[1]:
            self.valid_sent += 1
            self.valid_lost += s["frames"] == before[0]

    def _collect(self, out: dict[int, bytes]) -> None:
        for port, data in out.items():
            for m in parse_all(self.rx[port], data):
                t = m.get_type()
                if t == "BAD_DATA":
                    self.bad_out += 1
                elif t == "COMMAND_ACK":
                    self.acks.append((port, m))
        if len(self.acks) > 256:
            del self.acks[:-64]

    def tick(self) -> None:
        """Heartbeats, streams, bring-up when on the ground, setpoints when flying."""
        self.now += self.dt
        now, v = self.now, self.v
        if now >= self.next_hb:
            self.next_hb = now + 1.0
            # signed, on every port: the probes' streams are in the vehicle's table (16,
            # never forgotten, as ArduPilot's) before key holders' made-up sources fill it
            for port in range(self.v.ports) if self.signed else (0,):
                self._send(port, M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
            self._send(2, M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), self.COMPANION)
        if now >= self.next_bringup:
            self.next_bringup = now + 10.0
            sysid = v.sysid
            self._send(2, M.MAVLink_command_long_message(
                sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250000, 0, 0, 0, 0, 0), self.COMPANION)
            if v.landed or not v.armed:
                for cmd, p in ((M.MAV_CMD_DO_SET_MODE, (1, vp.GUIDED)),
                               (M.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                               (M.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 20.0))):
                    pp = [*p, *([0.0] * (7 - len(p)))]
                    self._send(0, M.MAVLink_command_long_message(sysid, 1, cmd, 0, *pp))
                self.takeoffs += 1
        if now >= self.next_setpoint and v.mode == vp.GUIDED and not v.landed:
            self.next_setpoint = now + 10.0
            g = v.home
            self._send(2, M.MAVLink_set_position_target_global_int_message(
                0, v.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b0000_1101_1111_1000,
                round(g.lat * 1e7) + (int(now) % 7 - 3) * 100,
                round(g.lon * 1e7), 20.0, 0, 0, 0, 0, 0, 0, 0, 0), self.COMPANION)
            self.setpoints += 1
        self._collect(v.poll(now))

    # -- hostile input
    def next_input(self, h: Hostile) -> Input:
        """A hostile input for one of the vehicle's serial ports."""
        r = h.rng
        self._expect = None
        port = r.randrange(self.v.ports)
        roll = r.random()
        if roll < 0.15:
            return Input("random", str(port), [h.random_bytes()])
        if self.signed and port > 0 and roll >= 0.9:
            return self._counted(h, port)
        msg, who = self._absurd_message(h)
        v1 = msg.id < 256 and r.random() < 0.15
        frame = self.frame(port, msg, who, v1=v1)
        if roll < 0.55:
            kind, data = h.mutate(frame)
            return Input(kind, str(port), [data])
        if roll < 0.62:
            m2, w2 = self._absurd_message(h)
            return Input("fragmented", str(port), h.fragments(frame + self.frame(port, m2, w2)))
        if roll < 0.72:
            msgid = h.pick(self._fuzzed_ids)
            data = h.random_fields(msgid, *who)
            if self.peers is not None:
                data = self.peers.signer.sign_frame(data, port, self.now)
            return Input("random_fields", str(port), [data])
        return Input("absurd_v1" if v1 else "absurd", str(port), [frame])

    def _counted(self, h: Hostile, port: int) -> Input:
        """A whole frame that the port's signing refuses, and the counter it must move."""
        c = self.v.signing.counters[port]
        kinds = [k for k in SignedPeers.KINDS if k != "forged_source"
                 and (k != "replay" or str(port) in self.peers.last)]
        kind = h.pick(kinds)
        msg = h.pick((M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
                      M.MAVLink_command_long_message(self.v.sysid, 1, M.MAV_CMD_DO_SET_MODE,
                                                     0, 1, vp.LAND, 0, 0, 0, 0, 0)))
        self._expect = (lambda: c.unsigned_rejected) if kind == "unsigned" else \
            (lambda: c.bad_signature)
        return Input(kind, str(port), [self.peers.hostile(kind, str(port), msg, *self.GCS,
                                                          port, self.now)])

    def _absurd_message(self, h: Hostile) -> tuple[Any, tuple[int, int]]:
        r, f, u, v = h.rng, h.f32, h.uint, self.v
        who = self.GCS if r.random() < 0.8 else (u(8), u(8))
        tgt = v.sysid if r.random() < 0.85 else h.pick((0, u(8)))
        tc = h.pick((1, 1, 1, 0, u(8)))
        c = r.random()
        if c < 0.3:
            cmd = h.pick(self._command_ids) if r.random() < 0.8 else u(16)
            params = [f() for _ in range(7)]
            if r.random() < 0.5:   # mostly plausible, one parameter absurd
                params = [0.0] * 7
                params[r.randrange(7)] = h.pick(F_ABSURD)
            if r.random() < 0.5:
                return M.MAVLink_command_long_message(tgt, tc, cmd, u(8), *params), who
            return M.MAVLink_command_int_message(tgt, tc, u(8), cmd, u(8), u(8), *params[:4],
                                                 h.i32(), h.i32(), params[6]), who
        if c < 0.5:
            g = v.home
            style = r.random()
            if style < 0.3:     # 10 km away: valid, ArduCopter flies there
                lat, lon = round((g.lat + h.pick((0.09, -0.09))) * 1e7), round(g.lon * 1e7)
            elif style < 0.5:   # 10,000 km away
                lat, lon = round(h.pick((89.9, -89.9, 0.0)) * 1e7), round(g.lon * 1e7)
            else:
                lat, lon = h.i32(), h.i32()
            return M.MAVLink_set_position_target_global_int_message(
                u(32), tgt, tc, h.pick((5, 6, 11, 0, u(8))),
                h.pick((0b0000_1101_1111_1000, 0b0000_1101_1100_0111, 0, u(16))),
                lat, lon, f(), f(), f(), f(), f(), f(), f(), f(), f()), who
        if c < 0.6:
            return M.MAVLink_set_position_target_local_ned_message(
                u(32), tgt, tc, h.pick((1, 7, 8, 9, u(8))),
                h.pick((0b0000_1101_1111_1000, 0b0000_1101_1100_0111, 0, u(16))),
                *(f() for _ in range(11))), who
        if c < 0.7:
            return M.MAVLink_set_mode_message(tgt, h.pick((1, 0, u(8))),
                                              h.pick((4, 6, 9, 3, 99, u(32)))), who
        if c < 0.85:
            name = h.pick(self.param_names).encode() if r.random() < 0.8 else r.randbytes(16)
            return M.MAVLink_param_set_message(tgt, tc, name, h.pick(
                (*F_ABSURD, 255.0, 256.0, -1.0, 65535.0, 1e6, 0.0)), u(8)), who
        if c < 0.92:
            if r.random() < 0.5:
                return M.MAVLink_param_request_read_message(
                    tgt, tc, r.randbytes(16), r.randint(-32768, 32767)), who
            return M.MAVLink_param_request_list_message(tgt, tc), who
        return M.MAVLink_request_data_stream_message(tgt, tc, u(8), u(16), u(8)), who

    def feed(self, inp: Input) -> None:
        """Bytes on the input's serial port; whatever the vehicle answers is collected; a
        counted kind must move its counter."""
        expect, self._expect = self._expect, None
        before = None if expect is None else expect()
        port = int(inp.port)
        for c in inp.chunks:
            self.v.receive_bytes(port, c, self.now)
        self._collect(self.v.poll(self.now))
        if expect is not None:
            self.expected[inp.kind] += 1
            if expect() <= before:
                self.uncounted[inp.kind] += 1

    # -- checks
    def probe(self) -> int:
        """Every port must answer a COMMAND_LONG (GET_MESSAGE_INTERVAL) with its COMMAND_ACK."""
        worst, silent = 0, []
        self.probes_done += 1
        for port in range(self.v.ports):
            for k in range(1, PROBE_LIMIT + 1):
                self.acks.clear()
                self._send(port, M.MAVLink_command_long_message(
                    self.v.sysid, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                    M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
                self._collect(self.v.poll(self.now))
                if any(p == port and m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL
                       and m.result == M.MAV_RESULT_ACCEPTED and m.target_system == 255
                       for p, m in self.acks):
                    worst = max(worst, k)
                    self.answers[port] += 1
                    break
            else:
                silent.append(port)
        if silent:
            raise ProbeError(f"vehicle: ports {silent} gave no COMMAND_ACK after "
                             f"{PROBE_LIMIT} valid commands")
        n, e, d = self.v.position_ned
        vn, ve, vd = self.v.velocity_ned
        if not all(math.isfinite(x) for x in (n, e, d, vn, ve, vd)):
            raise ProbeError(f"vehicle: state not finite: {(n, e, d, vn, ve, vd)}")
        return worst

    def rejected(self) -> dict[str, int]:
        """The vehicle's own counters (signed: and what each port's signing refused)."""
        s = self.v.stats
        out = {k: s.get(k, 0) for k in ("bad_data", "not_for_us", "ignored", "invalid",
                                        "refused", "before_boot")}
        if self.signed:
            for i, c in enumerate(self.v.signing.counters):
                out[f"unsigned_rejected.{i}"] = c.unsigned_rejected
                out[f"bad_signature.{i}"] = c.bad_signature
        return out

    def sizes(self) -> dict[str, int]:
        """Parser buffers, output queues, schedules and tables of every port."""
        out = self.v.sizes()
        if not self.signed:
            del out["signing_streams"]   # (no key: nothing to bound)
        return out

    def caps(self) -> dict[str, int]:
        """Bounds that hold whatever the input."""
        from sitl.vehicle_telemetry import SUPPORTED_MESSAGES
        out: dict[str, int] = {}
        for i in range(self.v.ports):
            out[f"parser_buf.{i}"] = MAX_FRAME
            out[f"out_queue.{i}"] = 0          # drained by every poll
            out[f"intervals.{i}"] = 2 * len(SUPPORTED_MESSAGES)
        out.update({"params": len(self.param_names), "timers": 8, "guided_speeds": 3})
        if self.signed:
            out["signing_streams"] = VEHICLE_MAX_STREAMS
        return out

    def health(self) -> dict[str, Any]:
        """Mode, armed, position, the valid bring-ups and setpoints it was sent, the ports that
        answered every probe, and (signed) what signing took and the counted kinds uncounted."""
        v, s = self.v, self.v.stats
        n, e, d = v.position_ned
        return {"virtual_s": round(self.now, 1), "mode": v.mode_name, "armed": v.armed,
                "distance_from_home_m": round(math.hypot(n, e), 1), "alt_m": round(-d, 1),
                "bringups_sent": self.takeoffs, "setpoints_sent": self.setpoints,
                "bad_frames_from_vehicle": self.bad_out, "probes": self.probes_done,
                "valid_frames": self.valid_sent, "valid_frames_lost": self.valid_lost,
                "ports_answering_every_probe": sum(n == self.probes_done
                                                   for n in self.answers),
                **({"signed_ok": s["signed_ok"], "unsigned_ok": s["unsigned_ok"],
                    "counted_inputs": sum(self.expected.values()),
                    "uncounted": dict(sorted(self.uncounted.items()))}
                   if self.signed else {})}

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """Every serial port answered every probe, no valid frame lost, nothing the vehicle sent
        malformed."""
        h = rep.health
        return {"ports_answering_every_probe": Check(h["ports_answering_every_probe"], "==",
                                                     self.v.ports),
                "valid_frames_lost": Check(h["valid_frames_lost"], "<=",
                                           lost_bound(rep.inputs)),
                "bad_frames_from_vehicle": Check(h["bad_frames_from_vehicle"], "==", 0),
                **({"uncounted": Check(sum(h["uncounted"].values()), "==", 0),
                    "counted_inputs": Check(h["counted_inputs"], ">=", int(rep.inputs >= 100))}
                   if self.signed else {})}
