"""Framing benchmark, as JSON: valid frames kept after noise, and the cost of the framing path.

``kept``: for each receiver (the agent's signed port and signed radio port, an unsigned port,
the ground station's signed link), 16 signed heartbeats fed after one fake MAVLink 2 header
announcing 255 bytes, and after each of ``--cases`` random garbage strings (1-700 bytes):
how many of the 16 came through (a radio port checks heartbeats but does not decode them:
counted by its ``ignored``), how many cases lost any, and how many frames were lost in all.
Goal: every valid frame kept in every case.

``speed``: microseconds per frame to cut and decode a recorded-like stream (positions, radio
reports, heartbeats, TUNNELs) through ``MavPort`` (unsigned, and signed as a radio port)
against pymavlink's own robust parser on the same bytes (with the key, when signed), in the
same run; ``ratio`` = ours / pymavlink's.

    python bench/framing.py [--cases 300] [--frames 20000] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import logging
import random
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_of, machine
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation.link import gcs_port
from onboard.agent import RADIO_PORT_FRAMING
from onboard.mavio import MavPort
from onboard.rssi import SIK_COMPID, SIK_SYSID
from onboard.signing import Signing, passphrase_key

M = mavlink2
KEY = passphrase_key("bench framing")
EPOCH = 1.75e9
LINK = 3


def receivers() -> dict[str, object]:
    return {
        "signed_port": lambda: MavPort(1, 191, signing=Signing(KEY, LINK), epoch_s=EPOCH),
        "signed_radio_port": lambda: MavPort(1, 191, signing=Signing.radio_port(KEY, LINK),
                                             epoch_s=EPOCH, **RADIO_PORT_FRAMING),
        "unsigned_port": lambda: MavPort(1, 191),
        "signed_gcs_link": lambda: gcs_port(key=KEY, link_id=LINK, epoch_s=EPOCH),
    }


def heartbeats(n: int, now: float) -> list[bytes]:
    tx = MavPort(7, 191, signing=Signing(KEY, LINK), epoch_s=EPOCH)
    out = []
    for _ in range(n):
        tx.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), now)
        out.append(tx.take())
    return out


def kept_after(rx: object, garbage: bytes, now: float) -> int:
    rx.feed(garbage, now)
    got = sum(len(rx.feed(f, now)) for f in heartbeats(16, now))
    return got + getattr(rx, "ignored", 0)


def bench_kept(cases: int, seed: int) -> dict[str, object]:
    rng = random.Random(seed)
    garbage = [rng.randbytes(rng.randint(1, 700)) for _ in range(cases)]
    fake = bytes([0xFD, 255, 0, 0, 0, 1, 1, 0, 0, 0])
    out: dict[str, object] = {}
    for name, make in receivers().items():
        lost = [16 - kept_after(make(), g, 10.0 + k) for k, g in enumerate(garbage)]
        out[name] = {"after_fake_255_byte_header": kept_after(make(), fake, 5.0),
                     "of": 16, "cases": cases,
                     "cases_losing_frames": sum(x > 0 for x in lost), "frames_lost": sum(lost)}
    out["all_kept"] = all(v["after_fake_255_byte_header"] == 16 and v["frames_lost"] == 0
                          for v in out.values())
    return out


def stream(n: int, signed: bool) -> bytes:
    tx = MavPort(2, 191, signing=Signing(KEY, LINK) if signed else None, epoch_s=EPOCH)
    radio = M.MAVLink(None, srcSystem=SIK_SYSID, srcComponent=SIK_COMPID)
    out = bytearray()
    for k in range(n):
        kind = k % 4
        if kind == 0:
            tx.send(M.MAVLink_global_position_int_message(k, 491_000_000, -1_230_000_000,
                                                          50_000, 20_000, 1, 2, 0, 900), k)
        elif kind == 1:
            out += M.MAVLink_radio_status_message(120, 40, 90, 20, 22, 0, 0).pack(radio)
            continue
        elif kind == 2:
            tx.send(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), k)
        else:
            tx.send(M.MAVLink_tunnel_message(0, 0, 0xA5A0, 20, bytes(range(20)) + bytes(108)),
                    k)
        out += tx.take()
    return bytes(out)


def bench_speed(n: int) -> dict[str, object]:
    out: dict[str, object] = {}
    for signed in (False, True):
        data = stream(n, signed)
        chunks = [data[i:i + 256] for i in range(0, len(data), 256)]   # serial-sized reads

        def pymavlink_alone(chunks: list[bytes] = chunks, signed: bool = signed) -> None:
            mav = M.MAVLink(None)
            mav.robust_parsing = True
            if signed:      # the same checks: signatures, and the radio's unsigned reports
                mav.signing.secret_key = KEY
                mav.signing.allow_unsigned_callback = lambda _m, msgid: msgid in (109, 166)
            for c in chunks:
                mav.parse_buffer(c)

        def ours(chunks: list[bytes] = chunks, signed: bool = signed) -> None:
            # signed: the signatures are checked, as on the agent's ports
            port = MavPort(1, 191, signing=Signing.radio_port(KEY, LINK) if signed else None,
                           epoch_s=EPOCH)
            for c in chunks:
                port.feed(c, 1.0)

        base = best_of(pymavlink_alone, repeat=3)
        mine = best_of(ours, repeat=3)
        out["signed" if signed else "unsigned"] = {
            "frames": n, "pymavlink_us_per_frame": round(base / n * 1e6, 2),
            "mavport_us_per_frame": round(mine / n * 1e6, 2), "ratio": round(mine / base, 3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    logging.disable(logging.WARNING)      # the noise is deliberate
    print(json.dumps({"machine": machine(), "kept": bench_kept(args.cases, args.seed),
                      "speed": bench_speed(args.frames)}, indent=1))


if __name__ == "__main__":
    main()
