"""The whole simulated stack as real processes: `auv up --sim` on a free loopback port.

One stack serves the tests of this module in order: faults are injected by killing its
children (the launcher restarts them), and the last test stops the launcher with SIGINT
and checks that nothing is left behind.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from services.common.bus import CONTROL, Bus, BusConfig
from services.common.keys import Keys
from services.common.messages import (
    ActuationCommand,
    BridgeStatus,
    EstimatedState,
    EstopRequest,
    Prediction,
    SensorFrame,
    SimTruth,
)
from services.sim.world import load_world
from tests.conftest import ROOT, Procs, free_port, until, wait_health, wait_port

pytestmark = pytest.mark.slow

ROBOT = "stk"


@dataclass
class Stack:
    launcher: subprocess.Popen[bytes]
    endpoint: str
    procs: Procs
    keys: Keys

    def children(self) -> dict[str, int]:
        """Live children of the launcher by service name (from /proc)."""
        out: dict[str, int] = {}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                stat = (d / "stat").read_text()
                ppid = int(stat.rsplit(")", 1)[1].split()[1])
                if ppid != self.launcher.pid:
                    continue
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except (OSError, ValueError, IndexError):
                continue
            if b"-m" in argv:
                module = argv[argv.index(b"-m") + 1].decode()
                out[module.removeprefix("services.")] = int(d.name)
        return out

    def kill(self, name: str) -> float:
        pid = self.children()[name]
        os.kill(pid, signal.SIGKILL)
        return time.monotonic()

    def bus(self) -> Bus:
        return Bus(BusConfig(connect=[self.endpoint], open_timeout_s=10), self.keys, "dashboard")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    procs = Procs(tmp_path_factory.mktemp("stack"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # The robot's own default configuration, as `auv up --sim` runs it.
    env = {"AUV_CONFIG": str(ROOT / "config" / "auv0.toml"), "AUV_ROBOT__ID": ROBOT}
    launcher = procs.start(
        "launcher",
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--sim",
            "--no-dashboard",
            "--zenoh",
            endpoint,
        ],
        env,
    )
    try:
        wait_port(port, 20)
        yield Stack(launcher, endpoint, procs, Keys(ROBOT))
    finally:
        procs.close()


def test_avoids_the_wall_and_resumes_its_mission(stack: Stack) -> None:
    """The default world has a wall across the lane ahead of the start. Driving forward at
    it, the robot must turn away without touching anything, then take up its nominal task
    ("forward") again and keep going."""
    world = load_world(ROOT / "services" / "sim" / "worlds" / "pool.toml")
    wall = next(b for b in world.spec.box if b.name == "wall")
    wall_face = wall.center[0] - wall.size[0] / 2

    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            truth = bus.subscribe(k.sim_truth, SimTruth, maxsize=8192)
            preds = bus.subscribe(k.prediction, Prediction, maxsize=8192)
            escape_at = resumed_at = None
            closest = math.inf
            path, last = 0.0, None
            t0 = time.monotonic()
            while time.monotonic() - t0 < 60 and resumed_at is None:
                t = await asyncio.wait_for(truth.get(), 5)
                assert not t.contact, f"hull contact at {t.position_m} (t={t.t_s:.1f} s)"
                if abs(t.position_m[1]) < wall.size[1] / 2:
                    closest = min(closest, wall_face - t.position_m[0])
                if last is not None:
                    path += math.dist(last, t.position_m)
                last = t.position_m
                while (p := preds.poll()) is not None:
                    if escape_at is None and p.escape == "front_blocked":
                        escape_at = time.monotonic()
                        print(f"escape toward {p.nominal} at {t.position_m}")
                    elif escape_at is not None and p.escape == "" and p.most == "F":
                        resumed_at = time.monotonic()
            assert escape_at is not None, "the wall never triggered an avoidance manoeuvre"
            assert resumed_at is not None, "the robot never took up 'forward' again"
            print(
                f"resumed {resumed_at - escape_at:.1f} s after the escape; closest approach "
                f"to the wall {closest:.2f} m; path {path:.1f} m"
            )
            assert closest > 0.3  # hull radius 0.1 m + sonar mount: it kept its distance
            # ... and it keeps going afterwards.
            p0 = last
            await asyncio.sleep(5.0)
            while (t := truth.poll()) is not None:
                assert not t.contact, f"hull contact at {t.position_m}"
                last = t.position_m
            assert p0 is not None and last is not None and math.dist(p0, last) > 0.2

    asyncio.run(main())


def test_stack_comes_up_and_drives(stack: Stack) -> None:
    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            await wait_health(bus, {"sim", "bridge", "sensing", "planner", "actuation"}, 30)
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=256)
            truth = bus.subscribe(k.sim_truth, SimTruth, maxsize=256)
            status = bus.subscribe(k.bridge_status, BridgeStatus, latest=True)
            await until(act.get, lambda m: m.source == "auto" and any(m.pwm), 20)
            t0 = await truth.get()
            await asyncio.sleep(3.0)
            while (t := truth.poll()) is not None:
                t1 = t
            moved = (
                sum((a - b) ** 2 for a, b in zip(t1.position_m, t0.position_m, strict=True)) ** 0.5
            )
            assert moved > 0.05, f"the robot did not move: {t0.position_m} -> {t1.position_m}"
            # Sensing's pressure depth closes on the true depth (the robot starts submerged).
            est = bus.subscribe(k.state, EstimatedState, latest=True)
            e = await asyncio.wait_for(est.get(), 3)
            t = await truth.get()
            assert abs(e.depth_m - t.depth_m) < 0.05, (e.depth_m, t.depth_m)
            st = await asyncio.wait_for(status.get(), 3)
            assert st.connected and st.firmware.startswith("auv-sim")
            assert st.frames_rx > 100

    asyncio.run(main())


def test_planner_killed_gives_neutral_then_restarts(stack: Stack) -> None:
    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=1024)
            await until(act.get, lambda m: m.source == "auto", 10)
            killed = stack.kill("planner")
            m = await until(act.get, lambda m: m.source == "failsafe", 2)
            dt = time.monotonic() - killed
            print(f"planner kill -> neutral {dt * 1000:.0f} ms")
            assert m.pwm == [0, 0, 0] and "planner" in m.reason
            assert dt < 0.3, f"neutral {dt * 1000:.0f} ms after kill -9 of the planner"
            # The launcher restarts the planner and autonomy resumes.
            await until(act.get, lambda m: m.source == "auto", 15)

    asyncio.run(main())


def test_bridge_killed_device_watchdog_stops_motors(stack: Stack) -> None:
    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            truth = bus.subscribe(k.sim_truth, SimTruth, maxsize=1024)
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=1024)
            await until(act.get, lambda m: m.source == "auto" and m.pwm[0] != 0, 15)
            await until(truth.get, lambda t: any(t.motors_rad_s) and not t.watchdog, 5)
            killed = stack.kill("bridge")
            t = await until(truth.get, lambda t: t.watchdog, 2)
            dt = time.monotonic() - killed
            print(f"bridge kill -> device watchdog stop {dt * 1000:.0f} ms")
            assert t.motors_rad_s == [0.0, 0.0, 0.0]
            assert dt < 0.5, f"device stopped its motors {dt * 1000:.0f} ms after the bridge died"
            # The bridge comes back, the device resumes on fresh MOTORS frames.
            await until(truth.get, lambda t: not t.watchdog and any(t.motors_rad_s), 20)

    asyncio.run(main())


def test_serial_link_lost_and_reopened(stack: Stack) -> None:
    """The simulated robot dies (its pty vanishes, as a USB unplug); it comes back on the same
    link path, and the bridge reconnects by itself."""

    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            status = bus.subscribe(k.bridge_status, BridgeStatus, maxsize=256)
            sensors = bus.subscribe(k.sensors, SensorFrame, latest=True)
            st0 = await until(status.get, lambda s: s.connected, 15)
            stack.kill("sim")
            await until(status.get, lambda s: not s.connected, 10)
            st1 = await until(status.get, lambda s: s.connected, 40)
            assert st1.reconnects > st0.reconnects
            while sensors.poll() is not None:
                pass
            f = await asyncio.wait_for(sensors.get(), 10)
            assert f.t_ms < 60_000  # a fresh device boot: its clock restarted

    try:
        asyncio.run(main())
    except (AssertionError, TimeoutError) as exc:
        tail = [
            ln
            for ln in stack.procs.log("launcher").splitlines()
            if ln.startswith(("bridge", "sim", "auv"))
        ][-40:]
        raise AssertionError(f"{exc!r}; launcher log:\n" + "\n".join(tail)) from exc


def test_estop_survives_an_actuation_restart(stack: Stack) -> None:
    async def main() -> None:
        async with stack.bus() as bus:
            k = stack.keys
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=1024)
            req = bus.publisher(k.estop_request, CONTROL)
            await until(act.get, lambda m: m.source == "auto", 15)
            req.put(EstopRequest(engage=True, reason="diver in the pool"))
            await until(act.get, lambda m: m.source == "estop", 2)
            await asyncio.sleep(0.3)  # the latch is on disk
            old = stack.children()["actuation"]
            stack.kill("actuation")
            deadline = time.monotonic() + 20
            while stack.children().get("actuation", old) == old:
                assert time.monotonic() < deadline, "actuation was not restarted"
                await asyncio.sleep(0.1)
            while act.poll() is not None:  # what the killed process sent
                pass
            # Everything the new actuation publishes is still the e-stop.
            first = await asyncio.wait_for(act.get(), 20)
            assert first.source == "estop" and "restored" in first.reason, first
            for _ in range(10):
                m = await asyncio.wait_for(act.get(), 2)
                assert m.source == "estop" and m.pwm == [0, 0, 0], m
            req.put(EstopRequest(engage=False))
            await until(act.get, lambda m: m.source == "auto", 5)

    asyncio.run(main())


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_signal_stops_everything(stack: Stack, sig: int, tmp_path: Path) -> None:
    if sig == signal.SIGTERM:  # the module's stack is gone: a second one for this signal
        port = free_port()
        stack.endpoint = f"tcp/127.0.0.1:{port}"
        stack.launcher = stack.procs.start(
            "launcher2",
            [
                sys.executable,
                "-m",
                "services.cli",
                "up",
                "--sim",
                "--no-dashboard",
                "--zenoh",
                stack.endpoint,
            ],
            {"AUV_CONFIG": "/dev/null", "AUV_ROBOT__ID": ROBOT + "2"},
        )
        wait_port(port, 20)
        deadline = time.monotonic() + 20
        while len(stack.children()) < 6:
            assert time.monotonic() < deadline, stack.children()
            time.sleep(0.2)
    kids = stack.children()
    assert {"router", "sim", "bridge", "sensing", "planner", "actuation"} <= set(kids)
    stack.launcher.send_signal(sig)
    rc = stack.launcher.wait(15)
    assert rc == 0
    time.sleep(0.2)
    for name, pid in kids.items():
        assert (
            not Path(f"/proc/{pid}").exists()
            or "Z" in Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        ), f"{name} (pid {pid}) still running after Ctrl-C"
    log = stack.procs.log("launcher" if sig == signal.SIGINT else "launcher2")
    assert "stack up:" in log and stack.endpoint in log
