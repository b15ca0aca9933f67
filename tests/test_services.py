"""Sensing, planner and actuation as real processes on a real router, fed by the test.

The test plays the bridge: it publishes SENSORS-frame messages at 50 Hz and watches what
comes back on the bus.
"""

from __future__ import annotations

import asyncio
import signal
import time

from services.common.bus import CONTROL, Bus, BusConfig
from services.common.keys import Keys
from services.common.messages import (
    ActuationCommand,
    EstimatedState,
    EstopRequest,
    EstopState,
    PlannerCommand,
    Prediction,
    SensorFrame,
)
from tests.conftest import Procs, bus_env

NO_ECHO = 65535


def frame(seq: int, front_mm: int = NO_ECHO) -> SensorFrame:
    return SensorFrame(
        seq=seq, t_ms=seq * 20, rx_ns=time.monotonic_ns(),
        sonar_mm=[front_mm, NO_ECHO, NO_ECHO, NO_ECHO, NO_ECHO, NO_ECHO],
        sonar_age_ms=[5] * 6, accel_raw=[0, 0, 16384], gyro_raw=[0, 0, 0],
        pressure_raw=101325, encoders=[0, 0, 0], flags=0,
    )


def start_services(procs: Procs, endpoint: str, robot: str) -> dict[str, object]:
    env = {**bus_env(endpoint), "AUV_CONFIG": "/dev/null", "AUV_ROBOT__ID": robot}
    return {
        name: procs.python(name, f"services.{name}", env=env)
        for name in ("sensing", "planner", "actuation")
    }


def test_pipeline_failsafe_and_estop(procs: Procs, router: str) -> None:
    keys = Keys("svc")
    children = start_services(procs, router, "svc")

    async def main() -> None:
        cfg = BusConfig(connect=[router], open_timeout_s=5)
        async with Bus(cfg, keys, "sim") as bus:
            states = bus.subscribe(keys.state, EstimatedState, latest=True)
            preds = bus.subscribe(keys.prediction, Prediction, latest=True)
            cmds = bus.subscribe(keys.planner_command, PlannerCommand, latest=True)
            act = bus.subscribe(keys.actuation_command, ActuationCommand, maxsize=1024)
            estop = bus.subscribe(keys.estop, EstopState, latest=True)
            sensors = bus.publisher(keys.sensors)
            estop_req = bus.publisher(keys.estop_request, CONTROL)
            seq = 0

            async def feed(seconds: float, front_mm: int = NO_ECHO) -> None:
                nonlocal seq
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    seq += 1
                    sensors.put(frame(seq, front_mm))
                    await asyncio.sleep(0.02)

            # Wait for all three services to be up and the pipeline to flow.
            health: set[str] = set()
            bus.watch_health(lambda n, alive: health.add(n) if alive else health.discard(n))
            deadline = time.monotonic() + 20
            while not {"sensing", "planner", "actuation"} <= health:
                assert time.monotonic() < deadline, f"services not up: {health}"
                await asyncio.sleep(0.1)
            await feed(2.0)
            st, pr, pc = states.poll(), preds.poll(), cmds.poll()
            assert st is not None and pr is not None and pc is not None
            assert abs(sum(pr.q) - 1) < 1e-9 and pr.most == "F"
            assert pc.thrust > 5.0  # forward, nothing ahead
            last = None
            while (m := act.poll()) is not None:
                last = m
            assert last is not None and last.source == "auto" and last.pwm[0] > 0
            assert last.seq == pc.seq or abs(last.seq - seq) < 5  # traced to a recent frame

            # A wall close ahead: "forward" gives way to backing off or the escape turn.
            await feed(2.0, front_mm=300)
            pr = preds.poll()
            pc = cmds.poll()
            assert pr is not None and pc is not None
            assert pr.most in ("B", "L", "R") and pr.escape == "front_blocked", pr
            assert pc.thrust < 0 or abs(pc.steer) > 5.0, pc

            # e-stop: zero motor words, latched, re-published; then cleared.
            estop_req.put(EstopRequest(engage=True, reason="test"))
            await feed(0.5)
            es = estop.poll()
            assert es is not None and es.engaged and es.reason == "test"
            while (m := act.poll()) is not None:
                last = m
            assert last is not None and last.source == "estop" and last.pwm == [0, 0, 0]
            estop_req.put(EstopRequest(engage=False))
            await feed(0.5)
            es = estop.poll()
            assert es is not None and not es.engaged

            # kill -9 the planner: actuation publishes neutral within 300 ms.
            while act.poll() is not None:
                pass
            feeder = asyncio.create_task(feed(1.5))
            await asyncio.sleep(0.3)
            planner = children["planner"]
            procs.stop(planner, signal.SIGKILL)  # type: ignore[arg-type]
            killed = time.monotonic()
            neutral_at = None
            while time.monotonic() - killed < 1.0:
                m = await asyncio.wait_for(act.get(), 1.0)
                if m.source == "failsafe" and m.pwm == [0, 0, 0]:
                    neutral_at = time.monotonic()
                    assert "planner" in m.reason
                    break
            await feeder
            assert neutral_at is not None, "no neutral command after the planner died"
            assert neutral_at - killed < 0.3, f"neutral after {neutral_at - killed:.3f} s"

    asyncio.run(main())
