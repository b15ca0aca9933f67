"""The dashboard's control API against the whole running simulated stack.

`auv up --sim` with the dashboard on free loopback ports; the test is an operator with
an HTTP client and watches what actuation publishes and what the bridge really writes.
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest

from dashboard.harness import wait_ready
from services.common.bus import Bus, BusConfig, Subscription
from services.common.keys import Keys
from services.common.messages import ActuationCommand, MotorsSent
from tests.conftest import Procs, free_port, wait_port

pytestmark = pytest.mark.slow

ROBOT = "dstk"
TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@dataclass
class Stack:
    endpoint: str
    base: str
    keys: Keys


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    procs = Procs(tmp_path_factory.mktemp("dstack"))
    zport, hport, vport = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    env = {
        "AUV_CONFIG": "/dev/null",
        "AUV_ROBOT__ID": ROBOT,
        "AUV_DASHBOARD__TOKEN": TOKEN,
        "AUV_DASHBOARD__HOST": "127.0.0.1",
    }
    launcher = procs.start(
        "launcher",
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--sim",
            "--zenoh",
            endpoint,
            "--dashboard-port",
            str(hport),
            "--viser-port",
            str(vport),
        ],
        env,
    )
    try:
        wait_port(zport, 20)
        base = f"http://127.0.0.1:{hport}"
        wait_ready(base, 40, alive=launcher)
        yield Stack(endpoint, base, Keys(ROBOT))
    finally:
        procs.close()


async def _latest(sub: Subscription[ActuationCommand]) -> ActuationCommand | None:
    last = None
    while (m := sub.poll()) is not None:
        last = m
    return last


async def _first(
    sub: Subscription[ActuationCommand], source: str, within_s: float
) -> ActuationCommand:
    deadline = time.monotonic() + within_s
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"no command from {source!r} within {within_s} s"
        m = await asyncio.wait_for(sub.get(), left)
        if m.source == source:
            return m


def teleop(client: str, seq: int, thrust: float, ttl_ms: int = 500) -> dict[str, Any]:
    return {
        "client": client,
        "client_seq": seq,
        "ttl_ms": ttl_ms,
        "thrust": thrust,
        "steer": 0.0,
        "ballast": 0.0,
    }


def test_operator_controls_the_running_stack(stack: Stack) -> None:
    async def main() -> None:
        cfg = BusConfig(connect=[stack.endpoint], open_timeout_s=10)
        async with (
            Bus(cfg, stack.keys, "sim") as bus,
            httpx.AsyncClient(base_url=stack.base, timeout=5) as http,
        ):
            k = stack.keys
            act = bus.subscribe(k.actuation_command, ActuationCommand, maxsize=4096)
            motors = bus.subscribe(k.motors_out, MotorsSent, maxsize=4096)
            await _first(act, "auto", 30)  # the stack drives itself

            # Auth: no token or a wrong one is 401 and changes nothing.
            r = await http.post("/api/teleop", json=teleop("op", 1, -10.0))
            assert r.status_code == 401
            r = await http.post(
                "/api/teleop",
                json=teleop("op", 1, -10.0),
                headers={"Authorization": "Bearer nope-nope-nope-nope"},
            )
            assert r.status_code == 401
            r = await http.post("/api/estop", headers={"Authorization": "Bearer x"})
            assert r.status_code == 401
            await asyncio.sleep(0.4)
            while (m := act.poll()) is not None:
                assert m.source == "auto", m

            # Teleop: the published actuation command turns to teleop within 200 ms.
            t0 = time.monotonic()
            r = await http.post("/api/teleop", json=teleop("op", 1, -10.0), headers=AUTH)
            assert r.status_code == 200, r.text
            m = await _first(act, "teleop", 1.0)
            dt = time.monotonic() - t0
            print(f"teleop POST -> actuation source teleop: {dt * 1000:.1f} ms")
            assert dt < 0.2
            assert m.thrust == pytest.approx(-10.0) and m.pwm[0] < 0

            # A second client while the lease is held: 409, nothing changes.
            r = await http.post("/api/teleop", json=teleop("other", 1, 20.0), headers=AUTH)
            assert r.status_code == 409, r.text

            # Renewals keep it; when they stop, autonomy is back within the ttl.
            for seq in range(2, 6):
                r = await http.post(
                    "/api/teleop", json=teleop("op", seq, -10.0, ttl_ms=300), headers=AUTH
                )
                assert r.status_code == 200
                last_renewal = time.monotonic()
                await asyncio.sleep(0.1)
            m = await _latest(act)
            assert m is not None and m.source == "teleop"
            await _first(act, "auto", 1.5)
            lapse = time.monotonic() - last_renewal
            print(f"teleop lapse -> auto after {lapse * 1000:.0f} ms (ttl 300 ms)")
            assert 0.25 < lapse < 0.3 + 0.15
            # After the lapse another client may take the lease.
            r = await http.post("/api/teleop", json=teleop("other", 1, 5.0), headers=AUTH)
            assert r.status_code == 200, r.text
            r = await http.delete("/api/teleop", params={"client": "other"}, headers=AUTH)
            assert r.status_code == 200 and r.json()["released"] is True
            await _first(act, "auto", 1.0)

            # E-stop: zero motor words, held until cleared, whatever else is asked.
            r = await http.post("/api/estop", json={"reason": "test"}, headers=AUTH)
            assert r.status_code == 200
            await _first(act, "estop", 1.0)
            await asyncio.sleep(0.2)  # frames from commands published before the e-stop
            while motors.poll() is not None:
                pass
            r = await http.post("/api/teleop", json=teleop("op", 10, 20.0), headers=AUTH)
            held_until = time.monotonic() + 1.0
            n = 0
            while time.monotonic() < held_until:
                m = await asyncio.wait_for(act.get(), 1.0)
                assert m.source == "estop" and m.pwm == [0, 0, 0], m
                n += 1
            assert n > 20  # actuation kept publishing (>= 50 Hz) while latched
            written = [w.pwm for w in iter(motors.poll, None)]
            assert written and all(p == [0, 0, 0] for p in written), written[:5]
            st = (await http.get("/api/status")).json()
            assert "estop" in str(st).lower()
            r = await http.post("/api/estop/clear", headers=AUTH)
            assert r.status_code == 200
            await http.delete("/api/teleop", params={"client": "op"}, headers=AUTH)
            await _first(act, "auto", 2.0)

    asyncio.run(main())
