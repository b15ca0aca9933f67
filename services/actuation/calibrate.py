"""Motor calibration (SPEC section 3): sweep the PWM words, measure steady shaft speeds, fit.

Layers, as everywhere in auv-stack:

- pure cores: :func:`plan_sweep` (which PWM words, in which order, how long to settle and to
  measure), :func:`estimate_speed` (steady speed from encoder counts and firmware times by
  a least-squares line), :func:`fit_sweep` (one :func:`~services.actuation.motor_model.
  fit_motor` per motor from the (delta_i, phi_dot_i) tuples), :func:`format_table` and
  :func:`add_calibration_key` (the configuration text edit that keeps comments);
- the async shell :func:`run_sweep`: drives the plan over a bridge :class:`Link`, sending
  MOTORS at ``command_rate_hz`` (they are also the heartbeat: the device zeros the motors
  after ``watchdog_ms`` of host silence) and collecting SENSORS; it always ends with
  neutral MOTORS, on success, on error and on cancellation (Ctrl-C);
- :func:`run_cli`: ``auv calibrate`` (with ``--sim`` against the simulated robot on a
  pseudo-terminal, through the same serial code path).

Units: PWM words -255..255 (sign = H-bridge direction), shaft angles rad, speeds rad/s of
the motor shaft in the motor's *hardware* direction (what the motor model expects):
``phi_dot = motor_sign * encoder_sign * 2 pi / R * d(eta)/dt`` with R
``sensing.encoder_ppr`` and the signs ``sensing.encoder_signs`` and
``actuation.motor_signs``, so a positive word gives a positive speed when the
configuration is consistent. Times are firmware seconds (SENSORS ``t_ms``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime
import itertools
import math
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np
import tomli_w
from pydantic import Field, ValidationError, model_validator

from services.actuation.motor_model import (
    MOTORS,
    PWM_MAX,
    MotorModel,
    MotorModelError,
    default_model,
    fit_motor,
    load_calibration,
    save_calibration,
)
from services.common.settings import ConfigError, Section

if TYPE_CHECKING:
    from services.bridge.transport import Link
    from services.config import RobotConfig
    from services.sensing.config import SensingConfig

__all__ = [
    "CalibrationError",
    "SpeedEstimate",
    "StepResult",
    "SweepSettings",
    "SweepStep",
    "add_calibration_key",
    "estimate_speed",
    "fit_residual",
    "fit_sweep",
    "format_table",
    "plan_duration",
    "plan_sweep",
    "quantisation_bound",
    "run_cli",
    "run_sweep",
    "sweep_words",
    "unwrap",
]

TWO_PI: Final = 2.0 * math.pi
T_MS_MODULUS: Final = 1 << 32
"""SENSORS ``t_ms`` wraps at 2^32 ms."""
COUNT_MODULUS: Final = 1 << 32
"""Encoder counts are i32 on the wire and wrap at 2^32."""

Motor = Literal["thrust", "steer", "ballast"]
FitMethod = Literal["magnitude", "signed"]


class CalibrationError(RuntimeError):
    """The calibration cannot go on or its result cannot be written; the message says why
    and what to do."""


# ------------------------------------------------------------------------------ settings


class SweepSettings(Section):
    """How the sweep runs. Times in s (firmware clock), words in PWM units 0..255."""

    levels: int = Field(default=8, ge=4, le=64)
    """PWM magnitudes per direction, evenly spaced from ``min_word`` to ``max_word``; the
    cubic fit needs 4 distinct speeds."""
    min_word: int = Field(default=25, ge=1, le=PWM_MAX)
    """Smallest magnitude tried; words below the motor's stall word measure 0 and are left
    out of the fit (they show where the motor starts)."""
    max_word: int = Field(default=PWM_MAX, ge=1, le=PWM_MAX)
    """Largest magnitude tried."""
    settle_s: float = Field(default=1.0, gt=0.0, allow_inf_nan=False)
    """Hold before measuring: at least ~5 motor time constants (the simulated motor's is
    0.15 s)."""
    measure_s: float = Field(default=1.0, gt=0.0, allow_inf_nan=False)
    """Measuring window of thrust and steer; quantisation error falls as 1 / window."""
    ballast_measure_s: float | None = Field(default=0.5, gt=0.0, allow_inf_nan=False)
    """Measuring window of the ballast (its piston has a limited stroke): the smaller of
    this and ``measure_s``; None = ``measure_s``."""
    rest_s: float | None = Field(default=None, ge=0.0, allow_inf_nan=False)
    """Hold at PWM 0 between the two directions and after each motor; None = ``settle_s``
    (the motor must spin down as far as it spun up)."""
    command_rate_hz: float = Field(default=25.0, ge=20.0, le=200.0)
    """MOTORS frames per second (they double as the device's heartbeat)."""
    min_frames: int = Field(default=5, ge=3)
    """Fewest SENSORS frames a measuring window must hold."""
    stall_counts: int = Field(default=1, ge=0)
    """A window whose counts move by at most this many is a stalled motor: speed 0."""

    @model_validator(mode="after")
    def _words(self) -> SweepSettings:
        if self.min_word >= self.max_word:
            raise ValueError(
                f"min_word ({self.min_word!r}) must be below max_word ({self.max_word!r})"
            )
        if self.levels > self.max_word - self.min_word + 1:
            raise ValueError(
                f"levels ({self.levels!r}) exceeds the {self.max_word - self.min_word + 1} "
                f"distinct words from min_word {self.min_word} to max_word {self.max_word}"
            )
        return self

    def measure_for(self, motor: str) -> float:
        """Measuring window of ``motor`` (s): shorter for the ballast (see
        ``ballast_measure_s``)."""
        if motor == "ballast" and self.ballast_measure_s is not None:
            return min(self.measure_s, self.ballast_measure_s)
        return self.measure_s


# ------------------------------------------------------------------------------ the plan


@dataclass(frozen=True, slots=True)
class SweepStep:
    """One hold of the sweep: ``word`` on ``motor`` (the others at 0) for ``settle_s``,
    then a measuring window of ``measure_s`` (0 for a rest at PWM 0, which is not
    measured). Times in s of the firmware clock."""

    motor: str
    word: int
    settle_s: float
    measure_s: float

    @property
    def pwm(self) -> tuple[int, int, int]:
        """The MOTORS words (thrust, steer, ballast) of this step."""
        return (
            self.word if self.motor == "thrust" else 0,
            self.word if self.motor == "steer" else 0,
            self.word if self.motor == "ballast" else 0,
        )

    @property
    def measured(self) -> bool:
        """True for a measuring step, False for a rest."""
        return self.measure_s > 0.0

    @property
    def duration_s(self) -> float:
        """Settle plus measuring time (s)."""
        return self.settle_s + self.measure_s


def sweep_words(levels: int, min_word: int, max_word: int) -> tuple[int, ...]:
    """``levels`` distinct PWM magnitudes, ascending, evenly spaced (rounded) from
    ``min_word`` to ``max_word`` inclusive."""
    if levels < 2 or not 0 < min_word < max_word <= PWM_MAX:
        raise ValueError(
            f"need levels >= 2 and 0 < min_word < max_word <= {PWM_MAX}; got levels="
            f"{levels}, min_word={min_word}, max_word={max_word}"
        )
    words = sorted({round(x) for x in np.linspace(min_word, max_word, levels)})
    if len(words) != levels:
        raise ValueError(f"levels={levels} do not fit between {min_word} and {max_word}")
    return tuple(words)


def plan_sweep(settings: SweepSettings, motors: Sequence[str] = MOTORS) -> tuple[SweepStep, ...]:
    """The sweep, one motor at a time (the others at 0), in the order given.

    Thrust and steer: +w_1 .. +w_N ascending (each step from the previous level is small,
    so the motor settles fast and is never slammed), a rest at 0, then -w_1 .. -w_N, a rest
    at 0. Ballast: +w_1, -w_1, +w_2, -w_2, .. (each pair moves the piston out and back, so
    it never drifts more than one hold's travel from where it started), shorter measuring
    windows, a rest at 0. Every motor ends at 0 before the next starts.
    """
    for m in motors:
        if m not in MOTORS:
            raise ValueError(f"unknown motor {m!r}; expected one of {list(MOTORS)}")
    if len(set(motors)) != len(motors):
        raise ValueError(f"motor listed twice in {list(motors)}")
    words = sweep_words(settings.levels, settings.min_word, settings.max_word)
    settle = settings.settle_s
    rest = settings.rest_s if settings.rest_s is not None else settle
    steps: list[SweepStep] = []
    for m in motors:
        measure = settings.measure_for(m)
        if m == "ballast":
            for w in words:
                steps += [SweepStep(m, w, settle, measure), SweepStep(m, -w, settle, measure)]
        else:
            steps += [SweepStep(m, w, settle, measure) for w in words]
            steps.append(SweepStep(m, 0, rest, 0.0))
            steps += [SweepStep(m, -w, settle, measure) for w in words]
        steps.append(SweepStep(m, 0, rest, 0.0))
    return tuple(steps)


def plan_duration(plan: Sequence[SweepStep]) -> float:
    """Least running time of a plan (s): the sum of its holds (the real run adds up to one
    SENSORS period per step)."""
    return sum(s.duration_s for s in plan)


# ------------------------------------------------------------------------ the estimator


def unwrap(values: Sequence[int], modulus: int) -> list[int]:
    """Integers that wrap at ``modulus`` (u32 milliseconds, i32 counts) made continuous:
    each step is taken as the signed difference modulo ``modulus`` nearest to zero."""
    if not values:
        return []
    out = [int(values[0])]
    half = modulus // 2
    for prev, cur in itertools.pairwise(values):
        d = (int(cur) - int(prev)) % modulus
        if d >= half:
            d -= modulus
        out.append(out[-1] + d)
    return out


@dataclass(frozen=True, slots=True)
class SpeedEstimate:
    """Steady shaft speed over one measuring window.

    ``speed_rad_s``: least-squares slope of phi(t); ``residual_rad``: RMS distance of the
    angles from that line (about q / sqrt(12) = 0.038 rad for R = 48 when only
    quantisation is present, q = 2 pi / R; more means the speed was not steady);
    ``stderr_rad_s``: the slope's standard error; ``drift_rad_s``: slope of the second
    half minus the first (non-zero: the motor had not settled); ``frames``: samples in the
    window; ``span_s``: its length; ``stalled``: the counts moved by at most the stall
    threshold, so ``speed_rad_s`` is exactly 0.
    """

    speed_rad_s: float
    residual_rad: float
    stderr_rad_s: float
    drift_rad_s: float
    frames: int
    span_s: float
    stalled: bool


def _slope(t: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray, float]:
    tc = t - t.mean()
    sxx = float(tc @ tc)
    k = float(tc @ (y - y.mean())) / sxx
    resid = y - y.mean() - k * tc
    return k, resid, sxx


def estimate_speed(
    t_ms: Sequence[int],
    counts: Sequence[int],
    pulses_per_rev: float,
    sign: int = 1,
    *,
    stall_counts: int = 1,
) -> SpeedEstimate:
    """Steady speed (rad/s) from encoder counts eta_i at firmware times t_i (ms).

    phi_i = sign * 2 pi eta_i / R (SPEC 2, R = ``pulses_per_rev``); the speed is the
    least-squares slope k = sum (t_i - t_bar)(phi_i - phi_bar) / sum (t_i - t_bar)^2.
    Unlike a difference of two samples, every sample in the window contributes, so the
    +-1-count quantisation of each reading averages out; its worst case is bounded by
    :func:`quantisation_bound`. ``t_ms`` and ``counts`` may wrap (u32 / i32).
    """
    if len(t_ms) != len(counts):
        raise ValueError(f"{len(t_ms)} times but {len(counts)} counts")
    if len(t_ms) < 3:
        raise ValueError(f"a speed estimate needs at least 3 samples, got {len(t_ms)}")
    if not pulses_per_rev > 0:
        raise ValueError(f"pulses_per_rev must be > 0, got {pulses_per_rev!r}")
    t = np.asarray(unwrap(t_ms, T_MS_MODULUS), dtype=float) / 1000.0
    eta = np.asarray(unwrap(counts, COUNT_MODULUS), dtype=float)
    span = float(t[-1] - t[0])
    if not span > 0.0 or np.any(np.diff(t) <= 0.0):
        raise ValueError("firmware times must increase strictly")
    q = TWO_PI / pulses_per_rev
    phi = sign * q * (eta - eta[0])  # angles from the window's start keep float precision
    n = len(t)
    if float(eta.max() - eta.min()) <= stall_counts:
        resid0 = phi - phi.mean()
        return SpeedEstimate(0.0, float(np.sqrt(np.mean(resid0**2))), 0.0, 0.0, n, span, True)
    k, resid, sxx = _slope(t, phi)
    rms = float(np.sqrt(np.mean(resid**2)))
    stderr = float(np.sqrt(float(resid @ resid) / (n - 2) / sxx)) if n > 2 else math.inf
    half = n // 2
    drift = 0.0
    if half >= 2 and n - half >= 2:
        drift = _slope(t[half:], phi[half:])[0] - _slope(t[:half], phi[:half])[0]
    return SpeedEstimate(k, rms, stderr, drift, n, span, False)


def quantisation_bound(t_s: Sequence[float] | np.ndarray, pulses_per_rev: float) -> float:
    """Worst-case error (rad/s) of :func:`estimate_speed`'s slope at times ``t_s`` (s) when
    the only error is the encoder's truncation of phi to a multiple of q = 2 pi / R:

        |k - k_true| <= (q / 2) * sum |t_i - t_bar| / sum (t_i - t_bar)^2

    (each reading is off by e_i in [0, q); the slope ignores a common offset, so only
    e_i - q/2 in [-q/2, q/2) counts). For N evenly spaced samples over a window T this is
    about 1.5 q / T; the typical error is the RMS q / sqrt(12 sum (t_i - t_bar)^2), about
    q / (T sqrt(N)), far smaller.
    """
    t = np.asarray(t_s, dtype=float)
    tc = t - t.mean()
    return float((TWO_PI / pulses_per_rev) / 2.0 * np.abs(tc).sum() / (tc @ tc))


# -------------------------------------------------------------------------- the fitting


@dataclass(frozen=True, slots=True)
class StepResult:
    """A measured step of the sweep and its speed estimate (hardware direction)."""

    step: SweepStep
    estimate: SpeedEstimate


def fit_residual(model: MotorModel) -> float:
    """RMS of the fit over its moving samples, in PWM words:
    sqrt(mean (|delta|(|phi_dot|) - |delta_i|)^2); NaN without samples."""
    errs = [model.word(w) - abs(d) for d, w in model.samples if w != 0.0]
    return math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else math.nan


def fit_sweep(
    results: Sequence[StepResult],
    motors: Sequence[str],
    *,
    method: FitMethod = "magnitude",
    base: Mapping[str, MotorModel] | None = None,
    date: datetime.date | None = None,
) -> dict[str, MotorModel]:
    """Fit each motor in ``motors`` from the sweep's (delta_i, phi_dot_i) tuples (SPEC 3).

    ``base`` supplies each motor's dead band and depth gain (an existing calibration's
    settings survive a recalibration); otherwise the motor model's defaults. Raises
    :class:`CalibrationError` naming the motor when a fit fails, or when the moving
    samples' speed signs disagree with their words' (the encoder or motor signs are wrong:
    a "signed" fit would swap the directions).
    """
    out: dict[str, MotorModel] = {}
    for m in motors:
        samples = [
            (float(r.step.word), r.estimate.speed_rad_s)
            for r in results
            if r.step.motor == m and r.step.measured
        ]
        moving = [(d, w) for d, w in samples if w != 0.0]
        against = sum(1 for d, w in moving if (d > 0) != (w > 0))
        if moving and against > len(moving) // 2:
            raise CalibrationError(
                f"motor {m!r}: {against} of {len(moving)} moving samples turn against the "
                f"sign of their PWM word; check sensing.encoder_signs.{m} and "
                f"actuation.motor_signs.{m} (flip one of them)"
            )
        b = base.get(m) if base is not None else None
        b = b if b is not None else default_model(m)
        try:
            out[m] = fit_motor(
                m,
                samples,
                method=method,
                dead_band_rad_s=b.dead_band_rad_s,
                depth_gain_per_m=b.depth_gain_per_m,
                date=date,
            )
        except MotorModelError as exc:
            raise CalibrationError(
                f"{exc} (sweep: {len(moving)} of {len(samples)} words moved the motor; "
                "lower --levels' min word or check the encoder wiring)"
            ) from exc
    return out


def format_table(
    results: Sequence[StepResult], models: Mapping[str, MotorModel], *, steps: bool = True
) -> str:
    """Plain-text report: with ``steps`` one line per measured step (word, speed, frames,
    line residual in rad, drift), then per fitted motor its samples, coefficients a0..a3
    and RMS fit residual in PWM words."""
    lines = [
        f"{'motor':8} {'pwm':>5} {'speed rad/s':>12} {'frames':>6} {'resid rad':>9} "
        f"{'drift rad/s':>11}"
    ]
    for r in results:
        if not r.step.measured or not steps:
            continue
        e = r.estimate
        lines.append(
            f"{r.step.motor:8} {r.step.word:>+5d} {e.speed_rad_s:>12.3f} {e.frames:>6d} "
            f"{e.residual_rad:>9.3f} {e.drift_rad_s:>+11.3f}" + ("  stalled" if e.stalled else "")
        )
    lines = [*lines, ""] if steps else []
    lines.append(
        f"{'motor':8} {'method':9} {'samples':>7} {'moving':>6}  "
        f"{'a0':>9} {'a1':>9} {'a2':>10} {'a3':>11}  {'fit rms (pwm)':>13}"
    )
    for name, mdl in models.items():
        moving = sum(1 for _, w in mdl.samples if w != 0.0)
        branches = [("", mdl.forward)] if mdl.forward == mdl.reverse else [
            ("fwd", mdl.forward), ("rev", mdl.reverse)
        ]  # fmt: skip
        for label, c in branches:
            lines.append(
                f"{name:8} {(mdl.method + ' ' + label).strip():9} {len(mdl.samples):>7d} "
                f"{moving:>6d}  {c[0]:>9.4f} {c[1]:>9.5f} {c[2]:>10.3e} {c[3]:>11.3e}  "
                f"{fit_residual(mdl):>13.3f}"
            )
    return "\n".join(lines)


# ------------------------------------------------------------- the configuration edit

_HEADER_RE: Final = re.compile(r"^[ \t]*\[[ \t]*actuation[ \t]*\][ \t]*(#.*)?$")
_ANY_HEADER_RE: Final = re.compile(r"^[ \t]*\[")
_DOTTED_RE: Final = re.compile(r"^[ \t]*actuation[ \t]*\.")


def _value_line(key: str, value: str) -> str:
    return tomli_w.dumps({key: value}).rstrip("\n")


def add_calibration_key(text: str, value: str) -> tuple[str, str]:
    """Add ``calibration_file = value`` to a robot configuration's TOML text, keeping every
    comment and line as it was. Returns (new text, what was done).

    Unchanged if ``actuation.calibration_file`` is already set. Otherwise the line goes
    right under the ``[actuation]`` header; or, if actuation keys are written as dotted
    top-level keys (``actuation.x = ..``), as ``actuation.calibration_file`` after the
    last of them; or an ``[actuation]`` section is appended. The result is parsed back and
    must equal the old content plus the key, else :class:`CalibrationError` (for example
    ``actuation`` as an inline table) asks for a manual edit.
    """
    try:
        old = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"the configuration is not valid TOML: {exc}") from exc
    act = old.get("actuation")
    if isinstance(act, dict) and "calibration_file" in act:
        return text, f"actuation.calibration_file already set ({act['calibration_file']!r})"
    nl = "\r\n" if "\r\n" in text else "\n"
    lines = text.splitlines(keepends=True)
    new: str | None = None
    how = ""
    for i, line in enumerate(lines):
        if _HEADER_RE.match(line.rstrip("\r\n")):
            ending = line[len(line.rstrip("\r\n")) :] or nl
            lines[i] = line.rstrip("\r\n") + ending
            lines.insert(i + 1, _value_line("calibration_file", value) + ending)
            new, how = "".join(lines), f"added calibration_file under [actuation] (line {i + 2})"
            break
    if new is None:
        last_dotted = -1
        for i, line in enumerate(lines):
            if _ANY_HEADER_RE.match(line):
                break
            if _DOTTED_RE.match(line):
                last_dotted = i
        if last_dotted >= 0:
            line = lines[last_dotted]
            ending = line[len(line.rstrip("\r\n")) :] or nl
            lines[last_dotted] = line.rstrip("\r\n") + ending
            lines.insert(
                last_dotted + 1, "actuation." + _value_line("calibration_file", value) + ending
            )
            new = "".join(lines)
            how = f"added actuation.calibration_file (line {last_dotted + 2})"
    if new is None:
        sep = "" if not text or text.endswith(("\n", "\r\n")) else nl
        gap = nl if text.strip() else ""
        new = f"{text}{sep}{gap}[actuation]{nl}{_value_line('calibration_file', value)}{nl}"
        how = "appended an [actuation] section with calibration_file"
    expected = dict(old)
    expected["actuation"] = {**(act if isinstance(act, dict) else {}), "calibration_file": value}
    try:
        ok = tomllib.loads(new) == expected
    except tomllib.TOMLDecodeError:
        ok = False
    if not ok:
        raise CalibrationError(
            "cannot add the key automatically (is [actuation] an inline table?); add "
            f"{_value_line('calibration_file', value)} under [actuation] by hand"
        )
    return new, how


# --------------------------------------------------------------------- the async shell

Progress = Callable[[str], None]


async def run_sweep(
    link: Link,
    plan: Sequence[SweepStep],
    sensing: SensingConfig,
    motor_signs: Mapping[str, int],
    settings: SweepSettings,
    *,
    progress: Progress | None = None,
) -> list[StepResult]:
    """Run ``plan`` on the device behind ``link``; returns one result per measured step.

    Opens the link and waits for HELLO, then for each step sends its MOTORS words at
    once and every 1 / ``command_rate_hz`` s; the step's clock starts one SENSORS period
    after the firmware time of the newest SENSORS frame on hand once the first one after
    the switch has arrived (older buffered frames predate the command), the window is
    [start + settle, start + settle + measure]. Raises :class:`CalibrationError` if the
    device resets (a new HELLO), its watchdog trips in a window, SENSORS stop, a window
    holds fewer than ``min_frames`` frames, or the port cannot be opened (for example the
    bridge service holds it). Always finishes by stopping its sender and sending neutral
    MOTORS (0, 0, 0) last, then closing the link, whatever happened (error or
    cancellation)."""
    from services.bridge.protocol import Hello, Motors, Sensors, StatusFlag
    from services.bridge.transport import HelloTimeout, TransportError

    say = progress if progress is not None else (lambda _msg: None)
    current: list[tuple[int, int, int]] = [(0, 0, 0)]
    seq = [0]
    ref = [0]

    async def send(pwm: tuple[int, int, int]) -> bool:
        seq[0] = (seq[0] + 1) & 0xFFFF
        return await link.send(Motors(seq[0], ref[0], pwm))

    async def sender(period: float) -> None:
        while True:
            await send(current[0])
            await asyncio.sleep(period)

    queue: asyncio.Queue[Any] = asyncio.Queue(maxsize=512)

    async def reader() -> None:
        async for frame in link.frames():
            await queue.put(frame)

    tasks: list[asyncio.Task[None]] = []
    results: list[StepResult] = []
    try:
        try:
            hello = await link.connect_and_wait_hello()
        except HelloTimeout as exc:
            raise CalibrationError(f"{exc}: is the robot powered and on this port?") from exc
        except TransportError as exc:
            hint = (
                "If the bridge service runs on this port, stop it first (auv up, or "
                "systemctl stop auv-bridge): only one program may drive the motors"
                if "lock" in str(exc).lower() or "busy" in str(exc).lower()
                else "Check --port (or bridge.port) and that the robot is connected"
            )
            raise CalibrationError(f"{exc}. {hint}") from exc
        period = 1.0 / settings.command_rate_hz
        if period >= hello.watchdog_ms / 1000.0 / 2.0:
            raise CalibrationError(
                f"command_rate_hz {settings.command_rate_hz} is too slow for the device's "
                f"{hello.watchdog_ms} ms watchdog"
            )
        frame_timeout = max(1.0, 10.0 * hello.sensor_period_ms / 1000.0)
        say(
            f"link up: {link.url} firmware {hello.name} {hello.major}.{hello.minor}."
            f"{hello.patch}, SENSORS every {hello.sensor_period_ms} ms, watchdog "
            f"{hello.watchdog_ms} ms; {len(plan)} steps, at least {plan_duration(plan):.0f} s"
        )
        tasks.append(asyncio.create_task(reader(), name="calibrate-reader"))
        tasks.append(asyncio.create_task(sender(period), name="calibrate-sender"))
        t_last: list[int] = []  # unwrapping state of the firmware clock, ms
        hellos = 0

        async def next_sensors() -> tuple[Any, int]:
            nonlocal hellos
            while True:
                try:
                    frame = await asyncio.wait_for(queue.get(), frame_timeout)
                except TimeoutError:
                    raise CalibrationError(
                        f"no SENSORS frame for {frame_timeout:.1f} s from {link.url}"
                    ) from None
                if isinstance(frame, Hello):
                    hellos += 1
                    if hellos > 1:
                        raise CalibrationError(
                            "the device reset during the sweep (a new HELLO): power or "
                            "wiring problem? Calibration aborted"
                        )
                    continue
                if not isinstance(frame, Sensors):
                    continue
                ref[0] = frame.seq
                t = frame.t_ms if not t_last else unwrap([t_last[0], frame.t_ms], T_MS_MODULUS)[1]
                t_last[:] = [t]
                return frame, t

        for i, step in enumerate(plan):
            current[0] = step.pwm
            await send(step.pwm)
            # Frames that were already buffered (or, with the simulator in this process,
            # generated in a burst after a stall) predate the command: start the step's
            # clock at the newest frame on hand, plus one period of margin.
            _, t0 = await next_sensors()
            await asyncio.sleep(0)
            while not queue.empty():
                _, t0 = await next_sensors()
            t0 += hello.sensor_period_ms
            t_start = t0 + round(step.settle_s * 1000.0)
            t_end = t_start + round(step.measure_s * 1000.0)
            times: list[int] = []
            counts: list[int] = []
            idx = MOTORS.index(step.motor)
            while True:
                frame, t = await next_sensors()
                if t >= t_start and (t <= t_end or not step.measured):
                    if step.measured and frame.flags & StatusFlag.WATCHDOG_TRIPPED:
                        raise CalibrationError(
                            f"the device's watchdog stopped the motors during step {i + 1} "
                            "(MOTORS frames did not arrive in time)"
                        )
                    times.append(t)
                    counts.append(frame.encoders[idx])
                if t >= t_end:
                    break
            if not step.measured:
                continue
            if len(times) < settings.min_frames:
                raise CalibrationError(
                    f"step {i + 1} ({step.motor} {step.word:+d}): {len(times)} SENSORS frames "
                    f"in a {step.measure_s} s window, need {settings.min_frames}: lengthen "
                    "--measure"
                )
            m = step.motor
            sign = sensing.encoder_signs[m] * motor_signs[m]
            est = estimate_speed(
                times, counts, sensing.encoder_ppr[m], sign, stall_counts=settings.stall_counts
            )
            results.append(StepResult(step, est))
            say(
                f"{m:8} pwm {step.word:+4d}  speed {est.speed_rad_s:+8.3f} rad/s  "
                f"({est.frames} frames, residual {est.residual_rad:.3f} rad, drift "
                f"{est.drift_rad_s:+.3f} rad/s)"
            )
        return results
    finally:
        for task in reversed(tasks):  # the sender first: nothing may follow the neutral
            task.cancel()
        for task in reversed(tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        stopped = False
        with contextlib.suppress(Exception):
            for _ in range(3):
                stopped = await send((0, 0, 0)) or stopped
                await asyncio.sleep(0.02)
        if not stopped and link.connected:
            say("could not send neutral MOTORS: the device's watchdog stops the motors")
        await link.close()


# ----------------------------------------------------------------------- the command


def _config_path(arg: Path | None) -> Path:
    from services.config import DEFAULT_PATH

    return Path(arg) if arg is not None else Path(os.environ.get("AUV_CONFIG", DEFAULT_PATH))


def _existing_models(path: Path, out: Callable[[str], None]) -> dict[str, MotorModel]:
    if not path.exists():
        return {}
    try:
        return dict(load_calibration(path))
    except MotorModelError as exc:
        out(f"note: the existing calibration is not usable ({exc}); uncalibrated defaults")
        return {}


def _relative_to(path: Path, folder: Path) -> str:
    try:
        return str(path.resolve().relative_to(folder.resolve()))
    except ValueError:
        return str(path.resolve())


def ensure_config_key(config_path: Path, calibration: Path) -> str:
    """Point ``actuation.calibration_file`` of the robot configuration at ``calibration``
    when the file has no such key (comments kept, :func:`add_calibration_key`); returns a
    sentence saying what was done."""
    if not config_path.exists():
        return (
            f"no configuration file {config_path}: add [actuation] calibration_file = "
            f"{str(calibration.resolve())!r} to the robot's configuration to use it"
        )
    text = config_path.read_text(encoding="utf-8")
    value = _relative_to(calibration, config_path.parent)
    new, how = add_calibration_key(text, value)
    if new == text:
        configured = tomllib.loads(text)["actuation"]["calibration_file"]
        target = Path(configured)
        target = target if target.is_absolute() else config_path.parent / target
        if target.resolve() != calibration.resolve():
            return (
                f"{config_path}: {how}; it does not name {calibration}: edit it to use the "
                "new calibration"
            )
        return f"{config_path}: {how}"
    config_path.write_text(new, encoding="utf-8")
    return f"{config_path}: {how}"


async def _calibrate(
    cfg: RobotConfig,
    port: str,
    plan: Sequence[SweepStep],
    settings: SweepSettings,
    say: Progress,
    link_factory: Callable[[str], Link] | None,
) -> list[StepResult]:
    from services.bridge.config import BridgeConfig
    from services.bridge.transport import Link as LinkCls

    try:
        bridge = BridgeConfig.model_validate({**cfg.bridge.model_dump(), "port": port})
    except ValidationError as exc:
        raise CalibrationError(f"--port: {exc.errors()[0]['msg']} (got {port!r})") from exc
    link = link_factory(port) if link_factory is not None else LinkCls.from_config(bridge)
    return await run_sweep(
        link, plan, cfg.sensing, cfg.actuation.motor_signs, settings, progress=say
    )


async def _calibrate_sim(
    cfg: RobotConfig,
    plan: Sequence[SweepStep],
    settings: SweepSettings,
    say: Progress,
    link_factory: Callable[[str], Link] | None,
) -> list[StepResult]:
    """The simulated robot on a temporary pseudo-terminal link, in this process."""
    from services.sim.device import serve_pty

    folder = Path(tempfile.mkdtemp(prefix="auv-calibrate-"))
    link_path = folder / "ttySIM"
    ready = asyncio.Event()
    stop = asyncio.Event()
    sim = asyncio.create_task(
        serve_pty(cfg.sim, link=link_path, on_ready=lambda _p: ready.set(), stop=stop),
        name="calibrate-sim",
    )
    try:
        waiter = asyncio.create_task(ready.wait())
        await asyncio.wait({sim, waiter}, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        if sim.done():
            sim.result()  # raises what the simulator raised
            raise CalibrationError("the simulated robot stopped before it was ready")
        say(f"simulated robot on {link_path}")
        return await _calibrate(cfg, str(link_path), plan, settings, say, link_factory)
    finally:
        stop.set()
        try:
            await asyncio.wait_for(sim, 2.0)
        except (TimeoutError, asyncio.CancelledError):
            sim.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sim
        shutil.rmtree(folder, ignore_errors=True)


def run_cli(
    args: argparse.Namespace,
    *,
    out: Callable[[str], None] = print,
    link_factory: Callable[[str], Link] | None = None,
) -> int:
    """``auv calibrate``: plan, sweep, fit, print the table, write the calibration file and
    point the configuration at it. ``args`` fields: config, port, sim, levels, settle,
    measure, motor, out, dry_run, method (missing ones take their defaults). Returns the
    exit status: 0 done, 1 calibration failed, 2 usage or configuration error.
    ``link_factory(port)`` replaces :meth:`Link.from_config` (tests record the wire)."""
    from services.config import load_config

    def opt(name: str, default: Any = None) -> Any:
        v = getattr(args, name, None)
        return default if v is None else v

    try:
        cfg = load_config(opt("config"))
    except ConfigError as exc:
        out(f"auv calibrate: configuration error:\n{exc}")
        return 2
    overrides = {
        k: v
        for k, v in (
            ("levels", opt("levels")),
            ("settle_s", opt("settle")),
            ("measure_s", opt("measure")),
        )
        if v is not None
    }
    try:
        settings = SweepSettings.model_validate(overrides)
    except ValidationError as exc:
        out("auv calibrate: " + "; ".join(f"{e['loc'][0]}: {e['msg']}" for e in exc.errors()))
        return 2
    which = opt("motor", "all")
    motors: tuple[str, ...] = MOTORS if which == "all" else (which,)
    method: FitMethod = opt("method", "magnitude")
    plan = plan_sweep(settings, motors)
    config_path = _config_path(opt("config"))
    configured = cfg.actuation.calibration_file
    default_out = configured if configured is not None else config_path.parent / "motors.toml"
    out_path = Path(opt("out", default_out))
    if opt("dry_run", False):
        out(f"dry run: {len(plan)} steps, at least {plan_duration(plan):.1f} s; nothing opened")
        for s in plan:
            kind = f"measure {s.measure_s:.2f} s" if s.measured else "rest"
            out(f"  {s.motor:8} pwm {s.pwm}  settle {s.settle_s:.2f} s  {kind}")
        out(f"would write {out_path}")
        return 0
    port = opt("port")
    if not opt("sim", False) and port is None:
        port = cfg.bridge.port
    try:
        if opt("sim", False):
            coro = _calibrate_sim(cfg, plan, settings, out, link_factory)
        else:
            coro = _calibrate(cfg, str(port), plan, settings, out, link_factory)
        results = asyncio.run(coro)
        base = _existing_models(out_path, out)
        models = fit_sweep(results, motors, method=method, base=base, date=datetime.date.today())
    except CalibrationError as exc:
        out(f"auv calibrate: {exc}")
        return 1
    except KeyboardInterrupt:
        out("auv calibrate: interrupted; neutral MOTORS sent, nothing written")
        return 1
    out(format_table(results, models, steps=False))
    full = {m: base.get(m, default_model(m)) for m in MOTORS} | models
    kept = [m for m in MOTORS if m not in models]
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        _save(out_path, full, settings, kept, "the SIMULATED robot" if opt("sim", False) else port)
    except OSError as exc:
        out(f"auv calibrate: cannot write {out_path}: {exc}")
        return 1
    out(f"wrote {out_path} (version 1; motors fitted: {', '.join(models)})")
    try:
        out(ensure_config_key(config_path, out_path))
    except (CalibrationError, OSError) as exc:
        out(f"{config_path}: {exc}")
        return 1
    return 0


def _save(
    path: Path, models: Mapping[str, MotorModel], s: SweepSettings, kept: list[str], what: str
) -> None:
    today = datetime.date.today().isoformat()
    save_calibration(
        path,
        models,
        header=(
            f"Motor calibration written by `auv calibrate` against {what}, {today}.\n"
            f"Sweep: {s.levels} levels {s.min_word}..{s.max_word}, settle {s.settle_s} s, "
            f"measure {s.measure_s} s."
            + (f"\nNot recalibrated (kept): {', '.join(kept)}." if kept else "")
        ),
    )
