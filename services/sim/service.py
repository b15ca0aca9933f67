"""The simulated robot as a service: the simulated Arduino on a serial link, ground truth
on the bus.

It stands where the Arduino and the hardware stand: the bridge opens its pseudo-terminal
(``sim.device.pty_link``, a stable symlink to the pty) or its TCP socket (pyserial
``socket://host:port``, when no pty link is configured, as in docker compose) exactly as
it would open ``/dev/ttyUSB0``. Ground truth (pose, contact, world file) is published on
``sim/truth`` at ``sim.device.truth_rate_hz``, for the dashboard and the tests only: no
other service subscribes to it.

With ``sim.hil`` (``auv up --sim --hil``) the real firmware runs in simavr behind the pty
instead of the simulated Arduino, and the simulated vehicle drives its pins
(services/sim/hil_runner.py); the bridge's side is unchanged.
"""

from __future__ import annotations

import logging

from services.common.bus import BULK, Bus
from services.common.messages import SimTruth
from services.config import RobotConfig
from services.sim.device import serve_pty, serve_tcp
from services.sim.hil_runner import serve_hil
from services.sim.world import load_world

log = logging.getLogger(__name__)


async def run(cfg: RobotConfig) -> None:
    """Serve the simulated robot until cancelled."""
    keys = cfg.keys
    world = load_world(cfg.sim.world)
    dev = cfg.sim.device
    log.info("world path=%s", cfg.sim.world)
    async with Bus(cfg.bus, keys, "sim") as bus:
        truth = bus.publisher(keys.sim_truth, BULK)

        def on_truth(t: SimTruth) -> None:
            truth.put(t)

        if cfg.sim.hil:
            await serve_hil(
                cfg.sim,
                world=world,
                link=dev.pty_link,
                on_truth=on_truth,
                on_ready=lambda path: log.info("firmware in the loop pty=%s", path),
            )
        elif dev.pty_link is not None:
            await serve_pty(
                cfg.sim,
                world=world,
                link=dev.pty_link,
                on_truth=on_truth,
                on_ready=lambda path: log.info("serving pty=%s link=%s", path, dev.pty_link),
            )
        else:
            await serve_tcp(
                cfg.sim,
                world=world,
                on_truth=on_truth,
                on_ready=lambda host, port: log.info("serving url=socket://%s:%d", host, port),
            )
