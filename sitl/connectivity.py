"""The paper's connectivity experiment (Section IV, Figs. 1 and 2) and its model-based oracle.

``run_spsa`` flies the scenario's team in the fast simulator with one onboard ``Agent`` per
vehicle (RSSI from emulated SiK radios over the channel truth: log-distance path loss,
correlated shadowing, fading) and an event source announcing ``Z^k`` at each period start.

``run_oracle`` is the reference: the same events, the same safety filter and step limit, but the
*deterministic* gradient of (13) computed from the true mean path loss, no SPSA, no noise, no
flight (positions jump to the update) -- what Algorithm 1 would do with perfect gradients.

``metrics`` scores a trajectory the same way for both: the service cost ``c(min_i |Z^k - x_i|)``
of each event and its average over a sliding window (Fig. 2, top), the minimum and mean true
link gain over the topology (Fig. 2, bottom; the channel's mean path loss plus its frozen
shadowing, in the agents' unit: dB above the receiver's noise floor) and the mean link length.

``seed_figures`` judges one seed against its oracle run (issue 20: the network holds in every
run, not on average): after a transient, the per-period minimum gain's 5th percentile, lowest
value and share of periods at ``h_1 - 3 dB`` or more, the longest link at the end, Floodmin's
completeness and the end cost, each gap to the oracle checked against ``NETWORK_GOALS``.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from onboard import spsa
from onboard.agent import Agent, AgentConfig, AlgorithmParams, PeriodTiming
from onboard.safety import SafetyFilter
from onboard.signing import passphrase_key
from onboard.timesync import ClockParams
from radio_sim.pathloss import LogDistancePathLoss
from sitl.fastsim import FastSim, TlogOpener
from sitl.outputs import write_metrics
from sitl.scenario import Scenario
from sitl.sweep_exec import Runner, Task, values

#: Events are announced this long before their period starts (the ground station's lead).
EVENT_LEAD_S = 1.0
#: Virtual time at which period 0 starts: bring-up (warm-up, takeoff, fly to start) fits in it.
MISSION_START_S = 45.0
#: Length of one Floodmin round when the rounds follow the topology (the default timing's
#: 2 s for 3 rounds): SiK's latency (0.1-0.3 s) and the copies must fit in a round.
FLOOD_ROUND_S = 2.0 / 3.0
#: Periods left out of the per-seed network figures: the team is still flying out (issue 20
#: judges "after period 50"); clipped so that at least the last period counts.
TRANSIENT = 50
#: A period's minimum gain this far below h_1 still counts as holding the network (issue 20).
NEAR_H1_DB = 3.0
#: Issue 20's per-seed goals, each (figure, sense, bound): SPSA's figure minus the oracle's on
#: the same events for the gains, |SPSA / oracle - 1| for the longest link at the end, SPSA's
#: own share for Floodmin.
NETWORK_GOALS: dict[str, tuple[str, str, float]] = {
    "min_gain_p5": ("min_gain_p5_db", ">=", -2.0),
    "min_gain_lowest": ("min_gain_lowest_db", ">=", -4.0),
    "share_near_h1": ("share_near_h1", ">=", -0.05),
    "longest_link": ("longest_link_m", "<=", 0.20),
    "floodmin_complete": ("floodmin_complete", ">=", 0.95),
}
#: The goals that rank seeds for the worst one (the network's gains, what a field team sees).
GAIN_GOALS = ("min_gain_p5", "min_gain_lowest", "share_near_h1")
WORST_RULE = ("the seed whose gain goals (min_gain_p5, min_gain_lowest, share_near_h1) are "
              "missed by most, each miss (bound - value) in multiples of its allowance "
              "(2 dB, 4 dB, 0.05), the largest of the three; below 0 all are met, by that "
              "margin; ties: the lower seed")


def hop_diameter(sc: Scenario) -> int:
    """Largest hop count between two nodes of the scenario's topology (0 without links)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import shortest_path

    n = len(sc.vehicles)
    if not sc.links:
        return 0
    ij = np.array([(sc.index(a), sc.index(b)) for a, b in sc.links])
    adj = csr_matrix((np.ones(len(ij)), (ij[:, 0], ij[:, 1])), shape=(n, n))
    d = shortest_path(adj, directed=False, unweighted=True)
    return int(d[np.isfinite(d)].max())


def floodmin_defaults(sc: Scenario, alg: dict[str, Any], timing: dict[str, Any],
                      flood_s_default: float = PeriodTiming.flood_s) -> None:
    """In place: Floodmin's rounds, diameter and phase length from the topology, where the
    scenario leaves them out.

    Floodmin finds the minimum over the whole team only after as many rounds as the topology's
    hop diameter (Lynch's FloodMin, the paper's [23]); fewer leave two robots each believing it
    is i* on a team wider than that (fig1_like(20): 4-5 hops).  One round more than the
    diameter (at least the agent's default 3) lets a round's lost message be made up by the
    next round's (``onboard.floodmin``); each round keeps ``FLOOD_ROUND_S``.  The
    team's robots (``floodmin_team``) let a period complete by the ids its messages carried.
    """
    diam = hop_diameter(sc)
    if "floodmin_rounds" not in alg:
        rounds = max(AlgorithmParams.floodmin_rounds, diam + 1)
        if rounds > AlgorithmParams.floodmin_rounds:
            alg["floodmin_rounds"] = rounds
            timing.setdefault("flood_s", max(flood_s_default, rounds * FLOOD_ROUND_S))
    rounds = alg.get("floodmin_rounds", AlgorithmParams.floodmin_rounds)
    if "floodmin_diameter" not in alg and 1 <= diam <= rounds:
        alg["floodmin_diameter"] = diam
    if "floodmin_team" not in alg and sc.links:
        # the robots that can serve an event, so a period completes by ids as well as reach
        alg["floodmin_team"] = tuple(v.id for v in sc.vehicles if not v.fixed) or None


@dataclass
class ConnectivitySetup:
    """Everything about a run that is not the scenario file itself."""

    periods: int = 100
    window: int = 50
    max_step_m: float = 20.0
    min_separation_m: float = 5.0
    tx_power_dbm: float = 20.0
    algorithm: AlgorithmParams = field(default_factory=AlgorithmParams)
    timing: PeriodTiming = field(default_factory=PeriodTiming)
    #: the period clock agreed over the radios (False: each agent on its own time source)
    clock_sync: bool = True

    @classmethod
    def from_scenario(cls, sc: Scenario, periods: int | None = None) -> ConnectivitySetup:
        """Read the scenario's ``[algorithm]`` table (unknown keys are errors)."""
        a = dict(sc.algorithm)
        timing_kw = dict(a.pop("timing", {}))
        floodmin_defaults(sc, a, timing_kw)
        timing = PeriodTiming(**timing_kw)
        kw: dict[str, Any] = {}
        for key in ("max_step_m", "min_separation_m", "window", "tx_power_dbm"):
            if key in a:
                kw[key] = a.pop(key)
        alg_kw: dict[str, Any] = {}
        for key in ("kappa_1", "h_1", "penalty", "softness_db", "cost", "floodmin_rounds",
                    "floodmin_copies", "floodmin_diameter", "floodmin_team",
                    "floodmin_lost_periods", "guard", "guard_db"):
            if key in a:
                alg_kw[key] = a.pop(key)
        for key in ("gamma", "eps"):
            if key in a:
                alg_kw[key] = spsa.StepSchedule.from_config(a.pop(key))
        if a:
            raise ValueError(f"{sc.source}: algorithm: unknown key(s) {sorted(a)}")
        return cls(periods=periods or sc.periods, algorithm=AlgorithmParams(**alg_kw),
                   timing=timing, **kw)


def fig1_like(n: int, seed: int = 0) -> Scenario:
    """The packaged fig1 scenario with ``n`` nodes: a base station at the origin and ``n - 1``
    robots on a jittered 35 m grid beside it, Delaunay links, the same events and constants."""
    from sitl.scenario import grid_scenario, load_scenario

    base = load_scenario(Path(__file__).parent / "scenarios" / "fig1.toml")
    grid = grid_scenario(n, spacing_m=35.0, seed=seed)
    return replace(base, name=f"fig1-n{n}", vehicles=grid.vehicles, links=grid.links,
                   seed=seed, source=f"fig1_like({n})")


def draw_events(sc: Scenario, periods: int, seed: int) -> np.ndarray:
    """The events ``Z^0..Z^{K-1}`` (east, north) from the scenario's distribution."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xE7E7]))
    return sc.events.sample(rng, sc.workspace, periods)


def _noise_offset_db(sc: Scenario, setup: ConnectivitySetup) -> float:
    """Gain (dB) -> the agents' unit, dB above the noise floor: add TX power, remove noise."""
    ch = sc.channel_model()
    return setup.tx_power_dbm - ch.bands[0].noise_dbm


def run_oracle(sc: Scenario, events: np.ndarray, setup: ConnectivitySetup) -> np.ndarray:
    """Positions ``x^k`` (K+1, n, 2) under the exact gradient of (13) with the mean path loss."""
    ch = sc.channel_model()
    pl = ch.bands[0].pathloss
    off = _noise_offset_db(sc, setup)
    alg = setup.algorithm
    n = len(sc.vehicles)
    fixed = np.array([v.fixed for v in sc.vehicles])
    x = np.array([v.position for v in sc.vehicles], dtype=float)
    alt = np.array([v.altitude_m for v in sc.vehicles])
    nbrs = {i: [] for i in range(n)}
    for a, b in sc.links:
        i, j = sc.index(a), sc.index(b)
        nbrs[i].append(j)
        nbrs[j].append(i)
    filters = [SafetyFilter(sc.workspace, setup.max_step_m, setup.min_separation_m)
               for _ in range(n)]
    traj = [x.copy()]
    for k, z in enumerate(events):
        gamma = alg.gamma(k)
        mobile = [i for i in range(n) if not fixed[i]]
        i_star = min(mobile, key=lambda i: (float(np.linalg.norm(z - x[i])), i)) \
            if mobile else None
        new = x.copy()
        for i in mobile:
            u = np.zeros(2)
            for j in nbrs[i]:
                dvec = x[i] - x[j]
                d2 = float(dvec @ dvec) + (alt[i] - alt[j]) ** 2
                d = math.sqrt(d2)
                level = float(pl.gain_db(d)) + off
                w = spsa.penalty_weight(alg.penalty, level, alg.h_1, alg.softness_db)
                grad_l = _grad_l(pl, dvec, d)
                # Both directions of the link (h_ij and h_ji) have the same mean gradient.
                u += gamma * alg.kappa_1 * w * 2.0 * grad_l
            if i == i_star:
                u += spsa.coverage_step(z, x[i], gamma, alg.cost)
            others = [x[j] for j in nbrs[i]]
            new[i] = filters[i].filter(x[i] + u, x[i], others).x
        x = new
        traj.append(x.copy())
    return np.array(traj)


def _grad_l(pl: Any, dvec: np.ndarray, d: float) -> np.ndarray:
    """d l / d x_i of the mean path loss at horizontal offset ``dvec``, 3-D distance ``d``."""
    if isinstance(pl, LogDistancePathLoss):
        if d <= pl.d0_m:
            return np.zeros(2)
        return -10.0 * pl.exponent / math.log(10.0) * dvec / (d * d)
    h = 0.01
    base = float(pl.gain_db(d))
    g = np.zeros(2)
    for m in range(2):
        e = dvec.copy()
        e[m] += h
        g[m] = (float(pl.gain_db(math.sqrt(d * d - dvec @ dvec + e @ e))) - base) / h
    return g


def clock_reference(sc: Scenario) -> int:
    """The node whose clock the swarm follows (``onboard.timesync``): the first base station
    (its host clock is GPS- or NTP-disciplined, and the ground station beside it keeps the same
    time), else the lowest id."""
    fixed = [v.id for v in sc.vehicles if v.fixed]
    return min(fixed) if fixed else min(v.id for v in sc.vehicles)


def sim_agent_config(sc: Scenario, spec: Any, radios: dict[str, int], epoch: float, setup: Any,
                     key: bytes | None, **extra: Any) -> AgentConfig:
    """The configuration of one simulated vehicle's agent: the scenario's team, frame and
    workspace, the setup's limits, timing and algorithm, the period clock following
    :func:`clock_reference` (``extra``: e.g. rate mode)."""
    extra.setdefault("clock", ClockParams(
        reference=clock_reference(sc) if getattr(setup, "clock_sync", True) else None))
    return AgentConfig(id=spec.id, sysid=spec.sysid, origin=sc.origin, radios=radios,
                       neighbour_sysids={v.id: v.sysid for v in sc.vehicles},
                       altitude_m=spec.altitude_m, start=spec.position,
                       workspace=sc.workspace, max_step_m=setup.max_step_m,
                       min_separation_m=setup.min_separation_m, timing=setup.timing,
                       algorithm=setup.algorithm, mission_start_unix=epoch + MISSION_START_S,
                       takeoff=not spec.fixed, seed=sc.seed * 1000 + spec.id,
                       signing_key=key, fixed=spec.fixed, **extra)


def run_spsa(sc: Scenario, events: np.ndarray, setup: ConnectivitySetup,
             run_dir: Path | None = None) -> tuple[np.ndarray, dict[int, Agent], dict[str, Any]]:
    """Fly Algorithm 1 in the fast simulator; returns ``x^k`` (K+1, n, 2), agents, timings."""
    agents: dict[int, Agent] = {}
    # Every agent <-> agent link is signed, as in the field; the run's key follows its seed.
    key = passphrase_key(f"mavswarm-sim-{sc.seed}")

    def factory(spec: Any, radios: dict[str, int], tlogs: TlogOpener | None,
                epoch: float) -> Agent:
        cfg = sim_agent_config(sc, spec, radios, epoch, setup, key)
        agent = Agent(cfg, tlogs=tlogs and tlogs(f"agent{spec.id}-"), epoch_s=epoch)
        agents[spec.id] = agent
        return agent

    wall0 = time.perf_counter()
    sim = FastSim(sc, run_dir=run_dir, companion=factory)
    period = setup.timing.period_s
    for k, z in enumerate(events):
        sim.at(MISSION_START_S + k * period - EVENT_LEAD_S,
               lambda now, k=k, z=z: [a.set_event(k, z) for a in agents.values()])
    t_end = MISSION_START_S + len(events) * period + 1.0
    sim.run_until(t_end)
    sim.close()
    wall = time.perf_counter() - wall0
    traj = trajectory(sc, agents, len(events))
    info = {"wall_s": wall, "simulated_s": t_end, "realtime_factor": t_end / wall,
            "period_s": period, "flight_s": len(events) * period}
    return traj, agents, info


def _share_of_periods(agents: dict[int, Agent], what: Any) -> float:
    """Share of the mobile agents' period records for which ``what(record)`` holds."""
    recs = [r for a in agents.values() if not a.cfg.fixed for r in a.records]
    return sum(bool(what(r)) for r in recs) / max(len(recs), 1)


def floodmin_complete(agents: dict[int, Agent]) -> float:
    """Share of the mobile agents' periods whose Floodmin completed, its reach covering the
    topology (the others take no coverage step)."""
    return _share_of_periods(agents, lambda r: r.floodmin_complete)


def guard_share(agents: dict[int, Agent]) -> float:
    """Share of the mobile agents' periods in which the connectivity guard held a link."""
    return _share_of_periods(agents, lambda r: r.guarded)


def trajectory(sc: Scenario, agents: dict[int, Any], periods: int) -> np.ndarray:
    """``x^k`` (K+1, n, 2) from the agents' period records (``new_x`` of period k is
    ``x^{k+1}``); fixed nodes at their positions, periods a robot did not run held."""
    traj = np.full((periods + 1, len(sc.vehicles), 2), np.nan)
    for idx, spec in enumerate(sc.vehicles):
        traj[0, idx] = spec.position
        if spec.fixed:
            traj[:, idx] = spec.position
            continue
        for r in agents[spec.id].records:
            if 0 <= r.k < periods:
                traj[r.k + 1, idx] = r.new_x
    hold_missing(traj)
    return traj


def hold_missing(traj: np.ndarray) -> None:
    """In place: a period an agent missed (failsafe, NaN) keeps its previous position."""
    for k in range(1, len(traj)):
        bad = np.isnan(traj[k])
        traj[k][bad] = traj[k - 1][bad]


def windowed_mean(cost: np.ndarray, window: int) -> np.ndarray:
    """Mean of each period's cost and the ``window - 1`` before it (fewer at the start)."""
    csum = np.cumsum(np.insert(cost, 0, 0.0))
    idx = np.arange(1, len(cost) + 1)
    lo = np.maximum(0, idx - max(1, window))
    return (csum[idx] - csum[lo]) / (idx - lo)


def metrics(sc: Scenario, traj: np.ndarray, events: np.ndarray, setup: ConnectivitySetup
            ) -> dict[str, np.ndarray]:
    """Per-period scores of a trajectory (see the module docstring)."""
    ch = sc.channel_model()
    off = _noise_offset_db(sc, setup)
    cost_fn = spsa.COSTS[setup.algorithm.cost][0]
    alt = np.array([v.altitude_m for v in sc.vehicles])
    pairs = np.array([(sc.index(a), sc.index(b)) for a, b in sc.links], dtype=int)
    mobile = np.array([not v.fixed for v in sc.vehicles])
    K = len(events)
    cost = np.empty(K)
    gmin, gmean, length = np.empty(K), np.empty(K), np.empty(K)
    for k in range(K):
        x = traj[k]
        d_ev = np.linalg.norm(x[mobile] - events[k], axis=1)
        cost[k] = cost_fn(float(d_ev.min()))
        if len(pairs):
            lg = _true_link_gains(ch, x, alt, pairs, off)
            gmin[k], gmean[k] = lg.min(), lg.mean()
            length[k] = float(np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1).mean())
        else:
            gmin[k] = gmean[k] = length[k] = np.nan
    return {"cost": cost, "windowed_cost": windowed_mean(cost, setup.window), "min_gain_db": gmin,
            "mean_gain_db": gmean, "mean_link_m": length}


def _true_link_gains(ch: Any, x: np.ndarray, alt: np.ndarray, pairs: np.ndarray, off: float
                     ) -> np.ndarray:
    """Each link's true gain (mean path loss + frozen shadowing, dB above noise) at ``x``."""
    pos = np.column_stack([x, alt])
    g = ch.mean_gain_db(pos)[0]
    if ch.shadowing is not None:
        g = g + ch.shadowing.matrix_db(pos)
    return g[pairs[:, 0], pairs[:, 1]] + off


def end_links(sc: Scenario, x: np.ndarray, setup: ConnectivitySetup) -> list[dict[str, Any]]:
    """The topology's links at positions ``x`` (n, 2): vehicle ids, horizontal length (m, as
    ``mean_link_m``) and true gain (dB above noise, as ``min_gain_db``)."""
    if not sc.links:
        return []
    pairs = np.array([(sc.index(a), sc.index(b)) for a, b in sc.links], dtype=int)
    alt = np.array([v.altitude_m for v in sc.vehicles])
    gains = _true_link_gains(sc.channel_model(), x, alt, pairs, _noise_offset_db(sc, setup))
    lengths = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    return [{"link": [a, b], "length_m": float(d), "gain_db": float(g)}
            for (a, b), d, g in zip(sc.links, lengths, gains, strict=True)]


def _goal(value: float, sense: str, bound: float) -> dict[str, Any]:
    # A figure exactly at its bound meets it; the tolerance absorbs float rounding of
    # differences such as 0.47 - 0.52.
    ok = value >= bound - 1e-9 if sense == ">=" else value <= bound + 1e-9
    return {"value": value, "bound": bound, "sense": sense, "ok": bool(ok)}


def seed_figures(sc: Scenario, result: dict[str, Any], setup: ConnectivitySetup,
                 transient: int = TRANSIENT) -> dict[str, Any]:
    """Issue 20's figures of one seed's SPSA and oracle runs and its goals evaluated.

    ``result`` holds both runs' ``metrics`` ("spsa", "oracle"), their end positions ("end"),
    Floodmin's completeness and the flight time (see ``seed_result``).  Gain figures are over
    periods ``transient..K-1`` (``transient`` clipped to ``K - 1``).
    """
    h_1 = setup.algorithm.h_1
    figs: dict[str, Any] = {"seed": result["seed"]}
    t = max(0, min(transient, len(result["spsa"]["min_gain_db"]) - 1))
    for who in ("spsa", "oracle"):
        m = result[who]
        g = np.asarray(m["min_gain_db"][t:], dtype=float)
        links = end_links(sc, np.asarray(result["end"][who]), setup)
        figs[who] = {
            "min_gain_p5_db": float(np.percentile(g, 5)),
            "min_gain_lowest_db": float(g.min()),
            "share_near_h1": float(np.mean(g >= h_1 - NEAR_H1_DB)),
            "longest_link_m": max((lk["length_m"] for lk in links), default=float("nan")),
            "windowed_cost_end": float(m["windowed_cost"][-1]),
            "end_positions": np.asarray(result["end"][who]).tolist(),
            "end_links": links,
        }
    figs["transient"] = t
    figs["flight_min"] = result["flight_s"] / 60.0
    figs["floodmin_complete"] = result["floodmin_complete"]
    figs["guard_share"] = result.get("guard_share", 0.0)
    s, o = figs["spsa"], figs["oracle"]
    figs["cost_ratio"] = s["windowed_cost_end"] / o["windowed_cost_end"]
    goals = {}
    for name, (fig, sense, bound) in NETWORK_GOALS.items():
        if name == "floodmin_complete":
            value = figs["floodmin_complete"]
        elif name == "longest_link":
            # An oracle without links (none in the topology) has no length to be within 20% of.
            value = abs(s[fig] / o[fig] - 1.0) if o[fig] > 0 else float("nan")
        else:
            value = s[fig] - o[fig]
        goals[name] = _goal(value, sense, bound)
    figs["goals"] = goals
    figs["goals_ok"] = all(gl["ok"] for gl in goals.values())
    # WORST_RULE: the gain goal missed by most, in multiples of its allowance.
    figs["worst_score"] = max((goals[n]["bound"] - goals[n]["value"]) / abs(goals[n]["bound"])
                              for n in GAIN_GOALS)
    return figs


def worst_seed(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """The per-seed figures of the worst seed by ``WORST_RULE``."""
    def key(f: dict[str, Any]) -> tuple[float, int]:
        score = f["worst_score"]
        return (score if math.isfinite(score) else -math.inf, -f["seed"])
    return max(per_seed, key=key)


def _row(cells: tuple[str, ...], widths: tuple[int, ...]) -> str:
    return "  ".join(c.rjust(w) if k == 0 else c.ljust(w)
                     for k, (c, w) in enumerate(zip(cells, widths, strict=True)))


@dataclass
class ConnectivityReport:
    """What ``mavswarm sim connectivity`` prints and writes."""

    run_dir: Path
    data: dict[str, Any]

    def text(self) -> str:
        """A short human-readable summary."""
        d = self.data
        s, o = d["spsa"], d["oracle"]
        lines = [f"mavswarm sim connectivity: {d['scenario']}, {d['periods']} periods, "
                 f"seeds {d['seeds']}, penalty {d['penalty']!r} (kappa_1 {d['kappa_1']}, "
                 f"h_1 {d['h_1']} dB above noise), connectivity guard "
                 + (f"at {d['guard_db']:g} dB" if d.get("guard") else "off")]
        for label, k in (("first", 0), ("last", -1)):
            lines.append(f"  {label} window: cost SPSA {s['windowed_cost'][k]:.1f} vs oracle "
                         f"{o['windowed_cost'][k]:.1f}; min gain {s['min_gain_db'][k]:.1f} vs "
                         f"{o['min_gain_db'][k]:.1f} dB; mean link {s['mean_link_m'][k]:.0f} vs "
                         f"{o['mean_link_m'][k]:.0f} m")
        lines.append(f"  flight time {d['flight_s'] / 60:.1f} min ({d['period_s']:.0f} s per "
                     f"period); simulated in {d['wall_s']:.1f} s")
        lines.append(f"  Floodmin complete in {100 * d['floodmin_complete']:.1f}% of agent-periods")
        lines += self._seed_lines()
        lines.append(f"  outputs in {self.run_dir}/: " + ", ".join(d["files"]))
        return "\n".join(lines)

    def _seed_lines(self) -> list[str]:
        d = self.data
        if "per_seed" not in d:
            return []
        near = d["h_1"] - NEAR_H1_DB
        widths = (4, 20, 13, 13, 16, 14, 9, 6)
        head = ("seed", "end cost (ratio)", "min gain p5", "lowest", f"share >= {near:g} dB",
                "longest link", "Floodmin", "guard")
        lines = [f"  per seed, SPSA / oracle on the same events; gains (channel truth, dB above "
                 f"noise) over periods {d['transient']}-{d['periods'] - 1}:",
                 "    " + _row(head, widths) + " goals"]
        for f in d["per_seed"]:
            s, o = f["spsa"], f["oracle"]
            missed = [n for n, gl in f["goals"].items() if not gl["ok"]]
            cells = (str(f["seed"]),
                     f"{s['windowed_cost_end']:.0f} / {o['windowed_cost_end']:.0f} "
                     f"({f['cost_ratio']:.2f})",
                     f"{s['min_gain_p5_db']:.1f} / {o['min_gain_p5_db']:.1f}",
                     f"{s['min_gain_lowest_db']:.1f} / {o['min_gain_lowest_db']:.1f}",
                     f"{s['share_near_h1']:.2f} / {o['share_near_h1']:.2f}",
                     f"{s['longest_link_m']:.0f} / {o['longest_link_m']:.0f} m",
                     f"{100 * f['floodmin_complete']:.0f}%",
                     f"{100 * f.get('guard_share', 0.0):.0f}%")
            lines.append("    " + _row(cells, widths) + " "
                         + ("all met" if not missed else "missed " + ", ".join(missed)))
        w = d["worst_seed"]
        met = sum(f["goals_ok"] for f in d["per_seed"])
        lines.append(f"  seeds meeting every per-seed goal: {met} of {len(d['per_seed'])}; "
                     f"worst seed {w['seed']} (score {w['worst_score']:.2f}, gain goal "
                     f"missed by most, in multiples of its allowance): "
                     + ", ".join(w["files"]))
        return lines


def seed_result(sc_s: Scenario, events: np.ndarray, traj: np.ndarray, otraj: np.ndarray,
                 agents: dict[int, Agent], info: dict[str, Any], setup: ConnectivitySetup
                 ) -> dict[str, Any]:
    """What the report keeps of one seed's runs (small: it crosses from worker processes)."""
    return {"seed": sc_s.seed, "spsa": metrics(sc_s, traj, events, setup),
            "oracle": metrics(sc_s, otraj, events, setup), "wall_s": info["wall_s"],
            "floodmin_complete": floodmin_complete(agents), "flight_s": info["flight_s"],
            "guard_share": guard_share(agents),
            "end": {"spsa": traj[-1], "oracle": otraj[-1]},
            "event_mean": events.mean(axis=0)}


def _one_seed(sc: Scenario, s: int, setup: ConnectivitySetup) -> dict[str, Any]:
    """``seed_result`` of seed offset ``s`` (a task: runs on a worker of ``sitl.sweep_exec``)."""
    sc_s = replace(sc, seed=sc.seed + s)
    events = draw_events(sc_s, setup.periods, sc_s.seed)
    traj, agents, info = run_spsa(sc_s, events, setup)
    otraj = run_oracle(sc_s, events, setup)
    return seed_result(sc_s, events, traj, otraj, agents, info, setup)


def seed_tasks(sc: Scenario, seeds: range, setup: ConnectivitySetup) -> list[Task]:
    """One task per seed offset (``_one_seed``), keyed by the seed it runs and this batch (two
    runs sharing a cluster never share a task)."""
    batch = uuid.uuid4().hex[:8]
    return [Task(f"seed{sc.seed + s}-{batch}", _one_seed, (sc, s, setup), f"seed {sc.seed + s}")
            for s in seeds]


def run_connectivity(sc: Scenario, out: Path, periods: int | None = None, seeds: int = 1,
                     setup: ConnectivitySetup | None = None, jobs: int = 1,
                     transient: int = TRANSIENT, scheduler: str | None = None,
                     progress: bool = False) -> ConnectivityReport:
    """SPSA and oracle on ``seeds`` seeds (pooled means), with metrics, tlogs and plots.

    Seed ``s`` of ``seeds`` runs the scenario with ``seed = sc.seed + s`` (channel, events,
    agents and key all follow it, as if the file said so).  The seeds after the first are
    tasks of ``sitl.sweep_exec`` (as ``mavswarm sweep``'s runs): on ``jobs`` local worker
    processes of a Dask cluster when ``jobs > 1``, on ``scheduler``'s cluster when given,
    else here one after the other (``wall_s`` in the report is their summed run time).  Each
    seed is also judged on its own (``seed_figures``, gains after ``transient`` periods) and
    the worst seed plotted.  A seed that raises fails the whole run (``TasksFailedError``).
    """
    setup = setup or ConnectivitySetup.from_scenario(sc, periods)
    if periods is not None:
        setup = replace(setup, periods=periods)
    out.mkdir(parents=True, exist_ok=True)
    pooled: dict[str, list[dict[str, np.ndarray]]] = {"spsa": [], "oracle": []}
    # Seeds are independent runs: seed 0 (tlogs, plots) here, the others on the cluster's
    # workers meanwhile (one process more while seed 0 runs); results do not depend on
    # ``jobs``.
    tasks = seed_tasks(sc, range(1, seeds), setup)
    workers = 0 if scheduler is None and (jobs <= 1 or seeds <= 1) else \
        min(jobs, seeds - 1) if scheduler is None else None
    with Runner(scheduler, workers) as runner:
        handles = runner.submit(tasks)
        sc0 = replace(sc, seed=sc.seed)
        events = draw_events(sc0, setup.periods, sc0.seed)
        traj, agents, info = run_spsa(sc0, events, setup, out / "tlogs")
        otraj = run_oracle(sc0, events, setup)
        first = {"traj": traj, "oracle": otraj, "events": events, "info": info,
                 "agents": agents}
        results = [seed_result(sc0, events, traj, otraj, agents, info, setup)]
        results += values(runner.gather(handles, tasks, progress=progress and bool(tasks),
                                        label="seeds", already=1, total=seeds))
    wall = sum(r["wall_s"] for r in results)
    for r in results:
        pooled["spsa"].append(r["spsa"])
        pooled["oracle"].append(r["oracle"])
    mean = {k: {m: np.mean([r[m] for r in v], axis=0) for m in v[0]} for k, v in pooled.items()}
    per_seed = [seed_figures(replace(sc, seed=r["seed"]), r, setup, transient) for r in results]
    worst = worst_seed(per_seed)
    files = _write(out, sc, setup, mean, first, results)
    wfiles = worst_seed_plots(out, replace(sc, seed=worst["seed"]), setup,
                          next(r for r in results if r["seed"] == worst["seed"]), worst)
    files += wfiles
    data = {
        "scenario": sc.name, "periods": setup.periods, "seeds": seeds,
        "penalty": setup.algorithm.penalty, "kappa_1": setup.algorithm.kappa_1,
        "h_1": setup.algorithm.h_1, "guard": setup.algorithm.guard,
        "guard_db": setup.algorithm.guard_level_db, "period_s": first["info"]["period_s"],
        "flight_s": first["info"]["flight_s"], "wall_s": wall,
        "floodmin_complete": float(np.mean([r["floodmin_complete"] for r in results])),
        "spsa": {k: v.tolist() for k, v in mean["spsa"].items()},
        "oracle": {k: v.tolist() for k, v in mean["oracle"].items()},
        "files": files,
        "transient": per_seed[0]["transient"], "near_h1_db": NEAR_H1_DB,
        "per_seed": per_seed,
        "seeds_meeting_goals": sum(f["goals_ok"] for f in per_seed),
        "worst_seed": {**worst, "rule": WORST_RULE, "files": wfiles},
    }
    (out / "report.json").write_text(json.dumps(data))
    return ConnectivityReport(out, data)


#: Per-period figures written for every seed too (``<who>_<figure>_seed<seed>``).
SEED_COLUMNS = ("min_gain_db", "windowed_cost")


def _write(out: Path, sc: Scenario, setup: ConnectivitySetup, mean: dict[str, Any],
           first: dict[str, Any], results: list[dict[str, Any]]) -> list[str]:
    rows = []
    for k in range(setup.periods):
        row: dict[str, Any] = {"period": k}
        for who in ("spsa", "oracle"):
            for m, v in mean[who].items():
                row[f"{who}_{m}"] = round(float(v[k]), 4)
        # Each seed's own curves after the pooled ones: the per-seed figures come from these.
        for r in results:
            for who in ("spsa", "oracle"):
                for m in SEED_COLUMNS:
                    row[f"{who}_{m}_seed{r['seed']}"] = round(float(r[who][m][k]), 4)
        rows.append(row)
    write_metrics(out, rows)
    agents = first["agents"]
    (out / "agents.json").write_text(json.dumps(
        {vid: {"events": a.events, "records": [asdict(r) for r in a.records],
               "counters": dict(a.counters),
               "ports": {n: {"frames_in": p.received, "frames_out": p.sent, "bad": p.bad,
                             "ignored": p.ignored, "twins_dropped": p.twins_dropped,
                             "signing": asdict(p.sig) if p.signing is not None else None}
                         for n, p in a.ports.items()}}
         for vid, a in agents.items()}, default=float))
    files = ["metrics.json", "metrics.csv", "agents.json", "report.json", "tlogs/"]
    files += report_plots(out, sc, setup, mean, first)
    return files


def report_plots(out: Path, sc: Scenario, setup: ConnectivitySetup, mean: dict[str, Any],
                 first: dict[str, Any]) -> list[str]:
    """The report's figures: the first seed's start and end configurations with the oracle's
    end (``fig1.png``, cf. Fig. 1) and the seeds' mean windowed cost and minimum link gain per
    period beside the oracle's (``fig2.png``, cf. Fig. 2); the files written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    traj, otraj, events = first["traj"], first["oracle"], first["events"]
    pairs = [(sc.index(a), sc.index(b)) for a, b in sc.links]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharex=True, sharey=True)
    for ax, x, title in ((axes[0], traj[0], "start"), (axes[1], traj[-1], "end (SPSA)")):
        ws = np.vstack([sc.workspace, sc.workspace[:1]])
        ax.plot(ws[:, 0], ws[:, 1], "k-", lw=0.8)
        for i, j in pairs:
            ax.plot(x[[i, j], 0], x[[i, j], 1], "-", color="tab:blue", lw=1)
        fixed = np.array([v.fixed for v in sc.vehicles])
        ax.plot(x[~fixed, 0], x[~fixed, 1], "o", color="tab:red", label="robot")
        ax.plot(x[fixed, 0], x[fixed, 1], "s", color="k", label="base station")
        ax.plot(*events.mean(axis=0), "o", color="tab:green", ms=10, label="event mean")
        if title.startswith("end"):
            xo = otraj[-1]
            ax.plot(xo[~fixed, 0], xo[~fixed, 1], "x", color="tab:purple", label="oracle end")
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_ylabel("north (m)")
    fig.suptitle("Adaptive coverage with connectivity constraints (cf. Fig. 1)")
    fig.tight_layout()
    fig.savefig(out / "fig1.png", dpi=100)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    k = np.arange(setup.periods)
    a1.plot(k, mean["spsa"]["windowed_cost"], label="SPSA (Algorithm 1)")
    a1.plot(k, mean["oracle"]["windowed_cost"], "--", label="oracle (true gradient)")
    a1.set_ylabel(f"service cost, {setup.window}-event window")
    a1.legend()
    a2.plot(k, mean["spsa"]["min_gain_db"], label="SPSA min link gain")
    a2.plot(k, mean["oracle"]["min_gain_db"], "--", label="oracle min link gain")
    a2.axhline(setup.algorithm.h_1, color="k", lw=0.8, label="h_1")
    a2.set_ylabel("dB above noise floor")
    a2.set_xlabel("period")
    a2.legend()
    fig.suptitle("Service cost and minimum channel gain (cf. Fig. 2)")
    fig.tight_layout()
    fig.savefig(out / "fig2.png", dpi=100)
    plt.close(fig)
    return ["fig1.png", "fig2.png"]


def worst_seed_plots(out: Path, sc: Scenario, setup: ConnectivitySetup, result: dict[str, Any],
                     figs: dict[str, Any]) -> list[str]:
    """The worst seed's end configuration (links coloured by true gain), SPSA beside the
    oracle, and its minimum gain per period."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    h_1 = setup.algorithm.h_1
    fixed = np.array([v.fixed for v in sc.vehicles])
    ws = np.vstack([sc.workspace, sc.workspace[:1]])
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharex=True, sharey=True)
    for ax, who in zip(axes, ("spsa", "oracle"), strict=True):
        f = figs[who]
        x = np.asarray(f["end_positions"])
        ax.plot(ws[:, 0], ws[:, 1], "k-", lw=0.8)
        for lk in f["end_links"]:
            i, j = sc.index(lk["link"][0]), sc.index(lk["link"][1])
            g = lk["gain_db"]
            # Three classes a field team reads at a glance: above the hinge, within the
            # h_1 - 3 dB the goals allow, below it.
            colour = "tab:green" if g >= h_1 else "tab:orange" if g >= h_1 - NEAR_H1_DB \
                else "tab:red"
            ax.plot(x[[i, j], 0], x[[i, j], 1], "-", color=colour, lw=1.5)
            ax.annotate(f"{g:.0f}", (x[[i, j]].mean(axis=0)), fontsize=6, color=colour)
        ax.plot(x[~fixed, 0], x[~fixed, 1], "o", color="tab:blue", label="robot")
        ax.plot(x[fixed, 0], x[fixed, 1], "s", color="k", label="base station")
        ax.plot(*result["event_mean"], "o", color="tab:purple", ms=10, label="event mean")
        ax.set_title(f"{'SPSA' if who == 'spsa' else 'oracle'} at the end: longest link "
                     f"{f['longest_link_m']:.0f} m")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_ylabel("north (m)")
    fig.suptitle(f"Worst seed {figs['seed']}: links' true gain (dB above noise; green >= h_1, "
                 f"orange >= h_1 - {NEAR_H1_DB:g}, red below)")
    fig.tight_layout()
    fig.savefig(out / "worst_seed_config.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    k = np.arange(len(result["spsa"]["min_gain_db"]))
    ax.plot(k, result["spsa"]["min_gain_db"], label="SPSA (Algorithm 1)")
    ax.plot(k, result["oracle"]["min_gain_db"], "--", label="oracle (true gradient)")
    ax.axhline(h_1, color="k", lw=0.8, label="h_1")
    ax.axhline(h_1 - NEAR_H1_DB, color="k", lw=0.8, ls=":", label=f"h_1 - {NEAR_H1_DB:g} dB")
    ax.axvline(figs["transient"], color="grey", lw=0.8, ls="--", label="end of transient")
    ax.set_xlabel("period")
    ax.set_ylabel("minimum true link gain (dB above noise)")
    ax.set_title(f"Worst seed {figs['seed']}: minimum link gain per period")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "worst_seed_min_gain.png", dpi=100)
    plt.close(fig)
    return ["worst_seed_config.png", "worst_seed_min_gain.png"]
