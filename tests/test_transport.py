"""Contract tests of the bridge's transport seam: the same tests on every backend.

Backends: a pseudo-terminal (``os.openpty``; the test plays the device on the master side,
offered to the host through a symlink so it can vanish and come back at the same path,
as a udev ``/dev/serial/by-id`` link does) and a ``socket://`` URL to a loopback TCP
server on a port picked free at run time. The device is played in the test's own event
loop (no thread), so every test can assert that the thread count is back to its start.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import threading
import tty
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import pytest
from pydantic import ValidationError

from services.bridge.config import BridgeConfig
from services.bridge.protocol import (
    Decoder,
    Frame,
    Heartbeat,
    Hello,
    Motors,
    Sensors,
    encode,
)
from services.bridge.transport import (
    HelloTimeout,
    Link,
    SerialTransport,
    Transport,
    TransportClosed,
    TransportError,
    backoff_delay,
)

HELLO = Hello("fake-fw", 1, 2, 3, 2, 20, 300)
PERIOD_S = 0.02
HELLO_REPEAT_S = 0.15
WATCHDOG_S = 0.3


def sensors(seq: int) -> Sensors:
    return Sensors(
        seq & 0xFFFF, seq * 20, (1000, 2000, 3000, 0xFFFF, 500, 4000), (1,) * 6,
        (0, 0, 16384), (0, 0, 0), 101_325, (seq, -seq, 0), 0x20,
    )  # fmt: skip


def noise(rng: random.Random, n: int) -> bytes:
    """Bootloader-like noise: random bytes with stray 0x00s and a fragment of a frame."""
    return bytes(rng.randrange(256) for _ in range(n)) + encode(HELLO)[:9]


class FakeDevice:
    """The Arduino's protocol behaviour (docs/protocol.md), at test speed.

    Boots with noise then HELLO; sends SENSORS every ``PERIOD_S``; while the host has been
    silent for ``WATCHDOG_S`` it repeats noise + HELLO every ``HELLO_REPEAT_S`` (a device
    that did not reset on port open still gets a late host going). ``frozen`` stops all
    output; ``received`` holds the valid frames the host sent.
    """

    def __init__(self, seed: int = 1, hello: bool = True) -> None:
        self.hello = encode(HELLO) if hello else b""
        self.rng = random.Random(seed)
        self.decoder = Decoder()
        self.received: list[Frame] = []
        self.boots = 0
        self.frozen = False
        self.last_host_rx = -1e9

    def on_bytes(self, data: bytes) -> None:
        frames = self.decoder.feed(data)
        if frames:
            self.received += frames
            self.last_host_rx = asyncio.get_running_loop().time()

    async def run(self, write: Callable[[bytes], None]) -> None:
        loop = asyncio.get_running_loop()
        self.boots += 1
        write(noise(self.rng, 200))
        write(self.hello)
        last_hello = loop.time()
        seq = 0
        while True:
            await asyncio.sleep(PERIOD_S)
            if self.frozen:
                continue
            now = loop.time()
            if now - self.last_host_rx > WATCHDOG_S and now - last_hello > HELLO_REPEAT_S:
                write(noise(self.rng, 60) + b"\x00" + self.hello)
                last_hello = now
            seq += 1
            write(encode(sensors(seq)))


class Backend(Protocol):
    name: str
    rx: bytearray

    @property
    def url(self) -> str: ...

    async def offer(self, device: FakeDevice | None) -> None: ...
    async def vanish(self) -> None: ...
    async def host_attached(self) -> None: ...
    def write(self, data: bytes) -> None: ...


class PtyBackend:
    """The device on a pseudo-terminal's master side; the host opens a symlink to the slave."""

    name = "pty"

    def __init__(self, tmp: Path) -> None:
        self.path = tmp / "ttyFAKE0"
        self.url = str(self.path)
        self.rx = bytearray()
        self.fds: tuple[int, int] | None = None
        self.device: FakeDevice | None = None
        self.task: asyncio.Task[None] | None = None

    async def offer(self, device: FakeDevice | None) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # raw before any byte flows: no echo, no CR/LF translation
        os.set_blocking(master, False)
        self.fds = (master, slave)  # the device keeps the slave open: no hang-up between opens
        os.symlink(os.ttyname(slave), self.path)
        self.device = device
        asyncio.get_running_loop().add_reader(master, self._readable)
        if device is not None:
            self.task = asyncio.create_task(device.run(self.write))

    def _readable(self) -> None:
        assert self.fds is not None
        try:
            data = os.read(self.fds[0], 4096)
        except (BlockingIOError, OSError):
            return
        self.rx += data
        if self.device is not None:
            self.device.on_bytes(data)

    def write(self, data: bytes) -> None:
        if self.fds is not None:
            with contextlib.suppress(BlockingIOError):  # nobody reading: the line drops it
                os.write(self.fds[0], data)

    async def host_attached(self) -> None:
        return None

    async def vanish(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
            self.task = None
        if self.fds is not None:
            asyncio.get_running_loop().remove_reader(self.fds[0])
            for fd in self.fds:
                os.close(fd)
            self.fds = None
        self.path.unlink(missing_ok=True)


class TcpBackend:
    """The device as a loopback TCP server; it boots on each connection (like a Uno's reset)."""

    name = "tcp"

    def __init__(self, tmp: Path) -> None:
        self.port = 0
        self.rx = bytearray()
        self.server: asyncio.Server | None = None
        self.device: FakeDevice | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.tasks: set[asyncio.Task[Any]] = set()
        self.attached = asyncio.Event()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    async def offer(self, device: FakeDevice | None) -> None:
        self.device = device
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)
        self.port = self.server.sockets[0].getsockname()[1]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        me = asyncio.current_task()
        assert me is not None
        self.tasks.add(me)
        self.writers.append(writer)
        self.attached.set()
        boot = None
        if self.device is not None:
            boot = asyncio.create_task(self.device.run(writer.write))
        try:
            while data := await reader.read(4096):
                self.rx += data
                if self.device is not None:
                    self.device.on_bytes(data)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            if boot is not None:
                boot.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await boot
            self.writers.remove(writer)
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
            self.tasks.discard(me)

    def write(self, data: bytes) -> None:
        for w in self.writers:
            w.write(data)

    async def host_attached(self) -> None:
        await asyncio.wait_for(self.attached.wait(), 5)

    async def vanish(self) -> None:
        if self.server is not None:
            self.server.close()
            await self.server.wait_closed()
            self.server = None
        for task in list(self.tasks):
            task.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.attached.clear()


@pytest.fixture(params=["pty", "tcp"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Backend]:
    made: Backend = PtyBackend(tmp_path) if request.param == "pty" else TcpBackend(tmp_path)
    yield made


def run(scenario: Callable[[], Awaitable[None]], timeout_s: float = 30.0) -> None:
    """Run a scenario in a fresh event loop; fail if it leaves a thread behind."""
    before = threading.active_count()

    async def main() -> None:
        async with asyncio.timeout(timeout_s):
            await scenario()

    asyncio.run(main())
    assert threading.active_count() == before, threading.enumerate()


async def until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Poll ``cond`` until true (test helper: the conditions span several objects)."""
    async with asyncio.timeout(timeout_s):
        while not cond():  # noqa: ASYNC110
            await asyncio.sleep(0.005)


def make_link(backend: Backend, calls: list[float] | None = None, **kw: float) -> Link:
    link: Link

    def factory() -> Transport:
        if calls is not None:
            calls.append(link.next_retry_delay_s)
        return SerialTransport(backend.url, 115200)

    opts = {
        "hello_timeout_s": 2.0,
        "silence_timeout_s": 0.5,
        "reconnect_min_s": 0.05,
        "reconnect_max_s": 0.2,
    }
    link = Link(factory, **{**opts, **kw})
    return link


# ------------------------------------------------------------------ transport contract


def test_every_byte_value_passes_unchanged(backend: Backend) -> None:
    payload = bytes(range(256)) * 8 + b"\r\n\n\r\x00\r\x00\n" * 64

    async def scenario() -> None:
        await backend.offer(None)
        try:
            async with SerialTransport(backend.url) as port:
                await backend.host_attached()
                backend.write(payload)
                got = bytearray()
                while len(got) < len(payload):
                    got += await port.read()
                assert bytes(got) == payload
                await port.write(payload)
                await until(lambda: len(backend.rx) >= len(payload))
                assert bytes(backend.rx) == payload
        finally:
            await backend.vanish()

    run(scenario)


def test_read_raises_closed_when_the_port_vanishes(backend: Backend) -> None:
    async def scenario() -> None:
        await backend.offer(None)
        port = SerialTransport(backend.url)
        await port.open()
        await backend.host_attached()
        reader = asyncio.create_task(port.read())
        await asyncio.sleep(0.05)
        await backend.vanish()
        with pytest.raises(TransportClosed):
            await reader
        assert not port.is_open
        with pytest.raises(TransportClosed):
            await port.write(b"\x01\x00")
        await port.close()  # idempotent

    run(scenario)


def test_close_wakes_a_pending_read(backend: Backend) -> None:
    async def scenario() -> None:
        await backend.offer(None)
        try:
            port = SerialTransport(backend.url)
            await port.open()
            reader = asyncio.create_task(port.read())
            await asyncio.sleep(0.05)
            assert not reader.done()
            await port.close()
            with pytest.raises(TransportClosed, match="closed"):
                await reader
        finally:
            await backend.vanish()

    run(scenario)


def test_open_of_a_missing_port_names_it(backend: Backend) -> None:
    async def scenario() -> None:
        await backend.offer(None)
        url = backend.url
        await backend.vanish()  # nothing at the url now
        with pytest.raises(TransportError, match="cannot open"):
            await SerialTransport(url).open()

    run(scenario)


def test_ports_without_a_descriptor_are_refused() -> None:
    async def scenario() -> None:
        with pytest.raises(TransportError, match="no file descriptor"):
            await SerialTransport("loop://").open()

    run(scenario)


# ------------------------------------------------------------------ link contract


def test_link_waits_for_hello_through_garbage_and_sends_nothing_before(backend: Backend) -> None:
    device = FakeDevice()

    async def scenario() -> None:
        await backend.offer(device)
        link = make_link(backend)
        try:
            assert await link.send(Heartbeat(1)) is False  # down: nothing written
            hello = await link.connect_and_wait_hello()
            assert hello == HELLO and link.connected and link.hello == HELLO
            assert backend.rx == b"" and device.received == []
            # pyserial drains socket:// input on open, so over TCP the boot noise may be
            # gone before the link reads anything (seen once in a full run); on the pty
            # it is always there to wade through.
            assert link.discarded_bytes > 0 or backend.name == "tcp"
            assert (link.crc_errors, link.framing_errors) == (0, 0)  # noise is not counted
            assert link.tx_dropped == 1

            frames = link.frames()
            first = [await anext(frames) for _ in range(4)]
            assert first[0] == HELLO
            seqs = [f.seq for f in first[1:] if isinstance(f, Sensors)]
            assert len(seqs) >= 2 and seqs == sorted(seqs)

            assert await link.send(Heartbeat(7)) is True
            assert await link.send(Motors(1, seqs[-1], (100, -100, 0))) is True
            await until(lambda: len(device.received) >= 2)
            assert device.received == [Heartbeat(7), Motors(1, seqs[-1], (100, -100, 0))]
            assert link.frames_tx == 2
            await frames.aclose()
        finally:
            await link.close()
            await backend.vanish()

    run(scenario)


def test_hello_timeout_closes_the_port(backend: Backend) -> None:
    device = FakeDevice(hello=False)  # noise and SENSORS, never a HELLO

    async def scenario() -> None:
        await backend.offer(device)
        link = make_link(backend)
        try:
            with pytest.raises(HelloTimeout, match=r"no HELLO within 0\.3 s \(\d+ bytes"):
                await link.connect_and_wait_hello(timeout=0.3)
            assert not link.connected and link.discarded_bytes > 0
            if backend.name == "tcp":  # the device sees the host hang up
                await until(lambda: not backend.writers, 2.0)  # type: ignore[attr-defined]
        finally:
            await link.close()
            await backend.vanish()

    run(scenario)


def test_link_reconnects_with_backoff_and_frames_flow_again(backend: Backend) -> None:
    device = FakeDevice()
    calls: list[float] = []

    async def scenario() -> None:
        await backend.offer(device)
        link = make_link(backend, calls)
        got: list[Frame] = []

        async def consume() -> None:
            async for frame in link.frames():
                got.append(frame)

        consumer = asyncio.create_task(consume())
        try:
            await until(lambda: sum(isinstance(f, Sensors) for f in got) >= 3)
            assert link.reconnects == 0 and got[0] == HELLO

            await backend.vanish()
            await until(lambda: not link.connected, 2.0)
            await until(lambda: link.connect_failures >= 3, 3.0)
            assert not link.connected

            n_before = len(got)
            await backend.offer(device)
            await until(lambda: sum(isinstance(f, Sensors) for f in got[n_before:]) >= 3)
            assert link.connected and link.reconnects == 1
            assert got[n_before] == HELLO  # each connection starts with its HELLO
            # Backoff: none before the first open, then min * 2**k capped at max.
            assert calls[0] == 0.0
            expect = [backoff_delay(k, 0.05, 0.2) for k in range(len(calls) - 1)]
            assert calls[1:] == expect
            assert expect[:4] == [0.05, 0.1, 0.2, 0.2]

            assert await link.send(Heartbeat(99)) is True
            await until(lambda: Heartbeat(99) in device.received)
        finally:
            await link.close()
            await asyncio.wait_for(consumer, 2.0)  # close() ends frames() by itself
            await backend.vanish()

    run(scenario)


def test_silent_device_takes_the_link_down_and_back(backend: Backend) -> None:
    device = FakeDevice()

    async def scenario() -> None:
        await backend.offer(device)
        link = make_link(backend, silence_timeout_s=0.25, hello_timeout_s=0.3)
        got: list[Frame] = []

        async def consume() -> None:
            async for frame in link.frames():
                got.append(frame)

        consumer = asyncio.create_task(consume())
        try:
            await until(lambda: len(got) >= 3)
            device.frozen = True
            await until(lambda: not link.connected, 2.0)
            device.frozen = False
            await until(lambda: link.connected and link.reconnects == 1, 5.0)
            n = len(got)
            await until(lambda: len(got) >= n + 3)
        finally:
            await link.close()
            await asyncio.wait_for(consumer, 2.0)
            await backend.vanish()

    run(scenario)


def test_device_reset_mid_stream_is_yielded(backend: Backend) -> None:
    device = FakeDevice()

    async def scenario() -> None:
        await backend.offer(device)
        link = make_link(backend)
        try:
            await link.connect_and_wait_hello()
            frames = link.frames()
            assert await anext(frames) == HELLO
            rebooted = Hello("fake-fw", 1, 2, 4, 8, 20, 300)
            backend.write(b"\x13\x37\x00" + encode(rebooted))
            seen = [await anext(frames) for _ in range(8)]
            assert rebooted in seen and link.hello == rebooted and link.reconnects == 0
            assert link.framing_errors == 1  # the two noise bytes, counted after HELLO
            await frames.aclose()
        finally:
            await link.close()
            await backend.vanish()

    run(scenario)


def test_link_drops_host_to_device_frames(backend: Backend) -> None:
    async def scenario() -> None:
        await backend.offer(None)
        link = make_link(backend)
        try:
            connect = asyncio.create_task(link.connect_and_wait_hello())
            await backend.host_attached()
            await asyncio.sleep(0.05)
            backend.write(encode(HELLO) + encode(Heartbeat(5)) + encode(sensors(1)))
            await connect
            frames = link.frames()
            assert [await anext(frames) for _ in range(2)] == [HELLO, sensors(1)]
            assert link.unexpected_frames == 1
            await frames.aclose()
        finally:
            await link.close()
            await backend.vanish()

    run(scenario)


# ------------------------------------------------------------------ pure parts


def test_backoff_delay_doubles_and_caps() -> None:
    assert [backoff_delay(k, 0.1, 2.0) for k in range(7)] == [
        0.1, 0.2, 0.4, 0.8, 1.6, 2.0, 2.0,
    ]  # fmt: skip
    assert backoff_delay(10_000, 0.1, 2.0) == 2.0
    with pytest.raises(ValueError, match="failures = -1"):
        backoff_delay(-1, 0.1, 2.0)


def test_invalid_send_raises_even_when_down() -> None:
    async def scenario() -> None:
        link = Link(lambda: SerialTransport("/dev/null-none"))
        with pytest.raises(ValueError, match=r"Motors\.pwm\[0\] = 300"):
            await link.send(Motors(1, 1, (300, 0, 0)))

    run(scenario)


def test_config_defaults_and_errors() -> None:
    cfg = BridgeConfig()
    assert (cfg.port, cfg.baudrate, cfg.hello_timeout_s) == ("/dev/ttyUSB0", 115200, 5.0)
    assert (cfg.heartbeat_period_s, cfg.status_period_s) == (0.1, 1.0)
    assert (cfg.reconnect_min_s, cfg.reconnect_max_s) == (0.1, 2.0)
    link = Link.from_config(BridgeConfig(port="socket://127.0.0.1:9", reconnect_max_s=1.5))
    assert (link.reconnect_min_s, link.reconnect_max_s, link.hello_timeout_s) == (0.1, 1.5, 5.0)
    with pytest.raises(ValidationError, match=r"port = 'ttyUSB0'"):
        BridgeConfig(port="ttyUSB0")
    with pytest.raises(ValidationError, match=r"reconnect_min_s = 3\.0 exceeds"):
        BridgeConfig(reconnect_min_s=3.0)
    with pytest.raises(ValidationError, match="hello_timeout_s"):
        BridgeConfig(hello_timeout_s=0)
    with pytest.raises(ValidationError, match="bogus"):
        BridgeConfig(bogus=1)  # type: ignore[call-arg]
