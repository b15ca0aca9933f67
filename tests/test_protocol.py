"""Wire protocol v1 codec: shared vectors, round trips, and a decoder that never raises."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bridge.protocol import (
    MAX_ENCODED,
    NO_ECHO,
    CrcError,
    Decoder,
    Frame,
    FramingError,
    Heartbeat,
    Hello,
    Motors,
    ProtocolError,
    Sensors,
    Status,
    crc16,
    decode_body,
    encode,
    encode_body,
)

VECTORS_DIR = Path(__file__).parent / "vectors"
VECTORS = json.loads((VECTORS_DIR / "protocol_v1.json").read_text())
CLASSES: dict[str, type] = {
    "HELLO": Hello,
    "SENSORS": Sensors,
    "MOTORS": Motors,
    "HEARTBEAT": Heartbeat,
    "STATUS": Status,
}


# ----------------------------------------------------------- independent references
# Written from the definitions (not from the codec) so the vectors are checked twice.


def ref_crc(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no xorout."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def ref_cobs(data: bytes) -> bytes:
    """COBS encoding for bodies shorter than 254 bytes: each 0x00 becomes the distance to
    the next one (the last group's distance runs to the end)."""
    assert len(data) < 254
    out = bytearray()
    for group in data.split(b"\x00"):
        out.append(len(group) + 1)
        out += group
    return bytes(out)


def frame_from_fields(kind: str, fields: dict[str, Any]) -> Frame:
    cls = CLASSES[kind]
    frame: Frame = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
    return frame


# ----------------------------------------------------------- vectors


def load_make_vectors() -> Any:
    spec = importlib.util.spec_from_file_location("make_vectors", VECTORS_DIR / "make_vectors.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_vectors_file_is_what_the_script_generates() -> None:
    text = (VECTORS_DIR / "protocol_v1.json").read_text()
    assert text == load_make_vectors().render(), "run tests/vectors/make_vectors.py"


def test_crc_check_value() -> None:
    check = VECTORS["crc_check"]
    assert check["crc"] == 0x29B1
    assert crc16(check["ascii"].encode()) == 0x29B1
    assert ref_crc(check["ascii"].encode()) == 0x29B1


def test_vectors_cover_every_type_and_the_edges() -> None:
    kinds = {v["type"] for v in VECTORS["vectors"]}
    assert kinds == set(CLASSES)
    bodies = {v["name"]: bytes.fromhex(v["body"]) for v in VECTORS["vectors"]}
    assert bodies["sensors_zeros"].count(0) >= 58
    assert 0 not in bodies["sensors_no_zero"] and len(bodies["sensors_no_zero"]) == 64
    fields = {v["name"]: v["fields"] for v in VECTORS["vectors"]}
    assert min(fields["motors_negative"]["pwm"]) == -255
    assert fields["sensors_min_no_echo"]["sonar_mm"] == [NO_ECHO] * 6
    corrupt = {c["name"] for c in VECTORS["corrupt"]}
    assert {"crc_bit_flip", "truncated", "bad_version", "unknown_type"} <= corrupt
    assert {"wrong_length_short", "garbage_then_valid", "oversize_then_valid"} <= corrupt


@pytest.mark.parametrize("vec", VECTORS["vectors"], ids=lambda v: v["name"])
def test_vector(vec: dict[str, Any]) -> None:
    frame = frame_from_fields(vec["type"], vec["fields"])
    body, wire = bytes.fromhex(vec["body"]), bytes.fromhex(vec["wire"])
    assert encode_body(frame) == body
    assert encode(frame) == wire
    # Independent checks of the bytes: CRC little-endian at the end, COBS, one delimiter.
    assert body[0] == 1 and body[1] == frame.TYPE
    assert int.from_bytes(body[-2:], "little") == ref_crc(body[:-2])
    assert wire == ref_cobs(body) + b"\x00"
    assert wire.count(0) == 1 and wire[-1] == 0
    dec = Decoder()
    assert dec.feed(wire) == [frame]
    assert (dec.frames_ok, dec.crc_errors, dec.framing_errors) == (1, 0, 0)
    assert decode_body(body) == frame


@pytest.mark.parametrize("case", VECTORS["corrupt"], ids=lambda c: c["name"])
def test_corrupt_vector(case: dict[str, Any]) -> None:
    dec = Decoder()
    frames = dec.feed(bytes.fromhex(case["wire"]))
    expect = case["expect"]
    assert dec.crc_errors == expect["crc_errors"]
    assert dec.framing_errors == expect["framing_errors"]
    assert dec.frames_ok == expect["frames_ok"] == len(frames)


def test_decode_body_says_which_check_failed() -> None:
    body = bytearray(encode_body(Heartbeat(7)))
    with pytest.raises(FramingError, match="version 2"):
        bad = bytes([2]) + bytes(body[1:-2])
        decode_body(bad + crc16(bad).to_bytes(2, "little"))
    body[2] ^= 1
    with pytest.raises(CrcError):
        decode_body(bytes(body))
    with pytest.raises(FramingError, match="shorter"):
        decode_body(b"\x01\x04\x00")


# ----------------------------------------------------------- strategies

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-0x8000_0000, 0x7FFF_FFFF)
pwm = st.integers(-255, 255)


def tup(s: st.SearchStrategy[int], n: int) -> st.SearchStrategy[tuple[int, ...]]:
    return st.tuples(*([s] * n))


names = st.text(alphabet=st.characters(min_codepoint=1, max_codepoint=127), min_size=0, max_size=16)
hellos = st.builds(Hello, names, u8, u8, u8, u8, u16, u16)
sensors = st.builds(
    Sensors, u16, u32, tup(u16, 6), tup(u16, 6), tup(i16, 3), tup(i16, 3), u32, tup(i32, 3), u16
)
motors = st.builds(Motors, u16, u16, tup(pwm, 3))
heartbeats = st.builds(Heartbeat, u16)
statuses = st.builds(Status, u32, u16, u16, u16, u16, u16, u16, u8, u16)
frames = st.one_of(hellos, sensors, motors, heartbeats, statuses)


# ----------------------------------------------------------- properties


@given(frames)
def test_round_trip(frame: Frame) -> None:
    wire = encode(frame)
    assert wire.count(0) == 1 and wire.endswith(b"\x00")
    assert len(wire) == len(encode_body(frame)) + 2  # bodies < 254 bytes: one COBS code byte
    dec = Decoder()
    assert dec.feed(wire) == [frame]
    assert (dec.frames_ok, dec.crc_errors, dec.framing_errors, dec.pending) == (1, 0, 0, 0)


@given(st.binary(max_size=600))
def test_random_bytes_never_raise_and_are_counted(data: bytes) -> None:
    dec = Decoder()
    out = dec.feed(data)
    assert len(out) == dec.frames_ok
    runs = [r for r in data.split(b"\x00")[:-1] if r]  # delimited, non-empty runs
    bad = dec.crc_errors + dec.framing_errors
    # Every delimited run is exactly one frame or one error; an oversize undelimited tail
    # is one more error.
    tail = data.split(b"\x00")[-1]
    assert dec.frames_ok + bad == len(runs) + (1 if len(tail) > MAX_ENCODED else 0)
    assert dec.pending <= MAX_ENCODED


@given(frames, st.data())
def test_flipped_body_bit_is_a_crc_error(frame: Frame, data: st.DataObject) -> None:
    body = bytearray(encode_body(frame))
    bit = data.draw(st.integers(0, len(body) * 8 - 1))
    body[bit // 8] ^= 1 << (bit % 8)
    dec = Decoder()
    assert dec.feed(ref_cobs(bytes(body)) + b"\x00") == []
    assert (dec.crc_errors, dec.framing_errors, dec.frames_ok) == (1, 0, 0)


@given(frames, st.data())
def test_corrupted_wire_never_raises(frame: Frame, data: st.DataObject) -> None:
    wire = bytearray(encode(frame))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(wire) - 2))
        wire[i] = data.draw(u8)
    dec = Decoder()
    out = dec.feed(bytes(wire) + encode(Heartbeat(42)))
    # Whatever happened to the first frame, the stream is in step again after it.
    assert out[-1] == Heartbeat(42)
    assert dec.frames_ok == len(out)
    runs = [r for r in bytes(wire).split(b"\x00") if r]
    assert dec.frames_ok + dec.crc_errors + dec.framing_errors == len(runs) + 1


@given(st.binary(max_size=300), frames)
def test_valid_frame_after_garbage_is_recovered(garbage: bytes, frame: Frame) -> None:
    dec = Decoder()
    out = dec.feed(garbage + b"\x00" + encode(frame))
    assert out and out[-1] == frame


@given(st.lists(frames, min_size=1, max_size=4), st.binary(max_size=20))
@settings(max_examples=50)
def test_split_at_every_byte_boundary(batch: list[Frame], noise: bytes) -> None:
    stream = noise + b"\x00" + b"".join(encode(f) for f in batch)
    whole = Decoder()
    expect = whole.feed(stream)
    assert expect[-len(batch) :] == batch
    for cut in range(len(stream) + 1):
        dec = Decoder()
        got = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
        assert got == expect, cut
        counts = (dec.frames_ok, dec.crc_errors, dec.framing_errors)
        assert counts == (whole.frames_ok, whole.crc_errors, whole.framing_errors)


@given(st.lists(frames, min_size=1, max_size=6), st.data())
def test_random_chunking_decodes_the_same(batch: list[Frame], data: st.DataObject) -> None:
    stream = b"".join(encode(f) for f in batch)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=12)))
    dec = Decoder()
    got: list[Frame] = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True):
        got += dec.feed(stream[a:b])
    assert got == batch


def test_oversize_run_counts_once_even_byte_by_byte() -> None:
    dec = Decoder()
    for _ in range(500):
        assert dec.feed(b"\x55") == []
        assert dec.pending <= MAX_ENCODED
    assert dec.framing_errors == 1
    assert dec.feed(b"\x00" + encode(Heartbeat(3))) == [Heartbeat(3)]
    assert (dec.framing_errors, dec.crc_errors, dec.frames_ok) == (1, 0, 1)


def test_a_run_of_exactly_max_encoded_is_not_oversize() -> None:
    # 80 bytes of one COBS block: decodes to an 79-byte body, a framing error of length
    # (it would also be one if oversize), yet the decoder must not skip the next frame.
    dec = Decoder()
    run = bytes([MAX_ENCODED]) + bytes([0x11] * (MAX_ENCODED - 1))
    assert dec.feed(run + b"\x00" + encode(Heartbeat(9))) == [Heartbeat(9)]
    assert (dec.crc_errors + dec.framing_errors, dec.frames_ok) == (1, 1)


# ----------------------------------------------------------- encoder validation

# Every scalar or array field, with its legal range on the host side.
RANGES: dict[type, dict[str, tuple[int, int]]] = {
    Hello: {
        "major": (0, 255),
        "minor": (0, 255),
        "patch": (0, 255),
        "reset_cause": (0, 255),
        "sensor_period_ms": (0, 0xFFFF),
        "watchdog_ms": (0, 0xFFFF),
    },
    Sensors: {
        "seq": (0, 0xFFFF),
        "t_ms": (0, 0xFFFF_FFFF),
        "sonar_mm": (0, 0xFFFF),
        "sonar_age_ms": (0, 0xFFFF),
        "accel": (-0x8000, 0x7FFF),
        "gyro": (-0x8000, 0x7FFF),
        "pressure": (0, 0xFFFF_FFFF),
        "encoders": (-0x8000_0000, 0x7FFF_FFFF),
        "flags": (0, 0xFFFF),
    },
    Motors: {"seq": (0, 0xFFFF), "ref_seq": (0, 0xFFFF), "pwm": (-255, 255)},
    Heartbeat: {"seq": (0, 0xFFFF)},
    Status: {
        "t_ms": (0, 0xFFFF_FFFF),
        "flags": (0, 0xFFFF),
        "crc_errors": (0, 0xFFFF),
        "framing_errors": (0, 0xFFFF),
        "rx_overruns": (0, 0xFFFF),
        "loop_overruns": (0, 0xFFFF),
        "last_motor_seq": (0, 0xFFFF),
        "reset_cause": (0, 255),
        "frames_ok": (0, 0xFFFF),
    },
}


def test_ranges_table_lists_every_integer_field() -> None:
    for cls, table in RANGES.items():
        names = {f.name for f in dataclasses.fields(cls)} - {"name"}
        assert set(table) == names, cls


@given(frames, st.data())
def test_out_of_range_field_raises_naming_it(frame: Frame, data: st.DataObject) -> None:
    table = RANGES[type(frame)]
    name = data.draw(st.sampled_from(sorted(table)))
    lo, hi = table[name]
    bad = data.draw(st.one_of(st.integers(max_value=lo - 1), st.integers(min_value=hi + 1)))
    value = getattr(frame, name)
    if isinstance(value, tuple):
        k = data.draw(st.integers(0, len(value) - 1))
        new: Any = (*value[:k], bad, *value[k + 1 :])
        where = f"{type(frame).__name__}.{name}[{k}]"
    else:
        new, where = bad, f"{type(frame).__name__}.{name}"
    with pytest.raises(ProtocolError) as err:
        encode(dataclasses.replace(frame, **{name: new}))
    assert where in str(err.value) and str(bad) in str(err.value)


@pytest.mark.parametrize(
    ("frame", "match"),
    [
        (Motors(1, 2, (256, 0, 0)), r"Motors\.pwm\[0\] = 256"),
        (Motors(1, 2, (0, 0, -256)), r"Motors\.pwm\[2\] = -256"),
        (Motors(1, 2, (0, 0)), r"Motors\.pwm = \(0, 0\)"),  # type: ignore[arg-type]
        (Motors(1, 2, (0, 1.5, 0)), r"Motors\.pwm\[1\] = 1\.5 is not an integer"),  # type: ignore[arg-type]
        (Heartbeat(True), r"Heartbeat\.seq = True is a bool"),
        (Hello("x" * 17, 1, 0, 0, 1, 20, 300), r"Hello\.name = 'x{17}'"),
        (Hello("héllo", 1, 0, 0, 1, 20, 300), r"Hello\.name = 'héllo' is not ASCII"),
        (Hello("a\x00b", 1, 0, 0, 1, 20, 300), r"Hello\.name .* without NUL"),
    ],
)
def test_invalid_fields_are_named(frame: Frame, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        encode(frame)


def test_integer_like_values_are_accepted() -> None:
    class Word:
        def __index__(self) -> int:
            return 200

    assert encode(Motors(1, 2, (Word(), 0, 0))) == encode(Motors(1, 2, (200, 0, 0)))  # type: ignore[arg-type]


def test_lists_encode_like_tuples() -> None:
    assert encode(Motors(1, 2, [3, -4, 5])) == encode(Motors(1, 2, (3, -4, 5)))  # type: ignore[arg-type]


def test_non_ascii_name_from_a_device_does_not_break_the_decoder() -> None:
    head = bytes([1, 1]) + b"fw\xff\xfe" + bytes(12) + bytes([1, 0, 0, 1, 20, 0, 44, 1])
    body = head + crc16(head).to_bytes(2, "little")
    frame = decode_body(body)
    assert isinstance(frame, Hello)
    assert frame.name == "fw\ufffd\ufffd" and frame.watchdog_ms == 300


def test_delimited_oversize_run_is_a_framing_error_not_a_crc_error() -> None:
    run = ref_cobs(bytes([1, 2]) + bytes(range(1, 90)))  # valid COBS, 91 bytes, bad crc
    assert len(run) > MAX_ENCODED
    dec = Decoder()
    assert dec.feed(run + b"\x00") == []
    assert (dec.crc_errors, dec.framing_errors) == (0, 1)
