"""Interference between SiK pairs on one shared band (``[channel] shared_band = true``).

What SiK does (``Firmware/radio/freq_hopping.c``, ``tdm.c``): a pair hops over
``NUM_CHANNELS`` channels (S10, default 50) in an order shuffled from its NETID, moving to the
next channel every time a TDM transmit window opens or closes (every 117.5 ms at 64 kbps).
Pairs with different NETIDs hop independently and are not synchronised, so another pair's
transmission reaches a receiver only when both pairs are on the same channel at that moment
(probability ``1 / num_channels``) and that radio is on the air then (its duty cycle ``d_k``).
When it does, it arrives at full power ``p_k h_kj`` and the packet it overlaps is most likely
lost; otherwise it is not there at all.

The model (:class:`HoppingBand`), drawn once per channel step (0.1 s, about one SiK dwell):
for every pair of links ``(l, m)`` one seeded draw says whether they are on the same channel
during the step (probability ``1 / num_channels``, the same event for both); for every
interfering pair one draw says which of its two radios, if any, is on the air (radio ``a``
with probability ``d_a``, ``b`` with ``d_b``, never both: TDM gives them alternate windows).
The interference at a receiver of link ``l`` for the step is the full power ``p_k h_kj`` of
every radio ``k`` that is on the air on ``l``'s channel, and 0 when none is.  The SiK
emulation takes one steady interference power per receiver between channel updates
(``SikLink.set_channel``) and computes each packet's error rate from its SINR, so a step with a
hit loses the packets the collision would lose, and a step without one loses none to
interference: the packet loss rate is that of whole-packet collisions, ``d_k / num_channels``
per interferer on average.

Why not the mean power ``sum_k p_k h_kj d_k / num_channels`` (:func:`mean_interference_mw`)
as a steady level: with powers comparable to the signal it lowers every packet's SINR by a
little, which for an uncoded FSK packet costs nothing until the sum reaches a threshold and
then everything; real collisions cost a few percent of the packets at any power.  The mean
level is the expectation of this model's level, and what the planner's scaled interference
(``groundstation.planner.Channel.interference_scale``) stands for.

Biases of the step draws: a hit lasts a whole step, so losses come in bursts of up to one step
(a real collision hits only the packets that overlap the interferer's, a fraction ``d_k`` of
the dwell), and a step draws afresh where real hop sequences repeat every ``num_channels``
hops; the mean loss is the same.  A packet overlapping an interferer's only in part is lost in
reality and here only with the step's draw, so the loss is slightly low when interferers send
short bursts.  Every pair is taken to have its own NETID (the scenario's radios share one
``SikParams``, whose NETID the emulation never compares across pairs).  Radios on the
receiving node itself are left out (half duplex: a node does not receive on the band while one
of its own radios sends on it), as in the planner's ``physical`` model.  With
``num_channels = 1`` (no hopping) the same draws give collisions in time only.

Deterministic: the draws come from the scenario's seed (a stream of its own), one fixed-size
batch per step, so the same scenario and seed give the same interference at every step.
"""

from __future__ import annotations

import numpy as np

#: spawn key of the hopping draws' stream under the scenario's seed, far from the small keys
#: that ``SeedSequence.spawn`` gives the links and the channel model
HOP_STREAM = 0x484F50   # "HOP"


def received_mw(gains_db: np.ndarray, ends: np.ndarray, tx_dbm: np.ndarray) -> np.ndarray:
    """Power (mW) each radio would put at each other link's receivers if always on the air.

    ``gains_db``: n x n channel truth, [k, m] from node k to node m; ``ends``: E x 2 node
    indices of each link's sides a and b; ``tx_dbm``: E x 2, each radio's TXPOWER.  Radios are
    numbered ``2 l + s`` (link ``l``, side ``s``: 0 = a, 1 = b); entry [k, r] is ``p_k h_kr``
    for radio ``k`` transmitting and radio ``r`` receiving, 0 for the radios of the same link
    and those on the receiving node itself.
    """
    node = np.asarray(ends, dtype=np.intp).reshape(-1)
    link = np.repeat(np.arange(len(node) // 2), 2)
    h = 10.0 ** (np.asarray(gains_db, dtype=float) / 10.0)
    np.fill_diagonal(h, 0.0)
    hit = (link[:, None] != link[None, :]) & (node[:, None] != node[None, :])
    c = np.where(hit, h[node[:, None], node[None, :]], 0.0)
    p = 10.0 ** (np.asarray(tx_dbm, dtype=float).reshape(-1) / 10.0)
    return p[:, None] * c


def mean_interference_mw(gains_db: np.ndarray, ends: np.ndarray, tx_dbm: np.ndarray,
                         duty: np.ndarray, num_channels: int = 1) -> np.ndarray:
    """Mean interference power (mW) at every link's two receivers: ``sum p_k h_kj d_k / C``.

    ``duty``: E x 2, each radio's fraction of time on the air; ``num_channels`` C: channels
    the pairs hop over independently.  E x 2, columns a and b.  The expectation of
    :meth:`HoppingBand.interference_mw`.
    """
    w = np.asarray(duty, dtype=float).reshape(-1) / num_channels
    # a masked sum, not BLAS: exact zeros, the same bits on every run
    return (w[:, None] * received_mw(gains_db, ends, tx_dbm)).sum(axis=0).reshape(-1, 2)


class HoppingBand:
    """The links' radios on one band, hopping over ``num_channels`` channels (module docstring).

    ``ends``: E x 2 node indices of each link's sides; ``seed``: the scenario's seed.
    """

    def __init__(self, ends: np.ndarray, num_channels: int, seed: int) -> None:
        if num_channels < 1:
            raise ValueError(f"num_channels must be at least 1, got {num_channels!r}")
        self.ends = np.asarray(ends, dtype=np.intp).reshape(-1, 2)
        self.num_channels = int(num_channels)
        self._rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(HOP_STREAM,)))
        E = len(self.ends)
        self._upper = np.triu(np.ones((E, E), bool), k=1)
        #: steps so far, and those in which each receiver (E x 2) was hit
        self.steps = 0
        self.hits = np.zeros((E, 2), dtype=np.int64)

    def draw(self, duty: np.ndarray) -> np.ndarray:
        """One step's draws: 2E x 2E mask [transmitting radio, receiving radio] of the radios
        on the air on the receiver's channel (radios of one link never hit each other)."""
        E = len(self.ends)
        rng = self._rng
        # same channel: one draw per unordered pair of links, the same event for both
        u = rng.random((E, E))
        same = (u < 1.0 / self.num_channels) & self._upper
        same |= same.T
        # on the air: one draw per link, a below d_a, b at or above 1 - d_b
        d = np.clip(np.asarray(duty, dtype=float).reshape(E, 2), 0.0, 1.0)
        v = rng.random(E)
        on = np.stack([v < d[:, 0], v >= 1.0 - d[:, 1]], axis=1).reshape(-1)
        return np.repeat(np.repeat(same, 2, axis=0), 2, axis=1) & on[:, None]

    def interference_mw(self, gains_db: np.ndarray, tx_dbm: np.ndarray,
                        duty: np.ndarray) -> np.ndarray:
        """Interference (mW) at every link's two receivers for the next step, E x 2.

        ``gains_db`` and ``tx_dbm`` as for :func:`received_mw`, ``duty`` each radio's fraction
        of the last step on the air."""
        hit = self.draw(duty)
        i_mw = np.where(hit, received_mw(gains_db, self.ends, tx_dbm), 0.0).sum(axis=0)
        i_mw = i_mw.reshape(-1, 2)
        self.steps += 1
        self.hits += i_mw > 0.0
        return i_mw
