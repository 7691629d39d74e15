"""The agent's vehicle behind one small interface, with two backends.

The agent core (``onboard.agent.Agent``) asks four things of its vehicle: bring it up (streams,
a mode the agent may command in, arm -- retried while pre-arm checks fail -- and take off to
the deployment altitude), fly to a point (``goto(now, east, north, alt)``), and report what it
does.  Reports are :data:`VehicleEvent` values handed to ``Agent.on_vehicle(event, now)``:

=============== ===========================================================================
``Heartbeat``   the autopilot is alive; armed, its mode (number and the autopilot's own
                name, ``onboard.modes``), and whether the agent may command in it
                (:class:`ModeHandshake`: ArduCopter GUIDED, PX4 OFFBOARD)
``Position``    east/north of the swarm's shared origin (``onboard.geo``) from the global
                position (``GLOBAL_POSITION_INT``), and the height above home
``Clock``       Unix time of the autopilot's clock (``SYSTEM_TIME``)
``Landed``      the autopilot's landed state (``EXTENDED_SYS_STATE``): the takeoff is over
                by the autopilot's own account
``Bringup``     a bring-up step done: ``"armed"``, ``"takeoff accepted"`` or ``"no takeoff"``;
                ``"not taken"``: armed by another (a pilot) before the agent's own arming
``Refused``     a bring-up command was refused (counted; the backend retries it)
=============== ===========================================================================

Both backends read the vehicle the same way, with :class:`VehicleReader` on the link's MAVLink
messages.

* :class:`MavlinkAutopilot` (``backend = "mavlink"``; ArduPilot): sans-IO, bytes on the
  agent's ``"autopilot"`` port.  ``MAV_CMD_SET_MESSAGE_INTERVAL`` for the streams (real
  ArduPilot sends none until asked), ``MAV_CMD_DO_SET_MODE`` GUIDED, arm, ``NAV_TAKEOFF``, each
  a ``COMMAND_LONG`` retried until acknowledged (``onboard.mavio.CommandQueue``); setpoints as
  ``SET_POSITION_TARGET_GLOBAL_INT`` (relative altitude, which ArduCopter converts right;
  position only).  A PX4 on this backend is named in the log: PX4 is flown with MAVSDK.  With
  ``[autopilot] preflight = true``, ArduPilot's own fence and GCS failsafe are set and read
  back before arming (``onboard.ardupilot_setup``), and the backend heartbeats the autopilot
  as the GCS that failsafe is keyed on.
* :class:`MavsdkAutopilot` (``backend = "mavsdk"``; PX4, and ArduPilot too): MAVSDK owns its
  connection, so the runtime relays it (``onboard.mavsdk_relay``) and feeds the relayed bytes to
  the backend's reader; the driver task (``onboard.mavsdk_driver.run_mavsdk``, asyncio: the
  only part of a backend that does I/O) does the commanding: stream rates, on PX4 its own
  geofence and offboard-loss failsafe set and read back (``onboard.preflight``), arm, takeoff
  (PX4's ``MIS_TAKEOFF_ALT`` set for it and put back), and ``offboard`` position setpoints in
  AMSL from the home latched at arming (PX4 gets a relative-altitude target wrong; docs/design.md,
  "Autopilots").  MAVSDK re-sends the setpoint at 20 Hz while the vehicle is in OFFBOARD.  Against
  ArduCopter, ``offboard.start()`` switches to GUIDED and MAVSDK reports GUIDED as offboard.

Semantics per autopilot (docs/design.md, "Autopilots"): a mode change is a pilot's only after the
agent's own mode request has shown in a heartbeat; a vehicle given back (GUIDED / OFFBOARD) is
taken up again at its current position; on PX4, while a pilot has the vehicle, a hold setpoint
keeps streaming so that PX4 accepts the switch back to OFFBOARD.  At a stop the ArduPilot
vehicle stays in GUIDED holding its last target (with its GCS failsafe set, until that fires
``gcs_loss_s`` later) and PX4 is switched to HOLD (``offboard.stop()``; PX4 treats a setpoint
stream that ends as a failsafe).  Neither backend ever disarms, and after a failsafe neither
switches the vehicle back to the commanded mode: a vehicle found armed in another mode at
bring-up is the pilot's (``onboard.agent``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.ardupilot_setup import ArdupilotSetup
from onboard.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from onboard.mavio import CommandQueue, MavPort
from onboard.modes import is_commanded_mode, is_px4, mode_name
from onboard.preflight import AutopilotSafety, table_text
from onboard.protocol import AGENT_COMPID

log = logging.getLogger(__name__)
M = mavlink2
#: ArduCopter's GUIDED custom mode.
GUIDED = 4
#: Streams the pymavlink backend asks for (message id -> Hz).
STREAMS = {M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 4.0, M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
           M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0}
POS_MASK = 0b0000_1111_1111_1000  # SET_POSITION_TARGET: position only
BACKENDS = ("mavlink", "mavsdk")


@dataclass(frozen=True)
class Heartbeat:
    """The autopilot's heartbeat: armed, mode, and whether the agent may command in it.

    ``mode`` is the autopilot's ``custom_mode`` (ArduCopter GUIDED = 4; PX4 packs main and sub
    mode, ``onboard.modes``) and ``name`` the autopilot's own name of it (``GUIDED``,
    ``OFFBOARD``, ``AUTO.LOITER``).  ``guided`` is the backend's judgement
    (:class:`ModeHandshake`): the commanded mode, or a mode the agent's own request is still
    on its way out of.
    """

    armed: bool
    mode: int
    guided: bool
    name: str = ""
    autopilot: int = M.MAV_AUTOPILOT_ARDUPILOTMEGA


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
class Landed:
    """The autopilot's landed state (``EXTENDED_SYS_STATE``: ``MAV_LANDED_STATE_*``)."""

    state: int


@dataclass(frozen=True)
class Bringup:
    """A bring-up step done: "armed", "takeoff accepted" or "no takeoff"; or "not taken" (the
    vehicle was armed by another before the agent's own arming)."""

    step: str


@dataclass(frozen=True)
class Refused:
    """A bring-up command refused by the vehicle (e.g. arming while the EKF warms up)."""

    command: str
    result: int


VehicleEvent = Heartbeat | Position | Clock | Landed | Bringup | Refused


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
#: An own mode request not seen in a heartbeat after this long is no longer waited for.
MODE_CONFIRM_S = 5.0
#: A pre-flight check that failed is tried again after this long (s), as on PX4.
PREFLIGHT_RETRY_S = 5.0


class ModeHandshake:
    """Whether a heartbeat's mode leaves the agent in command, or is a pilot's.

    The commanded mode (ArduCopter GUIDED, PX4 OFFBOARD) always is.  Another mode is not (a
    pilot took over), except while the agent's own bring-up is under way: from
    :meth:`begin` (arming, takeoff: PX4 flies AUTO.TAKEOFF then AUTO.LOITER on its own) until
    a heartbeat shows the commanded mode.  A heartbeat sent before the switch took effect is
    then not mistaken for a pilot's.  PX4 acknowledges every DO_SET_MODE ACCEPTED at once and
    only then gives commander's real answer, so an acknowledged request proves nothing: one
    not seen in a heartbeat ``confirm_s`` after it was made is :meth:`overdue`, and the
    backend asks again.
    """

    def __init__(self, confirm_s: float = MODE_CONFIRM_S) -> None:
        self.confirm_s = confirm_s
        self.pending = False
        self.requested_at: float | None = None
        self.confirmed = False          # the commanded mode has been seen

    def begin(self) -> None:
        """The agent's bring-up starts: its own mode changes follow."""
        self.pending, self.requested_at = True, None

    def cancel(self) -> None:
        """The agent's own mode change will not come (the vehicle is someone else's)."""
        self.pending, self.requested_at = False, None

    def request(self, now: float) -> None:
        """The agent asked for the commanded mode at ``now``."""
        self.pending = True
        self.requested_at = now

    def guided(self, commanded: bool, now: float) -> bool:
        """Whether the agent may command, given a heartbeat (in the commanded mode or not)."""
        if commanded:
            self.pending, self.confirmed = False, True
            return True
        return self.pending

    def overdue(self, now: float) -> bool:
        """The agent's request has not shown in a heartbeat within ``confirm_s``."""
        return self.pending and self.requested_at is not None and \
            now - self.requested_at >= self.confirm_s


class VehicleReader:
    """The autopilot's telemetry, read from its MAVLink messages: the events, and its state.

    Both backends read the vehicle this way (with MAVSDK, from the relayed link), so positions,
    modes and clock mean the same whichever flies it.
    """

    def __init__(self, sysid: int, origin: Geodetic) -> None:
        self.sysid = sysid
        self.origin = origin
        self.handshake = ModeHandshake()
        self.texts: deque[str] = deque(maxlen=100)   # the vehicle's last STATUSTEXTs
        self.invalid = 0                               # positions no place on Earth has
        #: the autopilot's latest boot time (``time_boot_ms`` of any message carrying it) and
        #: how many came: the runtime follows this clock (``onboard.clock``)
        self.boot_s: float | None = None
        self.boot_samples = 0
        self.autopilot: int | None = None              # HEARTBEAT's MAV_AUTOPILOT
        self.custom_mode: int | None = None
        self.armed = False
        self.landed_state: int | None = None
        self.landed_reports = 0
        self.home: Geodetic | None = None              # HOME_POSITION (AMSL altitude)
        self.home_latched: Geodetic | None = None      # the one setpoints refer to
        self.latch_next_home = False                   # latch the next one (after arming)
        self.global_pos: Geodetic | None = None        # latest GLOBAL_POSITION_INT (AMSL)
        self.rel_alt: float | None = None

    def latch_home(self) -> Geodetic | None:
        """The home setpoints are given from: the first HOME_POSITION after arming (the
        backend sets ``latch_next_home``), else the home at the first call while armed (None
        while there is no home).  AMSL setpoints stay put where PX4 corrects its home in
        flight."""
        if self.home_latched is None and self.armed and self.home is not None:
            self.home_latched = self.home
        return self.home_latched if self.home_latched is not None else self.home

    @property
    def px4(self) -> bool:
        """Whether the autopilot is PX4 (from its heartbeat)."""
        return self.autopilot is not None and is_px4(self.autopilot)

    @property
    def mode_name(self) -> str:
        """The autopilot's name of its current mode ("" before a heartbeat)."""
        if self.autopilot is None or self.custom_mode is None:
            return ""
        return mode_name(self.autopilot, self.custom_mode)

    def in_commanded_mode(self) -> bool:
        """Whether the last heartbeat showed the mode the agent commands in."""
        return self.autopilot is not None and self.custom_mode is not None and \
            is_commanded_mode(self.autopilot, self.custom_mode)

    def handle(self, m: Any, now: float) -> list[VehicleEvent]:
        """One parsed message; the events it carries (none from another system/component)."""
        if m.get_srcSystem() != self.sysid or m.get_srcComponent() != 1:
            return []
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None:
            self.boot_s = tb * 1e-3
            self.boot_samples += 1
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if m.autopilot == M.MAV_AUTOPILOT_INVALID:
                return []   # (a gimbal or camera on the autopilot's component id)
            self.autopilot, self.custom_mode = int(m.autopilot), int(m.custom_mode)
            self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            guided = self.handshake.guided(self.in_commanded_mode(), now)
            return [Heartbeat(self.armed, self.custom_mode, guided, self.mode_name,
                              self.autopilot)]
        if kind == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:
                return []   # ArduPilot sends 0/0 until its EKF has a position
            if not valid_latlon_e7(m.lat, m.lon):
                self.invalid += 1  # INT32_MIN is what a C autopilot sends for NaN
                return []
            n, e, _ = geodetic_to_ned(self.origin, m.lat * 1e-7, m.lon * 1e-7, 0.0)
            if math.isfinite(n) and math.isfinite(e):
                self.global_pos = Geodetic(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                # above the home the setpoints refer to, once latched (PX4 moves its home's
                # altitude for two minutes after takeoff, and relative_alt with it)
                h = self.home_latched
                self.rel_alt = m.relative_alt * 1e-3 if h is None else m.alt * 1e-3 - h.alt
                return [Position(e, n, self.rel_alt)]
        elif kind == "SYSTEM_TIME" and m.time_unix_usec > 0:
            return [Clock(m.time_unix_usec * 1e-6)]
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(m.landed_state)
            self.landed_reports += 1
            return [Landed(self.landed_state)]
        elif kind == "HOME_POSITION":
            if valid_latlon_e7(m.latitude, m.longitude) and (m.latitude or m.longitude):
                self.home = Geodetic(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
                if self.latch_next_home and self.armed:
                    self.home_latched, self.latch_next_home = self.home, False
        elif kind == "STATUSTEXT":
            self.texts.append(m.text)
        return []


class _ReadsVehicle:
    """What the runtime reads of either backend's :class:`VehicleReader`."""

    reader: VehicleReader

    @property
    def boot_s(self) -> float | None:
        """The autopilot's latest boot time (the runtime's clock follows it)."""
        return self.reader.boot_s

    @property
    def boot_samples(self) -> int:
        """How many boot-time samples came."""
        return self.reader.boot_samples


class MavlinkAutopilot(_ReadsVehicle):
    """The pymavlink/ArduPilot backend: sans-IO, on the agent's ``"autopilot"`` :class:`MavPort`.

    :meth:`feed` parses the port's bytes and returns the events in message order; everything it
    sends is queued on the port, which the agent drains in ``run``.

    With ``safety`` (the agent file's ``[autopilot] preflight = true``) the backend also makes
    ArduPilot itself the last line of defence (``onboard.ardupilot_setup``): it heartbeats the
    autopilot at 1 Hz as the GCS its failsafe is keyed on, and before it arms it stores
    ``fence`` (lat, lon vertices; None without a workspace) as the autopilot's inclusion fence,
    sets ``FENCE_*`` and the GCS failsafe, reads all back and arms only when every row passes
    (retried every ``PREFLIGHT_RETRY_S``; the table is :attr:`preflight`).  A vehicle found
    armed is not set, only checked: a fence changed in flight could breach at once.  Once the
    agent stops, its heartbeats stop, and ArduPilot's GCS failsafe takes the vehicle after
    ``gcs_loss_s``.
    """

    def __init__(self, port: MavPort, sysid: int, origin: Geodetic,
                 safety: AutopilotSafety | None = None,
                 fence: list[tuple[float, float]] | None = None) -> None:
        self.port = port
        self.sysid = sysid
        self.origin = origin
        self.commands = CommandQueue(port, sysid)
        self.reader = VehicleReader(sysid, origin)
        self.texts = self.reader.texts
        self._out: list[VehicleEvent] = []
        self._px4_warned = False
        self.safety = safety
        self.fence = fence
        self.setup: ArdupilotSetup | None = None
        #: the last pre-flight table (CheckRow dicts), for status.json
        self.preflight: list[dict[str, Any]] = []
        self._altitude: float | None = None       # the takeoff waiting for the check
        self._retry_at = math.inf
        self._later: list[VehicleEvent] = []      # events of a poll, given with the next feed
        #: the agent's heartbeat to the autopilot, which its GCS failsafe is keyed on
        self._next_hb = 0.0 if safety is not None else math.inf

    @property
    def heartbeats(self) -> bool:
        """The backend heartbeats the autopilot itself (the runtime need not)."""
        return self.safety is not None

    @property
    def invalid(self) -> int:
        """Positions no place on Earth has."""
        return self.reader.invalid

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
        self._out, self._later = self._later, []
        n_refused = len(self.commands.refused)
        if self.setup is not None:
            self.setup.handle(m, now)
            self._setup_progress(now, self._out)
        self.commands.handle(m, now)   # acks: on_done callbacks append Bringup events
        if len(self.commands.refused) > n_refused:
            cmd, result = self.commands.refused[-1]
            self._out.append(Refused(_COMMAND_NAMES.get(cmd, str(cmd)), result))
        self._out += self.reader.handle(m, now)
        if self.reader.px4 and not self._px4_warned:
            self._px4_warned = True
            log.error("vehicle %d is PX4: the pymavlink backend flies ArduPilot; set "
                      "[autopilot] backend = \"mavsdk\"", self.sysid)
        return self._out

    def _done(self, step: str) -> Callable[[float], None]:
        return lambda _t: self._out.append(Bringup(step))

    def _mode_sent(self, now: float) -> None:
        self.reader.handshake.request(now)

    def start_bringup(self, now: float, altitude_m: float, takeoff: bool) -> None:
        """Queue the bring-up commands (sent one at a time, each until acknowledged); with
        ``safety``, the mode, arming and takeoff wait for the pre-flight check to pass."""
        q = self.commands
        for mid, hz in STREAMS.items():
            q.push(M.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz)
        if self.safety is not None:
            # set before arming; only checked on a vehicle that is armed already or is not
            # the agent's to take off
            self.setup = ArdupilotSetup(self.port.send, (self.sysid, 1),
                                        (self.sysid, AGENT_COMPID), self.safety, self.fence,
                                        self.sysid, apply=takeoff and not self.reader.armed)
            self.setup.start(now)
        if not takeoff:
            q.push(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME,
                   on_done=self._done("no takeoff"))
            return
        self.reader.handshake.begin()
        if self.setup is not None:
            self._altitude = altitude_m
            return
        self._fly(altitude_m)

    def _fly(self, altitude_m: float) -> None:
        q = self.commands
        q.push(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED,
               on_done=self._mode_sent)
        q.push(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, on_done=self._done("armed"))
        q.push(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m,
               on_done=self._done("takeoff accepted"))

    def _setup_progress(self, now: float, events: list[VehicleEvent]) -> None:
        """The pre-flight check ended: fly, or say why not and try again later."""
        st = self.setup
        if st is None or not st.done or not math.isinf(self._retry_at):
            return
        self.preflight = [r.as_dict() for r in st.rows]
        if st.passed:
            log.info("vehicle %d: ArduPilot fence and failsafe %s:\n%s", self.sysid,
                     "set and read back" if st.apply else "checked", table_text(st.rows))
        elif st.apply:
            log.error("vehicle %d: ArduPilot fence and failsafe not as set; not arming:\n%s",
                      self.sysid, table_text(st.rows))
            events.append(Refused("preflight", M.MAV_RESULT_FAILED))
            self._retry_at = now + PREFLIGHT_RETRY_S
            return
        else:
            log.error("vehicle %d: armed already, with the fence and failsafe not as the agent "
                      "sets them (not changed in flight):\n%s", self.sysid, table_text(st.rows))
        self.setup = None
        if self._altitude is not None:
            alt, self._altitude = self._altitude, None
            if self.reader.armed and not self.reader.in_commanded_mode():
                # armed by someone else while the check ran (a pilot): theirs, not taken
                log.warning("vehicle %d: armed in %s during the pre-flight check: not taken",
                            self.sysid, self.reader.mode_name)
                self.reader.handshake.cancel()
                events.append(Bringup("not taken"))
                return
            self._fly(alt)

    def goto(self, now: float, east: float, north: float, alt: float) -> None:
        """``SET_POSITION_TARGET_GLOBAL_INT``, position only, altitude above home."""
        g = ned_to_geodetic(self.origin, north, east, 0.0)
        self.port.send(M.MAVLink_set_position_target_global_int_message(
            int(now * 1000) & 0xFFFFFFFF, self.sysid, 1,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_MASK, round(g.lat * 1e7),
            round(g.lon * 1e7), alt, 0, 0, 0, 0, 0, 0, 0, 0), now)

    def poll(self, now: float) -> None:
        """(Re)send the command in flight when due; the heartbeat and the pre-flight check's
        messages too."""
        if now >= self._next_hb:
            # 1 Hz on its own grid; after a stall (a hung loop) one now, then 1 s on
            self._next_hb = self._next_hb + 1.0 if self._next_hb + 1.0 > now else now + 1.0
            self.port.send(M.MAVLink_heartbeat_message(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                M.MAV_STATE_ACTIVE, 3), now)
        if self.setup is not None:
            if now >= self._retry_at:
                self._retry_at = math.inf
                # nothing is changed on a vehicle armed since (a pilot flying it)
                self.setup.apply = self.setup.apply and not self.reader.armed
                self.setup.start(now)
            else:
                self.setup.poll(now)
            self._setup_progress(now, self._later)   # (its events go out with the next feed)
        self.commands.poll(now)

    def deadline(self) -> float:
        """When the command in flight is due to be (re)sent (or the heartbeat, or the
        pre-flight check's next message)."""
        t = min(self.commands.next_deadline(), self._next_hb, self._retry_at)
        return t if self.setup is None else min(t, self.setup.deadline())


# ---------------------------------------------------------------------------------------------
# MAVSDK
@dataclass
class MavsdkOptions:
    """Timing of the MAVSDK bring-up (wall seconds)."""

    connect_timeout_s: float = 30.0
    arm_retry_s: float = 1.0
    position_hz: float = 4.0
    clock_hz: float = 1.0
    landed_hz: float = 1.0
    #: longest wait for the takeoff to end (the autopilot leaving its takeoff state)
    takeoff_timeout_s: float = 120.0
    #: PX4: how often a hold setpoint is sent while a pilot has the vehicle, so that a switch
    #: back to OFFBOARD is accepted (PX4 needs the stream at 2 Hz or more)
    hold_hz: float = 5.0


class MavsdkAutopilot(_ReadsVehicle):
    """The MAVSDK backend's sans-IO half: what the core asked for, and the vehicle as read from
    the relayed link (:meth:`feed`); ``onboard.mavsdk_driver.run_mavsdk`` does the commanding."""

    def __init__(self, sysid: int, origin: Geodetic, options: MavsdkOptions | None = None,
                 safety: AutopilotSafety | None = None,
                 fence: list[tuple[float, float]] | None = None) -> None:
        self.options = options or MavsdkOptions()
        #: PX4: the geofence and failsafe set and read back before arming (onboard.preflight)
        self.safety = safety
        self.fence = fence
        #: the last pre-flight table (CheckRow dicts), for status.json
        self.preflight: list[dict[str, Any]] = []
        self.sysid = sysid
        self.origin = origin
        self.reader = VehicleReader(sysid, origin)
        self.texts = self.reader.texts
        self._parser = M.MAVLink(None)
        self._parser.robust_parsing = True
        self.bringup: tuple[float, bool] | None = None   # (altitude, takeoff) once asked
        self.target: tuple[float, float, float] | None = None
        self.target_seq = 0
        self.counters = {"arm_refused": 0, "setpoints_sent": 0, "hold_setpoints": 0,
                         "offboard_refused": 0}
        self.offboard_started = False
        #: autopilot parameters the backend changed and has not yet put back: name -> value
        self.params_changed: dict[str, float] = {}
        #: called on every request the driver task must carry out (it sets its wake-up event)
        self.on_request: Callable[[], None] = lambda: None

    def feed(self, data: bytes, now: float) -> list[VehicleEvent]:
        """Bytes from the autopilot (the runtime relays them to MAVSDK too); their events."""
        out: list[VehicleEvent] = []
        for m in self._parser.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                out += self.reader.handle(m, now)
        return out

    def start_bringup(self, now: float, altitude_m: float, takeoff: bool) -> None:
        """Recorded; the driver task carries it out."""
        self.bringup = (altitude_m, takeoff)
        self._kick()

    def goto(self, now: float, east: float, north: float, alt: float) -> None:
        """Recorded; the driver task sends it as an offboard setpoint when it changes."""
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
        self.on_request()


#: Sink for vehicle events: ``sink(event)``; the runtime stamps them with its clock.
EventSink = Callable[[VehicleEvent], None]


def amsl_target(origin: Geodetic, home: Geodetic, east: float, north: float, alt: float
                ) -> Geodetic:
    """A target ``alt`` m above ``home`` as an AMSL point: the frame PX4 and ArduPilot both
    convert right (PX4 gets a relative-altitude target wrong by twice the gap between home and
    its estimator's reference altitude; docs/design.md, "Altitude frames")."""
    g = ned_to_geodetic(origin, north, east, 0.0)
    return Geodetic(g.lat, g.lon, home.alt + alt)
