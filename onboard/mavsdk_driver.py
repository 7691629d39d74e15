"""The MAVSDK backend's asyncio half: connecting, commanding, and the autopilot's own safety set
and read back (the sans-IO half, ``onboard.autopilot.MavsdkAutopilot``, holds what the agent
core asked for and reads the vehicle from the relayed link).

:func:`run_mavsdk` is the driver task the agent runtime starts beside the core: stream rates,
on PX4 its geofence and offboard-loss failsafe (:func:`px4_apply`, :func:`px4_check`), on
ArduPilot with ``preflight = true`` its fence and GCS failsafe (:func:`ardupilot_preflight`:
the pymavlink backend's parameters and rows, over MAVSDK's param and geofence plugins; the
rows and config are ``onboard.preflight``'s), arm, takeoff (PX4's ``MIS_TAKEOFF_ALT`` set for
it and put back), offboard position setpoints in AMSL from the home latched at arming, the OFFBOARD
handshake and the hold stream while a pilot has the vehicle, HOLD at a stop.
:func:`check_mavsdk` is ``mavswarm agent --check`` on this backend.  Its timers run on the
host's clock: MAVSDK's own do (docs/design.md, "Autopilots").
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from types import SimpleNamespace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.ardupilot_setup import ardupilot_table
from onboard.autopilot import (
    Bringup,
    EventSink,
    MavsdkAutopilot,
    Refused,
    amsl_target,
)
from onboard.geo import Geodetic
from onboard.mavsdk_util import mavsdk_url, route_mavsdk_logs
from onboard.preflight import (
    ARDUPILOT_EXTRA_PARAMS,
    GCS_SYSID_PARAMS,
    AutopilotSafety,
    CheckRow,
    ardupilot_extra_rows,
    ardupilot_params,
    fence_rows,
    param_rows,
    preflight_for,
    px4_params,
    readiness_rows,
    table_text,
)

log = logging.getLogger(__name__)
M = mavlink2


async def px4_apply(plugins: Any, safety: AutopilotSafety,
                    fence: list[tuple[float, float]] | None) -> None:
    """Set the parameters and upload the fence (MAVSDK ``param`` and ``geofence`` plugins).

    Raises whatever MAVSDK raises (``ParamError``, ``GeofenceError``): the caller reports it."""
    from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceData, Point, Polygon

    for name, (kind, value) in px4_params(safety).items():
        if kind == "int":
            await plugins.param.set_param_int(name, int(value))
        else:
            await plugins.param.set_param_float(name, float(value))
    if safety.fence and fence is not None:
        poly = Polygon([Point(lat, lon) for lat, lon in fence], FenceType.INCLUSION)
        await plugins.geofence.upload_geofence(GeofenceData([poly], []))


async def px4_check(plugins: Any, safety: AutopilotSafety,
                    fence: list[tuple[float, float]] | None) -> list[CheckRow]:
    """Read back what :func:`px4_apply` sets and the vehicle's readiness; the table rows."""
    from mavsdk.asyncio.plugins.geofence import FenceType

    want = px4_params(safety)
    got: dict[str, float | None] = {}
    for name, (kind, _) in want.items():
        try:
            got[name] = float(await (plugins.param.get_param_int(name) if kind == "int"
                                     else plugins.param.get_param_float(name)))
        except Exception:   # a parameter this firmware lacks, or no answer
            got[name] = None
    rows = param_rows(want, got)
    if safety.fence:
        polys: list[list[tuple[float, float]]] | None
        try:
            data = await plugins.geofence.download_geofence()
            polys = [[(p.latitude_deg, p.longitude_deg) for p in poly.points]
                     for poly in data.polygons if poly.fence_type == FenceType.INCLUSION]
        except Exception:
            polys = None
        rows += fence_rows(fence, polys)
    else:
        rows.append(CheckRow("geofence", "not set by the agent (fence = false)", "-", True))
    return rows


async def _read_param(param: Any, name: str, kind: str) -> float | None:
    """A parameter's value by MAVSDK, its kind's getter first (ArduPilot's integers are
    INT8/INT16/INT32 and its answers cast to float: MAVSDK may take either getter)."""
    getters = (param.get_param_int, param.get_param_float)
    for getter in getters if kind == "int" else getters[::-1]:
        try:
            return float(await getter(name))
        except Exception:   # the other type, a name this firmware lacks, or no answer
            continue
    return None


def _geofence_api() -> tuple[Any, Any, Any, Any]:
    """MAVSDK's geofence types: FenceType, GeofenceData, Point, Polygon."""
    from mavsdk.asyncio.plugins.geofence import FenceType, GeofenceData, Point, Polygon
    return FenceType, GeofenceData, Point, Polygon


async def ardupilot_preflight(plugins: Any, safety: AutopilotSafety,
                              fence: list[tuple[float, float]] | None, gcs_sysid: int,
                              apply: bool, extra: tuple[str, ...] = ()
                              ) -> tuple[list[CheckRow], dict[str, float | None]]:
    """ArduPilot's fence and GCS failsafe through MAVSDK's plugins, as
    ``onboard.ardupilot_setup`` does them over pymavlink (the same parameters, order and rows,
    ``ardupilot_params`` and ``ardupilot_table``): which GCS id parameter the firmware has,
    (``apply``) the fence uploaded with the ``geofence`` plugin and then, if it was stored,
    the parameters set with the ``param`` plugin, FENCE_ENABLE after the rest of the fence's;
    then the fence downloaded and compared by position, every parameter read back (and the
    ``extra`` ones).  The rows, and every value read.

    ``gcs_sysid`` is the system id of the heartbeats the vehicle receives from the agent:
    on this backend MAVSDK's own (``Configuration.system_id``; see :func:`run_mavsdk`)."""
    FenceType, GeofenceData, Point, Polygon = _geofence_api()
    gcs_param: str | None = None
    for name in GCS_SYSID_PARAMS:
        if await _read_param(plugins.param, name, "int") is not None:
            gcs_param = name
            break
    fence = fence if safety.fence else None
    want = {n: v for n, v in ardupilot_params(
        safety, gcs_sysid, gcs_param or GCS_SYSID_PARAMS[0], polygon=fence is not None).items()
        if not (n in GCS_SYSID_PARAMS and gcs_param is None)}
    upload_error: str | None = None
    set_failed: dict[str, str] = {}
    if apply and fence is not None:
        poly = Polygon([Point(lat, lon) for lat, lon in fence], FenceType.INCLUSION)
        try:
            await plugins.geofence.upload_geofence(GeofenceData([poly], []))
        except Exception as e:   # nothing set on a fence not stored: read what is there
            upload_error = f"upload refused: {e}"
    if apply and upload_error is None:
        for name, (kind, value) in want.items():
            try:
                if kind == "int":
                    await plugins.param.set_param_int(name, int(value))
                else:
                    await plugins.param.set_param_float(name, float(value))
            except Exception as e:   # refused (the value kept) or unanswered: MAVSDK's word
                set_failed[name] = f"set refused: {e}"
    download: list[list[tuple[float, float]]] | None = None
    download_error: str | None = None
    if fence is not None:
        try:
            data = await plugins.geofence.download_geofence()
            download = [[(p.latitude_deg, p.longitude_deg) for p in poly.points]
                        for poly in data.polygons if poly.fence_type == FenceType.INCLUSION]
            circles = list(getattr(data, "circles", None) or [])
            if len(data.polygons) != len(download) or circles:
                kinds = ", ".join(f"{len(p.points)}-vertex {FenceType(p.fence_type).name}"
                                  for p in data.polygons)
                download_error = f"not only inclusion polygons: {kinds or 'none'}" + \
                    (f", {len(circles)} circles" if circles else "")
        except Exception as e:
            download_error = str(e)
    got = {n: await _read_param(plugins.param, n, kind) for n, (kind, _) in want.items()}
    for n in extra:
        if n not in got:
            got[n] = await _read_param(plugins.param, n, "int")
    rows = ardupilot_table(safety, fence, ardupilot_params(
        safety, gcs_sysid, gcs_param or GCS_SYSID_PARAMS[0], polygon=fence is not None), got,
        gcs_param=gcs_param, uploaded=apply and fence is not None, upload_error=upload_error,
        download=download, download_error=download_error, set_failed=set_failed)
    return rows, got


async def check_mavsdk(conn: str, safety: AutopilotSafety,
                       fence: list[tuple[float, float]] | None, apply: bool,
                       timeout_s: float = 30.0, settle_s: float = 10.0
                       ) -> tuple[str, list[CheckRow]]:
    """Connect with MAVSDK, (``apply``: set PX4's or ArduPilot's fence and failsafe, never on
    an armed ArduPilot,) read back; the autopilot's name and the rows.  On ArduPilot the rows
    are the pymavlink backend's (:func:`ardupilot_preflight`, the GCS failsafe keyed on this
    MAVSDK's system id as the agent's is) and ``--check``'s extra ones.  Never arms."""

    from mavsdk import Autopilot, ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    route_mavsdk_logs()
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(mavsdk_url(conn))
        system = await mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise RuntimeError(f"no autopilot on {conn} within {timeout_s:g} s")
        px4 = int(await system.autopilot_type()) == int(Autopilot.PX4)
        plugins = SimpleNamespace(param=ParamAsync(system), geofence=GeofenceAsync(system))
        tel = TelemetryAsync(system)
        if px4:
            if apply:
                await px4_apply(plugins, safety, fence)
            rows = await px4_check(plugins, safety, fence)
        else:
            if apply and await _armed(tel):
                raise RuntimeError("--apply: the vehicle is armed; the fence and failsafe are "
                                   "not changed in flight")
            rows, got = await ardupilot_preflight(plugins, safety, fence, cfg.system_id, apply,
                                                  extra=ARDUPILOT_EXTRA_PARAMS)
            rows += ardupilot_extra_rows(
                got, len(fence) if fence is not None and safety.fence else None)
        # MAVSDK's view of the vehicle settles over its first seconds: the last report within
        # settle_s, or the first that is all good
        health = await _settled(tel.subscribe_health(), lambda h: h.is_armable, settle_s)
        gps = await _settled(tel.subscribe_gps_info(), lambda g: int(g.fix_type) >= 3,
                             settle_s)
        fix = None if gps is None else int(gps.fix_type)
        rows += readiness_rows(fix, None if health is None else health.is_global_position_ok,
                               None if health is None else health.is_home_position_ok,
                               None if health is None else health.is_armable)
        return ("PX4" if px4 else "ArduPilot"), rows


async def _armed(tel: Any) -> bool:
    """Whether the vehicle says it is armed (not said within 5 s: taken as armed)."""
    try:
        return bool(await asyncio.wait_for(_first_of(tel.subscribe_armed()), 5.0))
    except Exception:
        return True


async def _first_of(gen: Any) -> Any:
    async for x in gen:
        return x
    raise RuntimeError("no report")


async def _settled(gen: Any, good: Any, seconds: float) -> Any:
    """The first item of ``gen`` that is ``good``, else the last one within ``seconds``."""
    last = None

    async def run() -> Any:
        nonlocal last
        async for x in gen:
            last = x
            if good(x):
                return x
        return last
    try:
        return await asyncio.wait_for(run(), seconds)
    except (TimeoutError, Exception):
        return last


async def run_mavsdk(backend: MavsdkAutopilot, conn: str, origin: Geodetic, sink: EventSink,
                     stop: asyncio.Event) -> None:
    """Connect with MAVSDK and serve ``backend`` until ``stop`` is set.

    Telemetry reaches the core from the relayed link (:meth:`MavsdkAutopilot.feed`); this
    task arms, takes off and streams the offboard setpoints.  Raises ``RuntimeError`` when no
    autopilot answers within ``connect_timeout_s``.
    """
    from mavsdk import ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionGlobalYaw
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    opts = backend.options
    r = backend.reader
    hs = r.handshake
    # the core's requests (bring-up, a new target) wake this task; it checks them first anyway
    wake = asyncio.Event()
    backend.on_request = wake.set
    route_mavsdk_logs()
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    # ArduPilot's GCS failsafe is keyed on the heartbeats it receives from the agent: on this
    # backend those are MAVSDK's own (a companion's, every second, as this system id), through
    # the runtime's relay, so they stop when the agent dies or its loop hangs; the runtime
    # sends none as the agent's sysid once the autopilot is heard
    gcs_sysid = int(cfg.system_id)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(mavsdk_url(conn))
        system = await mavsdk.first_autopilot(timeout_s=opts.connect_timeout_s)
        if system is None:
            raise RuntimeError(f"MAVSDK: no autopilot on {mavsdk_url(conn)} within "
                               f"{opts.connect_timeout_s:g} s")
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        t_hb = time.monotonic() + opts.connect_timeout_s
        while r.autopilot is None and time.monotonic() < t_hb and not stop.is_set():
            await asyncio.sleep(0.05)   # its first heartbeat, through the relay
        px4 = r.px4

        async def send(east: float, north: float, alt: float) -> bool:
            if r.home is None:
                with contextlib.suppress(Exception):
                    h = await asyncio.wait_for(tel.home(), 5.0)
                    r.home = Geodetic(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)
            home = r.latch_home()
            if home is None:
                log.warning("MAVSDK: no home position yet: setpoint held back")
                return False
            g = amsl_target(origin, home, east, north, alt)
            await off.set_position_global(PositionGlobalYaw(
                g.lat, g.lon, g.alt, 0.0, PositionGlobalYaw.AltitudeType.AMSL))
            return True

        async def takeoff_done(altitude: float) -> None:
            # The autopilot's own state, over two of its reports, never one: in the air and
            # out of its takeoff (PX4 AUTO.TAKEOFF -> AUTO.LOITER; ArduCopter's landed state
            # TAKEOFF -> IN_AIR); without EXTENDED_SYS_STATE, the height over a second.
            t_end = time.monotonic() + opts.takeoff_timeout_s
            first: int | None = None
            while not stop.is_set() and time.monotonic() < t_end:
                await asyncio.sleep(0.1)
                if r.landed_state is None:
                    ok = r.rel_alt is not None and r.rel_alt >= altitude - 1.0
                    seen = int(time.monotonic() * 10)
                    need = 10
                else:
                    ok = r.landed_state == M.MAV_LANDED_STATE_IN_AIR and \
                        r.mode_name != "AUTO.TAKEOFF"
                    seen, need = r.landed_reports, 1
                if not ok:
                    first = None
                elif first is None:
                    first = seen
                elif seen - first >= need:
                    return
            log.warning("MAVSDK: takeoff not seen to end within %g s", opts.takeoff_timeout_s)

        async def autopilot_safety() -> None:
            # PX4's own geofence and offboard-loss failsafe, set and read back; no arming
            # until every row passes (retried: a parameter refused now may be taken later)
            assert backend.safety is not None
            plugins = SimpleNamespace(param=ParamAsync(system), geofence=GeofenceAsync(system))
            while not stop.is_set():
                try:
                    await px4_apply(plugins, backend.safety, backend.fence)
                except Exception as e:   # reported in the table's rows below
                    log.warning("MAVSDK: setting PX4's fence and failsafe: %s", e)
                rows = await px4_check(plugins, backend.safety, backend.fence)
                backend.preflight = [r.as_dict() for r in rows]
                if all(r.ok for r in rows):
                    log.info("PX4 fence and failsafe set and read back:\n%s", table_text(rows))
                    return
                log.error("PX4 fence and failsafe not as set; not arming:\n%s",
                          table_text(rows))
                sink(Refused("preflight", M.MAV_RESULT_FAILED))
                await _sleep_or(stop, 5.0)

        async def ardupilot_safety() -> bool:
            # ArduPilot's own fence and GCS failsafe, set (not on a vehicle armed already: a
            # fence changed in flight could breach at once) and read back; no arming until
            # every row passes.  False: armed by another (a pilot) meanwhile, not taken.
            assert backend.safety is not None
            plugins = SimpleNamespace(param=ParamAsync(system), geofence=GeofenceAsync(system))
            while not stop.is_set():
                apply = not r.armed
                rows, _ = await ardupilot_preflight(plugins, backend.safety, backend.fence,
                                                    gcs_sysid, apply)
                backend.preflight = [row.as_dict() for row in rows]
                ok = all(row.ok for row in rows)
                if ok:
                    log.info("ArduPilot fence and failsafe %s:\n%s",
                             "set and read back" if apply else "checked", table_text(rows))
                elif not apply:
                    log.error("ArduPilot armed already, with the fence and failsafe not as the "
                              "agent sets them (not changed in flight):\n%s", table_text(rows))
                if ok or not apply:
                    if r.armed and not r.in_commanded_mode():
                        log.warning("ArduPilot armed in %s during the pre-flight check: not "
                                    "taken", r.mode_name)
                        hs.cancel()
                        sink(Bringup("not taken"))
                        return False
                    return True
                log.error("ArduPilot fence and failsafe not as set; not arming:\n%s",
                          table_text(rows))
                sink(Refused("preflight", M.MAV_RESULT_FAILED))
                await _sleep_or(stop, 5.0)
            return False

        async def bring_up(altitude: float, takeoff: bool) -> None:
            # MAVSDK asks for no streams by itself (docs/design.md, "MAVSDK and streams"): ask,
            # as the pymavlink backend does.
            for setter, hz in ((tel.set_rate_position, opts.position_hz),
                               (tel.set_rate_unix_epoch_time, opts.clock_hz),
                               (tel.set_rate_landed_state, opts.landed_hz)):
                with contextlib.suppress(Exception):
                    await setter(hz)
            if not takeoff:
                sink(Bringup("no takeoff"))
                return
            hs.begin()
            if backend.safety is not None and preflight_for(backend.safety, px4):
                if px4:
                    await autopilot_safety()
                elif not await ardupilot_safety() or stop.is_set():
                    return
            while not stop.is_set():
                try:
                    await act.arm()
                    break
                except ActionError:
                    backend.counters["arm_refused"] += 1
                    sink(Refused("arm", M.MAV_RESULT_FAILED))
                    await _sleep_or(stop, opts.arm_retry_s)
            if stop.is_set():
                return
            r.latch_next_home = True   # the home PX4 / ArduPilot set as they armed
            sink(Bringup("armed"))
            if r.landed_state == M.MAV_LANDED_STATE_IN_AIR:
                sink(Bringup("takeoff accepted"))   # flying already (an agent restarted)
                return
            restore = None
            if px4:
                # PX4's takeoff climbs to MIS_TAKEOFF_ALT: set for this takeoff, put back after
                with contextlib.suppress(Exception):
                    restore = await act.get_takeoff_altitude()
                    await act.set_takeoff_altitude(altitude)
                    backend.params_changed["MIS_TAKEOFF_ALT"] = restore
            while not stop.is_set():
                try:
                    await act.takeoff()
                    break
                except ActionError:
                    sink(Refused("takeoff", M.MAV_RESULT_FAILED))
                    await _sleep_or(stop, opts.arm_retry_s)
            sink(Bringup("takeoff accepted"))
            await takeoff_done(altitude)
            if restore is not None:
                await put_back(act)

        async def put_back(action: Any) -> None:
            old = backend.params_changed.pop("MIS_TAKEOFF_ALT", None)
            if old is not None:
                try:
                    await action.set_takeoff_altitude(old)
                    log.info("MAVSDK: MIS_TAKEOFF_ALT put back to %g", old)
                except Exception as e:   # kept in params_changed, reported in status.json
                    backend.params_changed["MIS_TAKEOFF_ALT"] = old
                    log.warning("MAVSDK: MIS_TAKEOFF_ALT not put back to %g: %s", old, e)

        sent_seq = 0
        next_hold = 0.0
        try:
            while not stop.is_set():
                if backend.bringup is not None:
                    alt, takeoff = backend.bringup
                    backend.bringup = None
                    await bring_up(alt, takeoff)
                # PX4 with a pilot: only hold setpoints, the agent's target once it is back
                pilot_has_it = px4 and hs.confirmed and not r.in_commanded_mode()
                if backend.target is not None and backend.target_seq != sent_seq and \
                        not pilot_has_it:
                    sent_seq = backend.target_seq
                    if await send(*backend.target):
                        backend.counters["setpoints_sent"] += 1
                        if not backend.offboard_started:
                            try:
                                hs.request(time.monotonic())
                                await off.start()
                                backend.offboard_started = True
                            except OffboardError as e:
                                backend.counters["offboard_refused"] += 1
                                log.warning("MAVSDK: offboard start refused: %s", e)
                                sent_seq = 0   # try again with the next wake-up
                    else:
                        sent_seq = 0
                elif backend.offboard_started and hs.overdue(time.monotonic()):
                    # asked, acknowledged, never seen: ask again (PX4 acks ACCEPTED first)
                    backend.counters["offboard_retries"] = \
                        backend.counters.get("offboard_retries", 0) + 1
                    hs.request(time.monotonic())
                    if backend.target is not None and await send(*backend.target):
                        with contextlib.suppress(OffboardError):
                            await off.start()
                elif pilot_has_it and r.global_pos is not None and \
                        time.monotonic() >= next_hold:
                    # A pilot has it (HOLD, say): keep a hold setpoint where it is streaming,
                    # so that a switch back to OFFBOARD is accepted (MAVSDK stops its own
                    # stream when the vehicle leaves offboard).
                    next_hold = time.monotonic() + 1.0 / opts.hold_hz
                    g = r.global_pos
                    with contextlib.suppress(Exception):
                        await off.set_position_global(PositionGlobalYaw(
                            g.lat, g.lon, g.alt, 0.0, PositionGlobalYaw.AltitudeType.AMSL))
                        backend.counters["hold_setpoints"] += 1
                    sent_seq = -1   # the agent's target goes out again once it is given back
                wake.clear()
                wait = 0.5
                if px4 and hs.confirmed and not r.in_commanded_mode():
                    wait = 1.0 / opts.hold_hz
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), wait)
        finally:
            if px4 and backend.offboard_started and r.in_commanded_mode():
                # HOLD: PX4 treats a setpoint stream that ends as a failsafe.  Its first ack
                # is always ACCEPTED, so the heartbeat says whether it took; once more if not.
                for attempt in (off.stop, act.hold):
                    with contextlib.suppress(Exception):
                        await attempt()
                    t_end = time.monotonic() + 2.0
                    while r.in_commanded_mode() and time.monotonic() < t_end:
                        await asyncio.sleep(0.05)
                    if not r.in_commanded_mode():
                        break
                if r.in_commanded_mode():
                    log.error("MAVSDK: PX4 still in OFFBOARD after the stop: its offboard-loss "
                              "failsafe (COM_OBL_RC_ACT) takes it")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(put_back(act), 3.0)


async def _sleep_or(stop: asyncio.Event, seconds: float) -> None:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), seconds)
