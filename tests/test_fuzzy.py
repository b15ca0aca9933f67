"""Fuzzy motion controller (SPEC 5): hand-worked rules, blending, validation, properties."""

from __future__ import annotations

import copy
import itertools
import math
import tomllib
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.fuzzy import (
    DEFAULT_RULES,
    INPUTS,
    OUTPUTS,
    STATES,
    FuzzyController,
    RuleBaseError,
    centroid,
    parse_rule_base,
    top_two,
)

RAW: dict[str, Any] = tomllib.loads(DEFAULT_RULES.read_text(encoding="utf-8"))
INV = FuzzyController.default()
CEN = FuzzyController.default(method="centroid")
TOL = 1e-12  # hand-worked inverse cases: same formulas in floating point


def q_of(**p: float) -> list[float]:
    """A q vector from probabilities by state letter (others 0)."""
    return [p.get(s, 0.0) for s in STATES]


def extended_raw() -> dict[str, Any]:
    """The default rule base plus rules that test every other input (and a q1 = any)."""
    raw = copy.deepcopy(RAW)
    raw["rules"] += [
        {"name": "deep: rise a little", "q1": "any", "when": {"depth": "deep"},
         "then": {"ballast": "slow+"}},
        {"name": "already fast", "q1": "F", "when": {"v": "pfast"},
         "then": {"thrust": "medium+"}},
        {"name": "turning hard left", "q1": "L", "when": {"yaw_rate": "fastL", "v": "normal"},
         "then": {"steer": "slow-"}},
        {"name": "nose diving near the top", "q1": "any", "q2": "F",
         "when": {"pitch_rate": "steepDesc", "depth": "shallow"},
         "then": {"ballast": "medium+", "thrust": "slow-"}},
    ]  # fmt: skip
    return raw


EXT_INV = FuzzyController(parse_rule_base(extended_raw()), method="inverse")
EXT_CEN = FuzzyController(parse_rule_base(extended_raw()), method="centroid")


# ------------------------------------------------------------------ hand-worked cases


def test_rule_4_alone_inverts_the_fast_plus_sigmoid() -> None:
    # q1 = F (0.8), q2 = D (0.2): no "F, D" rule, so rule 4 fires alone with w = 0.8.
    t, s, b = INV.evaluate(q_of(F=0.8, D=0.2), v=0.1, depth=0.8)
    assert t == pytest.approx(20.0 + math.log(0.8 / 0.2) / 0.5, abs=TOL)  # 22.7726 rad/s
    assert (s, b) == (0.0, 0.0)  # stop sets give exactly 0


def test_rule_10_alone_inverts_gaussians_toward_zero() -> None:
    # q1 = L (0.7), q2 = U: rule 10 only: thrust slow+ (5, 2), steer medium- (-12, 3).
    w = 0.7
    t, s, b = INV.evaluate(q_of(L=w, U=0.3))
    assert t == pytest.approx(5.0 - 2.0 * math.sqrt(-2.0 * math.log(w)), abs=TOL)  # 3.311
    assert s == pytest.approx(-12.0 + 3.0 * math.sqrt(-2.0 * math.log(w)), abs=TOL)  # -9.467
    assert b == 0.0


def test_rule_5_blends_with_rule_4_by_strength() -> None:
    # q1 = F (0.6), q2 = S (0.3): rule 4 w = 0.6 (fast+), rule 5 w = min(0.6, 0.3) (stop, 0).
    x4 = 20.0 + math.log(0.6 / 0.4) / 0.5
    t, s, b = INV.evaluate(q_of(F=0.6, S=0.3, B=0.1))
    assert t == pytest.approx((0.6 * x4 + 0.3 * 0.0) / (0.6 + 0.3), abs=TOL)  # 14.54
    assert (s, b) == (0.0, 0.0)


def test_rule_5_gains_weight_as_stop_grows_behind_forward() -> None:
    thrusts = [INV.evaluate(q_of(F=0.55, S=qs, B=0.45 - qs))[0] for qs in (0.25, 0.3, 0.4, 0.44)]
    assert all(a > b for a, b in itertools.pairwise(thrusts))
    # ... and has no weight while q_S is 0 (then B is second: no "F, B" rule).
    assert INV.evaluate(q_of(F=0.55, B=0.45))[0] == pytest.approx(
        20.0 + math.log(0.55 / 0.45) / 0.5, abs=TOL
    )


def test_specific_rule_with_tie_broken_to_lower_index_and_clamped_at_zero() -> None:
    # q_S ties with F, B, R, D at 0.01: S (lowest index) is second, so rule 11 fires with
    # w = 0.01 next to rule 10 (w = 0.95). Rule 11's steer slow- (-5, 2) at w = 0.01 would
    # cross zero (-5 + 2 sqrt(-2 ln 0.01) = +1.07): it is held at 0.
    q = [0.01, 0.01, 0.01, 0.95, 0.01, 0.01, 0.0]
    assert top_two(q) == (3, 0)
    r = math.sqrt(-2.0 * math.log(0.95))
    t, s, b = INV.evaluate(q)
    assert t == pytest.approx((0.95 * (5.0 - 2.0 * r) + 0.01 * 0.0) / 0.96, abs=TOL)
    assert s == pytest.approx((0.95 * (-12.0 + 3.0 * r) + 0.01 * 0.0) / 0.96, abs=TOL)
    assert b == 0.0


def test_full_strength_and_vanishing_strength_stay_finite() -> None:
    # w = 1: the sigmoid inverse is at infinity, clipped to the range end.
    assert INV.evaluate(q_of(F=1.0)) == (30.0, 0.0, 0.0)
    assert INV.evaluate(q_of(B=1.0)) == (-30.0, 0.0, 0.0)
    assert INV.evaluate(q_of(D=1.0)) == (0.0, 0.0, -30.0)
    # w -> 0 (rule 6 with q_L = 1e-300 and 5e-324): no inf/nan, rule 4 dominates.
    for tiny in (1e-300, 5e-324):
        t, s, _ = INV.evaluate(q_of(F=0.9, L=tiny))
        assert t == pytest.approx(20.0 + math.log(9.0) / 0.5, abs=1e-9)
        assert math.isfinite(s) and abs(s) < 1e-250
    for fc in (INV, CEN):
        out = fc.evaluate(q_of(U=1.0))
        assert all(math.isfinite(x) for x in out)


def test_nothing_fires_gives_stop() -> None:
    for fc in (INV, CEN):
        assert fc.evaluate([0.0] * 7) == (0.0, 0.0, 0.0)
    # A rule base whose only rule needs q1 = F: with S most likely nothing fires; with F
    # most likely, the outputs it leaves unset are 0 too.
    raw = copy.deepcopy(RAW)
    raw["rules"] = [{"q1": "F", "then": {"thrust": "fast+"}}]
    for method in ("inverse", "centroid"):
        fc = FuzzyController(parse_rule_base(raw), method=method)
        assert fc.evaluate(q_of(S=0.7, F=0.3)) == (0.0, 0.0, 0.0)
        t, s, b = fc.evaluate(q_of(S=0.3, F=0.7))
        assert t > 15.0 and (s, b) == (0.0, 0.0)


def test_input_clause_takes_the_minimum() -> None:
    # "already fast": q1 = F and v pfast (sigmoid c = 0.5, a = 15), thrust medium+.
    v = 0.55
    mu = 1.0 / (1.0 + math.exp(-15.0 * (v - 0.5)))  # 0.679
    w4, wx = 0.9, min(0.9, mu)
    x4 = 20.0 + math.log(w4 / (1.0 - w4)) / 0.5
    xx = 12.0 - 3.0 * math.sqrt(-2.0 * math.log(wx))
    t, _, _ = EXT_INV.evaluate(q_of(F=0.9, D=0.1), v=v, depth=1.0)
    assert t == pytest.approx((w4 * x4 + wx * xx) / (w4 + wx), abs=TOL)
    assert EXT_INV.membership("v", "pfast", v) == pytest.approx(mu, abs=1e-15)


def test_left_and_right_are_mirror_images() -> None:
    for fc in (INV, CEN):
        for p in (0.6, 0.7, 0.99):  # L or R most likely: rule 6 (F, L) has no mirror
            lt, ls, lb = fc.evaluate(q_of(L=p, F=1 - p))
            rt, rs, rb = fc.evaluate(q_of(R=p, F=1 - p))
            assert lt == pytest.approx(rt, abs=1e-9)
            assert ls == pytest.approx(-rs, abs=1e-9)
            assert ls < 0.0  # negative steer turns left (SPEC 5)
            assert lb == pytest.approx(0.0, abs=1e-12) and rb == pytest.approx(0.0, abs=1e-12)


def test_centroid_of_one_set_is_its_mean_and_trapezoid_weights() -> None:
    # A symmetric Gaussian well inside the range: centroid = its mean (quadrature 1e-9).
    x = np.linspace(-30.0, 30.0, 2001)
    assert centroid(x, np.exp(-((x - 5.0) ** 2) / 8.0)) == pytest.approx(5.0, abs=1e-9)
    # A constant 1 on [0, 1]: trapezoid gives 0.5 exactly; plain sums would too, but a
    # ramp mu = x on [0, 1] has centroid 2/3: trapezoid error is dx^2/(6*...) ~ 1e-7 here.
    x1 = np.linspace(0.0, 1.0, 1001)
    assert centroid(x1, np.ones_like(x1)) == pytest.approx(0.5, abs=1e-15)
    assert centroid(x1, x1) == pytest.approx(2.0 / 3.0, abs=1e-6)
    assert centroid(x1, np.zeros_like(x1)) == 0.0


def test_centroid_one_rule_against_direct_quadrature() -> None:
    # Rule 4 alone, w = 0.8: thrust = centroid of min(fast+, 0.8) max min(.,0) ...; steer
    # and ballast = centroid of min(stop, 0.8) = 0 by symmetry.
    t, s, b = CEN.evaluate(q_of(F=0.8, D=0.2))
    x = np.linspace(-30.0, 30.0, 200001)
    mu = np.minimum(1.0 / (1.0 + np.exp(-0.5 * (x - 20.0))), 0.8)
    assert t == pytest.approx(float(np.trapezoid(mu * x, x) / np.trapezoid(mu, x)), abs=2e-4)
    assert s == pytest.approx(0.0, abs=1e-12) and b == pytest.approx(0.0, abs=1e-12)


def test_default_rule_base_is_the_spec_table() -> None:
    table = {  # SPEC 5: (q1, q2, thrust, steer, ballast)
        1: ("S", "any", "stop", "stop", "stop"), 2: ("S", "F", "stop", "stop", "stop"),
        3: ("S", "B", "stop", "stop", "stop"), 4: ("F", "any", "fast+", "stop", "stop"),
        5: ("F", "S", "stop", "stop", "stop"), 6: ("F", "L", "fast+", "fast-", "stop"),
        7: ("B", "any", "fast-", "stop", "stop"), 8: ("B", "S", "stop", "stop", "stop"),
        9: ("B", "L", "fast-", "fast-", "stop"), 10: ("L", "any", "slow+", "medium-", "stop"),
        11: ("L", "S", "stop", "slow-", "stop"), 12: ("L", "F", "medium+", "fast-", "stop"),
        13: ("R", "any", "slow+", "medium+", "stop"), 14: ("R", "S", "stop", "slow+", "stop"),
        15: ("R", "F", "medium+", "fast+", "stop"), 16: ("D", "any", "stop", "stop", "fast-"),
        17: ("D", "F", "medium+", "stop", "fast-"), 18: ("D", "B", "medium-", "stop", "medium-"),
        19: ("U", "any", "stop", "stop", "fast+"), 20: ("U", "F", "medium+", "stop", "fast+"),
        21: ("U", "B", "medium-", "stop", "medium+"),
    }  # fmt: skip
    assert len(INV.rules) == 21
    for r in INV.rules:
        assert (r.q1, r.q2, *(r.then[o] for o in OUTPUTS)) == table[r.index]
        assert not r.when
    sets = {n: list(v["sets"]) for n, v in RAW["inputs"].items()}
    assert sets == {
        "v": ["nfast", "nslow", "normal", "pslow", "pfast"],
        "depth": ["shallow", "intermediate", "deep"],
        "yaw_rate": ["fastR", "slowR", "straight", "slowL", "fastL"],
        "pitch_rate": ["steepDesc", "modDown", "gentle", "modUp", "steepAsc"],
    }
    for o in OUTPUTS:
        assert list(RAW["outputs"][o]["sets"]) == [
            "fast-", "medium-", "slow-", "stop", "slow+", "medium+", "fast+"
        ]  # fmt: skip
        assert RAW["outputs"][o]["range"] == [-30.0, 30.0]


def test_from_file_and_from_config(tmp_path: Any) -> None:
    from services.planner.config import FuzzySection

    path = tmp_path / "mine.toml"
    path.write_text(tomli_w.dumps(extended_raw()), encoding="utf-8")
    fc = FuzzyController.from_file(path, method="centroid")
    assert len(fc.rules) == 25 and fc.method == "centroid"
    cfg = FuzzyController.from_config(FuzzySection(method="centroid", rules=path))
    q = q_of(F=0.7, S=0.3)
    assert cfg.evaluate(q, v=0.6, depth=1.8) == fc.evaluate(q, v=0.6, depth=1.8)
    default = FuzzyController.from_config(FuzzySection())
    assert default.method == "inverse" and default.evaluate(q) == INV.evaluate(q)
    with pytest.raises(ValueError, match="'simple'"):
        FuzzyController.default(method="simple")  # type: ignore[arg-type]


# ------------------------------------------------------------------ validation errors


def _error(mutate: Any) -> str:
    raw = copy.deepcopy(RAW)
    mutate(raw)
    with pytest.raises(RuleBaseError) as exc:
        parse_rule_base(raw, "user.toml")
    return str(exc.value)


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda r: r["rules"][5]["then"].update(steer="fastest-"),
         ["rule 6", "forward, left next", "'fastest-'", "steer"]),
        (lambda r: r["rules"][5].update(when={"speed": "pfast"}), ["rule 6", "'speed'"]),
        (lambda r: r["rules"][5].update(when={"v": "quick"}), ["rule 6", "'quick'", "'v'"]),
        (lambda r: r["rules"][0].update(q1="X"), ["rule 1", "'stop'", "'X'", "q1"]),
        (lambda r: r["rules"][1].update(q2="forward"), ["rule 2", "'forward'", "q2"]),
        (lambda r: r["rules"][1].update(q2="S"), ["rule 2", "'S'", "never fire"]),
        (lambda r: r["rules"][3].update(thrust="stop"), ["rule 4", "'forward'", "'thrust'"]),
        (lambda r: r["rules"][3]["then"].update(rudder="stop"), ["rule 4", "'rudder'"]),
        (lambda r: r["rules"][3].update(then={}), ["rule 4", "no output"]),
        (lambda r: r["rules"][3].update(when={"thrust": "stop"}), ["rule 4", "'thrust'"]),
        (lambda r: r["inputs"]["v"]["sets"]["nslow"].update(sigma=-0.1),
         ["'v'", "'nslow'", "sigma", "-0.1"]),
        (lambda r: r["inputs"]["v"]["sets"]["nslow"].update(sigma=0.0), ["'nslow'", "sigma"]),
        (lambda r: r["outputs"]["thrust"]["sets"]["fast+"].update(a=0.0),
         ["'thrust'", "'fast+'", "slope a"]),
        (lambda r: r["inputs"]["v"]["sets"]["pfast"].update(shape="triangle"),
         ["'pfast'", "'triangle'"]),
        (lambda r: r["inputs"]["depth"].update(range=[2.0, 0.0]), ["'depth'", "reversed"]),
        (lambda r: r["inputs"].update(speed=r["inputs"]["v"]), ["'speed'"]),
        (lambda r: r["outputs"].pop("ballast"), ["'ballast'", "missing"]),
        (lambda r: r.update(rules=[]), ["no rules"]),
    ],
)  # fmt: skip
def test_validation_names_the_rule_or_set_and_the_word(mutate: Any, words: list[str]) -> None:
    msg = _error(mutate)
    assert "user.toml" in msg
    for w in words:
        assert w in msg, (w, msg)


def test_file_errors_name_the_file(tmp_path: Any) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("version = 1\n[[rules]\n", encoding="utf-8")
    with pytest.raises(RuleBaseError, match=r"bad\.toml.*not valid TOML"):
        FuzzyController.from_file(bad)
    with pytest.raises(RuleBaseError, match=r"missing\.toml.*cannot read"):
        FuzzyController.from_file(tmp_path / "missing.toml")


# ------------------------------------------------------------------ reference model


def reference(raw: dict[str, Any], q: list[float], x: dict[str, float]) -> list[float]:
    """SPEC 5 inverse method written out plainly, independent of the compiled form."""
    order = sorted(range(7), key=lambda i: (-q[i], i))  # ties: lower index first
    i1, i2 = order[0], order[1]

    def mu(s: dict[str, Any], v: float) -> float:
        if math.isnan(v):
            return 0.0
        if s["shape"] == "sigmoid":
            t = s["a"] * (v - s["c"])
            return 1.0 / (1.0 + math.exp(-t)) if t > -700 else 0.0
        return math.exp(-((v - s["m"]) ** 2) / (2 * s["sigma"] ** 2))

    def inverse(s: dict[str, Any], w: float, lo: float, hi: float) -> float:
        if s["shape"] == "sigmoid":
            xx = (
                (math.inf if s["a"] > 0 else -math.inf)
                if w == 1.0
                else (s["c"] + math.log(w / (1 - w)) / s["a"])
            )
        else:
            m = s["m"]
            xx = m - math.copysign(1.0, m) * s["sigma"] * math.sqrt(-2 * math.log(w))
            xx = 0.0 if m == 0.0 else max(xx, 0.0) if m > 0 else min(xx, 0.0)
        return min(max(xx, lo), hi)

    num = {o: 0.0 for o in OUTPUTS}
    den = {o: 0.0 for o in OUTPUTS}
    for r in raw["rules"]:
        w = 1.0
        if r["q1"] != "any":
            w = min(w, q[i1] if STATES.index(r["q1"]) == i1 else 0.0)
        if r.get("q2", "any") != "any":
            w = min(w, q[i2] if STATES.index(r["q2"]) == i2 else 0.0)
        for var, word in r.get("when", {}).items():
            w = min(w, mu(raw["inputs"][var]["sets"][word], x[var]))
        if w <= 0.0:
            continue
        for o, word in r["then"].items():
            lo, hi = raw["outputs"][o]["range"]
            num[o] += w * inverse(raw["outputs"][o]["sets"][word], w, lo, hi)
            den[o] += w
    return [num[o] / den[o] if den[o] > 0 else 0.0 for o in OUTPUTS]  # fmt: skip


probabilities = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7).map(
    lambda p: [x / s for x in p] if (s := sum(p)) > 0 else p
)
any_input = st.floats(allow_nan=True, allow_infinity=True)
in_universe = st.floats(-1.0, 2.0)


@settings(max_examples=400, deadline=None)
@given(q=probabilities, v=in_universe, h=in_universe, y=in_universe, p=in_universe)
def test_compiled_inverse_equals_the_reference(
    q: list[float], v: float, h: float, y: float, p: float
) -> None:
    x = {"v": v, "depth": h, "yaw_rate": y, "pitch_rate": p}
    got = EXT_INV.evaluate(q, **x)
    want = reference(extended_raw(), q, x)
    assert got == pytest.approx(want, abs=1e-9)
    assert INV.evaluate(q, **x) == pytest.approx(reference(RAW, q, x), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(
    q=probabilities | st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7),
    v=any_input, h=any_input, y=any_input, p=any_input,
)  # fmt: skip
def test_outputs_stay_in_range_for_any_inputs(
    q: list[float], v: float, h: float, y: float, p: float
) -> None:
    for fc in (INV, CEN, EXT_INV, EXT_CEN):
        out = fc.evaluate(np.array(q), v=v, depth=h, yaw_rate=y, pitch_rate=p)
        assert all(math.isfinite(o) and -30.0 <= o <= 30.0 for o in out), (fc.method, out)


@settings(max_examples=300, deadline=None)
@given(x=any_input, q=probabilities)
def test_memberships_and_strengths_in_unit_interval(x: float, q: list[float]) -> None:
    for var in INPUTS:
        for name in RAW["inputs"][var]["sets"]:
            mu = EXT_INV.membership(var, name, x)
            assert 0.0 <= mu <= 1.0, (var, name, x, mu)
    w = EXT_INV.firing_strengths(q, v=x, depth=x, yaw_rate=x, pitch_rate=x)
    assert len(w) == 25 and all(0.0 <= s <= 1.0 for s in w)
    # Only rules whose q1 is the most likely state (or "any") can fire.
    i1, _ = top_two(q)
    for r, s in zip(EXT_INV.rules, w, strict=True):
        if r.q1 not in ("any", STATES[i1]):
            assert s == 0.0


@settings(max_examples=200, deadline=None)
@given(q=st.lists(st.sampled_from([0.0, 0.1, 0.2, 0.5]), min_size=7, max_size=7))
def test_tie_breaking_matches_the_chain(q: list[float]) -> None:
    from services.planner.hmc import most_likely

    i1, i2 = top_two(q)
    assert (STATES[i1], STATES[i2]) == most_likely(q)


def test_bad_q_is_rejected() -> None:
    with pytest.raises(ValueError, match="7 entries"):
        INV.evaluate([0.5, 0.5])
    with pytest.raises(ValueError, match="finite"):
        INV.evaluate([math.nan, 0.1, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        CEN.evaluate([0.1, math.nan, 0, 0, 0, 0, 0])
