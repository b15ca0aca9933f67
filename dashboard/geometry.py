"""Geometry of the 3D view (pure numpy): attitudes, sonar cones, colours, the dead-reckoned path.

Frames: the world frame has x, y horizontal, z up, origin at the water surface (depth =
-z); the body frame is FLU (x forward, y left, z up). Attitude is (roll, pitch, yaw) in
radians, applied as R = Rz(yaw) Ry(pitch) Rx(roll) (body to world). Quaternions are
(w, x, y, z), viser's order.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.common.messages import SONARS

SONAR_AXES: dict[str, tuple[float, float, float]] = {
    "F": (1.0, 0.0, 0.0),
    "B": (-1.0, 0.0, 0.0),
    "L": (0.0, 1.0, 0.0),
    "R": (0.0, -1.0, 0.0),
    "D": (0.0, 0.0, -1.0),
    "U": (0.0, 0.0, 1.0),
}
"""Unit axis u_k of each sonar in the body frame (SPEC section 2)."""

CALM = (60, 200, 120)
"""Cone colour of a far obstacle (RGB)."""
ALARM = (235, 40, 40)
"""Cone colour of an obstacle at the minimum range (RGB)."""
NO_ECHO = (150, 150, 160)
"""Cone colour when the sonar has no echo (drawn dimmed at full range)."""

Wxyz = tuple[float, float, float, float]


def rpy_to_wxyz(roll: float, pitch: float, yaw: float) -> Wxyz:
    """Unit quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll); angles in rad."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def wxyz_to_matrix(q: Wxyz) -> npt.NDArray[np.float64]:
    """3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def x_to_axis(u: tuple[float, float, float]) -> Wxyz:
    """Quaternion (w, x, y, z) that turns the +x axis onto the unit vector ``u``.

    Shortest arc: a turn by theta = atan2(|x cross u|, x.u) about x cross u, written with
    the half angle (q = (cos theta/2, sin theta/2 * axis)), which stays exact next to
    u = -x, where the textbook normalise(1 + x.u, x cross u) cancels to nothing; for u = -x
    itself a half turn about +z.
    """
    ux, uy, uz = u
    s = math.hypot(uy, uz)  # |(1,0,0) x u| = |(0, -uz, uy)|
    if s == 0.0:
        return (1.0, 0.0, 0.0, 0.0) if ux > 0.0 else (0.0, 0.0, 0.0, 1.0)
    half = 0.5 * math.atan2(s, ux)
    k = math.sin(half) / s
    return (math.cos(half), 0.0, -uz * k, uy * k)


def cone_mesh(
    half_angle_rad: float, segments: int = 24
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A closed cone of length 1 m along +x, apex at the origin, base radius tan(half-angle).

    Scaled uniformly by a range s (m), it covers the sonar's beam out to s. Returns
    vertices (segments + 2, 3) and triangular faces (2 * segments, 3).
    """
    if segments < 3:
        raise ValueError(f"a cone needs at least 3 segments, got {segments}")
    r = math.tan(half_angle_rad)
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    rim = np.stack([np.ones(segments), r * np.cos(ang), r * np.sin(ang)], axis=1)
    verts = np.vstack([[0.0, 0.0, 0.0], rim, [1.0, 0.0, 0.0]]).astype(np.float32)
    i = np.arange(segments)
    j = (i + 1) % segments
    apex, centre = 0, segments + 1
    sides = np.stack([np.full(segments, apex), 1 + i, 1 + j], axis=1)
    base = np.stack([np.full(segments, centre), 1 + j, 1 + i], axis=1)
    return verts, np.vstack([sides, base]).astype(np.uint32)


def range_colour(
    range_m: float | None, min_range_m: float, max_range_m: float
) -> tuple[int, int, int]:
    """Cone colour: ALARM at the minimum range blending linearly to CALM at the maximum.

    t = clip((s - s_min) / (s_max - s_min), 0, 1); colour = ALARM + t (CALM - ALARM);
    None (no echo) gives NO_ECHO.
    """
    if range_m is None or not math.isfinite(range_m):
        return NO_ECHO
    span = max(max_range_m - min_range_m, 1e-9)
    t = min(max((range_m - min_range_m) / span, 0.0), 1.0)
    return (
        round(ALARM[0] + t * (CALM[0] - ALARM[0])),
        round(ALARM[1] + t * (CALM[1] - ALARM[1])),
        round(ALARM[2] + t * (CALM[2] - ALARM[2])),
    )


def body_to_world(
    points_body: npt.ArrayLike, position: npt.ArrayLike, q: Wxyz
) -> npt.NDArray[np.float64]:
    """World coordinates p_w = R(q) p_b + position of body-frame points (N, 3), in m."""
    pts = np.asarray(points_body, dtype=np.float64).reshape(-1, 3)
    return pts @ wxyz_to_matrix(q).T + np.asarray(position, dtype=np.float64)


def dead_reckon(
    position: tuple[float, float, float],
    yaw_rad: float,
    surge_m_s: float,
    depth_m: float,
    dt_s: float,
) -> tuple[float, float, float]:
    """Next world position without ground truth: x, y advance by surge along the heading.

    x' = x + v cos(yaw) dt, y' = y + v sin(yaw) dt, z' = -depth. Drifts without bound (no
    position sensor on the robot): the view says it is an estimate. dt in s, v in m/s.
    """
    x, y, _ = position
    return (
        x + surge_m_s * math.cos(yaw_rad) * dt_s,
        y + surge_m_s * math.sin(yaw_rad) * dt_s,
        -depth_m,
    )


__all__ = [
    "ALARM",
    "CALM",
    "NO_ECHO",
    "SONARS",
    "SONAR_AXES",
    "body_to_world",
    "cone_mesh",
    "cylinder_mesh",
    "dead_reckon",
    "range_colour",
    "rpy_to_wxyz",
    "wxyz_to_matrix",
    "x_to_axis",
]


def cylinder_mesh(
    radius_m: float, z0_m: float, z1_m: float, segments: int = 24
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    """A closed vertical cylinder of ``radius_m`` about the z axis from z0 to z1 (m).

    Returns vertices (2 * segments + 2, 3) and triangular faces (4 * segments, 3).
    """
    if segments < 3:
        raise ValueError(f"a cylinder needs at least 3 segments, got {segments}")
    ang = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    cx, cy = radius_m * np.cos(ang), radius_m * np.sin(ang)
    low = np.stack([cx, cy, np.full(segments, z0_m)], axis=1)
    high = np.stack([cx, cy, np.full(segments, z1_m)], axis=1)
    verts = np.vstack([low, high, [[0.0, 0.0, z0_m], [0.0, 0.0, z1_m]]]).astype(np.float32)
    i = np.arange(segments)
    j = (i + 1) % segments
    n = segments
    side_a = np.stack([i, j, n + i], axis=1)
    side_b = np.stack([j, n + j, n + i], axis=1)
    bottom = np.stack([np.full(n, 2 * n), j, i], axis=1)
    top = np.stack([np.full(n, 2 * n + 1), n + i, n + j], axis=1)
    return verts, np.vstack([side_a, side_b, bottom, top]).astype(np.uint32)
