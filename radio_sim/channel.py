"""The channel truth: gains between every pair of nodes on every band, eq. (7).

``h_ij|dB = l^f(x_i, x_j) + Y_ij``, where ``l^f`` is a path-loss backend (``pathloss``) and
``Y_ij`` the sum of spatially correlated shadowing (``shadowing``, a function of both end
positions, shared by the bands because the obstacles are the same) and time-correlated fast
fading (``fading``, independent per band and per direction).  Gains are power gains in dB:
received dBm = transmit dBm + gain.  The diagonal (a node to itself) is ``-inf``.

This is what the simulator believes is physically true.  The ground-station planner only ever
sees its own exponential model (19); the gap between the two is deliberate (docs/design.md,
"The channel truth and the planner's model").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .fading import TimeCorrelatedFading
from .pathloss import DEFAULT_FREQ_HZ, LogDistancePathLoss, PathLoss, pathloss_from_config
from .shadowing import CorrelatedShadowing, _as3d, pairwise_distances

#: Receiver noise floor: SiK radios idle at raw 18-28 (about -117..-112 dBm) in the reference
#: flights; -117 dBm is the quieter day.
DEFAULT_NOISE_DBM = -117.0


@dataclass(frozen=True)
class Band:
    """One frequency band (the paper's tone ``f``) with its own path loss and noise floor."""

    name: str = "915MHz"
    freq_hz: float = DEFAULT_FREQ_HZ
    pathloss: PathLoss = field(default_factory=LogDistancePathLoss)
    noise_dbm: float = DEFAULT_NOISE_DBM


@dataclass(frozen=True)
class ShadowingParams:
    """Log-normal shadowing: std in dB and decorrelation distance ``d_c`` in metres."""

    sigma_db: float = 4.0
    decorrelation_m: float = 20.0
    n_features: int = 256


@dataclass(frozen=True)
class FadingParams:
    """Fast fading: coherence time in seconds and Rician K factor (0 = Rayleigh)."""

    coherence_s: float = 0.2
    k_factor: float = 0.0


class ChannelModel:
    """Gains for ``n_nodes`` nodes on ``bands``; seeded, sans-IO (time and positions in).

    Call :meth:`gains_db` with increasing times; each call advances the fading processes, so the
    same seed and the same sequence of calls give identical samples.
    """

    def __init__(self, n_nodes: int, bands: Sequence[Band] = (Band(),),
                 shadowing: ShadowingParams | None = ShadowingParams(),
                 fading: FadingParams | None = FadingParams(), seed: int = 0) -> None:
        if n_nodes < 1 or not bands:
            raise ValueError("need at least one node and one band")
        self.n_nodes = int(n_nodes)
        self.bands = tuple(bands)
        self.seed = int(seed)
        ss = np.random.SeedSequence(self.seed)
        sh_seed, *fd_seeds = ss.spawn(1 + len(self.bands))
        self.shadowing = (CorrelatedShadowing(shadowing.sigma_db, shadowing.decorrelation_m,
                                              shadowing.n_features, sh_seed)
                          if shadowing is not None and shadowing.sigma_db > 0 else None)
        self.fading = ([TimeCorrelatedFading((self.n_nodes, self.n_nodes), fading.coherence_s,
                                             fading.k_factor, s) for s in fd_seeds]
                       if fading is not None else None)
        self._noise_w = np.array([10.0 ** ((b.noise_dbm - 30.0) / 10.0) for b in self.bands])

    @property
    def noise_w(self) -> np.ndarray:
        """Receiver noise power per band in W (the paper's ``sigma_j^f``, equal for all j)."""
        return self._noise_w.copy()

    def _positions(self, positions: ArrayLike) -> np.ndarray:
        p = _as3d(positions)
        if p.shape[0] != self.n_nodes:
            raise ValueError(f"expected {self.n_nodes} positions, got {p.shape[0]}")
        if not np.all(np.isfinite(p)):
            raise ValueError("positions must be finite")
        return p

    def distances(self, positions: ArrayLike) -> np.ndarray:
        """n x n matrix of distances in metres."""
        return pairwise_distances(self._positions(positions))

    def mean_gain_db(self, positions: ArrayLike, distances: np.ndarray | None = None
                     ) -> np.ndarray:
        """Deterministic part ``l^f(x_i, x_j)`` for every band: shape (F, n, n), diagonal -inf."""
        d = self.distances(positions) if distances is None else distances
        out = np.stack([np.asarray(b.pathloss.gain_db(d), dtype=float) for b in self.bands])
        idx = np.arange(self.n_nodes)
        out[:, idx, idx] = -np.inf
        return out

    def gains_db(self, now: float, positions: ArrayLike) -> np.ndarray:
        """Gains ``h_ij^f|dB`` at time ``now``: shape (F, n, n), entry [f, i, j] from i to j."""
        p = self._positions(positions)
        d = pairwise_distances(p)
        out = self.mean_gain_db(p, d)
        if self.shadowing is not None:
            out += self.shadowing.matrix_db(p, d)[None]
        if self.fading is not None:
            for f, fd in enumerate(self.fading):
                out[f] += fd.power_db(now)
        return out

    def gains_w(self, now: float, positions: ArrayLike) -> np.ndarray:
        """Linear power gains (0 on the diagonal), same layout as :meth:`gains_db`."""
        return 10.0 ** (self.gains_db(now, positions) / 10.0)

    @classmethod
    def from_config(cls, n_nodes: int, cfg: dict[str, Any], seed: int = 0) -> ChannelModel:
        """Build from a scenario's ``[channel]`` table (keys documented in README, Configuration).

        ``bands`` is a list of tables with ``name``, ``freq_hz``, ``noise_dbm`` and a
        ``pathloss`` table; ``shadowing`` and ``fading`` are tables of the dataclass fields, or
        ``false`` to turn the process off.
        """
        cfg = dict(cfg)
        bands = []
        for i, b in enumerate(cfg.pop("bands", [{}])):
            b = dict(b)
            pl = pathloss_from_config(b.pop("pathloss", {}))
            bands.append(Band(name=str(b.pop("name", f"band{i}")),
                              freq_hz=float(b.pop("freq_hz", DEFAULT_FREQ_HZ)), pathloss=pl,
                              noise_dbm=float(b.pop("noise_dbm", DEFAULT_NOISE_DBM))))
            if b:
                raise ValueError(f"channel.bands[{i}]: unknown key(s) {sorted(b)}")
        sh = _params(ShadowingParams, cfg.pop("shadowing", {}), "channel.shadowing")
        fd = _params(FadingParams, cfg.pop("fading", {}), "channel.fading")
        if cfg:
            raise ValueError(f"channel: unknown key(s) {sorted(cfg)}")
        return cls(n_nodes, bands, sh, fd, seed)


def _params(cls: type, value: Any, where: str) -> Any:
    if value is False:
        return None
    if not isinstance(value, dict):
        raise ValueError(f"{where}: expected a table or false, got {value!r}")
    unknown = sorted(set(value) - set(cls.__dataclass_fields__))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}")
    return cls(**value)
