"""Point-mass kinematics and position controller of the simulated copter.

The vehicle is a point mass integrated at a fixed physics step (semi-implicit Euler).  Each axis
group (horizontal as a 2-D vector, vertical as a scalar) is driven either towards a position or
towards a velocity:

* position: the desired velocity comes from ArduPilot's ``sqrt_controller`` (linear with gain
  ``kp`` near the target, ``sqrt(2 a d)`` further out, so the vehicle brakes at exactly its
  acceleration limit), clipped to the speed limit; the velocity then moves towards it at most
  ``accel * dt`` per step.  Far from the target this is the time-optimal trapezoid (triangle) of
  ArduPilot's waypoint navigator; the last decimetres are a first-order (exponential) approach.
* velocity: the velocity moves towards the commanded one, acceleration-limited.

Speeds and accelerations are in m/s and m/s^2 (the vehicle converts ArduPilot's cm/s
parameters).  Positions are north/east/up of the EKF origin; up keeps the sign conventions of the
controller simple, the vehicle converts to NED at its surface.  The ground is flat at the
origin's altitude: ``up`` never goes below zero.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

GRAVITY = 9.80665

#: Gain of the final, linear part of the approach (1/s).  2/s reproduces ArduCopter SITL's
#: measured 20 m GUIDED move in about 5.6 s at the default WPNAV_SPEED/WPNAV_ACCEL.
DEFAULT_KP_XY = 2.0
DEFAULT_KP_Z = 2.0


@dataclass
class Limits:
    """Speed and acceleration limits of one control step (m/s, m/s^2)."""

    speed_xy: float
    accel_xy: float
    speed_up: float
    speed_down: float
    accel_z: float
    kp_xy: float = DEFAULT_KP_XY
    kp_z: float = DEFAULT_KP_Z


def sqrt_controller(error: float, kp: float, accel: float, dt: float) -> float:
    """Speed (>= 0) towards a target ``error`` metres away, as ArduPilot's sqrt_controller."""
    if error <= 0.0:
        return 0.0
    if accel <= 0.0:
        rate = error * kp
    else:
        linear_dist = accel / (kp * kp)
        if error > linear_dist:
            rate = math.sqrt(2.0 * accel * (error - 0.5 * linear_dist))
        else:
            rate = error * kp
    # never ask for more than closes the gap in one step: no overshoot from discretisation
    return min(rate, error / dt) if dt > 0 else rate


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
            en = pos_xy[0] - (self.n + on)
            ee = pos_xy[1] - (self.e + oe)
            dist = math.hypot(en, ee)
            if dist > 0.0:
                sp = min(sqrt_controller(dist, lim.kp_xy, lim.accel_xy, dt), lim.speed_xy)
                dvn, dve = en / dist * sp, ee / dist * sp
            else:
                dvn = dve = 0.0
        else:
            dvn, dve = vel_xy
        cn, ce = dvn - self.vn, dve - self.ve
        cmag = math.hypot(cn, ce)
        amax = lim.accel_xy * dt
        if cmag > amax > 0.0:
            cn, ce = cn / cmag * amax, ce / cmag * amax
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

    def step_free(self, dt: float, drag: float = 0.5) -> None:
        """Unpowered: fall under gravity, horizontal speed decaying with a linear drag (1/s)."""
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
