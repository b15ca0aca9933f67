"""Regenerate tests/vectors/protocol_v1.json from the codec in services/bridge/protocol.py.

Run from the repository root: ``.venv/bin/python tests/vectors/make_vectors.py``.
tests/test_protocol.py asserts that the checked-in file equals what this script makes, so
the file cannot drift from the codec; the C firmware's tests read the same file.

``vectors``: one valid frame each, with its fields, its body (before COBS, CRC included)
and its wire bytes (COBS + the 0x00 delimiter). ``corrupt``: byte streams a receiver must
drop, with the counters it must end with. Each corrupt case states its intent here and the
script checks the codec agrees before writing anything.

A body with no 0x00 for 254 bytes or more (where COBS inserts an extra code byte) cannot
occur in protocol v1: the largest body is 64 bytes. ``sensors_no_zero`` is the longest run
possible: 64 body bytes without a zero, one COBS block.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from cobs import cobs

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from services.bridge.protocol import (  # noqa: E402
    NO_ECHO,
    PROTOCOL_VERSION,
    Decoder,
    Frame,
    FrameType,
    Heartbeat,
    Hello,
    Motors,
    Sensors,
    Status,
    crc16,
    encode,
    encode_body,
)

OUT = Path(__file__).with_name("protocol_v1.json")


def _frames() -> list[tuple[str, Frame]]:
    """Named valid frames: typical values and edges of every type."""
    u16, u32 = 0xFFFF, 0xFFFF_FFFF
    i16, i32 = (-0x8000, 0x7FFF), (-0x8000_0000, 0x7FFF_FFFF)
    return [
        ("hello_typical", Hello("auv-fw", 1, 0, 0, 1, 20, 300)),
        ("hello_empty_name_zeros", Hello("", 0, 0, 0, 0, 0, 0)),
        ("hello_name_16_max", Hello("ABCDEFGHIJKLMNOP", 255, 255, 255, 255, u16, u16)),
        (
            "sensors_typical",
            Sensors(
                seq=1234,
                t_ms=24_680,
                sonar_mm=(1500, 2300, 800, NO_ECHO, 350, 4990),
                sonar_age_ms=(3, 23, 43, 63, 83, 103),
                accel=(12, -40, 16384),
                gyro=(-3, 5, 131),
                pressure=101_325,
                encoders=(1200, -36, 0),
                flags=0,
            ),
        ),
        (
            "sensors_zeros",  # the body is mostly 0x00: every byte becomes a COBS code
            Sensors(0, 0, (0,) * 6, (0,) * 6, (0,) * 3, (0,) * 3, 0, (0,) * 3, 0),
        ),
        (
            "sensors_max",
            Sensors(
                u16,
                u32,
                (u16,) * 6,
                (u16,) * 6,
                (i16[1],) * 3,
                (i16[1],) * 3,
                u32,
                (i32[1],) * 3,
                u16,
            ),
        ),
        (
            "sensors_min_no_echo",
            Sensors(
                u16,
                u32,
                (NO_ECHO,) * 6,
                (u16,) * 6,
                (i16[0],) * 3,
                (i16[0],) * 3,
                0,
                (i32[0],) * 3,
                0b10_0001,
            ),
        ),
        (
            "sensors_no_zero",  # 64 body bytes without 0x00: a single COBS block
            Sensors(
                0x0101,
                0x0101_0101,
                (0x0101,) * 6,
                (0x0202,) * 6,
                (-0x0101,) * 3,
                (0x0303,) * 3,
                0x0404_0404,
                (-0x0505_0506,) * 3,
                0x0A0D,
            ),
        ),
        ("motors_typical", Motors(seq=1, ref_seq=1234, pwm=(200, -120, 0))),
        ("motors_zero", Motors(0, 0, (0, 0, 0))),
        ("motors_max", Motors(u16, u16, (255, 255, 255))),
        ("motors_negative", Motors(0x0100, NO_ECHO, (-255, -1, -128))),
        ("heartbeat_zero", Heartbeat(0)),
        ("heartbeat_typical", Heartbeat(0x0100)),
        ("heartbeat_max", Heartbeat(u16)),
        ("status_typical", Status(61_000, 0b1_0001, 2, 1, 0, 3, 57, 8, 3050)),
        ("status_zeros", Status(0, 0, 0, 0, 0, 0, 0, 0, 0)),
        ("status_max", Status(u32, u16, u16, u16, u16, u16, u16, 255, u16)),
    ]


def _fields(frame: Frame) -> dict[str, Any]:
    return {
        f.name: list(v) if isinstance(v := getattr(frame, f.name), tuple) else v
        for f in dataclasses.fields(frame)
    }


def _raw_body(version: int, ftype: int, payload: bytes) -> bytes:
    """A body with a correct CRC but any header: for the framing-error cases."""
    head = bytes([version, ftype]) + payload
    return head + crc16(head).to_bytes(2, "little")


def _wire(body: bytes) -> bytes:
    return cobs.encode(body) + b"\x00"


def _corrupt(frames: dict[str, Frame]) -> list[dict[str, Any]]:
    """Streams a receiver must drop; each with a note, its bytes and the counters expected."""
    sensors = frames["sensors_typical"]
    hello = frames["hello_typical"]
    hb = frames["heartbeat_typical"]
    body = encode_body(sensors)
    nozero = encode(frames["sensors_no_zero"])
    flipped = bytearray(body)
    flipped[20] ^= 0x04  # one bit of sonar_age_ms[1]
    truncated = nozero[:-6] + b"\x00"  # one block: cut inside it
    boundary = encode(sensors)[:-6] + b"\x00"  # this cut lands on a COBS block boundary
    cut = encode(hello)[:10]
    cases: list[tuple[str, str, bytes, tuple[int, int, int]]] = [
        # (name, note, wire, (crc_errors, framing_errors, frames_ok))
        ("crc_bit_flip", "one payload bit flipped, COBS intact", _wire(bytes(flipped)),
         (1, 0, 0)),
        ("crc_swapped_bytes", "crc bytes in big-endian order", _wire(body[:-2] + body[-2:][::-1]),
         (1, 0, 0)),
        ("truncated", "last 5 bytes before the delimiter lost: the COBS block runs past the end",
         truncated, (0, 1, 0)),
        ("truncated_at_block_boundary", "last 5 bytes lost where a COBS block ends: "
         "COBS decodes, the crc catches it", boundary, (1, 0, 0)),
        ("bad_version", "version 2 with a valid crc",
         _wire(_raw_body(2, FrameType.HEARTBEAT, b"\x01\x00")), (0, 1, 0)),
        ("unknown_type", "type 0x7F with a valid crc",
         _wire(_raw_body(PROTOCOL_VERSION, 0x7F, b"\x01\x00")), (0, 1, 0)),
        ("wrong_length_short", "SENSORS type with a 10-byte payload, valid crc",
         _wire(_raw_body(PROTOCOL_VERSION, FrameType.SENSORS, bytes(range(1, 11)))), (0, 1, 0)),
        ("wrong_length_long", "HEARTBEAT with one extra payload byte, valid crc",
         _wire(_raw_body(PROTOCOL_VERSION, FrameType.HEARTBEAT, b"\x01\x00\x07")), (0, 1, 0)),
        ("too_short", "3-byte body: no room for header and crc", _wire(b"\x01\x04\x00"),
         (0, 1, 0)),
        ("bad_cobs", "COBS code 0x05 with only 2 bytes after it", bytes.fromhex("05010200"),
         (0, 1, 0)),
        ("oversize_then_valid", "100 bytes without a delimiter (> 80), then a HEARTBEAT",
         bytes([0x55] * 100) + b"\x00" + encode(hb), (0, 1, 1)),
        ("garbage_then_valid", "bootloader noise with stray 0x00s, then HELLO: resync",
         bytes.fromhex("f00f55aa001337fe00") + encode(hello), (0, 2, 1)),
        ("idle_fill_then_valid", "empty runs (0x00 0x00 0x00) are idle fill, not errors",
         b"\x00\x00\x00" + encode(hb), (0, 0, 1)),
        ("bad_between_good", "HEARTBEAT, bit-flipped SENSORS, HEARTBEAT",
         encode(hb) + _wire(bytes(flipped)) + encode(hb), (1, 0, 2)),
        ("stray_delimiter", "a 0x00 inserted into a one-block SENSORS frame: "
         "both halves are bad COBS", nozero[:30] + b"\x00" + nozero[30:], (0, 2, 0)),
        ("cut_without_delimiter", "first 10 bytes of a HELLO, then a whole HEARTBEAT: "
         "the cut frame swallows the next one (one bad run, nothing decoded)",
         cut + encode(hb), (1, 0, 0)),
    ]  # fmt: skip
    out = []
    for name, note, wire, (crc, framing, ok) in cases:
        dec = Decoder()
        got = dec.feed(wire)
        counts = (dec.crc_errors, dec.framing_errors, dec.frames_ok)
        if counts != (crc, framing, ok) or len(got) != ok or dec.pending:
            raise SystemExit(
                f"corrupt case {name}: codec counts (crc, framing, ok, pending) = "
                f"{(*counts, dec.pending)}, intended {(crc, framing, ok, 0)}"
            )
        out.append(
            {
                "name": name,
                "note": note,
                "wire": wire.hex(),
                "expect": {"crc_errors": crc, "framing_errors": framing, "frames_ok": ok},
            }
        )
    return out


def build() -> dict[str, Any]:
    """The whole vectors document, as it is written to protocol_v1.json."""
    named = _frames()
    vectors = []
    for name, frame in named:
        body = encode_body(frame)
        wire = encode(frame)
        if name == "sensors_no_zero" and (0 in body or wire[0] != len(body) + 1):
            raise SystemExit("sensors_no_zero: the body has a 0x00; pick other values")
        vectors.append(
            {
                "name": name,
                "type": frame.TYPE.name,
                "fields": _fields(frame),
                "body": body.hex(),
                "wire": wire.hex(),
            }
        )
    check = b"123456789"
    return {
        "version": PROTOCOL_VERSION,
        "crc_check": {"ascii": check.decode(), "crc": crc16(check)},
        "vectors": vectors,
        "corrupt": _corrupt(dict(named)),
    }


def render() -> str:
    """The exact text of protocol_v1.json."""
    return json.dumps(build(), indent=1) + "\n"


def main() -> None:
    """Write protocol_v1.json next to this script."""
    OUT.write_text(render())
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
