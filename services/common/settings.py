"""Base of every typed configuration section.

Configuration is data: pydantic models that forbid unknown keys, so a misspelt key is an
error naming the key, and a bad value is an error naming the key and the value.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the key and the value."""


class Section(BaseModel):
    """A frozen configuration section that rejects unknown keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
