"""The field kit of a scenario (``mavswarm configs``): what every process of a mission needs.

From one scenario file: one ``agent<id>.toml`` per node, the swarm's signing key, the events
of the scenario's seeded draw (``events.csv``, the fast simulator's for the same seed) and a
wiring table (``wiring.json``, ``wiring.md``): which autopilot port, which radio port for
which neighbour, in the order the agent's ``--radio`` options must be given, which events
link.  ``mavswarm mission`` writes the same kit into its run directory and starts the
processes from it; on vehicles the table says which cable goes where.

The agents' configurations are the fast simulator's (``sitl.connectivity.sim_agent_config``),
written out by ``onboard.config.agent_document``, so a scenario flies with the same
constants in both; a test reads every file back and compares.  Where each scenario key goes:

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
from onboard.agent import AgentConfig
from onboard.config import agent_document
from onboard.signing import passphrase_key
from sitl.connectivity import (
    MISSION_START_S,
    ConnectivitySetup,
    draw_events,
    sim_agent_config,
)
from sitl.scenario import Scenario

#: the kit's signing key file (mode 0600), beside the agent files
KEY_FILE = "swarm.key"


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


def kit_configs(sc: Scenario, setup: ConnectivitySetup, mission_start: float,
                key: bytes | None) -> dict[int, AgentConfig]:
    """Every node's agent configuration, as the fast simulator builds it, for a mission
    whose period 0 starts at ``mission_start`` (Unix time)."""
    ports = sc.radio_ports()
    return {v.id: sim_agent_config(sc, v, ports[v.id], mission_start - MISSION_START_S, setup,
                                   key) for v in sc.vehicles}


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
            ap = vehicles[v.id]["tcp"]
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


def _markdown(rows: list[dict[str, Any]], kit: Path) -> str:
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
    for r in rows:
        cmd = agent_command(r, kit / f"agent{r['id']}.toml")
        lines.append("    mavswarm " + " ".join(cmd))
    return "\n".join(lines) + "\n"


def write_kit(sc: Scenario, out: Path, mission_start: float, periods: int | None = None,
              setup: ConnectivitySetup | None = None, endpoints: dict[str, Any] | None = None,
              events: dict[int, str] | None = None) -> Kit:
    """Write the kit of ``sc`` into ``out`` (see the module docstring)."""
    setup = setup or ConnectivitySetup.from_scenario(sc, periods)
    periods = periods or setup.periods
    out.mkdir(parents=True, exist_ok=True)
    key_bytes = passphrase_key(f"mavswarm-sim-{sc.seed}")   # the fast simulator's key
    key = out / KEY_FILE
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key_bytes)
    configs = kit_configs(sc, setup, mission_start, key_bytes)
    paths = {}
    for vid, cfg in configs.items():
        doc = agent_document(cfg, key_file=KEY_FILE)
        paths[vid] = out / f"agent{vid}.toml"
        header = (f"# agent {vid} of scenario {sc.name!r} (mavswarm configs; "
                  f"period {setup.timing.period_s:g} s)\n")
        paths[vid].write_text(header + tomli_w.dumps(doc))
    rows = wiring(sc, configs, endpoints, events)
    (out / "wiring.json").write_text(json.dumps(rows, indent=1) + "\n")
    (out / "wiring.md").write_text(_markdown(rows, out))
    ev = out / "events.csv"
    write_schedule(ev, draw_events(sc, periods, sc.seed))
    return Kit(out, paths, configs, rows, ev, key, mission_start, setup.timing.period_s)


def mission_setup(sc: Scenario, periods: int | None = None, **timing: float
                  ) -> ConnectivitySetup:
    """The scenario's setup, with ``timing`` fields replaced (short test missions)."""
    st = ConnectivitySetup.from_scenario(sc, periods)
    return replace(st, timing=replace(st.timing, **timing)) if timing else st
