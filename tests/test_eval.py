"""The evaluation harness: batch runner, metrics on hand-built courses with known answers,
baselines, the report, and the tuned planner on a fixed handful of courses."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.messages import EstimatedState, PlannerCommand, Prediction
from services.config import RobotConfig
from services.planner.config import PlannerConfig
from services.sim.baselines import ReactiveController, source_chain
from services.sim.batch import SURFACE, LazyRanges, PlannerController, run_course
from services.sim.config import SensorConfig
from services.sim.evaluate import (
    CONTROLLERS,
    CourseSpec,
    course_metrics,
    evaluate,
    robot_config,
    summarize,
    tuned_planner_config,
    write_report,
)
from services.sim.physics import State
from services.sim.sensors import SensorModel
from services.sim.world import World, generate_course


class Constant:
    """A controller that always commands the same shaft speeds (rad/s) and reports F."""

    def __init__(self, thrust: float, steer: float = 0.0, ballast: float = 0.0) -> None:
        self.name = "constant"
        self.speeds = (thrust, steer, ballast)

    def __call__(self, st: EstimatedState) -> tuple[PlannerCommand, Prediction]:
        th, sr, b = self.speeds
        cmd = PlannerCommand(seq=st.seq, t_ms=st.t_ms, thrust=th, steer=sr, ballast=b)
        q = [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        pred = Prediction(
            seq=st.seq, t_ms=st.t_ms, q=q, most="F", second="S", nominal="F", mode="auto"
        )
        return cmd, pred


def pool(length: float, width: float, depth: float, start: Any, **obstacles: Any) -> World:
    return World.from_dict(
        {
            "name": "test",
            "pool": {"length": length, "width": width, "depth": depth},
            "start": {"position": list(start), "yaw_deg": 0.0},
            **obstacles,
        }
    )


WALL = pool(
    8.0,
    4.0,
    2.0,
    (-3.0, 0.0, -1.0),
    box=[{"name": "barrier", "center": [0.0, 0.0, -1.0], "size": [0.2, 3.9, 2.0]}],
)


def test_driven_straight_into_a_wall_registers_contact() -> None:
    r = run_course(WALL, Constant(30.0), duration_s=30.0)
    m = course_metrics(r)
    assert m.contact and m.contact_with == ["barrier"]
    assert m.failure == "contact: obstacle"  # a box, not a pool wall
    # 3 m to the wall's face at x = -0.1, minus the hull's 0.25 m nose: 2.65 m at up to
    # the terminal 0.27 m/s, after ~1 s of acceleration
    assert m.first_contact_s is not None and 9.0 < m.first_contact_s < 13.0
    assert m.min_clearance_m < 0.0
    assert not m.success
    # stopped at the wall: from then on, no progress
    assert m.stuck_s > 30.0 - m.first_contact_s - 2 * 5.0


def test_a_still_robot_is_stuck_and_short() -> None:
    r = run_course(WALL, Constant(0.0), duration_s=20.0)
    m = course_metrics(r)
    assert not m.contact
    assert m.path_m < 0.01
    assert m.failure == "short path"
    assert m.stuck_s == pytest.approx(20.0 - 5.0, abs=0.05)
    # nearest: the pool end behind, 1 m from the centre, less the tail sphere (0.15 + 0.1)
    assert m.min_clearance_m == pytest.approx(0.75, abs=1e-6)


def test_open_water_has_no_avoidance_and_full_forward_time() -> None:
    w = pool(60.0, 12.0, 3.0, (-28.0, 0.0, -1.5))
    r = run_course(w, PlannerController(tuned_planner_config()), duration_s=40.0)
    m = course_metrics(r)
    assert not m.contact
    assert m.manoeuvres == 0
    assert m.time_in_state_s["F"] == pytest.approx(40.0, abs=0.05)
    # ~0.27 m/s top speed; the tuned rules' weakly fired counter-steer rules (yaw-rate
    # noise) average their gentler fast+ thrust in (inverse method): ~4 % less
    assert 7.5 < m.path_m < 12.0
    assert m.stuck_s == 0.0


def test_the_surface_counts_once_submerged() -> None:
    # positive buoyancy from blowing the ballast: the hull rises and breaches
    w = pool(6.0, 4.0, 2.0, (0.0, 0.0, -0.4))
    r = run_course(w, Constant(0.0, 0.0, 30.0), duration_s=60.0)
    m = course_metrics(r)
    assert SURFACE in m.contact_with and m.failure == "contact: surface"
    assert m.first_contact_s is not None and m.first_contact_s > 5.0


def test_ballast_sinks_and_the_pressure_depth_follows() -> None:
    w = pool(6.0, 4.0, 3.0, (0.0, 0.0, -0.5))
    cfg = RobotConfig()
    r = run_course(w, Constant(0.0, 0.0, -30.0), cfg, duration_s=40.0)
    depth = -r.z
    assert depth[-1] > 0.8  # sank (SPEC 6: ~0.85 m in ~45 s from the surface)
    assert np.max(np.abs(r.depth_est - depth)) < 0.02  # the sensing service's depth
    # the actuation limit: past max depth the ballast takes no more water in
    limited = cfg.model_copy(
        update={"actuation": cfg.actuation.model_copy(update={"max_depth_m": 0.6})}
    )
    r2 = run_course(w, Constant(0.0, 0.0, -30.0), limited, duration_s=40.0)
    assert -r2.z[-1] < depth[-1]


@settings(max_examples=25, deadline=None)
@given(
    x=st.floats(-3.0, 3.0),
    y=st.floats(-1.5, 1.5),
    z=st.floats(-1.8, -0.2),
    roll=st.floats(-0.3, 0.3),
    pitch=st.floats(-0.3, 0.3),
    yaw=st.floats(-math.pi, math.pi),
)
def test_lazy_ranges_equal_the_sensor_model(
    x: float, y: float, z: float, roll: float, pitch: float, yaw: float
) -> None:
    w = generate_course(3)
    sm = SensorModel(SensorConfig(), RobotConfig().sim.plant, w)
    s = State(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw)
    lazy = LazyRanges(sm, s)
    assert [lazy[k] for k in range(6)] == list(sm.true_ranges(s))


def test_baselines_have_the_planner_interface_and_differ() -> None:
    w = generate_course(0)
    for ctl in (ReactiveController(), source_chain()):
        r = run_course(w, ctl, duration_s=10.0)
        assert r.t.size == 500 and r.controller == ctl.name
    src = source_chain()
    assert src.mission.config == PlannerConfig.source_exact()


def test_report_and_summary(tmp_path: Path) -> None:
    courses = [CourseSpec(seed=5)]
    ms = evaluate(courses, ["reactive", "source"], duration_s=20.0)
    assert [m.controller for m in ms] == ["reactive", "source"]
    sums = summarize(ms)
    assert [s.controller for s in sums] == ["reactive", "source"]
    assert all(s.runs == 1 for s in sums)
    page = write_report(tmp_path / "rep", ms, sums, "auv eval test")
    assert page.exists()
    for f in ("success.png", "clearance.png", "track0.png", "metrics.json"):
        assert (tmp_path / "rep" / f).stat().st_size > 1000


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tuned_planner_succeeds_on_fixed_courses(seed: int) -> None:
    """The robot's default configuration (config/auv0.toml: planner, sensing, actuation and
    simulator settings) on a handful of fixed courses."""
    cfg = robot_config()
    assert cfg.planner == tuned_planner_config()
    r = run_course(generate_course(seed), PlannerController(cfg.planner), cfg, seed=seed)
    m = course_metrics(r)
    assert m.success, m.failure
    assert m.min_clearance_m > 0.05
    assert m.path_m >= 8.0


def test_tuned_controller_reads_the_robot_configuration() -> None:
    """`auv eval`'s "tuned" is the configuration's [planner]; "planner" the built-in
    defaults; the tuned settings differ from the defaults (docs/evaluation.md)."""
    cfg = robot_config()
    tuned = CONTROLLERS["tuned"](cfg.planner)
    plain = CONTROLLERS["planner"](cfg.planner)
    assert isinstance(tuned, PlannerController) and isinstance(plain, PlannerController)
    assert tuned.mission.config == cfg.planner != PlannerConfig()
    assert plain.mission.config == PlannerConfig()


def _printed_toml(out: str, head: str) -> str:
    """The TOML printed after ``head``, up to the line with the run count."""
    body = out.split(head, 1)[1]
    return body[: body.index(" runs, ")].rsplit("\n", 1)[0]


def test_tune_prints_valid_best_settings(capsys: pytest.CaptureFixture[str]) -> None:
    """`auv eval --tune` end to end on one short course: every TUNE_GRID candidate runs, and
    the best settings it prints load as a [planner] section (a grid value of None, the
    default rule base, is left out: TOML has no null)."""
    import tomllib

    from services.sim.evaluate import main, tune_candidates

    assert main(["--tune", "--courses", "1", "--seed", "0", "--duration", "4", "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    head = "best settings (the [planner] of config/auv0.toml):"
    assert head in out
    best = tomllib.loads(_printed_toml(out, head))["planner"]
    PlannerConfig.model_validate(best)
    assert best["chain"]["lam"] == {"D": 0.01, "U": 0.01}  # TUNE_BASE is in every candidate
    assert best["mission"]["escape_side_blocked_m"] == 1.0
    assert len(tune_candidates()) == 8
    assert f"{len(tune_candidates())} runs" in out


def test_tune_with_selection_ranks_the_top_candidates_on_other_seeds(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`--select` runs the candidates within --select-within of the best on the selection
    seeds and ranks them again; the printed best is one of them."""
    import tomllib

    from services.sim.evaluate import main

    argv = ["--tune", "--courses", "1", "--seed", "0", "--duration", "4", "--jobs", "1"]
    argv += ["--select", "10,20", "--select-courses", "1", "--select-within", "0"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "selection: " in out and "on 2 courses (seeds 10, 20.., 1 each)" in out
    n = int(out.split("selection: ", 1)[1].split(" candidate", 1)[0])
    assert 1 <= n <= 8
    assert f"{8 + 2 * n} runs" in out
    head = "best settings (the [planner] of config/auv0.toml):"
    best = tomllib.loads(_printed_toml(out, head))["planner"]
    PlannerConfig.model_validate(best)
