"""Tests of the motor calibration tool (services/actuation/calibrate.py, SPEC section 3).

Pure parts on synthetic data: the sweep plan, the steady-speed estimator with quantised
encoder counts (a rigorous worst-case bound and the typical error), the fit's sign check,
the configuration edit that keeps comments. Then the whole tool against the simulated
robot over a real pseudo-terminal: the fitted models invert the simulated device's
PWM -> speed map, the file is written, versioned and loads, the config gains its key,
and the last frame on the wire is neutral MOTORS (also after an error and a Ctrl-C-like
cancellation). Every simulator, thread and port a test starts is stopped by the test.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import math
import threading
import tomllib
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from services.actuation.calibrate import (
    CalibrationError,
    SpeedEstimate,
    StepResult,
    SweepSettings,
    SweepStep,
    add_calibration_key,
    estimate_speed,
    fit_sweep,
    plan_duration,
    plan_sweep,
    quantisation_bound,
    run_cli,
    run_sweep,
    sweep_words,
    unwrap,
)
from services.actuation.motor_model import CALIBRATION_VERSION, MOTORS, load_calibration
from services.bridge.protocol import Decoder, Frame, Motors
from services.bridge.transport import Link, SerialTransport
from services.sensing.config import SensingConfig
from services.sim.config import SimConfig
from services.sim.device import serve_pty

TWO_PI = 2.0 * math.pi

# ----------------------------------------------------------------------------- the plan


def test_sweep_words_spacing() -> None:
    assert sweep_words(4, 25, 255) == (25, 102, 178, 255)
    assert sweep_words(8, 25, 255)[0] == 25 and sweep_words(8, 25, 255)[-1] == 255
    with pytest.raises(ValueError, match="min_word"):
        sweep_words(4, 200, 100)


@pytest.mark.parametrize("levels", [4, 6, 9])
def test_plan_one_motor_at_a_time_both_directions_rest_between(levels: int) -> None:
    s = SweepSettings(levels=levels, settle_s=0.7, measure_s=0.4, rest_s=0.5)
    plan = plan_sweep(s)
    words = sweep_words(levels, s.min_word, s.max_word)
    for step in plan:  # only the motor under test moves
        assert [w for m, w in zip(MOTORS, step.pwm, strict=True) if m != step.motor] == [0, 0]
    by_motor = [[x for x in plan if x.motor == m] for m in MOTORS]
    assert [k for k, _ in itertools.groupby(x.motor for x in plan)] == list(MOTORS)
    thrust = [x.word for x in by_motor[0]]
    assert thrust == [*words, 0, *(-w for w in words), 0]
    ballast = [x.word for x in by_motor[2]]
    assert ballast == [w * sgn for w in words for sgn in (1, -1)] + [0]
    # every motor ends at 0 before the next one starts, and the last step is 0
    for seq in by_motor:
        assert seq[-1].word == 0 and not seq[-1].measured and seq[-1].settle_s == 0.5
    # ballast: short windows; the piston's net travel (sum of word * hold) is zero
    assert {x.measure_s for x in by_motor[2] if x.measured} == {0.4}
    assert sum(x.word * x.duration_s for x in by_motor[2]) == pytest.approx(0.0)
    n_meas = 2 * levels
    assert sum(x.measured for x in plan) == 3 * n_meas
    expected = 3 * n_meas * (0.7 + 0.4) + 2 * 0.5 + 2 * 0.5 + 0.5
    assert plan_duration(plan) == pytest.approx(expected, abs=1e-9)


def test_plan_ballast_window_is_the_shorter_and_rest_defaults_to_settle() -> None:
    s = SweepSettings(levels=4, settle_s=0.6, measure_s=1.0)  # ballast_measure_s = 0.5
    plan = plan_sweep(s, ["ballast", "steer"])
    assert plan[0].motor == "ballast"
    assert {x.measure_s for x in plan if x.motor == "ballast" and x.measured} == {0.5}
    assert {x.measure_s for x in plan if x.motor == "steer" and x.measured} == {1.0}
    assert {x.settle_s for x in plan if not x.measured} == {0.6}
    with pytest.raises(ValueError, match="unknown motor 'rudder'"):
        plan_sweep(s, ["rudder"])


@pytest.mark.parametrize(
    ("kw", "key", "bad"),
    [
        ({"levels": 3}, "levels", "3"),
        ({"settle_s": 0.0}, "settle_s", "0.0"),
        ({"command_rate_hz": 10.0}, "command_rate_hz", "10.0"),
        ({"min_word": 250, "max_word": 200}, "min_word", "250"),
        ({"levels": 60, "min_word": 200}, "levels", "60"),
    ],
)
def test_settings_errors_name_key_and_value(kw: dict[str, float], key: str, bad: str) -> None:
    with pytest.raises(ValidationError) as err:
        SweepSettings(**kw)  # type: ignore[arg-type]
    assert key in str(err.value) and bad in str(err.value)


# ------------------------------------------------------------------------ the estimator


def _counts(speed: float, times_s: np.ndarray, ppr: float, phase: float) -> list[int]:
    """What the simulated encoder reports: floor(phi R / (2 pi)) of the true angle."""
    return [math.floor(phase + speed * t * ppr / TWO_PI) for t in times_s]


@settings(max_examples=300, deadline=None)
@given(
    speed=st.floats(-40.0, 40.0),
    phase=st.floats(0.0, 0.999),
    n=st.integers(4, 60),
    ppr=st.sampled_from([12.0, 48.0, 500.0]),
    jitter=st.lists(st.integers(-3, 3), min_size=60, max_size=60),
    start_ms=st.integers(0, 2**32 - 1),
    sign=st.sampled_from([1, -1]),
)
def test_least_squares_slope_within_the_quantisation_bound(
    speed: float, phase: float, n: int, ppr: float, jitter: list[int], start_ms: int, sign: int
) -> None:
    """With only the encoder's truncation as error, |k - v| <= (q/2) sum|t-tbar| / Sxx,
    also across a wrap of the u32 firmware clock and with uneven frame spacing."""
    rel_ms = [20 * i + jitter[i] for i in range(n)]
    t_ms = [(start_ms + r) % 2**32 for r in rel_ms]
    t_s = np.asarray(rel_ms, dtype=float) / 1000.0
    raw = _counts(sign * speed, t_s, ppr, phase)  # the encoder turns the other way if sign<0
    est = estimate_speed(t_ms, raw, ppr, sign, stall_counts=0)
    bound = quantisation_bound(t_s, ppr)
    assert abs(est.speed_rad_s - speed) <= bound + 1e-9
    assert est.frames == n and est.span_s == pytest.approx(t_s[-1] - t_s[0])
    assert est.residual_rad <= TWO_PI / ppr / 2.0 + 1e-12  # a truncation error < q


def test_least_squares_typical_error_beats_two_point_difference() -> None:
    """16 frames at 50 Hz (a 0.3 s window), R = 48, 2000 random speeds and phases: the RMS
    error matches q / sqrt(12 Sxx) = 0.102 rad/s within 10 %, below the 0.18 rad/s RMS of
    the end-to-end difference; the worst case stays under its bound 0.616 rad/s."""
    rng = np.random.default_rng(7)
    ppr, q = 48.0, TWO_PI / 48.0
    t_ms = [1000 + 20 * i for i in range(16)]
    t = np.asarray(t_ms) / 1000.0
    ls, two = [], []
    for _ in range(2000):
        v, ph = rng.uniform(1.0, 30.0), rng.uniform()
        c = _counts(v, t, ppr, ph)
        ls.append(estimate_speed(t_ms, c, ppr, stall_counts=0).speed_rad_s - v)
        two.append((c[-1] - c[0]) * q / (t[-1] - t[0]) - v)
    tc = t - t.mean()
    theory = q / math.sqrt(12.0 * float(tc @ tc))
    rms = float(np.sqrt(np.mean(np.square(ls))))
    assert theory == pytest.approx(0.1025, abs=5e-4)
    assert rms == pytest.approx(theory, rel=0.10)
    assert rms < 0.7 * float(np.sqrt(np.mean(np.square(two))))
    assert max(abs(e) for e in ls) <= quantisation_bound(t, ppr) == pytest.approx(0.616, abs=1e-3)


def test_estimator_stall_drift_and_wrapping_counts() -> None:
    t_ms = [20 * i for i in range(20)]
    still = estimate_speed(t_ms, [7, 7, 8, 7] * 5, 48.0)  # +-1 count dither: stalled
    assert still.stalled and still.speed_rad_s == 0.0
    # counts crossing the i32 wrap (2^31 - 1 -> -2^31) at 10 counts per frame
    raw = [((2**31 - 50 + 10 * i + 2**31) % 2**32) - 2**31 for i in range(20)]
    est = estimate_speed(t_ms, raw, 48.0)
    assert est.speed_rad_s == pytest.approx(10 / 0.02 * TWO_PI / 48.0, rel=1e-12)
    assert est.residual_rad == pytest.approx(0.0, abs=1e-9) and est.drift_rad_s == pytest.approx(
        0.0, abs=1e-9
    )
    # a speed still rising in the window shows as drift (second half faster)
    rising = [round(0.5 * 400.0 * (i * 0.02) ** 2 * 48 / TWO_PI) for i in range(20)]
    assert estimate_speed(t_ms, rising, 48.0).drift_rad_s > 1.0
    assert unwrap([2**32 - 20, 0, 20], 2**32) == [2**32 - 20, 2**32, 2**32 + 20]
    with pytest.raises(ValueError, match="at least 3"):
        estimate_speed([0, 20], [0, 1], 48.0)
    with pytest.raises(ValueError, match="increase"):
        estimate_speed([0, 20, 20], [0, 1, 2], 48.0)


def _result(motor: str, word: int, speed: float) -> StepResult:
    return StepResult(
        SweepStep(motor, word, 1.0, 1.0), SpeedEstimate(speed, 0.04, 0.01, 0.0, 50, 1.0, False)
    )


def test_fit_sweep_recovers_a_cubic_and_checks_signs() -> None:
    words = [25, 60, 100, 140, 180, 220, 255]
    speed = [w / 8.5 for w in words]  # the simulated device's 30 rad/s at 255
    res = [
        _result("steer", s * w, s * v) for w, v in zip(words, speed, strict=True) for s in (1, -1)
    ]
    models = fit_sweep(res, ["steer"], method="signed")
    m = models["steer"]
    for v in (4.0, 14.0, 28.0):  # an exact line: recovered to rounding
        assert m.word(v) == pytest.approx(8.5 * v, abs=1e-9)
        assert m.word(-v) == pytest.approx(8.5 * v, abs=1e-9)
        assert m.pwm(-v) == -m.pwm(v) == -round(8.5 * v)
    flipped = [_result("steer", r.step.word, -r.estimate.speed_rad_s) for r in res]
    with pytest.raises(CalibrationError, match=r"encoder_signs\.steer"):
        fit_sweep(flipped, ["steer"])
    stalled = [_result("thrust", w, 0.0) for w in words]
    with pytest.raises(CalibrationError, match="'thrust'"):
        fit_sweep(stalled, ["thrust"])


# -------------------------------------------------------------- the configuration edit

CONFIG = """\
# Robot auv0, pool tests.   (a comment that must survive)
[robot]
id = "auv0"  # trailing comment

[actuation]
# depth limits measured in the pool
max_depth_m = 1.5

[sim]
seed = 3 # another
"""


def test_add_key_under_actuation_keeps_every_line() -> None:
    new, how = add_calibration_key(CONFIG, "motors.toml")
    old_lines, new_lines = CONFIG.splitlines(), new.splitlines()
    assert [ln for ln in new_lines if ln != 'calibration_file = "motors.toml"'] == old_lines
    assert new_lines.index('calibration_file = "motors.toml"') == new_lines.index("[actuation]") + 1
    assert "under [actuation]" in how
    assert tomllib.loads(new)["actuation"] == {
        "max_depth_m": 1.5,
        "calibration_file": "motors.toml",
    }
    again, how2 = add_calibration_key(new, "other.toml")
    assert again == new and "already set" in how2


@pytest.mark.parametrize(
    ("text", "how"),
    [
        ("# only a comment\n[robot]\nid = 'x'\n", "appended"),
        ("", "appended"),
        ("[robot]\nid = 'x'", "appended"),  # no final newline
        ("actuation.max_depth_m = 1.0 # dotted\n[robot]\nid = 'x'\n", "actuation.calibration_file"),
        ("[actuation.max_speed_rad_s]\nthrust = 20.0\nsteer = 20.0\nballast = 20.0\n", "appended"),
        ("# crlf\r\n[actuation]\r\nmax_depth_m = 1.0\r\n", "under [actuation]"),
    ],
)
def test_add_key_other_layouts(text: str, how: str) -> None:
    new, said = add_calibration_key(text, "/abs/motors.toml")
    assert how in said
    assert tomllib.loads(new)["actuation"]["calibration_file"] == "/abs/motors.toml"
    for line in text.splitlines():
        assert line in new.splitlines()
    if "\r\n" in text:
        assert "\n" not in new.replace("\r\n", "")


def test_add_key_refuses_inline_table() -> None:
    with pytest.raises(CalibrationError, match="by hand"):
        add_calibration_key("actuation = { max_depth_m = 1.0 }\n", "motors.toml")


# ----------------------------------------------------------- against the simulated robot


class RecordingTransport(SerialTransport):
    """The real serial transport, also decoding every frame the host writes."""

    def __init__(self, url: str, log: list[Frame]) -> None:
        super().__init__(url)
        self._log = log
        self._dec = Decoder()

    async def write(self, data: bytes) -> None:
        await super().write(data)
        self._log.extend(self._dec.feed(data))


def _recording_link(log: list[Frame]) -> Callable[[str], Link]:
    def factory(port: str) -> Link:
        return Link(lambda: RecordingTransport(port, log), hello_timeout_s=5.0)

    return factory


def _sim_speed(word: int) -> float:
    """The simulated device's map: speed = pwm / 255 * 30 rad/s outside |pwm| <= 8."""
    return 0.0 if abs(word) <= 8 else word / 255.0 * 30.0


PWM_TOL = {"thrust": 2, "steer": 2, "ballast": 4}
"""Inversion tolerance, PWM words, with settle 0.6 s = 4 motor time constants (0.15 s).
Thrust and steer climb in small steps and measured within 1 word here; the ballast
alternates +w, -w (to keep the piston near mid-stroke), so each hold settles from a 2w
step: its speeds read up to ~1.5 % low at full speed (2w e^(-settle/tau) tau/measure),
3 words measured. Quantisation adds ~0.1 rad/s RMS, ~1 word."""
SPEED_REL = {"thrust": 0.015, "steer": 0.015, "ballast": 0.025}
"""Relative tolerance of each measured speed (plus 0.25 rad/s), as above."""


def test_calibrate_end_to_end_against_simulated_robot(tmp_path: Path) -> None:
    cfg_file = tmp_path / "auv0.toml"
    cfg_file.write_text(CONFIG)
    out_lines: list[str] = []
    wire: list[Frame] = []
    threads = threading.active_count()
    args = argparse.Namespace(
        config=cfg_file, sim=True, levels=4, settle=0.6, measure=0.3, motor="all",
        method="magnitude", out=None, dry_run=False, port=None,
    )  # fmt: skip
    rc = run_cli(args, out=out_lines.append, link_factory=_recording_link(wire))
    report = "\n".join(out_lines)
    assert rc == 0, report
    assert threading.active_count() == threads

    # the file: versioned, loads, holds every motor's 8 samples near the device's map
    cal = tmp_path / "motors.toml"
    assert tomllib.loads(cal.read_text())["version"] == CALIBRATION_VERSION
    models = load_calibration(cal)
    for name in MOTORS:
        m = models[name]
        assert m.method == "magnitude" and len(m.samples) == 8
        for word, speed in m.samples:
            want_speed = _sim_speed(int(word))
            assert speed == pytest.approx(want_speed, rel=SPEED_REL[name], abs=0.25), (name, word)
        # the model inverts the device: the word it gives reproduces the wanted speed
        for v in (3.0, 10.0, 20.0, 28.0):
            want = round(v * 255.0 / 30.0)
            assert abs(m.pwm(v) - want) <= PWM_TOL[name], (name, v, m.pwm(v), want)
            assert abs(m.pwm(-v) + want) <= PWM_TOL[name], (name, -v, m.pwm(-v), -want)

    # the config now names the file, every original line kept
    new = cfg_file.read_text()
    assert [ln for ln in new.splitlines() if "calibration_file" not in ln] == CONFIG.splitlines()
    assert tomllib.loads(new)["actuation"]["calibration_file"] == "motors.toml"
    assert "added calibration_file under [actuation]" in report
    assert "fit rms (pwm)" in report

    # the wire: only MOTORS, one motor at a time, and neutral last
    motors = [f for f in wire if isinstance(f, Motors)]
    assert len(motors) == len(wire) > 0
    assert all(sum(1 for w in f.pwm if w) <= 1 for f in motors)
    assert motors[-1].pwm == (0, 0, 0)
    assert {f.pwm[2] for f in motors} >= {255, -255}


T = TypeVar("T")


async def _with_sim(body: Callable[[str], Awaitable[T]]) -> T:
    """Run ``body(path)`` against the simulated robot on a pty in this loop."""
    ready: asyncio.Future[str] = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    sim = asyncio.create_task(serve_pty(SimConfig(), on_ready=ready.set_result, stop=stop))
    try:
        return await body(await ready)
    finally:
        stop.set()
        await asyncio.wait_for(sim, 2.0)


SHORT = SweepSettings(levels=4, settle_s=0.3, measure_s=0.2)


@pytest.mark.parametrize("how", ["cancel", "error"])
def test_neutral_is_last_after_cancel_or_error(how: str) -> None:
    wire: list[Frame] = []
    plan = plan_sweep(SHORT, ["thrust"])
    seen: list[str] = []

    async def body(path: str) -> None:
        link = Link(lambda: RecordingTransport(path, wire))
        two_steps = asyncio.Event()

        def progress(msg: str) -> None:
            seen.append(msg)
            if sum("pwm" in s for s in seen) >= 2:
                two_steps.set()
            if how == "error" and "pwm" in msg and len(seen) >= 3:
                raise RuntimeError("operator error")

        task = asyncio.create_task(
            run_sweep(link, plan, SensingConfig(), {m: 1 for m in MOTORS}, SHORT, progress=progress)
        )
        if how == "cancel":  # what asyncio.run does on Ctrl-C
            await two_steps.wait()
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
        else:
            with pytest.raises(RuntimeError, match="operator error"):
                await task

    asyncio.run(_with_sim(body))
    motors = [f for f in wire if isinstance(f, Motors)]
    assert any(f.pwm[0] != 0 for f in motors)  # the motor did run
    assert motors[-1].pwm == (0, 0, 0)
    assert motors[-3:] == [f for f in motors[-3:] if f.pwm == (0, 0, 0)]


def test_port_held_by_another_program_is_refused() -> None:
    """The bridge opens the port exclusively; so does the tool: a clear error, no motion."""

    async def body(path: str) -> str:
        holder = serial.Serial(path, exclusive=True)
        try:
            with pytest.raises(CalibrationError) as err:
                await run_sweep(
                    Link(lambda: SerialTransport(path)), plan_sweep(SHORT, ["steer"]),
                    SensingConfig(), {m: 1 for m in MOTORS}, SHORT,
                )  # fmt: skip
            return str(err.value)
        finally:
            holder.close()

    msg = asyncio.run(_with_sim(body))
    assert "bridge service" in msg and "exclusively" in msg


def test_dry_run_opens_nothing(tmp_path: Path) -> None:
    lines: list[str] = []
    args = argparse.Namespace(config=tmp_path / "none.toml", dry_run=True, levels=5)
    (tmp_path / "none.toml").write_text("")
    assert run_cli(args, out=lines.append) == 0
    assert lines[0].startswith("dry run: 35 steps")  # 6 levels + 5
    assert not (tmp_path / "motors.toml").exists()
    bad = argparse.Namespace(config=tmp_path / "none.toml", dry_run=True, levels=2)
    assert run_cli(bad, out=lines.append) == 2 and "levels" in lines[-1]


def test_one_motor_keeps_the_others_and_their_settings(tmp_path: Path) -> None:
    """--motor ballast rewrites only the ballast entry; the existing file's other motors and
    the ballast's dead band and depth gain (not measured by the sweep) survive."""
    from dataclasses import replace

    from services.actuation.motor_model import default_models, save_calibration

    old = default_models()
    old["thrust"] = replace(old["thrust"], forward=(30.0, 7.0, 0.0, 0.0), method="magnitude")
    old["ballast"] = replace(old["ballast"], dead_band_rad_s=1.5, depth_gain_per_m=0.02)
    cal = tmp_path / "mine.toml"
    save_calibration(cal, old)
    cfg_file = tmp_path / "auv0.toml"
    cfg_file.write_text('# mine\n[actuation]\ncalibration_file = "mine.toml" # kept\n')
    lines: list[str] = []
    args = argparse.Namespace(
        config=cfg_file, sim=True, levels=4, settle=0.4, measure=0.2, motor="ballast"
    )
    assert run_cli(args, out=lines.append) == 0, "\n".join(lines)
    new = load_calibration(cal)
    assert new["thrust"] == old["thrust"] and new["steer"] == old["steer"]
    b = new["ballast"]
    assert b.method == "magnitude" and len(b.samples) == 8
    assert (b.dead_band_rad_s, b.depth_gain_per_m) == (1.5, 0.02)
    assert b.pwm(15.0) == pytest.approx(15.0 * 8.5, rel=0.1)  # settle 2.7 tau: coarse, but fitted
    assert cfg_file.read_text() == '# mine\n[actuation]\ncalibration_file = "mine.toml" # kept\n'
    assert "Not recalibrated (kept): thrust, steer." in cal.read_text()
    assert any("already set" in ln for ln in lines)


def test_missing_port_says_check_port() -> None:
    async def go() -> None:
        link = Link(lambda: SerialTransport("/nonexistent/ttyUSB9"))
        await run_sweep(
            link, plan_sweep(SHORT, ["steer"]), SensingConfig(), dict.fromkeys(MOTORS, 1), SHORT
        )

    with pytest.raises(CalibrationError, match="Check --port"):
        asyncio.run(go())
