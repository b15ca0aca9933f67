"""Depth hold (services/planner/depth.py): the rate filter, the law's signs, capture and
release in the mission layer, and the closed loop against the simulator's plant."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest

from services.common.messages import EstimatedState
from services.common.settings import ConfigError
from services.config import load_config
from services.planner.config import DepthHoldSection, MissionSection, PlannerConfig
from services.planner.depth import DepthHold
from services.planner.fuzzy import FuzzyController
from services.planner.mission import Mission
from services.planner.service import plan
from services.sim.config import SimConfig
from services.sim.physics import Plant
from services.sim.world import generate_course

ON = DepthHoldSection(enabled=True)


def test_rate_filter_tracks_a_noisy_ramp() -> None:
    # depth 0.5 + 0.02 t m with 2 mm of noise (the simulated pressure sensor's 20 Pa) at
    # 50 Hz: after 10 s (ten time constants) the rate is within 2 mm/s and the depth 5 mm
    h = DepthHold(ON)
    rng = random.Random(1)
    for k in range(501):
        t = k * 0.02
        d = h.observe(0.5 + 0.02 * t + rng.gauss(0.0, 0.002), 0.0, t)
    assert h.depth_rate_m_s == pytest.approx(0.02, abs=0.002)
    assert d == pytest.approx(0.5 + 0.02 * 10.0, abs=0.005)


def test_signs_of_the_law() -> None:
    # captured at 1.0 m; then 0.2 m too shallow and still: water in (negative speed)
    h = DepthHold(ON)
    assert h.ballast(1.0, 0.0, 0.0, hold=True) == 0.0
    assert h.target_m == 1.0
    h2 = DepthHold(ON)
    h2.ballast(1.0, 0.0, 0.0, hold=True)
    h2.target_m = 1.2
    assert h2.ballast(1.0, 0.0, 0.02, hold=True) < 0.0
    # too deep: water out (positive)
    h3 = DepthHold(ON)
    h3.ballast(1.0, 0.0, 0.0, hold=True)
    h3.target_m = 0.8
    assert h3.ballast(1.0, 0.0, 0.02, hold=True) > 0.0
    # the screw already turned toward the wanted angle: the command shrinks.
    # 1 cm shallow: wanted angle k_p * 0.01 = 9.5 rad of water in, -19 rad/s at once;
    # after 0.2 s at -30 rad/s (6 rad turned) about -2 * (9.5 - 6) = -7 rad/s
    h4 = DepthHold(ON)
    h4.ballast(1.0, 0.0, 0.0, hold=True)
    h4.target_m = 1.01
    first = h4.ballast(1.0, 0.0, 0.02, hold=True)
    later = h4.ballast(1.0, -30.0, 0.22, hold=True)
    assert first == pytest.approx(-19.0, abs=0.2)
    assert later == pytest.approx(-7.2, abs=0.5)


def test_release_and_disabled_give_zero_and_recapture() -> None:
    h = DepthHold(ON)
    h.ballast(1.0, 0.0, 0.0, hold=True)
    assert h.ballast(1.3, 0.0, 0.1, hold=False) == 0.0
    assert h.target_m is None
    h.ballast(1.3, 0.0, 0.2, hold=True)
    assert h.target_m is not None and 1.0 < h.target_m <= 1.3
    off = DepthHold(DepthHoldSection())
    assert off.ballast(1.0, 0.0, 0.0, hold=True) == 0.0
    assert off.ballast(2.0, 0.0, 1.0, hold=True) == 0.0


def test_bad_samples_change_nothing() -> None:
    h = DepthHold(ON)
    h.ballast(1.0, 0.0, 0.0, hold=True)
    before = h.ballast(1.0, 0.0, 0.02, hold=True)
    assert math.isfinite(h.ballast(math.nan, math.nan, 0.04, hold=True))
    assert h.ballast(1.0, 0.0, 0.04, hold=True) == pytest.approx(before, abs=1e-6)
    # a clock that does not advance: the same answer
    assert h.ballast(1.0, 0.0, 0.04, hold=True) == pytest.approx(before, abs=1e-6)


def _closed_loop(offset_m: float, trim_off_m: float, seconds: float) -> list[float]:
    """The hold on the simulator's plant (200 Hz physics, 50 Hz control, the true depth
    and shaft speed as the sensors would give them): depth error (m) per control cycle."""
    plant = Plant(SimConfig().plant, generate_course(18))  # pool 1.56 m, start at 0.78 m
    s = plant.initial_state()
    s = s._replace(piston=s.piston + trim_off_m, fill=s.fill + trim_off_m)
    target = -s.z + offset_m
    h = DepthHold(ON)
    cmd = (0.0, 0.0, 0.0)
    errs: list[float] = []
    n = 0
    while s.t < seconds:
        s = plant.step(s, cmd, 0.005)
        n += 1
        if n % 4 == 0:
            b = h.ballast(-s.z, s.speed[2], s.t, hold=True)
            if len(errs) == 0:
                h.target_m = target
            cmd = (0.0, 0.0, b)
            errs.append(-s.z - target)
    return errs


def test_closed_loop_reaches_a_new_depth() -> None:
    # 0.2 m deeper than captured: the unstable hull (deeper is heavier) settles there;
    # measured: the last minute within 3 cm, never past 0.3 m of the target
    errs = _closed_loop(0.2, 0.0, 120.0)
    late = errs[len(errs) // 2 :]
    assert max(abs(e) for e in late) < 0.05
    assert max(abs(e) for e in errs) < 0.35


def test_closed_loop_holds_against_a_wrong_trim() -> None:
    # 2 mm of piston off the trim (0.04 N heavy): without the hold the hull sinks to the
    # bottom; with it the depth stays within 0.12 m and ends within 2 cm
    errs = _closed_loop(0.0, 0.002, 120.0)
    assert max(abs(e) for e in errs) < 0.12
    assert abs(errs[-1]) < 0.02


def _state(depth: float, t: float, ranges: list[float | None]) -> EstimatedState:
    return EstimatedState(
        seq=0,
        t_ms=int(t * 1000),
        rx_ns=0,
        t_s=t,
        ranges_m=ranges,
        depth_m=depth,
        attitude_rad=[0.0, 0.0, 0.0],
        rates_rad_s=[0.0, 0.0, 0.0],
        ang_accel_rad_s2=[0.0, 0.0, 0.0],
        surge_m_s=0.0,
        motor_speed_rad_s=[0.0, 0.0, 0.0],
    )


FREE: list[float | None] = [None, None, None, None, 1.0, 1.0]


def test_planner_adds_the_hold_only_when_on_and_no_vertical_task() -> None:
    cfg = PlannerConfig(depth_hold=ON)
    fuzzy = FuzzyController.from_config(cfg.fuzzy)
    plain = Mission(PlannerConfig())
    held = Mission(cfg)
    for m in (plain, held):
        plan(m, fuzzy, _state(1.0, 0.0, FREE))
    # 0.2 m shallower than captured, forward: the hold takes water in
    c_plain, _ = plan(plain, fuzzy, _state(0.8, 0.02, FREE))
    c_held, _ = plan(held, fuzzy, _state(0.8, 0.02, FREE))
    assert c_plain.ballast == pytest.approx(0.0, abs=1e-9)
    assert c_held.ballast < -1.0
    # nominal "rise": the hold lets go
    held.set_nominal("U")
    plan(held, fuzzy, _state(0.8, 0.04, FREE))
    assert held.depth_hold.target_m is None


def test_bottom_escape_releases_the_hold() -> None:
    cfg = PlannerConfig(depth_hold=ON, mission=MissionSection(escape_hold_s=0.0))
    m = Mission(cfg)
    fuzzy = FuzzyController.from_config(cfg.fuzzy)
    near_bottom: list[float | None] = [None, None, None, None, 0.1, 2.0]
    plan(m, fuzzy, _state(1.0, 0.0, near_bottom))
    _, pred = plan(m, fuzzy, _state(1.0, 0.02, near_bottom))
    assert pred.escape == "bottom_close"
    assert m.depth_hold.target_m is None


def test_bad_setting_is_named(tmp_path: Path) -> None:
    f = tmp_path / "robot.toml"
    f.write_text("[planner.depth_hold]\nenabled = true\nk_p_rad_per_m = -1.0\n")
    with pytest.raises(ConfigError, match=r"planner\.depth_hold\.k_p_rad_per_m"):
        load_config(f, env={})
    f.write_text("[planner.depth_hold]\nkp = 1.0\n")
    with pytest.raises(ConfigError, match=r"planner\.depth_hold\.kp"):
        load_config(f, env={})
