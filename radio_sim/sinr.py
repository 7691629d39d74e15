"""SINR (22) and capacity (21) of a set of simultaneously active links.

Three interference models (docs/design.md, "Interference"):

- ``"none"``: distinct bands per pair, as in Section IV; SINR = SNR.
- ``"paper"``: eq. (22) as printed, interference at link (i, j) = sum over the other active
  links (k, l) on the band of ``h_kl p_kl``, the interfering links' *own* received powers.
- ``"physical"``: interference at receiver j = sum of ``h_kj p_kl``, what the interferer's
  transmitter actually puts into j's antenna.  This is the simulator's truth.

Only links on the same band interfere.  A node's gain to itself is zero, so its own
transmissions on other links are not counted at its own receiver (half-duplex scheduling is the
MAC's business, not the channel's).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

INTERFERENCE_MODELS = ("none", "paper", "physical")


def sinr(gain_w: ArrayLike, links: ArrayLike, power_w: ArrayLike, noise_w: ArrayLike,
         interference: str = "physical", band: ArrayLike | None = None) -> np.ndarray:
    """SINR of each active link.

    ``gain_w``: linear gains, (n, n) for one band or (F, n, n), entry [f, i, j] from i to j.
    ``links``: (L, 2) integer array of (transmitter, receiver).  ``power_w``: (L,) transmit
    powers.  ``noise_w``: receiver noise, scalar, per band (F,), or per band and node (F, n).
    ``band``: (L,) band index of each link (default all on band 0).
    """
    if interference not in INTERFERENCE_MODELS:
        raise ValueError(f"unknown interference model {interference!r}; "
                         f"expected one of {INTERFERENCE_MODELS}")
    g = np.asarray(gain_w, dtype=float)
    if g.ndim == 2:
        g = g[None]
    n_bands, n, _ = g.shape
    lk = np.asarray(links, dtype=int).reshape(-1, 2)
    tx, rx = lk[:, 0], lk[:, 1]
    p = np.asarray(power_w, dtype=float)
    bd = np.zeros(len(lk), dtype=int) if band is None else np.asarray(band, dtype=int)
    if p.shape != (len(lk),) or bd.shape != (len(lk),):
        raise ValueError("power_w and band must have one entry per link")
    if np.any(p < 0) or not np.all(np.isfinite(p)):
        raise ValueError("transmit powers must be finite and >= 0")
    noise = np.broadcast_to(np.asarray(noise_w, dtype=float).reshape(
        (-1, 1) if np.ndim(noise_w) == 1 else np.shape(noise_w)), (n_bands, n))
    signal = g[bd, tx, rx] * p
    interf = np.zeros(len(lk))
    if interference != "none":
        for f in np.unique(bd):
            on = bd == f
            if interference == "paper":
                interf[on] = signal[on].sum() - signal[on]
            else:
                # Total power each node puts on the band, then what reaches every receiver.
                p_node = np.bincount(tx[on], weights=p[on], minlength=n)
                at_rx = g[f].T @ p_node
                interf[on] = at_rx[rx[on]] - signal[on]
        interf = np.maximum(interf, 0.0)  # rounding in the subtraction
    return signal / (noise[bd, rx] + interf)


def capacity(sinr_value: ArrayLike, K: float = 1.0) -> np.ndarray:
    """Eq. (21): ``C = K ln(1 + SINR)`` (K in the rate unit per nat, e.g. bit/s per nat)."""
    return K * np.log1p(np.asarray(sinr_value, dtype=float))
