"""The dashboard as a real process against a real Zenoh router, checked from a real Bus.

One router and one dashboard per module (free loopback ports picked at run time); the
test process joins the bus as "actuation" to publish what the dashboard shows and to see
what it publishes.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import signal
import socket
import time
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect as ws_connect

from dashboard.harness import dashboard_env, wait_ready
from services.common.bus import CONTROL, Bus, BusConfig, Subscription
from services.common.keys import Keys
from services.common.messages import (
    ActuationCommand,
    BridgeStatus,
    EstimatedState,
    EstopRequest,
    EstopState,
    M,
    MissionRequest,
    PlannerCommand,
    Prediction,
    TeleopCommand,
)
from tests.conftest import Procs, bus_env, free_port, wait_port

pytestmark = pytest.mark.slow


@dataclass
class Stack:
    """A router and a dashboard process, and how to reach them."""

    procs: Procs
    endpoint: str
    base: str
    viser_port: int
    token: str
    keys: Keys

    def bus(self, service: str = "actuation") -> Bus:
        cfg = BusConfig(connect=[self.endpoint], listen=[self.endpoint], open_timeout_s=5)
        return Bus(cfg, self.keys, service)

    def auth(self, token: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {token or self.token}"}


def start_dashboard(
    procs: Procs, endpoint: str, robot: str, *, open_read: bool = True, name: str = "dashboard"
) -> tuple[Any, str, int, str]:
    """Start ``python -m dashboard`` on free ports; returns (proc, base url, viser port, token)."""
    port, viser_port = free_port(), free_port()
    token = secrets.token_urlsafe(24)
    env = dashboard_env(
        endpoint, port=port, viser_port=viser_port, token=token, robot=robot, open_read=open_read
    )
    proc = procs.python(name, "dashboard", env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, 30.0, alive=proc)
    except TimeoutError:
        raise AssertionError(procs.log(name)) from None
    return proc, base, viser_port, token


def start_router(procs: Procs) -> str:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.python("router", "services.router", env={**bus_env(endpoint), "AUV_CONFIG": "/dev/null"})
    wait_port(port)
    return endpoint


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    procs = Procs(tmp_path_factory.mktemp("dashboard"))
    try:
        endpoint = start_router(procs)
        robot = "dash" + secrets.token_hex(3)
        _, base, viser_port, token = start_dashboard(procs, endpoint, robot)
        yield Stack(procs, endpoint, base, viser_port, token, Keys(robot))
    finally:
        procs.close()


async def next_msg(sub: Subscription[M], within_s: float = 2.0) -> M:
    return await asyncio.wait_for(sub.get(), within_s)


async def drain(sub: Subscription[Any]) -> list[Any]:
    out = []
    while (m := sub.poll()) is not None:
        out.append(m)
    return out


@asynccontextmanager
async def joined(stack: Stack) -> AsyncIterator[tuple[Bus, httpx.AsyncClient]]:
    async with stack.bus() as bus, httpx.AsyncClient(base_url=stack.base, timeout=5) as http:
        yield bus, http


def teleop_body(client: str, seq: int, **kw: Any) -> dict[str, Any]:
    return {
        "client": client,
        "client_seq": seq,
        "ttl_ms": 500,
        "thrust": 0.0,
        "steer": 0.0,
        "ballast": 0.0,
        **kw,
    }


# ---------------------------------------------------------------------------- auth
def test_wrong_or_missing_token_is_401_and_publishes_nothing(stack: Stack) -> None:
    async def main() -> None:
        async with joined(stack) as (bus, http):
            teleop = bus.subscribe(stack.keys.teleop, TeleopCommand)
            estop = bus.subscribe(stack.keys.estop_request, EstopRequest)
            mission = bus.subscribe(stack.keys.mission, MissionRequest)
            await asyncio.sleep(0.4)
            bad = [
                {},
                stack.auth("x" * 32),
                {"Authorization": stack.token},
                {"Authorization": "Basic " + stack.token},
            ]
            for headers in bad:
                r = await http.post(
                    "/api/teleop", json=teleop_body("a", 1, thrust=3.0), headers=headers
                )
                assert r.status_code == 401, r.text
                assert r.headers["www-authenticate"] == "Bearer"
                # 401 comes before validation: a malformed body learns nothing either.
                r = await http.post("/api/teleop", json={"thrust": "nan"}, headers=headers)
                assert r.status_code == 401
                assert (await http.post("/api/estop", headers=headers)).status_code == 401
                assert (await http.post("/api/estop/clear", headers=headers)).status_code == 401
                r = await http.post("/api/mission", json={"mode": "hold"}, headers=headers)
                assert r.status_code == 401
                r = await http.delete("/api/teleop", params={"client": "a"}, headers=headers)
                assert r.status_code == 401
            await asyncio.sleep(0.5)
            assert teleop.received == 0 and estop.received == 0 and mission.received == 0
            status = (await http.get("/api/status")).json()
            assert status["teleop"] is None  # no lease was taken
            # The right token is accepted (and this proves the subscriptions worked).
            r = await http.post("/api/estop", headers=stack.auth())
            assert r.status_code == 200
            got = await next_msg(estop)
            assert got.engage is True

    asyncio.run(main())


# ---------------------------------------------------------------------------- teleop
def test_teleop_lease_publish_busy_lapse_release(stack: Stack) -> None:
    async def main() -> None:
        async with joined(stack) as (bus, http):
            sub = bus.subscribe(stack.keys.teleop, TeleopCommand)
            await asyncio.sleep(0.4)
            t0 = time.monotonic_ns()
            r = await http.post(
                "/api/teleop",
                headers=stack.auth(),
                json=teleop_body("alice", 1, ttl_ms=300, thrust=12.5, steer=-4.0, ballast=2.0),
            )
            assert r.status_code == 200, r.text
            assert r.json()["lease"] == "taken"
            msg = await next_msg(sub)
            assert (msg.client, msg.seq, msg.ttl_ms, msg.release) == ("alice", 1, 300, False)
            assert (msg.thrust, msg.steer, msg.ballast) == (12.5, -4.0, 2.0)
            # Stamped with the host monotonic clock (shared by processes on one host).
            assert t0 <= msg.stamp_ns <= time.monotonic_ns()

            # A second client is refused while the lease holds; nothing is published.
            r = await http.post(
                "/api/teleop", headers=stack.auth(), json=teleop_body("bob", 1, thrust=-30.0)
            )
            assert r.status_code == 409
            assert r.json()["detail"]["holder"] == "alice"
            # A renewal by the holder goes through; a reordered (stale) one does not.
            r = await http.post(
                "/api/teleop",
                headers=stack.auth(),
                json=teleop_body("alice", 2, ttl_ms=300, thrust=1.0),
            )
            assert r.status_code == 200 and r.json()["lease"] == "renewed"
            r = await http.post(
                "/api/teleop",
                headers=stack.auth(),
                json=teleop_body("alice", 2, ttl_ms=300, thrust=9.0),
            )
            assert r.status_code == 409 and r.json()["detail"]["error"] == "stale"
            await asyncio.sleep(0.2)
            assert [m.seq for m in await drain(sub)] == [2]

            # Renewals stop: after the ttl the lease has lapsed and bob takes it.
            await asyncio.sleep(0.4)
            status = (await http.get("/api/status")).json()
            assert status["teleop"] is None
            r = await http.post(
                "/api/teleop", headers=stack.auth(), json=teleop_body("bob", 1, thrust=-30.0)
            )
            assert r.status_code == 200 and r.json()["lease"] == "taken"
            msg = await next_msg(sub)
            assert msg.client == "bob" and msg.thrust == -30.0

            # alice cannot release bob's lease; bob can, and a release message goes out.
            r = await http.delete("/api/teleop", params={"client": "alice"}, headers=stack.auth())
            assert r.status_code == 409
            r = await http.delete("/api/teleop", params={"client": "bob"}, headers=stack.auth())
            assert r.status_code == 200 and r.json() == {"released": True}
            msg = await next_msg(sub)
            assert msg.release is True and msg.client == "bob"
            assert (await http.get("/api/status")).json()["teleop"] is None

    asyncio.run(main())


# ---------------------------------------------------------------------------- 422
@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        ("/api/teleop", teleop_body("a", 1, thrust=30.5), "thrust"),
        ("/api/teleop", teleop_body("a", 1, steer=-1e9), "steer"),
        ("/api/teleop", teleop_body("a", 1, ballast="fast"), "ballast"),
        ("/api/teleop", teleop_body("a", 1, ttl_ms=10), "ttl_ms"),
        ("/api/teleop", teleop_body("a", 1, ttl_ms=2001), "ttl_ms"),
        ("/api/teleop", teleop_body("a b", 1), "client"),
        ("/api/teleop", teleop_body("a", -1), "client_seq"),
        ("/api/teleop", {"client_seq": 1}, "client"),
        ("/api/teleop", teleop_body("a", 1, turbo=True), "turbo"),
        ("/api/mission", {"nominal": "X"}, "nominal"),
        ("/api/mission", {"mode": "fast"}, "mode"),
        ("/api/mission", {}, "nominal"),
        ("/api/estop", {"reason": "r" * 201}, "reason"),
    ],
)
def test_422_names_the_field(stack: Stack, path: str, body: dict[str, Any], field: str) -> None:
    r = httpx.post(stack.base + path, json=body, headers=stack.auth(), timeout=5)
    assert r.status_code == 422, r.text
    locs = [e["loc"] for e in r.json()["detail"]]
    assert any(loc[-1] == field for loc in locs), locs


def test_non_finite_speed_is_422(stack: Stack) -> None:
    raw = '{"client":"a","client_seq":1,"thrust":NaN}'
    r = httpx.post(
        stack.base + "/api/teleop",
        content=raw,
        timeout=5,
        headers={**stack.auth(), "Content-Type": "application/json"},
    )
    assert r.status_code == 422


# ---------------------------------------------------------------------------- e-stop, mission
def test_estop_and_mission_publish_requests(stack: Stack) -> None:
    async def main() -> None:
        async with joined(stack) as (bus, http):
            estop = bus.subscribe(stack.keys.estop_request, EstopRequest)
            mission = bus.subscribe(stack.keys.mission, MissionRequest)
            await asyncio.sleep(0.4)
            r = await http.post(
                "/api/estop", json={"reason": "diver in the water"}, headers=stack.auth()
            )
            assert r.status_code == 200
            m = await next_msg(estop)
            assert (m.engage, m.source, m.reason) == (True, "dashboard", "diver in the water")
            assert (await http.post("/api/estop/clear", headers=stack.auth())).status_code == 200
            m = await next_msg(estop)
            assert m.engage is False
            r = await http.post(
                "/api/mission", json={"nominal": "L", "mode": "hold"}, headers=stack.auth()
            )
            assert r.status_code == 200
            mm = await next_msg(mission)
            assert (mm.nominal, mm.mode) == ("L", "hold")
            r = await http.post("/api/mission", json={"mode": "auto"}, headers=stack.auth())
            mm = await next_msg(mission)
            assert (mm.nominal, mm.mode) == (None, "auto")

    asyncio.run(main())


# ---------------------------------------------------------------------------- reads
def _state_msg(seq: int) -> EstimatedState:
    return EstimatedState(
        seq=seq,
        t_ms=seq * 50,
        t_s=seq * 0.05,
        ranges_m=[1.25, None, 0.8, 3.0, 0.6, None],
        depth_m=0.42,
        attitude_rad=[0.01, -0.02, 0.5],
        rates_rad_s=[0.0, 0.0, 0.1],
        ang_accel_rad_s2=[0.0, 0.0, 0.0],
        surge_m_s=0.18,
        motor_speed_rad_s=[10.0, 0.0, 0.0],
        obstacles_body_m=[[1.5, 0.0, 0.0]],
    )


async def _publish_world(bus: Bus, keys: Keys, seq: int) -> None:
    q = [0.05, 0.6, 0.1, 0.1, 0.05, 0.05, 0.05]
    bus.publisher(keys.state).put(_state_msg(seq))
    bus.publisher(keys.prediction).put(
        Prediction(seq=seq, t_ms=seq * 50, q=q, most="F", second="B", nominal="F", mode="auto")
    )
    bus.publisher(keys.planner_command).put(
        PlannerCommand(seq=seq, t_ms=seq * 50, thrust=20.0, steer=-3.0, ballast=0.0)
    )
    bus.publisher(keys.actuation_command).put(
        ActuationCommand(
            seq=seq,
            t_ms=seq * 50,
            thrust=18.0,
            steer=-3.0,
            ballast=0.0,
            pwm=[140, -30, 0],
            source="teleop",
            reason="operator",
        )
    )
    bus.publisher(keys.estop, CONTROL).put(EstopState(engaged=True, source="dashboard"))
    bus.publisher(keys.bridge_status).put(
        BridgeStatus(connected=True, port="/dev/pts/9", frames_rx=1234, bad_frames=2)
    )


def test_state_and_status_reflect_published_messages(stack: Stack) -> None:
    async def main() -> None:
        async with joined(stack) as (bus, http):
            await asyncio.sleep(0.4)
            deadline = time.monotonic() + 5
            state: dict[str, Any] = {}
            seq = 0
            while time.monotonic() < deadline:
                seq += 1
                await _publish_world(bus, stack.keys, seq)
                await asyncio.sleep(0.15)
                state = (await http.get("/api/state")).json()
                if all(
                    state[s] is not None
                    for s in ("state", "prediction", "planner", "actuation", "estop", "bridge")
                ):
                    break
            assert state["state"]["depth_m"] == 0.42
            assert state["state"]["ranges_m"] == [1.25, None, 0.8, 3.0, 0.6, None]
            assert state["prediction"]["most"] == "F" and state["prediction"]["q"][1] == 0.6
            assert state["planner"]["thrust"] == 20.0
            assert state["actuation"]["pwm"] == [140, -30, 0]
            assert state["bridge"]["frames_rx"] == 1234
            assert state["truth"] is None
            assert 0.0 <= state["ages_s"]["state"] < 2.0
            status = (await http.get("/api/status")).json()
            assert status["health"]["actuation"] is True and status["health"]["dashboard"] is True
            assert status["health"]["planner"] is False
            assert status["source"] == "teleop" and status["mode"] == "auto"
            assert status["estop"]["engaged"] is True and status["estop"]["known"] is True
            assert status["bridge"]["bad_frames"] == 2 and status["bridge"]["connected"] is True
            assert status["depth_m"] == 0.42 and status["surge_m_s"] == 0.18

    asyncio.run(main())


def test_websocket_streams_history_then_frames(stack: Stack) -> None:
    async def publish_for(seconds: float) -> None:
        async with stack.bus() as bus:
            await asyncio.sleep(0.3)
            t_end = time.monotonic() + seconds
            seq = 100
            while time.monotonic() < t_end:
                seq += 1
                await _publish_world(bus, stack.keys, seq)
                await asyncio.sleep(0.05)

    frames: list[dict[str, Any]] = []
    first: dict[str, Any] = {}

    def read_ws() -> None:
        url = stack.base.replace("http", "ws") + "/api/ws"
        with ws_connect(url, open_timeout=5) as ws:
            first.update(json.loads(ws.recv(timeout=5)))
            t_end = time.monotonic() + 2.5
            while time.monotonic() < t_end:
                frames.append(json.loads(ws.recv(timeout=5)))

    async def main() -> None:
        reader = asyncio.create_task(asyncio.to_thread(read_ws))
        await publish_for(3.0)
        await reader

    asyncio.run(main())
    assert first["type"] == "history"
    assert first["columns"][0] == "t_s" and len(first["columns"]) == 7
    assert all(f["type"] == "frame" for f in frames)
    # ~20 Hz for 2.5 s = ~50 frames; allow for a loaded 2-core machine.
    assert len(frames) >= 20, len(frames)
    ts = [f["t_s"] for f in frames]
    assert ts == sorted(ts)
    last = frames[-1]
    assert last["chain"]["most"] == "F" and abs(last["chain"]["q"]["F"] - 0.6) < 1e-12
    assert last["motors"][1] == 20.0 and last["motors"][4] == 18.0  # planner vs sent thrust
    assert last["pose"]["source"] == "estimate" and abs(last["pose"]["position_m"][2] + 0.42) < 1e-9
    assert last["status"]["source"] == "teleop"


def test_page_and_assets_are_served_locally(stack: Stack) -> None:
    page = httpx.get(stack.base + "/", timeout=5)
    assert page.status_code == 200 and "<iframe" in page.text
    for asset in ("/static/app.js", "/static/style.css"):
        r = httpx.get(stack.base + asset, timeout=5)
        assert r.status_code == 200 and len(r.text) > 500
    # No asset of the page comes from another host (the robot's WiFi has no internet).
    assert "http://" not in page.text and "https://" not in page.text
    viser_page = httpx.get(f"http://127.0.0.1:{stack.viser_port}/", timeout=5)
    assert viser_page.status_code == 200
    info = httpx.get(stack.base + "/api/info", timeout=5).json()
    assert info["viser_port"] == stack.viser_port and info["rate_hz"] == 20.0
    schema = httpx.get(stack.base + "/openapi.json", timeout=5).json()
    assert {
        "/api/teleop",
        "/api/estop",
        "/api/estop/clear",
        "/api/mission",
        "/api/status",
        "/api/state",
    } <= set(schema["paths"])
    thrust = schema["components"]["schemas"]["TeleopRequest"]["properties"]["thrust"]
    assert (thrust["minimum"], thrust["maximum"]) == (-30.0, 30.0)


# ------------------------------------------------------- closed reads, busy ports, shutdown
def test_closed_reads_need_the_token_and_sigterm_is_clean(stack: Stack) -> None:
    proc, base, _, token = start_dashboard(
        stack.procs, stack.endpoint, "closed1", open_read=False, name="dash-closed"
    )
    assert httpx.get(base + "/api/status", timeout=5).status_code == 401
    assert httpx.get(base + "/api/state", timeout=5).status_code == 401
    ok = httpx.get(base + "/api/status", headers={"Authorization": f"Bearer {token}"}, timeout=5)
    assert ok.status_code == 200
    ws_url = base.replace("http", "ws") + "/api/ws"
    with pytest.raises(Exception, match=r"1008|rejected|closed"), ws_connect(ws_url) as ws:
        ws.recv(timeout=3)
    with ws_connect(ws_url + f"?token={token}") as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "history"

    async def watch_stop() -> list[tuple[str, bool]]:
        events: list[tuple[str, bool]] = []
        async with Bus(
            BusConfig(connect=[stack.endpoint], open_timeout_s=5), Keys("closed1"), "sim"
        ) as bus:
            bus.watch_health(lambda n, a: events.append((n, a)))
            await asyncio.sleep(0.4)
            os.killpg(proc.pid, signal.SIGTERM)
            rc = await asyncio.to_thread(proc.wait, 10)
            assert rc == 0, stack.procs.log("dash-closed")
            await asyncio.sleep(0.3)
        return events

    events = asyncio.run(watch_stop())
    assert ("dashboard", True) in events and events[-1] == ("dashboard", False)
    assert "Traceback" not in stack.procs.log("dash-closed")


def test_busy_viser_port_fails_loudly(stack: Stack) -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen(1)
        busy = blocker.getsockname()[1]
        env = dashboard_env(
            stack.endpoint,
            port=free_port(),
            viser_port=busy,
            token=secrets.token_urlsafe(24),
            robot="busy1",
        )
        proc = stack.procs.python("dash-busy", "dashboard", env=env)
        rc = proc.wait(30)
    log = stack.procs.log("dash-busy")
    assert rc != 0, log
    assert f"dashboard.viser_port {busy} is busy" in log


def test_busy_http_port_fails_loudly(stack: Stack) -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen(1)
        busy = blocker.getsockname()[1]
        env = dashboard_env(
            stack.endpoint,
            port=busy,
            viser_port=free_port(),
            token=secrets.token_urlsafe(24),
            robot="busy2",
        )
        proc = stack.procs.python("dash-busy2", "dashboard", env=env)
        rc = proc.wait(30)
    log = stack.procs.log("dash-busy2")
    assert rc != 0, log
    assert f"dashboard.port {busy}" in log
