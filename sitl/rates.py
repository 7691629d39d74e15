"""The paper's rate-constrained experiment (Section V, Fig. 3) in the fast simulator.

Mobile robots do adaptive coverage of random events while each sends ``a_i`` rate units to a
fixed base station.  Every vehicle runs the onboard ``Agent`` in rate mode (Floodmin picks the
robot that serves the event, which reports the unconstrained next position ``x_hat`` (24); the
others report where they are), the ground station (``groundstation.service.GroundStation``)
projects all ``x_hat`` at once (25) with the sequential convex approximation, snaps the powers
to SiK levels, re-checks the plan and sends waypoints, powers and per-flow routes; the agents'
data planes carry the flows as real bytes over the emulated SiK links, and the base station
measures what arrives.

The planner has its own model of the channel, as in the field: the exponential path loss (19)
is the tangent of the channel truth's mean log-distance loss at ``fit_distance_m`` (a convex
function lies above its tangents, so (19) never promises more gain than the mean path loss
gives), and the noise ``sigma`` of (22) is the radios' noise floor raised by ``gap_db``: the
SiK modem (uncoded FSK) needs that much more SNR than Shannon's (21) for the same rate (the
usual SNR-gap approximation), and by ``margin_db`` more for what the model does not know: the
truth's shadowing and fading (about two standard deviations of the shadowing).  What they
still cost in lost packets the data plane's per-hop retransmission recovers.

``[rates]`` keys of a scenario file: ``dest`` and ``demand`` (every mobile robot sends
``demand`` to ``dest``), ``bytes_per_unit`` (payload bytes per second per rate unit), ``K``,
``gap_db``, ``margin_db``, ``fit_distance_m``, ``interference`` (the planner's model of (22):
``none`` when every link is its own SiK pair on its own channel, as the simulator's links are
by default; ``physical`` or ``paper`` with ``[channel] shared_band = true``),
``interference_scale`` (times every interference term of (22), in [0, 1]; default: with a
shared band ``1 / num_channels`` of the scenario's radios, the mean interference of SiK pairs
hopping independently over that many channels with every interferer always on the air, see
``sitl.shared_band``; else 1; the projection is solved with it times the board's largest step
between power levels, ``groundstation.planner.Settings.interference_headroom``, so that the
radios' rounding up cannot break a plan), ``board`` (SiK power table),
``p_max_dbm`` (power budget per node, default the board's maximum times the node's radios),
``min_level_dbm`` (every radio link's lowest level, for the control traffic every link
carries: heartbeats, positions, Floodmin; default 17; the ground station plans with it,
``groundstation.service``), ``control_snr_db`` (default 14: SiK decodes nearly every short
packet there) and ``link_range_m`` (the longest radio link the planner plans,
``groundstation.planner.Settings.link_range_m``; default: where the truth's mean path loss
leaves a link at ``min_level_dbm`` ``control_snr_db + margin_db`` above the noise, so that the
control traffic every link carries keeps flowing and no robot's link-loss failsafe fights the
plan; 0: none), ``trust_region_m``,
``transient`` (periods left out of the delivered-rate score; default a quarter of the run, at
most 10), ``on_ground_loss`` (``hold`` or ``connectivity``, see ``onboard.rate_mode``), and
``timing = {flood_s, plan_s, move_s, dwell_s, pairs}`` (``pairs`` > 0: SPSA perturbations as
in Section IV, their connectivity step added to ``x_hat``).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.planner import Band, Channel, Flow, Node, PlanRequest, Settings
from groundstation.radio_power import dbm_to_w, level_step_ratio
from groundstation.service import AgentEntry, GcsConfig, GroundStation
from groundstation.station_files import StationFiles
from onboard import spsa
from onboard.agent import Agent, AlgorithmParams, PeriodTiming, RateMode
from onboard.config import ConfigError
from onboard.dataplane import DataParams
from onboard.signing import passphrase_key
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM
from radio_sim.pathloss import LogDistancePathLoss
from sitl.connectivity import (
    EVENT_LEAD_S,
    MISSION_START_S,
    draw_events,
    floodmin_defaults,
    hold_missing,
    sim_agent_config,
    windowed_mean,
)
from sitl.fastsim import FastSim, TlogOpener
from sitl.faults import (
    FailingProjections,
    Fault,
    OutageChannel,
    Switchable,
    constraint_violations,
    score,
)
from sitl.outputs import write_metrics
from sitl.scenario import Scenario

_KEYS = {"dest", "demand", "bytes_per_unit", "K", "gap_db", "margin_db", "fit_distance_m",
         "interference", "interference_scale", "min_level_dbm", "on_ground_loss",
         "board", "p_max_dbm", "trust_region_m", "transient", "timing", "control_snr_db",
         "link_range_m"}


@dataclass
class RatesSetup:
    """Everything about a rates run that is not the team and the channel truth."""

    periods: int = 150
    dest: int = 1
    demand: float = 1.0
    bytes_per_unit: float = 100.0
    K: float = 2.0
    gap_db: float = 15.0
    margin_db: float = 8.0
    fit_distance_m: float = 150.0
    interference: str = "none"
    #: None: 1 / num_channels on a shared band, else 1 (:meth:`scale`)
    interference_scale: float | None = None
    board: str = "hm-trp"
    p_max_dbm: float | None = None
    min_level_dbm: float | None = 17.0
    #: SNR at which SiK still decodes nearly every short packet (the emulation's FSK: half of
    #: 128-byte packets are lost near 11 dB, ``radio_sim.sik``); with ``margin_db`` it sets
    #: how far a radio link's radios hear each other at ``min_level_dbm``
    control_snr_db: float = 14.0
    #: the planner's ``Settings.link_range_m``; None: from the above and the truth's mean path
    #: loss (:meth:`link_range`); 0: no range
    link_range_m: float | None = None
    on_ground_loss: str = "hold"
    trust_region_m: float = 20.0
    transient: int = 10
    timing: PeriodTiming = field(default_factory=lambda: PeriodTiming(
        flood_s=2.0, move_s=8.0, dwell_s=0.0, pairs=0, plan_s=3.0))
    algorithm: AlgorithmParams = field(default_factory=AlgorithmParams)
    max_step_m: float = 20.0
    min_separation_m: float = 5.0
    window: int = 50
    #: the period clock agreed over the radios (False: each agent on its own time source)
    clock_sync: bool = True

    @classmethod
    def from_scenario(cls, sc: Scenario, periods: int | None = None) -> RatesSetup:
        """Read ``[rates]`` and the coverage part of ``[algorithm]``; unknown keys are errors."""
        r = dict(sc.rates)
        unknown = sorted(set(r) - _KEYS)
        if unknown:
            raise ConfigError(sc.source, f"rates.{unknown[0]}",
                                f"not a rates key (expected one of {sorted(_KEYS)})")
        kw: dict[str, Any] = {}
        for key in _KEYS - {"timing"}:
            if key in r:
                kw[key] = r[key]
        if "transient" not in r:
            # short runs: the first quarter, at most 10 periods
            kw["transient"] = min(10, (periods or sc.periods) // 4)
        if "timing" in r:
            t = dict(r["timing"])
            bad = sorted(set(t) - {"flood_s", "plan_s", "move_s", "dwell_s", "pairs"})
            if bad:
                raise ConfigError(sc.source, f"rates.timing.{bad[0]}",
                                    "one of flood_s, plan_s, move_s, dwell_s, pairs")
            try:
                kw["timing"] = PeriodTiming(**{"flood_s": 2.0, "plan_s": 3.0, "move_s": 8.0,
                                               "dwell_s": 6.0 if t.get("pairs") else 0.0,
                                               "pairs": 0, **t})
            except (TypeError, ValueError) as e:
                raise ConfigError(sc.source, "rates.timing", str(e)) from None
        a = dict(sc.algorithm)
        alg: dict[str, Any] = {}
        if "cost" in a:
            alg["cost"] = a["cost"]
        for key in ("gamma", "eps"):
            if key in a:
                alg[key] = spsa.StepSchedule.from_config(a[key])
        for key in ("kappa_1", "h_1", "penalty", "softness_db"):   # SPSA, with timing.pairs
            if key in a:
                alg[key] = a[key]
        for key in ("max_step_m", "min_separation_m", "window"):
            if key in a:
                kw[key] = a[key]
        alg["floodmin_copies"] = int(a.get("floodmin_copies", 2))
        for key in ("floodmin_rounds", "floodmin_diameter"):
            if key in a:
                alg[key] = int(a[key])
        if "floodmin_team" in a:
            alg["floodmin_team"] = tuple(int(i) for i in a["floodmin_team"])
        flood = {"flood_s": r["timing"]["flood_s"]} \
            if "flood_s" in r.get("timing", {}) else {}
        timing = kw.get("timing") or cls.__dataclass_fields__["timing"].default_factory()
        floodmin_defaults(sc, alg, flood, flood_s_default=timing.flood_s)
        if flood:
            kw["timing"] = replace(timing, flood_s=float(flood["flood_s"]))
        setup = cls(periods=periods or sc.periods, algorithm=AlgorithmParams(**alg), **kw)
        setup.check(sc)
        return setup

    def check(self, sc: Scenario) -> None:
        """Fail before anything flies, naming the key."""
        def fail(key: str, why: str) -> ConfigError:
            return ConfigError(sc.source, f"rates.{key}", why)
        ids = {v.id for v in sc.vehicles}
        if self.dest not in ids:
            raise fail("dest", f"no vehicle with id {self.dest}")
        for key in ("demand", "bytes_per_unit", "K", "fit_distance_m", "trust_region_m"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise fail(key, f"a positive number, got {v!r}")
        r = self.link_range_m
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float))
                              or not math.isfinite(r) or r < 0):
            raise fail("link_range_m", f"a distance >= 0 (0: none), got {r!r}")
        for key in ("gap_db", "margin_db", "control_snr_db"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise fail(key, f"a number of dB, got {v!r}")
        if self.interference not in ("none", "paper", "physical"):
            raise fail("interference", "one of none, paper, physical")
        s = self.interference_scale
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, float))
                              or not 0.0 <= s <= 1.0):
            raise fail("interference_scale", f"a number in [0, 1], got {s!r}")
        if self.on_ground_loss not in ("hold", "connectivity"):
            raise fail("on_ground_loss", "one of hold, connectivity")
        if self.on_ground_loss == "connectivity" and self.timing.pairs < 1:
            raise fail("on_ground_loss", "\"connectivity\" needs timing.pairs >= 1")
        if self.board not in SIK_TX_POWER_LEVELS_DBM:
            raise fail("board", f"one of {sorted(SIK_TX_POWER_LEVELS_DBM)}")
        if not isinstance(self.transient, int) or not 0 <= self.transient < self.periods:
            raise fail("transient", f"an integer in [0, periods), got {self.transient!r}")

    def link_range(self, sc: Scenario) -> float | None:
        """The longest radio link the planner may plan, m: where the mean path loss leaves a
        link at the floor level ``control_snr_db + margin_db`` above the noise (None without a
        floor, or with ``link_range_m = 0``)."""
        if self.link_range_m is not None:
            return float(self.link_range_m) or None
        if self.min_level_dbm is None:
            return None
        band = sc.channel_model().bands[0]
        need = band.noise_dbm + self.control_snr_db + self.margin_db - self.min_level_dbm
        lo, hi = 1.0, 1.0e5
        if float(band.pathloss.gain_db(lo)) < need:
            return lo
        for _ in range(60):          # the mean gain falls with distance: bisection
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if float(band.pathloss.gain_db(mid)) >= need else (lo, mid)
        return lo

    def scale(self, sc: Scenario) -> float:
        """The planner's interference scale: as configured, else 1 / num_channels of the
        scenario's radios on a shared band (SiK's FHSS, ``sitl.shared_band``), else 1."""
        if self.interference_scale is not None:
            return float(self.interference_scale)
        if sc.shared_band:
            return 1.0 / sc.sik_params("a").num_channels
        return 1.0


def planner_channel(sc: Scenario, setup: RatesSetup) -> Channel:
    """The planner's model: (19) tangent to the truth's mean path loss, noise + SNR gap, and
    the interference model of (22) with its scale."""
    band = sc.channel_model().bands[0]
    pl = band.pathloss
    d = setup.fit_distance_m
    g = float(pl.gain_db(d))
    if isinstance(pl, LogDistancePathLoss):
        slope = 10.0 * pl.exponent / (math.log(10.0) * d)
    else:
        slope = (float(pl.gain_db(d * 0.99)) - float(pl.gain_db(d * 1.01))) / (0.02 * d)
    c2 = max(slope, 1e-6)
    noise_w = dbm_to_w(band.noise_dbm + setup.gap_db + setup.margin_db)
    return Channel((Band(g + c2 * d, c2, noise_w),), setup.K, setup.interference,
                   setup.scale(sc))


def plan_request(sc: Scenario, setup: RatesSetup) -> PlanRequest:
    """The ground station's view of the mission: nodes, the flow, the radio links."""
    # Each link end is its own radio, so a node's budget (10) is its radios' maximum summed
    # (a single link can still not exceed one radio's maximum: snapping caps it there).
    radio_max = dbm_to_w(max(SIK_TX_POWER_LEVELS_DBM[setup.board]))
    degree = {v.id: sum(v.id in lk for lk in sc.links) for v in sc.vehicles}
    nodes = tuple(Node(v.id, v.position, v.position, v.fixed,
                       dbm_to_w(setup.p_max_dbm) if setup.p_max_dbm is not None
                       else radio_max * max(1, degree[v.id]))
                  for v in sc.vehicles)
    demand = {v.id: float(setup.demand) for v in sc.vehicles
              if not v.fixed and v.id != setup.dest}
    # the radios round every power up to the board's next level: the projection leaves the
    # interference room for that (Settings.interference_headroom)
    settings = Settings(trust_region_m=setup.trust_region_m,
                        links=tuple((a, b) for a, b in sc.links), link_p_max_w=radio_max,
                        interference_headroom=level_step_ratio(setup.board),
                        link_range_m=setup.link_range(sc))
    return PlanRequest(nodes, (Flow(setup.dest, demand),), planner_channel(sc, setup), settings)


@dataclass
class RatesReport:
    """What ``mavswarm sim rates`` prints and writes."""

    run_dir: Path
    data: dict[str, Any]

    def text(self) -> str:
        """A short human-readable summary."""
        d = self.data
        band = "one shared band" if d.get("shared_band") else "a band per link"
        scale = d.get("interference_scale", 1.0)
        lines = [f"mavswarm sim rates: {d['scenario']}, {d['periods']} periods, "
                 f"{d['sources']} sources x {d['demand']} to node {d['dest']} "
                 f"({d['bytes_per_unit']:.0f} B/s per unit); radios on {band}, planner's "
                 f"interference {d['interference']!r}"
                 + (f" x {scale:.4g}" if scale != 1.0 and d["interference"] != "none" else "")]
        s = d["delivered"]
        lines.append(f"  delivered after period {d['transient']}: "
                     f"{s['total']:.3f} of {s['demanded']:.3f} units "
                     f"({100 * s['ratio']:.1f}%); per source "
                     + ", ".join(f"{k}: {v:.3f}" for k, v in s["per_source"].items()))
        p = d["projections"]
        lines.append(f"  projections: {p['feasible']}/{p['count']} feasible, solve "
                     f"{p['mean_solve_s']:.3f} s mean, {p['max_solve_s']:.3f} s max; plan "
                     f"acknowledged by every agent in {p['all_acked']}/{p['count']} periods")
        fl = d.get("floor")
        if fl and fl["dbm"] is not None:
            lines.append(f"  control floor {fl['dbm']:g} dBm on every radio link: kept in "
                         f"{fl['kept']}/{p['count']} periods, dropped in {fl['dropped']}; "
                         f"link-loss failsafes {sum(d['link_lost'].values())}, periods sat "
                         f"out {sum(d['sat_out'].values())}")
        if d.get("link_range_m"):
            c = d["constraints"]
            lines.append(f"  radio links planned within {d['link_range_m']:.0f} m (their radios"
                         f" hear each other at the floor); longest flown "
                         f"{c.get('longest_radio_link_settled_m', 0.0):.0f} m at the waypoints, "
                         f"{c.get('longest_radio_link_m', 0.0):.0f} m on the way; Floodmin"
                         f" complete in {100 * d['floodmin_complete']:.1f}% of agent-periods")
        lines.append(f"  coverage cost (windowed): {d['cost_first']:.0f} -> {d['cost_last']:.0f}"
                     f"; flight time {d['flight_s'] / 60:.1f} min; simulated in "
                     f"{d['wall_s']:.1f} s")
        lines.append(f"  outputs in {self.run_dir}/: " + ", ".join(d["files"]))
        return "\n".join(lines)


def rate_mode(sc: Scenario, setup: RatesSetup, vid: int) -> RateMode:
    """Node ``vid``'s rate mode: its demand ``a_i`` to the flows' destination (none for a node
    without one), the data plane's bytes per rate unit, what it does without plans."""
    demand = plan_request(sc, setup).flows[0].demand
    return RateMode(demand={setup.dest: demand[vid]} if vid in demand else {},
                    data=DataParams(bytes_per_unit=setup.bytes_per_unit),
                    on_ground_loss=setup.on_ground_loss)


def gcs_config(sc: Scenario, setup: RatesSetup, key: bytes | None, **extra: Any) -> GcsConfig:
    """The ground station's configuration: the planner's request, every node's agent, the
    period, board and control floor; the station's other timers at their defaults
    (``extra``: e.g. ``charge_solve_time`` on a virtual clock)."""
    return GcsConfig(request=plan_request(sc, setup),
                     agents=tuple(AgentEntry(v.id, v.sysid, f"agent{v.id}") for v in sc.vehicles),
                     period_s=setup.timing.period_s, board=setup.board, signing_key=key,
                     min_level_dbm=setup.min_level_dbm, **extra)


def run_rates(sc: Scenario, out: Path, periods: int | None = None,
              setup: RatesSetup | None = None,
              progress: Callable[[int, int], None] | None = None,
              faults: Sequence[Fault] = ()) -> RatesReport:
    """Fly the mission; writes metrics, tlogs, plans and plots to ``out``.

    ``progress(done, total)`` is called as each period ends; ``faults`` are injected as
    ``sitl.faults`` describes, and scored in the report."""
    setup = setup or RatesSetup.from_scenario(sc, periods)
    if periods is not None:
        setup = replace(setup, periods=periods)
    out.mkdir(parents=True, exist_ok=True)
    events = draw_events(sc, setup.periods, sc.seed)
    key = passphrase_key(f"mavswarm-sim-{sc.seed}")
    agents: dict[int, Agent] = {}

    def factory(spec: Any, radios: dict[str, int], tlogs: TlogOpener | None,
                epoch: float) -> Agent:
        cfg = sim_agent_config(sc, spec, radios, epoch, setup, key,
                               rates=rate_mode(sc, setup, spec.id))
        agent = Agent(cfg, tlogs=tlogs and tlogs(f"agent{spec.id}-"), epoch_s=epoch)
        agents[spec.id] = agent
        if any(f.kind == "vehicle_lost" and f.node == spec.id for f in faults):
            switches[spec.id] = Switchable(agent)
            return switches[spec.id]
        return agent

    period = setup.timing.period_s
    switches: dict[int, Switchable] = {}
    ids = {v.id for v in sc.vehicles}
    for f in faults:
        if f.node is not None and f.node not in ids:
            raise ValueError(f"fault {f.kind}: no vehicle {f.node}")
        if f.link is not None and tuple(f.link) not in sc.links \
                and tuple(f.link[::-1]) not in sc.links:
            raise ValueError(f"fault {f.kind}: no radio link {f.link}")
    wall0 = time.perf_counter()
    sim = FastSim(sc, run_dir=out / "tlogs", companion=factory)
    # the station's core and its run directory (tlogs, plans, metrics)
    files = StationFiles(gcs_config(sc, setup, key, charge_solve_time=True), out / "gcs",
                         epoch_s=sim.epoch_s)
    gcs = files.gs
    station: Any = files
    if any(f.kind == "gcs_outage" for f in faults):
        station = Switchable(files)
    sim.add_endpoint(station, {f"agent{v.id}": (v.id, "events") for v in sc.vehicles})
    cuts = []
    for f in faults:
        t0, t1 = f.window(MISSION_START_S, period)
        if f.kind == "vehicle_lost":
            sim.at(t0, lambda now, sw=switches[f.node]: setattr(sw, "on", False))
        elif f.kind == "gcs_outage":
            sim.at(t0, lambda now: setattr(station, "on", False))
            sim.at(t1, lambda now: setattr(station, "on", True))
        elif f.kind == "link_outage":
            cuts.append((sc.index(f.link[0]), sc.index(f.link[1]), t0, t1))
        elif f.kind == "clock_offset":
            if f.node in sim.vehicles:
                sim.vehicles[f.node].config.epoch_unix += f.offset_s
                sim.vehicles[f.node].config.clock_drift_ppm += f.drift_ppm
            elif f.drift_ppm:
                raise ValueError(f"fault clock_offset: node {f.node} is fixed (its clock is "
                                 "the host's): an offset only, no drift")
            else:   # a fixed node keeps its own clock
                agents[f.node].unix_offset = (agents[f.node].unix_offset or 0.0) + f.offset_s
    if cuts:
        sim.channel = OutageChannel(sim.channel, cuts)
    failing = [(f.at_period, f.at_period + f.periods) for f in faults
               if f.kind == "solver_failure"]
    if failing:
        FailingProjections(gcs, failing)
    mobile = np.array([not v.fixed for v in sc.vehicles])
    checks = {"samples": 0, "outside_fence": 0, "too_close": 0, "min_separation_m": math.inf,
              "longest_radio_link_m": 0.0, "longest_radio_link_settled_m": 0.0}
    radio_ij = np.array([(sc.index(a), sc.index(b)) for a, b in sc.links], int).reshape(-1, 2)

    def longest_link() -> float:
        pos = sim.positions()
        return float(np.linalg.norm(pos[radio_ij[:, 0], :2] - pos[radio_ij[:, 1], :2],
                                    axis=1).max()) if len(radio_ij) else 0.0

    def check(now: float) -> None:
        pos = sim.positions()
        o, c, sep = constraint_violations(pos, mobile, sc.workspace, setup.min_separation_m)
        # in flight: the ends of a link arrive at different times, so it can be up to a
        # step longer than planned on the way
        checks["longest_radio_link_m"] = max(checks["longest_radio_link_m"], longest_link())
        checks["samples"] += 1
        checks["outside_fence"] += o
        checks["too_close"] += c
        checks["min_separation_m"] = min(checks["min_separation_m"], sep)
        sim.at(now + 1.0, check)

    sim.at(MISSION_START_S, check)
    samples: list[dict[int, int]] = []

    def sample(now: float) -> None:
        # a period's start: every vehicle has flown the last period's move to its waypoint
        checks["longest_radio_link_settled_m"] = max(checks["longest_radio_link_settled_m"],
                                                    longest_link())
        dp = agents[setup.dest].data
        samples.append(dict(dp.delivered(setup.dest)) if dp is not None else {})
        if progress is not None and len(samples) > 1:
            progress(len(samples) - 1, setup.periods)

    for k, z in enumerate(events):
        sim.at(MISSION_START_S + k * period - EVENT_LEAD_S,
               lambda now, k=k, z=z: [a.set_event(k, z) for a in agents.values()])
        sim.at(MISSION_START_S + k * period, sample)
    t_end = MISSION_START_S + setup.periods * period
    sim.at(t_end, sample)
    sim.run_until(t_end + 0.5)
    sim.close()
    wall = time.perf_counter() - wall0
    return rates_report(sc, setup, out, events, agents, gcs, samples, wall, t_end, faults,
                        checks)


def rates_report(sc: Scenario, setup: RatesSetup, out: Path, events: np.ndarray,
            agents: dict[int, Agent], gcs: GroundStation, samples: list[dict[int, int]],
            wall: float, t_end: float, faults: Sequence[Fault] = (),
            checks: dict[str, Any] | None = None) -> RatesReport:
    K = setup.periods
    period = setup.timing.period_s
    unit = setup.bytes_per_unit * period   # bytes per period of one rate unit
    sources = sorted(i for i, a in plan_request(sc, setup).flows[0].demand.items() if a > 0)
    per = np.zeros((K, len(sources)))
    for k in range(K):
        a, b = samples[k], samples[k + 1]
        for m, s in enumerate(sources):
            per[k, m] = (b.get(s, 0) - a.get(s, 0)) / unit
    # positions x^k of every node (records of period k hold x^k; a missed period keeps it)
    n = len(sc.vehicles)
    traj = np.full((K, n, 2), np.nan)
    for idx, v in enumerate(sc.vehicles):
        traj[0, idx] = v.position
        for r in agents[v.id].records:
            if 0 <= r.k < K:
                traj[r.k, idx] = r.x
    hold_missing(traj)
    mobile = np.array([not v.fixed for v in sc.vehicles])
    cost_fn = spsa.COSTS[setup.algorithm.cost][0]
    cost = np.array([cost_fn(float(np.linalg.norm(traj[k][mobile] - events[k], axis=1).min()))
                     for k in range(K)])
    windowed = windowed_mean(cost, setup.window)
    recs = {r["period"]: r for r in gcs.records}
    by_k: dict[int, list[Any]] = {}
    for a in agents.values():
        for pr in a.records:
            by_k.setdefault(pr.k, []).append(pr)
    rows = []
    for k in range(K):
        r = recs.get(k, {})
        prs = by_k.get(k, [])
        rows.append({"period": k, "cost": round(float(cost[k]), 3),
                     "windowed_cost": round(float(windowed[k]), 3),
                     "demanded": setup.demand * len(sources),
                     "delivered": round(float(per[k].sum()), 4),
                     **{f"delivered_{s}": round(float(per[k, m]), 4)
                        for m, s in enumerate(sources)},
                     "planned_in": r.get("flows", [{}])[0].get("planned_in")
                     if r.get("flows") else None,
                     "feasible": r.get("snapped_feasible"), "solve_s": r.get("solve_s"),
                     "iterations": r.get("iterations"),
                     "ack_latency_s": r.get("ack_latency_s"),
                     "agents_in_period": len(prs),
                     "floodmin_complete": sum(bool(pr.floodmin_complete) for pr in prs),
                     "plans_applied": sum(pr.plan == "applied" for pr in prs),
                     "plans_held": sum(pr.plan in ("infeasible", "timeout") for pr in prs)})
    write_metrics(out, rows)
    tr = setup.transient
    after = per[tr:]
    demanded = setup.demand * len(sources)
    projections = list(gcs.records)
    solve = [r["solve_s"] for r in projections if r.get("solve_s") is not None]
    files = ["metrics.json", "metrics.csv", "report.json", "agents.json", "tlogs/", "gcs/"]
    (out / "agents.json").write_text(json.dumps(
        {vid: {"events": a.events, "counters": dict(a.counters),
               "data": a.data.stats() if a.data is not None else None}
         for vid, a in agents.items()}, default=float))
    files += _plots(out, setup, rows, gcs)
    data = {
        "scenario": sc.name, "periods": K, "dest": setup.dest, "demand": setup.demand,
        "sources": len(sources), "bytes_per_unit": setup.bytes_per_unit,
        "interference": setup.interference, "interference_scale": setup.scale(sc),
        "shared_band": sc.shared_band, "transient": tr, "period_s": period,
        "flight_s": K * period, "wall_s": wall, "simulated_s": t_end,
        "delivered": {"total": float(after.sum(axis=1).mean()), "demanded": demanded,
                      "ratio": float(after.sum(axis=1).mean() / demanded),
                      "per_source": {str(s): float(after[:, m].mean())
                                     for m, s in enumerate(sources)}},
        "projections": {"count": len(projections),
                        "feasible": sum(bool(r.get("snapped_feasible")) for r in projections),
                        "mean_solve_s": float(np.mean(solve)) if solve else math.nan,
                        "max_solve_s": float(np.max(solve)) if solve else math.nan,
                        "all_acked": sum(r.get("ack_latency_s") is not None
                                         for r in projections)},
        "link_range_m": setup.link_range(sc), "max_step_m": setup.max_step_m,
        "floodmin_complete": sum(r["floodmin_complete"] for r in rows)
        / max(1, sum(r["agents_in_period"] for r in rows)),
        "floor": {"dbm": setup.min_level_dbm,
                  "kept": sum(r.get("floor") == "kept" for r in projections),
                  "dropped": sum(r.get("floor") == "dropped" for r in projections)},
        # per robot: times it went into the link-loss failsafe, and periods it did not run
        "link_lost": {str(vid): sum(kind.endswith("-> link_lost") for _, kind, _ in a.events)
                      for vid, a in agents.items()},
        "sat_out": {str(vid): sum(not any(pr.k == k for pr in a.records) for k in range(K))
                    for vid, a in agents.items() if vid in sources},
        "cost_first": float(windowed[0]), "cost_last": float(windowed[-1]),
        "constraints": checks or {},
        "refused": {
            "agents": {str(vid): {c: a.counters[c] for c in
                                  ("foreign_source", "not_for_us", "bad_position", "bad_tunnel",
                                   "plans_stale")}
                       for vid, a in agents.items()},
            "ground_station": dict(getattr(gcs, "counters", {}))},
        "files": files,
    }
    data["faults"] = [score(f, data, rows, gcs.records, period) for f in faults]
    (out / "report.json").write_text(json.dumps(data))
    return RatesReport(out, data)


def _plots(out: Path, setup: RatesSetup, rows: list[dict[str, Any]], gcs: GroundStation
           ) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from groundstation.plot import plot_plan
    except ImportError:
        return []
    from groundstation.plan_io import read_plan

    files = []
    plans = sorted((out / "gcs").glob("plan-*.json"), key=lambda f: int(f.stem.split("-")[1]))
    first = next((p for f in plans if (p := read_plan(f)).feasible), None)
    if first is not None and gcs.in_force is not None:
        plot_plan(first, out / "fig3a.png", "first plan (cf. Fig. 3a)")
        plot_plan(gcs.in_force.plan, out / "fig3b.png",
                  f"plan in force after {len(rows)} events (cf. Fig. 3b)")
        files += ["fig3a.png", "fig3b.png"]
    k = [r["period"] for r in rows]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(k, [r["delivered"] for r in rows], label="delivered at the base station")
    a1.plot(k, [r["demanded"] for r in rows], "--", label="demanded")
    a1.plot(k, [r["planned_in"] if r["planned_in"] is not None else math.nan for r in rows],
            ":", label="planned")
    a1.set_ylabel("flow rate (units)")
    a1.legend(fontsize=8)
    a2.plot(k, [r["windowed_cost"] for r in rows])
    a2.set_ylabel(f"service cost, {setup.window}-event window")
    a2.set_xlabel("period")
    fig.suptitle("Adaptive coverage with end-to-end rate constraints")
    fig.tight_layout()
    fig.savefig(out / "rates.png", dpi=100)
    plt.close(fig)
    return [*files, "rates.png"]
