"""Typed configuration of the simulated robot: plant coefficients, sensor models, device.

Units: SI throughout (m, kg, s, N, Pa), angles in rad unless a key ends in ``_deg``, motor
speeds in rad/s of the motor shaft. The plant equations that use these coefficients are in
``services/sim/physics.py`` and docs/simulator.md; the defaults are calibrated so that the
vehicle reaches 0.28 m/s at 30 rad/s of thrust (0.58 rad/s of yaw at 30 rad/s of steer)
and reproduces the SPEC's reference experiment (0.85 m pool: bottom after ~45 s of suction,
surface ~50 s after expulsion starts).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator, model_validator

from services.common.settings import Section

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"
"""The firmware sources and Makefile (build outputs go in firmware/build/)."""

DEFAULT_WORLD = Path(__file__).parent / "worlds" / "pool.toml"
"""The default world: a pool with a wall ahead of the start (services/sim/worlds/pool.toml)."""


class PlantConfig(Section):
    """Coefficients of the plant model (SPEC section 6); every one appears in physics.py."""

    # --- hull and mass ---
    hull_radius_m: Positive = 0.10
    """Radius of the collision hull: a chain of spheres of this radius along body x (m)."""
    hull_half_length_m: NonNegative = 0.15
    """Distance of the first and last sphere centres from the hull centre along body x (m):
    the hull reaches hull_half_length + hull_radius fore and aft; 0 = one sphere."""
    dry_mass_kg: Positive = 6.0
    """Mass of the vehicle with an empty ballast chamber, m_dry (kg)."""
    hull_volume_m3: Positive = 0.006065
    """Displaced volume at the surface V_hull, including the trapped air (m^3)."""
    air_volume_m3: NonNegative = 0.00027
    """Part of V_hull that is trapped air, compressed with depth by Boyle's law (m^3)."""
    gravity_m_s2: Positive = 9.81
    """Local gravity g (m/s^2)."""
    atmospheric_pressure_pa: Positive = 101325.0
    """p_atm (Pa)."""
    added_mass_surge_kg: NonNegative = 0.6
    added_mass_sway_kg: NonNegative = 3.0
    added_mass_heave_kg: NonNegative = 3.0
    inertia_roll_kg_m2: Positive = 0.04
    inertia_pitch_kg_m2: Positive = 0.06
    inertia_yaw_kg_m2: Positive = 0.08
    """Rigid-body plus added moments of inertia (kg m^2)."""
    metacentric_height_m: NonNegative = 0.02
    """Distance BG of the centre of buoyancy above the centre of gravity (m): roll/pitch
    restoring moment m g BG sin(angle)."""

    # --- drag: F = -(quadratic * x|x| + linear * x) ---
    drag_surge_quad_kg_m: Positive = 8.0
    drag_surge_lin_kg_s: NonNegative = 0.3
    drag_sway_quad_kg_m: Positive = 30.0
    drag_sway_lin_kg_s: NonNegative = 1.0
    drag_heave_quad_kg_m: Positive = 60.0
    drag_heave_lin_kg_s: NonNegative = 1.0
    drag_roll_lin_n_m_s: NonNegative = 0.25
    drag_pitch_lin_n_m_s: NonNegative = 0.3
    drag_yaw_quad_n_m_s2: Positive = 0.05
    drag_yaw_lin_n_m_s: NonNegative = 0.002

    # --- propellers ---
    thrust_gear_ratio: Positive = 1.0
    """Propeller turns per motor turn, (r_D r_2)/(r_1 r_3) (SPEC section 6)."""
    thrust_coeff_n_s2: Positive = 8.0e-4
    """Propeller thrust T = k_T n|n| with n the propeller speed (N/(rad/s)^2)."""
    thrust_pitch_arm_m: float = 0.0
    """Height of the centre of gravity above the thrust line: pitch moment = arm * T (m)."""
    steer_gear_ratio: Positive = 1.0
    """Steering propeller turns per motor turn, r_4 / r_1 (SPEC section 6)."""
    steer_coeff_n_m_s2: Positive = 2.0e-5
    """Yaw moment N = -k_N n_S|n_S| (N m/(rad/s)^2): a negative steer speed turns left."""

    # --- motors ---
    motor_time_constant_s: Positive = 0.15
    """First-order lag of each shaft speed toward its command (s)."""
    motor_max_speed_rad_s: Positive = 30.0
    """Shaft speed limit of every motor (rad/s)."""
    motor_depth_loss_per_m: NonNegative = 0.0
    """Hydrostatic load: the reachable speed is command / (1 + loss * depth); 0 = none."""

    # --- ballast piston ---
    ballast_lead_m: Positive = 2.0e-4
    """Piston travel per motor revolution L (m): s_B = L phi_B / (2 pi)."""
    ballast_area_m2: Positive = 1.9635e-3
    """Chamber cross-section A = pi r^2 (m^2); default r = 25 mm."""
    ballast_stroke_m: Positive = 0.1
    """Largest piston displacement H_max (m)."""
    ballast_fill_k_m2_s: Positive = 9.8e-4
    """Fill law A dh/dt = k (H - h) (m^2/s); time constant A / k."""

    @model_validator(mode="after")
    def _air_within_hull(self) -> PlantConfig:
        if self.air_volume_m3 >= self.hull_volume_m3:
            raise ValueError(
                f"air_volume_m3 = {self.air_volume_m3} must be smaller than "
                f"hull_volume_m3 = {self.hull_volume_m3}"
            )
        return self


class SensorConfig(Section):
    """Sensor models (sensors.py): sonar cones and timing, IMU, pressure, encoders."""

    sonar_half_angle_deg: Annotated[float, Field(ge=0.0, le=30.0)] = 12.0
    """Half-angle of each sonar's cone (deg)."""
    sonar_rings: Annotated[int, Field(ge=0, le=3)] = 1
    """Rings of rays around the axis (ring i at i/rings of the half-angle)."""
    sonar_rays_per_ring: Annotated[int, Field(ge=3, le=16)] = 6
    sonar_max_incidence_deg: Annotated[float, Field(gt=0.0, le=90.0)] = 60.0
    """A flat pool face (wall, bottom, surface) echoes only at incidence angles up to this
    (deg, from its normal): smooth faces reflect specularly, away from the sonar."""
    sonar_mount_m: tuple[float, float, float, float, float, float] = (
        0.25,
        0.25,
        0.10,
        0.10,
        0.08,
        0.08,
    )
    """Mounting distance l_k of sonars F,B,L,R,D,U from the hull centre (m); the defaults
    match the sensing service's and lie on or inside the collision hull."""
    sonar_max_range_m: Positive = 5.0
    """At or beyond this range a sonar reports no echo (m)."""
    sonar_noise_m: NonNegative = 0.005
    sonar_noise_rel: NonNegative = 0.01
    """Range noise sigma = sonar_noise_m + sonar_noise_rel * range (m)."""
    sonar_lost_echo_prob: Probability = 0.02
    """Probability that a ping returns no echo although a surface is in range."""
    sound_speed_m_s: Positive = 1480.0
    sonar_dead_time_s: NonNegative = 0.001
    """Pause after each ping before the next sonar fires (s)."""
    accel_noise_m_s2: NonNegative = 0.02
    gyro_noise_rad_s: NonNegative = 0.002
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pressure_noise_pa: NonNegative = 20.0
    water_density_kg_m3: Positive | None = None
    """Density for the pressure model; None = the world's water density."""
    encoder_ppr: Annotated[int, Field(gt=0)] = 48
    """Encoder pulses per motor revolution R (same value as the sensing configuration)."""

    @field_validator("sonar_mount_m")
    @classmethod
    def _mount_positive(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        for k, x in zip("FBLRDU", v, strict=True):
            if not (math.isfinite(x) and x >= 0.0):
                raise ValueError(f"sonar {k}: mount distance {x} m must be >= 0")
        return v


class DeviceConfig(Section):
    """The simulated Arduino (device.py): timing, PWM mapping, links."""

    physics_rate_hz: Annotated[float, Field(ge=20.0, le=5000.0)] = 200.0
    sensor_period_ms: Annotated[int, Field(ge=5, le=1000)] = 20
    status_period_ms: Annotated[int, Field(ge=100, le=10000)] = 1000
    watchdog_ms: Annotated[int, Field(ge=10, le=10000)] = 300
    pwm_full_speed_rad_s: Positive = 30.0
    """Speed command of a full PWM word 255: speed = pwm / 255 * this (rad/s)."""
    pwm_dead_band: Annotated[int, Field(ge=0, le=100)] = 8
    """|pwm| at or below this commands zero speed."""
    motor_sign: tuple[int, int, int] = (1, 1, 1)
    """Spin direction of thrust, steer, ballast motor for a positive PWM word (+1 / -1)."""
    reset_on_open: bool = True
    """Reboot (HELLO) when a host opens the pty, as an Uno resets on DTR."""
    boot_delay_ms: Annotated[int, Field(ge=0, le=5000)] = 100
    """Silence after such a reset before HELLO (a real Uno's bootloader: 1-2 s)."""
    truth_rate_hz: Annotated[float, Field(gt=0.0, le=200.0)] = 25.0
    firmware_name: Annotated[str, Field(max_length=16)] = "auv-sim"
    pty_link: Path | None = None
    """Stable symlink to the pseudo-terminal's slave (None = none)."""
    tcp_host: str = "127.0.0.1"
    tcp_port: Annotated[int, Field(ge=0, le=65535)] = 5760

    @field_validator("motor_sign")
    @classmethod
    def _unit_signs(cls, v: tuple[int, int, int]) -> tuple[int, int, int]:
        for name, s in zip(("thrust", "steer", "ballast"), v, strict=True):
            if s not in (1, -1):
                raise ValueError(f"motor_sign of {name} must be +1 or -1, got {s}")
        return v


class HilSettings(Section):
    """Firmware in the loop (``[sim.firmware]``): the simavr harness that runs the real
    firmware (services/sim/hil.py) and the pin conversions; the firmware's own settings
    are build options (firmware/README.md). Used when ``sim.hil`` is true."""

    firmware_dir: Path = FIRMWARE_DIR
    """Directory holding the firmware Makefile."""
    realtime: bool = True
    """Throttle the simulated AVR to wall clock; False runs it as fast as the host can
    (several times real time: fine for protocol tests, wrong for timeout tests)."""
    wait_for_open: bool = True
    """Hold the AVR in reset until a client opens the pty, as a Uno resets on port open."""
    sound_speed_m_s: Positive = 1480.0
    """Speed of sound the harness times echoes with (m/s); the firmware's SOUND_SPEED_MPS
    build option must match (both 1480 by default)."""
    sonar_max_range_m: Positive = 5.0
    """At or beyond this range the harness gives no echo (firmware SONAR_MAX_MM / 1000)."""
    accel_lsb_per_g: Positive = 16384.0
    """MPU-6050 accelerometer scale at +-2 g (LSB per g)."""
    gyro_lsb_per_dps: Positive = 131.0
    """MPU-6050 gyroscope scale at +-250 deg/s (LSB per deg/s)."""
    pressure_full_scale_pa: Positive = 300_000.0
    """Absolute pressure at which the analog transducer reaches ADC count 1023 (Pa); the
    reading is proportional to absolute pressure: counts = 1023 * p_abs / full scale."""
    encoder_ppr: Annotated[int, Field(gt=0)] = 48
    """Encoder pulses per motor revolution R (same value as the sensing configuration)."""
    start_timeout_s: Positive = 60.0
    """How long :meth:`FirmwareInTheLoop.start` waits for the build and the pty path (s)."""
    speed_log_s: Positive = 30.0
    """The sim service logs the simulated AVR's real-time factor this often (s)."""


class SimConfig(Section):
    """Everything the simulated robot needs: ``[sim]`` of the robot's TOML."""

    world: Path = DEFAULT_WORLD
    """World file (TOML, docs/simulator.md)."""
    seed: int = 0
    """Seed of the sensor-noise generator: equal seeds give equal runs."""
    plant: PlantConfig = PlantConfig()
    sensors: SensorConfig = SensorConfig()
    device: DeviceConfig = DeviceConfig()
    hil: bool = False
    """Firmware in the loop: the real firmware runs in simavr behind the pty and the plant
    drives its pins (services/sim/hil_runner.py) instead of the simulated Arduino. The
    device's PWM mapping, rates and pty link still apply; its HELLO, watchdog and
    reset-on-open are the firmware's own then. ``auv up --sim --hil`` sets it."""
    firmware: HilSettings = HilSettings()

    @model_validator(mode="after")
    def _same_encoders(self) -> SimConfig:
        if self.firmware.encoder_ppr != self.sensors.encoder_ppr:
            raise ValueError(
                f"firmware.encoder_ppr = {self.firmware.encoder_ppr} must equal "
                f"sensors.encoder_ppr = {self.sensors.encoder_ppr} (one encoder, one R)"
            )
        return self
