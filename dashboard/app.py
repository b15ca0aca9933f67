"""The dashboard's FastAPI application: page, read API, WebSocket, control API.

One process holds the page and API (uvicorn), the Zenoh bus and the viser server; the bus
and viser are opened in the app's lifespan and closed in its ``finally`` (on SIGTERM
uvicorn runs the lifespan shutdown, then re-raises the signal).

Security: every control endpoint (teleop, e-stop, mission) needs ``Authorization: Bearer
<token>`` (:mod:`dashboard.auth`); read endpoints too unless ``dashboard.open_read``. A
missing or wrong token is 401 before anything else is looked at, so nothing changes and
nothing about the request is validated. The WebSocket, which a browser cannot give a
header, takes the token as ``?token=`` when reads are closed.

Teleop speeds are rad/s of each motor shaft within +-``dashboard.teleop_max_rad_s``
(actuation clamps further to its own limits). Positive thrust drives forward, negative
steer turns left, negative ballast takes water in and sinks (SPEC section 5).
"""

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import msgspec
from fastapi import (
    Depends,
    FastAPI,
    HTTPException,
    Query,
    Request,
    WebSocket,
    WebSocketDisconnect,
)
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, create_model

from dashboard.auth import owner_id, token_matches
from dashboard.lease import TeleopLease
from dashboard.telemetry import STREAMS, Telemetry
from services.common.bus import CONTROL, Bus, Publisher, Subscription
from services.common.messages import (
    EstopRequest,
    MissionRequest,
    Mode,
    Task,
    TeleopCommand,
)

if TYPE_CHECKING:
    from dashboard.scene import Scene3D
    from services.config import RobotConfig

log = logging.getLogger("dashboard")

STATIC = Path(__file__).parent / "static"
CLIENT_RE = r"^[A-Za-z0-9_.:-]{1,64}$"

Clock = Callable[[], int]


# ------------------------------------------------------------------ request models
class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class TeleopBase(_Request):
    """Fields every teleop request has; the speed bounds come from the configuration."""

    client: str = Field(pattern=CLIENT_RE, description="client id (one per browser tab)")
    client_seq: int = Field(ge=0, le=2**53, description="increases with every request")


def teleop_model(max_rad_s: float, ttl_max_ms: int) -> type[TeleopBase]:
    """The POST /api/teleop body with speed bounds +-``max_rad_s`` and ttl 50..ttl_max_ms."""

    def speed() -> Any:
        return Field(0.0, ge=-max_rad_s, le=max_rad_s, description="rad/s of the motor shaft")

    fields: dict[str, Any] = {
        "ttl_ms": (int, Field(500, ge=50, le=ttl_max_ms, description="lease length, ms")),
        "thrust": (float, speed()),
        "steer": (float, speed()),
        "ballast": (float, speed()),
    }
    return create_model("TeleopRequest", __base__=TeleopBase, **fields)


class EstopBody(_Request):
    """Optional body of POST /api/estop: why the operator stopped the robot."""

    reason: str = Field(default="", max_length=200)


class MissionBody(_Request):
    """POST /api/mission: the planner's nominal task and/or mode (at least one)."""

    nominal: Task | None = None
    mode: Mode | None = None


# ------------------------------------------------------------------ runtime state
@dataclass
class Runtime:
    """Everything the lifespan opens: bus, publishers, subscriptions, viser, telemetry."""

    bus: Bus
    telemetry: Telemetry
    teleop_pub: Publisher
    estop_pub: Publisher
    mission_pub: Publisher
    subs: dict[str, Subscription[Any]]
    scene: "Scene3D | None" = None
    lease: TeleopLease = field(default_factory=TeleopLease)
    frame: str = "{}"
    frame_seq: int = 0
    frame_event: asyncio.Event = field(default_factory=asyncio.Event)
    tick_ms: float = 0.0

    def publish_frame(self, text: str) -> None:
        """Hand a new telemetry frame to every WebSocket waiting for one."""
        self.frame = text
        self.frame_seq += 1
        ev, self.frame_event = self.frame_event, asyncio.Event()
        ev.set()


def _stream_keys(cfg: "RobotConfig") -> dict[str, str]:
    k = cfg.keys
    return {
        "state": k.state,
        "prediction": k.prediction,
        "planner": k.planner_command,
        "actuation": k.actuation_command,
        "estop": k.estop,
        "bridge": k.bridge_status,
        "truth": k.sim_truth,
    }


async def _ticker(
    rt: Runtime, rate_hz: float, clock: Clock, on_tick: Callable[[int], None]
) -> None:
    """At ``rate_hz``: drain the keep-latest subscriptions, sample history, push a frame."""
    period = 1.0 / rate_hz
    loop = asyncio.get_running_loop()
    next_t = loop.time()
    while True:
        t0 = time.perf_counter()
        now = clock()
        for name, sub in rt.subs.items():
            msg = sub.poll()
            if msg is not None:
                rt.telemetry.update(name, msg, now)
        rt.telemetry.tick(now)
        try:
            on_tick(now)
        except Exception:  # the 3D view must never stop the telemetry
            log.exception("scene_update_failed")
        frame = rt.telemetry.frame(now)
        frame["status"]["teleop"] = _lease_view(rt, now)
        rt.publish_frame(msgspec.json.encode(frame).decode())
        rt.tick_ms = (time.perf_counter() - t0) * 1e3
        next_t += period
        delay = next_t - loop.time()
        if delay < -period:  # fell behind (a stall): do not try to catch up
            next_t = loop.time()
            delay = 0.0
        await asyncio.sleep(max(delay, 0.0))


def _lease_view(rt: Runtime, now_ns: int) -> dict[str, Any] | None:
    h = rt.lease.holder(now_ns)
    if h is None:
        return None
    return {"client": h.client, "remaining_ms": (h.expires_ns - now_ns) / 1e6}


# ------------------------------------------------------------------ the app
def create_app(
    cfg: "RobotConfig",
    token: str,
    *,
    clock: Clock = time.monotonic_ns,
    open_scene: "Callable[[], Scene3D | None] | None" = None,
) -> FastAPI:
    """Build the dashboard app for one robot configuration and control ``token``.

    ``open_scene`` starts the 3D view (called in the lifespan, off the event loop); None
    runs without one. ``clock`` is the host monotonic clock in ns (stamps of teleop).
    """
    dash = cfg.dashboard
    TeleopRequest = teleop_model(dash.teleop_max_rad_s, dash.teleop_ttl_max_ms)
    bearer_scheme = HTTPBearer(auto_error=False, description="the dashboard control token")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        scene: Scene3D | None = None
        async with Bus(cfg.bus, cfg.keys, "dashboard") as bus:
            tel = Telemetry(
                rate_hz=dash.rate_hz, history_s=dash.history_s, trail_points=dash.trail_points
            )
            subs: dict[str, Subscription[Any]] = {
                name: bus.subscribe(key, STREAMS[name], latest=True)
                for name, key in _stream_keys(cfg).items()
            }
            bus.watch_health(tel.set_health)
            rt = Runtime(
                bus=bus,
                telemetry=tel,
                teleop_pub=bus.publisher(cfg.keys.teleop, CONTROL),
                estop_pub=bus.publisher(cfg.keys.estop_request, CONTROL),
                mission_pub=bus.publisher(cfg.keys.mission, CONTROL),
                subs=subs,
            )
            try:
                if open_scene is not None:
                    scene = await asyncio.to_thread(open_scene)
                    rt.scene = scene
                app.state.rt = rt

                def on_tick(now: int) -> None:
                    if scene is not None:
                        scene.update(tel, now)

                task = asyncio.create_task(
                    _ticker(rt, dash.rate_hz, clock, on_tick), name="dashboard-ticker"
                )
                log.info(
                    "dashboard_ready port=%d viser_port=%d open_read=%s",
                    dash.port,
                    dash.viser_port,
                    dash.open_read,
                )
                try:
                    yield
                finally:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
                    # Let go of a lease we hold: actuation returns to autonomy now.
                    h = rt.lease.holder(clock())
                    if h is not None:
                        _publish_release(rt, h.client, clock())
            finally:
                if scene is not None:
                    await asyncio.to_thread(scene.server.stop)

    app = FastAPI(
        title="auv-stack dashboard",
        version="1",
        description=__doc__,
        lifespan=lifespan,
    )

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own handler echoes the input, and a NaN in it cannot be JSON: 500.
        detail = _json_safe(jsonable_encoder(exc.errors()))
        return JSONResponse(status_code=422, content={"detail": detail})

    def rt_of(ws_or_app: Any) -> Runtime:
        rt: Runtime = ws_or_app.state.rt
        return rt

    def control_auth(
        cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    ) -> str:
        presented = cred.credentials if cred is not None else None
        if not token_matches(token, presented):
            raise HTTPException(
                401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )
        return token

    def read_auth(
        cred: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    ) -> None:
        if dash.open_read:
            return
        control_auth(cred)

    Control = Annotated[str, Depends(control_auth)]
    Read = Annotated[None, Depends(read_auth)]

    # ------------------------------------------------------------------ page
    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/api/info", summary="What the page needs before it has a token")
    async def info() -> dict[str, Any]:
        """Robot id, viser port, refresh rate, teleop bounds; never telemetry."""
        return {
            "robot": cfg.robot.id,
            "viser_port": dash.viser_port,
            "rate_hz": dash.rate_hz,
            "open_read": dash.open_read,
            "teleop_max_rad_s": dash.teleop_max_rad_s,
            "teleop_ttl_max_ms": dash.teleop_ttl_max_ms,
            "history_s": dash.history_s,
        }

    # ------------------------------------------------------------------ reads
    @app.get("/api/status", summary="Health, mode, e-stop, command source, bridge counters")
    async def status(_: Read) -> dict[str, Any]:
        """Liveliness of every service, mode, e-stop, source, bridge counters, depth, speed."""
        rt = rt_of(app)
        now = clock()
        out = rt.telemetry.status(now)
        out["teleop"] = _lease_view(rt, now)
        out["tick_ms"] = rt.tick_ms
        return out

    @app.get("/api/state", summary="The latest message of each stream")
    async def state(_: Read) -> dict[str, Any]:
        """Latest EstimatedState, Prediction, PlannerCommand, ActuationCommand, EstopState,
        BridgeStatus and SimTruth as JSON (null when never received), with their ages."""
        rt = rt_of(app)
        now = clock()
        out = rt.telemetry.state()
        out["ages_s"] = {s: rt.telemetry.age_s(s, now) for s in STREAMS}
        return out

    @app.websocket("/api/ws")
    async def ws(
        websocket: WebSocket,
        token_q: Annotated[str | None, Query(alias="token")] = None,
    ) -> None:
        """Telemetry at ``rate_hz``: first the motor history, then one frame per refresh."""
        if not dash.open_read and not token_matches(token, token_q):
            await websocket.close(code=1008, reason="missing or wrong token")
            return
        rt = rt_of(websocket.app)
        await websocket.accept()
        try:
            await websocket.send_text(msgspec.json.encode(rt.telemetry.history()).decode())
            seen = -1
            while True:
                if rt.frame_seq == seen:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(rt.frame_event.wait(), 1.0)
                if rt.frame_seq != seen:
                    seen = rt.frame_seq
                    await websocket.send_text(rt.frame)
        except (WebSocketDisconnect, RuntimeError):
            return

    # ------------------------------------------------------------------ control
    @app.post(
        "/api/teleop",
        summary="Take or renew the teleop lease and command the motors",
        responses={
            401: {"description": "no or wrong token"},
            409: {"description": "another client holds the lease, or a stale seq"},
        },
    )
    async def teleop(body: TeleopRequest, tok: Control) -> dict[str, Any]:  # type: ignore[valid-type]
        """Publish a TeleopCommand (stamp = host monotonic now, valid ``ttl_ms``).

        The lease belongs to the bearer token plus ``client``; while another owner holds
        it the answer is 409 and nothing is published. It lapses ``ttl_ms`` after the
        last accepted request, when actuation also drops the override.
        """
        b: Any = body
        rt = rt_of(app)
        now = clock()
        verdict = rt.lease.acquire(owner_id(tok, b.client), b.client, b.client_seq, b.ttl_ms, now)
        if verdict == "busy":
            h = rt.lease.holder(now)
            raise HTTPException(
                409,
                {
                    "error": "busy",
                    "holder": h.client if h else None,
                    "remaining_ms": (h.expires_ns - now) / 1e6 if h else 0,
                },
            )
        if verdict == "stale":
            raise HTTPException(409, {"error": "stale", "client_seq": b.client_seq})
        msg = TeleopCommand(
            client=b.client,
            seq=b.client_seq,
            ttl_ms=b.ttl_ms,
            thrust=b.thrust,
            steer=b.steer,
            ballast=b.ballast,
            stamp_ns=now,
        )
        rt.teleop_pub.put(msg)
        if verdict == "taken":
            log.info("teleop_taken client=%s ttl_ms=%d", b.client, b.ttl_ms)
        return {"lease": verdict, "stamp_ns": now, "ttl_ms": b.ttl_ms}

    @app.delete(
        "/api/teleop",
        summary="Release the teleop lease",
        responses={
            401: {"description": "no or wrong token"},
            409: {"description": "another client holds the lease"},
        },
    )
    async def teleop_release(
        tok: Control, client: Annotated[str, Query(pattern=CLIENT_RE)]
    ) -> dict[str, Any]:
        """Give up the lease held by this token + ``client`` and publish release=True."""
        rt = rt_of(app)
        now = clock()
        h = rt.lease.holder(now)
        if h is not None and h.owner != owner_id(tok, client):
            raise HTTPException(409, {"error": "busy", "holder": h.client})
        released = rt.lease.release(owner_id(tok, client), now)
        if released:
            _publish_release(rt, client, now)
            log.info("teleop_released client=%s", client)
        return {"released": released}

    @app.post(
        "/api/estop",
        summary="Engage the emergency stop (latched)",
        responses={401: {"description": "no or wrong token"}},
    )
    async def estop(_: Control, body: EstopBody | None = None) -> dict[str, Any]:
        """Publish EstopRequest(engage=True); actuation latches it until cleared."""
        reason = body.reason if body is not None else ""
        rt_of(app).estop_pub.put(EstopRequest(engage=True, source="dashboard", reason=reason))
        log.warning("estop_requested reason=%r", reason)
        return {"requested": "engage"}

    @app.post(
        "/api/estop/clear",
        summary="Clear the emergency stop",
        responses={401: {"description": "no or wrong token"}},
    )
    async def estop_clear(_: Control) -> dict[str, Any]:
        """Publish EstopRequest(engage=False)."""
        rt_of(app).estop_pub.put(EstopRequest(engage=False, source="dashboard"))
        log.info("estop_clear_requested")
        return {"requested": "clear"}

    @app.post(
        "/api/mission",
        summary="Set the planner's nominal task and mode",
        responses={401: {"description": "no or wrong token"}},
    )
    async def mission(body: MissionBody, _: Control) -> dict[str, Any]:
        """Publish MissionRequest(nominal, mode); 422 when both are missing."""
        if body.nominal is None and body.mode is None:
            raise HTTPException(
                422,
                [
                    {
                        "loc": ["body", "nominal"],
                        "type": "missing",
                        "msg": "give nominal and/or mode",
                    }
                ],
            )
        rt_of(app).mission_pub.put(MissionRequest(nominal=body.nominal, mode=body.mode))
        return {"nominal": body.nominal, "mode": body.mode}

    return app


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats replaced by their names ('nan', 'inf')."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _publish_release(rt: Runtime, client: str, now_ns: int) -> None:
    rt.teleop_pub.put(
        TeleopCommand(
            client=client,
            seq=0,
            ttl_ms=0,
            thrust=0.0,
            steer=0.0,
            ballast=0.0,
            stamp_ns=now_ns,
            release=True,
        )
    )


__all__ = ["EstopBody", "MissionBody", "Runtime", "TeleopBase", "create_app", "teleop_model"]
