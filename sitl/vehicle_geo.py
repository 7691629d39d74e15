"""The simulated vehicle's geodetic conversions: those of ``onboard.geo`` (one implementation)."""

from onboard.geo import (
    LOCATION_SCALING_FACTOR,
    METRES_PER_DEGREE,
    Geodetic,
    geodetic_to_ned,
    ned_to_geodetic,
)

__all__ = ["LOCATION_SCALING_FACTOR", "METRES_PER_DEGREE", "Geodetic", "geodetic_to_ned",
           "ned_to_geodetic"]
