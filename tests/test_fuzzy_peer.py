"""The centroid defuzzifier against scikit-fuzzy, on the same rule-base file.

scikit-fuzzy has no "most likely state" notion, so :class:`SkfuzzyPeer` translates the q1
and q2 clauses into antecedents it understands: one antecedent per state and role,
``q1_X`` / ``q2_X`` on the universe [0, 1] with a single term ``on`` whose membership is
the identity (linear, so scikit-fuzzy's interpolation of it is exact). Per evaluation it is
fed ``q_X`` if X is the most likely state (for ``q1_X``; the second for ``q2_X``), else 0:
exactly the SPEC's clause degrees. Inputs and outputs get the same sigmoid / Gaussian sets
through ``skfuzzy.sigmf`` / ``skfuzzy.gaussmf``.

Tolerances (see /work/shared/notes/fuzzy-peers.md: compare against a fine-grid centroid,
not against each other's rounding). Both centroids are second-order quadratures of the same
integral: ours uses trapezoidal weights on the sampled aggregate, scikit-fuzzy integrates the
piecewise-linear interpolant of its sampled sets exactly (it adds the points where each set
crosses its cut). Their error is K h^2 with h the grid step; measured here over random q,
K ~ 0.11 rad/s per (rad/s)^2 for ours and ~0.14 for scikit-fuzzy (601 points: 1.0e-3 and
1.4e-3 rad/s; 2001 points: 7e-5 and 1.3e-4 rad/s against a 120001-point reference, the
expected (2001/601)^2 = 11x drop). With h = 0.03 rad/s (2001 points on [-30, 30]) that is
~1.3e-4 rad/s; the tolerance QUAD_TOL = 5e-4 rad/s leaves a ~4x margin and is still 1/60000
of the output range. Input universes get 20001 points so scikit-fuzzy's interpolation of
the narrow input Gaussians (sigma 0.1) adds < 1e-7 to the strengths.
"""

from __future__ import annotations

import functools
import math
import operator
from typing import Any

import numpy as np
import pytest

from services.planner.fuzzy import (
    DEFAULT_RULES,
    INPUTS,
    OUTPUTS,
    STATES,
    FuzzyController,
    GaussSet,
    RuleBaseSpec,
    SigmoidSet,
    centroid,
    load_rule_base,
    parse_rule_base,
    top_two,
)

GRID = 2001  # points on each output range, ours and scikit-fuzzy's: h = 0.03 rad/s
REF_GRID = 120001  # fine-grid trapezoidal reference: h = 5e-4 rad/s, error ~3e-8 rad/s
QUAD_TOL = 5e-4  # rad/s, derivation in the module docstring

# scikit-fuzzy 0.5.0 calls np.maximum(a, b, out) positionally, deprecated in numpy 2.4;
# that is its code, not ours, so only that one message is let through.
pytestmark = pytest.mark.filterwarnings(
    "ignore:Passing more than 2 positional arguments to np.maximum:DeprecationWarning"
)


def sk_set(s: SigmoidSet | GaussSet, x: np.ndarray) -> np.ndarray:
    """The set sampled with scikit-fuzzy's own membership functions."""
    import skfuzzy as fuzz

    # sigmf overflows exp() far out on the falling side; the result (0) is still right.
    with np.errstate(over="ignore"):
        if isinstance(s, SigmoidSet):
            return np.asarray(fuzz.sigmf(x, s.c, s.a), dtype=float)
        return np.asarray(fuzz.gaussmf(x, s.m, s.sigma), dtype=float)


class SkfuzzyPeer:
    """A scikit-fuzzy ControlSystemSimulation built from one rule base (see module doc)."""

    def __init__(self, spec: RuleBaseSpec, out_points: int = GRID, in_points: int = 20001):
        from skfuzzy import control as ctrl

        self.crisp: dict[str, Any] = {}
        inputs: dict[str, Any] = {}
        for name, vs in spec.inputs.items():
            a = ctrl.Antecedent(np.linspace(*vs.range, in_points), name)
            for set_name, s in vs.sets.items():
                a[set_name] = sk_set(s, a.universe)
            inputs[name] = a
        outputs: dict[str, Any] = {}
        for name in OUTPUTS:
            vs = spec.outputs[name]
            c = ctrl.Consequent(
                np.linspace(*vs.range, out_points), name, defuzzify_method="centroid"
            )
            for set_name, s in vs.sets.items():
                c[set_name] = sk_set(s, c.universe)
            outputs[name] = c

        def crisp(role: str, state: str) -> Any:
            key = f"{role}_{state}"
            if key not in self.crisp:
                a = ctrl.Antecedent(np.linspace(0.0, 1.0, 11), key)
                a["on"] = a.universe.copy()  # identity: degree = the fed value
                self.crisp[key] = a
            return self.crisp[key]["on"]

        rules = []
        for r in spec.rules:
            terms = []
            if r.q1 != "any":
                terms.append(crisp("q1", r.q1))
            if r.q2 != "any":
                terms.append(crisp("q2", r.q2))
            terms += [inputs[v][w] for v, w in r.when.items()]
            if not terms:
                raise ValueError(f"rule {r.name!r} has no clause; scikit-fuzzy cannot express it")
            rules.append(
                ctrl.Rule(
                    functools.reduce(operator.and_, terms),
                    [outputs[o][w] for o, w in r.then.items()],
                )
            )
        used = {v for r in spec.rules for v in r.when}
        self.inputs_used = [n for n in INPUTS if n in used]
        self.sim = ctrl.ControlSystemSimulation(ctrl.ControlSystem(rules))

    def feed(self, q: list[float], x: dict[str, float]) -> dict[str, float]:
        """The crisp inputs reproducing the SPEC's clause degrees for q and inputs x."""
        i1, i2 = top_two(q)
        feed = {}
        for key in self.crisp:
            role, state = key.split("_")
            idx = STATES.index(state)
            feed[key] = q[idx] if idx == (i1 if role == "q1" else i2) else 0.0
        for name in self.inputs_used:
            feed[name] = x[name]
        return feed

    def evaluate(self, q: list[float], x: dict[str, float]) -> tuple[float, float, float]:
        """Centroid outputs (thrust, steer, ballast); a missing output (nothing fired) is 0."""
        self.sim.inputs(self.feed(q, x))
        self.sim.compute()
        out = self.sim.output
        return out.get("thrust", 0.0), out.get("steer", 0.0), out.get("ballast", 0.0)


def extended_spec() -> RuleBaseSpec:
    """Default rules plus rules on every other input (so input clauses are compared too)."""
    import tomllib

    raw = tomllib.loads(DEFAULT_RULES.read_text(encoding="utf-8"))
    raw["rules"] += [
        {"q1": "any", "when": {"depth": "deep"}, "then": {"ballast": "slow+"}},
        {"q1": "F", "when": {"v": "pfast"}, "then": {"thrust": "medium+"}},
        {"q1": "L", "when": {"yaw_rate": "fastL", "v": "normal"}, "then": {"steer": "slow-"}},
        {"q1": "any", "q2": "F", "when": {"pitch_rate": "steepDesc", "depth": "shallow"},
         "then": {"ballast": "medium+", "thrust": "slow-"}},
    ]  # fmt: skip
    return parse_rule_base(raw, "extended")


def cases(n: int, seed: int) -> list[tuple[list[float], dict[str, float]]]:
    """Every (most, second) pair once, then random q (Dirichlet) and in-universe inputs."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(7):
        for j in range(7):
            if i != j:
                q = [0.02] * 7
                q[i], q[j] = 0.6, 0.28
                out.append((q, {"v": 0.0, "depth": 1.0, "yaw_rate": 0.0, "pitch_rate": 0.0}))
    for _ in range(n):
        q = rng.dirichlet(np.full(7, 0.5)).tolist()
        x = {
            "v": float(rng.uniform(-1, 1)),
            "depth": float(rng.uniform(0, 2)),
            "yaw_rate": float(rng.uniform(-1, 1)),
            "pitch_rate": float(rng.uniform(-1, 1)),
        }
        out.append((q, x))
    return out


@pytest.fixture(scope="module")
def skfuzzy() -> Any:
    # A dev dependency (pyproject): a missing peer is a broken set-up, not a skip.
    import skfuzzy

    return skfuzzy


def test_set_shapes_are_skfuzzys(skfuzzy: Any) -> None:
    spec = extended_spec()
    fc = FuzzyController(spec)
    for var, vs in spec.inputs.items():
        lo, hi = vs.range
        x = np.concatenate([np.linspace(lo, hi, 401), [lo - 50.0, hi + 50.0, -1e3, 1e3]])
        for name, s in vs.sets.items():
            ours = np.array([fc.membership(var, name, float(v)) for v in x])
            assert np.max(np.abs(ours - sk_set(s, x))) < 1e-12, (var, name)
    for k, o in enumerate(OUTPUTS):
        x = fc.grid(o)
        for i, s in enumerate(spec.outputs[o].sets.values()):
            assert np.max(np.abs(fc._sampled[k][i] - sk_set(s, x))) < 1e-12, (o, i)


def test_our_quadrature_against_skfuzzy_defuzz_exactly(skfuzzy: Any) -> None:
    # skfuzzy.defuzz(..., 'centroid') integrates the piecewise-linear interpolant exactly;
    # per segment its moment differs from the trapezoid's by -h^2 (y2 - y1) / 6, which
    # telescopes: centroid_sk = centroid_trap - h^2 (y_last - y_first) / (6 area). So on
    # the SAME sampled curve the two must agree to rounding after that known correction.
    fc = FuzzyController(extended_spec(), method="centroid", grid_points=GRID)
    for q, x in cases(40, seed=7):
        aggs = fc.aggregate(q, **x)
        outs = fc.evaluate(q, **x)
        for k, o in enumerate(OUTPUTS):
            grid, agg = fc.grid(o), aggs[k]
            h = grid[1] - grid[0]
            area = float(np.sum(agg) * h - 0.5 * h * (agg[0] + agg[-1]))
            if area == 0.0:
                assert outs[k] == 0.0
                continue
            ours = centroid(grid, agg)
            assert outs[k] == pytest.approx(ours, abs=1e-12)
            theirs = float(skfuzzy.defuzz(grid, agg, "centroid"))
            corrected = ours - h * h * (agg[-1] - agg[0]) / (6.0 * area)
            assert theirs == pytest.approx(corrected, abs=1e-9), (o, q)


@pytest.mark.parametrize("which", ["default", "extended"])
def test_centroid_agrees_with_skfuzzy_control_system(skfuzzy: Any, which: str) -> None:
    spec = load_rule_base(DEFAULT_RULES) if which == "default" else extended_spec()
    ours = FuzzyController(spec, method="centroid", grid_points=GRID)
    ref = FuzzyController(spec, method="centroid", grid_points=REF_GRID)
    peer = SkfuzzyPeer(spec)
    worst_ours = worst_peer = 0.0
    for q, x in cases(40, seed=11):
        want = ref.evaluate(q, **x)
        got = ours.evaluate(q, **x)
        sk = peer.evaluate(q, x)
        for k in range(3):
            worst_ours = max(worst_ours, abs(got[k] - want[k]))
            worst_peer = max(worst_peer, abs(sk[k] - want[k]))
            assert got[k] == pytest.approx(want[k], abs=QUAD_TOL), (OUTPUTS[k], q, x)
            assert sk[k] == pytest.approx(want[k], abs=QUAD_TOL), (OUTPUTS[k], q, x)
    # Both converge: errors are small but real (not a trivially equal comparison).
    assert 1e-7 < worst_ours < QUAD_TOL and 1e-7 < worst_peer < QUAD_TOL
    assert math.isfinite(worst_ours + worst_peer)


def test_coarse_grid_error_scales_as_h_squared(skfuzzy: Any) -> None:
    # The tolerance argument rests on second-order convergence: check it for ours.
    spec = load_rule_base(DEFAULT_RULES)
    ref = FuzzyController(spec, method="centroid", grid_points=REF_GRID)
    errs = []
    for n in (601, 2001):
        fc = FuzzyController(spec, method="centroid", grid_points=n)
        errs.append(
            max(
                abs(a - b)
                for q, x in cases(20, seed=3)
                for a, b in zip(fc.evaluate(q, **x), ref.evaluate(q, **x), strict=True)
            )
        )
    ratio = errs[0] / errs[1]
    assert 6.0 < ratio < 20.0, errs  # (2000/600)^2 = 11.1
