"""The ground station's live view: pure functions of its status dict.

With a terminal (or ``--status``) ``mavswarm gcs`` shows a ``rich`` live view of the agents,
flows and the last projection (:func:`render_status`, of
:meth:`groundstation.runtime.GcsRuntime.status` or its ``status.json`` as read back); with
``--no-status`` one line per projection goes to stdout instead (:func:`projection_line`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from onboard.protocol import AGENT_STATES

#: The agent's top-level states, the index being HEARTBEAT.custom_mode.
STATE_NAMES = AGENT_STATES


def state_name(custom_mode: int | None) -> str | None:
    """The agent state a HEARTBEAT's ``custom_mode`` names (None if unknown)."""
    if custom_mode is None or not 0 <= custom_mode < len(STATE_NAMES):
        return None
    return STATE_NAMES[custom_mode]


def _mav_result(result: int) -> str:
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_").lower() if entry else str(result)


def _xy(e: Any, n: Any) -> str:
    return "-" if e is None or n is None else f"{e:.1f}, {n:.1f}"


def _num(v: Any, fmt: str = ".3f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def _dash(v: Any) -> Any:
    return "-" if v is None else v


def _yes(v: Any) -> Text:
    return Text("-") if v is None else Text("yes", "green") if v else Text("NO", "bold red")


def projection_line(rec: Mapping[str, Any]) -> str:
    """The log line of one projection record (``--no-status``)."""
    flows = "; ".join(f"flow to {f['dest']}: {f['planned_in']:.3g} of {f['demand']:.3g}"
                      for f in rec["flows"])
    ok = "feasible" if rec["feasible"] and rec["snapped_feasible"] else \
        f"INFEASIBLE (planner {rec['feasible']}, snapped {rec['snapped_feasible']})"
    return (f"period {rec['period']}: {ok}, reported {rec['agents_reported']}, lost "
            f"{rec['agents_lost']}, solve {rec['solve_s']:.3f} s, {rec['iterations']} "
            f"iterations; {flows}")


def render_status(st: Mapping[str, Any]) -> RenderableType:
    """The live view of a status dict (:meth:`GcsRuntime.status`, or its JSON as read back)."""
    now = st.get("t")
    agents = Table(title="agents", title_justify="left")
    for col in ("id", "sys", "link", "state", "x E,N (m)", "x_hat E,N (m)", "k", "ack"):
        agents.add_column(col, no_wrap=True)
    for key, a in sorted(st.get("agents", {}).items(), key=lambda kv: int(kv[0])):
        hb = a.get("last_heartbeat_t")
        if a.get("alive"):
            link = Text(f"alive ({now - hb:.1f} s)" if now is not None and hb is not None
                        else "alive", "green")
        elif hb is None:
            link = Text("never heard", "dim")
        else:
            link = Text(f"LOST ({now - hb:.0f} s)" if now is not None else "LOST", "bold red")
        mode = a.get("custom_mode")
        name = a.get("state") or state_name(mode)
        state = "-" if mode is None else f"{mode} {name}" if name else str(mode)
        x = a.get("xhat") or {}
        ack = a.get("ack")
        ack_s = "-" if not ack else f"k={ack['period']} {_mav_result(int(ack['result']))}"
        agents.add_row(Text(f"{key}{' (fixed)' if a.get('fixed') else ''}"),
                       Text(str(a.get("sysid", "-"))), link, Text(state),
                       Text(_xy(x.get("east"), x.get("north"))),
                       Text(_xy(x.get("east_hat"), x.get("north_hat"))),
                       Text(str(x.get("period", "-"))), Text(ack_s))

    plan = st.get("plan")
    proj = st.get("projection") or {}
    last = Table(title="last projection", title_justify="left")
    for col in ("k", "feasible", "snapped", "solve", "iter", "reported", "lost", "ack lat.",
                "in force"):
        last.add_column(col, no_wrap=True)
    if plan is None and not proj:
        last.add_row(Text("none yet", "dim"), *(Text("-") for _ in range(8)))
    else:
        src = {**(plan or {}), **proj}
        last.add_row(Text(str(src.get("period"))), _yes(src.get("feasible")),
                     _yes(src.get("snapped_feasible")), Text(_num(src.get("solve_s"),
                                                                  unit=" s")),
                     Text(str(src.get("iterations", "-"))),
                     Text(str(src.get("agents_reported", "-"))),
                     Text(str(src.get("agents_lost", "-"))),
                     Text(_num(src.get("ack_latency_s"), unit=" s")),
                     Text(str(_dash(st.get("in_force_period")))))

    flows = Table(title="flows", title_justify="left")
    for col in ("to", "demanded", "planned"):
        flows.add_column(col)
    for f in (plan or {}).get("flows", []):
        short = f["planned_in"] < f["demand"] * (1 - 1e-6)
        flows.add_row(Text(str(f["dest"])), Text(f"{f['demand']:.3g}"),
                      Text(f"{f['planned_in']:.3g}", "red" if short else "green"))

    parts: list[RenderableType] = [agents, last, flows]
    ports = st.get("ports") or {}
    if ports:
        pt = Table(title="ports", title_justify="left")
        for col in ("port", "conn", "open", "in (B)", "out (B)", "errors"):
            pt.add_column(col)
        for name, p in ports.items():
            pt.add_row(Text(name), Text(p["conn"]), _yes(p["open"]), Text(str(p["bytes_in"])),
                       Text(str(p["bytes_out"])),
                       Text(str(p["errors"]), "red" if p["errors"] else ""))
        parts.append(pt)
    resumed = st.get("resumed") or {}
    if resumed.get("period") is not None:
        parts.append(Text(f"resumed from period {resumed['period']} (plan of period "
                          f"{_dash(resumed.get('in_force_period'))} in force)", "dim"))
    events = st.get("events") or []
    if events:
        parts.append(Text("\n".join(f"{e['t']:9.1f} s  {e['kind']}: {e['detail']}"
                                    for e in events), "dim"))
    return Group(*parts)
