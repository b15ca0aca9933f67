"""Headless batch simulator: the robot's whole control path against the plant, no I/O.

One course is one call of :func:`run_course`. Per sensor period (20 ms by default) it runs
exactly the code the services run, imported, not reimplemented:

    plant state --SensorModel.frame--> bridge codec's ``Sensors``
      --bridge.service.sensor_message--> bus ``SensorFrame``
      --StateEstimator.update--> ``EstimatedState``
      --controller (the planner service's ``plan``)--> ``PlannerCommand``
      --actuation.arbitration.arbitrate (limits, motor model)--> PWM words
      --SimulatedArduino.motor_cmd (the simulated device's PWM -> speed)--> plant.

Between two frames the plant (services/sim/physics.py) steps at the device's physics rate
(200 Hz by default). What is left out is only what moves bytes and time: no serial link,
no bus, no wall clock; the command computed from a frame acts from that frame's time on
(zero transport latency; the real stack adds ~1-2 ms, under one physics step). The run is
as fast as the CPU allows; :attr:`RunResult.speedup` is simulated over wall-clock time.

Frames and units: world frame x, y horizontal, z up, metres, origin at the water surface
(depth = -z); yaw in rad; times in s of simulated time.

Pure apart from :func:`time.perf_counter`, read only to report the speed-up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from services.actuation.arbitration import SpeedRequest, arbitrate
from services.actuation.motor_model import MotorModel, default_models, load_calibration
from services.bridge.service import sensor_message
from services.common.messages import STATES, EstimatedState, PlannerCommand, Prediction
from services.config import RobotConfig
from services.planner.config import PlannerConfig
from services.planner.fuzzy import FuzzyController
from services.planner.mission import Mission
from services.planner.service import plan
from services.sensing.estimator import StateEstimator
from services.sim.device import SimulatedArduino
from services.sim.physics import State, rotation
from services.sim.sensors import SensorModel
from services.sim.world import ConeTarget, World

__all__ = [
    "Controller",
    "ControllerFactory",
    "LazyRanges",
    "PlannerController",
    "RunResult",
    "run_course",
]

SURFACE = "surface"
"""Name of the contact recorded when the hull breaches the surface from below."""


CLEARANCE_EXACT_M = 0.3
"""Below this gap (m) the clearance is evaluated exactly at every frame."""
MAX_CLOSING_M_S = 1.0
"""Bound on how fast the hull can close on a surface (m/s; the top surge speed is ~0.3 m/s):
farther than CLEARANCE_EXACT_M, the clearance is re-evaluated only as often as needed for
the gap not to fall below CLEARANCE_EXACT_M unseen (frames in between repeat the value)."""


class Controller(Protocol):
    """What drives the robot in a batch run: the planner service's interface, one
    estimated state in, one motor-speed command (rad/s) and one prediction out."""

    name: str

    def __call__(self, st: EstimatedState) -> tuple[PlannerCommand, Prediction]: ...


ControllerFactory = Callable[[], Controller]
"""Builds a fresh controller (its own state) for one course."""


class PlannerController:
    """The planner service's cycle, :func:`services.planner.service.plan`, on a fresh
    :class:`Mission` and :class:`FuzzyController` built from ``cfg`` (as the service does)."""

    def __init__(self, cfg: PlannerConfig, name: str = "planner") -> None:
        self.name = name
        self.mission = Mission.from_config(cfg)
        self.fuzzy = FuzzyController.from_config(cfg.fuzzy)

    def __call__(self, st: EstimatedState) -> tuple[PlannerCommand, Prediction]:
        """One planner cycle (SPEC 4 and 5) for one estimated state."""
        return plan(self.mission, self.fuzzy, st)


@dataclass(slots=True)
class RunResult:
    """One controller's run on one course, sampled at the sensor rate.

    Arrays have one entry per sensor frame: ``t`` (s), true hull-centre position ``x``,
    ``y``, ``z`` (m, world frame, z up), ``yaw`` (rad), ``clearance`` (m, gap between the
    hull and the nearest wall, bottom, obstacle or, once submerged, the surface; negative
    = overlap), ``depth_est`` (m, the estimator's pressure depth), ``task`` (index into
    STATES of the controller's most likely task), ``nominal`` (index of its effective
    nominal task) and ``escape`` (True while the controller overrides the mission).
    ``contacts`` lists (t, surface name) of every physics step with a hull contact; the
    surface counts once the hull has been fully submerged (:data:`SURFACE`).
    """

    course: str
    controller: str
    duration_s: float
    t: NDArray[np.float64]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    z: NDArray[np.float64]
    yaw: NDArray[np.float64]
    clearance: NDArray[np.float64]
    depth_est: NDArray[np.float64]
    task: NDArray[np.int8]
    nominal: NDArray[np.int8]
    escape: NDArray[np.bool_]
    contacts: list[tuple[float, str]] = field(default_factory=list)
    wall_s: float = 0.0
    """Wall-clock time of the run (s)."""
    pool: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Pool length, width, depth (m), for drawing."""
    final_state: State | None = None
    """The plant state at the end of the run (for checks that a change of the simulator's
    code leaves what it computes unchanged)."""

    @property
    def speedup(self) -> float:
        """Simulated time over wall-clock time (dimensionless)."""
        return self.duration_s / self.wall_s if self.wall_s > 0.0 else math.inf


def _models(cfg: RobotConfig) -> dict[str, MotorModel]:
    path = cfg.actuation.calibration_file
    return dict(load_calibration(path)) if path is not None else dict(default_models())


_TASK_INDEX = {s: i for i, s in enumerate(STATES)}


class LazyRanges:
    """The true sonar ranges of one plant state, computed per sonar on first use.

    ``SensorModel.advance_sonars`` reads only the sonars that fire before the frame time
    (3-6 of the 6 per 20 ms frame), so the cone casts of the others are skipped. Each
    value is the same computation as :meth:`SensorModel.true_ranges` (the sonar's axis in
    the world, its mounting point, ``World.cone_cast`` with the model's own rays and the
    frame's :meth:`SensorModel.beam_obstacles`); the tests check that both agree exactly.
    """

    __slots__ = ("_beams", "_m", "_rot", "_s", "_vals")

    def __init__(self, model: SensorModel, s: State) -> None:
        self._m = model
        self._s = s
        self._rot = rotation(s.roll, s.pitch, s.yaw)
        self._beams: list[list[ConeTarget]] | None = None
        self._vals: list[float | None] = [None] * 6

    def __len__(self) -> int:
        return 6

    def __getitem__(self, k: int) -> float:
        v = self._vals[k]
        if v is None:
            v = self._vals[k] = self._compute(k)
        return v

    def _compute(self, k: int) -> float:
        beams = self._beams
        if beams is None:
            beams = self._beams = self._m.beam_obstacles(self._s, self._rot)
        return self._m.true_range(self._s, k, self._rot, beams[k] if beams is not None else None)


def run_course(
    world: World,
    controller: Controller,
    cfg: RobotConfig | None = None,
    *,
    duration_s: float = 120.0,
    seed: int = 0,
    stop_on_contact: bool = False,
) -> RunResult:
    """Run ``controller`` on ``world`` for ``duration_s`` simulated seconds and record it.

    The robot starts at the world's start pose at rest, trimmed neutrally buoyant there
    (Plant.initial_state), its pressure sensor calibrated against a surface reading
    (p_atm, as taken in air before launch). ``cfg`` gives the sensing, actuation and
    simulator settings (the planner's come with the controller); ``seed`` seeds the sensor
    noise. With ``stop_on_contact`` the run ends at the frame of the first contact
    (``duration_s`` is then the time simulated).
    """
    cfg = RobotConfig() if cfg is None else cfg
    sim = cfg.sim.model_copy(update={"seed": seed})
    dev = SimulatedArduino(sim, world)
    plant, sm, rng = dev.plant, dev.sensor_model, dev.rng
    state = dev.state
    sonar = dev.sonar
    est = StateEstimator(cfg.sensing)
    est.calibrate_surface(plant.cfg.atmospheric_pressure_pa)
    act, models = cfg.actuation, _models(cfg)
    d = sim.device
    dt_us = max(1, round(1e6 / d.physics_rate_hz))
    dt = dt_us / 1e6
    period_us = d.sensor_period_ms * 1000
    steps_per_frame = max(1, round(period_us / dt_us))
    frames = int(duration_s * 1e6 // period_us)
    hull_r = plant.cfg.hull_radius_m
    hull_hl = plant.cfg.hull_half_length_m

    # per-frame records in plain lists (appending a float is cheaper than storing it into
    # a numpy array element by element); turned into arrays once at the end
    t_l: list[float] = []
    x_l: list[float] = []
    y_l: list[float] = []
    z_l: list[float] = []
    yaw_l: list[float] = []
    clr_l: list[float] = []
    dep_l: list[float] = []
    task_l: list[int] = []
    nom_l: list[int] = []
    esc_l: list[bool] = []
    contacts: list[tuple[float, str]] = []

    def top(s_z: float, pitch: float) -> float:
        """Height of the hull's highest point (m, world z): the end sphere raised by the
        pitch (body x has world z component -sin(pitch))."""
        return s_z + hull_r + abs(math.sin(pitch)) * hull_hl

    skip, last_gap, period_s = 0, math.inf, period_us / 1e6
    submerged = top(state.z, state.pitch) < 0.0
    cmd = (0.0, 0.0, 0.0)
    seq = 0
    step, sin = plant.step, math.sin
    advance, sensor_frame, estimate = sm.advance_sonars, sm.frame, est.update
    task_index = _TASK_INDEX
    wall0 = time.perf_counter()
    for n in range(frames):
        # physics up to this frame's time under the command in force
        for _ in range(steps_per_frame):
            state = step(state, cmd, dt)
            if state.contact:
                contacts.extend((state.t, c) for c in state.contact)
            if state.z + hull_r + abs(sin(state.pitch)) * hull_hl < 0.0:  # top() < 0
                submerged = True
            elif submerged:
                contacts.append((state.t, SURFACE))
        t = (n + 1) * period_us / 1e6
        sonar = advance(sonar, t, LazyRanges(sm, state), rng)
        frame = sensor_frame(state, sonar, seq, t, dev.flags, rng)
        seq = (seq + 1) & 0xFFFF
        st = estimate(sensor_message(frame, 0))
        pcmd, pred = controller(st)
        res = arbitrate(
            act,
            models,
            now_s=t,
            mode=pcmd.mode,
            planner=SpeedRequest(pcmd.thrust, pcmd.steer, pcmd.ballast, t),
            sensing_s=t,
            depth_m=st.depth_m,
        )
        dev.pwm = res.pwm
        cmd = dev.motor_cmd
        if skip > 0:
            skip -= 1
            gap = last_gap
        else:
            gap, _ = plant.hull_clearance(state)
            if submerged:
                gap = min(gap, -top(state.z, state.pitch))
            last_gap = gap
            # nothing closes in faster than max_closing_m_s: far from everything the next
            # exact evaluation can wait; near anything it runs every frame
            skip = max(0, int((gap - CLEARANCE_EXACT_M) / (MAX_CLOSING_M_S * period_s)))
        t_l.append(t)
        x_l.append(state.x)
        y_l.append(state.y)
        z_l.append(state.z)
        yaw_l.append(state.yaw)
        clr_l.append(gap)
        dep_l.append(st.depth_m)
        task_l.append(task_index[pred.most])
        nom_l.append(task_index[pred.nominal])
        esc_l.append(bool(pred.escape))
        if stop_on_contact and contacts:
            break
    wall = time.perf_counter() - wall0
    m = len(t_l)
    p = world.spec.pool
    return RunResult(
        course=world.source,
        controller=controller.name,
        duration_s=duration_s if not stop_on_contact else m * period_us / 1e6,
        t=np.array(t_l, dtype=np.float64),
        x=np.array(x_l, dtype=np.float64),
        y=np.array(y_l, dtype=np.float64),
        z=np.array(z_l, dtype=np.float64),
        yaw=np.array(yaw_l, dtype=np.float64),
        clearance=np.array(clr_l, dtype=np.float64),
        depth_est=np.array(dep_l, dtype=np.float64),
        task=np.array(task_l, dtype=np.int8),
        nominal=np.array(nom_l, dtype=np.int8),
        escape=np.array(esc_l, dtype=bool),
        contacts=contacts,
        wall_s=wall,
        pool=(p.length, p.width, p.depth),
        final_state=state,
    )
