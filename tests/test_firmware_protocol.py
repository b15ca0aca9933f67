"""The firmware's protocol C code (firmware/src/protocol.c) against the Python codec.

A host build of the same C file (firmware/build/proto_host, gcc) is driven over stdin; it
must reproduce tests/vectors/protocol_v1.json byte for byte (encode and decode), count the
corrupt streams exactly as the vectors expect, and agree with services/bridge/protocol.py
on random frames and random byte streams.
"""

from __future__ import annotations

import binascii
import dataclasses
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bridge import protocol as py

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
VECTORS = ROOT / "tests" / "vectors" / "protocol_v1.json"

# Field order of each type on the host program's "encode" line (docs/protocol.md order).
ORDER = {
    "HELLO": ["name", "major", "minor", "patch", "reset_cause", "sensor_period_ms", "watchdog_ms"],
    "SENSORS": [
        "seq",
        "t_ms",
        "sonar_mm",
        "sonar_age_ms",
        "accel",
        "gyro",
        "pressure",
        "encoders",
        "flags",
    ],
    "MOTORS": ["seq", "ref_seq", "pwm"],
    "HEARTBEAT": ["seq"],
    "STATUS": [
        "t_ms",
        "flags",
        "crc_errors",
        "framing_errors",
        "rx_overruns",
        "loop_overruns",
        "last_motor_seq",
        "reset_cause",
        "frames_ok",
    ],
}
PY_CLASS = {
    "HELLO": py.Hello,
    "SENSORS": py.Sensors,
    "MOTORS": py.Motors,
    "HEARTBEAT": py.Heartbeat,
    "STATUS": py.Status,
}


def require_host_compiler() -> None:
    """Skip (not root) or fail (root) when gcc or make is missing."""
    missing = [t for t in ("gcc", "make") if shutil.which(t) is None]
    if not missing:
        return
    msg = f"host compiler missing: {', '.join(missing)} (scripts/setup.sh installs it)"
    if os.geteuid() == 0:
        pytest.fail(msg)
    pytest.skip("!!! SKIPPED, NOT ROOT: " + msg)


class Host:
    """The proto_host process: one command line in, one JSON line out."""

    def __init__(self, exe: Path) -> None:
        self.proc = subprocess.Popen(
            [str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1
        )

    def ask(self, line: str) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply: dict[str, Any] = json.loads(self.proc.stdout.readline())
        assert "error" not in reply, f"{line!r} -> {reply}"
        return reply

    def close(self) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=10)
        self.proc.stdout.close()


@pytest.fixture(scope="module")
def host() -> Iterator[Host]:
    require_host_compiler()
    res = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE), "host"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, f"make host failed:\n{res.stdout}\n{res.stderr}"
    h = Host(FIRMWARE / "build" / "proto_host")
    yield h
    h.close()


def encode_line(ftype: str, fields: dict[str, Any]) -> str:
    """The host program's "encode" command for a frame given as vector fields."""
    words: list[str] = ["encode", ftype]
    for key in ORDER[ftype]:
        v = fields[key]
        if key == "name":
            words.append(v.encode("ascii").ljust(16, b"\0").hex())
        elif isinstance(v, list | tuple):
            words += [str(int(x)) for x in v]
        else:
            words.append(str(int(v)))
    return " ".join(words)


def as_fields(frame: py.Frame) -> dict[str, Any]:
    """A Python frame as plain JSON-like fields (tuples -> lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(frame):
        v = getattr(frame, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


VECTOR_DATA: dict[str, Any] = json.loads(VECTORS.read_text()) if VECTORS.exists() else {}


def test_vectors_file_is_version_1() -> None:
    assert VECTOR_DATA.get("version") == 1, f"missing or wrong {VECTORS}"
    assert len(VECTOR_DATA["vectors"]) >= 5 and len(VECTOR_DATA["corrupt"]) >= 5


def test_crc_check_value(host: Host) -> None:
    assert host.ask("crc " + b"123456789".hex())["crc"] == 0x29B1


@pytest.mark.parametrize("vec", VECTOR_DATA.get("vectors", []), ids=lambda v: v["name"])
def test_encode_matches_vector(host: Host, vec: dict[str, Any]) -> None:
    reply = host.ask(encode_line(vec["type"], vec["fields"]))
    assert reply["body"] == vec["body"]
    assert reply["wire"] == vec["wire"]


@pytest.mark.parametrize("vec", VECTOR_DATA.get("vectors", []), ids=lambda v: v["name"])
def test_decode_matches_vector(host: Host, vec: dict[str, Any]) -> None:
    reply = host.ask("decode " + vec["wire"])
    assert (reply["crc_errors"], reply["framing_errors"], reply["frames_ok"]) == (0, 0, 1)
    [frame] = reply["frames"]
    assert frame["type"] == vec["type"]
    assert frame["fields"] == vec["fields"]


@pytest.mark.parametrize("vec", VECTOR_DATA.get("corrupt", []), ids=lambda v: v["name"])
def test_corrupt_stream_counts(host: Host, vec: dict[str, Any]) -> None:
    reply = host.ask("decode " + vec["wire"])
    got = {k: reply[k] for k in ("crc_errors", "framing_errors", "frames_ok")}
    assert got == vec["expect"]
    assert len(reply["frames"]) == vec["expect"]["frames_ok"]


def test_oversize_run_then_valid_frame(host: Host) -> None:
    """81 bytes without a delimiter are one framing error; the stream recovers after."""
    good = py.encode(py.Heartbeat(seq=7))
    reply = host.ask("decode " + (b"\x55" * 81 + b"\x00" + good).hex())
    assert (reply["crc_errors"], reply["framing_errors"], reply["frames_ok"]) == (0, 1, 1)
    assert reply["frames"][0]["fields"] == {"seq": 7}


# ------------------------------------------------------------------ property tests

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-0x8000_0000, 0x7FFF_FFFF)
sensors = st.builds(
    py.Sensors,
    seq=u16,
    t_ms=u32,
    sonar_mm=st.tuples(*[u16] * 6),
    sonar_age_ms=st.tuples(*[u16] * 6),
    accel=st.tuples(i16, i16, i16),
    gyro=st.tuples(i16, i16, i16),
    pressure=u32,
    encoders=st.tuples(i32, i32, i32),
    flags=u16,
)
motors = st.builds(py.Motors, seq=u16, ref_seq=u16, pwm=st.tuples(*[st.integers(-255, 255)] * 3))
status = st.builds(
    py.Status,
    t_ms=u32,
    flags=u16,
    crc_errors=u16,
    framing_errors=u16,
    rx_overruns=u16,
    loop_overruns=u16,
    last_motor_seq=u16,
    reset_cause=st.integers(0, 255),
    frames_ok=u16,
)
hello = st.builds(
    py.Hello,
    name=st.text("abcXYZ-_09 ", max_size=16),
    major=st.integers(0, 255),
    minor=st.integers(0, 255),
    patch=st.integers(0, 255),
    reset_cause=st.integers(0, 255),
    sensor_period_ms=u16,
    watchdog_ms=u16,
)
frames = st.one_of(sensors, motors, status, hello, st.builds(py.Heartbeat, seq=u16))
TYPE_NAME = {cls: name for name, cls in PY_CLASS.items()}


@settings(max_examples=300, deadline=None)
@given(frame=frames)
def test_random_frames_encode_and_decode_like_python(host: Host, frame: py.Frame) -> None:
    name = TYPE_NAME[type(frame)]
    reply = host.ask(encode_line(name, as_fields(frame)))
    assert bytes.fromhex(reply["wire"]) == py.encode(frame)
    back = host.ask("decode " + reply["wire"])
    assert back["frames"] == [{"type": name, "fields": as_fields(frame)}]


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600))
def test_cobs_and_crc_match_python(host: Host, data: bytes) -> None:
    assert bytes.fromhex(host.ask("cobs " + data.hex())["cobs"]) == cobs.encode(data)
    assert host.ask("crc " + data.hex())["crc"] == binascii.crc_hqx(data, 0xFFFF)


# streams mixing valid frames, corrupted frames and noise
chunks = st.one_of(
    frames.map(py.encode),
    st.tuples(frames, st.integers(0, 200), st.integers(0, 7)).map(
        lambda t: (
            lambda w: (
                w[: t[1] % len(w)]
                + bytes([w[t[1] % len(w)] ^ (1 << t[2])])
                + w[t[1] % len(w) + 1 :]
            )
        )(py.encode(t[0]))
    ),
    st.binary(max_size=40),
)


@settings(max_examples=300, deadline=None)
@given(parts=st.lists(chunks, max_size=8))
def test_random_streams_count_like_python(host: Host, parts: list[bytes]) -> None:
    stream = b"".join(parts)
    dec = py.Decoder()
    want = [{"type": TYPE_NAME[type(f)], "fields": as_fields(f)} for f in dec.feed(stream)]
    reply = host.ask("decode " + stream.hex())
    assert reply["frames"] == want
    assert (reply["crc_errors"], reply["framing_errors"], reply["frames_ok"]) == (
        dec.crc_errors,
        dec.framing_errors,
        dec.frames_ok,
    )
