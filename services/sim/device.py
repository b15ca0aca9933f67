"""The simulated Arduino: the firmware's behaviour over the real wire protocol.

:class:`SimulatedArduino` is the pure core: bytes and the device time in, bytes out. It
boots with HELLO, sends SENSORS every sensor period (20 ms) and STATUS every second and at
once when a flag changes, applies MOTORS (PWM words clamped to -255..255, mapped to motor
speed commands speed = sign * pwm / 255 * 30 rad/s, zero inside the dead band), counts a
HEARTBEAT or MOTORS as host activity, and stops the motors and raises flag bit 0 after
300 ms of host silence until a fresh MOTORS frame arrives. Flag bit 5 (simulated) is always
set. Bad frames are counted, never acted on. Inside, it steps the plant (physics.py) at a
fixed rate and samples the sensors (sensors.py).

The asyncio shells :func:`serve_pty` (a pseudo-terminal: the bridge opens its slave path
with pyserial) and :func:`serve_tcp` (``socket://host:port``) run the core in real time.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import math
import os
import termios
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.bridge.protocol import (
    PWM_MAX,
    Decoder,
    Frame,
    Heartbeat,
    Hello,
    Motors,
    StatusFlag,
    encode,
)
from services.bridge.protocol import Status as StatusFrame
from services.common.messages import SimTruth
from services.sim.config import SimConfig
from services.sim.physics import Plant, State
from services.sim.sensors import SensorModel, SonarState
from services.sim.world import World, load_world

log = logging.getLogger("services.sim.device")

FIRMWARE_VERSION = (1, 0, 0)
RESET_POWER_ON = 1
RESET_EXTERNAL = 2


class SimulatedArduino:
    """Pure core of the simulated robot; times are device seconds since boot.

    Call :meth:`advance` with the current time to run the plant and collect the frames
    it sends; call :meth:`feed` with bytes from the host (it advances first). Both return
    the bytes to write to the host. The first call returns HELLO.
    """

    def __init__(self, cfg: SimConfig, world: World | None = None) -> None:
        self.cfg = cfg
        self.world = world if world is not None else load_world(cfg.world)
        self.plant = Plant(cfg.plant, self.world)
        self.sensor_model = SensorModel(cfg.sensors, cfg.plant, self.world)
        self.rng = np.random.default_rng(cfg.seed)
        self.state: State = self.plant.initial_state()
        self.sonar = SonarState()
        d = cfg.device
        self._dt_us = max(1, round(1e6 / d.physics_rate_hz))
        self._dt = self._dt_us / 1e6
        self._period_us = d.sensor_period_ms * 1000
        self._status_us = d.status_period_ms * 1000
        self._wd_us = d.watchdog_ms * 1000
        self._k_pwm = d.pwm_full_speed_rad_s / PWM_MAX
        self._phys_us = 0
        self._clock_us = 0
        self._next_sensors_us = self._period_us
        self._next_status_us = self._status_us
        self._last_host_us = 0
        self._decoder = Decoder()
        self.pwm: tuple[int, int, int] = (0, 0, 0)
        """PWM words in force (after clamping and the watchdog)."""
        self.flags = int(StatusFlag.SIMULATED)
        self.seq = 0
        self.last_motor_seq = 0
        self.reset_cause = RESET_POWER_ON
        self._contact_latch: set[str] = set()
        self._out = bytearray(self.hello())

    # -------------------------------------------------------------------- frames
    def hello(self) -> bytes:
        """The HELLO frame this device sends at boot."""
        d = self.cfg.device
        return encode(
            Hello(
                d.firmware_name,
                *FIRMWARE_VERSION,
                self.reset_cause,
                d.sensor_period_ms,
                d.watchdog_ms,
            )
        )

    def reboot(self, reset_cause: int = RESET_EXTERNAL) -> bytes:
        """Firmware reset (as a real Uno on port open): counters, motors and sequence numbers
        start over and HELLO is sent; the simulated vehicle stays where it is."""
        self.reset_cause = reset_cause
        self._decoder = Decoder()
        self.pwm = (0, 0, 0)
        self.flags = int(StatusFlag.SIMULATED)
        self.seq = 0
        self.last_motor_seq = 0
        self._last_host_us = self._clock_us
        return self.hello()

    def _status(self, t_us: int) -> bytes:
        dec = self._decoder
        return encode(
            StatusFrame(
                t_ms=(t_us // 1000) & 0xFFFF_FFFF,
                flags=self.flags,
                crc_errors=dec.crc_errors & 0xFFFF,
                framing_errors=dec.framing_errors & 0xFFFF,
                rx_overruns=0,
                loop_overruns=0,
                last_motor_seq=self.last_motor_seq & 0xFFFF,
                reset_cause=self.reset_cause,
                frames_ok=dec.frames_ok & 0xFFFF,
            )
        )

    def _set_flag(self, bit: int, on: bool, t_us: int) -> None:
        new = self.flags | bit if on else self.flags & ~bit
        if new != self.flags:
            self.flags = new
            self._out += self._status(t_us)

    @property
    def motor_cmd(self) -> tuple[float, float, float]:
        """Motor speed commands (rad/s) from the PWM words: sign * pwm / 255 * full speed,
        zero for |pwm| within the dead band."""
        d = self.cfg.device
        out = []
        for pwm, sign in zip(self.pwm, d.motor_sign, strict=True):
            out.append(0.0 if abs(pwm) <= d.pwm_dead_band else sign * pwm * self._k_pwm)
        return out[0], out[1], out[2]

    @property
    def watchdog_tripped(self) -> bool:
        return bool(self.flags & StatusFlag.WATCHDOG_TRIPPED)

    @property
    def crc_errors(self) -> int:
        return self._decoder.crc_errors

    @property
    def framing_errors(self) -> int:
        return self._decoder.framing_errors

    @property
    def frames_ok(self) -> int:
        return self._decoder.frames_ok

    # ---------------------------------------------------------------------- time
    def _check_watchdog(self, t_us: int) -> None:
        if not self.watchdog_tripped and t_us - self._last_host_us >= self._wd_us:
            self.pwm = (0, 0, 0)
            self._set_flag(StatusFlag.WATCHDOG_TRIPPED, True, t_us)

    def advance(self, t: float) -> bytes:
        """Run the device up to time ``t`` (s since boot): physics steps, watchdog,
        SENSORS and STATUS frames. Returns the bytes sent meanwhile (time never goes back)."""
        target = max(round(t * 1e6), self._clock_us)
        sm = self.sensor_model
        while self._phys_us + self._dt_us <= target:
            cmd = self.motor_cmd
            self.state = self.plant.step(self.state, cmd, self._dt)
            if self.state.contact:
                self._contact_latch.update(self.state.contact)
            self._phys_us += self._dt_us
            self._check_watchdog(self._phys_us)
            while self._next_sensors_us <= self._phys_us:
                ts = self._next_sensors_us / 1e6
                ranges = sm.true_ranges(self.state)
                self.sonar = sm.advance_sonars(self.sonar, ts, ranges, self.rng)
                frame = sm.frame(self.state, self.sonar, self.seq, ts, self.flags, self.rng)
                self._out += encode(frame)
                self.seq = (self.seq + 1) & 0xFFFF
                self._next_sensors_us += self._period_us
            while self._next_status_us <= self._phys_us:
                self._out += self._status(self._next_status_us)
                self._next_status_us += self._status_us
        self._clock_us = target
        self._check_watchdog(target)
        out = bytes(self._out)
        self._out.clear()
        return out

    def feed(self, data: bytes, t: float) -> bytes:
        """Bytes from the host received at time ``t`` (s): advance to ``t``, then act on
        every valid frame. Returns the bytes sent up to then."""
        out = self.advance(t)
        for frame in self._decoder.feed(data):
            self._handle(frame)
        if self._out:
            out += bytes(self._out)
            self._out.clear()
        return out

    def _handle(self, frame: Frame) -> None:
        now = self._clock_us
        if isinstance(frame, Motors):
            self.pwm = (
                min(max(frame.pwm[0], -PWM_MAX), PWM_MAX),
                min(max(frame.pwm[1], -PWM_MAX), PWM_MAX),
                min(max(frame.pwm[2], -PWM_MAX), PWM_MAX),
            )
            self.last_motor_seq = frame.seq
            self._last_host_us = now
            self._set_flag(StatusFlag.WATCHDOG_TRIPPED, False, now)
        elif isinstance(frame, Heartbeat):
            self._last_host_us = now
        # HELLO / SENSORS / STATUS from the host are valid frames with no effect.

    # --------------------------------------------------------------------- truth
    def take_truth(self) -> SimTruth:
        """Ground truth now; ``contact`` is true if the hull touched anything since the
        previous call (so a short bump between two calls is not missed)."""
        s = self.state
        contact = bool(self._contact_latch) or bool(s.contact)
        self._contact_latch.clear()
        return SimTruth(
            t_s=self._phys_us / 1e6,
            position_m=[s.x, s.y, s.z],
            attitude_rad=[s.roll, s.pitch, s.yaw],
            velocity_m_s=[s.u, s.v, s.w],
            depth_m=s.depth,
            contact=contact,
            world=self.world.source,
            motors_rad_s=list(self.motor_cmd),
            watchdog=self.watchdog_tripped,
        )


# ------------------------------------------------------------------------ shells
TruthCallback = Callable[[SimTruth], None]


async def _run(
    dev: SimulatedArduino,
    write: Callable[[bytes], None],
    t0: float,
    on_truth: TruthCallback | None,
    stop: asyncio.Event | None,
    on_tick: Callable[[float], None] | None = None,
) -> None:
    """Step the device in real time (one physics period per tick) until ``stop``;
    ``on_tick(now)`` runs first in every tick."""
    loop = asyncio.get_running_loop()
    tick = 1.0 / dev.cfg.device.physics_rate_hz
    truth_every = 1.0 / dev.cfg.device.truth_rate_hz
    next_truth = 0.0
    k = 0
    while stop is None or not stop.is_set():
        now = loop.time() - t0
        if on_tick is not None:
            on_tick(now)
        out = dev.advance(now)
        if out:
            write(out)
        if on_truth is not None and now >= next_truth:
            on_truth(dev.take_truth())
            next_truth = now + truth_every
        k += 1
        delay = t0 + k * tick - loop.time()
        if delay < -1.0:  # far behind (suspended?): do not try to catch up in a burst
            k = math.ceil((loop.time() - t0) / tick)
            delay = 0.0
        await asyncio.sleep(max(delay, 0.0))


@dataclass(slots=True)
class _Boot:
    """A pending reboot of the pty shell: HELLO to send once the bootloader is done."""

    until: float = -1.0
    hello: bytes = b""


_SENTINEL_SPEED = termios.B50
"""Line speed the simulator leaves on its pty: a host that opens the port changes it."""

_PTY_BACKLOG = 1024
"""Bytes left unread on the pseudo-terminal's slave side after which they are dropped, as
a UART with nobody listening loses them (so a bridge that opens late gets fresh frames)."""


async def serve_pty(
    cfg: SimConfig,
    *,
    world: World | None = None,
    link: str | Path | None = None,
    on_ready: Callable[[str], None] | None = None,
    on_truth: TruthCallback | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """Serve the simulated robot on a new pseudo-terminal until cancelled (or ``stop``).

    ``on_ready(path)`` gets the slave's path (open it with pyserial at any baud rate);
    ``link`` (default ``cfg.device.pty_link``) is made a symlink to it while serving.
    ``on_truth`` receives :class:`SimTruth` at ``truth_rate_hz``.

    With ``reset_on_open`` the device reboots when a host opens the port (seen as a change
    of the pty's line speed, which the simulator then marks again), stays silent for
    ``boot_delay_ms`` (a real Uno's bootloader; pyserial also flushes its input on open)
    and sends HELLO; the vehicle keeps its state."""
    dev = SimulatedArduino(cfg, world)
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline until the bridge opens it
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    link_path = Path(link) if link is not None else cfg.device.pty_link
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    reset_on_open = cfg.device.reset_on_open
    boot_delay = cfg.device.boot_delay_ms / 1000.0
    booting = _Boot()

    def mark_speed() -> None:
        attrs = termios.tcgetattr(slave)
        attrs[4] = attrs[5] = _SENTINEL_SPEED
        termios.tcsetattr(slave, termios.TCSANOW, attrs)

    def tick(now: float) -> None:
        # A host opening the port sets its speed (pyserial always does): reset like an Uno.
        if reset_on_open:
            attrs = termios.tcgetattr(slave)
            if attrs[4] != _SENTINEL_SPEED or attrs[5] != _SENTINEL_SPEED:
                mark_speed()
                dev.advance(now)
                booting.hello = dev.reboot()
                booting.until = now + boot_delay
                log.info("pty opened by host: reboot, hello in %.0f ms", boot_delay * 1e3)
        if booting.hello and now >= booting.until:
            hello = booting.hello
            booting.hello = b""
            send(hello)

    def send(data: bytes) -> None:
        waiting = int.from_bytes(fcntl.ioctl(slave, termios.FIONREAD, b"\0\0\0\0"), "little")
        if waiting > _PTY_BACKLOG:
            termios.tcflush(slave, termios.TCIFLUSH)
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(master, data)

    def write(data: bytes) -> None:
        if not booting.hello:  # silent while the bootloader runs
            send(data)

    def readable() -> None:
        try:
            data = os.read(master, 4096)
        except OSError:
            return
        now = loop.time() - t0
        if booting.hello:
            dev.advance(now)  # the bootloader drops what the host sends
            return
        if data:
            out = dev.feed(data, now)
            if out:
                write(out)

    if reset_on_open:
        mark_speed()
    try:
        if link_path is not None:
            tmp = link_path.with_name(link_path.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(path)
            tmp.replace(link_path)
        loop.add_reader(master, readable)
        log.info("pty path=%s link=%s world=%s", path, link_path, dev.world.source)
        if on_ready is not None:
            on_ready(path)
        await _run(dev, write, t0, on_truth, stop, tick)
    finally:
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)
        if link_path is not None and link_path.is_symlink():
            with contextlib.suppress(OSError):
                if os.readlink(link_path) == path:
                    link_path.unlink()


async def serve_tcp(
    cfg: SimConfig,
    host: str | None = None,
    port: int | None = None,
    *,
    world: World | None = None,
    on_ready: Callable[[str, int], None] | None = None,
    on_truth: TruthCallback | None = None,
    stop: asyncio.Event | None = None,
) -> None:
    """Serve the simulated robot on TCP (pyserial ``socket://host:port``) until cancelled.

    One host at a time (a new connection replaces the old); each connection reboots the
    firmware as a real Uno resets on port open (silence for ``boot_delay_ms``, then HELLO
    with reset cause external), while the vehicle keeps its state. ``port`` 0 picks a free
    port; ``on_ready(host, port)`` gets the bound address."""
    dev = SimulatedArduino(cfg, world)
    host = host if host is not None else cfg.device.tcp_host
    port = port if port is not None else cfg.device.tcp_port
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    current: list[asyncio.StreamWriter] = []

    def write(data: bytes) -> None:
        for w in current:
            if not w.is_closing():
                w.write(data)

    boot_delay = cfg.device.boot_delay_ms / 1000.0
    booting = _Boot()

    def tick(now: float) -> None:
        if booting.hello and now >= booting.until:
            hello, booting.hello = booting.hello, b""
            write(hello)

    def send(data: bytes) -> None:
        if not booting.hello:  # silent while the bootloader runs
            write(data)

    async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        for old in current:
            old.close()
        current[:] = [writer]
        now = loop.time() - t0
        dev.advance(now)
        # pyserial drains the socket on open: HELLO after a boot delay, as on the pty.
        booting.hello, booting.until = dev.reboot(), now + boot_delay
        log.info("tcp client=%s", writer.get_extra_info("peername"))
        try:
            while data := await reader.read(4096):
                now = loop.time() - t0
                if booting.hello:
                    dev.advance(now)
                    continue
                out = dev.feed(data, now)
                if out:
                    send(out)
        except ConnectionError:
            pass
        finally:
            if writer in current:
                current.remove(writer)
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()

    server = await asyncio.start_server(client, host, port)
    try:
        bound = server.sockets[0].getsockname()
        log.info("tcp listen=%s:%s world=%s", bound[0], bound[1], dev.world.source)
        if on_ready is not None:
            on_ready(bound[0], bound[1])
        await _run(dev, send, t0, on_truth, stop, tick)
    finally:
        for w in current:
            w.close()
        server.close()
        await server.wait_closed()
