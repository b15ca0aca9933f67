"""Starting a dashboard process from outside: the environment it needs, and waiting for it.

Used by the dashboard's own tests and meant for the end-to-end tests of the full stack:
``python -m dashboard`` with :func:`dashboard_env` (router endpoint, ports, token, robot
id, as ``AUV_<SECTION>__<KEY>`` overrides), then :func:`wait_ready` until the API answers
(bus open, viser up). Nothing here touches a running dashboard's internals.
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
from collections.abc import Mapping


def dashboard_env(
    endpoint: str,
    *,
    port: int,
    viser_port: int,
    token: str,
    robot: str = "auv0",
    open_read: bool = True,
    config: str = "/dev/null",
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """Environment overrides for ``python -m dashboard`` on loopback.

    ``endpoint`` is the Zenoh router's (``tcp/127.0.0.1:7447``); ``config`` the robot
    TOML (``/dev/null`` = built-in defaults); ``extra`` more ``AUV_*`` overrides.
    """
    ep = json.dumps([endpoint])
    env = {
        "AUV_CONFIG": config,
        "AUV_BUS__CONNECT": ep,
        "AUV_BUS__LISTEN": ep,
        "AUV_ROBOT__ID": robot,
        "AUV_DASHBOARD__HOST": "127.0.0.1",
        "AUV_DASHBOARD__PORT": str(port),
        "AUV_DASHBOARD__VISER_PORT": str(viser_port),
        "AUV_DASHBOARD__TOKEN": token,
        "AUV_DASHBOARD__OPEN_READ": "true" if open_read else "false",
    }
    env.update(extra or {})
    return env


class NotReadyError(TimeoutError):
    """The dashboard did not answer in time."""


def wait_ready(base_url: str, timeout_s: float = 20.0, alive: object = None) -> None:
    """Poll ``GET /api/info`` until it answers 200 (the lifespan has finished opening).

    ``alive`` may be a ``subprocess.Popen``: if it exits first, fail at once.
    """
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        poll = getattr(alive, "poll", None)
        if poll is not None and poll() is not None:
            raise NotReadyError(f"dashboard exited with code {poll()} before it was ready")
        try:
            with urllib.request.urlopen(base_url + "/api/info", timeout=1.0) as r:
                if r.status == 200:
                    return
        except (OSError, urllib.error.URLError) as exc:
            last = exc
        time.sleep(0.1)
    raise NotReadyError(f"dashboard at {base_url} not ready after {timeout_s} s: {last}")
