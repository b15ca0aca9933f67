"""The actuation service: arbitration, limits and the motor model between the planner
(and the operator) and the bridge.

It publishes on every planner command (on Zenoh's thread, the pipeline's hot path), teleop
message and e-stop request, on every change of the upstream services' liveliness (a
killed planner's token vanishes within milliseconds: neutral at once), and at least every
``TICK_S`` otherwise, so staleness is noticed on time
even when nothing arrives (a hung planner means neutral within ``planner_stale_s`` +
``TICK_S``). Every decision is made by
:func:`~services.actuation.arbitration.arbitrate` (pure); what it returns is exactly what
is published on ``actuation/command``, the only stream the bridge turns into MOTORS frames.
The latched e-stop state is re-published every ``estop_republish_s``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from services.actuation.arbitration import EstopLatch, SpeedRequest, TeleopLease, arbitrate
from services.actuation.motor_model import MotorModel, default_models, load_calibration
from services.common.bus import CONTROL, Bus, Subscription
from services.common.messages import (
    ActuationCommand,
    EstimatedState,
    EstopRequest,
    Mode,
    PlannerCommand,
    TeleopCommand,
)
from services.config import RobotConfig

log = logging.getLogger(__name__)

M = TypeVar("M", EstimatedState, PlannerCommand, TeleopCommand, EstopRequest)

TICK_S = 0.02
"""Period of the staleness check (s); without planner commands actuation publishes at
least every ``2 * TICK_S``."""


def _now() -> float:
    return time.monotonic()


class Actuator:
    """The service's state between wake-ups; :meth:`decide` is one arbitration."""

    def __init__(self, cfg: RobotConfig, models: dict[str, MotorModel]) -> None:
        self.cfg = cfg.actuation
        self.models = models
        self.estop = EstopLatch()
        self.lease = TeleopLease(self.cfg.teleop_ttl_s, self.cfg.teleop_max_ttl_s)
        self.planner: SpeedRequest | None = None
        self.planner_msg: PlannerCommand | None = None
        self.mode: Mode = cfg.planner.mission.mode
        self.state: EstimatedState | None = None
        self.state_s: float | None = None
        self.last_source = ""
        self.last_reason = ""
        self.down: set[str] = set()
        """Upstream services whose liveliness token vanished (kill -9 is seen in ~ms)."""

    def on_health(self, service: str, alive: bool) -> None:
        if service in ("sensing", "planner"):
            if alive:
                self.down.discard(service)
            else:
                self.down.add(service)

    def on_planner(self, msg: PlannerCommand, now: float) -> None:
        self.planner_msg = msg
        self.planner = SpeedRequest(msg.thrust, msg.steer, msg.ballast, now)
        self.mode = msg.mode

    def on_state(self, msg: EstimatedState, now: float) -> None:
        self.state, self.state_s = msg, now

    def decide(self, now: float) -> ActuationCommand:
        """Arbitrate at ``now`` and return the bus message to publish."""
        st = self.state
        res = arbitrate(
            self.cfg,
            self.models,
            now_s=now,
            mode=self.mode,
            estop=self.estop,
            teleop=self.lease.request,
            planner=self.planner,
            sensing_s=self.state_s,
            depth_m=st.depth_m if st is not None else None,
            down=self.down,
        )
        ref = self.planner_msg if res.source == "auto" and self.planner_msg else st
        msg = res.to_message(ref.seq, ref.t_ms, ref.rx_ns) if ref is not None else res.to_message()
        if (res.source, res.reason) != (self.last_source, self.last_reason):
            log.info("command source=%s reason=%r pwm=%s", res.source, res.reason, list(res.pwm))
            self.last_source, self.last_reason = res.source, res.reason
        return msg


def restore_estop(latch: EstopLatch, path: Path | None, now: float) -> None:
    """Re-engage an e-stop that was latched when this service last stopped or died."""
    if path is None or not path.exists():
        return
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        # An unreadable record must not clear a stop: fail safe.
        saved = {"engaged": True, "source": "actuation", "reason": f"unreadable {path}: {exc}"}
    if saved.get("engaged"):
        latch.engage(
            now,
            str(saved.get("source", "")),
            f"{saved.get('reason', '')} (restored after restart)".strip(),
        )
        log.warning("estop_restored file=%s reason=%r", path, latch.reason)


def save_estop(latch: EstopLatch, path: Path) -> None:
    """Record the latch atomically (write then rename)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(
        json.dumps({"engaged": latch.engaged, "source": latch.source, "reason": latch.reason})
    )
    tmp.replace(path)


def load_models(cfg: RobotConfig) -> dict[str, MotorModel]:
    path = cfg.actuation.calibration_file
    return dict(load_calibration(path)) if path is not None else dict(default_models())


async def run(cfg: RobotConfig) -> None:
    """Arbitrate and publish motor commands until cancelled.

    The planner's commands are arbitrated and published where they arrive, on Zenoh's
    thread (the control pipeline's hot path, :meth:`Bus.on_message`); everything else
    (teleop, e-stop, liveliness, the staleness tick) runs on the event loop. One lock
    guards the arbiter's state between the two.
    """
    keys = cfg.keys
    act = Actuator(cfg, load_models(cfg))
    lock = threading.Lock()
    estop_file = cfg.actuation.estop_state_file
    restore_estop(act.estop, estop_file, _now())
    async with Bus(cfg.bus, keys, "actuation") as bus:
        out = bus.publisher(keys.actuation_command, CONTROL)
        estop_out = bus.publisher(keys.estop, CONTROL)
        wake = asyncio.Event()
        last_publish = [0.0]

        def publish(now: float) -> None:  # with the lock held
            out.put(act.decide(now))
            last_publish[0] = now

        def on_planner(msg: PlannerCommand) -> None:  # Zenoh's thread, lock held
            now = _now()
            act.on_planner(msg, now)
            publish(now)

        bus.on_message(keys.planner_command, PlannerCommand, on_planner, lock=lock)
        bus.on_message(keys.state, EstimatedState, lambda m: act.on_state(m, _now()), lock=lock)
        teleop = bus.subscribe(keys.teleop, TeleopCommand, maxsize=32)
        estop_req = bus.subscribe(keys.estop_request, EstopRequest, maxsize=32)

        def on_health(service: str, alive: bool) -> None:
            with lock:
                act.on_health(service, alive)
            if not alive:
                log.warning("upstream_down service=%s", service)
            wake.set()

        bus.watch_health(on_health)

        def publish_estop() -> None:
            with lock:
                msg = act.estop.to_message()
            estop_out.put(msg)

        async def pump(sub: Subscription[M], handle: Callable[[M, float], None]) -> None:
            async for msg in sub:
                with lock:
                    handle(msg, _now())
                wake.set()

        def on_teleop(msg: TeleopCommand, now: float) -> None:
            res = act.lease.handle(msg, now)
            if not res.accepted:
                log.info("teleop_refused client=%s reason=%s", msg.client, res.reason)

        def on_estop(msg: EstopRequest, now: float) -> None:
            changed = (
                act.estop.engage(now, msg.source, msg.reason)
                if msg.engage
                else act.estop.clear(now)
            )
            if changed and estop_file is not None:
                # Tiny write, but off the loop all the same; ordered by the one writer task.
                persist.put_nowait(None)
            if changed:
                log.warning(
                    "estop engaged=%s source=%s reason=%r",
                    act.estop.engaged,
                    msg.source,
                    msg.reason,
                )

        async def control() -> None:
            """Publish at once on operator input and liveliness changes, and at least
            every TICK_S, so a silent planner turns into neutral on time."""
            while True:
                woken = False
                try:
                    async with asyncio.timeout(TICK_S):
                        await wake.wait()
                        woken = True
                except TimeoutError:
                    pass
                wake.clear()
                now = _now()
                with lock:
                    # Two periods: at 50 Hz the planner's own commands come every 20 ms;
                    # a tick between them would re-send a decision with an old trace.
                    if woken or now - last_publish[0] >= 2 * TICK_S:
                        publish(now)
                if woken:
                    publish_estop()

        persist: asyncio.Queue[None] = asyncio.Queue()

        async def estop_writer() -> None:
            while True:
                await persist.get()
                if estop_file is not None:
                    with lock:
                        snapshot = EstopLatch()
                        snapshot.engaged = act.estop.engaged
                        snapshot.source, snapshot.reason = act.estop.source, act.estop.reason
                    await asyncio.to_thread(save_estop, snapshot, estop_file)

        async def estop_beacon() -> None:
            while True:
                publish_estop()
                await asyncio.sleep(cfg.actuation.estop_republish_s)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(pump(teleop, on_teleop), name="teleop")
            tg.create_task(pump(estop_req, on_estop), name="estop")
            tg.create_task(control(), name="control")
            tg.create_task(estop_beacon(), name="estop-beacon")
            tg.create_task(estop_writer(), name="estop-writer")
