"""The mission layer around the chain: nominal task, mode, return to mission and escape.

SPEC section 4 leaves three gaps in the source's chain that this pure core closes
(docs/planner.md): the rate (the chain is stepped with the cycle's dt), the return to the
mission (the chain's beta blends the nominal task into q) and the escape (the chain never
enters a turn from an obstacle ahead).

Escape. While the way of the nominal task stays blocked, the task blended into q (the
*effective* nominal) becomes a turn toward the freer side:

* nominal F (B): the front (back) range under ``escape_front_m`` for ``escape_hold_s``
  starts an escape toward L or R, whichever side range is larger (no echo counts as free,
  i.e. ``max_range``). The side is kept for the whole escape and the next escape starts
  on the same side unless the other is freer by more than ``escape_side_margin_m`` (side
  hysteresis); it changes mid-escape only when the chosen side itself becomes blocked.
  The mission's nominal task returns once the way has been clear (range at or beyond
  ``escape_front_m + escape_clear_m``) for ``escape_release_s``.
* nominal D (U): the down (up) range under ``escape_vertical_m`` starts the same escape
  toward the freer horizontal side.
* any other nominal (S, F, B, L, R): a bottom or surface closer than ``escape_vertical_m``
  makes the effective nominal U (bottom close) or D (surface close), when the other
  vertical side is freer by more than the side margin; the horizontal escape has priority.

Return to mission and blend weights (per time constant T, see services.planner.hmc):
"mission" phase, the chain's small ``beta`` (0.05) always pulls q toward the nominal task;
"escape" phase, ``escape_beta`` (0.5) pulls toward the escape's task, since with the small
beta the chain's absorbing "backward" state would outweigh the turn for ~10 s; "return"
phase, after an escape, a change of nominal task or a switch to "auto", ``return_beta``
(0.5) pulls toward the mission's task until its probability reaches ``return_until_q``
(0.5), so a turn stops about a second after the way cleared instead of spinning on for
~13 s (a higher ``return_until_q`` also drains the turn from the second place).

Modes: "auto" is all of the above; "manual" steps the chain toward the mission's nominal
task for display but never escapes (an operator drives); "hold" reports q = stop without
stepping the chain, which continues from its previous state when the mode changes back.

Time passes in as ``t_s`` (s, any monotonic clock, e.g. the sensor time); nothing here
reads a clock or does I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from services.common.messages import SONARS, STATES
from services.planner.config import PlannerConfig
from services.planner.depth import DepthHold
from services.planner.hmc import MarkovPredictor, Ranges

__all__ = ["MODES", "Mission", "MissionOutput"]

MODES = ("auto", "manual", "hold")
"""Run-time modes of the planner."""

_STOP = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


class MissionOutput(NamedTuple):
    """One planner cycle's prediction (maps onto services.common.messages.Prediction).

    A NamedTuple: building one costs ~0.2 us against ~1.2 us for a frozen dataclass.
    """

    q: np.ndarray
    """Probabilities of S, F, B, L, R, D, U (shape (7,), sums to 1)."""
    most: str
    """Most likely state letter."""
    second: str
    """Second most likely state letter (ties by STATES order)."""
    nominal: str
    """The effective nominal task (the escape's task while escaping)."""
    mode: str
    escape: str
    """Why the nominal task was overridden: '' (it was not), 'front_blocked',
    'back_blocked', 'down_blocked', 'up_blocked', 'bottom_close', 'surface_close' or
    'hold'."""
    phase: str = "mission"
    """"mission" (the chain's beta), "escape" (escape_beta toward the escape's task) or
    "return" (return_beta toward the mission's task until it is most likely again)."""


class _Latch:
    """Hold/release hysteresis in time: on after ``hold`` s blocked, off after ``release`` s
    clear. Pure: time is an argument."""

    __slots__ = ("active", "hold", "release", "since")

    def __init__(self, hold: float, release: float) -> None:
        self.hold = hold
        self.release = release
        self.active = False
        self.since: float | None = None

    def update(self, blocked: bool, clear: bool, t: float) -> bool:
        if not self.active:
            if not blocked:
                self.since = None
            else:
                if self.since is None:
                    self.since = t
                if t - self.since >= self.hold:
                    self.active, self.since = True, None
        else:
            if not clear:
                self.since = None
            else:
                if self.since is None:
                    self.since = t
                if t - self.since >= self.release:
                    self.active, self.since = False, None
        return self.active

    def reset(self) -> None:
        self.active, self.since = False, None


# The sonar in the way of each task that has one, and the escape reason it gives.
_WAY = {"F": ("F", "front_blocked"), "B": ("B", "back_blocked")}
_WAY_VERTICAL = {"D": ("D", "down_blocked"), "U": ("U", "up_blocked")}
_VERTICAL = ("D", "U")
_VERTICAL_ESCAPES = ("bottom_close", "surface_close", "down_blocked", "up_blocked")


class Mission:
    """Planner core: owns the :class:`MarkovPredictor`, the mission and the escape logic.

    ``update(ranges, t_s)`` runs one cycle: ranges in m by sonar letter (or six in the
    order F, B, L, R, D, U; missing, None, out of [min_range, max_range) = no echo), t_s the
    cycle's time in s. With ``chain.rate_independent`` the chain steps with
    dt = t_s - (previous t_s), the first cycle with 1 / rate_hz; otherwise one source step
    per call.
    """

    def __init__(
        self, config: PlannerConfig | None = None, predictor: MarkovPredictor | None = None
    ) -> None:
        cfg = PlannerConfig() if config is None else config
        self.config = cfg
        m = cfg.mission
        self.predictor = (
            MarkovPredictor.from_config(cfg.chain, m.nominal) if predictor is None else predictor
        )
        self._chain_beta = self.predictor.beta
        # plain attributes: a pydantic attribute lookup per cycle costs ~0.1 us each
        self._escape_on = m.escape
        self._escape_beta = m.escape_beta
        self._return_beta = m.return_beta
        self._return_until = m.return_until_q
        self._front_m = m.escape_front_m
        self._vertical_m = m.escape_vertical_m
        self._clear_m = m.escape_clear_m
        self._margin_m = m.escape_side_margin_m
        self._side_blocked_m = (
            m.escape_front_m if m.escape_side_blocked_m is None else m.escape_side_blocked_m
        )
        self._vertical_on = m.escape_vertical
        self._back_m = m.escape_back_m
        self._stuck_s = m.escape_stuck_s
        self._stuck_m = m.escape_front_stuck_m
        self._latched_since: float | None = None
        self._stuck_until = -math.inf
        self._backing = False
        self._hold_s = m.echo_hold_s
        # last echo of each sonar: (range m, time s); used only with echo_hold_s > 0
        self._echo: dict[str, tuple[float, float]] = {}
        self._rate_independent = cfg.chain.rate_independent
        self._dt0 = 1.0 / cfg.rate_hz
        self._max_range = self.predictor.max_range
        self._min_range = self.predictor.min_range
        self._nominal: str = m.nominal
        self._mode: str = m.mode
        self._last_t: float | None = None
        self._way = _Latch(m.escape_hold_s, m.escape_release_s)
        self._vert = _Latch(m.escape_hold_s, m.escape_release_s)
        self._side = "L"
        self._vert_task = "U"
        self._phase = "mission"
        self.predictor.nominal = m.nominal
        self.depth_hold = DepthHold(cfg.depth_hold)
        self._last_out: MissionOutput | None = None

    @classmethod
    def from_config(cls, cfg: PlannerConfig) -> Mission:
        """Build the planner core from the planner's settings."""
        return cls(cfg)

    # -- run-time settings ----------------------------------------------------------------

    @property
    def nominal(self) -> str:
        """The mission's nominal task (what the operator set)."""
        return self._nominal

    @property
    def mode(self) -> str:
        """The run-time mode: "auto", "manual" or "hold"."""
        return self._mode

    def set_nominal(self, task: str) -> None:
        """Set the mission's nominal task (one of STATES); ends any escape in progress."""
        if task not in STATES:
            raise ValueError(f"nominal task {task!r} is not one of {STATES}")
        if task != self._nominal:
            self._nominal = task
            self._way.reset()
            self._vert.reset()
            self._phase = "return"

    def set_mode(self, mode: str) -> None:
        """Set the run-time mode ("auto", "manual" or "hold")."""
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not one of {MODES}")
        if mode != self._mode:
            self._mode = mode
            self._way.reset()
            self._vert.reset()
            self._phase = "return" if mode == "auto" else "mission"

    # -- one cycle ------------------------------------------------------------------------

    def _range(self, ranges: Mapping[str, float | None], k: str) -> float:
        """Range of sonar k (m), no echo counted as free, i.e. max_range."""
        s = ranges.get(k)
        hi = self._max_range
        # NaN fails the comparison, so it is free like None and out-of-range readings
        return float(s) if s is not None and self._min_range <= s < hi else hi

    def _pick_side(self, ranges: Mapping[str, float | None], prefer: str) -> str:
        other = "R" if prefer == "L" else "L"
        if self._range(ranges, other) > self._range(ranges, prefer) + self._margin_m:
            return other
        return prefer

    def _escape(self, ranges: Mapping[str, float | None], t: float) -> tuple[str, str]:
        """(effective nominal, reason) after the escape rules; reason '' = no escape."""
        nominal = self._nominal
        way = _WAY.get(nominal)
        thr = self._front_m
        if self._stuck_m is not None and way is not None:
            since = self._latched_since
            if since is not None and t - since >= self._stuck_s:
                self._stuck_until = t + self._stuck_s
            if t < self._stuck_until:
                thr = self._stuck_m  # boxed in: let the robot approach a gap
        if way is None and self._vertical_on:
            way = _WAY_VERTICAL.get(nominal)
            thr = self._vertical_m
        if way is not None:
            sonar, reason = way
            was = self._way.active
            s = self._range(ranges, sonar)
            active = self._way.update(s < thr, s >= thr + self._clear_m, t)
            if not active:
                self._latched_since = None
            elif self._latched_since is None:
                self._latched_since = t
            if active:
                if not was or self._range(ranges, self._side) < self._side_blocked_m:
                    # a new escape, or the chosen side closed in too: (re)pick with the
                    # side hysteresis, which keeps the side unless the other is freer
                    self._side = self._pick_side(ranges, self._side)
                if nominal in _WAY and self._back_m > 0.0:
                    # too close to turn: back off first (hysteresis escape_clear_m), but
                    # only while the way behind reads at least escape_back_m
                    lim = self._back_m + (self._clear_m if self._backing else 0.0)
                    back = "B" if nominal == "F" else "F"  # the task and sonar behind
                    self._backing = s < lim and self._range(ranges, back) >= self._back_m
                    if self._backing:
                        return back, reason
                return self._side, reason
            self._backing = False
        if self._vertical_on and nominal not in _WAY_VERTICAL:
            d, u = self._range(ranges, "D"), self._range(ranges, "U")
            thr = self._vertical_m
            near = d if d < u else u
            was = self._vert.active
            if self._vert.update(near < thr, near >= thr + self._clear_m, t):
                if not was:
                    self._vert_task = "U" if d <= u else "D"
                far = u if self._vert_task == "U" else d
                if far > near + self._margin_m:
                    return self._vert_task, (
                        "bottom_close" if self._vert_task == "U" else "surface_close"
                    )
        return nominal, ""

    def _hold_echoes(self, ranges: Mapping[str, float | None], t: float) -> dict[str, float | None]:
        """Ranges with lost echoes filled in: a sonar without an echo now (None, NaN or
        out of [min_range, max_range)) that had one at most echo_hold_s ago reports that
        one (m)."""
        out: dict[str, float | None] = {}
        lo, hi, hold, echo = self._min_range, self._max_range, self._hold_s, self._echo
        for k in SONARS:
            s = ranges.get(k)
            if s is not None and lo <= s < hi:
                echo[k] = (s, t)
                out[k] = s
            else:
                last = echo.get(k)
                out[k] = last[0] if last is not None and 0.0 <= t - last[1] <= hold else s
        return out

    def update(self, ranges: Ranges, t_s: float) -> MissionOutput:
        """Run one planner cycle at time ``t_s`` (s) and return the prediction."""
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s={t_s!r} must be finite")
        if type(ranges) is not dict and not isinstance(ranges, Mapping):
            seq: Sequence[float | None] = ranges
            if len(seq) != 6:
                raise ValueError(f"ranges must have 6 entries (F,B,L,R,D,U), got {len(seq)}")
            ranges = dict(zip(SONARS, seq, strict=True))
        if self._hold_s > 0.0:
            ranges = self._hold_echoes(ranges, float(t_s))
        # a clock that steps back counts as no time passing
        dt = self._dt0 if self._last_t is None else max(0.0, t - self._last_t)
        self._last_t = t if self._last_t is None else max(t, self._last_t)

        if self._mode == "hold":
            return MissionOutput(_STOP.copy(), "S", "F", "S", "hold", "hold", "mission")

        mp = self.predictor
        nominal: str = self._nominal
        reason = ""
        if self._escape_on and self._mode == "auto":
            nominal, reason = self._escape(ranges, t)
        if reason:
            self._phase, beta = "escape", self._escape_beta
        else:
            if self._phase == "escape":
                self._phase = "return"
            if self._phase == "return" and mp.prob(nominal) >= self._return_until:
                self._phase = "mission"
            beta = self._return_beta if self._phase == "return" else self._chain_beta
        if nominal != mp.nominal:
            mp.nominal = nominal
        if beta != mp.beta:  # the setter drops the cached beta_eff: only on a change
            mp.beta = beta
        q = mp.step(ranges, dt=dt if self._rate_independent else None)
        most, second = mp.most_likely()
        out = MissionOutput(q, most, second, nominal, self._mode, reason, self._phase)
        self._last_out = out
        return out

    def hold_ballast(self, depth_m: float, ballast_speed_rad_s: float, t_s: float) -> float:
        """The depth hold's ballast speed (rad/s, negative sinks) for this cycle, from the
        depth (m) and the ballast shaft's measured speed (rad/s), to add to
        the fuzzy controller's: it holds while the mode is "auto" and the last
        :meth:`update` asked for no vertical motion (neither the nominal nor the most
        likely task is D or U, and no bottom/surface escape), and lets go otherwise."""
        o = self._last_out
        hold = (
            o is not None
            and o.mode == "auto"
            and o.most not in _VERTICAL
            and o.nominal not in _VERTICAL
            and o.escape not in _VERTICAL_ESCAPES
        )
        return self.depth_hold.ballast(depth_m, ballast_speed_rad_s, t_s, hold)
