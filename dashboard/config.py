"""Typed settings of the dashboard service."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator

from services.common.settings import Section


class DashboardConfig(Section):
    """Where the dashboard listens and how its control endpoints are secured."""

    host: str = "0.0.0.0"
    """Bind address of the page/API and of viser (the robot's WiFi interface)."""
    port: int = Field(default=8000, ge=1, le=65535)
    viser_port: int = Field(default=8080, ge=1, le=65535)
    token: str | None = Field(default=None, min_length=16)
    """Bearer token of the control endpoints; generated on first start when unset."""
    token_file: Path = Path(".auv/dashboard-token")
    """Where a generated token is stored (relative: next to the configuration)."""
    open_read: bool = True
    """Read-only endpoints need no token."""
    rate_hz: float = Field(default=20.0, gt=0, le=60)
    """Refresh rate of the page and the 3D view."""
    teleop_max_rad_s: float = Field(default=30.0, gt=0, le=1000)
    """Largest |speed| a teleop request may ask of any motor, rad/s of the shaft (the
    fuzzy controller's output range by default; actuation applies its own limits on top)."""
    teleop_ttl_max_ms: int = Field(default=2000, ge=50, le=10000)
    """Longest lease a teleop request may ask for, ms."""
    history_s: float = Field(default=30.0, gt=0, le=600)
    """Span of the motor-speed plots, s."""
    trail_points: int = Field(default=600, ge=2, le=100000)
    """Points kept in the 3D trail of the recent path."""
    sonar_half_angle_rad: float = Field(default=0.26, gt=0, lt=1.5)
    """Half-angle of the drawn sonar cones (about 15 degrees)."""

    @model_validator(mode="after")
    def _ports_differ(self) -> DashboardConfig:
        if self.port == self.viser_port:
            raise ValueError(
                f"dashboard.port and dashboard.viser_port must differ (both {self.port})"
            )
        return self
