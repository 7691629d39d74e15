"""Point-mass kinematics and position controller of the simulated copter.

The vehicle is a point mass integrated at a fixed physics step (semi-implicit Euler).  Each axis
group (horizontal as a 2-D vector, vertical as a scalar) is driven either towards a position or
towards a velocity.

Horizontal position control is ArduCopter 4.7's GUIDED position controller (``GUID_OPTIONS`` 0:
``AC_PosControl::input_pos_xyz`` + ``update_xy_controller``, not WPNav's S-curves, so
``WPNAV_JERK`` plays no part), in three stages, all functions of the vehicle's parameters:

1. **Shaping** (``AP_Math/control.cpp``, ``shape_pos_vel_accel_xy`` and
   ``shape_vel_accel_xy``): a kinematic target (position, velocity, acceleration) moves
   towards the destination.  Its velocity demand is a sqrt controller of gain
   ``0.5 PSC_JERK_XY / WPNAV_ACCEL`` braking at *half* ``WPNAV_ACCEL`` (ArduPilot keeps the
   other half for corners), capped at ``WPNAV_SPEED``; its acceleration follows with gain
   ``PSC_JERK_XY / WPNAV_ACCEL``, at most ``WPNAV_ACCEL``, changing at most ``PSC_JERK_XY``.
   This alone sets the peak speeds of the measured moves (8.5 m/s on 50 m, not 10) and most of
   their time.
2. **Tracking**: the position P (``PSC_POSXY_P``, a sqrt controller limited by
   ``WPNAV_ACCEL``) adds a velocity correction to the target's velocity; the velocity PID
   (``PSC_VELXY_P/I/D``, ``_IMAX``, error and derivative filters ``_FLTE``/``_FLTD``) adds its
   acceleration to the target's.
3. **Airframe**: the tilt follows the demanded acceleration with the attitude controller's
   time constant ``ATC_INPUT_TC``, and rotor drag (:data:`AIRFRAME_DRAG`, linear in ground
   speed; mean wind is taken as compensated, gusts are not) takes its share.  The velocity
   PID's integrator builds up against the drag during a move and carries the vehicle past the
   destination when it brakes: that is the overshoot real ArduCopter shows (0.2 m on 5 m, 0.8 m
   on 50 m), and the slow return after it is why a 20 m move settles 2 s after it first comes
   within 0.5 m.

Measured on real ArduCopter 4.7 SITL (defaults, 20 m hover) and reproduced within 6% for
moves of 5-50 m in time to within 0.5 m, time to settled and peak speed (``tests/test_moves.py``
has the table).  Horizontal velocity control (GUIDED velocity targets, ``vel_xy``) is the
simpler model: the velocity moves towards the commanded one at most ``WPNAV_ACCEL``, no drag.

Vertical position control is a sqrt controller (linear with gain ``kp`` near the target,
``sqrt(2 a d)`` further out), clipped to the climb/descent speed, the velocity moving towards
it at most ``accel * dt`` per step; velocity control likewise.

Speeds and accelerations are in m/s and m/s^2 (the vehicle converts ArduPilot's cm/s
parameters).  Positions are north/east/up of the EKF origin; up keeps the sign conventions of the
controller simple, the vehicle converts to NED at its surface.  The ground is flat at the
origin's altitude: ``up`` never goes below zero.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from dataclasses import dataclass

GRAVITY = 9.80665

#: Horizontal position P gain (1/s): ArduCopter's PSC_POSXY_P default.
DEFAULT_KP_XY = 1.0
#: Gain of the final, linear part of the vertical approach (1/s).
DEFAULT_KP_Z = 2.0

#: Linear rotor drag of the simulated airframe (1/s: m/s^2 per m/s of ground speed).  The one
#: constant not an ArduPilot parameter: fitted to real ArduCopter 4.7 SITL's GUIDED moves of
#: 5-50 m (their overshoot, 0.23-0.80 m, and the settling it costs).  0.45 /s is 4.5 m/s^2 at
#: 10 m/s, a 25 degree tilt to hold that speed.
AIRFRAME_DRAG = 0.45


@dataclass
class Limits:
    """Limits and gains of one control step (m/s, m/s^2, m/s^3, 1/s, Hz, s).

    The horizontal ones are ArduCopter's: ``speed_xy``/``accel_xy`` from WPNAV_SPEED and
    WPNAV_ACCEL, ``jerk_xy`` PSC_JERK_XY, ``kp_xy`` PSC_POSXY_P, ``vel_*`` PSC_VELXY_*,
    ``input_tc`` ATC_INPUT_TC (defaults: ArduCopter's).
    """

    speed_xy: float
    accel_xy: float
    speed_up: float
    speed_down: float
    accel_z: float
    kp_xy: float = DEFAULT_KP_XY
    kp_z: float = DEFAULT_KP_Z
    jerk_xy: float = 5.0
    vel_p: float = 2.0
    vel_i: float = 1.0
    vel_d: float = 0.5
    vel_imax: float = 10.0
    vel_flte_hz: float = 5.0
    vel_fltd_hz: float = 5.0
    input_tc: float = 0.15


#: What a multirotor's motors can reach, m/s.  ArduPilot takes any WPNAV_* or LAND_* speed a
#: PARAM_SET gives it and asks for it; the airframe, not the autopilot, is what stops short.
AIRFRAME_SPEED_MAX = 30.0
#: The same for a horizontal acceleration, m/s^2 (an absurd WPNAV_ACCEL would also make the
#: shaping's gain PSC_JERK_XY / WPNAV_ACCEL vanish, and the vehicle never start).
AIRFRAME_ACCEL_MAX = 20.0
#: Position controller parameters the physics reads, each held to the range ArduPilot documents
#: (a PARAM_SET beyond it is stored and reported, but a point mass with, say, a negative gain
#: would fly off to infinity where a real copter would crash): name -> (least, most, scale).
_PSC_RANGES: dict[str, tuple[float, float, float]] = {
    "PSC_JERK_XY": (1.0, 20.0, 1.0),
    "PSC_POSXY_P": (0.5, 2.0, 1.0),
    "PSC_VELXY_P": (0.1, 6.0, 1.0),
    "PSC_VELXY_I": (0.02, 1.0, 1.0),
    "PSC_VELXY_D": (0.0, 1.0, 1.0),
    "PSC_VELXY_IMAX": (0.0, 4500.0, 0.01),   # cm/s/s
    "PSC_VELXY_FLTE": (0.0, 100.0, 1.0),
    "PSC_VELXY_FLTD": (0.0, 100.0, 1.0),
    "ATC_INPUT_TC": (0.0, 1.0, 1.0),
}


def airframe_speed(speed: float, least: float) -> float:
    """A commanded speed (m/s) as the airframe flies it: at least ``least``, at most
    :data:`AIRFRAME_SPEED_MAX` (NaN as ``least``)."""
    return min(max(speed, least), AIRFRAME_SPEED_MAX) if speed == speed else least


def _within(x: float, least: float, most: float) -> float:
    """``x`` held to [least, most] (NaN as ``least``)."""
    return min(max(x, least), most) if x == x else least


def copter_limits(p: Mapping[str, float], speed_xy: float, speed_up: float,
                  speed_dn: float) -> Limits:
    """The controller's limits from an ArduCopter's parameters ``p`` and the speeds (m/s) its
    mode flies at, each held to what the airframe can do."""
    g = {name: _within(p[name], lo, hi) * scale
         for name, (lo, hi, scale) in _PSC_RANGES.items()}
    return Limits(speed_xy=airframe_speed(speed_xy, 0.2),
                  accel_xy=_within(p["WPNAV_ACCEL"] / 100.0, 0.5, AIRFRAME_ACCEL_MAX),
                  speed_up=airframe_speed(speed_up, 0.1),
                  speed_down=airframe_speed(speed_dn, 0.1),
                  accel_z=max(p["WPNAV_ACCEL_Z"], 50.0) / 100.0,
                  kp_xy=g["PSC_POSXY_P"], jerk_xy=g["PSC_JERK_XY"], vel_p=g["PSC_VELXY_P"],
                  vel_i=g["PSC_VELXY_I"], vel_d=g["PSC_VELXY_D"],
                  vel_imax=g["PSC_VELXY_IMAX"], vel_flte_hz=g["PSC_VELXY_FLTE"],
                  vel_fltd_hz=g["PSC_VELXY_FLTD"], input_tc=g["ATC_INPUT_TC"])


def sqrt_controller(error: float, kp: float, accel: float, dt: float) -> float:
    """Rate (>= 0) towards a target ``error`` away, as ArduPilot's sqrt_controller."""
    if error <= 0.0:
        return 0.0
    if accel <= 0.0:
        rate = error * kp
    elif kp <= 0.0:
        rate = math.sqrt(2.0 * accel * error)
    else:
        linear_dist = accel / (kp * kp)
        if error > linear_dist:
            rate = math.sqrt(2.0 * accel * (error - 0.5 * linear_dist))
        else:
            rate = error * kp
    # never ask for more than closes the gap in one step: no overshoot from discretisation
    return min(rate, error / dt) if dt > 0 else rate


def _toward(x: float, y: float, length: float) -> tuple[float, float]:
    """The vector (x, y) scaled to ``length`` (zero stays zero)."""
    d = math.hypot(x, y)
    if d <= 0.0:
        return 0.0, 0.0
    return x / d * length, y / d * length


def _limit(x: float, y: float, length: float) -> tuple[float, float]:
    """The vector (x, y), shortened to at most ``length``."""
    d = math.hypot(x, y)
    if d > length:
        return (x / d * length, y / d * length) if length > 0.0 else (0.0, 0.0)
    return x, y


def _alpha(dt: float, hz: float) -> float:
    """Step of ArduPilot's first-order low-pass at ``hz`` (0: no filter)."""
    return dt / (dt + 1.0 / (2.0 * math.pi * hz)) if hz > 0.0 else 1.0


class GaussMarkov:
    """Zero-mean Gauss-Markov process of standard deviation ~``sigma`` and time constant ``tau``.

    The first-order process is passed through a first-order low-pass of time ``smooth``: a GPS
    error or a gust is continuous with a continuous rate, as an EKF's output is, rather than the
    rough path of a first-order process that no controller could follow.
    """

    def __init__(self, sigma: float, tau: float, rng: random.Random, dims: int = 2,
                 smooth: float = 1.0) -> None:
        self.sigma = sigma
        self.tau = tau
        self.smooth = smooth
        self.rng = rng
        self._raw = [rng.gauss(0.0, sigma) if sigma > 0 else 0.0 for _ in range(dims)]
        self.value = list(self._raw)
        self._phi = self._drive = self._alpha = 0.0
        self._dt = -1.0

    def step(self, dt: float) -> list[float]:
        """Advance by ``dt`` seconds and return the new value."""
        if self.sigma <= 0.0:
            return self.value
        if dt != self._dt:
            self._dt = dt
            self._phi = math.exp(-dt / self.tau) if self.tau > 0 else 0.0
            self._drive = self.sigma * math.sqrt(max(0.0, 1.0 - self._phi * self._phi))
            self._alpha = 1.0 - math.exp(-dt / self.smooth) if self.smooth > 0 else 1.0
        phi, drive, alpha, gauss = self._phi, self._drive, self._alpha, self.rng.gauss
        self._raw = [phi * r + drive * gauss(0.0, 1.0) for r in self._raw]
        self.value = [v + alpha * (r - v) for v, r in zip(self.value, self._raw, strict=True)]
        return self.value


class PointMass:
    """True kinematic state: position (north, east, up) in m, velocity in m/s."""

    def __init__(self) -> None:
        self.n = 0.0
        self.e = 0.0
        self.u = 0.0
        self.vn = 0.0
        self.ve = 0.0
        self.vu = 0.0
        # last acceleration, for the attitude a real copter would need to produce it
        self.an = 0.0
        self.ae = 0.0
        self.au = 0.0
        self.reset_xy()

    def reset_xy(self) -> None:
        """Disengage the horizontal position controller: the next position step starts it
        afresh from the vehicle's state (``AC_PosControl::init_xy_controller``)."""
        self._xy_on = False
        # shaped target (estimate frame): position, velocity, acceleration
        self._tn = self._te = self._tvn = self._tve = self._tan = self._tae = 0.0
        # velocity PID: integrator, filtered error, filtered derivative
        self._in = self._ie = self._efn = self._efe = self._dfn = self._dfe = 0.0
        # acceleration the tilt produces (before drag)
        self._ln = self._le = 0.0

    def _init_xy(self, on: float, oe: float) -> None:
        # the target starts where the vehicle is, as it moves; the integrator and the tilt
        # hold the present acceleration against the drag, so nothing jumps
        self._xy_on = True
        self._tn, self._te = self.n + on, self.e + oe
        self._tvn, self._tve = self.vn, self.ve
        self._tan, self._tae = self.an, self.ae
        self._in, self._ie = self.vn * AIRFRAME_DRAG, self.ve * AIRFRAME_DRAG
        self._efn = self._efe = self._dfn = self._dfe = 0.0
        self._ln, self._le = self.an + self._in, self.ae + self._ie

    def speed(self) -> float:
        """3-D speed in m/s."""
        return math.sqrt(self.vn * self.vn + self.ve * self.ve + self.vu * self.vu)

    def stopping_point(self, accel_xy: float, accel_z: float) -> tuple[float, float, float]:
        """Where the vehicle would stop braking at its acceleration limits (north, east, up)."""
        out = []
        for p, v, a in ((self.n, self.vn, accel_xy), (self.e, self.ve, accel_xy),
                        (self.u, self.vu, accel_z)):
            out.append(p + (v * abs(v) / (2.0 * a) if a > 0 else 0.0))
        return out[0], out[1], max(out[2], 0.0)

    def step(self, dt: float, lim: Limits, *,
             pos_xy: tuple[float, float] | None = None,
             vel_xy: tuple[float, float] = (0.0, 0.0),
             pos_z: float | None = None,
             vel_z: float = 0.0,
             est_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
             disturbance: tuple[float, float] = (0.0, 0.0)) -> None:
        """One control + integration step.

        ``pos_xy``/``pos_z`` are targets in the *estimated* frame (the controller only knows its
        estimate, true position + ``est_offset``); when None the group tracks ``vel_xy``/``vel_z``.
        ``disturbance`` is an uncompensated horizontal velocity (wind gusts).
        """
        on, oe, ou = est_offset
        # horizontal
        if pos_xy is not None:
            cn, ce = self._position_xy(dt, lim, pos_xy, on, oe)
        else:
            self._xy_on = False
            dvn, dve = vel_xy
            cn, ce = _limit(dvn - self.vn, dve - self.ve, lim.accel_xy * dt)
        # vertical
        if pos_z is not None:
            ez = pos_z - (self.u + ou)
            sp = sqrt_controller(abs(ez), lim.kp_z, lim.accel_z, dt)
            dvu = min(sp, lim.speed_up) if ez >= 0 else -min(sp, lim.speed_down)
        else:
            dvu = vel_z
        cu = dvu - self.vu
        azmax = lim.accel_z * dt
        if abs(cu) > azmax > 0.0:
            cu = math.copysign(azmax, cu)
        self._integrate(dt, cn, ce, cu, disturbance)

    def _position_xy(self, dt: float, lim: Limits, dest: tuple[float, float], on: float,
                     oe: float) -> tuple[float, float]:
        """One step of ArduCopter's horizontal position controller towards ``dest``
        (estimate frame; the module docstring has the stages): the velocity change."""
        if not self._xy_on:
            self._init_xy(on, oe)
        accel, jerk = lim.accel_xy, lim.jerk_xy
        # 1. shaping: advance the target, then steer its acceleration (jerk-limited)
        half = 0.5 * dt * dt
        self._tn += self._tvn * dt + self._tan * half
        self._te += self._tve * dt + self._tae * half
        self._tvn += self._tan * dt
        self._tve += self._tae * dt
        k_v = jerk / accel
        dn, de = dest[0] - self._tn, dest[1] - self._te
        sp = min(sqrt_controller(math.hypot(dn, de), 0.5 * k_v, 0.5 * accel, dt), lim.speed_xy)
        vtn, vte = _toward(dn, de, sp)
        wn, we = vtn - self._tvn, vte - self._tve
        atn, ate = _toward(wn, we, sqrt_controller(math.hypot(wn, we), k_v, jerk, dt))
        atn, ate = _limit(atn, ate, accel)
        jn, je = _limit(atn - self._tan, ate - self._tae, jerk * dt)
        self._tan += jn
        self._tae += je
        # 2. tracking: position P on the estimate, velocity PID, the target's feed-forward
        pn, pe = self._tn - (self.n + on), self._te - (self.e + oe)
        pn, pe = _toward(pn, pe, sqrt_controller(math.hypot(pn, pe), lim.kp_xy, accel, dt))
        a_e, a_d = _alpha(dt, lim.vel_flte_hz), _alpha(dt, lim.vel_fltd_hz)
        efn = self._efn + a_e * (self._tvn + pn - self.vn - self._efn)
        efe = self._efe + a_e * (self._tve + pe - self.ve - self._efe)
        self._dfn += a_d * ((efn - self._efn) / dt - self._dfn)
        self._dfe += a_d * ((efe - self._efe) / dt - self._dfe)
        self._efn, self._efe = efn, efe
        self._in, self._ie = _limit(self._in + lim.vel_i * efn * dt,
                                    self._ie + lim.vel_i * efe * dt, lim.vel_imax)
        cmd_n = lim.vel_p * efn + self._in + lim.vel_d * self._dfn + self._tan
        cmd_e = lim.vel_p * efe + self._ie + lim.vel_d * self._dfe + self._tae
        # 3. airframe: the tilt lags the demand; rotor drag takes its share
        a_t = dt / (dt + lim.input_tc)
        self._ln += a_t * (cmd_n - self._ln)
        self._le += a_t * (cmd_e - self._le)
        return ((self._ln - AIRFRAME_DRAG * self.vn) * dt,
                (self._le - AIRFRAME_DRAG * self.ve) * dt)

    def step_free(self, dt: float, drag: float = 0.5) -> None:
        """Unpowered: fall under gravity, horizontal speed decaying with a linear drag (1/s)."""
        self._xy_on = False
        decay = math.exp(-drag * dt)
        self._integrate(dt, self.vn * (decay - 1.0), self.ve * (decay - 1.0), -GRAVITY * dt,
                        (0.0, 0.0))

    def _integrate(self, dt: float, dvn: float, dve: float, dvu: float,
                   disturbance: tuple[float, float]) -> None:
        self.vn += dvn
        self.ve += dve
        self.vu += dvu
        self.an, self.ae, self.au = dvn / dt, dve / dt, dvu / dt
        self.n += (self.vn + disturbance[0]) * dt
        self.e += (self.ve + disturbance[1]) * dt
        self.u += self.vu * dt
        if self.u <= 0.0:
            self.u = 0.0
            if self.vu < 0.0:
                self.vu = 0.0
                self.au = 0.0

    def snap(self, n: float, e: float, u: float) -> None:
        """Put the vehicle at rest exactly at a point (true frame)."""
        self.n, self.e, self.u = n, e, max(u, 0.0)
        self.vn = self.ve = self.vu = 0.0
        self.an = self.ae = self.au = 0.0
        self.reset_xy()

    def stop(self) -> None:
        """Zero velocity and acceleration where the vehicle is."""
        self.snap(self.n, self.e, self.u)


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def attitude_for(an: float, ae: float, yaw: float,
                 wind_accel: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
    """Roll and pitch (rad) a multirotor needs for a horizontal acceleration (NED, m/s^2)."""
    fn, fe = an + wind_accel[0], ae + wind_accel[1]
    c, s = math.cos(yaw), math.sin(yaw)
    forward = c * fn + s * fe
    right = -s * fn + c * fe
    pitch = -math.atan2(forward, GRAVITY)
    roll = math.atan2(right * math.cos(pitch), GRAVITY)
    return roll, pitch
