"""StateEstimator: raw frames to SI, clock unwrap, calibration, pass-through."""

from __future__ import annotations

import itertools
import math

import pytest
from pydantic import ValidationError

from services.common.messages import SensorFrame
from services.sensing.config import SensingConfig
from services.sensing.estimator import StateEstimator

G = 9.80665
LEVEL = [0, 0, 16384]  # 1 g up on z: at rest, level


def frame(
    t_ms: int,
    *,
    seq: int = 0,
    sonar: list[int] | None = None,
    accel: list[int] | None = None,
    gyro: list[int] | None = None,
    pressure: int = 100_000,
    enc: list[int] | None = None,
    rx_ns: int = 0,
) -> SensorFrame:
    return SensorFrame(
        seq=seq,
        t_ms=t_ms % (1 << 32),
        rx_ns=rx_ns,
        sonar_mm=sonar or [0xFFFF] * 6,
        sonar_age_ms=[0] * 6,
        accel_raw=accel or LEVEL,
        gyro_raw=gyro or [0, 0, 0],
        pressure_raw=pressure,
        encoders=enc or [0, 0, 0],
        flags=0,
    )


def test_passthrough_and_sonar() -> None:
    est = StateEstimator()
    s = est.update(frame(1234, seq=77, rx_ns=999, sonar=[1000, 0xFFFF, 40, 5000, 300, 4999]))
    assert (s.seq, s.t_ms, s.rx_ns) == (77, 1234, 999)
    assert s.t_s == pytest.approx(1.234, abs=1e-12)
    assert s.ranges_m == [
        pytest.approx(1.0),
        None,
        None,
        None,
        pytest.approx(0.3),
        pytest.approx(4.999),
    ]
    mounts = SensingConfig().sonar_mount_m
    assert len(s.obstacles_body_m) == 3
    assert s.obstacles_body_m[0] == pytest.approx([1.0 + mounts["F"], 0.0, 0.0])
    assert s.obstacles_body_m[1] == pytest.approx([0.0, 0.0, -(0.3 + mounts["D"])])
    assert s.obstacles_body_m[2] == pytest.approx([0.0, 0.0, 4.999 + mounts["U"]])


def test_inlined_sonar_conversion_equals_the_reference_functions() -> None:
    """The estimator inlines sonar_range_m and obstacle_points (a per-frame hot path): its
    ranges and points equal theirs exactly, at the window edges and across the wire range."""
    from services.sensing.observers import NO_ECHO_MM, obstacle_points, sonar_range_m

    cfg = SensingConfig()
    lo, hi = cfg.min_range_m, cfg.max_range_m
    edges = [0, 1, 49, 50, 51, 4998, 4999, 5000, 5001, 0xFFFE, NO_ECHO_MM]
    readings = edges + list(range(0, 6000, 37))
    est = StateEstimator(cfg)
    for i in range(0, len(readings), 6):
        mm = (readings[i : i + 6] + [NO_ECHO_MM] * 6)[:6]
        s = est.update(frame(1000 + i, sonar=mm))
        want = [sonar_range_m(m, lo, hi) for m in mm]
        assert s.ranges_m == want
        assert s.obstacles_body_m == obstacle_points(want, cfg.sonar_mount_m)


def test_clock_unwraps_across_u32() -> None:
    est = StateEstimator()
    start = (1 << 32) - 50
    ts = [est.update(frame(start + 20 * i)).t_s for i in range(6)]
    for a, b in itertools.pairwise(ts):
        assert b - a == pytest.approx(0.020, abs=1e-9)
    assert ts[0] == pytest.approx(start / 1000, abs=1e-9)


def test_device_reset_keeps_time_increasing() -> None:
    est = StateEstimator()
    t_before = [est.update(frame(10_000 + 20 * i)).t_s for i in range(3)][-1]
    after = est.update(frame(150)).t_s  # the firmware restarted its clock
    assert after == pytest.approx(t_before + 0.150, abs=1e-9)
    nxt = est.update(frame(170)).t_s
    assert nxt - after == pytest.approx(0.020, abs=1e-9)


def test_pressure_autocalibrates_then_reads_depth() -> None:
    cfg = SensingConfig(surface_calibration_samples=5)
    est = StateEstimator(cfg)
    for i in range(5):
        s = est.update(frame(20 * i, pressure=100_000 + (i - 2) * 10))  # noise around 100000
        assert abs(s.depth_m) < 0.003  # 20 counts of 1e5 = 20 Pa = 2.1 mm
    assert est.surface_reading == pytest.approx(100_000.0)
    h = 1.5
    d = round(100_000 * (1 + cfg.rho_kg_m3 * G * h / cfg.p_atm_pa))
    s = est.update(frame(200, pressure=d))
    assert s.depth_m == pytest.approx(h, abs=1e-4)  # integer rounding of d: < 1e-4 m


def test_explicit_surface_calibration() -> None:
    est = StateEstimator()
    est.calibrate_surface(50_000)
    d = 50_000 * (1 + 1025 * G * 1.0 / 101325)
    s = est.update(frame(0, pressure=round(d)))
    est2 = StateEstimator(SensingConfig(rho_kg_m3=1025.0))
    est2.calibrate_surface(50_000)
    s2 = est2.update(frame(0, pressure=round(d)))
    assert s2.depth_m == pytest.approx(1.0, abs=1e-3)
    assert s.depth_m == pytest.approx(1025 / 997, abs=1e-3)  # fresh-water density assumed


def test_encoder_speed_constant() -> None:
    est = StateEstimator()
    per_frame = [4, -2, 1]  # counts per 20 ms at 48 counts/rev
    for i in range(5):
        s = est.update(frame(20 * i, enc=[c * i for c in per_frame]))
    for c, w in zip(per_frame, s.motor_speed_rad_s, strict=True):
        assert w == pytest.approx(2 * math.pi * c / 48 / 0.020, abs=1e-9)


def test_encoder_i32_wrap() -> None:
    est = StateEstimator()
    top = (1 << 31) - 6
    for i in range(5):
        c = top + 4 * i
        if c >= 1 << 31:
            c -= 1 << 32  # the i32 counter wraps negative
        s = est.update(frame(20 * i, enc=[c, 0, 0]))
    assert s.motor_speed_rad_s[0] == pytest.approx(2 * math.pi * 4 / 48 / 0.020, abs=1e-9)


def test_encoder_signs_flip_speed() -> None:
    cfg = SensingConfig(encoder_signs={"thrust": -1, "steer": 1, "ballast": 1})
    est = StateEstimator(cfg)
    for i in range(4):
        s = est.update(frame(20 * i, enc=[4 * i, 0, 0]))
    assert s.motor_speed_rad_s[0] == pytest.approx(-2 * math.pi * 4 / 48 / 0.020, abs=1e-9)


def test_gyro_yaw_integrates_and_wraps() -> None:
    est = StateEstimator()
    # 131 LSB = 1 deg/s about z; 90 deg/s at 50 Hz for 3 s
    for i in range(151):
        s = est.update(frame(20 * i, gyro=[0, 0, 131 * 90]))
        if i == 50:
            assert s.attitude_rad[2] == pytest.approx(math.pi / 2, abs=1e-9)
    assert s.rates_rad_s[2] == pytest.approx(math.radians(90), abs=1e-12)
    assert s.attitude_rad[2] == pytest.approx(-math.pi / 2, abs=1e-9)  # 270 deg wraps
    assert s.ang_accel_rad_s2[2] == pytest.approx(0.0, abs=1e-9)


def test_angular_acceleration_of_linear_rate() -> None:
    est = StateEstimator()
    for i in range(6):
        s = est.update(frame(20 * i, gyro=[0, 131 * 5 * i, 0]))  # +5 deg/s per frame
    assert s.ang_accel_rad_s2[1] == pytest.approx(math.radians(5) / 0.020, abs=1e-9)


def test_initial_pitch_from_accelerometer() -> None:
    est = StateEstimator()
    th = 0.2  # nose down in FLU
    acc = [round(-16384 * math.sin(th)), 0, round(16384 * math.cos(th))]
    s = est.update(frame(0, accel=acc))
    assert s.attitude_rad[1] == pytest.approx(th, abs=1e-4)
    for i in range(1, 200):  # at rest, tilted: gravity is removed, surge stays ~0
        s = est.update(frame(20 * i, accel=acc))
    assert abs(s.surge_m_s) < 1e-3


def test_surge_converges_to_propeller_speed() -> None:
    cfg = SensingConfig()
    est = StateEstimator(cfg)
    per_frame = 4
    for i in range(1000):  # 20 s = 10 tau
        s = est.update(frame(20 * i, enc=[per_frame * i, 0, 0]))
    w = 2 * math.pi * per_frame / 48 / 0.020
    assert s.surge_m_s == pytest.approx(cfg.k_prop_m_per_rad * w, rel=1e-3)


def test_duplicate_time_and_gap_do_not_raise() -> None:
    est = StateEstimator()
    for i in range(4):
        s = est.update(frame(20 * i, enc=[4 * i, 0, 0]))
    again = est.update(frame(60, enc=[12, 0, 0]))
    assert again.motor_speed_rad_s == s.motor_speed_rad_s
    assert again.t_s == s.t_s
    gap = est.update(frame(5000, enc=[20, 0, 0]))  # 4.9 s gap: derivatives restart
    assert gap.motor_speed_rad_s[0] == 0.0
    nxt = est.update(frame(5020, enc=[24, 0, 0]))
    assert nxt.motor_speed_rad_s[0] == pytest.approx(2 * math.pi * 4 / 48 / 0.020, abs=1e-9)


def test_config_errors_name_key_and_value() -> None:
    with pytest.raises(ValidationError, match="sonar_mount_m"):
        SensingConfig(sonar_mount_m={"F": 0.1})
    with pytest.raises(ValidationError, match=r"encoder_ppr\.steer.*-3"):
        SensingConfig(encoder_ppr={"thrust": 48, "steer": -3, "ballast": 48})
    with pytest.raises(ValidationError, match="min_range_m"):
        SensingConfig(min_range_m=6.0)
    with pytest.raises(ValidationError, match="bogus"):
        SensingConfig(bogus=1)  # type: ignore[call-arg]
