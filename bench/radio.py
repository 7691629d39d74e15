"""Radio benchmark: channel samples per second and SiK link emulation speed, as JSON.

Goals (issue "Foundation", one core): one all-pairs channel update of 200 nodes (19,900 links,
shadowing and fading) under 10 ms; one SiK link emulated at >= 100x real time at 57,600 baud with
MAVLink traffic and RADIO_STATUS injection.  Baselines measured in the same run: the channel
against a per-link evaluation of the same shadowing field (what one would write without the
matrix factorisation), the SiK link against real time.

    python bench/radio.py [--quick]
"""

from __future__ import annotations

import os

# Goals are stated for one core: pin BLAS/OpenMP threads before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, machine
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from radio_sim.channel import ChannelModel
from radio_sim.sik import SikLink

GOAL_200_MS = 10.0
GOAL_SIK_REALTIME = 100.0


def bench_channel(n: int, repeat: int) -> dict[str, float]:
    rng = np.random.default_rng(n)
    pos = rng.uniform(0.0, 1000.0, (n, 2))
    ch = ChannelModel(n, seed=n)
    t = [0.0]

    def update() -> None:
        t[0] += 0.1
        pos[:] += rng.normal(0.0, 0.5, pos.shape)  # nodes move: no caching can help
        ch.gains_db(t[0], pos)

    update()
    dt = best_of(update, repeat=repeat, number=5)
    # Baseline: the same field, each undirected link evaluated on its own feature sum.
    iu = np.triu_indices(n, 1)
    sh = ch.shadowing
    base = best_of(lambda: sh.pairs_db(pos[iu[0]], pos[iu[1]]), repeat=max(1, repeat // 2))
    links = n * (n - 1) // 2
    return {"nodes": n, "links": links, "update_ms": dt * 1e3,
            "link_samples_per_s": links / dt, "directed_samples_per_s": 2 * links / dt,
            "baseline_per_link_shadowing_ms": base * 1e3,
            "speedup_vs_per_link_shadowing": base / dt}


def _telemetry(sim_s: float, rate_scale: float) -> list[tuple[float, str, bytes]]:
    """A pre-packed schedule of MAVLink traffic: (time, side, frame).

    Vehicle -> ground at ArduPilot-like rates (HEARTBEAT 1 Hz, GLOBAL_POSITION_INT and ATTITUDE
    10 Hz, VFR_HUD 4 Hz, SYS_STATUS 2 Hz: about 1.1 kB/s); ground -> vehicle HEARTBEAT 1 Hz and
    a position setpoint at 4 Hz.  ``rate_scale`` multiplies every stream rate except heartbeats.
    """
    veh = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    streams = [
        ("b", 1.0, lambda t: mavlink2.MAVLink_heartbeat_message(2, 3, 217, 4, 4, 3).pack(veh)),
        ("b", 10.0 * rate_scale, lambda t: mavlink2.MAVLink_global_position_int_message(
            int(t * 1e3), 492574000, -1232432000, 100000, 20000, 10, 5, 0, 9000).pack(veh)),
        ("b", 10.0 * rate_scale, lambda t: mavlink2.MAVLink_attitude_message(
            int(t * 1e3), 0.01, -0.02, 1.5, 0.0, 0.0, 0.0).pack(veh)),
        ("b", 4.0 * rate_scale, lambda t: mavlink2.MAVLink_vfr_hud_message(
            5.0, 5.0, 90, 50, 20.0, 0.0).pack(veh)),
        ("b", 2.0 * rate_scale, lambda t: mavlink2.MAVLink_sys_status_message(
            0, 0, 0, 500, 12000, 1500, 80, 0, 0, 0, 0, 0, 0).pack(veh)),
        ("a", 1.0, lambda t: mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs)),
        ("a", 4.0 * rate_scale, lambda t: mavlink2.MAVLink_set_position_target_global_int_message(
            int(t * 1e3), 1, 1, 6, 0b111111111000, 492574000, -1232432000, 20.0,
            0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)),
    ]
    sched = []
    for k, (side, hz, make) in enumerate(streams):
        n = int(sim_s * hz)
        for i in range(n):
            t = (i + 0.01 * k) / hz
            sched.append((t, side, make(t)))
    sched.sort(key=lambda x: x[0])
    return sched


def bench_sik(sim_s: float, rate_scale: float, step_s: float = 0.02) -> dict[str, float]:
    sched = _telemetry(sim_s, rate_scale)
    link = SikLink(seed=1)
    link.set_channel(0.0, -95.0, -95.0)   # about 300 m at the default path loss: a good link
    offered = {"a": 0, "b": 0}
    delivered = {"a": 0, "b": 0}
    reports = 0
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    i = 0
    t = 0.0
    t0 = time.perf_counter()
    while t <= sim_s:
        while i < len(sched) and sched[i][0] <= t:
            _, side, frame = sched[i]
            offered[side] += len(frame)
            link.send(side, frame, t)
            i += 1
        link.advance(t)
        for side in ("a", "b"):
            data = link.receive(side)
            delivered[side] += len(data)
            if side == "a" and data:
                reports += sum(1 for m in parser.parse_buffer(data) or []
                               if m.get_type() == "RADIO_STATUS")
        t += step_s
    wall = time.perf_counter() - t0
    return {"simulated_s": sim_s, "wall_s": wall, "realtime_factor": sim_s / wall,
            "offered_bytes_per_sim_s": (offered["a"] + offered["b"]) / sim_s,
            "delivered_bytes": delivered["a"] + delivered["b"],
            "emulated_bytes_per_wall_s": (delivered["a"] + delivered["b"]) / wall,
            "radio_status_reports_at_ground": reports,
            "ratio_to_goal": (sim_s / wall) / GOAL_SIK_REALTIME}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    repeat = 3 if args.quick else 10
    t0 = time.perf_counter()
    channel = [bench_channel(n, repeat) for n in (10, 50, 200)]
    c200 = channel[-1]
    sim_s = 120.0 if args.quick else 600.0
    sik = {"telemetry": bench_sik(sim_s, 1.0), "saturated_3x": bench_sik(sim_s / 2, 3.0)}
    out = {
        "benchmark": "radio",
        "machine": machine(),
        "channel": channel,
        "goal_channel_200_nodes_ms": GOAL_200_MS,
        "channel_200_nodes_ratio_to_goal": c200["update_ms"] / GOAL_200_MS,
        "channel_200_nodes_meets_goal": c200["update_ms"] < GOAL_200_MS,
        "sik_link": sik,
        "goal_sik_realtime_factor": GOAL_SIK_REALTIME,
        "sik_meets_goal": min(v["realtime_factor"] for v in sik.values()) >= GOAL_SIK_REALTIME,
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
