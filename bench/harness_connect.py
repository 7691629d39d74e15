"""Networked harness benchmark: time until a pymavlink client sees every vehicle, as JSON.

For 1 (the baseline), 10 and 50 simulated vehicles, ``mavswarm sitl --vehicles N`` is started as
a subprocess on free loopback ports, and one pymavlink client opens a connection to every
vehicle and waits for a HEARTBEAT and a GLOBAL_POSITION_INT with a GPS fix from each.  Times are
wall seconds from spawning the harness process (Python start-up and imports included):

* ``endpoints_s``: the endpoints file exists (every socket listens);
* ``all_heartbeats_s`` / ``all_positions_s``: the client has heard from every vehicle / has a
  position from every vehicle.  These are floored by the vehicles themselves, not the harness:
  HEARTBEAT is 1 Hz (the one due at boot finds no client yet, so the first heard is at 1 s),
  and GLOBAL_POSITION_INT carries a position once the EKF origin is set, at 2 s of simulated
  time with the default warm-up.  ``vs_1_vehicle`` compares with the 1-vehicle run.

``udp``: the client uses the UDP GCS ports, which stream at boot (as behind MAVProxy); ``tcp``:
SERIAL0 ports, where the client must ask (SET_MESSAGE_INTERVAL), as with real SITL.  Then, with
all N clients attached, the harness's CPU use over a few seconds (``harness_cpu_fraction``,
1.0 = one core).  Goal (issue 3): 50 vehicles all connected in < 10 s.

    python bench/harness_connect.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

M = mavlink2
REPO = Path(__file__).resolve().parents[1]
GOAL_50_S = 10.0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(n: int, kind: str, cpu_window_s: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        ep_path = Path(tmp) / "endpoints.json"
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl.cli", "sitl", "--vehicles", str(n), "--tcp-base", "0",
             "--udp-base", "0", "--link-base", "0", "--out", str(Path(tmp) / "run"),
             "--endpoints", str(ep_path)], cwd=REPO, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        conns = []
        try:
            while not ep_path.exists():
                if proc.poll() is not None or time.monotonic() - t0 > 60:
                    raise RuntimeError("harness did not start")
                time.sleep(0.01)
            t_ep = time.monotonic() - t0
            ep = json.loads(ep_path.read_text())
            sel = selectors.DefaultSelector()
            for v in ep["vehicles"]:
                c = mavutil.mavlink_connection(v[kind], source_system=255, source_component=190)
                conns.append(c)
                sel.register(c.port.fileno(), selectors.EVENT_READ, (c, v["sysid"]))
                c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if kind == "tcp":
                    c.mav.command_long_send(v["sysid"], 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 250_000,
                                            0, 0, 0, 0, 0)
            hb: set[int] = set()
            pos: set[int] = set()
            t_hb = t_pos = None
            last_hb = time.monotonic()
            while len(pos) < n:
                if time.monotonic() - t0 > 60:
                    raise RuntimeError(f"only {len(pos)} of {n} positions after 60 s")
                if time.monotonic() - last_hb > 1.0:
                    for c in conns:  # a ground station's 1 Hz heartbeat
                        c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                    last_hb = time.monotonic()
                for key, _ in sel.select(0.1):
                    c, sysid = key.data
                    while (m := c.recv_match(blocking=False)) is not None:
                        if m.get_srcSystem() != sysid:
                            continue
                        if m.get_type() == "HEARTBEAT":
                            hb.add(sysid)
                        elif m.get_type() == "GLOBAL_POSITION_INT" and m.lat != 0:
                            pos.add(sysid)
                if t_hb is None and len(hb) == n:
                    t_hb = time.monotonic() - t0
            t_pos = time.monotonic() - t0
            cpu0, w0 = _cpu_s(proc.pid), time.monotonic()
            end = w0 + cpu_window_s
            while time.monotonic() < end:  # keep draining so the sockets do not back up
                for key, _ in sel.select(0.1):
                    c, _sysid = key.data
                    while c.recv_match(blocking=False) is not None:
                        pass
            cpu = (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - w0)
        finally:
            for c in conns:
                c.close()
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    return {"vehicles": n, "endpoints_s": round(t_ep, 3), "all_heartbeats_s": round(t_hb, 3),
            "all_positions_s": round(t_pos, 3), "harness_cpu_fraction": round(cpu, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="UDP only, short CPU window")
    args = ap.parse_args()
    window = 2.0 if args.quick else 5.0
    kinds = ["udp"] if args.quick else ["udp", "tcp"]
    result: dict[str, object] = {"machine": machine(), "goal_50_vehicles_s": GOAL_50_S}
    for kind in kinds:
        rows = [run(n, kind, window) for n in (1, 10, 50)]
        result[kind] = rows
        base = rows[0]["all_positions_s"]
        for r in rows:
            r["vs_1_vehicle"] = round(r["all_positions_s"] / base, 2)
    result["goal_met"] = all(r["all_positions_s"] < GOAL_50_S
                             for k in kinds for r in result[k] if r["vehicles"] == 50)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
