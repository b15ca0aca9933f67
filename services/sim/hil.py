"""Firmware in the loop: the real Arduino firmware, run by simavr, as the simulated robot.

:class:`FirmwareInTheLoop` builds (if needed) and starts ``firmware/build/harness``, a C
program that runs the unmodified firmware ELF in simavr, bridges its UART0 to a
pseudo-terminal (the bridge opens that path as it would open the robot's USB serial port)
and drives the sensor pins from a line protocol on its stdin (firmware/README.md). This
module converts the simulated robot's physical values into pin values and reads the motor
outputs back::

    with FirmwareInTheLoop() as hil:
        port = hil.start()                       # -> "/dev/pts/N" for the bridge
        hil.set_sensors(sonar_m=(1.2, None, 3.0, 3.0, 0.4, 2.0), depth_pa=109_000.0)
        thrust, steer, ballast = hil.motors()    # signed PWM words, -255..255

Threads, not asyncio: one daemon thread reads the harness's stdout; commands may be sent
from any thread (each line is written whole). Every method returns at once except
:meth:`clock` (waits for the harness's reply), :meth:`start` (runs ``make`` and waits for
the pty path) and :meth:`close`: call those through ``asyncio.to_thread`` from a service.

Units: sonar ranges in m, specific force in m/s^2, angular rates in rad/s (FLU body frame,
as the IMU is mounted aligned with it), absolute pressure in Pa, motor-shaft speeds in
rad/s. Pin-value conversions are the pure functions below.
"""

from __future__ import annotations

import contextlib
import math
import subprocess
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from services.sim.config import FIRMWARE_DIR, HilSettings

__all__ = [
    "ATMOSPHERE_PA",
    "FIRMWARE_DIR",
    "NO_ECHO_MM",
    "STANDARD_GRAVITY",
    "FirmwareInTheLoop",
    "HilError",
    "HilSettings",
    "accel_to_lsb",
    "gyro_to_lsb",
    "parse_pwm_line",
    "pressure_to_adc",
    "sonar_to_mm",
    "speed_to_pulse_rate",
]

NO_ECHO_MM = 0xFFFF
"""Harness and wire value of a sonar with no echo (mm)."""

STANDARD_GRAVITY = 9.80665
"""m/s^2 per g, for the accelerometer scale."""

ATMOSPHERE_PA = 101_325.0
"""Standard atmosphere (Pa): the pressure pin's value until set_sensors says otherwise."""


class HilError(RuntimeError):
    """The harness could not be built or started, or it stopped."""


# --------------------------------------------------------------------------- conversions


def sonar_to_mm(range_m: float | None, max_range_m: float = 5.0) -> int:
    """Range (m) to the harness's echo value (mm): ``round(1000 * r)``.

    None, NaN, a range <= 0 or >= ``max_range_m`` mean no echo: ``NO_ECHO_MM``.
    """
    if range_m is None or not math.isfinite(range_m) or range_m <= 0.0:
        return NO_ECHO_MM
    if range_m >= max_range_m:
        return NO_ECHO_MM
    return min(max(round(range_m * 1000.0), 1), NO_ECHO_MM - 1)


def _int16(x: float) -> int:
    if not math.isfinite(x):
        raise ValueError(f"non-finite IMU value {x!r}")
    return min(max(round(x), -32768), 32767)


def accel_to_lsb(a_m_s2: float, lsb_per_g: float = 16384.0) -> int:
    """Specific force (m/s^2) to the raw accelerometer register: a / g0 * LSB/g, int16."""
    return _int16(a_m_s2 / STANDARD_GRAVITY * lsb_per_g)


def gyro_to_lsb(w_rad_s: float, lsb_per_dps: float = 131.0) -> int:
    """Angular rate (rad/s) to the raw gyroscope register: w * 180/pi * LSB/(deg/s), int16."""
    return _int16(math.degrees(w_rad_s) * lsb_per_dps)


def pressure_to_adc(p_abs_pa: float, full_scale_pa: float = 300_000.0) -> int:
    """Absolute pressure (Pa) to ADC counts 0..1023: round(1023 * p / full scale).

    The firmware sends counts x 64 (the sum of 64 conversions), so the SENSORS reading is
    proportional to absolute pressure as docs/protocol.md requires.
    """
    if not math.isfinite(p_abs_pa):
        raise ValueError(f"non-finite pressure {p_abs_pa!r} Pa")
    return min(max(round(1023.0 * p_abs_pa / full_scale_pa), 0), 1023)


def speed_to_pulse_rate(speed_rad_s: float, ppr: int = 48) -> float:
    """Motor-shaft speed (rad/s) to encoder pulses per second: |w| * R / (2 pi).

    The encoders are single-channel: the firmware gives counts the sign of the motor's
    direction pin, so the rate's sign is dropped here.
    """
    if not math.isfinite(speed_rad_s):
        raise ValueError(f"non-finite motor speed {speed_rad_s!r} rad/s")
    return abs(speed_rad_s) * ppr / (2.0 * math.pi)


def parse_pwm_line(line: str) -> tuple[tuple[int, int, int], int] | None:
    """Parse ``pwm D1 DIR1 D2 DIR2 D3 DIR3 T_US`` into ((w1, w2, w3), t_us).

    Each word is duty * (-1 if dir else +1), in -255..255; t_us is simulated time (us).
    Returns None for any other line.
    """
    parts = line.split()
    if len(parts) != 8 or parts[0] != "pwm":
        return None
    try:
        v = [int(x) for x in parts[1:]]
    except ValueError:
        return None
    words = tuple(-v[2 * k] if v[2 * k + 1] else v[2 * k] for k in range(3))
    return (words[0], words[1], words[2]), v[6]


# --------------------------------------------------------------------------- the process


class FirmwareInTheLoop:
    """The firmware ELF running in simavr behind a pty, with its sensor pins driven.

    Lifecycle: ``start()`` -> pty path; ``set_sensors(...)`` any number of times;
    ``motors()`` whenever; ``close()`` (also on ``with`` exit) kills the harness.
    """

    def __init__(self, settings: HilSettings | None = None) -> None:
        self.settings = settings or HilSettings()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._stderr: IO[str] | None = None
        self._lock = threading.Lock()
        self._pwm: tuple[int, int, int] = (0, 0, 0)
        self._pwm_t_us = 0
        self._pwm_changes = 0
        self._pwm_cv = threading.Condition(self._lock)
        self._stdin_lock = threading.Lock()  # whole command lines from any thread
        self._clock_reply: list[tuple[int, int]] = []
        self._hang_reply: list[tuple[int, int]] = []
        self._resets: list[tuple[int, int]] = []
        self._port: str | None = None

    # -- lifecycle

    @property
    def port(self) -> str:
        """The pty slave path the bridge opens (valid after :meth:`start`)."""
        if self._port is None:
            raise HilError("FirmwareInTheLoop.start() has not run")
        return self._port

    def build(self) -> tuple[Path, Path]:
        """Run ``make firmware harness`` in the firmware directory; return (harness, ELF)."""
        fw = self.settings.firmware_dir
        res = subprocess.run(
            ["make", "-s", "-C", str(fw), "firmware", "harness"],
            capture_output=True,
            text=True,
            timeout=self.settings.start_timeout_s,
            check=False,
        )
        if res.returncode != 0:
            raise HilError(f"firmware build failed in {fw}:\n{res.stdout}\n{res.stderr}")
        return fw / "build" / "harness", fw / "build" / "auv_slave.elf"

    def start(self) -> str:
        """Build if needed, start the harness, return the pty path (blocks for the build).

        The pins start level, at rest, at the surface (1 g up, no rotation, 101325 Pa, no
        echoes, encoders still) until :meth:`set_sensors` changes them.
        """
        if self._proc is not None:
            return self.port
        harness, elf = self.build()
        args = [str(harness)]
        if not self.settings.realtime:
            args.append("--unthrottled")
        if not self.settings.wait_for_open:
            args.append("--no-wait")
        args += ["--sound-speed", repr(self.settings.sound_speed_m_s), str(elf)]
        self._stderr = tempfile.TemporaryFile("w+")  # noqa: SIM115 (lives as long as the process)
        self._proc = subprocess.Popen(
            args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            bufsize=1,
        )
        assert self._proc.stdout is not None
        first = self._proc.stdout.readline().strip()
        if not first.startswith("/dev/"):
            err = self._stderr_text()
            self.close()
            raise HilError(f"harness did not print a pty path (got {first!r}): {err}")
        self._port = first
        self._reader = threading.Thread(target=self._read_loop, name="hil-reader", daemon=True)
        self._reader.start()
        # plausible pins before the firmware boots: level and at rest at the surface
        self.set_sensors(
            sonar_m=(None,) * 6,
            accel_m_s2=(0.0, 0.0, STANDARD_GRAVITY),
            gyro_rad_s=(0.0, 0.0, 0.0),
            pressure_pa=ATMOSPHERE_PA,
            motor_speed_rad_s=(0.0, 0.0, 0.0),
        )
        return first

    def close(self) -> None:
        """Stop the harness (quit, then kill) and join the reader thread. Idempotent."""
        proc, self._proc = self._proc, None
        if proc is not None:
            with contextlib.suppress(OSError, ValueError):
                assert proc.stdin is not None
                proc.stdin.write("quit\n")
                proc.stdin.flush()
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
            # the reader ends at the pipe's EOF; close the pipes only after it has
            if self._reader is not None:
                self._reader.join(timeout=5.0)
                self._reader = None
            for f in (proc.stdin, proc.stdout):
                with contextlib.suppress(OSError, ValueError):
                    if f is not None:
                        f.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> FirmwareInTheLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def running(self) -> bool:
        """True while the harness process is alive."""
        return self._proc is not None and self._proc.poll() is None

    # -- inputs

    def _send(self, line: str) -> None:
        proc = self._proc
        if proc is None or proc.stdin is None or proc.poll() is not None:
            raise HilError(f"harness is not running: {self._stderr_text()}")
        with self._stdin_lock:
            proc.stdin.write(line + "\n")
            proc.stdin.flush()

    def set_sensors(
        self,
        *,
        sonar_m: Sequence[float | None] | None = None,
        accel_m_s2: Sequence[float] | None = None,
        gyro_rad_s: Sequence[float] | None = None,
        pressure_pa: float | None = None,
        motor_speed_rad_s: Sequence[float] | None = None,
    ) -> None:
        """Drive the sensor pins from physical values; arguments left None keep their pins.

        ``sonar_m``: six ranges F, B, L, R, D, U (m; None = no echo). ``accel_m_s2`` and
        ``gyro_rad_s``: specific force and angular rate, x, y, z in the FLU body frame
        (both must be given together). ``pressure_pa``: absolute pressure (Pa).
        ``motor_speed_rad_s``: shaft speeds of thrust, steer, ballast (rad/s).
        """
        s = self.settings
        if sonar_m is not None:
            if len(sonar_m) != 6:
                raise ValueError(f"sonar_m needs 6 ranges (F,B,L,R,D,U), got {len(sonar_m)}")
            mm = [sonar_to_mm(r, s.sonar_max_range_m) for r in sonar_m]
            self._send("sonar " + " ".join(map(str, mm)))
        if (accel_m_s2 is None) != (gyro_rad_s is None):
            raise ValueError("accel_m_s2 and gyro_rad_s must be given together")
        if accel_m_s2 is not None and gyro_rad_s is not None:
            if len(accel_m_s2) != 3 or len(gyro_rad_s) != 3:
                raise ValueError("accel_m_s2 and gyro_rad_s need 3 components each")
            raw = [accel_to_lsb(a, s.accel_lsb_per_g) for a in accel_m_s2]
            raw += [gyro_to_lsb(w, s.gyro_lsb_per_dps) for w in gyro_rad_s]
            self._send("imu " + " ".join(map(str, raw)))
        if pressure_pa is not None:
            self._send(f"pressure {pressure_to_adc(pressure_pa, s.pressure_full_scale_pa)}")
        if motor_speed_rad_s is not None:
            if len(motor_speed_rad_s) != 3:
                raise ValueError("motor_speed_rad_s needs 3 speeds (thrust, steer, ballast)")
            rates = [speed_to_pulse_rate(w, s.encoder_ppr) for w in motor_speed_rad_s]
            self._send("enc " + " ".join(f"{r:.3f}" for r in rates))

    def set_raw(self, line: str) -> None:
        """Send one harness command as is (e.g. ``"imu off"``, ``"pressure 512"``)."""
        self._send(line)

    # -- outputs

    def motors(self) -> tuple[int, int, int]:
        """Latest motor outputs read from the pins: duty * sign, -255..255 each."""
        with self._lock:
            return self._pwm

    def motors_changed(self) -> tuple[int, tuple[int, int, int], int]:
        """(number of changes seen, latest words, simulated time of the change in us)."""
        with self._lock:
            return self._pwm_changes, self._pwm, self._pwm_t_us

    def wait_motors(self, after_changes: int, timeout_s: float) -> tuple[int, int, int] | None:
        """Block until more than ``after_changes`` output changes were seen; None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._pwm_cv:
            while self._pwm_changes <= after_changes:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._pwm_cv.wait(left)
            return self._pwm

    def _ask(
        self, command: str, replies: list[tuple[int, int]], timeout_s: float
    ) -> tuple[int, int]:
        """Send ``command`` and wait for the first reply the reader files in ``replies``."""
        with self._lock:
            replies.clear()
        self._send(command)
        deadline = time.monotonic() + timeout_s
        with self._pwm_cv:
            while not replies:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise HilError(f"harness did not answer {command!r}")
                self._pwm_cv.wait(left)
            return replies[0]

    def clock(self, timeout_s: float = 2.0) -> tuple[int, int]:
        """(simulated us, wall us) since the AVR started: their ratio is the real-time factor."""
        return self._ask("time", self._clock_reply, timeout_s)

    def hang(self, timeout_s: float = 2.0) -> tuple[int, int]:
        """Fault injection: make the firmware hang where it is now (the harness turns the
        instruction at the program counter into a jump to itself until the next reset).
        Returns (simulated us, program counter as a byte address) of the hang."""
        return self._ask("hang", self._hang_reply, timeout_s)

    def resets(self) -> list[tuple[int, int]]:
        """Every reset of the AVR since it started, as (MCUSR, simulated us): MCUSR bit 3
        (8) is the watchdog's."""
        with self._lock:
            return list(self._resets)

    def _read_loop(self) -> None:
        proc = self._proc
        if proc is None or proc.stdout is None:
            return
        # the harness's other lines: "time SIM_US WALL_US ...", "hang SIM_US PC",
        # "reset MCUSR SIM_US"; each fills its list with its first two numbers
        replies = {"time": self._clock_reply, "hang": self._hang_reply, "reset": self._resets}
        for line in proc.stdout:
            parsed = parse_pwm_line(line)
            with self._pwm_cv:
                if parsed is not None:
                    self._pwm, self._pwm_t_us = parsed
                    self._pwm_changes += 1
                else:
                    words = line.split()
                    into = replies.get(words[0]) if words else None
                    if into is not None:
                        with contextlib.suppress(ValueError, IndexError):
                            into.append((int(words[1]), int(words[2])))
                self._pwm_cv.notify_all()

    def _stderr_text(self) -> str:
        f = self._stderr
        if f is None:
            return ""
        with contextlib.suppress(OSError, ValueError):
            f.seek(0)
            return f.read()[-2000:]
        return ""
