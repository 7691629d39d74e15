"""What every vehicle backend of the harness shares: the node interface, its errors, frames.

``sitl.harness`` runs the nodes; ``sitl.ardupilot`` and ``sitl.px4`` (real SITL processes) and
the harness's own simulated vehicles are nodes.  Kept apart so that the backends import this and
not the harness that imports them.
"""

from __future__ import annotations

from typing import Any

from sitl.harness_net import ServedPort
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic

#: Instance k's ports are ``base + PORT_STRIDE * k`` (ArduPilot SITL's -I k layout).
PORT_STRIDE = 10
#: An instance's TCP serial ports (SERIAL0..2) relative to its base port: ArduPilot SITL's
#: 5760, 5762, 5763 for instance 0, which the simulated vehicles copy.
SERIAL_OFFSETS = (0, 2, 3)


class HarnessError(RuntimeError):
    """The harness cannot start; the message says why and what to change."""


def shared_enu(origin: Geodetic, home: Geodetic, ned: tuple[float, float, float]
               ) -> tuple[float, float, float]:
    """A position given north/east/down of ``home`` as east/north/up of ``origin``."""
    g = ned_to_geodetic(home, *ned)
    n, e, d = geodetic_to_ned(origin, g.lat, g.lon, g.alt)
    return e, n, -d


def geodetic_enu(origin: Geodetic, lat: float, lon: float, alt: float
                 ) -> tuple[float, float, float]:
    """A geodetic point as east/north/up of ``origin``."""
    n, e, d = geodetic_to_ned(origin, lat, lon, alt)
    return e, n, -d


class VehicleNode:
    """What the harness needs of one vehicle, simulated or real: ports and a position."""

    spec: Any
    index: int
    ports: list[ServedPort]

    def position_enu(self) -> tuple[float, float, float]:
        """True (or reported) position, east/north/up of the scenario origin, m."""
        raise NotImplementedError

    async def start(self) -> None:
        """Bring the vehicle up and listen on its ports."""
        for p in self.ports:
            await p.start()

    def endpoint(self) -> dict[str, Any]:
        """This vehicle's entry in the endpoints file."""
        raise NotImplementedError

    async def close(self) -> None:
        """Stop serving; end whatever was started."""
        for p in self.ports:
            p.close()

    def flush(self) -> None:
        """Flush the tlogs."""
        for p in self.ports:
            if p.tlog is not None:
                p.tlog.flush()

    def summary(self) -> dict[str, Any]:
        """Counters for ``harness.json``."""
        return {p.name: {"port": p.port, "bytes_in": p.bytes_in, "bytes_out": p.bytes_out,
                         "frames_in": p.tap_in.frames, "frames_out": p.tap_out.frames}
                for p in self.ports}


def split_frames(data: bytes) -> list[bytes] | None:
    """Whole MAVLink frames of a core's output by their headers; None if it is not that."""
    frames = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 3 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif magic == 0xFE and i + 2 <= n:
            size = 8 + data[i + 1]
        else:
            return None
        if i + size > n:
            return None
        frames.append(data[i:i + size])
        i += size
    return frames
