"""Shared test fixtures: free loopback ports, supervised child processes, a Zenoh router.

Every process a test starts goes through :class:`Procs`, which kills the whole process
group at teardown; a test that leaves a child behind fails.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Iterator, Mapping
from pathlib import Path
from typing import TypeVar

import pytest

from services.common.bus import Bus

ROOT = Path(__file__).resolve().parents[1]

M = TypeVar("M")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 0.2):
            return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


async def wait_health(bus: Bus, names: set[str], within_s: float) -> None:
    """Wait until every service in ``names`` holds its liveliness token."""
    alive: set[str] = set()
    bus.watch_health(lambda n, up: alive.add(n) if up else alive.discard(n))
    deadline = time.monotonic() + within_s
    while not names <= alive:
        assert time.monotonic() < deadline, f"not alive after {within_s} s: {names - alive}"
        await asyncio.sleep(0.05)


async def until(
    sub_get: Callable[[], Awaitable[M]],
    pred: Callable[[M], bool],
    within_s: float,
    what: str = "condition not met",
) -> M:
    """The first message from ``sub_get`` that satisfies ``pred`` within ``within_s`` s."""
    deadline = time.monotonic() + within_s
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"{what} in {within_s} s"
        msg = await asyncio.wait_for(sub_get(), left)
        if pred(msg):
            return msg


def bus_env(endpoint: str) -> dict[str, str]:
    lst = json.dumps([endpoint])
    return {"AUV_BUS__LISTEN": lst, "AUV_BUS__CONNECT": lst}


class Procs:
    """Start children in their own process groups and always kill them at the end."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.children: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(
        self, name: str, args: list[str], env: Mapping[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed with the child
        proc = subprocess.Popen(
            args,
            env=full_env,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )
        log.close()
        self.children.append((name, proc))
        return proc

    def python(
        self, name: str, module: str, *args: str, env: Mapping[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        return self.start(name, [sys.executable, "-m", module, *args], env)

    def log(self, name: str) -> str:
        p = self.tmp / f"{name}.log"
        return p.read_text(errors="replace") if p.exists() else ""

    def stop(
        self, proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 10.0
    ) -> int:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            return proc.wait(5)

    def close(self) -> None:
        for _, proc in reversed(self.children):
            if proc.poll() is None:
                self.stop(proc)
            # Whatever the group still holds (grandchildren) dies too.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def router(procs: Procs) -> Iterator[str]:
    """A real Zenoh router process on a free loopback port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.python("router", "services.router", env={**bus_env(endpoint), "AUV_CONFIG": "/dev/null"})
    wait_port(port)
    yield endpoint
