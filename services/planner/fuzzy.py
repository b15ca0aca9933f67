"""Fuzzy motion controller: task probabilities + motion state -> three motor speeds (SPEC 5).

Pure core: no I/O except reading a rule-base file in :meth:`FuzzyController.from_file`,
no clock, no globals. The rule base (input/output variables, their sets and the rules) is
data, a TOML file (``services/planner/rules/default.toml`` is the SPEC's default); it is
validated on load and compiled once into flat tuples of floats and closures.

Inputs (every one optional in a rule; units SI, FLU body frame, depth positive down):

==============  ======  =====================================================
``q``           --      the chain's 7 probabilities of S, F, B, L, R, D, U
``v``           m/s     surge speed along body x
``depth``       m       depth below the surface (positive down)
``yaw_rate``    rad/s   rate about body z (up): positive turns left
``pitch_rate``  rad/s   pitch rate, positive nose up (= minus the body rate about y)
==============  ======  =====================================================

Outputs: ``(thrust, steer, ballast)``, shaft speeds in rad/s, each clipped to its range
(default [-30, 30]). Negative steer turns left, negative ballast takes water in (sinks).

Inference (SPEC 5): ``q1`` is the most likely state, ``q2`` the second (ties go to the
lower index in S, F, B, L, R, D, U, as :func:`services.planner.hmc.most_likely`). The clause
"q1 = X" has membership q_X when X is the most likely state, else 0; "q2 = Y" has q_Y when
Y is the second, else 0; "any" is 1; an input clause is the set's membership of the input.
A rule's strength w is the minimum of its clauses.

Defuzzification:

* ``"inverse"`` (default, the source's): each fired rule j gives the crisp x_j where its
  consequent set's membership equals w_j -- sigmoid ``x = c + ln(w / (1 - w)) / a``,
  Gaussian ``x = m - sign(m) sigma sqrt(-2 ln w)`` (never crossing zero; the stop set,
  m = 0, gives 0) -- clipped to the output range; the output is
  ``sum_j w_j x_j / sum_j w_j``, 0 when nothing fires.
* ``"centroid"`` (Mamdani): clip each consequent set at its strength, aggregate by max, and
  take the centroid on a uniform grid of the output range with trapezoidal weights.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field, ValidationError, field_validator, model_validator

from services.common.settings import ConfigError, Section

if TYPE_CHECKING:
    from services.planner.config import FuzzySection

STATES: tuple[str, ...] = ("S", "F", "B", "L", "R", "D", "U")
"""The chain's states in vector order (same as ``services.planner.hmc.STATES``)."""

INPUTS: tuple[str, ...] = ("v", "depth", "yaw_rate", "pitch_rate")
"""The crisp inputs a rule may test, in the order of :meth:`FuzzyController.evaluate`."""

OUTPUTS: tuple[str, ...] = ("thrust", "steer", "ballast")
"""The three outputs, in the order :meth:`FuzzyController.evaluate` returns them."""

ANY = "any"
DEFAULT_RULES: Path = Path(__file__).with_name("rules") / "default.toml"
"""The SPEC's default rule base (section 5)."""

Method = Literal["inverse", "centroid"]
_STATE_INDEX = {s: i for i, s in enumerate(STATES)}
_INPUT_INDEX = {s: i for i, s in enumerate(INPUTS)}
_NEG_INF = -math.inf


class RuleBaseError(ConfigError):
    """A rule-base file is invalid; the message names the rule or set and the bad word."""


# ----------------------------------------------------------------------- file schema


class SigmoidSet(Section):
    """Sigmoid set ``mu(x) = 1 / (1 + exp(-a (x - c)))``; a > 0 rises, a < 0 falls.

    ``c`` is in the variable's unit, ``a`` in 1/unit.
    """

    shape: Literal["sigmoid"]
    c: float = Field(allow_inf_nan=False)
    a: float = Field(allow_inf_nan=False)

    @field_validator("a")
    @classmethod
    def _a_nonzero(cls, a: float) -> float:
        if a == 0.0:
            raise ValueError("slope a must be non-zero (a > 0 rising, a < 0 falling)")
        return a

    def membership(self) -> Callable[[float], float]:
        """Return mu(x), in [0, 1] for every x (no overflow; NaN belongs to no set: 0)."""
        c, a = self.c, self.a

        def mu(x: float) -> float:
            t = a * (x - c)
            if t >= 0.0:
                return 1.0 / (1.0 + math.exp(-t))
            if t < 0.0:
                e = math.exp(t)
                return e / (1.0 + e)
            return 0.0  # NaN input

        return mu

    def inverse(self, lo: float, hi: float) -> Callable[[float], float]:
        """Return x(w) with mu(x) = w for w in (0, 1], clipped to [lo, hi] (SPEC 5).

        ``x = c + ln(w / (1 - w)) / a``; w = 1 gives the end of the range the set rises to.
        """
        c, inv_a = self.c, 1.0 / self.a
        top = hi if self.a > 0 else lo

        def x_of(w: float) -> float:
            if w >= 1.0:
                return top
            x = c + math.log(w / (1.0 - w)) * inv_a
            return lo if x < lo else hi if x > hi else x

        return x_of


class GaussSet(Section):
    """Gaussian set ``mu(x) = exp(-(x - m)^2 / (2 sigma^2))``; m and sigma in the unit."""

    shape: Literal["gauss"]
    m: float = Field(allow_inf_nan=False)
    sigma: float = Field(allow_inf_nan=False)

    @field_validator("sigma")
    @classmethod
    def _sigma_positive(cls, sigma: float) -> float:
        if not sigma > 0.0:
            raise ValueError("sigma must be > 0")
        return sigma

    def membership(self) -> Callable[[float], float]:
        """Return mu(x), in [0, 1] for every x (NaN belongs to no set: 0)."""
        m, k = self.m, 0.5 / (self.sigma * self.sigma)

        def mu(x: float) -> float:
            d = x - m
            e = d * d * k
            return math.exp(-e) if e == e else 0.0

        return mu

    def inverse(self, lo: float, hi: float) -> Callable[[float], float] | float:
        """Return x(w) on the side of m toward zero, clipped to [lo, hi] (SPEC 5).

        ``x = m - sign(m) sigma sqrt(-2 ln w)``, never crossing zero. A set centred on 0
        (stop) gives the constant 0 (clipped), returned as a float, not a function.
        """
        m, s = self.m, self.sigma
        if m == 0.0:
            return min(max(0.0, lo), hi)

        if m > 0.0:

            def x_of(w: float) -> float:
                x = m - s * math.sqrt(-2.0 * math.log(w)) if w < 1.0 else m
                if x < 0.0:
                    x = 0.0
                return lo if x < lo else hi if x > hi else x

        else:

            def x_of(w: float) -> float:
                x = m + s * math.sqrt(-2.0 * math.log(w)) if w < 1.0 else m
                if x > 0.0:
                    x = 0.0
                return lo if x < lo else hi if x > hi else x

        return x_of


SetSpec = Annotated[SigmoidSet | GaussSet, Field(discriminator="shape")]


class VariableSpec(Section):
    """A fuzzy variable: its unit, its universe ``range = [low, high]`` and its sets."""

    unit: str = ""
    range: tuple[float, float]
    sets: dict[str, SetSpec]

    @model_validator(mode="after")
    def _check(self) -> VariableSpec:
        lo, hi = self.range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"range {list(self.range)} is reversed or empty (need low < high)")
        if not self.sets:
            raise ValueError("has no sets")
        return self


class RuleSpec(Section):
    """One rule as written in the file (names are checked against the variables later)."""

    name: str = ""
    q1: str
    q2: str = ANY
    when: dict[str, str] = Field(default_factory=dict)
    then: dict[str, str]


class RuleBaseSpec(Section):
    """A whole rule-base file: format version, inputs, outputs and the ordered rules."""

    version: Literal[1] = 1
    inputs: dict[str, VariableSpec] = Field(default_factory=dict)
    outputs: dict[str, VariableSpec]
    rules: list[RuleSpec]


# ----------------------------------------------------------------------- validation


def _where(loc: tuple[int | str, ...], raw: Mapping[str, Any]) -> str:
    """Say in words where a pydantic error is: the rule (index and name) or the set."""
    if len(loc) >= 2 and loc[0] in ("inputs", "outputs"):
        kind = "input" if loc[0] == "inputs" else "output"
        text = f"{kind} {loc[1]!r}"
        if len(loc) >= 4 and loc[2] == "sets":
            text += f", set {loc[3]!r}"
            rest = [str(p) for p in loc[5:]]  # loc[4] is the shape tag of the union
        else:
            rest = [str(p) for p in loc[2:]]
        return text + (f", key {'.'.join(rest)!r}" if rest else "")
    if len(loc) >= 2 and loc[0] == "rules" and isinstance(loc[1], int):
        rules = raw.get("rules")
        name = ""
        if isinstance(rules, list) and loc[1] < len(rules) and isinstance(rules[loc[1]], dict):
            name = str(rules[loc[1]].get("name", ""))
        key = ".".join(str(p) for p in loc[2:])
        return _rule_label(loc[1] + 1, name) + (f", key {key!r}" if key else "")
    return "key " + repr(".".join(str(p) for p in loc))


def _rule_label(index: int, name: str) -> str:
    return f"rule {index} ({name!r})" if name else f"rule {index}"


def _parse(raw: Mapping[str, Any], source: str) -> RuleBaseSpec:
    try:
        spec = RuleBaseSpec.model_validate(raw)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            msg = err["msg"].removeprefix("Value error, ")
            bad = err.get("input")
            shown = "" if isinstance(bad, dict | list) or bad is None else f" (got {bad!r})"
            problems.append(f"{_where(tuple(err['loc']), raw)}: {msg}{shown}")
        raise RuleBaseError(f"rule base {source}: " + "; ".join(problems)) from None
    _check_names(spec, source)
    return spec


def _check_names(spec: RuleBaseSpec, source: str) -> None:
    """Check every name a rule uses; raise naming the rule and the unknown word."""
    for name in spec.inputs:
        if name not in _INPUT_INDEX:
            raise RuleBaseError(
                f"rule base {source}: unknown input variable {name!r} (known: {', '.join(INPUTS)})"
            )
    for name in spec.outputs:
        if name not in OUTPUTS:
            raise RuleBaseError(
                f"rule base {source}: unknown output variable {name!r} "
                f"(known: {', '.join(OUTPUTS)})"
            )
    for name in OUTPUTS:
        if name not in spec.outputs:
            raise RuleBaseError(f"rule base {source}: output variable {name!r} is missing")
    if not spec.rules:
        raise RuleBaseError(f"rule base {source}: it has no rules")
    states = ", ".join((*STATES, ANY))
    for i, rule in enumerate(spec.rules, start=1):
        label = f"rule base {source}: {_rule_label(i, rule.name)}"
        for key in ("q1", "q2"):
            word = getattr(rule, key)
            if word != ANY and word not in _STATE_INDEX:
                raise RuleBaseError(f"{label}: unknown state {word!r} in {key} (known: {states})")
        if rule.q1 != ANY and rule.q1 == rule.q2:
            raise RuleBaseError(f"{label}: q2 {rule.q2!r} equals q1, so the rule can never fire")
        for var, word in rule.when.items():
            if var not in spec.inputs:
                if var in OUTPUTS:
                    raise RuleBaseError(
                        f"{label}: {var!r} is an output; put it under 'then', not 'when'"
                    )
                raise RuleBaseError(
                    f"{label}: unknown input variable {var!r} in 'when' "
                    f"(defined: {', '.join(spec.inputs) or 'none'})"
                )
            if word not in spec.inputs[var].sets:
                raise RuleBaseError(
                    f"{label}: unknown set {word!r} of input {var!r} "
                    f"(known: {', '.join(spec.inputs[var].sets)})"
                )
        if not rule.then:
            raise RuleBaseError(f"{label}: 'then' sets no output")
        for var, word in rule.then.items():
            if var not in spec.outputs:
                raise RuleBaseError(
                    f"{label}: unknown output variable {var!r} in 'then' "
                    f"(known: {', '.join(OUTPUTS)})"
                )
            if word not in spec.outputs[var].sets:
                raise RuleBaseError(
                    f"{label}: unknown set {word!r} of output {var!r} "
                    f"(known: {', '.join(spec.outputs[var].sets)})"
                )


def load_rule_base(path: str | Path) -> RuleBaseSpec:
    """Read and validate a rule-base TOML file; raise :class:`RuleBaseError` if invalid."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise RuleBaseError(f"rule base {p}: cannot read it: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise RuleBaseError(f"rule base {p}: not valid TOML: {exc}") from None
    return _parse(raw, str(p))


def parse_rule_base(raw: Mapping[str, Any], source: str = "<dict>") -> RuleBaseSpec:
    """Validate a rule base given as a parsed TOML mapping (same checks as the file)."""
    return _parse(raw, source)


# ----------------------------------------------------------------------- compiled form


@dataclass(frozen=True, slots=True)
class Rule:
    """A validated rule: 1-based ``index`` (its place in the file), clauses, consequents."""

    index: int
    name: str
    q1: str
    q2: str
    when: Mapping[str, str]
    then: Mapping[str, str]


# A compiled rule in the hot path: (rule number 0-based, q2 state index or -1,
# membership slots it tests, consequents), a consequent being
# (output index, x(w) function or None, constant x when the function is None, set index).
_Conseq = tuple[int, Callable[[float], float] | None, float, int]
_Compiled = tuple[int, int, tuple[int, ...], tuple[_Conseq, ...]]


@dataclass(frozen=True, slots=True)
class _Bucket:
    """The rules that can fire when one given state is the most likely."""

    rules: tuple[_Compiled, ...]
    needs_second: bool
    # Memberships the bucket's rules test: (input index, mu) per slot.
    slots: tuple[tuple[int, Callable[[float], float]], ...]


class FuzzyController:
    """The SPEC 5 controller: ``evaluate(q, v, depth, yaw_rate, pitch_rate) -> speeds``.

    Build it with :meth:`default`, :meth:`from_file`, :meth:`from_config` or from a
    validated :class:`RuleBaseSpec`. ``method`` is ``"inverse"`` (default) or
    ``"centroid"``; ``grid_points`` is the centroid grid size per output (uniform over the
    output range, trapezoidal weights). Immutable after construction; thread-safe.
    """

    def __init__(
        self, spec: RuleBaseSpec, method: Method = "inverse", grid_points: int = 2001
    ) -> None:
        if method not in ("inverse", "centroid"):
            raise ValueError(f"fuzzy method {method!r} is unknown; use 'inverse' or 'centroid'")
        if grid_points < 3:
            raise ValueError(f"grid_points must be >= 3, got {grid_points}")
        self.method: Method = method
        self.spec = spec
        self._centroid = method == "centroid"
        self.rules: tuple[Rule, ...] = tuple(
            Rule(i, r.name, r.q1, r.q2, dict(r.when), dict(r.then))
            for i, r in enumerate(spec.rules, start=1)
        )
        self._mu = {
            var: {name: s.membership() for name, s in vs.sets.items()}
            for var, vs in spec.inputs.items()
        }
        out_ranges = [spec.outputs[o].range for o in OUTPUTS]
        self._lo = tuple(r[0] for r in out_ranges)
        self._hi = tuple(r[1] for r in out_ranges)
        self._out_sets = [list(spec.outputs[o].sets) for o in OUTPUTS]

        # Consequents per rule, inverse functions made once per output set.
        inverses: list[dict[str, Callable[[float], float] | float]] = []
        for k, o in enumerate(OUTPUTS):
            lo, hi = self._lo[k], self._hi[k]
            inverses.append({n: s.inverse(lo, hi) for n, s in spec.outputs[o].sets.items()})
        compiled_then: list[tuple[_Conseq, ...]] = []
        for r in self.rules:
            cons: list[_Conseq] = []
            for k, o in enumerate(OUTPUTS):
                if o in r.then:
                    inv = inverses[k][r.then[o]]
                    set_idx = self._out_sets[k].index(r.then[o])
                    if callable(inv):
                        cons.append((k, inv, 0.0, set_idx))
                    else:
                        cons.append((k, None, inv, set_idx))
            compiled_then.append(tuple(cons))

        # Index the rules by q1: only the bucket of the most likely state can fire
        # ("q1 = any" rules go into every bucket, in file order).
        buckets = []
        for s in range(len(STATES)):
            slots: list[tuple[str, str]] = []
            rules: list[_Compiled] = []
            for j, r in enumerate(self.rules):
                if r.q1 not in (ANY, STATES[s]):
                    continue
                my_slots = []
                for var, word in r.when.items():
                    if (var, word) not in slots:
                        slots.append((var, word))
                    my_slots.append(slots.index((var, word)))
                q2 = -1 if r.q2 == ANY else _STATE_INDEX[r.q2]
                rules.append((j, q2, tuple(my_slots), compiled_then[j]))
            buckets.append(
                _Bucket(
                    rules=tuple(rules),
                    needs_second=any(c[1] >= 0 for c in rules),
                    slots=tuple((_INPUT_INDEX[v], self._mu[v][w]) for v, w in slots),
                )
            )
        self._buckets: tuple[_Bucket, ...] = tuple(buckets)
        self._any_q1 = tuple(r.q1 == ANY for r in self.rules)

        # Centroid: each output's sets sampled once on its grid, trapezoid weights.
        self.grid_points = grid_points
        self._grid: list[npt.NDArray[np.float64]] = []
        self._sampled: list[npt.NDArray[np.float64]] = []
        self._tw: list[npt.NDArray[np.float64]] = []
        self._txw: list[npt.NDArray[np.float64]] = []
        for k, o in enumerate(OUTPUTS):
            x = np.linspace(self._lo[k], self._hi[k], grid_points)
            tw = np.full(grid_points, (x[-1] - x[0]) / (grid_points - 1))
            tw[0] *= 0.5
            tw[-1] *= 0.5
            self._grid.append(x)
            self._tw.append(tw)
            self._txw.append(tw * x)
            self._sampled.append(
                np.array([sample_set(s, x) for s in spec.outputs[o].sets.values()])
            )

    # ------------------------------------------------------------------ constructors

    @classmethod
    def default(cls, method: Method = "inverse", grid_points: int = 2001) -> FuzzyController:
        """The SPEC's default sets and 21 rules (``rules/default.toml``)."""
        return cls(load_rule_base(DEFAULT_RULES), method=method, grid_points=grid_points)

    @classmethod
    def from_file(
        cls, path: str | Path, method: Method = "inverse", grid_points: int = 2001
    ) -> FuzzyController:
        """A user's rule base from a TOML file; raises :class:`RuleBaseError` if invalid."""
        return cls(load_rule_base(path), method=method, grid_points=grid_points)

    @classmethod
    def from_config(cls, section: FuzzySection) -> FuzzyController:
        """From the planner's ``FuzzySection`` (``method``; ``rules`` path or None = default)."""
        path = DEFAULT_RULES if section.rules is None else section.rules
        return cls(load_rule_base(path), method=section.method)

    # ------------------------------------------------------------------ inference

    def evaluate(
        self,
        q: Sequence[float] | npt.NDArray[np.float64],
        v: float = 0.0,
        depth: float = 0.0,
        yaw_rate: float = 0.0,
        pitch_rate: float = 0.0,
    ) -> tuple[float, float, float]:
        """Motor speeds ``(thrust, steer, ballast)`` in rad/s for one control cycle.

        ``q``: the 7 state probabilities (S, F, B, L, R, D, U), finite; ``v`` m/s,
        ``depth`` m (positive down), ``yaw_rate`` rad/s (positive left), ``pitch_rate``
        rad/s (positive nose up). Inputs outside their universe are allowed (memberships
        are defined everywhere); a NaN input belongs to no set. Each output is 0 when no
        rule sets it and is clipped to its range. Raises ValueError if q is not finite.
        """
        if self._centroid:
            return self._evaluate_centroid(q, v, depth, yaw_rate, pitch_rate)
        if q.__class__ is not list:
            q = q.tolist() if hasattr(q, "tolist") else list(q)
        if len(q) != 7:
            raise ValueError(f"q must have 7 entries (S,F,B,L,R,D,U), got {len(q)}")
        total = sum(q)  # NaN or inf anywhere makes the sum non-finite (one check, ~0.1 us)
        if not -math.inf < total < math.inf:
            raise ValueError(f"q must be finite probabilities, got {list(q)}")
        m1 = max(q)
        i1 = q.index(m1)
        bucket = self._buckets[i1]
        i2 = -1
        if bucket.needs_second:
            rest = q.copy()
            rest[i1] = _NEG_INF
            i2 = rest.index(max(rest))
        if bucket.slots:
            xs = (v, depth, yaw_rate, pitch_rate)
            mus = [mu(xs[i]) for i, mu in bucket.slots]
        if m1 > 1.0:
            m1 = 1.0
        any_q1 = self._any_q1
        n0 = n1 = n2 = d0 = d1 = d2 = 0.0
        for j, q2, slots, cons in bucket.rules:
            w = 1.0 if any_q1[j] else m1
            if q2 >= 0:
                if q2 != i2:
                    continue
                y = q[q2]
                if y < w:
                    w = y
            for s in slots:
                mu = mus[s]
                if mu < w:
                    w = mu
            if not w > 0.0:
                continue
            for k, inv, const, _ in cons:
                x = inv(w) if inv is not None else const
                if k == 0:
                    n0 += w * x
                    d0 += w
                elif k == 1:
                    n1 += w * x
                    d1 += w
                else:
                    n2 += w * x
                    d2 += w
        lo, hi = self._lo, self._hi
        t = n0 / d0 if d0 > 0.0 else 0.0
        s_ = n1 / d1 if d1 > 0.0 else 0.0
        b = n2 / d2 if d2 > 0.0 else 0.0
        # Each x_j is inside its range already; the clip guards rounding only.
        return (
            lo[0] if t < lo[0] else hi[0] if t > hi[0] else t,
            lo[1] if s_ < lo[1] else hi[1] if s_ > hi[1] else s_,
            lo[2] if b < lo[2] else hi[2] if b > hi[2] else b,
        )

    def firing_strengths(
        self,
        q: Sequence[float] | npt.NDArray[np.float64],
        v: float = 0.0,
        depth: float = 0.0,
        yaw_rate: float = 0.0,
        pitch_rate: float = 0.0,
    ) -> list[float]:
        """Strength w_j in [0, 1] of every rule, in file order (0 for a rule that cannot fire).

        The same inference as :meth:`evaluate`: min over the rule's clauses, "q1 = X" is
        q_X when X is the most likely state, "q2 = Y" q_Y when Y is the second.
        """
        qs = [float(x) for x in q]
        if len(qs) != len(STATES):
            raise ValueError(f"q must have 7 entries (S,F,B,L,R,D,U), got {len(qs)}")
        i1, i2 = top_two(qs)
        xs = {"v": v, "depth": depth, "yaw_rate": yaw_rate, "pitch_rate": pitch_rate}
        out = []
        for r in self.rules:
            w = 1.0
            if r.q1 != ANY:
                w = min(w, qs[i1] if _STATE_INDEX[r.q1] == i1 else 0.0)
            if r.q2 != ANY:
                w = min(w, qs[i2] if _STATE_INDEX[r.q2] == i2 else 0.0)
            for var, word in r.when.items():
                w = min(w, self._mu[var][word](xs[var]))
            out.append(max(0.0, min(1.0, w)))
        return out

    def membership(self, variable: str, set_name: str, x: float) -> float:
        """Membership in [0, 1] of input ``x`` (the variable's unit) in one input set."""
        try:
            mu = self._mu[variable][set_name]
        except KeyError:
            raise KeyError(f"no input set {variable}.{set_name}") from None
        return mu(x)

    def grid(self, output: str) -> npt.NDArray[np.float64]:
        """The centroid grid of one output (rad/s), uniform over its range (a copy)."""
        return self._grid[OUTPUTS.index(output)].copy()

    def aggregate(
        self,
        q: Sequence[float] | npt.NDArray[np.float64],
        v: float = 0.0,
        depth: float = 0.0,
        yaw_rate: float = 0.0,
        pitch_rate: float = 0.0,
    ) -> list[npt.NDArray[np.float64]]:
        """Aggregated Mamdani output curves (thrust, steer, ballast) sampled on :meth:`grid`.

        ``agg(x) = max_j min(mu_{k_j}(x), w_j)`` over the rules j that set the output.
        """
        w = self.firing_strengths(q, v, depth, yaw_rate, pitch_rate)
        return self._aggregate(w)

    def _aggregate(self, w: Sequence[float]) -> list[npt.NDArray[np.float64]]:
        cuts = [np.zeros(len(s)) for s in self._out_sets]
        for j, r in enumerate(self.rules):
            if w[j] > 0.0:
                for k, o in enumerate(OUTPUTS):
                    if o in r.then:
                        idx = self._out_sets[k].index(r.then[o])
                        cuts[k][idx] = max(cuts[k][idx], w[j])
        return [np.minimum(self._sampled[k], cuts[k][:, None]).max(axis=0) for k in range(3)]

    def _evaluate_centroid(
        self,
        q: Sequence[float] | npt.NDArray[np.float64],
        v: float,
        depth: float,
        yaw_rate: float,
        pitch_rate: float,
    ) -> tuple[float, float, float]:
        if q.__class__ is not list:
            q = q.tolist() if hasattr(q, "tolist") else list(q)
        if not all(math.isfinite(x) for x in q):
            raise ValueError(f"q must be finite probabilities, got {list(q)}")
        m1 = max(q)
        i1 = q.index(m1)
        bucket = self._buckets[i1]
        i2 = -1
        if bucket.needs_second:
            rest = q.copy()
            rest[i1] = _NEG_INF
            i2 = rest.index(max(rest))
        xs = (v, depth, yaw_rate, pitch_rate)
        mus = [mu(xs[i]) for i, mu in bucket.slots]
        m1 = min(m1, 1.0)
        # Strength per consequent set: max over the rules (max-min composition).
        cuts = [np.zeros(len(s)) for s in self._out_sets]
        fired = [False, False, False]
        for j, q2, slots, cons in bucket.rules:
            w = 1.0 if self._any_q1[j] else m1
            if q2 >= 0:
                if q2 != i2:
                    continue
                w = min(w, q[q2])
            for s in slots:
                w = min(w, mus[s])
            if not w > 0.0:
                continue
            for k, _, _, set_idx in cons:
                fired[k] = True
                if w > cuts[k][set_idx]:
                    cuts[k][set_idx] = w
        out = []
        for k in range(3):
            if not fired[k]:
                out.append(0.0)
                continue
            agg = np.minimum(self._sampled[k], cuts[k][:, None]).max(axis=0)
            den = float(agg @ self._tw[k])
            x = float(agg @ self._txw[k]) / den if den > 0.0 else 0.0
            out.append(min(max(x, self._lo[k]), self._hi[k]))
        return out[0], out[1], out[2]


def centroid(x: npt.NDArray[np.float64], mu: npt.NDArray[np.float64]) -> float:
    """Centroid ``int x mu dx / int mu dx`` of a curve sampled on a uniform grid x.

    Trapezoidal weights (half at both ends): a plain sum over-weights the end points,
    where the fast sets are still near 1. Returns 0 when the area is 0.
    """
    dx = (x[-1] - x[0]) / (len(x) - 1)
    tw = np.full(len(x), dx)
    tw[0] *= 0.5
    tw[-1] *= 0.5
    den = float(mu @ tw)
    return float((mu * x) @ tw) / den if den > 0.0 else 0.0


def sample_set(s: SigmoidSet | GaussSet, x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Membership of one set at every point of x (vectorised, overflow-free)."""
    if isinstance(s, SigmoidSet):
        t = s.a * (x - s.c)
        # 1 / (1 + exp(-t)) written without overflow for large |t|.
        e = np.exp(-np.abs(t))
        return np.where(t >= 0.0, 1.0 / (1.0 + e), e / (1.0 + e))
    return np.exp(-((x - s.m) ** 2) / (2.0 * s.sigma**2))


def top_two(q: Sequence[float]) -> tuple[int, int]:
    """Indices of the most and second most likely states; ties go to the lower index."""
    i1 = 0
    for i in range(1, len(q)):
        if q[i] > q[i1]:
            i1 = i
    i2 = 1 if i1 == 0 else 0
    for i in range(i2 + 1, len(q)):
        if i != i1 and q[i] > q[i2]:
            i2 = i
    return i1, i2
