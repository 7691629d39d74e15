"""Planner configuration (TOML) in, plan files (JSON) out.

A bad configuration fails with :class:`ConfigError` naming the file and the key.
``groundstation/examples/fig3.toml`` has every key; the layout::

    [channel]                   # path loss (19) in dB, capacity (21), SINR (22)
    c1_db = -40.0               # l = c1_db - c2_db_per_m * d, h = 10^(l/10)
    c2_db_per_m = 0.2
    noise_w = 1e-10             # receiver noise sigma, W
    K = 5.0                     # C = K ln(1 + SINR), in the demands' rate units per nat
    interference = "paper"      # "paper" (22 as printed), "physical" or "none"
    interference_scale = 0.02   # times every interference term of (22), in [0, 1]; default 1
                                # (as printed); 1/NUM_CHANNELS for SiK pairs hopping on one band
    # several bands instead of the three band keys above:
    # bands = [{c1_db = -40.0, c2_db_per_m = 0.2, noise_w = 1e-10}, {...}]

    [planner]                   # groundstation.planner.Settings
    trust_region_m = 30.0       # motion bound around the current positions
    max_iterations = 30         # SCA iterations
    tolerance = 1e-4            # stop when the objective changes by less (relative)
    candidates = "all"          # "all" pairs, or "gain": l (19) >= min_gain_db
    min_gain_db = -70.0
    slack_penalty = 1000.0      # elastic demands: weight of the unmet fraction
    start = "auto"              # "auto", "high_sinr", "split" or "route"
    formulation = "aggregate"   # capacity rows: "aggregate", or "pairwise" ((30) as printed)
    links = [[0, 1], [1, 2]]    # the radio links that exist (node id pairs, both directions);
                                # default: every pair.  Not part of the plan file.
    link_p_max_w = 0.1          # most power one link may use (its radio's maximum), W;
                                # default: only the node budgets p_max
    link_p_min_w = 0.05         # least power on every direction of every radio link, W (the
                                # control traffic's floor; yields to the budgets); default none
    node_p_min_w = {2 = 0.025}  # per node id, its radio links' floor instead, W
    link_range_m = 250.0        # longest a radio link may be planned (where its radios still
                                # hear each other at their floor), m; a link already longer is
                                # not planned longer than it is; default no limit
    interference_headroom = 2.0 # solve with interference_scale times this (at most 1), for
                                # powers the radios round up by up to this factor; default 1

    [[nodes]]                   # one table per node; positions in metres (east, north)
    id = 0
    position = [0.0, 0.0]       # current position
    target = [0.0, 0.0]         # x_hat (default: position)
    fixed = true                # a base station (default false)
    p_max = 0.1                 # transmit power budget (10), W

    [[flows]]                   # one table per flow
    dest = 0
    demand = {1 = 1.0, 2 = 1.0} # a_i at each source (node id -> rate)

The plan file has exactly the keys of :func:`plan_to_dict`; with several bands, link and
channel entries carry ``"band"`` and ``"channel"`` is a list of per-band entries.  A channel
entry carries ``"interference_scale"`` only when it is not 1 (the plan was made, and must be
checked, with every interference term of (22) times that factor); a reader that finds no such
key takes 1, so plans written before it existed, and by tools that do not know it, read as
(22) as printed.  Likewise ``"link_floors"`` (``[{"from", "to", "power_w"}]``, the control-
traffic floors the plan holds, ``Plan.floors``) is written only when the plan has floors; a
plan without the key has none; so is ``"link_ranges"`` (``[{"from", "to", "max_m"}]``, the
longest each radio link may be in this plan, ``Plan.ranges``) when the planner had a range.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from onboard.config import ConfigError, Reader, read_toml, short_repr

from .planner import (
    CANDIDATE_RULES,
    FORMULATIONS,
    INTERFERENCE_MODELS,
    STARTS,
    Band,
    Channel,
    Flow,
    FlowPlan,
    LinkPlan,
    Node,
    Plan,
    PlanRequest,
    Settings,
)

NODE_KEYS = {"id", "position", "target", "fixed", "p_max"}
CHANNEL_KEYS = {"c1_db", "c2_db_per_m", "noise_w", "K", "interference"}
#: written only when not 1 (module docstring)
CHANNEL_OPTIONAL_KEYS = {"interference_scale"}
LINK_KEYS = {"from", "to", "power_w", "capacity"}
FLOW_KEYS = {"dest", "demand", "link_rates"}
RATE_KEYS = {"from", "to", "rate"}
PLAN_KEYS = {"nodes", "channel", "links", "flows", "objective", "feasible", "iterations",
             "solve_s", "solver"}
#: written only when the plan has floors (module docstring)
PLAN_OPTIONAL_KEYS = {"link_floors", "link_ranges"}
FLOOR_KEYS = {"from", "to", "power_w"}
RANGE_KEYS = {"from", "to", "max_m"}
_BAND_KEYS = {"c1_db", "c2_db_per_m", "noise_w"}
_TOP = {"channel", "planner", "nodes", "flows"}
_PLANNER_KEYS = {"trust_region_m", "max_iterations", "tolerance", "candidates", "min_gain_db",
                 "slack_penalty", "start", "zero_capacity", "feas_tol", "formulation", "links",
                 "link_p_max_w", "link_p_min_w", "node_p_min_w", "interference_headroom",
                 "link_range_m"}


def parse_config(data: dict[str, Any], source: str = "<config>") -> PlanRequest:
    """A :class:`PlanRequest` from a parsed TOML document; :class:`ConfigError` if unusable."""
    r = Reader(source)
    r.keys(data, "", _TOP)
    if "channel" not in data:
        raise r.err("channel", "required table")
    ch = r.keys(data["channel"], "channel", CHANNEL_KEYS | CHANNEL_OPTIONAL_KEYS | {"bands"})
    if "bands" in ch:
        if _BAND_KEYS & set(ch):
            raise r.err("channel.bands", "give either bands or c1_db/c2_db_per_m/noise_w")
        if not isinstance(ch["bands"], list) or not ch["bands"]:
            raise r.err("channel.bands", "expected a non-empty array of tables")
        raw_bands = [(r.keys(b, f"channel.bands[{k}]", _BAND_KEYS), f"channel.bands[{k}]")
                     for k, b in enumerate(ch["bands"])]
    else:
        raw_bands = [(ch, "channel")]
    bands = tuple(Band(r.number(b, "c1_db", f"{name}.c1_db"),
                       r.number(b, "c2_db_per_m", f"{name}.c2_db_per_m", lo=0.0),
                       r.number(b, "noise_w", f"{name}.noise_w", positive=True))
                  for b, name in raw_bands)
    channel = Channel(bands, r.number(ch, "K", "channel.K", positive=True),
                      r.choice(ch, "interference", "channel.interference", INTERFERENCE_MODELS,
                               "paper"), _scale(r, ch, "channel.interference_scale"))

    pl = r.keys(data.get("planner", {}), "planner", _PLANNER_KEYS)
    d = Settings()
    settings = Settings(
        trust_region_m=r.number(pl, "trust_region_m", "planner.trust_region_m",
                                d.trust_region_m, positive=True),
        max_iterations=r.integer(pl, "max_iterations", "planner.max_iterations",
                                 d.max_iterations, lo=1),
        tolerance=r.number(pl, "tolerance", "planner.tolerance", d.tolerance, positive=True),
        candidates=r.choice(pl, "candidates", "planner.candidates", CANDIDATE_RULES,
                            d.candidates),
        min_gain_db=r.number(pl, "min_gain_db", "planner.min_gain_db", d.min_gain_db),
        slack_penalty=r.number(pl, "slack_penalty", "planner.slack_penalty", d.slack_penalty,
                               positive=True),
        zero_capacity=r.number(pl, "zero_capacity", "planner.zero_capacity", d.zero_capacity,
                               positive=True),
        start=r.choice(pl, "start", "planner.start", STARTS, d.start),
        formulation=r.choice(pl, "formulation", "planner.formulation", FORMULATIONS,
                             d.formulation),
        feas_tol=r.number(pl, "feas_tol", "planner.feas_tol", d.feas_tol, positive=True),
        link_p_max_w=r.number(pl, "link_p_max_w", "planner.link_p_max_w", positive=True)
        if "link_p_max_w" in pl else None,
        link_p_min_w=r.number(pl, "link_p_min_w", "planner.link_p_min_w", positive=True)
        if "link_p_min_w" in pl else None,
        link_range_m=r.number(pl, "link_range_m", "planner.link_range_m", positive=True)
        if "link_range_m" in pl else None,
        interference_headroom=r.number(pl, "interference_headroom",
                                       "planner.interference_headroom",
                                       d.interference_headroom, lo=1.0))
    if settings.candidates == "gain" and "min_gain_db" not in pl:
        raise r.err("planner.min_gain_db", "required with candidates = \"gain\"")

    raw_nodes = data.get("nodes")
    if not isinstance(raw_nodes, list) or len(raw_nodes) < 2:
        raise r.err("nodes", "expected an array of at least two [[nodes]] tables")
    nodes = []
    for k, nd in enumerate(raw_nodes):
        name = f"nodes[{k}]"
        r.keys(nd, name, NODE_KEYS)
        nid = r.integer(nd, "id", f"{name}.id")
        if "position" not in nd:
            raise r.err(f"{name}.position", "required")
        pos = r.point(nd["position"], f"{name}.position")
        tgt = r.point(nd["target"], f"{name}.target") if "target" in nd else pos
        fixed = nd.get("fixed", False)
        if not isinstance(fixed, bool):
            raise r.err(f"{name}.fixed", f"expected true or false, got {fixed!r}")
        nodes.append(Node(nid, pos, tgt, fixed,
                          r.number(nd, "p_max", f"{name}.p_max", positive=True)))
    ids = [nd.id for nd in nodes]
    for k, nid in enumerate(ids):
        if nid in ids[:k]:
            raise r.err(f"nodes[{k}].id", f"duplicate node id {nid}")
    if "links" in pl:
        settings = replace(settings, links=_links(r, pl["links"], ids))
    if "node_p_min_w" in pl:
        settings = replace(settings, node_p_min_w=_node_floors(r, pl["node_p_min_w"], ids))

    raw_flows = data.get("flows")
    if not isinstance(raw_flows, list) or not raw_flows:
        raise r.err("flows", "expected an array of [[flows]] tables")
    flows = []
    for k, f in enumerate(raw_flows):
        name = f"flows[{k}]"
        r.keys(f, name, {"dest", "demand"})
        dest = r.integer(f, "dest", f"{name}.dest")
        if dest not in ids:
            raise r.err(f"{name}.dest", f"no node with id {dest}")
        dem = f.get("demand")
        if not isinstance(dem, dict) or not dem:
            raise r.err(f"{name}.demand", "expected a table {node id = a_i, ...}")
        demand = {}
        for key in dem:
            kname = f"{name}.demand.{key}"
            try:
                src = int(key)
            except ValueError:
                raise r.err(kname, "expected a node id as key") from None
            if src not in ids:
                raise r.err(kname, f"no node with id {src}")
            if src == dest:
                raise r.err(kname, "the destination's a_i is implied (minus the sum)")
            demand[src] = r.number(dem, key, kname, positive=True)
        flows.append(Flow(dest, demand))
    return PlanRequest(tuple(nodes), tuple(flows), channel, settings)


def _scale(r: Reader, d: dict[str, Any], name: str) -> float:
    """``interference_scale`` of a channel table: a number in [0, 1], default 1."""
    v = r.number(d, "interference_scale", name, 1.0, lo=0.0)
    if v > 1.0:
        raise r.err(name, f"expected a number in [0, 1], got {v!r}")
    return v


def _links(r: Reader, v: Any, ids: list[int]) -> tuple[tuple[int, int], ...]:
    """``[planner] links``: an array of [id, id] pairs of existing, different nodes."""
    if not isinstance(v, list):
        raise r.err("planner.links", f"expected an array of [id, id] pairs, got {short_repr(v)}")
    out = []
    for k, pair in enumerate(v):
        name = f"planner.links[{k}]"
        if not (isinstance(pair, list) and len(pair) == 2
                and all(isinstance(x, int) and not isinstance(x, bool) for x in pair)):
            raise r.err(name, f"expected [id, id], got {short_repr(pair)}")
        for x in pair:
            if x not in ids:
                raise r.err(name, f"no node with id {x}")
        if pair[0] == pair[1]:
            raise r.err(name, f"a link joins two different nodes, got {pair}")
        out.append((pair[0], pair[1]))
    return tuple(out)


def _node_floors(r: Reader, v: Any, ids: list[int]) -> tuple[tuple[int, float], ...]:
    """``[planner] node_p_min_w``: a table {node id = W} of existing nodes."""
    if not isinstance(v, dict):
        raise r.err("planner.node_p_min_w",
                    f"expected a table {{node id = W}}, got {short_repr(v)}")
    out = []
    for key in v:
        name = f"planner.node_p_min_w.{key}"
        if not (key.isascii() and key.isdigit()) or int(key) not in ids:
            raise r.err(name, "expected the id of a node")
        out.append((int(key), r.number(v, key, name, positive=True)))
    return tuple(out)


def load_config(path: str | Path) -> PlanRequest:
    """Read and check a planner configuration file."""
    return parse_config(read_toml(path), str(path))


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def plan_to_dict(plan: Plan) -> dict[str, Any]:
    """The plan file's content (exact schema)."""
    ch = plan.channel
    multi = len(ch.bands) > 1

    def band_entry(b: int) -> dict[str, Any]:
        bd = ch.bands[b]
        e: dict[str, Any] = {"c1_db": bd.c1_db, "c2_db_per_m": bd.c2_db_per_m,
                             "noise_w": bd.noise_w, "K": ch.K, "interference": ch.interference}
        if ch.interference_scale != 1.0:
            e["interference_scale"] = ch.interference_scale
        if multi:
            e = {"band": b, **e}
        return e

    links = []
    for lk in plan.links:
        e: dict[str, Any] = {"from": lk.src, "to": lk.dst, "power_w": lk.power_w,
                             "capacity": lk.capacity}
        if multi:
            e["band"] = lk.band
        links.append(e)
    out: dict[str, Any] = {
        "nodes": [{"id": nd.id, "position": list(nd.position), "target": list(nd.target),
                   "fixed": nd.fixed, "p_max": nd.p_max} for nd in plan.nodes],
        "channel": [band_entry(b) for b in range(len(ch.bands))] if multi else band_entry(0),
        "links": links,
        "flows": [{"dest": f.dest, "demand": {str(i): a for i, a in f.demand.items()},
                   "link_rates": [{"from": i, "to": j, "rate": r}
                                  for (i, j), r in f.rates.items()]} for f in plan.flows],
        "objective": _num(plan.objective),
        "feasible": bool(plan.feasible),
        "iterations": int(plan.iterations),
        "solve_s": float(plan.solve_s),
        "solver": plan.solver,
    }
    if plan.floors:
        out["link_floors"] = [{"from": i, "to": j, "power_w": f}
                              for (i, j), f in sorted(plan.floors.items())]
    if plan.ranges:
        out["link_ranges"] = [{"from": i, "to": j, "max_m": v}
                              for (i, j), v in sorted(plan.ranges.items())]
    return out


def plan_from_dict(d: Any, source: str = "<plan>") -> Plan:
    """A :class:`Plan` from a plan file's content (the file's fields only).

    A malformed plan (a missing key, a wrong type, a non-finite or negative number) fails with
    :class:`ConfigError` naming the key, never with whatever the conversion would raise.
    """
    r = Reader(source)
    r.keys(d, "", PLAN_KEYS | PLAN_OPTIONAL_KEYS)
    for key in sorted(PLAN_KEYS):
        if key not in d:
            raise r.err(key, "required")

    def items(v: Any, name: str) -> list[Any]:
        if not isinstance(v, list):
            raise r.err(name, f"expected an array, got {short_repr(v)}")
        return v

    def table(v: Any, name: str, keys: set[str], optional: set[str] = frozenset()) -> dict:
        t = r.keys(v, name, keys | optional)
        for key in sorted(keys - set(t)):
            raise r.err(f"{name}.{key}", "required")
        return t

    multi = isinstance(d["channel"], list)
    chs = items(d["channel"], "channel") if multi else [d["channel"]]
    if not chs:
        raise r.err("channel", "expected at least one band")
    bands = []
    for k, e in enumerate(chs):
        name = f"channel[{k}]" if multi else "channel"
        e = table(e, name, CHANNEL_KEYS, CHANNEL_OPTIONAL_KEYS | ({"band"} if multi else set()))
        bands.append((r.integer(e, "band", f"{name}.band", 0), name, e, Band(
            r.number(e, "c1_db", f"{name}.c1_db"),
            r.number(e, "c2_db_per_m", f"{name}.c2_db_per_m", lo=0.0),
            r.number(e, "noise_w", f"{name}.noise_w", positive=True))))
    bands.sort(key=lambda b: b[0])
    _, name, first, _ = bands[0]     # K and the interference model: the first band's entry
    channel = Channel(tuple(b for *_, b in bands),
                      r.number(first, "K", f"{name}.K", positive=True),
                      r.choice(first, "interference", f"{name}.interference",
                               INTERFERENCE_MODELS, "paper"),
                      _scale(r, first, f"{name}.interference_scale"))
    nodes = []
    for k, n in enumerate(items(d["nodes"], "nodes")):
        name = f"nodes[{k}]"
        n = table(n, name, NODE_KEYS)
        if not isinstance(n["fixed"], bool):
            raise r.err(f"{name}.fixed", f"expected true or false, got {short_repr(n['fixed'])}")
        nodes.append(Node(r.integer(n, "id", f"{name}.id"),
                          r.point(n["position"], f"{name}.position"),
                          r.point(n["target"], f"{name}.target"), n["fixed"],
                          r.number(n, "p_max", f"{name}.p_max", positive=True)))
    links = []
    for k, e in enumerate(items(d["links"], "links")):
        name = f"links[{k}]"
        e = table(e, name, LINK_KEYS, {"band"})
        links.append(LinkPlan(r.integer(e, "from", f"{name}.from"),
                              r.integer(e, "to", f"{name}.to"),
                              r.integer(e, "band", f"{name}.band", 0),
                              r.number(e, "power_w", f"{name}.power_w", lo=0.0),
                              r.number(e, "capacity", f"{name}.capacity", lo=0.0)))
    flows = []
    for k, f in enumerate(items(d["flows"], "flows")):
        name = f"flows[{k}]"
        f = table(f, name, FLOW_KEYS)
        dem = f["demand"]
        if not isinstance(dem, dict):
            raise r.err(f"{name}.demand", "expected a table {node id = a_i, ...}")
        demand = {}
        for key in dem:
            if not isinstance(key, str) or not (key.isascii() and key.isdigit()):
                raise r.err(f"{name}.demand", f"expected node ids as keys, got {short_repr(key)}")
            demand[int(key)] = r.number(dem, key, f"{name}.demand.{key}", positive=True)
        rates = {}
        for j, e in enumerate(items(f["link_rates"], f"{name}.link_rates")):
            rn = f"{name}.link_rates[{j}]"
            e = table(e, rn, RATE_KEYS)
            rates[(r.integer(e, "from", f"{rn}.from"), r.integer(e, "to", f"{rn}.to"))] = \
                r.number(e, "rate", f"{rn}.rate", lo=0.0)
        flows.append(FlowPlan(r.integer(f, "dest", f"{name}.dest"), demand, rates))
    obj = d["objective"]
    objective = math.nan if obj is None else r.number(d, "objective", "objective", lo=0.0)
    if not isinstance(d["feasible"], bool):
        raise r.err("feasible", f"expected true or false, got {short_repr(d['feasible'])}")
    if not isinstance(d["solver"], str):
        raise r.err("solver", f"expected a string, got {short_repr(d['solver'])}")
    def per_link(key: str, keys: set[str], value: str) -> dict[tuple[int, int], float]:
        """An optional list of ``{"from", "to", value}`` entries, by (from, to)."""
        out = {}
        for k, e in enumerate(items(d.get(key, []), key)):
            name = f"{key}[{k}]"
            e = table(e, name, keys)
            out[(r.integer(e, "from", f"{name}.from"), r.integer(e, "to", f"{name}.to"))] = \
                r.number(e, value, f"{name}.{value}", positive=True)
        return out

    floors = per_link("link_floors", FLOOR_KEYS, "power_w")
    ranges = per_link("link_ranges", RANGE_KEYS, "max_m")
    return Plan(tuple(nodes), channel, tuple(links), tuple(flows), objective, d["feasible"],
                r.integer(d, "iterations", "iterations"),
                r.number(d, "solve_s", "solve_s", lo=0.0), d["solver"], floors=floors,
                ranges=ranges)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not strict JSON")


def write_plan(plan: Plan, path: str | Path) -> None:
    """Write the plan file (strict JSON)."""
    Path(path).write_text(json.dumps(plan_to_dict(plan), indent=1, allow_nan=False) + "\n")


def read_plan(path: str | Path) -> Plan:
    """Read a plan file written by :func:`write_plan`; :class:`ConfigError` if unusable."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except OSError as e:
        raise ConfigError(str(path), "<file>", f"cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(str(path), "<file>", f"not UTF-8 text: {e.reason} at byte "
                          f"{e.start}") from None
    except ValueError as e:   # json.JSONDecodeError, NaN/Infinity, over-deep nesting
        raise ConfigError(str(path), "<file>", f"not a JSON plan: {e}") from None
    except RecursionError:
        raise ConfigError(str(path), "<file>", "not a JSON plan: nested too deep") from None
    return plan_from_dict(data, str(path))
