"""Firmware in the loop for the whole stack: `auv up --sim --hil` as real processes.

The real firmware runs in simavr behind the pty the bridge opens; the simulated vehicle
drives its pins (services/sim/hil_runner.py). A Bus client in the test checks, on a free
loopback port and a unique robot id:

- the firmware's HELLO reaches the bridge (BridgeStatus.firmware names it);
- SENSORS flow on bridge/sensors at 50 Hz, their ranges match the geometry of SimTruth
  (each reading compared with the true cone ranges at the pose it was measured in);
- actuation's PWM words come out of the firmware's pins (SimTruth.motors_rad_s is the
  pin read-back, mapped like the simulated device) and move the vehicle;
- on the default world (services/sim/worlds/pool.toml, a wall across the lane) the HIL
  stack has the same outcome as the simulated Arduino's stack, run the same way: the
  planner is being tuned (issue 6), so the test compares outcome classes (passed the
  wall without touching it / touched it / did not pass in time) instead of requiring one;
  in neither may the hull touch the wall.

Every process is stopped with Ctrl-C (SIGINT to the launcher) and checked gone, harness
included; the fixture kills whatever is left. Skip rule as for the firmware tests:
without avr-gcc / libsimavr a non-root run skips loudly, as root they must be there.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from services.common.bus import Bus, BusConfig
from services.common.keys import Keys
from services.common.messages import ActuationCommand, BridgeStatus, SensorFrame, SimTruth
from services.sim.config import DEFAULT_WORLD, DeviceConfig, SimConfig
from services.sim.hil_runner import pwm_to_speed
from services.sim.physics import Plant, State, rotation
from services.sim.sensors import SensorModel
from services.sim.world import load_world
from tests.conftest import ROOT, Procs, free_port, wait_health, wait_port
from tests.test_firmware_hil import require_simulator

pytestmark = pytest.mark.slow

NO_ECHO = 65535
WALL = "wall"
TRIAL_S = 50.0
"""Simulated time watched: the lane to the wall is 4 m at up to 0.28 m/s, the avoidance
manoeuvre starts 2 m before it (~12 s in) and is over well before 50 s."""


# ---------------------------------------------------------------------------- the stack


@dataclass
class Stack:
    launcher: subprocess.Popen[bytes]
    endpoint: str
    keys: Keys
    procs: Procs
    seen: dict[int, str] = field(default_factory=dict)

    def descendants(self) -> dict[int, str]:
        """Live descendants of the launcher (pid -> argv[0..2]), harness included."""
        table: dict[int, tuple[int, str]] = {}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                stat = (d / "stat").read_text()
                rest = stat.rsplit(")", 1)[1].split()
                if rest[0] == "Z":
                    continue
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except (OSError, IndexError):
                continue
            table[int(d.name)] = (int(rest[1]), " ".join(a.decode() for a in argv[:3]))
        out: dict[int, str] = {}
        frontier = {self.launcher.pid}
        while frontier:
            kids = {pid for pid, (ppid, _) in table.items() if ppid in frontier}
            kids -= out.keys()
            out.update({pid: table[pid][1] for pid in kids})
            frontier = kids
        self.seen.update(out)
        return out

    def bus(self) -> Bus:
        return Bus(BusConfig(connect=[self.endpoint], open_timeout_s=10), self.keys, "dashboard")

    def stop(self) -> list[str]:
        """Ctrl-C the launcher; return what is still alive 2 s after it exited."""
        self.descendants()
        self.launcher.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.launcher.wait(20)
        time.sleep(2.0)
        alive = []
        for pid, what in self.seen.items():
            with contextlib.suppress(OSError):
                state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
                if state != "Z":
                    alive.append(f"{what} (pid {pid})")
        return alive

    def kill_leftovers(self) -> None:
        for pid in self.seen:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


@contextlib.contextmanager
def run_stack(procs: Procs, robot: str, hil: bool) -> Iterator[Stack]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    args = [sys.executable, "-m", "services.cli", "up", "--sim", "--no-dashboard"]
    args += ["--hil"] if hil else []
    launcher = procs.start(
        f"launcher-{robot}",
        [*args, "--zenoh", endpoint],
        # The robot's default configuration (its tuned planner), as `auv up` runs it.
        {"AUV_CONFIG": str(ROOT / "config" / "auv0.toml"), "AUV_ROBOT__ID": robot},
    )
    stack = Stack(launcher, endpoint, Keys(robot), procs)
    try:
        wait_port(port, 20)
        yield stack
    finally:
        stack.descendants()
        if launcher.poll() is None:
            stack.stop()
        stack.kill_leftovers()


@pytest.fixture(scope="module")
def hil_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    require_simulator()
    procs = Procs(tmp_path_factory.mktemp("hil"))
    try:
        with run_stack(procs, f"hil{os.getpid()}", hil=True) as stack:
            yield stack
    finally:
        procs.close()


SERVICES = {"sim", "bridge", "sensing", "planner", "actuation"}


# ---------------------------------------------------------------------------- geometry

WORLD = load_world(DEFAULT_WORLD)
SIM = SimConfig()
PLANT = Plant(SIM.plant, WORLD)
SENSORS = SensorModel(SIM.sensors, SIM.plant, WORLD)


def pose(t: SimTruth) -> State:
    x, y, z = t.position_m
    roll, pitch, yaw = t.attitude_rad
    return State(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw)


def wall_gap(t: SimTruth, reach: float = 3.0) -> float:
    """Gap (m) between the hull and the obstacle named 'wall' (capped at ``reach``)."""
    (r00, _, _), (r10, _, _), (r20, _, _) = rotation(*t.attitude_rad)
    x, y, z = t.position_m
    rad = SIM.plant.hull_radius_m + reach
    gap = reach
    for off in PLANT.hull_offsets:
        for c in WORLD.contacts(x + r00 * off, y + r10 * off, z + r20 * off, rad):
            if c.name == WALL:
                gap = min(gap, rad - c.depth - SIM.plant.hull_radius_m)
    return gap


# ---------------------------------------------------------------------------- wall trial


@dataclass
class Trial:
    passed_at_s: float | None
    """Time the hull centre got beyond the wall (x > wall + 0.5 m), None if never."""
    min_wall_gap_m: float
    wall_touches: int
    max_x_m: float
    travelled_m: float

    @property
    def outcome(self) -> str:
        if self.wall_touches:
            return "touched the wall"
        return "passed the wall" if self.passed_at_s is not None else "did not pass in time"


async def wall_trial(stack: Stack, seconds: float) -> Trial:
    """Watch SimTruth until the robot passes the wall or ``seconds`` of simulated time (since
    the sim started) run out."""
    wall_x = next(b.center[0] for b in WORLD.spec.box if b.name == WALL)
    async with stack.bus() as bus:
        truth = bus.subscribe(stack.keys.sim_truth, SimTruth, maxsize=8192)
        await wait_health(bus, SERVICES, 60)
        gap, touches, passed, max_x, path = math.inf, 0, None, -math.inf, 0.0
        last: SimTruth | None = None
        while passed is None:
            t = await asyncio.wait_for(truth.get(), 5)
            if t.t_s > seconds:
                break
            g = wall_gap(t)
            gap = min(gap, g)
            if g < 0.01 or (t.contact and g < 0.05):
                touches += 1
            max_x = max(max_x, t.position_m[0])
            if last is not None:
                path += math.dist(last.position_m, t.position_m)
            last = t
            if t.position_m[0] > wall_x + 0.5:
                passed = t.t_s
        return Trial(passed, gap, touches, max_x, path)


TRIALS: dict[str, Trial] = {}
"""Outcomes by stack kind, shared by the first and the last test of the module."""


# ---------------------------------------------------------------------------- the tests


def test_hil_passes_the_wall_without_touching_it(hil_stack: Stack) -> None:
    """First, so it watches the vehicle from the start (it subscribes before the stack is
    up); the comparison with the simulated device's stack is in the last test."""
    hil = asyncio.run(wall_trial(hil_stack, TRIAL_S))
    TRIALS["hil"] = hil
    print(f"\nHIL: {hil.outcome}: {hil}")
    assert hil.wall_touches == 0, f"HIL hull touched the wall: {hil}"
    assert hil.travelled_m > 0.5


def test_hil_firmware_hello_reaches_bridge(hil_stack: Stack) -> None:
    async def main() -> None:
        async with hil_stack.bus() as bus:
            await wait_health(bus, SERVICES, 60)
            status = bus.subscribe(hil_stack.keys.bridge_status, BridgeStatus, latest=True)
            deadline = time.monotonic() + 10
            while True:
                st = await asyncio.wait_for(status.get(), 5)
                if (st.connected and st.firmware) or time.monotonic() > deadline:
                    break
            print(f"\nBridgeStatus {st}")
            assert st.connected and st.firmware.startswith("auv-slave"), st
            assert st.fw_crc_errors == 0 and st.fw_framing_errors == 0

    asyncio.run(main())
    procs = hil_stack.descendants().values()
    assert any("harness" in p for p in procs), f"no simavr harness under the launcher: {procs}"


def test_hil_sensors_at_50hz_match_truth(hil_stack: Stack) -> None:
    """Each echo's range against the true cone range at the pose of its measurement time
    (frame arrival minus its age, truth interpolated to the nearest sample)."""

    async def main() -> tuple[list[tuple[float, SensorFrame]], list[tuple[float, SimTruth]]]:
        async with hil_stack.bus() as bus:
            await wait_health(bus, SERVICES, 60)
            k = hil_stack.keys
            sensors = bus.subscribe(k.sensors, SensorFrame, maxsize=4096)
            truth = bus.subscribe(k.sim_truth, SimTruth, maxsize=4096)
            await asyncio.wait_for(sensors.get(), 10)
            frames: list[tuple[float, SensorFrame]] = []
            truths: list[tuple[float, SimTruth]] = []
            end = time.monotonic() + 6.0
            while time.monotonic() < end:
                await asyncio.sleep(0.01)
                now = time.monotonic()
                while (f := sensors.poll()) is not None:
                    frames.append((now, f))
                while (t := truth.poll()) is not None:
                    truths.append((now, t))
            return frames, truths

    frames, truths = asyncio.run(main())
    span_s = (frames[-1][1].t_ms - frames[0][1].t_ms) / 1000.0
    rate = (len(frames) - 1) / span_s
    seqs = [f.seq for _, f in frames]
    lost = sum((b - a) % 65536 - 1 for a, b in itertools.pairwise(seqs))
    print(f"\nSENSORS {rate:.2f} Hz over {span_s:.1f} s (firmware clock), {lost} lost")
    assert 49.0 < rate < 51.0 and lost <= 2, (rate, lost)
    t_truth = [a for a, _ in truths]
    errors: list[float] = []
    echoes = readings = 0
    for arrived, f in frames[::5]:
        for s in range(6):
            readings += 1
            if f.sonar_mm[s] == NO_ECHO or f.sonar_age_ms[s] == NO_ECHO:
                continue
            measured_at = arrived - f.sonar_age_ms[s] / 1000.0
            i = min(range(len(t_truth)), key=lambda j: abs(t_truth[j] - measured_at))
            true_m = SENSORS.true_ranges(pose(truths[i][1]))[s]
            if not math.isfinite(true_m):
                continue
            echoes += 1
            errors.append(abs(f.sonar_mm[s] / 1000.0 - true_m) / (0.02 + 0.02 * true_m))
    med = statistics.median(errors)
    p90 = statistics.quantiles(errors, n=10)[-1]
    print(f"ranges vs truth: {echoes}/{readings} echoes, |err|/(2 cm + 2 %): median {med:.2f}")
    assert echoes > 0.6 * readings, (echoes, readings)
    assert med < 1.0 and p90 < 3.0, (med, p90)


def test_hil_actuation_drives_pins_and_moves_robot(hil_stack: Stack) -> None:
    """SimTruth.motors_rad_s is read back from the firmware's pins: it must equal the
    device mapping of a PWM word actuation published in the 200 ms before."""
    dev = DeviceConfig()

    async def main() -> tuple[list[tuple[float, ActuationCommand]], list[tuple[float, SimTruth]]]:
        async with hil_stack.bus() as bus:
            await wait_health(bus, SERVICES, 60)
            k = hil_stack.keys
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=4096)
            truth = bus.subscribe(k.sim_truth, SimTruth, maxsize=4096)
            cmds: list[tuple[float, ActuationCommand]] = []
            truths: list[tuple[float, SimTruth]] = []
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                await asyncio.sleep(0.005)
                now = time.monotonic()
                while (c := act.poll()) is not None:
                    cmds.append((now, c))
                while (t := truth.poll()) is not None:
                    truths.append((now, t))
            return cmds, truths

    cmds, truths = asyncio.run(main())
    assert any(c.source == "auto" and any(c.pwm) for _, c in cmds), "no autonomous command"
    matched = 0
    checked = truths[5:]  # commands before the window are unknown
    for t_arr, t in checked:
        recent = [c for a, c in cmds if t_arr - 0.2 <= a <= t_arr + 0.01]
        speeds = [pwm_to_speed((c.pwm[0], c.pwm[1], c.pwm[2]), dev) for c in recent]
        if any(
            max(abs(a - b) for a, b in zip(s, t.motors_rad_s, strict=True)) < 1e-6 for s in speeds
        ):
            matched += 1
    print(f"\n{matched}/{len(checked)} truth samples carry a recent actuation word")
    assert matched >= 0.9 * len(checked)
    path = sum(
        math.dist(a.position_m, b.position_m) for (_, a), (_, b) in itertools.pairwise(truths)
    )
    print(f"travelled {path:.2f} m in {truths[-1][1].t_s - truths[0][1].t_s:.1f} s")
    assert path > 0.1


def test_hil_ctrl_c_and_same_outcome_as_simulated_device(hil_stack: Stack) -> None:
    alive = hil_stack.stop()
    assert not alive, f"still running after Ctrl-C: {alive}"
    assert any("harness" in p for p in hil_stack.seen.values())
    rtf = [
        float(line.split("real_time_factor=")[1].split()[0])
        for line in hil_stack.procs.log(f"launcher-{hil_stack.keys.robot}").splitlines()
        if "real_time_factor=" in line
    ]
    print(f"\nAVR real-time factor in the stack, every 30 s: {rtf}")
    assert rtf and all(abs(f - 1.0) < 0.05 for f in rtf)
    hil = TRIALS.get("hil")
    assert hil is not None, "the HIL wall trial did not run"
    with run_stack(hil_stack.procs, f"ref{os.getpid()}", hil=False) as ref_stack:
        ref = asyncio.run(wall_trial(ref_stack, TRIAL_S))
        print(f"\nHIL: {hil.outcome}: {hil}\nsimulated device: {ref.outcome}: {ref}")
        assert not ref_stack.stop()
    assert ref.wall_touches == 0, f"simulated device's hull touched the wall: {ref}"
    assert hil.outcome == ref.outcome, f"HIL {hil.outcome} vs simulated device {ref.outcome}"
