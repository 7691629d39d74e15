"""The field kit of a scenario (``mavswarm configs``): what every process of a mission needs.

From one scenario file: one ``agent<id>.toml`` per node, the swarm's signing key, the events
of the scenario's seeded draw (``events.csv``, the fast simulator's for the same seed) and a
wiring table (``wiring.json``, ``wiring.md``): which autopilot port, which radio port for
which neighbour, in the order the agent's ``--radio`` options must be given, which events
link.  ``mavswarm mission`` writes the same kit into its run directory and starts the
processes from it; on vehicles the table says which cable goes where.

A scenario with a ``[rates]`` table is flown in rate mode (Section V, ``sitl.rates``): every
agent gets its ``[rates]`` (its demand to the flows' destination) and the kit has the ground
station's ``gcs.toml`` as well, which ``mavswarm gcs --config`` reads.  Each agent's events
link is then its ground link: the station listens on one port per agent (``[[agents]] conn``,
``udpin:0.0.0.0:14650 + i`` in the field kit, the wiring's ``ground``) and the agent sends to
it (``--events udpout:GROUND_STATION:14650 + i``).  The station announces the events too (its
``[events]`` table, ``events.csv``): an agent has one events port.  Under the harness the
station follows the vehicles' clock through a serial port no agent uses (``Kit.gcs_clock``,
``mavswarm gcs --clock``).

The agents' configurations are the fast simulator's (``sitl.connectivity.sim_agent_config``,
with the rate mode ``sitl.rates.run_rates`` gives them), written out by
``onboard.config.agent_document``, and the station's is the one ``run_rates`` builds, written
out by ``groundstation.runtime.gcs_document``, so a scenario flies with the same constants in
all of them; tests read every file back and compare.  Where each scenario key goes:

==================================  =========================================================
scenario                            agent file (or elsewhere)
==================================  =========================================================
``seed``                            ``seed`` = scenario seed x 1000 + id (SPSA's draws); the
                                    key's passphrase and ``events.csv``'s draw
``[origin]``                        ``[origin]``
``[workspace] polygon``             ``[workspace] polygon``
``[[vehicles]]`` id, sysid          ``id``, ``sysid``; neighbours' sysids in
                                    ``[radios] sysids``
``[[vehicles]]`` position           ``[flight] start``
``[[vehicles]]`` altitude           ``[flight] altitude_m``
``[[vehicles]]`` fixed              ``[flight] fixed`` (no autopilot, no takeoff)
``links`` / ``topology``            ``[radios] neighbours`` (one radio per link)
``[algorithm]`` max_step_m,         ``[safety]`` max_step_m, min_separation_m
min_separation_m
``[algorithm] timing``              ``[timing]``
``[algorithm]`` kappa_1, h_1,       ``[algorithm]`` (same names)
penalty, softness_db, cost, gamma,
eps, guard, guard_db, floodmin_*
(topology's hop diameter)           ``[algorithm]`` floodmin_rounds, floodmin_diameter,
                                    ``[timing] flood_s`` where the scenario leaves them out
(the scenario's robots)             ``[algorithm] floodmin_team``
``[algorithm]`` window,             the report only (``mavswarm mission``, ``mavswarm sim``)
tx_power_dbm
``[events]``                        ``events.csv`` (``mavswarm events --schedule``)
``periods``                         ``mavswarm mission --periods`` default
``[channel]``, ``[radio]``          the simulated radios only (``mavswarm sitl``); on
                                    vehicles the real channel
``[rates]`` dest, demand            each robot's ``[rates] demand = {dest = a_i}``; gcs.toml's
                                    ``[[flows]]``
``[rates]`` bytes_per_unit,         ``[rates]`` bytes_per_unit, on_ground_loss
on_ground_loss
``[rates] timing``                  ``[timing]`` (``plan_s`` > 0; without pairs
                                    ``dwell_s`` = 0); gcs.toml ``[gcs] period_s``
``[rates]`` K, gap_db, margin_db,   gcs.toml ``[channel]``: (19) fitted to the truth's mean
fit_distance_m, interference,       path loss, noise + gap + margin
interference_scale, ``[channel]``
``[rates]`` board, min_level_dbm    gcs.toml ``[gcs]`` board, min_level_dbm
``[rates]`` p_max_dbm (or the       gcs.toml ``[[nodes]]`` p_max, ``[planner]``
board's maximum x radios),          link_p_max_w, interference_headroom
the links
``[rates]`` trust_region_m,         gcs.toml ``[planner]`` trust_region_m, link_range_m
link_range_m, control_snr_db
(the vehicles)                      gcs.toml ``[[nodes]]`` (start or fixed position) and one
                                    ``[[agents]]`` per node (id, sysid, ground link)
``[events]``, ``periods``           gcs.toml ``[events]`` (``events.csv``, the mission start)
``[rates]`` transient               the report only
==================================  =========================================================

The mission start (``mission_start``, Unix time) is the kit's one choice that is not in the
scenario: every agent's period ``k`` starts at ``mission_start + k P`` on its autopilot's
clock, so all files of one mission carry the same value.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import tomli_w

from groundstation.events import write_schedule
from groundstation.runtime import gcs_document
from groundstation.service import GcsConfig
from onboard.agent import AgentConfig
from onboard.config import agent_document
from onboard.signing import passphrase_key
from sitl.connectivity import (
    MISSION_START_S,
    ConnectivitySetup,
    draw_events,
    sim_agent_config,
)
from sitl.rates import RatesSetup, gcs_config, rate_mode
from sitl.scenario import Scenario

#: the kit's signing key file (mode 0600), beside the agent files
KEY_FILE = "swarm.key"
GCS_FILE = "gcs.toml"
#: the field kit's ground links: agent i (the scenario's i-th vehicle) to the station's port
#: GROUND_PORT + i (the example gcs.toml's numbering)
GROUND_PORT = 14650
#: an event is announced this long before its period (vehicle seconds; at most half a period)
EVENT_LEAD_S = 3.0


def is_rates(sc: Scenario) -> bool:
    """A rate scenario (Section V): it has a ``[rates]`` table (``sitl.rates``)."""
    return bool(sc.rates)


@dataclass
class Kit:
    """What :func:`write_kit` wrote."""

    dir: Path
    agents: dict[int, Path]
    configs: dict[int, AgentConfig]
    wiring: list[dict[str, Any]]
    events: Path
    key: Path
    mission_start: float
    period_s: float
    #: rate mode: the ground station's configuration and its clock source (``--clock``)
    gcs: Path | None = None
    gcs_config: GcsConfig | None = None
    gcs_clock: str | None = None


#: The agent backend each vehicle personality is flown with.
BACKEND_OF = {"arducopter": "mavlink", "px4": "mavsdk"}

def kit_configs(sc: Scenario, setup: ConnectivitySetup | RatesSetup, mission_start: float,
                key: bytes | None) -> dict[int, AgentConfig]:
    """Every node's agent configuration, as the fast simulator builds it, for a mission
    whose period 0 starts at ``mission_start`` (Unix time); in rate mode with the rate mode
    ``sitl.rates.run_rates`` gives each agent (its demand to the flows' destination)."""
    ports = sc.radio_ports()
    epoch = mission_start - MISSION_START_S
    if not isinstance(setup, RatesSetup):
        return {v.id: sim_agent_config(sc, v, ports[v.id], epoch, setup, key)
                for v in sc.vehicles}
    return {v.id: sim_agent_config(sc, v, ports[v.id], epoch, setup, key,
                                   rates=rate_mode(sc, setup, v.id))
            for v in sc.vehicles}


def ground_links(sc: Scenario) -> dict[int, tuple[str, str]]:
    """The field kit's ground links, ``(agent's --events, station's conn)`` per node: the
    station listens on one UDP port per agent and each agent sends to it."""
    return {v.id: (f"udpout:GROUND_STATION:{GROUND_PORT + i}",
                   f"udpin:0.0.0.0:{GROUND_PORT + i}") for i, v in enumerate(sc.vehicles)}


def gcs_clock(endpoints: dict[str, Any] | None, rows: list[dict[str, Any]]) -> str | None:
    """The station's clock source under the harness: a serial port no agent uses (a mast's
    SERIAL2, else a robot's SERIAL1; TCP serves one client at a time)."""
    if endpoints is None:
        return None
    used = {r["clock"] for r in rows} | {r["autopilot"] for r in rows}
    vs = endpoints.get("vehicles", [])
    for c in [v.get("serial2") for v in vs if v.get("fixed")] + \
            [v.get("serial1") for v in vs if not v.get("fixed")]:
        if c and c not in used:
            return c
    return None


def gcs_command(kit: Kit, out: Path | None = None) -> list[str]:
    """The ``mavswarm gcs`` arguments of a rate-mode kit."""
    assert kit.gcs is not None
    cmd = ["gcs", "--config", str(kit.gcs), "--no-status"]
    if kit.gcs_clock:
        cmd += ["--clock", kit.gcs_clock]
    if out is not None:
        cmd += ["--out", str(out)]
    return cmd


def _conn(endpoints: dict[str, Any] | None, vid: int, nb: int) -> str:
    """The harness's end of link (vid, nb) for vid, or a placeholder for a vehicle's radio."""
    if endpoints is None:
        return f"RADIO_TO_{nb}:57600"   # the SiK radio's serial device, at SiK's 57600 baud
    for lk in endpoints["links"]:
        if (lk["a"], lk["b"]) == (vid, nb):
            return lk["a_end"]
        if (lk["b"], lk["a"]) == (vid, nb):
            return lk["b_end"]
    raise ValueError(f"the endpoints have no link {vid}-{nb}")


def wiring(sc: Scenario, configs: dict[int, AgentConfig],
           endpoints: dict[str, Any] | None = None,
           events: dict[int, str] | None = None) -> list[dict[str, Any]]:
    """One row per node: autopilot connection, radios in ``--radio`` order, events link, and
    for a fixed node under the harness its clock source (``mavswarm agent --clock``).

    With the harness's ``endpoints`` table the connections are its ports; without, they are
    placeholders for a vehicle's own devices."""
    rows = []
    vehicles = {v["id"]: v for v in (endpoints or {}).get("vehicles", [])}
    for v in sc.vehicles:
        cfg = configs[v.id]
        if v.fixed:
            ap = None
        elif endpoints is not None:
            # a PX4 vehicle's companion link is its UDP offboard port (14540 + i on PX4 SITL)
            ev = vehicles[v.id]
            ap = ev["udp"] if ev.get("personality") == "px4" else ev["tcp"]
        else:
            ap = "AUTOPILOT:921600"   # the companion's serial port to the flight controller
        clock = None
        if v.fixed and endpoints is not None:
            # the harness's mast (the simulated backend has one) or, with real SITL, a
            # neighbour's spare serial port: the fixed node keeps the simulation's time
            own = vehicles.get(v.id, {}).get("serial1")
            nbs = [vehicles.get(nb, {}).get("serial2") for nb in cfg.radios.values()]
            clock = own or next((c for c in nbs if c), None)
        rows.append({
            "id": v.id, "sysid": v.sysid, "fixed": v.fixed, "autopilot": ap, "clock": clock,
            "radios": [{"neighbour": nb, "neighbour_sysid": cfg.neighbour_sysids.get(nb, nb),
                        "link": name, "connection": _conn(endpoints, v.id, nb)}
                       for name, nb in cfg.radios.items()],
            "events": (events or {}).get(v.id, "udpout:GROUND_STATION:14560")})
    return rows


def agent_command(row: dict[str, Any], config: Path, out: Path | None = None) -> list[str]:
    """The ``mavswarm agent`` arguments of one wiring row."""
    cmd = ["agent", "--config", str(config)]
    if row["autopilot"] is not None:
        cmd += ["--autopilot", row["autopilot"]]
    if row.get("clock"):
        cmd += ["--clock", row["clock"]]
    for r in row["radios"]:
        cmd += ["--radio", r["connection"]]
    cmd += ["--events", row["events"]]
    if out is not None:
        cmd += ["--out", str(out)]
    return cmd


def _markdown(rows: list[dict[str, Any]], kit: Path, gcs: list[str] | None = None) -> str:
    lines = ["# Wiring", "",
             "One `mavswarm agent` per node; give its radios in this order.  Without a "
             "harness's endpoints the connections are placeholders: `AUTOPILOT` is the "
             "companion computer's serial device to its flight controller (e.g. "
             "/dev/ttyAMA0), `RADIO_TO_<n>` the SiK radio paired with node n's (e.g. "
             "/dev/serial/by-id/...), `GROUND_STATION` the computer running `mavswarm "
             "events`.", "",
             "| node | sysid | autopilot | radios (in --radio order) | events |",
             "|---|---|---|---|---|"]
    for r in rows:
        radios = "<br>".join(f"{x['connection']} to {x['neighbour']} ({x['link']})"
                             for x in r["radios"])
        ap = r["autopilot"] or "none (fixed node)"
        lines.append(f"| {r['id']} | {r['sysid']} | {ap} | {radios} | {r['events']} |")
    lines += ["", "Commands:", ""]
    if gcs is not None:
        lines += ["    mavswarm " + " ".join(gcs),
                  "", "(the ground station first: in rate mode each agent's events link is "
                  "its ground link, `GROUND_STATION` the station's computer)", ""]
    for r in rows:
        cmd = agent_command(r, kit / f"agent{r['id']}.toml")
        lines.append("    mavswarm " + " ".join(cmd))
    return "\n".join(lines) + "\n"


def write_kit(sc: Scenario, out: Path, mission_start: float, periods: int | None = None,
              setup: ConnectivitySetup | RatesSetup | None = None,
              endpoints: dict[str, Any] | None = None,
              events: dict[int, str] | None = None,
              ground: dict[int, str] | None = None) -> Kit:
    """Write the kit of ``sc`` into ``out`` (see the module docstring).

    ``events``: each agent's ``--events`` connection; in rate mode (a ``[rates]`` scenario, or
    a :class:`sitl.rates.RatesSetup`) ``ground``: the station's connection to each agent
    (default for both: :func:`ground_links`, the field's)."""
    if setup is None:
        setup = RatesSetup.from_scenario(sc, periods) if is_rates(sc) else \
            ConnectivitySetup.from_scenario(sc, periods)
    rates = isinstance(setup, RatesSetup)
    periods = periods or setup.periods
    if rates:
        field_links = ground_links(sc)
        events = events or {vid: a for vid, (a, _) in field_links.items()}
        ground = ground or {vid: g for vid, (_, g) in field_links.items()}
    out.mkdir(parents=True, exist_ok=True)
    key_bytes = passphrase_key(f"mavswarm-sim-{sc.seed}")   # the fast simulator's key
    key = out / KEY_FILE
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    configs = kit_configs(sc, setup, mission_start, key_bytes)
    paths = {}
    for vid, cfg in configs.items():
        # PX4 is flown through MAVSDK (offboard), ArduPilot through pymavlink (GUIDED)
        doc = agent_document(cfg, backend=BACKEND_OF[sc.personality], key_file=KEY_FILE)
        paths[vid] = out / f"agent{vid}.toml"
        header = (f"# agent {vid} of scenario {sc.name!r} (mavswarm configs; "
                  f"period {setup.timing.period_s:g} s)\n")
        paths[vid].write_text(header + tomli_w.dumps(doc))
    rows = wiring(sc, configs, endpoints, events)
    ev = out / "events.csv"
    write_schedule(ev, draw_events(sc, periods, sc.seed))
    kit = Kit(out, paths, configs, rows, ev, key, mission_start, setup.timing.period_s)
    if rates:
        assert isinstance(setup, RatesSetup) and ground is not None
        kit.gcs_config = gcs_config(sc, setup, key_bytes)
        kit.gcs = out / GCS_FILE
        kit.gcs_clock = gcs_clock(endpoints, rows)
        period = setup.timing.period_s
        # the station announces the events on the ground links (an agent has one events
        # port, and in rate mode it is the station's), on the swarm's clock
        doc = gcs_document(kit.gcs_config, {f"agent{vid}": c for vid, c in ground.items()},
                           key_file=KEY_FILE,
                           events={"schedule": ev.name, "mission_start_unix": mission_start,
                                   "lead_s": min(EVENT_LEAD_S, 0.5 * period),
                                   "periods": periods})
        kit.gcs.write_text(f"# the ground station of scenario {sc.name!r} (mavswarm configs; "
                           f"mavswarm gcs --config {GCS_FILE})\n" + tomli_w.dumps(doc))
        for r in rows:
            r["ground"] = ground[r["id"]]
    (out / "wiring.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "wiring.md").write_text(_markdown(rows, out, gcs_command(kit) if rates else None))
    return kit


def mission_setup(sc: Scenario, periods: int | None = None, **timing: float
                  ) -> ConnectivitySetup:
    """The scenario's setup, with ``timing`` fields replaced (short test missions)."""
    st = ConnectivitySetup.from_scenario(sc, periods)
    return replace(st, timing=replace(st.timing, **timing)) if timing else st
