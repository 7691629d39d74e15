"""ArduCopter's fence and GCS failsafe on the simulated vehicle, driven by a raw pymavlink client.

What each test checks is what ArduCopter 4.7 SITL did when measured (sitl.vehicle_fence,
sitl.vehicle_failsafe): the fence upload's messages, the ignored GUIDED target, the breach and
its RTL, the refused arming, the GCS failsafe's timing and texts.  Sans-IO on virtual time,
except the last test, which runs the networked harness.
"""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.vehicle import SimVehicle, VehicleConfig
from sitl.vehicle_geo import ned_to_geodetic
from tests.test_vehicle import HOME, POS_MASK, VEL_MASK, Gcs, fly_to_10m, ready_vehicle

M = mavlink2
FENCE = M.MAV_MISSION_TYPE_FENCE


def square(north: float, east: float, half: float) -> list[tuple[int, int]]:
    """A square's corners (1e-7 degrees) centred ``north``/``east`` m of HOME."""
    out = []
    for dn, de in ((half, half), (half, -half), (-half, -half), (-half, half)):
        p = ned_to_geodetic(HOME, north + dn, east + de, 0.0)
        out.append((round(p.lat * 1e7), round(p.lon * 1e7)))
    return out


def upload(g: Gcs, corners: list[tuple[int, int]]) -> list:
    """Upload an inclusion polygon as a GCS does; the messages the vehicle sent meanwhile."""
    n0 = len(g.log)
    g.send(g.tx.mission_count_encode(1, 1, len(corners), FENCE))
    for _ in range(len(corners)):
        req = [m for _, _, m in g.log[n0:] if m.get_type().startswith("MISSION_REQUEST")][-1]
        lat, lon = corners[req.seq]
        g.send(g.tx.mission_item_int_encode(
            1, 1, req.seq, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            0, 0, len(corners), 0, 0, 0, lat, lon, 0.0, FENCE))
    return [m for _, p, m in g.log[n0:] if p == 0 and m.get_type() != "HEARTBEAT"]


def set_param(g: Gcs, name: str, value: float) -> None:
    g.send(g.tx.param_set_encode(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32))
    assert g.v.get_param(name) == pytest.approx(value)


def read_param(g: Gcs, name: str) -> float:
    n0 = len(g.log)
    g.send(g.tx.param_request_read_encode(1, 1, name.encode(), -1))
    got = [m for _, _, m in g.log[n0:] if m.get_type() == "PARAM_VALUE" and m.param_id == name]
    assert len(got) == 1
    return got[0].param_value


def texts_since(g: Gcs, t0: float) -> list[tuple[float, int, str]]:
    return [(t, m.severity, m.text) for t, p, m in g.log
            if p == 0 and t >= t0 and m.get_type() == "STATUSTEXT"]


def velocity(g: Gcs, vn: float, ve: float) -> None:
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_MASK,
                                                     0, 0, 0, vn, ve, 0, 0, 0, 0, 0, 0))


def local_target(g: Gcs, n: float, e: float, up: float) -> None:
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_MASK,
                                                     n, e, -up, 0, 0, 0, 0, 0, 0, 0, 0))


def fence_status(g: Gcs):
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_FENCE_STATUS) == 0
    return g.last("FENCE_STATUS")


# ---------------------------------------------------------------------------------------------
def test_fence_upload_and_download_as_arducopter():
    v, g = ready_vehicle()
    assert read_param(g, "FENCE_TOTAL") == 0
    corners = square(0.0, 0.0, 50.0)
    got = upload(g, corners)
    kinds = [m.get_type() for m in got]
    # ArduCopter asks with MISSION_REQUEST (not _INT), seq 0..3, then acks and says so
    assert kinds == ["MISSION_REQUEST"] * 4 + ["MISSION_ACK", "STATUSTEXT"], kinds
    assert [m.seq for m in got[:4]] == [0, 1, 2, 3]
    assert all(m.mission_type == FENCE and (m.target_system, m.target_component) == (255, 190)
               for m in got[:5])
    assert got[4].type == M.MAV_MISSION_ACCEPTED
    assert (got[5].severity, got[5].text) == (M.MAV_SEVERITY_DEBUG, "Fence Indexed OK")
    assert read_param(g, "FENCE_TOTAL") == 6
    # download: the same positions, command and count, in frame GLOBAL, z 0, no autocontinue
    n0 = len(g.log)
    g.send(g.tx.mission_request_list_encode(1, 1, FENCE))
    assert g.last("MISSION_COUNT").count == 4
    for seq in range(4):
        g.send(g.tx.mission_request_int_encode(1, 1, seq, FENCE))
    items = [m for _, _, m in g.log[n0:] if m.get_type() == "MISSION_ITEM_INT"]
    assert [(m.x, m.y) for m in items] == corners
    assert {(m.frame, m.command, m.param1, m.z, m.autocontinue, m.mission_type)
            for m in items} == {(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                 4.0, 0.0, 0, FENCE)}
    g.send(g.tx.mission_ack_encode(1, 1, 0, FENCE))
    # an inconsistent polygon is refused and the stored one kept
    n0 = len(g.log)
    g.send(g.tx.mission_count_encode(1, 1, 2, FENCE))
    for seq in range(2):
        g.send(g.tx.mission_item_int_encode(
            1, 1, seq, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            0, 0, 2, 0, 0, 0, *corners[seq], 0.0, FENCE))
    assert g.last("MISSION_ACK").type == M.MAV_MISSION_ERROR
    assert "Fence validation failed" in [m.text for _, _, m in g.log[n0:]
                                         if m.get_type() == "STATUSTEXT"]
    assert len(v.geofence.store.items) == 4 and read_param(g, "FENCE_TOTAL") == 6


def test_a_stalled_upload_is_asked_again_then_cancelled():
    _, g = ready_vehicle()
    g.send(g.tx.mission_count_encode(1, 1, 4, FENCE))
    t0 = g.t
    g.run_for(9.0)
    reqs = [(t - t0, m.seq) for t, p, m in g.log
            if p == 0 and t >= t0 and m.get_type() == "MISSION_REQUEST"]
    assert reqs[0] == (0.0, 0) and len(reqs) >= 6 and {s for _, s in reqs} == {0}
    assert reqs[1][0] == pytest.approx(1.0, abs=0.05)
    assert g.last("MISSION_ACK").type == M.MAV_MISSION_OPERATION_CANCELLED


def test_defaults_leave_the_vehicle_as_it_was():
    v, g = ready_vehicle()
    names = v.param_names()
    assert "MAV_GCS_SYSID" in names and "SYSID_MYGCS" not in names
    for name, value in (("FENCE_ENABLE", 0), ("FENCE_TYPE", 7), ("FENCE_ACTION", 1),
                        ("FENCE_ALT_MAX", 100), ("FENCE_ALT_MIN", -10), ("FENCE_MARGIN", 2),
                        ("FENCE_RADIUS", 150), ("FENCE_TOTAL", 0), ("FENCE_OPTIONS", 0),
                        ("FENCE_AUTOENABLE", 0), ("AVOID_ENABLE", 3), ("MAV_GCS_SYSID", 255),
                        ("FS_GCS_ENABLE", 0), ("FS_GCS_TIMEOUT", 5), ("FS_OPTIONS", 16)):
        assert v.get_param(name) == value, name
    upload(g, square(0.0, 0.0, 20.0))
    g.send(g.tx.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 4, 1))
    fly_to_10m(g)
    local_target(g, 300.0, 0.0, 10.0)   # far outside the (disabled) fence and circle: flown
    g.run_until(lambda: v.position_ned[0] > 250.0, 60)
    assert g.messages("FENCE_STATUS") == [] and v.mode_name == "GUIDED"
    g.run_for(10.0)   # the GCS (255) went quiet long ago: no failsafe either
    assert v.mode_name == "GUIDED"


def test_guided_position_target_outside_the_fence_is_ignored():
    v, g = ready_vehicle()
    upload(g, square(0.0, 0.0, 50.0))
    fly_to_10m(g)
    set_param(g, "FENCE_ENABLE", 1)
    g.run_for(1.0)
    assert v.mode_name == "GUIDED"
    before = v.position_ned
    n0, t0 = len(g.log), g.t
    local_target(g, 80.0, 0.0, 10.0)   # 30 m outside
    g.run_for(5.0)
    kinds = {m.get_type() for _, _, m in g.log[n0:]}
    assert kinds <= {"HEARTBEAT"}, kinds   # no ack, no text
    assert math.dist(v.position_ned, before) < 0.01 and texts_since(g, t0) == []
    assert v.geofence.stats["targets_refused"] == 1
    # above FENCE_ALT_MAX is outside too; inside it is flown
    local_target(g, 20.0, 0.0, 120.0)
    g.run_for(2.0)
    assert math.dist(v.position_ned, before) < 0.01
    local_target(g, 30.0, 10.0, 10.0)
    g.run_until(lambda: math.dist(v.position_ned, (30.0, 10.0, -10.0)) < 0.5, 30)
    # DO_REPOSITION outside: FAILED
    p = ned_to_geodetic(HOME, -90.0, 0.0, 0.0)
    assert g.command(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, math.nan, p.lat, p.lon,
                     HOME.alt + 10.0) == M.MAV_RESULT_FAILED


def breach_run(g: Gcs, speed: float, limit_s: float = 60.0) -> dict:
    """Fly north at ``speed`` from the middle of a 100 m square until RTL; follow the return."""
    v = g.v
    g.set_interval(M.MAVLINK_MSG_ID_FENCE_STATUS, 10)
    t0 = g.t
    worst = 0.0
    crossing_speed = None
    while v.mode_name == "GUIDED" and g.t - t0 < limit_s:
        velocity(g, speed, 0.0)
        for _ in range(25):
            g.run_for(0.02)
            if crossing_speed is None and v.position_ned[0] >= 50.0:
                crossing_speed = v.velocity_ned[0]
            if v.mode_name != "GUIDED":
                break
    t_rtl = g.t
    while g.t - t_rtl < 60.0 and v.position_ned[0] > 45.0:
        g.run_for(0.1)
        worst = max(worst, v.position_ned[0] - 50.0)
    return {"t0": t0, "t_rtl": t_rtl, "worst": worst, "crossing": crossing_speed}


def test_velocity_across_the_boundary_breaches_then_rtl_brings_it_back():
    v, g = ready_vehicle()
    upload(g, square(0.0, 0.0, 50.0))
    set_param(g, "AVOID_ENABLE", 0)
    fly_to_10m(g)
    set_param(g, "FENCE_ENABLE", 1)
    r = breach_run(g, 10.0)
    assert v.mode_name == "RTL"
    breach = [(t, m) for t, p, m in g.log if p == 0 and m.get_type() == "FENCE_STATUS"
              and m.breach_status == 1]
    assert breach and breach[0][1].breach_type == M.FENCE_BREACH_BOUNDARY
    assert breach[0][1].breach_count == 1 and breach[0][1].breach_mitigation == 1
    texts = [(s, x) for _, s, x in texts_since(g, r["t0"])]
    assert texts[:2] == [(M.MAV_SEVERITY_NOTICE, "Polygon fence breached"),
                         (M.MAV_SEVERITY_INFO, "Manual recovery started")], texts
    # braking from 10 m/s: measured at most 22.3 m outside
    assert 5.0 < r["worst"] < 30.0, r
    assert 9.0 < r["crossing"] <= 10.05
    # it climbs to RTL_ALT, comes back and the breach clears at the boundary
    assert v.position_ned[0] <= 45.0
    assert (M.MAV_SEVERITY_NOTICE, "Fence breach cleared") in \
        [(s, x) for _, s, x in texts_since(g, r["t0"])]
    assert g.last("FENCE_STATUS").breach_status == 0
    assert v.mode_name == "RTL"
    g.run_until(lambda: not v.armed, 120)   # RTL lands at home and disarms


def test_fence_enabled_during_a_position_move_rtl_climbs_and_returns():
    """As measured: a 10 m/s GUIDED move to a target accepted before the fence was enabled."""
    v, g = ready_vehicle()
    upload(g, square(0.0, 0.0, 50.0))
    fly_to_10m(g)
    local_target(g, 300.0, 0.0, 10.0)
    g.run_until(lambda: v.position_ned[0] > 20.0, 30)
    set_param(g, "FENCE_ENABLE", 1)
    g.run_until(lambda: v.mode_name == "RTL", 30, step=0.02)
    assert v.position_ned[0] == pytest.approx(50.0, abs=0.3)
    worst = top = back = 0.0
    t0 = g.t
    while v.position_ned[0] > 10.0 and g.t - t0 < 60:
        g.run_for(0.1)
        n, _, d = v.position_ned
        worst, top = max(worst, n - 50.0), max(top, -d)
        if n < 40.0:
            back = max(back, -v.velocity_ned[0])
    assert 15.0 < worst < 30.0          # measured 22.3 m
    assert top == pytest.approx(15.0, abs=0.3)   # RTL_ALT
    assert 8.5 < back < 10.5            # measured ~9.7 m/s
    g.run_until(lambda: not v.armed, 120)


def test_back_in_guided_outside_the_fence_only_a_target_inside_is_flown():
    v, g = ready_vehicle()
    upload(g, square(0.0, 0.0, 50.0))
    set_param(g, "AVOID_ENABLE", 0)
    fly_to_10m(g)
    set_param(g, "FENCE_ENABLE", 1)
    t0 = g.t
    while v.mode_name == "GUIDED":
        velocity(g, 10.0, 0.0)
        g.run_for(0.1)
    g.run_for(1.0)   # RTL braking, outside
    assert v.position_ned[0] > 55.0
    # the pilot takes it back: a mode change while breached starts a manual recovery
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    assert [x for _, _, x in texts_since(g, t0)].count("Manual recovery started") == 2
    g.run_for(5.0)
    held = v.position_ned
    local_target(g, 120.0, 0.0, 10.0)   # further out: ignored
    g.run_for(3.0)
    # (still settling on the point it stopped at, not going north)
    assert v.position_ned[0] <= held[0] + 0.01 and v.mode_name == "GUIDED"
    local_target(g, 0.0, 0.0, 10.0)     # inside: flown, and the breach clears on the way
    g.run_until(lambda: v.position_ned[0] < 1.0, 30)
    assert v.mode_name == "GUIDED"
    assert "Fence breach cleared" in [x for _, _, x in texts_since(g, t0)]


def test_avoidance_slows_a_velocity_command_but_it_crosses():
    v, g = ready_vehicle()
    upload(g, square(0.0, 0.0, 50.0))
    fly_to_10m(g)
    set_param(g, "FENCE_ENABLE", 1)   # AVOID_ENABLE 3, the default
    r = breach_run(g, 5.0)
    assert v.mode_name == "RTL"
    assert 0.5 < r["crossing"] < 2.5, r   # measured: 1.1 m/s at the line
    breach = [m for _, p, m in g.log if p == 0 and m.get_type() == "FENCE_STATUS"
              and m.breach_status == 1]
    assert breach[0].breach_mitigation == M.FENCE_MITIGATE_VEL_LIMIT
    assert r["worst"] < 5.0


def test_enabling_the_fence_far_outside_lands():
    v, g = ready_vehicle()
    upload(g, square(250.0, 0.0, 50.0))   # 200 m north of the vehicle
    set_param(g, "FENCE_TYPE", 4)           # polygon only (the circle is not breached anyway)
    fly_to_10m(g)
    set_param(g, "FENCE_ENABLE", 1)
    g.run_for(0.1)
    assert v.mode_name == "LAND"
    assert [x for _, _, x in texts_since(g, g.t - 0.2)][:2] == ["Polygon fence breached",
                                                                "Manual recovery started"]
    g.run_until(lambda: not v.armed, 60)


def test_arming_outside_the_fence_is_refused_with_arducopters_text():
    v = SimVehicle(VehicleConfig(home=HOME))
    g = Gcs(v)
    g.run(0.5)
    set_param(g, "FENCE_ENABLE", 1)   # before the EKF has a position
    g.run(2.0)
    assert (M.MAV_SEVERITY_CRITICAL, "PreArm: Fence enabled, need position estimate") in \
        [(s, x) for _, s, x in texts_since(g, 0.0)]
    g.run(v.config.warmup.ready + 0.5)
    t0 = g.t
    upload(g, square(100.0, 0.0, 20.0))   # not around the vehicle
    g.run_for(0.1)
    st = g.last("FENCE_STATUS")
    assert (st.breach_status, st.breach_count, st.breach_type, st.breach_mitigation) == \
        (1, 1, 3, 1)
    g.run_for(40.0)
    pre = [t for t, s, x in texts_since(g, t0)
           if (s, x) == (M.MAV_SEVERITY_CRITICAL, "PreArm: Vehicle breaching Polygon fence")]
    assert len(pre) >= 2 and pre[1] - pre[0] == pytest.approx(30.0, abs=0.1)
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    t1 = g.t
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert (M.MAV_SEVERITY_CRITICAL, "Arm: Vehicle breaching Polygon fence") in \
        [(s, x) for _, s, x in texts_since(g, t1)]
    assert not v.armed
    # a polygon around the vehicle clears it; arming then goes
    upload(g, square(0.0, 0.0, 50.0))
    g.run_for(0.3)
    assert fence_status(g).breach_status == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED


# ---------------------------------------------------------------------------------------------
# GCS failsafe
class Companion:
    """A companion computer sending heartbeats as its own system id."""

    def __init__(self, g: Gcs, sysid: int = 250, mtype: int = M.MAV_TYPE_ONBOARD_CONTROLLER):
        self.g, self.mtype = g, mtype
        self.tx = M.MAVLink(None, srcSystem=sysid, srcComponent=191)

    def beat(self) -> None:
        self.g.send_bytes(self.tx.heartbeat_encode(self.mtype, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   0).pack(self.tx))

    def fly(self, seconds: float) -> None:
        for _ in range(round(seconds)):
            self.beat()
            self.g.run_for(1.0)


def failsafe_vehicle(**params: float) -> tuple[SimVehicle, Gcs]:
    v, g = ready_vehicle(params={"MAV_GCS_SYSID": 250, "FS_GCS_TIMEOUT": 3, **params})
    return v, g


def enable_failsafe(g: Gcs, c: Companion, action: int = 1) -> None:
    """At 10 m in GUIDED, the companion heard, then FS_GCS_ENABLE set."""
    fly_to_10m(g)
    c.beat()
    set_param(g, "FS_GCS_ENABLE", action)


@pytest.mark.parametrize("mtype", [M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_TYPE_GCS])
def test_gcs_failsafe_fires_in_guided_and_stays_in_rtl(mtype):
    v, g = failsafe_vehicle()
    c = Companion(g, mtype=mtype)
    enable_failsafe(g, c)
    c.fly(5.0)
    assert v.mode_name == "GUIDED"
    c.beat()
    last = g.t
    g.run_until(lambda: v.mode_name != "GUIDED", 10, step=0.01)
    fs = [(t, s) for t, s, x in texts_since(g, last) if x == "GCS Failsafe"]
    assert len(fs) == 1 and fs[0][1] == M.MAV_SEVERITY_WARNING
    assert 3.0 < fs[0][0] - last <= 3.0 + 1 / 3.3 + 0.021   # measured 3.25-3.33 s
    assert v.mode_name == "RTL" and g.t - fs[0][0] < 0.05
    # heartbeats back: cleared within a check, and it stays in RTL
    g.run_for(2.0)
    back = g.t
    c.fly(3.0)
    cleared = [t for t, s, x in texts_since(g, back) if x == "GCS Failsafe Cleared"]
    assert len(cleared) == 1 and 0.0 <= cleared[0] - back <= 0.35
    assert v.mode_name == "RTL"


def test_heartbeats_from_another_system_do_not_count():
    v, g = failsafe_vehicle()
    other = Companion(g, sysid=251)
    enable_failsafe(g, Companion(g))   # the GCS seen once
    other.fly(8.0)        # ... and then only someone else, and the ground station (255)
    assert v.mode_name == "RTL"
    assert "GCS Failsafe" in [x for _, _, x in texts_since(g, 0.0)]


def test_gcs_failsafe_needs_the_gcs_seen_once_and_respects_fs_options():
    v, g = failsafe_vehicle(FS_GCS_ENABLE=1)
    fly_to_10m(g)
    g.run_for(10.0)                 # system 250 never heard: no failsafe
    assert v.mode_name == "GUIDED" and v.gcs_failsafe.stats["failsafes"] == 0
    c = Companion(g)
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5) == 0
    c.fly(2.0)
    g.run_for(5.0)                  # LOITER is the pilot's: FS_OPTIONS 16 continues
    assert v.mode_name == "LOITER"
    assert "GCS Failsafe: Continuing Pilot Control" in [x for _, _, x in texts_since(g, 0.0)]


def test_gcs_failsafe_land_action():
    v, g = failsafe_vehicle()
    c = Companion(g)
    enable_failsafe(g, c, 5)
    c.fly(2.0)
    g.run_for(4.0)
    assert v.mode_name == "LAND"


# ---------------------------------------------------------------------------------------------
# Over the network: the harness's UDP port (a few seconds)
def test_fence_upload_over_udp_through_the_harness(tmp_path):
    from tests.test_harness import HarnessProcess

    h = HarnessProcess(tmp_path / "run", "--vehicles", "1", "--tcp-base", "0", "--udp-base",
                       "0", "--link-base", "0")
    try:
        conn = mavutil.mavlink_connection(h.endpoints["vehicles"][0]["udp"], source_system=255,
                                          source_component=190, dialect="ardupilotmega")
        try:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline:
                conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5):
                    break
            corners = square(0.0, 0.0, 50.0)
            conn.mav.mission_count_send(1, 1, 4, FENCE)
            seqs, ack, texts = [], None, []
            while ack is None and time.monotonic() < deadline:
                m = conn.recv_match(type=["MISSION_REQUEST", "MISSION_REQUEST_INT",
                                          "MISSION_ACK", "STATUSTEXT"], blocking=True,
                                    timeout=1.0)
                if m is None:
                    continue
                if m.get_type() == "STATUSTEXT":
                    texts.append(m.text)
                elif m.get_type() == "MISSION_ACK":
                    ack = m
                else:
                    assert m.get_type() == "MISSION_REQUEST"
                    seqs.append(m.seq)
                    conn.mav.mission_item_int_send(
                        1, 1, m.seq, M.MAV_FRAME_GLOBAL_INT,
                        M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 0, 4, 0, 0, 0,
                        *corners[m.seq], 0.0, FENCE)
            assert seqs == [0, 1, 2, 3] and ack is not None
            assert ack.type == M.MAV_MISSION_ACCEPTED and ack.mission_type == FENCE
            end = time.monotonic() + 3.0
            while "Fence Indexed OK" not in texts and time.monotonic() < end:
                m = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.5)
                if m is not None:
                    texts.append(m.text)
            assert "Fence Indexed OK" in texts
            conn.mav.param_request_read_send(1, 1, b"FENCE_TOTAL", -1)
            pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5.0,
                                 condition="PARAM_VALUE.param_id=='FENCE_TOTAL'")
            assert pv is not None and pv.param_value == 6
        finally:
            conn.close()
    finally:
        h.stop()
