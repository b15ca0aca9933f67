"""Motor model: wanted shaft speed to signed PWM word (SPEC section 3).

Each motor's relation is measured: a calibration sweep writes PWM words delta and
records the steady encoder speed phi_dot. A cubic least-squares fit, done with
``numpy.polynomial.Polynomial.fit`` (then ``.convert()`` for plain coefficients), gives

    |delta| = a0 + a1 x + a2 x^2 + a3 x^3,   x = |phi_dot| (rad/s of the motor shaft).

Choice: the fit is of magnitudes, because a DC motor's stall torque makes the relation
discontinuous at zero (a single signed cubic through both directions fits neither
well). The sign of the wanted speed selects the H-bridge direction bit. Two methods:

- ``"magnitude"``: one cubic from every sample of both directions (assumes the motor and
  propeller behave alike both ways; needs the fewest samples);
- ``"signed"``: one cubic per direction, each from the samples of that speed sign
  (propellers are usually less efficient in reverse); needs 4 distinct speeds each way.

``"default"`` marks the uncalibrated coefficients (:func:`default_model`).

Samples at zero speed (below the stall word) are not used in the fit: they carry no
speed to invert. The word is clamped to 0..255; speeds below the dead band give 0; beyond
the calibrated speed range the cubic is extrapolated and then clamped. Before the
cubic is evaluated the wanted speed magnitude is corrected for depth (the motors lose
speed under hydrostatic load): x' = x * (1 + k_h * max(depth, 0)) with k_h
``depth_gain_per_m`` (0 by default: identity), or any callable (x, depth) -> x'.

Speeds here are in the motor's *hardware* direction (the sign the encoder measures when
the bridge writes a positive word); actuation applies the configured motor signs first.
The fitting and the file (de)serialisation are pure; :func:`load_calibration` and
:func:`save_calibration` are the thin file I/O around them.
"""

from __future__ import annotations

import datetime
import math
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tomli_w
from numpy.polynomial import Polynomial
from pydantic import Field, ValidationError

from services.common.settings import Section

MOTORS = ("thrust", "steer", "ballast")
"""Motor order in every list of three."""

PWM_MAX = 255
CALIBRATION_VERSION = 1

Method = Literal["default", "magnitude", "signed"]
Coefficients = tuple[float, float, float, float]
DepthCorrection = Callable[[float, float], float]
"""(speed magnitude rad/s, depth m) -> corrected speed magnitude rad/s."""

DEFAULT_MAX_SPEED_RAD_S = 30.0
DEFAULT_STALL_WORD = 20.0
DEFAULT_DEAD_BAND_RAD_S = 0.5
DEFAULT_COEFFICIENTS: Coefficients = (
    DEFAULT_STALL_WORD,
    (PWM_MAX - DEFAULT_STALL_WORD) / DEFAULT_MAX_SPEED_RAD_S,
    0.0,
    0.0,
)
"""Uncalibrated: 20 + 7.83 x, so 30 rad/s (the SPEC's output range) maps to 255 and the
first speed past the dead band to about 24 (a typical stall word)."""


class MotorModelError(ValueError):
    """A motor model cannot be fitted, loaded or saved; the message names the motor."""


@dataclass(frozen=True, slots=True)
class MotorModel:
    """Speed-to-PWM model of one motor (SPEC 3).

    ``forward`` / ``reverse``: cubic coefficients (a0..a3) of |delta| against |phi_dot|
    for positive / negative hardware speeds (equal for the "magnitude" and "default"
    methods). ``samples``: the (delta, phi_dot) tuples the fit came from.
    """

    name: str
    forward: Coefficients = DEFAULT_COEFFICIENTS
    reverse: Coefficients = DEFAULT_COEFFICIENTS
    dead_band_rad_s: float = DEFAULT_DEAD_BAND_RAD_S
    depth_gain_per_m: float = 0.0
    method: Method = "default"
    samples: tuple[tuple[float, float], ...] = ()
    date: datetime.date | None = None
    depth_correction: DepthCorrection | None = field(default=None, compare=False)

    def corrected_speed(self, speed_abs: float, depth_m: float) -> float:
        """Depth-corrected speed magnitude, rad/s (identity by default)."""
        if self.depth_correction is not None:
            return self.depth_correction(speed_abs, depth_m)
        return speed_abs * (1.0 + self.depth_gain_per_m * max(depth_m, 0.0))

    def word(self, speed_rad_s: float, depth_m: float = 0.0) -> float:
        """Unclamped, unrounded |delta| the cubic gives for ``speed_rad_s`` at depth."""
        c = self.forward if speed_rad_s > 0 else self.reverse
        x = self.corrected_speed(abs(speed_rad_s), depth_m)
        return c[0] + x * (c[1] + x * (c[2] + x * c[3]))

    def pwm(self, speed_rad_s: float, depth_m: float = 0.0) -> int:
        """Signed PWM word -255..255 for a wanted hardware shaft speed (rad/s) at a depth
        (m): delta = a0 + a1 x + a2 x^2 + a3 x^3 of the depth-corrected |speed|, clamped
        to 0..255, with the speed's sign. 0 inside the dead band and for a non-finite
        speed (never drive on garbage)."""
        if not math.isfinite(speed_rad_s) or abs(speed_rad_s) < self.dead_band_rad_s:
            return 0
        w = self.word(speed_rad_s, depth_m)
        if not math.isfinite(w):
            return 0
        mag = round(min(max(w, 0.0), float(PWM_MAX)))
        return mag if speed_rad_s > 0 else -mag


def default_model(name: str) -> MotorModel:
    """The uncalibrated model of motor ``name`` (:data:`DEFAULT_COEFFICIENTS`)."""
    return MotorModel(name=name)


def default_models() -> dict[str, MotorModel]:
    """Uncalibrated models of the three motors."""
    return {m: default_model(m) for m in MOTORS}


# --- fitting --------------------------------------------------------------------------


def _fit_branch(name: str, what: str, xs: list[float], ys: list[float]) -> Coefficients:
    distinct = {(x, y) for x, y in zip(xs, ys, strict=True)}
    if len(distinct) < 4:
        raise MotorModelError(
            f"motor {name!r}: {len(distinct)} distinct {what}samples with non-zero speed; "
            "a cubic fit needs at least 4"
        )
    speeds = set(xs)
    if len(speeds) == 1:
        raise MotorModelError(
            f"motor {name!r}: degenerate {what}samples, all at the same speed "
            f"{xs[0]!r} rad/s; sweep the PWM word over its range"
        )
    if len(speeds) < 4:
        raise MotorModelError(
            f"motor {name!r}: only {len(speeds)} distinct {what}speeds; a cubic fit needs 4"
        )
    poly = Polynomial.fit(np.asarray(xs), np.asarray(ys), 3).convert()
    coef = [float(c) for c in poly.coef] + [0.0] * (4 - len(poly.coef))
    if not all(math.isfinite(c) for c in coef):
        raise MotorModelError(f"motor {name!r}: {what}fit gave non-finite coefficients {coef}")
    return (coef[0], coef[1], coef[2], coef[3])


def fit_motor(
    name: str,
    samples: Iterable[tuple[float, float]],
    *,
    method: Literal["magnitude", "signed"] = "magnitude",
    dead_band_rad_s: float = DEFAULT_DEAD_BAND_RAD_S,
    depth_gain_per_m: float = 0.0,
    date: datetime.date | None = None,
) -> MotorModel:
    """Fit the cubic |delta|(|phi_dot|) of motor ``name`` from (delta, phi_dot) tuples
    (PWM word -255..255, hardware shaft speed rad/s) by least squares (SPEC 3).

    Raises :class:`MotorModelError` naming the motor for a non-finite or out-of-range
    sample, fewer than 4 distinct samples with non-zero speed, or fewer than 4 distinct
    speeds (all at one speed: degenerate); with ``method="signed"`` each direction must
    pass on its own.
    """
    pts = [(float(d), float(w)) for d, w in samples]
    for d, w in pts:
        if not (math.isfinite(d) and math.isfinite(w)):
            raise MotorModelError(f"motor {name!r}: non-finite sample (delta={d!r}, speed={w!r})")
        if abs(d) > PWM_MAX:
            raise MotorModelError(f"motor {name!r}: PWM word {d!r} outside -{PWM_MAX}..{PWM_MAX}")
    moving = [(abs(d), w) for d, w in pts if w != 0.0]
    if method == "magnitude":
        c = _fit_branch(name, "", [abs(w) for _, w in moving], [d for d, _ in moving])
        fwd = rev = c
    elif method == "signed":
        pos = [(d, w) for d, w in moving if w > 0]
        neg = [(d, -w) for d, w in moving if w < 0]
        fwd = _fit_branch(name, "forward ", [w for _, w in pos], [d for d, _ in pos])
        rev = _fit_branch(name, "reverse ", [w for _, w in neg], [d for d, _ in neg])
    else:
        raise MotorModelError(f"motor {name!r}: unknown fit method {method!r}")
    return MotorModel(
        name=name,
        forward=fwd,
        reverse=rev,
        dead_band_rad_s=dead_band_rad_s,
        depth_gain_per_m=depth_gain_per_m,
        method=method,
        samples=tuple(pts),
        date=date,
    )


# --- calibration file -----------------------------------------------------------------


class CalibrationSample(Section):
    """One calibration point: the PWM word written and the steady speed measured."""

    pwm: float
    speed_rad_s: float


class MotorCalibration(Section):
    """One motor's entry in the calibration file (``[motors.<name>]``)."""

    method: Method
    date: datetime.date | None = None
    dead_band_rad_s: float = Field(default=DEFAULT_DEAD_BAND_RAD_S, ge=0.0)
    depth_gain_per_m: float = 0.0
    forward: tuple[float, float, float, float]
    reverse: tuple[float, float, float, float]
    samples: tuple[CalibrationSample, ...] = ()


def _to_model(name: str, c: MotorCalibration) -> MotorModel:
    for label, coef in (("forward", c.forward), ("reverse", c.reverse)):
        if not all(math.isfinite(x) for x in coef):
            raise MotorModelError(f"motor {name!r}: non-finite {label} coefficients {coef}")
    return MotorModel(
        name=name,
        forward=c.forward,
        reverse=c.reverse,
        dead_band_rad_s=c.dead_band_rad_s,
        depth_gain_per_m=c.depth_gain_per_m,
        method=c.method,
        samples=tuple((x.pwm, x.speed_rad_s) for x in c.samples),
        date=c.date,
    )


def _describe(e: ValidationError, limit: int = 3) -> str:
    """Short 'key: problem (got value)' list of a validation error."""
    errs = e.errors()
    parts = [
        f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']} (got {err.get('input')!r})"
        for err in errs[:limit]
    ]
    more = f"; and {len(errs) - limit} more" if len(errs) > limit else ""
    return "; ".join(parts) + more


def parse_calibration(
    text: str, *, source: str = "<calibration>", motors: Sequence[str] = MOTORS
) -> dict[str, MotorModel]:
    """Models from the text of a version-1 calibration file (TOML).

    Raises :class:`MotorModelError` naming the source and the problem: invalid TOML, a
    missing or wrong ``version``, a missing motor, or an invalid entry (key and value).
    """
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise MotorModelError(f"{source}: not valid TOML: {e}") from e
    version = data.get("version")
    if version != CALIBRATION_VERSION:
        raise MotorModelError(
            f"{source}: calibration version {version!r} is not supported "
            f"(expected version = {CALIBRATION_VERSION})"
        )
    unknown = set(data) - {"version", "motors"}
    if unknown:
        raise MotorModelError(f"{source}: unknown top-level keys {sorted(unknown)}")
    entries = data.get("motors", {})
    if not isinstance(entries, dict):
        raise MotorModelError(f"{source}: 'motors' must be a table, got {entries!r}")
    out: dict[str, MotorModel] = {}
    for m in motors:
        if m not in entries:
            raise MotorModelError(f"{source}: motor {m!r} missing (expected [motors.{m}])")
        try:
            cal = MotorCalibration.model_validate(entries[m])
        except ValidationError as e:
            raise MotorModelError(f"{source}: motor {m!r}: {_describe(e)}") from e
        out[m] = _to_model(m, cal)
    return out


def dump_calibration(models: Mapping[str, MotorModel]) -> str:
    """TOML text of a version-1 calibration file holding ``models`` (keyed by motor)."""
    motors: dict[str, Any] = {}
    for name, m in models.items():
        entry: dict[str, Any] = {"method": m.method}
        if m.date is not None:
            entry["date"] = m.date
        entry |= {
            "dead_band_rad_s": m.dead_band_rad_s,
            "depth_gain_per_m": m.depth_gain_per_m,
            "forward": list(m.forward),
            "reverse": list(m.reverse),
            "samples": [{"pwm": d, "speed_rad_s": w} for d, w in m.samples],
        }
        motors[name] = entry
    return tomli_w.dumps({"version": CALIBRATION_VERSION, "motors": motors})


def load_calibration(path: str | Path, *, motors: Sequence[str] = MOTORS) -> dict[str, MotorModel]:
    """Read a calibration file; errors as :func:`parse_calibration`, or unreadable file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise MotorModelError(f"{p}: cannot read calibration file: {e}") from e
    return parse_calibration(text, source=str(p), motors=motors)


def save_calibration(
    path: str | Path, models: Mapping[str, MotorModel], *, header: str = ""
) -> None:
    """Write ``models`` as a version-1 calibration file (``header``: leading comment
    lines, each prefixed with '# ')."""
    lead = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(lead + dump_calibration(models), encoding="utf-8")
