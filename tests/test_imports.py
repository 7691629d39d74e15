"""The import rule of the four packages, checked on every module's imports (top-level and inside
functions, read from the source, not run).

* ``radio_sim`` and ``onboard`` import none of the others: field code never depends on the
  simulation, and the radio model stands alone.
* ``groundstation`` imports only ``onboard``'s wire-level modules: the protocol, the MAVLink
  port, signing and its key files, tlogs, geodesy, the autopilot clock it follows, the config
  reader, the run files' writers and the SiK boards' power table.
* ``sitl`` may import all four.
* No module imports itself back through others: no cycle anywhere.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

from tests.conftest import REPO

PACKAGES = ("onboard", "groundstation", "sitl", "radio_sim")
ALLOWED = {"radio_sim": set(), "onboard": set(), "groundstation": {"onboard"},
           "sitl": set(PACKAGES)}
#: onboard's modules the ground station may use
WIRE_LEVEL = {"onboard.protocol", "onboard.mavio", "onboard.signing", "onboard.keyfile",
              "onboard.tlog", "onboard.geo", "onboard.clock", "onboard.config", "onboard.files",
              "onboard.sik_boards"}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            parts = f.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Our modules ``name`` imports (a package's ``from pkg import mod`` counts as ``pkg.mod``)."""
    out: set[str] = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[:len(base) - node.level + (1 if is_pkg else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n in mods and n != name}
        out |= {n.split(".")[0] for n in names if n.split(".")[0] in PACKAGES
                and n.split(".")[0] != name.split(".")[0]}
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, mods) for name, path in mods.items()}


def test_the_packages_import_as_the_rule_says():
    bad = []
    for name, deps in _graph().items():
        pkg = name.split(".")[0]
        for d in deps:
            dpkg = d.split(".")[0]
            if dpkg == pkg:
                continue
            if dpkg not in ALLOWED[pkg]:
                bad.append(f"{name} imports {d}")
            elif pkg == "groundstation" and "." in d and d not in WIRE_LEVEL:
                bad.append(f"{name} imports {d}, not one of onboard's wire-level modules")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycle():
    g = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:   # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in g:
                continue   # a package name (the rule's test reads those)
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert not cycles, cycles


def test_the_walk_sees_imports_inside_functions():
    deps = defaultdict(set, _graph())
    # sitl.harness starts the real SITL backends only when asked, from inside a function
    assert "sitl.ardupilot" in deps["sitl.harness"] and "sitl.px4" in deps["sitl.harness"]
    assert "sitl.harness_node" in deps["sitl.ardupilot"]
