"""The ``auv`` command: run the stack, calibrate the motors, evaluate the planner."""

from __future__ import annotations

import argparse
import asyncio
import shutil
import socket
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from services.common.settings import ConfigError


def _browser_host(bind: str) -> str:
    """The name a browser on the robot's WiFi can use for a server bound to ``bind``."""
    return socket.gethostname() if bind in ("0.0.0.0", "::") else bind


def cmd_up(args: argparse.Namespace) -> int:
    """Start router, (simulated robot,) bridge, sensing, planner, actuation, dashboard."""
    from services.common.runtime import run_cancellable
    from services.config import load_config
    from services.launcher import Supervisor, child_env, endpoint_env, stack_specs

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"auv up: configuration error:\n{exc}", file=sys.stderr)
        return 2
    if not args.sim and not args.port:
        print(
            "auv up: give --sim (simulated robot) or --port /dev/ttyUSB0 (real Arduino)",
            file=sys.stderr,
        )
        return 2
    if args.hil and not args.sim:
        print("auv up: --hil runs the firmware in simavr: it needs --sim", file=sys.stderr)
        return 2
    run_dir = Path(tempfile.mkdtemp(prefix=f"auv-{cfg.robot.id}-"))
    link = str(run_dir / "ttySIM")
    endpoint = args.zenoh or cfg.bus.listen[0]
    extra = endpoint_env(endpoint)
    dash_port = args.dashboard_port or cfg.dashboard.port
    viser_port = args.viser_port or cfg.dashboard.viser_port
    extra["AUV_DASHBOARD__PORT"] = str(dash_port)
    extra["AUV_DASHBOARD__VISER_PORT"] = str(viser_port)
    if args.world:
        extra["AUV_SIM__WORLD"] = str(Path(args.world).resolve())
    dashboard = not args.no_dashboard
    lines = [f"zenoh router {endpoint}  robot {cfg.robot.id}"]
    if dashboard:
        try:
            from dashboard.auth import ensure_token

            token, created = ensure_token(cfg)
        except ImportError:  # the dashboard is an optional part of the tree
            dashboard, token, created = False, "", False
        if dashboard:
            host = _browser_host(cfg.dashboard.host)
            lines.append(
                f"dashboard http://{host}:{dash_port}/  (3D view: http://{host}:{viser_port}/)"
            )
            if created:
                lines.append(f"control token (new, stored in {cfg.dashboard.token_file}): {token}")
    specs = stack_specs(
        sim=args.sim,
        hil=args.hil,
        port=args.port,
        link=link,
        dashboard=dashboard,
        surface_pa=cfg.sim.plant.atmospheric_pressure_pa,
    )
    sup = Supervisor(specs, child_env(str(args.config) if args.config else None, extra))
    try:
        # SIGINT and SIGTERM both cancel the supervisor, which stops every child.
        ready = "\n".join(["stack up:", *lines, "Ctrl-C stops everything."])
        asyncio.run(run_cancellable(sup.run(ready)))
    except KeyboardInterrupt:
        pass
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Measure each motor's PWM-to-speed curve and write the calibration (SPEC 3)."""
    from services.actuation.calibrate import run_cli

    return run_cli(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="auv", description=__doc__)
    sub = parser.add_subparsers(dest="cmd", required=True)

    up = sub.add_parser("up", help="run the whole stack (simulated robot with --sim)")
    up.add_argument("--config", type=Path, default=None, help="robot configuration TOML")
    up.add_argument("--sim", action="store_true", help="against the simulated robot")
    up.add_argument("--hil", action="store_true", help="with the real firmware in simavr")
    up.add_argument("--port", default=None, help="serial port of the real Arduino")
    up.add_argument("--world", default=None, help="world file for the simulated robot")
    up.add_argument("--zenoh", default=None, help="router endpoint (tcp/127.0.0.1:7447)")
    up.add_argument("--dashboard-port", type=int, default=None)
    up.add_argument("--viser-port", type=int, default=None)
    up.add_argument("--no-dashboard", action="store_true")
    up.set_defaults(func=cmd_up)

    cal = sub.add_parser("calibrate", help="calibrate the motors (PWM sweep, cubic fit)")
    cal.add_argument("--config", type=Path, default=None, help="robot configuration TOML")
    cal.add_argument("--port", default=None, help="serial port or URL (default: bridge.port)")
    cal.add_argument("--sim", action="store_true", help="against the simulated robot")
    cal.add_argument("--levels", type=int, default=None, help="PWM levels per direction")
    cal.add_argument("--settle", type=float, default=None, help="hold before measuring, s")
    cal.add_argument("--measure", type=float, default=None, help="measuring window, s")
    cal.add_argument("--motor", choices=["thrust", "steer", "ballast", "all"], default="all")
    cal.add_argument("--method", choices=["magnitude", "signed"], default="magnitude")
    cal.add_argument("--out", type=Path, default=None, help="calibration file to write")
    cal.add_argument("--dry-run", action="store_true", help="print the plan, move nothing")
    cal.set_defaults(func=cmd_calibrate)
    from services.sim.evaluate import add_eval_parser

    add_eval_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``auv`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
