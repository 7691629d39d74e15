"""The sans-IO rule, checked on the sources (read, not run).

The cores -- the agent, the ground station's planner loop, the SiK radio model and the
simulated vehicle -- take bytes, messages and time as arguments and return what to send and
what to record.  The runtimes (UDP/serial sockets in real time, the fast simulator's virtual
clock, MAVSDK's asyncio driver) own sockets, files and clocks.  So:

* a core module imports no socket, asyncio, thread, process, clock (``time``) or file module
  and calls no ``open()``;
* nor does any module of ours that a core imports, however indirectly, except that ``time``
  may be used below a core to measure its own compute time (the planner reports how long a
  solve took): that is a measurement, not a clock the core runs on.
"""

from __future__ import annotations

import ast

from tests.test_imports import _graph, _modules

#: the cores, each with the modules of its own that make it up
CORES = ("onboard.agent", "groundstation.service", "radio_sim.sik", "sitl.vehicle",
         "sitl.vehicle_px4")
#: what the runtimes own
IO_MODULES = {"socket", "asyncio", "selectors", "subprocess", "threading", "multiprocessing",
              "os", "io", "pathlib", "shutil", "tempfile", "mmap"}
CLOCK_MODULES = {"time"}


def _direct(path) -> set[str]:
    """The standard modules a source imports that touch the outside, and ``open()``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            out.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) \
                and node.func.id == "open":
            out.add("open()")
    return out & (IO_MODULES | CLOCK_MODULES | {"open()"})


def _closure(root: str, graph: dict[str, set[str]]) -> set[str]:
    seen, todo = set(), [root]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += graph.get(m, ())
    return seen


def test_the_cores_do_no_io_and_read_no_clock():
    mods, graph = _modules(), _graph()
    bad = []
    for core in CORES:
        for m in sorted(_closure(core, graph)):
            if m not in mods:
                continue   # a package: its modules are listed on their own
            found = _direct(mods[m])
            if m != core:
                found -= CLOCK_MODULES
            if found:
                via = "" if m == core else f" (imported by {core})"
                bad.append(f"{m}{via}: {', '.join(sorted(found))}")
    assert not bad, "\n".join(bad)


def test_the_check_sees_what_it_must():
    """The checker finds each kind of I/O it is there to find (so a pass means something)."""
    import textwrap
    from pathlib import Path
    from tempfile import TemporaryDirectory

    with TemporaryDirectory() as d:
        p = Path(d) / "m.py"
        p.write_text(textwrap.dedent("""
            import os.path
            from asyncio import sleep
            import time
            def f():
                import socket
                return open("x")
        """))
        assert _direct(p) == {"os", "asyncio", "time", "socket", "open()"}
        p.write_text("import math\nfrom dataclasses import dataclass\nx = reopen = 1\n")
        assert _direct(p) == set()
