"""The robot's configuration: one TOML file per robot, validated on load.

Each service owns its section's model (``services/<name>/config.py``); this module only
composes them and loads the file. Every default is the SPEC's, so an empty file is a
valid configuration. Errors name the key and the bad value.

Environment overrides: ``AUV_<SECTION>__<KEY>=value`` (nested keys joined by ``__``), the
value parsed as a TOML value when it is one (``1.5``, ``true``, ``["a","b"]``) and taken
as a string otherwise, e.g. ``AUV_BUS__CONNECT='["tcp/router:7447"]'`` or
``AUV_BRIDGE__PORT=/dev/ttyUSB0``. The file comes from ``--config``, ``$AUV_CONFIG`` or
``config/auv0.toml`` (in that order); a missing default file means built-in defaults.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationError

from dashboard.config import DashboardConfig
from services.actuation.config import ActuationConfig
from services.bridge.config import BridgeConfig
from services.common.bus import BusConfig
from services.common.keys import ROBOT_ID_RE, Keys
from services.common.settings import ConfigError, Section
from services.planner.config import PlannerConfig
from services.sensing.config import SensingConfig
from services.sim.config import SimConfig

DEFAULT_PATH = Path("config/auv0.toml")
ENV_PREFIX = "AUV_"


class RobotSection(Section):
    """Identity of the robot."""

    id: str = Field(default="auv0", pattern=ROBOT_ID_RE.pattern)
    """Robot id: every key expression lives under ``auv/<id>/``."""


class LoggingSection(Section):
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"


class RobotConfig(Section):
    """The whole configuration of one robot."""

    robot: RobotSection = RobotSection()
    logging: LoggingSection = LoggingSection()
    bus: BusConfig = BusConfig()
    bridge: BridgeConfig = BridgeConfig()
    sensing: SensingConfig = SensingConfig()
    planner: PlannerConfig = PlannerConfig()
    actuation: ActuationConfig = ActuationConfig()
    sim: SimConfig = SimConfig()
    dashboard: DashboardConfig = DashboardConfig()

    @property
    def keys(self) -> Keys:
        return Keys(self.robot.id)


def _parse_env_value(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def env_overrides(env: Mapping[str, str]) -> dict[str, Any]:
    """Nested dict of the ``AUV_<SECTION>__<KEY>`` overrides found in ``env``."""
    out: dict[str, Any] = {}
    for name, raw in env.items():
        if not name.startswith(ENV_PREFIX) or "__" not in name or name == "AUV_CONFIG":
            continue
        path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__")]
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = _parse_env_value(raw)
    return out


def _canonical(over: Mapping[str, Any], model: type[BaseModel]) -> dict[str, Any]:
    """Map the lower-cased names of environment overrides onto the model's field names
    (``AUV_PLANNER__CHAIN__T`` sets ``planner.chain.T``); unknown names are kept as they
    are so validation names them."""
    fields = {name.lower(): (name, f) for name, f in model.model_fields.items()}
    out: dict[str, Any] = {}
    for key, value in over.items():
        name, info = fields.get(key.lower(), (key, None))
        sub = info.annotation if info is not None else None
        if isinstance(value, Mapping) and isinstance(sub, type) and issubclass(sub, BaseModel):
            value = _canonical(value, sub)
        out[name] = value
    return out


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value
    return base


def _resolve_paths(data: dict[str, Any], root: Path) -> None:
    """Relative file names in the file are relative to the file's own folder."""
    for section, key in (
        ("planner.fuzzy", "rules"),
        ("actuation", "calibration_file"),
        ("sim", "world"),
        ("dashboard", "token_file"),
    ):
        node: Any = data
        for part in section.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and isinstance(node.get(key), str):
            p = Path(node[key])
            if not p.is_absolute():
                node[key] = str(root / p)


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line per problem: the dotted key, what is wrong, the bad value."""
    lines = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            lines.append(f"{source}: unknown key {key!r}")
        else:
            lines.append(f"{source}: {key}: {err['msg']} (got {err.get('input')!r})")
    return "\n".join(lines)


def config_from_dict(data: Mapping[str, Any], source: str = "<config>") -> RobotConfig:
    """Validate a configuration mapping."""
    try:
        return RobotConfig.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def load_config(
    path: Path | str | None = None, env: Mapping[str, str] | None = None
) -> RobotConfig:
    """Load and validate a robot configuration, applying environment overrides."""
    env = os.environ if env is None else env
    explicit = path is not None or "AUV_CONFIG" in env
    file = Path(path) if path is not None else Path(env.get("AUV_CONFIG", DEFAULT_PATH))
    data: dict[str, Any] = {}
    if file.exists():
        try:
            data = tomllib.loads(file.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{file}: not valid TOML: {exc}") from None
        _resolve_paths(data, file.parent)
    elif explicit:
        raise ConfigError(f"configuration file {file} does not exist")
    _merge(data, _canonical(env_overrides(env), RobotConfig))
    return config_from_dict(data, str(file))
