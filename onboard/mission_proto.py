"""A sans-IO client of the MAVLink mission protocol: one upload or download at a time.

Used for the fence (``MAV_MISSION_TYPE_FENCE``) the agent stores on ArduPilot before arming
(``onboard.ardupilot_setup``).  Messages in (:meth:`MissionClient.handle`), messages out through
the caller's ``send(msg, now)``, time from the caller; nothing here reads a clock or a socket.

Upload: ``MISSION_COUNT``; the vehicle asks for each item (ArduCopter 4.7 with
``MISSION_REQUEST``, PX4 with ``MISSION_REQUEST_INT``: either is answered) and is sent
``MISSION_ITEM_INT``; its ``MISSION_ACK`` ends it (ACCEPTED, or an error that fails it).
Download: ``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT``; each item asked for with
``MISSION_REQUEST_INT`` and received as ``MISSION_ITEM_INT``; the client's ``MISSION_ACK`` ends
it.  Timeouts and retries are the protocol's recommended ones (mavlink.io, "Mission Protocol",
"Timeouts and Retries"): 1500 ms for a reply, 250 ms for an item during a download, at most 5
retries of one message, after which the transfer fails.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2
__all__ = ["ITEM_TIMEOUT_S", "MAX_RETRIES", "TIMEOUT_S", "MissionClient", "MissionItem",
           "inclusion_polygon_items", "polygons_of"]

#: The mission protocol's recommended timeouts (s) and retries.
TIMEOUT_S = 1.5
ITEM_TIMEOUT_S = 0.25
MAX_RETRIES = 5
FENCE = M.MAV_MISSION_TYPE_FENCE
INCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION


@dataclass(frozen=True)
class MissionItem:
    """One item as ``MISSION_ITEM_INT`` carries it (x, y in 1e-7 degrees for global frames)."""

    command: int
    frame: int
    param1: float
    x: int
    y: int
    z: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0


def inclusion_polygon_items(points: list[tuple[float, float]]) -> list[MissionItem]:
    """One inclusion polygon (lat, lon degrees) as fence items: ``param1`` the vertex count,
    frame ``GLOBAL_INT`` (the frame ArduCopter 4.7 was measured taking)."""
    n = len(points)
    return [MissionItem(INCLUSION, M.MAV_FRAME_GLOBAL_INT, float(n), round(lat * 1e7),
                        round(lon * 1e7)) for lat, lon in points]


def polygons_of(items: list[MissionItem]) -> list[list[tuple[float, float]]] | None:
    """The inclusion polygons of downloaded fence items (lat, lon degrees), whatever frame they
    came back in; None if the items are not all inclusion polygons whose vertices agree on
    their count (then they are not the fence the agent stores)."""
    out, i = [], 0
    while i < len(items):
        n = int(items[i].param1)
        run = items[i:i + n]
        if n < 3 or len(run) != n or any(it.command != INCLUSION or int(it.param1) != n
                                         for it in run):
            return None
        out.append([(it.x * 1e-7, it.y * 1e-7) for it in run])
        i += n
    return out


def result_name(result: int) -> str:
    """A ``MAV_MISSION_RESULT`` by its name."""
    e = M.enums["MAV_MISSION_RESULT"].get(result)
    return e.name if e is not None else f"result {result}"


class MissionClient:
    """One transfer at a time to ``target`` (system, component), of ``mission_type``.

    ``own`` is this client's (system, component): requests addressed to another client are not
    ours.  After :meth:`upload` or :meth:`download`, :attr:`state` is ``"upload"`` or
    ``"download"`` until it becomes ``"done"`` (:attr:`items` holds a download) or
    ``"failed"`` (:attr:`error` says why).
    """

    def __init__(self, send: Callable[[Any, float], None], target: tuple[int, int],
                 own: tuple[int, int], mission_type: int = FENCE,
                 timeout_s: float = TIMEOUT_S, item_timeout_s: float = ITEM_TIMEOUT_S,
                 retries: int = MAX_RETRIES) -> None:
        self._send = send
        self.target = target
        self.own = own
        self.mission_type = mission_type
        self.timeout_s = timeout_s
        self.item_timeout_s = item_timeout_s
        self.retries = retries
        self.state = "idle"
        self.error = ""
        self.items: list[MissionItem] = []
        self.resent = 0                     # messages sent again after a timeout, in all
        self._out: list[MissionItem] = []
        self._count = 0
        self._last: Any = None
        self._due = math.inf
        self._tries = 0

    @property
    def busy(self) -> bool:
        """A transfer is under way."""
        return self.state in ("upload", "download")

    def upload(self, now: float, items: list[MissionItem]) -> None:
        """Start storing ``items`` (replacing what the vehicle has of this type)."""
        self._out, self.items, self.error = list(items), [], ""
        self.state = "upload"
        self._put(now, M.MAVLink_mission_count_message(*self.target, len(items),
                                                       self.mission_type), self.timeout_s)

    def download(self, now: float) -> None:
        """Start reading what the vehicle has of this type."""
        self.items, self.error = [], ""
        self.state = "download"
        self._put(now, M.MAVLink_mission_request_list_message(*self.target, self.mission_type),
                  self.timeout_s)

    def deadline(self) -> float:
        """When the message in flight is re-sent (or the transfer fails)."""
        return self._due if self.busy else math.inf

    def poll(self, now: float) -> None:
        """Re-send the message in flight when its reply is overdue; fail after the retries."""
        if not self.busy or now < self._due:
            return
        if self._tries > self.retries:
            what = "the upload" if self.state == "upload" else "the download"
            self._fail(f"no answer to {self._last.get_type()} in {what} after "
                       f"{self.retries} retries")
            return
        self.resent += 1
        self._put(now, self._last, self._due_after)

    def handle(self, m: Any, now: float) -> None:
        """Feed every message from the vehicle; this transfer's are consumed."""
        if not self.busy or (m.get_srcSystem(), m.get_srcComponent()) != self.target:
            return
        kind = m.get_type()
        if kind not in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK",
                        "MISSION_COUNT", "MISSION_ITEM_INT") or \
                getattr(m, "mission_type", 0) != self.mission_type:
            return
        if (m.target_system, m.target_component) not in (self.own, (self.own[0], 0), (0, 0)):
            return   # another client's transfer
        if self.state == "upload":
            self._upload_reply(kind, m, now)
        else:
            self._download_reply(kind, m, now)

    # -- internals ------------------------------------------------------------------------
    _due_after = TIMEOUT_S

    def _put(self, now: float, msg: Any, timeout: float, fresh: bool = False) -> None:
        if fresh or msg is not self._last:
            self._tries = 0
        self._last, self._due_after = msg, timeout
        self._tries += 1
        self._due = now + timeout
        self._send(msg, now)

    def _fail(self, why: str) -> None:
        self.state, self.error, self._due = "failed", why, math.inf

    def _done(self) -> None:
        self.state, self._due = "done", math.inf

    def _upload_reply(self, kind: str, m: Any, now: float) -> None:
        if kind == "MISSION_ACK":
            if m.type != M.MAV_MISSION_ACCEPTED:
                self._fail(f"MISSION_ACK {result_name(m.type)}")
            elif self._count < len(self._out):
                self._fail(f"MISSION_ACK ACCEPTED after {self._count} of {len(self._out)} "
                           f"items")
            else:
                self._done()
        elif kind in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            seq = int(m.seq)
            if seq >= len(self._out):
                self._fail(f"{kind} for item {seq} of {len(self._out)}")
                return
            it = self._out[seq]
            self._count = max(self._count, seq + 1)
            self._put(now, M.MAVLink_mission_item_int_message(
                *self.target, seq, it.frame, it.command, 0, 0, it.param1, it.param2,
                it.param3, it.param4, it.x, it.y, it.z, self.mission_type), self.timeout_s,
                fresh=True)

    def _download_reply(self, kind: str, m: Any, now: float) -> None:
        if kind == "MISSION_COUNT" and self._last.get_type() == "MISSION_REQUEST_LIST":
            self._count = int(m.count)
            self._request(now, 0)
        elif kind == "MISSION_ITEM_INT" and self._last.get_type() == "MISSION_REQUEST_INT" \
                and int(m.seq) == len(self.items):
            self.items.append(MissionItem(int(m.command), int(m.frame), float(m.param1),
                                          int(m.x), int(m.y), float(m.z), float(m.param2),
                                          float(m.param3), float(m.param4)))
            self._request(now, len(self.items))
        elif kind == "MISSION_ACK" and m.type != M.MAV_MISSION_ACCEPTED:
            self._fail(f"MISSION_ACK {result_name(m.type)} in the download")

    def _request(self, now: float, seq: int) -> None:
        if seq >= self._count:
            self._send(M.MAVLink_mission_ack_message(*self.target, M.MAV_MISSION_ACCEPTED,
                                                     self.mission_type), now)
            self._done()
            return
        self._put(now, M.MAVLink_mission_request_int_message(*self.target, seq,
                                                             self.mission_type),
                  self.item_timeout_s, fresh=True)
