"""Depth hold: the ballast loop that keeps the depth the mission is at (pure core).

Why: the vehicle is unstable in depth. Its trapped air compresses with depth (SPEC 6), so
deeper is heavier and shallower is lighter, and a ballast speed integrates into buoyancy
(the piston keeps its place when the motor stops). The fuzzy rule base commands the
ballast only for the dive and rise tasks ("stop" otherwise), so without a loop on the
pressure depth a robot trimmed neutral drifts to the bottom or the surface within a minute
or two. This loop closes it on the pressure-derived depth, like the depth-hold mode of
ArduSub: while no vertical task is asked it holds the depth captured when the hold
engaged, and it lets go whenever a vertical task runs (the chain's most likely task is
D or U, the mission's nominal task is D or U, or the mission's bottom/surface escape is
active), capturing the depth again when that ends.

Law (depth d positive down, m; depth rate d_dot positive sinking, m/s; the ballast screw's
shaft angle counted positive for water in, theta = -phi_B, rad, dead-reckoned from the
encoder speed; ballast speed omega_B in rad/s of the shaft, negative takes water in):

- depth and rate: a fading-memory (g-h) filter on the measured depth with time constant
  tau: theta_f = exp(-dt / tau), g = 1 - theta_f^2, h = (1 - theta_f)^2, prediction
  d_p = d_f + d_dot dt, residual e = d - d_p, d_f = d_p + g e, d_dot += h e / dt;
- the piston angle wanted (PID on depth; the piston's water is the buoyancy, so this is a
  force command): with the depth error e_d = d* - d_f,
  theta* = theta_0 + k_p e_d - k_d d_dot + I, I += k_i e_d dt (|I| <= i_max), where
  theta_0 is the angle when the hold engaged (the trim guess);
- the screw follows it: omega_B = clip(-k_pos (theta* - theta), -omega_max, omega_max).

The vehicle's depth instability (deeper is heavier by dF/dd, 0.2 N/m for the simulated
hull) needs k_p's buoyancy per metre to exceed dF/dd; the defaults give the simulated hull
about 0.2 rad/s of bandwidth and 0.8 of damping (docs/evaluation.md).

The planner adds omega_B to the fuzzy controller's ballast output (which the default rules
leave at 0 outside the vertical tasks). Time passes in as an argument; nothing here reads
a clock or does I/O.
"""

from __future__ import annotations

import math

from services.planner.config import DepthHoldSection

__all__ = ["DepthHold"]


class DepthHold:
    """Ballast speed (rad/s) that holds a captured depth; see the module docstring."""

    __slots__ = (
        "_angle",
        "_angle0",
        "_d",
        "_i",
        "_i_max",
        "_k_d",
        "_k_i",
        "_k_p",
        "_k_pos",
        "_last_t",
        "_max_ballast",
        "_rate",
        "_tau",
        "enabled",
        "target_m",
    )

    def __init__(self, cfg: DepthHoldSection | None = None) -> None:
        c = DepthHoldSection() if cfg is None else cfg
        self.enabled = c.enabled
        self._k_p = c.k_p_rad_per_m
        self._k_d = c.k_d_rad_s_per_m
        self._k_i = c.k_i_rad_per_m_s
        self._i_max = c.i_max_rad
        self._k_pos = c.k_pos_per_s
        self._max_ballast = c.max_ballast_rad_s
        self._tau = c.rate_filter_s
        self._d: float | None = None
        self._rate = 0.0
        self._last_t: float | None = None
        self._angle = 0.0
        self._angle0 = 0.0
        self._i = 0.0
        self.target_m: float | None = None
        """The depth being held (m, positive down); None while released."""

    @property
    def depth_rate_m_s(self) -> float:
        """The filtered depth rate (m/s, positive sinking)."""
        return self._rate

    def observe(self, depth_m: float, ballast_speed_rad_s: float, t_s: float) -> float:
        """Feed one sample: depth (m, positive down) and the ballast shaft's measured speed
        (rad/s) at time ``t_s`` (s). Updates the rate filter and the dead-reckoned screw
        angle; returns the filtered depth (m). A non-finite depth is ignored; a clock that
        does not advance changes nothing."""
        d = float(depth_m)
        t = float(t_s)
        if self._d is None or self._last_t is None:
            if math.isfinite(d):
                self._d, self._last_t, self._rate = d, t, 0.0
                return d
            return 0.0
        dt = t - self._last_t
        if not dt > 0.0:
            return self._d
        self._last_t = t
        w = float(ballast_speed_rad_s)
        if math.isfinite(w):
            self._angle -= w * dt  # water-in angle: a negative speed takes water in
        if not math.isfinite(d):
            self._d += self._rate * dt
            return self._d
        theta = math.exp(-dt / self._tau)
        pred = self._d + self._rate * dt
        e = d - pred
        self._d = pred + (1.0 - theta * theta) * e
        self._rate += (1.0 - theta) * (1.0 - theta) * e / dt
        return self._d

    def ballast(self, depth_m: float, ballast_speed_rad_s: float, t_s: float, hold: bool) -> float:
        """One cycle: observe the sample, then the ballast speed (rad/s) of the law above
        while ``hold`` (capturing the depth and the screw angle when the hold engages),
        else 0."""
        last = self._last_t
        d = self.observe(depth_m, ballast_speed_rad_s, t_s)
        if not (hold and self.enabled):
            self.target_m = None
            return 0.0
        if self.target_m is None:
            self.target_m, self._angle0, self._i = d, self._angle, 0.0
        e = self.target_m - d
        if last is not None and self._last_t is not None and self._last_t > last:
            lim = self._i_max
            i = self._i + self._k_i * e * (self._last_t - last)
            self._i = lim if i > lim else -lim if i < -lim else i
        want = self._angle0 + self._k_p * e - self._k_d * self._rate + self._i
        out = -self._k_pos * (want - self._angle)
        lim = self._max_ballast
        return lim if out > lim else -lim if out < -lim else out
