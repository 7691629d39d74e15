"""A stand-in for ArduPilot's ``arducopter`` SITL binary, for tests on machines without one.

It takes the flags the harness passes (``-w --model M --speedup S -I N --home LAT,LON,ALT,YAW
--defaults a.parm[,b.parm] --sysid N [--base-port P]``) and behaves as real SITL does where a
client can tell (docs/design.md, "Real ArduCopter SITL, as measured"): MAVLink 2 on TCP
``base + 10 N`` (SERIAL0) and ``+2``/``+3`` (SERIAL1/2), one client per port, the simulation (a
``sitl.vehicle.SimVehicle``) boots only when the first client connects to SERIAL0, nothing but
HEARTBEAT is streamed until asked, ``eeprom.bin`` and ``logs/`` appear in the working directory,
SITL-like lines on stdout.  Unknown flags print a usage and exit 1, as SITL does.  It binds
127.0.0.1 only.

``FAKE_ARDUCOPTER_EXIT=N`` makes it exit with status N right after parsing (a broken build).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from pathlib import Path

from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_geo import Geodetic


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="arducopter", add_help=False)
    p.add_argument("-w", "--wipe", action="store_true")
    p.add_argument("-M", "--model", required=True)
    p.add_argument("-s", "--speedup", type=float, default=1.0)
    p.add_argument("-I", "--instance", type=int, default=0)
    p.add_argument("-O", "--home", default="-35.363261,149.165230,584,353")
    p.add_argument("--defaults", default="")
    p.add_argument("--sysid", type=int, default=None)
    p.add_argument("--base-port", type=int, default=None)
    try:
        return p.parse_args(argv)
    except SystemExit:
        print("Options:\n\t--home HOME ...", flush=True)
        sys.exit(1)


def read_defaults(spec: str) -> dict[str, float]:
    """``NAME VALUE`` or ``NAME,VALUE`` lines; ``#`` comments."""
    out: dict[str, float] = {}
    for path in filter(None, spec.split(",")):
        for line in Path(path).read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            name, value = line.replace(",", " ").split()[:2]
            out[name] = float(value)
    return out


class Serial(asyncio.Protocol):
    """One TCP serial port: one client at a time."""

    def __init__(self, sim: Sim, port: int) -> None:
        self.sim = sim
        self.port = port
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        if self.sim.clients[self.port] is not None:
            transport.close()
            return
        self.transport = transport  # type: ignore[assignment]
        self.sim.clients[self.port] = self
        self.sim.connected(self.port)

    def data_received(self, data: bytes) -> None:
        self.sim.received(self.port, data)

    def connection_lost(self, exc: Exception | None) -> None:
        if self.sim.clients[self.port] is self:
            self.sim.clients[self.port] = None


class Sim:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        lat, lon, alt, yaw = (float(x) for x in args.home.split(","))
        params = read_defaults(args.defaults)
        if args.sysid is not None:
            params["SYSID_THISMAV"] = args.sysid
        self.config = VehicleConfig(sysid=int(params.get("SYSID_THISMAV", 1)),
                                    home=Geodetic(lat, lon, alt), heading_deg=yaw, ports=3)
        known = set(SimVehicle(self.config).param_names())
        self.config.params = {k: v for k, v in params.items() if k in known}
        self.vehicle: SimVehicle | None = None
        self.clients: list[Serial | None] = [None, None, None]
        self.loop = asyncio.get_running_loop()
        self.t0 = 0.0
        self.timer: asyncio.TimerHandle | None = None

    def now(self) -> float:
        return (self.loop.time() - self.t0) * self.args.speedup

    def connected(self, port: int) -> None:
        if port == 0 and self.vehicle is None:
            # the simulation starts with the first client on SERIAL0, as real SITL
            self.t0 = self.loop.time()
            self.vehicle = SimVehicle(self.config)
            print("Connection on serial port 0", flush=True)
            self.service()

    def received(self, port: int, data: bytes) -> None:
        if self.vehicle is not None:
            self.vehicle.receive_bytes(port, data, self.now())
            self.service()

    def service(self) -> None:
        v = self.vehicle
        if v is None:
            return
        for port, data in v.poll(self.now()).items():
            c = self.clients[port]
            if c is not None and c.transport is not None:
                c.transport.write(data)
        if self.timer is not None:
            self.timer.cancel()
        t = v.next_deadline()
        if t != float("inf"):
            self.timer = self.loop.call_at(self.t0 + t / self.args.speedup + 1e-4, self.service)


async def main(argv: list[str]) -> int:
    args = parse(argv)
    code = os.environ.get("FAKE_ARDUCOPTER_EXIT")
    if code:
        print(f"Vehicle model ({args.model}) not found", flush=True)
        return int(code)
    base = args.base_port if args.base_port is not None else 5760 + 10 * args.instance
    if args.wipe or not Path("eeprom.bin").exists():
        Path("eeprom.bin").write_bytes(b"\0" * 16384)
    Path("logs").mkdir(exist_ok=True)
    print(f"Started model {args.model} at {args.home} at speed {args.speedup:.1f}", flush=True)
    print("Starting sketch 'ArduCopter'", flush=True)
    sim = Sim(args)
    loop = asyncio.get_running_loop()
    servers = []
    for k, off in enumerate((0, 2, 3)):
        servers.append(await loop.create_server(lambda k=k: Serial(sim, k), "127.0.0.1",
                                                base + off))
        print(f"bind port {base + off} for SERIAL{k}", flush=True)
        print(f"Serial port {k} on TCP port {base + off}", flush=True)
    print("Waiting for connection ....", flush=True)
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    for s in servers:
        s.close()
    print("Exiting on signal", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main(sys.argv[1:])))
