"""``mavswarm demo``: one simulated vehicle flying out and back over an emulated SiK link.

The most complete simulated run the project has so far, built from the real parts: a simulated
ArduCopter (``sitl.vehicle``) on its SERIAL1, a SiK radio pair (``radio_sim.sik``) between it
and a scripted ground station, and the channel truth (``radio_sim.channel``) between the two
radios as the vehicle moves.  The ground station does what a pymavlink user would: heartbeat at
1 Hz, ask for streams, GUIDED, arm (retrying while pre-arm checks fail), take off, fly a
``SET_POSITION_TARGET_GLOBAL_INT`` out to ``max_distance_m`` and back, land.  Every command is
retried until acknowledged, since the link loses packets at range.

Everything runs on a virtual clock with a fixed step, seeded: the same seed gives the same tlogs.
The run directory gets ``ground.tlog`` (the ground station's traffic both ways: vehicle
telemetry, its radio's RADIO_STATUS, its own commands), ``vehicle.tlog`` (what the autopilot
received), ``metrics.json`` and ``metrics.csv`` (one row per second), ``report.json`` and
``radio.png``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from radio_sim.channel import ChannelModel
from radio_sim.sik import SikLink
from sitl.mavclient import CommandQueue, MavPort
from sitl.outputs import write_metrics
from sitl.radiostats import radio_stats
from sitl.tlog import TlogWriter
from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic

M = mavlink2
#: Simulation step: fine enough for 57,600 baud bursts and the 50 Hz vehicle physics grid.
STEP_S = 0.02
#: How often the channel truth is re-sampled (the radio averages many packets per report).
CHANNEL_STEP_S = 0.1
#: Port of the vehicle the telemetry radio is wired to (SERIAL1, as on the reference flights).
RADIO_PORT = 1
#: Height of the ground radio's antenna, m.
GROUND_ANTENNA_M = 1.5
#: Retry period of an unacknowledged command, s.
RETRY_S = 1.5
DEMO_HOME = Geodetic(49.2574, -123.2432, 80.0)
EPOCH_UNIX = 1_765_000_000.0


class DemoGcs:
    """A scripted ground station: sans-IO, bytes and time in, bytes out."""

    def __init__(self, target_sysid: int, home: Geodetic, max_distance_m: float,
                 altitude_m: float = 20.0, tlog: TlogWriter | None = None) -> None:
        self.target_sysid = target_sysid
        self.home = home
        self.max_distance_m = max_distance_m
        self.altitude_m = altitude_m
        self.state = "wait_heartbeat"
        self.events: list[tuple[float, str]] = []
        self.position: tuple[float, float, float] | None = None  # north, east, relative alt
        self.armed = False
        self.port = MavPort(255, 190, tlog)
        self.commands = CommandQueue(self.port, target_sysid, retry_s=RETRY_S)
        self._next_hb = 0.0
        self._next_setpoint = 0.0
        self._hold_until = 0.0
        self._target: tuple[float, float] = (0.0, 0.0)

    def _event(self, now: float, text: str) -> None:
        self.events.append((round(now, 2), text))

    def _then(self, state: str, text: str) -> Callable[[float], None]:
        def done(now: float) -> None:
            self._event(now, text)
            self.state = state
        return done

    def _goto(self, now: float, north: float, east: float) -> None:
        self._target = (north, east)
        g = ned_to_geodetic(self.home, north, east, 0.0)
        mask = 0b0000_1111_1111_1000  # position only
        self.port.send(M.MAVLink_set_position_target_global_int_message(
            int(now * 1000), self.target_sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mask,
            round(g.lat * 1e7), round(g.lon * 1e7), self.altitude_m, 0, 0, 0, 0, 0, 0, 0, 0),
            now)
        self._next_setpoint = now + 1.0

    def receive_bytes(self, data: bytes, now: float) -> list[Any]:
        """Feed bytes from the radio; returns the parsed messages."""
        msgs = self.port.feed(data, now)
        for m in msgs:
            if m.get_srcSystem() == self.target_sysid:
                self.commands.handle(m, now)
                self._handle(m, now)
        return msgs

    def _handle(self, m: Any, now: float) -> None:
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.state == "wait_heartbeat":
                self._event(now, "vehicle heartbeat")
                self.state = "setup"
                q = self.commands
                for msg_id, hz in ((M.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
                                   (M.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0)):
                    q.push(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
                q.push(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                       1e6 / 4.0, on_done=self._then("setup", "streams accepted"))
                q.push(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4,
                       on_done=self._then("setup", "GUIDED accepted"))
                q.push(M.MAV_CMD_COMPONENT_ARM_DISARM, 1,
                       on_done=self._then("setup", "arm accepted"))
                q.push(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.altitude_m,
                       on_done=self._then("climb", "takeoff accepted"))
        elif kind == "GLOBAL_POSITION_INT":
            n, e, _ = geodetic_to_ned(self.home, m.lat * 1e-7, m.lon * 1e-7, 0.0)
            self.position = (n, e, m.relative_alt * 1e-3)
        elif kind == "STATUSTEXT":
            self._event(now, f"vehicle: {m.text}")

    def poll(self, now: float) -> bytes:
        """Advance the script to ``now``; the bytes to write to the radio."""
        if now >= self._next_hb:
            self.port.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID,
                                                       0, 0, M.MAV_STATE_ACTIVE, 3), now)
            self._next_hb = now + 1.0
        self.commands.poll(now)
        pos = self.position
        if self.state == "climb" and pos is not None and pos[2] >= self.altitude_m - 1.0:
            self._event(now, f"at {pos[2]:.1f} m, flying out")
            self.state = "outbound"
            self._goto(now, self.max_distance_m, 0.0)
        elif self.state in ("outbound", "return"):
            if now >= self._next_setpoint:
                self._goto(now, *self._target)  # re-sent: a lost setpoint must not stall
            if pos is not None and math.dist(pos[:2], self._target) < 3.0:
                if self.state == "outbound":
                    self._event(now, f"reached {math.hypot(pos[0], pos[1]):.0f} m")
                    self.state, self._hold_until = "hold", now + 10.0
                else:
                    self._event(now, "back over the ground station, landing")
                    self.state = "land_cmd"
                    self.commands.push(M.MAV_CMD_NAV_LAND,
                                       on_done=self._then("landing", "land accepted"))
        elif self.state == "hold" and now >= self._hold_until:
            self.state = "return"
            self._goto(now, 0.0, 0.0)
        elif self.state == "landing" and not self.armed:
            self._event(now, "landed and disarmed")
            self.state = "done"
        return self.port.take()


@dataclass
class DemoReport:
    """What ``mavswarm demo`` prints and writes to ``report.json``."""

    run_dir: Path
    data: dict[str, Any]

    def text(self) -> str:
        """A short human-readable report."""
        d = self.data
        rs = d["radio_status"]
        slope = rs.get("rssi_vs_log10d_from_10m") or {}
        lines = [
            f"mavswarm demo: simulated {d['simulated_s']:.0f} s in {d['wall_s']:.1f} s "
            f"({d['realtime_factor']:.0f}x real time), seed {d['seed']}",
            f"  mission: {d['final_state']}; farthest {d['max_distance_m']:.0f} m from the "
            f"ground radio",
            f"  RADIO_STATUS at the ground: {rs['reports']} reports, median gap "
            f"{rs['interarrival_s'].get('median', float('nan')):.2f} s, rssi "
            f"{rs['rssi'].get('max', 0):.0f} -> {rs['rssi'].get('min', 0):.0f}, "
            f"{slope.get('slope_per_decade', float('nan')):.1f} raw units per decade "
            f"(reference flights: -56 to -76), remote 0/0 in {rs['remote_zero_reports']}",
            f"  link: ground->vehicle {d['link']['a']['packets_lost']} of "
            f"{d['link']['a']['packets_sent']} air packets lost, vehicle->ground "
            f"{d['link']['b']['packets_lost']} of {d['link']['b']['packets_sent']}",
            f"  outputs in {self.run_dir}/: " + ", ".join(d["files"]),
        ]
        return "\n".join(lines)


def run_demo(run_dir: str | Path, seed: int = 1, max_distance_m: float = 450.0,
             duration_s: float | None = None) -> DemoReport:
    """Run the demo into ``run_dir`` and return its report."""
    import time

    if not (10.0 <= max_distance_m <= 5000.0):
        raise ValueError(f"max_distance_m must be within 10..5000 m, got {max_distance_m}")
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    vehicle = SimVehicle(VehicleConfig(sysid=1, home=DEMO_HOME, seed=seed,
                                       epoch_unix=EPOCH_UNIX))
    link = SikLink(seed=seed)
    channel = ChannelModel(2, seed=seed)
    ground_tlog = TlogWriter(out / "ground.tlog", epoch_s=EPOCH_UNIX)
    gcs = DemoGcs(target_sysid=1, home=DEMO_HOME, max_distance_m=max_distance_m,
                  tlog=ground_tlog)
    # What the autopilot's radio port received, frame by frame (sysid 0: a passive tap).
    vehicle_tap = MavPort(0, 0, TlogWriter(out / "vehicle.tlog", epoch_s=EPOCH_UNIX))
    ground_pos = np.array([0.0, 0.0, GROUND_ANTENNA_M])
    limit = duration_s if duration_s is not None else 120.0 + 2.0 * max_distance_m
    rows: list[dict[str, Any]] = []
    gains = np.zeros(2)
    next_channel = next_row = 0.0
    last_rs: Any = None
    max_dist = 0.0
    t = 0.0
    while t <= limit:
        n, e, d = vehicle.position_ned
        dist = float(np.linalg.norm(np.array([n, e, -d]) - ground_pos))
        max_dist = max(max_dist, dist)
        if t >= next_channel:
            g = channel.gains_db(t, [ground_pos, [n, e, -d]])[0]
            gains = np.array([g[0, 1], g[1, 0]])
            link.set_channel(t, float(gains[0]), float(gains[1]))
            next_channel = t + CHANNEL_STEP_S
        link.send("a", gcs.poll(t), t)
        link.send("b", vehicle.poll(t).get(RADIO_PORT, b""), t)
        link.advance(t)
        to_gcs = link.receive("a")
        if to_gcs:
            for m in gcs.receive_bytes(to_gcs, t):
                if m.get_type() == "RADIO_STATUS":
                    last_rs = m
        to_vehicle = link.receive("b")
        if to_vehicle:
            vehicle_tap.feed(to_vehicle, t)
            vehicle.receive_bytes(RADIO_PORT, to_vehicle, t)
        if t >= next_row:
            ca, cb = link.counters("a"), link.counters("b")
            rows.append({
                "t_s": round(t, 3), "state": gcs.state, "north_m": round(n, 2),
                "east_m": round(e, 2), "alt_m": round(-d, 2), "dist_m": round(dist, 2),
                "gain_ab_db": round(float(gains[0]), 2), "gain_ba_db": round(float(gains[1]), 2),
                "mean_gain_db": round(float(channel.mean_gain_db(
                    [ground_pos, [n, e, -d]])[0, 0, 1]), 2),
                "rssi": getattr(last_rs, "rssi", None),
                "remrssi": getattr(last_rs, "remrssi", None),
                "noise": getattr(last_rs, "noise", None),
                "remnoise": getattr(last_rs, "remnoise", None),
                "txbuf": getattr(last_rs, "txbuf", None),
                "packets_lost_ab": ca.packets_lost, "packets_lost_ba": cb.packets_lost,
            })
            next_row = t + 1.0
            ground_tlog.flush()
            vehicle_tap.tlog.flush()  # type: ignore[union-attr]
        if gcs.state == "done" and duration_s is None:
            break
        t = round(t + STEP_S, 9)
    ground_tlog.close()
    vehicle_tap.tlog.close()  # type: ignore[union-attr]
    wall = time.perf_counter() - wall0

    write_metrics(out, rows)
    files = ["ground.tlog", "vehicle.tlog", "metrics.json", "metrics.csv", "report.json"]
    if _plot(out / "radio.png", rows):
        files.append("radio.png")
    counters = {s: vars(link.counters(s)) for s in ("a", "b")}
    data = {
        "seed": seed, "simulated_s": t, "wall_s": wall, "realtime_factor": t / max(wall, 1e-9),
        "final_state": gcs.state, "max_distance_m": max_dist, "events": gcs.events,
        "radio_status": radio_stats(out / "ground.tlog", vehicle_sysid=1),
        "link": counters, "files": files,
    }
    (out / "report.json").write_text(json.dumps(data, indent=1, default=float))
    return DemoReport(out, data)


def _plot(path: Path, rows: list[dict[str, Any]]) -> bool:
    """rssi/remrssi against distance and time; False if matplotlib is unavailable."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # plotting is a convenience, never a reason to lose the run
        return False
    from radio_sim.units import sik_raw_from_gain_db

    r = [x for x in rows if x["rssi"] is not None]
    if not r:
        return False
    t = np.array([x["t_s"] for x in r])
    d = np.array([x["dist_m"] for x in r])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.semilogx(np.maximum(d, 1.0), [x["rssi"] for x in r], ".", ms=4, label="rssi (ground)")
    ax1.semilogx(np.maximum(d, 1.0), [x["remrssi"] for x in r], ".", ms=4,
                 label="remrssi (vehicle)")
    dd = np.geomspace(max(d.min(), 1.0), max(d.max(), 2.0), 50)
    model = np.asarray(sik_raw_from_gain_db(-31.7 - 35.0 * np.log10(dd), 20.0))
    ax1.semilogx(dd, model, "k--", lw=1, label="mean path loss at 20 dBm")
    ax1.set_xlabel("distance from the ground radio (m)")
    ax1.set_ylabel("SiK raw units")
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.plot(t, [x["rssi"] for x in r], lw=1, label="rssi")
    ax2.plot(t, [x["remrssi"] for x in r], lw=1, label="remrssi")
    ax2.plot(t, [x["noise"] for x in r], lw=1, label="noise")
    ax2b = ax2.twinx()
    ax2b.plot(t, d, "k:", lw=1)
    ax2b.set_ylabel("distance (m), dotted")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("SiK raw units")
    ax2.legend(fontsize=8, loc="upper right")
    fig.suptitle("mavswarm demo: RADIO_STATUS over an emulated SiK link")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
