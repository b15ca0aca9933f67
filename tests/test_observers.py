"""Observers against analytic signals with stated error bounds (SPEC section 2)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sensing.observers import (
    AttitudeIntegrator,
    PressureCalibrationError,
    SurfaceCalibrator,
    SurgeObserver,
    ThreePointDifferentiator,
    absolute_pressure,
    depth_from_reading,
    encoder_angle,
    gravity_body,
    obstacle_point,
    obstacle_points,
    sonar_range_m,
    surge_accel,
    three_point_speed,
    trapezoid_step,
    wrap_angle,
)

finite = st.floats(-100.0, 100.0, allow_nan=False)


# --- encoders and differentiation -----------------------------------------------------


def test_encoder_angle_one_revolution() -> None:
    assert encoder_angle(48, 48) == pytest.approx(2 * math.pi, abs=1e-15)
    assert encoder_angle(-12, 48) == pytest.approx(-math.pi / 2, abs=1e-15)


@given(a=finite, b=finite, c=finite, t=st.floats(0.0, 10.0), dt=st.floats(1e-3, 0.5))
def test_three_point_speed_of_quadratic_is_exact(
    a: float, b: float, c: float, t: float, dt: float
) -> None:
    def x(s: float) -> float:
        return a + b * s + c * s * s

    got = three_point_speed(x(t), x(t - dt), x(t - 2 * dt), dt)
    scale = abs(a) + abs(b) * 11 + abs(c) * 121 + 1.0  # size of the values subtracted
    assert got == pytest.approx(b + 2 * c * t, abs=1e-12 * scale / dt)


@given(
    a=finite,
    b=finite,
    c=finite,
    steps=st.lists(st.floats(1e-3, 0.2), min_size=3, max_size=10),
)
def test_differentiator_exact_for_quadratic_on_unequal_grid(
    a: float, b: float, c: float, steps: list[float]
) -> None:
    d = ThreePointDifferentiator()
    t = 0.0
    scale = abs(a) + abs(b) * 3 + abs(c) * 9 + 1.0
    d.update(t, a)
    for i, h in enumerate(steps):
        t += h
        got = d.update(t, a + b * t + c * t * t)
        if i >= 1:  # three samples held
            tol = 1e-11 * scale / min(steps[max(0, i - 1) : i + 1])
            assert got == pytest.approx(b + 2 * c * t, abs=tol)


def test_differentiator_first_two_samples_and_reset() -> None:
    d = ThreePointDifferentiator()
    assert d.update(0.0, 5.0) == 0.0
    assert d.update(0.5, 6.0) == pytest.approx(2.0, abs=1e-15)  # first-order
    assert d.count == 2
    with pytest.raises(ValueError, match="does not advance"):
        d.update(0.5, 7.0)
    d.reset()
    assert d.update(0.4, 1.0) == 0.0


# --- attitude ------------------------------------------------------------------------


@given(
    w=st.tuples(finite, finite, finite),
    dt=st.floats(1e-3, 0.1),
    n=st.integers(1, 200),
)
def test_constant_rates_integrate_exactly(w: tuple[float, float, float], dt: float, n: int) -> None:
    integ = AttitudeIntegrator()
    for i in range(n + 1):
        angles = integ.update(i * dt, w)
    T = n * dt
    for k in range(3):
        assert angles[k] == pytest.approx(w[k] * T, abs=1e-12 * (1 + abs(w[k]) * T) * n)


def test_linear_rate_integrates_exactly() -> None:
    integ = AttitudeIntegrator((0.1, 0.0, 0.0))
    dt, n = 0.02, 250
    for i in range(n + 1):
        t = i * dt
        angles = integ.update(t, (2.0 * t, 0.0, -t))
    T = n * dt
    assert angles[0] == pytest.approx(0.1 + T * T, abs=1e-12)
    assert angles[2] == pytest.approx(-T * T / 2, abs=1e-12)


@pytest.mark.parametrize(
    ("amp", "omega", "dt"), [(1.0, 2.0, 0.02), (0.5, 6.0, 0.02), (2.0, 1.0, 0.1)]
)
def test_sine_rate_within_trapezoid_bound(amp: float, omega: float, dt: float) -> None:
    """omega(t) = A sin(w t) integrates to A/w (1 - cos w T); the composite trapezoid
    error is at most T dt^2 / 12 max|f''| = T dt^2 A w^2 / 12."""
    n = round(10.0 / dt)
    integ = AttitudeIntegrator()
    for i in range(n + 1):
        t = i * dt
        angles = integ.update(t, (0.0, amp * math.sin(omega * t), 0.0))
    T = n * dt
    exact = amp / omega * (1 - math.cos(omega * T))
    bound = T * dt * dt / 12 * amp * omega * omega
    err = abs(angles[1] - exact)
    assert err <= bound
    assert err > 0.0


def test_trapezoid_step() -> None:
    assert trapezoid_step(1.0, 0.1, 2.0, 4.0) == pytest.approx(1.3, abs=1e-15)


@given(a=st.floats(-1e6, 1e6))
def test_wrap_angle_range(a: float) -> None:
    w = wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-6)


# --- surge velocity -------------------------------------------------------------------


@given(roll=st.floats(-3.0, 3.0), pitch=st.floats(-1.5, 1.5))
def test_gravity_body_has_norm_g(roll: float, pitch: float) -> None:
    g = gravity_body(roll, pitch, 9.80665)
    assert math.hypot(*g) == pytest.approx(9.80665, rel=1e-12)


def test_gravity_removed_at_rest() -> None:
    # FLU, positive pitch = nose down: at rest the accelerometer's x reads -g sin(pitch)
    for pitch in (-0.4, 0.0, 0.3):
        f_x = -9.81 * math.sin(pitch)
        assert surge_accel(f_x, pitch, 9.81) == pytest.approx(0.0, abs=1e-15)
    assert gravity_body(0.0, 0.0, 9.81) == pytest.approx((0.0, 0.0, -9.81))


@settings(max_examples=200)
@given(
    bias=st.floats(-0.5, 0.5),
    tau=st.floats(0.1, 10.0),
    dt=st.floats(0.005, 0.5),
    e0=st.floats(-2.0, 2.0),
    v_true=st.floats(-0.5, 0.5),
)
def test_surge_error_with_bias_settles_below_b_tau(
    bias: float, tau: float, dt: float, e0: float, v_true: float
) -> None:
    """Constant true speed, exact propeller speed, accelerometer bias b: the error never
    exceeds max(|e0|, |b| tau) and settles at |b| dt / (exp(dt/tau) - 1) <= |b| tau."""
    k_prop = 0.01
    obs = SurgeObserver(tau, k_prop, v0=v_true + e0)
    bound = max(abs(e0), abs(bias) * tau) * (1 + 1e-9) + 1e-12
    n = int(40 * tau / dt) + 2
    for i in range(n):
        v = obs.update(i * dt, bias, v_true / k_prop)
        assert abs(v - v_true) <= bound
    limit = abs(bias) * dt / math.expm1(dt / tau)
    assert limit <= abs(bias) * tau + 1e-15
    assert abs(v - v_true) == pytest.approx(limit, abs=1e-9 + 1e-6 * abs(e0))


def test_pure_integration_would_drift() -> None:
    """The same bias without a leak (huge tau) drifts like b*T: the leak is what bounds it."""
    b, dt = 0.05, 0.02
    leaky, pure = SurgeObserver(2.0, 0.01), SurgeObserver(1e12, 0.01)
    for i in range(3001):  # 60 s
        vl = leaky.update(i * dt, b, 0.0)
        vp = pure.update(i * dt, b, 0.0)
    assert vp == pytest.approx(b * 60.0, rel=1e-6)
    assert abs(vl) <= b * 2.0


def test_surge_tracks_constant_acceleration_exactly() -> None:
    """a_true constant, propeller speed exact, no bias: the trapezoid is exact and so is v."""
    obs = SurgeObserver(1.5, 0.02)
    dt, acc = 0.02, 0.1
    for i in range(200):
        t = i * dt
        v = obs.update(t, acc, acc * t / 0.02)
        assert v == pytest.approx(acc * t, abs=1e-12)


def test_surge_observer_rejects_bad_tau_and_time() -> None:
    with pytest.raises(ValueError, match="tau_s"):
        SurgeObserver(0.0, 0.01)
    obs = SurgeObserver(1.0, 0.01)
    obs.update(1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="does not advance"):
        obs.update(1.0, 0.0, 0.0)


# --- pressure -------------------------------------------------------------------------


@given(h=st.floats(0.0, 50.0), d_atm=st.floats(100.0, 2e6), rho=st.sampled_from([997.0, 1025.0]))
def test_depth_from_pressure_round_trip(h: float, d_atm: float, rho: float) -> None:
    p_atm, g = 101325.0, 9.80665
    d = d_atm * (p_atm + rho * g * h) / p_atm  # a transducer proportional to p_abs
    assert absolute_pressure(d, d_atm, p_atm) == pytest.approx(p_atm + rho * g * h, rel=1e-12)
    assert depth_from_reading(d, d_atm, p_atm, rho, g) == pytest.approx(h, abs=1e-9)


def test_known_depths() -> None:
    # 1 m of fresh water: 997 * 9.80665 = 9777.23 Pa of gauge pressure
    d = 101325.0 + 9777.23005
    assert depth_from_reading(d, 101325.0, 101325.0, 997.0, 9.80665) == pytest.approx(1.0, abs=1e-9)
    # an ADC transducer that reads 50000 counts at the surface, 2 m of sea water
    d_atm = 50000.0
    d = d_atm * (1 + 1025 * 9.80665 * 2 / 101325.0)
    assert depth_from_reading(d, d_atm, 101325.0, 1025.0, 9.80665) == pytest.approx(2.0, abs=1e-9)


def test_surface_calibrator_mean_then_frozen() -> None:
    cal = SurfaceCalibrator(4)
    assert cal.d_atm is None
    for r in (100.0, 102.0, 98.0):
        cal.feed(r)
    assert cal.d_atm == pytest.approx(100.0) and not cal.done
    cal.feed(104.0)
    assert cal.done and cal.d_atm == pytest.approx(101.0)
    cal.feed(500.0)
    assert cal.d_atm == pytest.approx(101.0)


def test_surface_calibrator_explicit_and_bad_readings() -> None:
    cal = SurfaceCalibrator(10)
    cal.feed(0.0)  # a faulty zero reading is skipped
    assert cal.d_atm is None
    cal.set(123.0)
    assert cal.done and cal.d_atm == 123.0
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(PressureCalibrationError, match="surface pressure reading"):
            cal.set(bad)


# --- sonar ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("mm", "expected"),
    [(0xFFFF, None), (0, None), (49, None), (50, 0.05), (1234, 1.234), (4999, 4.999), (5000, None)],
)
def test_sonar_range_no_echo_limits(mm: int, expected: float | None) -> None:
    got = sonar_range_m(mm, 0.05, 5.0)
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    ("k", "point"),
    [
        ("F", (1.25, 0, 0)),
        ("B", (-1.25, 0, 0)),
        ("L", (0, 1.25, 0)),
        ("R", (0, -1.25, 0)),
        ("U", (0, 0, 1.25)),
        ("D", (0, 0, -1.25)),
    ],
)
def test_obstacle_point_axes(k: str, point: tuple[float, float, float]) -> None:
    assert obstacle_point(k, 1.0, 0.25) == pytest.approx(point, abs=1e-15)


def test_obstacle_points_skip_no_echo() -> None:
    mounts = {"F": 0.2, "B": 0.2, "L": 0.1, "R": 0.1, "D": 0.05, "U": 0.05}
    pts = obstacle_points([1.0, None, 0.5, None, 0.3, None], mounts)
    assert len(pts) == 3
    flat = [c for p in pts for c in p]
    assert flat == pytest.approx([1.2, 0, 0, 0, 0.6, 0, 0, 0, -0.35], abs=1e-15)
