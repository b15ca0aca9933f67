"""The bridge service: the serial link to the Arduino (or the simulated robot) on the bus.

- Device -> bus: every SENSORS frame is published at once on ``bridge/sensors`` with the
  host's receive time (``rx_ns``) for end-to-end tracing; STATUS and HELLO update the
  link state published on ``bridge/status``.
- Bus -> device: every ``actuation/command`` becomes one MOTORS frame (its ``ref_seq``
  is the SENSORS frame the command derives from); what was written is published on
  ``bridge/motors``.
- Keep-alive: while actuation is fresh, a HEARTBEAT fills any gap in MOTORS frames; when
  actuation has been silent for ``actuation_stale_s`` the bridge sends neutral MOTORS
  instead, so a dead actuation can never leave the last command running (the device's
  own watchdog is the layer below, for a dead bridge).
- The link itself (wait for HELLO, reconnect with capped backoff) is
  :class:`~services.bridge.transport.Link`.
"""

from __future__ import annotations

import asyncio
import logging
import time

from services.bridge.protocol import (
    Heartbeat,
    Hello,
    Motors,
    ProtocolError,
    ResetCause,
    Sensors,
    Status,
    StatusFlag,
)
from services.bridge.transport import Link
from services.common.bus import PIPELINE, TELEMETRY, Bus, Publisher, Subscription
from services.common.messages import ActuationCommand, BridgeStatus, MotorsSent, SensorFrame
from services.config import RobotConfig

log = logging.getLogger(__name__)

ACTUATION_STALE_S = 0.25
"""Actuation silent this long: the bridge sends neutral MOTORS (s)."""

WATCHDOG_FLAG = int(StatusFlag.WATCHDOG_TRIPPED)


def sensor_message(frame: Sensors, rx_ns: int) -> SensorFrame:
    """The bus message of one SENSORS frame."""
    return SensorFrame(
        seq=frame.seq,
        t_ms=frame.t_ms,
        rx_ns=rx_ns,
        sonar_mm=list(frame.sonar_mm),
        sonar_age_ms=list(frame.sonar_age_ms),
        accel_raw=list(frame.accel),
        gyro_raw=list(frame.gyro),
        pressure_raw=frame.pressure,
        encoders=list(frame.encoders),
        flags=frame.flags,
    )


class Bridge:
    """Link state and the tasks that move frames between the link and the bus."""

    def __init__(self, cfg: RobotConfig, link: Link) -> None:
        self.cfg = cfg
        self.link = link
        self.hello: Hello | None = None
        self.status: Status | None = None
        self.motor_seq = 0
        self.heartbeat_seq = 0
        self.last_tx_s = 0.0
        self.last_cmd_s: float | None = None
        self.bad_commands = 0

    def status_message(self) -> BridgeStatus:
        st, link, hello = self.status, self.link, self.hello
        cause = st.reset_cause if st else hello.reset_cause if hello else 0
        return BridgeStatus(
            connected=link.connected,
            port=self.cfg.bridge.port,
            firmware=(
                f"{self.hello.name} {self.hello.major}.{self.hello.minor}.{self.hello.patch}"
                if self.hello
                else ""
            ),
            frames_rx=link.frames_rx,
            frames_tx=link.frames_tx,
            bad_frames=link.crc_errors + link.framing_errors,
            reconnects=link.reconnects,
            watchdog_tripped=bool(st and st.flags & WATCHDOG_FLAG),
            fw_crc_errors=st.crc_errors if st else 0,
            fw_framing_errors=st.framing_errors if st else 0,
            fw_rx_overruns=st.rx_overruns if st else 0,
            fw_loop_overruns=st.loop_overruns if st else 0,
            fw_reset_cause=cause,
            fw_watchdog_reset=bool(
                st.flags & StatusFlag.WATCHDOG_RESET if st else cause & ResetCause.WATCHDOG
            ),
        )

    async def receive(self, sensors: Publisher, status: Publisher) -> None:
        async for frame in self.link.frames():
            if isinstance(frame, Sensors):
                sensors.put(sensor_message(frame, time.monotonic_ns()))
            elif isinstance(frame, Status):
                tripped = self.status is None or ((frame.flags ^ self.status.flags) & WATCHDOG_FLAG)
                self.status = frame
                if tripped and frame.flags & WATCHDOG_FLAG:
                    log.warning("device_watchdog_tripped flags=%#x", frame.flags)
                status.put(self.status_message())
            elif isinstance(frame, Hello):
                self.hello = frame
                if frame.reset_cause & ResetCause.WATCHDOG:
                    log.warning(
                        "device_reset_by_watchdog reset_cause=%d: the firmware hung and the "
                        "AVR's watchdog restarted it",
                        frame.reset_cause,
                    )
                log.info(
                    "hello firmware=%s version=%d.%d.%d reset_cause=%d period_ms=%d",
                    frame.name,
                    frame.major,
                    frame.minor,
                    frame.patch,
                    frame.reset_cause,
                    frame.sensor_period_ms,
                )
                status.put(self.status_message())

    async def send_motors(
        self, pwm: tuple[int, int, int], ref_seq: int, ref_rx_ns: int, echo: Publisher
    ) -> None:
        self.motor_seq = (self.motor_seq + 1) & 0xFFFF
        frame = Motors(seq=self.motor_seq, ref_seq=ref_seq & 0xFFFF, pwm=pwm)
        if await self.link.send(frame):
            self.last_tx_s = time.monotonic()
            echo.put(
                MotorsSent(
                    motor_seq=frame.seq,
                    ref_seq=frame.ref_seq,
                    pwm=list(pwm),
                    tx_ns=time.monotonic_ns(),
                    ref_rx_ns=ref_rx_ns,
                )
            )

    async def forward(self, sub: Subscription[ActuationCommand], echo: Publisher) -> None:
        async for cmd in sub:
            self.last_cmd_s = time.monotonic()
            try:
                pwm = (int(cmd.pwm[0]), int(cmd.pwm[1]), int(cmd.pwm[2]))
                await self.send_motors(pwm, cmd.seq, cmd.rx_ns, echo)
            except (ProtocolError, IndexError, ValueError) as exc:
                self.bad_commands += 1
                log.error("bad_command pwm=%s error=%s: sending neutral", cmd.pwm, exc)
                await self.send_motors((0, 0, 0), cmd.seq, cmd.rx_ns, echo)

    async def keepalive(self, echo: Publisher) -> None:
        period = self.cfg.bridge.heartbeat_period_s
        while True:
            await asyncio.sleep(period / 2)
            if not self.link.connected:
                continue
            now = time.monotonic()
            stale = self.last_cmd_s is None or now - self.last_cmd_s > ACTUATION_STALE_S
            if stale and now - self.last_tx_s >= period:
                await self.send_motors((0, 0, 0), 0, 0, echo)
            elif now - self.last_tx_s >= period:
                self.heartbeat_seq = (self.heartbeat_seq + 1) & 0xFFFF
                if await self.link.send(Heartbeat(seq=self.heartbeat_seq)):
                    self.last_tx_s = now

    async def report(self, status: Publisher) -> None:
        """Publish the link state every status period, and at once when it goes up or
        down (checked every 50 ms: a reconnect can take less than one period)."""
        period = self.cfg.bridge.status_period_s
        last_sent, was = 0.0, self.link.connected
        while True:
            await asyncio.sleep(0.05)
            now, up = time.monotonic(), self.link.connected
            if up != was or now - last_sent >= period:
                status.put(self.status_message())
                last_sent, was = now, up


async def run(cfg: RobotConfig) -> None:
    """Bridge the serial link and the bus until cancelled."""
    keys = cfg.keys
    log.info("link port=%s baud=%d", cfg.bridge.port, cfg.bridge.baudrate)
    async with Bus(cfg.bus, keys, "bridge") as bus, Link.from_config(cfg.bridge) as link:
        bridge = Bridge(cfg, link)
        sensors = bus.publisher(keys.sensors, PIPELINE)
        status = bus.publisher(keys.bridge_status, TELEMETRY)
        echo = bus.publisher(keys.motors_out, TELEMETRY)
        cmds = bus.subscribe(keys.actuation_command, ActuationCommand, latest=True)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(bridge.receive(sensors, status), name="receive")
            tg.create_task(bridge.forward(cmds, echo), name="forward")
            tg.create_task(bridge.keepalive(echo), name="keepalive")
            tg.create_task(bridge.report(status), name="report")
