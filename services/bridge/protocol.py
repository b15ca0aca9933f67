"""Wire protocol v1 between the bridge and the Arduino: frame types, encoder, decoder.

Pure: no I/O, no clock. The contract is docs/protocol.md; tests/vectors/protocol_v1.json
holds byte-exact examples shared with the C firmware's tests.

On the wire each frame is ``COBS(body) 0x00`` with::

    body = version:u8 | type:u8 | payload (fixed layout per type, little-endian) | crc:u16le
    crc  = CRC-16/CCITT-FALSE(version .. payload)   (poly 0x1021, init 0xFFFF, = crc_hqx)

Every field is an integer in the unit the firmware measures (mm, ms, raw LSB, counts);
the sensing service converts to SI. Arrays are tuples in the order the docs give
(sonars F, B, L, R, D, U; axes x, y, z of the FLU body frame; motors thrust, steer,
ballast).

Typical use::

    wire = encode(Motors(seq=1, ref_seq=7, pwm=(120, -40, 0)))
    dec = Decoder()
    for frame in dec.feed(chunk_of_bytes):
        ...
"""

from __future__ import annotations

import binascii
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, Final

from cobs import cobs

__all__ = [
    "MAX_BODY",
    "MAX_ENCODED",
    "NO_ECHO",
    "PROTOCOL_VERSION",
    "PWM_MAX",
    "CrcError",
    "Decoder",
    "Frame",
    "FrameType",
    "FramingError",
    "Heartbeat",
    "Hello",
    "Motors",
    "ProtocolError",
    "ResetCause",
    "Sensors",
    "Status",
    "StatusFlag",
    "crc16",
    "decode_body",
    "encode",
    "encode_body",
]

PROTOCOL_VERSION: Final = 1
"""Value of the body's first byte."""

MAX_BODY: Final = 64
"""Largest body (SENSORS: 2 header + 60 payload + 2 crc bytes)."""

MAX_ENCODED: Final = 80
"""A run of more bytes than this between two 0x00 delimiters is dropped as a framing error."""

NO_ECHO: Final = 0xFFFF
"""Sonar range value meaning "no echo" (mm)."""

PWM_MAX: Final = 255
"""Largest magnitude of a MOTORS PWM word; the host refuses to send more."""

CRC_INIT: Final = 0xFFFF


class FrameType(IntEnum):
    """The body's second byte."""

    HELLO = 0x01
    SENSORS = 0x02
    MOTORS = 0x03
    HEARTBEAT = 0x04
    STATUS = 0x05


class StatusFlag(IntEnum):
    """Bits of the u16 status flags carried by SENSORS and STATUS."""

    WATCHDOG_TRIPPED = 1 << 0
    IMU_FAULT = 1 << 1
    PRESSURE_FAULT = 1 << 2
    RX_OVERRUN = 1 << 3
    WATCHDOG_RESET = 1 << 4
    SIMULATED = 1 << 5


class ResetCause(IntFlag):
    """Bits of the u8 reset cause carried by HELLO and STATUS (the AVR's MCUSR)."""

    POWER_ON = 1 << 0
    EXTERNAL = 1 << 1
    BROWN_OUT = 1 << 2
    WATCHDOG = 1 << 3


class ProtocolError(ValueError):
    """A frame cannot be encoded or decoded; the message says which field or check failed."""


class CrcError(ProtocolError):
    """A body's CRC does not match its contents."""


class FramingError(ProtocolError):
    """Bad COBS, a bad length for the type, a bad version, an unknown type or an oversize run."""


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, xorout 0).

    The check value of ASCII ``123456789`` is 0x29B1.
    """
    return binascii.crc_hqx(data, CRC_INIT)


# --------------------------------------------------------------------------- frame types


@dataclass(frozen=True, slots=True)
class Hello:
    """HELLO (device -> host), sent once at boot.

    ``name`` is the firmware name, ASCII, at most 16 bytes (NUL-padded on the wire, so it
    cannot contain NUL). ``reset_cause`` holds MCUSR bits (1 power-on, 2 external,
    4 brown-out, 8 watchdog). ``sensor_period_ms`` is the SENSORS period in ms,
    ``watchdog_ms`` the host-silence timeout in ms after which the device stops the motors.
    """

    name: str
    major: int
    minor: int
    patch: int
    reset_cause: int
    sensor_period_ms: int
    watchdog_ms: int

    TYPE: ClassVar[FrameType] = FrameType.HELLO


@dataclass(frozen=True, slots=True)
class Sensors:
    """SENSORS (device -> host), every SENSORS period.

    ``seq`` wraps at 2^16, ``t_ms`` is firmware ms since boot (wraps at 2^32).
    ``sonar_mm``: six ranges F, B, L, R, D, U in mm, ``NO_ECHO`` (65535) = no echo;
    ``sonar_age_ms``: age of each range in ms (saturates at 65535);
    ``accel`` (16384 LSB/g) and ``gyro`` (131 LSB per deg/s): raw x, y, z in the FLU body
    frame; ``pressure``: raw reading proportional to absolute pressure;
    ``encoders``: accumulated signed counts of the thrust, steer, ballast motors;
    ``flags``: :class:`StatusFlag` bits.
    """

    seq: int
    t_ms: int
    sonar_mm: tuple[int, int, int, int, int, int]
    sonar_age_ms: tuple[int, int, int, int, int, int]
    accel: tuple[int, int, int]
    gyro: tuple[int, int, int]
    pressure: int
    encoders: tuple[int, int, int]
    flags: int

    TYPE: ClassVar[FrameType] = FrameType.SENSORS


@dataclass(frozen=True, slots=True)
class Motors:
    """MOTORS (host -> device): signed PWM words of the thrust, steer, ballast motors.

    ``pwm`` in -255..255 (sign = direction pin, magnitude = 8-bit duty); ``ref_seq`` is
    the ``seq`` of the SENSORS frame the command derives from. A MOTORS frame also counts
    as a heartbeat.
    """

    seq: int
    ref_seq: int
    pwm: tuple[int, int, int]

    TYPE: ClassVar[FrameType] = FrameType.MOTORS


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """HEARTBEAT (host -> device): keeps the device's host-silence watchdog from tripping."""

    seq: int

    TYPE: ClassVar[FrameType] = FrameType.HEARTBEAT


@dataclass(frozen=True, slots=True)
class Status:
    """STATUS (device -> host), every 1 s and at once when a flag changes.

    The error counters are the device's own (u16, wrapping): ``crc_errors``,
    ``framing_errors``, ``rx_overruns`` (serial receive overruns), ``loop_overruns``
    (SENSORS frames sent late), ``frames_ok`` (valid frames received). ``t_ms`` is firmware
    ms, ``last_motor_seq`` the last applied MOTORS ``seq``, ``reset_cause`` as in HELLO.
    """

    t_ms: int
    flags: int
    crc_errors: int
    framing_errors: int
    rx_overruns: int
    loop_overruns: int
    last_motor_seq: int
    reset_cause: int
    frames_ok: int

    TYPE: ClassVar[FrameType] = FrameType.STATUS


Frame = Hello | Sensors | Motors | Heartbeat | Status
"""Any frame of protocol v1."""

# --------------------------------------------------------------------------- layouts

# Wire type of each struct code: (low, high, C name) for range checks and messages.
_RANGES: Final[dict[str, tuple[int, int, str]]] = {
    "B": (0, 0xFF, "u8"),
    "H": (0, 0xFFFF, "u16"),
    "I": (0, 0xFFFF_FFFF, "u32"),
    "h": (-0x8000, 0x7FFF, "i16"),
    "i": (-0x8000_0000, 0x7FFF_FFFF, "i32"),
}

NAME_LEN: Final = 16

# (field, struct code, count); count 0 = scalar, n = tuple of n. Order = wire order.
_Layout = tuple[tuple[str, str, int], ...]
_LAYOUTS: Final[dict[type, _Layout]] = {
    Hello: (
        ("name", "s", NAME_LEN),
        ("major", "B", 0),
        ("minor", "B", 0),
        ("patch", "B", 0),
        ("reset_cause", "B", 0),
        ("sensor_period_ms", "H", 0),
        ("watchdog_ms", "H", 0),
    ),
    Sensors: (
        ("seq", "H", 0),
        ("t_ms", "I", 0),
        ("sonar_mm", "H", 6),
        ("sonar_age_ms", "H", 6),
        ("accel", "h", 3),
        ("gyro", "h", 3),
        ("pressure", "I", 0),
        ("encoders", "i", 3),
        ("flags", "H", 0),
    ),
    Motors: (("seq", "H", 0), ("ref_seq", "H", 0), ("pwm", "h", 3)),
    Heartbeat: (("seq", "H", 0),),
    Status: (
        ("t_ms", "I", 0),
        ("flags", "H", 0),
        ("crc_errors", "H", 0),
        ("framing_errors", "H", 0),
        ("rx_overruns", "H", 0),
        ("loop_overruns", "H", 0),
        ("last_motor_seq", "H", 0),
        ("reset_cause", "B", 0),
        ("frames_ok", "H", 0),
    ),
}


def _payload_format(layout: _Layout) -> str:
    parts = []
    for _name, code, count in layout:
        if code == "s":
            parts.append(f"{count}s")
        else:
            parts.append(f"{count}{code}" if count else code)
    return "<" + "".join(parts)


_SCALAR: Final = -1
_STR: Final = -2


def _builder(cls: type, layout: _Layout) -> Callable[[tuple[Any, ...]], Any]:
    """A function that turns the flat tuple ``struct.unpack`` gives into a ``cls``.

    The frozen dataclass ``__init__`` costs ~1.5 us for SENSORS (one ``object.__setattr__``
    per field); writing the slots through their descriptors halves that, and the decoder
    is on the 50 Hz path of every service.
    """
    plan: list[tuple[Callable[[object, object], None], int, int]] = []
    i = 0
    for name, code, count in layout:
        setter = cls.__dict__[name].__set__
        if code == "s":
            plan.append((setter, i, _STR))
            i += 1
        elif count == 0:
            plan.append((setter, i, _SCALAR))
            i += 1
        else:
            plan.append((setter, i, i + count))
            i += count
    new = object.__new__

    def build(flat: tuple[Any, ...]) -> Any:
        obj: Any = new(cls)
        for setter, a, b in plan:
            if b == _SCALAR:
                setter(obj, flat[a])
            elif b == _STR:
                raw: bytes = flat[a]
                setter(obj, raw.split(b"\x00", 1)[0].decode("ascii", errors="replace"))
            else:
                setter(obj, flat[a:b])
        return obj

    return build


@dataclass(frozen=True, slots=True)
class _Codec:
    ftype: FrameType
    cls: type
    layout: _Layout
    payload: struct.Struct
    body_len: int
    build: Callable[[tuple[Any, ...]], Any]


def _make_codec(cls: type) -> _Codec:
    layout = _LAYOUTS[cls]
    assert [f.name for f in fields(cls)] == [name for name, _c, _n in layout]
    payload = struct.Struct(_payload_format(layout))
    return _Codec(
        ftype=cls.TYPE,  # type: ignore[attr-defined]
        cls=cls,
        layout=layout,
        payload=payload,
        body_len=2 + payload.size + 2,
        build=_builder(cls, layout),
    )


_BY_CLASS: Final[dict[type, _Codec]] = {c: _make_codec(c) for c in _LAYOUTS}
_BY_TYPE: Final[dict[int, _Codec]] = {int(c.ftype): c for c in _BY_CLASS.values()}
_HEADER: Final = struct.Struct("<BB")

BODY_LEN: Final[dict[FrameType, int]] = {c.ftype: c.body_len for c in _BY_CLASS.values()}
"""Fixed body length of each type in bytes, header and crc included."""

assert max(BODY_LEN.values()) == MAX_BODY

# --------------------------------------------------------------------------- encoding


def _check_int(where: str, value: object, code: str, frame_cls: type) -> int:
    lo, hi, cname = _RANGES[code]
    if isinstance(value, bool):
        raise ProtocolError(f"{where} = {value!r} is a bool; expected an integer ({cname})")
    try:
        iv = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ProtocolError(f"{where} = {value!r} is not an integer ({cname} expected)") from None
    if not lo <= iv <= hi:
        raise ProtocolError(f"{where} = {iv} out of range {lo}..{hi} ({cname})")
    if frame_cls is Motors and code == "h" and not -PWM_MAX <= iv <= PWM_MAX:
        raise ProtocolError(f"{where} = {iv} out of range {-PWM_MAX}..{PWM_MAX} (PWM word)")
    return iv


def _flatten(frame: Frame, codec: _Codec) -> list[Any]:
    """The frame's values in wire order, validated against their wire types."""
    cname = codec.cls.__name__
    flat: list[Any] = []
    for name, code, count in codec.layout:
        value = getattr(frame, name)
        where = f"{cname}.{name}"
        if code == "s":
            if not isinstance(value, str):
                raise ProtocolError(f"{where} = {value!r} is not a str")
            try:
                raw = value.encode("ascii")
            except UnicodeEncodeError:
                raise ProtocolError(f"{where} = {value!r} is not ASCII") from None
            if len(raw) > count or b"\x00" in raw:
                raise ProtocolError(
                    f"{where} = {value!r} must be at most {count} ASCII bytes without NUL"
                )
            flat.append(raw)
        elif count == 0:
            flat.append(_check_int(where, value, code, codec.cls))
        else:
            if not isinstance(value, tuple | list) or len(value) != count:
                raise ProtocolError(f"{where} = {value!r} must be a sequence of {count} ints")
            flat.extend(
                _check_int(f"{where}[{k}]", v, code, codec.cls) for k, v in enumerate(value)
            )
    return flat


def encode_body(frame: Frame) -> bytes:
    """The body of ``frame`` before COBS: version, type, payload, CRC (little-endian).

    Raises :class:`ProtocolError` naming the field and the value when a field does not
    fit its wire type (or, for MOTORS ``pwm``, lies outside -255..255).
    """
    codec = _BY_CLASS.get(type(frame))
    if codec is None:
        raise ProtocolError(f"{type(frame).__name__} is not a protocol v1 frame")
    head = _HEADER.pack(PROTOCOL_VERSION, codec.ftype) + codec.payload.pack(*_flatten(frame, codec))
    return head + crc16(head).to_bytes(2, "little")


def encode(frame: Frame) -> bytes:
    """The bytes to write on the wire for ``frame``: ``COBS(body) + b"\\x00"``.

    Raises :class:`ProtocolError` naming the field and the value when a field is out of
    range (see :func:`encode_body`).
    """
    return cobs.encode(encode_body(frame)) + b"\x00"


# --------------------------------------------------------------------------- decoding


def decode_body(body: bytes | bytearray | memoryview) -> Frame:
    """Parse one body (after COBS decoding, CRC included) into its frame.

    Checks, in this order: length >= 4, CRC (:class:`CrcError`), then version, type and
    the type's fixed length (:class:`FramingError`). The CRC goes first so that line noise
    counts as a CRC error whichever byte it hits.
    """
    n = len(body)
    if n < 4:
        raise FramingError(f"body of {n} bytes is shorter than header + crc (4)")
    want = body[n - 2] | (body[n - 1] << 8)
    got = binascii.crc_hqx(body[: n - 2], CRC_INIT)
    if got != want:
        raise CrcError(f"crc 0x{want:04X} on the wire, 0x{got:04X} computed")
    version = body[0]
    if version != PROTOCOL_VERSION:
        raise FramingError(f"version {version}, expected {PROTOCOL_VERSION}")
    codec = _BY_TYPE.get(body[1])
    if codec is None:
        raise FramingError(f"unknown frame type 0x{body[1]:02X}")
    if n != codec.body_len:
        raise FramingError(f"{codec.ftype.name} body of {n} bytes, expected {codec.body_len}")
    frame: Frame = codec.build(codec.payload.unpack_from(body, 2))
    return frame


class Decoder:
    """Stream decoder: ``feed(bytes) -> frames``; never raises on any input.

    Keeps a partial frame across calls. A run between two 0x00 delimiters that does not
    decode is dropped and counted: ``crc_errors`` for a CRC mismatch, ``framing_errors``
    for bad COBS, a bad length, version or type, or more than ``max_encoded`` bytes
    without a delimiter (then everything up to the next 0x00 is discarded, counted once).
    Empty runs (0x00 0x00) are idle fill and count as nothing. ``frames_ok`` counts the
    frames returned. A decoder that joins mid-stream counts the partial first run as one
    bad frame and is in step from the first delimiter on.
    """

    __slots__ = ("_buf", "_skipping", "crc_errors", "frames_ok", "framing_errors", "max_encoded")

    def __init__(self, max_encoded: int = MAX_ENCODED) -> None:
        self.max_encoded = max_encoded
        """Longest run accepted between delimiters (bytes)."""
        self.crc_errors = 0
        """Runs dropped for a bad CRC."""
        self.framing_errors = 0
        """Runs dropped for bad COBS, length, version, type, or oversize."""
        self.frames_ok = 0
        """Frames decoded and returned."""
        self._buf = b""
        self._skipping = False

    @property
    def pending(self) -> int:
        """Bytes held of a frame not yet delimited."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Decode every frame completed by ``data``; keep the tail for the next call."""
        buf = self._buf + bytes(data) if self._buf else bytes(data)
        out: list[Frame] = []
        start = 0
        limit = self.max_encoded
        while True:
            end = buf.find(0, start)
            if end < 0:
                break
            run = buf[start:end]
            start = end + 1
            if self._skipping:
                self._skipping = False
                continue
            if not run:
                continue
            if len(run) > limit:
                self.framing_errors += 1
                continue
            try:
                frame = decode_body(cobs.decode(run))
            except CrcError:
                self.crc_errors += 1
            except (FramingError, cobs.DecodeError):
                self.framing_errors += 1
            else:
                self.frames_ok += 1
                out.append(frame)
        tail = buf[start:]
        if len(tail) > limit:
            if not self._skipping:
                self.framing_errors += 1
                self._skipping = True
            tail = b""
        self._buf = tail
        return out
