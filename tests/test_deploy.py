"""Static checks of deploy/: compose file, Dockerfile, systemd units, Zenoh router configs.

No Docker engine runs here: the compose file is read with PyYAML (merge keys and the
``${VAR:-default}`` defaults resolved as compose would), and checked with
``docker compose config`` only where that plugin exists. Units are parsed here and, where
systemd-analyze exists, verified by it. The Zenoh configs are loaded by zenoh itself, and
the access-control example is exercised on a live in-process router: over mutual TLS with
certificates made by openssl, and over user/password authentication.
"""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from services.common.keys import SERVICE_NAMES, Keys

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
UNITS = DEPLOY / "systemd"
ROUTER_JSON5 = DEPLOY / "zenoh" / "router.json5"
ACL_JSON5 = DEPLOY / "zenoh" / "router-tls-acl.json5"

SERVICE_UNITS = ("router", "bridge", "sensing", "planner", "actuation", "dashboard")
ROUTER_ENDPOINT = "tcp/router:7447"


# ---------------------------------------------------------------------------------------
# docker-compose.yml


_VAR = re.compile(r"\$\{(\w+)(?::?-([^}]*))?\}")


def _interpolate(node: Any) -> Any:
    """Replace ``${VAR:-default}`` by its default, as compose does with VAR unset."""
    if isinstance(node, str):
        return _VAR.sub(lambda m: m.group(2) or "", node)
    if isinstance(node, list):
        return [_interpolate(x) for x in node]
    if isinstance(node, dict):
        return {k: _interpolate(v) for k, v in node.items()}
    return node


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    doc = yaml.safe_load(COMPOSE.read_text())
    return dict(_interpolate(doc))


def _services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return dict(compose["services"])


def _module(svc: dict[str, Any]) -> str:
    cmd = svc["command"]
    assert cmd[:2] == ["python", "-m"], f"command {cmd} is not `python -m <module>`"
    return str(cmd[2])


def _env(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment", {})
    assert isinstance(env, dict), "environment must be a mapping (for the merge keys)"
    return {str(k): str(v) for k, v in env.items()}


def _endpoints(raw: str) -> list[str]:
    """AUV_BUS__CONNECT as services/config.py reads it: a TOML value, else a string."""
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return [value] if isinstance(value, str) else [str(v) for v in value]


def _in_profile(svc: dict[str, Any], profile: str) -> bool:
    profiles = svc.get("profiles")
    return profiles is None or profile in profiles


def _bridges(compose: dict[str, Any], profile: str) -> list[dict[str, Any]]:
    return [
        s
        for s in _services(compose).values()
        if _in_profile(s, profile) and _module(s) == "services.bridge"
    ]


def test_compose_has_every_service(compose: dict[str, Any]) -> None:
    modules = {_module(s) for s in _services(compose).values()}
    assert modules == {
        "services.router",
        "services.bridge",
        "services.sensing",
        "services.planner",
        "services.actuation",
        "services.sim",
        "dashboard",
    }


def test_every_service_runs_the_same_image(compose: dict[str, Any]) -> None:
    services = _services(compose)
    images = {s["image"] for s in services.values()}
    builds = {json.dumps(s["build"], sort_keys=True) for s in services.values()}
    assert len(images) == 1, images
    assert len(builds) == 1, builds
    build = services["router"]["build"]
    assert (COMPOSE.parent / build["context"]).resolve() == ROOT
    assert (ROOT / build["dockerfile"]).resolve() == DEPLOY / "Dockerfile"


def test_every_client_depends_on_a_healthy_router(compose: dict[str, Any]) -> None:
    services = _services(compose)
    router = services["router"]
    assert "depends_on" not in router
    assert router["healthcheck"]["test"][0] in ("CMD", "CMD-SHELL")
    assert "7447" in " ".join(router["healthcheck"]["test"])
    for name, svc in services.items():
        assert svc["restart"] == "unless-stopped", name
        assert svc["networks"] == ["auv"], name
        if name == "router":
            continue
        assert svc["depends_on"]["router"]["condition"] == "service_healthy", name


def test_every_client_connects_to_the_router(compose: dict[str, Any]) -> None:
    services = _services(compose)
    for name, svc in services.items():
        env = _env(svc)
        if name == "router":
            assert _endpoints(env["AUV_BUS__LISTEN"]) == ["tcp/0.0.0.0:7447"]
            assert "AUV_BUS__CONNECT" not in env
            continue
        assert env["AUV_BUS__MODE"] == "client", name
        assert _endpoints(env["AUV_BUS__CONNECT"]) == [ROUTER_ENDPOINT], name


def test_config_is_mounted_read_only(compose: dict[str, Any]) -> None:
    for name, svc in _services(compose).items():
        mounts = [v.split(":") for v in svc["volumes"]]
        config = [m for m in mounts if m[1] == "/etc/auv"]
        assert len(config) == 1, name
        src, _, mode = config[0]
        assert mode == "ro", name
        assert (COMPOSE.parent / src).resolve() == ROOT / "config", name
        assert _env(svc)["AUV_CONFIG"] == "/etc/auv/auv0.toml", name


def test_robot_profile_bridge_gets_the_serial_device(compose: dict[str, Any]) -> None:
    (bridge,) = _bridges(compose, "robot")
    port = _env(bridge)["AUV_BRIDGE__PORT"]
    assert port == "/dev/ttyUSB0"
    host, container = bridge["devices"][0].split(":")
    assert (host, container) == ("/dev/ttyUSB0", port)
    assert "dialout" in bridge["group_add"]
    assert not any(
        _in_profile(s, "robot") for s in _services(compose).values() if _module(s) == "services.sim"
    )


def test_sim_profile_bridge_dials_the_sim(compose: dict[str, Any]) -> None:
    services = _services(compose)
    (bridge,) = _bridges(compose, "sim")
    assert "devices" not in bridge
    sims = [(n, s) for n, s in services.items() if _module(s) == "services.sim"]
    assert len(sims) == 1
    sim_name, sim = sims[0]
    assert sim["profiles"] == ["sim"]
    sim_port = int(_env(sim)["AUV_SIM__DEVICE__TCP_PORT"])
    assert sim_port == 5760
    assert _env(bridge)["AUV_BRIDGE__PORT"] == f"socket://{sim_name}:{sim_port}"
    assert sim_name in bridge["depends_on"]


def test_dashboard_publishes_its_ports(compose: dict[str, Any]) -> None:
    dash = _services(compose)["dashboard"]
    published = {tuple(int(p) for p in spec.split(":")[-2:]) for spec in dash["ports"]}
    assert published == {(8000, 8000), (8080, 8080)}
    env = _env(dash)
    assert (int(env["AUV_DASHBOARD__PORT"]), int(env["AUV_DASHBOARD__VISER_PORT"])) == (
        8000,
        8080,
    )
    # /etc/auv is read-only: the generated token must land on the writable volume.
    token = Path(env["AUV_DASHBOARD__TOKEN_FILE"])
    assert any(token.is_relative_to(v.split(":")[1]) for v in dash["volumes"][1:])


def test_compose_uses_anchors_for_the_common_block() -> None:
    text = COMPOSE.read_text()
    assert re.search(r"^x-[\w-]+: &", text, re.M)
    assert text.count("<<: *client\n") >= 5


@pytest.mark.skipif(shutil.which("docker") is None, reason="no docker CLI")
def test_docker_compose_config_accepts_the_file() -> None:
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, check=False)
    if probe.returncode != 0:
        pytest.skip("docker CLI has no compose plugin here")
    for profile in ("sim", "robot"):
        out = subprocess.run(
            ["docker", "compose", "-f", str(COMPOSE), "--profile", profile, "config", "-q"],
            capture_output=True,
            text=True,
            check=False,
        )
        assert out.returncode == 0, out.stderr


# ---------------------------------------------------------------------------------------
# systemd units


@dataclass
class Unit:
    """A unit file as (section -> key -> every value, in order): keys may repeat."""

    name: str
    sections: dict[str, dict[str, list[str]]] = field(default_factory=dict)

    def get(self, section: str, key: str) -> list[str]:
        return self.sections.get(section, {}).get(key, [])

    def one(self, section: str, key: str) -> str:
        values = self.get(section, key)
        assert len(values) == 1, f"{self.name}: [{section}] {key} = {values}"
        return values[0]


def parse_unit(path: Path) -> Unit:
    """Parse systemd unit syntax (comments, sections, repeated keys); reject anything else."""
    unit = Unit(path.name)
    current: dict[str, list[str]] | None = None
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = unit.sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"{path.name}:{n}: {line!r}"
        key, value = (part.strip() for part in line.split("=", 1))
        current.setdefault(key, []).append(value)
    return unit


@pytest.fixture(scope="module")
def units() -> dict[str, Unit]:
    files = sorted([*UNITS.glob("*.service"), *UNITS.glob("*.target")])
    return {p.name: parse_unit(p) for p in files}


def _words(values: list[str]) -> set[str]:
    return {w for v in values for w in v.split()}


def test_the_unit_set(units: dict[str, Unit]) -> None:
    assert set(units) == {f"auv-{s}.service" for s in SERVICE_UNITS} | {"auv.target"}


@pytest.mark.parametrize("service", SERVICE_UNITS)
def test_service_unit(units: dict[str, Unit], service: str) -> None:
    u = units[f"auv-{service}.service"]
    assert u.one("Service", "Restart") == "on-failure"
    assert float(u.one("Service", "RestartSec")) > 0
    assert "-/etc/auv/env" in u.get("Service", "EnvironmentFile")
    assert "AUV_CONFIG=/etc/auv/auv0.toml" in u.get("Service", "Environment")
    assert u.one("Service", "User") == "auv"
    assert u.one("Service", "NoNewPrivileges") == "yes"
    assert u.one("Service", "ProtectSystem") == "strict"
    assert u.one("Unit", "PartOf") == "auv.target"
    assert u.one("Install", "WantedBy") == "auv.target"
    exe, *args = u.one("Service", "ExecStart").split()
    assert exe == "/opt/auv-stack/venv/bin/python"
    assert args[0] == "-m"
    if service == "router":
        assert not u.get("Unit", "Requires")
    else:
        assert "auv-router.service" in _words(u.get("Unit", "After"))
        assert "auv-router.service" in _words(u.get("Unit", "Requires"))


def test_bridge_unit_reaches_the_serial_port(units: dict[str, Unit]) -> None:
    u = units["auv-bridge.service"]
    assert u.one("Service", "SupplementaryGroups") == "dialout"
    assert not u.get("Service", "PrivateDevices")
    allowed = {v.split()[0] for v in u.get("Service", "DeviceAllow")}
    assert {"char-ttyUSB", "char-ttyACM"} <= allowed
    # The others have no device to open.
    for name, other in units.items():
        if name.endswith(".service") and name != "auv-bridge.service":
            assert other.one("Service", "PrivateDevices") == "yes", name


def test_only_the_dashboard_writes_to_etc_auv(units: dict[str, Unit]) -> None:
    for name, u in units.items():
        rw = u.get("Service", "ReadWritePaths")
        assert rw == (["/etc/auv"] if name == "auv-dashboard.service" else []), name


def test_target_pulls_in_every_service(units: dict[str, Unit]) -> None:
    target = units["auv.target"]
    assert _words(target.get("Unit", "Wants")) == {f"auv-{s}.service" for s in SERVICE_UNITS}
    assert target.one("Install", "WantedBy") == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify(tmp_path: Path) -> None:
    # verify insists that ExecStart's program exists: point it at this interpreter.
    for p in [*UNITS.glob("*.service"), *UNITS.glob("*.target")]:
        text = p.read_text().replace("/opt/auv-stack/venv/bin/python", sys.executable)
        (tmp_path / p.name).write_text(text)
    out = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            "--man=no",
            "--generators=no",
            *sorted(str(p) for p in tmp_path.iterdir()),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    # Unknown keys and bad values are only warnings: none is allowed.
    assert out.stderr.strip() == "", out.stderr


def test_install_script_enables_every_unit(units: dict[str, Unit]) -> None:
    script = (DEPLOY / "install.sh").read_text()
    subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], check=True)
    enable = re.search(r"systemctl enable ((?:\\\n|[^\n])+)", script)
    assert enable is not None
    assert set(enable.group(1).replace("\\\n", " ").split()) == set(units)
    assert "PREFIX=/opt/auv-stack" in script and "CONF=/etc/auv" in script
    assert '"$(id -u)" != 0' in script


# ---------------------------------------------------------------------------------------
# Every module named in compose and systemd exists, and every environment they set is a
# valid configuration (services/config.py rejects unknown keys).


def _deploy_modules() -> set[str]:
    mods = {_module(s) for s in yaml.safe_load(COMPOSE.read_text())["services"].values()}
    for p in UNITS.glob("*.service"):
        mods.add(parse_unit(p).one("Service", "ExecStart").split()[2])
    return mods


@pytest.mark.parametrize("module", sorted(_deploy_modules()))
def test_module_exists(module: str) -> None:
    path = ROOT.joinpath(*module.split(".")) / "__main__.py"
    assert path.is_file(), f"`python -m {module}` has no {path.relative_to(ROOT)} (yet)"


def _deploy_envs() -> list[tuple[str, dict[str, str]]]:
    out = []
    doc = _interpolate(yaml.safe_load(COMPOSE.read_text()))
    for name, svc in doc["services"].items():
        out.append((f"compose:{name}", _env(svc)))
    for p in sorted(UNITS.glob("*.service")):
        env = dict(v.split("=", 1) for v in parse_unit(p).get("Service", "Environment"))
        out.append((f"systemd:{p.stem}", env))
    return out


@pytest.mark.parametrize(("where", "env"), _deploy_envs(), ids=[w for w, _ in _deploy_envs()])
def test_environment_is_a_valid_configuration(where: str, env: dict[str, str]) -> None:
    from services.config import load_config  # the stack's loader, unknown keys are errors

    env = dict(env)
    # /etc/auv/auv0.toml is config/auv0.toml of this tree (compose mounts it there).
    assert env.pop("AUV_CONFIG") == "/etc/auv/auv0.toml"
    repo_config = ROOT / "config" / "auv0.toml"
    cfg = load_config(repo_config if repo_config.exists() else None, env=env)
    if "AUV_BUS__CONNECT" in env:
        assert cfg.bus.connect == [ROUTER_ENDPOINT]
        assert cfg.bus.mode == "client"


# ---------------------------------------------------------------------------------------
# Dockerfile and its build context


def test_dockerfile() -> None:
    text = (DEPLOY / "Dockerfile").read_text()
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim$", text, re.M)
    assert re.findall(r"^FROM (\S+)", text, re.M)[-1] == "${PYTHON_IMAGE}"
    assert "[dev]" not in text
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    assert re.search(rf"useradd[^\n]*--groups dialout[^\n]* {users[-1]}\b", text)


def test_dockerignore_admits_what_the_build_needs() -> None:
    lines = [
        ln.strip()
        for ln in (ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    ]
    assert lines[0] == "*"
    admitted = {ln[1:].rstrip("/") for ln in lines if ln.startswith("!")}
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = {"pyproject.toml", *pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    needed = {n.rstrip("*") for n in needed}
    if isinstance(pyproject["project"].get("readme"), str):
        needed.add(pyproject["project"]["readme"])
    assert needed <= admitted


# ---------------------------------------------------------------------------------------
# Zenoh router configurations


def _load_json5(path: Path) -> zenoh.Config:
    # Raises on a syntax error and on any key or value zenoh does not know.
    return zenoh.Config.from_json5(path.read_text())


def test_router_json5_loads() -> None:
    cfg = _load_json5(ROUTER_JSON5)
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_router_tls_acl_json5_loads() -> None:
    cfg = _load_json5(ACL_JSON5)
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert tls[key].startswith("/etc/auv/certs/"), key
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"


def test_unknown_json5_key_is_rejected() -> None:
    """The two tests above are only meaningful if zenoh rejects what it does not know."""
    text = ACL_JSON5.read_text().replace('default_permission: "deny"', 'default_permision: "deny"')
    with pytest.raises(zenoh.ZError, match="default_permision"):
        zenoh.Config.from_json5(text)


def _acl() -> dict[str, Any]:
    return dict(json.loads(_load_json5(ACL_JSON5).get_json("access_control")))


def publishers(acl: dict[str, Any], key: str) -> set[str]:
    """Subjects (by certificate CN) whose allow rules let the router accept a put on key."""
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    who: set[str] = set()
    for policy in acl["policies"]:
        for rid in policy["rules"]:
            rule = rules[rid]
            if rule["permission"] != "allow" or "put" not in rule["messages"]:
                continue
            if "ingress" not in (rule.get("flows") or ["ingress", "egress"]):
                continue
            if not any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in rule["key_exprs"]):
                continue
            for sid in policy["subjects"]:
                subject = subjects[sid]
                names = subject.get("cert_common_names") or subject.get("usernames")
                who |= set(names) if names is not None else {"*"}
    return who


def _all_keys(keys: Keys) -> dict[str, str]:
    out = {
        name: getattr(keys, name)
        for name in dir(type(keys))
        if isinstance(getattr(type(keys), name), property) and name not in ("prefix", "health_all")
    }
    out.update({f"health({s})": keys.health(s) for s in SERVICE_NAMES})
    return out


# Who may publish each key of services/common/keys.py, and nobody else.
OWNERS = {
    "sensors": {"bridge"},
    "bridge_status": {"bridge"},
    "motors_out": {"bridge"},
    "state": {"sensing"},
    "prediction": {"planner"},
    "planner_command": {"planner"},
    "mission": {"dashboard"},
    "actuation_command": {"actuation"},
    "teleop": {"dashboard"},
    "estop": {"actuation"},
    "estop_request": {"dashboard"},
    "sim_truth": {"sim"},
    **{f"health({s})": {s} for s in SERVICE_NAMES},
}


def test_acl_gives_every_key_exactly_its_owner() -> None:
    acl = _acl()
    keys = _all_keys(Keys("auv0"))
    assert set(keys) == set(OWNERS), "a key was added to keys.py: give it an owner here"
    for name, key in keys.items():
        assert publishers(acl, key) == OWNERS[name], f"{name} ({key})"
    # The protected keys stay protected under any robot id.
    assert publishers(acl, Keys("auv7").actuation_command) == {"actuation"}
    assert publishers(acl, "auv/auv0/unknown") == set()


def test_acl_cert_and_user_subjects_agree() -> None:
    acl = _acl()
    by_id = {s["id"]: s for s in acl["subjects"]}
    for policy in acl["policies"]:
        certs = [by_id[s].get("cert_common_names") for s in policy["subjects"]]
        users = [by_id[s].get("usernames") for s in policy["subjects"]]
        assert sorted(filter(None, certs)) == sorted(filter(None, users)), policy["id"]


# ---- live: a router with the example's access control, and clients of three services ----


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certs(d: Path, names: list[str]) -> None:
    """A throw-away CA and, per name, a key and certificate with that CN (SAN localhost)."""
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=auv-test-ca",
        cwd=d,
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
    )
    for cn in names:
        _openssl(
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            f"{cn}-key.pem",
            "-out",
            f"{cn}.csr",
            "-subj",
            f"/CN={cn}",
            cwd=d,
        )
        _openssl(
            "x509",
            "-req",
            "-in",
            f"{cn}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca-key.pem",
            "-CAcreateserial",
            "-out",
            f"{cn}.pem",
            "-days",
            "2",
            "-extfile",
            "ext.cnf",
            cwd=d,
        )


@dataclass
class Bus:
    """How to reach the test router, and how a client proves who it is."""

    method: str
    port: int
    dir: Path

    def router_config(self) -> zenoh.Config:
        text = ACL_JSON5.read_text()
        if self.method == "mtls":
            text = text.replace("/etc/auv/certs/", f"{self.dir}/").replace(
                "tls/0.0.0.0:7447", f"tls/127.0.0.1:{self.port}"
            )
            return zenoh.Config.from_json5(text)
        cfg = zenoh.Config.from_json5(text)  # the same ACL, over TCP + user/password
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.port}"]))
        cfg.insert_json5("transport/link/protocols", '["tcp"]')
        cfg.insert_json5("transport/link/tls", "{}")
        cfg.insert_json5(
            "transport/auth/usrpwd/dictionary_file", json.dumps(str(self.dir / "passwords"))
        )
        return cfg

    def client_config(self, name: str | None, password: str | None = None) -> zenoh.Config:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("scouting/multicast/enabled", "false")
        proto = "tls/localhost" if self.method == "mtls" else "tcp/127.0.0.1"
        cfg.insert_json5("connect/endpoints", json.dumps([f"{proto}:{self.port}"]))
        if self.method == "mtls":
            tls = {"root_ca_certificate": str(self.dir / "ca.pem"), "enable_mtls": True}
            if name is not None:
                tls["connect_certificate"] = str(self.dir / f"{name}.pem")
                tls["connect_private_key"] = str(self.dir / f"{name}-key.pem")
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
        elif name is not None:
            cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(name))
            cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password or f"pw-{name}"))
        return cfg


CLIENTS = ["actuation", "planner", "dashboard", "sensing"]


@pytest.fixture(params=["mtls", "usrpwd"])
def acl_bus(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Bus, dict]]:
    method = str(request.param)
    if method == "mtls":
        if shutil.which("openssl") is None:
            pytest.skip("openssl is needed to make the test certificates")
        make_certs(tmp_path, ["router", *CLIENTS])
    else:
        (tmp_path / "passwords").write_text("".join(f"{c}:pw-{c}\n" for c in CLIENTS))
    bus = Bus(method, _free_port(), tmp_path)
    sessions: list[zenoh.Session] = []
    try:
        sessions.append(zenoh.open(bus.router_config()))
        clients = {}
        for name in CLIENTS:
            clients[name] = zenoh.open(bus.client_config(name))
            sessions.append(clients[name])
        yield bus, clients
    finally:
        for s in reversed(sessions):
            s.close()


def _drain(sub: Any, until: set[bytes], settle_s: float = 0.5, limit_s: float = 10.0) -> set[bytes]:
    """Payloads received until every one of ``until`` arrived, then ``settle_s`` more."""
    got: set[bytes] = set()
    deadline = time.monotonic() + limit_s
    settle_at = None
    while time.monotonic() < (settle_at or deadline):
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.01)
        else:
            got.add(sample.payload.to_bytes())
        if settle_at is None and until <= got:
            settle_at = time.monotonic() + settle_s
    return got


def test_acl_lets_only_the_owner_publish(acl_bus: tuple[Bus, dict[str, zenoh.Session]]) -> None:
    _, c = acl_bus
    keys = Keys("auv0")
    # The observer publishes nothing: what it receives came through the router.
    watch_act = c["sensing"].declare_subscriber(keys.actuation_command)
    watch_teleop = c["sensing"].declare_subscriber(keys.teleop)
    watch_plan = c["sensing"].declare_subscriber(keys.planner_command)
    try:
        time.sleep(0.3)  # let the router learn the subscriptions
        c["actuation"].put(keys.actuation_command, b"actuation->command")
        c["dashboard"].put(keys.actuation_command, b"dashboard->command")
        c["dashboard"].put(keys.teleop, b"dashboard->teleop")
        c["planner"].put(keys.teleop, b"planner->teleop")
        c["planner"].put(keys.planner_command, b"planner->planner")
        c["planner"].put(keys.actuation_command, b"planner->command")
        assert _drain(watch_act, {b"actuation->command"}) == {b"actuation->command"}
        assert _drain(watch_teleop, {b"dashboard->teleop"}) == {b"dashboard->teleop"}
        assert _drain(watch_plan, {b"planner->planner"}) == {b"planner->planner"}
    finally:
        for sub in (watch_act, watch_teleop, watch_plan):
            sub.undeclare()


def test_acl_health_tokens_cannot_be_forged(
    acl_bus: tuple[Bus, dict[str, zenoh.Session]],
) -> None:
    _, c = acl_bus
    keys = Keys("auv0")
    own = c["actuation"].liveliness().declare_token(keys.health("actuation"))
    forged = c["planner"].liveliness().declare_token(keys.health("bridge"))
    try:
        time.sleep(0.3)
        seen = {
            str(r.ok.key_expr)
            for r in c["dashboard"].liveliness().get(keys.health_all)
            if r.ok is not None
        }
        assert seen == {keys.health("actuation")}
    finally:
        own.undeclare()
        forged.undeclare()


@pytest.mark.parametrize("who", [None, "wrong-password"])
def test_acl_router_refuses_unauthenticated_clients(
    acl_bus: tuple[Bus, dict[str, zenoh.Session]], who: str | None
) -> None:
    bus, _ = acl_bus
    if who is None:
        cfg = bus.client_config(None)
    elif bus.method == "usrpwd":
        cfg = bus.client_config("actuation", password="not-it")
    else:
        pytest.skip("a certificate has no password")
    cfg.insert_json5("scouting/timeout", "1000")
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()
