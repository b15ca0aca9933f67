"""Sensor models of the simulated robot: sonar cones, IMU, pressure, encoders (pure).

Every function takes the plant :class:`~services.sim.physics.State` and, where noise is
drawn, a seeded ``numpy.random.Generator`` passed in: equal seeds give equal runs. Output
is raw, in the firmware's units (docs/protocol.md), as a
:class:`services.bridge.protocol.Sensors` frame.

- Sonars F, B, L, R, D, U on the body axes +x, -x, +y, -y, -z, +z, mounted at l_k from the
  centre. Each is a cone of half-angle alpha; its true range is the nearest echoing
  surface in the cone (World.cone_cast): the pool's flat faces are specular, echoing
  only at incidence <= ``sonar_max_incidence_deg`` (so a level sonar in a shallow pool
  does not see the bottom at grazing angles), found exactly; obstacles are sampled by
  rays (the axis plus rings at i/rings * alpha). A reading is
  ``true + N(0, sigma_0 + sigma_rel * true)``; with probability ``p_lost`` the echo is lost;
  a true range at or past 5 m (the maximum) is no echo (0xFFFF).
- Timing: the sonars fire in turn F, B, L, R, D, U. A ping listens 2 s / c (c = 1480 m/s)
  for its echo, or 2 s_max / c when there is none, then the next fires after a dead time.
  The reading is dated when its echo returns, so each range carries its own age at frame
  time. Pings completing between two frames use the geometry at the later frame's time
  (the vehicle moves < 1 cm in a 20 ms frame).
- IMU: gyro = body rates (p, q, r) + bias + N(0, sigma_g), 131 LSB per deg/s; accelerometer
  = specific force f = a_body - R^T g_world (reads +1 g on z at rest, level), + N(0, sigma_a),
  16384 LSB per g (g0 = 9.80665 m/s^2); both saturate at the int16 range.
- Pressure: p_abs = p_atm + rho g depth + N(0, sigma_p), in Pa (an MS5837 reports Pa).
- Encoders: floor(phi * R / (2 pi)) of each accumulated shaft angle phi, wrapped to int32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from services.bridge.protocol import NO_ECHO, Sensors
from services.sim.config import PlantConfig, SensorConfig
from services.sim.physics import State, Triple, rotation
from services.sim.world import ConeTarget, World

Rotation = tuple[Triple, Triple, Triple]
"""Body-to-world rotation matrix rows (physics.rotation)."""

G0 = 9.80665
"""Standard gravity for the accelerometer's LSB scale (m/s^2)."""
ACCEL_LSB_PER_G = 16384.0
GYRO_LSB_PER_DEG_S = 131.0

SONAR_AXES: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.0),
    (-1.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (0.0, -1.0, 0.0),
    (0.0, 0.0, -1.0),
    (0.0, 0.0, 1.0),
)
"""Body-frame unit axes of sonars F, B, L, R, D, U (docs/protocol.md order)."""


class Ranges(Protocol):
    """True sonar ranges F..U by index (m): a tuple, or a lazy sequence that casts a
    sonar's cone on first use (services/sim/batch.py ``LazyRanges``)."""

    def __getitem__(self, k: int, /) -> float: ...


_I16 = 32767
_NEVER = -math.inf


def _clamp(n: int, lo: int, hi: int) -> int:
    """min(max(n, lo), hi) for integers."""
    return lo if n < lo else (hi if n > hi else n)


def _cone(
    axis: tuple[float, float, float], half_angle: float, rings: int, per_ring: int
) -> NDArray[np.float64]:
    """Unit ray directions sampling a cone around ``axis`` (body frame)."""
    a = np.asarray(axis, dtype=float)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    rays = [a]
    for i in range(1, rings + 1):
        th = half_angle * i / rings
        for j in range(per_ring):
            ph = 2.0 * math.pi * (j + 0.5 * (i % 2)) / per_ring
            rays.append(math.cos(th) * a + math.sin(th) * (math.cos(ph) * e1 + math.sin(ph) * e2))
    return np.array(rays)


@dataclass(frozen=True, slots=True)
class SonarState:
    """Round-robin state of the six sonars.

    ``index`` is the sonar whose ping is in flight, fired at ``fire_t`` (s) and due at
    ``due_t`` (s) with the reading ``due_mm``; ``range_mm`` and ``done_t`` hold each
    sonar's latest completed reading (mm, NO_ECHO = none) and when its echo returned (s).
    """

    index: int = 0
    fire_t: float = 0.0
    due_t: float = _NEVER
    due_mm: int = NO_ECHO
    range_mm: tuple[int, ...] = (NO_ECHO,) * 6
    done_t: tuple[float, ...] = (_NEVER,) * 6


class SensorModel:
    """Sensor models of one vehicle in one world (constants only; see module docstring)."""

    def __init__(self, cfg: SensorConfig, plant: PlantConfig, world: World | None) -> None:
        self.cfg = cfg
        self.plant = plant
        self.world = world
        self.rho = (
            cfg.water_density_kg_m3
            if cfg.water_density_kg_m3 is not None
            else (world.rho if world is not None else 997.0)
        )
        alpha = math.radians(cfg.sonar_half_angle_deg)
        self._half = alpha
        self._max_inc = math.radians(cfg.sonar_max_incidence_deg)
        rings = cfg.sonar_rings if alpha > 0 else 0
        self._cones = [
            [tuple(float(v) for v in d) for d in _cone(ax, alpha, rings, cfg.sonar_rays_per_ring)]
            for ax in SONAR_AXES
        ]
        self.rays_per_sonar = len(self._cones[0])
        self._listen_max = 2.0 * cfg.sonar_max_range_m / cfg.sound_speed_m_s
        self._mounts = tuple(cfg.sonar_mount_m)
        self._reach = cfg.sonar_max_range_m + max(self._mounts) + 1e-3
        self._cone_cos_sin = (math.cos(alpha), math.sin(alpha))
        # settings read per ping and per frame, as plain tuples (cheaper than the model's)
        self._ping_constants = (
            cfg.sonar_lost_echo_prob,
            cfg.sonar_max_range_m,
            cfg.sonar_noise_m,
            cfg.sonar_noise_rel,
            cfg.sound_speed_m_s,
        )
        self._imu_constants = (
            plant.gravity_m_s2,
            cfg.accel_noise_m_s2,
            tuple(cfg.gyro_bias_rad_s),
            cfg.gyro_noise_rad_s,
        )
        self._rho_g = self.rho * plant.gravity_m_s2
        self._enc_k = cfg.encoder_ppr / (2.0 * math.pi)

    # ------------------------------------------------------------------- sonar
    def true_ranges(self, s: State) -> tuple[float, ...]:
        """Distance (m) from each sonar F..U (from its mounting point l_k u_k) to the
        nearest echoing surface in its cone (World.cone_cast); inf when none lies within
        the maximum range or without a world."""
        rot = rotation(s.roll, s.pitch, s.yaw)
        beams = self.beam_obstacles(s, rot)
        return tuple(
            self.true_range(s, k, rot, beams[k] if beams is not None else None) for k in range(6)
        )

    def beam_obstacles(self, s: State, rot: Rotation) -> list[list[ConeTarget]] | None:
        """For each sonar F..U, the obstacles whose bounding sphere may meet its cone in
        state ``s`` (``rot`` its body-to-world rotation); None without a world. Computed
        once per frame, it spares each cone cast the obstacles it cannot see.

        Kept: those within the maximum range + the farthest mount (+ 1 mm) of the hull
        centre and not outside sonar k's cone by the bound
        d sin(theta - alpha) = perp cos(alpha) - along sin(alpha) > r + 1e-6 m (the
        sphere's distance to the cone's surface or apex, with along and perp its centre's
        coordinates along and off the sonar's axis from the sonar, alpha the half-angle).
        The margin is far above rounding, so World.cone_cast's own exact test would reject
        every obstacle left out here: the ranges are the same as without the list."""
        world = self.world
        if world is None:
            return None
        beams: list[list[ConeTarget]] = [[], [], [], [], [], []]
        x, y, z = s.x, s.y, s.z
        r0, r1, r2 = rot
        ca, sa = self._cone_cos_sin
        m_f, m_b, m_l, m_r, m_d, m_u = self._mounts
        reach = self._reach
        for ob in world.cone_targets:
            vx, vy, vz = ob[1] - x, ob[2] - y, ob[3] - z
            # out of every sonar's reach (the 1 mm margin covers comparing squares)
            far = reach + ob[4]
            if vx * vx + vy * vy + vz * vz >= far * far:
                continue
            # the centre in the body frame: R^T v
            fx = r0[0] * vx + r1[0] * vy + r2[0] * vz
            fy = r0[1] * vx + r1[1] * vy + r2[1] * vz
            fz = r0[2] * vx + r1[2] * vy + r2[2] * vz
            lim = ob[4] + 1e-6
            px2, py2, pz2 = fy * fy + fz * fz, fx * fx + fz * fz, fx * fx + fy * fy
            px, py, pz = math.sqrt(px2), math.sqrt(py2), math.sqrt(pz2)
            # F, B along +-x; L, R along +-y; D, U along -+z (SONAR_AXES)
            if px * ca - (fx - m_f) * sa <= lim:
                beams[0].append(ob)
            if px * ca - (-fx - m_b) * sa <= lim:
                beams[1].append(ob)
            if py * ca - (fy - m_l) * sa <= lim:
                beams[2].append(ob)
            if py * ca - (-fy - m_r) * sa <= lim:
                beams[3].append(ob)
            if pz * ca - (-fz - m_d) * sa <= lim:
                beams[4].append(ob)
            if pz * ca - (fz - m_u) * sa <= lim:
                beams[5].append(ob)
        return beams

    def true_range(
        self,
        s: State,
        k: int,
        rot: Rotation | None = None,
        near: Sequence[ConeTarget] | None = None,
    ) -> float:
        """:meth:`true_ranges` for sonar ``k`` alone (``rot``: the body-to-world rotation
        of ``s`` if the caller has it; ``near``: :meth:`beam_obstacles` of ``s`` for sonar
        ``k`` if the caller has them), so a caller can cast only the sonars that fire."""
        world = self.world
        if world is None:
            return math.inf
        r0, r1, r2 = rot if rot is not None else rotation(s.roll, s.pitch, s.yaw)
        bx, by, bz = SONAR_AXES[k]
        ax = r0[0] * bx + r0[1] * by + r0[2] * bz
        ay = r1[0] * bx + r1[1] * by + r1[2] * bz
        az = r2[0] * bx + r2[1] * by + r2[2] * bz
        m = self._mounts[k]
        cone = self._cones[k]

        def rays() -> list[tuple[float, float, float]]:
            return [
                (
                    r0[0] * x + r0[1] * y + r0[2] * z,
                    r1[0] * x + r1[1] * y + r1[2] * z,
                    r2[0] * x + r2[1] * y + r2[2] * z,
                )
                for x, y, z in cone
            ]

        d, _ = world.cone_cast(
            (s.x + m * ax, s.y + m * ay, s.z + m * az),
            (ax, ay, az),
            rays,
            self._half,
            self.cfg.sonar_max_range_m,
            self._max_inc,
            near,
        )
        return d

    def _ping(self, true_m: float, rng: np.random.Generator) -> tuple[float, int]:
        """Listening time (s) and reading (mm) of one ping with true range ``true_m``."""
        p_lost, max_m, noise_m, noise_rel, sound = self._ping_constants
        lost = rng.random() < p_lost
        noise = rng.standard_normal()
        if lost or not true_m < max_m:
            return self._listen_max, NO_ECHO
        meas = true_m + noise * (noise_m + noise_rel * true_m)
        if meas >= max_m:
            return self._listen_max, NO_ECHO
        listen = 2.0 * (0.0 if true_m < 0.0 else true_m) / sound
        mm = round(meas * 1000.0)
        return listen, NO_ECHO - 1 if mm > NO_ECHO - 1 else (0 if mm < 0 else mm)

    def advance_sonars(
        self, st: SonarState, t: float, true_m: Ranges, rng: np.random.Generator
    ) -> SonarState:
        """Complete every ping whose echo is due at or before ``t`` (s) and fire the next
        ones, in turn F, B, L, R, D, U; ``true_m`` are :meth:`true_ranges` at ``t`` (or a lazy
        :class:`Ranges`: only the sonars that fire are read)."""
        index, fire_t, due_t, due_mm = st.index, st.fire_t, st.due_t, st.due_mm
        if due_t == _NEVER:  # nothing in flight yet: fire the first ping
            listen, due_mm = self._ping(true_m[index], rng)
            due_t = fire_t + listen
        if due_t > t:  # nothing completes before t: only the ping in flight changed
            return SonarState(index, fire_t, due_t, due_mm, st.range_mm, st.done_t)
        rng_mm, done = list(st.range_mm), list(st.done_t)
        dead = self.cfg.sonar_dead_time_s
        while due_t <= t:
            rng_mm[index], done[index] = due_mm, due_t
            index = (index + 1) % 6
            fire_t = due_t + dead
            listen, due_mm = self._ping(true_m[index], rng)
            due_t = fire_t + listen
        return SonarState(index, fire_t, due_t, due_mm, tuple(rng_mm), tuple(done))

    # -------------------------------------------------------------- IMU and rest
    def imu(self, s: State, rng: np.random.Generator) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Raw accelerometer and gyroscope x, y, z (LSB, body frame FLU)."""
        g, na, (b0, b1, b2), ng = self._imu_constants
        cf, sf = math.cos(s.roll), math.sin(s.roll)
        ct, st = math.cos(s.pitch), math.sin(s.pitch)
        # plain floats (the same values) make the arithmetic below cheaper than numpy scalars
        n0, n1, n2, n3, n4, n5 = rng.standard_normal(6).tolist()
        ac0, ac1, ac2 = s.accel
        k_a = ACCEL_LSB_PER_G / G0
        lo, hi = -_I16 - 1, _I16
        a0 = round((ac0 - g * st + na * n0) * k_a)
        a1 = round((ac1 + g * ct * sf + na * n1) * k_a)
        a2 = round((ac2 + g * ct * cf + na * n2) * k_a)
        k_g = GYRO_LSB_PER_DEG_S * 180.0 / math.pi
        g0 = round((s.p + b0 + ng * n3) * k_g)
        g1 = round((s.q + b1 + ng * n4) * k_g)
        g2 = round((s.r + b2 + ng * n5) * k_g)
        return (
            (_clamp(a0, lo, hi), _clamp(a1, lo, hi), _clamp(a2, lo, hi)),
            (_clamp(g0, lo, hi), _clamp(g1, lo, hi), _clamp(g2, lo, hi)),
        )

    def pressure(self, s: State, rng: np.random.Generator) -> int:
        """Raw pressure: absolute pressure at the hull centre (Pa), p_atm + rho g depth."""
        depth = -s.z
        p = (
            self.plant.atmospheric_pressure_pa
            + self._rho_g * (0.0 if depth < 0.0 else depth)
            + self.cfg.pressure_noise_pa * rng.standard_normal()
        )
        return _clamp(round(p), 0, 0xFFFF_FFFF)

    def encoders(self, s: State) -> tuple[int, int, int]:
        """Encoder counts floor(phi R / (2 pi)) of the thrust, steer, ballast shafts (i32)."""
        k = self._enc_k
        p0, p1, p2 = s.angle
        floor = math.floor
        return (
            (floor(p0 * k) + 0x8000_0000) % 0x1_0000_0000 - 0x8000_0000,
            (floor(p1 * k) + 0x8000_0000) % 0x1_0000_0000 - 0x8000_0000,
            (floor(p2 * k) + 0x8000_0000) % 0x1_0000_0000 - 0x8000_0000,
        )

    # ------------------------------------------------------------------- frame
    def frame(
        self,
        s: State,
        sonar: SonarState,
        seq: int,
        t: float,
        flags: int,
        rng: np.random.Generator,
    ) -> Sensors:
        """One SENSORS frame at device time ``t`` (s) from the plant state and the sonars'
        latest readings (advance them to ``t`` first with :meth:`advance_sonars`)."""
        floor = math.floor
        t_ms = floor(t * 1000.0 + 1e-6)
        ages = []
        for d in sonar.done_t:
            if d == _NEVER:
                ages.append(NO_ECHO)
            else:
                age = floor((t - d) * 1000.0 + 1e-6)
                ages.append(0 if age < 0 else (NO_ECHO if age > NO_ECHO else age))
        accel, gyro = self.imu(s, rng)
        # positional, in the field order: seq, t_ms, sonar_mm, sonar_age_ms, accel, gyro,
        # pressure, encoders, flags
        return Sensors(
            seq & 0xFFFF,
            t_ms & 0xFFFF_FFFF,
            sonar.range_mm,  # type: ignore[arg-type]
            tuple(ages),  # type: ignore[arg-type]
            accel,  # type: ignore[arg-type]
            gyro,  # type: ignore[arg-type]
            self.pressure(s, rng),
            self.encoders(s),
            flags & 0xFFFF,
        )
