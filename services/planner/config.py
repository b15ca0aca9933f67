"""Typed settings of the planner: the chain, the mission layer and the fuzzy controller.

Units: metres, seconds, 1/m for lambda, Hz for the control rate. Every default is the
SPEC's where the SPEC gives one; the others are chosen and explained in docs/planner.md.
:meth:`PlannerConfig.source_exact` gives the settings that reproduce the source's chain
exactly (one step per call, no return to mission, no escape).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from services.common.messages import SONARS, Mode, Task
from services.common.settings import Section

__all__ = [
    "ChainSection",
    "DepthHoldSection",
    "FuzzySection",
    "MissionSection",
    "PlannerConfig",
    "SonarLetter",
]

SonarLetter = Literal["F", "B", "L", "R", "D", "U"]


def _default_lam() -> dict[SonarLetter, float]:
    return {"F": 1.0, "B": 1.0, "L": 1.0, "R": 1.0, "D": 1.0, "U": 1.0}


class ChainSection(Section):
    """Settings of the hidden Markov chain (SPEC 4; services.planner.hmc)."""

    lam: dict[SonarLetter, float] = Field(default_factory=_default_lam)
    """lambda_k (1/m) of e_k = lambda_k exp(-lambda_k s_k) by sonar letter; 1.0 each by
    default (SPEC: probability 1 at zero range). One number sets all six; letters left out
    of a table get 1.0."""
    max_range: float = Field(default=5.0, gt=0.0, allow_inf_nan=False)
    """Ranges at or beyond this (m) are "no echo" (SPEC 2)."""
    min_range: float = Field(default=0.05, ge=0.0, allow_inf_nan=False)
    """Ranges below this (m) are "no echo" (SPEC 2)."""
    beta: float = Field(default=0.05, ge=0.0, le=1.0)
    """Share of the nominal task blended into q per time constant T (per step when
    rate_independent is false). 0 is the source's chain (no return to mission). 0.05 puts
    the distance at which an obstacle starts to outweigh the mission near
    ln(lambda / beta) / lambda = 3.0 m (docs/planner.md)."""
    T: float = Field(default=1.0, gt=0.0, allow_inf_nan=False)
    """Time constant (s) of the rate-independent step P_dt = I + (P - I) dt / T; one step
    of dt = T is one step of the source's chain."""
    rate_independent: bool = True
    """True: step with the cycle's dt (P_dt). False: one source step per cycle, as the
    source did once per ~3 s loop; its dynamics then depend on the loop rate."""

    @field_validator("lam", mode="before")
    @classmethod
    def _lam_table(cls, value: object) -> object:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return dict.fromkeys(SONARS, float(value))
        if isinstance(value, dict):
            return {**_default_lam(), **value}
        return value

    @field_validator("lam")
    @classmethod
    def _lam_positive(cls, value: dict[SonarLetter, float]) -> dict[SonarLetter, float]:
        for k, v in value.items():
            if not (0.0 < v < math.inf):
                raise ValueError(f"lam.{k}={v!r}: lambda must be positive and finite (1/m)")
        return value

    @model_validator(mode="after")
    def _ranges_ordered(self) -> ChainSection:
        if not self.min_range < self.max_range:
            raise ValueError(
                f"min_range={self.min_range!r} must be below max_range={self.max_range!r} (m)"
            )
        return self


class MissionSection(Section):
    """Settings of the mission layer (services.planner.mission): nominal task and escape."""

    nominal: Task = "F"
    """The mission's nominal task, blended in by the chain's beta; settable at run time."""
    mode: Mode = "auto"
    """Start mode: "auto" (chain, return and escape), "manual" (the chain runs for display,
    no escape; an operator drives), "hold" (q is stop)."""
    escape: bool = True
    """Turn toward the freer side while the way of the nominal task stays blocked."""
    escape_front_m: float = Field(default=2.0, gt=0.0, allow_inf_nan=False)
    """The front (back, for nominal B) counts as blocked below this range (m). Keep it
    beyond the distance at which the chain alone makes "backward" most likely (about
    1.5 m at 0.25 m/s with beta = 0.05), or the robot backs off before it escapes."""
    escape_clear_m: float = Field(default=0.3, ge=0.0, allow_inf_nan=False)
    """Distance hysteresis (m): blocked way counts as clear again only at or beyond
    escape_front_m + escape_clear_m (escape_vertical_m + escape_clear_m vertically)."""
    escape_hold_s: float = Field(default=0.3, ge=0.0, allow_inf_nan=False)
    """The way must stay blocked this long (s) before escape starts (ignores one-off echoes)."""
    escape_release_s: float = Field(default=1.0, ge=0.0, allow_inf_nan=False)
    """The way must stay clear this long (s) before the mission's nominal task returns."""
    escape_side_margin_m: float = Field(default=0.3, ge=0.0, allow_inf_nan=False)
    """Side hysteresis (m): the escape side changes only when the other side is freer by
    more than this; within it the side of the previous escape is kept."""
    escape_side_blocked_m: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    """Mid-escape side change (m): the chosen side is re-picked when its range falls under
    this; None = ``escape_front_m`` (a side as close as a blocked front)."""
    escape_stuck_s: float = Field(default=20.0, gt=0.0, allow_inf_nan=False)
    """An escape latched this long (s) counts as boxed in: for this long again after
    that (extended while it lasts), the front is blocked only under
    ``escape_front_stuck_m``, so the robot may approach a gap the normal distance keeps it
    from."""
    escape_front_stuck_m: float | None = Field(default=None, gt=0.0, allow_inf_nan=False)
    """The blocked distance (m) while boxed in; None = off (always ``escape_front_m``)."""
    escape_beta: float = Field(default=0.5, ge=0.0, le=1.0)
    """Blend weight per time constant T used while escaping (instead of the chain's beta),
    so the turn wins over the chain's absorbing "backward" state in about a second."""
    return_beta: float = Field(default=0.5, ge=0.0, le=1.0)
    """Blend weight per time constant T toward the mission's nominal task after an escape,
    a change of nominal task or a return to mode "auto", until that task is most likely
    again (q_nominal >= 0.5); then the chain's beta applies. Without it the turn of an
    escape would go on for ~10 s after the way cleared."""
    return_until_q: float = Field(default=0.5, gt=0.0, lt=1.0)
    """The return phase ends when the mission's task has this probability. At 0.5 the
    escape's turn is still the second most likely task, and the fuzzy rule "forward, left
    (right) next" keeps steering that way until the chain's small beta has drained it
    (~10 s): a slow curve toward what the front sonar never saw. Higher ends that sooner."""
    escape_vertical: bool = True
    """Also escape vertically: with nominal D or U and that way blocked, turn toward the
    freer horizontal side; with any other nominal, a close bottom or surface makes the
    nominal task U or D (toward the freer vertical side)."""
    escape_vertical_m: float = Field(default=0.3, gt=0.0, allow_inf_nan=False)
    """The bottom (down sonar) or the surface (up sonar) is close below this range (m)."""
    escape_back_m: float = Field(default=0.0, ge=0.0, allow_inf_nan=False)
    """While a front (back) escape runs and the way is closer than this (m), the escape's
    task is to back off (B; F for nominal B) instead of turning, until the way is at
    escape_back_m + escape_clear_m; then the turn resumes. It backs off only while the
    sonar behind (B; F for nominal B) reads at least this too: with something that close
    behind, it turns in place instead. 0 = never back off (a turn with the nose that close
    can sweep the hull into what the sonar sees)."""
    echo_hold_s: float = Field(default=0.0, ge=0.0, allow_inf_nan=False)
    """Lost-echo hold (s): a sonar reporting no echo within this time of its last echo
    reports that echo instead (to the chain and the escape rules). The sonars lose ~2 % of
    echoes at random; a lost echo read as "free" flips an escape's side or releases it.
    0 = off (every reading as it comes, the source's behaviour)."""


class FuzzySection(Section):
    """Settings of the fuzzy motion controller (services.planner.fuzzy, SPEC 5)."""

    method: Literal["inverse", "centroid"] = "inverse"
    """Defuzzification: the source's inverse method, or the standard Mamdani centroid."""
    rules: Path | None = None
    """A rule-base file; None = the built-in default (the source's 21 rules)."""


class DepthHoldSection(Section):
    """Settings of the depth hold (services.planner.depth): the ballast loop on the pressure
    depth that keeps the captured depth while no vertical task runs. Off by default (the
    SPEC's rule base alone); on in config/auv0.toml (docs/evaluation.md)."""

    enabled: bool = False
    """Hold the depth while no vertical task runs (the ballast speed adds to the rules')."""
    k_p_rad_per_m: float = Field(default=950.0, gt=0.0, allow_inf_nan=False)
    """k_p: screw angle (water in) per metre of depth error (rad/m); 950 rad is 3 cm of
    piston on the simulated hull (lead 0.2 mm per turn)."""
    k_d_rad_s_per_m: float = Field(default=4700.0, ge=0.0, allow_inf_nan=False)
    """k_d: screw angle per m/s of depth rate (rad s/m): the damping."""
    k_i_rad_per_m_s: float = Field(default=50.0, ge=0.0, allow_inf_nan=False)
    """k_i: integral gain (rad per m s): trims out the buoyancy the capture did not know."""
    i_max_rad: float = Field(default=1500.0, ge=0.0, allow_inf_nan=False)
    """Bound of the integral term (rad)."""
    k_pos_per_s: float = Field(default=2.0, gt=0.0, allow_inf_nan=False)
    """k_pos: ballast shaft speed per radian of screw-angle error (1/s)."""
    max_ballast_rad_s: float = Field(default=30.0, gt=0.0, allow_inf_nan=False)
    """omega_max: the largest ballast speed the hold commands (rad/s)."""
    rate_filter_s: float = Field(default=1.0, gt=0.0, allow_inf_nan=False)
    """tau: time constant of the fading-memory filter on the depth (s)."""


class PlannerConfig(Section):
    """All settings of the planner service."""

    chain: ChainSection = Field(default_factory=lambda: ChainSection())
    mission: MissionSection = Field(default_factory=lambda: MissionSection())
    fuzzy: FuzzySection = Field(default_factory=lambda: FuzzySection())
    depth_hold: DepthHoldSection = Field(default_factory=lambda: DepthHoldSection())
    rate_hz: float = Field(default=50.0, gt=0.0, allow_inf_nan=False)
    """Control rate (Hz): one chain step and one fuzzy evaluation per cycle."""

    @model_validator(mode="after")
    def _escape_can_clear(self) -> PlannerConfig:
        m, c = self.mission, self.chain
        for key, dist in (
            ("mission.escape_front_m", m.escape_front_m),
            ("mission.escape_vertical_m", m.escape_vertical_m),
            ("mission.escape_back_m", m.escape_back_m),
        ):
            if dist + m.escape_clear_m >= c.max_range:
                raise ValueError(
                    f"{key}={dist!r} + mission.escape_clear_m={m.escape_clear_m!r} must be "
                    f"below chain.max_range={c.max_range!r} (m), or the way never clears"
                )
        return self

    @classmethod
    def source_exact(cls) -> PlannerConfig:
        """Settings that reproduce the source's chain exactly: one step per call (no dt),
        beta = return_beta = 0 (no return to mission), escape off; the SPEC's lambda and
        ranges."""
        return cls(
            chain=ChainSection(beta=0.0, rate_independent=False),
            mission=MissionSection(escape=False, escape_vertical=False, return_beta=0.0),
        )
