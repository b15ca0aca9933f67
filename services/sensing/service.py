"""The sensing service: raw SENSORS frames in, the estimated state out.

The whole work is :class:`~services.sensing.estimator.StateEstimator` (pure); this shell
only wires it to the bus. Each frame is handled where it arrives, on Zenoh's thread, in
order (:meth:`~services.common.bus.Bus.on_message`): the integrators need every frame, one
update takes a few microseconds, and the hand-off into asyncio would cost more than that.
"""

from __future__ import annotations

import asyncio
import logging

from services.common.bus import PIPELINE, Bus
from services.common.messages import SensorFrame
from services.config import RobotConfig
from services.sensing.estimator import StateEstimator

log = logging.getLogger(__name__)


async def run(cfg: RobotConfig) -> None:
    """Estimate the state from every SENSORS frame until cancelled."""
    keys = cfg.keys
    estimator = StateEstimator(cfg.sensing)
    async with Bus(cfg.bus, keys, "sensing") as bus:
        out = bus.publisher(keys.state, PIPELINE)

        def on_frame(frame: SensorFrame) -> None:
            out.put(estimator.update(frame))

        stats = bus.on_message(keys.sensors, SensorFrame, on_frame)
        try:
            await asyncio.Event().wait()
        finally:
            log.info("frames received=%d bad=%d errors=%d", stats.received, stats.bad, stats.errors)
