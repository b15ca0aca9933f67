"""The router process: one Zenoh session in router mode, listening where configured."""

from __future__ import annotations

import asyncio
import logging

from services.common.bus import open_session
from services.config import RobotConfig

log = logging.getLogger(__name__)


async def run(cfg: RobotConfig) -> None:
    """Hold a router session open until cancelled."""
    bus_cfg = cfg.bus.model_copy(update={"mode": "router"})
    session = await open_session(bus_cfg)
    try:
        where = bus_cfg.router_config or ",".join(bus_cfg.listen)
        log.info("router_listening endpoints=%s zid=%s", where, session.info.zid())
        await asyncio.Event().wait()
    finally:
        await asyncio.to_thread(session.close)


__all__ = ["run"]
