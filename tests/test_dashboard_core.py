"""The dashboard's pure parts: token, lease, geometry, telemetry store, request models."""

from __future__ import annotations

import math
import stat
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from dashboard.app import teleop_model
from dashboard.auth import TokenError, bearer, ensure_token, owner_id, token_matches
from dashboard.geometry import (
    ALARM,
    CALM,
    NO_ECHO,
    SONAR_AXES,
    body_to_world,
    cone_mesh,
    cylinder_mesh,
    dead_reckon,
    range_colour,
    rpy_to_wxyz,
    wxyz_to_matrix,
    x_to_axis,
)
from dashboard.lease import TeleopLease
from dashboard.telemetry import Telemetry
from services.common.messages import EstimatedState, PlannerCommand, SimTruth
from services.config import config_from_dict

MS = 1_000_000


# ---------------------------------------------------------------------------- token
def test_token_from_config_wins(tmp_path: Path) -> None:
    cfg = config_from_dict({"dashboard": {"token": "t" * 20, "token_file": str(tmp_path / "x")}})
    assert ensure_token(cfg) == ("t" * 20, False)
    assert not (tmp_path / "x").exists()


def test_token_generated_once_stored_0600(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "er" / "token"
    cfg = config_from_dict({"dashboard": {"token_file": str(path)}})
    token, created = ensure_token(cfg)
    assert created is True and len(token) >= 40  # token_urlsafe(32): 43 characters
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_text().strip() == token
    assert ensure_token(cfg) == (token, False)


def test_empty_token_file_is_an_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text("\n")
    cfg = config_from_dict({"dashboard": {"token_file": str(path)}})
    with pytest.raises(TokenError, match=r"token_file.*empty"):
        ensure_token(cfg)


def test_short_config_token_is_rejected_naming_the_key() -> None:
    with pytest.raises(ValueError, match=r"dashboard\.token"):
        config_from_dict({"dashboard": {"token": "short"}})


def test_same_ports_rejected() -> None:
    with pytest.raises(ValueError, match="viser_port"):
        config_from_dict({"dashboard": {"port": 9000, "viser_port": 9000}})


def test_token_compare_and_bearer_parsing() -> None:
    assert token_matches("abc", "abc")
    assert not token_matches("abc", "abd") and not token_matches("abc", "ab")
    assert not token_matches("abc", None) and not token_matches("abc", "")
    assert bearer("Bearer xyz") == "xyz" and bearer("bearer  xyz ") == "xyz"
    assert bearer("Basic xyz") is None and bearer("Bearer") is None and bearer(None) is None
    assert owner_id("tok", "a") != owner_id("tok", "b") != owner_id("other", "b")
    assert "tok" not in owner_id("tok", "a")


# ---------------------------------------------------------------------------- lease
def test_lease_take_busy_renew_stale_lapse_release() -> None:
    lease = TeleopLease()
    assert lease.acquire("A", "a", 1, 500, 0) == "taken"
    assert lease.acquire("B", "b", 1, 500, 100 * MS) == "busy"
    assert lease.acquire("A", "a", 1, 500, 200 * MS) == "stale"
    assert lease.acquire("A", "a", 2, 500, 300 * MS) == "renewed"  # now expires at 800 ms
    assert lease.acquire("B", "b", 2, 500, 799 * MS) == "busy"
    h = lease.holder(799 * MS)
    assert h is not None and h.client == "a" and h.expires_ns == 800 * MS
    assert lease.holder(800 * MS) is None  # lapses exactly at stamp + ttl
    assert lease.acquire("B", "b", 1, 500, 800 * MS) == "taken"
    assert lease.release("A", 900 * MS) is False
    assert lease.release("B", 900 * MS) is True
    assert lease.holder(900 * MS) is None


ops = st.lists(
    st.tuples(
        st.sampled_from(["acquire", "release"]),
        st.sampled_from(["A", "B", "C"]),
        st.integers(0, 5),
        st.integers(50, 2000),
        st.integers(0, 3000),
    ),
    max_size=40,
)


@settings(max_examples=300, deadline=None)
@given(ops)
def test_lease_matches_a_reference_model(steps: list[tuple[str, str, int, int, int]]) -> None:
    """At most one owner; another owner never changes it; it lapses at last accept + ttl."""
    lease = TeleopLease()
    now = 0
    owner: str | None = None
    expires = 0
    last_seq = -1
    for op, who, seq, ttl, dt_ms in steps:
        now += dt_ms * MS
        if owner is not None and now >= expires:
            owner = None
        if op == "acquire":
            got = lease.acquire(who, who.lower(), seq, ttl, now)
            if owner is None:
                want = "taken"
            elif owner != who:
                want = "busy"
            elif seq <= last_seq:
                want = "stale"
            else:
                want = "renewed"
            assert got == want
            if want in ("taken", "renewed"):
                owner, expires, last_seq = who, now + ttl * MS, seq
        else:
            released = lease.release(who, now)
            assert released == (owner == who)
            if released:
                owner = None
        h = lease.holder(now)
        assert (h.owner if h else None) == owner


# ---------------------------------------------------------------------------- geometry
def _rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


angles = st.floats(-math.pi, math.pi, allow_nan=False)


@given(angles, angles, angles)
def test_rpy_quaternion_is_rz_ry_rx(roll: float, pitch: float, yaw: float) -> None:
    q = rpy_to_wxyz(roll, pitch, yaw)
    assert abs(math.hypot(*q) - 1.0) < 1e-12
    want = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll)
    assert np.allclose(wxyz_to_matrix(q), want, atol=1e-12)


def test_pitch_up_tilts_the_nose_up() -> None:
    # FLU: positive pitch about +y turns +x toward -z (nose down) -- state it explicitly.
    nose = wxyz_to_matrix(rpy_to_wxyz(0.0, 0.3, 0.0)) @ np.array([1.0, 0.0, 0.0])
    assert nose[2] == pytest.approx(-math.sin(0.3), abs=1e-12)


@given(
    st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(
        lambda u: math.sqrt(sum(c * c for c in u)) > 1e-3
    )
)
@example((-0.25, 0.0, 4.2046667113148015e-10))  # next to -x: the textbook formula cancels
@example((-1.0, 1e-5, 0.0))
def test_x_to_axis_turns_x_onto_u(u: tuple[float, float, float]) -> None:
    n = math.sqrt(sum(c * c for c in u))
    got = wxyz_to_matrix(x_to_axis(u)) @ np.array([1.0, 0.0, 0.0])
    assert np.allclose(got, np.array(u) / n, atol=1e-9)


def test_x_to_axis_for_every_sonar() -> None:
    for k, u in SONAR_AXES.items():
        got = wxyz_to_matrix(x_to_axis(u)) @ np.array([1.0, 0.0, 0.0])
        assert np.allclose(got, u, atol=1e-12), k


def test_cone_mesh_geometry() -> None:
    half = math.radians(15)
    v, f = cone_mesh(half, segments=16)
    assert v.shape == (18, 3) and f.shape == (32, 3)
    assert np.allclose(v[0], 0.0) and np.allclose(v[-1], [1.0, 0.0, 0.0])
    rim = v[1:-1]
    assert np.allclose(rim[:, 0], 1.0)
    assert np.allclose(np.hypot(rim[:, 1], rim[:, 2]), math.tan(half), atol=1e-6)
    assert f.min() == 0 and f.max() == 17
    with pytest.raises(ValueError, match="3 segments"):
        cone_mesh(half, 2)


def test_cylinder_mesh_geometry() -> None:
    v, f = cylinder_mesh(0.3, -0.85, 0.0, segments=12)
    assert v.shape == (26, 3) and f.shape == (48, 3) and f.max() == 25
    assert np.allclose(np.hypot(v[:24, 0], v[:24, 1]), 0.3, atol=1e-6)
    assert v[:, 2].min() == pytest.approx(-0.85) and v[:, 2].max() == pytest.approx(0.0)


def test_range_colour_calm_to_alarm() -> None:
    assert range_colour(0.05, 0.05, 5.0) == ALARM
    assert range_colour(0.0, 0.05, 5.0) == ALARM
    assert range_colour(5.0, 0.05, 5.0) == CALM
    assert range_colour(None, 0.05, 5.0) == NO_ECHO
    assert range_colour(math.nan, 0.05, 5.0) == NO_ECHO
    reds = [range_colour(s, 0.05, 5.0)[0] for s in np.linspace(0.05, 5.0, 20)]
    assert reds == sorted(reds, reverse=True)  # redder as the obstacle nears


def test_body_to_world_and_dead_reckoning() -> None:
    q = rpy_to_wxyz(0.0, 0.0, math.pi / 2)  # heading +y
    got = body_to_world([[1.0, 0.0, 0.0]], (1.0, 2.0, -0.5), q)
    assert np.allclose(got, [[1.0, 3.0, -0.5]], atol=1e-12)
    p = dead_reckon((0.0, 0.0, 0.0), math.pi / 2, 0.2, 0.7, 0.5)
    assert p == pytest.approx((0.0, 0.1, -0.7), abs=1e-12)


# ---------------------------------------------------------------------------- telemetry
def _state(t_s: float, surge: float = 0.2, yaw: float = 0.0) -> EstimatedState:
    return EstimatedState(
        seq=0,
        t_ms=int(t_s * 1000),
        t_s=t_s,
        ranges_m=[1.0, None, None, None, None, None],
        depth_m=0.5,
        attitude_rad=[0.0, 0.0, yaw],
        rates_rad_s=[0.0] * 3,
        ang_accel_rad_s2=[0.0] * 3,
        surge_m_s=surge,
        motor_speed_rad_s=[0.0] * 3,
        obstacles_body_m=[[1.2, 0.0, 0.0]],
    )


def test_estimate_pose_dead_reckons_and_maps_obstacles() -> None:
    tel = Telemetry()
    for i in range(11):
        tel.update("state", _state(i * 0.1), i * 100 * MS)
    pose = tel.pose(1000 * MS)
    assert pose is not None and pose.source == "estimate"
    assert pose.position == pytest.approx((0.2, 0.0, -0.5), abs=1e-9)  # 0.2 m/s for 1.0 s
    last = tel.obstacles_world[-1]
    assert last == pytest.approx((1.4, 0.0, -0.5), abs=1e-9)


def test_truth_wins_while_fresh() -> None:
    tel = Telemetry(stale_s=1.0)
    tel.update("state", _state(0.0), 0)
    tel.update(
        "truth",
        SimTruth(
            t_s=0.0,
            position_m=[3.0, -1.0, -0.4],
            attitude_rad=[0.0, 0.0, 1.0],
            velocity_m_s=[0.0] * 3,
            depth_m=0.4,
            contact=False,
        ),
        0,
    )
    pose = tel.pose(500 * MS)
    assert pose is not None and pose.source == "truth" and pose.position == (3.0, -1.0, -0.4)
    later = tel.pose(1500 * MS)
    assert later is not None and later.source == "estimate"


def test_history_rows_none_when_stale_and_bounded() -> None:
    tel = Telemetry(rate_hz=10.0, history_s=1.0, stale_s=0.5)
    tel.update("planner", PlannerCommand(seq=1, t_ms=0, thrust=7.0, steer=-1.0, ballast=0.5), 0)
    tel.tick(100 * MS)
    assert tel.history_rows[-1] == [0.1, 7.0, -1.0, 0.5, None, None, None]
    tel.tick(700 * MS)
    assert tel.history_rows[-1] == [0.7, None, None, None, None, None, None]
    for i in range(30):
        tel.tick((800 + i * 100) * MS)
    assert len(tel.history_rows) == 10
    h = tel.history()
    assert h["columns"][1] == "planner_thrust" and h["columns"][4] == "actuation_thrust"


def test_unknown_stream_is_rejected() -> None:
    with pytest.raises(KeyError, match="nope"):
        Telemetry().update("nope", _state(0.0), 0)


# ---------------------------------------------------------------------------- request model
def test_teleop_model_bounds_from_configuration() -> None:
    model = teleop_model(12.0, 1000)
    ok = model.model_validate({"client": "tab-1", "client_seq": 3, "thrust": 12.0})
    assert ok.ttl_ms == 500  # type: ignore[attr-defined]
    for bad, field in (
        ({"thrust": 12.01}, "thrust"),
        ({"ttl_ms": 1001}, "ttl_ms"),
        ({"ttl_ms": 49}, "ttl_ms"),
        ({"steer": math.inf}, "steer"),
    ):
        with pytest.raises(ValidationError) as err:
            model.model_validate({"client": "c", "client_seq": 0, **bad})
        assert err.value.errors()[0]["loc"] == (field,)


# ---------------------------------------------------------------------------- service socket
def test_http_socket_is_tcp_so_asyncio_sets_nodelay() -> None:
    """Without proto=IPPROTO_TCP asyncio skips TCP_NODELAY on accepted sockets, and every
    keep-alive response waited ~40 ms (measured: 43-48 ms per request, 2.6 ms with it)."""
    import socket

    from dashboard.service import PortBusyError, bind_socket

    sock = bind_socket("127.0.0.1", 0)
    try:
        assert sock.proto == socket.IPPROTO_TCP
        port = sock.getsockname()[1]
        with pytest.raises(PortBusyError, match=f"dashboard.port {port}"):
            bind_socket("127.0.0.1", port)
    finally:
        sock.close()
