"""The ground station in real time: ``mavswarm gcs --config FILE``, one process.

A single-threaded ``select`` loop moves raw bytes between pymavlink connections (one per
agent, plus an optional forward port; :mod:`groundstation.endpoint`) and the sans-IO
:class:`groundstation.service.GroundStation`: whatever a port reads goes to
``GroundStation.deliver(port, data, now)`` at once, ``GroundStation.run(now)`` is called after
every wake-up and its output written to the ports; the loop sleeps until
``GroundStation.deadline()``, at most :data:`MAX_SLEEP_S`.  ``now`` is ``time.monotonic()``;
``epoch_s = time.time() - time.monotonic()`` taken at start is the core's clock base (signing
timestamps).

With ``--clock CONN`` ``now`` is the swarm's clock instead, as a fixed agent's is
(``onboard.runtime``): the station listens to that MAVLink system's ``SYSTEM_TIME`` (asking
for it, never commanding) and follows its boot time at its rate (``onboard.clock.
FollowClock``), so ``wait_s``, ``retry_s`` and ``heartbeat_timeout_s`` are seconds of the
vehicles' clock, SITL's ``--speedup`` included.  Tlogs and ``t_unix`` stay in host Unix time.

With an ``[events]`` table the station is also the event source (``groundstation.events.
EventSource``): each period's ``Z^k`` from the schedule file is announced ``lead_s`` before
``mission_start_unix + k period_s`` on the swarm's Unix time (the clock source's
``SYSTEM_TIME``; without ``--clock`` this computer's) to every agent port, signed like the
rest; rate-mode agents take their events from their ground link.

The configuration file is read and checked before a port opens
(:func:`groundstation.gcs_file.load_gcs_config`; a bad file makes ``mavswarm gcs`` exit 2).
A port that fails (an ``OSError`` from a socket or a serial device, a TCP peer closing) is
logged, closed and reopened every :data:`REOPEN_S`; the loop never stops for it.

Run directory (``--out``):

===================== =========================================================================
``gcs.json``          configuration source, process id, every port's connection and local
                      address (written once the ports are open)
``plan-<k>.json``     every snapped plan (:mod:`groundstation.plan_io` schema), the core's
``gcs-metrics.json``  one record per projection (:data:`groundstation.projection.RECORD_KEYS`)
``gcs-<port>.tlog``   each agent port's frames both ways (Unix time stamps)
``status.json``       :meth:`GcsRuntime.status`: the core's status plus the last projection's
                      solve time and iterations, the ports and the latest events
``events.json``       agents heard, lost and back, infeasible projections, port failures
``announced.json``    with ``[events]``: each event and the Unix times its copies went out
===================== =========================================================================

Outputs are rewritten atomically and tlogs flushed every :data:`OUTPUT_S`, so a killed process
leaves them readable; SIGINT/SIGTERM (or ``--duration``) stop the loop, flush and close
everything, exit status 0.

A station started on the run directory of an earlier one (killed, crashed or stopped) goes on
from it: the earlier events and projection records stay in front of the new ones (an
unreadable ``events.json`` or ``gcs-metrics.json`` is moved aside as
``<name>.unreadable-<n>``, never overwritten), tlogs are appended to (an incomplete last
record cut off first), and :meth:`groundstation.station_files.StationFiles.resume` restores
the plan in force, the agents' planned positions and the period clock; the event ``resumed``
and ``status.json``'s ``resumed`` say from which period.

The live view (or, with ``--no-status``, one line per projection) is
:mod:`groundstation.status_view`'s.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import signal
import sys
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.clock import ClockSource, FollowClock
from onboard.config import ConfigError
from onboard.files import write_json_atomic
from onboard.mavio import MavPort

from .endpoint import Endpoint, parse_conn
from .events import EventSource
from .gcs_file import (
    FORWARD,
    GCS_KEYS,
    EventsPlan,
    GcsFile,
    gcs_document,
    load_gcs_config,
    parse_gcs_config,
    read_key_file,
)
from .station_files import METRICS_FILE, PLAN_FILE, StationFiles, read_rows
from .status_view import STATE_NAMES, projection_line, render_status, state_name

__all__ = ["GCS_KEYS", "METRICS_FILE", "STATE_NAMES", "Endpoint", "EventsPlan", "GcsFile",
           "GcsRuntime", "gcs_document", "load_gcs_config", "parse_conn", "parse_gcs_config",
           "projection_line", "read_key_file", "render_status", "run_cli", "state_name"]

log = logging.getLogger("mavswarm.gcs")

#: Longest sleep between two calls of ``GroundStation.run``.
MAX_SLEEP_S = 0.05
#: Outputs rewritten and tlogs flushed this often.
OUTPUT_S = 1.0
#: Wait between attempts to reopen a failed port.
REOPEN_S = 1.0
#: Live view refresh period.
VIEW_S = 0.5
#: Events kept in status.json and shown in the live view.
EVENTS_SHOWN = 8
EVENTS_FILE = "events.json"
#: the runtime's port to its clock source (``--clock``): listened to, never an agent
CLOCK = "clock"
#: the event source's record in the run directory (``[events]``)
ANNOUNCED_FILE = "announced.json"
#: The last record's fields the status adds to the core's ``plan`` summary.
PROJECTION_KEYS = ("period", "feasible", "snapped_feasible", "solve_s", "iterations",
                   "agents_reported", "agents_lost", "retries", "ack_latency_s", "unmet")


# ---- the runtime -----------------------------------------------------------------------------
class GcsRuntime:
    """The ground station on real connections; :meth:`serve` runs it until stopped."""

    def __init__(self, gf: GcsFile, out: str | Path, view: bool = False,
                 duration_s: float | None = None, clock: str | None = None) -> None:
        self.gf = gf
        self.out = Path(out)
        self.view = view
        self.duration_s = duration_s
        self.t0 = time.monotonic()
        self.epoch = time.time() - self.t0
        #: the core's clock: the host's monotonic time, or with ``clock`` the clock source's
        #: boot time followed at its rate (``onboard.clock``), as a fixed agent follows it
        self.clock = FollowClock()
        cfg = gf.config
        # the core and its files; tlogs are stamped in this computer's Unix time (as the
        # agents' are), whatever rate the core's clock runs at
        self.station = StationFiles(cfg, self.out, self.epoch, unix_of=self.unix_of)
        self.gs = self.station.gs
        self.ports = {name: Endpoint(name, conn, cfg.sysid, cfg.compid)
                      for name, conn in gf.conns.items()}
        #: the clock source: its own port, parsed here, never handed to the core
        self.clock_port: MavPort | None = None
        self.clock_source = ClockSource(self.clock, mavlink2.MAV_TYPE_GCS)
        self._next_keepalive = -math.inf
        #: the swarm's Unix time minus the core's clock (SYSTEM_TIME's time_unix_usec against
        #: its boot time); None until the clock source gave a Unix time
        self.unix_offset: float | None = None
        if clock is not None:
            if CLOCK in self.ports:
                raise ValueError(f"port name {CLOCK!r} is taken")
            self.ports[CLOCK] = Endpoint(CLOCK, clock, cfg.sysid, cfg.compid)
            self.clock_port = MavPort(cfg.sysid, cfg.compid, epoch_s=self.epoch)
        self.announcer: EventSource | None = None
        if gf.events is not None:
            ev = gf.events
            self.announcer = EventSource(ev.mission_start_unix, cfg.period_s, ev.schedule,
                                         source=ev.source, lead_s=ev.lead_s,
                                         repeats=ev.repeats, repeat_gap_s=ev.repeat_gap_s,
                                         periods=ev.periods)
        self.events: list[dict[str, Any]] = []
        # an earlier run in this directory (a restart after a kill or a crash): its events
        # stay in front of this run's, and the core takes up its records, plan and clock
        self.previous_events: list[Any] = []
        self.resumed: dict[str, Any] | None = None
        self._aside: list[str] = []
        if _has_earlier_outputs(self.out):
            self.previous_events, aside = read_rows(self.out / EVENTS_FILE)
            if aside is not None:
                self._aside.append(aside.name)
            self.resumed = self.station.resume()
        self.stop_reason: str | None = None
        self._events_written = -1
        self._alive: dict[int, bool | None] = dict.fromkeys(self.gs.tracks)
        self._records_seen = 0
        self._write_failed = False

    # ---- the clock -------------------------------------------------------------------------
    def now(self, mono: float | None = None) -> float:
        """The core's time (see :attr:`clock`) at host monotonic time ``mono`` (default now)."""
        return self.clock.now(time.monotonic() if mono is None else mono)

    def unix_of(self, t: float) -> float:
        """This computer's Unix time when the core's clock read ``t``."""
        return self.epoch + self.clock.mono_at(t)

    def swarm_unix(self, now: float) -> float | None:
        """The swarm's Unix time (the agents' period clock) at core time ``now``: the clock
        source's, once it sent one; without a clock source this computer's."""
        if self.clock_port is None:
            return self.unix_of(now)
        return None if self.unix_offset is None else now + self.unix_offset

    def _on_clock(self, data: bytes, mono: float) -> None:
        assert self.clock_port is not None
        now = self.now(mono)
        for m in self.clock_port.feed(data, now):
            got = self.clock_source.read(m, mono)
            if got is not None and got[0] == "source":
                self.event(now, "clock_source", f"system {got[1]}")
            elif got is not None:
                self.unix_offset = got[1] - self.now(mono)

    def _clock_keepalive(self, now: float) -> None:
        """Heartbeat to the clock source, and ask it for SYSTEM_TIME until it comes."""
        cp, p = self.clock_port, self.ports.get(CLOCK)
        if cp is None or p is None or not p.is_open or now < self._next_keepalive:
            return
        self._next_keepalive = now + 1.0
        for m in self.clock_source.keepalive(now):
            cp.send(m, now)
        try:
            p.write(cp.take())
        except Exception as e:   # as for any port: logged, reopened
            self._failed(p, e, now)

    def _announce(self, now: float) -> None:
        """The events due (``[events]``), to every agent port, through the core's links (so
        they are signed and tlogged like the rest)."""
        if self.announcer is None:
            return
        unix = self.swarm_unix(now)
        if unix is None:
            return        # no swarm time yet: nothing can be timed against the periods
        for ev in self.announcer.poll(unix):
            for link in self.gs.links.values():
                link.send(ev.to_tunnel(), now)

    # ---- events and outputs ----------------------------------------------------------------
    def event(self, now: float, kind: str, detail: str = "") -> None:
        """Record an event (events.json, status view)."""
        self.events.append({"t_unix": round(time.time(), 3), "t": round(now - self.t0, 3),
                            "kind": kind, "detail": detail})

    def status(self) -> dict[str, Any]:
        """status.json: :meth:`GroundStation.status` plus state names, the last projection's
        solve time and iterations, the ports and the latest events."""
        st = self.gs.status()
        for a in st["agents"].values():
            a["state"] = state_name(a["custom_mode"])
        rec = self.gs.records[-1] if self.gs.records else None
        st["projection"] = None if rec is None else {k: rec[k] for k in PROJECTION_KEYS}
        st.update(t_unix=time.time(), uptime_s=time.monotonic() - self.t0,
                  clock=None if self.clock_port is None else {
                      "conn": self.ports[CLOCK].conn_str, "rate": round(self.clock.rate, 4),
                      "samples": self.clock.samples, "reboots": self.clock.reboots,
                      "unix_offset": self.unix_offset},
                  announced=None if self.announcer is None else sum(
                      bool(a.sent) for a in self.announcer.events.values()),
                  config=self.gf.source, pid=os.getpid(),
                  ports={n: p.describe() for n, p in self.ports.items()},
                  events=self.events[-EVENTS_SHOWN:], resumed=self.resumed)
        return st

    def describe(self) -> dict[str, Any]:
        """gcs.json: where everything is."""
        cfg = self.gf.config
        return {"config": self.gf.source, "pid": os.getpid(), "sysid": cfg.sysid,
                "compid": cfg.compid, "signing_key_fingerprint": self.gf.key_fingerprint,
                "agents": {str(a.id): {"sysid": a.sysid, "port": a.port} for a in cfg.agents},
                "ports": {n: {"conn": p.conn_str, "local": p.local_address()}
                          for n, p in self.ports.items()}}

    def write_outputs(self) -> None:
        """status.json, events.json (when changed), the core's metrics, flushed tlogs."""
        self.station.flush()
        try:
            write_json_atomic(self.out / "status.json", self.status())
            if len(self.events) != self._events_written:
                write_json_atomic(self.out / EVENTS_FILE, self.previous_events + self.events)
                self._events_written = len(self.events)
            if self.announcer is not None:
                write_json_atomic(self.out / ANNOUNCED_FILE, self.announcer.record())
            self._write_failed = False
        except (OSError, ValueError) as e:
            if not self._write_failed:     # once per streak: a full disk must not flood
                log.error("run directory %s: %s", self.out, e)
            self._write_failed = True

    def _note_resumed(self, now: float) -> str | None:
        """Events (and a log line) for what was taken up from an earlier run; the
        ``resumed`` event's text, None if there was nothing to take up."""
        r = self.resumed
        names = self._aside + ([] if r is None else r["moved_aside"])
        for name in names:
            self.event(now, "unreadable", f"kept aside as {name}")
        if r is None or (r["period"] is None and not r["records"] and not self.previous_events):
            return None
        skipped = "".join(f"; plan of period {s['period']} not taken: {s['reason']}"
                          for s in r["plans_skipped"][:3])
        since = "no period projected yet" if r["period"] is None else \
            f"plan of period {r['in_force_period']} in force"
        detail = (f"resumed from period {r['period']}: {since}, {r['records']} record(s) and "
                  f"{len(self.previous_events)} event(s) of the earlier run kept{skipped}")
        self.event(now, "resumed", detail)
        log.info("%s", detail)
        return detail

    def _watch(self, now: float) -> None:
        """Agents heard, lost and back; new projections."""
        timeout = self.gf.config.heartbeat_timeout_s
        for i, tr in self.gs.tracks.items():
            alive = tr.alive(now, timeout)
            was = self._alive[i]          # None: never heard
            if was is None:
                if alive:
                    self._alive[i] = True
                    self.event(now, "agent_heard", f"agent {i} (system {tr.entry.sysid})")
                    log.info("agent %d heard on %s", i, tr.entry.port)
            elif alive != was:
                self._alive[i] = alive
                if alive:
                    self.event(now, "agent_back", f"agent {i}")
                    log.warning("agent %d is back", i)
                else:
                    self.event(now, "agent_lost", f"agent {i}: no HEARTBEAT for {timeout:g} s")
                    log.warning("agent %d lost: no HEARTBEAT for %g s", i, timeout)
        records = self.gs.records
        while self._records_seen < len(records):
            rec = records[self._records_seen]
            self._records_seen += 1
            if not (rec["feasible"] and rec["snapped_feasible"]):
                # the core logs the reason; the event keeps it in the run directory
                unmet = ", ".join(f"node {u['node']} to {u['dest']}: {u['rate']:.3g}"
                                  for u in rec["unmet"])
                self.event(now, "infeasible", f"period {rec['period']}: planner feasible "
                           f"{rec['feasible']}, snapped {rec['snapped_feasible']}"
                           + (f", unmet {unmet}" if unmet else ""))
            if not self.view:
                print(projection_line(rec), flush=True)

    # ---- ports -----------------------------------------------------------------------------
    def _open(self, p: Endpoint, now: float) -> None:
        try:
            p.open()
        except Exception as e:   # any failure to open is retried, the loop goes on
            self._failed(p, e, now)
            return
        if p.failing:
            p.failing = False
            self.event(now, "port_reopened", p.name)
            log.warning("port %s (%s) open again", p.name, p.conn_str)

    def _failed(self, p: Endpoint, e: BaseException, now: float) -> None:
        p.close()
        p.errors += 1
        p.last_error = f"{type(e).__name__}: {e}"
        p.next_open = now + REOPEN_S
        if not p.failing:
            p.failing = True
            self.event(now, "port_failed", f"{p.name} ({p.conn_str}): {p.last_error}")
            log.warning("port %s (%s) failed: %s; retrying every %g s", p.name, p.conn_str,
                        p.last_error, REOPEN_S)

    def _send(self, out: dict[str, bytes], now: float) -> None:
        for name, data in out.items():
            p = self.ports.get(name)
            if p is None or not p.is_open:
                if p is not None:
                    p.dropped += len(data)
                continue
            try:
                p.write(data)
            except Exception as e:   # as for reads: logged, reopened
                self._failed(p, e, now)

    def _wait(self, timeout: float) -> list[Endpoint]:
        """The open ports readable within ``timeout`` seconds."""
        fds: dict[int, Endpoint] = {}
        for p in self.ports.values():
            if p.is_open:
                try:
                    fds[p.fileno()] = p
                except Exception as e:
                    self._failed(p, e, self.now())
        if not fds:
            time.sleep(timeout)
            return []
        try:
            ready, _, _ = select.select(list(fds), [], [], timeout)
        except (OSError, ValueError):
            # one descriptor went bad under pymavlink: find it and fail just that port
            for fd, p in fds.items():
                try:
                    select.select([fd], [], [], 0)
                except (OSError, ValueError) as e:
                    self._failed(p, e, self.now())
            return []
        return [fds[fd] for fd in ready]

    # ---- main loop -------------------------------------------------------------------------
    def _step(self, now: float) -> None:
        for p in self.ports.values():
            if not p.is_open and now >= p.next_open:
                self._open(p, now)
        self._clock_keepalive(now)
        self._announce(now)
        self._send(self.station.run(now), now)
        self._watch(now)

    def _loop(self, refresh: Any = None) -> None:
        # (--duration, outputs and the view are in host seconds; the core runs on self.now)
        end = math.inf if self.duration_s is None else self.t0 + self.duration_s
        next_output = next_view = 0.0
        while self.stop_reason is None:
            mono = time.monotonic()
            if mono >= end:
                self.stop_reason = "duration"
                break
            self._step(self.now(mono))
            if mono >= next_output:
                next_output = mono + OUTPUT_S
                self.write_outputs()
            if refresh is not None and mono >= next_view:
                next_view = mono + VIEW_S
                refresh(render_status(self.status()))
            # the core's deadline is on its clock: the host time it takes to get there
            due = self.clock.mono_at(self.gs.deadline()) - time.monotonic()
            timeout = max(0.0, min(due, MAX_SLEEP_S, end - mono))
            ready = self._wait(timeout)
            mono = time.monotonic()
            for p in ready:
                try:
                    data = p.read()
                except Exception as e:   # a failing port is logged and reopened
                    self._failed(p, e, self.now(mono))
                    continue
                if not data:
                    continue
                if p.name == CLOCK and self.clock_port is not None:
                    self._on_clock(data, mono)
                else:
                    self.gs.deliver(p.name, data, self.now(mono))

    def serve(self) -> int:
        """Open the ports, run until SIGINT/SIGTERM or the duration, close; exit status."""
        installed: dict[int, Any] = {}

        def on_signal(sig: int, _frame: Any) -> None:
            self.stop_reason = signal.Signals(sig).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):     # not the main thread: no handlers
                installed[sig] = signal.signal(sig, on_signal)
        try:
            now = self.now()
            self.event(now, "started", self.gf.source)
            resumed = self._note_resumed(now)
            for p in self.ports.values():
                self._open(p, now)
            with contextlib.suppress(OSError):
                write_json_atomic(self.out / "gcs.json", self.describe())
            cfg = self.gf.config
            signed = "signed" if cfg.signing_key is not None else "unsigned"
            print(f"mavswarm gcs: {len(cfg.agents)} agent port(s), {signed}, forward "
                  f"{self.gf.conns.get(FORWARD, 'off')}, clock "
                  f"{self.ports[CLOCK].conn_str if CLOCK in self.ports else 'this computer'}"
                  + (f", {len(self.announcer.events)} events to announce"
                     if self.announcer is not None else "")
                  + f"; run directory {self.out}", flush=True)
            if resumed is not None:
                print(f"mavswarm gcs: {resumed}", flush=True)
            if self.view:
                self._loop_live()
            else:
                self._loop()
        finally:
            for sig, old in installed.items():
                signal.signal(sig, old)
            self.close()
        return 0

    def _loop_live(self) -> None:
        from rich.live import Live

        stderr = sys.stderr
        with Live(render_status(self.status()), refresh_per_second=1 / VIEW_S) as live:
            # Live redirects sys.stderr above the view; the log handlers hold the old stream
            moved = [h for h in logging.getLogger().handlers
                     if isinstance(h, logging.StreamHandler) and h.stream is stderr
                     and sys.stderr is not stderr]
            for h in moved:
                h.setStream(sys.stderr)
            try:
                self._loop(live.update)
            finally:
                for h in moved:
                    h.setStream(stderr)

    def close(self) -> None:
        """Close the ports, flush and close the core's files, write the last outputs."""
        now = self.now()
        self.event(now, "stopped", self.stop_reason or "error")
        for p in self.ports.values():
            p.close()
        self.write_outputs()
        self.station.close()
        if self.stop_reason not in (None, "duration"):
            log.info("stopped by %s", self.stop_reason)


def _has_earlier_outputs(out: Path) -> bool:
    """The run directory holds what a station wrote."""
    if not out.is_dir():
        return False
    return any(f.name in (METRICS_FILE, EVENTS_FILE, "status.json")
               or PLAN_FILE.fullmatch(f.name) or f.name.endswith(".tlog")
               for f in out.iterdir())


def run_cli(args: Any) -> int:
    """``mavswarm gcs``: returns the exit status."""
    try:
        gf = load_gcs_config(args.config)
    except ConfigError as e:
        print(f"mavswarm gcs: {e}", file=sys.stderr)
        return 2
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print(f"mavswarm gcs: --duration: expected a positive number of seconds, got "
              f"{args.duration}", file=sys.stderr)
        return 2
    view = sys.stdout.isatty() if args.status is None else args.status
    try:
        rt = GcsRuntime(gf, args.out, view=view, duration_s=args.duration,
                        clock=getattr(args, "clock", None))
    except OSError as e:
        print(f"mavswarm gcs: run directory {args.out}: {e.strerror or e}", file=sys.stderr)
        return 2
    return rt.serve()
