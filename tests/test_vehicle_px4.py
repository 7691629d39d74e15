"""The PX4 personality of the simulated vehicle (``sitl.vehicle_px4``), driven with raw MAVLink.

Each test talks to one ``Px4Vehicle`` as a client on its port 0 would, on a virtual clock:
what PX4 says in its heartbeat, how OFFBOARD is entered and left, the takeoff, the altitude
frames, the parameters.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.modes import PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, mode_name, px4_custom_mode
from sitl.vehicle import VehicleConfig
from sitl.vehicle_geo import Geodetic, ned_to_geodetic
from sitl.vehicle_px4 import PX4_PARAMS, Px4Options, Px4Vehicle, make_vehicle

M = mavlink2
HOME = Geodetic(47.397742, 8.545594, 488.0)
DT = 0.05


class Client:
    """A MAVLink client on the vehicle's port 0, with its own clock."""

    def __init__(self, v: Px4Vehicle) -> None:
        self.v = v
        self.mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
        self.parser = M.MAVLink(None)
        self.t = 0.0
        self.got: list[tuple[float, object]] = []

    def send(self, msg) -> None:
        self.v.receive_bytes(0, msg.pack(self.mav), self.t)

    def run(self, seconds: float, each=None) -> None:
        end = self.t + seconds
        while self.t < end - 1e-9:
            self.t = round(self.t + DT, 6)
            if each is not None:
                each(self)
            for port, data in self.v.poll(self.t).items():
                if port == 0:
                    for m in self.parser.parse_buffer(data) or []:
                        self.got.append((self.t, m))

    def last(self, kind: str):
        for _, m in reversed(self.got):
            if m.get_type() == kind:
                return m
        return None

    def acks(self, command: int) -> list[int]:
        return [m.result for _, m in self.got
                if m.get_type() == "COMMAND_ACK" and m.command == command]

    def texts(self) -> list[str]:
        return [m.text for _, m in self.got if m.get_type() == "STATUSTEXT"]

    def command(self, command: int, *params: float) -> int:
        p = [*params, *([math.nan] * (7 - len(params)))]
        self.send(self.mav.command_long_encode(self.v.sysid, 1, command, 0, *p))
        self.run(DT)
        return self.acks(command)[-1]

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main,
                            sub)

    def setpoint(self, north: float, east: float, alt: float,
                 frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) -> None:
        g = ned_to_geodetic(HOME, north, east, 0.0)
        self.send(self.mav.set_position_target_global_int_encode(
            0, self.v.sysid, 1, frame, 0x0FF8, round(g.lat * 1e7), round(g.lon * 1e7), alt,
            0, 0, 0, 0, 0, 0, 0, 0))


def airborne(**px4) -> Client:
    """A vehicle armed and taken off to MIS_TAKEOFF_ALT, holding in AUTO.LOITER."""
    v = Px4Vehicle(VehicleConfig(sysid=2, home=HOME, epoch_unix=1.75e9), Px4Options(**px4))
    c = Client(v)
    c.run(4.0)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    c.run(12.0)
    return c


def test_heartbeat_modes_time_and_streams_are_px4s():
    v = Px4Vehicle(VehicleConfig(sysid=3, home=HOME, epoch_unix=1.75e9))
    c = Client(v)
    c.run(2.5)
    hb = c.last("HEARTBEAT")
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == px4_custom_mode(PX4_AUTO, PX4_AUTO_LOITER)
    assert mode_name(hb.autopilot, hb.custom_mode) == "AUTO.LOITER" == v.mode_name
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    # telemetry streams without being asked; SYSTEM_TIME is the host clock from boot
    kinds = {m.get_type() for _, m in c.got}
    assert {"GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE", "SYSTEM_TIME"} <= kinds
    first_time = next(m for _, m in c.got if m.get_type() == "SYSTEM_TIME")
    assert first_time.time_unix_usec > 0
    st = c.last("SYSTEM_TIME")
    assert st.time_unix_usec * 1e-6 == pytest.approx(1.75e9 + st.time_boot_ms * 1e-3, abs=1e-3)
    # a manual mode needs a remote control, which there is none of
    assert c.set_mode(3) == M.MAV_RESULT_TEMPORARILY_REJECTED
    # (PX4 acks DO_SET_MODE twice: ACCEPTED at once, then commander's answer)
    assert c.acks(M.MAV_CMD_DO_SET_MODE)[-2:] == [M.MAV_RESULT_ACCEPTED,
                                                  M.MAV_RESULT_TEMPORARILY_REJECTED]
    assert any("not available" in t for t in c.texts())


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds_in_loiter():
    c = airborne()
    v = c.v
    assert v.mode_name == "AUTO.LOITER" and v.armed
    assert c.last("GLOBAL_POSITION_INT").relative_alt * 1e-3 == pytest.approx(2.5, abs=0.1)
    modes = [mode_name(m.autopilot, m.custom_mode) for _, m in c.got
             if m.get_type() == "HEARTBEAT"]
    assert "AUTO.TAKEOFF" in modes and modes[-1] == "AUTO.LOITER"
    states = [m.landed_state for _, m in c.got if m.get_type() == "EXTENDED_SYS_STATE"]
    assert M.MAV_LANDED_STATE_ON_GROUND in states and states[-1] == M.MAV_LANDED_STATE_IN_AIR


def test_offboard_needs_a_setpoint_stream_and_leaves_when_it_stops():
    c = airborne()
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.v.mode_name == "AUTO.LOITER" and c.v.px4_stats["offboard_refused"] == 1

    def stream(cl):
        cl.setpoint(10.0, 5.0, 2.5)
    c.run(0.5, each=stream)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    c.run(10.0, each=stream)
    n, e, _ = c.v.position_ned
    assert (n, e) == pytest.approx((10.0, 5.0), abs=0.3)
    # the stream stops: after COM_OF_LOSS_T (1 s) the failsafe takes the vehicle (RTL)
    t_stop = c.t
    c.run(3.0)
    assert c.v.mode_name == "AUTO.RTL"
    assert any("Failsafe activated" in t for t in c.texts())
    left = next(t for t, m in c.got if t > t_stop and m.get_type() == "HEARTBEAT"
                and m.custom_mode != px4_custom_mode(PX4_OFFBOARD))
    assert left - t_stop <= 1.0 + 1.0 + DT   # the loss time plus one heartbeat


def test_offboard_loss_action_is_com_obl_rc_act_and_a_pilot_can_give_it_back():
    c = airborne()
    c.send(c.mav.param_set_encode(2, 1, b"COM_OBL_RC_ACT", struct_int(5), M.MAV_PARAM_TYPE_INT32))
    c.run(0.2)
    assert c.v.get_param("COM_OBL_RC_ACT") == 5

    def stream(cl):
        cl.setpoint(0.0, 0.0, 2.5)
    c.run(0.5, each=stream)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    c.run(2.0)   # no stream: hold
    assert c.v.mode_name == "AUTO.LOITER"
    # a pilot takes over while the setpoints stream on, then gives it back
    c.run(0.5, each=stream)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    assert c.set_mode(PX4_AUTO, PX4_AUTO_LOITER) == M.MAV_RESULT_ACCEPTED
    c.run(1.5, each=stream)
    assert c.v.mode_name == "AUTO.LOITER"   # setpoints in HOLD are not flown ...
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED   # ... but keep OFFBOARD possible
    assert c.v.mode_name == "OFFBOARD"


def struct_int(v: int) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<i", v))[0]


@pytest.mark.parametrize("bug", [True, False])
def test_relative_altitude_targets_are_held_low_as_on_px4_amsl_right(bug):
    c = airborne(rel_alt_sign_bug=bug)
    gap = c.v.px4.ref_alt_gap_m
    home_amsl = c.last("HOME_POSITION").altitude * 1e-3

    def rel(cl):
        cl.setpoint(0.0, 0.0, 15.0)
    c.run(0.5, each=rel)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    c.run(15.0, each=rel)
    held = c.last("GLOBAL_POSITION_INT").relative_alt * 1e-3
    assert held == pytest.approx(15.0 - (2 * gap if bug else 0.0), abs=0.1)

    def amsl(cl):
        cl.setpoint(0.0, 0.0, home_amsl + 15.0, frame=M.MAV_FRAME_GLOBAL_INT)
    c.run(15.0, each=amsl)
    assert c.last("GLOBAL_POSITION_INT").relative_alt * 1e-3 == pytest.approx(15.0, abs=0.1)
    # the estimator's reference sits below home by the gap
    origin = c.v.build(c.v.links.ports[0].mav, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, c.t)
    assert home_amsl - origin.altitude * 1e-3 == pytest.approx(gap, abs=0.01)


def test_parameters_are_px4s_with_bytewise_integers():
    v = Px4Vehicle(VehicleConfig(sysid=4, home=HOME))
    c = Client(v)
    c.run(1.0)
    c.send(c.mav.param_request_list_encode(4, 1))
    c.run(0.1)
    values = {m.param_id: m for _, m in c.got if m.get_type() == "PARAM_VALUE"}
    assert set(values) == set(PX4_PARAMS)
    assert values["MAV_SYS_ID"].param_value == pytest.approx(struct_int(4))
    assert values["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    # a takeoff altitude set by PARAM_SET is the one flown
    c.send(c.mav.param_set_encode(4, 1, b"MIS_TAKEOFF_ALT", 6.0, M.MAV_PARAM_TYPE_REAL32))
    c.run(3.0)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
    c.run(12.0)
    assert -v.position_ned[2] == pytest.approx(6.0, abs=0.1)


def test_make_vehicle_names_its_personalities():
    assert make_vehicle(VehicleConfig(), "px4").personality == "px4"
    assert type(make_vehicle(VehicleConfig())).__name__ == "SimVehicle"
    with pytest.raises(ValueError, match="personality"):
        make_vehicle(VehicleConfig(), "inav")


def test_companion_heartbeat_loss_is_reported_and_nothing_else():
    c = airborne()

    def hb(cl):
        cl.send(cl.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                        0, 0, 0))
    c.run(2.0, each=hb)
    c.run(7.0)
    assert "Connection to mission computer lost" in c.texts()
    assert c.v.mode_name == "AUTO.LOITER" and c.v.armed


def test_a_stale_heartbeat_after_the_offboard_request_is_no_pilot_for_the_backend():
    """The MAVSDK backend's reader, fed the frames of a PX4 that switches 1.2 s after acking
    (a heartbeat of the old mode always comes between): not a pilot's, then confirmed."""
    from onboard.autopilot import Heartbeat, MavsdkAutopilot

    c = airborne(mode_delay_s=1.2)
    ap = MavsdkAutopilot(2, HOME)
    ap.reader.handshake.begin()
    got = []

    def relay(cl):
        cl.setpoint(0.0, 0.0, 2.5)
        for port, data in cl.v.poll(cl.t).items():
            if port == 1:
                got.extend(e for e in ap.feed(data, cl.t) if isinstance(e, Heartbeat))
    c.run(0.5, each=relay)
    ap.reader.handshake.request(c.t)
    assert c.set_mode(PX4_OFFBOARD) == M.MAV_RESULT_ACCEPTED
    n = len(got)
    c.run(3.0, each=relay)
    after = got[n:]
    assert after[0].name == "AUTO.LOITER" and after[0].guided   # stale, and not a pilot's
    assert after[-1].name == "OFFBOARD" and after[-1].guided
    assert ap.reader.handshake.confirmed


def test_px4_mode_numbers():
    assert px4_custom_mode(PX4_OFFBOARD) == 0x0006_0000
    assert mode_name(M.MAV_AUTOPILOT_PX4, 0x0304_0000) == "AUTO.LOITER"


def test_the_fast_simulator_refuses_a_px4_scenario_by_name():
    import dataclasses

    from onboard.config import ConfigError
    from sitl.fastsim import FastSim
    from sitl.scenario import line_scenario

    sc = dataclasses.replace(line_scenario(2), personality="px4")
    with pytest.raises(ConfigError, match=r"personality.*mavswarm mission"):
        FastSim(sc)
