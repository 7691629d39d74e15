"""Flat-earth (local tangent plane) conversion between geodetic and NED coordinates.

Agents put every vehicle in one frame, metres from the swarm's shared geodetic origin
(docs/design.md, "Frames and the shared origin"); the simulated vehicle keeps its state in
metres north/east/down of its own EKF origin, as ArduPilot's EKF does.  Both convert to
latitude/longitude with ArduPilot's own flat-earth approximation (``Location::get_distance_NE``
/ ``offset``): one 1e-7 degree of latitude is ``LOCATION_SCALING_FACTOR`` metres (WGS-84
equatorial radius), and east distances are scaled by the cosine of the *origin's* latitude.
ArduPilot uses the mean latitude of the two points; using the origin's keeps the conversion
exactly invertible, and the two differ by less than 0.2 m at 1 km from the origin.  Altitudes
are metres above mean sea level; down = origin altitude - alt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: metres per 1e-7 degree of latitude (ArduPilot's LOCATION_SCALING_FACTOR).
LOCATION_SCALING_FACTOR = 0.011131884502145034
#: metres per degree of latitude.
METRES_PER_DEGREE = LOCATION_SCALING_FACTOR * 1e7


@dataclass(frozen=True)
class Geodetic:
    """A geodetic point: latitude and longitude in degrees, altitude in metres AMSL."""

    lat: float
    lon: float
    alt: float


def _lon_scale(lat_deg: float) -> float:
    # ArduPilot clamps the scale so that it never reaches zero near the poles.
    return max(math.cos(math.radians(lat_deg)), 0.01)


def geodetic_to_ned(origin: Geodetic, lat: float, lon: float, alt: float) -> tuple[float, float,
                                                                                    float]:
    """North, east, down in metres of a geodetic point relative to ``origin``."""
    north = (lat - origin.lat) * METRES_PER_DEGREE
    dlon = (lon - origin.lon + 180.0) % 360.0 - 180.0
    east = dlon * METRES_PER_DEGREE * _lon_scale(origin.lat)
    return north, east, origin.alt - alt


def ned_to_geodetic(origin: Geodetic, north: float, east: float, down: float) -> Geodetic:
    """Geodetic point ``north``/``east``/``down`` metres from ``origin``."""
    lat = origin.lat + north / METRES_PER_DEGREE
    lon = origin.lon + east / (METRES_PER_DEGREE * _lon_scale(origin.lat))
    lon = (lon + 180.0) % 360.0 - 180.0
    return Geodetic(lat, lon, origin.alt - down)
