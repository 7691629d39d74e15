"""The fast simulator: a discrete-event scheduler with a virtual clock.

Vehicles (``sitl.vehicle.SimVehicle``), SiK radio pairs (``radio_sim.sik.SikLink``), the
channel truth (``radio_sim.channel.ChannelModel``) and the endpoints on each vehicle's companion
computer (the scripted ``sitl.companion.HoverCompanion`` here; the onboard agent plugs in the
same way) are plain sans-IO objects.  The scheduler keeps a heap of their next deadlines and
runs whichever is due; bytes one object emits are delivered to the object wired to it at the
same virtual instant (the companion's autopilot link is a local serial/UDP hop; all the radio's
delay, loss and throughput come from the SiK emulation).  Every message on every wire is a real
MAVLink 2 frame.

Determinism: the order of events is fixed by (time, object number), every random process is
seeded from the scenario's seed, and nothing reads the wall clock, so the same scenario and seed
produce byte-identical tlogs.

Wiring for a scenario (node index = vehicle order):

- each mobile vehicle: ``SimVehicle`` port 2 (SERIAL2, the usual companion-computer port)
  <-> its companion's ``autopilot`` port;
- each link (i, j) of the topology: one ``SikLink``, side ``a`` at i's companion (port
  ``link<i>-<j>``), side ``b`` at j's;
- fixed nodes (base stations) have a companion with radio ports but no vehicle;
- every ``channel_step_s`` the true positions go through the channel and each link gets its
  two directions' gains.

Interference (``[channel] shared_band = true``, the paper's Section V / Fig. 3; off by default,
when every link is its own SiK pair on its own channel): all radios share one band and hop over
its ``num_channels`` channels (``[radio] num_channels``, SiK's S10) as SiK pairs with different
NETIDs do, so at each channel step every receiver also gets, as ``SikLink.set_channel``'s
interference, the full power ``p_k h_kj`` of each radio of another link that
``sitl.shared_band.HoppingBand`` draws as on the air on the receiver's channel for the step
(probability ``d_k / num_channels``), and nothing from the others: the packets lost are those
of whole-packet collisions, not a steady SINR shift (``sitl.shared_band`` says why, and what the
step draws cost).  ``p_k`` is that radio's current TXPOWER (agents change it by AT command),
``h_kj`` the channel truth's gain from its node to the receiver's node at this step, ``d_k``
its duty cycle over the last step (``SikLink.airtime_s`` increase / step length, in [0, 1]; 0
at the first step).  Radios on the receiving node itself are left out, as in the planner's
"physical" model: a node does not receive on the band while one of its own radios sends on it
(half duplex).  No listen-before-talk.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from onboard.tlog import TlogFiles
from radio_sim.sik import SikLink
from sitl.companion import AUTOPILOT, HoverCompanion
from sitl.scenario import Scenario, VehicleSpec
from sitl.shared_band import HoppingBand
from sitl.vehicle import SimVehicle, VehicleConfig, Warmup
from sitl.vehicle_geo import geodetic_to_ned

#: Vehicle serial port the companion computer is wired to.
COMPANION_PORT = 2
#: Default Unix time of virtual time 0 (tlog timestamps).
DEFAULT_EPOCH = 1_765_000_000.0
#: Physics ticks a vehicle may run without waking the scheduler (its outputs are all due at a
#: deadline it reports; the channel update brings every vehicle's true state up to date).
VEHICLE_BATCH_S = 1.0


class _Node:
    """Something with a deadline that the scheduler runs."""

    index: int = 0
    gen: int = 0
    #: deadline of this node's live heap entry (None: no live entry)
    queued: float | None = None

    def deadline(self) -> float:
        raise NotImplementedError

    def run(self, sim: FastSim, now: float) -> None:
        raise NotImplementedError


class _VehicleNode(_Node):
    def __init__(self, vehicle: SimVehicle) -> None:
        self.vehicle = vehicle
        self.companion: _CompanionNode | None = None

    def deadline(self) -> float:
        return self.vehicle.next_deadline()

    def run(self, sim: FastSim, now: float) -> None:
        out = self.vehicle.poll(now)
        data = out.get(COMPANION_PORT)
        if data and self.companion is not None:
            self.companion.companion.deliver(AUTOPILOT, data, now)
            sim.touch(self.companion)


class _LinkNode(_Node):
    def __init__(self, link: SikLink, a: int, b: int) -> None:
        self.link = link
        self.ends: dict[str, tuple[_CompanionNode, str]] = {}
        self.nodes = (a, b)

    def deadline(self) -> float:
        d = self.link.next_deadline()
        return math.inf if d is None else d

    def run(self, sim: FastSim, now: float) -> None:
        self.link.advance(now)
        for side, (comp, port) in self.ends.items():
            data = self.link.receive(side)
            if data:
                comp.companion.deliver(port, data, now)
                sim.touch(comp)


class _CompanionNode(_Node):
    def __init__(self, companion: HoverCompanion) -> None:
        self.companion = companion
        self.vehicle: _VehicleNode | None = None
        self.links: dict[str, tuple[_LinkNode, str]] = {}
        self.wires: dict[str, tuple[_EndpointNode, str]] = {}
        self.unwired_bytes = 0

    def deadline(self) -> float:
        return self.companion.deadline()

    def run(self, sim: FastSim, now: float) -> None:
        for port, data in self.companion.run(now).items():
            if port == AUTOPILOT:
                if self.vehicle is not None:
                    self.vehicle.vehicle.receive_bytes(COMPANION_PORT, data, now)
                    sim.touch(self.vehicle)
            elif port in self.links:
                link, side = self.links[port]
                link.link.send(side, data, now)
                sim.touch(link)
            elif port in self.wires:
                ep, ep_port = self.wires[port]
                ep.endpoint.deliver(ep_port, data, now)
                sim.touch(ep)
            else:
                self.unwired_bytes += len(data)   # a port nothing is plugged into


class _EndpointNode(_Node):
    """Another sans-IO endpoint (e.g. a ground station) wired to companions' ports."""

    def __init__(self, endpoint: Any) -> None:
        self.endpoint = endpoint
        self.wires: dict[str, tuple[_CompanionNode, str]] = {}

    def deadline(self) -> float:
        return self.endpoint.deadline()

    def run(self, sim: FastSim, now: float) -> None:
        for port, data in self.endpoint.run(now).items():
            wire = self.wires.get(port)
            if wire is not None:
                wire[0].companion.deliver(wire[1], data, now)
                sim.touch(wire[0])


class _ChannelNode(_Node):
    def __init__(self, step_s: float) -> None:
        self.step_s = step_s
        self.next = 0.0

    def deadline(self) -> float:
        return self.next

    def run(self, sim: FastSim, now: float) -> None:
        sim.update_channel(now)
        self.next = now + self.step_s


class _TimerNode(_Node):
    def __init__(self) -> None:
        self.timers: list[tuple[float, int, Callable[[float], None]]] = []
        self._seq = 0

    def add(self, t: float, fn: Callable[[float], None]) -> None:
        heapq.heappush(self.timers, (t, self._seq, fn))
        self._seq += 1

    def deadline(self) -> float:
        return self.timers[0][0] if self.timers else math.inf

    def run(self, sim: FastSim, now: float) -> None:
        while self.timers and self.timers[0][0] <= now:
            _, _, fn = heapq.heappop(self.timers)
            fn(now)


#: Opens one endpoint's tlogs in the run directory, named ``<prefix><port>.tlog``; the
#: simulator flushes and closes them (the endpoints only write frames).
TlogOpener = Callable[[str], TlogFiles]
#: Builds the endpoint on a vehicle's companion computer:
#: (spec, radio port name -> neighbour id, tlog opener or None, epoch) -> endpoint.
CompanionFactory = Callable[[VehicleSpec, dict[str, int], TlogOpener | None, float], Any]


class FastSim:
    """A scenario's team on the virtual clock; :meth:`run_until` advances it.

    ``companion`` builds each vehicle's endpoint (default: ``HoverCompanion``); it must offer
    ``deadline()``, ``run(now) -> {port: bytes}`` and ``deliver(port, data, now)``, with an
    ``"autopilot"`` port and one port per radio link; it writes its tlogs through the opener it
    is handed, and the simulator flushes and closes them.
    """

    def __init__(self, scenario: Scenario, run_dir: str | Path | None = None,
                 channel_step_s: float = 0.1, epoch_s: float = DEFAULT_EPOCH,
                 takeoff: bool = True, streams: dict[int, float] | None = None,
                 companion: CompanionFactory | None = None,
                 warmup: Warmup | None = None) -> None:
        """``warmup``: the vehicles' start-up timeline (default: ``Warmup()``, a short one;
        ``sitl.vehicle.REALISTIC_WARMUP`` for real SITL's)."""
        if getattr(scenario, "personality", "arducopter") != "arducopter":
            from onboard.config import ConfigError

            raise ConfigError(scenario.source, "personality", "\"arducopter\" on the fast "
                                "simulator, whose agents fly the pymavlink backend (ArduPilot); "
                                "a PX4 team flies in real time: mavswarm mission")
        self.scenario = scenario
        self.now = 0.0
        self.run_dir = Path(run_dir) if run_dir is not None else None
        seeds = np.random.SeedSequence(scenario.seed)
        link_seeds = seeds.spawn(len(scenario.links))
        vehicle_seeds = seeds.generate_state(len(scenario.vehicles))
        self.channel = scenario.channel_model()
        self._nodes: list[_Node] = []
        self._heap: list[tuple[float, int, int]] = []

        ports = scenario.radio_ports()
        self.epoch_s = epoch_s
        self.tlog_files: list[TlogFiles] = []
        if self.run_dir is not None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        opener = None if self.run_dir is None else self._open_tlogs
        self.vehicles: dict[int, SimVehicle] = {}
        self._vehicle_nodes: list[_VehicleNode] = []
        self.companions: dict[int, Any] = {}
        self._fixed_pos: dict[int, np.ndarray] = {}
        comp_nodes: dict[int, _CompanionNode] = {}
        for k, spec in enumerate(scenario.vehicles):
            if companion is not None:
                comp = companion(spec, ports[spec.id], opener, epoch_s)
            else:
                comp = HoverCompanion(spec.sysid, list(ports[spec.id]),
                                      altitude_m=spec.altitude_m, streams=streams,
                                      takeoff=takeoff and not spec.fixed,
                                      tlogs=None if opener is None
                                      else opener(f"vehicle{spec.sysid}-"))
            cnode = _CompanionNode(comp)
            self.companions[spec.id] = comp
            comp_nodes[spec.id] = cnode
            if spec.fixed:
                self._fixed_pos[spec.id] = np.array([spec.east_m, spec.north_m,
                                                     spec.altitude_m])
            else:
                v = SimVehicle(VehicleConfig(sysid=spec.sysid, home=scenario.home_of(spec.id),
                                             seed=int(vehicle_seeds[k]),
                                             epoch_unix=epoch_s, ports=3,
                                             warmup=warmup or Warmup(),
                                             batch_s=VEHICLE_BATCH_S))
                self.vehicles[spec.id] = v
                vnode = _VehicleNode(v)
                self._vehicle_nodes.append(vnode)
                vnode.companion, cnode.vehicle = cnode, vnode
                self._add(vnode)
            self._add(cnode)
        self._links: list[_LinkNode] = []
        params_a, params_b = scenario.sik_params("a"), scenario.sik_params("b")
        for (a, b), ss in zip(scenario.links, link_seeds, strict=True):
            lnode = _LinkNode(SikLink(params_a, params_b,
                                      seed=int(ss.generate_state(1)[0])),
                              scenario.index(a), scenario.index(b))
            port = f"link{a}-{b}"
            lnode.ends = {"a": (comp_nodes[a], port), "b": (comp_nodes[b], port)}
            comp_nodes[a].links[port] = (lnode, "a")
            comp_nodes[b].links[port] = (lnode, "b")
            self._links.append(lnode)
            self._add(lnode)
        self._add(_ChannelNode(channel_step_s))
        self._timers = _TimerNode()
        self._add(self._timers)
        self._comp_nodes = comp_nodes
        self.shared_band = scenario.shared_band
        #: interference (mW) at each link's two receivers (columns a, b) from the last channel
        #: step; None until the first step or without a shared band
        self.interference_mw: np.ndarray | None = None
        #: the hopping draws of the shared band (None without one)
        self.band: HoppingBand | None = None
        if self.shared_band:
            ends = np.array([ln.nodes for ln in self._links], dtype=np.intp).reshape(-1, 2)
            self.band = HoppingBand(ends, params_a.num_channels, scenario.seed)
            self._air = np.zeros(ends.shape)
            self._air_t: float | None = None
        self.endpoints: list[Any] = []
        self.events = 0

    def add_endpoint(self, endpoint: Any, wires: dict[str, tuple[int, str]]) -> None:
        """Wire another sans-IO endpoint (``deadline``, ``run``, ``deliver``, ``flush``,
        ``close``) to companions: its port -> (vehicle id, that companion's port).  Bytes go
        both ways at the same virtual instant (a wired or local network hop)."""
        node = _EndpointNode(endpoint)
        for port, (vid, cport) in wires.items():
            cnode = self._comp_nodes[vid]
            node.wires[port] = (cnode, cport)
            cnode.wires[cport] = (node, port)
        self.endpoints.append(endpoint)
        self._add(node)

    def at(self, t: float, fn: Callable[[float], None]) -> None:
        """Call ``fn(now)`` at virtual time ``t`` (e.g. an event source announcing ``Z^k``)."""
        self._timers.add(t, fn)
        self.touch(self._timers)

    @property
    def links(self) -> list[SikLink]:
        """The radio pairs, in the scenario's link order."""
        return [n.link for n in self._links]

    def _add(self, node: _Node) -> None:
        node.index = len(self._nodes)
        self._nodes.append(node)
        self.touch(node)

    def touch(self, node: _Node) -> None:
        """Re-read a node's deadline after something happened to it."""
        d = node.deadline()
        d = max(d, self.now)
        if d == node.queued:
            return  # its live entry already says so
        node.gen += 1
        node.queued = None
        if d < math.inf:
            heapq.heappush(self._heap, (d, node.index, node.gen))
            node.queued = d

    def positions(self) -> np.ndarray:
        """True positions (east, north, up) of every node in the shared frame."""
        out = np.empty((len(self.scenario.vehicles), 3))
        origin = self.scenario.origin
        for k, spec in enumerate(self.scenario.vehicles):
            if spec.fixed:
                out[k] = self._fixed_pos[spec.id]
            else:
                p = self.vehicles[spec.id].position
                n, e, d = geodetic_to_ned(origin, p.lat, p.lon, p.alt)
                out[k] = (e, n, -d)
        return out

    def update_channel(self, now: float) -> None:
        """Sample the channel at the current positions and hand each link its gains."""
        for vnode in self._vehicle_nodes:
            vnode.vehicle.advance(now)   # batched physics: bring the true state up to now
            self.touch(vnode)
        g = self.channel.gains_db(now, self.positions())[0]
        if self.shared_band:
            self._update_shared_band(now, g)
            return
        for lnode in self._links:
            i, j = lnode.nodes
            lnode.link.set_channel(now, float(g[i, j]), float(g[j, i]))  # advances to now
            self.touch(lnode)

    def _update_shared_band(self, now: float, g: np.ndarray) -> None:
        """``update_channel`` on one shared band: gains plus the other links' radios that hit
        each receiver during the next step (``HoppingBand``)."""
        links = self._links
        for lnode in links:
            lnode.link.advance(now)   # every radio's air time up to now, before any is used
        air = np.array([[ln.link.airtime_s(s) for s in ("a", "b")] for ln in links])
        dbm = np.array([[ln.link.tx_power(s) for s in ("a", "b")] for ln in links], dtype=float)
        if self._air_t is None or now <= self._air_t:
            duty = np.zeros(air.shape)
        else:
            duty = np.clip((air - self._air) / (now - self._air_t), 0.0, 1.0)
        self._air, self._air_t = air, now
        i_mw = self.band.interference_mw(g, dbm, duty)
        self.interference_mw = i_mw
        for lnode, (ia, ib) in zip(links, i_mw.tolist(), strict=True):
            i, j = lnode.nodes
            lnode.link.set_channel(now, float(g[i, j]), float(g[j, i]),
                                   10.0 * math.log10(ia) if ia > 0.0 else None,
                                   10.0 * math.log10(ib) if ib > 0.0 else None)
            self.touch(lnode)

    def run_until(self, t_end: float) -> None:
        """Run every event up to and including virtual time ``t_end``."""
        heap, nodes = self._heap, self._nodes
        flush_at = math.floor(self.now) + 1.0
        while heap and heap[0][0] <= t_end:
            t, idx, gen = heapq.heappop(heap)
            node = nodes[idx]
            if gen != node.gen:
                continue
            node.queued = None
            self.now = t
            node.run(self, t)
            self.events += 1
            self.touch(node)
            if t >= flush_at:
                self.flush()
                flush_at = math.floor(t) + 1.0
        self.now = max(self.now, t_end)

    def _open_tlogs(self, prefix: str) -> TlogFiles:
        assert self.run_dir is not None
        files = TlogFiles(self.run_dir, prefix, self.epoch_s)
        self.tlog_files.append(files)
        return files

    def flush(self) -> None:
        """Flush every tlog (the run directory stays readable if the process dies)."""
        for f in self.tlog_files:
            f.flush()
        for c in self.endpoints:
            c.flush()

    def close(self) -> None:
        """Flush and close the outputs."""
        for f in self.tlog_files:
            f.close()
        for c in self.endpoints:
            c.close()

    def summary(self) -> dict[str, Any]:
        """A few numbers about the run so far."""
        return {
            "t_s": self.now, "events": self.events,
            "hovering": sum(bool(getattr(c, "hovering", False))
                            for c in self.companions.values()),
            "vehicles": len(self.vehicles), "links": len(self._links),
            "radio_reports": sum(st.reports for c in self.companions.values()
                                 for st in getattr(c, "radio", {}).values()),
        }
