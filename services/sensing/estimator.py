"""State estimator: one raw SENSORS frame in, one estimated state out (SPEC section 2).

Pure: no I/O, no clock reads. Time comes from the frames themselves (the firmware's
millisecond clock, unwrapped). It runs at the frame rate (50 Hz) inside the chain's
sub-millisecond latency budget, so it works on plain Python floats, never numpy.

Raw wire units (docs/protocol.md): sonar mm (0xFFFF = no echo); accelerometer LSB
(``accel_lsb_per_g``); gyroscope LSB (``gyro_lsb_per_deg_s``); pressure in the
transducer's units, proportional to absolute pressure; encoders accumulated signed i32
counts; firmware time u32 ms, wrapping.
"""

from __future__ import annotations

import math

from services.common.messages import SONARS, EstimatedState, SensorFrame
from services.sensing.config import MOTORS, SensingConfig
from services.sensing.observers import (
    NO_ECHO_MM,
    SONAR_AXES,
    AttitudeIntegrator,
    SurfaceCalibrator,
    SurgeObserver,
    ThreePointDifferentiator,
    depth_from_reading,
    surge_accel,
    wrap_angle,
)

_U32 = 1 << 32
_U32_HALF = 1 << 31
_DEG = math.pi / 180.0


class StateEstimator:
    """Turns raw :class:`SensorFrame` s into :class:`EstimatedState` s.

    - Time: ``t_s`` is the firmware clock unwrapped across u32 wraps, in s. A clock that
      steps backwards by more than half the u32 range is a device reset: ``t_s`` then
      continues from the last value (t_s = last + new t_ms / 1000) so it never decreases,
      and the differentiators and integrators restart from the next frames. A frame with
      the same time as the previous one updates the instantaneous values (ranges, depth,
      rates) but not the integrated or differentiated ones.
    - A gap longer than ``max_gap_s`` restarts the differentiators and integrators too
      (the attitude and surge estimates are kept).
    - Pressure: d_atm is the mean of the first ``surface_calibration_samples`` readings
      (the robot starts at the surface), or set by :meth:`calibrate_surface`.
    - Attitude: roll and pitch start from the first frame's accelerometer (at rest it
      measures -g_b), yaw at 0; then gyro rates are integrated by trapezoid. Yaw is
      reported wrapped into [-pi, pi).
    - Encoders: counts unwrapped across i32 wraps and taken relative to the first frame
      (shaft angle 0 there, which keeps float precision), signed by ``encoder_signs``, turned
      into shaft angles and differentiated by the three-point rule into rad/s.
    - Surge: :class:`SurgeObserver` (bounded; error <= |bias| * tau).
    """

    def __init__(self, config: SensingConfig | None = None) -> None:
        cfg = config or SensingConfig()
        self.config = cfg
        self._accel_scale = cfg.g_m_s2 / cfg.accel_lsb_per_g
        self._gyro_scale = _DEG / cfg.gyro_lsb_per_deg_s
        self._enc_scale = [
            cfg.encoder_signs[m] * 2.0 * math.pi / cfg.encoder_ppr[m] for m in MOTORS
        ]
        self._mounts = dict(cfg.sonar_mount_m)
        # per sonar F..U: its body axis u_k and mount l_k, for the points (l_k + s_k) u_k
        self._sonar_geometry = tuple((*SONAR_AXES[k], self._mounts[k]) for k in SONARS)
        # settings read every frame, as plain attributes (cheaper than the model's)
        self._range_window = (cfg.min_range_m, cfg.max_range_m)
        self._p_atm, self._rho, self._g = cfg.p_atm_pa, cfg.rho_kg_m3, cfg.g_m_s2
        self._surface = SurfaceCalibrator(cfg.surface_calibration_samples)
        if cfg.surface_reading is not None:
            self._surface.set(cfg.surface_reading)
        self._attitude = AttitudeIntegrator()
        self._surge = SurgeObserver(cfg.velocity_tau_s, cfg.k_prop_m_per_rad)
        self._enc_diff = [ThreePointDifferentiator() for _ in MOTORS]
        self._rate_diff = [ThreePointDifferentiator() for _ in range(3)]
        self._started = False
        self._last_raw_ms = 0
        self._epoch_ms = 0
        self._last_t_ms = 0  # unwrapped
        self._last_counts = [0, 0, 0]
        self._count_offset = [0, 0, 0]
        self._motor_speed = [0.0, 0.0, 0.0]
        self._ang_accel = [0.0, 0.0, 0.0]
        self._depth = 0.0

    @property
    def surface_reading(self) -> float | None:
        """d_atm in use (transducer units), None before the first pressure reading."""
        return self._surface.d_atm

    def calibrate_surface(self, reading: float) -> None:
        """Take ``reading`` (transducer units) as the surface reading d_atm from now on."""
        self._surface.set(reading)

    def _restart(self) -> None:
        for d in self._enc_diff:
            d.reset()
        for d in self._rate_diff:
            d.reset()
        self._attitude.restart()
        self._surge.restart()

    def _unwrap_time(self, raw: int) -> tuple[int, bool]:
        """Unwrapped ms and whether continuity was broken (reset or gap)."""
        if not self._started:
            self._started = True
            self._last_raw_ms = raw
            self._epoch_ms = 0
            self._last_t_ms = raw
            return raw, True
        delta = (raw - self._last_raw_ms) % _U32
        broken = False
        if delta < _U32_HALF:
            t = self._last_t_ms + delta
        else:  # backwards: the device restarted its clock
            t = self._last_t_ms + raw
            broken = True
        self._last_raw_ms = raw
        if (t - self._last_t_ms) * 0.001 > self.config.max_gap_s:
            broken = True
        self._last_t_ms = t
        return t, broken

    def update(self, frame: SensorFrame) -> EstimatedState:
        """Estimate the state at ``frame``'s time; copies seq, t_ms and rx_ns through."""
        prev_t_ms = self._last_t_ms
        first = not self._started
        t_ms, broken = self._unwrap_time(frame.t_ms)
        if broken and not first:
            self._restart()
        advance = first or broken or t_ms > prev_t_ms
        t = t_ms * 0.001

        # sonar: sonar_range_m and obstacle_points (SPEC 2), inlined (same arithmetic)
        lo, hi = self._range_window
        ranges: list[float | None] = []
        points: list[list[float]] = []
        for mm, (ux, uy, uz, mount) in zip(frame.sonar_mm, self._sonar_geometry, strict=True):
            r = mm * 0.001
            if mm == NO_ECHO_MM or r < lo or r >= hi:
                ranges.append(None)
            else:
                ranges.append(r)
                d = mount + r
                points.append([d * ux, d * uy, d * uz])

        # pressure
        d = float(frame.pressure_raw)
        d_atm = self._surface.feed(d)
        if d_atm is not None and d > 0.0:
            self._depth = depth_from_reading(d, d_atm, self._p_atm, self._rho, self._g)

        # IMU
        sa, sg = self._accel_scale, self._gyro_scale
        ar, gr = frame.accel_raw, frame.gyro_raw
        fx, fy, fz = ar[0] * sa, ar[1] * sa, ar[2] * sa
        rates = [gr[0] * sg, gr[1] * sg, gr[2] * sg]
        if first:
            att = self._attitude.angles
            att[0] = math.atan2(fy, fz)
            att[1] = math.atan2(-fx, math.hypot(fy, fz))

        # encoders: unwrap i32 counts so the angle stays continuous
        counts = frame.encoders
        for i in range(3):
            c = counts[i]
            if first:  # count from the first frame: small angles keep float precision
                self._count_offset[i] = -c
            else:
                step = (c - self._last_counts[i]) % _U32
                if step >= _U32_HALF:
                    step -= _U32
                self._count_offset[i] += step - (c - self._last_counts[i])
            self._last_counts[i] = c

        if advance:
            att = self._attitude.update(t, rates)
            for i in range(3):
                phi = (counts[i] + self._count_offset[i]) * self._enc_scale[i]
                self._motor_speed[i] = self._enc_diff[i].update(t, phi)
                self._ang_accel[i] = self._rate_diff[i].update(t, rates[i])
            a_x = surge_accel(fx, att[1], self._g)
            surge = self._surge.update(t, a_x, self._motor_speed[0])
        else:
            att = self._attitude.angles
            surge = self._surge.v

        return EstimatedState(
            seq=frame.seq,
            t_ms=frame.t_ms,
            rx_ns=frame.rx_ns,
            t_s=t,
            ranges_m=ranges,
            depth_m=self._depth,
            attitude_rad=[att[0], att[1], wrap_angle(att[2])],
            rates_rad_s=rates,
            ang_accel_rad_s2=list(self._ang_accel),
            surge_m_s=surge,
            motor_speed_rad_s=list(self._motor_speed),
            obstacles_body_m=points,
        )
