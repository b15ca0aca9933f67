"""The simulated world: a pool with obstacles, loaded from TOML, and its geometry queries.

World frame: x, y horizontal, z up, origin at the water surface (depth = -z), metres.
The pool is a box ``length`` x ``width`` (its own x, y) x ``depth``, centred at ``origin``
(x, y) at the surface and turned by ``yaw_deg`` about z. Obstacles are oriented boxes (yaw
about z), vertical cylinders (pillars) and spheres (buoys). File format: docs/simulator.md.

Queries (pure, no I/O after loading):
- :meth:`World.raycast` one ray, exact (plain floats), with the name of what it hit;
- :meth:`World.raycast_many` many rays at once (numpy), same numbers;
- :meth:`World.contacts` the surfaces a spherical hull penetrates, with outward normals
  (used by the physics to clamp the hull); :meth:`World.clearance` the gap to the nearest.

:func:`generate_course` makes a seeded random course in the same format.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tomli_w
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from services.common.settings import ConfigError

Pos = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Real = Annotated[float, Field(allow_inf_nan=False)]
Vec2 = tuple[Real, Real]
Vec3 = tuple[Real, Real, Real]

INF = math.inf
_EPS = 1e-12
_ConeFn = Callable[..., float]
"""fn(ox, oy, oz, rays, *shape) -> nearest entry distance of the rays into the shape."""
ConeTarget = tuple[str, float, float, float, float, _ConeFn, tuple[float, ...]]
"""An obstacle as the cone casts see it: name, bounding sphere centre x, y, z and radius
(m), its ray-bundle function and that function's shape parameters."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoolSpec(_Model):
    """The pool: a box open at the surface (m, deg)."""

    length: Pos
    width: Pos
    depth: Pos
    origin: Vec2 = (0.0, 0.0)
    """World x, y of the pool's centre at the surface (m)."""
    yaw_deg: Real = 0.0
    """Turn of the pool's length axis from world x, counter-clockwise (deg)."""


class WaterSpec(_Model):
    density: Annotated[float, Field(gt=500.0, lt=2000.0)] = 997.0
    """Water density rho (kg/m^3): 997 fresh, 1025 sea water."""


class StartSpec(_Model):
    """Robot start pose: centre position (m) and heading (deg, 0 = world +x)."""

    position: Vec3 = (0.0, 0.0, 0.0)
    yaw_deg: Real = 0.0


class _Named(_Model):
    name: str = ""
    """Obstacle name, unique in the world (default: kind + index, e.g. ``box0``)."""


class BoxSpec(_Named):
    center: Vec3
    size: tuple[Pos, Pos, Pos]
    """Edge lengths along the box's own x, y, z (m)."""
    yaw_deg: Real = 0.0


class CylinderSpec(_Named):
    """A vertical cylinder (pillar) between z[0] and z[1] (m)."""

    center: Vec2
    radius: Pos
    z: Vec2

    @model_validator(mode="after")
    def _z_order(self) -> CylinderSpec:
        if not self.z[0] < self.z[1]:
            raise ValueError(f"z = {list(self.z)}: z[0] must be below z[1]")
        return self


class SphereSpec(_Named):
    center: Vec3
    radius: Pos


class WorldSpec(_Model):
    """The contents of a world file."""

    name: str = "world"
    pool: PoolSpec
    water: WaterSpec = WaterSpec()
    start: StartSpec = StartSpec()
    box: tuple[BoxSpec, ...] = ()
    cylinder: tuple[CylinderSpec, ...] = ()
    sphere: tuple[SphereSpec, ...] = ()


@dataclass(frozen=True, slots=True)
class Contact:
    """A hull penetration: what, the unit normal out of it into the water, how deep (m)."""

    name: str
    nx: float
    ny: float
    nz: float
    depth: float


def _loc(loc: Sequence[int | str], raw: dict[str, Any]) -> str:
    """Render a pydantic error location as ``box[0] 'wall'.size[1]``."""
    out = ""
    node: Any = raw
    for i, part in enumerate(loc):
        if isinstance(part, int):
            out += f"[{part}]"
            if i == 1 and isinstance(node, list) and part < len(node):
                item = node[part]
                if isinstance(item, dict) and item.get("name"):
                    out += f" {item['name']!r}"
        else:
            out += ("." if out else "") + part
        if isinstance(node, dict):
            node = node.get(part) if isinstance(part, str) else None
        elif isinstance(node, list) and isinstance(part, int) and part < len(node):
            node = node[part]
        else:
            node = None
    return out


class World:
    """A validated world with precomputed geometry for fast queries.

    Build it with :func:`load_world`, :meth:`World.from_dict` or :func:`generate_course`.
    Surfaces are named ``wall +x``, ``wall -x``, ``wall +y``, ``wall -y`` (the pool's own
    axes), ``bottom``, ``surface`` and each obstacle's name.
    """

    def __init__(self, spec: WorldSpec, source: str = "") -> None:
        self.spec = spec
        self.source = source or spec.name
        p = spec.pool
        self.rho = spec.water.density
        self.depth = p.depth
        self._ox, self._oy = p.origin
        psi = math.radians(p.yaw_deg)
        self._pc, self._ps = math.cos(psi), math.sin(psi)
        self._hl, self._hw = p.length / 2.0, p.width / 2.0
        names = self._name_obstacles()
        # Boxes: centre, cos/sin of yaw, half sizes, bounding radius.
        self._boxes: list[
            tuple[str, float, float, float, float, float, float, float, float, float]
        ] = []
        for b, n in zip(spec.box, names[0], strict=True):
            yaw = math.radians(b.yaw_deg)
            hx, hy, hz = (s / 2.0 for s in b.size)
            self._boxes.append(
                (
                    n,
                    *b.center,
                    math.cos(yaw),
                    math.sin(yaw),
                    hx,
                    hy,
                    hz,
                    math.sqrt(hx * hx + hy * hy + hz * hz),
                )
            )
        self._cyls = [
            (n, c.center[0], c.center[1], c.radius, c.z[0], c.z[1])
            for c, n in zip(spec.cylinder, names[1], strict=True)
        ]
        self._sphs = [(n, *s.center, s.radius) for s, n in zip(spec.sphere, names[2], strict=True)]
        self.obstacle_names: tuple[str, ...] = (*names[0], *names[1], *names[2])
        self._obstacles = self._scalar_obstacles()
        self.cone_targets: tuple[ConeTarget, ...] = tuple(self._obstacles)
        """Every obstacle as :meth:`cone_cast` sees it (filter them for its ``obstacles``)."""
        # the bounding tests of contacts(), without the names and shapes it needs on a hit
        self._box_bounds = [(cx, cy, cz, br) for _, cx, cy, cz, _, _, _, _, _, br in self._boxes]
        self._cyl_bounds = [(cx, cy, r, z0, z1) for _, cx, cy, r, z0, z1 in self._cyls]
        self._sph_bounds = [(cx, cy, cz, r) for _, cx, cy, cz, r in self._sphs]
        self._cone_angles = (math.nan, math.nan)  # cone_cast's cache of its angles' trig
        self._cone_trig = (1.0, 0.0, 1.0)
        self._cyl_shapes = [
            (n, cx, cy, r, (z0 + z1) / 2, (z1 - z0) / 2) for n, cx, cy, r, z0, z1 in self._cyls
        ]
        self._arrays()
        self._check()

    # ----------------------------------------------------------------- construction
    def _name_obstacles(self) -> tuple[list[str], list[str], list[str]]:
        out: tuple[list[str], list[str], list[str]] = ([], [], [])
        seen: set[str] = set()
        groups: tuple[tuple[str, Sequence[_Named], list[str]], ...]
        groups = (
            ("box", self.spec.box, out[0]),
            ("cylinder", self.spec.cylinder, out[1]),
            ("sphere", self.spec.sphere, out[2]),
        )
        for kind, items, dst in groups:
            for i, it in enumerate(items):
                name = it.name or f"{kind}{i}"
                if name in seen or name in ("bottom", "surface") or name.startswith("wall "):
                    raise ConfigError(
                        f"world {self.source}: {kind}[{i}].name = {name!r} is used twice "
                        "or reserved"
                    )
                seen.add(name)
                dst.append(name)
        return out

    def _scalar_obstacles(self) -> list[ConeTarget]:
        """Each obstacle's name, bounding sphere (centre, radius), and the function that
        casts a bundle of rays at it (:func:`_box_rays`, :func:`_cylinder_rays`,
        :func:`_sphere_rays`) with its shape parameters."""
        out: list[ConeTarget] = []
        for name, cx, cy, cz, c, s, hx, hy, hz, br in self._boxes:
            out.append((name, cx, cy, cz, br, _box_rays, (cx, cy, cz, c, s, hx, hy, hz)))
        for name, cx, cy, r, z0, z1 in self._cyls:
            half = (z1 - z0) / 2.0
            bound = math.hypot(r, half)
            out.append((name, cx, cy, z0 + half, bound, _cylinder_rays, (cx, cy, r, z0, z1)))
        for name, cx, cy, cz, r in self._sphs:
            out.append((name, cx, cy, cz, r, _sphere_rays, (cx, cy, cz, r)))
        return out

    def _check(self) -> None:
        src = self.source
        for i, (name, *_rest) in enumerate(self._boxes):
            b = self.spec.box[i]
            if self._outside_pool(b.center, self._boxes[i][-1]):
                raise ConfigError(
                    f"world {src}: box[{i}] {name!r}.center = {list(b.center)} lies outside "
                    "the pool"
                )
        for i, (name, cx, cy, r, z0, z1) in enumerate(self._cyls):
            if self._outside_pool((cx, cy, (z0 + z1) / 2), r + (z1 - z0) / 2):
                raise ConfigError(
                    f"world {src}: cylinder[{i}] {name!r}.center = {[cx, cy]} lies outside the pool"
                )
        for i, (name, cx, cy, cz, r) in enumerate(self._sphs):
            if self._outside_pool((cx, cy, cz), r):
                raise ConfigError(
                    f"world {src}: sphere[{i}] {name!r}.center = {[cx, cy, cz]} lies "
                    "outside the pool"
                )
        sx, sy, sz = self.spec.start.position
        lx, ly = self.to_pool(sx, sy)
        if not (abs(lx) < self._hl and abs(ly) < self._hw and -self.depth < sz <= 0.0):
            raise ConfigError(
                f"world {src}: start.position = {[sx, sy, sz]} is not inside the pool "
                f"(length {2 * self._hl}, width {2 * self._hw}, depth {self.depth})"
            )
        gap, what = self.clearance(sx, sy, sz, 0.0, include_pool=False)
        if gap <= 0.0:
            raise ConfigError(
                f"world {src}: start.position = {[sx, sy, sz]} is inside obstacle {what!r}"
            )

    def _outside_pool(self, c: Sequence[float], radius: float) -> bool:
        lx, ly = self.to_pool(c[0], c[1])
        return (
            abs(lx) - radius >= self._hl
            or abs(ly) - radius >= self._hw
            or c[2] - radius >= 0.0
            or c[2] + radius <= -self.depth
        )

    def _arrays(self) -> None:
        b = self._boxes
        self._bc = np.array([[x[1], x[2], x[3]] for x in b], dtype=float).reshape(-1, 3)
        self._bcs = np.array([[x[4], x[5]] for x in b], dtype=float).reshape(-1, 2)
        self._bh = np.array([[x[6], x[7], x[8]] for x in b], dtype=float).reshape(-1, 3)
        c = self._cyls
        self._cc = np.array([[x[1], x[2]] for x in c], dtype=float).reshape(-1, 2)
        self._cr = np.array([x[3] for x in c], dtype=float)
        self._cz = np.array([[x[4], x[5]] for x in c], dtype=float).reshape(-1, 2)
        s = self._sphs
        self._sc = np.array([[x[1], x[2], x[3]] for x in s], dtype=float).reshape(-1, 3)
        self._sr = np.array([x[4] for x in s], dtype=float)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: str = "") -> World:
        """Validate a parsed world file; errors name the key (and obstacle) and the value."""
        try:
            spec = WorldSpec.model_validate(raw)
        except ValidationError as exc:
            lines = []
            for err in exc.errors():
                where = _loc(err["loc"], raw)
                lines.append(f"{where}: {err['msg']} (got {err.get('input')!r})")
            raise ConfigError(f"world {source or '<dict>'}: " + "; ".join(lines)) from None
        return cls(spec, source)

    # --------------------------------------------------------------------- helpers
    @property
    def start(self) -> tuple[float, float, float, float]:
        """Start pose: x, y, z (m) and yaw (rad)."""
        s = self.spec.start
        return (*s.position, math.radians(s.yaw_deg))

    def to_pool(self, x: float, y: float) -> tuple[float, float]:
        """World x, y -> the pool's own horizontal coordinates (m)."""
        dx, dy = x - self._ox, y - self._oy
        return self._pc * dx + self._ps * dy, -self._ps * dx + self._pc * dy

    def to_dict(self) -> dict[str, Any]:
        """The world as the TOML structure it was (or would be) loaded from."""
        d = self.spec.model_dump(mode="json")
        for key in ("box", "cylinder", "sphere"):
            if not d[key]:
                del d[key]
        return d

    def to_toml(self) -> str:
        """The world in the world-file format (round-trips through :func:`load_world`)."""
        return tomli_w.dumps(self.to_dict())

    # ------------------------------------------------------------------- ray casts
    def raycast(
        self, ox: float, oy: float, oz: float, dx: float, dy: float, dz: float
    ) -> tuple[float, str]:
        """Distance (m) along the unit direction (dx, dy, dz) from (ox, oy, oz) to the first
        surface, and its name. The pool's walls, bottom and the surface (seen from below)
        bound every ray; a ray starting inside an obstacle (or out of the water) gives 0."""
        # Pool interior: the ray leaves the box through exactly one face.
        lx, ly = self.to_pool(ox, oy)
        ldx = self._pc * dx + self._ps * dy
        ldy = -self._ps * dx + self._pc * dy
        best, what = INF, ""
        for o, d, lo, hi, neg, pos in (
            (lx, ldx, -self._hl, self._hl, "wall -x", "wall +x"),
            (ly, ldy, -self._hw, self._hw, "wall -y", "wall +y"),
            (oz, dz, -self.depth, 0.0, "bottom", "surface"),
        ):
            if d > _EPS:
                t, n = (hi - o) / d, pos
            elif d < -_EPS:
                t, n = (lo - o) / d, neg
            else:
                continue
            if t < best:
                best, what = t, n
        best = max(best, 0.0)
        for name, cx, cy, cz, c, s, hx, hy, hz, _ in self._boxes:
            rx, ry, rz = ox - cx, oy - cy, oz - cz
            t = _slab3(
                c * rx + s * ry,
                -s * rx + c * ry,
                rz,
                c * dx + s * dy,
                -s * dx + c * dy,
                dz,
                hx,
                hy,
                hz,
            )
            if t < best:
                best, what = t, name
        for name, cx, cy, r, z0, z1 in self._cyls:
            t = _ray_cylinder(ox - cx, oy - cy, oz, dx, dy, dz, r, z0, z1)
            if t < best:
                best, what = t, name
        for name, cx, cy, cz, r in self._sphs:
            t = _ray_sphere(ox - cx, oy - cy, oz - cz, dx, dy, dz, r)
            if t < best:
                best, what = t, name
        return best, what

    def cone_cast(
        self,
        origin: Vec3,
        axis: Vec3,
        rays: Callable[[], Sequence[Vec3]],
        half_angle: float,
        max_range: float,
        max_incidence: float,
        obstacles: Sequence[ConeTarget] | None = None,
    ) -> tuple[float, str]:
        """Distance (m) from ``origin`` to the nearest surface inside a cone (a sonar's beam)
        of ``half_angle`` (rad) around the unit ``axis``, and its name; (inf, '') if nothing
        lies within ``max_range``.

        The pool's flat faces (walls, bottom, surface) are specular reflectors: a face
        returns an echo only from points seen at an incidence angle (ray to the face's
        normal) of at most ``max_incidence`` (rad), and its nearest such point in the cone
        is exact: with gamma the angle between the axis and the face's outward normal,
        t = d / cos(max(0, gamma - half_angle)) when gamma - half_angle <= max_incidence
        (d = perpendicular distance). An origin inside a wall or the bottom gives 0; one at
        or above the surface hears no echo from the surface. Obstacles scatter: they are
        sampled by the unit world-frame rays that ``rays()`` returns (the axis and rings
        inside the cone; called only when a bounding sphere falls in the cone).
        ``obstacles`` (a subset of :attr:`cone_targets`, in their order) restricts the
        obstacles tested; when it holds every obstacle whose bounding sphere meets the cone
        within ``max_range`` (SensorModel.beam_obstacles) the result is the same."""
        ox, oy, oz = origin
        ax, ay, az = axis
        if (half_angle, max_incidence) != self._cone_angles:
            self._cone_trig = (
                math.cos(half_angle),
                math.sin(half_angle),
                math.cos(max_incidence),
            )
            self._cone_angles = (half_angle, max_incidence)
        ca, sa, ci = self._cone_trig
        dx0, dy0 = ox - self._ox, oy - self._oy  # to_pool(ox, oy), inlined
        c, s = self._pc, self._ps
        lx, ly = c * dx0 + s * dy0, -s * dx0 + c * dy0
        # Distance to each face (+x, -x, +y, -y walls, bottom, surface) and the cos of the
        # angle between the axis and its outward normal (= -inward).
        d_px, d_mx, d_py, d_my = self._hl - lx, self._hl + lx, self._hw - ly, self._hw + ly
        d_b = self.depth + oz
        axp = c * ax + s * ay
        ayp = -s * ax + c * ay
        # an origin inside a wall or the bottom: 0, the first such face in that order
        if d_px <= 0.0 or d_mx <= 0.0 or d_py <= 0.0 or d_my <= 0.0 or d_b <= 0.0:
            for d, name in (
                (d_px, "wall +x"),
                (d_mx, "wall -x"),
                (d_py, "wall +y"),
                (d_my, "wall -y"),
                (d_b, "bottom"),
            ):
                if d <= 0.0:
                    return 0.0, name
        faces: tuple[tuple[float, float, str], ...]
        if sa < ci:
            # A face behind the cone's axis (cg <= 0) is seen at cos_off <= sin(half_angle),
            # also in floating point, below cos(max_incidence): it never echoes. Of each
            # opposite pair only the one the axis points toward is left (order kept).
            faces = (
                (d_px, axp, "wall +x") if axp > 0.0 else (d_mx, -axp, "wall -x"),
                (d_py, ayp, "wall +y") if ayp > 0.0 else (d_my, -ayp, "wall -y"),
                (d_b, -az, "bottom") if az < 0.0 else (-oz, az, "surface"),
            )
        else:
            faces = (
                (d_px, axp, "wall +x"),
                (d_mx, -axp, "wall -x"),
                (d_py, ayp, "wall +y"),
                (d_my, -ayp, "wall -y"),
                (d_b, -az, "bottom"),
                (-oz, az, "surface"),
            )
        best, what = INF, ""
        for d, cg, name in faces:
            if d <= 0.0:  # only the surface is left: at or above it, no echo from it
                continue
            if cg >= ca:
                t = d
            else:
                sin2 = 1.0 - cg * cg
                cos_off = cg * ca + math.sqrt(0.0 if sin2 < 0.0 else sin2) * sa
                if cos_off < ci or cos_off <= _EPS:
                    continue
                t = d / cos_off
            if t < best:
                best, what = t, name
        limit = max_range if max_range < best else best
        world_rays: Sequence[Vec3] | None = None
        for name, bx, by, bz, br, cast, shape in (
            self._obstacles if obstacles is None else obstacles
        ):
            vx, vy, vz = bx - ox, by - oy, bz - oz
            dist = math.sqrt(vx * vx + vy * vy + vz * vz)
            if dist - br >= limit:
                continue
            if dist > br:
                cos_b = (vx * ax + vy * ay + vz * az) / dist
                cos_b = -1.0 if cos_b < -1.0 else (1.0 if cos_b > 1.0 else cos_b)
                if math.acos(cos_b) > half_angle + math.asin(br / dist):
                    continue
            if world_rays is None:
                world_rays = rays()
            t = cast(ox, oy, oz, world_rays, *shape)
            if t < best:
                best, what = t, name
                limit = max_range if max_range < best else best
        if best >= max_range:
            return INF, ""
        return best, what

    def raycast_many(
        self, origins: NDArray[np.float64], dirs: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Distances (m) of many rays at once: ``origins``, ``dirs`` of shape (N, 3), dirs
        unit vectors. Same result as :meth:`raycast` for each row."""
        o = np.asarray(origins, dtype=float)
        d = np.asarray(dirs, dtype=float)
        ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        rx, ry = ox - self._ox, oy - self._oy
        lo = np.stack((self._pc * rx + self._ps * ry, -self._ps * rx + self._pc * ry, oz))
        ld = np.stack((self._pc * dx + self._ps * dy, -self._ps * dx + self._pc * dy, dz))
        hi = np.array([[self._hl], [self._hw], [0.0]])
        low = np.array([[-self._hl], [-self._hw], [-self.depth]])
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(ld > _EPS, hi, low)
            t = np.where(np.abs(ld) > _EPS, (bound - lo) / ld, INF)
        best = np.maximum(t.min(axis=0), 0.0)
        if len(self._boxes):
            c = self._bcs[:, 0:1]
            s = self._bcs[:, 1:2]
            px = ox[None, :] - self._bc[:, 0:1]
            py = oy[None, :] - self._bc[:, 1:2]
            pz = oz[None, :] - self._bc[:, 2:3]
            lox, loy = c * px + s * py, -s * px + c * py
            ldx, ldy = c * dx + s * dy, -s * dx + c * dy
            tb = _slab_np(
                (lox, loy, pz),
                (ldx, ldy, np.broadcast_to(dz, lox.shape)),
                (self._bh[:, 0:1], self._bh[:, 1:2], self._bh[:, 2:3]),
            )
            best = np.minimum(best, tb.min(axis=0))
        if len(self._cyls):
            px = ox[None, :] - self._cc[:, 0:1]
            py = oy[None, :] - self._cc[:, 1:2]
            r = self._cr[:, None]
            a = dx * dx + dy * dy
            b = px * dx + py * dy
            cc = px * px + py * py - r * r
            with np.errstate(divide="ignore", invalid="ignore"):
                disc = b * b - a * cc
                sq = np.sqrt(np.maximum(disc, 0.0))
                flat = a <= _EPS
                t0 = np.where(flat, np.where(cc <= 0, -INF, INF), (-b - sq) / a)
                t1 = np.where(flat, np.where(cc <= 0, INF, -INF), (-b + sq) / a)
                miss = ~flat & (disc < 0)
                t0 = np.where(miss, INF, t0)
                t1 = np.where(miss, -INF, t1)
                z0, z1 = self._cz[:, 0:1], self._cz[:, 1:2]
                zf = np.abs(dz) > _EPS
                zin = (oz >= z0) & (oz <= z1)
                ta, tb2 = (z0 - oz) / dz, (z1 - oz) / dz
                zlo = np.where(zf, np.minimum(ta, tb2), np.where(zin, -INF, INF))
                zhi = np.where(zf, np.maximum(ta, tb2), np.where(zin, INF, -INF))
            enter = np.maximum(t0, zlo)
            leave = np.minimum(t1, zhi)
            hit = leave >= np.maximum(enter, 0.0)
            tc = np.where(hit, np.maximum(enter, 0.0), INF)
            best = np.minimum(best, tc.min(axis=0))
        if len(self._sphs):
            px = ox[None, :] - self._sc[:, 0:1]
            py = oy[None, :] - self._sc[:, 1:2]
            pz = oz[None, :] - self._sc[:, 2:3]
            b = px * dx + py * dy + pz * dz
            cc = px * px + py * py + pz * pz - (self._sr * self._sr)[:, None]
            disc = b * b - cc
            sq = np.sqrt(np.maximum(disc, 0.0))
            near, far = -b - sq, -b + sq
            hit = (disc >= 0) & (far >= 0)
            ts = np.where(hit, np.maximum(near, 0.0), INF)
            best = np.minimum(best, ts.min(axis=0))
        return best

    # --------------------------------------------------------------- hull contacts
    def contacts(self, x: float, y: float, z: float, radius: float) -> list[Contact]:
        """Surfaces a sphere of ``radius`` centred at (x, y, z) penetrates (walls, bottom,
        obstacles; not the water surface), each with the unit normal pointing out of the
        surface into the water and the penetration depth (m). Empty when clear."""
        out: list[Contact] = []
        lx, ly = self.to_pool(x, y)
        c, s = self._pc, self._ps
        pen = lx + radius - self._hl
        if pen > 0.0:
            out.append(Contact("wall +x", -c, -s, 0.0, pen))
        pen = -lx + radius - self._hl
        if pen > 0.0:
            out.append(Contact("wall -x", c, s, 0.0, pen))
        pen = ly + radius - self._hw
        if pen > 0.0:
            out.append(Contact("wall +y", s, -c, 0.0, pen))
        pen = -ly + radius - self._hw
        if pen > 0.0:
            out.append(Contact("wall -y", -s, c, 0.0, pen))
        pen = -z + radius - self.depth
        if pen > 0.0:
            out.append(Contact("bottom", 0.0, 0.0, 1.0, pen))
        for name, cx, cy, cz, bc, bs, hx, hy, hz, br in self._boxes:
            rx, ry, rz = x - cx, y - cy, z - cz
            if rx * rx + ry * ry + rz * rz >= (br + radius) ** 2:
                continue
            px, py = bc * rx + bs * ry, -bs * rx + bc * ry
            qx = min(max(px, -hx), hx)
            qy = min(max(py, -hy), hy)
            qz = min(max(rz, -hz), hz)
            ex, ey, ez = px - qx, py - qy, rz - qz
            dist = math.sqrt(ex * ex + ey * ey + ez * ez)
            if dist > _EPS:
                if dist < radius:
                    ex, ey, ez = ex / dist, ey / dist, ez / dist
                    out.append(
                        Contact(name, bc * ex - bs * ey, bs * ex + bc * ey, ez, radius - dist)
                    )
                continue
            # Centre inside the box: leave through the nearest face.
            gaps = (
                (hx - px, 1.0, 0.0, 0.0),
                (hx + px, -1.0, 0.0, 0.0),
                (hy - py, 0.0, 1.0, 0.0),
                (hy + py, 0.0, -1.0, 0.0),
                (hz - rz, 0.0, 0.0, 1.0),
                (hz + rz, 0.0, 0.0, -1.0),
            )
            g, ex, ey, ez = min(gaps)
            out.append(Contact(name, bc * ex - bs * ey, bs * ex + bc * ey, ez, g + radius))
        for name, cx, cy, r, z0, z1 in self._cyls:
            rx, ry = x - cx, y - cy
            rho = math.sqrt(rx * rx + ry * ry)
            if rho >= r + radius or z >= z1 + radius or z <= z0 - radius:
                continue
            if rho > _EPS:
                ux, uy = rx / rho, ry / rho
            else:
                ux, uy = 1.0, 0.0
            qz = min(max(z, z0), z1)
            if rho > r or qz != z:
                # Outside: nearest point on the side or the rim/cap.
                qr = min(rho, r)
                er, ez = rho - qr, z - qz
                dist = math.sqrt(er * er + ez * ez)
                if dist < radius and dist > _EPS:
                    out.append(
                        Contact(name, ux * er / dist, uy * er / dist, ez / dist, radius - dist)
                    )
                continue
            gaps2 = ((r - rho, ux, uy, 0.0), (z1 - z, 0.0, 0.0, 1.0), (z - z0, 0.0, 0.0, -1.0))
            g, ex, ey, ez = min(gaps2)
            out.append(Contact(name, ex, ey, ez, g + radius))
        for name, cx, cy, cz, r in self._sphs:
            rx, ry, rz = x - cx, y - cy, z - cz
            d2 = rx * rx + ry * ry + rz * rz
            lim = r + radius
            if d2 >= lim * lim:
                continue
            dist = math.sqrt(d2)
            if dist > _EPS:
                out.append(Contact(name, rx / dist, ry / dist, rz / dist, lim - dist))
            else:
                out.append(Contact(name, 0.0, 0.0, 1.0, lim))
        return out

    def may_contact(self, x: float, y: float, z: float, radius: float) -> bool:
        """False when :meth:`contacts` of the same sphere is certainly empty (its own
        bounding tests, in the same arithmetic, without building anything): a cheap
        first test for the physics, which checks the hull every step."""
        dx, dy = x - self._ox, y - self._oy
        c, s = self._pc, self._ps
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        hl, hw = self._hl, self._hw
        if (
            lx + radius - hl > 0.0
            or -lx + radius - hl > 0.0
            or ly + radius - hw > 0.0
            or -ly + radius - hw > 0.0
            or -z + radius - self.depth > 0.0
        ):
            return True
        for cx, cy, cz, br in self._box_bounds:
            rx, ry, rz = x - cx, y - cy, z - cz
            if rx * rx + ry * ry + rz * rz < (br + radius) ** 2:
                return True
        for cx, cy, r, z0, z1 in self._cyl_bounds:
            rx, ry = x - cx, y - cy
            if not (
                math.sqrt(rx * rx + ry * ry) >= r + radius or z >= z1 + radius or z <= z0 - radius
            ):
                return True
        for cx, cy, cz, r in self._sph_bounds:
            rx, ry, rz = x - cx, y - cy, z - cz
            lim = r + radius
            if rx * rx + ry * ry + rz * rz < lim * lim:
                return True
        return False

    def clearance(
        self, x: float, y: float, z: float, radius: float, include_pool: bool = True
    ) -> tuple[float, str]:
        """Gap (m) between a sphere of ``radius`` at (x, y, z) and the nearest surface
        (walls, bottom, obstacles; not the water surface) and its name; negative = overlap.

        Signed distances: box |q|_+ + min(max(q), 0) with q = |p| - h in its own frame;
        vertical cylinder hypot(q_r+, q_z+) + min(max(q_r, q_z), 0); sphere |p| - r."""
        best, what = INF, ""
        if include_pool:
            dx, dy = x - self._ox, y - self._oy
            c, s = self._pc, self._ps
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            hl, hw = self._hl, self._hw
            for gap, n in (
                (hl - lx, "wall +x"),
                (hl + lx, "wall -x"),
                (hw - ly, "wall +y"),
                (hw + ly, "wall -y"),
                (self.depth + z, "bottom"),
            ):
                if gap < best:
                    best, what = gap, n
        for name, cx, cy, cz, c, s, hx, hy, hz, _ in self._boxes:
            rx, ry, rz = x - cx, y - cy, z - cz
            px, py = c * rx + s * ry, -s * rx + c * ry
            qx, qy, qz = abs(px) - hx, abs(py) - hy, abs(rz) - hz
            ox = 0.0 if qx < 0.0 else qx
            oy = 0.0 if qy < 0.0 else qy
            oz = 0.0 if qz < 0.0 else qz
            inner = qx
            if qy > inner:
                inner = qy
            if qz > inner:
                inner = qz
            sd = math.sqrt(ox**2 + oy**2 + oz**2) + (0.0 if inner > 0.0 else inner)
            if sd < best:
                best, what = sd, name
        for name, cx, cy, r, z_mid, z_half in self._cyl_shapes:
            qr = math.hypot(x - cx, y - cy) - r
            qz = abs(z - z_mid) - z_half
            inner = qz if qz > qr else qr
            sd = math.hypot(0.0 if qr < 0.0 else qr, 0.0 if qz < 0.0 else qz) + (
                0.0 if inner > 0.0 else inner
            )
            if sd < best:
                best, what = sd, name
        for name, cx, cy, cz, r in self._sphs:
            sd = math.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) - r
            if sd < best:
                best, what = sd, name
        return best - radius, what


# ------------------------------------------------------------------ ray primitives
def _slab3(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    hx: float,
    hy: float,
    hz: float,
) -> float:
    """Entry distance of a ray into the axis-aligned box [-h, h]^3 (0 inside, inf miss)."""
    near, far = -INF, INF
    for o, d, h in ((ox, dx, hx), (oy, dy, hy), (oz, dz, hz)):
        if abs(d) <= _EPS:
            if o < -h or o > h:
                return INF
            continue
        t1, t2 = (-h - o) / d, (h - o) / d
        if t1 > t2:
            t1, t2 = t2, t1
        near, far = max(near, t1), min(far, t2)
    if far < max(near, 0.0):
        return INF
    return max(near, 0.0)


def _slab_np(
    o: tuple[NDArray[np.float64], ...],
    d: tuple[NDArray[np.float64], ...],
    h: tuple[NDArray[np.float64], ...],
) -> NDArray[np.float64]:
    near = np.full(o[0].shape, -INF)
    far = np.full(o[0].shape, INF)
    with np.errstate(divide="ignore", invalid="ignore"):
        for oi, di, hi in zip(o, d, h, strict=True):
            flat = np.abs(di) <= _EPS
            inside = np.abs(oi) <= hi
            t1, t2 = (-hi - oi) / di, (hi - oi) / di
            # A ray parallel to a slab: always in it (-inf, inf) or never (inf, -inf).
            lo = np.where(flat, np.where(inside, -INF, INF), np.minimum(t1, t2))
            up = np.where(flat, np.where(inside, INF, -INF), np.maximum(t1, t2))
            near = np.maximum(near, lo)
            far = np.minimum(far, up)
    hit = far >= np.maximum(near, 0.0)
    return np.where(hit, np.maximum(near, 0.0), INF)


def _ray_cylinder(
    ox: float,
    oy: float,
    oz: float,
    dx: float,
    dy: float,
    dz: float,
    r: float,
    z0: float,
    z1: float,
) -> float:
    """Entry distance of a ray into the vertical cylinder x^2 + y^2 <= r^2, z0 <= z <= z1
    (origin relative to the axis); 0 inside, inf on a miss."""
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    if a <= _EPS:
        if c > 0.0:
            return INF
        t0, t1 = -INF, INF
    else:
        disc = b * b - a * c
        if disc < 0.0:
            return INF
        sq = math.sqrt(disc)
        t0, t1 = (-b - sq) / a, (-b + sq) / a
    if abs(dz) <= _EPS:
        if oz < z0 or oz > z1:
            return INF
    else:
        ta, tb = (z0 - oz) / dz, (z1 - oz) / dz
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
    if t1 < max(t0, 0.0):
        return INF
    return max(t0, 0.0)


def _ray_sphere(
    ox: float, oy: float, oz: float, dx: float, dy: float, dz: float, r: float
) -> float:
    """Entry distance of a ray (unit direction) into a sphere centred at the origin."""
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - r * r
    disc = b * b - c
    if disc < 0.0:
        return INF
    sq = math.sqrt(disc)
    if -b + sq < 0.0:
        return INF
    return max(-b - sq, 0.0)


# ------------------------------------------------ ray bundles (the sonar cone casts)
# The same arithmetic as _slab3, _ray_cylinder and _ray_sphere, operation for operation
# (so every distance is bit-identical), with what depends only on the shared origin
# computed once for all the rays of a cone; min/max spelt as comparisons.
def _box_rays(
    ox: float,
    oy: float,
    oz: float,
    rays: Sequence[Vec3],
    cx: float,
    cy: float,
    cz: float,
    c: float,
    s: float,
    hx: float,
    hy: float,
    hz: float,
) -> float:
    """Smallest entry distance (m) of the unit ``rays`` from (ox, oy, oz) into the box of
    half sizes (hx, hy, hz) centred at (cx, cy, cz), turned by yaw (cos c, sin s) about z:
    the slab method of :func:`_slab3` per ray; inf when every ray misses."""
    rx, ry = ox - cx, oy - cy
    px, py, pz = c * rx + s * ry, -s * rx + c * ry, oz - cz
    # the slab bounds -h - o and h - o of each axis, shared by every ray
    lo_x, hi_x, lo_y, hi_y, lo_z, hi_z = -hx - px, hx - px, -hy - py, hy - py, -hz - pz, hz - pz
    in_x = not (px < -hx or px > hx)
    in_y = not (py < -hy or py > hy)
    in_z = not (pz < -hz or pz > hz)
    best = INF
    for dx, dy, dz in rays:
        near, far = -INF, INF
        d = c * dx + s * dy
        if abs(d) <= _EPS:
            if not in_x:
                continue
        else:
            t1, t2 = lo_x / d, hi_x / d
            if t1 > t2:
                t1, t2 = t2, t1
            near, far = t1, t2  # max(-inf, t1), min(inf, t2)
        d = -s * dx + c * dy
        if abs(d) <= _EPS:
            if not in_y:
                continue
        else:
            t1, t2 = lo_y / d, hi_y / d
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > near:
                near = t1
            if t2 < far:
                far = t2
        if abs(dz) <= _EPS:
            if not in_z:
                continue
        else:
            t1, t2 = lo_z / dz, hi_z / dz
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > near:
                near = t1
            if t2 < far:
                far = t2
        if near < 0.0:
            near = 0.0
        if not far < near and near < best:
            best = near
    return best


def _cylinder_rays(
    ox: float,
    oy: float,
    oz: float,
    rays: Sequence[Vec3],
    cx: float,
    cy: float,
    r: float,
    z0: float,
    z1: float,
) -> float:
    """Smallest entry distance (m) of the unit ``rays`` from (ox, oy, oz) into the vertical
    cylinder of radius r about (cx, cy) between z0 and z1 (:func:`_ray_cylinder` per
    ray); inf when every ray misses."""
    px, py = ox - cx, oy - cy
    cc = px * px + py * py - r * r
    za, zb = z0 - oz, z1 - oz
    inside_z = not (oz < z0 or oz > z1)
    best = INF
    for dx, dy, dz in rays:
        a = dx * dx + dy * dy
        if a <= _EPS:
            if cc > 0.0:
                continue
            t0, t1 = -INF, INF
        else:
            b = px * dx + py * dy
            disc = b * b - a * cc
            if disc < 0.0:
                continue
            sq = math.sqrt(disc)
            t0, t1 = (-b - sq) / a, (-b + sq) / a
        if abs(dz) <= _EPS:
            if not inside_z:
                continue
        else:
            ta, tb = za / dz, zb / dz
            if ta > tb:
                ta, tb = tb, ta
            if ta > t0:
                t0 = ta
            if tb < t1:
                t1 = tb
        if t0 < 0.0:
            t0 = 0.0
        if not t1 < t0 and t0 < best:
            best = t0
    return best


def _sphere_rays(
    ox: float, oy: float, oz: float, rays: Sequence[Vec3], cx: float, cy: float, cz: float, r: float
) -> float:
    """Smallest entry distance (m) of the unit ``rays`` from (ox, oy, oz) into the sphere
    of radius r at (cx, cy, cz) (:func:`_ray_sphere` per ray); inf when every ray misses."""
    px, py, pz = ox - cx, oy - cy, oz - cz
    cc = px * px + py * py + pz * pz - r * r
    best = INF
    for dx, dy, dz in rays:
        b = px * dx + py * dy + pz * dz
        disc = b * b - cc
        if disc < 0.0:
            continue
        sq = math.sqrt(disc)
        if -b + sq < 0.0:
            continue
        t = -b - sq
        if t < 0.0:
            t = 0.0
        if t < best:
            best = t
    return best


# ------------------------------------------------------------------- load / save
def load_world(path: str | Path) -> World:
    """Read and validate a world file (TOML); a bad file raises ConfigError naming the key."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"world {p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"world {p}: not valid TOML ({exc})") from None
    return World.from_dict(raw, str(p))


def save_world(world: World, path: str | Path) -> None:
    """Write a world in the world-file format."""
    Path(path).write_text(world.to_toml(), encoding="utf-8")


# ------------------------------------------------------------------ random courses
def generate_course(
    seed: int,
    *,
    length: tuple[float, float] = (8.0, 20.0),
    width: tuple[float, float] = (4.0, 10.0),
    depth: tuple[float, float] = (1.0, 3.0),
    pillars: tuple[int, int] = (1, 5),
    boxes: tuple[int, int] = (0, 3),
    buoys: tuple[int, int] = (0, 3),
    start_clearance_m: float = 1.0,
    hull_radius_m: float = 0.15,
) -> World:
    """A seeded random course: a pool of random size (uniform in the given ranges, m) with
    pillars (full-height vertical cylinders), boxes (on the bottom or mid-water) and buoys
    (spheres at random depths). The robot starts at the -x end, mid-depth, heading +x;
    no obstacle comes within ``start_clearance_m`` of the start or overlaps another.
    The same seed always gives the same world."""
    rng = np.random.default_rng(seed)
    L = float(rng.uniform(*length))
    W = float(rng.uniform(*width))
    D = float(rng.uniform(*depth))
    sx = -L / 2 + max(1.0, 4 * hull_radius_m)
    sz = -D / 2
    start = (round(sx, 3), 0.0, round(sz, 3))
    placed: list[tuple[float, float, float, float]] = []  # x, y, z, radius (bounding)

    def free(x: float, y: float, z: float, r: float, vertical: bool) -> bool:
        dz_start = 0.0 if vertical else abs(z - start[2])
        if math.hypot(math.hypot(x - start[0], y - start[1]), dz_start) < r + start_clearance_m:
            return False
        if abs(x) + r > L / 2 - 2 * hull_radius_m or abs(y) + r > W / 2 - 2 * hull_radius_m:
            return False
        return all(math.hypot(x - px, y - py) >= r + pr + 0.1 for px, py, _pz, pr in placed)

    def spot(r: float, vertical: bool, z: float) -> tuple[float, float] | None:
        for _ in range(100):
            x = float(rng.uniform(-L / 2 + r, L / 2 - r))
            y = float(rng.uniform(-W / 2 + r, W / 2 - r))
            if free(x, y, z, r, vertical):
                placed.append((x, y, z, r))
                return x, y
        return None

    cyl: list[dict[str, Any]] = []
    for i in range(int(rng.integers(pillars[0], pillars[1] + 1))):
        r = float(rng.uniform(0.08, 0.4))
        xy = spot(r, True, 0.0)
        if xy is not None:
            cyl.append(
                {
                    "name": f"pillar{i}",
                    "center": [round(xy[0], 3), round(xy[1], 3)],
                    "radius": round(r, 3),
                    "z": [round(-D, 3), 0.0],
                }
            )
    box: list[dict[str, Any]] = []
    for i in range(int(rng.integers(boxes[0], boxes[1] + 1))):
        size = [
            float(rng.uniform(0.3, 1.5)),
            float(rng.uniform(0.3, 1.5)),
            float(rng.uniform(0.2, min(1.0, D))),
        ]
        on_bottom = bool(rng.random() < 0.5)
        cz = -D + size[2] / 2 if on_bottom else float(rng.uniform(-D + size[2] / 2, -size[2] / 2))
        xy = spot(math.hypot(size[0], size[1]) / 2, False, cz)
        if xy is not None:
            box.append(
                {
                    "name": f"box{i}",
                    "center": [round(xy[0], 3), round(xy[1], 3), round(cz, 3)],
                    "size": [round(v, 3) for v in size],
                    "yaw_deg": round(float(rng.uniform(-90, 90)), 1),
                }
            )
    sph: list[dict[str, Any]] = []
    for i in range(int(rng.integers(buoys[0], buoys[1] + 1))):
        r = float(rng.uniform(0.1, 0.3))
        cz = float(rng.uniform(-D + r, -r))
        xy = spot(r, False, cz)
        if xy is not None:
            sph.append(
                {
                    "name": f"buoy{i}",
                    "center": [round(xy[0], 3), round(xy[1], 3), round(cz, 3)],
                    "radius": round(r, 3),
                }
            )
    raw: dict[str, Any] = {
        "name": f"course-{seed}",
        "pool": {"length": round(L, 3), "width": round(W, 3), "depth": round(D, 3)},
        "start": {"position": list(start), "yaw_deg": 0.0},
        "box": box,
        "cylinder": cyl,
        "sphere": sph,
    }
    return World.from_dict(raw, f"course-{seed}")
