"""The bus adapter against a real Zenoh router process on a free loopback port."""

from __future__ import annotations

import asyncio

import pytest
import zenoh

from services.common.bus import CONTROL, PIPELINE, TELEMETRY, Bus, BusConfig, BusError, open_session
from services.common.keys import Keys
from services.common.messages import EstopRequest, PlannerCommand


def _cfg(endpoint: str) -> BusConfig:
    return BusConfig(connect=[endpoint], listen=[endpoint], open_timeout_s=5)


def test_qos_is_chosen_on_purpose() -> None:
    assert CONTROL.congestion == zenoh.CongestionControl.BLOCK
    assert TELEMETRY.congestion == zenoh.CongestionControl.DROP
    # Lower enum value = higher priority in Zenoh: control beats telemetry.
    assert int(CONTROL.priority) < int(PIPELINE.priority) < int(TELEMETRY.priority)


def test_pubsub_fifo_latest_and_health(router: str) -> None:
    keys = Keys("t1")

    async def main() -> None:
        async with (
            Bus(_cfg(router), keys, "planner") as a,
            Bus(_cfg(router), keys, "actuation") as b,
        ):
            seen: dict[str, bool] = {}
            b.watch_health(lambda name, alive: seen.__setitem__(name, alive))
            fifo = b.subscribe(keys.planner_command, PlannerCommand, maxsize=4)
            latest = b.subscribe(keys.planner_command, PlannerCommand, latest=True)
            await asyncio.sleep(0.3)  # declarations reach the router
            pub = a.publisher(keys.planner_command, CONTROL)
            for i in range(3):
                pub.put(PlannerCommand(seq=i, t_ms=i, thrust=1.0, steer=0.0, ballast=-1.0))
            got = [await asyncio.wait_for(fifo.get(), 2) for _ in range(3)]
            assert [m.seq for m in got] == [0, 1, 2]
            await asyncio.sleep(0.1)
            last = latest.poll()
            assert last is not None and last.seq == 2
            assert latest.poll() is None
            # A payload of the wrong shape is counted, not raised.
            a.publisher(keys.planner_command).put(EstopRequest(engage=True))
            await asyncio.sleep(0.2)
            assert fifo.poll() is None and fifo.bad == 1
            assert seen.get("planner") is True and seen.get("actuation") is True
        assert a.session is None and b.session is None

    asyncio.run(main())


def test_fifo_drops_oldest_when_full(router: str) -> None:
    keys = Keys("t2")

    async def main() -> None:
        async with Bus(_cfg(router), keys, "sensing") as bus:
            sub = bus.subscribe(keys.planner_command, PlannerCommand, maxsize=2)
            await asyncio.sleep(0.2)
            pub = bus.publisher(keys.planner_command, CONTROL)
            for i in range(5):
                pub.put(PlannerCommand(seq=i, t_ms=0, thrust=0, steer=0, ballast=0))
            await asyncio.sleep(0.3)
            assert sub.received == 5 and sub.dropped == 3
            assert [(await sub.get()).seq for _ in range(2)] == [3, 4]

    asyncio.run(main())


def test_liveliness_token_disappears_on_exit(router: str) -> None:
    keys = Keys("t3")

    async def main() -> None:
        async with Bus(_cfg(router), keys, "dashboard") as watcher:
            events: list[tuple[str, bool]] = []
            watcher.watch_health(lambda n, a: events.append((n, a)))
            async with Bus(_cfg(router), keys, "planner"):
                await asyncio.sleep(0.3)
            await asyncio.sleep(0.3)
            assert ("planner", True) in events and ("planner", False) in events

    asyncio.run(main())


def test_unreachable_router_is_a_clear_error() -> None:
    from tests.conftest import free_port

    cfg = BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"], open_timeout_s=0.5)

    async def main() -> None:
        with pytest.raises(BusError, match="cannot reach the Zenoh router"):
            await open_session(cfg)

    asyncio.run(main())
