"""Hostile input into the agent, the ground-station service, the simulated vehicle, and what
the station and the agent decode and load.

The seeded runs of ``tests.fuzz`` (3000 inputs per target here, signed and unsigned; 20,000 for
the agent in the slow tests; ``bench/fuzz.py`` runs 100,000), each held to the checks the bench
applies and, for the agent, to an unfuzzed run of the same rig and seed; hypothesis properties
of the decoders and of the planner's configuration and plan-file loaders; then one regression
test per bug the fuzzing found, and the agent's former issues as regression tests.  (The
framing properties are in ``tests/test_framing.py``.)
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import math
import random
import struct
import tomllib
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from groundstation import plan_io
from groundstation.planner import Band, Channel, FlowPlan, LinkPlan, Node, Plan
from onboard import protocol as proto
from onboard.agent import AUTOPILOT, EVENTS, Agent, AgentConfig
from onboard.geo import Geodetic
from onboard.mavio import MavPort
from onboard.rssi import SIK_COMPID, SIK_SYSID
from sitl.vehicle import SimVehicle, VehicleConfig
from tests.fuzz.agent_rig import AgentRig
from tests.fuzz.common import (
    MAX_FRAME,
    TRACED_GROWTH_BOUND,
    Check,
    Input,
    LogCounter,
    Report,
    checks,
    failed,
    lost_bound,
    run,
)
from tests.fuzz.frames import I32_MIN, Encoder, Hostile, SignedPeers
from tests.fuzz.gcs_rig import GCS_LINK_REFUSED, GcsRig
from tests.fuzz.targets import WARMUP_TICKS, evaluate, fuzz_target
from tests.fuzz.vehicle_rig import VehicleRig

M = mavlink2
N = 3000        # hostile inputs per target in the default run
SEED = 20261214
#: Kinds that can never be a valid frame, so each must leave at least one BAD_DATA behind.
INVALID_KINDS = ("random", "truncated", "bit_flipped", "wrong_crc", "length_lie", "unknown_id")


def _invalid_inputs(rep: Report) -> int:
    return sum(rep.kinds.get(k, 0) for k in INVALID_KINDS)


# ---------------------------------------------------------------------------------------------
# The seeded runs: each must pass the checks bench/fuzz.py applies (tests.fuzz.common.checks)
def _common(rig, rep: Report, base: Report | None = None) -> None:
    assert rep.inputs == N
    assert rep.exceptions == 0, [f.__dict__ for f in rep.failures[:3]]
    # every probe answered by its first valid frame (or, after a chance CRC match, the next),
    # nothing valid lost but to those, sizes under their caps, the rig's health figures
    cs = checks(rig, rep, base)
    assert not failed(cs), (failed(cs), rep.failures[:3])
    assert cs["probes"].value >= N // 500
    assert rep.logged_warnings > 0
    assert all(rep.kinds.get(k, 0) > 0 for k in INVALID_KINDS), rep.kinds


def _agent_runs(signed: bool) -> tuple[AgentRig, Report, Report]:
    """A fuzzed run, and the unfuzzed run of the same rig, seed, steps and probes."""
    warm = WARMUP_TICKS["agent"]
    rig = AgentRig(SEED, signed=signed)
    rep = run(rig, N, SEED, batch=500, warmup_ticks=warm)
    base = run(AgentRig(SEED, signed=signed), N, SEED, batch=500, warmup_ticks=warm,
                    hostile=False)
    return rig, rep, base


def _agent_keeps_pace(rig: AgentRig, rep: Report, base: Report) -> None:
    h, b = rep.health, base.health
    # unfuzzed: 2500 + 3000 ticks of 20 ms, periods of 29 s from t = 20 s, each one with its
    # Floodmin complete
    assert b["periods"] == (rig.now - 20.0) // rig.cfg.timing.period_s == 3
    assert b["floodmin_complete"] == b["periods"] and b["valid_frames_lost"] == {}
    # Fuzzed, the bounds of bench/fuzz.py: one period fewer at most (one cut short), Floodmin
    # complete in at least 90% of the baseline's periods (hostile Floodmin messages in a
    # neighbour's name may spoil a round; measured over 20,000 inputs, seeds 0-3, and 100,000,
    # seed 0, signed or not: every period complete, as unfuzzed)
    assert h["periods"] >= b["periods"] - 1
    assert h["floodmin_complete"] >= math.ceil(0.9 * b["floodmin_complete"])
    assert h["state"] in ("period", "ready") and h["vehicle_mode"] == "GUIDED"
    # nothing valid lost but to a chance CRC match (LOST_PER_INPUTS)
    assert sum(h["valid_frames_lost"].values()) <= lost_bound(N)
    assert h["valid_frames"] > 1000
    assert h["bad_frames_from_agent"] == 0          # what it sends stays clean (and signed)
    for name in ("autopilot", "events", "link1-2", "link1-3"):
        assert rep.max_sizes[f"parser_buf.{name}"] < MAX_FRAME   # the start of one frame


def test_agent_survives_hostile_input_and_keeps_flying_periods():
    # Mode spoofs from the autopilot port are left out: a heartbeat in another mode is a pilot
    # taking over, and the agent rightly stops its periods for it.
    rig, rep, base = _agent_runs(signed=False)
    _common(rig, rep, base)
    _agent_keeps_pace(rig, rep, base)
    bad = sum(v for k, v in rep.rejected.items() if k.startswith("bad_frames."))
    assert bad >= _invalid_inputs(rep)
    assert rep.rejected["bad_tunnel"] > 0
    assert sum(v for k, v in rep.rejected.items() if k.startswith("radio_invalid.")) > 0


def test_signed_agent_survives_hostile_input_and_keeps_flying_periods():
    # The swarm signs: neighbours and event source with the key, radio reports unsigned from
    # 51/68, the autopilot link unsigned; hostile frames also unsigned, with a wrong key,
    # replayed, or with the key from a source the port does not take.
    rig, rep, base = _agent_runs(signed=True)
    _common(rig, rep, base)
    _agent_keeps_pace(rig, rep, base)
    r, h = rep.rejected, rep.health
    radio_and_events = ("events", "link1-2", "link1-3")
    assert set(k.split(".")[1] for k in r if k.startswith("bad_signature.")) == \
        set(radio_and_events)                       # the autopilot port does not sign
    assert sum(r[f"unsigned_rejected.{p}"] for p in radio_and_events) >= rep.kinds["unsigned"]
    assert sum(r[f"bad_signature.{p}"] for p in radio_and_events) >= \
        rep.kinds["wrong_key"] + rep.kinds["replay"] > 0
    assert r["agent.foreign_source"] >= rep.kinds["forged_source"] > 0
    assert h["uncounted"] == {} and h["counted_inputs"] == sum(
        rep.kinds[k] for k in SignedPeers.KINDS)
    # the radios' reports were taken unsigned, everything else signed
    assert h["unsigned_ok"] >= 2 * round(rep.health["virtual_s"] - 1) and h["signed_ok"] > 0
    # absurd content signed by key holders still reaches the agent's decoders
    assert rep.rejected["bad_tunnel"] > 0 and r["agent.not_for_us"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("target", ["agent", "agent_signed"])
def test_agent_keeps_pace_with_an_unfuzzed_run_over_20000_inputs(target):
    v = evaluate(target, 20_000, seed=SEED)
    assert v.ok, failed(v.checks)
    h, b = v.report.health, v.baseline.health
    assert b["periods"] >= 14 and h["periods"] >= b["periods"] - 1
    assert h["floodmin_complete"] >= math.ceil(0.9 * b["floodmin_complete"])


def test_vehicle_survives_hostile_input_and_answers_every_port():
    rig = VehicleRig(SEED)
    rep = run(rig, N, SEED, batch=500, warmup_ticks=WARMUP_TICKS["vehicle"])
    _common(rig, rep)
    assert rep.rejected["bad_data"] >= _invalid_inputs(rep)
    assert rep.rejected["invalid"] > 0 and rep.rejected["refused"] > 0
    assert rep.rejected["not_for_us"] > 0
    h = rep.health
    assert h["bad_frames_from_vehicle"] == 0 and h["valid_frames_lost"] <= lost_bound(N)
    assert h["ports_answering_every_probe"] == rig.v.ports == 3
    # (bring-up is re-sent only when hostile commands have landed or disarmed it)
    assert h["bringups_sent"] >= 1 and h["valid_frames"] > 100


def test_signed_vehicle_survives_hostile_input_and_answers_every_port():
    # The vehicle keyed as stored, its peers signing with the port as the link id; on
    # SERIAL1/2 also unsigned, wrong-key and replayed frames (SERIAL0 takes anything)
    rig = VehicleRig(SEED, signed=True)
    rep = run(rig, N, SEED, batch=500, warmup_ticks=WARMUP_TICKS["vehicle"])
    _common(rig, rep)
    r, h = rep.rejected, rep.health
    assert r["unsigned_rejected.0"] == r["bad_signature.0"] == 0     # SERIAL0: anything goes
    assert r["unsigned_rejected.1"] + r["unsigned_rejected.2"] >= rep.kinds["unsigned"] > 0
    assert r["bad_signature.1"] + r["bad_signature.2"] >= \
        rep.kinds["wrong_key"] + rep.kinds["replay"] > 0
    assert h["uncounted"] == {} and h["counted_inputs"] == sum(
        rep.kinds[k] for k in ("unsigned", "wrong_key", "replay"))
    # what it sends is signed (the receivers hold the key), nothing valid lost
    assert h["bad_frames_from_vehicle"] == 0 and h["valid_frames_lost"] <= lost_bound(N)
    assert h["ports_answering_every_probe"] == 3 and h["signed_ok"] > h["valid_frames"]
    assert r["invalid"] > 0 and r["refused"] > 0     # absurd content from key holders


def _gcs_run(signed: bool) -> tuple[GcsRig, Report]:
    rig = GcsRig(SEED, signed=signed)
    try:
        return rig, run(rig, N, SEED, batch=500)
    finally:
        rig.close()


GCS_KINDS = ("xhat_storm", "xhat_nonfinite", "wrong_sysid", "ack_unknown", "fragmented",
             "mid_frame_reads", "random_fields", "absurd", "absurd_v1")


def _gcs_common(rig: GcsRig, rep: Report) -> None:
    assert rep.inputs == N
    assert rep.exceptions == 0, [f.__dict__ for f in rep.failures[:3]]
    cs = checks(rig, rep)
    assert not failed(cs), (failed(cs), rep.failures[:3])
    assert rep.probes >= N // 500
    assert all(rep.kinds.get(k, 0) > 0 for k in (*INVALID_KINDS, *GCS_KINDS)), rep.kinds
    r, h = rep.rejected, rep.health
    # NaN/inf positions are refused when the XHAT is decoded, and counted
    assert r["bad_payload"] >= rep.kinds["xhat_nonfinite"]
    for k in ("wrong_sysid", "xhat_wrong_id", "xhat_late", "xhat_implausible", "xhat_fixed",
              "ack_unknown", "ack_wrong_id", "unknown_port", "tunnel_not_for_us",
              "tunnel_other", "tunnel_ignored", "link.bad_data", "link.unknown"):
        assert r[k] > 0, k
    # hostile XHATs of the agents' current period are projected too (10 km away: held)
    assert h["projections"] > h["probe_projections"] and h["infeasible"] > 0
    assert h["feasible_probes"] == h["probe_projections"] >= rep.probes
    assert h["plans_received"] >= h["plans_sent"] and h["acks"] > 0
    assert h["bad_frames_from_station"] == 0 and h["forwarded_bytes"] > 0
    assert h["handler_errors"] == h["solver_errors"] == 0
    assert h["valid_frames_lost"] <= lost_bound(N) and h["valid_frames"] > 100
    assert rep.max_sizes["planners"] > 1          # silent agents: smaller node sets planned
    assert rep.logged_warnings > 0 and "log_records" not in rep.over_cap   # rate-limited


def test_ground_station_service_survives_hostile_input_and_keeps_planning():
    rig, rep = _gcs_run(signed=False)
    _gcs_common(rig, rep)
    assert rep.over_cap == {}, rep.over_cap
    assert rep.rejected["link.bad_data"] + rep.rejected["link.unknown"] >= _invalid_inputs(rep)
    assert rep.health["uncounted"] == {} and rep.health["counted_inputs"] > 0


def test_signed_ground_station_survives_hostile_input_and_keeps_planning():
    rig, rep = _gcs_run(signed=True)
    _gcs_common(rig, rep)
    assert rep.over_cap == {}, rep.over_cap
    r = rep.rejected
    assert r["link.unsigned_rejected"] >= rep.kinds["unsigned"]
    assert r["link.bad_signature"] >= rep.kinds["forged"] + rep.kinds["replay"] > 0
    assert sum(r[f"link.{k}"] for k in GCS_LINK_REFUSED) >= _invalid_inputs(rep)
    # a frame cut short in its signature is rescanned: the next one is not lost
    h = rep.health
    assert h["uncounted"] == {} and h["counted_inputs"] > 0, h["uncounted"]


def _without_timing(d: dict) -> dict:
    for k in ("seconds", "inputs_per_s", "rss_growth_bytes"):
        d.pop(k)
    return d


def test_runs_are_deterministic():
    a, b = (_without_timing(fuzz_target("vehicle", 400, seed=3, batch=200).as_dict())
            for _ in range(2))
    assert a == b and a["inputs"] == 400


def test_gcs_runs_are_deterministic():
    a, b = (_without_timing(fuzz_target("gcs_signed", 400, seed=3, batch=200).as_dict())
            for _ in range(2))
    assert a == b and a["probes"] == 2


def test_an_unfuzzed_run_takes_the_same_steps_and_probes_without_inputs():
    rep = fuzz_target("vehicle", 400, seed=3, batch=200, hostile=False)
    assert (rep.inputs, rep.steps, rep.probes, rep.kinds) == (0, 400, 2, {})
    assert rep.rejected_total == 0 and rep.health["valid_frames_lost"] == 0


def test_memory_is_traced_when_asked():
    rep = fuzz_target("vehicle", 300, seed=1, batch=100, trace_memory=True)
    assert rep.memory_peak_growth_bytes is not None
    assert rep.memory_growth_bytes < TRACED_GROWTH_BOUND


def test_checks_hold_only_within_their_bounds():
    assert Check(3, ">=", 2).ok and not Check(1, ">=", 2).ok
    assert Check(0, "==", 0).ok and not Check(None, "<=", 5).ok
    assert Check(7, "<=", 5).as_dict() == {"value": 7, "bound": 5, "op": "<=", "ok": False}


# ---------------------------------------------------------------------------------------------
# Generators
def test_mutations_break_what_they_claim():
    h = Hostile(1)
    enc = Encoder()
    frame = enc(M.MAVLink_heartbeat_message(2, 3, 0, 4, 4, 3), 1, 1)
    rx = M.MAVLink(None)
    rx.robust_parsing = True
    for _ in range(200):
        bad = h.wrong_crc(frame)
        (m,) = rx.parse_buffer(bad)
        assert m.get_type() == "BAD_DATA" and "CRC" in m.reason
        big = h.oversize(frame)        # CRC right, payload padded: still the heartbeat
        (m,) = rx.parse_buffer(big)
        assert m.get_type() == "HEARTBEAT" and m.custom_mode == 4 and len(big) > len(frame)
        lie = h.length_lie(frame)
        assert lie[1] > frame[1] and lie[2:] == frame[2:]


# Parsing (counts, resynchronisation, bounded buffers, signed ports): tests/test_framing.py


# ---------------------------------------------------------------------------------------------
# onboard.protocol decoders (what the ground station and the agent read)
@settings(max_examples=300, deadline=None)
@given(st.sampled_from([*proto.PAYLOADS, 0, 1, 0xFFFF]), st.integers(0, 255),
       st.binary(min_size=128, max_size=128))
def test_decode_tunnel_returns_a_payload_none_or_protocol_error(ptype, length, body):
    msg = M.MAVLink_tunnel_message(0, 0, ptype, length, list(body))
    try:
        p = proto.decode_tunnel(msg)
    except proto.ProtocolError:
        return
    assert p is None or ptype == type(p).TYPE


def test_decode_tunnel_of_another_message_is_none():
    # was AttributeError in decode_tunnel (msg.payload_type)
    assert proto.decode_tunnel(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) is None



def test_agent_survives_a_heartbeat_on_the_events_port():
    a = Agent(AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={}))
    a.deliver(EVENTS, Encoder()(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190),
              1.0)
    assert a.ports[EVENTS].received == 1


def test_floodmin_with_a_distance_beyond_float32_still_packs():
    # was OverflowError in Agent.run: an event at (3.4e38, 3.4e38) is finite float32, its
    # distance is not
    d = math.hypot(3.4e38, 3.4e38)
    got = proto.decode_tunnel(M.MAVLink(None).parse_buffer(
        proto.Floodmin(1, 0, 2, 2, d).to_tunnel().pack(M.MAVLink(None)))[0])
    assert got.best_dist == pytest.approx(proto.FLT32_MAX, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# groundstation.plan_io loaders: what the station reads at start (its planner configuration,
# plan files).  Only ConfigError is a refusal (load_config and read_plan turn TOML and JSON
# syntax errors into it); anything else escaping is a crash.
EXAMPLE_CONFIG = Path(__file__).resolve().parents[1] / "groundstation" / "examples" / "fig3.toml"
EXAMPLE_DOC = tomllib.loads(EXAMPLE_CONFIG.read_text())


def _sample_plan() -> Plan:
    """A small plan with every field of the plan file (no solve needed)."""
    ch = Channel((Band(-40.0, 0.2, 1e-10),), 5.0, "paper")
    nodes = (Node(0, (0.0, 0.0), (0.0, 0.0), True, 2e-5),
             Node(1, (40.0, 10.0), (120.0, 30.0), False, 2e-5))
    return Plan(nodes, ch, (LinkPlan(1, 0, 0, 1e-5, 1.5),),
                (FlowPlan(0, {1: 1.0}, {(1, 0): 1.0}),), 123.0, True, 7, 0.25, "CLARABEL")


#: Values that a document's leaves are replaced with.
ABSURD_VALUES: tuple = (
    math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 10 ** 400, -10 ** 400, 2 ** 63, -1,
    0, 0.0, -0.0, True, False, "", "x" * 1000, "1", "nan", [], {}, [1.0], [math.nan, 0.0],
    [1e308, 1e308, 1e308], {"": 1}, None)


def _absurd_doc(h: Hostile, doc):
    """A deep copy of ``doc`` with one to three mutations: a leaf replaced by an absurd value, a
    key dropped or added, a list emptied, shortened, repeated or swapped for a scalar."""
    out = copy.deepcopy(doc)
    for _ in range(h.rng.randint(1, 3)):
        out = _mutate_doc(h, out)
    return out


def _paths(doc, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for k, v in enumerate(doc):
            out += _paths(v, (*prefix, k))
    return out


def _mutate_doc(h: Hostile, doc):
    r = h.rng
    path = h.pick(_paths(doc))
    if not path:
        return h.pick(ABSURD_VALUES) if r.random() < 0.05 else doc
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    node = parent[key]
    roll = r.random()
    if roll < 0.6:
        parent[key] = copy.deepcopy(h.pick(ABSURD_VALUES))
    elif roll < 0.7 and isinstance(parent, dict):
        del parent[key]
    elif roll < 0.78 and isinstance(parent, dict):
        parent[h.pick(("bogus", "id", "1", "-1", "bands", "demand"))] = h.pick(ABSURD_VALUES)
    elif roll < 0.9 and isinstance(node, list):
        parent[key] = h.pick(([], node[:1], node * h.rng.randint(2, 40), node[::-1]))
    elif isinstance(node, float):
        parent[key] = h.pick((-node, node * 1e300, node + 1, -1e-300))
    else:
        parent[key] = copy.deepcopy(h.pick(ABSURD_VALUES))
    return doc




json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids,
                                                              max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["channel", "planner", "nodes", "flows", "x"]),
                       json_values, max_size=5))
def test_parse_config_raises_only_config_error(doc):
    with contextlib.suppress(plan_io.ConfigError):
        plan_io.parse_config(doc)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2 ** 32))
def test_parse_config_of_a_mutated_example_raises_only_config_error(seed):
    # random documents rarely get past the first checks; mutations of a real one reach all
    with contextlib.suppress(plan_io.ConfigError):
        plan_io.parse_config(_absurd_doc(Hostile(seed), EXAMPLE_DOC), "<fuzz>")


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_plan_from_dict_raises_only_config_error(data):
    doc = plan_io.plan_to_dict(_sample_plan())
    h = Hostile(data.draw(st.integers(0, 2 ** 32)))
    with contextlib.suppress(plan_io.ConfigError):
        plan_io.plan_from_dict(_absurd_doc(h, doc))


def test_mutated_documents_are_accepted_or_refused_and_the_originals_stay_whole():
    pristine = copy.deepcopy(EXAMPLE_DOC)
    plan_doc = plan_io.plan_to_dict(_sample_plan())
    outcomes: Counter = Counter()
    for seed in range(150):
        h = Hostile(seed)
        for what, parse, doc in (("config", plan_io.parse_config, EXAMPLE_DOC),
                                 ("plan", plan_io.plan_from_dict, plan_doc)):
            try:
                parse(_absurd_doc(h, doc))
                outcomes[what, "accepted"] += 1
            except plan_io.ConfigError:
                outcomes[what, "refused"] += 1
    # the mutations are neither all harmless nor all caught by the first check
    assert all(outcomes[w, o] > 0 for w in ("config", "plan") for o in ("accepted", "refused"))
    assert pristine == EXAMPLE_DOC and plan_io.plan_from_dict(plan_doc) == _sample_plan()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2 ** 32), st.sampled_from(["truncated", "bit_flipped"]))
def test_load_config_of_mangled_text_raises_only_config_error(tmp_path, seed, kind):
    p = tmp_path / "config.toml"
    p.write_bytes(getattr(Hostile(seed), kind)(EXAMPLE_CONFIG.read_bytes()))
    with contextlib.suppress(plan_io.ConfigError):
        plan_io.load_config(p)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2 ** 32), st.sampled_from(["truncated", "bit_flipped", "NaN",
                                                   "Infinity", "-Infinity", "1e999"]))
def test_read_plan_of_mangled_text_raises_only_config_error(tmp_path, seed, kind):
    text = json.dumps(plan_io.plan_to_dict(_sample_plan())).encode()
    h = Hostile(seed)
    data = getattr(h, kind)(text) if kind in ("truncated", "bit_flipped") else \
        text.replace(b"123.0", kind.encode())
    p = tmp_path / "plan.json"
    p.write_bytes(data)
    with contextlib.suppress(plan_io.ConfigError):
        plan_io.read_plan(p)


@pytest.mark.parametrize("text, key", [
    (b"[channel]\nc1_db = 1" + b"0" * 400 + b"\n", "channel.c1_db"),     # was OverflowError
    (b"[channel]\nc1_db = inf\n", "channel.c1_db"),                     # was accepted
    (b"[channel]\nc1_db = -40.0 # \xff\xfe\n", "<file>"),                # was UnicodeDecodeError
    (b"[channel]\nc1_db = 1" + b"0" * 5000 + b"\n", "<file>"),           # int too long to read
])
def test_load_config_rejects_absurd_files_with_config_error(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_bytes(text)
    with pytest.raises(plan_io.ConfigError) as e:
        plan_io.load_config(p)
    assert e.value.key == key


def test_a_huge_integer_position_is_a_config_error():
    doc = copy.deepcopy(EXAMPLE_DOC)
    doc["nodes"][1]["position"] = [10 ** 400, 0.0]                      # was OverflowError
    with pytest.raises(plan_io.ConfigError) as e:
        plan_io.parse_config(doc)
    assert e.value.key == "nodes[1].position"


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d.pop("links"), "links"),                                 # was KeyError
    (lambda d: d["nodes"][0].update(id=math.nan), "nodes[0].id"),        # was ValueError
    (lambda d: d["nodes"][1].update(position=[1, 2, 3]), "nodes[1].position"),
    (lambda d: d["links"][0].update(power_w=-1.0), "links[0].power_w"),
    (lambda d: d["channel"].update(K=[1.0]), "channel.K"),               # was TypeError
    (lambda d: d.update(channel=[]), "channel"),                         # was IndexError
    (lambda d: d["flows"][0]["demand"].update({"x": 1.0}), "flows[0].demand"),
])
def test_plan_from_dict_names_the_bad_key(mutate, key):
    d = plan_io.plan_to_dict(_sample_plan())
    mutate(d)
    with pytest.raises(plan_io.ConfigError) as e:
        plan_io.plan_from_dict(d)
    assert e.value.key == key


def test_read_plan_rejects_non_json_and_nan_and_round_trips(tmp_path):
    plan = _sample_plan()
    p = tmp_path / "plan.json"
    plan_io.write_plan(plan, p)
    assert plan_io.read_plan(p) == plan
    for text in (p.read_text().replace("123.0", "NaN"), p.read_text()[:50], "[" * 100000):
        p.write_text(text)
        with pytest.raises(plan_io.ConfigError):
            plan_io.read_plan(p)
    p.write_bytes(b"\xff{}")
    with pytest.raises(plan_io.ConfigError):
        plan_io.read_plan(p)


# ---------------------------------------------------------------------------------------------
# The simulated vehicle
def _ready_vehicle():
    v = SimVehicle(VehicleConfig(sysid=1))
    v.poll(5.0)
    return v


def _acks(v, port=0):
    rx = M.MAVLink(None)
    return [m for m in rx.parse_buffer(v.poll(v.now).get(port, b"")) or []
            if m.get_type() == "COMMAND_ACK"]


COMMANDS = (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL,
            M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF,
            M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_REPOSITION,
            M.MAV_CMD_CONDITION_YAW, M.MAV_CMD_COMPONENT_ARM_DISARM)


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan, 3.4e38])
def test_vehicle_acks_commands_with_absurd_params(command, value):
    # was OverflowError (int(inf)) for 9 of these commands, and struct.error for the
    # MESSAGE_INTERVAL reply to a message id beyond uint16
    v = _ready_vehicle()
    enc = Encoder()
    for i in range(7):
        p = [0.0] * 7
        p[i] = value
        v.receive_bytes(0, enc(M.MAVLink_command_long_message(1, 1, command, 0, *p), 255, 190),
                        v.now)
        (ack,) = _acks(v)
        assert ack.command == command


@pytest.mark.parametrize("z", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("as_int", [True, False])
def test_vehicle_refuses_a_home_with_a_non_finite_altitude(z, as_int):
    # was a NaN home, then ValueError building every HOME_POSITION and GLOBAL_POSITION_INT
    v = _ready_vehicle()
    enc = Encoder()
    cmd = M.MAVLink_command_int_message(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_DO_SET_HOME, 0, 0,
                                        0, 0, 0, 0, -353632620, 1491652370, z) if as_int else \
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, -35.36,
                                       149.16, z)
    v.receive_bytes(0, enc(cmd, 255, 190), v.now)
    (ack,) = _acks(v)
    assert ack.result == M.MAV_RESULT_DENIED and math.isfinite(v.home.alt)
    v.receive_bytes(0, enc(M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5, 0, 0,
        0, 0, 0), 255, 190), v.now)
    v.poll(v.now + 1.0)


def test_vehicle_counts_invalid_setpoints_and_params():
    v = _ready_vehicle()
    enc = Encoder()
    send = [M.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", math.nan, 9),
            M.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9),
            M.MAVLink_command_long_message(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)]
    for m in send:
        v.receive_bytes(0, enc(m, 255, 190), v.now)
    assert v.stats["invalid"] == 2 and v.stats["refused"] == 1


# ---------------------------------------------------------------------------------------------
# The agent's bugs the fuzzing found (onboard/agent.py, onboard/rssi.py)

def test_agent_periods_survive_one_absurd_clock():
    rig = AgentRig(SEED, state_spoofs=False)
    for _ in range(WARMUP_TICKS["agent"]):
        rig.tick()
    assert rig.agent.state == "period"
    # the very next tick the autopilot's own SYSTEM_TIME is back to normal
    rig.agent.deliver(AUTOPILOT, rig.enc(M.MAVLink_system_time_message(2 ** 63, 0), 1, 1),
                      rig.now)
    n0 = len(rig.agent.records)
    for _ in range(round(3 * rig.cfg.timing.period_s / rig.dt)):
        rig.tick()
    assert len(rig.agent.records) >= n0 + 2



def test_agent_event_table_is_bounded():
    a = Agent(AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={}))
    enc = Encoder()
    rng = random.Random(0)
    for k in range(5000):
        ev = proto.Event(rng.randrange(2 ** 32), 1.0, 2.0).to_tunnel()
        a.deliver(EVENTS, enc(ev, 200, 1), k * 0.01)
    assert len(a.event_z) <= 64



def test_agent_warnings_are_rate_limited():
    a = Agent(AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r": 2}))
    enc = Encoder()
    counter = LogCounter()
    undo = counter.install()
    try:
        for k in range(1000):
            t = k * 0.001   # 1000 in one second
            a.deliver("r", enc(M.MAVLink_radio_status_message(255, 255, 255, 255, 255, 0, k),
                               SIK_SYSID, SIK_COMPID), t)
            body = struct.pack("<Iff", k, math.nan, 0.0)
            a.deliver(EVENTS, enc(M.MAVLink_tunnel_message(
                0, 0, proto.Event.TYPE, 12, list(body.ljust(128, b"\0"))), 200, 1), t)
    finally:
        undo()
    assert a.links["r"].decoder.counters.invalid == 1000 and a.counters["bad_tunnel"] == 1000
    assert sum(counter.counts.values()) <= 20



def test_agent_rejects_out_of_range_neighbour_positions():
    a = Agent(AgentConfig(id=1, sysid=1, origin=Geodetic(49.0, -123.0, 0.0), radios={"r": 2}))
    enc = Encoder()
    a.deliver("r", enc(M.MAVLink_global_position_int_message(
        0, I32_MIN, I32_MIN, 0, 0, 0, 0, 0, 65535), 2, proto.AGENT_COMPID), 1.0)
    assert 2 not in a.neighbour_pos


def test_logging_of_bad_frames_is_rate_limited(caplog):
    port = MavPort(1, 191)
    with caplog.at_level(logging.WARNING, logger="onboard.mavio"):
        for k in range(1000):
            port.feed(b"\x01\x02\x03", k * 0.05)        # 50 s of garbage
    assert port.bad == 1000
    assert 3 <= len(caplog.records) <= 6


# ---------------------------------------------------------------------------------------------
# What the fuzzing of the ground-station service found (groundstation/link.py,
# groundstation/service.py), fixed: regression tests


def test_one_xhat_before_the_first_projection_does_not_stop_the_planner():
    rig = GcsRig(SEED, cold=True)          # no projection yet
    try:
        while rig.now < 2.0:
            rig.tick()
        a = rig.agents[1]
        lone = proto.XHat(2 ** 32 - 1, 1, 60.0, 0.0, 60.0, 0.0)
        rig.feed(Input("absurd", a.entry.port, [a.frame(lone.to_tunnel(), rig.now)]))
        for _ in range(100):                    # 5 s: (as it is) projected after wait_s
            rig.tick()
        for _ in range(3):                      # the agents' periods 1, 2, 3
            rig.probe()
    finally:
        rig.close()


def test_one_agent_ahead_does_not_take_the_period_clock():
    """One robot reporting two periods ahead of the others (its clock off, or one forged XHAT
    from its system id) is not projected alone: the others' periods keep being planned."""
    rig = GcsRig(SEED)
    try:
        for _ in range(3):
            rig.probe()
        for ag in rig.agents.values():
            ag.silent = False                   # every robot alive (heartbeats)
        k = rig.period_clock()
        first = min(rig.mobile)
        a = rig.agents[first]
        ahead = a.xhat(k + 3, rig.now)[1]
        rig._deliver(a.entry.port, ahead)
        for _ in range(200):                    # 10 s: well past wait_s
            rig.tick()
        assert all(r["period"] < k + 3 for r in rig.gs.records)
        for _ in range(2):                      # the agents' own next periods are planned
            rig.probe()
        last = [r["period"] for r in rig.gs.records[-2:]]
        assert last[1] == last[0] + 1
        assert all(r["agents_reported"] == rig.mobile for r in rig.gs.records
                   if r["period"] == k + 3)
    finally:
        rig.close()
