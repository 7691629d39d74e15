"""The simulated vehicle's geofence: the mission protocol's fence store, and ArduCopter's fence.

:class:`FenceStore` keeps a fence uploaded with the mission protocol for ``MAV_MISSION_TYPE_FENCE``.
Upload: the client sends ``MISSION_COUNT`` (``mission_type`` = 1); the vehicle asks for each item
(PX4: ``MISSION_REQUEST_INT``; ArduCopter: ``MISSION_REQUEST``, as measured on ArduCopter 4.7
SITL) and acknowledges the whole with ``MISSION_ACK`` (ACCEPTED, or an error for an item it cannot
take).  Download: ``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT``, the client asks for each item
(``MISSION_REQUEST_INT`` or the older ``MISSION_REQUEST``) and is sent ``MISSION_ITEM_INT`` in
frame ``GLOBAL`` (0), z 0, autocontinue 0 (what ArduCopter gives back whatever frame was
uploaded); the client's ``MISSION_ACK`` ends it.  ``MISSION_CLEAR_ALL`` empties it.  Items kept:
inclusion and exclusion polygon vertices (``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_*``, ``param1`` the
polygon's vertex count) and circles (``param1`` the radius).  With a clock (ArduCopter's) an
upload that stalls has its next item asked for again each second and is cancelled
(``MAV_MISSION_OPERATION_CANCELLED``) after 8 s without an item, as ArduPilot's
``MissionItemProtocol`` does.

:class:`CopterFence` is ArduCopter's ``AC_Fence`` and ``Copter::fence_check`` on a
``sitl.vehicle.SimVehicle``, as measured on ArduCopter 4.7 SITL:

* ``FENCE_ENABLE`` turns it on; ``FENCE_TYPE`` bits 0 max altitude (``FENCE_ALT_MAX`` above home),
  1 circle (``FENCE_RADIUS`` around home), 2 polygons (the stored fence: inside every inclusion
  polygon and circle, outside every exclusion one), 3 min altitude (``FENCE_ALT_MIN``).  An upload
  sets ``FENCE_TOTAL`` to the vertices (and circles) + 2, 0 below 3, and says "Fence Indexed OK"
  (severity DEBUG, after the ack); an inconsistent polygon is refused ("Fence validation failed",
  ``MAV_MISSION_ERROR``).
* Checked at every physics tick, armed or not, and at once after a parameter, an upload, an
  arming or a home change.  A new breach sends ``FENCE_STATUS`` out of every port (at most one a
  second), and, armed: "<Polygon> fence breached" (NOTICE) and ``FENCE_ACTION``: 0 report only;
  1 RTL, else LAND; 2 LAND; 3 SmartRTL, else RTL, else LAND; 4 BRAKE, else LAND; 5 SmartRTL, else
  LAND; more than 100 m outside always LAND; landed (or in STABILIZE with its throttle low, not
  for the max-altitude fence) a disarm.  Every mode change while breached (the fence's own too)
  starts ArduCopter's 10 s manual recovery ("Manual recovery started", INFO) in which new breaches
  are recorded but not acted on.  Back inside: "Fence breach cleared" (NOTICE).
* ``FENCE_STATUS`` (stream group EXT_STAT, or asked for) only while the fence is enabled:
  breach status, count, type (3 boundary, 2 max alt, 1 min alt), the breach's boot time, and
  mitigation 2 (velocity limited) when the avoidance limited the velocity in the last second,
  else 1.
* Pre-arm: while enabled, "Fence enabled, need position estimate" before the EKF has a position,
  "Vehicle breaching Polygon fence" outside it (and ArduCopter's parameter checks); arming is
  refused unless forced (``COMMAND_ACK`` FAILED, "Arm: ...") and, disarmed, the failure is
  repeated as "PreArm: ..." (CRITICAL) every 30 s, at once (4 s apart at most) when it changes
  (the sim repeats only the fence's pre-arm failures, not the others').
* A GUIDED position target (or DO_REPOSITION) outside an enabled fence is ignored: no ack, no
  text, no move (ArduCopter's ``check_destination_within_fence``).
* Avoidance (``AVOID_ENABLE`` bit 0) in GUIDED's velocity control: the velocity toward the
  nearest boundaries is limited to what stops ``FENCE_MARGIN`` inside with
  ``_AVOID_ACCEL`` m/s^2, but not below ``_AVOID_CREEP`` m/s: the vehicle is slowed and still
  crosses, as ArduCopter 4.7 SITL measured (a 5 m/s command crossed at 1.1 m/s).

Not imitated: ``FENCE_AUTOENABLE``, ``FENCE_OPTIONS``, the margin-breach notices, the backup
fences 20 m beyond a breach (a second breach of one fence type is not acted on), avoidance in
other modes than GUIDED's velocity control and of the altitude fences, SmartRTL (RTL is flown
where it would be tried), the 25 Hz check rate (the sim checks on its physics ticks), the
~0.2 s the real loader takes to use a new fence (the sim uses it at the next check), the
~35 ms between the breach's FENCE_STATUS and the mode change (the sim changes mode in the same
tick; its HEARTBEAT shows the new mode at the next 1 Hz beat), the fence's SYS_STATUS bits,
``MAV_PROTOCOL_CAPABILITY_MISSION_FENCE`` in AUTOPILOT_VERSION (left as it was, so that
AUTOPILOT_VERSION's bytes do not change), and the legacy FENCE_POINT protocol.

Sans-IO: messages in, messages out through ``send``; times come from the vehicle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl import vehicle_params as vp
from sitl.vehicle_geo import geodetic_to_ned

M = mavlink2
FENCE = M.MAV_MISSION_TYPE_FENCE
INCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_KINDS = frozenset({INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                    M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION})
#: Most items the store takes (PX4's dataman holds a few hundred fence points).
MAX_ITEMS = 256


@dataclass(frozen=True)
class FenceItem:
    """One stored fence item (positions in 1e-7 degrees, as sent)."""

    command: int
    param1: float
    param2: float
    x: int
    y: int


class FenceStore:
    """The fence and its transfers (module docstring); ``send(port, msg)`` queues a reply.

    ``request_int``: ask for upload items with ``MISSION_REQUEST_INT`` (PX4) or ``MISSION_REQUEST``
    (ArduCopter).  ``complete(items)``, if given, judges a whole upload before it is stored (a
    ``MAV_MISSION_RESULT``; not ACCEPTED: refused) and ``stored()`` is called after its ack.
    ``clock``, if given, gives the time for the upload's re-requests and timeout.
    """

    #: a stalled upload: the item asked for again after this long, cancelled after UPLOAD_TIMEOUT_S
    RETRY_S = 1.0
    UPLOAD_TIMEOUT_S = 8.0

    def __init__(self, sysid: Callable[[], int], send: Callable[[int, Any], None],
                 request_int: bool = True,
                 complete: Callable[[list[FenceItem]], int] | None = None,
                 stored: Callable[[], None] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self._sysid = sysid
        self._send = send
        self._request_int = request_int
        self._complete = complete
        self._stored = stored
        self._clock = clock
        self.items: list[FenceItem] = []
        self._upload: tuple[int, int, int, list[FenceItem]] | None = None  # port, src, count
        self._got_t = self._asked_t = 0.0    # the upload's last item received, last request
        self.stats = {"uploads": 0, "downloads": 0, "refused": 0, "timeouts": 0}

    def sizes(self) -> dict[str, int]:
        """Fence items stored, and received so far of an upload under way."""
        return {"fence_items": len(self.items),
                "fence_upload": 0 if self._upload is None else len(self._upload[3])}

    def handles(self, msg: Any) -> bool:
        """Whether ``msg`` is a fence transfer message for this vehicle."""
        kind = msg.get_type()
        if kind not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST",
                        "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
                        "MISSION_CLEAR_ALL"):
            return False
        return getattr(msg, "mission_type", 0) == FENCE and \
            msg.target_system in (0, self._sysid())

    def handle(self, port: int, msg: Any) -> None:
        """One fence transfer message from ``port``."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "MISSION_COUNT":
            if msg.count > MAX_ITEMS:
                self._ack(port, src, M.MAV_MISSION_NO_SPACE)
                return
            if msg.count == 0:
                self._upload = None
                self._finish(port, src, [])
                return
            self._upload = (port, *src, [])
            self._expected = msg.count
            self._mark_received()
            self._request(port, src, 0)
        elif kind == "MISSION_ITEM_INT":
            up = self._upload
            if up is None or up[0] != port:
                return
            got = up[3]
            if msg.seq != len(got):
                self._request(port, src, len(got))   # out of order: ask for the one we need
                return
            if msg.command not in _KINDS:
                self._upload = None
                self.stats["refused"] += 1
                self._ack(port, src, M.MAV_MISSION_UNSUPPORTED)
                return
            got.append(FenceItem(msg.command, msg.param1, msg.param2, msg.x, msg.y))
            self._mark_received()
            if len(got) < self._expected:
                self._request(port, src, len(got))
            else:
                self._upload = None
                self._finish(port, src, got)
        elif kind == "MISSION_REQUEST_LIST":
            self._send(port, M.MAVLink_mission_count_message(src[0], src[1], len(self.items),
                                                             FENCE))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(self.items):
                self._ack(port, src, M.MAV_MISSION_INVALID_SEQUENCE)
                return
            it = self.items[msg.seq]
            self._send(port, M.MAVLink_mission_item_int_message(
                src[0], src[1], msg.seq, M.MAV_FRAME_GLOBAL, it.command, 0, 0, it.param1,
                it.param2, 0, 0, it.x, it.y, 0.0, FENCE))
        elif kind == "MISSION_ACK":
            self.stats["downloads"] += 1
        elif kind == "MISSION_CLEAR_ALL":
            self._upload = None
            self._finish(port, src, [])

    _expected = 0   # items of the upload under way

    def _finish(self, port: int, src: tuple[int, int], items: list[FenceItem]) -> None:
        result = M.MAV_MISSION_ACCEPTED if self._complete is None else self._complete(items)
        if result != M.MAV_MISSION_ACCEPTED:
            self.stats["refused"] += 1
            self._ack(port, src, result)
            return
        self.items = items
        if items:
            self.stats["uploads"] += 1
        self._ack(port, src, M.MAV_MISSION_ACCEPTED)
        if self._stored is not None:
            self._stored()

    def _mark_received(self) -> None:
        if self._clock is not None:
            self._got_t = self._asked_t = self._clock()

    def next_time(self) -> float:
        """When a stalled upload is next asked again or cancelled (inf: no upload, no clock)."""
        if self._upload is None or self._clock is None:
            return float("inf")
        return min(self._asked_t + self.RETRY_S, self._got_t + self.UPLOAD_TIMEOUT_S)

    def tick(self, t: float) -> None:
        """Re-request the item a stalled upload waits for, or cancel it (see ``next_time``)."""
        up = self._upload
        if up is None or self._clock is None:
            return
        port, src = up[0], (up[1], up[2])
        if t + 1e-9 >= self._got_t + self.UPLOAD_TIMEOUT_S:
            self._upload = None
            self.stats["timeouts"] += 1
            self._ack(port, src, M.MAV_MISSION_OPERATION_CANCELLED)
        elif t + 1e-9 >= self._asked_t + self.RETRY_S:
            self._asked_t = t
            self._request(port, src, len(up[3]))

    def _request(self, port: int, src: tuple[int, int], seq: int) -> None:
        if self._request_int:
            self._send(port, M.MAVLink_mission_request_int_message(src[0], src[1], seq, FENCE))
        else:
            self._send(port, M.MAVLink_mission_request_message(src[0], src[1], seq, FENCE))

    def _ack(self, port: int, src: tuple[int, int], result: int) -> None:
        self._send(port, M.MAVLink_mission_ack_message(src[0], src[1], result, FENCE))


# ---------------------------------------------------------------------------------------------
# Geometry (north/east metres of the vehicle's EKF origin)
Point = tuple[float, float]


def point_in_polygon(x: float, y: float, poly: list[Point]) -> bool:
    """Ray casting (any simple polygon)."""
    inside = False
    for i in range(len(poly)):
        (x1, y1), (x2, y2) = poly[i - 1], poly[i]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def closest_on_polygon(x: float, y: float, poly: list[Point]) -> tuple[float, Point]:
    """Distance from (x, y) to the polygon's boundary, and the boundary's nearest point."""
    best, at = math.inf, (x, y)
    for i in range(len(poly)):
        (x1, y1), (x2, y2) = poly[i - 1], poly[i]
        dx, dy = x2 - x1, y2 - y1
        ll = dx * dx + dy * dy
        u = 0.0 if ll == 0.0 else max(0.0, min(1.0, ((x - x1) * dx + (y - y1) * dy) / ll))
        px, py = x1 + u * dx, y1 + u * dy
        d = math.hypot(x - px, y - py)
        if d < best:
            best, at = d, (px, py)
    return best, at


@dataclass(frozen=True)
class Zones:
    """A stored fence in a vehicle's frame: polygons as N/E vertices, circles as (N, E, r)."""

    inclusion: tuple[tuple[Point, ...], ...] = ()
    exclusion: tuple[tuple[Point, ...], ...] = ()
    circles_in: tuple[tuple[float, float, float], ...] = ()
    circles_out: tuple[tuple[float, float, float], ...] = ()

    def __bool__(self) -> bool:
        return bool(self.inclusion or self.exclusion or self.circles_in or self.circles_out)

    def breach_distance(self, n: float, e: float) -> float | None:
        """How far outside (m) the point is, None when it is inside (ArduCopter's
        ``AC_PolyFence_loader::breached``: inside every inclusion, outside every exclusion)."""
        worst: float | None = None
        for poly in self.inclusion:
            if not point_in_polygon(n, e, list(poly)):
                d = closest_on_polygon(n, e, list(poly))[0]
                worst = d if worst is None else max(worst, d)
        for poly in self.exclusion:
            if point_in_polygon(n, e, list(poly)):
                d = closest_on_polygon(n, e, list(poly))[0]
                worst = d if worst is None else max(worst, d)
        for cn, ce, r in self.circles_in:
            d = math.hypot(n - cn, e - ce) - r
            if d > 0:
                worst = d if worst is None else max(worst, d)
        for cn, ce, r in self.circles_out:
            d = r - math.hypot(n - cn, e - ce)
            if d > 0:
                worst = d if worst is None else max(worst, d)
        return worst


def zones_of(items: list[FenceItem], to_ne: Callable[[float, float], Point]) -> Zones:
    """The zones of a stored fence; ``to_ne(lat, lon)`` puts a position into the frame."""
    inc: list[tuple[Point, ...]] = []
    exc: list[tuple[Point, ...]] = []
    cin: list[tuple[float, float, float]] = []
    cout: list[tuple[float, float, float]] = []
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            k = max(int(it.param1), 1)
            poly = tuple(to_ne(p.x * 1e-7, p.y * 1e-7) for p in items[i:i + k])
            (inc if it.command == INCLUSION else exc).append(poly)
            i += k
            continue
        n, e = to_ne(it.x * 1e-7, it.y * 1e-7)
        (cin if it.command == M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION else cout).append(
            (n, e, float(it.param1)))
        i += 1
    return Zones(tuple(inc), tuple(exc), tuple(cin), tuple(cout))


def copter_validate(items: list[FenceItem]) -> bool:
    """ArduCopter's ``validate_fence``: each polygon a run of >= 3 vertices that all carry its
    count; circles with a positive radius."""
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            k = int(it.param1) if math.isfinite(it.param1) else 0
            run = items[i:i + k]
            if k < 3 or len(run) < k or any(p.command != it.command or int(p.param1) != k
                                            for p in run):
                return False
            i += k
        else:
            if not (math.isfinite(it.param1) and it.param1 > 0):
                return False
            i += 1
    return True


def fence_total(items: list[FenceItem]) -> int:
    """FENCE_TOTAL after an upload: vertices and circles + 2, or 0 below 3
    (``AC_PolyFence_loader::write_fence``)."""
    n = len(items)
    return n + 2 if n >= 3 else 0


def inclusion_polygons(items: list[FenceItem]) -> list[list[tuple[float, float]]]:
    """The inclusion polygons of a fence, each as (lat, lon) degrees in order."""
    out, i = [], 0
    while i < len(items):
        it = items[i]
        n = max(int(it.param1), 1)
        if it.command == INCLUSION:
            out.append([(p.x * 1e-7, p.y * 1e-7) for p in items[i:i + n]])
            i += n
        else:
            i += n if it.command == M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION else 1
    return out


# ---------------------------------------------------------------------------------------------
# ArduCopter's fence (AC_Fence, Copter::fence_check)
ALT_MAX, CIRCLE, POLYGON, ALT_MIN = 1, 2, 4, 8
_NAMES = ((ALT_MAX, "Max Alt"), (CIRCLE, "Circle"), (POLYGON, "Polygon"), (ALT_MIN, "Min Alt"))
GIVE_UP_DISTANCE_M = 100.0      # AC_FENCE_GIVE_UP_DISTANCE: further out, LAND
MANUAL_RECOVERY_S = 10.0        # AC_FENCE_MANUAL_RECOVERY_TIME_MIN
_PREARM_PERIOD_S = 30.0         # AP_Arming's PREARM_DISPLAY_PERIOD
_PREARM_SOON_S = 4.0            # ... and the least gap when the result changes
_LIMITS_ACTIVE_S = 1.0          # AC_Avoid::limits_active's timeout
_AVOID_ACCEL = 3.0              # AVOID_ACCEL_MAX's default, m/s^2
_AVOID_CREEP = 1.1              # m/s toward the fence the avoidance still lets through (measured)
_MANUAL_THROTTLE = frozenset({vp.STABILIZE, vp.ACRO})


def fence_names(bits: int) -> str:
    """AC_Fence::get_fence_names: "Polygon fence", "Max Alt and Polygon fences"."""
    names = [name for bit, name in _NAMES if bits & bit]
    if not names:
        return ""
    text = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
    return text + (" fences" if len(names) > 1 else " fence")


class CopterFence:
    """ArduCopter's fence on vehicle ``v`` (a ``SimVehicle``; module docstring).  ``store`` is
    the uploaded fence; the vehicle calls :meth:`tick` on its ticks, :meth:`mode_changed`,
    :meth:`destination_ok`, :meth:`limit_velocity` and :meth:`prearm_failure`."""

    def __init__(self, v: Any) -> None:
        self.v = v
        self.store = FenceStore(lambda: v.sysid, v.links.queue, request_int=False,
                                complete=self._complete, stored=self._stored,
                                clock=lambda: v.now)
        self.breaches = 0               # bitmask of fence types breached
        self.breach_count = 0
        self.breach_time_ms = 0
        self._notify_t = -math.inf      # FENCE_STATUS sent on a breach, at most 1 a second
        self._recovery_t: float | None = None
        self._limit_t = -math.inf       # the avoidance last limited the velocity
        self._dirty = True              # a check due at the next tick (a configured fence too)
        self._prearm_msg: str | None = None
        self._prearm_t = -math.inf
        self._prearm_soon = False
        self._zones = Zones()
        self._zones_for: tuple[list[FenceItem], Any] | None = None
        self.stats = {"targets_refused": 0, "breaches": 0, "actions": 0}

    # ---- state
    def _p(self, name: str) -> float:
        return self.v._params[name]

    def enabled(self) -> bool:
        """FENCE_ENABLE."""
        return self._p("FENCE_ENABLE") != 0

    def zones(self) -> Zones:
        """The stored fence in the vehicle's frame (recomputed when a new fence is stored)."""
        v = self.v
        key = (self.store.items, v.origin)
        if self._zones_for is None or self._zones_for[0] is not key[0] or \
                self._zones_for[1] != key[1]:
            self._zones_for = key
            self._zones = zones_of(self.store.items,
                                   lambda lat, lon: geodetic_to_ned(v.origin, lat, lon, 0.0)[:2])
        return self._zones

    def present(self) -> int:
        """AC_Fence::present: the configured types there is something for."""
        mask = CIRCLE | ALT_MIN | ALT_MAX | (POLYGON if self.store.items else 0)
        return int(self._p("FENCE_TYPE")) & mask

    def enabled_fences(self) -> int:
        """The types enforced now."""
        return self.present() if self.enabled() else 0

    def changed(self) -> None:
        """Something the fence depends on changed (parameter, upload, arming, home)."""
        self._dirty = True

    def _distances(self, n: float, e: float, up: float, types: int) -> dict[int, float]:
        """Breach distance per type (m outside; <= 0 inside) at a point of the estimate frame."""
        v = self.v
        alt = up - v._home_u
        out: dict[int, float] = {}
        if types & ALT_MAX:
            out[ALT_MAX] = alt - self._p("FENCE_ALT_MAX")
        if types & ALT_MIN:
            out[ALT_MIN] = self._p("FENCE_ALT_MIN") - alt
        if types & CIRCLE:
            hn, he = v._home_xy()
            out[CIRCLE] = math.hypot(n - hn, e - he) - self._p("FENCE_RADIUS")
        if types & POLYGON:
            d = self.zones().breach_distance(n, e)
            out[POLYGON] = -1.0 if d is None else d
        return out

    # ---- the check (AC_Fence::check, Copter::fence_check)
    def next_time(self) -> float:
        """When the fence next has something to do without the physics running (inf: never)."""
        v = self.v
        t = self.store.next_time()
        if not self.enabled():
            return t   # (a disabled fence forgets its pre-arm report at any later tick)
        if self._dirty:
            return v.now
        if not v.armed and self._prearm_msg is not None and self._p("ARMING_CHECK") != 0:
            gap = _PREARM_SOON_S if self._prearm_soon else _PREARM_PERIOD_S
            t = min(t, self._prearm_t + gap + 1e-6)
        return t

    def tick(self, t: float) -> None:
        """One check at ``t`` (the vehicle's tick): breaches, the action, the pre-arm report."""
        self.store.tick(t)
        dirty, self._dirty = self._dirty, False
        if not self.enabled():
            if dirty or self._prearm_msg is not None:
                self._prearm_msg = None
            return
        v = self.v
        orig = self.breaches
        new = self._check(t)
        if v.armed:
            if new:
                self._act(new)
            elif orig and not self.breaches and not v._landed:
                v._text(M.MAV_SEVERITY_NOTICE, "Fence breach cleared")
        else:
            self._prearm_report(t)

    def _check(self, t: float) -> int:
        v = self.v
        types = self.enabled_fences()
        # breaches of fences no longer enforced are forgotten
        self.breaches &= types
        if not types or not v.ekf_ready:
            return 0
        n, e, u = v._est()
        new = 0
        for bit, d in self._distances(n, e, u, types).items():
            # (on the altitude or circle line is out, as ArduCopter has it; on a polygon's in)
            out = d > 0.0 if bit == POLYGON else d >= 0.0
            if out:
                if not self.breaches & bit:
                    self._record(bit, t)
                    new |= bit
            else:
                self.breaches &= ~bit
        if self._recovery_t is not None:
            if t - self._recovery_t < MANUAL_RECOVERY_S - 1e-9:
                return 0   # breaches are recorded but not acted on in the manual recovery
            self._recovery_t = None
        return new

    def _record(self, bit: int, t: float) -> None:
        v = self.v
        notify = False
        if not self.breaches:
            self.breach_time_ms = v._boot_ms(t)
            notify = t - self._notify_t > 1.0     # newly breached, at most once a second
        self.breach_count = min(self.breach_count + 1, 65500)
        self.breaches |= bit
        self.stats["breaches"] += 1
        if notify:
            self._notify_t = t
            for port in range(v.ports):
                v._send(port, M.MAVLINK_MSG_ID_FENCE_STATUS, t)

    def _act(self, new: int) -> None:
        v = self.v
        if not v._landed:
            v._text(M.MAV_SEVERITY_NOTICE, f"{fence_names(new)} breached")
        action = int(self._p("FENCE_ACTION"))
        if action == 0:
            return
        self.stats["actions"] += 1
        if v._landed or (v.mode in _MANUAL_THROTTLE and not self.breaches & ALT_MAX):
            v._disarm()
            return
        n, e, u = v._est()
        far = max(self._distances(n, e, u, new).values(), default=0.0)
        if far > GIVE_UP_DISTANCE_M or action == 2:   # far out, or "always land"
            v._set_mode(vp.LAND)
        elif action == 4:
            if not v._set_mode(vp.BRAKE):
                v._set_mode(vp.LAND)
        elif not v._set_mode(vp.RTL):
            # 1 RTL; 3 SmartRTL, RTL; 5 SmartRTL: SmartRTL is not simulated, RTL is flown
            v._set_mode(vp.LAND)

    def mode_changed(self) -> None:
        """Copter::set_mode's manual_recovery_start: a mode change while breached."""
        if self.breaches:
            self._recovery_t = self.v.now
            self.v._text(M.MAV_SEVERITY_INFO, "Manual recovery started")

    # ---- pre-arm (AC_Fence::pre_arm_check)
    def prearm_failure(self) -> str | None:
        """Why the fence refuses arming now (None: it does not), without the prefix."""
        if not self.enabled():
            return None
        if not self.present():
            return "Fences enabled, but none selected"
        ftype = int(self._p("FENCE_TYPE"))
        v = self.v
        if ftype & (CIRCLE | POLYGON) and not v.ekf_ready:
            return "Fence enabled, need position estimate"
        radius, margin = self._p("FENCE_RADIUS"), self._p("FENCE_MARGIN")
        alt_max, alt_min = self._p("FENCE_ALT_MAX"), self._p("FENCE_ALT_MIN")
        if ftype & CIRCLE:
            if radius < 0:
                return "Invalid Circle FENCE_RADIUS value"
            if radius < margin:
                return "Circle FENCE_MARGIN is greater than FENCE_RADIUS"
        if ftype & (ALT_MAX | ALT_MIN):
            if alt_max < 0:
                return "Invalid FENCE_ALT_MAX value"
            if alt_min < -100:
                return "Invalid FENCE_ALT_MIN value"
        if self.breaches:
            return f"Vehicle breaching {fence_names(self.breaches)}"
        if margin < 0:
            return "Invalid FENCE_MARGIN value"
        if alt_max < alt_min:
            return "FENCE_ALT_MAX < FENCE_ALT_MIN"
        if alt_max - alt_min <= 2.0 * margin:
            return "FENCE_MARGIN too big"
        return None

    def _prearm_report(self, t: float) -> None:
        # AP_Arming::update: failures shown every 30 s, and soon after the result changes
        msg = self.prearm_failure()
        if msg != self._prearm_msg:
            self._prearm_msg = msg
            self._prearm_soon = True
        if msg is None or self._p("ARMING_CHECK") == 0:
            return
        gap = _PREARM_SOON_S if self._prearm_soon else _PREARM_PERIOD_S
        if t - self._prearm_t > gap:
            self._prearm_t = t
            self._prearm_soon = False
            self.v._text(M.MAV_SEVERITY_CRITICAL, f"PreArm: {msg}")

    # ---- GUIDED
    def destination_ok(self, n: float, e: float, up: float) -> bool:
        """AC_Fence::check_destination_within_fence for a target in the estimate frame."""
        types = self.enabled_fences()
        if not types:
            return True
        d = self._distances(n, e, up, types)
        ok = (d.get(ALT_MAX, -1.0) <= 0.0 and d.get(ALT_MIN, -1.0) <= 0.0
              and d.get(CIRCLE, -1.0) <= 0.0 and d.get(POLYGON, -1.0) <= 0.0)
        if not ok:
            self.stats["targets_refused"] += 1
        return ok

    def limit_velocity(self, vn: float, ve: float) -> tuple[float, float]:
        """AC_Avoid on GUIDED's velocity: slowed toward the horizontal fences (module
        docstring)."""
        if not int(self._p("AVOID_ENABLE")) & 1:
            return vn, ve
        types = self.enabled_fences() & (CIRCLE | POLYGON)
        if not types or (vn == 0.0 and ve == 0.0):
            return vn, ve
        v = self.v
        n, e, _ = v._est()
        limits: list[tuple[float, float, float]] = []   # unit vector toward the fence, distance
        if types & POLYGON:
            for poly in self.zones().inclusion:
                pts = list(poly)
                if not point_in_polygon(n, e, pts):
                    continue
                for i in range(len(pts)):
                    d, (pn, pe) = closest_on_polygon(n, e, [pts[i - 1], pts[i]])
                    if d > 1e-6:
                        limits.append(((pn - n) / d, (pe - e) / d, d))
        if types & CIRCLE:
            hn, he = v._home_xy()
            r = math.hypot(n - hn, e - he)
            if r > 1e-6:
                limits.append(((n - hn) / r, (e - he) / r, self._p("FENCE_RADIUS") - r))
        margin = max(self._p("FENCE_MARGIN"), 0.0)
        limited = False
        for un, ue, d in limits:
            toward = vn * un + ve * ue
            vmax = max(_AVOID_CREEP, math.sqrt(2.0 * _AVOID_ACCEL * max(d - margin, 0.0)))
            if toward > vmax:
                vn -= (toward - vmax) * un
                ve -= (toward - vmax) * ue
                limited = True
        if limited:
            self._limit_t = v.now
        return vn, ve

    # ---- upload
    def _complete(self, items: list[FenceItem]) -> int:
        if not copter_validate(items):
            self.v._text(M.MAV_SEVERITY_WARNING, "Fence validation failed")
            return M.MAV_MISSION_ERROR
        return M.MAV_MISSION_ACCEPTED

    def _stored(self) -> None:
        v = self.v
        v._params.store("FENCE_TOTAL", fence_total(self.store.items))
        v._text(M.MAV_SEVERITY_DEBUG, "Fence Indexed OK")
        self.changed()

    # ---- FENCE_STATUS
    def status_message(self, mav: Any, t: float) -> Any:
        """FENCE_STATUS (None while the fence is disabled, as ArduPilot sends none)."""
        if not self.enabled():
            return None
        b = self.breaches
        kind = M.FENCE_BREACH_NONE
        if b & ALT_MIN:
            kind = M.FENCE_BREACH_MINALT
        if b & ALT_MAX:
            kind = M.FENCE_BREACH_MAXALT
        if b & (CIRCLE | POLYGON):
            kind = M.FENCE_BREACH_BOUNDARY
        mitigation = M.FENCE_MITIGATE_VEL_LIMIT if t - self._limit_t < _LIMITS_ACTIVE_S \
            else M.FENCE_MITIGATE_NONE
        return mav.fence_status_encode(int(b != 0), self.breach_count, kind,
                                       self.breach_time_ms, mitigation)
