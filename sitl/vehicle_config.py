"""What makes one simulated vehicle what it is: ``VehicleConfig`` and its warm-up timeline."""

from __future__ import annotations

from dataclasses import dataclass, field

from sitl.vehicle_geo import Geodetic

#: ArduPilot SITL's default location (CMAC, Canberra).
DEFAULT_HOME = Geodetic(-35.363262, 149.165237, 584.0)


@dataclass(frozen=True)
class Warmup:
    """Seconds after boot at which the autopilot reaches each start-up milestone."""

    boot: float = 0.0    #: first HEARTBEAT; input before it is lost
    gps: float = 1.0     #: GPS detected with a 3D fix
    origin: float = 2.0  #: EKF origin and home set
    ready: float = 3.0   #: EKF using GPS; pre-arm checks pass


#: Real ArduCopter SITL at speedup 1 (docs/design.md, "Real ArduCopter SITL, as measured").
REALISTIC_WARMUP = Warmup(boot=2.0, gps=11.0, origin=21.0, ready=43.0)


@dataclass
class VehicleConfig:
    """Everything that makes one simulated vehicle (and its random stream) what it is."""

    sysid: int = 1
    home: Geodetic = DEFAULT_HOME
    heading_deg: float = 0.0
    ports: int = 3
    warmup: Warmup = field(default_factory=Warmup)
    boot_time: float = 0.0
    #: Unix time (s) at caller time 0: SYSTEM_TIME.time_unix_usec = epoch + now, once GPS is up.
    epoch_unix: float = 1_704_067_200.0
    #: SYSTEM_TIME's Unix time runs this much fast (ppm): a clock whose crystal drifts
    clock_drift_ppm: float = 0.0
    physics_hz: float = 50.0
    #: Longest run of physics ticks ``next_deadline`` lets pass unobserved while nothing is due
    #: (0: wake the caller every tick). Callers reading the true state in between must
    #: ``advance`` first; outputs are unaffected, they are all due at a deadline.
    batch_s: float = 0.0
    seed: int = 0
    #: Horizontal position error of the EKF (GPS), m (1-sigma), and its correlation time.
    gps_noise_m: float = 0.0
    gps_noise_tau_s: float = 20.0
    #: Height error (the EKF's height source is the barometer), m (1-sigma).
    baro_noise_m: float = 0.0
    baro_noise_tau_s: float = 20.0
    wind_speed: float = 0.0
    wind_from_deg: float = 0.0
    wind_gust: float = 0.0
    wind_gust_tau_s: float = 2.0
    #: Arming-to-lift-off time of a user takeoff (motor spool-up and throttle ramp).
    takeoff_delay_s: float = 2.0
    #: "MAV" (ArduPilot 4.7 MAVn_*, n = port + 1) or "SR" (older SRn_*, n = port).
    stream_param_style: str = "MAV"
    #: Parameter values at boot, like SITL's --defaults files.
    params: dict[str, float] = field(default_factory=dict)
    #: MAVLink 2 signing key already in storage (32 bytes; None: no key stored), and the
    #: timestamp stored with it (10 us units since 2015-01-01), as a reboot reads them back
    #: (``SimVehicle.signing.stored``).  Set at run time by SETUP_SIGNING.
    signing_key: bytes | None = field(default=None, repr=False)
    signing_timestamp: int = 0
