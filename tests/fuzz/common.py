"""Hostile-input fuzzing of the agent, the ground station and the simulated vehicle: what every
rig shares (the run, its report and checks).

Three targets, each behind a *rig* that owns the object under test and the valid traffic around
it, each also run with MAVLink 2 signing on where the target signs (``*_signed``): ``agent``
(``agent_signed``, ``agent_all``; :mod:`tests.fuzz.agent_rig`), ``vehicle`` (``vehicle_signed``;
:mod:`tests.fuzz.vehicle_rig`) and ``gcs`` (``gcs_signed``; :mod:`tests.fuzz.gcs_rig`), built by
name in :mod:`tests.fuzz.targets`.

Hostile inputs (:class:`tests.fuzz.frames.Hostile`): random bytes; valid MAVLink 2 and 1 frames
truncated, bit-flipped, with a wrong CRC, with a length byte that lies or an oversize payload (CRC
recomputed, so only the length is wrong), with random incompat flags or a garbage signature,
with an unknown message id, with random field bytes under a correct CRC; valid frames split
across reads; and valid frames with absurd values (extreme and out-of-range lat/lon, NaN and
inf where a field is a float, ``RADIO_STATUS`` 255 storms and 0/0, setpoints 10 km or
10,000 km away or NaN, our TUNNEL payloads with NaN, negative or huge numbers, unknown types
and wrong lengths, commands with NaN/inf parameters).  ``GLOBAL_POSITION_INT`` carries int32
degrees*1e7 and millimetres, so NaN cannot travel in it: a C autopilot casting NaN to int32
sends INT32_MIN, which the generators send instead, with the other int32 extremes.

:func:`run` feeds ``n`` inputs, one per step of valid traffic, and after every batch checks:

* no exception escaped (each is kept with the input that raised it, for a reproducer);
* memory: every buffer, queue, dict and log list the rig names in ``sizes()`` is compared with
  its cap in ``caps()``; optionally ``tracemalloc`` measures the growth after warm-up;
* valid traffic still flows: ``probe()`` sends fresh valid frames until one is reflected in the
  target's state (a heartbeat's time, a position, a radio report, an event, a command's
  ``COMMAND_ACK``, a projection and its ``PLAN`` s at every agent); it fails after
  ``PROBE_LIMIT`` frames, and the report keeps the most one probe needed;
* invalid input is counted (the targets' own counters, in ``rejected()``) and logged (warnings
  from the project's loggers, counted by :class:`LogCounter` while the run lasts).

``run(..., hostile=False)`` runs the same rig, seed, steps and probes without hostile input:
the baseline a rig's :meth:`~tests.fuzz.agent_rig.AgentRig.checks` compares the fuzzed run's
health with.
:func:`checks` gives every figure that must hold beside its bound (:class:`Check`), for the
tests and ``bench/fuzz.py`` alike.

Everything is seeded: the same seed gives the same inputs and the same report (but wall time).
"""

from __future__ import annotations

import logging
import operator
import time
import traceback
import tracemalloc
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

from onboard.geo import Geodetic
from onboard.mavio import MavPort
from tests.fuzz.frames import Hostile

#: Longest MAVLink frame: 10 header + 255 payload + 2 CRC + 13 signature bytes.
MAX_FRAME = 280
#: Valid frames a probe may send before the target must have reflected one.
PROBE_LIMIT = 64
#: Loggers whose warnings count as "invalid input logged".
PROJECT_LOGGERS = ("onboard", "sitl", "groundstation", "radio_sim")
#: Home of the rigs' vehicles and origin of their shared frame (ArduPilot SITL's CMAC).
HOME = Geodetic(-35.363262, 149.165237, 584.0)
EPOCH = 1_765_000_000.0


def frames_taken(port: Any) -> int:
    """Frames a MavPort has taken: decoded, or delimited as ones it does not read."""
    return port.received + port.ignored + port.twins_dropped


# ---------------------------------------------------------------------------------------------
# Logging and reports
class LogCounter(logging.Handler):
    """Counts WARNING-and-above records per logger name, and prints nothing."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.counts: Counter[str] = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        """Count one record."""
        self.counts[record.name] += 1

    def install(self) -> Callable[[], None]:
        """Capture the project's loggers (not propagated while the run lasts); returns undo."""
        saved = []
        for name in PROJECT_LOGGERS:
            lg = logging.getLogger(name)
            saved.append((lg, lg.propagate))
            lg.addHandler(self)
            lg.propagate = False

        def undo() -> None:
            for lg, prop in saved:
                lg.removeHandler(self)
                lg.propagate = prop
        return undo


@dataclass
class Failure:
    """An exception that escaped a target, with the input that raised it."""

    kind: str
    port: str
    error: str
    data_hex: str
    where: str = ""


@dataclass
class Report:
    """What one fuzz run fed and found."""

    target: str
    seed: int
    inputs: int = 0      # hostile inputs fed (0 in a run without them)
    steps: int = 0       # steps of valid traffic after the warm-up, one per input
    batch: int = 0       # steps between checks (each with a probe)
    kinds: dict[str, int] = field(default_factory=dict)
    exceptions: int = 0
    failures: list[Failure] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    rejected_total: int = 0
    logged_warnings: int = 0
    probes: int = 0
    probe_failures: int = 0
    max_probe_frames: int = 0
    max_sizes: dict[str, int] = field(default_factory=dict)
    caps: dict[str, int] = field(default_factory=dict)
    over_cap: dict[str, int] = field(default_factory=dict)
    health: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    rss_growth_bytes: int | None = None
    memory_growth_bytes: int | None = None
    memory_peak_growth_bytes: int | None = None

    @property
    def ok(self) -> bool:
        """No exception, every probe answered, every size under its cap."""
        return not self.exceptions and not self.probe_failures and not self.over_cap

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        d = asdict(self)
        d["failures"] = d["failures"][:5]
        d["ok"] = self.ok
        d["inputs_per_s"] = self.inputs / self.seconds if self.seconds > 0 else None
        return d


#: Valid frames lost to framing.  Nothing valid is lost to noise, with one exception no MAVLink
#: parser escapes (ArduPilot's, pymavlink's): the CRC is 16 bits, so a false start in noise
#: passes it about once in 65,536 candidates, and the false frame swallows what it spans,
#: valid frames included.  Measured over 100,000 inputs (agents and vehicles, signed and not;
#: the stations over 20,000): one probe of 100 needed a second frame (the signed vehicle's),
#: no valid frame of the rigs' own traffic was lost.  So a probe may need one frame more, and
#: one valid frame per 10,000 inputs (and one) may be lost; the framing before the one Framer
#: lost 27% of the agent's (signed or not) and its probes needed 6-12 frames, over 3000 inputs.
PROBE_FRAMES = 2
LOST_PER_INPUTS = 10_000


def lost_bound(inputs: int) -> int:
    """Valid frames a run of ``inputs`` hostile inputs may lose (:data:`LOST_PER_INPUTS`)."""
    return 1 + inputs // LOST_PER_INPUTS


#: The comparisons a :class:`Check` makes.
_OPS: dict[str, Callable[[Any, Any], bool]] = {">=": operator.ge, "<=": operator.le,
                                               "==": operator.eq}


@dataclass(frozen=True)
class Check:
    """One figure of a run beside its bound: ``value op bound`` must hold."""

    value: Any
    op: str
    bound: Any

    @property
    def ok(self) -> bool:
        """The figure is within its bound."""
        return self.value is not None and bool(_OPS[self.op](self.value, self.bound))

    def as_dict(self) -> dict[str, Any]:
        """``{"value", "bound", "op", "ok"}``."""
        return {"value": self.value, "bound": self.bound, "op": self.op, "ok": self.ok}


#: Growth of the resident size over a run after warm-up (``Report.rss_growth_bytes``), and of
#: Python's traced memory (``memory_growth_bytes``), allowed: see :func:`checks`.  What grows
#: at all is bounded (caps) or one record per period; measured, the most was the station's
#: (compiled planners for new node sets, its records): 4.6 MB resident over 20,000 inputs,
#: 2.9 MB traced over 10,000 (the agent: 12 kB resident over 100,000, 0.2 MB traced over
#: 10,000).  The bounds are about three times the station's growth extrapolated to the bench's
#: 100,000 and 10,000 inputs, and a leak of 1 kB per input exceeds them.
RSS_GROWTH_BOUND = 64 * 2**20
TRACED_GROWTH_BOUND = 8 * 2**20


def checks(rig: Rig, rep: Report, baseline: Report | None = None,
           traced: Report | None = None) -> dict[str, Check]:
    """Every figure of ``rep`` (a run of ``rig``) that must hold, beside its bound.

    For every target: no exception, every probe answered within ``rig.PROBE_FRAMES`` valid
    frames, every size under its cap, memory growth under :data:`RSS_GROWTH_BOUND` (when
    measured) and, for a ``traced`` run of the same rig, :data:`TRACED_GROWTH_BOUND`; then the
    rig's own health figures (``rig.checks``), against ``baseline`` (the same rig and seed
    run with ``hostile=False``) where the rig needs one.
    """
    out = {"exceptions": Check(rep.exceptions, "==", 0),
           "probes": Check(rep.probes, "==", -(-rep.steps // max(rep.batch, 1))),
           "probe_failures": Check(rep.probe_failures, "==", 0),
           "max_probe_frames": Check(rep.max_probe_frames, "<=", rig.PROBE_FRAMES),
           "sizes_over_cap": Check(len(rep.over_cap), "==", 0)}
    if rep.rss_growth_bytes is not None:
        out["rss_growth_bytes"] = Check(rep.rss_growth_bytes, "<=", RSS_GROWTH_BOUND)
    if traced is not None:
        out["traced.exceptions"] = Check(traced.exceptions, "==", 0)
        out["traced.memory_growth_bytes"] = Check(traced.memory_growth_bytes, "<=",
                                                  TRACED_GROWTH_BOUND)
    out.update(rig.checks(rep, baseline))
    return out


def failed(cs: dict[str, Check]) -> dict[str, dict[str, Any]]:
    """The checks that do not hold (for an assertion's message)."""
    return {k: c.as_dict() for k, c in cs.items() if not c.ok}


@dataclass
class Input:
    """One hostile input: its kind, where it goes, and what (byte chunks, or a document)."""

    kind: str
    port: str
    chunks: list[Any]


class ProbeError(AssertionError):
    """Valid traffic was not reflected within :data:`PROBE_LIMIT` frames."""


class Rig(Protocol):
    """A target with its valid traffic (see the module docstring)."""

    name: str
    #: Most valid frames one probe may need (:func:`checks`).
    PROBE_FRAMES: ClassVar[int]
    #: :meth:`checks` compares with a run of the same rig and seed without hostile input.
    NEEDS_BASELINE: ClassVar[bool]

    def next_input(self, h: Hostile) -> Input:
        """The next hostile input."""

    def feed(self, inp: Input) -> None:
        """Hand the input to the target."""

    def tick(self) -> None:
        """One step of valid traffic (and of time)."""

    def probe(self) -> int:
        """Valid frames needed until one was reflected; raises :class:`ProbeError`."""

    def rejected(self) -> dict[str, int]:
        """The target's counters of rejected input."""

    def sizes(self) -> dict[str, int]:
        """Current lengths of everything that could grow."""

    def caps(self) -> dict[str, int]:
        """Upper bounds for :meth:`sizes`."""

    def health(self) -> dict[str, Any]:
        """A few numbers that show the target still works (periods run, vehicle answers)."""

    def checks(self, rep: Report, baseline: Report | None) -> dict[str, Check]:
        """The health figures of ``rep`` (a run of this rig) that must hold."""


def run(rig: Rig, n: int, seed: int = 0, batch: int = 1000, warmup_ticks: int = 0,
        trace_memory: bool = False, keep_failures: int = 20, hostile: bool = True) -> Report:
    """Feed ``n`` hostile inputs into ``rig``, checking after every ``batch`` (module docstring).

    ``hostile=False``: the same ``n`` steps of valid traffic and the same probes, without the
    inputs: what the rig does unfuzzed (the baseline of :func:`checks`).
    """
    h = Hostile(seed)
    idle = Input("none", "", [])
    rep = Report(rig.name, seed, batch=batch)
    counter = LogCounter()
    undo = counter.install()
    kinds: Counter[str] = Counter()
    try:
        for _ in range(warmup_ticks):
            rig.tick()
        mem0 = None
        if trace_memory:
            tracemalloc.start()
            mem0 = tracemalloc.get_traced_memory()[0]
        rss0 = rss_peak = _rss()
        t0 = time.perf_counter()
        for i in range(n):
            inp = rig.next_input(h) if hostile else idle
            kinds[inp.kind] += hostile
            stages = (lambda inp=inp: rig.feed(inp), rig.tick) if hostile else (rig.tick,)
            for stage in stages:
                try:
                    stage()
                except Exception as e:   # the whole point: keep going and keep the input
                    rep.exceptions += 1
                    if len(rep.failures) < keep_failures:
                        rep.failures.append(_failure(inp, e))
            if (i + 1) % batch == 0 or i + 1 == n:
                _check(rig, rep)
                rss_peak = max(rss_peak, _rss()) if rss0 is not None else None
        rep.seconds = time.perf_counter() - t0
        if rss0 is not None:
            rep.rss_growth_bytes = rss_peak - rss0
        rep.inputs, rep.steps = (n if hostile else 0), n
        if trace_memory and mem0 is not None:
            cur, peak = tracemalloc.get_traced_memory()
            rep.memory_growth_bytes = cur - mem0
            rep.memory_peak_growth_bytes = peak - mem0
    finally:
        if trace_memory and tracemalloc.is_tracing():
            tracemalloc.stop()
        undo()
    rep.kinds = {k: v for k, v in sorted(kinds.items()) if v}
    rep.rejected = rig.rejected()
    rep.rejected_total = sum(rep.rejected.values())
    rep.logged_warnings = sum(counter.counts.values())
    rep.caps = rig.caps()
    rep.health = rig.health()
    return rep


def _rss() -> int | None:
    """Resident set size of this process in bytes (Linux), None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _failure(inp: Input, e: BaseException) -> Failure:
    data = b"".join(c for c in inp.chunks if isinstance(c, bytes | bytearray))
    text = data.hex() if data else repr(inp.chunks)[:2000]
    return Failure(inp.kind, inp.port, f"{type(e).__name__}: {e}", text, where(e))


def where(e: BaseException) -> str:
    """Innermost frame of the project's own code in the traceback."""
    here, root = Path(__file__).resolve().parent, str(Path(__file__).resolve().parents[2])
    last = ""
    for fs in traceback.extract_tb(e.__traceback__):
        # (the virtualenv may live inside the repository: its packages are not ours; nor is
        # the fuzzing's own code, nor the scripts that run it)
        if fs.filename.startswith(root) and not fs.filename.startswith(str(here)) \
                and not fs.filename.endswith("fuzz.py") and "site-packages" not in fs.filename:
            last = f"{Path(fs.filename).relative_to(root)}:{fs.lineno} {fs.name}"
    return last


def _check(rig: Rig, rep: Report) -> None:
    for k, v in rig.sizes().items():
        rep.max_sizes[k] = max(rep.max_sizes.get(k, 0), v)
    for k, cap in rig.caps().items():
        if rep.max_sizes.get(k, 0) > cap:
            rep.over_cap[k] = rep.max_sizes[k]
    rep.probes += 1
    try:
        rep.max_probe_frames = max(rep.max_probe_frames, rig.probe())
    except ProbeError as e:
        rep.probe_failures += 1
        if len(rep.failures) < 20:
            rep.failures.append(Failure("probe", "", str(e), ""))
    except Exception as e:
        rep.exceptions += 1
        rep.probe_failures += 1
        if len(rep.failures) < 20:
            rep.failures.append(Failure("probe", "", f"{type(e).__name__}: {e}", ""))


def parser_len(port: Any) -> int:
    """Bytes a port's framer holds (a MavPort, a GcsLink or a vehicle port): at most the start
    of one frame."""
    return int(getattr(port, "port", port).framer.pending)


def port_view(port: MavPort) -> dict[str, int]:
    """What the rigs read of a MavPort (an agent's port, a station link's): the bytes queued to
    send (``out_bytes``, drained by every ``outgoing()``) and the signed streams it trusts
    (``good_streams``)."""
    sizes = port.sizes()
    return {"out_bytes": sizes["out_bytes"], "good_streams": sizes["good_streams"]}


def parse_all(rx: Any, data: bytes) -> list[Any]:
    return rx.parse_buffer(data) or []
