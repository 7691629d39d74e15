"""The agent's vehicle behind one small interface, with two backends.

The agent core (``onboard.agent.Agent``) asks four things of its vehicle: bring it up (streams,
a mode the agent may command in, arm -- retried while pre-arm checks fail -- and take off to
the deployment altitude), fly to a point (``goto(now, east, north, alt)``), and report what it
does.  Reports are :data:`VehicleEvent` values handed to ``Agent.on_vehicle(event, now)``:

=============== ===========================================================================
``Heartbeat``   the autopilot is alive; armed, its mode, and whether the agent may command
                in that mode (``guided``: ArduCopter GUIDED, PX4 OFFBOARD)
``Position``    east/north of the swarm's shared origin (``onboard.geo``) from the global
                position (``GLOBAL_POSITION_INT``), and the height above home
``Clock``       Unix time of the autopilot's GPS-derived clock (``SYSTEM_TIME``): the period
                clock all vehicles share
``Bringup``     a bring-up step done: ``"armed"``, ``"takeoff accepted"`` or ``"no takeoff"``
``Refused``     a bring-up command was refused (counted; the backend retries it)
=============== ===========================================================================

Backends:

* :class:`MavlinkAutopilot` (``backend = "mavlink"``; ArduPilot): sans-IO, bytes on the
  agent's ``"autopilot"`` port.  ``MAV_CMD_SET_MESSAGE_INTERVAL`` for the streams (real
  ArduPilot sends none until asked), ``MAV_CMD_DO_SET_MODE`` GUIDED, arm, ``NAV_TAKEOFF``, each
  a ``COMMAND_LONG`` retried until acknowledged (``onboard.mavio.CommandQueue``); setpoints as
  ``SET_POSITION_TARGET_GLOBAL_INT`` (relative altitude, position only).
* :class:`MavsdkAutopilot` (``backend = "mavsdk"``; PX4 style): MAVSDK is asynchronous and
  owns its connection, so it lives at the runtime level: :func:`run_mavsdk` drives ``action``
  (arm, takeoff), ``offboard`` position setpoints (``set_position_global``, relative
  altitude) and ``telemetry`` subscriptions (position, armed, flight mode, Unix epoch time),
  and feeds the core the same events.  The core's ``goto`` only records the target; MAVSDK
  re-sends offboard setpoints at 20 Hz itself.

  Against ArduCopter (the simulated vehicle, or real SITL), MAVSDK maps its offboard mode to
  GUIDED: ``offboard.start()`` switches the vehicle to GUIDED and the offboard setpoints
  arrive as ``SET_POSITION_TARGET_GLOBAL_INT``, which ArduCopter obeys only in GUIDED while
  flying; MAVSDK reports GUIDED as ``FlightMode.OFFBOARD``.  ``offboard.stop()`` would switch
  to LOITER (MAVSDK's HOLD), so on ArduPilot the backend leaves the vehicle in GUIDED when the
  agent stops (it holds the last target, as with the pymavlink backend); on PX4 it calls
  ``offboard.stop()`` (HOLD), since PX4 treats a setpoint stream that ends as a failsafe.
  PX4 takes off in its TAKEOFF mode and then holds (HOLD): until offboard has started, those
  modes count as the agent's own (``guided``), so the core does not mistake its own takeoff
  for a pilot taking over.

Neither backend ever disarms.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from onboard.mavio import CommandQueue, MavPort

log = logging.getLogger(__name__)
M = mavlink2
#: ArduCopter's GUIDED custom mode.
GUIDED = 4
#: Streams the pymavlink backend asks for (message id -> Hz).
STREAMS = {M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
           M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0}
POS_MASK = 0b0000_1111_1111_1000  # SET_POSITION_TARGET: position only
BACKENDS = ("mavlink", "mavsdk")


@dataclass(frozen=True)
class Heartbeat:
    """The autopilot's heartbeat: armed, mode, and whether the agent may command in it.

    ``mode`` is the autopilot's custom mode (pymavlink backend; ArduCopter GUIDED = 4) or
    MAVSDK's ``FlightMode`` value (MAVSDK backend; OFFBOARD = 7, which ArduCopter GUIDED reads as).
    """

    armed: bool
    mode: int
    guided: bool


@dataclass(frozen=True)
class Position:
    """Metres east/north of the shared origin, and metres above home."""

    east: float
    north: float
    rel_alt: float


@dataclass(frozen=True)
class Clock:
    """Unix time (s) on the autopilot's GPS-derived clock."""

    unix_s: float


@dataclass(frozen=True)
class Bringup:
    """A bring-up step done: "armed", "takeoff accepted" or "no takeoff"."""

    step: str


@dataclass(frozen=True)
class Refused:
    """A bring-up command refused by the vehicle (e.g. arming while the EKF warms up)."""

    command: str
    result: int


VehicleEvent = Heartbeat | Position | Clock | Bringup | Refused


class Autopilot(Protocol):
    """What the agent core asks of its vehicle (see the module docstring)."""

    def start_bringup(self, now: float, altitude_m: float, takeoff: bool) -> None:
        """Streams, mode, arm (retried while refused), takeoff to ``altitude_m``."""

    def goto(self, now: float, east: float, north: float, alt: float) -> None:
        """Fly to ``east``/``north`` of the shared origin at ``alt`` m above home."""

    def poll(self, now: float) -> None:
        """Send what is due (command retries)."""

    def deadline(self) -> float:
        """Next time :meth:`poll` has something to do."""


def valid_latlon_e7(lat: int, lon: int) -> bool:
    """A GLOBAL_POSITION_INT latitude/longitude (1e-7 deg) that can be a place on Earth."""
    return abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000


_COMMAND_NAMES = {M.MAV_CMD_SET_MESSAGE_INTERVAL: "set_message_interval",
                  M.MAV_CMD_DO_SET_MODE: "set_mode", M.MAV_CMD_COMPONENT_ARM_DISARM: "arm",
                  M.MAV_CMD_NAV_TAKEOFF: "takeoff", M.MAV_CMD_REQUEST_MESSAGE: "request"}


class MavlinkAutopilot:
    """The pymavlink/ArduPilot backend: sans-IO, on the agent's ``"autopilot"`` :class:`MavPort`.

    :meth:`feed` parses the port's bytes and returns the events in message order; everything it
    sends is queued on the port, which the agent drains in ``run``.
    """

    def __init__(self, port: MavPort, sysid: int, origin: Geodetic) -> None:
        self.port = port
        self.sysid = sysid
        self.origin = origin
        self.commands = CommandQueue(port, sysid)
        self.texts: deque[str] = deque(maxlen=100)   # the vehicle's last STATUSTEXTs
        self.invalid = 0                               # positions no place on Earth has
        #: the autopilot's latest boot time (``time_boot_ms`` of any message carrying it) and
        #: how many came: the runtime follows this clock (``onboard.clock``)
        self.boot_s: float | None = None
        self.boot_samples = 0
        self._out: list[VehicleEvent] = []

    def feed(self, data: bytes, now: float) -> list[VehicleEvent]:
        """Bytes from the autopilot; the events they carry, in order."""
        out: list[VehicleEvent] = []
        for m in self.port.feed(data, now):
            out += self.handle(m, now)
        return out

    def handle(self, m: Any, now: float) -> list[VehicleEvent]:
        """One parsed message from the autopilot; the events it carries."""
        if m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
            return []
        self._out = []
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self.boot_s = tb * 1e-3
            self.boot_samples += 1
        n_refused = len(self.commands.refused)
        self.commands.handle(m, now)   # acks: on_done callbacks append Bringup events
        if len(self.commands.refused) > n_refused:
            cmd, result = self.commands.refused[-1]
            self._out.append(Refused(_COMMAND_NAMES.get(cmd, str(cmd)), result))
        kind = m.get_type()
        if kind == "HEARTBEAT":
            mode = int(m.custom_mode)
            self._out.append(Heartbeat(bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED), mode,
                                       mode == GUIDED))
        elif kind == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:
                return self._out   # ArduPilot sends 0/0 until its EKF has a position
            if not valid_latlon_e7(m.lat, m.lon):
                self.invalid += 1  # INT32_MIN is what a C autopilot sends for NaN
                return self._out
            n, e, _ = geodetic_to_ned(self.origin, m.lat * 1e-7, m.lon * 1e-7, 0.0)
            if math.isfinite(n) and math.isfinite(e):
                self._out.append(Position(e, n, m.relative_alt * 1e-3))
        elif kind == "SYSTEM_TIME" and m.time_unix_usec > 0:
            self._out.append(Clock(m.time_unix_usec * 1e-6))
        elif kind == "STATUSTEXT":
            self.texts.append(m.text)
        return self._out

    def _done(self, step: str) -> Callable[[float], None]:
        return lambda _t: self._out.append(Bringup(step))

    def start_bringup(self, now: float, altitude_m: float, takeoff: bool) -> None:
        """Queue the bring-up commands (sent one at a time, each until acknowledged)."""
        q = self.commands
        for mid, hz in STREAMS.items():
            q.push(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
        if not takeoff:
            q.push(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME,
                   on_done=self._done("no takeoff"))
            return
        q.push(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        q.push(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, on_done=self._done("armed"))
        q.push(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m,
               on_done=self._done("takeoff accepted"))

    def goto(self, now: float, east: float, north: float, alt: float) -> None:
        """``SET_POSITION_TARGET_GLOBAL_INT``, position only, altitude above home."""
        g = ned_to_geodetic(self.origin, north, east, 0.0)
        self.port.send(M.MAVLink_set_position_target_global_int_message(
            int(now * 1000) & 0xFFFFFFFF, self.sysid, 1,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_MASK, round(g.lat * 1e7),
            round(g.lon * 1e7), alt, 0, 0, 0, 0, 0, 0, 0, 0), now)

    def poll(self, now: float) -> None:
        """(Re)send the command in flight when due."""
        self.commands.poll(now)

    def deadline(self) -> float:
        """When the command in flight is due to be (re)sent."""
        return self.commands.next_deadline()


# ---------------------------------------------------------------------------------------------
# MAVSDK
def mavsdk_url(conn: str) -> str:
    """A pymavlink connection string as MAVSDK's (``udpout:H:P`` -> ``udpout://H:P``, ...).

    Serial ports: ``/dev/ttyUSB0:57600`` or ``/dev/ttyUSB0,57600`` -> ``serial:///dev/ttyUSB0:57600``.
    """
    if "://" in conn:
        return conn
    for pym, sdk in (("udpout:", "udpout://"), ("udpin:", "udpin://"), ("udp:", "udpin://"),
                     ("tcpin:", "tcpin://"), ("tcp:", "tcpout://")):
        if conn.startswith(pym):
            return sdk + conn[len(pym):]
    dev, _, baud = conn.replace(",", ":").rpartition(":")
    if dev and baud.isdigit():
        return f"serial://{dev}:{baud}"
    return f"serial://{conn}:57600"


@dataclass
class MavsdkOptions:
    """Timing of the MAVSDK bring-up (wall seconds)."""

    connect_timeout_s: float = 30.0
    arm_retry_s: float = 1.0
    position_hz: float = 4.0
    clock_hz: float = 1.0


class MavsdkAutopilot:
    """The MAVSDK backend's sans-IO half: what the core asked for, read by :func:`run_mavsdk`."""

    def __init__(self, options: MavsdkOptions | None = None) -> None:
        self.options = options or MavsdkOptions()
        self.bringup: tuple[float, bool] | None = None   # (altitude, takeoff) once asked
        self.target: tuple[float, float, float] | None = None
        self.target_seq = 0
        self.texts: deque[str] = deque(maxlen=100)
        self.counters = {"arm_refused": 0, "setpoints_sent": 0}
        self.offboard_started = False
        self.wake = asyncio.Event()

    def start_bringup(self, now: float, altitude_m: float, takeoff: bool) -> None:
        """Recorded; :func:`run_mavsdk` carries it out."""
        self.bringup = (altitude_m, takeoff)
        self._kick()

    def goto(self, now: float, east: float, north: float, alt: float) -> None:
        """Recorded; :func:`run_mavsdk` sends it as an offboard setpoint when it changes."""
        t = (east, north, alt)
        if t != self.target:
            self.target = t
            self.target_seq += 1
            self._kick()

    def poll(self, now: float) -> None:
        """Nothing: the driver task does the sending."""

    def deadline(self) -> float:
        """Never: the driver task does the sending."""
        return math.inf

    def _kick(self) -> None:
        self.wake.set()


#: Sink for vehicle events: ``sink(event)``; the runtime stamps them with its clock.
EventSink = Callable[[VehicleEvent], None]


async def run_mavsdk(backend: MavsdkAutopilot, conn: str, origin: Geodetic, sink: EventSink,
                     stop: asyncio.Event) -> None:
    """Connect with MAVSDK and serve ``backend`` until ``stop`` is set.

    Raises ``RuntimeError`` when no autopilot answers within ``connect_timeout_s``.
    """
    from mavsdk import Autopilot, ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionGlobalYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    opts = backend.options
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(mavsdk_url(conn))
        system = await mavsdk.first_autopilot(timeout_s=opts.connect_timeout_s)
        if system is None:
            raise RuntimeError(f"MAVSDK: no autopilot on {mavsdk_url(conn)} within "
                               f"{opts.connect_timeout_s:g} s")
        px4 = int(await system.autopilot_type()) == int(Autopilot.PX4)
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        state: dict[str, Any] = {"armed": False, "mode": FlightMode.UNKNOWN, "rel_alt": None}
        own_modes = {FlightMode.OFFBOARD, FlightMode.TAKEOFF, FlightMode.HOLD}

        def guided(mode: Any) -> bool:
            if backend.offboard_started:
                return mode == FlightMode.OFFBOARD
            return mode in own_modes

        async def heartbeats() -> None:
            # Telemetry updates armed and flight mode on every HEARTBEAT: the liveness signal.
            async for mode in tel.subscribe_flight_mode():
                state["mode"] = mode
                sink(Heartbeat(state["armed"], int(mode), guided(mode)))

        async def armed() -> None:
            async for a in tel.subscribe_armed():
                state["armed"] = bool(a)

        async def positions() -> None:
            async for p in tel.subscribe_position():
                if p.latitude_deg == 0.0 and p.longitude_deg == 0.0:
                    continue   # no fix yet
                n, e, _ = geodetic_to_ned(origin, p.latitude_deg, p.longitude_deg, 0.0)
                state["rel_alt"] = float(p.relative_altitude_m)
                if math.isfinite(n) and math.isfinite(e):
                    sink(Position(e, n, state["rel_alt"]))

        async def clock() -> None:
            async for usec in tel.subscribe_unix_epoch_time():
                if usec > 0:
                    sink(Clock(usec * 1e-6))

        async def texts() -> None:
            async for s in tel.subscribe_status_text():
                backend.texts.append(s.text)

        tasks = [asyncio.create_task(c()) for c in (heartbeats, armed, positions, clock, texts)]

        async def bring_up(altitude: float, takeoff: bool) -> None:
            # MAVSDK asks for no streams by itself (docs/design.md, "MAVSDK and streams"): ask,
            # as the pymavlink backend does.
            for setter, hz in ((tel.set_rate_position, opts.position_hz),
                               (tel.set_rate_unix_epoch_time, opts.clock_hz)):
                with contextlib.suppress(Exception):
                    await setter(hz)
            if not takeoff:
                sink(Bringup("no takeoff"))
                return
            while not stop.is_set():
                try:
                    await act.arm()
                    break
                except ActionError:
                    backend.counters["arm_refused"] += 1
                    sink(Refused("arm", M.MAV_RESULT_FAILED))
                    await _sleep_or(stop, opts.arm_retry_s)
            if stop.is_set():
                return
            sink(Bringup("armed"))
            await act.set_takeoff_altitude(altitude)
            while not stop.is_set():
                try:
                    await act.takeoff()
                    break
                except ActionError:
                    sink(Refused("takeoff", M.MAV_RESULT_FAILED))
                    await _sleep_or(stop, opts.arm_retry_s)
            # A heartbeat from before the takeoff's mode change must not read as a pilot's.
            t_end = time.monotonic() + 5.0
            while not guided(state["mode"]) and time.monotonic() < t_end and not stop.is_set():
                await asyncio.sleep(0.05)
            sink(Bringup("takeoff accepted"))

        sent_seq = 0
        try:
            while not stop.is_set():
                if backend.bringup is not None:
                    alt, takeoff = backend.bringup
                    backend.bringup = None
                    await bring_up(alt, takeoff)
                if backend.target is not None and backend.target_seq != sent_seq:
                    sent_seq = backend.target_seq
                    east, north, alt = backend.target
                    g = ned_to_geodetic(origin, north, east, 0.0)
                    await off.set_position_global(PositionGlobalYaw(
                        g.lat, g.lon, alt, 0.0, PositionGlobalYaw.AltitudeType.REL_HOME))
                    backend.counters["setpoints_sent"] += 1
                    if not backend.offboard_started:
                        try:
                            await off.start()
                            backend.offboard_started = True
                        except OffboardError as e:
                            log.warning("MAVSDK: offboard start refused: %s", e)
                            sent_seq = 0   # try again with the next wake-up
                backend.wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(backend.wake.wait(), 0.5)
        finally:
            if px4 and backend.offboard_started:
                with contextlib.suppress(Exception):
                    await off.stop()
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t


async def _sleep_or(stop: asyncio.Event, seconds: float) -> None:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), seconds)
