"""Fast fading: time-correlated Rayleigh or Rician power gains, the fast part of ``Y_ij`` (7).

Each link carries a complex Gaussian gain ``g`` evolving as a first-order Gauss-Markov process,

    g(t + dt) = rho g(t) + sqrt(1 - rho^2) w,   rho = exp(-dt / T_c),   w ~ CN(0, 1),

so ``T_c`` (the coherence time) is the 1/e time of the gain's autocorrelation and the process is
exact for any, even irregular, ``dt``.  (Clarke's Bessel autocorrelation would oscillate; the
exponential is the usual first-order simplification.)  The channel amplitude is

    h = sqrt(K / (K + 1)) + sqrt(1 / (K + 1)) g

(Rician with K factor ``K``; ``K = 0`` is Rayleigh), so the mean power ``E|h|^2`` is 1 and the
fading never biases the path loss.  The two directions of a SiK link are sampled independently
by default: the radios hop over tens of channels in separate TDM windows, so the two directions
are rarely measured on the same channel at the same instant.
"""

from __future__ import annotations

import numpy as np


class TimeCorrelatedFading:
    """Fading power gains for an array of links of a given ``shape``."""

    def __init__(self, shape: int | tuple[int, ...], coherence_s: float = 0.2,
                 k_factor: float = 0.0, seed: int | np.random.SeedSequence = 0,
                 start_s: float = 0.0) -> None:
        if coherence_s <= 0 or k_factor < 0:
            raise ValueError("need coherence_s > 0 and k_factor >= 0")
        self.coherence_s = float(coherence_s)
        self.k_factor = float(k_factor)
        self._rng = np.random.default_rng(seed)
        self._g = self._cn(np.shape(np.empty(shape)))
        self._t = float(start_s)
        self._los = np.sqrt(self.k_factor / (self.k_factor + 1.0))
        self._nlos = np.sqrt(1.0 / (self.k_factor + 1.0))

    def _cn(self, shape: tuple[int, ...]) -> np.ndarray:
        # CN(0, 1): real and imaginary parts each N(0, 1/2).
        z = self._rng.standard_normal((2, *shape))
        return (z[0] + 1j * z[1]) * np.sqrt(0.5)

    @property
    def time(self) -> float:
        """Time of the current sample."""
        return self._t

    def advance(self, now: float) -> None:
        """Move the process to time ``now`` (no-op if ``now`` is not later than the last time)."""
        dt = now - self._t
        if dt <= 0.0:
            return
        rho = np.exp(-dt / self.coherence_s)
        self._g = rho * self._g + np.sqrt(1.0 - rho * rho) * self._cn(self._g.shape)
        self._t = float(now)

    def power(self, now: float | None = None) -> np.ndarray:
        """Linear power gains ``|h|^2`` (mean 1), advanced to ``now`` if given."""
        if now is not None:
            self.advance(now)
        h = self._los + self._nlos * self._g
        return h.real * h.real + h.imag * h.imag

    def power_db(self, now: float | None = None) -> np.ndarray:
        """Fading gains in dB."""
        return 10.0 * np.log10(np.maximum(self.power(now), 1e-30))
