"""Observers: raw sensor readings to physical quantities (SPEC section 2).

Pure code: no I/O, no clock reads, no globals; every time is an argument in seconds.
Plain Python floats throughout, because the estimator calls these at 50 Hz inside a
sub-millisecond latency budget and numpy's per-call overhead would dominate.

Frames and units: FLU body frame (x forward, y left, z up); depth positive down; angles
in rad; rates in rad/s; encoder angles and speeds in rad and rad/s of the motor shaft.
Attitude angles are (roll, pitch, yaw) about the body x, y, z axes by the right-hand
rule, so in FLU a positive pitch puts the nose *down* and a positive yaw turns left.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from services.common.messages import SONARS

TWO_PI = 2.0 * math.pi

SONAR_AXES: dict[str, tuple[float, float, float]] = {
    "F": (1.0, 0.0, 0.0),
    "B": (-1.0, 0.0, 0.0),
    "L": (0.0, 1.0, 0.0),
    "R": (0.0, -1.0, 0.0),
    "U": (0.0, 0.0, 1.0),
    "D": (0.0, 0.0, -1.0),
}
"""u_k: unit axis of each sonar in the body frame (SPEC 2)."""

NO_ECHO_MM = 0xFFFF
"""Wire value of a sonar range with no echo (docs/protocol.md)."""


class PressureCalibrationError(ValueError):
    """A surface reading is unusable (non-positive or non-finite)."""


# --- encoders and differentiation -----------------------------------------------------


def encoder_angle(count: float, pulses_per_rev: float) -> float:
    """Shaft angle from an accumulated encoder count: phi = 2*pi*eta / R, rad (SPEC 2)."""
    return TWO_PI * count / pulses_per_rev


def three_point_speed(x_t: float, x_t1: float, x_t2: float, dt: float) -> float:
    """Second-order backward difference on a uniform grid, units of x per second.

    x_dot_t = (3*x_t - 4*x_{t-1} + x_{t-2}) / (2*dt)  (SPEC 2), with ``x_t1`` = x_{t-1}
    and ``x_t2`` = x_{t-2}; exact for any quadratic in t. Used for encoder speed from
    angles and for angular acceleration from rates.
    """
    return (3.0 * x_t - 4.0 * x_t1 + x_t2) / (2.0 * dt)


class ThreePointDifferentiator:
    """Running second-order backward derivative of a sampled signal.

    Keeps the last three samples (t, x). On unequal steps it uses the derivative at t_n
    of the parabola through the three points, with h1 = t_n - t_{n-1} and
    h2 = t_{n-1} - t_{n-2}:

        x_dot = x_n (2h1+h2)/(h1(h1+h2)) - x_{n-1} (h1+h2)/(h1 h2) + x_{n-2} h1/(h2(h1+h2))

    which reduces to (3x_n - 4x_{n-1} + x_{n-2})/(2 dt) when h1 = h2 = dt and stays exact
    for quadratics on any grid. First sample: derivative 0 (nothing known yet). Second
    sample: first-order backward difference (x_1 - x_0)/h1. A sample whose time does not
    advance (t <= last t) is rejected with ``ValueError``; call :meth:`reset` after a gap.
    """

    __slots__ = ("_n", "_t0", "_t1", "_t2", "_x0", "_x1", "_x2")

    def __init__(self) -> None:
        self._n = 0
        self._t0 = self._t1 = self._t2 = 0.0  # t2 newest
        self._x0 = self._x1 = self._x2 = 0.0

    def reset(self) -> None:
        """Forget every sample."""
        self._n = 0

    @property
    def count(self) -> int:
        """Number of samples held (0..3)."""
        return self._n

    def update(self, t: float, x: float) -> float:
        """Add the sample x at time t (s) and return dx/dt at t (units of x per s)."""
        n = self._n
        if n and not t > self._t2:
            raise ValueError(f"sample time {t!r} s does not advance past {self._t2!r} s")
        self._t0, self._t1, self._t2 = self._t1, self._t2, t
        self._x0, self._x1, self._x2 = self._x1, self._x2, x
        if n == 0:
            self._n = 1
            return 0.0
        h1 = t - self._t1
        if n == 1:
            self._n = 2
            return (x - self._x1) / h1
        self._n = 3
        h2 = self._t1 - self._t0
        s = h1 + h2
        return x * (2.0 * h1 + h2) / (h1 * s) - self._x1 * s / (h1 * h2) + self._x0 * h1 / (h2 * s)


# --- attitude ------------------------------------------------------------------------


def trapezoid_step(value: float, dt: float, rate_prev: float, rate_now: float) -> float:
    """One trapezoidal integration step: value + dt * (rate_prev + rate_now) / 2 (SPEC 2).

    Exact when the rate is linear in time over the step; for a smooth rate the global
    error over a span T is at most T * dt^2 / 12 * max|rate''|.
    """
    return value + dt * (rate_prev + rate_now) * 0.5


class AttitudeIntegrator:
    """Roll, pitch, yaw (rad) by trapezoidal integration of the body rates (rad/s).

    angle(t_n) = angle(t_0) + sum_i (t_{i+1} - t_i) (omega_i + omega_{i+1}) / 2 (SPEC 2),
    each axis on its own. Treating body rates as Euler-angle rates is the small-angle
    approximation the SPEC prescribes; it holds while roll and pitch stay small, as they
    do on this passively stable hull. Angles are not wrapped here.
    """

    __slots__ = ("_has_prev", "_prev", "_t", "angles")

    def __init__(self, initial: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.angles = [float(initial[0]), float(initial[1]), float(initial[2])]
        self._prev = [0.0, 0.0, 0.0]
        self._t = 0.0
        self._has_prev = False

    def restart(self) -> None:
        """Forget the previous rate sample (after a gap); the angles are kept."""
        self._has_prev = False

    def update(self, t: float, rates: Sequence[float]) -> list[float]:
        """Add body rates (rad/s) sampled at t (s); return the angles [roll, pitch, yaw]."""
        wx, wy, wz = rates[0], rates[1], rates[2]
        if self._has_prev:
            dt = t - self._t
            if not dt > 0.0:
                raise ValueError(f"sample time {t!r} s does not advance past {self._t!r} s")
            a, p = self.angles, self._prev
            a[0] += dt * (p[0] + wx) * 0.5
            a[1] += dt * (p[1] + wy) * 0.5
            a[2] += dt * (p[2] + wz) * 0.5
        self._prev = [wx, wy, wz]
        self._t = t
        self._has_prev = True
        return self.angles


def wrap_angle(a: float) -> float:
    """Angle wrapped into [-pi, pi), rad."""
    return (a + math.pi) % TWO_PI - math.pi


# --- surge velocity -------------------------------------------------------------------


def gravity_body(roll: float, pitch: float, g: float) -> tuple[float, float, float]:
    """Gravity vector in the FLU body frame, m/s^2, for ZYX (yaw-pitch-roll) attitude.

    g_b = R^T (0, 0, -g) = (g sin(pitch), -g cos(pitch) sin(roll), -g cos(pitch) cos(roll)).
    An accelerometer measures specific force f = a - g_b, so a = f + g_b.
    """
    cp = math.cos(pitch)
    return (g * math.sin(pitch), -g * cp * math.sin(roll), -g * cp * math.cos(roll))


def surge_accel(f_x: float, pitch: float, g: float) -> float:
    """Forward acceleration a_x = f_x + g sin(pitch), m/s^2 (gravity removed; see
    :func:`gravity_body`). Roll does not enter the x axis. Ignores centripetal terms
    (the IMU sits at the hull centre)."""
    return f_x + g * math.sin(pitch)


class SurgeObserver:
    """Bounded surge-speed estimate v (m/s): accelerometer integral leaked toward the
    propeller speed (a complementary filter).

    Continuous form: dv/dt = a_x + (v_p - v) / tau, with v_p = k_prop * omega_thrust the
    propeller-derived speed. High frequencies come from the accelerometer, low
    frequencies from the propeller. Discrete step from t_n to t_{n+1} (dt):

        v*      = v_n + dt (a_n + a_{n+1}) / 2           (trapezoid, SPEC 2)
        v_{n+1} = v_p + (v* - v_p) exp(-dt / tau)         (exact leak over dt)

    Error bound: let e = v - v_true, with v_p = v_true and a measured accelerometer bias
    b (a = a_true + b, a_true linear over each step). Then e_{n+1} = (e_n + b dt)
    exp(-dt/tau); it settles at |b| dt / (exp(dt/tau) - 1) <= |b| tau, and since
    (tau + dt) exp(-dt/tau) <= tau, once |e| <= |b| tau it stays there for any dt. An
    error of the propeller model itself, |v_p - v_true| <= eps, adds at most eps.
    """

    __slots__ = ("_a_prev", "_has_prev", "_t", "k_prop", "tau", "v")

    def __init__(self, tau_s: float, k_prop: float, v0: float = 0.0) -> None:
        if not tau_s > 0.0:
            raise ValueError(f"tau_s must be > 0 s, got {tau_s!r}")
        self.tau = tau_s
        self.k_prop = k_prop
        self.v = v0
        self._a_prev = 0.0
        self._t = 0.0
        self._has_prev = False

    def restart(self) -> None:
        """Forget the previous acceleration sample (after a gap); v is kept."""
        self._has_prev = False

    def update(self, t: float, a_x: float, prop_speed_rad_s: float) -> float:
        """Add the forward acceleration a_x (m/s^2, gravity removed) and the thrust shaft
        speed (rad/s) sampled at t (s); return the surge estimate, m/s."""
        if self._has_prev:
            dt = t - self._t
            if not dt > 0.0:
                raise ValueError(f"sample time {t!r} s does not advance past {self._t!r} s")
            v_p = self.k_prop * prop_speed_rad_s
            v_star = self.v + dt * (self._a_prev + a_x) * 0.5
            self.v = v_p + (v_star - v_p) * math.exp(-dt / self.tau)
        self._a_prev = a_x
        self._t = t
        self._has_prev = True
        return self.v


# --- pressure and depth ---------------------------------------------------------------


def absolute_pressure(d: float, d_atm: float, p_atm: float) -> float:
    """p_abs = p_atm * d / d_atm, Pa (SPEC 2); d and d_atm in the transducer's units."""
    return p_atm * d / d_atm


def depth_from_reading(d: float, d_atm: float, p_atm: float, rho: float, g: float) -> float:
    """Depth h = (p_abs - p_atm) / (rho g), m, positive down (SPEC 2)."""
    return (p_atm * d / d_atm - p_atm) / (rho * g)


class SurfaceCalibrator:
    """Finds d_atm, the transducer reading at the surface, as the mean of the first
    ``samples`` readings (the robot starts at the surface), or takes it from
    :meth:`set` (an explicit calibrate-at-surface step, which ends the averaging).

    Until the averaging is complete the running mean is used, so depth reads about 0.
    """

    __slots__ = ("_n", "_sum", "d_atm", "done", "samples")

    def __init__(self, samples: int) -> None:
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples!r}")
        self.samples = samples
        self._n = 0
        self._sum = 0.0
        self.d_atm: float | None = None
        self.done = False

    def set(self, reading: float) -> None:
        """Take ``reading`` as the surface reading d_atm and stop averaging."""
        if not (math.isfinite(reading) and reading > 0.0):
            raise PressureCalibrationError(
                f"surface pressure reading must be finite and > 0, got {reading!r}"
            )
        self.d_atm = float(reading)
        self.done = True

    def feed(self, reading: float) -> float | None:
        """Add a reading while averaging; return the current d_atm (None if unknown)."""
        if not self.done and math.isfinite(reading) and reading > 0.0:
            self._n += 1
            self._sum += reading
            self.d_atm = self._sum / self._n
            if self._n >= self.samples:
                self.done = True
        return self.d_atm


# --- sonar ----------------------------------------------------------------------------


def sonar_range_m(raw_mm: int, min_range_m: float, max_range_m: float) -> float | None:
    """Range in m from a wire reading in mm; None ("no echo") for 0xFFFF, for readings
    below ``min_range_m`` and for readings at or beyond ``max_range_m`` (SPEC 2)."""
    if raw_mm == NO_ECHO_MM:
        return None
    r = raw_mm * 0.001
    if r < min_range_m or r >= max_range_m:
        return None
    return r


def obstacle_point(sonar: str, range_m: float, mount_m: float) -> list[float]:
    """Obstacle point (x, y, z) in the body frame, m: (l_k + s_k) * u_k (SPEC 2)."""
    ux, uy, uz = SONAR_AXES[sonar]
    d = mount_m + range_m
    return [d * ux, d * uy, d * uz]


def obstacle_points(
    ranges_m: Sequence[float | None], mounts_m: Mapping[str, float]
) -> list[list[float]]:
    """Body-frame obstacle points of the sonars with an echo, in the order F,B,L,R,D,U;
    ``ranges_m`` is in that order with None for no echo."""
    return [
        obstacle_point(k, r, mounts_m[k])
        for k, r in zip(SONARS, ranges_m, strict=True)
        if r is not None
    ]
