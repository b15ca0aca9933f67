"""Firmware in the loop for the whole stack: the simulated vehicle drives the real
firmware's pins (``sim.hil = true``, ``auv up --sim --hil``).

The simulated Arduino (device.py) stands in for the firmware; here the firmware itself
runs, in simavr (services/sim/hil.py, :class:`FirmwareInTheLoop`), and only the vehicle
and its sensors are simulated. Same world, same :class:`~services.sim.physics.Plant` and
:class:`~services.sim.sensors.SensorModel`, same rates as the simulated device:

- the plant steps at ``device.physics_rate_hz`` (200 Hz) with the motor commands read
  back from the firmware's PWM and direction pins, mapped exactly as the simulated device
  maps a MOTORS word (:func:`pwm_to_speed`: ``sign * pwm / 255 * pwm_full_speed_rad_s``,
  zero within the dead band);
- every ``device.sensor_period_ms`` (20 ms) the sensor models are sampled and written to
  the pins (:class:`PinValues`): each sonar's range to the nearest echoing surface in its
  cone with the model's noise and lost echoes (drawn afresh each period; the firmware
  pings in turn and times whatever echo its pin gives), the IMU's specific force and
  rates with noise, the absolute pressure, the encoder pulse rates from the shaft speeds.
  The firmware does its own round-robin timing, filtering and framing, so the bridge
  receives what the real Arduino would send;
- ground truth (:class:`~services.common.messages.SimTruth`) at ``device.truth_rate_hz``,
  ``contact`` latched between two truths. ``watchdog`` is always False here: the
  firmware's trip flag is not visible on the pins (it travels only on the wire, in
  STATUS and SENSORS).

:class:`HilVehicle` is the pure core (time passed in, noise from its seeded generator);
:func:`serve_hil` is the asyncio shell: it starts the harness (``asyncio.to_thread``: it
builds the firmware first), symlinks its pty at ``device.pty_link`` for the bridge,
steps the core in real time and kills the harness on the way out.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.bridge.protocol import NO_ECHO, PWM_MAX
from services.common.messages import SimTruth
from services.sim.config import DeviceConfig, SimConfig
from services.sim.hil import FirmwareInTheLoop, HilError
from services.sim.physics import Plant, State
from services.sim.sensors import ACCEL_LSB_PER_G, G0, GYRO_LSB_PER_DEG_S, SensorModel
from services.sim.world import World, load_world

log = logging.getLogger("services.sim.hil_runner")

Triple = tuple[float, float, float]
TruthCallback = Callable[[SimTruth], None]


def pwm_to_speed(pwm: tuple[int, int, int], dev: DeviceConfig) -> Triple:
    """Motor speed commands (rad/s of the shaft) from signed PWM words (-255..255).

    ``w_k = motor_sign_k * clamp(pwm_k) / 255 * pwm_full_speed_rad_s``, and 0 when
    ``|pwm_k| <= pwm_dead_band``: the mapping of :attr:`SimulatedArduino.motor_cmd`.
    """
    k = dev.pwm_full_speed_rad_s / PWM_MAX
    out = []
    for word, sign in zip(pwm, dev.motor_sign, strict=True):
        w = min(max(word, -PWM_MAX), PWM_MAX)
        out.append(0.0 if abs(w) <= dev.pwm_dead_band else sign * w * k)
    return out[0], out[1], out[2]


@dataclass(frozen=True, slots=True)
class PinValues:
    """Physical values for the firmware's sensor pins (FirmwareInTheLoop.set_sensors).

    ``sonar_m``: measured ranges F, B, L, R, D, U (m; None = no echo); ``accel_m_s2`` and
    ``gyro_rad_s``: specific force and angular rate, FLU body frame; ``pressure_pa``:
    absolute pressure (Pa); ``motor_speed_rad_s``: thrust, steer, ballast shaft speeds.
    """

    sonar_m: tuple[float | None, ...]
    accel_m_s2: Triple
    gyro_rad_s: Triple
    pressure_pa: float
    motor_speed_rad_s: Triple


class HilVehicle:
    """The simulated vehicle behind the real firmware (pure: device time in seconds).

    :meth:`advance` runs the plant to ``t`` with the firmware's motor words;
    :meth:`pins` samples the sensor models; :meth:`take_truth` reports ground truth.
    """

    def __init__(self, cfg: SimConfig, world: World | None = None) -> None:
        self.cfg = cfg
        self.world = world if world is not None else load_world(cfg.world)
        self.plant = Plant(cfg.plant, self.world)
        self.sensor_model = SensorModel(cfg.sensors, cfg.plant, self.world)
        self.rng = np.random.default_rng(cfg.seed)
        self.state: State = self.plant.initial_state()
        self._dt_us = max(1, round(1e6 / cfg.device.physics_rate_hz))
        self._phys_us = 0
        self.pwm: tuple[int, int, int] = (0, 0, 0)
        """The motor words in force (read from the firmware's pins)."""
        self._contact: set[str] = set()

    @property
    def t(self) -> float:
        """Plant time (s)."""
        return self._phys_us / 1e6

    @property
    def motor_cmd(self) -> Triple:
        """Shaft speed commands (rad/s) of the words in force (:func:`pwm_to_speed`)."""
        return pwm_to_speed(self.pwm, self.cfg.device)

    def advance(self, t: float, pwm: tuple[int, int, int]) -> int:
        """Step the plant at the physics rate up to ``t`` (s) with the motor words ``pwm``
        (duty * sign, as read from the pins); returns the number of steps taken."""
        self.pwm = pwm
        cmd = self.motor_cmd
        dt = self._dt_us / 1e6
        target = round(t * 1e6)
        n = 0
        while self._phys_us + self._dt_us <= target:
            self.state = self.plant.step(self.state, cmd, dt)
            if self.state.contact:
                self._contact.update(self.state.contact)
            self._phys_us += self._dt_us
            n += 1
        return n

    def pins(self) -> PinValues:
        """Sensor values now: every reading drawn by the SensorModel's own laws.

        Sonar k: its true range (cone cast) plus ``N(0, sigma_0 + sigma_rel * r)``, lost
        with probability ``sonar_lost_echo_prob``, no echo at or past the maximum range.
        IMU: ``SensorModel.imu`` (noise, bias, int16 saturation) scaled back to SI units,
        which the harness turns into the same register values. Pressure: ``p_atm + rho g
        depth`` plus noise (Pa). Encoders: the shaft speeds (rad/s).
        """
        s, sm, rng = self.state, self.sensor_model, self.rng
        sonar: list[float | None] = []
        for true_m in sm.true_ranges(s):
            _, mm = sm._ping(true_m, rng)
            sonar.append(None if mm == NO_ECHO else mm / 1000.0)
        accel_raw, gyro_raw = sm.imu(s, rng)
        ka = G0 / ACCEL_LSB_PER_G
        kg = math.radians(1.0) / GYRO_LSB_PER_DEG_S
        a = (accel_raw[0] * ka, accel_raw[1] * ka, accel_raw[2] * ka)
        w = (gyro_raw[0] * kg, gyro_raw[1] * kg, gyro_raw[2] * kg)
        return PinValues(
            sonar_m=tuple(sonar),
            accel_m_s2=a,
            gyro_rad_s=w,
            pressure_pa=float(sm.pressure(s, rng)),
            motor_speed_rad_s=s.speed,
        )

    def take_truth(self) -> SimTruth:
        """Ground truth now; ``contact`` is true if the hull touched anything since the
        previous call."""
        s = self.state
        contact = bool(self._contact) or bool(s.contact)
        self._contact.clear()
        return SimTruth(
            t_s=self.t,
            position_m=[s.x, s.y, s.z],
            attitude_rad=[s.roll, s.pitch, s.yaw],
            velocity_m_s=[s.u, s.v, s.w],
            depth_m=s.depth,
            contact=contact,
            world=self.world.source,
            motors_rad_s=list(self.motor_cmd),
            watchdog=False,
        )


def _link(link_path: Path, target: str) -> None:
    """Make ``link_path`` a symlink to ``target``, replacing a stale link atomically."""
    tmp = link_path.with_name(link_path.name + ".tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    tmp.symlink_to(target)
    tmp.replace(link_path)


def _unlink(link_path: Path, target: str) -> None:
    """Remove ``link_path`` if it still points at ``target`` (a newer sim may own it)."""
    with contextlib.suppress(OSError):
        if link_path.is_symlink() and os.readlink(link_path) == target:
            link_path.unlink()


async def serve_hil(
    cfg: SimConfig,
    *,
    world: World | None = None,
    link: str | Path | None = None,
    on_ready: Callable[[str], None] | None = None,
    on_truth: TruthCallback | None = None,
    stop: asyncio.Event | None = None,
    hil: FirmwareInTheLoop | None = None,
) -> None:
    """Run the firmware in the loop with the simulated vehicle until cancelled (or ``stop``).

    ``link`` (default ``cfg.device.pty_link``) is made a symlink to the harness's pty,
    which the bridge opens like the robot's serial port; ``on_ready(path)`` gets the pty
    path. With ``firmware.wait_for_open`` the AVR boots when the bridge first opens it
    (as a Uno resets on open); the firmware repeats HELLO while its host is silent, so a
    bridge that reconnects later is heard too. ``hil`` injects the harness wrapper (tests).
    The harness is killed on the way out, however the run ends.
    """
    vehicle = HilVehicle(cfg, world)
    fil = hil if hil is not None else FirmwareInTheLoop(cfg.firmware)
    link_path = Path(link) if link is not None else cfg.device.pty_link
    port = ""
    try:
        port = await asyncio.to_thread(fil.start)
        if link_path is not None:
            _link(link_path, port)
        log.info("hil pty=%s link=%s world=%s", port, link_path, vehicle.world.source)
        if on_ready is not None:
            on_ready(port)
        async with asyncio.TaskGroup() as tg:
            speed = tg.create_task(_log_speed(fil, cfg.firmware.speed_log_s), name="speed")
            await _step_loop(fil, vehicle, cfg, on_truth, stop)
            speed.cancel()
    finally:
        if link_path is not None and port:
            _unlink(link_path, port)
        # close() waits for the harness to quit (at most ~2 s, then kills it): off the loop,
        # and shielded so a second cancellation cannot leave it running.
        await asyncio.shield(asyncio.to_thread(fil.close))
        log.info("hil harness stopped")


async def _log_speed(fil: FirmwareInTheLoop, every_s: float) -> None:
    """Log the simulated AVR's real-time factor (simulated / wall time) every ``every_s``."""
    prev: tuple[int, int] | None = None
    while True:
        try:
            sim1, wall1 = await asyncio.to_thread(fil.clock)
        except HilError as exc:  # the step loop notices a dead harness; this only logs
            log.warning("hil clock unanswered: %s", exc)
            prev = None
        else:
            if sim1 == 0:  # the AVR is held in reset until the bridge opens the port
                prev = None
            elif prev is not None:
                dw = max(wall1 - prev[1], 1)
                log.info("hil real_time_factor=%.3f over_s=%.1f", (sim1 - prev[0]) / dw, dw / 1e6)
            if sim1:
                prev = (sim1, wall1)
        await asyncio.sleep(every_s if prev is not None else 1.0)


async def _step_loop(
    fil: FirmwareInTheLoop,
    vehicle: HilVehicle,
    cfg: SimConfig,
    on_truth: TruthCallback | None,
    stop: asyncio.Event | None,
) -> None:
    """Step the vehicle in real time: motors from the pins, sensors to the pins, truth."""
    loop = asyncio.get_running_loop()
    dev = cfg.device
    tick = 1.0 / dev.physics_rate_hz
    pins_every = dev.sensor_period_ms / 1000.0
    truth_every = 1.0 / dev.truth_rate_hz
    t0 = loop.time()
    next_pins = next_truth = 0.0
    k = 0
    while stop is None or not stop.is_set():
        now = loop.time() - t0
        vehicle.advance(now, fil.motors())
        if now >= next_pins:
            p = vehicle.pins()
            fil.set_sensors(
                sonar_m=p.sonar_m,
                accel_m_s2=p.accel_m_s2,
                gyro_rad_s=p.gyro_rad_s,
                pressure_pa=p.pressure_pa,
                motor_speed_rad_s=p.motor_speed_rad_s,
            )
            next_pins += pins_every
            if next_pins < now:  # fell behind: no burst of stale updates
                next_pins = now + pins_every
        if on_truth is not None and now >= next_truth:
            on_truth(vehicle.take_truth())
            next_truth = now + truth_every
        k += 1
        delay = t0 + k * tick - loop.time()
        if delay < -1.0:  # far behind (suspended?): do not catch up in a burst
            k = math.ceil((loop.time() - t0) / tick)
            delay = 0.0
        await asyncio.sleep(max(delay, 0.0))
