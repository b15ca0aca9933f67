"""Typed configuration of the bridge: the serial link to the Arduino (docs/protocol.md).

Times in seconds. ``port`` is anything pyserial's ``serial_for_url`` opens: a device path
(``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``/dev/serial/by-id/...``, a simulated robot's
``/dev/pts/N``) or a URL (``socket://127.0.0.1:7000`` for a simulated robot over TCP).
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator, model_validator

from services.common.settings import Section

Seconds = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class BridgeConfig(Section):
    """The serial link: port, speed, timeouts, reconnect backoff and report periods."""

    port: str = "/dev/ttyUSB0"
    """pyserial URL or device path of the Arduino."""
    baudrate: int = Field(default=115200, gt=0)
    """Line speed (baud, 8N1); ignored by ``socket://`` and pseudo-terminals."""
    hello_timeout_s: Seconds = 5.0
    """How long to wait for HELLO after opening the port (s); a real Uno resets on open and
    runs its bootloader for 1-2 s first."""
    heartbeat_period_s: Seconds = 0.1
    """HEARTBEAT period while no MOTORS flow (s); must stay below the device's
    host-silence watchdog (HELLO ``watchdog_ms``, 300 ms by default)."""
    reconnect_min_s: Seconds = 0.1
    """First delay before reopening a lost port (s); doubles on each failed attempt."""
    reconnect_max_s: Seconds = 2.0
    """Cap of the reconnect delay (s)."""
    status_period_s: Seconds = 1.0
    """Period of the bridge's own status report on the bus (s)."""
    silence_timeout_s: Seconds = 1.0
    """No valid frame for this long on an open port (50 SENSORS periods) counts as a lost
    link: the port is closed and reopened (s)."""

    @field_validator("port")
    @classmethod
    def _port_is_path_or_url(cls, value: str) -> str:
        if not (value.startswith("/") or "://" in value):
            raise ValueError(
                f"port = {value!r} is neither a device path (/dev/...) nor a pyserial URL "
                "(socket://host:port)"
            )
        return value

    @model_validator(mode="after")
    def _backoff_ordered(self) -> BridgeConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s = {self.reconnect_min_s} exceeds "
                f"reconnect_max_s = {self.reconnect_max_s}"
            )
        return self
