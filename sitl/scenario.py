"""Scenario files (TOML): the team, the area, the radios, the events, the algorithm.

A scenario is read and checked completely before anything starts: a bad file fails with the
file, the key and what was expected (:class:`onboard.config.ConfigError`, the project's one
configuration error), never halfway through a run.

Coordinates are metres east and north of the shared geodetic ``origin`` (docs/design.md,
"Frames and the shared origin"); each vehicle's home is the origin offset by its start position, so
simulated vehicles, like separate ArduPilot instances, each have their own EKF origin.

Example (every table but ``vehicles`` is optional)::

    name = "fig1"
    seed = 1
    periods = 500
    personality = "arducopter"   # or "px4": what the simulated vehicles speak (sitl.vehicle_px4)

    [origin]            # default: 49.2574 N, 123.2432 W, 80 m
    lat = 49.2574
    lon = -123.2432
    alt = 80.0

    [workspace]         # convex polygon, east/north metres (default: bounding box + 50 m)
    polygon = [[0, 0], [400, 0], [400, 400], [0, 400]]

    [[vehicles]]        # id defaults to the 1-based index, sysid to the id
    position = [20, 20]
    altitude = 20.0
    fixed = true        # a base station: never moves

    [[vehicles]]
    position = [60, 30]

    [topology]          # "delaunay" (of the initial configuration), "all", or "explicit"
    kind = "delaunay"
    # links = [[1, 2], [2, 3]]   (with kind = "explicit")

    [events]            # "gaussian_mixture" or "uniform" (over the workspace)
    kind = "gaussian_mixture"
    means = [[300, 300]]
    stds = [40.0]       # isotropic std per component, m
    weights = [1.0]

    [channel]           # radio_sim.channel.ChannelModel.from_config, and:
    shared_band = false # true: every radio on ONE band (the paper's Section V, Fig. 3), the
                        # pairs hopping over [radio] num_channels channels as SiK's do, so a
                        # radio hits another link's receivers when on their channel and on the
                        # air (sitl.shared_band); false: one band per link, no interference
    [radio]             # radio_sim.sik.SikParams fields, or preset = "ubc-2018"; board =
                        # "hm-trp" (default), "rfd900x", ...: that SiK board's power levels
    [algorithm]         # read by the onboard agent (kept as given here)
    [rates]             # rate-constrained mission (Section V): read by sitl.rates
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard.config import Reader, read_toml
from onboard.sik_boards import board_levels
from radio_sim.channel import ChannelModel
from radio_sim.sik import PRESETS, SikParams
from sitl.vehicle_geo import Geodetic, ned_to_geodetic
from sitl.vehicle_px4 import PERSONALITIES

DEFAULT_ORIGIN = Geodetic(49.2574, -123.2432, 80.0)
DEFAULT_ALTITUDE_M = 20.0
TOPOLOGIES = ("delaunay", "all", "explicit")
EVENT_KINDS = ("gaussian_mixture", "uniform")
#: keys of ``[channel]`` read here rather than by ``ChannelModel`` (how radios use the bands,
#: not the gains between nodes)
CHANNEL_SCENARIO_KEYS = ("shared_band",)
_TOP_KEYS = {"name", "seed", "periods", "personality", "origin", "workspace", "vehicles",
             "topology", "events", "channel", "radio", "algorithm", "rates"}


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle or fixed base station at the start of a run."""

    id: int
    sysid: int
    east_m: float
    north_m: float
    altitude_m: float = DEFAULT_ALTITUDE_M
    fixed: bool = False

    @property
    def position(self) -> tuple[float, float]:
        """Start position (east, north) in metres from the origin."""
        return (self.east_m, self.north_m)


@dataclass(frozen=True)
class EventDistribution:
    """Where the events ``Z^k`` of Section II appear."""

    kind: str = "uniform"
    means: tuple[tuple[float, float], ...] = ()
    stds: tuple[float, ...] = ()
    weights: tuple[float, ...] = ()

    def sample(self, rng: np.random.Generator, workspace: np.ndarray, n: int = 1) -> np.ndarray:
        """``n`` events (east, north) inside the convex ``workspace`` polygon (rejection)."""
        out = np.empty((0, 2))
        lo, hi = workspace.min(axis=0), workspace.max(axis=0)
        for _ in range(1000):
            if self.kind == "uniform":
                z = rng.uniform(lo, hi, (2 * n, 2))
            else:
                w = np.asarray(self.weights) / np.sum(self.weights)
                k = rng.choice(len(w), size=2 * n, p=w)
                z = np.asarray(self.means)[k] + rng.standard_normal((2 * n, 2)) * \
                    np.asarray(self.stds)[k, None]
            out = np.vstack([out, z[inside_convex(workspace, z)]])
            if len(out) >= n:
                return out[:n]
        raise RuntimeError("event distribution has (almost) no mass inside the workspace")


@dataclass
class Scenario:
    """A checked scenario; see the module docstring for the file format."""

    name: str
    origin: Geodetic
    vehicles: list[VehicleSpec]
    links: list[tuple[int, int]]
    workspace: np.ndarray
    events: EventDistribution = field(default_factory=EventDistribution)
    channel: dict[str, Any] = field(default_factory=dict)
    radio: dict[str, Any] = field(default_factory=dict)
    algorithm: dict[str, Any] = field(default_factory=dict)
    rates: dict[str, Any] = field(default_factory=dict)
    topology: str = "delaunay"
    periods: int = 100
    seed: int = 0
    source: str = "<scenario>"
    #: what the simulated vehicles speak: "arducopter" or "px4"
    personality: str = "arducopter"

    def index(self, vehicle_id: int) -> int:
        """Node index (0-based, channel order) of a vehicle id."""
        for i, v in enumerate(self.vehicles):
            if v.id == vehicle_id:
                return i
        raise KeyError(f"no vehicle with id {vehicle_id}")

    def radio_ports(self) -> dict[int, dict[str, int]]:
        """Each node's radio ports, ``link<a>-<b>`` -> neighbour, in the scenario's link
        order (the fast simulator's port names; the order of an agent's ``--radio``s)."""
        ports: dict[int, dict[str, int]] = {v.id: {} for v in self.vehicles}
        for a, b in self.links:
            ports[a][f"link{a}-{b}"] = b
            ports[b][f"link{a}-{b}"] = a
        return ports

    def positions(self) -> np.ndarray:
        """Start positions, n x 3 (east, north, up) in the shared frame."""
        return np.array([[v.east_m, v.north_m, v.altitude_m] for v in self.vehicles])

    def home_of(self, vehicle_id: int) -> Geodetic:
        """That vehicle's home: the origin offset by its start position, on the ground."""
        v = self.vehicles[self.index(vehicle_id)]
        return ned_to_geodetic(self.origin, v.north_m, v.east_m, 0.0)

    def channel_model(self) -> ChannelModel:
        """The channel truth for the team (node index = vehicle order), seeded from ``seed``."""
        return ChannelModel.from_config(len(self.vehicles), _gain_config(self.channel),
                                        seed=self.seed)

    @property
    def shared_band(self) -> bool:
        """Whether every radio shares one band (``[channel] shared_band``, default false)."""
        return bool(self.channel.get("shared_band", False))

    def sik_params(self, side: str = "a") -> SikParams:
        """Radio parameters of every link end (``side`` picks a preset's radio)."""
        cfg = dict(self.radio)
        preset = cfg.pop("preset", None)
        if preset is not None:
            cfg = {**PRESETS[preset][0 if side == "a" else 1], **cfg}
        board = cfg.pop("board", None)
        if board is not None:   # the board's power levels, from the one table of every board
            cfg["tx_power_levels"] = board_levels(board)
        return SikParams(**cfg)


def inside_convex(polygon: np.ndarray, pts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Mask of points inside (or on) a convex polygon given in either orientation."""
    p = np.atleast_2d(pts)
    a, b = polygon, np.roll(polygon, -1, axis=0)
    cross = (b[:, 0] - a[:, 0])[None] * (p[:, 1, None] - a[None, :, 1]) - \
        (b[:, 1] - a[:, 1])[None] * (p[:, 0, None] - a[None, :, 0])
    return np.all(cross >= -tol, axis=1) | np.all(cross <= tol, axis=1)


def _convex(polygon: np.ndarray) -> bool:
    a, b, c = polygon, np.roll(polygon, -1, axis=0), np.roll(polygon, -2, axis=0)
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - b[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - b[:, 0])
    return bool(np.all(cross >= -1e-9) or np.all(cross <= 1e-9))


def topology_links(kind: str, positions: np.ndarray, ids: list[int],
                   explicit: list[tuple[int, int]] | None = None) -> list[tuple[int, int]]:
    """Undirected links (id pairs, smaller id first, sorted) of a topology.

    ``delaunay`` is the Delaunay triangulation of the initial configuration (Section IV, Fig. 1).
    For fewer than three nodes, or nodes on one line, where no triangulation exists, it is the
    chain along the line, which is the limit of the triangulation of a nearly flat team.
    """
    n = len(ids)
    pairs: set[tuple[int, int]] = set()
    if kind == "all":
        pairs = {(ids[i], ids[j]) for i in range(n) for j in range(i + 1, n)}
    elif kind == "explicit":
        pairs = {(min(a, b), max(a, b)) for a, b in explicit or []}
    elif kind == "delaunay":
        pts = np.asarray(positions, dtype=float)[:, :2]
        tri = None
        if n >= 3:
            from scipy.spatial import Delaunay, QhullError

            try:
                tri = Delaunay(pts)
            except QhullError:
                tri = None
        if tri is not None:
            for s in tri.simplices:
                for i, j in ((0, 1), (1, 2), (0, 2)):
                    a, b = ids[s[i]], ids[s[j]]
                    pairs.add((min(a, b), max(a, b)))
        else:
            axis = pts[-1] - pts[0] if n > 1 else np.array([1.0, 0.0])
            order = np.argsort(pts @ axis)
            for i, j in itertools.pairwise(order):
                a, b = ids[i], ids[j]
                pairs.add((min(a, b), max(a, b)))
    else:
        raise ValueError(f"unknown topology {kind!r}")
    return sorted(pairs)


def line_scenario(n: int, spacing_m: float = 30.0, seed: int = 0,
                  altitude_m: float = DEFAULT_ALTITUDE_M) -> Scenario:
    """``n`` vehicles on a line east of the default origin, each linked to its neighbours."""
    if n < 1:
        raise ValueError("need at least one vehicle")
    vehicles = [VehicleSpec(i + 1, i + 1, i * spacing_m, 0.0, altitude_m) for i in range(n)]
    pos = np.array([v.position for v in vehicles])
    span = max(spacing_m * (n - 1), 1.0)
    workspace = np.array([[-50.0, -50.0], [span + 50.0, -50.0], [span + 50.0, 50.0],
                          [-50.0, 50.0]])
    return Scenario(name=f"line-{n}", origin=DEFAULT_ORIGIN, vehicles=vehicles,
                    links=topology_links("delaunay", pos, [v.id for v in vehicles]),
                    workspace=workspace, seed=seed, source=f"line_scenario({n})")


def grid_scenario(n: int, spacing_m: float = 40.0, seed: int = 0,
                  altitude_m: float = DEFAULT_ALTITUDE_M) -> Scenario:
    """``n`` vehicles on a square grid (row-major, jittered by up to 10% of the spacing, seeded)
    with the Delaunay topology of that configuration; vehicle 1 is a fixed base station."""
    if n < 1:
        raise ValueError("need at least one vehicle")
    cols = math.ceil(math.sqrt(n))
    rng = np.random.default_rng(seed)
    jitter = rng.uniform(-0.1, 0.1, (n, 2)) * spacing_m
    vehicles = [VehicleSpec(k + 1, k + 1, (k % cols) * spacing_m + jitter[k, 0],
                            (k // cols) * spacing_m + jitter[k, 1], altitude_m, fixed=(k == 0))
                for k in range(n)]
    pos = np.array([v.position for v in vehicles])
    lo, hi = pos.min(axis=0) - 50.0, pos.max(axis=0) + 50.0
    workspace = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
    return Scenario(name=f"grid-{n}", origin=DEFAULT_ORIGIN, vehicles=vehicles,
                    links=topology_links("delaunay", pos, [v.id for v in vehicles]),
                    workspace=workspace, seed=seed, source=f"grid_scenario({n})")


def load_scenario(path: str | Path) -> Scenario:
    """Read and check a scenario file."""
    return parse_scenario(read_toml(path), str(path))


def parse_scenario(raw: dict[str, Any], source: str = "<scenario>") -> Scenario:
    """Check a scenario given as a dict (as TOML parses it)."""

    r = Reader(source)
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise r.err(unknown[0], f"not a scenario key (expected one of {sorted(_TOP_KEYS)})")
    seed = r.whole(raw.get("seed", 0), "seed", lo=0, hi=2**31)
    periods = r.whole(raw.get("periods", 100), "periods", lo=1, hi=2**31)
    personality = raw.get("personality", "arducopter")
    if personality not in PERSONALITIES:
        raise r.err("personality", f"one of {list(PERSONALITIES)}")

    o = dict(r.table(raw, "origin", {"lat", "lon", "alt"}))
    origin = Geodetic(r.finite(o.get("lat", DEFAULT_ORIGIN.lat), "origin.lat", -90, 90),
                      r.finite(o.get("lon", DEFAULT_ORIGIN.lon), "origin.lon", -180, 180),
                      r.finite(o.get("alt", DEFAULT_ORIGIN.alt), "origin.alt", -500, 9000))

    vs = raw.get("vehicles")
    if not isinstance(vs, list) or not vs:
        raise r.err("vehicles", "an array of tables [[vehicles]] with at least one vehicle")
    vehicles: list[VehicleSpec] = []
    for i, v in enumerate(vs):
        key = f"vehicles[{i}]"
        v = dict(r.keys(v, key, {"id", "sysid", "position", "altitude", "fixed"}))
        vid = r.whole(v.get("id", i + 1), f"{key}.id", lo=1, hi=2**31)
        sysid = r.whole(v.get("sysid", vid), f"{key}.sysid", lo=1, hi=250)
        pos = v.get("position")
        if not (isinstance(pos, list) and len(pos) == 2):
            raise r.err(f"{key}.position", "[east, north] in metres")
        east = r.finite(pos[0], f"{key}.position")
        north = r.finite(pos[1], f"{key}.position")
        alt = r.finite(v.get("altitude", DEFAULT_ALTITUDE_M), f"{key}.altitude", 0, 500)
        fixed = v.get("fixed", False)
        if not isinstance(fixed, bool):
            raise r.err(f"{key}.fixed", "true or false")
        vehicles.append(VehicleSpec(vid, sysid, east, north, alt, fixed))
    for attr in ("id", "sysid"):
        seen = [getattr(v, attr) for v in vehicles]
        dup = sorted({x for x in seen if seen.count(x) > 1})
        if dup:
            raise r.err(f"vehicles.{attr}", f"unique values (duplicated: {dup})")
    pos = np.array([v.position for v in vehicles])
    ids = [v.id for v in vehicles]

    w = dict(r.table(raw, "workspace", {"polygon"}))
    if "polygon" in w:
        poly = w["polygon"]
        try:
            workspace = np.array(poly, dtype=float)
        except (TypeError, ValueError):
            raise r.err("workspace.polygon", "a list of [east, north] vertices") from None
        if workspace.ndim != 2 or workspace.shape[1] != 2 or len(workspace) < 3 \
                or not np.all(np.isfinite(workspace)):
            raise r.err("workspace.polygon", "at least three finite [east, north] vertices")
        if not _convex(workspace):
            raise r.err("workspace.polygon", "a convex polygon (the paper's W is convex)")
    else:
        lo, hi = pos.min(axis=0) - 50.0, pos.max(axis=0) + 50.0
        workspace = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
    outside = [v.id for v, ok in zip(vehicles, inside_convex(workspace, pos), strict=True)
               if not ok]
    if outside:
        raise r.err("workspace.polygon", f"to contain every start position (outside: {outside})")

    t = dict(r.table(raw, "topology", {"kind", "links"}))
    kind = t.get("kind", "delaunay")
    if kind not in TOPOLOGIES:
        raise r.err("topology.kind", f"one of {list(TOPOLOGIES)}, got {kind!r}")
    explicit = None
    if kind == "explicit":
        links = t.get("links")
        if not isinstance(links, list) or not links:
            raise r.err("topology.links", "a list of [id, id] pairs (kind = \"explicit\")")
        explicit = []
        for k, pair in enumerate(links):
            if not (isinstance(pair, list) and len(pair) == 2 and all(x in ids for x in pair)
                    and pair[0] != pair[1]):
                raise r.err(f"topology.links[{k}]", f"two different vehicle ids from {ids}")
            explicit.append((pair[0], pair[1]))
    elif "links" in t:
        raise r.err("topology.links", "only with kind = \"explicit\"")
    links = topology_links(kind, pos, ids, explicit)

    events = _events(raw.get("events", {}), r)
    channel = dict(r.table(raw, "channel"))
    if not isinstance(channel.get("shared_band", False), bool):
        raise r.err("channel.shared_band", "true or false")
    try:
        ChannelModel.from_config(len(vehicles), _gain_config(channel), seed=seed)
    except (TypeError, ValueError) as e:
        raise r.err("channel", str(e)) from None
    radio = dict(r.table(raw, "radio"))
    sc = Scenario(name=str(raw.get("name", Path(source).stem)), origin=origin,
                  vehicles=vehicles, links=links, workspace=workspace, events=events,
                  channel=channel, radio=radio, algorithm=dict(r.table(raw, "algorithm")),
                  rates=dict(r.table(raw, "rates")),
                  topology=kind, periods=periods, seed=seed, source=source,
                  personality=personality)
    if "preset" in radio and radio["preset"] not in PRESETS:
        raise r.err("radio.preset", f"one of {sorted(PRESETS)}")
    try:
        sc.sik_params("a")
        sc.sik_params("b")
    except (TypeError, ValueError) as e:
        raise r.err("radio", str(e)) from None
    return sc


def _gain_config(channel: dict[str, Any]) -> dict[str, Any]:
    """The ``[channel]`` keys that ``ChannelModel.from_config`` reads."""
    return {k: v for k, v in channel.items() if k not in CHANNEL_SCENARIO_KEYS}


def _events(e: Any, r: Reader) -> EventDistribution:
    e = dict(r.keys(e, "events", {"kind", "means", "stds", "weights"}))
    kind = e.get("kind", "uniform")
    if kind not in EVENT_KINDS:
        raise r.err("events.kind", f"one of {list(EVENT_KINDS)}, got {kind!r}")
    if kind == "uniform":
        return EventDistribution("uniform")
    means = e.get("means")
    if not isinstance(means, list) or not means or not all(
            isinstance(m, list) and len(m) == 2 for m in means):
        raise r.err("events.means", "a list of [east, north] component means")
    k = len(means)
    stds = e.get("stds", [50.0] * k)
    weights = e.get("weights", [1.0] * k)
    if not isinstance(stds, list) or len(stds) != k:
        raise r.err("events.stds", f"{k} positive numbers (one per mean)")
    if not isinstance(weights, list) or len(weights) != k:
        raise r.err("events.weights", f"{k} non-negative numbers (one per mean)")
    m = tuple((r.finite(a, "events.means"), r.finite(b, "events.means")) for a, b in means)
    s = tuple(r.finite(x, "events.stds", 1e-6) for x in stds)
    w = tuple(r.finite(x, "events.weights", 0.0) for x in weights)
    if sum(w) <= 0:
        raise r.err("events.weights", "at least one positive weight")
    return EventDistribution("gaussian_mixture", m, s, w)
