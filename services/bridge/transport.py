"""The seam between the bridge and the Arduino: byte transports, and the Link over them.

Two layers, as in python-can and pyserial:

- :class:`Transport` only moves bytes. :class:`SerialTransport` is the one implementation:
  anything ``serial.serial_for_url`` opens with a file descriptor, so the same code path
  serves the robot (``/dev/ttyUSB0``), the simulated robot on a pseudo-terminal
  (``/dev/pts/N`` or a symlink to it) and the simulated robot over TCP
  (``socket://127.0.0.1:PORT``).
- :class:`Link` owns everything else: the HELLO handshake, timeouts, frame validation
  (through :class:`~services.bridge.protocol.Decoder`), counters, logging and reconnect
  with capped exponential backoff. The bridge service uses only :class:`Link`::

      link = Link.from_config(cfg.bridge)
      async with link:
          hello = await link.connect_and_wait_hello()   # optional: frames() connects too
          async for frame in link.frames():             # reconnects by itself, forever
              ...
      # elsewhere, in another task of the same TaskGroup:
      sent = await link.send(Heartbeat(seq))             # False while the link is down

Times are in seconds of the event loop's monotonic clock.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import errno
import logging
import os
from collections import deque
from collections.abc import AsyncGenerator, Callable
from types import TracebackType
from typing import Any, Final, Self

import serial

from services.bridge.config import BridgeConfig
from services.bridge.protocol import Decoder, Frame, Heartbeat, Hello, Motors, encode

__all__ = [
    "HelloTimeout",
    "Link",
    "SerialTransport",
    "Transport",
    "TransportClosed",
    "TransportError",
    "backoff_delay",
]

log = logging.getLogger(__name__)

READ_SIZE: Final = 4096
"""Most bytes taken from the kernel per read (a SENSORS frame is 66)."""


class TransportError(ConnectionError):
    """A port cannot be opened, or failed while in use."""


class TransportClosed(TransportError):
    """The port is closed or vanished (EOF, OSError, SerialException); reopen to go on."""


class HelloTimeout(TimeoutError):
    """No valid HELLO arrived within the timeout after the port was opened."""


# --------------------------------------------------------------------------- transports


class Transport(abc.ABC):
    """Moves bytes to and from the device; knows nothing of frames.

    ``read`` waits until at least one byte is there and returns what is available; every
    method raises :class:`TransportClosed` once the port is closed or gone. An instance is
    opened once: to reconnect, make a new one (that is what :class:`Link`'s factory does).
    """

    @property
    @abc.abstractmethod
    def url(self) -> str:
        """The port's address, for logs and status."""

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the port; raises :class:`TransportError` if it cannot be opened."""

    @abc.abstractmethod
    async def read(self) -> bytes:
        """Wait for bytes and return them (at least one)."""

    @abc.abstractmethod
    async def write(self, data: bytes) -> None:
        """Write all of ``data``; concurrent writes never interleave."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the port (idempotent); a pending ``read`` raises :class:`TransportClosed`."""

    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()


_RETRY_ERRNOS: Final = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})


class SerialTransport(Transport):
    """A pyserial port (device path or URL) read and written through its file descriptor.

    Opening and closing go through ``asyncio.to_thread`` (a real USB-serial open can take
    tens of ms, and pyserial's socket:// connect blocks). Reads and writes do not use a
    thread: the event loop watches the port's descriptor (``loop.add_reader`` /
    ``add_writer``) and moves bytes with non-blocking ``os.read`` / ``os.write``. Chosen
    over a reader thread because it wakes exactly when bytes arrive (no polling timeout
    between a byte's arrival and the decoder), adds no thread to contend for the GIL on
    the 2-4 cores of the robot's board, has nothing to join at shutdown, and leaves
    buffering to the kernel, so a slow consumer applies back-pressure instead of growing a
    queue. pyserial's own ``read`` is not used: its socket handler reports at most one
    byte waiting, so it would read byte by byte. The cost: Unix only, and ports without a
    descriptor (``loop://``) are refused.

    ``url`` is passed to ``serial.serial_for_url`` as is; device paths are opened
    exclusively (a second bridge on the same port fails instead of stealing bytes).
    """

    def __init__(self, url: str, baudrate: int = 115200) -> None:
        self._url = url
        self._baudrate = baudrate
        self._port: Any = None  # serial.SerialBase; untyped package
        self._fd = -1
        self._closed = False
        self._waiters: set[asyncio.Future[None]] = set()
        self._write_lock = asyncio.Lock()

    @property
    def url(self) -> str:
        """The pyserial URL or device path."""
        return self._url

    @property
    def is_open(self) -> bool:
        """True between a successful ``open`` and ``close`` (or the port's loss)."""
        return self._fd >= 0

    def _open_blocking(self) -> Any:
        kwargs: dict[str, Any] = {"baudrate": self._baudrate, "timeout": 0, "write_timeout": 0}
        if self._url.startswith("/"):
            kwargs["exclusive"] = True
        return serial.serial_for_url(self._url, **kwargs)

    async def open(self) -> None:
        """Open the port off the event loop; :class:`TransportError` names the port."""
        if self._closed or self._port is not None:
            raise TransportError(f"{self._url}: a transport is opened once; make a new one")
        try:
            port = await asyncio.to_thread(self._open_blocking)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TransportError(f"cannot open {self._url}: {exc}") from exc
        try:
            fd = port.fileno()
        except Exception as exc:
            await asyncio.to_thread(port.close)
            raise TransportError(f"{self._url} has no file descriptor to watch") from exc
        os.set_blocking(fd, False)
        self._port, self._fd = port, fd

    def _gone(self, why: str) -> TransportClosed:
        return TransportClosed(f"{self._url}: {why}")

    async def _wait(self, add: Callable[..., None], remove: Callable[[int], Any]) -> None:
        """Wait until the descriptor is ready; raises :class:`TransportClosed` on close."""
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        def ready() -> None:
            if not fut.done():
                fut.set_result(None)

        fd = self._fd
        add(fd, ready)
        self._waiters.add(fut)
        try:
            await fut
        finally:
            self._waiters.discard(fut)
            if self._fd == fd:
                remove(fd)

    async def read(self) -> bytes:
        """Wait for bytes; :class:`TransportClosed` on EOF, an I/O error or ``close``.

        An empty read counts as EOF only after the loop reported the descriptor readable:
        pyserial puts a tty in VMIN=0 mode, where a read with nothing waiting also
        returns no bytes (the rule pyserial itself uses to detect an unplugged device).
        """
        loop = asyncio.get_running_loop()
        ready = False
        while True:
            if self._fd < 0:
                raise self._gone("closed")
            try:
                data = os.read(self._fd, READ_SIZE)
            except BlockingIOError:
                data = b""
            except OSError as exc:
                if exc.errno in _RETRY_ERRNOS:
                    continue
                await self.close()
                raise self._gone(f"read failed: {exc}") from exc
            if data:
                return data
            if ready:
                await self.close()
                raise self._gone("end of file (device or peer gone)")
            await self._wait(loop.add_reader, loop.remove_reader)
            ready = True

    async def write(self, data: bytes) -> None:
        """Write all of ``data``, waiting for room without blocking the loop.

        If the caller is cancelled half-way, the rest of the frame is not sent; the
        device's decoder drops the fragment at the next delimiter.
        """
        loop = asyncio.get_running_loop()
        view = memoryview(data)
        async with self._write_lock:
            while view:
                if self._fd < 0:
                    raise self._gone("closed")
                try:
                    n = os.write(self._fd, view)
                except BlockingIOError:
                    await self._wait(loop.add_writer, loop.remove_writer)
                    continue
                except OSError as exc:
                    if exc.errno in _RETRY_ERRNOS:
                        continue
                    await self.close()
                    raise self._gone(f"write failed: {exc}") from exc
                view = view[n:]

    async def close(self) -> None:
        """Stop watching the descriptor, wake waiters, close the port off the loop."""
        self._closed = True
        port, fd = self._port, self._fd
        if port is None:
            return
        self._port, self._fd = None, -1
        loop = asyncio.get_running_loop()
        loop.remove_reader(fd)
        loop.remove_writer(fd)
        for fut in self._waiters:
            if not fut.done():
                fut.set_exception(self._gone("closed"))
        with contextlib.suppress(Exception):
            await asyncio.to_thread(port.close)


# --------------------------------------------------------------------------- link


def backoff_delay(failures: int, min_s: float, max_s: float) -> float:
    """Delay before the next reopen, in s: ``min(max_s, min_s * 2**failures)``.

    ``failures`` counts the attempts that failed since the link was last up (0 for the
    first attempt after a loss). No jitter: there is one host per port, so nothing to
    de-synchronise, and the delays stay exact for tests.
    """
    if failures < 0:
        raise ValueError(f"failures = {failures} must be >= 0")
    return min(max_s, min_s * 2.0 ** min(failures, 64))


TransportFactory = Callable[[], Transport]
"""Makes a fresh, unopened transport for each connection attempt."""

_HOST_TO_DEVICE: Final = (Motors, Heartbeat)


class Link:
    """A supervised connection to the device over transports made by ``factory``.

    - :meth:`connect_and_wait_hello` opens a transport and discards everything until a
      valid HELLO (a real Uno resets when the port opens and its bootloader prints
      garbage for 1-2 s; a simulated one does not reset and repeats HELLO while the host
      is silent). Nothing is sent before that HELLO.
    - :meth:`frames` yields every valid device -> host frame (HELLO, SENSORS, STATUS),
      and on loss (EOF, I/O error, or no valid frame for ``silence_timeout_s``) closes
      the transport and reconnects, waiting ``backoff_delay(failures, reconnect_min_s,
      reconnect_max_s)`` before each attempt; the HELLO of each new connection is
      yielded too, so a consumer sees device resets.
    - :meth:`send` encodes and writes one frame (raising
      :class:`~services.bridge.protocol.ProtocolError` for an invalid one) and returns
      False, without writing, while the link is down.

    Run :meth:`frames` in one task and :meth:`send` from any others; do not call
    :meth:`connect_and_wait_hello` while :meth:`frames` runs. Counters: ``reconnects``
    (times the link came back after a loss), ``connect_failures``, ``frames_rx``,
    ``frames_tx``, ``tx_dropped``, ``unexpected_frames`` (host -> device types received),
    ``crc_errors``, ``framing_errors`` (after each HELLO: bootloader noise is not counted),
    ``discarded_bytes`` (read while waiting for HELLO).
    """

    def __init__(
        self,
        factory: TransportFactory,
        *,
        hello_timeout_s: float = 5.0,
        silence_timeout_s: float = 1.0,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 2.0,
    ) -> None:
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError(
                f"reconnect_min_s = {reconnect_min_s}, reconnect_max_s = {reconnect_max_s}: "
                "need 0 < min <= max"
            )
        self._factory = factory
        self.hello_timeout_s = hello_timeout_s
        self.silence_timeout_s = silence_timeout_s
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s

        self.hello: Hello | None = None
        """HELLO of the current connection; None while the link is down."""
        self.url = ""
        """URL of the current (or last) transport."""
        self.reconnects = 0
        self.connect_failures = 0
        self.frames_rx = 0
        self.frames_tx = 0
        self.tx_dropped = 0
        self.unexpected_frames = 0
        self.discarded_bytes = 0
        self.next_retry_delay_s = 0.0
        """The backoff delay of the last (or current) wait before a reopen (s)."""

        self._transport: Transport | None = None
        self._connecting: Transport | None = None
        self._decoder = Decoder()
        self._base = (0, 0)  # decoder (crc, framing) counts at HELLO
        self._errors_before = (0, 0)  # counted on earlier connections
        self._pending: deque[Frame] = deque()
        self._ever_up = False
        self._closing = asyncio.Event()
        self._up = asyncio.Event()

    @classmethod
    def from_config(cls, cfg: BridgeConfig) -> Link:
        """A Link over :class:`SerialTransport` on ``cfg.port`` at ``cfg.baudrate``."""
        return cls(
            lambda: SerialTransport(cfg.port, cfg.baudrate),
            hello_timeout_s=cfg.hello_timeout_s,
            silence_timeout_s=cfg.silence_timeout_s,
            reconnect_min_s=cfg.reconnect_min_s,
            reconnect_max_s=cfg.reconnect_max_s,
        )

    # ----------------------------------------------------------------- state

    @property
    def connected(self) -> bool:
        """True from a valid HELLO until the transport is lost or closed."""
        return self.hello is not None

    async def wait_connected(self) -> Hello:
        """Wait until the link is up; returns its HELLO."""
        while self.hello is None:
            await self._up.wait()
        return self.hello

    @property
    def crc_errors(self) -> int:
        """Frames dropped for a bad CRC since HELLO, summed over all connections."""
        return self._errors_before[0] + self._decoder.crc_errors - self._base[0]

    @property
    def framing_errors(self) -> int:
        """Frames dropped for bad framing since HELLO, summed over all connections."""
        return self._errors_before[1] + self._decoder.framing_errors - self._base[1]

    # ----------------------------------------------------------------- lifecycle

    async def connect_and_wait_hello(
        self,
        timeout: float | None = None,  # noqa: ASYNC109 - on expiry it closes the port, says why
    ) -> Hello:
        """Open a transport and wait for HELLO, discarding everything before it.

        ``timeout`` in s defaults to ``hello_timeout_s``. Raises :class:`HelloTimeout`
        (the transport is closed) or :class:`TransportError` if the port cannot be opened
        or is lost meanwhile. Returns at once if the link is already up.
        """
        if self.hello is not None:
            return self.hello
        timeout = self.hello_timeout_s if timeout is None else timeout
        transport = self._factory()
        self.url = transport.url
        self._connecting = transport
        try:
            await transport.open()
            return await self._wait_hello(transport, timeout)
        finally:
            self._connecting = None

    async def _wait_hello(self, transport: Transport, timeout_s: float) -> Hello:
        decoder = Decoder()
        discarded = 0
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    data = await transport.read()
                    frames = decoder.feed(data)
                    for i, frame in enumerate(frames):
                        if isinstance(frame, Hello):
                            hello, rest = frame, frames[i + 1 :]
                            break
                    else:
                        discarded += len(data)
                        continue
                    break
        except TimeoutError:
            await transport.close()
            self.discarded_bytes += discarded
            raise HelloTimeout(
                f"{transport.url}: no HELLO within {timeout_s} s ({discarded} bytes discarded)"
            ) from None
        except BaseException:
            await transport.close()
            raise
        self.discarded_bytes += discarded
        self._transport, self._decoder = transport, decoder
        self._base = (decoder.crc_errors, decoder.framing_errors)
        self._pending.append(hello)  # frames() yields each connection's HELLO first
        for frame in rest:
            self._accept(frame)
        self.hello = hello
        self.frames_rx += 1
        if self._ever_up:
            self.reconnects += 1
        self._ever_up = True
        self._up.set()
        log.info(
            "link up url=%s firmware=%s version=%d.%d.%d reset_cause=%d sensor_period_ms=%d "
            "watchdog_ms=%d discarded_bytes=%d reconnects=%d",
            transport.url, hello.name, hello.major, hello.minor, hello.patch,
            hello.reset_cause, hello.sensor_period_ms, hello.watchdog_ms, discarded,
            self.reconnects,
        )  # fmt: skip
        return hello

    async def _down(self, reason: str) -> None:
        """Mark the link down and close its transport (idempotent per connection)."""
        transport, self._transport = self._transport, None
        if self.hello is not None:
            level = logging.INFO if self._closing.is_set() else logging.WARNING
            log.log(level, "link down url=%s reason=%s", self.url, reason)
        self.hello = None
        self._up.clear()
        self._errors_before = (self.crc_errors, self.framing_errors)
        self._decoder, self._base = Decoder(), (0, 0)
        self._pending.clear()
        if transport is not None:
            await transport.close()

    async def _pause(self, delay: float) -> None:
        """Sleep ``delay`` s, or less if the link is being closed."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._closing.wait(), delay)

    async def _reconnect(self, failures: int) -> int:
        """One attempt, after its backoff delay; returns the new failure count."""
        if failures or self._ever_up:
            self.next_retry_delay_s = backoff_delay(
                failures, self.reconnect_min_s, self.reconnect_max_s
            )
            await self._pause(self.next_retry_delay_s)
            if self._closing.is_set():
                return failures
        try:
            await self.connect_and_wait_hello()
        except (TransportError, HelloTimeout) as exc:
            self.connect_failures += 1
            log.warning(
                "link connect failed url=%s error=%s failures=%d next_delay_s=%.3f",
                self.url, exc, failures + 1,
                backoff_delay(failures + 1, self.reconnect_min_s, self.reconnect_max_s),
            )  # fmt: skip
            return failures + 1
        return 0

    def _accept(self, frame: Frame) -> bool:
        """Queue a received frame for ``frames``; False if it is a host -> device type."""
        if isinstance(frame, _HOST_TO_DEVICE):
            self.unexpected_frames += 1
            return False
        self.frames_rx += 1
        if isinstance(frame, Hello):
            log.warning("device reset url=%s reset_cause=%d", self.url, frame.reset_cause)
            self.hello = frame
        self._pending.append(frame)
        return True

    async def frames(self) -> AsyncGenerator[Frame, None]:
        """Yield valid device -> host frames forever, reconnecting as needed.

        Ends when :meth:`close` is called. The HELLO of every connection is yielded first
        on that connection. Host -> device types (MOTORS, HEARTBEAT) are counted in
        ``unexpected_frames`` and dropped.
        """
        loop = asyncio.get_running_loop()
        failures = 0
        while not self._closing.is_set():
            if self.hello is None:
                failures = await self._reconnect(failures)
                if self.hello is None:
                    continue
            while self._pending:
                yield self._pending.popleft()
            transport = self._transport
            if transport is None:  # taken down by a failed send meanwhile
                continue
            deadline = loop.time() + self.silence_timeout_s
            try:
                while self.hello is not None:
                    async with asyncio.timeout_at(deadline):
                        data = await transport.read()
                    for frame in self._decoder.feed(data):
                        if self._accept(frame):
                            deadline = loop.time() + self.silence_timeout_s
                    while self._pending:
                        yield self._pending.popleft()
            except TimeoutError:
                await self._down(f"no valid frame for {self.silence_timeout_s} s")
            except TransportError as exc:
                await self._down(str(exc) if not self._closing.is_set() else "closed")

    async def send(self, frame: Frame) -> bool:
        """Encode and write ``frame``; False (nothing written) while the link is down.

        Raises :class:`~services.bridge.protocol.ProtocolError` naming the field if the
        frame is invalid, whether or not the link is up. A failed write takes the link
        down (``frames`` then reconnects) and returns False.
        """
        wire = encode(frame)
        transport = self._transport
        if self.hello is None or transport is None:
            self.tx_dropped += 1
            return False
        try:
            await transport.write(wire)
        except TransportError as exc:
            self.tx_dropped += 1
            await self._down(str(exc))
            return False
        self.frames_tx += 1
        return True

    async def close(self) -> None:
        """Stop :meth:`frames` and close the transport."""
        self._closing.set()
        if self._connecting is not None:
            await self._connecting.close()
        await self._down("closed")

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()
