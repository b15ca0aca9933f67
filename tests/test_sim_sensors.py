"""Sensor models: sonar ranges and no-echo, ping timing and ages, IMU, pressure, encoders,
seeded repeatability."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bridge.protocol import NO_ECHO, Sensors
from services.sim.config import PlantConfig, SensorConfig
from services.sim.physics import Plant, State, rotation
from services.sim.sensors import G0, SONAR_AXES, SensorModel, SonarState
from services.sim.world import World, generate_course, load_world

WORLDS = Path(__file__).resolve().parents[1] / "services" / "sim" / "worlds"


def frames(model: SensorModel, s: State, n: int, seed: int, period: float = 0.02) -> list[Sensors]:
    rng = np.random.default_rng(seed)
    sonar = SonarState()
    out = []
    for i in range(1, n + 1):
        t = i * period
        sonar = model.advance_sonars(sonar, t, model.true_ranges(s), rng)
        out.append(model.frame(s, sonar, i, t, 0x20, rng))
    return out


def test_sonar_ranges_match_geometry_within_noise() -> None:
    world = load_world(WORLDS / "pool.toml")
    cfg = SensorConfig(sonar_lost_echo_prob=0.0)
    model = SensorModel(cfg, PlantConfig(), world)
    s = Plant(PlantConfig(), world).initial_state()  # (-4, 0, -0.4), heading +x
    true = model.true_ranges(s)
    # F: wall face at x = -0.1, sonar at -4 + 0.25; B: pool end at -5, sonar at -4.25;
    # L/R: side walls at +-2.5, sonars at +-0.1; D: bottom 0.45 below, sonar 0.08 down.
    want = (3.65, 0.75, 2.4, 2.4, 0.37, 0.32)
    assert true == pytest.approx(want, abs=1e-9)
    readings = np.array([f.sonar_mm for f in frames(model, s, 400, seed=1)[10:]], float)
    for k, w in enumerate(want):
        col = readings[:, k]
        sigma = cfg.sonar_noise_m + cfg.sonar_noise_rel * w
        assert abs(col.mean() / 1000.0 - w) < 4 * sigma / math.sqrt(len(col)) + 1e-3
        assert col.std() / 1000.0 == pytest.approx(sigma, rel=0.35)


def test_no_echo_at_or_beyond_five_metres() -> None:
    world = load_world(WORLDS / "empty.toml")  # 20 m x 10 m x 2 m, start at x = -8
    model = SensorModel(SensorConfig(sonar_lost_echo_prob=0.0), PlantConfig(), world)
    s = State(x=-8.0, y=0.0, z=-1.0)
    true = model.true_ranges(s)
    assert true[0] == math.inf  # front wall 17.75 m away
    assert true[2] == pytest.approx(4.9, abs=1e-9)  # side walls 5 m - 0.1 m: still echo
    for f in frames(model, s, 50, seed=2)[10:]:
        assert f.sonar_mm[0] == NO_ECHO
        assert f.sonar_mm[1] != NO_ECHO  # back wall 2 m - 0.25 away


def test_side_walls_just_inside_range_echo() -> None:
    w = World.from_dict(
        {
            "pool": {"length": 20.0, "width": 9.9, "depth": 2.0},
            "start": {"position": [0.0, 0.0, -1.0]},
        }
    )
    model = SensorModel(SensorConfig(), PlantConfig(), w)
    true = model.true_ranges(State(z=-1.0))
    assert true[2] == pytest.approx(4.85, abs=1e-9)


def test_lost_echo_probability() -> None:
    world = load_world(WORLDS / "pool.toml")
    model = SensorModel(SensorConfig(sonar_lost_echo_prob=0.3), PlantConfig(), world)
    s = Plant(PlantConfig(), world).initial_state()
    rng = np.random.default_rng(5)
    lost = sum(model._ping(1.0, rng)[1] == NO_ECHO for _ in range(4000))
    assert lost / 4000 == pytest.approx(0.3, abs=0.03)
    assert any(NO_ECHO in f.sonar_mm for f in frames(model, s, 100, seed=3))


def test_ping_timing_and_ages() -> None:
    """Six pings in turn, each 2 s / 1480 m/s + 1 ms dead time: ages stay below one cycle."""
    world = load_world(WORLDS / "pool.toml")
    cfg = SensorConfig(sonar_lost_echo_prob=0.0, sonar_noise_m=0.0, sonar_noise_rel=0.0)
    model = SensorModel(cfg, PlantConfig(), world)
    s = Plant(PlantConfig(), world).initial_state()
    true = model.true_ranges(s)
    cycle = sum(2 * r / cfg.sound_speed_m_s + cfg.sonar_dead_time_s for r in true)
    assert cycle == pytest.approx(0.019365, abs=1e-6)  # 2 x 9.89 m / 1480 m/s + 6 ms
    fs = frames(model, s, 200, seed=4)
    for f in fs[5:]:
        assert max(f.sonar_age_ms) <= math.ceil(cycle * 1000) + 1
        assert f.sonar_mm == (3650, 750, 2400, 2400, 370, 320)
    # Sonar round-robin: readings per second = 6 / cycle (each sonar ~65 times a second).
    sonar, rng = SonarState(), np.random.default_rng(0)
    sonar = model.advance_sonars(sonar, 10.0, true, rng)
    pings = 6 * 10.0 / cycle
    assert sonar.done_t[0] == pytest.approx(10.0, abs=cycle)
    assert pings == pytest.approx(3098, rel=0.01)


def test_imu_at_rest_and_turning() -> None:
    model = SensorModel(SensorConfig(), PlantConfig(), None)
    fs = frames(model, State(z=-1.0), 500, seed=6)
    acc = np.array([f.accel for f in fs], float)
    gyro = np.array([f.gyro for f in fs], float)
    g = PlantConfig().gravity_m_s2
    assert acc[:, 2].mean() == pytest.approx(16384 * g / G0, abs=2.0)  # +1 g on body z
    # Noise sigma 0.02 m/s^2 = 33 LSB: the mean of 500 within 4 standard errors (6 LSB).
    assert abs(acc[:, 0].mean()) < 6.0 and abs(acc[:, 1].mean()) < 6.0
    assert acc[:, 0].std() == pytest.approx(0.02 / G0 * 16384, rel=0.15)
    assert np.abs(gyro.mean(axis=0)).max() < 1.0
    # Yawing left at 0.5 rad/s: +z gyro = 0.5 * 180/pi * 131 LSB; pitched 10 deg nose down.
    s = State(z=-1.0, r=0.5, pitch=math.radians(10.0))
    f = frames(model, s, 1, seed=7)[0]
    assert f.gyro[2] == pytest.approx(0.5 * 180 / math.pi * 131, abs=60)  # 4 sigma of noise
    assert f.accel[0] == pytest.approx(-math.sin(math.radians(10)) * g / G0 * 16384, abs=40)


def test_pressure_and_encoders() -> None:
    model = SensorModel(SensorConfig(pressure_noise_pa=0.0), PlantConfig(), None)
    s = State(z=-0.85, angle=(2 * math.pi, -math.pi, 10 * 2 * math.pi + 0.01))
    f = frames(model, s, 1, seed=8)[0]
    assert f.pressure == round(101325 + 997.0 * 9.81 * 0.85)
    assert f.encoders == (48, -24, 480)
    # int32 wrap.
    big = State(angle=(2 * math.pi * (2**31 + 0.5) / 48, 0.0, 0.0))
    assert model.encoders(big)[0] == -(2**31)


def test_seeded_runs_repeat_and_seeds_differ() -> None:
    world = load_world(WORLDS / "pool.toml")
    model = SensorModel(SensorConfig(), PlantConfig(), world)
    s = Plant(PlantConfig(), world).initial_state()
    a, b = frames(model, s, 100, seed=11), frames(model, s, 100, seed=11)
    c = frames(model, s, 100, seed=12)
    assert a == b
    assert a != c


@settings(max_examples=150, deadline=None)
@given(
    st.integers(0, 300),
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(0.05, 0.95),
    st.floats(-math.pi, math.pi),
    st.floats(-0.3, 0.3),
    st.floats(-0.3, 0.3),
    st.floats(0.0, 1.0),
)
def test_beam_obstacles_leave_every_range_unchanged(
    seed: int, fx: float, fy: float, fz: float, yaw: float, roll: float, pitch: float, near: float
) -> None:
    """The per-frame obstacle lists only spare work: each sonar's cone cast gives the very
    same range with its list as with every obstacle (poses all over generated courses,
    half of them within 1.5 m of an obstacle, any heading, tilted up to 0.3 rad)."""
    world = generate_course(seed)
    p = world.spec.pool
    x, y, z = fx * p.length / 2.2, fy * p.width / 2.2, -fz * p.depth
    if seed % 2:
        cx, cy, _cz = world.cone_targets[seed % len(world.cone_targets)][1:4]
        x, y = cx + 1.5 * near * math.cos(yaw + 2.0), cy + 1.5 * near * math.sin(yaw + 2.0)
    s = State(x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw)
    model = SensorModel(SensorConfig(), PlantConfig(), world)
    rot = rotation(roll, pitch, yaw)
    beams = model.beam_obstacles(s, rot)
    assert beams is not None
    for k in range(6):
        assert model.true_range(s, k, rot, beams[k]) == model.true_range(s, k, rot, None)
        assert len(beams[k]) <= len(world.cone_targets)


def test_beam_obstacles_keep_what_is_ahead_and_drop_what_is_behind() -> None:
    world = World.from_dict(
        {
            "pool": {"length": 20.0, "width": 10.0, "depth": 3.0},
            "start": {"position": [0.0, 0.0, -1.5]},
            "sphere": [
                {"name": "ahead", "center": [2.0, 0.0, -1.5], "radius": 0.2},
                {"name": "left", "center": [0.0, 2.0, -1.5], "radius": 0.2},
                {"name": "far", "center": [9.0, 4.0, -1.5], "radius": 0.2},
            ],
        }
    )
    model = SensorModel(SensorConfig(), PlantConfig(), world)
    s = State(z=-1.5)
    beams = model.beam_obstacles(s, rotation(0.0, 0.0, 0.0))
    assert beams is not None
    names = [[ob[0] for ob in b] for b in beams]
    assert names == [["ahead"], [], ["left"], [], [], []]  # F, B, L, R, D, U
    assert model.true_range(s, 0) == pytest.approx(2.0 - 0.25 - 0.2, abs=1e-9)  # mount 0.25


@settings(max_examples=300, deadline=None)
@given(
    st.floats(0.4, 4.0),
    st.floats(0.05, 0.4),
    st.floats(-0.15, 0.08),
    st.floats(-math.pi, math.pi),
    st.integers(0, 5),
)
def test_beam_obstacles_exact_at_the_edge_of_a_cone(
    dist: float, radius: float, edge: float, azimuth: float, k: int
) -> None:
    """A buoy placed around the edge of sonar k's cone (its centre at the half-angle plus
    asin(r / d) + ``edge`` rad off the axis, seen from the sonar): kept in the sonar's list
    whenever a ray of the cone can reach it, so the range is the same with the list."""
    cfg = SensorConfig()
    alpha = math.radians(cfg.sonar_half_angle_deg)
    theta = max(alpha + math.asin(min(radius / dist, 1.0)) + edge, 0.0)
    axis = np.array(SONAR_AXES[k])
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, helper)
    e2 = np.cross(axis, e1)
    d = math.cos(theta) * axis + math.sin(theta) * (math.cos(azimuth) * e1 + math.sin(azimuth) * e2)
    origin = np.array([0.0, 0.0, -5.0]) + cfg.sonar_mount_m[k] * axis
    c = origin + dist * d
    world = World.from_dict(
        {
            "pool": {"length": 30.0, "width": 30.0, "depth": 10.0},
            "start": {"position": [-14.0, -14.0, -5.0]},  # the pose below is elsewhere
            "sphere": [{"name": "buoy", "center": [float(v) for v in c], "radius": radius}],
        }
    )
    model = SensorModel(cfg, PlantConfig(), world)
    s = State(z=-5.0)
    rot = rotation(0.0, 0.0, 0.0)
    beams = model.beam_obstacles(s, rot)
    assert beams is not None
    assert model.true_range(s, k, rot, beams[k]) == model.true_range(s, k, rot, None)
