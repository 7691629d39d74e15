"""The agent's radio links and the neighbours at their far ends: the radios' reports (each
link's gains, and where the link was last good), the neighbours' positions and liveness, and
the heartbeats and positions that keep the links reported.

A neighbour whose own frames stop for ``link_timeout_s`` while its radio still reports (its
companion computer stopped, say) is *silent*: logged, and no path for Floodmin, but its link
is kept (the radio may still be a relay's, and the gain is still measured).  A link with no
valid report for ``link_timeout_s`` is *lost*: the agent retreats (``onboard.agent``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.agent_config import AgentConfig
from onboard.autopilot import valid_latlon_e7
from onboard.geo import geodetic_to_ned
from onboard.rssi import LinkGains

M = mavlink2
__all__ = ["RADIO_PORT_FRAMING", "Neighbours"]

#: On a radio port the agent reads only the radio's reports, neighbours' positions and TUNNEL
#: payloads: neighbours' heartbeats are framed and logged but not decoded, and the legacy
#: ``RADIO`` that SiK sends after each ``RADIO_STATUS`` with the same payload is dropped unread.
RADIO_PORT_FRAMING: dict[str, Any] = {
    "ignore": (M.MAVLINK_MSG_ID_HEARTBEAT,),
    "twins": {M.MAVLINK_MSG_ID_RADIO: M.MAVLINK_MSG_ID_RADIO_STATUS},
}


class Neighbours:
    """The links (radio port -> ``LinkGains``) and what is known of each neighbour (the
    agent's configuration, ``cfg``, read as it is when asked)."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self.links = {n: LinkGains(n, cfg.filter) for n in cfg.radios}
        self.positions: dict[int, np.ndarray] = {}        # neighbour -> east, north
        self.last_good_pos: dict[str, np.ndarray] = {}    # port -> own position, link good
        self.heard: dict[str, float] = {}   # port -> when its neighbour's own frame came
        self.silent: set[int] = set()
        self.next_hb = 0.0                  # the next heartbeat on the radios
        self._next_pos_share = 0.0

    def report(self, port: str, m: Any, now: float, measuring: bool,
               position: np.ndarray | None) -> None:
        """A radio's report (``RADIO_STATUS``).  Filters only matter while measuring (a dwell);
        elsewhere just check the report.  Measuring means holding a position: the dwell's
        readings are averaged."""
        r = self.links[port].feed(m, now, filtering=measuring, hovering=measuring)
        if r is not None and r.h_out_db is not None and position is not None \
                and r.h_out_db >= self.cfg.algorithm.h_1:
            self.last_good_pos[port] = position.copy()

    def heard_from(self, port: str, now: float) -> bool:
        """A frame of the neighbour's own on ``port``: whether it was silent until now."""
        self.heard[port] = now
        nb = self.cfg.radios[port]
        if nb in self.silent:
            self.silent.discard(nb)
            return True
        return False

    def position(self, nb: int, m: Any) -> bool:
        """A neighbour's ``GLOBAL_POSITION_INT`` (not 0, 0): whether its position is valid."""
        if not valid_latlon_e7(m.lat, m.lon):
            return False
        n, e, _ = geodetic_to_ned(self.cfg.origin, m.lat * 1e-7, m.lon * 1e-7, 0.0)
        if math.isfinite(n) and math.isfinite(e):
            self.positions[nb] = np.array([e, n])
        return True

    def newly_silent(self, now: float) -> list[tuple[str, float]]:
        """The neighbours gone silent now: (port, seconds since their last frame)."""
        out = []
        for port, t in self.heard.items():
            nb = self.cfg.radios[port]
            if nb not in self.silent and now - t > self.cfg.link_timeout_s:
                self.silent.add(nb)
                out.append((port, now - t))
        return out

    def lost(self, now: float) -> tuple[str, float] | None:
        """The first link with no valid report for ``link_timeout_s`` (never heard: not lost):
        its port and the seconds since."""
        for port, link in self.links.items():
            since = link.last_valid_t if link.last_valid_t > -math.inf else None
            if since is None:
                continue   # never heard yet: nothing to retreat to
            if now - since > self.cfg.link_timeout_s:
                return port, now - since
        return None

    def chatter(self, now: float, fast: bool,
                position_msg: Callable[[], Any] | None) -> list[Any]:
        """What each radio is sent now: a heartbeat when due (``fast`` while measuring) and,
        once a second, the own position (``position_msg``, None while unknown)."""
        if now < self.next_hb:
            return []
        # SiK reports once per heartbeat it forwards; reports are only needed fast while
        # measuring, and every heartbeat costs airtime on every radio.
        hz = self.cfg.radio_heartbeat_hz if fast else self.cfg.radio_idle_heartbeat_hz
        self.next_hb = now + 1.0 / hz
        out = [M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                           0, 0, M.MAV_STATE_ACTIVE, 3)]
        if now >= self._next_pos_share and position_msg is not None:
            self._next_pos_share = now + 1.0
            out.append(position_msg())
        return out
