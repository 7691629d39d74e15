"""Spatially correlated log-normal shadowing, the slow part of ``Y_ij`` in eq. (7).

Shadowing is a property of the environment, so it must be a *function of the two end
positions*: a robot that leaves a spot and comes back sees the same value again, which is what
the SPSA maneuvers of Algorithm 1 rely on.  A random walk over the distance travelled would not
have that property, so the field is built instead as a Gaussian random field over link
geometries ``(a, b)`` (transmitter and receiver positions) with the separable Gudmundson-style
covariance

    cov(S(a, b), S(a', b')) = sigma^2 exp(-|a - a'| / d_c) exp(-|b - b'| / d_c),

i.e. exponential decorrelation over the distance each end has moved (Gudmundson, Electronics
Letters 27(23), 1991, for one end; the product form for two moving ends), which also correlates
nearby link geometries with each other.  It is drawn by random Fourier features (Rahimi & Recht,
2007): the spectral density of ``exp(-|r| / d_c)`` in D dimensions is a multivariate Cauchy
distribution with scale ``1 / d_c``, so a sum of M cosines with frequencies drawn from it has
exactly this covariance in expectation and is close to Gaussian for M in the hundreds.

Because ``cos(A(a) + B(b)) = cos A cos B - sin A sin B``, all n^2 pairs come out of two n x M
by M x n matrix products, which keeps an all-pairs update of 200 nodes well inside a
millisecond budget.  Shadowing is reciprocal (same obstacles both ways): the field is
symmetrised, ``(S(a, b) + S(b, a))``, and renormalised so every link keeps variance sigma^2.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

#: Positions are handled in 3-D; planar positions get z = 0.
DIM = 3
#: Highest spatial frequency of the field (rad/m): one cycle per metre, about three
#: wavelengths at 915 MHz, the scale below which variation is fast fading, not shadowing.
MAX_FREQ_RAD_PER_M = 2.0 * np.pi


def _as3d(p: ArrayLike) -> np.ndarray:
    p = np.atleast_2d(np.asarray(p, dtype=float))
    if p.shape[1] > DIM:
        raise ValueError(f"positions must have at most {DIM} coordinates, got {p.shape[1]}")
    if p.shape[1] < DIM:
        p = np.hstack([p, np.zeros((p.shape[0], DIM - p.shape[1]))])
    return p


def _cos_sin(phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin in float32 after reduction to [-pi, pi] in float64.

    float32 trigonometry is vectorised by numpy and an order of magnitude faster than float64
    here; reducing first keeps the float32 argument error below 1e-6 rad.
    """
    r = (phase - (2.0 * np.pi) * np.rint(phase * (0.5 / np.pi))).astype(np.float32)
    return np.cos(r), np.sin(r)


def pairwise_distances(positions: ArrayLike) -> np.ndarray:
    """n x n Euclidean distance matrix."""
    p = _as3d(positions)
    sq = np.zeros((p.shape[0], p.shape[0]))
    for k in range(p.shape[1]):
        diff = p[:, k, None] - p[None, :, k]
        sq += diff * diff
    return np.sqrt(sq)


class CorrelatedShadowing:
    """A frozen shadowing field in dB, zero mean, std ``sigma_db``.

    ``decorrelation_m`` is the distance ``d_c`` at which the correlation falls to 1/e when one
    end moves.  ``n_features`` trades Gaussianity and accuracy of the covariance for speed.
    """

    def __init__(self, sigma_db: float = 4.0, decorrelation_m: float = 20.0,
                 n_features: int = 256, seed: int | np.random.SeedSequence = 0) -> None:
        if sigma_db < 0 or decorrelation_m <= 0 or n_features < 1:
            raise ValueError("need sigma_db >= 0, decorrelation_m > 0, n_features >= 1")
        self.sigma_db = float(sigma_db)
        self.decorrelation_m = float(decorrelation_m)
        self.n_features = int(n_features)
        rng = np.random.default_rng(seed)
        # Multivariate Cauchy = Gaussian / |Gaussian|, scaled by 1/d_c (spectral density of
        # the exponential kernel).
        self._wa = self._cauchy(rng, n_features) / self.decorrelation_m
        self._wb = self._cauchy(rng, n_features) / self.decorrelation_m
        self._phi = rng.uniform(0.0, 2.0 * np.pi, n_features)
        self._scale = self.sigma_db * np.sqrt(2.0 / n_features)

    def _cauchy(self, rng: np.random.Generator, m: int) -> np.ndarray:
        w = rng.standard_normal((m, DIM)) / np.abs(rng.standard_normal((m, 1)))
        # Redraw frequencies finer than MAX_FREQ_RAD_PER_M: sub-metre structure belongs to fast
        # fading, and huge arguments make cos() take libm's slow path.  At d_c = 20 m this
        # touches well under 1% of the spectrum.
        while True:
            bad = np.linalg.norm(w, axis=1) / self.decorrelation_m > MAX_FREQ_RAD_PER_M
            if not bad.any():
                return w
            k = int(bad.sum())
            w[bad] = rng.standard_normal((k, DIM)) / np.abs(rng.standard_normal((k, 1)))

    def _norm(self, d: np.ndarray) -> np.ndarray:
        # Var(S(a,b) + S(b,a)) = 2 sigma^2 (1 + exp(-2 |a - b| / d_c)).
        return np.sqrt(2.0 * (1.0 + np.exp(-2.0 * d / self.decorrelation_m)))

    def matrix_db(self, positions: ArrayLike, distances: np.ndarray | None = None) -> np.ndarray:
        """Symmetric n x n matrix of shadowing for every pair of ``positions`` (n x 2|3).

        ``distances`` (the n x n distance matrix) may be passed when the caller has it.
        """
        p = _as3d(positions)
        ca, sa = _cos_sin(p @ self._wa.T + self._phi)
        cb, sb = _cos_sin(p @ self._wb.T)
        s = self._scale * (ca @ cb.T - sa @ sb.T).astype(float)
        d = pairwise_distances(p) if distances is None else distances
        return (s + s.T) / self._norm(d)

    def pairs_db(self, pos_a: ArrayLike, pos_b: ArrayLike) -> np.ndarray:
        """Shadowing for the links ``pos_a[k] <-> pos_b[k]`` (reciprocal, one value per link)."""
        pa, pb = _as3d(pos_a), _as3d(pos_b)
        if pa.shape != pb.shape:
            raise ValueError("pos_a and pos_b must have the same shape")
        ab = np.cos(pa @ self._wa.T + pb @ self._wb.T + self._phi).sum(axis=1)
        ba = np.cos(pb @ self._wa.T + pa @ self._wb.T + self._phi).sum(axis=1)
        d = np.linalg.norm(pa - pb, axis=1)
        return self._scale * (ab + ba) / self._norm(d)

    def correlation(self, moved_a_m: ArrayLike, moved_b_m: ArrayLike) -> np.ndarray:
        """Model correlation of one (unsymmetrised) link after its ends moved by these distances."""
        return np.exp(-(np.asarray(moved_a_m, float) + np.asarray(moved_b_m, float))
                      / self.decorrelation_m)
