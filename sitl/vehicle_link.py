"""The simulated vehicle's MAVLink links: serial ports, message dispatch, streams, parameters.

What ArduPilot's ``GCS_MAVLINK`` does for ``sitl.vehicle.SimVehicle``.  Ports are SERIAL0..n:
each has its own parser, its own outgoing sequence numbers, its own stream-rate parameters and
message intervals.  :class:`Links` frames what arrives (through the port's signing,
``sitl.vehicle_signing``), hands each message to the handler registered for its id, and
queues replies on the port the request came in on; STATUSTEXT and PARAM_VALUE after a
PARAM_SET go out of every port, as ``GCS::send_text`` / ``send_parameter_value`` do.  Output
is always MAVLink 2.

* Streams: HEARTBEAT at 1 Hz on every port; **no other stream until asked** (real SITL's
  default): ``MAV_CMD_SET_MESSAGE_INTERVAL`` (per message and port; -1 stops, 0 restores the
  stream-rate default), ``MAV_CMD_REQUEST_MESSAGE``, legacy ``REQUEST_DATA_STREAM``
  (ArduPilot's stream groups) and the ``MAVn_*`` (or older ``SRn_*``) stream-rate parameters.
  Stream-rate parameters take effect when set; ArduPilot applies a changed value at the next
  boot, so set them through ``VehicleConfig.params`` (as ``--defaults`` does) to be exact.
* Parameters: PARAM_REQUEST_LIST / _READ / PARAM_SET over a store
  (``sitl.vehicle_params.Params``; a personality may serve its own).
* Signing as ArduPilot does it: a key from SETUP_SIGNING (refused while armed) or already
  stored (``VehicleConfig.signing_key``); once keyed every port signs what it sends (link id =
  port) and takes only frames signed with the key, except RADIO_STATUS / RADIO from anyone and
  anything on SERIAL0 (ArduPilot's USB channel); ``MAVn_OPTIONS`` bit 0 keeps a port out of
  signing.  An all-zero key and timestamp turn it off.  The vehicle's ``stats`` count what
  signing took and refused.

It reads no clock: times come from its owner.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import Framer
from sitl import vehicle_params as vp
from sitl.vehicle_signing import OPTION_SIGNING_DISABLED, StoredKey, VehicleSigning
from sitl.vehicle_telemetry import SUPPORTED_MESSAGES

M = mavlink2

#: A message handler: (port, message).
Handler = Callable[[int, Any], None]


class Port:
    """One serial port: its MAVLink encoder (sequence numbers, signing), parser, output queue,
    and stream schedule (message id -> interval s, and -> next due time)."""

    __slots__ = ("due", "framer", "intervals", "mav", "out")

    def __init__(self, sysid: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.framer = Framer()
        self.out = bytearray()
        self.intervals: dict[int, float] = {}
        self.due: dict[int, float] = {}


class Links:
    """The vehicle's serial ports and what it does with each message (module docstring).

    ``params`` is the vehicle's parameter store (SYSID_THISMAV, stream rates, MAVn_OPTIONS),
    ``stored`` the signing key in storage, ``first_due`` the earliest time a newly scheduled
    message can go out (the next physics tick after boot), ``stats`` the vehicle's counters.
    """

    def __init__(self, count: int, params: vp.Params, stream_param_style: str,
                 stored: StoredKey | None, first_due: Callable[[], float],
                 stats: dict[str, int]) -> None:
        self.params = params
        #: the store the parameter protocol serves (a personality may serve its own)
        self.served: vp.Params = params
        self.style = stream_param_style
        self.first_due = first_due
        self.stats = stats
        self.ports = [Port(self.sysid()) for _ in range(count)]
        self.handlers: dict[int, Handler] = {}
        self.signing = VehicleSigning([p.mav for p in self.ports], stored,
                                      self._signing_option_disabled, stats)
        # The earliest stream due time (-inf: recompute); most ticks have nothing due.
        self._due_min = -math.inf
        #: called with a parameter's name after a PARAM_SET stored it (the owner's hook)
        self.param_changed: Callable[[str], None] = lambda name: None

    def sysid(self) -> int:
        """The vehicle's MAVLink system id (SYSID_THISMAV)."""
        return int(self.params["SYSID_THISMAV"])

    def _signing_option_disabled(self, port: int) -> bool:
        # GCS_MAVLINK's options (bit 0: no signing on this link), read at key load
        v = self.params.get(f"MAV{port + 1}_OPTIONS", 0.0)
        return bool(int(v) & OPTION_SIGNING_DISABLED)

    # ---- incoming
    def receive(self, port: int, data: bytes, now: float) -> None:
        """Bytes from ``port``: every message taken is dispatched (signing judges first)."""
        p = self.ports[port]
        sg = self.signing
        bad = p.framer.bad
        # a signed port judges each whole frame by ArduPilot's policy (sitl.vehicle_signing)
        msgs = sg.feed(port, p.framer, data) if sg.active[port] else \
            p.framer.messages(data, p.mav)
        self.stats["bad_data"] += p.framer.bad - bad
        for msg in msgs:
            self.dispatch(port, msg)
        if sg.enabled:
            sg.log_refusals(self.sysid(), now)

    def dispatch(self, port: int, msg: Any) -> None:
        """One message to its handler (counted; unknown ids and our own echoes ignored)."""
        mid = msg.get_msgId()
        if mid < 0 or msg.get_type() == "BAD_DATA":
            self.stats["bad_data"] += 1
            return
        self.stats["frames"] += 1
        handler = self.handlers.get(mid)
        # Only our own frames echoed back are dropped (MAVLink_routing::check_and_forward): a
        # companion computer shares the vehicle's sysid with its own component id.
        if handler is None or (msg.get_srcSystem(), msg.get_srcComponent()) == (self.sysid(), 1):
            self.stats["ignored"] += 1
            return
        handler(port, msg)

    def for_me(self, msg: Any, with_component: bool = True) -> bool:
        """Whether ``msg`` targets this vehicle (and its autopilot component); counted if not."""
        ts = msg.target_system
        ok = ts in (0, self.sysid()) and (not with_component or msg.target_component in (0, 1))
        if not ok:
            self.stats["not_for_us"] += 1
        return ok

    def on_setup_signing(self, port: int, msg: Any, armed: bool) -> None:
        """SETUP_SIGNING (it got here past this port's signing policy): a new key, refused
        while ``armed``."""
        if not self.for_me(msg):
            return
        if armed:
            p = self.ports[port]
            self.queue(port, p.mav.statustext_encode(
                M.MAV_SEVERITY_WARNING, b"ERROR: Won't setup signing when armed"))
            self.stats["refused"] += 1
            return
        self.signing.setup(bytes(msg.secret_key), msg.initial_timestamp)

    # ---- outgoing
    def queue(self, port: int, msg: Any) -> None:
        """``msg`` packed (signed when the port signs) onto ``port``'s output."""
        p = self.ports[port]
        p.out += msg.pack(p.mav)
        p.mav.seq = (p.mav.seq + 1) % 256  # as MAVLink.send() does; pack() alone does not

    def ack(self, port: int, command: int, result: int, target: tuple[int, int]) -> None:
        """A COMMAND_ACK on ``port`` to ``target`` (system, component)."""
        self.queue(port, self.ports[port].mav.command_ack_encode(command, result, 0, 0, *target))

    def text(self, severity: int, text: str) -> None:
        """A STATUSTEXT out of every port (cut to the field's 50 characters)."""
        for i, p in enumerate(self.ports):
            self.queue(i, p.mav.statustext_encode(severity, text[:50].encode()))

    def outgoing(self, port: int) -> bytes:
        """The bytes queued on ``port``; the queue is emptied."""
        p = self.ports[port]
        data = bytes(p.out)
        p.out.clear()
        return data

    def pending(self) -> bool:
        """Whether any port has bytes queued."""
        return any(p.out for p in self.ports)

    def set_sysid(self, sysid: int) -> None:
        """Send as ``sysid`` from now on."""
        for p in self.ports:
            p.mav.srcSystem = sysid

    # ---- streams
    def schedule_boot(self, boot_at: float) -> None:
        """What every port sends from boot (at ``boot_at``): HEARTBEAT at 1 Hz, and the
        streams its stream-rate parameters ask for."""
        for i, port in enumerate(self.ports):
            port.intervals[M.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
            port.due[M.MAVLINK_MSG_ID_HEARTBEAT] = boot_at
            for stream in vp.STREAM_NAMES:
                self.apply_stream_rate(i, stream, self.stream_rate(i, stream))

    def set_interval(self, port: int, msgid: int, interval: float) -> None:
        """Send ``msgid`` on ``port`` every ``interval`` s (<= 0: stop); an unchanged interval
        keeps its phase."""
        p = self.ports[port]
        if interval <= 0.0:
            p.intervals.pop(msgid, None)
            p.due.pop(msgid, None)
            return
        if p.intervals.get(msgid) == interval:
            return  # unchanged: keep the phase
        p.intervals[msgid] = interval
        # first one at the next tick; the phase follows from there
        p.due[msgid] = self.first_due()
        self._due_min = -math.inf

    def apply_stream_rate(self, port: int, stream: str, rate: float) -> None:
        """A stream group's rate (Hz) on ``port``, as its stream-rate parameter sets it."""
        iv = vp.stream_interval_s(rate)
        for msgid in vp.STREAM_MESSAGES[stream]:
            self.set_interval(port, msgid, iv)

    def stream_rate(self, port: int, stream: str) -> float:
        """The stream group's rate parameter on ``port``."""
        return self.params[vp.stream_param_name(self.style, port, stream)]

    def next_due(self) -> float:
        """The earliest stream message due on any port (inf: none)."""
        t = math.inf
        for p in self.ports:
            if p.due:
                t = min(t, min(p.due.values()))
        return t

    def due_streams(self, t: float) -> Iterable[tuple[int, int]]:
        """(port, message id) of every stream message due at ``t``, each rescheduled."""
        if t + 1e-9 < self._due_min:
            return
        for i, p in enumerate(self.ports):
            if not p.due:
                continue
            for msgid, due in list(p.due.items()):
                if due > t + 1e-9:
                    continue
                iv = p.intervals[msgid]
                nxt = due + iv
                p.due[msgid] = nxt if nxt > t + 1e-9 else t + iv
                yield i, msgid
        self._due_min = min((min(p.due.values()) for p in self.ports if p.due),
                            default=math.inf)

    def on_request_data_stream(self, port: int, msg: Any) -> None:
        """REQUEST_DATA_STREAM: a stream group's rate, stored in its parameter."""
        if not self.for_me(msg):
            return
        if msg.start_stop == 0:
            freq = 0
        elif msg.start_stop == 1:
            freq = msg.req_message_rate
        else:
            return
        if msg.req_stream_id == M.MAV_DATA_STREAM_ALL:
            streams = [s for s in vp.STREAM_NAMES if s != "PARAMS"]
        elif msg.req_stream_id in vp.DATA_STREAM_IDS:
            streams = [vp.DATA_STREAM_IDS[msg.req_stream_id]]
        else:
            return
        for stream in streams:
            self.params.store(vp.stream_param_name(self.style, port, stream), freq)
            self.apply_stream_rate(port, stream, freq)

    def cmd_set_message_interval(self, port: int, msgid: int, interval_us: int) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL (-1 stops, 0 restores the stream-rate default)."""
        if msgid not in SUPPORTED_MESSAGES:
            return M.MAV_RESULT_FAILED
        if interval_us == 0:
            # "default rate": the message's stream-group rate (HEARTBEAT: 1 Hz)
            if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
                interval = 1.0
            elif msgid in vp.MESSAGE_STREAM:
                interval = vp.stream_interval_s(self.stream_rate(port, vp.MESSAGE_STREAM[msgid]))
            else:
                return M.MAV_RESULT_FAILED
        elif interval_us == -1:
            interval = 0.0
        elif interval_us < 1000:
            interval = 0.001
        else:
            interval = min(interval_us // 1000, 60000) / 1000.0
        self.set_interval(port, msgid, interval)
        return M.MAV_RESULT_ACCEPTED

    def cmd_get_message_interval(self, port: int, msgid: int) -> int:
        """MAV_CMD_GET_MESSAGE_INTERVAL: a MESSAGE_INTERVAL before the ack."""
        if msgid not in SUPPORTED_MESSAGES:
            interval_us = 0
        else:
            iv = self.ports[port].intervals.get(msgid, 0.0)
            interval_us = round(iv * 1e6) if iv > 0 else -1
        p = self.ports[port]
        # the field is uint16: ArduPilot's C call truncates the id it was asked about
        self.queue(port, p.mav.message_interval_encode(msgid & 0xFFFF, interval_us))
        return M.MAV_RESULT_ACCEPTED

    # ---- parameters (GCS_Param)
    def set_param(self, name: str, value: float) -> None:
        """Store a parameter and do what it changes (the sysid sent as, a stream's rate)."""
        stored = self.params.store(name, value)
        if name == "SYSID_THISMAV":
            self.set_sysid(self.sysid())
        elif name in self.params.streams:
            port, stream = self.params.streams[name]
            self.apply_stream_rate(port, stream, stored)
        self.param_changed(name)

    def param_value(self, port: int, name: str) -> None:
        """PARAM_VALUE of a served parameter on ``port``."""
        self.queue(port, self.served.value_message(self.ports[port].mav, name))

    def param_value_all(self, name: str) -> None:
        """PARAM_VALUE of a served parameter out of every port (after a PARAM_SET)."""
        for i in range(len(self.ports)):
            self.param_value(i, name)

    def on_param_request_list(self, port: int, msg: Any) -> None:
        """PARAM_REQUEST_LIST: every served parameter, in index order."""
        if self.for_me(msg):
            for name in self.served.order:
                self.param_value(port, name)

    def on_param_request_read(self, port: int, msg: Any) -> None:
        """PARAM_REQUEST_READ by index (>= 0) or name; nothing for one there is not."""
        if not self.for_me(msg):
            return
        name = self.served.lookup(msg.param_index, msg.param_id)
        if name is not None:
            self.param_value(port, name)

    def on_param_set(self, port: int, msg: Any) -> None:
        """PARAM_SET (ArduPilot's parameters): stored and reported out of every port."""
        if not self.for_me(msg):
            return
        name, value = msg.param_id, msg.param_value
        if name not in self.params or math.isnan(value) or math.isinf(value) or \
                (name == "SYSID_THISMAV" and not 1 <= round(value) <= 255):
            self.stats["invalid"] += 1
            return
        self.set_param(name, value)
        self.param_value_all(name)
