"""The planner service: estimated state in, prediction and motor speeds out.

Per state message (50 Hz from the sensor frames): one mission-layer cycle (the chain and
its return/escape logic, :mod:`services.planner.mission`) and one fuzzy evaluation
(:mod:`services.planner.fuzzy`). The command goes out first, the prediction after it,
so telemetry never delays the control path. Nominal task and mode are set over the bus.
"""

from __future__ import annotations

import logging
import threading
from typing import cast

from services.common.bus import PIPELINE, Bus, Subscription
from services.common.messages import (
    EstimatedState,
    MissionRequest,
    Mode,
    PlannerCommand,
    Prediction,
    Task,
)
from services.config import RobotConfig
from services.planner.fuzzy import FuzzyController
from services.planner.mission import Mission

log = logging.getLogger(__name__)


def plan(
    mission: Mission, fuzzy: FuzzyController, st: EstimatedState
) -> tuple[PlannerCommand, Prediction]:
    """One planner cycle for one estimated state (pure given the two cores)."""
    out = mission.update(st.ranges_m, st.t_s)
    q = out.q
    # Rule-base pitch rate is the bow's rate of climb; body pitch rate q (FLU) is bow-down.
    thrust, steer, ballast = fuzzy.evaluate(
        q,
        v=st.surge_m_s,
        depth=st.depth_m,
        yaw_rate=st.rates_rad_s[2],
        pitch_rate=-st.rates_rad_s[1],
    )
    if mission.depth_hold.enabled:
        ballast += mission.hold_ballast(st.depth_m, st.motor_speed_rad_s[2], st.t_s)
    trace = {"seq": st.seq, "t_ms": st.t_ms, "rx_ns": st.rx_ns}
    mode = cast(Mode, out.mode)
    cmd = PlannerCommand(**trace, thrust=thrust, steer=steer, ballast=ballast, mode=mode)
    pred = Prediction(
        **trace,
        q=q.tolist(),
        most=cast(Task, out.most),
        second=cast(Task, out.second),
        nominal=cast(Task, out.nominal),
        mode=mode,
        escape=out.escape,
    )
    return cmd, pred


async def _mission_requests(
    mission: Mission, reqs: Subscription[MissionRequest], lock: threading.Lock
) -> None:
    async for req in reqs:
        try:
            with lock:
                if req.mode is not None:
                    mission.set_mode(req.mode)
                if req.nominal is not None:
                    mission.set_nominal(req.nominal)
        except ValueError as exc:
            log.warning("mission_rejected error=%s", exc)
            continue
        log.info("mission nominal=%s mode=%s", mission.nominal, mission.mode)


async def run(cfg: RobotConfig) -> None:
    """Plan on every estimated state until cancelled.

    The cycle runs where the state arrives, on Zenoh's thread (microseconds of pure
    work; the hand-off into asyncio would cost more), under a lock it shares with the
    mission requests handled on the event loop.
    """
    keys = cfg.keys
    mission = Mission.from_config(cfg.planner)
    fuzzy = FuzzyController.from_config(cfg.planner.fuzzy)
    lock = threading.Lock()
    async with Bus(cfg.bus, keys, "planner") as bus:
        cmd_pub = bus.publisher(keys.planner_command, PIPELINE)
        pred_pub = bus.publisher(keys.prediction, PIPELINE)

        def on_state(st: EstimatedState) -> None:
            cmd, pred = plan(mission, fuzzy, st)
            cmd_pub.put(cmd)
            pred_pub.put(pred)

        bus.on_message(keys.state, EstimatedState, on_state, lock=lock)
        reqs = bus.subscribe(keys.mission, MissionRequest)
        await _mission_requests(mission, reqs, lock)
