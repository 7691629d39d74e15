"""A scripted companion computer for the fast simulator: brings its vehicle up and hovers.

It does what the onboard agent's start-up does, and nothing more: heartbeat to the autopilot,
ask for the telemetry streams, GUIDED, arm (retried while pre-arm checks fail), take off to the
deployment altitude; and on every radio port, a 1 Hz heartbeat (so the SiK radio reports
``RADIO_STATUS``) and a record of the last report.  Benchmarks and harness tests use it as the
load a team of hovering vehicles puts on the simulator.  Sans-IO: bytes and time in, bytes out.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mavio import FrameSink
from sitl.mavclient import CommandQueue, MavPort

M = mavlink2
#: MAV_COMP_ID_ONBOARD_COMPUTER
COMPANION_COMPID = 191
#: Streams an agent needs (message id -> Hz): its position, health and the shared clock.
DEFAULT_STREAMS: dict[int, float] = {
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
AUTOPILOT = "autopilot"


@dataclass
class RadioPortState:
    """What one radio port has seen."""

    reports: int = 0
    last: dict[str, int] = field(default_factory=dict)
    messages: int = 0


class HoverCompanion:
    """One vehicle's companion: an autopilot port and radio ports named by the caller."""

    def __init__(self, sysid: int, radio_ports: list[str], altitude_m: float = 20.0,
                 streams: Mapping[int, float] | None = None, takeoff: bool = True,
                 tlogs: Callable[[str], FrameSink] | None = None) -> None:
        """``tlogs(port)``: where that port records its frames (the runtime's
        ``onboard.tlog.TlogFiles``); none by default."""
        self.sysid = sysid
        self.altitude_m = altitude_m
        self.streams = dict(DEFAULT_STREAMS if streams is None else streams)
        self.takeoff = takeoff
        self.state = "wait_heartbeat"
        self.ports: dict[str, MavPort] = {}
        for name in [AUTOPILOT, *radio_ports]:
            self.ports[name] = MavPort(sysid, COMPANION_COMPID,
                                       tlogs(name) if tlogs is not None else None)
        self.radio = {name: RadioPortState() for name in radio_ports}
        self.commands = CommandQueue(self.ports[AUTOPILOT], sysid)
        self.relative_alt_m: float | None = None
        self._next_hb = 0.0

    def deadline(self) -> float:
        """Next time this companion has something to send."""
        return min(self._next_hb, self.commands.next_deadline())

    def run(self, now: float) -> dict[str, bytes]:
        """Advance to ``now``; bytes to send per port."""
        if now >= self._next_hb:
            hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER,
                                             M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3)
            for port in self.ports.values():
                port.send(hb, now)
            self._next_hb = now + 1.0
        self.commands.poll(now)
        out = {}
        for name, port in self.ports.items():
            data = port.take()
            if data:
                out[name] = data
        return out

    def deliver(self, port: str, data: bytes, now: float) -> None:
        """Bytes received on ``port``."""
        msgs = self.ports[port].feed(data, now)
        if port == AUTOPILOT:
            for m in msgs:
                self._autopilot(m, now)
            return
        st = self.radio[port]
        st.messages += len(msgs)
        for m in msgs:
            if m.get_type() == "RADIO_STATUS":
                st.reports += 1
                st.last = {k: getattr(m, k) for k in ("rssi", "remrssi", "noise", "remnoise",
                                                      "txbuf", "rxerrors", "fixed")}

    def _autopilot(self, m: Any, now: float) -> None:
        if m.get_srcSystem() != self.sysid:
            return
        self.commands.handle(m, now)
        kind = m.get_type()
        if kind == "HEARTBEAT" and self.state == "wait_heartbeat" and m.get_srcComponent() == 1:
            self.state = "setup"
            for msg_id, hz in self.streams.items():
                self.commands.push(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            if self.takeoff:
                q = self.commands
                q.push(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
                q.push(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                q.push(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.altitude_m,
                       on_done=lambda t: setattr(self, "state", "climb"))
            else:
                self.state = "ready"
        elif kind == "GLOBAL_POSITION_INT":
            self.relative_alt_m = m.relative_alt * 1e-3
            if self.state == "climb" and self.relative_alt_m >= self.altitude_m - 0.5:
                self.state = "hover"

    @property
    def hovering(self) -> bool:
        """Airborne at the deployment altitude."""
        return self.state == "hover"
