"""Small sans-IO MAVLink client pieces: framing one byte stream, and commands with retries.

``MavPort`` packs and parses MAVLink 2 frames on one byte stream (advancing the sequence
number, which pymavlink's ``pack`` alone does not) and can log both directions to a tlog.
``CommandQueue`` sends ``COMMAND_LONG``s one at a time and retries each until its
``COMMAND_ACK`` arrives, as a ground station must over a lossy radio link; a refused command
(pre-arm checks failing while the EKF warms up) is retried after a pause.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.tlog import TlogWriter

M = mavlink2


class MavPort:
    """One MAVLink byte stream seen from a client: frames out, messages in."""

    def __init__(self, sysid: int, compid: int, tlog: TlogWriter | None = None) -> None:
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.tlog = tlog
        self._out = bytearray()
        self.sent = 0
        self.received = 0
        self.bad = 0

    def send(self, msg: Any, now: float) -> None:
        """Queue one message as a MAVLink 2 frame."""
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._out += frame
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write_frame(frame, now)

    def take(self) -> bytes:
        """The queued bytes (the queue is emptied)."""
        out = bytes(self._out)
        self._out.clear()
        return out

    def feed(self, data: bytes, now: float) -> list[Any]:
        """Parse received bytes; returns the valid messages (bad data is counted, not raised)."""
        good = []
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            good.append(m)
            if self.tlog is not None:
                self.tlog.write_frame(bytes(m.get_msgbuf()), now)
        self.received += len(good)
        return good


@dataclass
class _Command:
    command: int
    params: tuple[float, ...]
    on_done: Callable[[float], None] | None
    sent_at: float = -math.inf
    tries: int = 0


class CommandQueue:
    """COMMAND_LONGs to one target, one in flight at a time, each retried until acknowledged."""

    def __init__(self, port: MavPort, target_sysid: int, target_compid: int = 1,
                 retry_s: float = 1.5, refused_pause_s: float = 1.0) -> None:
        self.port = port
        self.target = (target_sysid, target_compid)
        self.retry_s = retry_s
        self.refused_pause_s = refused_pause_s
        self._queue: deque[_Command] = deque()
        self.refused: list[tuple[int, int]] = []  # (command, result) of every refusal

    def push(self, command: int, *params: float,
             on_done: Callable[[float], None] | None = None) -> None:
        """Queue a command; ``on_done(now)`` runs when it is accepted."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self._queue.append(_Command(command, p, on_done))

    @property
    def idle(self) -> bool:
        """No command waiting or in flight."""
        return not self._queue

    def next_deadline(self) -> float:
        """When the command in flight is due to be (re)sent."""
        return self._queue[0].sent_at + self.retry_s if self._queue else math.inf

    def poll(self, now: float) -> None:
        """Send or re-send the command in flight when due."""
        if self._queue and now >= self._queue[0].sent_at + self.retry_s:
            c = self._queue[0]
            self.port.send(M.MAVLink_command_long_message(*self.target, c.command,
                                                          min(c.tries, 255), *c.params), now)
            c.sent_at, c.tries = now, c.tries + 1

    def handle(self, msg: Any, now: float) -> None:
        """Feed every received message; acks for the command in flight are consumed."""
        if not self._queue or msg.get_type() != "COMMAND_ACK":
            return
        c = self._queue[0]
        if msg.command != c.command or msg.get_srcSystem() != self.target[0]:
            return
        if msg.result == M.MAV_RESULT_ACCEPTED:
            self._queue.popleft()
            if c.on_done is not None:
                c.on_done(now)
            self.poll(now)
        elif msg.result != M.MAV_RESULT_IN_PROGRESS:
            self.refused.append((c.command, msg.result))
            c.sent_at = now + self.refused_pause_s - self.retry_s
