"""The sensing service: raw SENSORS frames in, the estimated state out.

The whole work is :class:`~services.sensing.estimator.StateEstimator` (pure); this shell
only subscribes and publishes. Frames are taken in order from a small FIFO: the
integrators need every frame, and one update takes a few microseconds.
"""

from __future__ import annotations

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
        frames = bus.subscribe(keys.sensors, SensorFrame, maxsize=16)
        out = bus.publisher(keys.state, PIPELINE)
        async for frame in frames:
            out.put(estimator.update(frame))
