"""Plan distribution: each projection's messages to the agents, re-sent until acknowledged.

A projection's messages (:class:`Delivery`: per agent its ``PLAN`` and ``ROUTE`` s) are due at
their release time (:meth:`Deliveries.schedule`; with the station's ``charge_solve_time`` the
solve's compute time after the request, so a virtual-clock simulation sees the latency) and
are then sent to every agent (:meth:`Deliveries.run`).  Each agent's messages are re-sent
every ``retry_s`` until it answers with a ``PLAN_ACK`` for the period (any result: it has
them; :meth:`Deliveries.ack`) or the next period's messages replace them.  The newest
:data:`KEPT_DELIVERIES` are kept for late acknowledgements, each filling in its period's
record (``sent_t``, ``acks``, ``retries``, ``ack_latency_s``).  Sans-IO: the station sends.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

#: distributions kept for late PLAN_ACKs (only the newest is re-sent)
KEPT_DELIVERIES = 4


@dataclass
class Delivery:
    """The messages of one period, per agent id, and their acknowledgements."""

    period: int
    msgs: dict[int, list[Any]]
    record: dict[str, Any]
    sent_t: float = math.nan
    last_sent: dict[int, float] = field(default_factory=dict)
    acks: dict[int, tuple[int, float]] = field(default_factory=dict)   # id -> result, time
    retries: int = 0


@dataclass
class _Release:
    t: float
    delivery: Delivery


class Deliveries:
    """The station's deliveries: due, sent, re-sent, acknowledged.

    ``send(i, msgs, now)`` sends agent ``i`` its messages; ``counters`` is the station's
    (``plans_sent``, ``resends``, ``ack``, ``ack_unknown`` are counted in it).
    """

    def __init__(self, retry_s: float, send: Callable[[int, list[Any], float], None],
                 counters: dict[str, int]) -> None:
        self.retry_s = retry_s
        self._send = send
        self.counters = counters
        self._releases: list[_Release] = []
        self._kept: OrderedDict[int, Delivery] = OrderedDict()
        #: the newest delivery sent, the one re-sent
        self.current: Delivery | None = None

    def schedule(self, t: float, d: Delivery) -> None:
        """Send ``d`` at ``t`` (in order of their times)."""
        self._releases.append(_Release(t, d))
        self._releases.sort(key=lambda r: r.t)

    def run(self, now: float) -> None:
        """Send the deliveries due, then re-send the current one's unacknowledged messages."""
        while self._releases and self._releases[0].t <= now:
            self._release(self._releases.pop(0).delivery, now)
        self._resend(now)

    def _release(self, d: Delivery, now: float) -> None:
        d.sent_t = now
        d.record["sent_t"] = now
        self._kept[d.period] = d
        while len(self._kept) > KEPT_DELIVERIES:
            self._kept.popitem(last=False)
        self.current = d
        for i in d.msgs:
            self._send_to(d, i, now)
            self.counters["plans_sent"] += 1

    def _send_to(self, d: Delivery, i: int, now: float) -> None:
        self._send(i, d.msgs[i], now)
        d.last_sent[i] = now

    def _resend(self, now: float) -> None:
        d = self.current
        if d is None:
            return
        for i, sent in list(d.last_sent.items()):
            if i not in d.acks and now >= sent + self.retry_s:
                self._send_to(d, i, now)
                d.retries += 1
                self.counters["resends"] += 1
        d.record["retries"] = d.retries

    def ack(self, i: int, period: int, result: int, now: float) -> None:
        """Agent ``i`` acknowledged period ``period``'s messages with ``result`` at ``now``."""
        d = self._kept.get(period)
        if d is None or i not in d.msgs:
            self.counters["ack_unknown"] += 1
            return
        if i in d.acks:
            return
        self.counters["ack"] += 1
        d.acks[i] = (result, now)
        d.record["acks"][str(i)] = result
        if len(d.acks) == len(d.msgs):
            d.record["ack_latency_s"] = max(t - d.sent_t for _, t in d.acks.values())

    def deadline(self, t: float) -> float:
        """The earlier of ``t`` and the next release or re-send."""
        if self._releases:
            t = min(t, self._releases[0].t)
        d = self.current
        if d is not None:
            for i, sent in d.last_sent.items():
                if i not in d.acks:
                    t = min(t, sent + self.retry_s)
        return t

    def sizes(self) -> dict[str, int]:
        """Deliveries kept (at most :data:`KEPT_DELIVERIES`) and releases due."""
        return {"deliveries": len(self._kept), "releases": len(self._releases)}
