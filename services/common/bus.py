"""The one adapter over zenoh-python that every service uses.

- Sessions come from configuration (:class:`BusConfig`): client mode through the stack's
  router by default, multicast scouting off (it does not work in containers or sandboxes).
- Zenoh runs subscriber callbacks on its own threads. A callback here does exactly one
  thing: ``loop.call_soon_threadsafe(...)`` to hand the raw sample to the asyncio loop,
  where it lands in a bounded FIFO or a keep-latest slot (:class:`Subscription`). The one
  exception is the control pipeline's hot path (:meth:`Bus.on_message`): a microsecond,
  non-blocking handler run on Zenoh's thread under a lock, because the hand-off costs
  more than the hop's whole computation.
- QoS is chosen per stream, on purpose (:data:`CONTROL` and :data:`TELEMETRY`): motor
  commands, heartbeats and e-stop go at a higher priority with congestion control BLOCK
  (they must arrive, and telemetry can never delay them); high-rate telemetry goes at
  DATA priority with DROP (the latest wins).
- Every entity is undeclared explicitly on exit (a process that still holds a callback
  subscriber at interpreter exit hangs forever), and the session closes in ``finally``.
- A liveliness token ``auv/<robot>/health/<service>`` is held while the service runs.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, Literal, TypeVar

import msgspec
import zenoh
from pydantic import Field

from services.common.keys import Keys
from services.common.messages import Message, decode, encode
from services.common.settings import Section

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)


class BusConfig(Section):
    """How a process joins the Zenoh bus."""

    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Router endpoints a client connects to."""
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    """Endpoints the router listens on (router mode only)."""
    router_config: Path | None = None
    """Optional Zenoh JSON5 file for the router (TLS, access control); overrides listen."""
    client_config: Path | None = None
    """Optional Zenoh JSON5 file for clients and peers (TLS certificates, usrpwd for the
    router's access control); mode, connect and scouting settings are applied on top."""
    multicast_scouting: bool = False
    lease_ms: int = Field(default=2000, ge=500, le=60000)
    """Transport lease: a hung peer is noticed after about this long."""
    open_timeout_s: float = Field(default=15.0, gt=0)
    """How long a client keeps retrying to reach the router at start."""


@dataclass(frozen=True, slots=True)
class QoS:
    """Priority and congestion control of one stream."""

    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    express: bool


CONTROL = QoS(zenoh.Priority.INTERACTIVE_HIGH, zenoh.CongestionControl.BLOCK, True)
"""Motor commands, teleop, e-stop, heartbeats: must arrive, before telemetry."""
PIPELINE = QoS(zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.DROP, True)
"""The control pipeline (sensor frames, state, prediction, planner command): ahead of
telemetry, sent at once (express), and a stale sample is worth nothing, so DROP."""
TELEMETRY = QoS(zenoh.Priority.DATA, zenoh.CongestionControl.DROP, False)
"""Estimated state, predictions, status: the latest wins."""
BULK = QoS(zenoh.Priority.DATA_LOW, zenoh.CongestionControl.DROP, False)
"""Ground truth and other bulk data."""


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """Build a ``zenoh.Config`` from the bus settings."""
    if cfg.mode == "router" and cfg.router_config is not None:
        zc = zenoh.Config.from_json5(cfg.router_config.read_text())
    else:
        if cfg.client_config is not None:
            zc = zenoh.Config.from_json5(cfg.client_config.read_text())
        else:
            zc = zenoh.Config()
        zc.insert_json5("mode", json.dumps(cfg.mode))
        if cfg.mode == "router":
            zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
        else:
            zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
            if cfg.mode == "client":
                zc.insert_json5("listen/endpoints", "[]")
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("scouting/gossip/enabled", "false" if cfg.mode == "client" else "true")
    zc.insert_json5("transport/link/tx/lease", str(cfg.lease_ms))
    return zc


async def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session off the event loop; a client retries until the router answers."""
    deadline = time.monotonic() + cfg.open_timeout_s
    delay = 0.05
    while True:
        try:
            return await asyncio.to_thread(zenoh.open, zenoh_config(cfg))
        except zenoh.ZError as exc:
            if time.monotonic() + delay > deadline:
                raise BusError(
                    f"cannot reach the Zenoh router at {cfg.connect} within "
                    f"{cfg.open_timeout_s:.0f} s: {exc}"
                ) from exc
            await asyncio.sleep(delay)
            delay = min(delay * 2, 0.5)


class BusError(RuntimeError):
    """The bus cannot be joined or used."""


class Subscription(Generic[M]):
    """Samples of one key handed safely into asyncio.

    ``latest=True`` keeps only the newest sample (for state where only the latest counts);
    otherwise a FIFO of at most ``maxsize`` samples that drops the oldest when full and
    counts what it dropped. Undecodable payloads are counted and logged, never raised.
    """

    def __init__(self, kind: type[M], *, latest: bool, maxsize: int) -> None:
        self.kind = kind
        self.latest = latest
        self._items: collections.deque[tuple[str, bytes]] = collections.deque(
            maxlen=1 if latest else maxsize
        )
        self._event = asyncio.Event()
        self.received = 0
        self.dropped = 0
        self.bad = 0
        self._zsub: Any = None

    # Runs on the event loop (scheduled from the Zenoh thread).
    def _push(self, key: str, payload: bytes) -> None:
        if len(self._items) == self._items.maxlen and not self.latest:
            self.dropped += 1
        self._items.append((key, payload))
        self.received += 1
        self._event.set()

    def _decode(self, key: str, payload: bytes) -> M | None:
        try:
            return decode(payload, self.kind)
        except msgspec.DecodeError as exc:
            self.bad += 1
            log.warning("bad_message key=%s kind=%s error=%s", key, self.kind.__name__, exc)
            return None

    def poll(self) -> M | None:
        """The next decoded message if one is waiting, else None (never blocks)."""
        while self._items:
            key, payload = self._items.popleft()
            msg = self._decode(key, payload)
            if msg is not None:
                return msg
        self._event.clear()
        return None

    async def get(self) -> M:
        """Wait for the next decoded message."""
        while True:
            msg = self.poll()
            if msg is not None:
                return msg
            await self._event.wait()

    def __aiter__(self) -> AsyncIterator[M]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[M]:
        while True:
            yield await self.get()


@dataclass(slots=True)
class DirectStats:
    """Counters of a handler run on Zenoh's thread (:meth:`Bus.on_message`)."""

    received: int = 0
    bad: int = 0
    errors: int = 0


class Publisher:
    """A declared publisher with fixed QoS that puts typed messages as JSON."""

    def __init__(self, zpub: zenoh.Publisher, key: str) -> None:
        self._zpub = zpub
        self.key = key
        self.sent = 0

    def put(self, msg: Message) -> None:
        """Queue one message (non-blocking for DROP streams; BLOCK streams wait for room)."""
        self._zpub.put(encode(msg), encoding=zenoh.Encoding.APPLICATION_JSON)
        self.sent += 1

    def put_raw(self, data: bytes) -> None:
        self._zpub.put(data, encoding=zenoh.Encoding.APPLICATION_JSON)
        self.sent += 1


class Bus:
    """One service's connection to the bus: ``async with Bus(cfg, keys, "planner") as bus``."""

    def __init__(self, cfg: BusConfig, keys: Keys, service: str) -> None:
        self.cfg = cfg
        self.keys = keys
        self.service = service
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    async def __aenter__(self) -> Bus:
        self._loop = asyncio.get_running_loop()
        self.session = await open_session(self.cfg)
        try:
            token = self.session.liveliness().declare_token(self.keys.health(self.service))
            self._entities.append(token)
        except BaseException:
            await self.close()
            raise
        log.info(
            "bus_open service=%s mode=%s connect=%s",
            self.service,
            self.cfg.mode,
            ",".join(self.cfg.connect),
        )
        return self

    async def __aexit__(
        self,
        et: type[BaseException] | None,
        ev: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def close(self) -> None:
        """Undeclare every entity, then close the session (idempotent)."""
        entities, self._entities = self._entities, []
        for ent in reversed(entities):
            try:
                ent.undeclare()
            except Exception as exc:
                log.debug("undeclare_failed error=%s", exc)
        session, self.session = self.session, None
        if session is not None:
            await asyncio.to_thread(session.close)

    def _require(self) -> zenoh.Session:
        if self.session is None:
            raise BusError("bus is not open")
        return self.session

    def publisher(self, key: str, qos: QoS = TELEMETRY) -> Publisher:
        """Declare a publisher on ``key`` with the stream's QoS."""
        zpub = self._require().declare_publisher(
            key,
            congestion_control=qos.congestion,
            priority=qos.priority,
            express=qos.express,
        )
        self._entities.append(zpub)
        return Publisher(zpub, key)

    def subscribe(
        self, key: str, kind: type[M], *, latest: bool = False, maxsize: int = 64
    ) -> Subscription[M]:
        """Subscribe to ``key``; messages are decoded as ``kind`` on the event loop."""
        loop = self._loop
        if loop is None:
            raise BusError("bus is not open")
        sub: Subscription[M] = Subscription(kind, latest=latest, maxsize=maxsize)
        push = sub._push
        call = loop.call_soon_threadsafe

        def on_sample(sample: zenoh.Sample) -> None:
            # Zenoh's thread: hand over and return (try/except: cheaper than suppress()).
            try:  # noqa: SIM105
                call(push, str(sample.key_expr), sample.payload.to_bytes())
            except RuntimeError:  # loop closed during shutdown
                pass

        zsub = self._require().declare_subscriber(key, on_sample)
        sub._zsub = zsub
        self._entities.append(zsub)
        return sub

    def on_message(
        self,
        key: str,
        kind: type[M],
        handler: Callable[[M], None],
        *,
        lock: threading.Lock | None = None,
    ) -> DirectStats:
        """Run ``handler(msg)`` on Zenoh's own thread for every sample of ``key``.

        For the control pipeline only (sensing, planner, actuation's planner input): the
        hand-off of a sample from Zenoh's thread into asyncio costs 0.1-0.4 ms per hop on
        this class of machine, more than all the computing of a hop, and the pipeline has
        four hops. So these handlers run where the sample arrives. The rules: the handler
        is short (microseconds), never blocks and never awaits; it may publish (zenoh's
        ``put`` is thread-safe); whatever state it shares with the event loop is guarded
        by ``lock``, which the loop side takes too. Undecodable samples and handler
        errors are counted and logged, never raised into Zenoh.
        """
        stats = DirectStats()
        guard = lock if lock is not None else threading.Lock()
        dec = msgspec.json.Decoder(kind)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = dec.decode(sample.payload.to_bytes())
            except msgspec.DecodeError as exc:
                stats.bad += 1
                log.warning("bad_message key=%s kind=%s error=%s", key, kind.__name__, exc)
                return
            stats.received += 1
            try:
                with guard:
                    handler(msg)
            except Exception:
                stats.errors += 1
                log.exception("handler_failed key=%s", key)

        self._entities.append(self._require().declare_subscriber(key, on_sample))
        return stats

    def watch_health(self, on_change: Callable[[str, bool], None]) -> None:
        """Call ``on_change(service, alive)`` on the loop for every liveliness change."""
        loop = self._loop
        if loop is None:
            raise BusError("bus is not open")
        prefix = self.keys.prefix + "/health/"

        def on_sample(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).removeprefix(prefix)
            alive = sample.kind == zenoh.SampleKind.PUT
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(on_change, name, alive)

        zsub = (
            self._require()
            .liveliness()
            .declare_subscriber(self.keys.health_all, on_sample, history=True)
        )
        self._entities.append(zsub)
