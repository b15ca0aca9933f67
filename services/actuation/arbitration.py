"""Safety arbitration: which speed request drives the motors, within which limits.

Pure: no I/O, no clock reads; every time is an argument in seconds of the host's
monotonic clock (the same clock in every process of one host). Priority, highest first:

1. e-stop, latched until cleared: neutral, source "estop", reason "estop: <reason>";
2. teleop override, only while fresh (0 <= now - stamp < ttl): source "teleop";
   a lapsed (not released) teleop with ``on_teleop_lapse = "stop"``: neutral, "failsafe";
3. mode "hold": neutral, source "auto", reason "hold"; mode "manual" without a fresh
   teleop: neutral, source "auto", reason "manual: no teleop";
4. autonomy (the planner's command), only while both the planner's command and the
   sensing state are fresh (age < the configured staleness); otherwise neutral, source
   "failsafe", reason e.g. "planner stale 312 ms" or "sensing: none yet".

Limits hold in every mode: each speed is clipped to +-max_speed; at or below max depth
the ballast rises at least at ``depth_limit_rise_rad_s`` (negative ballast = take water
in = sink), above min
depth it cannot rise further; with no fresh depth the ballast cannot sink. Then each
speed, multiplied by its motor's hardware sign, is mapped to a PWM word by the motor
model. A non-finite requested speed is replaced by 0.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass

from services.actuation.config import ActuationConfig
from services.actuation.motor_model import MOTORS, MotorModel
from services.common.messages import ActuationCommand, EstopState, Mode, Source, TeleopCommand


def _ms(seconds: float) -> str:
    return f"{seconds * 1000.0:.0f} ms"


@dataclass(frozen=True, slots=True)
class SpeedRequest:
    """Three wanted shaft speeds (rad/s, command convention) and when they were
    stamped or received, host monotonic s."""

    thrust: float
    steer: float
    ballast: float
    stamp_s: float


@dataclass(frozen=True, slots=True)
class TeleopRequest:
    """An operator's speeds (rad/s), valid while 0 <= now - stamp_s < ttl_s."""

    client: str
    thrust: float
    steer: float
    ballast: float
    stamp_s: float
    ttl_s: float

    def fresh(self, now_s: float) -> bool:
        """Whether the request is still valid at ``now_s``."""
        age = now_s - self.stamp_s
        return 0.0 <= age < self.ttl_s


@dataclass(frozen=True, slots=True)
class Arbitration:
    """What actuation commands: speeds after limits (rad/s, command convention), the
    signed PWM words (hardware direction), who won, and why it differs from the
    request ('' when it does not)."""

    thrust: float
    steer: float
    ballast: float
    pwm: tuple[int, int, int]
    source: Source
    reason: str = ""
    limited: bool = False

    def to_message(self, seq: int = 0, t_ms: int = 0, rx_ns: int = 0) -> ActuationCommand:
        """The bus message, traced to the sensor frame (seq, t_ms, rx_ns) it derives from."""
        return ActuationCommand(
            seq=seq,
            t_ms=t_ms,
            rx_ns=rx_ns,
            thrust=self.thrust,
            steer=self.steer,
            ballast=self.ballast,
            pwm=list(self.pwm),
            source=self.source,
            reason=self.reason,
            limited=self.limited,
        )


class EstopLatch:
    """The emergency stop: once engaged it stays engaged until :meth:`clear`.

    Engaging while engaged keeps the first source and reason (why it was stopped).
    """

    __slots__ = ("engaged", "reason", "since_s", "source")

    def __init__(self) -> None:
        self.engaged = False
        self.source = ""
        self.reason = ""
        self.since_s = 0.0

    def engage(self, now_s: float, source: str = "operator", reason: str = "") -> bool:
        """Engage at ``now_s``; return True if this changed the state."""
        if self.engaged:
            return False
        self.engaged, self.source, self.reason, self.since_s = True, source, reason, now_s
        return True

    def clear(self, now_s: float) -> bool:
        """Clear at ``now_s``; return True if this changed the state."""
        if not self.engaged:
            return False
        self.engaged, self.source, self.reason, self.since_s = False, "", "", now_s
        return True

    def to_message(self) -> EstopState:
        """The latched state as the bus message (since_ns: host monotonic ns)."""
        return EstopState(
            engaged=self.engaged,
            source=self.source,
            reason=self.reason,
            since_ns=round(self.since_s * 1e9),
        )


@dataclass(frozen=True, slots=True)
class LeaseResult:
    """Outcome of a teleop request: accepted or refused (the dashboard answers 409), the
    owner afterwards, and why."""

    accepted: bool
    owner: str | None
    reason: str = ""


class TeleopLease:
    """Single-owner teleop lease.

    The first client whose fresh request arrives owns the lease while its latest request
    is fresh (0 <= now - stamp < ttl, ttl capped at ``max_ttl_s``); a second client is
    refused meanwhile. The owner renews it with each request and releases it explicitly;
    after it lapses any client may take it. The last accepted request stays readable
    (:attr:`request`) after a lapse until it is released or replaced, so arbitration can
    apply the lapse policy; releasing a lapsed lease is allowed to anyone.
    """

    __slots__ = ("default_ttl_s", "max_ttl_s", "request")

    def __init__(self, default_ttl_s: float = 0.5, max_ttl_s: float = 2.0) -> None:
        self.default_ttl_s = default_ttl_s
        self.max_ttl_s = max_ttl_s
        self.request: TeleopRequest | None = None

    def owner(self, now_s: float) -> str | None:
        """The client holding a fresh lease at ``now_s``, or None."""
        r = self.request
        return r.client if r is not None and r.fresh(now_s) else None

    def offer(
        self,
        client: str,
        thrust: float,
        steer: float,
        ballast: float,
        *,
        stamp_s: float,
        now_s: float,
        ttl_s: float | None = None,
    ) -> LeaseResult:
        """Offer a teleop request stamped at ``stamp_s``; accept or refuse it."""
        ttl = min(self.default_ttl_s if ttl_s is None else ttl_s, self.max_ttl_s)
        owner = self.owner(now_s)
        if not client:
            return LeaseResult(False, owner, "teleop client id is empty")
        if not all(math.isfinite(v) for v in (thrust, steer, ballast, stamp_s, ttl)):
            return LeaseResult(False, owner, f"teleop from {client!r}: non-finite value")
        if not ttl > 0.0:
            return LeaseResult(False, owner, f"teleop from {client!r}: ttl {ttl!r} s <= 0")
        age = now_s - stamp_s
        if age < 0.0:
            return LeaseResult(False, owner, f"teleop from {client!r}: stamp in the future")
        if age >= ttl:
            return LeaseResult(False, owner, f"teleop from {client!r}: stale ({_ms(age)} old)")
        if owner is not None and owner != client:
            return LeaseResult(False, owner, f"teleop held by {owner!r}")
        cur = self.request
        if owner == client and cur is not None and stamp_s < cur.stamp_s:
            return LeaseResult(False, owner, f"teleop from {client!r}: out of order")
        self.request = TeleopRequest(client, thrust, steer, ballast, stamp_s, ttl)
        return LeaseResult(True, client)

    def handle(self, msg: TeleopCommand, now_s: float) -> LeaseResult:
        """Apply a :class:`TeleopCommand` bus message (stamp_ns, ttl_ms; release flag)."""
        if msg.release:
            return self.release(msg.client, now_s)
        return self.offer(
            msg.client,
            msg.thrust,
            msg.steer,
            msg.ballast,
            stamp_s=msg.stamp_ns * 1e-9,
            now_s=now_s,
            ttl_s=msg.ttl_ms * 1e-3,
        )

    def release(self, client: str, now_s: float) -> LeaseResult:
        """Release by the owner (or by anyone once the lease has lapsed)."""
        owner = self.owner(now_s)
        if owner is not None and owner != client:
            return LeaseResult(False, owner, f"teleop held by {owner!r}")
        self.request = None
        return LeaseResult(True, None)


def arbitrate(
    cfg: ActuationConfig,
    models: Mapping[str, MotorModel],
    *,
    now_s: float,
    mode: Mode = "auto",
    estop: EstopLatch | None = None,
    teleop: TeleopRequest | None = None,
    planner: SpeedRequest | None = None,
    sensing_s: float | None = None,
    depth_m: float | None = None,
    down: Collection[str] = (),
) -> Arbitration:
    """Decide the motor command at ``now_s`` (host monotonic s); see the module doc.

    ``planner``: the latest planner command with the time it arrived; ``sensing_s``:
    when the latest estimated state arrived; ``depth_m``: its depth (m, positive down);
    ``down``: services known to be gone ("sensing", "planner": their liveliness token
    vanished), which fails autonomy at once instead of after the staleness timeout.
    ``models``: motor models keyed by motor name.
    """
    source: Source
    reasons: list[str] = []
    speeds = [0.0, 0.0, 0.0]
    sensing_fresh = sensing_s is not None and now_s - sensing_s < cfg.sensing_stale_s

    if estop is not None and estop.engaged:
        reason = f"estop: {estop.reason}" if estop.reason else "estop"
        return Arbitration(0.0, 0.0, 0.0, (0, 0, 0), "estop", reason, False)
    if teleop is not None and teleop.fresh(now_s):
        source = "teleop"
        speeds = [teleop.thrust, teleop.steer, teleop.ballast]
    elif teleop is not None and cfg.on_teleop_lapse == "stop":
        source = "failsafe"
        reasons.append(f"teleop lapsed {_ms(now_s - teleop.stamp_s - teleop.ttl_s)} ago")
    elif mode == "hold":
        source = "auto"
        reasons.append("hold")
    elif mode == "manual":
        source = "auto"
        reasons.append("manual: no teleop")
    else:
        reasons.extend(f"{name} down" for name in ("sensing", "planner") if name in down)
        if sensing_s is None:
            reasons.append("sensing: none yet")
        elif not sensing_fresh:
            reasons.append(f"sensing stale {_ms(now_s - sensing_s)}")
        if planner is None:
            reasons.append("planner: none yet")
        elif not now_s - planner.stamp_s < cfg.planner_stale_s:
            reasons.append(f"planner stale {_ms(now_s - planner.stamp_s)}")
        if reasons:
            source = "failsafe"
        else:
            assert planner is not None
            source = "auto"
            speeds = [planner.thrust, planner.steer, planner.ballast]

    limited = False
    for i, name in enumerate(MOTORS):
        v = speeds[i]
        if not math.isfinite(v):
            speeds[i], limited = 0.0, True
            reasons.append(f"{name} non-finite")
            continue
        lim = cfg.max_speed_rad_s[name]
        if abs(v) > lim:
            speeds[i], limited = math.copysign(lim, v), True
            reasons.append(f"{name} clipped to {lim:g} rad/s")
    depth = depth_m if sensing_fresh and depth_m is not None and math.isfinite(depth_m) else None
    b = speeds[2]
    if b < 0.0 and depth is None:
        speeds[2], limited = 0.0, True
        reasons.append("depth unknown: no sink")
    elif depth is not None and depth >= cfg.max_depth_m and b < cfg.depth_limit_rise_rad_s:
        # Refusing to sink is not enough: a heavy robot keeps sinking with the ballast
        # still. At the limit the ballast pushes water out until the robot is back above.
        speeds[2], limited = cfg.depth_limit_rise_rad_s, True
        reasons.append(f"max depth {cfg.max_depth_m:g} m: rise (depth {depth:.2f} m)")
    elif b > 0.0 and depth is not None and depth < cfg.min_depth_m:
        speeds[2], limited = 0.0, True
        reasons.append(f"min depth {cfg.min_depth_m:g} m: no rise (depth {depth:.2f} m)")

    h = depth if depth is not None else 0.0
    signs = cfg.motor_signs
    pwm = (
        models["thrust"].pwm(signs["thrust"] * speeds[0], h),
        models["steer"].pwm(signs["steer"] * speeds[1], h),
        models["ballast"].pwm(signs["ballast"] * speeds[2], h),
    )
    return Arbitration(speeds[0], speeds[1], speeds[2], pwm, source, "; ".join(reasons), limited)
