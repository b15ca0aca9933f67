"""`auv up`: run the whole stack as one process per service, supervised.

Each service runs as ``python -m <module>`` with its own process; its output lines are
prefixed with the service name; a crashed service is restarted with capped exponential
backoff (reset once it has run a while); Ctrl-C (or SIGTERM) stops every child cleanly:
SIGTERM first, SIGKILL after a grace period. The launcher hands every child the same
configuration file plus environment overrides (``AUV_<SECTION>__<KEY>``) that wire them
together: the router endpoint, the serial link between the simulated robot and the bridge.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO


@dataclass(frozen=True, slots=True)
class ProcessSpec:
    """One supervised child: a name, the module it runs and its extra environment."""

    name: str
    module: str
    env: Mapping[str, str] = field(default_factory=dict)
    args: tuple[str, ...] = ()
    restart: bool = True


@dataclass(frozen=True, slots=True)
class Backoff:
    """Restart delays: ``min_s * 2**n`` capped at ``max_s``; reset after ``stable_s`` up."""

    min_s: float = 0.25
    max_s: float = 8.0
    stable_s: float = 20.0

    def delay(self, failures: int) -> float:
        """Delay before restart number ``failures`` (1-based)."""
        return float(min(self.max_s, self.min_s * 2 ** max(0, failures - 1)))


COLOURS = ("36", "33", "32", "35", "34", "31", "96", "93")


class Supervisor:
    """Starts, prefixes, restarts and stops the children of one stack."""

    def __init__(
        self,
        specs: Sequence[ProcessSpec],
        base_env: Mapping[str, str],
        backoff: Backoff = Backoff(),
        out: TextIO = sys.stdout,
        grace_s: float = 5.0,
    ) -> None:
        self.specs = list(specs)
        self.base_env = dict(base_env)
        self.backoff = backoff
        self.out = out
        self.grace_s = grace_s
        self.procs: dict[str, asyncio.subprocess.Process] = {}
        self.restarts: dict[str, int] = {s.name: 0 for s in specs}
        self._stopping = False
        self._width = max((len(s.name) for s in specs), default=4)
        self._colour = sys.stdout.isatty() and out is sys.stdout

    def _prefix(self, name: str, idx: int) -> str:
        tag = f"{name:<{self._width}} |"
        if self._colour:
            return f"\x1b[{COLOURS[idx % len(COLOURS)]}m{tag}\x1b[0m "
        return tag + " "

    def say(self, text: str) -> None:
        print(f"{'auv':<{self._width}} | {text}", file=self.out, flush=True)

    async def _pump(self, stream: asyncio.StreamReader, prefix: str) -> None:
        while True:
            line = await stream.readline()
            if not line:
                return
            self.out.write(prefix + line.decode(errors="replace").rstrip("\n") + "\n")
            self.out.flush()

    async def _start(self, spec: ProcessSpec) -> asyncio.subprocess.Process:
        env = {**self.base_env, **spec.env, "PYTHONUNBUFFERED": "1"}
        return await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            spec.module,
            *spec.args,
            env=env,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C in the terminal reaches only the launcher
        )

    async def _keep(self, spec: ProcessSpec, idx: int) -> None:
        failures = 0
        prefix = self._prefix(spec.name, idx)
        while not self._stopping:
            started = time.monotonic()
            proc = await self._start(spec)
            self.procs[spec.name] = proc
            assert proc.stdout is not None
            await self._pump(proc.stdout, prefix)
            rc = await proc.wait()
            if self._stopping:
                return
            up = time.monotonic() - started
            failures = 1 if up >= self.backoff.stable_s else failures + 1
            if not spec.restart:
                self.say(f"{spec.name} exited rc={rc}; not restarted")
                return
            delay = self.backoff.delay(failures)
            self.restarts[spec.name] += 1
            self.say(f"{spec.name} exited rc={rc} after {up:.1f} s; restart in {delay:.2f} s")
            await asyncio.sleep(delay)

    async def stop(self) -> None:
        """SIGTERM every child, wait up to the grace period, then SIGKILL."""
        self._stopping = True
        live = [p for p in self.procs.values() if p.returncode is None]
        for p in reversed(live):
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for p in live:
            try:
                await asyncio.wait_for(p.wait(), max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                await p.wait()

    async def run(self, ready_message: str = "") -> None:
        """Run until cancelled (Ctrl-C, SIGTERM); then stop every child."""
        try:
            async with asyncio.TaskGroup() as tg:
                for idx, spec in enumerate(self.specs):
                    tg.create_task(self._keep(spec, idx), name=f"keep-{spec.name}")
                    # Start the router first so clients find it at once.
                    if idx == 0:
                        await asyncio.sleep(0.3)
                if ready_message:
                    self.say(ready_message)
        finally:
            await asyncio.shield(self.stop())


def stack_specs(
    *,
    sim: bool,
    hil: bool,
    port: str | None,
    link: str,
    dashboard: bool,
    surface_pa: float = 101325.0,
) -> list[ProcessSpec]:
    """The processes of one stack, router first."""
    specs = [ProcessSpec("router", "services.router")]
    if sim:
        sim_env = {"AUV_SIM__DEVICE__PTY_LINK": link}
        # The simulated robot may start submerged: give sensing its exact surface
        # reading instead of averaging the first frames (sensors.py: raw = Pa).
        sensing_env = {"AUV_SENSING__SURFACE_READING": str(surface_pa)}
        if hil:
            sim_env["AUV_SIM__HIL"] = "true"
        specs.append(ProcessSpec("sim", "services.sim", env=sim_env))
        bridge_port = link
    else:
        if port is None:
            raise ValueError("a real robot needs --port (e.g. /dev/ttyUSB0)")
        bridge_port = port
        sensing_env = {}
    specs += [
        ProcessSpec("bridge", "services.bridge", env={"AUV_BRIDGE__PORT": bridge_port}),
        ProcessSpec("sensing", "services.sensing", env=sensing_env),
        ProcessSpec("planner", "services.planner"),
        ProcessSpec(
            "actuation",
            "services.actuation",
            env={"AUV_ACTUATION__ESTOP_STATE_FILE": str(Path(link).parent / "estop.json")},
        ),
    ]
    if dashboard:
        specs.append(ProcessSpec("dashboard", "dashboard"))
    return specs


def endpoint_env(zenoh_endpoint: str) -> dict[str, str]:
    """Overrides that point every child at the stack's router."""
    lst = json.dumps([zenoh_endpoint])
    return {"AUV_BUS__LISTEN": lst, "AUV_BUS__CONNECT": lst}


def child_env(config: str | None, extra: Mapping[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    if config is not None:
        env["AUV_CONFIG"] = os.path.abspath(config)
    env.update(extra)
    return env
