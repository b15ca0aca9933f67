"""Safety arbitration: priority, staleness, limits, PWM mapping, teleop lease, e-stop."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from services.actuation.arbitration import (
    Arbitration,
    EstopLatch,
    SpeedRequest,
    TeleopLease,
    TeleopRequest,
    arbitrate,
)
from services.actuation.config import ActuationConfig
from services.actuation.motor_model import default_models
from services.common.messages import TeleopCommand

CFG = ActuationConfig()
MODELS = default_models()
NOW = 100.0
PLAN = SpeedRequest(thrust=10.0, steer=-5.0, ballast=2.0, stamp_s=NOW - 0.05)
TELE = TeleopRequest("op", thrust=-3.0, steer=4.0, ballast=-1.0, stamp_s=NOW - 0.1, ttl_s=0.5)
LAPSED = TeleopRequest("op", thrust=-3.0, steer=4.0, ballast=-1.0, stamp_s=NOW - 0.6, ttl_s=0.5)


def estop(reason: str = "button") -> EstopLatch:
    e = EstopLatch()
    e.engage(NOW - 1.0, "operator", reason)
    return e


def run(cfg: ActuationConfig = CFG, **kw: Any) -> Arbitration:
    args: dict[str, Any] = {
        "now_s": NOW,
        "mode": "auto",
        "planner": PLAN,
        "sensing_s": NOW - 0.02,
        "depth_m": 1.0,
    }
    args |= kw
    return arbitrate(cfg, MODELS, **args)


STOP = ActuationConfig(on_teleop_lapse="stop")


@pytest.mark.parametrize(
    ("cfg", "kw", "source", "speeds", "reason"),
    [
        (CFG, {"estop": estop(), "teleop": TELE}, "estop", (0, 0, 0), "estop: button"),
        (CFG, {"estop": estop(""), "mode": "hold"}, "estop", (0, 0, 0), "estop"),
        (CFG, {"teleop": TELE}, "teleop", (-3, 4, -1), ""),
        (CFG, {"teleop": TELE, "mode": "hold"}, "teleop", (-3, 4, -1), ""),
        (CFG, {"teleop": TELE, "mode": "manual"}, "teleop", (-3, 4, -1), ""),
        (CFG, {"teleop": LAPSED}, "auto", (10, -5, 2), ""),
        (STOP, {"teleop": LAPSED}, "failsafe", (0, 0, 0), "teleop lapsed 100 ms ago"),
        (CFG, {"mode": "hold"}, "auto", (0, 0, 0), "hold"),
        (CFG, {"mode": "manual"}, "auto", (0, 0, 0), "manual: no teleop"),
        (CFG, {"mode": "manual", "teleop": LAPSED}, "auto", (0, 0, 0), "manual: no teleop"),
        (CFG, {}, "auto", (10, -5, 2), ""),
        (
            CFG,
            {"planner": SpeedRequest(1, 1, 1, NOW - 0.312)},
            "failsafe",
            (0, 0, 0),
            "planner stale 312 ms",
        ),
        (CFG, {"planner": None}, "failsafe", (0, 0, 0), "planner: none yet"),
        # A fresh command from a planner whose liveliness vanished is not acted on.
        (CFG, {"down": {"planner"}}, "failsafe", (0, 0, 0), "planner down"),
        (CFG, {"down": {"sensing"}}, "failsafe", (0, 0, 0), "sensing down"),
        (CFG, {"down": {"planner"}, "teleop": TELE}, "teleop", (-3, 4, -1), ""),
        (CFG, {"sensing_s": NOW - 0.3}, "failsafe", (0, 0, 0), "sensing stale 300 ms"),
        (CFG, {"sensing_s": None}, "failsafe", (0, 0, 0), "sensing: none yet"),
        (
            CFG,
            {"sensing_s": NOW - 1.0, "planner": None},
            "failsafe",
            (0, 0, 0),
            "sensing stale 1000 ms; planner: none yet",
        ),
    ],
)
def test_priority_table(
    cfg: ActuationConfig,
    kw: dict[str, object],
    source: str,
    speeds: tuple[float, float, float],
    reason: str,
) -> None:
    r = run(cfg, **kw)
    assert r.source == source
    assert (r.thrust, r.steer, r.ballast) == pytest.approx(speeds)
    assert r.reason == reason


def test_staleness_boundary() -> None:
    fresh = run(planner=SpeedRequest(1, 1, 1, NOW - 0.249), sensing_s=NOW - 0.249)
    assert fresh.source == "auto"
    stale = run(planner=SpeedRequest(1, 1, 1, NOW - 0.25))
    assert stale.source == "failsafe"
    assert stale.reason == "planner stale 250 ms"


def test_teleop_freshness_boundary() -> None:
    t = TeleopRequest("op", 1.0, 0.0, 0.0, stamp_s=NOW - 0.5, ttl_s=0.5)
    assert not t.fresh(NOW) and t.fresh(NOW - 0.001)
    assert not t.fresh(t.stamp_s - 0.001)  # a stamp from the future is not fresh


def test_speed_clip_in_every_source() -> None:
    big = SpeedRequest(50.0, -40.0, 0.0, NOW - 0.01)
    r = run(planner=big)
    assert (r.thrust, r.steer) == (30.0, -30.0)
    assert r.limited and "thrust clipped to 30 rad/s" in r.reason
    assert r.pwm == (255, -255, 0)
    tele = TeleopRequest("op", 0.0, 99.0, 0.0, NOW - 0.01, 0.5)
    r = run(teleop=tele)
    assert r.source == "teleop" and r.steer == 30.0 and r.limited


@pytest.mark.parametrize(
    ("depth", "ballast", "want", "reason"),
    [
        (2.0, -5.0, 10.0, "max depth 2 m: rise (depth 2.00 m)"),
        (2.5, -5.0, 10.0, "max depth 2 m: rise (depth 2.50 m)"),
        (2.5, 0.0, 10.0, "max depth 2 m: rise (depth 2.50 m)"),
        (2.5, 5.0, 10.0, "max depth 2 m: rise (depth 2.50 m)"),
        (2.5, 15.0, 15.0, ""),
        (1.99, -5.0, -5.0, ""),
        (-0.05, 5.0, 0.0, "min depth 0 m: no rise (depth -0.05 m)"),
        (-0.05, -5.0, -5.0, ""),
        (0.0, 5.0, 5.0, ""),
    ],
)
def test_depth_limits(depth: float, ballast: float, want: float, reason: str) -> None:
    r = run(planner=SpeedRequest(0.0, 0.0, ballast, NOW - 0.01), depth_m=depth)
    assert r.ballast == want
    assert r.reason == reason
    assert r.limited == bool(reason)


def test_depth_limits_in_teleop_and_unknown_depth() -> None:
    sink = TeleopRequest("op", 5.0, 0.0, -10.0, NOW - 0.01, 0.5)
    r = run(teleop=sink, depth_m=2.1)
    assert r.source == "teleop" and r.ballast == 10.0 and r.thrust == 5.0
    # sensing stale: teleop still drives, but cannot sink without a depth
    r = run(teleop=sink, sensing_s=NOW - 5.0)
    assert r.source == "teleop" and r.ballast == 0.0
    assert r.reason == "depth unknown: no sink"
    cfg = ActuationConfig(min_depth_m=0.3)
    rise = TeleopRequest("op", 0.0, 0.0, 10.0, NOW - 0.01, 0.5)
    assert run(cfg, teleop=rise, depth_m=0.1).ballast == 0.0


def test_non_finite_request_is_neutralised() -> None:
    r = run(planner=SpeedRequest(math.nan, math.inf, 1.0, NOW - 0.01))
    assert (r.thrust, r.steer, r.ballast) == (0.0, 0.0, 1.0)
    assert r.reason == "thrust non-finite; steer non-finite"


def test_pwm_goes_through_model_and_signs() -> None:
    r = run()
    m = MODELS
    assert r.pwm == (m["thrust"].pwm(10.0), m["steer"].pwm(-5.0), m["ballast"].pwm(2.0))
    cfg = ActuationConfig(motor_signs={"thrust": -1, "steer": 1, "ballast": -1})
    r2 = run(cfg)
    assert r2.pwm == (-r.pwm[0], r.pwm[1], -r.pwm[2])
    assert r2.thrust == 10.0
    msg = r2.to_message(seq=7, t_ms=1234, rx_ns=99)
    assert (msg.seq, msg.t_ms, msg.rx_ns, msg.pwm, msg.source) == (
        7,
        1234,
        99,
        list(r2.pwm),
        "auto",
    )


speed = st.floats(allow_nan=True, allow_infinity=True)


@given(
    t=st.tuples(speed, speed, speed),
    depth=st.one_of(st.none(), st.floats(-1.0, 5.0)),
    mode=st.sampled_from(["auto", "manual", "hold"]),
    tele=st.booleans(),
    stop=st.booleans(),
    age=st.floats(0.0, 1.0),
)
def test_outputs_always_within_limits(
    t: tuple[float, float, float],
    depth: float | None,
    mode: str,
    tele: bool,
    stop: bool,
    age: float,
) -> None:
    req = SpeedRequest(*t, stamp_s=NOW - age)
    tr = TeleopRequest("op", *t, stamp_s=NOW - age, ttl_s=0.5) if tele else None
    r = run(planner=req, teleop=tr, depth_m=depth, mode=mode, estop=estop() if stop else None)
    for v in (r.thrust, r.steer, r.ballast):
        assert math.isfinite(v) and abs(v) <= 30.0
    assert all(-255 <= p <= 255 for p in r.pwm)
    if stop:
        assert r.pwm == (0, 0, 0) and r.source == "estop"
    if depth is None or depth >= 2.0:
        assert r.ballast >= 0.0
    if depth is not None and depth >= 2.0 and r.source != "estop":
        # Sensing is fresh here (run()), so the depth limit makes it rise in every mode,
        # failsafe included.
        assert r.ballast >= 10.0
    elif r.source in ("failsafe", "estop") or r.reason in ("hold", "manual: no teleop"):
        assert r.pwm == (0, 0, 0)


# --- e-stop latch ----------------------------------------------------------------------


def test_estop_latches_until_cleared() -> None:
    e = EstopLatch()
    assert e.engage(1.0, "dashboard", "collision")
    assert not e.engage(2.0, "operator", "again")  # keeps the first reason
    assert (e.engaged, e.source, e.reason, e.since_s) == (True, "dashboard", "collision", 1.0)
    m = e.to_message()
    assert (m.engaged, m.reason, m.since_ns) == (True, "collision", 1_000_000_000)
    assert run(estop=e).reason == "estop: collision"
    assert e.clear(3.0) and not e.clear(4.0)
    assert run(estop=e).source == "auto"


# --- teleop lease ----------------------------------------------------------------------


def test_lease_single_owner_renew_lapse_release() -> None:
    lease = TeleopLease(default_ttl_s=0.5)
    assert lease.offer("a", 1, 0, 0, stamp_s=10.0, now_s=10.01).accepted
    r = lease.offer("b", 2, 0, 0, stamp_s=10.1, now_s=10.11)
    assert not r.accepted and r.owner == "a" and r.reason == "teleop held by 'a'"
    assert lease.offer("a", 3, 0, 0, stamp_s=10.4, now_s=10.41).accepted  # renews
    assert lease.owner(10.85) == "a"
    assert lease.owner(10.9) is None  # lapsed: 10.4 + 0.5
    assert lease.request is not None and lease.request.thrust == 3  # kept for the lapse policy
    assert lease.offer("b", 2, 0, 0, stamp_s=10.95, now_s=10.96).accepted
    assert not lease.release("a", 11.0).accepted
    assert lease.release("b", 11.0).accepted and lease.request is None and lease.owner(11.0) is None


def test_lease_release_after_lapse_by_anyone() -> None:
    lease = TeleopLease()
    lease.offer("a", 1, 0, 0, stamp_s=0.0, now_s=0.0)
    assert lease.release("someone", 1.0).accepted
    assert lease.request is None


def test_lease_refuses_stale_future_bad_and_out_of_order() -> None:
    lease = TeleopLease(default_ttl_s=0.5, max_ttl_s=1.0)
    assert "stale (600 ms old)" in lease.offer("a", 1, 0, 0, stamp_s=0.0, now_s=0.6).reason
    assert "future" in lease.offer("a", 1, 0, 0, stamp_s=1.0, now_s=0.9).reason
    assert "non-finite" in lease.offer("a", math.nan, 0, 0, stamp_s=1.0, now_s=1.0).reason
    assert "empty" in lease.offer("", 1, 0, 0, stamp_s=1.0, now_s=1.0).reason
    assert lease.offer("a", 1, 0, 0, stamp_s=2.0, now_s=2.0, ttl_s=60.0).accepted
    assert lease.request is not None and lease.request.ttl_s == 1.0  # capped
    assert lease.owner(2.99) == "a" and lease.owner(3.0) is None
    lease.offer("a", 1, 0, 0, stamp_s=3.5, now_s=3.5)
    assert "out of order" in lease.offer("a", 9, 0, 0, stamp_s=3.4, now_s=3.6).reason


def test_lease_handles_bus_messages() -> None:
    lease = TeleopLease()
    cmd = TeleopCommand(
        client="dash-1",
        seq=1,
        ttl_ms=300,
        thrust=1.0,
        steer=2.0,
        ballast=0.0,
        stamp_ns=5_000_000_000,
    )
    assert lease.handle(cmd, now_s=5.01).accepted
    assert lease.request is not None and lease.request.ttl_s == pytest.approx(0.3)
    other = TeleopCommand(client="x", seq=1, thrust=0, steer=0, ballast=0, stamp_ns=5_100_000_000)
    assert not lease.handle(other, now_s=5.11).accepted
    rel = TeleopCommand(
        client="dash-1", seq=2, thrust=0, steer=0, ballast=0, stamp_ns=5_200_000_000, release=True
    )
    assert lease.handle(rel, now_s=5.2).accepted and lease.owner(5.2) is None


# --- config ----------------------------------------------------------------------------


def test_config_defaults_and_errors() -> None:
    c = ActuationConfig()
    assert (c.max_depth_m, c.sensing_stale_s, c.teleop_ttl_s, c.estop_republish_s) == (
        2.0,
        0.25,
        0.5,
        0.2,
    )
    assert c.max_speed_rad_s == {"thrust": 30.0, "steer": 30.0, "ballast": 30.0}
    with pytest.raises(ValidationError, match=r"motor_signs\.steer.*got 2"):
        ActuationConfig(motor_signs={"thrust": 1, "steer": 2, "ballast": 1})
    with pytest.raises(ValidationError, match=r"max_speed_rad_s.*missing \['ballast'\]"):
        ActuationConfig(max_speed_rad_s={"thrust": 1.0, "steer": 1.0})
    with pytest.raises(ValidationError, match="on_teleop_lapse"):
        ActuationConfig(on_teleop_lapse="coast")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="min_depth_m"):
        ActuationConfig(min_depth_m=3.0)


def test_depth_limit_holds_in_failsafe_and_hold() -> None:
    """Neutral is not enough below max depth: a stale planner or hold still rises."""
    stale = run(planner=SpeedRequest(1, 1, -5, NOW - 1.0), depth_m=2.5)
    assert stale.source == "failsafe" and stale.ballast == 10.0 and stale.pwm[2] > 0
    assert "planner stale" in stale.reason and "max depth" in stale.reason
    held = run(mode="hold", depth_m=2.5)
    assert held.ballast == 10.0 and held.thrust == 0.0 and held.steer == 0.0
