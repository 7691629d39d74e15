"""Floodmin (6): the period's agreement on ``i*``, the robot nearest the event, over the
radio links; and which robots of the team are presumed lost.

Every round's message carries the sender's best ``(dist, id)``, its *reach*, the number of
hops around the sender that best is known to cover, and the ids it has folded in.  An agent
starts a period with reach 0 and its own id; folding in its neighbours' messages (any round's,
the latest best wins) gives it ``1 + min_j reach_j`` over its neighbours ``j``, since every
robot within that many hops is within ``reach_j`` of some neighbour, and the union of their
ids.  Floodmin is complete when the reach is at least the topology's hop diameter
(``AlgorithmParams.floodmin_diameter``, by default the number of rounds), or, where the agent
knows the team (``AlgorithmParams.floodmin_team``), when its ids cover the team: either way its
best is the whole team's.  Without losses, ``R`` rounds give reach ``R``; a message lost in one
round costs one hop of reach unless a later round makes it up, so rounds beyond the diameter
tolerate losses (sitl's scenarios give one round more than the diameter where they can).  The
reach takes the minimum over every neighbour, so one lossy link holds the reach of everyone
downstream below the diameter; the ids arrive by whichever path carried them (fig1_team20, 5
hops, 6 rounds: once, all 20 robots incomplete in one period because one robot missed two
rounds on one link).  If Floodmin does not complete, the agent does not take the coverage step
this period, whatever it believes ``i*`` is: two robots moving for one event is worse than
none.
"""

from __future__ import annotations

import math
from collections.abc import Set

from onboard.agent_config import AgentConfig
from onboard.protocol import Floodmin

__all__ = ["FloodminState"]


class FloodminState:
    """One agent's Floodmin: the messages of the period, its best, reach and ids so far (the
    agent's configuration, ``cfg``, read as it is when asked)."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        #: round -> radio port -> the neighbour's message
        self.messages: dict[int, dict[str, Floodmin]] = {}
        self.best: tuple[float, int] = (math.inf, cfg.id)
        self.complete = True
        self.reach = 0
        self.known: set[int] = set()
        self._round_sent = -1
        self._copy_sent = -1
        # the last period each robot's id reached this agent's Floodmin, and the first period
        self._seen_k: dict[int, int] = {}
        self._first_k: int | None = None
        self.presumed_lost: set[int] = set()

    def receive(self, port: str, m: Floodmin) -> None:
        """A neighbour's message (its sender checked by the caller)."""
        self.messages.setdefault(m.round, {})[port] = m

    def begin(self, k: int, dist: float, has_event: bool) -> None:
        """Period ``k`` begins: this robot's own distance to the event is its best."""
        # A neighbour whose clock runs a little ahead sends its round 0 before this period
        # begins here: keep what already came for period k.
        self.messages = {r: kept for r, got in self.messages.items()
                         if (kept := {p: m for p, m in got.items() if m.period == k % 2**32})}
        self._round_sent = -1
        self._copy_sent = -1
        self.best = (dist, self.cfg.id)
        self.complete = has_event
        # hops around this robot its best is known to cover (no radio links: all of them),
        # and the ids it has folded in
        self.reach = 0 if self.cfg.radios else 255
        self.known = {self.cfg.id}

    def due(self, k: int, r: int, c: int, silent: Set[int]) -> Floodmin | None:
        """The message to send for round ``r``'s copy ``c``, unless it went already."""
        if r < self._round_sent or (r == self._round_sent and c <= self._copy_sent):
            return None
        # Before sending round r, fold in what arrived for round r - 1.
        if r > self._round_sent and r > 0:
            self.fold(k, silent)
        self._round_sent, self._copy_sent = r, c
        d, best_id = self.best
        return Floodmin(k % 2**32, r, best_id, self.cfg.id, d if math.isfinite(d) else 3.0e38,
                        self.reach, frozenset(self.known))

    def fold(self, k: int, silent: Set[int]) -> None:
        """Fold in every neighbour message of period ``k`` so far (a late or early one is as
        good as any: only its ``reach`` says what it covers)."""
        k = k % 2**32
        radios = self.cfg.radios
        reach = []
        for port in radios:
            if radios[port] in silent:
                continue   # a silent neighbour is no path: its deficit is not ours
            ms = [got[port] for got in self.messages.values()
                  if port in got and got[port].period == k]
            for m in ms:
                self.best = min(self.best, (m.best_dist, m.best_id))
                self.known |= m.known
            reach.append(max((m.reach for m in ms), default=-1))
        if reach:
            self.reach = max(self.reach, 1 + min(reach))

    def note_seen(self, k: int) -> list[tuple[str, str]]:
        """After a flood: which robots' ids came, and which are presumed lost (none of their
        ids reached this agent for ``floodmin_lost_periods`` periods); the events to log."""
        alg, out = self.cfg.algorithm, []
        if self._first_k is None:
            self._first_k = k
        for i in self.known:
            self._seen_k[i] = k
            if i in self.presumed_lost:
                self.presumed_lost.discard(i)
                out.append(("robot back", f"{i} in Floodmin again"))
        if alg.floodmin_team is None or alg.floodmin_lost_periods <= 0:
            return out
        for i in alg.floodmin_team:
            last = self._seen_k.get(i, self._first_k - 1)
            if i not in self.presumed_lost and k - last >= alg.floodmin_lost_periods:
                self.presumed_lost.add(i)
                out.append(("robot presumed lost", f"{i}: not in Floodmin for {k - last} "
                                                   "periods"))
        return out

    def certified(self) -> bool:
        """Whether this period's best is the team's: its folded-in ids cover the team (less
        the robots presumed lost), or its reach covers the topology's diameter (either alone
        is sound, the first as far as the presumption is right)."""
        alg = self.cfg.algorithm
        if alg.floodmin_team is not None and self.known.issuperset(
                set(alg.floodmin_team) - self.presumed_lost):
            return True
        return self.reach >= (alg.floodmin_diameter or alg.floodmin_rounds)

    def size(self) -> int:
        """Messages held (the fuzzing rig compares it with its cap)."""
        return sum(len(v) for v in self.messages.values())
