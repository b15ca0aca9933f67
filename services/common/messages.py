"""Bus message schemas: one definition per message, JSON on the wire.

Every message derived from a sensor frame carries ``seq`` (the SENSORS frame's sequence
number) and ``t_ms`` (the robot's monotonic sensor clock, firmware milliseconds), so the
latency of any result can be traced back to the frame it came from. ``rx_ns`` is the
host's ``time.monotonic_ns()`` when the bridge received that frame (CLOCK_MONOTONIC is
shared by every process on one host).

Units: metres, radians, seconds, rad/s of the motor shaft; frames: FLU body frame, depth
positive down (docs/conventions.md). Ordered triples are (thrust, steer, ballast) for
motors, (roll, pitch, yaw) for attitude, (x, y, z) for vectors.
"""

from __future__ import annotations

from typing import Any, Literal, TypeVar

import msgspec

SONARS = ("F", "B", "L", "R", "D", "U")
"""Sonar order on the wire and in every list of six: front, back, left, right, down, up."""

MOTORS = ("thrust", "steer", "ballast")
"""Motor order in every triple: propulsion, steering, ballast piston."""

STATES = ("S", "F", "B", "L", "R", "D", "U")
"""The chain's seven states: stop, forward, backward, left, right, dive, rise."""

Source = Literal["auto", "teleop", "estop", "failsafe"]
Mode = Literal["auto", "manual", "hold"]
Task = Literal["S", "F", "B", "L", "R", "D", "U"]


class Message(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of every bus message."""


class Traced(Message, kw_only=True):
    """A message derived from one SENSORS frame."""

    seq: int
    """Sequence number of the SENSORS frame this derives from (uint16, wraps)."""
    t_ms: int
    """Robot monotonic sensor time of that frame, ms."""
    rx_ns: int = 0
    """Host monotonic time (ns) at which the bridge received that frame."""


class SensorFrame(Traced, kw_only=True):
    """A raw SENSORS frame (docs/protocol.md), as the bridge received it."""

    sonar_mm: list[int]
    """Six ranges F,B,L,R,D,U in mm; 65535 = no echo."""
    sonar_age_ms: list[int]
    """Age of each range at frame time, ms."""
    accel_raw: list[int]
    """Accelerometer x,y,z, raw LSB (body frame FLU)."""
    gyro_raw: list[int]
    """Gyroscope x,y,z, raw LSB (body frame FLU)."""
    pressure_raw: int
    """Transducer reading, proportional to absolute pressure."""
    encoders: list[int]
    """Accumulated encoder counts of thrust, steer, ballast motors."""
    flags: int
    """Firmware status flags (docs/protocol.md)."""


class EstimatedState(Traced, kw_only=True):
    """The sensing service's estimate of the vehicle state."""

    t_s: float
    """Sensor time in s (``t_ms / 1000`` unwrapped)."""
    ranges_m: list[float | None]
    """Six sonar ranges F,B,L,R,D,U in m; None = no echo."""
    depth_m: float
    attitude_rad: list[float]
    """Roll, pitch, yaw (rad)."""
    rates_rad_s: list[float]
    """Body rates about x, y, z (rad/s); yaw rate is index 2, pitch rate index 1."""
    ang_accel_rad_s2: list[float]
    surge_m_s: float
    motor_speed_rad_s: list[float]
    """Shaft speeds of thrust, steer, ballast motors (rad/s)."""
    obstacles_body_m: list[list[float]] = []
    """Obstacle points (x, y, z) in the body frame, one per sonar with an echo."""


class Prediction(Traced, kw_only=True):
    """The chain's state probabilities."""

    q: list[float]
    """Probabilities of S,F,B,L,R,D,U; sums to 1."""
    most: Task
    second: Task
    nominal: Task
    """The mission's nominal task (after escape, the task it escapes toward)."""
    mode: Mode
    escape: str = ""
    """Why the nominal task was overridden ('' when it was not)."""


class PlannerCommand(Traced, kw_only=True):
    """The fuzzy controller's three motor speeds (rad/s)."""

    thrust: float
    steer: float
    ballast: float
    mode: Mode = "auto"


class ActuationCommand(Traced, kw_only=True):
    """What actuation really commanded (after arbitration and limits)."""

    thrust: float
    steer: float
    ballast: float
    pwm: list[int]
    """Signed PWM words of thrust, steer, ballast (-255..255; sign = direction bit)."""
    source: Source
    reason: str = ""
    """Why the command differs from the requested one ('' when it does not)."""
    limited: bool = False


class MotorsSent(Message, kw_only=True):
    """A MOTORS frame the bridge wrote to the serial port."""

    motor_seq: int
    ref_seq: int
    pwm: list[int]
    tx_ns: int
    """Host monotonic ns when the frame was written."""
    ref_rx_ns: int = 0
    """rx_ns of the SENSORS frame it derives from (0 if unknown)."""


class TeleopCommand(Message, kw_only=True):
    """An operator override; valid for ``ttl_ms`` after ``stamp_ns`` (host monotonic)."""

    client: str
    seq: int
    ttl_ms: int = 500
    thrust: float
    steer: float
    ballast: float
    stamp_ns: int
    release: bool = False


class EstopRequest(Message, kw_only=True):
    """Ask actuation to engage (latched) or clear the emergency stop."""

    engage: bool
    source: str = "operator"
    reason: str = ""


class EstopState(Message, kw_only=True):
    """The latched e-stop state, re-published periodically by actuation."""

    engaged: bool
    source: str = ""
    reason: str = ""
    since_ns: int = 0


class MissionRequest(Message, kw_only=True):
    """Set the planner's nominal task and mode."""

    nominal: Task | None = None
    mode: Mode | None = None


class BridgeStatus(Message, kw_only=True):
    """State of the serial link and its counters."""

    connected: bool
    port: str
    firmware: str = ""
    frames_rx: int = 0
    frames_tx: int = 0
    bad_frames: int = 0
    reconnects: int = 0
    watchdog_tripped: bool = False
    fw_crc_errors: int = 0
    fw_framing_errors: int = 0
    fw_rx_overruns: int = 0
    fw_loop_overruns: int = 0
    fw_reset_cause: int = 0
    """MCUSR bits of the device's last reset, from HELLO and STATUS: 1 power-on, 2 external
    (reset pin, e.g. the USB auto-reset), 4 brown-out, 8 watchdog; 0 = not heard yet."""
    fw_watchdog_reset: bool = False
    """The device's last reset was its hardware watchdog's: the firmware hung (STATUS flag
    bit 4)."""


class SimTruth(Message, kw_only=True):
    """Simulation ground truth (world frame: x, y horizontal, z up, origin at the surface)."""

    t_s: float
    position_m: list[float]
    attitude_rad: list[float]
    velocity_m_s: list[float]
    """Body-frame linear velocity (surge, sway, heave up)."""
    depth_m: float
    contact: bool
    world: str = ""
    """Path or name of the world file."""
    motors_rad_s: list[float] = []
    """Shaft speeds the simulated device commands to its motors (thrust, steer, ballast)."""
    watchdog: bool = False
    """The simulated device's host-silence watchdog has tripped (motors forced to zero)."""


M = TypeVar("M", bound=Message)

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder[Any]] = {}


def encode(msg: Message) -> bytes:
    """Serialise a message as JSON bytes."""
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, kind: type[M]) -> M:
    """Parse JSON bytes into ``kind``; raises ``msgspec.ValidationError`` naming the field."""
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.json.Decoder(kind)
    return dec.decode(data)
