"""Deterministic path-loss models ``l^f(x_i, x_j)`` of eq. (7), as gains in dB.

Each model maps distance (m) to the mean channel power gain in dB (a negative number for a real
link): received power [dBm] = transmit power [dBm] + gain [dB].  Models are small frozen
dataclasses with a vectorised ``gain_db(d)`` so the channel can evaluate all pairs at once.

Defaults are chosen for a 915 MHz SiK link near the ground and checked against the reference
flights' SiK RADIO_STATUS logs (``tests/conftest.py`` says where the tests find them; local rssi
falls 55-75 raw units, about 30-40 dB, per decade of distance, i.e. a path-loss exponent of 3-4;
docs/design.md, "Radio surface"): exponent 3.5 and the free-space gain at 1 m,
``20 log10(c / (4 pi f d0))`` = -31.7 dB at 915 MHz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

SPEED_OF_LIGHT = 299_792_458.0
#: Default carrier of a SiK 900 MHz radio (ISM 902-928 MHz centre).
DEFAULT_FREQ_HZ = 915e6
#: Path-loss exponent near the ground, from the reference flights (30-40 dB per decade).
DEFAULT_PL_EXPONENT = 3.5


def free_space_gain_db(d_m: float, freq_hz: float = DEFAULT_FREQ_HZ) -> float:
    """Friis free-space power gain in dB at distance ``d_m`` (isotropic antennas)."""
    return 20.0 * math.log10(SPEED_OF_LIGHT / (4.0 * math.pi * freq_hz * d_m))


#: Gain at the 1 m reference distance: free space at 915 MHz (about -31.7 dB).
DEFAULT_GAIN_1M_DB = free_space_gain_db(1.0)


class PathLoss(Protocol):
    """A backend: mean channel gain in dB as a function of distance."""

    def gain_db(self, d: ArrayLike) -> np.ndarray:
        """Mean gain in dB for each distance in metres."""
        ...


@dataclass(frozen=True)
class ExponentialPathLoss:
    """Eq. (19): ``l(x_i, x_j) = c1 - c2 ||x_i - x_j||``, with ``c1`` in dB and ``c2`` in dB/m.

    The planner of Section V assumes this form; it is a conservative local fit of (20).
    """

    c1_db: float = DEFAULT_GAIN_1M_DB
    c2_db_per_m: float = 0.3

    def gain_db(self, d: ArrayLike) -> np.ndarray:
        """Mean gain in dB at distance ``d`` (m)."""
        return self.c1_db - self.c2_db_per_m * np.asarray(d, dtype=float)

    @classmethod
    def tangent_to(cls, model: LogDistancePathLoss, d_m: float) -> ExponentialPathLoss:
        """The form (19) that touches the log-distance curve (20) at ``d_m``.

        Since (20) is convex in d, the tangent lies below it everywhere: the conservative
        approximation Section V suggests, valid in a trust region around ``d_m``.
        """
        c2 = 10.0 * model.exponent / (d_m * math.log(10.0))
        return cls(c1_db=float(model.gain_db(d_m)) + c2 * d_m, c2_db_per_m=c2)


@dataclass(frozen=True)
class LogDistancePathLoss:
    """Eq. (20): ``l = c1 - 10 c2 log10(d / d0)``; ``c1`` = gain at ``d0``, ``c2`` = exponent.

    Distances below ``d0`` are clamped to ``d0`` (the far-field model does not hold there and
    the gain must stay finite when two nodes coincide).
    """

    gain_d0_db: float = DEFAULT_GAIN_1M_DB
    exponent: float = DEFAULT_PL_EXPONENT
    d0_m: float = 1.0

    def gain_db(self, d: ArrayLike) -> np.ndarray:
        """Mean gain in dB at distance ``d`` (m)."""
        dd = np.maximum(np.asarray(d, dtype=float), self.d0_m)
        return self.gain_d0_db - 10.0 * self.exponent * np.log10(dd / self.d0_m)


@dataclass(frozen=True)
class DiscPathLoss:
    """The disc model of Section III: gain ``inside_db`` within ``radius_m``, else ``outside_db``.

    ``outside_db = -inf`` means no signal at all (zero linear gain).
    """

    radius_m: float = 100.0
    inside_db: float = -60.0
    outside_db: float = -math.inf

    def gain_db(self, d: ArrayLike) -> np.ndarray:
        """Gain in dB at distance ``d`` (m)."""
        return np.where(np.asarray(d, dtype=float) <= self.radius_m, self.inside_db,
                        self.outside_db)


_MODELS: dict[str, type] = {
    "exponential": ExponentialPathLoss,
    "log_distance": LogDistancePathLoss,
    "disc": DiscPathLoss,
}


def pathloss_from_config(cfg: dict[str, Any]) -> PathLoss:
    """Build a model from a config table such as ``{"model": "log_distance", "exponent": 3}``.

    Keys other than ``model`` are the dataclass fields above; unknown keys are an error that
    names the key, so a typo in a scenario file cannot silently fall back to a default.
    """
    cfg = dict(cfg)
    name = cfg.pop("model", "log_distance")
    try:
        cls = _MODELS[name]
    except KeyError:
        raise ValueError(f"unknown path-loss model {name!r}; expected one of "
                         f"{sorted(_MODELS)}") from None
    fields = set(cls.__dataclass_fields__)
    unknown = sorted(set(cfg) - fields)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for path-loss model {name!r}; "
                         f"expected {sorted(fields)}")
    return cls(**{k: float(v) for k, v in cfg.items()})
