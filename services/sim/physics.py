"""Plant model of the vehicle (SPEC section 6): pure, plain floats, one call per time step.

Frames and units: world frame x, y horizontal, z up, origin at the water surface (depth =
-z); body frame FLU (x forward, y left, z up); attitude roll, pitch, yaw (Z-Y-X Euler
angles, rad; positive pitch turns the nose DOWN, positive yaw turns LEFT); body velocities
u (surge), v (sway), w (heave, up), body rates p, q, r (rad/s); motor shaft speeds (rad/s);
the ballast piston displacement H and the chamber's water level h (m).

Equations (every coefficient is a :class:`~services.sim.config.PlantConfig` key; values and
their derivation in docs/simulator.md):

- motors: first-order lag d(omega)/dt = (omega_cmd / (1 + c_d depth) - omega) / tau_m,
  integrated exactly; the shaft angle by the trapezoidal rule;
- propellers: n_D = G_D omega_D, thrust T = k_T n_D |n_D|; n_S = G_S omega_S, yaw moment
  N = -k_N n_S |n_S| (a negative steer speed turns left, SPEC section 5);
- ballast: piston H grows by -L omega_B / (2 pi) (negative speed takes water in), stalls at
  0 and H_max; water level A dh/dt = k (H - h), integrated exactly;
- buoyancy: F_up = (rho V(d) - m_dry - rho A h) g with V(d) = V_hull - V_air + V_air p_atm /
  (p_atm + rho g d): the trapped air compresses with depth (Boyle), so the vehicle needs
  water before it sinks and must expel more than it took in to rise again;
- translation (body frame, world-up force resolved into body axes, quadratic + linear drag):
  (m + X_a) du/dt = T + F_x - D_u u|u| - c_u u, likewise v (no force but buoyancy) and w;
  m = m_dry + rho A h;
- rotation: I_z dr/dt = N - D_r r|r| - c_r r; roll and pitch are damped pendulums,
  I dq/dt = -m g BG sin(theta) - c_q q + z_T T (likewise p without thrust);
- drag terms are integrated semi-implicitly (x' = (x + dt F/m) / (1 + dt (D|x| + c)/m)),
  stable for any step and with the exact analytic steady state D x|x| + c x = F;
- collisions: the hull is a chain of spheres along body x (radius r, centres within
  +-hull_half_length); a penetrated wall, bottom or obstacle pushes it out along the
  normal and removes the velocity into it (recorded in ``contact``); the surface caps
  the centre at z = 0 (``surfaced``, not a contact).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from services.sim.config import PlantConfig
from services.sim.world import World

Triple = tuple[float, float, float]

PROBE_M = 0.05
"""The collision test's free ball (Plant._hull_contacts) is re-probed once the hull centre
has moved this far (m) from the last probe, so a hull hovering near a surface costs one
clearance evaluation per 5 cm, not one per step."""
FREE_BALL_MARGIN_M = 1e-6
"""Margin (m) taken off the free ball's radius: far above the rounding of the distances."""


class State(NamedTuple):
    """The plant's state at time ``t`` (s); frames and units in the module docstring.

    An immutable named tuple (built once per physics step, so it must be cheap to make)."""

    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    u: float = 0.0
    v: float = 0.0
    w: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0
    speed: Triple = (0.0, 0.0, 0.0)
    """Shaft speeds of the thrust, steer, ballast motors (rad/s)."""
    angle: Triple = (0.0, 0.0, 0.0)
    """Accumulated shaft angles (rad), what the encoders count."""
    piston: float = 0.0
    """Piston displacement H, the commanded fill level (m)."""
    fill: float = 0.0
    """Water level h in the ballast chamber (m)."""
    accel: Triple = (0.0, 0.0, 0.0)
    """Body-frame linear acceleration over the last step, dv/dt + omega x v (m/s^2)."""
    contact: tuple[str, ...] = ()
    """Names of the surfaces the hull touched in the last step ('' = none)."""
    surfaced: bool = False
    """The hull is capped at the water surface."""

    @property
    def depth(self) -> float:
        """Depth of the hull centre below the surface (m, positive down)."""
        return -self.z


def rotation(roll: float, pitch: float, yaw: float) -> tuple[Triple, Triple, Triple]:
    """Rows of the body-to-world rotation R = Rz(yaw) Ry(pitch) Rx(roll) (FLU, z up)."""
    cf, sf = math.cos(roll), math.sin(roll)
    ct, st = math.cos(pitch), math.sin(pitch)
    cp, sp = math.cos(yaw), math.sin(yaw)
    return (
        (cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        (sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        (-st, ct * sf, ct * cf),
    )


class Plant:
    """The vehicle in a world: ``step(state, cmd, dt) -> state`` (pure; the plant holds
    only constants). Without a world nothing bounds the hull but the surface."""

    def __init__(self, cfg: PlantConfig, world: World | None = None, rho: float | None = None):
        self.cfg = cfg
        self.world = world
        self.rho = rho if rho is not None else (world.rho if world is not None else 997.0)
        c = cfg
        self._lead = c.ballast_lead_m / (2.0 * math.pi)
        self._fill_rate = c.ballast_fill_k_m2_s / c.ballast_area_m2
        self._water_per_m = self.rho * c.ballast_area_m2
        self._v_solid = c.hull_volume_m3 - c.air_volume_m3
        hl, rad = c.hull_half_length_m, c.hull_radius_m
        k = math.ceil(hl / (1.5 * rad)) if hl > 0.0 else 0
        offsets = tuple(hl * i / k for i in range(-k, k + 1)) if k else (0.0,)
        self.hull_offsets: tuple[float, ...] = offsets
        """Body-x offsets of the hull's spheres (m)."""
        self._bound = hl + rad
        # Products that step() would otherwise form every call, grouped exactly as the
        # equations evaluate them left to right (so the results are bit-identical).
        self._rho_g = self.rho * c.gravity_m_s2
        self._air_p_atm = c.air_volume_m3 * c.atmospheric_pressure_pa
        self._lead_half = self._lead * 0.5
        self._neg_steer_coeff = -c.steer_coeff_n_m_s2
        self._dt = math.nan
        self._dt_terms = (0.0, 0.0, 0.0, 0.0)
        # centre x, y, z, squared free radius, squared probe radius (see _hull_contacts)
        self._free_ball = (0.0, 0.0, 0.0, -1.0, -1.0)
        # The coefficients step() reads, as one tuple (a tuple unpack is several times
        # cheaper than as many attribute reads of a pydantic model); order as unpacked there.
        self._coeffs = (
            c.gravity_m_s2,
            c.motor_max_speed_rad_s,
            c.motor_depth_loss_per_m,
            c.ballast_stroke_m,
            c.thrust_gear_ratio,
            c.thrust_coeff_n_s2,
            c.steer_gear_ratio,
            c.dry_mass_kg,
            c.atmospheric_pressure_pa,
            c.added_mass_surge_kg,
            c.drag_surge_quad_kg_m,
            c.drag_surge_lin_kg_s,
            c.added_mass_sway_kg,
            c.drag_sway_quad_kg_m,
            c.drag_sway_lin_kg_s,
            c.added_mass_heave_kg,
            c.drag_heave_quad_kg_m,
            c.drag_heave_lin_kg_s,
            c.inertia_yaw_kg_m2,
            c.drag_yaw_quad_n_m_s2,
            c.drag_yaw_lin_n_m_s,
            c.metacentric_height_m,
            c.inertia_roll_kg_m2,
            c.inertia_pitch_kg_m2,
            c.thrust_pitch_arm_m,
        )

    def _step_terms(self, dt: float) -> tuple[float, float, float, float]:
        """The factors of ``step`` that depend on ``dt`` (s) only: the motor lag
        1 - exp(-dt / tau_m), the fill decay exp(-k dt / A) and the roll and pitch drag
        denominators 1 + dt c / I; cached for the last dt (a pure function of dt)."""
        if dt != self._dt:
            c = self.cfg
            self._dt_terms = (
                1.0 - math.exp(-dt / c.motor_time_constant_s),
                math.exp(-self._fill_rate * dt),
                1.0 + dt * c.drag_roll_lin_n_m_s / c.inertia_roll_kg_m2,
                1.0 + dt * c.drag_pitch_lin_n_m_s / c.inertia_pitch_kg_m2,
            )
            self._dt = dt
        return self._dt_terms

    def _hull_contacts(
        self, x: float, y: float, z: float, fx: float, fy: float, fz: float
    ) -> dict[str, tuple[float, float, float, float]]:
        """Deepest penetration of each surface by the hull's spheres (body x axis in the
        world = (fx, fy, fz)): name -> (normal x, y, z, depth)."""
        world = self.world
        assert world is not None
        bound = self._bound
        # A free ball, where the whole hull (within ``bound`` of its centre) cannot touch
        # anything: skip the tests while the centre stays inside it. It is a cache only
        # (what step returns never depends on it): re-probed with World.clearance once
        # the centre has moved PROBE_M from where it was last probed.
        bx, by, bz, free2, probe2 = self._free_ball
        ex, ey, ez = x - bx, y - by, z - bz
        e2 = ex * ex + ey * ey + ez * ez
        if e2 < free2:
            return {}
        if e2 >= probe2:
            gap, _ = world.clearance(x, y, z, bound)
            free = gap - FREE_BALL_MARGIN_M
            free2 = free * free if free > 0.0 else -1.0
            probe = free if free > PROBE_M else PROBE_M
            self._free_ball = (x, y, z, free2, probe * probe)
            if free > 0.0:
                return {}
        if not world.may_contact(x, y, z, bound) or not world.contacts(x, y, z, bound):
            return {}
        out: dict[str, tuple[float, float, float, float]] = {}
        rad = self.cfg.hull_radius_m
        for off in self.hull_offsets:
            for h in world.contacts(x + fx * off, y + fy * off, z + fz * off, rad):
                old = out.get(h.name)
                if old is None or h.depth > old[3]:
                    out[h.name] = (h.nx, h.ny, h.nz, h.depth)
        return out

    def hull_clearance(self, s: State) -> tuple[float, str]:
        """Gap (m) between the hull and the nearest wall, bottom or obstacle, and its name;
        negative = overlap; (inf, '') without a world."""
        if self.world is None:
            return math.inf, ""
        r0, r1, r2 = rotation(s.roll, s.pitch, s.yaw)
        best, what = math.inf, ""
        for off in self.hull_offsets:
            gap, name = self.world.clearance(
                s.x + r0[0] * off, s.y + r1[0] * off, s.z + r2[0] * off, self.cfg.hull_radius_m
            )
            if gap < best:
                best, what = gap, name
        return best, what

    # ------------------------------------------------------------------ statics
    def buoyancy(self, depth: float, fill: float) -> float:
        """Net upward force (N) at ``depth`` (m) with water level ``fill`` (m):
        (rho V(d) - m_dry - rho A h) g, V(d) = V_hull - V_air + V_air p_atm / p_abs."""
        c = self.cfg
        p_abs = c.atmospheric_pressure_pa + self.rho * c.gravity_m_s2 * max(depth, 0.0)
        vol = self._v_solid + c.air_volume_m3 * c.atmospheric_pressure_pa / p_abs
        return (self.rho * vol - c.dry_mass_kg - self._water_per_m * fill) * c.gravity_m_s2

    def neutral_fill(self, depth: float) -> float:
        """Water level h (m) that makes the vehicle neutrally buoyant at ``depth`` (m),
        clamped to the piston's stroke."""
        h = self.buoyancy(depth, 0.0) / (self._water_per_m * self.cfg.gravity_m_s2)
        return min(max(h, 0.0), self.cfg.ballast_stroke_m)

    def terminal_surge(self, thrust_speed: float) -> float:
        """Analytic steady surge speed (m/s) for a constant thrust shaft speed (rad/s):
        the root of D_u u|u| + c_u u = k_T n|n|, n = G_D omega."""
        c = self.cfg
        n = c.thrust_gear_ratio * thrust_speed
        t = abs(c.thrust_coeff_n_s2 * n * n)
        d, lin = c.drag_surge_quad_kg_m, c.drag_surge_lin_kg_s
        u = (-lin + math.sqrt(lin * lin + 4.0 * d * t)) / (2.0 * d)
        return math.copysign(u, n) if n != 0.0 else 0.0

    def terminal_yaw_rate(self, steer_speed: float) -> float:
        """Analytic steady yaw rate (rad/s) for a constant steer shaft speed (rad/s)."""
        c = self.cfg
        n = c.steer_gear_ratio * steer_speed
        m = abs(c.steer_coeff_n_m_s2 * n * n)
        d, lin = c.drag_yaw_quad_n_m_s2, c.drag_yaw_lin_n_m_s
        r = (-lin + math.sqrt(lin * lin + 4.0 * d * m)) / (2.0 * d)
        return -math.copysign(r, n) if n != 0.0 else 0.0

    def initial_state(self, neutral: bool = True) -> State:
        """The world's start pose at rest; with ``neutral`` the chamber holds the water that
        makes the vehicle neutrally buoyant there (else it starts empty)."""
        if self.world is not None:
            x, y, z, yaw = self.world.start
        else:
            x = y = z = yaw = 0.0
        h = self.neutral_fill(-z) if neutral else 0.0
        return State(x=x, y=y, z=z, yaw=yaw, piston=h, fill=h, surfaced=z >= 0.0)

    # --------------------------------------------------------------------- step
    def step(self, s: State, cmd: Triple, dt: float) -> State:
        """Advance the state by ``dt`` (s) under the motor speed commands ``cmd`` =
        (thrust, steer, ballast) in rad/s of each shaft. Equations: module docstring.

        Written for speed (it runs 200 times per simulated second): plain locals, no
        helper calls on the common path, min/max spelt as comparisons with the same
        results, the rotation R = Rz(yaw) Ry(pitch) Rx(roll) of :func:`rotation` inlined."""
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        (
            g,
            lim,
            depth_loss,
            stroke,
            thrust_gear,
            thrust_coeff,
            steer_gear,
            dry_mass,
            p_atm,
            added_u,
            drag_u_quad,
            drag_u_lin,
            added_v,
            drag_v_quad,
            drag_v_lin,
            added_w,
            drag_w_quad,
            drag_w_lin,
            iz,
            drag_r_quad,
            drag_r_lin,
            bg,
            ix,
            iy,
            thrust_arm,
        ) = self._coeffs
        a, fill_decay, den_p, den_q = self._dt_terms if dt == self._dt else self._step_terms(dt)
        depth = -s.z
        dpos = 0.0 if depth < 0.0 else depth  # max(depth, 0)
        # Motors: exact first-order lag toward the (depth-derated, clamped) command.
        nlim = -lim
        derate = 1.0 / (1.0 + depth_loss * dpos)
        w0d, w0s, w0b = s.speed
        cd, cs, cb = cmd
        cd = nlim if nlim > cd else cd
        cs = nlim if nlim > cs else cs
        cb = nlim if nlim > cb else cb
        wd = w0d + ((lim if lim < cd else cd) * derate - w0d) * a
        ws = w0s + ((lim if lim < cs else cs) * derate - w0s) * a
        wb = w0b + ((lim if lim < cb else cb) * derate - w0b) * a
        # Ballast piston: the screw moves H; at an end stop the motor stalls.
        piston = s.piston - self._lead_half * (w0b + wb) * dt
        if piston <= 0.0:
            piston, wb, w0b = 0.0, 0.0, 0.0
        elif piston >= stroke:
            piston, wb, w0b = stroke, 0.0, 0.0
        a0, a1, a2 = s.angle
        angle = (
            a0 + 0.5 * (w0d + wd) * dt,
            a1 + 0.5 * (w0s + ws) * dt,
            a2 + 0.5 * (w0b + wb) * dt,
        )
        fill = piston + (s.fill - piston) * fill_decay
        # Forces.
        nd = thrust_gear * wd
        thrust = thrust_coeff * nd * abs(nd)
        ns = steer_gear * ws
        yaw_moment = self._neg_steer_coeff * ns * abs(ns)
        water = self._water_per_m * fill
        mass = dry_mass + water
        # buoyancy(depth, fill), inlined
        vol = self._v_solid + self._air_p_atm / (p_atm + self._rho_g * dpos)
        f_up = (self.rho * vol - dry_mass - water) * g
        roll0, pitch0 = s.roll, s.pitch
        cf, sf = math.cos(roll0), math.sin(roll0)
        ct, st = math.cos(pitch0), math.sin(pitch0)
        # Translation, semi-implicit drag.
        u0, v0, w0 = s.u, s.v, s.w
        mu = mass + added_u
        u = (u0 + dt * (thrust + -st * f_up) / mu) / (
            1.0 + dt * (drag_u_quad * abs(u0) + drag_u_lin) / mu
        )
        mv = mass + added_v
        v = (v0 + dt * (sf * ct * f_up) / mv) / (
            1.0 + dt * (drag_v_quad * abs(v0) + drag_v_lin) / mv
        )
        mw = mass + added_w
        w = (w0 + dt * (cf * ct * f_up) / mw) / (
            1.0 + dt * (drag_w_quad * abs(w0) + drag_w_lin) / mw
        )
        # Rotation.
        r0_ = s.r
        r = (r0_ + dt * yaw_moment / iz) / (1.0 + dt * (drag_r_quad * abs(r0_) + drag_r_lin) / iz)
        restoring = mass * g * bg
        p = (s.p - dt * restoring * sf * ct / ix) / den_p
        q = (s.q + dt * (thrust_arm * thrust - restoring * st) / iy) / den_q
        # Euler-angle kinematics with the new rates.
        big_ct = abs(ct) > 1e-9
        tt = st / ct if big_ct else 0.0
        roll = roll0 + dt * (p + (q * sf + r * cf) * tt)
        pitch = pitch0 + dt * (q * cf - r * sf)
        yaw = s.yaw + dt * (q * sf + r * cf) / (ct if big_ct else 1e-9)
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
        # rotation(roll, pitch, yaw)
        cf, sf = math.cos(roll), math.sin(roll)
        ct, st = math.cos(pitch), math.sin(pitch)
        cp, sp = math.cos(yaw), math.sin(yaw)
        r00, r01, r02 = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
        r10, r11, r12 = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
        r20, r21, r22 = -st, ct * sf, ct * cf
        vx = r00 * u + r01 * v + r02 * w
        vy = r10 * u + r11 * v + r12 * w
        vz = r20 * u + r21 * v + r22 * w
        x = s.x + dt * vx
        y = s.y + dt * vy
        z = s.z + dt * vz
        # Collisions: push out, remove the velocity into each surface.
        names: tuple[str, ...] = ()
        clamped = False
        if self.world is not None:
            hits = self._hull_contacts(x, y, z, r00, r10, r20)
            if hits:
                names = tuple(hits)
                for nx, ny, nz, pen in hits.values():
                    x += nx * pen
                    y += ny * pen
                    z += nz * pen
                    vn = vx * nx + vy * ny + vz * nz
                    if vn < 0.0:
                        vx -= vn * nx
                        vy -= vn * ny
                        vz -= vn * nz
                clamped = True
        surfaced = False
        if z >= 0.0:
            z, surfaced = 0.0, True
            if vz > 0.0:
                vz, clamped = 0.0, True
        if clamped:
            u = r00 * vx + r10 * vy + r20 * vz
            v = r01 * vx + r11 * vy + r21 * vz
            w = r02 * vx + r12 * vy + r22 * vz
        # Body acceleration for the accelerometer: dv/dt + omega x v.
        return State(
            s.t + dt,
            x,
            y,
            z,
            roll,
            pitch,
            yaw,
            u,
            v,
            w,
            p,
            q,
            r,
            (wd, ws, wb),
            angle,
            piston,
            fill,
            (
                (u - u0) / dt + q * w - r * v,
                (v - v0) / dt + r * u - p * w,
                (w - w0) / dt + p * v - q * u,
            ),
            names,
            surfaced,
        )
