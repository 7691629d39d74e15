"""The ground station's configuration file: read, checked, and written back.

The configuration file (TOML) is the planner's (``[channel]``, ``[planner]``, ``[[nodes]]``
with ``position`` = start or fixed position, ``[[flows]]``; see :mod:`groundstation.plan_io`)
plus ``[gcs]`` and one ``[[agents]]`` table per node that runs an agent, and an optional
``[events]`` table (the schedule the station announces); ``groundstation/examples/gcs.toml``
documents every key.  :func:`load_gcs_config` reads one into a :class:`GcsFile` (the core's
:class:`groundstation.station_config.GcsConfig` and each port's connection string,
:mod:`groundstation.endpoint`), checking everything before a port opens: a bad file fails with
:class:`groundstation.plan_io.ConfigError` naming the file, the key and the reason.
:func:`gcs_document` is the inverse, for ``mavswarm configs``.
"""

from __future__ import annotations

import hashlib
import math
import stat
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from onboard.config import Reader, read_toml
from onboard.sik_boards import SIK_TX_POWER_LEVELS_DBM

from .endpoint import endpoint_key
from .events import EventsError, read_schedule
from .link import KEY_LEN
from .plan_io import parse_config
from .service import GroundStation
from .station_config import AgentEntry, GcsConfig

#: the forward port's name (``[gcs] forward``)
FORWARD = "forward"
_TOP = {"channel", "planner", "nodes", "flows", "gcs", "agents", "events"}
GCS_KEYS = {"period_s", "board", "retry_s", "wait_s", "heartbeat_timeout_s", "key_file",
            "forward", "sysid", "min_level_dbm"}
AGENT_KEYS = {"id", "sysid", "conn"}
EVENT_KEYS = {"schedule", "mission_start_unix", "lead_s", "repeats", "repeat_gap_s", "periods"}


def read_key_file(path: Path) -> bytes:
    """A MAVLink 2 signing key file as ``mavswarm keygen`` writes it (32 raw bytes, mode
    0600); ValueError with the reason for a missing, mis-sized or group/world-readable file."""
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{path}: not a regular file")
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: {e.strerror or e}") from None
    if st.st_mode & 0o077:
        raise ValueError(f"{path}: mode {stat.S_IMODE(st.st_mode):04o} lets other users read "
                         f"the key (chmod 600 {path})")
    if len(data) != KEY_LEN:
        raise ValueError(f"{path}: {len(data)} bytes; a signing key file holds {KEY_LEN} raw "
                         f"bytes (mavswarm keygen writes one)")
    return data


def _config_file(r: Reader, key: str, name: Any, what: str, base_dir: Path | None) -> Path:
    """A file the configuration names: ``~`` expanded, relative to the file's own directory
    (else the working directory)."""
    if not isinstance(name, str) or not name:
        raise r.err(key, f"expected {what}, got {name!r}")
    path = Path(name).expanduser()
    return path if path.is_absolute() else (base_dir or Path.cwd()) / path


@dataclass(frozen=True)
class EventsPlan:
    """``[events]``: the events ``Z^k`` the station announces to every agent
    (``groundstation.events.EventSource``'s arguments; times on the swarm's clock)."""

    schedule: dict[int, tuple[float, float]]
    source: str                     # the schedule file's name
    mission_start_unix: float
    lead_s: float = 3.0
    repeats: int = 3
    repeat_gap_s: float = 0.5
    periods: int | None = None


@dataclass(frozen=True)
class GcsFile:
    """A checked configuration file: the core's configuration and where each port connects."""

    source: str
    config: GcsConfig
    conns: dict[str, str]           # port name -> connection string (agents, then forward)
    key_fingerprint: str | None = None
    events: EventsPlan | None = None


def parse_gcs_config(data: dict[str, Any], source: str = "<config>",
                     base_dir: Path | None = None) -> GcsFile:
    """A :class:`GcsFile` from a parsed TOML document; :class:`ConfigError` if unusable.

    ``key_file`` is relative to ``base_dir`` (the configuration file's folder).
    """
    r = Reader(source)
    r.keys(data, "", _TOP)
    request = parse_config({k: v for k, v in data.items()
                            if k not in ("gcs", "agents", "events")},
                           source)
    if "gcs" not in data:
        raise r.err("gcs", "required table (period_s at least)")
    g = r.keys(data["gcs"], "gcs", GCS_KEYS)
    d = {f.name: f.default for f in fields(GcsConfig)}
    kw: dict[str, Any] = {"period_s": r.number(g, "period_s", "gcs.period_s", positive=True)}
    for key in ("retry_s", "wait_s", "heartbeat_timeout_s"):
        kw[key] = r.number(g, key, f"gcs.{key}", d[key], positive=True)
    kw["board"] = r.choice(g, "board", "gcs.board", tuple(SIK_TX_POWER_LEVELS_DBM), d["board"])
    if "min_level_dbm" in g:
        kw["min_level_dbm"] = r.number(g, "min_level_dbm", "gcs.min_level_dbm", lo=-10.0)
        if kw["min_level_dbm"] > 40.0:
            raise r.err("gcs.min_level_dbm", "expected a power level in dBm (SiK: 0-30)")
    sysid = kw["sysid"] = r.integer(g, "sysid", "gcs.sysid", d["sysid"], lo=1)
    if sysid > 255:
        raise r.err("gcs.sysid", f"expected a system id 1..255, got {sysid}")
    fingerprint = None
    if "key_file" in g:
        path = _config_file(r, "gcs.key_file", g["key_file"], "a file name", base_dir)
        try:
            kw["signing_key"] = read_key_file(path)
        except ValueError as e:
            raise r.err("gcs.key_file", str(e)) from None
        fingerprint = hashlib.sha256(kw["signing_key"]).hexdigest()[:16]

    ids = [nd.id for nd in request.nodes]
    raw = data.get("agents")
    if not isinstance(raw, list) or not raw:
        raise r.err("agents", "expected an array of [[agents]] tables (id, sysid, conn), one "
                              "per node that runs an agent")
    agents: list[AgentEntry] = []
    conns: dict[str, str] = {}
    taken: dict[tuple[Any, ...], str] = {}

    def conn_of(t: dict[str, Any], key: str, name: str) -> str:
        v = t.get(key)
        if not isinstance(v, str):
            raise r.err(name, f"expected a connection string, got {v!r}")
        try:
            ek = endpoint_key(v)
        except ValueError as e:
            raise r.err(name, str(e)) from None
        if ek in taken:
            raise r.err(name, f"{v!r} is the same port as {taken[ek]}")
        taken[ek] = name
        return v

    for k, a in enumerate(raw):
        name = f"agents[{k}]"
        r.keys(a, name, AGENT_KEYS)
        aid = r.integer(a, "id", f"{name}.id")
        if aid not in ids:
            raise r.err(f"{name}.id", f"no node with id {aid} (nodes: {ids})")
        for j, other in enumerate(agents):
            if other.id == aid:
                raise r.err(f"{name}.id", f"agent {aid} is also agents[{j}]")
        sys_id = r.integer(a, "sysid", f"{name}.sysid", aid, lo=1)
        if sys_id > 255 or sys_id == sysid:
            raise r.err(f"{name}.sysid", f"expected a system id 1..255 other than the "
                                         f"station's ({sysid}), got {sys_id}")
        for j, other in enumerate(agents):
            if other.sysid == sys_id:
                raise r.err(f"{name}.sysid", f"system id {sys_id} is also agents[{j}]'s")
        if "conn" not in a:
            raise r.err(f"{name}.conn", "required")
        port = f"agent{aid}"
        conns[port] = conn_of(a, "conn", f"{name}.conn")
        agents.append(AgentEntry(aid, sys_id, port))
    with_agent = {a.id for a in agents}
    for k, nd in enumerate(request.nodes):
        if not nd.fixed and nd.id not in with_agent:
            raise r.err("agents", f"mobile node {nd.id} (nodes[{k}]) has no [[agents]] entry: "
                                  f"every robot runs an agent")
    if "forward" in g:
        conns[FORWARD] = conn_of(g, "forward", "gcs.forward")
        kw["forward_port"] = FORWARD
    cfg = GcsConfig(request, tuple(agents), **kw)
    try:
        GroundStation(cfg)      # the core's own checks (flows, ids); opens nothing
    except ValueError as e:
        raise r.err("<config>", str(e)) from None
    events = _parse_events(r, data["events"], cfg.period_s, base_dir) \
        if "events" in data else None
    return GcsFile(source, cfg, conns, fingerprint, events)


def _parse_events(r: Reader, raw: Any, period_s: float, base_dir: Path | None) -> EventsPlan:
    """``[events]``: a schedule file (as ``mavswarm events --schedule`` reads it) and when."""
    e = r.keys(raw, "events", EVENT_KEYS)
    path = _config_file(r, "events.schedule", e.get("schedule"), "a schedule file name",
                        base_dir)
    try:
        schedule = read_schedule(path, period_s)
    except EventsError as err:
        raise r.err("events.schedule", str(err)) from None
    if "mission_start_unix" not in e:
        raise r.err("events.mission_start_unix", "required: period 0's start (Unix time), as "
                                                 "in the agents' [timing]")
    start = r.number(e, "mission_start_unix", "events.mission_start_unix", positive=True)
    lead = r.number(e, "lead_s", "events.lead_s", 3.0, positive=True)
    if lead >= 8 * period_s:
        raise r.err("events.lead_s", f"expected less than 8 periods ({8 * period_s:g} s)")
    periods = r.integer(e, "periods", "events.periods", lo=1) if "periods" in e else None
    return EventsPlan(schedule, path.name, start, lead,
                      r.integer(e, "repeats", "events.repeats", 3, lo=1),
                      r.number(e, "repeat_gap_s", "events.repeat_gap_s", 0.5, positive=True),
                      periods)


def gcs_document(cfg: GcsConfig, conns: Mapping[str, str], key_file: str | None = None,
                 events: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The TOML document (a dict for ``tomli_w``) that :func:`parse_gcs_config` reads back as
    ``cfg``: the inverse of the reader, for ``mavswarm configs``.

    ``conns``: each agent port's connection string (``agent<id>``), ``key_file``: where the
    signing key is (relative to the file), ``events``: the ``[events]`` table, if any.  Raises
    ValueError for what no file can hold (a key without a key file, the station's
    ``charge_solve_time``, which only a virtual clock uses)."""
    req, st = cfg.request, cfg.request.settings
    if (cfg.signing_key is None) != (key_file is None):
        raise ValueError("a signing key goes with a key file, and only with one")
    if cfg.charge_solve_time or cfg.compid != GcsConfig.compid:
        raise ValueError("charge_solve_time and compid are not configuration keys")
    ch = req.channel
    channel: dict[str, Any] = {"K": ch.K, "interference": ch.interference}
    bands = [{"c1_db": b.c1_db, "c2_db_per_m": b.c2_db_per_m, "noise_w": b.noise_w}
             for b in ch.bands]
    if len(bands) == 1:
        channel.update(bands[0])
    else:
        channel["bands"] = bands
    if ch.interference_scale != 1.0:
        channel["interference_scale"] = ch.interference_scale
    planner: dict[str, Any] = {}
    for f in fields(st):
        v = getattr(st, f.name)
        if v is None or (f.name == "min_gain_db" and not math.isfinite(v)):
            continue      # the reader's default
        if f.name == "links":
            v = [list(lk) for lk in v]
        elif f.name == "node_p_min_w":
            v = {str(i): w for i, w in v}
        planner[f.name] = v
    doc: dict[str, Any] = {
        "channel": channel, "planner": planner,
        "nodes": [{"id": nd.id, "position": [float(nd.position[0]), float(nd.position[1])],
                   "fixed": nd.fixed, "p_max": nd.p_max} for nd in req.nodes],
        "flows": [{"dest": fl.dest, "demand": {str(i): a for i, a in fl.demand.items()}}
                  for fl in req.flows]}
    g: dict[str, Any] = {"period_s": cfg.period_s, "board": cfg.board, "retry_s": cfg.retry_s,
                         "wait_s": cfg.wait_s, "heartbeat_timeout_s": cfg.heartbeat_timeout_s,
                         "sysid": cfg.sysid}
    if cfg.min_level_dbm is not None:
        g["min_level_dbm"] = cfg.min_level_dbm
    if key_file is not None:
        g["key_file"] = key_file
    if cfg.forward_port is not None:
        g["forward"] = conns[cfg.forward_port]
    doc["gcs"] = g
    if events is not None:
        doc["events"] = dict(events)
    doc["agents"] = [{"id": a.id, "sysid": a.sysid, "conn": conns[a.port]} for a in cfg.agents]
    return doc


def load_gcs_config(path: str | Path) -> GcsFile:
    """Read and check a ground-station configuration file."""
    path = Path(path)
    return parse_gcs_config(read_toml(path), str(path), path.resolve().parent)
