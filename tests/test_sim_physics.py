"""Plant model: analytic steady states, sign conventions, the ballast experiment, collisions,
and world geometry (ray casts exact against hand-computed distances, validation)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.common.settings import ConfigError
from services.sim.config import PlantConfig
from services.sim.physics import Plant, State
from services.sim.world import (
    World,
    _box_rays,
    _cylinder_rays,
    _ray_cylinder,
    _ray_sphere,
    _slab3,
    _sphere_rays,
    generate_course,
    load_world,
)

WORLDS = Path(__file__).resolve().parents[1] / "services" / "sim" / "worlds"
DT = 0.005


def pool(depth: float = 0.85, **extra: object) -> World:
    raw: dict[str, object] = {
        "pool": {"length": 10.0, "width": 5.0, "depth": depth},
        "start": {"position": [0.0, 0.0, -depth / 2]},
    }
    raw.update(extra)
    return World.from_dict(raw)


def run(plant: Plant, s: State, cmd: tuple[float, float, float], seconds: float) -> State:
    for _ in range(round(seconds / DT)):
        s = plant.step(s, cmd, DT)
    return s


# ------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("speed", [30.0, 15.0, -30.0])
def test_free_surge_reaches_analytic_terminal_speed(speed: float) -> None:
    plant = Plant(PlantConfig(), None)
    s = run(plant, plant.initial_state(), (speed, 0.0, 0.0), 40.0)
    want = plant.terminal_surge(speed)
    # D u|u| + c u = k_T n|n| solved by hand for 30 rad/s: 0.2818 m/s ("a few tens of cm/s").
    if speed == 30.0:
        assert want == pytest.approx(0.28184, abs=1e-4)
    assert s.u == pytest.approx(want, rel=0.02)
    assert math.copysign(1.0, s.u) == math.copysign(1.0, speed)
    assert abs(s.y) < 1e-9 and abs(s.z) < 1e-9


def test_negative_steer_turns_left_positive_yaw() -> None:
    plant = Plant(PlantConfig(), None)
    s = run(plant, plant.initial_state(), (20.0, -30.0, 0.0), 3.0)
    assert s.r > 0.0 and s.yaw > 0.0  # FLU: positive yaw = to the left
    assert s.y > 0.0  # moving forward while turning left drifts to +y (left)
    s = run(plant, s, (0.0, -30.0, 0.0), 30.0)
    assert s.r == pytest.approx(plant.terminal_yaw_rate(-30.0), rel=0.02)
    s2 = run(plant, plant.initial_state(), (0.0, 30.0, 0.0), 3.0)
    assert s2.r < 0.0


def test_motor_first_order_lag() -> None:
    cfg = PlantConfig()
    plant = Plant(cfg, None)
    s = run(plant, plant.initial_state(), (10.0, 0.0, 0.0), cfg.motor_time_constant_s)
    assert s.speed[0] == pytest.approx(10.0 * (1.0 - math.exp(-1.0)), rel=1e-6)
    # Encoder angle = integral of the speed (trapezoid of the exact exponential).
    tau = cfg.motor_time_constant_s
    assert s.angle[0] == pytest.approx(10.0 * (tau - tau * (1 - math.exp(-1.0))), rel=1e-3)


def test_ballast_reference_experiment_within_30_percent() -> None:
    """SPEC 6: 0.85 m pool, bottom after ~45 s of suction, surface ~50 s after expulsion."""
    plant = Plant(PlantConfig(), pool(0.85))
    s = plant.initial_state(neutral=False)
    s = State(x=s.x, y=s.y, z=0.0, surfaced=True)  # empty chamber, floating
    assert plant.buoyancy(0.0, 0.0) > 0.0  # trapped air: it needs water before it sinks
    t_sink = None
    while s.t < 200.0:
        s = plant.step(s, (0.0, 0.0, -30.0), DT)
        assert s.z <= 0.0
        if "bottom" in s.contact:
            t_sink = s.t
            break
    assert t_sink is not None
    t0 = s.t
    while s.t < t0 + 200.0:
        s = plant.step(s, (0.0, 0.0, 30.0), DT)
        if s.surfaced:
            break
    t_rise = s.t - t0
    assert t_sink == pytest.approx(45.0, rel=0.30)
    assert t_rise == pytest.approx(50.0, rel=0.30)
    assert t_rise > t_sink  # rises more slowly than it sinks
    # Measured with the defaults: 45.3 s and 50.5 s.
    assert t_sink == pytest.approx(45.3, abs=1.0)
    assert t_rise == pytest.approx(50.5, abs=1.0)


def test_neutral_fill_hovers() -> None:
    plant = Plant(PlantConfig(), pool(2.0))
    s = plant.initial_state(neutral=True)
    assert plant.buoyancy(s.depth, s.fill) == pytest.approx(0.0, abs=1e-9)
    s2 = run(plant, s, (0.0, 0.0, 0.0), 10.0)
    assert s2.z == pytest.approx(s.z, abs=1e-6)


# ----------------------------------------------------------------- collisions
def test_wall_collision_clamps_and_registers_contact() -> None:
    world = load_world(WORLDS / "pool.toml")
    cfg = PlantConfig()
    plant = Plant(cfg, world)
    s = run(plant, plant.initial_state(), (30.0, 0.0, 0.0), 30.0)
    assert s.contact == ("wall",)
    # Wall face at x = -0.1; the nose sphere (centre +0.15, radius 0.1) rests on it.
    assert s.x == pytest.approx(-0.1 - cfg.hull_half_length_m - cfg.hull_radius_m, abs=1e-9)
    assert s.u == pytest.approx(0.0, abs=1e-9)
    gap, what = plant.hull_clearance(s)
    assert what == "wall" and gap == pytest.approx(0.0, abs=1e-9)


def test_surface_caps_and_bottom_contacts() -> None:
    plant = Plant(PlantConfig(), pool(0.85))
    s = State(z=-0.3)  # empty chamber: positively buoyant
    s = run(plant, s, (0.0, 0.0, 0.0), 60.0)
    assert s.z == 0.0 and s.surfaced and s.contact == ()
    s = State(z=-0.3, piston=0.1, fill=0.1)  # full chamber: sinks
    s = run(plant, s, (0.0, 0.0, 0.0), 60.0)
    assert "bottom" in s.contact
    assert s.z == pytest.approx(-0.85 + PlantConfig().hull_radius_m, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.floats(-30, 30), st.floats(-30, 30), st.floats(-30, 30), st.integers(0, 10_000))
def test_hull_never_leaves_the_pool(thrust: float, steer: float, ballast: float, seed: int) -> None:
    world = generate_course(seed % 50)
    cfg = PlantConfig()
    plant = Plant(cfg, world)
    s = run(plant, plant.initial_state(), (thrust, steer, ballast), 20.0)
    lx, ly = world.to_pool(s.x, s.y)
    assert s.z <= 0.0
    assert s.z >= -world.depth + cfg.hull_radius_m - 1e-6
    assert abs(lx) <= world.spec.pool.length / 2 + 1e-6
    assert abs(ly) <= world.spec.pool.width / 2 + 1e-6
    gap, _ = plant.hull_clearance(s)
    assert gap > -0.02  # pushed out every step; a few mm of overlap at most


# --------------------------------------------------------------------- geometry
def test_raycast_wall_at_known_angle_exact() -> None:
    w = pool(2.0)
    for deg in (0.0, 17.0, 30.0, -25.0):  # 4 tan(30 deg) = 2.31 < 2.5: stays on +x
        a = math.radians(deg)
        d, what = w.raycast(1.0, 0.0, -1.0, math.cos(a), math.sin(a), 0.0)
        assert what == "wall +x"
        assert abs(d - 4.0 / math.cos(a)) < 1e-9
    # Turned pool: the same geometry rotated must give the same distance.
    w2 = World.from_dict(
        {
            "pool": {"length": 10.0, "width": 5.0, "depth": 2.0, "yaw_deg": 30.0},
            "start": {"position": [0.0, 0.0, -1.0]},
        }
    )
    a = math.radians(30.0)
    d, what = w2.raycast(0.0, 0.0, -1.0, math.cos(a), math.sin(a), 0.0)
    assert what == "wall +x" and abs(d - 5.0) < 1e-9
    d, what = w.raycast(0.0, 0.0, -1.5, 0.0, 0.0, 1.0)
    assert what == "surface" and abs(d - 1.5) < 1e-9
    d, what = w.raycast(0.0, 0.0, -1.5, 0.0, 0.0, -1.0)
    assert what == "bottom" and abs(d - 0.5) < 1e-9


def test_raycast_sphere_cylinder_box_exact() -> None:
    w = pool(
        3.0,
        sphere=[{"name": "b", "center": [2.0, 0.0, -1.0], "radius": 0.5}],
        cylinder=[{"name": "p", "center": [0.0, 2.0], "radius": 0.25, "z": [-3.0, -0.5]}],
        box=[{"name": "k", "center": [-2.0, 0.0, -1.0], "size": [0.4, 1.0, 1.0], "yaw_deg": 45.0}],
        start={"position": [0.0, 0.0, -1.0]},
    )
    d, what = w.raycast(0.0, 0.0, -1.0, 1.0, 0.0, 0.0)
    assert what == "b" and abs(d - 1.5) < 1e-9
    # Off-centre ray at height 0.3 above the sphere's centre: chord at sqrt(0.25 - 0.09).
    d, what = w.raycast(0.0, 0.0, -0.7, 1.0, 0.0, 0.0)
    assert what == "b" and abs(d - (2.0 - math.sqrt(0.25 - 0.09))) < 1e-9
    d, what = w.raycast(0.0, 0.0, -1.0, 0.0, 1.0, 0.0)
    assert what == "p" and abs(d - 1.75) < 1e-9
    # Down through the cylinder's top cap at z = -0.5 from above.
    d, what = w.raycast(0.0, 2.1, -0.2, 0.0, 0.0, -1.0)
    assert what == "p" and abs(d - 0.3) < 1e-9
    # Box turned 45 deg: its corner-to-corner along world x is the face diagonal.
    d, what = w.raycast(0.0, 0.0, -1.0, -1.0, 0.0, 0.0)
    half_diag = 0.2 * math.sqrt(2.0)  # x-extent of a 0.4-wide face turned 45 deg, at y = 0
    assert what == "k" and abs(d - (2.0 - half_diag)) < 1e-9
    # Vectorised cast agrees to 1e-9 on random rays.
    rng = np.random.default_rng(3)
    o = np.column_stack(
        [rng.uniform(-4.5, 4.5, 300), rng.uniform(-2, 2, 300), rng.uniform(-2.9, -0.1, 300)]
    )
    dirs = rng.normal(size=(300, 3))
    dirs[:60, 2] = 0.0
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    many = w.raycast_many(o, dirs)
    one = np.array([w.raycast(*a, *b)[0] for a, b in zip(o, dirs, strict=True)])
    assert np.max(np.abs(many - one)) < 1e-9


def test_cone_cast_planes_exact_and_specular() -> None:
    w = World.from_dict(
        {
            "pool": {"length": 10.0, "width": 20.0, "depth": 0.85},
            "start": {"position": [0.0, 0.0, -0.4]},
        }
    )
    half, inc = math.radians(12.0), math.radians(60.0)
    axis = (1.0, 0.0, 0.0)

    def rays() -> list[tuple[float, float, float]]:
        return [axis]

    # Level sonar in a shallow pool: the bottom at grazing incidence gives no echo.
    d, what = w.cone_cast((0.5, 0.0, -0.4), axis, rays, half, 5.0, inc)
    assert what == "wall +x" and abs(d - 4.5) < 1e-9
    # At the maximum range (5 m) or beyond: nothing.
    assert w.cone_cast((0.0, 0.0, -0.4), axis, rays, half, 5.0, inc) == (math.inf, "")
    d, what = w.cone_cast((1.0, 0.0, -0.4), axis, rays, half, 5.0, inc)
    assert what == "wall +x" and abs(d - 4.0) < 1e-9
    # Axis 40 deg off the wall normal: the cone's edge is 28 deg off: d / cos(28 deg).
    a = math.radians(40.0)
    d, what = w.cone_cast((1.0, 0.0, -0.4), (math.cos(a), math.sin(a), 0.0), rays, half, 5.0, inc)
    assert what == "wall +x" and abs(d - 4.0 / math.cos(math.radians(28.0))) < 1e-9
    # 75 deg off: the nearest point is at 63 deg > 60 deg incidence -> no echo from it.
    a = math.radians(75.0)
    d, what = w.cone_cast((4.0, -1.0, -0.4), (math.cos(a), math.sin(a), 0.0), rays, half, 5.0, inc)
    assert what != "wall +x" and d == math.inf
    # Looking down at the bottom from 0.4 m: normal incidence, exact.
    d, what = w.cone_cast((0.0, 0.0, -0.4), (0.0, 0.0, -1.0), rays, half, 5.0, inc)
    assert what == "bottom" and abs(d - 0.45) < 1e-9


# The sonar cone casts use ray-bundle versions of the single-ray primitives (the per-origin
# work done once per cone): they must give the very same floats, not merely close ones.
_coord = st.floats(-3.0, 3.0, allow_nan=False)
_dirs = st.lists(st.tuples(_coord, _coord, _coord), min_size=1, max_size=9)


def _unit(dirs: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
    out = []
    for x, y, z in dirs:
        n = math.sqrt(x * x + y * y + z * z)
        # axis-parallel rays exercise the slabs' and the cylinder's parallel branches
        out.append((x / n, y / n, z / n) if n > 1e-3 else (0.0, 0.0, 1.0))
    return out


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(_coord, _coord, _coord),
    _dirs,
    st.tuples(_coord, _coord, _coord),
    st.floats(-math.pi, math.pi),
    st.tuples(*(st.floats(0.05, 1.5),) * 3),
)
def test_box_ray_bundle_equals_single_rays_exactly(
    o: tuple[float, float, float],
    dirs: list[tuple[float, float, float]],
    centre: tuple[float, float, float],
    yaw: float,
    half: tuple[float, float, float],
) -> None:
    rays = _unit(dirs)
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy, cz = centre
    rx, ry = o[0] - cx, o[1] - cy
    want = min(
        _slab3(
            c * rx + s * ry,
            -s * rx + c * ry,
            o[2] - cz,
            c * dx + s * dy,
            -s * dx + c * dy,
            dz,
            *half,
        )
        for dx, dy, dz in rays
    )
    assert _box_rays(*o, rays, cx, cy, cz, c, s, *half) == want


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(_coord, _coord, _coord),
    _dirs,
    st.tuples(_coord, _coord),
    st.floats(0.05, 1.0),
    st.tuples(st.floats(-3.0, 0.0), st.floats(0.01, 3.0)),
)
def test_cylinder_ray_bundle_equals_single_rays_exactly(
    o: tuple[float, float, float],
    dirs: list[tuple[float, float, float]],
    centre: tuple[float, float],
    r: float,
    zs: tuple[float, float],
) -> None:
    rays = [*_unit(dirs), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)]
    z0, z1 = zs[0], zs[0] + zs[1]
    cx, cy = centre
    want = min(
        _ray_cylinder(o[0] - cx, o[1] - cy, o[2], dx, dy, dz, r, z0, z1) for dx, dy, dz in rays
    )
    assert _cylinder_rays(*o, rays, cx, cy, r, z0, z1) == want


@settings(max_examples=300, deadline=None)
@given(
    st.tuples(_coord, _coord, _coord),
    _dirs,
    st.tuples(_coord, _coord, _coord),
    st.floats(0.05, 1.5),
)
def test_sphere_ray_bundle_equals_single_rays_exactly(
    o: tuple[float, float, float],
    dirs: list[tuple[float, float, float]],
    centre: tuple[float, float, float],
    r: float,
) -> None:
    rays = _unit(dirs)
    cx, cy, cz = centre
    want = min(_ray_sphere(o[0] - cx, o[1] - cy, o[2] - cz, dx, dy, dz, r) for dx, dy, dz in rays)
    assert _sphere_rays(*o, rays, cx, cy, cz, r) == want


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 200),
    st.floats(-0.6, 0.6),
    st.floats(-0.6, 0.6),
    st.floats(0.0, 1.0),
    st.floats(0.01, 0.6),
)
def test_may_contact_false_only_when_no_contact(
    seed: int, fx: float, fy: float, fz: float, radius: float
) -> None:
    """The physics' cheap first test never hides a contact: sample points all over a
    course (fractions of the pool), half of them next to an obstacle."""
    w = generate_course(seed)
    p = w.spec.pool
    x, y = w.to_pool(fx * p.length, fy * p.width)  # pool frame = world frame here
    z = -fz * p.depth
    if seed % 2 and w.obstacle_names:
        cx, cy, cz, br = w._obstacles[seed % len(w._obstacles)][1:5]
        x, y, z = cx + fx * 2 * br, cy + fy * 2 * br, max(min(cz + fz * br, 0.0), -p.depth)
    assert w.may_contact(x, y, z, radius) or not w.contacts(x, y, z, radius)


def test_may_contact_clear_at_the_start() -> None:
    for seed in range(20):
        w = generate_course(seed)
        x, y, z, _ = w.start
        assert not w.may_contact(x, y, z, 0.25)  # >= 1 m from every obstacle and wall
        assert w.may_contact(x, y, -w.depth + 0.1, 0.25)  # in the bottom


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 500), st.floats(0.002, 0.03))
def test_hull_contacts_with_free_ball_equal_brute_force(seed: int, stride: float) -> None:
    """A random walk through a course (steps of ``stride`` m, turning): the collision
    test with its free-ball cache finds exactly what testing every hull sphere finds."""
    world = generate_course(seed)
    cfg = PlantConfig()
    plant = Plant(cfg, world)
    rng = np.random.default_rng(seed)
    x, y, z, yaw = world.start
    p = world.spec.pool
    hits = 0
    for _ in range(400):
        yaw += float(rng.normal(0.0, 0.3))
        x = min(max(x + stride * math.cos(yaw), -p.length / 2), p.length / 2)
        y = min(max(y + stride * math.sin(yaw), -p.width / 2), p.width / 2)
        z = min(max(z + float(rng.normal(0.0, stride)), -p.depth), 0.0)
        fx, fy = math.cos(yaw), math.sin(yaw)
        want: dict[str, tuple[float, float, float, float]] = {}
        for off in plant.hull_offsets:
            for h in world.contacts(x + fx * off, y + fy * off, z, cfg.hull_radius_m):
                if h.name not in want or h.depth > want[h.name][3]:
                    want[h.name] = (h.nx, h.ny, h.nz, h.depth)
        assert plant._hull_contacts(x, y, z, fx, fy, 0.0) == want
        hits += bool(want)
    assert hits < 400  # the walk is not stuck in a wall throughout


def test_plant_caches_dt_terms_per_dt() -> None:
    """Two step sizes in turn give what each gives alone (the dt cache follows dt)."""
    plant = Plant(PlantConfig(), None)
    s0 = plant.initial_state()
    a1 = plant.step(s0, (30.0, 10.0, -5.0), 0.005)
    b1 = plant.step(s0, (30.0, 10.0, -5.0), 0.02)
    a2 = Plant(PlantConfig(), None).step(s0, (30.0, 10.0, -5.0), 0.005)
    b2 = Plant(PlantConfig(), None).step(s0, (30.0, 10.0, -5.0), 0.02)
    assert a1 == a2 and b1 == b2 and a1 != b1
    # first-order lag over one step: omega = omega_cmd (1 - exp(-dt / tau)) from rest
    tau = PlantConfig().motor_time_constant_s
    assert a1.speed[0] == pytest.approx(30.0 * (1.0 - math.exp(-0.005 / tau)), rel=1e-12)
    assert b1.speed[0] == pytest.approx(30.0 * (1.0 - math.exp(-0.02 / tau)), rel=1e-12)


# ------------------------------------------------------------------ world files
def test_world_files_load_and_round_trip() -> None:
    for name in ("pool.toml", "empty.toml"):
        w = load_world(WORLDS / name)
        again = World.from_dict(tomllib.loads(w.to_toml()))
        assert again.spec == w.spec
    w = load_world(WORLDS / "pool.toml")
    x, y, z, _yaw = w.start
    d, what = w.raycast(x, y, z, 1.0, 0.0, 0.0)
    assert what == "wall" and abs(d - 3.9) < 1e-9  # the wall is straight ahead of the start


@pytest.mark.parametrize(
    ("patch", "words"),
    [
        ({"pool": {"length": -1.0, "width": 5.0, "depth": 1.0}}, ["pool.length", "-1.0"]),
        (
            {"box": [{"name": "wall", "center": [0, 0, -0.5], "size": [1, -2, 1]}]},
            ["box[0] 'wall'.size[1]", "-2"],
        ),
        (
            {"cylinder": [{"name": "p", "center": [0, 0], "radius": 0.1, "z": [0.0, -1.0]}]},
            ["cylinder[0] 'p'", "z"],
        ),
        (
            {"sphere": [{"name": "buoy", "center": [50, 0, -0.5], "radius": 0.2}]},
            ["sphere[0] 'buoy'", "outside"],
        ),
        ({"start": {"position": [0.0, 0.0, 0.5]}}, ["start.position", "0.5"]),
        (
            {"box": [{"name": "blk", "center": [-4, 0, -0.5], "size": [1, 1, 1]}]},
            ["start.position", "blk"],
        ),
        ({"pool": {"length": 10, "width": 5, "depth": 1, "colour": "blue"}}, ["pool.colour"]),
    ],
)
def test_world_validation_names_key_and_value(patch: dict[str, object], words: list[str]) -> None:
    raw: dict[str, object] = {
        "pool": {"length": 10.0, "width": 5.0, "depth": 1.0},
        "start": {"position": [-4.0, 0.0, -0.5]},
    }
    raw.update(patch)
    with pytest.raises(ConfigError) as err:
        World.from_dict(raw, "test.toml")
    for word in words:
        assert word in str(err.value)


def test_generate_course_is_seeded_and_keeps_start_clear() -> None:
    a, b = generate_course(7), generate_course(7)
    assert a.spec == b.spec and a.to_toml() == b.to_toml()
    assert generate_course(8).spec != a.spec
    for seed in range(30):
        w = generate_course(seed, start_clearance_m=1.0)
        x, y, z, _ = w.start
        gap, _ = w.clearance(x, y, z, 0.0, include_pool=False)
        assert gap >= 1.0 - 1e-9
        again = World.from_dict(tomllib.loads(w.to_toml()))
        assert again.spec == w.spec
