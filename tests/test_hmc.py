"""Tests of the hidden Markov chain (services.planner.hmc, SPEC section 4)."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.hmc import STATES, MarkovPredictor, most_likely

SONARS = ("F", "B", "L", "R", "D", "U")

# A range that may or may not be an echo: in range, below min, at/over max, junk.
range_value = st.one_of(
    st.none(),
    st.floats(0.0, 6.0),
    st.sampled_from([0.05, 4.999, 5.0, -1.0, math.nan, math.inf, -math.inf]),
)
ranges_dict = st.dictionaries(st.sampled_from(SONARS), range_value)
echo_range = st.floats(0.05, 4.99)  # always an echo with the default limits
echo_dict = st.dictionaries(st.sampled_from(SONARS), echo_range)
q_vector = st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7).filter(lambda v: sum(v) > 1e-6)
dt_value = st.one_of(st.none(), st.floats(0.0, 3.0))


def assert_probability(q: np.ndarray) -> None:
    assert q.shape == (7,)
    assert np.all(np.isfinite(q))
    assert np.all(q >= 0.0)
    assert np.all(q <= 1.0 + 1e-15)
    assert abs(q.sum() - 1.0) <= 1e-12


def test_states_order() -> None:
    assert STATES == ("S", "F", "B", "L", "R", "D", "U")


# -- the source's worked-example style: one P and one step by hand ------------------------


def test_hand_computed_matrix_and_step() -> None:
    """Front at 0.25 m, up at 0.3 m, nothing else, lambda = 1, from q = 0.99 forward.

    e_F = exp(-0.25) = 0.7788007830714049, e_U = exp(-0.3) = 0.7408182206817179,
    p_A = (e_F + e_U) / 6 = 0.2532698339588538. Rows: S all p_A; F: diagonal 1 - e_F,
    off-diagonal e_B = 0; B: off-diagonal e_F, diagonal 1 - e_B = 1; L, R: identity rows;
    D: off-diagonal e_U, diagonal 1 - e_D = 1; U: diagonal 1 - e_U, off-diagonal e_D = 0.
    P q for q = 0.99 e_F is 0.99 times column F: (p_A, 1 - e_F, e_F, 0, 0, e_U, 0), whose
    sum is 0.99 (p_A + 1 + e_U) = 0.99 * 1.9940880546405717.
    """
    eF, eU, pA = 0.7788007830714049, 0.7408182206817179, 0.2532698339588538
    P_hand = np.array(
        [
            [pA, pA, pA, pA, pA, pA, pA],
            [0.0, 1 - eF, 0.0, 0.0, 0.0, 0.0, 0.0],
            [eF, eF, 1.0, eF, eF, eF, eF],
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [eU, eU, eU, eU, eU, 1.0, eU],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1 - eU],
        ]
    )
    mp = MarkovPredictor(beta=0.0)
    P = mp.transition_matrix({"F": 0.25, "U": 0.3})
    np.testing.assert_allclose(P, P_hand, rtol=0, atol=1e-12)

    q = mp.step({"F": 0.25, "U": 0.3}, q=[0, 0.99, 0, 0, 0, 0, 0])
    expected = [
        0.12701035612216477,  # S = p_A / 1.99408...
        0.11092750714484652,  # F = (1 - e_F) / 1.99408...
        0.39055486103485104,  # B = e_F / 1.99408...
        0.0,
        0.0,
        0.3715072756981377,  # D = e_U / 1.99408...: a close surface pushes "sink"
        0.0,
    ]
    np.testing.assert_allclose(q, expected, rtol=0, atol=1e-12)
    assert most_likely(q) == ("B", "D")
    np.testing.assert_allclose(mp.q, expected, rtol=0, atol=1e-12)  # q became the state


def test_sink_row_uses_up_sonar_everywhere_off_diagonal() -> None:
    """The source misprints one entry of row q5; per SPEC every off-diagonal one is e_U."""
    P = MarkovPredictor().transition_matrix({"U": 1.0, "D": 2.0})
    eU, eD = math.exp(-1.0), math.exp(-2.0)
    row = P[5]
    assert row[5] == pytest.approx(1 - eD, abs=1e-15)
    np.testing.assert_allclose(np.delete(row, 5), eU, rtol=0, atol=1e-15)


def test_lambda_per_sonar_and_clamp() -> None:
    mp = MarkovPredictor(lam={"F": 2.0, "B": 0.5})
    e = mp.echoes({"F": 1.0, "B": 1.0, "L": 1.0})
    assert e[0] == pytest.approx(2.0 * math.exp(-2.0), abs=1e-15)
    assert e[1] == pytest.approx(0.5 * math.exp(-0.5), abs=1e-15)
    assert e[2] == pytest.approx(math.exp(-1.0), abs=1e-15)  # unlisted letters keep 1.0
    # lambda = 2 at 0.1 m: 2 exp(-0.2) = 1.64 would make 1 - e negative; clamped to 1.
    assert mp.echoes({"F": 0.1})[0] == 1.0


def test_no_echo_cases() -> None:
    mp = MarkovPredictor(min_range=0.05, max_range=5.0)
    junk = [None, 0.049, 5.0, 7.0, -1.0, math.nan, math.inf]
    for s in junk:
        assert mp.echoes({"F": s}) == [0.0] * 6, s
    assert mp.echoes({"F": 0.05})[0] == pytest.approx(math.exp(-0.05), abs=1e-15)
    assert mp.echoes([1.0, None, None, None, None, None])[0] == pytest.approx(math.exp(-1.0))


def test_bad_inputs_name_the_problem() -> None:
    with pytest.raises(ValueError, match=r"beta=2\.0"):
        MarkovPredictor(beta=2.0)
    with pytest.raises(ValueError, match=r"lam\[B\]=-1.0"):
        MarkovPredictor(lam={"B": -1.0})
    with pytest.raises(ValueError, match="'X'"):
        MarkovPredictor(lam={"X": 1.0})
    with pytest.raises(ValueError, match="'Q'"):
        MarkovPredictor(nominal="Q")
    mp = MarkovPredictor()
    with pytest.raises(ValueError, match="'front'"):
        mp.step({"front": 1.0})
    with pytest.raises(ValueError, match=r"dt=-0\.1"):
        mp.step({}, dt=-0.1)
    with pytest.raises(ValueError, match=r"q\[B\]=-0.5"):
        mp.step({}, q=[0, 1, -0.5, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="7 entries"):
        mp.step({}, q=[1, 0, 0])


# -- properties ---------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(ranges_dict, q_vector, st.floats(0.0, 1.0), dt_value, st.sampled_from(STATES))
def test_every_output_is_a_probability_vector(
    ranges: dict[str, float | None], q: list[float], beta: float, dt: float | None, nom: str
) -> None:
    mp = MarkovPredictor(beta=beta, nominal=nom)
    out = mp.step(ranges, q=q, dt=dt)
    assert_probability(out)
    for _ in range(3):  # and it stays one when continued from its own state
        assert_probability(mp.step(ranges, dt=dt))


@settings(max_examples=200, deadline=None)
@given(ranges_dict, q_vector, dt_value)
def test_step_is_P_q_over_its_sum(
    ranges: dict[str, float | None], q: list[float], dt: float | None
) -> None:
    """The structured step equals the matrix form of SPEC 4 to 1e-12 (beta = 0)."""
    mp = MarkovPredictor(beta=0.0)
    P = mp.transition_matrix(ranges, dt=dt)
    qa = np.array(q)
    pq = P @ qa
    if not pq.sum() > 0:  # the guard's case, tested on its own
        return
    np.testing.assert_allclose(mp.step(ranges, q=q, dt=dt), pq / pq.sum(), rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(q_vector, st.floats(0.001, 3.0), st.floats(0.1, 10.0))
def test_no_echo_leaves_q_unchanged(q: list[float], dt: float, T: float) -> None:
    """With no echo anywhere and beta = 0, P is the identity on q1..q6 and 0 in the stop
    row: q without stop mass never changes, in both step forms. Stop mass is removed: the
    source step drops it at once, the rate-independent one scales it by 1 - min(dt/T, 1).
    """
    mp = MarkovPredictor(beta=0.0, T=T)
    moving = [0.0, *q[1:]]
    if sum(moving) <= 1e-6:
        return
    ref = np.array(moving) / sum(moving)
    for ranges in ({}, dict.fromkeys(SONARS), dict.fromkeys(SONARS, 5.0)):
        np.testing.assert_allclose(mp.step(ranges, q=moving), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mp.step(ranges, q=moving, dt=dt), ref, rtol=0, atol=1e-12)
    a = min(dt / T, 1.0)
    with_stop = np.array([(1 - a) * q[0], *q[1:]])
    np.testing.assert_allclose(
        mp.step({}, q=q, dt=dt), with_stop / with_stop.sum(), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(mp.step({}, q=q), ref, rtol=0, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(q_vector, st.floats(0.05, 1.0), st.one_of(st.none(), st.floats(1e-3, 3.0)))
def test_close_obstacle_ahead_raises_backward(q: list[float], s: float, dt: float | None) -> None:
    """Front echo at s <= 1 m alone raises q_B whenever q_B < 2/3.

    Derivation (sum q = 1, e = e_F > 0): (P q)_B = q_B + e (1 - q_B) and
    sum(P q) <= 1 + e/6 + e (1 - q_B), so q_B grows if 1 - q_B > q_B (7/6 - q_B), i.e.
    q_B^2 - 13/6 q_B + 1 > 0, i.e. q_B < 2/3. (Above it the stop row's e/6 can take more
    than backward gains.) The rate-independent form has the same condition.
    """
    qa = np.array(q) / sum(q)
    if qa[2] >= 2 / 3 - 1e-6:
        return
    out = MarkovPredictor(beta=0.0).step({"F": s}, q=q, dt=dt)
    assert out[2] > qa[2]


def test_obstacle_ahead_makes_backward_most_likely() -> None:
    mp = MarkovPredictor(beta=0.0)
    for _ in range(5):
        q = mp.step({"F": 0.5})
    assert most_likely(q)[0] == "B"
    assert q[2] > 0.8


@settings(max_examples=100, deadline=None)
@given(ranges_dict, q_vector, st.floats(0.0, 1.0), st.floats(0.1, 5.0))
def test_dt_equal_T_is_one_source_step(
    ranges: dict[str, float | None], q: list[float], beta: float, T: float
) -> None:
    """P_dt with dt = T is P, and beta_eff = beta: the two forms coincide."""
    a = MarkovPredictor(beta=beta, T=T).step(ranges, q=q)
    b = MarkovPredictor(beta=beta, T=T).step(ranges, q=q, dt=T)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(q_vector, st.floats(0.0, 1.0), st.floats(0.001, 0.5), st.sampled_from(STATES[1:]))
def test_beta_blend_is_rate_independent(q: list[float], beta: float, dt: float, nom: str) -> None:
    """Without echoes and stop mass, two cycles of dt blend exactly as one of 2 dt:
    (1 - beta_eff(dt))^2 = (1 - beta)^(2 dt / T) = 1 - beta_eff(2 dt)."""
    moving = [0.0, *q[1:]]
    if sum(moving) <= 1e-6:
        return
    two = MarkovPredictor(beta=beta, nominal=nom)
    two.reset(moving)
    two.step({}, dt=dt)
    one = MarkovPredictor(beta=beta, nominal=nom)
    one.reset(moving)
    np.testing.assert_allclose(two.step({}, dt=dt), one.step({}, dt=2 * dt), rtol=0, atol=1e-12)


def test_beta_returns_to_nominal() -> None:
    """q_F = 1 - (1 - beta)^(t/T) (1 - q_F(0)) without echoes: 0.5 reached at
    t = T ln 0.5 / ln(1 - beta) = 13.51 s for beta = 0.05, T = 1 s."""
    mp = MarkovPredictor(beta=0.05, T=1.0)
    mp.reset([0, 0, 1, 0, 0, 0, 0])
    t, dt = 0.0, 0.02
    while mp.q[1] <= 0.5:
        mp.step({}, dt=dt)
        t += dt
    assert t == pytest.approx(math.log(0.5) / math.log(0.95), abs=dt)
    assert mp.most_likely() == ("F", "B")


def _schedule_strategy() -> st.SearchStrategy[list[dict[str, float | None]]]:
    return st.lists(
        st.dictionaries(st.sampled_from(SONARS), st.one_of(st.none(), st.floats(0.05, 6.0))),
        min_size=1,
        max_size=60,
    )


def _run_at(rate_hz: int, schedule: list[dict[str, float | None]], beta: float) -> np.ndarray:
    """q at every 0.1 s, ranges held for each 0.1 s slot of the schedule."""
    mp = MarkovPredictor(beta=beta, T=1.0)
    per_slot = rate_hz // 10
    out = []
    for ranges in schedule:
        for _ in range(per_slot):
            q = mp.step(ranges, dt=1.0 / rate_hz)
        out.append(q)
    return np.array(out)


# Both rates are first-order (Euler-like) discretisations of one flow,
# dq/dt = (P q - sum(P q) q) / T - ln(1/(1-beta)) (q - e_nominal) / T: a step is
# N(q + h (P q - q)) = q + h (P q - s q) + O(h^2) with h = dt / T, and the beta blend is
# exact at any h. So at a common time the two trajectories differ by ~ K (h_20 - h_50).
# A priori bounds on K are loose (column sums of P reach 6, so |s - 1| <= 5), so K was
# measured: over 1200 random schedules (0.1 s slots, beta 0, 0.05, 0.3) the largest
# difference was 0.0054, and the adversarial schedule below (every sonar at 0.05 m,
# alternating with no echo every 0.1 s) gives 0.0112, i.e. K <= 0.37; both halve when both
# dt halve. The tolerance takes K = 0.7: 0.7 * (1/20 - 1/50) s / T = 0.021.
RATE_TOL = 0.7 * (1 / 20 - 1 / 50) / 1.0


@settings(max_examples=150, deadline=None)
@given(_schedule_strategy(), st.sampled_from([0.0, 0.05, 0.3]))
def test_same_trajectory_at_20_and_50_hz(
    schedule: list[dict[str, float | None]], beta: float
) -> None:
    q20 = _run_at(20, schedule, beta)
    q50 = _run_at(50, schedule, beta)
    assert np.max(np.abs(q20 - q50)) <= RATE_TOL


def test_rate_difference_is_first_order() -> None:
    closest: dict[str, float | None] = dict.fromkeys(SONARS, 0.05)
    slots: list[dict[str, float | None]] = [{"F": 0.8, "L": 1.5}, {"R": 0.6}, {}, {"D": 0.3}]
    mixed = [r for r in slots for _ in range(10)]
    cases: list[tuple[list[dict[str, float | None]], float, float]] = [
        (mixed, 0.05, 5e-4),
        ([closest, {}] * 30, 0.0, 0.005),
    ]
    for schedule, beta, low in cases:
        d1 = np.max(np.abs(_run_at(20, schedule, beta) - _run_at(50, schedule, beta)))
        d2 = np.max(np.abs(_run_at(40, schedule, beta) - _run_at(100, schedule, beta)))
        assert low < d1 <= RATE_TOL
        assert d2 / d1 == pytest.approx(0.5, abs=0.1)  # first order in dt
    # the source's step per cycle is not rate-independent at all
    src20 = MarkovPredictor()
    src50 = MarkovPredictor()
    for _ in range(20):  # 1 s of an obstacle 2.5 m ahead
        a = src20.step({"F": 2.5})
    for _ in range(50):
        b = src50.step({"F": 2.5})
    assert abs(a[2] - b[2]) > 0.1


# -- guard, most_likely, reset ------------------------------------------------------------


def test_guard_resets_on_zero(caplog: pytest.LogCaptureFixture) -> None:
    """All mass in stop and no echo: the source step gives P q = 0."""
    mp = MarkovPredictor(nominal="F")
    with caplog.at_level(logging.WARNING, logger="services.planner.hmc"):
        q = mp.step({}, q=[1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(q, [0, 1, 0, 0, 0, 0, 0])
    assert mp.resets == 1
    assert "reset to nominal F" in caplog.text


def test_guard_resets_on_non_finite(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(MarkovPredictor, "echoes", lambda self, r: [math.nan] * 6)
    mp = MarkovPredictor(nominal="L")
    with caplog.at_level(logging.WARNING, logger="services.planner.hmc"):
        q = mp.step({"F": 1.0}, dt=0.02)
    np.testing.assert_array_equal(q, [0, 0, 0, 1, 0, 0, 0])
    assert mp.resets == 1
    assert "nan" in caplog.text


def test_most_likely_ties_are_deterministic() -> None:
    assert most_likely([1 / 7] * 7) == ("S", "F")
    assert most_likely([0, 0.5, 0.5, 0, 0, 0, 0]) == ("F", "B")
    assert most_likely([0, 0, 0.4, 0, 0.4, 0.2, 0]) == ("B", "R")
    assert most_likely([0, 0, 0, 0, 0, 0, 1]) == ("U", "S")


@given(st.lists(st.sampled_from([0.0, 0.1, 0.25, 0.5]), min_size=7, max_size=7))
def test_most_likely_matches_a_stable_sort(q: list[float]) -> None:
    order = sorted(range(7), key=lambda i: (-q[i], i))
    assert most_likely(q) == (STATES[order[0]], STATES[order[1]])


def test_reset_and_state() -> None:
    mp = MarkovPredictor(nominal="D")
    np.testing.assert_array_equal(mp.q, [0, 0, 0, 0, 0, 1, 0])
    mp.reset([0, 2, 2, 0, 0, 0, 0])
    np.testing.assert_array_equal(mp.q, [0, 0.5, 0.5, 0, 0, 0, 0])
    mp.step({"F": 1.0})
    mp.reset()
    np.testing.assert_array_equal(mp.q, [0, 0, 0, 0, 0, 1, 0])
    q = mp.q
    q[0] = 5.0  # a copy: the state is not aliased
    assert mp.q[0] == 0.0


def test_step_results_are_not_aliased() -> None:
    mp = MarkovPredictor(beta=0.1)
    a = mp.step({"F": 1.0})
    b = mp.step({"F": 1.0})
    assert a is not b
    assert not np.array_equal(a, b)


def test_from_config() -> None:
    from services.planner.config import ChainSection

    chain = ChainSection(lam={"F": 0.5}, beta=0.2, T=2.0, max_range=4.0, min_range=0.1)
    mp = MarkovPredictor.from_config(chain, nominal="R")
    assert mp.beta == 0.2
    assert mp.T == 2.0
    assert mp.nominal == "R"
    assert mp.lam == {"F": 0.5, "B": 1.0, "L": 1.0, "R": 1.0, "D": 1.0, "U": 1.0}
    assert (mp.min_range, mp.max_range) == (0.1, 4.0)
