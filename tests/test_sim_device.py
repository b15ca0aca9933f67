"""The simulated Arduino: pure core driven with explicit times, then over a real pty and TCP."""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path

import pytest
import serial

from services.bridge.protocol import (
    Decoder,
    Frame,
    Heartbeat,
    Hello,
    Motors,
    Sensors,
    Status,
    StatusFlag,
    encode,
)
from services.sim.config import SimConfig
from services.sim.device import SimulatedArduino, serve_pty, serve_tcp


def decode(data: bytes) -> list[Frame]:
    return Decoder().feed(data)


def sensors_of(frames: list[Frame]) -> list[Sensors]:
    return [f for f in frames if isinstance(f, Sensors)]


def status_of(frames: list[Frame]) -> list[Status]:
    return [f for f in frames if isinstance(f, Status)]


def test_boot_hello_and_sensor_rate() -> None:
    dev = SimulatedArduino(SimConfig())
    frames = decode(dev.advance(0.0))
    assert len(frames) == 1 and isinstance(frames[0], Hello)
    hello = frames[0]
    assert (hello.name, hello.sensor_period_ms, hello.watchdog_ms) == ("auv-sim", 20, 300)
    frames = decode(dev.advance(1.0))
    sensors = sensors_of(frames)
    assert len(sensors) == 50
    assert [s.seq for s in sensors] == list(range(50))
    assert [s.t_ms for s in sensors] == list(range(20, 1001, 20))
    assert all(s.flags & StatusFlag.SIMULATED for s in sensors)
    assert len(status_of(frames)) == 2  # watchdog trip at 0.3 s + periodic at 1 s


def test_watchdog_zeros_motors_300_ms_after_last_heartbeat_and_recovers() -> None:
    dev = SimulatedArduino(SimConfig())
    dev.advance(0.0)
    dev.feed(encode(Motors(seq=1, ref_seq=0, pwm=(200, -100, 0))), 0.1)
    assert dev.pwm == (200, -100, 0)
    assert dev.motor_cmd == pytest.approx((200 / 255 * 30, -100 / 255 * 30, 0.0))
    for k in range(1, 6):  # heartbeats every 100 ms keep it alive
        dev.feed(encode(Heartbeat(seq=k)), 0.1 + 0.1 * k)
    assert not dev.watchdog_tripped and dev.pwm == (200, -100, 0)
    last = 0.6
    dev.advance(last + 0.295)
    assert not dev.watchdog_tripped and dev.pwm == (200, -100, 0)
    out = decode(dev.advance(last + 0.300))
    assert dev.watchdog_tripped and dev.pwm == (0, 0, 0) and dev.motor_cmd == (0.0, 0.0, 0.0)
    status = status_of(out)
    assert len(status) == 1 and status[0].flags & StatusFlag.WATCHDOG_TRIPPED
    sensors = sensors_of(decode(dev.advance(1.2)))
    assert all(s.flags & StatusFlag.WATCHDOG_TRIPPED for s in sensors)
    # A heartbeat alone does not clear it; a fresh MOTORS frame does (and STATUS says so).
    dev.feed(encode(Heartbeat(seq=9)), 1.25)
    assert dev.watchdog_tripped
    out = decode(dev.feed(encode(Motors(seq=2, ref_seq=5, pwm=(50, 0, -300 + 45))), 1.3))
    assert not dev.watchdog_tripped and dev.pwm == (50, 0, -255)
    status = status_of(out)
    assert status and not status[-1].flags & StatusFlag.WATCHDOG_TRIPPED
    assert status[-1].last_motor_seq == 2


def test_dead_band_and_motor_sign() -> None:
    cfg = SimConfig.model_validate({"device": {"pwm_dead_band": 10, "motor_sign": (1, -1, 1)}})
    dev = SimulatedArduino(cfg)
    dev.feed(encode(Motors(seq=1, ref_seq=0, pwm=(10, 255, -11))), 0.0)
    assert dev.motor_cmd == pytest.approx((0.0, -30.0, -11 / 255 * 30))


def test_bad_frames_counted_never_acted_on() -> None:
    dev = SimulatedArduino(SimConfig())
    good = bytearray(encode(Motors(seq=1, ref_seq=0, pwm=(100, 0, 0))))
    good[3] ^= 0x01  # corrupt a payload byte: CRC mismatch
    dev.feed(bytes(good) + b"\x05\x01\x02\x00" + b"\xff" * 100 + b"\x00", 0.05)
    assert dev.pwm == (0, 0, 0)
    assert dev.crc_errors == 1 and dev.framing_errors >= 1
    out = decode(dev.advance(1.0))
    st = status_of(out)[-1]
    assert st.crc_errors == 1 and st.framing_errors == dev.framing_errors


def test_thrust_moves_the_robot_and_truth_reports_it() -> None:
    dev = SimulatedArduino(SimConfig())
    x0 = dev.state.x
    t = 0.0
    for k in range(100):  # 10 s of full thrust with MOTORS every 100 ms
        t = 0.1 * k
        dev.feed(encode(Motors(seq=k, ref_seq=0, pwm=(255, 0, 0))), t)
    dev.advance(t + 0.1)
    truth = dev.take_truth()
    assert truth.position_m[0] - x0 > 1.5  # ~0.28 m/s after a ~3 s rise
    assert truth.velocity_m_s[0] == pytest.approx(0.2818, abs=0.01)
    enc = sensors_of(decode(dev.advance(t + 0.12)))[-1].encoders
    assert enc[0] > 48 * 40  # ~45 turns of the thrust shaft in 10 s


def test_seeded_devices_repeat() -> None:
    def run(seed: int) -> bytes:
        dev = SimulatedArduino(SimConfig(seed=seed))
        out = dev.advance(0.0)
        out += dev.feed(encode(Motors(seq=1, ref_seq=0, pwm=(120, -60, 0))), 0.05)
        return out + dev.advance(2.0)

    assert run(3) == run(3)
    assert run(3) != run(4)


# ----------------------------------------------------------------- real links
@contextlib.contextmanager
def running(
    coro_factory: Callable[[asyncio.Event], Awaitable[None]], ready: threading.Event
) -> Iterator[None]:
    """Run an asyncio server in a thread until the block ends, then stop and join it."""
    stop_holder: dict[str, object] = {}

    def main() -> None:
        async def go() -> None:
            stop = asyncio.Event()
            stop_holder["stop"] = stop
            stop_holder["loop"] = asyncio.get_running_loop()
            await coro_factory(stop)

        asyncio.run(go())

    th = threading.Thread(target=main, name="sim-device", daemon=True)
    th.start()
    try:
        assert ready.wait(10.0), "simulated device did not start"
        yield
    finally:
        loop = stop_holder.get("loop")
        stop = stop_holder.get("stop")
        if isinstance(loop, asyncio.AbstractEventLoop) and isinstance(stop, asyncio.Event):
            loop.call_soon_threadsafe(stop.set)
        th.join(10.0)
        assert not th.is_alive(), "simulated device thread did not stop"


def read_for(port: serial.Serial, seconds: float) -> list[Frame]:
    dec = Decoder()
    frames: list[Frame] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        frames += dec.feed(port.read(4096))
    return frames


def test_pty_hello_then_sensors_at_50_hz(tmp_path: Path) -> None:
    ready = threading.Event()
    info: dict[str, str] = {}
    link = tmp_path / "arduino"

    def on_ready(path: str) -> None:
        info["path"] = path
        ready.set()

    with running(
        lambda stop: serve_pty(SimConfig(), link=link, on_ready=on_ready, stop=stop), ready
    ):
        assert link.is_symlink() and os.readlink(link) == info["path"]
        with serial.serial_for_url(str(link), baudrate=115200, timeout=0.05) as port:
            frames = read_for(port, 0.3)
            # Opening the port reboots the device (as an Uno): silence, then HELLO first.
            assert isinstance(frames[0], Hello) and frames[0].reset_cause == 2
            port.write(encode(Motors(seq=1, ref_seq=0, pwm=(255, 0, 0))))
            t0 = time.monotonic()
            window = read_for(port, 1.0)
            n = len(sensors_of(window))
            assert 45 <= n <= 55, f"{n} SENSORS frames in 1 s"
            st = status_of(window)
            assert st and st[-1].last_motor_seq == 1
            assert time.monotonic() - t0 < 2.0
        # Reopening resets it again (a bridge reconnect sees a fresh HELLO).
        with serial.serial_for_url(info["path"], baudrate=115200, timeout=0.05) as port:
            frames = read_for(port, 0.3)
            assert isinstance(frames[0], Hello)
    assert not link.exists()


def test_tcp_socket_url() -> None:
    ready = threading.Event()
    info: dict[str, int] = {}

    def on_ready(host: str, port: int) -> None:
        info["port"] = port
        ready.set()

    with running(
        lambda stop: serve_tcp(SimConfig(), "127.0.0.1", 0, on_ready=on_ready, stop=stop), ready
    ):
        url = f"socket://127.0.0.1:{info['port']}"
        with serial.serial_for_url(url, timeout=0.05) as port:
            frames = read_for(port, 0.5)
            assert isinstance(frames[0], Hello) and frames[0].reset_cause == 2
            assert 15 <= len(sensors_of(frames)) <= 22  # 0.5 s minus the 100 ms boot delay
            port.write(encode(Heartbeat(seq=1)))
            port.write(encode(Motors(seq=7, ref_seq=0, pwm=(0, 0, 0))))
            frames = read_for(port, 1.1)
            st = status_of(frames)
            assert st and st[-1].last_motor_seq == 7
