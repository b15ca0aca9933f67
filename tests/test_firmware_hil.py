"""Firmware in the loop: the real firmware ELF in simavr, real pyserial on the harness pty.

Checks, through the pins and the wire protocol (services/bridge/protocol.py): HELLO at
boot; sonar, IMU, pressure and encoder values injected at the pins arrive in SENSORS; a
MOTORS frame sets the PWM and direction pins (round trip measured); host silence stops
the motors within 500 ms and raises the STATUS flag; fresh MOTORS recover; corrupted
frames are counted and never acted on; an absent IMU raises its flag without stalling the
loop; a hung firmware is reset by the AVR's hardware watchdog. Real-time mode for every
timing check. Every harness started is killed at the end.

Skip rule: without avr-gcc / libsimavr a non-root run skips loudly; as root they must be
installed (scripts/setup.sh), so their absence fails.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import os
import shutil
import statistics
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial

from services.bridge import protocol as proto
from services.common.bus import Bus, BusConfig
from services.common.keys import Keys
from services.common.messages import BridgeStatus
from services.sim.hil import (
    NO_ECHO_MM,
    FirmwareInTheLoop,
    HilSettings,
    accel_to_lsb,
    gyro_to_lsb,
    parse_pwm_line,
    pressure_to_adc,
    sonar_to_mm,
    speed_to_pulse_rate,
)
from tests.conftest import Procs, bus_env, until

SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
SIMAVR_LIB = [
    Path("/usr/lib/x86_64-linux-gnu/libsimavr.so"),
    Path("/usr/lib/aarch64-linux-gnu/libsimavr.so"),
]


def require_simulator() -> None:
    """Skip (not root) or fail (root) when the AVR toolchain or libsimavr is missing."""
    missing = [t for t in ("avr-gcc", "gcc", "make") if shutil.which(t) is None]
    if not SIMAVR_HEADER.exists():
        missing.append(str(SIMAVR_HEADER))
    if not any(p.exists() for p in SIMAVR_LIB):
        missing.append("libsimavr.so")
    if not missing:
        return
    msg = f"firmware-in-the-loop tools missing: {', '.join(missing)} (scripts/setup.sh)"
    if os.geteuid() == 0:
        pytest.fail(msg)
    pytest.skip("!!! SKIPPED, NOT ROOT: " + msg)


class Link:
    """The host side: pyserial on the pty plus the Python codec."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=0.01)
        self.dec = proto.Decoder()
        self.seq = 0

    def poll(self) -> list[tuple[float, proto.Frame]]:
        """Frames that arrived since the last call, with their monotonic arrival time."""
        data = self.ser.read(max(1, self.ser.in_waiting))
        now = time.monotonic()
        return [(now, f) for f in self.dec.feed(data)]

    def wait_for(
        self,
        pred: Callable[[proto.Frame], bool],
        timeout: float,
        keepalive: bool = False,
    ) -> tuple[float, proto.Frame]:
        """The first frame matching ``pred`` within ``timeout`` s (heartbeats sent if asked)."""
        deadline = time.monotonic() + timeout
        next_hb = 0.0
        while time.monotonic() < deadline:
            if keepalive and time.monotonic() >= next_hb:
                self.heartbeat()
                next_hb = time.monotonic() + 0.08
            for t, f in self.poll():
                if pred(f):
                    return t, f
        raise AssertionError(f"no matching frame within {timeout} s")

    def collect(self, seconds: float, keepalive: bool = False) -> list[tuple[float, proto.Frame]]:
        out: list[tuple[float, proto.Frame]] = []
        deadline = time.monotonic() + seconds
        next_hb = 0.0
        while time.monotonic() < deadline:
            if keepalive and time.monotonic() >= next_hb:
                self.heartbeat()
                next_hb = time.monotonic() + 0.08
            out += self.poll()
        return out

    def write(self, data: bytes) -> float:
        self.ser.write(data)
        self.ser.flush()
        return time.monotonic()

    def motors(self, pwm: tuple[int, int, int], ref_seq: int = 0) -> float:
        self.seq = (self.seq + 1) & 0xFFFF
        return self.write(proto.encode(proto.Motors(seq=self.seq, ref_seq=ref_seq, pwm=pwm)))

    def motors_unchecked(self, pwm: tuple[int, int, int]) -> float:
        """A MOTORS frame with any i16 words (the Python codec refuses |pwm| > 255)."""
        self.seq = (self.seq + 1) & 0xFFFF
        head = struct.pack(
            "<BBHH3h", proto.PROTOCOL_VERSION, proto.FrameType.MOTORS, self.seq, 0, *pwm
        )
        body = head + proto.crc16(head).to_bytes(2, "little")
        return self.write(proto.cobs.encode(body) + b"\x00")

    def heartbeat(self) -> float:
        self.seq = (self.seq + 1) & 0xFFFF
        return self.write(proto.encode(proto.Heartbeat(seq=self.seq)))

    def close(self) -> None:
        self.ser.close()


def is_status(f: proto.Frame) -> bool:
    return isinstance(f, proto.Status)


@pytest.fixture
def rig() -> Iterator[tuple[FirmwareInTheLoop, Link]]:
    """A real-time harness with the firmware booted (HELLO seen) and a host link open."""
    require_simulator()
    hil = FirmwareInTheLoop(HilSettings(realtime=True))
    link: Link | None = None
    try:
        port = hil.start()
        link = Link(port)
        link.wait_for(lambda f: isinstance(f, proto.Hello), 5.0)
        yield hil, link
    finally:
        if link is not None:
            link.close()
        hil.close()
        assert not hil.running


# ------------------------------------------------------------------ pure conversions


def test_conversions_to_pin_values() -> None:
    assert sonar_to_mm(1.2345) == 1234 or sonar_to_mm(1.2345) == 1235
    assert sonar_to_mm(None) == sonar_to_mm(math.inf) == sonar_to_mm(5.0) == NO_ECHO_MM
    assert sonar_to_mm(-0.1) == NO_ECHO_MM and sonar_to_mm(0.0004) == 1
    assert accel_to_lsb(9.80665) == 16384 and accel_to_lsb(-1000.0) == -32768
    assert gyro_to_lsb(math.radians(1.0)) == 131 and gyro_to_lsb(100.0) == 32767
    assert pressure_to_adc(150_000.0) == 512 and pressure_to_adc(1e9) == 1023
    assert speed_to_pulse_rate(-2 * math.pi, 48) == pytest.approx(48.0, abs=1e-12)
    assert parse_pwm_line("pwm 200 0 120 1 0 0 12345\n") == ((200, -120, 0), 12345)
    assert parse_pwm_line("time 1 2") is None
    with pytest.raises(ValueError, match="non-finite"):
        accel_to_lsb(math.nan)


# ------------------------------------------------------------------ firmware in simavr


def test_hello_and_status_at_boot() -> None:
    require_simulator()
    with FirmwareInTheLoop() as hil:
        link = Link(hil.start())
        try:
            _, hello = link.wait_for(lambda f: isinstance(f, proto.Hello), 5.0)
            assert isinstance(hello, proto.Hello)
            assert hello.name == "auv-slave"
            assert (hello.major, hello.sensor_period_ms, hello.watchdog_ms) == (1, 20, 300)
            _, st = link.wait_for(is_status, 1.0)
            assert isinstance(st, proto.Status) and st.crc_errors == st.framing_errors == 0
            print(f"\nHELLO {hello}; first STATUS {st}")
        finally:
            link.close()
    assert not hil.running


def test_injected_sensor_values_arrive(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    hil, link = rig
    ranges = (1.0, 2.5, 0.5, None, 3.2, 6.0)
    accel = (0.5, -0.25, 9.80665)
    gyro = (0.1, -0.2, 0.05)
    speeds = (50.0, 20.0, 10.0)
    hil.set_sensors(
        sonar_m=ranges,
        accel_m_s2=accel,
        gyro_rad_s=gyro,
        pressure_pa=110_000.0,
        motor_speed_rad_s=speeds,
    )
    link.collect(0.5, keepalive=True)  # a full sonar round and a fresh pressure sum
    frames = [f for _, f in link.collect(1.0, keepalive=True) if isinstance(f, proto.Sensors)]
    assert len(frames) >= 45, f"only {len(frames)} SENSORS frames in 1 s"
    periods = [b.t_ms - a.t_ms for a, b in itertools.pairwise(frames)]
    assert statistics.median(periods) == 20
    last = frames[-1]
    want_mm = [sonar_to_mm(r) for r in ranges]
    for k, (got, want) in enumerate(zip(last.sonar_mm, want_mm, strict=True)):
        if want == NO_ECHO_MM:
            assert got == NO_ECHO_MM, f"sonar {'FBLRDU'[k]}: {got} mm, expected no echo"
        else:
            assert abs(got - want) <= 4, f"sonar {'FBLRDU'[k]}: {got} mm, expected {want}"
    assert max(last.sonar_age_ms) < 150
    assert last.accel == tuple(accel_to_lsb(a) for a in accel)
    assert last.gyro == tuple(gyro_to_lsb(w) for w in gyro)
    assert last.pressure == pressure_to_adc(110_000.0) * 64
    assert last.flags & (proto.StatusFlag.IMU_FAULT | proto.StatusFlag.PRESSURE_FAULT) == 0
    first = frames[0]
    dt_s = (last.t_ms - first.t_ms) / 1000.0
    for k, w in enumerate(speeds):
        rate = (last.encoders[k] - first.encoders[k]) / dt_s
        want_rate = speed_to_pulse_rate(w)
        assert rate == pytest.approx(want_rate, rel=0.02, abs=2.0 / dt_s), f"encoder {k}"
    print(f"\nSENSORS {last}")


def test_absent_imu_raises_flag_without_stalling(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    hil, link = rig
    hil.set_raw("imu off")
    link.wait_for(
        lambda f: isinstance(f, proto.Sensors) and bool(f.flags & proto.StatusFlag.IMU_FAULT),
        0.5,
        keepalive=True,
    )
    frames = [f for _, f in link.collect(1.0, keepalive=True) if isinstance(f, proto.Sensors)]
    assert len(frames) >= 45, f"loop stalled: {len(frames)} SENSORS frames in 1 s"
    assert all(f.flags & proto.StatusFlag.IMU_FAULT for f in frames)
    hil.set_raw("imu on")  # the firmware retries once a second
    link.wait_for(
        lambda f: isinstance(f, proto.Sensors) and not f.flags & proto.StatusFlag.IMU_FAULT,
        2.0,
        keepalive=True,
    )


def test_motors_frame_sets_pins_round_trip(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    hil, link = rig
    commands = [(200, -120, 0), (300, -400, 255), (0, 0, 0), (-1, 1, -128)]
    expect = [(200, -120, 0), (255, -255, 255), (0, 0, 0), (-1, 1, -128)]
    for cmd, want in zip(commands, expect, strict=True):
        n, _, _ = hil.motors_changed()
        link.motors_unchecked(cmd)
        assert hil.wait_motors(n, 1.0) is not None
        time.sleep(0.02)
        assert hil.motors() == want
    trips = []
    for i in range(40):
        pwm = (10 + i, -(20 + i), (i * 7) % 256)
        n, _, _ = hil.motors_changed()
        t0 = link.motors(pwm)
        assert hil.wait_motors(n, 1.0) is not None
        trips.append(time.monotonic() - t0)
        time.sleep(0.01)
        assert hil.motors() == pwm
        link.poll()
    med = statistics.median(trips)
    print(
        f"\nMOTORS frame written -> pin change seen: median {med * 1e3:.2f} ms, "
        f"min {min(trips) * 1e3:.2f}, max {max(trips) * 1e3:.2f} ms over {len(trips)}"
    )
    assert med < 0.030


def test_host_silence_stops_motors_and_recovers(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    hil, link = rig
    n, _, _ = hil.motors_changed()
    t_last = link.motors((100, -50, 30))
    assert hil.wait_motors(n, 1.0) is not None
    deadline = t_last + 1.0
    while hil.motors() != (0, 0, 0) and time.monotonic() < deadline:
        link.poll()
    t_stop = time.monotonic()
    assert hil.motors() == (0, 0, 0), "motors still running 1 s after the host went silent"
    silence = t_stop - t_last
    print(f"\nhost silent -> motors zero after {silence * 1e3:.0f} ms (timeout 300 ms)")
    assert 0.25 <= silence <= 0.5
    _, st = link.wait_for(is_status, 0.5)
    assert isinstance(st, proto.Status) and st.flags & proto.StatusFlag.WATCHDOG_TRIPPED
    # a heartbeat alone does not restart the motors ...
    for _, f in link.collect(0.4, keepalive=True):
        if isinstance(f, proto.Sensors):
            assert f.flags & proto.StatusFlag.WATCHDOG_TRIPPED
    assert hil.motors() == (0, 0, 0)
    # ... a fresh MOTORS frame does, and the flag clears at once
    n, _, _ = hil.motors_changed()
    link.motors((60, 70, -80))
    assert hil.wait_motors(n, 1.0) is not None
    _, st = link.wait_for(is_status, 0.3)
    assert isinstance(st, proto.Status) and not st.flags & proto.StatusFlag.WATCHDOG_TRIPPED
    time.sleep(0.02)
    assert hil.motors() == (60, 70, -80)


MCUSR_WDRF = 8
"""MCUSR bit 3: the last reset was the watchdog's (also HELLO's reset cause 8)."""


def test_hung_firmware_is_reset_by_the_hardware_watchdog(
    rig: tuple[FirmwareInTheLoop, Link],
) -> None:
    """The AVR's own watchdog (500 ms) resets a firmware stuck in a loop: the host keeps
    sending heartbeats, so only the hardware watchdog can stop the motors. After the reset
    the motors are zero, HELLO and STATUS report the watchdog, and the firmware obeys
    MOTORS again."""
    hil, link = rig
    link.motors((100, -50, 30))
    link.collect(0.2, keepalive=True)
    assert hil.motors() == (100, -50, 30)
    assert hil.resets() == []
    t_hang_us, pc = hil.hang()
    # hung: at most what was already on the wire arrives (15 SENSORS in 0.3 s otherwise),
    # the heartbeats go unanswered, and the PWM timers keep the motors running
    frames = link.collect(0.3, keepalive=True)
    n_sensors = sum(isinstance(f, proto.Sensors) for _, f in frames)
    assert n_sensors <= 2, f"{n_sensors} SENSORS frames in the 0.3 s after the hang"
    assert hil.motors() == (100, -50, 30)
    _, hello = link.wait_for(lambda f: isinstance(f, proto.Hello), 1.5, keepalive=True)
    assert isinstance(hello, proto.Hello) and hello.reset_cause == MCUSR_WDRF
    resets = hil.resets()
    assert len(resets) == 1 and resets[0][0] & MCUSR_WDRF, resets
    hung_s = (resets[0][1] - t_hang_us) / 1e6
    _, words, t_zero_us = hil.motors_changed()
    assert words == (0, 0, 0)
    stopped_s = (t_zero_us - t_hang_us) / 1e6
    print(
        f"\nhang at pc 0x{pc:04x}: watchdog reset after {hung_s * 1e3:.0f} ms, motors zero "
        f"after {stopped_s * 1e3:.0f} ms of simulated time (WDTO_500MS)"
    )
    assert 0.45 <= hung_s <= 0.6
    assert hung_s <= stopped_s <= hung_s + 0.01
    _, st = link.wait_for(is_status, 1.0, keepalive=True)
    assert isinstance(st, proto.Status)
    assert st.reset_cause == MCUSR_WDRF and st.flags & proto.StatusFlag.WATCHDOG_RESET
    # the rebooted firmware runs normally: sensors flow and MOTORS apply again
    link.wait_for(lambda f: isinstance(f, proto.Sensors), 1.0, keepalive=True)
    link.motors((40, 0, -40))
    link.collect(0.2, keepalive=True)
    assert hil.motors() == (40, 0, -40)
    assert len(hil.resets()) == 1


def test_bridge_reports_the_watchdog_reset(procs: Procs, router: str) -> None:
    """The bridge service (a real process on a real router) on the firmware's pty: a hang
    is a reset the operator sees, in BridgeStatus and as a warning in the bridge's log."""
    require_simulator()
    robot = "wdtbridge"
    keys = Keys(robot)
    with FirmwareInTheLoop(HilSettings(realtime=True)) as hil:
        port = hil.start()
        env = {
            **bus_env(router),
            "AUV_CONFIG": "/dev/null",
            "AUV_ROBOT__ID": robot,
            "AUV_BRIDGE__PORT": port,
        }
        procs.python("bridge", "services.bridge", env=env)

        async def main() -> None:
            async with Bus(BusConfig(connect=[router], open_timeout_s=5), keys, "dashboard") as bus:
                status = bus.subscribe(keys.bridge_status, BridgeStatus, maxsize=256)
                what = "no matching BridgeStatus"
                st = await until(status.get, lambda s: s.connected and s.firmware != "", 20, what)
                assert (st.fw_reset_cause, st.fw_watchdog_reset) == (1, False)  # power-on
                hil.hang()
                st = await until(status.get, lambda s: s.fw_watchdog_reset, 3, what)
                assert st.fw_reset_cause == MCUSR_WDRF and st.connected
                print(f"\nBridgeStatus after the hang: {st}")

        asyncio.run(main())
        assert [c for c, _ in hil.resets()] == [MCUSR_WDRF]
    log = procs.log("bridge")
    assert "device_reset_by_watchdog reset_cause=8" in log, log[-2000:]


def corrupt_one_bit(frame: proto.Frame, bit: int) -> bytes:
    """The wire bytes of ``frame`` with one payload bit flipped before COBS (valid COBS)."""
    body = bytearray(proto.encode_body(frame))
    body[2 + bit // 8] ^= 1 << (bit % 8)
    return proto.cobs.encode(bytes(body)) + b"\x00"


def test_corrupted_frames_are_counted_not_acted_on(
    rig: tuple[FirmwareInTheLoop, Link],
) -> None:
    hil, link = rig
    n, _, _ = hil.motors_changed()
    link.motors((50, 50, 50))
    assert hil.wait_motors(n, 1.0) is not None
    applied = link.seq
    _, base = link.wait_for(
        lambda f: isinstance(f, proto.Status) and f.last_motor_seq == applied, 1.5, keepalive=True
    )
    assert isinstance(base, proto.Status)
    bad = corrupt_one_bit(proto.Motors(seq=999, ref_seq=0, pwm=(200, -200, 200)), bit=37)
    wrong_version = bytearray(proto.encode_body(proto.Heartbeat(seq=5)))
    wrong_version[0] = 2
    wrong_version[-2:] = proto.crc16(bytes(wrong_version[:-2])).to_bytes(2, "little")
    link.write(bad)
    link.write(proto.cobs.encode(bytes(wrong_version)) + b"\x00")
    link.collect(0.2, keepalive=True)
    assert hil.motors() == (50, 50, 50), "a corrupted MOTORS frame was acted on"
    _, st = link.wait_for(
        lambda f: isinstance(f, proto.Status) and f.t_ms > base.t_ms, 1.5, keepalive=True
    )
    assert isinstance(st, proto.Status)
    assert st.crc_errors == base.crc_errors + 1
    assert st.framing_errors == base.framing_errors + 1
    assert st.last_motor_seq == base.last_motor_seq
    assert st.frames_ok > base.frames_ok  # the heartbeats
    print(f"\nSTATUS before {base}\nSTATUS after  {st}")


@pytest.mark.parametrize("realtime", [True, False], ids=["throttled", "unthrottled"])
def test_simulated_speed(realtime: bool) -> None:
    require_simulator()
    with FirmwareInTheLoop(HilSettings(realtime=realtime, wait_for_open=False)) as hil:
        hil.start()
        sim0, wall0 = hil.clock()
        time.sleep(1.0)
        sim1, wall1 = hil.clock()
        factor = (sim1 - sim0) / (wall1 - wall0)
        print(f"\n{'throttled' if realtime else 'unthrottled'}: real-time factor {factor:.2f}")
        if realtime:
            assert factor == pytest.approx(1.0, abs=0.03)
        else:
            assert factor > 1.5
    assert not hil.running


# ------------------------------------------------------------------ HELLO while the host is silent


def hello_after_open(port: str, timeout: float) -> tuple[float, proto.Hello]:
    """Open ``port`` (pyserial flushes what was waiting) and time the first HELLO."""
    link = Link(port)
    try:
        t_open = time.monotonic()
        t, f = link.wait_for(lambda f: isinstance(f, proto.Hello), timeout)
        assert isinstance(f, proto.Hello)
        return t - t_open, f
    finally:
        link.close()


def test_late_open_without_reset_gets_a_repeated_hello() -> None:
    """The AVR boots at once (no reset on open); a host opening 2.3 s later missed the boot
    HELLO, and gets a repeat within the 1 s period (+ margin)."""
    require_simulator()
    with FirmwareInTheLoop(HilSettings(wait_for_open=False)) as hil:
        port = hil.start()
        time.sleep(2.3)
        waits = []
        for pause in (0.0, 0.0, 0.45):  # opened late, then reopened at once and after 0.45 s
            time.sleep(pause)
            wait, hello = hello_after_open(port, 2.0)
            waits.append(wait)
            assert hello.name == "auv-slave" and hello.reset_cause == 1  # still the power-on
        print(f"\nHELLO after a late open / reopens: {[round(w * 1e3) for w in waits]} ms")
        assert max(waits) < 1.2


def test_reopen_after_session_gets_hello(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    """A host that talked, closed the port and reopened it (no reset) hears HELLO again."""
    hil, link = rig
    link.motors((40, 0, 0))
    link.collect(0.3, keepalive=True)
    link.close()
    wait, _ = hello_after_open(hil.port, 2.0)
    print(f"\nHELLO {wait * 1e3:.0f} ms after reopening (300 ms silence + repeat)")
    assert wait < 1.2


def test_no_hello_repeat_while_the_host_talks(rig: tuple[FirmwareInTheLoop, Link]) -> None:
    """Heartbeats alone keep the trip latched (motors at zero) but stop the HELLO repeats:
    a host that sends anything has had its HELLO."""
    _, link = rig
    frames = [f for _, f in link.collect(2.5, keepalive=True)]
    assert not [f for f in frames if isinstance(f, proto.Hello)]
    assert sum(isinstance(f, proto.Sensors) for f in frames) >= 110
    # silent for 2.5 s: HELLO at the trip (300 ms) and then every second
    t0 = time.monotonic()
    hellos = [t - t0 for t, f in link.collect(2.5) if isinstance(f, proto.Hello)]
    print(f"\nHELLO repeats while silent at {[round(t * 1e3) for t in hellos]} ms")
    assert len(hellos) in (2, 3) and 0.25 < hellos[0] < 0.45
    gaps = [b - a for a, b in itertools.pairwise(hellos)]
    assert all(0.95 < g < 1.06 for g in gaps), gaps
