"""The hidden Markov chain that predicts the next motion task from six sonar ranges.

SPEC section 4. Seven hidden states, in this order (``STATES``): q0 stop S, q1 forward F,
q2 backward B, q3 left L, q4 right R, q5 sink D, q6 rise U. ``q`` holds their
probabilities. Each cycle builds a non-stationary 7x7 matrix P from the sonar ranges
(columns are "from", rows are "to") and advances

    q_next = P q / sum(P q)                          (the source's step, ``dt=None``)

or, rate-independent, with the chain's time constant T (s) and the cycle time dt (s),

    P_dt = I + (P - I) * a,   a = min(dt / T, 1),    q_next = P_dt q / sum(P_dt q).

Entries of P, with e_k = lambda_k * exp(-lambda_k * s_k) for sonar k at range s_k (m)
and e_k = 0 when sonar k has no echo (no reading, below ``min_range``, at or beyond
``max_range``, or not finite):

* row 0 (stop), every column including the diagonal: p_A = (e_F+e_B+e_L+e_R+e_D+e_U) / 6;
* row i of a motion state: e_driving(i) in every column except the diagonal, which is
  p_CS = 1 - e_blocking(i). Driving / blocking sonars: F: B/F, B: F/B, L: R/L, R: L/R,
  D: U/D, U: D/U.

Gaps closed here (docs/planner.md):

* e_k is clamped to [0, 1]. With lambda_k <= 1 (the default is 1) it never exceeds 1 for
  s >= 0, so the clamp only acts when lambda_k > 1 and s_k < ln(lambda_k) / lambda_k,
  where 1 - e_k would otherwise be a negative "probability".
* a is capped at 1 (dt >= T is one full source step), so P_dt has no negative entry.
* Return to the nominal task: after each step q <- (1 - beta_eff) q + beta_eff e_nominal,
  with beta_eff = beta per call when ``dt`` is None, and beta_eff = 1 - (1 - beta)^(dt / T)
  when ``dt`` is given. Blending beta_eff over dt is then exactly rate-independent
  (two cycles of dt blend as much as one of 2 dt), and a step with dt = T equals one
  source step (P_dt = P, beta_eff = beta). beta is thus "the share of the nominal task
  blended per time constant T".
* Numerics: a zero or non-finite sum(P q) resets q to the nominal task, logs a warning and
  counts it in :attr:`MarkovPredictor.resets`.

Speed: P is fixed by 13 numbers (p_A and, per motion row, one off-diagonal value and one
diagonal value), so P q needs no matrix: with Q = sum(q),

    (P q)_0 = p_A * Q,    (P q)_i = e_driving(i) * (Q - q_i) + (1 - e_blocking(i)) * q_i.

That is 7 multiply-adds on plain Python floats. Measured on this machine (timeit, best of
7): one step is ~2.5 us (dict of ranges, dt given ~2.9 us), of which the six exp() calls
and range checks are ~1.1 us and the returned np.array ~0.4 us. Going through numpy costs
more than the whole step: a 7x7 np.array from nested lists ~2.1 us, filling a preallocated
array row by row ~2.3 us, before the ~0.6 us matmul and the normalisation.
:meth:`MarkovPredictor.transition_matrix` (~5 us) builds the real
matrix for inspection and tests; the tests check that both agree to 1e-12.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from services.common.messages import SONARS, STATES

if TYPE_CHECKING:
    from services.planner.config import ChainSection

__all__ = ["BLOCKING", "DRIVING", "SONARS", "STATES", "MarkovPredictor", "Ranges", "most_likely"]

_log = logging.getLogger(__name__)

Ranges = Mapping[str, float | None] | Sequence[float | None]
"""Sonar ranges in m: a mapping by sonar letter (missing or None = no echo), or a sequence
of six in the order F, B, L, R, D, U."""

_STATE_INDEX = {s: i for i, s in enumerate(STATES)}
_SONAR_SET = frozenset(SONARS)
DRIVING = {"F": "B", "B": "F", "L": "R", "R": "L", "D": "U", "U": "D"}
"""Driving sonar of each motion state: its echo fills the state's row off the diagonal."""
BLOCKING = {"F": "F", "B": "B", "L": "L", "R": "R", "D": "D", "U": "U"}
"""Blocking sonar of each motion state: the diagonal P[i][i] is 1 - its echo."""


def _check_task(task: str, what: str = "nominal") -> int:
    idx = _STATE_INDEX.get(task) if isinstance(task, str) else None
    if idx is None:
        raise ValueError(f"{what} task {task!r} is not one of {STATES}")
    return idx


def most_likely(q: Sequence[float] | np.ndarray) -> tuple[str, str]:
    """Return the (most likely, second most likely) state letters of probability vector q.

    Ties go to the state that comes first in ``STATES`` (S, F, B, L, R, D, U), so the
    answer is deterministic: ``most_likely([0, .5, .5, 0, 0, 0, 0]) == ("F", "B")``.
    """
    vals = [float(x) for x in q]
    if len(vals) != 7:
        raise ValueError(f"q must have 7 entries (S,F,B,L,R,D,U), got {len(vals)}")
    return _top2(vals)


def _top2(vals: list[float]) -> tuple[str, str]:
    # Strict '>' keeps the earlier index on ties.
    i1 = 0
    for i in range(1, 7):
        if vals[i] > vals[i1]:
            i1 = i
    i2 = 1 if i1 == 0 else 0
    for i in range(i2 + 1, 7):
        if i != i1 and vals[i] > vals[i2]:
            i2 = i
    return STATES[i1], STATES[i2]


class MarkovPredictor:
    """The source's non-stationary Markov chain over the seven motion tasks (SPEC 4).

    Parameters (all SI):
        beta: share of the nominal task blended into q per step (``dt=None``) or per time
            constant T (``dt`` given); 0 reproduces the source's chain. In [0, 1].
        lam: lambda_k (1/m) of the echo weight e_k = lambda_k exp(-lambda_k s_k), one
            float for every sonar or a mapping by sonar letter (missing letters get 1.0).
        max_range: ranges at or beyond this (m) are "no echo".
        min_range: ranges below this (m) are "no echo" (SPEC 2).
        nominal: the task blended in by beta and used by resets ("F" by default).
        T: time constant (s) of the rate-independent step.
        q0: initial probability vector; default the nominal task's unit vector.

    The predictor's own state is a probability vector (:attr:`q`); :meth:`step` advances it.
    """

    __slots__ = (
        "T",
        "_beta",
        "_beta_cache",
        "_lam",
        "_nominal",
        "_q",
        "max_range",
        "min_range",
        "resets",
    )

    def __init__(
        self,
        beta: float = 0.0,
        *,
        lam: float | Mapping[str, float] = 1.0,
        max_range: float = 5.0,
        min_range: float = 0.05,
        nominal: str = "F",
        T: float = 1.0,
        q0: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        beta = float(beta)
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta={beta!r} must be in [0, 1]")
        T = float(T)
        if not (0.0 < T < math.inf):
            raise ValueError(f"T={T!r} (s) must be positive and finite")
        max_range = float(max_range)
        min_range = float(min_range)
        if not (0.0 <= min_range < max_range < math.inf):
            raise ValueError(
                f"need 0 <= min_range < max_range < inf, got min_range={min_range!r}, "
                f"max_range={max_range!r}"
            )
        self._lam = self._check_lam(lam)
        self._beta = beta
        self._beta_cache: tuple[float, float] = (math.nan, 0.0)  # (dt / T, beta_eff)
        self.T = T
        self.max_range = max_range
        self.min_range = min_range
        self._nominal = _check_task(nominal)
        self.resets = 0
        """How many times the numeric guard reset q to the nominal task."""
        self._q: list[float] = self._unit(self._nominal)
        if q0 is not None:
            self._q = self._check_q(q0)

    @classmethod
    def from_config(cls, chain: ChainSection, nominal: str = "F") -> MarkovPredictor:
        """Build a predictor from the planner's :class:`ChainSection` and a nominal task."""
        return cls(
            beta=chain.beta,
            lam={str(k): v for k, v in chain.lam.items()},
            max_range=chain.max_range,
            min_range=chain.min_range,
            nominal=nominal,
            T=chain.T,
        )

    # -- settings -------------------------------------------------------------------------

    @staticmethod
    def _check_lam(lam: float | Mapping[str, float]) -> tuple[float, ...]:
        if isinstance(lam, Mapping):
            unknown = set(lam) - _SONAR_SET
            if unknown:
                raise ValueError(f"lam has unknown sonar(s) {sorted(unknown)}; use {SONARS}")
            vals = tuple(float(lam.get(k, 1.0)) for k in SONARS)
        else:
            vals = (float(lam),) * 6
        for k, v in zip(SONARS, vals, strict=True):
            if not (0.0 < v < math.inf):
                raise ValueError(f"lam[{k}]={v!r} (1/m) must be positive and finite")
        return vals

    @property
    def lam(self) -> dict[str, float]:
        """lambda_k (1/m) by sonar letter."""
        return dict(zip(SONARS, self._lam, strict=True))

    @property
    def beta(self) -> float:
        """Share of the nominal task blended per step (dt=None) or per T (dt given)."""
        return self._beta

    @beta.setter
    def beta(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"beta={value!r} must be in [0, 1]")
        self._beta = value
        self._beta_cache = (math.nan, 0.0)

    @property
    def nominal(self) -> str:
        """The task blended in by beta and restored by the numeric guard."""
        return STATES[self._nominal]

    @nominal.setter
    def nominal(self, task: str) -> None:
        self._nominal = _check_task(task)

    @property
    def q(self) -> np.ndarray:
        """A copy of the current probability vector (S, F, B, L, R, D, U)."""
        return np.array(self._q)

    def prob(self, task: str) -> float:
        """The current probability of one state (by letter), without copying q."""
        return self._q[_check_task(task, "state")]

    def reset(self, q: Sequence[float] | np.ndarray | None = None) -> None:
        """Set the state to ``q`` (normalised) or, by default, to the nominal task."""
        self._q = self._unit(self._nominal) if q is None else self._check_q(q)

    # -- the chain ------------------------------------------------------------------------

    def echoes(self, ranges: Ranges) -> list[float]:
        """e_k = min(1, lambda_k exp(-lambda_k s_k)) for F, B, L, R, D, U; 0 without echo."""
        if type(ranges) is dict or isinstance(ranges, Mapping):
            if not _SONAR_SET.issuperset(ranges):
                unknown = sorted(set(ranges) - _SONAR_SET)
                raise ValueError(f"unknown sonar(s) {unknown} in ranges; use {SONARS}")
            g = ranges.get
            vals: Sequence[float | None] = (g("F"), g("B"), g("L"), g("R"), g("D"), g("U"))
        else:
            vals = tuple(ranges)
            if len(vals) != 6:
                raise ValueError(f"ranges must have 6 entries (F,B,L,R,D,U), got {len(vals)}")
        lo, hi, exp = self.min_range, self.max_range, math.exp
        out = []
        for s, lam in zip(vals, self._lam, strict=True):
            # NaN fails both comparisons, so it is "no echo" like None and +-inf.
            if s is not None and lo <= s < hi:
                e = lam * exp(-lam * s)
                out.append(e if e < 1.0 else 1.0)
            else:
                out.append(0.0)
        return out

    def transition_matrix(self, ranges: Ranges, dt: float | None = None) -> np.ndarray:
        """The 7x7 matrix P (SPEC 4) for these ranges, or P_dt = I + (P - I) min(dt/T, 1).

        P[i, j] is the weight of moving to state i from state j (columns are "from").
        """
        e = self.echoes(ranges)
        P = np.empty((7, 7))
        P[0, :] = sum(e) / 6.0
        ek = dict(zip(SONARS, e, strict=True))
        for i in range(1, 7):
            P[i, :] = ek[DRIVING[STATES[i]]]
            P[i, i] = 1.0 - ek[BLOCKING[STATES[i]]]
        if dt is not None:
            a = self._rate(dt)
            P = np.eye(7) + (P - np.eye(7)) * a
        return P

    def _rate(self, dt: float) -> float:
        dt = float(dt)
        if not (0.0 <= dt < math.inf):
            raise ValueError(f"dt={dt!r} (s) must be >= 0 and finite")
        a = dt / self.T
        return a if a < 1.0 else 1.0

    def beta_eff(self, dt: float | None = None) -> float:
        """The blend weight of one step: beta (dt=None) or 1 - (1 - beta)^(dt / T)."""
        if dt is None:
            return self._beta
        x = dt / self.T  # keyed by dt / T so that a change of T is seen
        cached_x, b = self._beta_cache
        if x != cached_x:
            self._rate(dt)  # validates dt
            b = 1.0 - (1.0 - self._beta) ** x
            self._beta_cache = (x, b)
        return b

    def step(
        self,
        ranges: Ranges,
        q: Sequence[float] | np.ndarray | None = None,
        dt: float | None = None,
    ) -> np.ndarray:
        """Advance the chain one cycle and return the new q (shape (7,), sums to 1).

        ``q`` (any non-negative vector with a positive finite sum) replaces the predictor's
        state first; without it the step continues from :attr:`q`. ``dt=None`` is one step
        of the source's chain, q <- P q / sum(P q); ``dt`` (s) is the rate-independent step
        with P_dt. Then beta_eff of the nominal task is blended in. The result becomes the
        predictor's state.
        """
        q0, q1, q2, q3, q4, q5, q6 = self._q if q is None else self._check_q(q)
        eF, eB, eL, eR, eD, eU = self.echoes(ranges)
        # P q from P's structure (module docstring), unrolled: see "Speed" above.
        Q = q0 + q1 + q2 + q3 + q4 + q5 + q6
        p0 = (eF + eB + eL + eR + eD + eU) * (Q / 6.0)
        p1 = eB * (Q - q1) + (1.0 - eF) * q1
        p2 = eF * (Q - q2) + (1.0 - eB) * q2
        p3 = eR * (Q - q3) + (1.0 - eL) * q3
        p4 = eL * (Q - q4) + (1.0 - eR) * q4
        p5 = eU * (Q - q5) + (1.0 - eD) * q5
        p6 = eD * (Q - q6) + (1.0 - eU) * q6
        if dt is not None:
            # P_dt q = q + a (P q - q)
            a = self._rate(dt)
            p0 = q0 + a * (p0 - q0)
            p1 = q1 + a * (p1 - q1)
            p2 = q2 + a * (p2 - q2)
            p3 = q3 + a * (p3 - q3)
            p4 = q4 + a * (p4 - q4)
            p5 = q5 + a * (p5 - q5)
            p6 = q6 + a * (p6 - q6)
        total = p0 + p1 + p2 + p3 + p4 + p5 + p6
        if not (0.0 < total < math.inf):
            self.resets += 1
            _log.warning(
                "hmc guard: sum(P q)=%r, q reset to nominal %s (reset #%d)",
                total,
                STATES[self._nominal],
                self.resets,
            )
            new = self._unit(self._nominal)
        else:
            b = self._beta if dt is None else self.beta_eff(dt)
            k = (1.0 - b) / total
            new = [p0 * k, p1 * k, p2 * k, p3 * k, p4 * k, p5 * k, p6 * k]
            new[self._nominal] += b
        self._q = new
        return np.array(new)

    # -- helpers --------------------------------------------------------------------------

    @staticmethod
    def _unit(idx: int) -> list[float]:
        v = [0.0] * 7
        v[idx] = 1.0
        return v

    @staticmethod
    def _check_q(q: Sequence[float] | np.ndarray) -> list[float]:
        vals = [float(x) for x in q]
        if len(vals) != 7:
            raise ValueError(f"q must have 7 entries (S,F,B,L,R,D,U), got {len(vals)}")
        for s, v in zip(STATES, vals, strict=True):
            if not (0.0 <= v < math.inf):
                raise ValueError(f"q[{s}]={v!r} must be a finite probability >= 0")
        top = max(vals)
        if not top > 0.0:
            raise ValueError(f"q={vals!r} sums to 0; it must have a positive entry")
        vals = [v / top for v in vals]  # scale first: a sum of huge entries cannot overflow
        total = math.fsum(vals)
        return [v / total for v in vals]

    def most_likely(self, q: Sequence[float] | np.ndarray | None = None) -> tuple[str, str]:
        """(most, second) of ``q`` or of the predictor's state; ties by ``STATES`` order."""
        return _top2(self._q) if q is None else most_likely(q)
