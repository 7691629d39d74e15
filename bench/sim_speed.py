"""Fast-simulator benchmark, as JSON.

Real-time factor (simulated seconds per wall second) of the fast simulator for 1, 10 and 50
hovering vehicles on a Delaunay topology of SiK links, at the telemetry rates the companion asks
for (GLOBAL_POSITION_INT 4 Hz, SYS_STATUS and SYSTEM_TIME 1 Hz, heartbeats 1 Hz on every port);
pymavlink frames packed+parsed per second; and, from ``harness_connect.py``, the networked
harness's seconds until a pymavlink client has a heartbeat and a position from each of 1, 10
and 50 vehicles (``--no-harness`` skips it).  The baseline of a real-time factor is the wall
clock itself; the vehicle-alone case (no links, no companion) is measured in the same run to show
what the radio emulation costs.  Goals on one core: >= 500x for 10 vehicles, >= 50x for 50.

    python bench/sim_speed.py [--quick] [--profile N]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness_connect
from _common import machine
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.fastsim import FastSim
from sitl.scenario import grid_scenario
from sitl.vehicle import SimVehicle, VehicleConfig

GOALS = {1: None, 10: 500.0, 50: 50.0}
WARMUP_S = 25.0   # arm and climb to 20 m before measuring the hover


def bench_team(n: int, sim_s: float) -> dict[str, object]:
    sc = grid_scenario(n, seed=n) if n > 1 else grid_scenario(2, seed=1)
    if n == 1:
        # One vehicle and nothing else: keep the base station out of the picture.
        sc.vehicles = [sc.vehicles[1]]
        sc.links = []
    t0 = time.perf_counter()
    sim = FastSim(sc)
    build = time.perf_counter() - t0
    sim.run_until(WARMUP_S)
    ev0 = sim.events
    t0 = time.perf_counter()
    sim.run_until(WARMUP_S + sim_s)
    wall = time.perf_counter() - t0
    s = sim.summary()
    goal = GOALS.get(n)
    return {"vehicles": len(sim.vehicles), "nodes": len(sc.vehicles), "links": s["links"],
            "hovering": s["hovering"], "simulated_s": sim_s, "wall_s": wall,
            "realtime_factor": sim_s / wall, "events_per_wall_s": (sim.events - ev0) / wall,
            "build_s": build, "goal": goal,
            "ratio_to_goal": None if goal is None else (sim_s / wall) / goal}


def bench_vehicle_alone(sim_s: float) -> dict[str, float]:
    """One SimVehicle polled at its own deadlines, streaming the same telemetry, no radio."""
    v = SimVehicle(VehicleConfig(sysid=1))
    gcs = mavlink2.MAVLink(None, 255, 190)
    for mid, hz in ((33, 4.0), (1, 1.0), (2, 1.0)):
        v.receive_bytes(0, mavlink2.MAVLink_command_long_message(
            1, 1, 511, 0, mid, 1e6 / hz, 0, 0, 0, 0, 0).pack(gcs), 0.0)
    t = 0.0
    t0 = time.perf_counter()
    while t < sim_s:
        v.poll(t)
        t = v.next_deadline()
    wall = time.perf_counter() - t0
    return {"simulated_s": sim_s, "wall_s": wall, "realtime_factor": sim_s / wall}


def bench_pack_parse(n: int = 20000) -> dict[str, float]:
    mav = mavlink2.MAVLink(None, 1, 1)
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    msgs = [mavlink2.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9),
            mavlink2.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3),
            mavlink2.MAVLink_radio_status_message(100, 40, 90, 20, 18, 3, 1),
            mavlink2.MAVLink_sys_status_message(0, 0, 0, 500, 12000, 1500, 80, 0, 0, 0, 0, 0, 0)]
    t0 = time.perf_counter()
    frames = [msgs[i % 4].pack(mav) for i in range(n)]
    t1 = time.perf_counter()
    parsed = rx.parse_buffer(b"".join(frames)) or []
    t2 = time.perf_counter()
    assert len(parsed) == n
    return {"messages": n, "pack_per_s": n / (t1 - t0), "parse_per_s": n / (t2 - t1),
            "pack_and_parse_per_s": n / (t2 - t0)}


def profile_team(n: int, sim_s: float, top: int = 15) -> str:
    sim = FastSim(grid_scenario(n, seed=n))
    sim.run_until(WARMUP_S)
    pr = cProfile.Profile()
    pr.enable()
    sim.run_until(WARMUP_S + sim_s)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument("--profile", type=int, metavar="N", help="print a profile of N vehicles")
    ap.add_argument("--no-harness", action="store_true", help="skip the networked harness")
    args = ap.parse_args()
    if args.profile:
        print(profile_team(args.profile, 10.0))
        return
    scale = 0.25 if args.quick else 1.0
    t0 = time.perf_counter()
    teams = [bench_team(1, 120.0 * scale), bench_team(10, 60.0 * scale),
             bench_team(50, 30.0 * scale)]
    out = {
        "benchmark": "sim_speed",
        "machine": machine(),
        "teams": teams,
        "vehicle_alone": bench_vehicle_alone(120.0 * scale),
        "pymavlink": bench_pack_parse(),
        "harness_udp": None if args.no_harness else
        [harness_connect.run(n, "udp", 1.0) for n in (1, 10, 50)],
        "meets_goals": all(t["ratio_to_goal"] is None or t["ratio_to_goal"] >= 1.0
                           for t in teams),
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
