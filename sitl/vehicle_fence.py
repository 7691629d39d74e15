"""The simulated vehicle's geofence store: the mission protocol for ``MAV_MISSION_TYPE_FENCE``.

Upload: the client sends ``MISSION_COUNT`` (``mission_type`` = 1); the vehicle asks for each item
with ``MISSION_REQUEST_INT`` and acknowledges the whole with ``MISSION_ACK`` (ACCEPTED, or an error
for an item it cannot take).  Download: ``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT``, the client
asks for each item (``MISSION_REQUEST_INT`` or the older ``MISSION_REQUEST``) and is sent
``MISSION_ITEM_INT``; the client's ``MISSION_ACK`` ends it.  ``MISSION_CLEAR_ALL`` empties it.
Items kept: inclusion and exclusion polygon vertices (``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_*``,
``param1`` the polygon's vertex count) and circles; only inclusion polygons are enforced (what the
agent uploads).  Sans-IO: messages in, messages out through ``send``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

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


class FenceStore:
    """The fence and its transfers (module docstring); ``send(port, msg)`` queues a reply."""

    def __init__(self, sysid: Callable[[], int], send: Callable[[int, Any], None]) -> None:
        self._sysid = sysid
        self._send = send
        self.items: list[FenceItem] = []
        self._upload: tuple[int, int, int, list[FenceItem]] | None = None  # port, src, count
        self.stats = {"uploads": 0, "downloads": 0, "refused": 0}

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
                self.items = []
                self._ack(port, src, M.MAV_MISSION_ACCEPTED)
                return
            self._upload = (port, *src, [])
            self._expected = msg.count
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
            if len(got) < self._expected:
                self._request(port, src, len(got))
            else:
                self.items, self._upload = got, None
                self.stats["uploads"] += 1
                self._ack(port, src, M.MAV_MISSION_ACCEPTED)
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
            self.items = []
            self._ack(port, src, M.MAV_MISSION_ACCEPTED)

    _expected = 0   # items of the upload under way

    def _request(self, port: int, src: tuple[int, int], seq: int) -> None:
        self._send(port, M.MAVLink_mission_request_int_message(src[0], src[1], seq, FENCE))

    def _ack(self, port: int, src: tuple[int, int], result: int) -> None:
        self._send(port, M.MAVLink_mission_ack_message(src[0], src[1], result, FENCE))
