"""Motor model: cubic fit, PWM mapping, calibration file (SPEC section 3)."""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.actuation.motor_model import (
    CALIBRATION_VERSION,
    MotorModel,
    MotorModelError,
    default_model,
    default_models,
    dump_calibration,
    fit_motor,
    load_calibration,
    parse_calibration,
    save_calibration,
)

EXAMPLE = Path(__file__).resolve().parent.parent / "config" / "motors.example.toml"
TRUE = (15.0, 5.0, 0.05, 0.001)  # a0..a3 of |delta| against |speed|
SPEEDS = np.linspace(1.0, 30.0, 20)


def cubic(c: tuple[float, ...], x: np.ndarray) -> np.ndarray:
    return c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3


def test_noise_free_fit_recovers_coefficients() -> None:
    deltas = cubic(TRUE, SPEEDS)
    samples = [(float(d), float(w)) for d, w in zip(deltas, SPEEDS, strict=True)]
    samples += [(-d, -w) for d, w in samples]  # both directions, same magnitudes
    m = fit_motor("thrust", samples)
    assert m.method == "magnitude"
    assert m.forward == m.reverse
    for got, want in zip(m.forward, TRUE, strict=True):
        assert got == pytest.approx(want, rel=1e-6)
    assert m.samples == tuple(samples)


def test_noisy_fit_within_five_standard_errors() -> None:
    """Gaussian noise sigma on the word: each coefficient's error stays within 5 of its
    standard errors sigma * sqrt(diag((V^T V)^-1)), V the cubic design matrix."""
    rng = np.random.default_rng(1234)
    sigma = 1.0
    speeds = np.repeat(SPEEDS, 3)
    deltas = cubic(TRUE, speeds) + rng.normal(0.0, sigma, speeds.size)
    m = fit_motor("thrust", zip(deltas.tolist(), speeds.tolist(), strict=True))
    V = np.vander(speeds, 4, increasing=True)
    se = sigma * np.sqrt(np.diag(np.linalg.inv(V.T @ V)))
    err = np.abs(np.array(m.forward) - np.array(TRUE))
    assert np.all(err <= 5 * se), (err, se)
    # and the commanded word is within 3 sigma of the true curve across the range
    x = np.linspace(1.0, 30.0, 50)
    assert np.max(np.abs(cubic(m.forward, x) - cubic(TRUE, x))) < 3 * sigma


def test_signed_fit_gives_each_direction_its_cubic() -> None:
    rev = (20.0, 5.5, 0.02, 0.001)
    fwd_s = [(float(d), float(w)) for d, w in zip(cubic(TRUE, SPEEDS), SPEEDS, strict=True)]
    rev_s = [(-float(d), -float(w)) for d, w in zip(cubic(rev, SPEEDS), SPEEDS, strict=True)]
    m = fit_motor("ballast", fwd_s + rev_s, method="signed")
    assert m.forward == pytest.approx(TRUE, rel=1e-6)
    assert m.reverse == pytest.approx(rev, rel=1e-6)
    assert m.pwm(10.0) == round(cubic(TRUE, np.array(10.0)).item())
    assert m.pwm(-10.0) == -round(cubic(rev, np.array(10.0)).item())


def test_stall_samples_are_not_fitted() -> None:
    samples = [(d, 0.0) for d in (10.0, 20.0, 30.0)]  # below the stall word
    samples += [(float(d), float(w)) for d, w in zip(cubic(TRUE, SPEEDS), SPEEDS, strict=True)]
    m = fit_motor("steer", samples)
    assert m.forward == pytest.approx(TRUE, rel=1e-6)


@pytest.mark.parametrize(
    ("samples", "match"),
    [
        ([(50.0, 5.0), (100.0, 10.0), (150.0, 15.0)], r"'thrust'.*3 distinct.*at least 4"),
        ([(50.0, 5.0)] * 10, r"'thrust'.*1 distinct"),
        ([(50.0, 5.0), (60.0, 5.0), (70.0, 5.0), (80.0, 5.0)], r"'thrust'.*degenerate.*5.0"),
        (
            [(50.0, 5.0), (60.0, 5.0), (70.0, 9.0), (80.0, 9.0), (90.0, 12.0)],
            r"'thrust'.*only 3 distinct speeds",
        ),
        ([(50.0, 5.0), (60.0, math.nan), (70.0, 9.0), (80.0, 9.0)], r"'thrust'.*non-finite"),
        ([(300.0, 5.0), (60.0, 6.0), (70.0, 9.0), (80.0, 10.0)], r"'thrust'.*300.0.*outside"),
    ],
)
def test_bad_samples_raise_naming_motor(samples: list[tuple[float, float]], match: str) -> None:
    with pytest.raises(MotorModelError, match=match):
        fit_motor("thrust", samples)


def test_signed_fit_needs_both_directions() -> None:
    fwd = [(float(d), float(w)) for d, w in zip(cubic(TRUE, SPEEDS), SPEEDS, strict=True)]
    with pytest.raises(MotorModelError, match=r"'ballast'.*0 distinct reverse samples"):
        fit_motor("ballast", fwd, method="signed")


def test_default_maps_30_rad_s_to_full_word() -> None:
    m = default_model("thrust")
    assert m.pwm(30.0) == 255
    assert m.pwm(-30.0) == -255
    assert m.pwm(45.0) == 255  # clamped
    assert m.pwm(12.0) == round(20 + 12 * 235 / 30)
    assert m.pwm(0.49) == 0 and m.pwm(-0.3) == 0  # dead band
    assert 20 <= m.pwm(0.5) <= 25
    assert m.pwm(math.nan) == 0 and m.pwm(math.inf) == 0
    assert set(default_models()) == {"thrust", "steer", "ballast"}


def test_depth_correction_gain_and_callable() -> None:
    m = MotorModel(name="thrust", depth_gain_per_m=0.1)
    assert m.pwm(10.0, depth_m=2.0) == default_model("thrust").pwm(12.0)
    assert m.pwm(10.0, depth_m=-1.0) == default_model("thrust").pwm(10.0)  # above surface
    c = MotorModel(name="steer", depth_correction=lambda x, h: x + h)
    assert c.pwm(-10.0, depth_m=3.0) == -default_model("steer").pwm(13.0)
    assert default_model("x").pwm(10.0, depth_m=2.0) == default_model("x").pwm(10.0)


@given(speed=st.floats(allow_nan=True, allow_infinity=True), depth=st.floats(-1.0, 10.0))
def test_pwm_in_range_and_sign_follows_speed(speed: float, depth: float) -> None:
    for m in (default_model("t"), MotorModel(name="r", reverse=(-50.0, 1.0, -0.5, 0.1))):
        p = m.pwm(speed, depth)
        assert isinstance(p, int)
        assert -255 <= p <= 255
        if p != 0:
            assert (p > 0) == (speed > 0)


@given(a=st.floats(0.5, 30.0), b=st.floats(0.5, 30.0))
def test_default_is_monotone(a: float, b: float) -> None:
    m = default_model("t")
    lo, hi = sorted((a, b))
    assert m.pwm(lo) <= m.pwm(hi)


# --- calibration file -----------------------------------------------------------------


def fitted() -> dict[str, MotorModel]:
    samples = [(float(d), float(w)) for d, w in zip(cubic(TRUE, SPEEDS), SPEEDS, strict=True)]
    return {
        "thrust": fit_motor("thrust", samples, date=datetime.date(2025, 3, 4)),
        "steer": default_model("steer"),
        "ballast": fit_motor("ballast", samples, depth_gain_per_m=0.05, dead_band_rad_s=1.0),
    }


def test_calibration_round_trip(tmp_path: Path) -> None:
    models = fitted()
    text = dump_calibration(models)
    assert text.startswith(f"version = {CALIBRATION_VERSION}\n")
    assert parse_calibration(text) == models
    p = tmp_path / "motors.toml"
    save_calibration(p, models, header="test file\nsecond line")
    assert p.read_text().startswith("# test file\n# second line\n")
    loaded = load_calibration(p)
    assert loaded == models
    assert loaded["thrust"].date == datetime.date(2025, 3, 4)
    assert loaded["ballast"].pwm(10.0, 2.0) == models["ballast"].pwm(10.0, 2.0)


def test_example_file_loads() -> None:
    models = load_calibration(EXAMPLE)
    assert set(models) == {"thrust", "steer", "ballast"}
    assert models["steer"].method == "default"
    for m in models.values():
        assert m.pwm(30.0) == 255 and m.pwm(0.0) == 0


def test_wrong_version_named() -> None:
    text = dump_calibration(fitted()).replace("version = 1", "version = 2")
    with pytest.raises(MotorModelError, match=r"f\.toml: calibration version 2"):
        parse_calibration(text, source="f.toml")
    with pytest.raises(MotorModelError, match="version None"):
        parse_calibration("[motors]\n")


def test_missing_motor_named() -> None:
    models = fitted()
    del models["ballast"]
    with pytest.raises(MotorModelError, match=r"motor 'ballast' missing"):
        parse_calibration(dump_calibration(models))


def test_bad_entry_names_key_and_value() -> None:
    text = dump_calibration(fitted()).replace('method = "magnitude"', 'method = "guess"', 1)
    with pytest.raises(MotorModelError, match=r"motor 'thrust': method.*'guess'"):
        parse_calibration(text)
    text = dump_calibration(fitted()) + "\n[motors.thrust.extra]\n"
    with pytest.raises(MotorModelError):
        parse_calibration(text)
    with pytest.raises(MotorModelError, match="not valid TOML"):
        parse_calibration("version = = 1")
    with pytest.raises(MotorModelError, match="cannot read"):
        load_calibration("/nonexistent/motors.toml")
