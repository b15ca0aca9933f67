"""Baseline controllers for the evaluation harness, with the planner's interface.

Each is a :class:`services.sim.batch.Controller`: one ``EstimatedState`` in, one
``PlannerCommand`` (motor shaft speeds, rad/s; negative steer turns left, negative
ballast sinks) and one ``Prediction`` out, so the batch loop, the arbitration and the
metrics treat them exactly like the planner.

- :func:`source_chain`: the source's chain exactly as published (SPEC 4): one source step
  per cycle, no return to mission, no escape (:meth:`PlannerConfig.source_exact`), with
  the default fuzzy controller, through the planner service's own ``plan``.
- :class:`ReactiveController`: a plain reactive rule, no memory beyond a side latch:
  drive forward; when the front is near turn toward the freer side (larger of L and R,
  no echo = free), when it is very near back off while turning; vertically, rise when
  the bottom (down sonar) is near and sink when the surface (up sonar) is near, and hold
  the ballast otherwise. Its "task" (for the time-in-state metric) is the action it takes.
"""

from __future__ import annotations

from typing import cast

from pydantic import Field

from services.common.messages import STATES, EstimatedState, PlannerCommand, Prediction, Task
from services.common.settings import Section
from services.planner.config import PlannerConfig
from services.sim.batch import PlannerController

__all__ = ["ReactiveConfig", "ReactiveController", "source_chain"]


def source_chain(name: str = "source") -> PlannerController:
    """The source's chain exactly (SPEC 4: one step per cycle, no return, no escape) with
    the default fuzzy controller, as a controller."""
    return PlannerController(PlannerConfig.source_exact(), name)


class ReactiveConfig(Section):
    """Thresholds (m) and speeds (rad/s of the motor shaft) of the reactive baseline."""

    front_near_m: float = Field(default=1.5, gt=0.0)
    """Front range under this: turn toward the freer side."""
    front_very_near_m: float = Field(default=0.6, gt=0.0)
    """Front range under this: back off (reverse thrust) while turning."""
    vertical_near_m: float = Field(default=0.4, gt=0.0)
    """Down (up) range under this: rise (sink)."""
    cruise_rad_s: float = Field(default=30.0, ge=0.0)
    """Thrust when the way is free."""
    turn_thrust_rad_s: float = Field(default=5.0)
    """Thrust while turning away from a near front."""
    back_rad_s: float = Field(default=-20.0, le=0.0)
    """Thrust while backing off."""
    steer_rad_s: float = Field(default=20.0, ge=0.0)
    """|steer| while turning."""
    ballast_rad_s: float = Field(default=30.0, ge=0.0)
    """|ballast| while rising or sinking."""
    max_range_m: float = Field(default=5.0, gt=0.0)
    """No echo counts as this range (free)."""


class ReactiveController:
    """The plain reactive baseline (module docstring); ``cfg`` sets its thresholds."""

    def __init__(self, cfg: ReactiveConfig | None = None, name: str = "reactive") -> None:
        self.name = name
        self.cfg = ReactiveConfig() if cfg is None else cfg
        self._side = ""

    def _r(self, st: EstimatedState, k: int) -> float:
        s = st.ranges_m[k]
        return self.cfg.max_range_m if s is None else s

    def __call__(self, st: EstimatedState) -> tuple[PlannerCommand, Prediction]:
        """One reactive decision from the six ranges (F, B, L, R, D, U)."""
        c = self.cfg
        front, left, right = self._r(st, 0), self._r(st, 2), self._r(st, 3)
        down, up = self._r(st, 4), self._r(st, 5)
        thrust, steer, ballast = c.cruise_rad_s, 0.0, 0.0
        task = "F"
        if front < c.front_near_m:
            if not self._side:  # keep the side for the whole turn (no dithering)
                self._side = "L" if left >= right else "R"
            steer = -c.steer_rad_s if self._side == "L" else c.steer_rad_s
            if front < c.front_very_near_m:
                thrust, task = c.back_rad_s, "B"
            else:
                thrust, task = c.turn_thrust_rad_s, self._side
        else:
            self._side = ""
        if down < c.vertical_near_m and down <= up:
            ballast = c.ballast_rad_s
            task = "U" if task == "F" else task
        elif up < c.vertical_near_m:
            ballast = -c.ballast_rad_s
            task = "D" if task == "F" else task
        q = [0.0] * 7
        q[STATES.index(task)] = 1.0
        trace = {"seq": st.seq, "t_ms": st.t_ms, "rx_ns": st.rx_ns}
        cmd = PlannerCommand(**trace, thrust=thrust, steer=steer, ballast=ballast, mode="auto")
        t = cast(Task, task)
        pred = Prediction(
            **trace,
            q=q,
            most=t,
            second="S" if task != "S" else "F",
            nominal="F",
            mode="auto",
            escape="" if task == "F" else "reactive",
        )
        return cmd, pred
