"""Typed settings of the sensing service (SPEC section 2).

Units are SI unless a field name says otherwise. Per-sonar values are keyed by the sonar
letters F, B, L, R, D, U; per-motor values by ``thrust``, ``steer``, ``ballast``.
"""

from __future__ import annotations

from collections.abc import Mapping

from pydantic import Field, field_validator, model_validator

from services.common.messages import SONARS
from services.common.settings import Section

MOTORS = ("thrust", "steer", "ballast")
"""Motor order in every list of three."""


def _check_keys(name: str, value: Mapping[str, object], expected: tuple[str, ...]) -> None:
    missing = [k for k in expected if k not in value]
    extra = [k for k in value if k not in expected]
    if missing or extra:
        raise ValueError(
            f"{name} must have exactly the keys {list(expected)}; "
            f"missing {missing}, unknown {extra} (got {value!r})"
        )


class SensingConfig(Section):
    """Settings of the observers and the state estimator.

    The sonar mount distances are placeholders for a hull about 0.5 m long; measure them
    on the real vehicle. The encoder resolution default, 48 pulses per motor-shaft
    revolution, is a common optical encoder on small gear motors (12 slots, quadrature
    x4); the actual value depends on the encoder fitted and must be set per motor.
    """

    sonar_mount_m: dict[str, float] = Field(
        default_factory=lambda: {"F": 0.25, "B": 0.25, "L": 0.10, "R": 0.10, "D": 0.08, "U": 0.08}
    )
    """l_k: distance of sonar k's transducer from the hull centre along its axis, m."""
    min_range_m: float = Field(default=0.05, ge=0.0)
    """Readings below this are "no echo" (inside the sonar's blanking distance), m."""
    max_range_m: float = Field(default=5.0, gt=0.0)
    """Readings at or beyond this are "no echo", m."""
    encoder_ppr: dict[str, float] = Field(
        default_factory=lambda: {"thrust": 48.0, "steer": 48.0, "ballast": 48.0}
    )
    """R: encoder pulses (counts) per revolution of each motor shaft."""
    encoder_signs: dict[str, int] = Field(
        default_factory=lambda: {"thrust": 1, "steer": 1, "ballast": 1}
    )
    """+1/-1 per motor so that reported speeds use the command convention (positive
    thrust drives the vehicle forward)."""
    accel_lsb_per_g: float = Field(default=16384.0, gt=0.0)
    """Accelerometer scale (MPU-6050 +-2 g range)."""
    gyro_lsb_per_deg_s: float = Field(default=131.0, gt=0.0)
    """Gyroscope scale (MPU-6050 +-250 deg/s range)."""
    rho_kg_m3: float = Field(default=997.0, gt=0.0)
    """Water density: 997 fresh water, 1025 sea water."""
    g_m_s2: float = Field(default=9.80665, gt=0.0)
    """Gravitational acceleration."""
    p_atm_pa: float = Field(default=101325.0, gt=0.0)
    """Atmospheric pressure at the surface, Pa."""
    velocity_tau_s: float = Field(default=2.0, gt=0.0)
    """tau: time constant of the leak of the integrated surge speed toward the propeller
    speed. With an accelerometer bias b the surge error settles at most at |b| * tau."""
    k_prop_m_per_rad: float = 0.01
    """k_prop: steady surge speed per rad/s of the thrust shaft, m/s per (rad/s). 0.01
    gives 0.3 m/s at 30 rad/s (SPEC 6: a top speed of a few tens of cm/s)."""
    surface_calibration_samples: int = Field(default=25, ge=1)
    """Pressure frames averaged at start (robot at the surface) to find d_atm."""
    surface_reading: float | None = Field(default=None, gt=0.0)
    """A known transducer reading at the surface, d_atm (transducer units); None: the
    average of the first frames, taken with the robot at the surface. The simulated
    robot can start submerged, so `auv up --sim` sets its exact value."""
    max_gap_s: float = Field(default=0.5, gt=0.0)
    """A gap between frames longer than this restarts the differentiators and
    integrators' last samples (the estimate itself is kept)."""

    @field_validator("sonar_mount_m")
    @classmethod
    def _sonar_keys(cls, v: dict[str, float]) -> dict[str, float]:
        _check_keys("sonar_mount_m", v, SONARS)
        for k, x in v.items():
            if not (x >= 0.0):
                raise ValueError(f"sonar_mount_m.{k} must be >= 0 m, got {x!r}")
        return v

    @field_validator("encoder_ppr")
    @classmethod
    def _ppr_keys(cls, v: dict[str, float]) -> dict[str, float]:
        _check_keys("encoder_ppr", v, MOTORS)
        for k, x in v.items():
            if not (x > 0.0):
                raise ValueError(f"encoder_ppr.{k} must be > 0, got {x!r}")
        return v

    @field_validator("encoder_signs")
    @classmethod
    def _sign_keys(cls, v: dict[str, int]) -> dict[str, int]:
        _check_keys("encoder_signs", v, MOTORS)
        for k, x in v.items():
            if x not in (1, -1):
                raise ValueError(f"encoder_signs.{k} must be +1 or -1, got {x!r}")
        return v

    @model_validator(mode="after")
    def _ranges(self) -> SensingConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m ({self.min_range_m!r}) must be below max_range_m "
                f"({self.max_range_m!r})"
            )
        return self
