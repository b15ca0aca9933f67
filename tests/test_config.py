"""The robot configuration: defaults, validation errors that name key and value, overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.common.settings import ConfigError
from services.config import RobotConfig, env_overrides, load_config

ROOT = Path(__file__).resolve().parents[1]


def test_empty_file_is_the_spec_defaults(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text("")
    cfg = load_config(f, env={})
    assert cfg == RobotConfig()
    assert cfg.robot.id == "auv0" and cfg.keys.prefix == "auv/auv0"
    assert cfg.planner.chain.lam == {s: 1.0 for s in "FBLRDU"}
    assert cfg.planner.fuzzy.method == "inverse"
    assert cfg.sensing.rho_kg_m3 == 997.0
    assert cfg.bus.connect == ["tcp/127.0.0.1:7447"] and not cfg.bus.multicast_scouting


def test_shipped_robot_file_is_valid() -> None:
    cfg = load_config(ROOT / "config" / "auv0.toml", env={})
    assert cfg.robot.id == "auv0"


def test_unknown_key_is_named(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text("[planner.chain]\nlambda = 2.0\n")
    with pytest.raises(ConfigError, match=r"unknown key 'planner\.chain\.lambda'"):
        load_config(f, env={})


def test_bad_value_names_key_and_value(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text('[planner.fuzzy]\nmethod = "mean"\n')
    with pytest.raises(ConfigError) as exc:
        load_config(f, env={})
    assert "planner.fuzzy.method" in str(exc.value) and "'mean'" in str(exc.value)


def test_bad_robot_id_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text('[robot]\nid = "a/b"\n')
    with pytest.raises(ConfigError, match=r"robot\.id"):
        load_config(f, env={})


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    f = tmp_path / "r.toml"
    f.write_text("[planner\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f, env={})
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml", env={})


def test_environment_overrides(tmp_path: Path) -> None:
    env = {
        "AUV_BRIDGE__PORT": "/dev/ttyACM0",
        "AUV_BUS__CONNECT": '["tcp/router:7447"]',
        "AUV_PLANNER__CHAIN__T": "0.5",
        "AUV_SIM__DEVICE__RESET_ON_OPEN": "false",
        "HOME": "/root",
    }
    assert env_overrides(env)["planner"] == {"chain": {"t": 0.5}}
    f = tmp_path / "r.toml"
    f.write_text('[bridge]\nport = "/dev/ttyUSB0"\n')
    cfg = load_config(f, env=env)
    assert cfg.planner.chain.T == 0.5
    assert cfg.bridge.port == "/dev/ttyACM0"
    assert cfg.bus.connect == ["tcp/router:7447"]
    assert cfg.sim.device.reset_on_open is False


def test_environment_override_with_bad_key_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'bridge\.prot'"):
        load_config(None, env={"AUV_BRIDGE__PROT": "x", "AUV_CONFIG": "/dev/null"})


def test_relative_files_resolve_next_to_the_config(tmp_path: Path) -> None:
    (tmp_path / "rules.toml").write_text("")
    f = tmp_path / "r.toml"
    f.write_text('[planner.fuzzy]\nrules = "rules.toml"\n[sim]\nworld = "w.toml"\n')
    cfg = load_config(f, env={})
    assert cfg.planner.fuzzy.rules == tmp_path / "rules.toml"
    assert cfg.sim.world == tmp_path / "w.toml"
