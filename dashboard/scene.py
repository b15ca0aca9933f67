"""The 3D view: a viser server drawing the robot, its sonar cones, the path and the world.

viser runs its own thread and event loop; this module only assigns node properties from
the app's loop (``update`` once per refresh), which viser turns into messages for its
clients. Nodes are updated only when their value changed, so an idle robot costs nothing.

World frame: x, y horizontal, z up, origin at the water surface (viser's default +z up).
The robot node ``/robot`` carries the body frame (FLU); cones and current obstacle points
are its children, in body coordinates.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import viser

from dashboard.geometry import (
    SONAR_AXES,
    cone_mesh,
    cylinder_mesh,
    range_colour,
    rpy_to_wxyz,
    x_to_axis,
)
from dashboard.telemetry import Telemetry
from services.common.messages import SONARS, EstimatedState, SimTruth

log = logging.getLogger(__name__)

HULL_M = (0.5, 0.16, 0.16)
"""Drawn hull box, m (length, width, height)."""
CONE_OPACITY = 0.45
NO_ECHO_OPACITY = 0.08


class ViserPortError(RuntimeError):
    """viser could not bind the configured port (it would silently have moved)."""


def open_viser(host: str, port: int) -> viser.ViserServer:
    """Start viser on exactly ``host:port``; raise :class:`ViserPortError` if it moved."""
    server = viser.ViserServer(host=host, port=port, verbose=False)
    got = server.get_port()
    if got != port:
        server.stop()
        raise ViserPortError(
            f"dashboard.viser_port {port} is busy (viser would have moved to {got}); "
            "free the port or set AUV_DASHBOARD__VISER_PORT"
        )
    return server


class Scene3D:
    """The dashboard's scene graph on one viser server."""

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        sonar_mount_m: Mapping[str, float],
        min_range_m: float,
        max_range_m: float,
        half_angle_rad: float,
        world_loader: Callable[[str], Any] | None = None,
    ) -> None:
        self.server = server
        self.min_range_m = min_range_m
        self.max_range_m = max_range_m
        self._last: dict[str, Any] = {}
        self._ticks = 0
        scene = server.scene
        server.gui.configure_theme(
            control_layout="floating",
            control_width="small",
            dark_mode=True,
            show_share_button=False,
        )
        server.initial_camera.position = (-3.0, -3.0, 2.0)
        server.initial_camera.look_at = (0.0, 0.0, -0.5)
        # Water surface at z = 0, seen from above and below.
        scene.add_box(
            "/world/surface",
            color=(70, 140, 220),
            dimensions=(30.0, 30.0, 0.002),
            opacity=0.18,
            side="double",
            cast_shadow=False,
            receive_shadow=False,
        )
        scene.add_grid(
            "/world/grid",
            width=30.0,
            height=30.0,
            cell_size=1.0,
            section_size=5.0,
            position=(0.0, 0.0, 0.0),
        )
        self.robot = scene.add_frame("/robot", show_axes=True, axes_length=0.3, axes_radius=0.01)
        scene.add_box("/robot/hull", color=(250, 200, 40), dimensions=HULL_M)
        verts, faces = cone_mesh(half_angle_rad)
        self.cones = {}
        for k in SONARS:
            u = SONAR_AXES[k]
            mount = float(sonar_mount_m.get(k, 0.0))
            self.cones[k] = scene.add_mesh_simple(
                f"/robot/sonar/{k}",
                verts,
                faces,
                color=range_colour(None, 0, 1),
                opacity=NO_ECHO_OPACITY,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
                scale=max_range_m,
                wxyz=x_to_axis(u),
                position=(mount * u[0], mount * u[1], mount * u[2]),
            )
        self.points_body = scene.add_point_cloud(
            "/robot/obstacles",
            np.zeros((1, 3), np.float32),
            colors=(235, 40, 40),
            point_size=0.06,
            visible=False,
        )
        self.points_world = scene.add_point_cloud(
            "/world/obstacle_history",
            np.zeros((1, 3), np.float32),
            colors=(240, 120, 60),
            point_size=0.03,
            visible=False,
        )
        self.trail = scene.add_line_segments(
            "/world/trail",
            np.zeros((1, 2, 3), np.float32),
            colors=(255, 255, 255),
            thickness=0.02,
            visible=False,
        )
        self.world_drawn: str | None = None
        self._world_loader = world_loader

    def draw_world(self, spec: Any) -> None:
        """Draw the pool and obstacles of a simulation world (``services.sim.world.WorldSpec``).

        The pool is a wireframe box ``length`` x ``width`` x ``depth`` centred at
        ``origin`` and turned by ``yaw_deg``; boxes, pillars (vertical cylinders) and
        spheres are drawn solid. World frame, m.
        """
        scene = self.server.scene
        pool = spec.pool
        scene.add_box(
            "/world/pool",
            color=(120, 170, 200),
            dimensions=(pool.length, pool.width, pool.depth),
            position=(pool.origin[0], pool.origin[1], -pool.depth / 2),
            wxyz=rpy_to_wxyz(0.0, 0.0, math.radians(pool.yaw_deg)),
            wireframe=True,
        )
        scene.add_box(
            "/world/bottom",
            color=(90, 110, 130),
            dimensions=(pool.length, pool.width, 0.01),
            position=(pool.origin[0], pool.origin[1], -pool.depth - 0.005),
            wxyz=rpy_to_wxyz(0.0, 0.0, math.radians(pool.yaw_deg)),
            opacity=0.5,
        )
        colour = (170, 120, 90)
        for i, b in enumerate(spec.box):
            scene.add_box(
                f"/world/obstacles/box{i}",
                color=colour,
                dimensions=tuple(b.size),
                position=tuple(b.center),
                wxyz=rpy_to_wxyz(0.0, 0.0, math.radians(b.yaw_deg)),
            )
        for i, c in enumerate(spec.cylinder):
            verts, faces = cylinder_mesh(c.radius, c.z[0], c.z[1])
            scene.add_mesh_simple(
                f"/world/obstacles/cyl{i}",
                verts,
                faces,
                color=colour,
                position=(c.center[0], c.center[1], 0.0),
            )
        for i, sp in enumerate(spec.sphere):
            scene.add_icosphere(
                f"/world/obstacles/sph{i}",
                radius=sp.radius,
                color=colour,
                position=tuple(sp.center),
            )
        self._frame_camera(pool.origin[0], pool.origin[1], pool.length, pool.width, pool.depth)
        self.world_drawn = str(spec.name)

    def _frame_camera(
        self, cx: float, cy: float, length: float, width: float, depth: float
    ) -> None:
        """Look at the whole pool from above one corner (new clients and connected ones)."""
        look = (cx, cy, -depth / 2)
        eye = (cx - 0.55 * length, cy - 0.9 * width, 0.45 * length)
        self.server.initial_camera.position = eye
        self.server.initial_camera.look_at = look
        for client in self.server.get_clients().values():
            client.camera.position = eye
            client.camera.look_at = look

    def _set(self, key: str, value: Any, assign: Any) -> None:
        if self._last.get(key) != value:
            self._last[key] = value
            assign(value)

    def update(self, tel: Telemetry, now_ns: int) -> None:
        """Move the robot, resize and recolour the cones, refresh trail and points."""
        self._ticks += 1
        pose = tel.pose(now_ns)
        state = tel.fresh("state", now_ns)
        with self.server.atomic():
            if pose is not None:
                pos = tuple(round(v, 4) for v in pose.position)
                q = tuple(round(v, 5) for v in rpy_to_wxyz(*pose.rpy))
                self._set("robot.position", pos, lambda v: setattr(self.robot, "position", v))
                self._set("robot.wxyz", q, lambda v: setattr(self.robot, "wxyz", v))
            ranges: list[float | None] = [None] * 6
            if isinstance(state, EstimatedState) and len(state.ranges_m) == 6:
                ranges = list(state.ranges_m)
            for k, s in zip(SONARS, ranges, strict=True):
                self._update_cone(k, s)
            if isinstance(state, EstimatedState) and state.obstacles_body_m:
                pts = np.asarray(state.obstacles_body_m, np.float32).reshape(-1, 3)
                self._set("pts.body", pts.tobytes(), lambda _: self._show_points(pts))
            elif self._last.get("pts.body") is not None:
                self._last["pts.body"] = None
                self.points_body.visible = False
            truth = tel.latest.get("truth")
            if isinstance(truth, SimTruth) and self.world_drawn is None:
                self._load_world(truth.world)
            if self._ticks % 5 == 0:  # the long arrays at a quarter of the refresh rate
                self._update_trail(tel)
                if tel.obstacles_world:
                    wp = np.asarray(tel.obstacles_world, np.float32)
                    self._set(
                        "pts.world",
                        len(tel.obstacles_world) + float(wp[-1].sum()),
                        lambda _: self._show_world_points(wp),
                    )

    def _load_world(self, name: str) -> None:
        """In simulation (ground truth seen): draw the world the simulator runs, once."""
        self.world_drawn = name or "world"
        if self._world_loader is None:
            return
        spec = self._world_loader(name)
        if spec is not None:
            self.draw_world(spec)

    def _update_cone(self, k: str, s: float | None) -> None:
        cone = self.cones[k]
        echo = s is not None and math.isfinite(s) and s > 0
        length = float(s) if echo and s is not None else self.max_range_m
        colour = range_colour(s if echo else None, self.min_range_m, self.max_range_m)
        self._set(f"{k}.scale", round(length, 3), lambda v: setattr(cone, "scale", v))
        self._set(f"{k}.color", colour, lambda v: setattr(cone, "color", v))
        opacity = CONE_OPACITY if echo else NO_ECHO_OPACITY
        self._set(f"{k}.opacity", opacity, lambda v: setattr(cone, "opacity", v))

    def _show_points(self, pts: np.ndarray) -> None:
        self.points_body.points = pts
        self.points_body.visible = True

    def _show_world_points(self, pts: np.ndarray) -> None:
        self.points_world.points = pts
        self.points_world.visible = True

    def _update_trail(self, tel: Telemetry) -> None:
        if len(tel.trail) < 2:
            return
        p = np.asarray(tel.trail, np.float32)
        key = (len(p), tuple(p[-1]))
        if self._last.get("trail") == key:
            return
        self._last["trail"] = key
        self.trail.points = np.stack([p[:-1], p[1:]], axis=1)
        self.trail.visible = True
