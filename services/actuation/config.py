"""Typed settings of the actuation service: limits, staleness, teleop, motor signs.

Per-motor values are keyed by ``thrust``, ``steer``, ``ballast``. Speeds are rad/s of
the motor shaft, depths m (positive down), times s (host monotonic clock).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator

from services.actuation.motor_model import MOTORS
from services.common.settings import Section


def _check_motor_keys(name: str, v: Mapping[str, object]) -> None:
    missing = [k for k in MOTORS if k not in v]
    extra = [k for k in v if k not in MOTORS]
    if missing or extra:
        raise ValueError(
            f"{name} must have exactly the keys {list(MOTORS)}; "
            f"missing {missing}, unknown {extra} (got {dict(v)!r})"
        )


class ActuationConfig(Section):
    """Safety limits and arbitration settings (SPEC section 7)."""

    max_depth_m: float = 2.0
    """At or below this depth the ballast is made to rise (the limit holds in every mode)."""
    depth_limit_rise_rad_s: float = Field(default=10.0, gt=0.0)
    """Ballast speed (rad/s, positive = push water out = rise) at least commanded at or
    below max depth."""
    min_depth_m: float = 0.0
    """Above (shallower than) this depth the ballast may not rise further."""
    max_speed_rad_s: dict[str, float] = Field(
        default_factory=lambda: {"thrust": 30.0, "steer": 30.0, "ballast": 30.0}
    )
    """|speed| limit of each motor, rad/s; commands are clipped to it in every mode."""
    sensing_stale_s: float = Field(default=0.25, gt=0.0)
    """Autonomy is replaced by neutral when no estimated state arrived for this long."""
    planner_stale_s: float = Field(default=0.25, gt=0.0)
    """Autonomy is replaced by neutral when no planner command arrived for this long."""
    teleop_ttl_s: float = Field(default=0.5, gt=0.0)
    """Lifetime of a teleop command that does not state its own."""
    teleop_max_ttl_s: float = Field(default=2.0, gt=0.0)
    """Upper bound on any teleop command's lifetime (a client cannot ask for more)."""
    on_teleop_lapse: Literal["auto", "stop"] = "auto"
    """When a teleop lease lapses without release: hand back to autonomy ("auto") or hold
    neutral until the lease is released or renewed ("stop")."""
    motor_signs: dict[str, int] = Field(
        default_factory=lambda: {"thrust": 1, "steer": 1, "ballast": 1}
    )
    """Hardware direction of each motor: +1 if a positive PWM word spins it the way the
    command convention means (forward thrust, right steer, rise ballast), else -1."""
    calibration_file: Path | None = None
    """Motor calibration (TOML, version 1); None: the uncalibrated default models."""
    estop_state_file: Path | None = None
    """Where the latched e-stop is kept so that a restarted actuation stays stopped; None:
    in memory only. `auv up` puts it in the stack's run folder."""
    estop_republish_s: float = Field(default=0.2, gt=0.0)
    """Period at which the latched e-stop state is re-published."""

    @field_validator("max_speed_rad_s")
    @classmethod
    def _speeds(cls, v: dict[str, float]) -> dict[str, float]:
        _check_motor_keys("max_speed_rad_s", v)
        for k, x in v.items():
            if not (x > 0.0):
                raise ValueError(f"max_speed_rad_s.{k} must be > 0 rad/s, got {x!r}")
        return v

    @field_validator("motor_signs")
    @classmethod
    def _signs(cls, v: dict[str, int]) -> dict[str, int]:
        _check_motor_keys("motor_signs", v)
        for k, x in v.items():
            if x not in (1, -1):
                raise ValueError(f"motor_signs.{k} must be +1 or -1, got {x!r}")
        return v

    @model_validator(mode="after")
    def _depths(self) -> ActuationConfig:
        if not self.min_depth_m < self.max_depth_m:
            raise ValueError(
                f"min_depth_m ({self.min_depth_m!r}) must be below max_depth_m "
                f"({self.max_depth_m!r})"
            )
        if self.teleop_ttl_s > self.teleop_max_ttl_s:
            raise ValueError(
                f"teleop_ttl_s ({self.teleop_ttl_s!r}) exceeds teleop_max_ttl_s "
                f"({self.teleop_max_ttl_s!r})"
            )
        return self
