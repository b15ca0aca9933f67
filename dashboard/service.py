"""The dashboard's async shell: one process serving the page, the API and the 3D view.

``run(cfg)`` binds the HTTP socket itself first (a busy ``dashboard.port`` fails at once,
naming the port), then serves the FastAPI app with uvicorn inside this asyncio loop. The
app's lifespan opens the Zenoh bus and the viser server (pinned to
``dashboard.viser_port``: viser would silently move to the next free port, so a moved
port is an error) and closes both in its ``finally``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import uvicorn

from dashboard.app import create_app
from dashboard.auth import ensure_token
from dashboard.scene import Scene3D, open_viser

if TYPE_CHECKING:
    from services.config import RobotConfig

log = logging.getLogger("dashboard")


class _Server(uvicorn.Server):
    """uvicorn without its own signal handlers: ``main_entry`` owns SIGINT/SIGTERM and
    cancels :func:`run`, which then asks uvicorn for its orderly shutdown."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


class DashboardStartError(RuntimeError):
    """The app's startup (bus, viser) failed."""


class PortBusyError(RuntimeError):
    """The page/API port is already taken."""


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; :class:`PortBusyError` names a busy port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY only on accepted sockets whose
    # proto says TCP; without it every keep-alive response waited ~40 ms (Nagle against
    # the client's delayed ACK).
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise PortBusyError(
            f"dashboard.port {port} on {host} cannot be bound ({exc.strerror}); "
            "free it or set AUV_DASHBOARD__PORT"
        ) from exc
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def load_world_spec(path: Path) -> object | None:
    """The simulation world to draw (``services.sim.world``), or None if there is none."""
    try:
        from services.sim.world import load_world
    except ImportError:
        return None
    try:
        return load_world(path).spec
    except Exception as exc:  # a bad world file must not stop the dashboard
        log.warning("world_not_drawn path=%s error=%s", path, exc)
        return None


async def run(cfg: RobotConfig) -> None:
    """Serve the dashboard until cancelled (SIGINT/SIGTERM through ``main_entry``)."""
    dash = cfg.dashboard
    token, created = ensure_token(cfg)
    if created:
        log.info("token_created file=%s", dash.token_file)
    sock = bind_socket(dash.host, dash.port)

    def world_loader(name: str) -> object | None:
        # SimTruth names the world file the simulator runs; else the configured one.
        path = Path(name) if name and Path(name).is_file() else None
        if path is None:
            configured = getattr(getattr(cfg, "sim", None), "world", None)
            path = Path(configured) if configured is not None else None
        return load_world_spec(path) if path is not None else None

    def open_scene() -> Scene3D:
        server = open_viser(dash.host, dash.viser_port)
        try:
            scene = Scene3D(
                server,
                sonar_mount_m=cfg.sensing.sonar_mount_m,
                min_range_m=cfg.sensing.min_range_m,
                max_range_m=cfg.sensing.max_range_m,
                half_angle_rad=dash.sonar_half_angle_rad,
                world_loader=world_loader,
            )
        except BaseException:
            server.stop()
            raise
        return scene

    app = create_app(cfg, token, open_scene=open_scene)
    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        lifespan="on",
        ws_ping_interval=5.0,
        ws_ping_timeout=10.0,
        timeout_graceful_shutdown=3,
    )
    server = _Server(config)
    serve = asyncio.create_task(server.serve(sockets=[sock]), name="uvicorn")
    try:
        await asyncio.shield(serve)
        if not server.started:  # uvicorn logs a failed startup and returns quietly
            raise DashboardStartError(
                "dashboard did not start (lifespan startup failed, see the error above)"
            )
    except asyncio.CancelledError:
        # main_entry cancels us on SIGINT/SIGTERM: let uvicorn finish its orderly shutdown
        # (connections, then the lifespan's finally: viser and bus closed).
        server.should_exit = True
        await asyncio.shield(serve)
        raise
    finally:
        sock.close()
