"""The simulated ArduCopter, driven only by MAVLink frames as a ground station (sysid 255)."""

from __future__ import annotations

import math
import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sitl.vehicle import REALISTIC_WARMUP, SimVehicle, VehicleConfig, Warmup
from sitl.vehicle_geo import Geodetic, geodetic_to_ned, ned_to_geodetic

M = mavlink2
HOME = Geodetic(-35.363262, 149.165237, 584.0)
POS_MASK = 0b0000_1101_1111_1000  # position only, yaw and yaw rate ignored
VEL_MASK = 0b0000_1101_1100_0111  # velocity only


class Gcs:
    """A ground station on the vehicle's ports, running the vehicle's discrete-event loop."""

    def __init__(self, vehicle: SimVehicle, sysid: int = 255) -> None:
        self.v = vehicle
        self.tx = M.MAVLink(None, srcSystem=sysid, srcComponent=190)
        self.rx = [M.MAVLink(None, srcSystem=sysid, srcComponent=190)
                   for _ in range(vehicle.ports)]
        for r in self.rx:
            r.robust_parsing = True
        self.t = vehicle.now
        self.log: list[tuple[float, int, object]] = []
        self.raw: dict[int, bytearray] = {i: bytearray() for i in range(vehicle.ports)}

    def _collect(self, out: dict[int, bytes], t: float) -> None:
        for port, data in out.items():
            self.raw[port] += data
            for msg in self.rx[port].parse_buffer(data) or []:
                self.log.append((t, port, msg))

    def run(self, until: float) -> None:
        while True:
            d = self.v.next_deadline()
            if d > until:
                break
            self._collect(self.v.poll(d), d)
        self._collect(self.v.poll(until), until)
        self.t = until

    def run_for(self, dt: float) -> None:
        self.run(self.t + dt)

    def send(self, msg: object, port: int = 0) -> None:
        self.send_bytes(msg.pack(self.tx), port)

    def send_bytes(self, data: bytes, port: int = 0) -> None:
        self.v.receive_bytes(port, data, self.t)
        self._collect(self.v.poll(self.t), self.t)

    def command(self, command: int, *params: float, port: int = 0,
                target: int | None = None) -> int:
        """Send a COMMAND_LONG and return the result of its COMMAND_ACK."""
        p = [*params, *([0.0] * (7 - len(params)))]
        n = len(self.log)
        target = self.v.sysid if target is None else target
        self.send(self.tx.command_long_encode(target, 1, command, 0, *p), port)
        acks = [m for _, pt, m in self.log[n:]
                if m.get_type() == "COMMAND_ACK" and pt == port]
        assert len(acks) == 1, f"expected exactly one ack, got {acks}"
        assert acks[0].command == command
        assert (acks[0].target_system, acks[0].target_component) == (255, 190)
        return acks[0].result

    def messages(self, mtype: str, port: int | None = 0, since: float = -1.0) -> list:
        return [m for t, p, m in self.log
                if m.get_type() == mtype and (port is None or p == port) and t >= since]

    def texts(self, port: int = 0) -> list[str]:
        return [m.text for m in self.messages("STATUSTEXT", port)]

    def last(self, mtype: str, port: int = 0):
        msgs = self.messages(mtype, port)
        return msgs[-1] if msgs else None

    def set_interval(self, msgid: int, hz: float, port: int = 0) -> int:
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msgid,
                            -1 if hz < 0 else 1e6 / hz, port=port)

    def run_until(self, cond, timeout: float, step: float = 0.05) -> float:
        """Run until ``cond()`` holds; return the elapsed simulated time."""
        t0 = self.t
        while self.t - t0 < timeout:
            self.run_for(step)
            if cond():
                return self.t - t0
        raise AssertionError(f"condition not met within {timeout} s")


def ready_vehicle(**kw) -> tuple[SimVehicle, Gcs]:
    v = SimVehicle(VehicleConfig(home=kw.pop("home", HOME), **kw))
    g = Gcs(v)
    g.run(v.config.warmup.ready + 0.5)
    return v, g


def fly_to_10m(g: Gcs) -> None:
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_ACCEPTED
    g.run_until(lambda: g.v.position_ned[2] < -9.5, 20)
    g.run_for(3.0)


def global_setpoint(g: Gcs, lat: float, lon: float, rel_alt: float, port: int = 0) -> None:
    g.send(g.tx.set_position_target_global_int_encode(
        0, g.v.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_MASK, round(lat * 1e7),
        round(lon * 1e7), rel_alt, 0, 0, 0, 0, 0, 0, 0, 0), port)


# ---------------------------------------------------------------------------------------------
def test_heartbeat_only_until_streams_are_requested():
    v = SimVehicle(VehicleConfig(home=HOME, sysid=3))
    g = Gcs(v)
    g.run(10.0)
    for port in range(3):
        types = {m.get_type() for _, p, m in g.log if p == port}
        # replies and one-off notices only: no periodic telemetry
        assert types <= {"HEARTBEAT", "STATUSTEXT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}
        hbs = g.messages("HEARTBEAT", port)
        assert len(hbs) == 11  # t = 0, 1, ..., 10
        hb = hbs[-1]
        assert hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.custom_mode == 0  # STABILIZE
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == M.MAV_STATE_STANDBY
        assert hb.get_srcSystem() == 3 and hb.get_srcComponent() == 1
        assert len(g.messages("HOME_POSITION", port)) == 1
    # every frame is MAVLink 2, sequence numbers count per port
    for port in range(3):
        seqs = [m.get_seq() for _, p, m in g.log if p == port]
        assert seqs == [i % 256 for i in range(len(seqs))]
        assert g.raw[port][0] == 0xFD


def test_realistic_warmup_timeline():
    v = SimVehicle(VehicleConfig(home=HOME, warmup=REALISTIC_WARMUP))
    g = Gcs(v)
    g.run(1.9)
    assert g.log == []  # nothing before the first heartbeat at 2 s
    g.run(50.0)
    first_hb = g.messages("HEARTBEAT")[0]
    assert g.log[0][0] == pytest.approx(2.0)
    assert first_hb is not None
    when = {m.text: t for t, p, m in g.log if p == 0 and m.get_type() == "STATUSTEXT"}
    assert when["GPS 1: detected u-blox"] == pytest.approx(11.0)
    assert when["EKF3 IMU0 origin set"] == pytest.approx(21.0)
    assert when["EKF3 IMU0 is using GPS"] == pytest.approx(43.0)


def test_set_message_interval_gives_the_requested_rate():
    _, g = ready_vehicle()
    assert g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10) == M.MAV_RESULT_ACCEPTED
    assert g.set_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10) == M.MAV_RESULT_ACCEPTED
    assert g.set_interval(M.MAVLINK_MSG_ID_SYS_STATUS, 2) == M.MAV_RESULT_ACCEPTED
    assert g.set_interval(M.MAVLINK_MSG_ID_SYSTEM_TIME, 1) == M.MAV_RESULT_ACCEPTED
    assert g.set_interval(M.MAVLINK_MSG_ID_ATTITUDE, 4, port=1) == M.MAV_RESULT_ACCEPTED
    t0 = g.t
    g.run_for(10.0)

    def count(mtype, port=0):
        return len([m for t, p, m in g.log if t > t0 + 1e-9 and p == port
                    and m.get_type() == mtype])

    assert count("GLOBAL_POSITION_INT") == 100
    assert count("LOCAL_POSITION_NED") == 100
    assert count("SYS_STATUS") == 20
    assert count("SYSTEM_TIME") == 10
    assert count("HEARTBEAT") == 10
    assert count("ATTITUDE") == 0 and count("ATTITUDE", port=1) == 40
    assert count("GLOBAL_POSITION_INT", port=1) == 0  # intervals are per port
    # GET_MESSAGE_INTERVAL reports it; -1 stops it; 0 restores the (zero) stream default
    assert g.command(M.MAV_CMD_GET_MESSAGE_INTERVAL,
                     M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == M.MAV_RESULT_ACCEPTED
    assert g.last("MESSAGE_INTERVAL").interval_us == 100000
    assert g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_SYS_STATUS,
                     0) == M.MAV_RESULT_ACCEPTED
    t1 = g.t
    g.run_for(3.0)
    assert g.messages("GLOBAL_POSITION_INT", since=t1 + 1e-6) == []
    assert g.messages("SYS_STATUS", since=t1 + 1e-6) == []
    assert len(g.messages("LOCAL_POSITION_NED", since=t1 + 1e-6)) == 30
    # a message the vehicle cannot send, and one without a default rate
    assert g.set_interval(M.MAVLINK_MSG_ID_SCALED_IMU, 10) == M.MAV_RESULT_FAILED
    assert g.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HOME_POSITION,
                     0) == M.MAV_RESULT_FAILED


def test_message_contents_after_warmup():
    v, g = ready_vehicle(sysid=2)
    for mid in (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, M.MAVLINK_MSG_ID_VFR_HUD,
                M.MAVLINK_MSG_ID_ATTITUDE):
        assert g.set_interval(mid, 1) == M.MAV_RESULT_ACCEPTED
    g.run_for(1.0)
    ss = g.last("SYS_STATUS")
    for bit in (M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_AHRS,
                M.MAV_SYS_STATUS_PREARM_CHECK):
        assert ss.onboard_control_sensors_present & bit
        assert ss.onboard_control_sensors_health & bit
    assert ss.onboard_control_sensors_enabled & M.MAV_SYS_STATUS_SENSOR_GPS
    gps = g.last("GPS_RAW_INT")
    assert gps.fix_type == M.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 6
    assert gps.lat == round(HOME.lat * 1e7) and gps.lon == round(HOME.lon * 1e7)
    st = g.last("SYSTEM_TIME")
    assert st.time_unix_usec == round((v.config.epoch_unix + g.messages("SYSTEM_TIME")[-1]
                                       .time_boot_ms / 1000.0) * 1e6)
    gpi = g.last("GLOBAL_POSITION_INT")
    assert (gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt) == (
        round(HOME.lat * 1e7), round(HOME.lon * 1e7), 584000, 0)
    assert g.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # requested one-off messages come after the ack
    n = len(g.log)
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE,
                     M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    assert [m.get_type() for _, p, m in g.log[n:] if p == 0] == ["COMMAND_ACK", "HOME_POSITION"]
    home = g.last("HOME_POSITION")
    assert (home.latitude, home.longitude, home.altitude) == (
        round(HOME.lat * 1e7), round(HOME.lon * 1e7), 584000)
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE,
                     M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    assert g.last("AUTOPILOT_VERSION").capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert g.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
    assert g.last("GPS_GLOBAL_ORIGIN").latitude == round(HOME.lat * 1e7)
    assert g.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_FAILED


def test_before_gps_no_time_and_no_local_position():
    v = SimVehicle(VehicleConfig(home=HOME, warmup=REALISTIC_WARMUP))
    g = Gcs(v)
    g.run(3.0)
    for mid in (M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                M.MAVLINK_MSG_ID_GPS_RAW_INT, M.MAVLINK_MSG_ID_SYS_STATUS):
        assert g.set_interval(mid, 2) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_FAILED
    g.run(10.0)
    health = g.last("SYS_STATUS").onboard_control_sensors_health
    assert not health & (M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK)
    assert g.messages("SYSTEM_TIME") and all(m.time_unix_usec == 0
                                             for m in g.messages("SYSTEM_TIME"))
    assert g.last("GPS_RAW_INT").fix_type == M.GPS_FIX_TYPE_NO_GPS
    assert g.messages("LOCAL_POSITION_NED") == []
    g.run(22.0)
    assert g.last("SYSTEM_TIME").time_unix_usec > 0
    assert g.messages("LOCAL_POSITION_NED")
    health = g.last("SYS_STATUS").onboard_control_sensors_health
    assert health & M.MAV_SYS_STATUS_SENSOR_GPS and not health & M.MAV_SYS_STATUS_PREARM_CHECK
    g.run(44.0)
    assert g.last("SYS_STATUS").onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def test_request_data_stream_uses_ardupilot_stream_groups():
    _, g = ready_vehicle()
    n = len(g.log)
    g.send(g.tx.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 5, 1))
    g.send(g.tx.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1))
    g.send(g.tx.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_EXTRA3, 1, 1))
    assert len(g.log) == n  # REQUEST_DATA_STREAM has no reply
    t0 = g.t
    g.run_for(10.0)
    assert len(g.messages("GLOBAL_POSITION_INT", since=t0 + 1e-6)) == 50
    assert len(g.messages("LOCAL_POSITION_NED", since=t0 + 1e-6)) == 50
    assert len(g.messages("SYS_STATUS", since=t0 + 1e-6)) == 20
    assert len(g.messages("GPS_RAW_INT", since=t0 + 1e-6)) == 20
    assert len(g.messages("SYSTEM_TIME", since=t0 + 1e-6)) == 10
    assert g.messages("ATTITUDE") == [] and g.messages("GLOBAL_POSITION_INT", port=1) == []
    # the request changed this port's stream-rate parameter, as ArduPilot's does
    g.send(g.tx.param_request_read_encode(1, 1, b"MAV1_POSITION", -1))
    assert g.last("PARAM_VALUE").param_value == 5
    # stop everything
    g.send(g.tx.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 0, 0))
    t1 = g.t
    g.run_for(3.0)
    assert {m.get_type() for t, p, m in g.log if t > t1 + 1e-6} == {"HEARTBEAT"}


def test_stream_rate_parameters_for_clients_that_ask_for_nothing():
    v = SimVehicle(VehicleConfig(home=HOME, params={"MAV1_POSITION": 4, "MAV1_EXT_STAT": 1}))
    g = Gcs(v)
    g.run(10.0)
    assert len(g.messages("GLOBAL_POSITION_INT")) == 41
    assert len(g.messages("SYS_STATUS")) == 11
    assert g.messages("GLOBAL_POSITION_INT", port=1) == []
    old = SimVehicle(VehicleConfig(home=HOME, stream_param_style="SR",
                                   params={"SR1_POSITION": 2}))
    g2 = Gcs(old)
    g2.run(5.0)
    assert g2.messages("GLOBAL_POSITION_INT", port=0) == []
    assert len(g2.messages("GLOBAL_POSITION_INT", port=1)) == 11
    with pytest.raises(ValueError, match="MAV9_POSITION"):
        SimVehicle(VehicleConfig(params={"MAV9_POSITION": 1}))


def test_arming_refused_before_ekf_ready_then_accepted():
    v = SimVehicle(VehicleConfig(home=HOME, warmup=REALISTIC_WARMUP))
    g = Gcs(v)
    g.run(5.0)
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    for t in (5.0, 15.0, 30.0):
        g.run(t)
        n = len(g.log)
        assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
        texts = [m.text for _, p, m in g.log[n:] if p == 0 and m.get_type() == "STATUSTEXT"]
        assert len(texts) == 1 and texts[0].startswith("PreArm: ")
        assert g.messages("STATUSTEXT", port=1)[-1].text == texts[0]  # on every port
        assert g.messages("STATUSTEXT", port=1)[-1].severity == M.MAV_SEVERITY_CRITICAL
        assert not v.armed
    # forcing does not help a mode that needs a position
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989) == M.MAV_RESULT_FAILED
    g.run(43.5)
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert v.armed
    g.run_for(1.0)
    assert g.last("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert g.last("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED  # already
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    assert not v.armed
    # a mode that cannot be armed in
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6) == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    assert g.texts()[-1] == "Arm: Mode not armable"


def test_full_guided_flight_with_real_timings():
    v, g = ready_vehicle()
    g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    g.set_interval(M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2)
    # GUIDED via SET_MODE (acked with command 11, as ArduPilot does)
    n = len(g.log)
    g.send(g.tx.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
    ack = [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in ack] == [(11, M.MAV_RESULT_ACCEPTED)]
    assert v.mode == 4
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_ACCEPTED
    # a second takeoff while climbing is refused
    g.run_for(3.0)
    assert g.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_TAKEOFF
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 20) == M.MAV_RESULT_FAILED
    climb = 3.0 + g.run_until(lambda: g.last("GLOBAL_POSITION_INT").relative_alt >= 9900, 20)
    assert 7.0 <= climb <= 10.0  # real SITL: 8.5 s
    g.run_for(3.0)
    gpi = g.last("GLOBAL_POSITION_INT")
    assert abs(gpi.relative_alt / 1000 - 10.0) < 0.05
    assert abs(gpi.alt / 1000 - 594.0) < 0.05
    assert g.last("HEARTBEAT").system_status == M.MAV_STATE_ACTIVE
    assert g.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_IN_AIR
    # 20 m north, given in global coordinates, altitude held
    target = ned_to_geodetic(HOME, 20.0, 0.0, 0.0)
    global_setpoint(g, target.lat, target.lon, 10.0)

    def north():
        m = g.last("GLOBAL_POSITION_INT")
        return geodetic_to_ned(HOME, m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)

    move = g.run_until(lambda: north()[0] >= 19.7, 15)
    assert 4.5 <= move <= 7.0  # real SITL: 5.6 s
    # ArduCopter overshoots a 20 m move by about 0.55 m and comes back slowly (its velocity
    # integrator unwinds; tests/test_moves.py): within 5 cm some 12 s after the setpoint
    g.run_for(8.0)
    n_, e_, d_ = north()
    assert abs(n_ - 20.0) < 1.0 and abs(e_) < 1.0 and abs(d_ + 10.0) < 1.0
    tn, te, td = v.position_ned
    assert math.dist((tn, te, td), (20.0, 0.0, -10.0)) < 0.05
    assert abs(g.last("GLOBAL_POSITION_INT").hdg - 0) < 100  # faced north
    # land, auto-disarm on the ground
    assert g.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    assert v.mode == 9
    g.run_for(2.0)
    assert g.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_LANDING
    # no disarm while flying unless forced
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED
    land = 2.0 + g.run_until(lambda: not v.armed, 60)
    assert 18.0 <= land <= 28.0  # real SITL: 23 s
    assert "Disarming motors" in g.texts()
    assert abs(v.position_ned[2]) < 1e-9 and v.landed
    g.run_for(1.5)
    assert g.last("HEARTBEAT").system_status == M.MAV_STATE_STANDBY
    assert not g.last("HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert abs(g.last("GLOBAL_POSITION_INT").relative_alt) < 20
    assert g.last("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_takeoff_refusals():
    v, g = ready_vehicle()
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    # disarmed
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    # COMMAND_INT in a frame other than GLOBAL_RELATIVE_ALT
    n = len(g.log)
    g.send(g.tx.command_int_encode(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                   0, 0, 0, 0, 0, 0, 10))
    acks = [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [M.MAV_RESULT_DENIED]
    # not upwards
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0) == M.MAV_RESULT_FAILED
    # a mode without user takeoff
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0) == 0
    assert g.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
    g.run_for(2.0)
    assert v.landed and v.position_ned[2] == 0.0
    # DO_SET_MODE without the custom-mode flag, an unknown mode
    assert g.command(M.MAV_CMD_DO_SET_MODE, 0, 4) == M.MAV_RESULT_DENIED
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                     8) == M.MAV_RESULT_FAILED
    assert g.texts()[-1] == "No such mode 8"


def test_auto_disarm_when_not_taking_off():
    v, g = ready_vehicle()
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    assert g.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    t_arm = g.t
    elapsed = g.run_until(lambda: not v.armed, 20, step=0.1)
    assert elapsed == pytest.approx(10.0, abs=0.15)  # DISARM_DELAY
    assert t_arm > 0


def test_setpoint_outside_guided_is_ignored():
    v, g = ready_vehicle()
    fly_to_10m(g)
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 5) == 0
    g.run_for(1.0)
    before = v.position_ned
    n = len(g.log)
    target = ned_to_geodetic(HOME, 20.0, 0.0, 0.0)
    global_setpoint(g, target.lat, target.lon, 10.0)
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_MASK,
                                                     0, 20, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    assert [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"] == []  # never acked
    g.run_for(5.0)
    assert math.dist(v.position_ned, before) < 1e-6
    assert v.mode == 5 and v.armed


def test_local_ned_frames_and_velocity_targets():
    v, g = ready_vehicle(heading_deg=90.0)
    fly_to_10m(g)

    def local(x, y, z, frame=M.MAV_FRAME_LOCAL_NED, mask=POS_MASK, vx=0.0, vy=0.0, vz=0.0):
        g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, frame, mask, x, y, z,
                                                         vx, vy, vz, 0, 0, 0, 0, 0))

    # (each move is given the time ArduCopter's slow return after its overshoot takes to
    # come within 5 cm: tests/test_moves.py)
    local(5.0, -3.0, -12.0)
    g.run_for(10.0)
    assert math.dist(v.position_ned, (5.0, -3.0, -12.0)) < 0.05
    local(2.0, 0.0, 1.0, frame=M.MAV_FRAME_LOCAL_OFFSET_NED)
    g.run_for(8.0)
    assert math.dist(v.position_ned, (7.0, -3.0, -11.0)) < 0.05
    # body frame: turn to face east first
    assert g.command(M.MAV_CMD_CONDITION_YAW, 90, 0, 1, 0) == M.MAV_RESULT_ACCEPTED
    g.run_for(5.0)
    assert v.yaw_deg == pytest.approx(90.0, abs=0.01)
    local(4.0, 0.0, 0.0, frame=M.MAV_FRAME_BODY_OFFSET_NED)
    g.run_for(8.0)
    assert math.dist(v.position_ned, (7.0, 1.0, -11.0)) < 0.05
    # velocity 1 m/s north for 3 s, then it stops by itself (GUID_TIMEOUT 3 s)
    local(0, 0, 0, mask=VEL_MASK, vx=1.0)
    g.run_for(2.0)
    assert v.velocity_ned[0] == pytest.approx(1.0, abs=0.01)
    g.run_for(6.0)
    assert abs(v.velocity_ned[0]) < 0.01
    assert 9.0 < v.position_ned[0] < 11.5
    # unsupported frame: stop and hold
    local(0.0, 0.0, -10.0, frame=M.MAV_FRAME_GLOBAL)
    held = v.position_ned
    g.run_for(3.0)
    assert math.dist(v.position_ned, held) < 0.5


def test_rtl_returns_home_and_lands():
    v, g = ready_vehicle()
    fly_to_10m(g)
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_MASK,
                                                     30, 40, -10, 0, 0, 0, 0, 0, 0, 0, 0))
    # 50 m: real ArduCopter settles (0.5 m, 0.3 m/s) after 12.2 s, within 0.1 m a little later
    g.run_for(17.0)
    assert math.dist(v.position_ned, (30.0, 40.0, -10.0)) < 0.1
    assert g.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    g.run_for(4.0)
    assert v.position_ned[2] == pytest.approx(-15.0, abs=0.2)  # RTL_ALT 15 m
    g.run_until(lambda: not v.armed, 90)
    assert math.dist(v.position_ned, (0.0, 0.0, 0.0)) < 0.05
    assert v.landed


def test_unknown_command_is_unsupported_and_other_systems_are_ignored():
    v, g = ready_vehicle()
    assert g.command(31999, 1, 2, 3) == M.MAV_RESULT_UNSUPPORTED
    assert g.command(M.MAV_CMD_DO_SET_SERVO, 5, 1500) == M.MAV_RESULT_UNSUPPORTED
    n = len(g.log)
    g.send(g.tx.command_long_encode(42, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0,
                                    0))
    assert [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"] == []
    assert v.stats["not_for_us"] == 1
    # COMMAND_INT gets acks too, broadcast target included
    n = len(g.log)
    g.send(g.tx.command_int_encode(0, 0, 0, 31999, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    acks = [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(31999, M.MAV_RESULT_UNSUPPORTED)]


def test_param_read_set_round_trip():
    v, g = ready_vehicle()
    g.send(g.tx.param_request_list_encode(1, 1))
    values = g.messages("PARAM_VALUE")
    names = [p.param_id for p in values]
    assert len(values) == values[0].param_count == len(set(names))
    assert [p.param_index for p in values] == list(range(len(values)))
    for name in ("SYSID_THISMAV", "WPNAV_SPEED", "WPNAV_ACCEL", "WPNAV_SPEED_UP",
                 "WPNAV_SPEED_DN", "FENCE_ENABLE", "FENCE_RADIUS", "FENCE_ALT_MAX",
                 "MAV1_POSITION", "MAV3_EXTRA1", "DISARM_DELAY"):
        assert name in names
    wp = values[names.index("WPNAV_SPEED")]
    assert wp.param_value == 1000.0 and wp.param_type == M.MAV_PARAM_TYPE_REAL32
    assert g.messages("PARAM_VALUE", port=1) == []
    # read by name and by index
    g.send(g.tx.param_request_read_encode(1, 1, b"FENCE_RADIUS", -1))
    assert (g.last("PARAM_VALUE").param_id, g.last("PARAM_VALUE").param_value) == \
        ("FENCE_RADIUS", 150.0)
    g.send(g.tx.param_request_read_encode(1, 1, b"", 0))
    assert g.last("PARAM_VALUE").param_id == names[0]
    n = len(g.log)
    g.send(g.tx.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert len(g.log) == n
    # set: the new value comes back on every port; integers are rounded
    g.send(g.tx.param_set_encode(1, 1, b"WPNAV_SPEED", 500.0, M.MAV_PARAM_TYPE_REAL32))
    assert g.last("PARAM_VALUE", port=2).param_value == 500.0
    assert v.get_param("WPNAV_SPEED") == 500.0
    g.send(g.tx.param_set_encode(1, 1, b"FENCE_ENABLE", 1.4, M.MAV_PARAM_TYPE_INT8))
    assert g.last("PARAM_VALUE").param_value == 1.0
    # SYSID_THISMAV: the vehicle answers under its new id at once
    g.send(g.tx.param_set_encode(1, 1, b"SYSID_THISMAV", 7, M.MAV_PARAM_TYPE_INT16))
    pv = g.last("PARAM_VALUE")
    assert (pv.param_id, pv.param_value, pv.get_srcSystem()) == ("SYSID_THISMAV", 7.0, 7)
    g.run_for(1.5)
    assert g.last("HEARTBEAT").get_srcSystem() == 7 and v.sysid == 7
    n = len(g.log)
    g.send(g.tx.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0))
    assert [m for _, p, m in g.log[n:] if m.get_type() == "COMMAND_ACK"] == []
    assert g.command(31999, target=7) == M.MAV_RESULT_UNSUPPORTED
    # out-of-range and NaN sets are ignored
    g.send(g.tx.param_set_encode(7, 1, b"SYSID_THISMAV", 0, M.MAV_PARAM_TYPE_INT16))
    g.send(g.tx.param_set_encode(7, 1, b"WPNAV_ACCEL", float("nan"), M.MAV_PARAM_TYPE_REAL32))
    assert v.sysid == 7 and v.get_param("WPNAV_ACCEL") == 250.0


def test_garbage_and_unknown_messages_are_ignored():
    v, g = ready_vehicle()
    rng = random.Random(1)
    g.send_bytes(bytes(rng.randrange(256) for _ in range(2000)))
    # the parser may be inside a garbage "frame" now, as a real one would: let it resync
    g.send_bytes(bytes(300))
    # a well-formed MAVLink 2 frame of a message id no dialect knows (CRC cannot check out)
    g.send_bytes(bytes([0xFD, 4, 0, 0, 0, 255, 190, 0x60, 0xEA, 0x00, 1, 2, 3, 4, 0x12, 0x34]))
    # valid messages the vehicle has no use for
    g.send(g.tx.attitude_encode(0, 0, 0, 0, 0, 0, 0))
    g.send(g.tx.mission_request_list_encode(1, 1))
    g.send(g.tx.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    # half a frame, then the rest: still parsed
    frame = g.tx.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(g.tx)
    g.send_bytes(frame[:7])
    g.send_bytes(frame[7:])
    assert g.last("COMMAND_ACK").command == 31999
    assert v.stats["bad_data"] > 0 and v.stats["ignored"] >= 2
    assert g.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0
    # MAVLink 1 input is understood too; the answer stays MAVLink 2
    v1 = M.MAVLink(None, srcSystem=255, srcComponent=190)
    frame1 = v1.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(
        v1, force_mavlink1=True)
    assert frame1[0] == 0xFE
    n = len(g.raw[0])
    g.send_bytes(frame1)
    assert g.raw[0][n] == 0xFD and g.last("COMMAND_ACK").command == 31999


def test_two_vehicles_with_different_homes_report_different_local_positions():
    home_b = ned_to_geodetic(HOME, 50.0, -30.0, 0.0)
    va, ga = ready_vehicle(home=HOME, sysid=1)
    vb, gb = ready_vehicle(home=home_b, sysid=2)
    target = ned_to_geodetic(HOME, 20.0, 10.0, 0.0)
    for g in (ga, gb):
        fly_to_10m(g)
        global_setpoint(g, target.lat, target.lon, 10.0)
        g.set_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 2)
        g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2)
        g.run_for(20.0)
    la, lb = ga.last("LOCAL_POSITION_NED"), gb.last("LOCAL_POSITION_NED")
    assert (la.x, la.y, la.z) == pytest.approx((20.0, 10.0, -10.0), abs=0.05)
    assert (lb.x, lb.y, lb.z) == pytest.approx((-30.0, 40.0, -10.0), abs=0.05)
    pa, pb = ga.last("GLOBAL_POSITION_INT"), gb.last("GLOBAL_POSITION_INT")
    assert abs(pa.lat - pb.lat) <= 2 and abs(pa.lon - pb.lon) <= 2  # ~2 cm
    assert va.position.lat == pytest.approx(vb.position.lat, abs=1e-7)


def _recorded_flight(seed: int) -> dict[int, bytes]:
    v = SimVehicle(VehicleConfig(home=HOME, seed=seed, gps_noise_m=0.5, baro_noise_m=0.2,
                                 wind_speed=5.0, wind_gust=0.5))
    g = Gcs(v)
    g.run(4.0)
    for mid in (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_ATTITUDE,
                M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_GPS_RAW_INT):
        g.set_interval(mid, 10)
    fly_to_10m(g)
    target = ned_to_geodetic(HOME, 20.0, 0.0, 0.0)
    global_setpoint(g, target.lat, target.lon, 10.0)
    g.run_for(10.0)
    return {p: bytes(b) for p, b in g.raw.items()}


def test_same_seed_gives_identical_bytes():
    a, b, c = _recorded_flight(7), _recorded_flight(7), _recorded_flight(8)
    assert a == b
    assert a[0] != c[0]
    assert len(a[0]) > 10000


def test_gps_noise_moves_estimate_and_truth_apart():
    v, g = ready_vehicle(gps_noise_m=1.0, baro_noise_m=0.3, seed=3)
    fly_to_10m(g)
    g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5)
    hold = v.estimated_position_ned
    start = v.position_ned
    rel, moved = [], []
    for _ in range(30):
        g.run_for(1.0)
        est, true = v.estimated_position_ned, v.position_ned
        # the controller holds its estimate on the target, so the truth carries the error; it
        # follows the estimate's drift (up to ~0.3 m/s here) at ArduCopter's PSC_POSXY_P of
        # 1/s, flying its true velocity (GPS Doppler), so the estimate strays up to ~0.8 m
        assert math.dist(est, hold) < 1.0
        moved.append(math.dist(true, start))
        rel.append(g.last("GLOBAL_POSITION_INT").relative_alt / 1000.0)
    assert all(abs(r - 10.0) < 0.3 for r in rel)
    assert 0.3 < max(moved) < 5.0


def test_hover_costs_nothing_between_messages():
    v, g = ready_vehicle()
    fly_to_10m(g)
    g.run_for(10.0)
    g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    d = v.next_deadline()
    assert d == pytest.approx(g.t, abs=0.021)
    g.run(d + 1e-6)
    assert v.next_deadline() - d == pytest.approx(0.1, abs=0.021)


def test_warmup_override_and_config_errors():
    v = SimVehicle(VehicleConfig(warmup=Warmup(boot=0.0, gps=0.1, origin=0.2, ready=0.3)))
    g = Gcs(v)
    g.run(0.5)
    assert v.ekf_ready
    with pytest.raises(ValueError):
        SimVehicle(VehicleConfig(stream_param_style="XX"))


@pytest.mark.parametrize("name", ["WPNAV_SPEED_DN", "WPNAV_SPEED", "LAND_SPEED_HIGH"])
def test_an_absurd_speed_parameter_is_flown_as_the_airframe_can(name):
    # Found by the fuzzer: WPNAV_SPEED_DN = 3.4e38 (ArduPilot takes it), with the accelerations
    # as absurd, made the point mass descend at 6,000 m/s, and GLOBAL_POSITION_INT's int16
    # velocity could no longer be packed.  An airframe flies 30 m/s at most.
    v, g = ready_vehicle()
    g.set_interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10)
    fly_to_10m(g)
    for p in (name, "WPNAV_ACCEL", "WPNAV_ACCEL_Z"):
        g.send(g.tx.param_set_encode(1, 1, p.encode(), 3.4e38, M.MAV_PARAM_TYPE_REAL32))
    since = g.t
    g.send(g.tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POS_MASK,
                                                     400, 0, -2, 0, 0, 0, 0, 0, 0, 0, 0))
    g.run_for(30.0)
    assert g.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
    g.run_until(lambda: v.landed, 60)
    pos = g.messages("GLOBAL_POSITION_INT", since=since)
    if name == "WPNAV_SPEED":
        assert max(math.hypot(m.vx, m.vy) for m in pos) > 2000   # it did fly faster than 10 m/s
    assert max(math.hypot(m.vx, m.vy) for m in pos) <= 3000 + 1     # cm/s, each axis
    assert max(abs(m.vz) for m in pos) <= 3000 + 1
