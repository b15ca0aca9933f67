"""Tests of the mission layer (services.planner.mission) and the planner settings."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from pydantic import ValidationError

from services.planner.config import ChainSection, MissionSection, PlannerConfig
from services.planner.hmc import MarkovPredictor
from services.planner.mission import Mission, MissionOutput

# -- a small 2D kinematic model: enough to close the loop around the chain ----------------

Segment = tuple[float, float, float, float]


def ray(px: float, py: float, ang: float, walls: list[Segment], max_r: float = 5.0) -> float | None:
    """Range (m) along a ray to the nearest wall segment, None beyond max_r (no echo)."""
    dx, dy = math.cos(ang), math.sin(ang)
    best = math.inf
    for x1, y1, x2, y2 in walls:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        t = ((x1 - px) * ey - (y1 - py) * ex) / den
        u = ((x1 - px) * dy - (y1 - py) * dx) / den
        if t > 0 and 0 <= u <= 1:
            best = min(best, t)
    return best if best < max_r else None


@dataclass
class Run:
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    psi: list[float] = field(default_factory=list)
    front: list[float | None] = field(default_factory=list)
    out: list[MissionOutput] = field(default_factory=list)


def drive(mission: Mission, walls: list[Segment], seconds: float, hz: float = 50.0) -> Run:
    """Move a point robot by the most likely state: F/B at +-0.25 m/s, L/R turn at
    +-0.6 rad/s creeping forward at 0.05 m/s (the fuzzy rules 4, 7, 10, 13 in kind)."""
    x = y = psi = 0.0
    dt = 1.0 / hz
    run = Run()
    for n in range(round(seconds * hz)):
        t = n * dt
        ranges = {
            "F": ray(x, y, psi, walls),
            "B": ray(x, y, psi + math.pi, walls),
            "L": ray(x, y, psi + math.pi / 2, walls),
            "R": ray(x, y, psi - math.pi / 2, walls),
        }
        out = mission.update(ranges, t)
        v = {"F": 0.25, "B": -0.25, "L": 0.05, "R": 0.05}.get(out.most, 0.0)
        w = {"L": 0.6, "R": -0.6}.get(out.most, 0.0)
        x += v * math.cos(psi) * dt
        y += v * math.sin(psi) * dt
        psi += w * dt
        run.t.append(t)
        run.x.append(x)
        run.psi.append(psi)
        run.front.append(ranges["F"])
        run.out.append(out)
    return run


WALL: list[Segment] = [(3.0, -10.0, 3.0, 10.0)]  # head-on, 3 m ahead
LEFT_FREER: list[Segment] = [(-10.0, 4.8, 3.0, 4.8), (-10.0, -3.5, 3.0, -3.5)]
RIGHT_FREER: list[Segment] = [(-10.0, 3.5, 3.0, 3.5), (-10.0, -4.8, 3.0, -4.8)]


@pytest.mark.parametrize(
    ("sides", "turn", "sign"), [(LEFT_FREER, "L", 1.0), (RIGHT_FREER, "R", -1.0)]
)
def test_wall_head_on_turns_to_the_freer_side_then_goes_forward(
    sides: list[Segment], turn: str, sign: float
) -> None:
    run = drive(Mission(), WALL + sides, seconds=20.0)
    other = "R" if turn == "L" else "L"
    most = [o.most for o in run.out]
    # approach: forward while the wall is far
    assert all(m == "F" for m in most[:150])  # first 3 s
    # escape starts with the front under 2 m, toward the freer side only
    i_esc = next(i for i, o in enumerate(run.out) if o.escape)
    assert run.out[i_esc].escape == "front_blocked"
    front = run.front[i_esc]
    assert front is not None and 1.9 < front < 2.0
    assert {o.nominal for o in run.out if o.escape} == {turn}
    assert turn in most
    assert other not in most  # never toward the side with less room
    # the robot really turned that way (more than 60 degrees) and never came close
    i_turned = next(i for i, p in enumerate(run.psi) if sign * p > math.radians(60))
    assert i_turned > i_esc
    assert min(f for f in run.front if f is not None) > 1.5
    # back to forward with the front clear, q_F > 0.5, within 4 s of the front clearing
    clear = [f is None or f >= 2.3 for f in run.front]
    i_clear = next(i for i in range(i_esc, len(run.t)) if clear[i])
    i_fwd = next(
        i
        for i in range(i_clear, len(run.t))
        if run.out[i].most == "F" and run.out[i].q[1] > 0.5 and not run.out[i].escape
    )
    assert run.t[i_fwd] - run.t[i_clear] < 4.0
    assert clear[i_fwd]


def test_without_escape_the_source_chain_backs_off_and_returns_forever() -> None:
    """The SPEC's gap: with escape off nothing turns the robot from a wall ahead."""
    cfg = PlannerConfig(mission=MissionSection(escape=False))
    run = drive(Mission(cfg), WALL + LEFT_FREER, seconds=40.0)
    most = [o.most for o in run.out]
    assert set(most) == {"F", "B"}
    assert max(abs(p) for p in run.psi) == 0.0
    switches = sum(1 for a, b in itertools.pairwise(most) if a != b)
    assert switches >= 4  # back and forth


@pytest.mark.parametrize(("side_blocked_m", "side"), [(None, "L"), (1.0, "R")])
def test_mid_escape_side_change_threshold(side_blocked_m: float | None, side: str) -> None:
    """The chosen side closing in to 1.5 m re-picks the side under the default threshold
    (escape_front_m, 2 m), and keeps it with escape_side_blocked_m = 1.0 (narrow pools:
    sides under 2 m made the escape flip back and forth)."""
    cfg = PlannerConfig(
        mission=MissionSection(
            escape_hold_s=0.0, escape_release_s=0.0, escape_side_blocked_m=side_blocked_m
        )
    )
    m = Mission(cfg)
    assert m.update({"F": 1.0, "L": 2.5, "R": 3.0}, 0.0).nominal == "R"
    assert m.update({"F": 1.0, "L": 2.5, "R": 1.5}, 0.02).nominal == side
    # under 1.0 m even the stricter threshold re-picks
    assert m.update({"F": 1.0, "L": 2.5, "R": 0.8}, 0.04).nominal == "L"


def test_a_boxed_in_escape_lets_the_robot_approach() -> None:
    """Front at 1.5 m for ever (a row of pillars 1.5 m ahead, sides free): with
    escape_front_stuck_m = 1.0 the escape, latched for escape_stuck_s, gives way to the
    mission's task (the front is blocked only under 1 m now); it comes back under 1 m, and
    without the setting the escape never ends."""

    def run(stuck_m: float | None) -> list[MissionOutput]:
        cfg = PlannerConfig(
            mission=MissionSection(escape_front_stuck_m=stuck_m, escape_stuck_s=5.0)
        )
        m = Mission(cfg)
        return [m.update({"F": 1.5, "L": 4.0, "R": 3.0}, k * 0.02) for k in range(600)]

    plain = run(None)
    assert all(o.escape == "front_blocked" for o in plain[50:])
    boxed = run(1.0)
    t_free = next(k * 0.02 for k, o in enumerate(boxed) if k > 50 and o.escape == "")
    # latched at 0.3 s, boxed in 5 s later, released after escape_release_s (1 s) clear
    assert 5.3 <= t_free <= 6.5
    m = Mission(PlannerConfig(mission=MissionSection(escape_front_stuck_m=1.0, escape_stuck_s=5.0)))
    for k in range(400):
        m.update({"F": 1.5, "L": 4.0, "R": 3.0}, k * 0.02)
    assert m.update({"F": 1.5, "L": 4.0, "R": 3.0}, 8.0).escape == ""
    # closer than the boxed-in distance: blocked again (after escape_hold_s)
    outs = [m.update({"F": 0.8, "L": 4.0, "R": 3.0}, 8.0 + k * 0.02) for k in range(1, 30)]
    assert outs[-1].escape == "front_blocked"


def test_side_blocked_must_be_positive() -> None:
    with pytest.raises(ValidationError, match="escape_side_blocked_m"):
        MissionSection(escape_side_blocked_m=0.0)


def test_escape_side_hysteresis_keeps_the_last_side_when_sides_are_equal() -> None:
    cfg = PlannerConfig(mission=MissionSection(escape_hold_s=0.0, escape_release_s=0.0))
    m = Mission(cfg)
    t = 0.0
    # right clearly freer: escape right
    out = m.update({"F": 1.0, "L": 1.0, "R": 3.0}, t)
    assert (out.nominal, out.escape) == ("R", "front_blocked")
    # side ranges swap by less than the margin mid-escape: the side is kept
    t += 0.02
    assert m.update({"F": 1.0, "L": 1.2, "R": 1.1}, t).nominal == "R"
    # front clears: back to the mission
    t += 0.02
    out = m.update({"F": 3.0, "L": 1.2, "R": 1.1}, t)
    assert (out.nominal, out.escape) == ("F", "")
    # a new escape with nearly equal sides (within 0.3 m) starts on the previous side
    t += 0.02
    assert m.update({"F": 1.0, "L": 2.2, "R": 2.0}, t).nominal == "R"


def test_escape_hold_and_release_times() -> None:
    cfg = PlannerConfig(mission=MissionSection(escape_hold_s=0.5, escape_release_s=1.0))
    m = Mission(cfg)
    hz = 50
    reasons = []
    for n in range(6 * hz):
        t = n / hz
        front = 1.0 if 1.0 <= t < 3.0 else None  # blocked for 2 s
        reasons.append(m.update({"F": front, "R": 1.0}, t).escape)
    first = reasons.index("front_blocked") / hz
    last = (len(reasons) - 1 - reasons[::-1].index("front_blocked")) / hz
    assert first == pytest.approx(1.5, abs=1.5 / hz)  # 1.0 s + hold 0.5 s
    assert last == pytest.approx(3.0 + 1.0, abs=1.5 / hz)  # clear at 3 s + release 1 s
    # a one-off short echo (under the hold time) never starts an escape
    m = Mission(cfg)
    outs = [m.update({"F": 0.5 if n < 10 else None}, n / hz) for n in range(100)]
    assert not any(o.escape for o in outs)


def test_return_to_mission_after_obstacles_clear_within_stated_time() -> None:
    """Obstacle 0.5 m ahead for 3 s, then no echo at all.

    No echo: the motion rows of P are the identity and stop's row is 0, so each cycle
    scales q_S by (1 - a), renormalises by 1 / (1 - a q_S), then blends b toward F. The
    rest O = 1 - q_F - q_S thus obeys O0 (1-b)^(t/T) <= O(t) <= O0 (1-b)^(t/T) / Pi with
    Pi = prod(1 - a q_S,k) >= 1 - q_S(0) / (1 - q_S(0)), and 1 - q_F = q_S + O.
    With escape: the escape lasts escape_release_s = 1 s after the front clears, then
    return_beta = 0.5 per T = 1 s brings q_F above 0.5 within 1 s whatever q_F was:
    stated bound 1 + 1 s + 2 cycles = 2.04 s.
    Without escape only the chain's beta = 0.05 returns: q_F > 0.5 after a time between
    T ln(0.5 / O0) / ln 0.95 and T ln(0.5 (1 - q_S0 / (1 - q_S0)) / (1 - q_F0)) / ln 0.95
    (7.7 s and 11.8 s here; 13.5 s from q_F = 0 without stop mass).
    """
    hz = 50
    for escape in (True, False):
        m = Mission(PlannerConfig(mission=MissionSection(escape=escape)))
        for n in range(3 * hz):
            out = m.update({"F": 0.5}, n / hz)
        assert out.most == ("L" if escape else "B")
        qs0, qf0 = out.q[0], out.q[1]
        n0 = n = 3 * hz
        while not (out.most == "F" and out.q[1] > 0.5):
            out = m.update({}, n / hz)
            n += 1
            assert n < 60 * hz
        took = (n - n0) / hz  # time of the first cycle that meets the goal, after clearing
        if escape:
            assert 1.0 < took <= 2.04
        else:
            lo = math.log(0.5 / (1 - qf0 - qs0)) / math.log(0.95)
            hi = math.log(0.5 * (1 - qs0 / (1 - qs0)) / (1 - qf0)) / math.log(0.95)
            assert lo - 0.02 <= took <= hi + 0.02


def test_no_echo_anywhere_keeps_forward() -> None:
    m = Mission()
    for n in range(60 * 50):
        out = m.update({}, n / 50)
        assert out.most == "F"
        assert out.escape == ""
    np.testing.assert_array_equal(out.q, [0, 1, 0, 0, 0, 0, 0])
    m = Mission()
    for n in range(500):
        out = m.update([None] * 6, n / 50)
    np.testing.assert_array_equal(out.q, [0, 1, 0, 0, 0, 0, 0])


# -- vertical -----------------------------------------------------------------------------


def test_diving_onto_the_bottom_escapes_to_the_freer_side() -> None:
    cfg = PlannerConfig(mission=MissionSection(nominal="D", escape_hold_s=0.0))
    m = Mission(cfg)
    out = m.update({"D": 2.0, "L": 1.0}, 0.0)
    assert (out.nominal, out.escape) == ("D", "")
    out = m.update({"D": 0.2, "L": 1.0, "R": 4.0}, 0.02)
    assert (out.nominal, out.escape) == ("R", "down_blocked")
    for n in range(2, 100):
        out = m.update({"D": 0.2, "L": 1.0, "R": 4.0}, n * 0.02)
    assert out.most == "R"


def test_rising_into_the_surface_escapes_to_the_freer_side() -> None:
    cfg = PlannerConfig(mission=MissionSection(nominal="U", escape_hold_s=0.0))
    m = Mission(cfg)
    out = m.update({"U": 0.2, "L": 4.0, "R": 1.0}, 0.0)
    assert (out.nominal, out.escape) == ("L", "up_blocked")


@pytest.mark.parametrize(
    ("ranges", "task", "reason"),
    [({"D": 0.2, "U": 1.5}, "U", "bottom_close"), ({"U": 0.2, "D": 1.5}, "D", "surface_close")],
)
def test_close_bottom_or_surface_pushes_the_other_way(
    ranges: dict[str, float], task: str, reason: str
) -> None:
    m = Mission(PlannerConfig(mission=MissionSection(escape_hold_s=0.0)))
    for n in range(100):
        out = m.update(ranges, n * 0.02)
    assert (out.nominal, out.escape) == (task, reason)
    assert out.most == task
    # both close: nowhere to go vertically, no push
    m = Mission(PlannerConfig(mission=MissionSection(escape_hold_s=0.0)))
    assert m.update({"U": 0.2, "D": 0.25}, 0.0).escape == ""


def test_front_escape_has_priority_over_the_vertical_push() -> None:
    m = Mission(PlannerConfig(mission=MissionSection(escape_hold_s=0.0)))
    out = m.update({"F": 1.0, "D": 0.2, "U": 2.0, "R": 1.0}, 0.0)
    assert (out.nominal, out.escape) == ("L", "front_blocked")


# -- modes and run-time settings ----------------------------------------------------------


def test_modes_and_nominal_at_run_time() -> None:
    m = Mission()
    m.update({}, 0.0)
    m.set_mode("hold")
    out = m.update({"F": 0.3}, 0.02)
    np.testing.assert_array_equal(out.q, [1, 0, 0, 0, 0, 0, 0])
    assert (out.most, out.nominal, out.mode, out.escape) == ("S", "S", "hold", "hold")
    m.set_mode("auto")  # continues from the state before hold
    out = m.update({}, 0.04)
    assert out.most == "F"
    m.set_nominal("D")
    assert m.nominal == "D"
    for n in range(3, 200):
        out = m.update({}, n * 0.02)
    assert (out.most, out.nominal) == ("D", "D")
    m.set_mode("manual")
    m.set_nominal("F")
    for n in range(200, 400):
        out = m.update({"F": 1.0, "R": 1.0}, n * 0.02)
        assert out.escape == ""  # never escapes in manual
    assert out.mode == "manual"
    with pytest.raises(ValueError, match="'dance'"):
        m.set_mode("dance")
    with pytest.raises(ValueError, match="'X'"):
        m.set_nominal("X")


def test_new_nominal_is_reached_in_return_time() -> None:
    """set_nominal starts a return at return_beta = 0.5 per s: q_D > 0.5 within 1 s."""
    m = Mission()
    m.update({}, 0.0)
    m.set_nominal("D")
    n = 1
    while m.update({}, n * 0.02).most != "D":
        n += 1
    assert (n - 1) * 0.02 <= 1.0 + 0.02


def test_20_and_50_hz_agree() -> None:
    """Escape timers are in seconds and the chain is rate-independent, so the same
    approach seen at 20 and 50 Hz gives the same q at common times (within the chain's
    first-order tolerance of tests/test_hmc.py, 0.021) unless a latch fires one cycle
    apart; a fixed scripted schedule avoids that race."""
    qs = {}
    for hz in (20, 50):
        m = Mission()
        trace = []
        for n in range(10 * hz):
            t = n / hz
            front = max(0.5, 3.0 - 0.25 * t) if t < 6 else None
            out = m.update({"F": front, "L": 3.0, "R": 2.0}, t)
            if n % (hz // 10) == 0:
                trace.append(out.q)
        qs[hz] = np.array(trace)
    assert np.max(np.abs(qs[20] - qs[50])) < 0.05


def test_source_exact_settings_reproduce_the_chain() -> None:
    """One step per call, no return, no escape: the output is P q / sum(P q) each call."""
    m = Mission.from_config(PlannerConfig.source_exact())
    ref = MarkovPredictor(beta=0.0)
    q = ref.q
    for n, ranges in enumerate([{"F": 0.25, "U": 0.3}, {"F": 1.0}, {"L": 0.5}, {}]):
        out = m.update(ranges, n * 3.0)
        P = ref.transition_matrix(ranges)
        q = P @ q / (P @ q).sum()
        np.testing.assert_allclose(out.q, q, rtol=0, atol=1e-12)


def test_dt_from_the_clock() -> None:
    """dt is the time between calls; a clock stepping back counts as no time."""
    m = Mission(PlannerConfig(mission=MissionSection(escape=False)))
    ref = MarkovPredictor(beta=0.05)
    for t, dt in ((0.0, 0.02), (0.1, 0.1), (0.05, 0.0), (0.3, 0.2)):
        np.testing.assert_allclose(
            m.update({"F": 1.0}, t).q, ref.step({"F": 1.0}, dt=dt), rtol=0, atol=1e-12
        )
    with pytest.raises(ValueError, match="t_s=nan"):
        m.update({}, math.nan)


# -- settings -----------------------------------------------------------------------------


def test_config_defaults_and_errors() -> None:
    cfg = PlannerConfig()
    assert cfg.rate_hz == 50.0
    assert cfg.chain.lam == dict.fromkeys("FBLRDU", 1.0)
    assert (cfg.chain.max_range, cfg.chain.min_range, cfg.chain.T) == (5.0, 0.05, 1.0)
    assert cfg.chain.rate_independent is True
    assert (cfg.mission.nominal, cfg.mission.mode, cfg.mission.escape) == ("F", "auto", True)
    assert (cfg.fuzzy.method, cfg.fuzzy.rules) == ("inverse", None)
    assert ChainSection.model_validate({"lam": 0.5}).lam == dict.fromkeys("FBLRDU", 0.5)
    assert ChainSection(lam={"F": 2.0}).lam["B"] == 1.0
    with pytest.raises(ValidationError, match=r"lam\.F=-1\.0"):
        ChainSection(lam={"F": -1.0})
    with pytest.raises(ValidationError, match="input_value='X'"):
        ChainSection.model_validate({"lam": {"X": 1.0}})
    with pytest.raises(ValidationError, match=r"min_range=6\.0"):
        ChainSection(min_range=6.0)
    with pytest.raises(ValidationError, match="beta"):
        ChainSection(beta=1.5)
    with pytest.raises(ValidationError, match="bogus"):
        MissionSection(bogus=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="input_value='dance'"):
        MissionSection(mode="dance")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=r"escape_front_m=4\.8"):
        PlannerConfig(mission=MissionSection(escape_front_m=4.8))
    src = PlannerConfig.source_exact()
    assert (src.chain.beta, src.chain.rate_independent, src.mission.escape) == (0.0, False, False)


def test_lost_echo_hold_keeps_the_last_echo_for_the_hold_time_only() -> None:
    """With echo_hold_s, a no-echo right after an echo reads as that echo (to the chain and
    the escape rules); past the hold time no echo is no echo again. Off by default."""
    hz = 50
    held = Mission(PlannerConfig(mission=MissionSection(echo_hold_s=0.3)))
    plain = Mission(PlannerConfig(mission=MissionSection(escape=False)))
    ref = MarkovPredictor(beta=0.05, nominal="F")
    # a side echo at 1.0 m for 1 s, then lost: the held mission's chain sees 1.0 m for 0.3 s
    for n in range(2 * hz):
        t = n / hz
        r = {"R": 1.0 if t < 1.0 else None}
        out = held.update(r, t)
        plain.update(r, t)
        # the last echo comes at t = 0.98 s: held while t - 0.98 <= 0.3
        ref.step({"R": 1.0 if t - 49 / hz <= 0.3 else None}, dt=1.0 / hz)
        np.testing.assert_allclose(out.q, ref.q, atol=1e-12)
    # during the hold the chain keeps moving toward L (e_R drives L) and ends higher
    assert held.predictor.prob("L") > plain.predictor.prob("L") + 1e-3
    # a lost echo during an escape neither flips its side nor releases it
    cfg = PlannerConfig(
        mission=MissionSection(echo_hold_s=0.3, escape_hold_s=0.0, escape_release_s=0.0)
    )
    m = Mission(cfg)
    assert m.update({"F": 1.0, "L": 1.9, "R": 2.0}, 0.0).nominal == "L"
    out = m.update({"F": None, "L": None, "R": 2.0}, 0.02)  # two echoes lost
    assert (out.nominal, out.escape) == ("L", "front_blocked")
    m2 = Mission(PlannerConfig(mission=MissionSection(escape_hold_s=0.0, escape_release_s=0.0)))
    m2.update({"F": 1.0, "L": 1.9, "R": 2.0}, 0.0)
    assert m2.update({"F": None, "L": None, "R": 2.0}, 0.02).escape == ""  # without: released


def test_back_off_when_the_way_is_too_close_to_turn() -> None:
    """escape_back_m: a front escape closer than it backs off (task B) until the front is at
    escape_back_m + escape_clear_m, then turns toward the freer side."""
    cfg = PlannerConfig(
        mission=MissionSection(escape_back_m=0.6, escape_hold_s=0.0, escape_release_s=0.0)
    )
    m = Mission(cfg)
    seq = [(1.5, "R"), (0.5, "B"), (0.7, "B"), (0.85, "B"), (0.95, "R"), (0.8, "R"), (0.5, "B")]
    got = [m.update({"F": f, "L": 1.0, "R": 3.0}, 0.02 * i).nominal for i, (f, _) in enumerate(seq)]
    assert got == [n for _, n in seq]
    # nominal B: the way is the back sonar, backing off means going forward
    m = Mission(cfg)
    m.set_nominal("B")
    assert m.update({"B": 0.4, "L": 3.0, "R": 1.0}, 0.0).nominal == "F"
    # off by default: a close front only turns
    m = Mission(PlannerConfig(mission=MissionSection(escape_hold_s=0.0)))
    assert m.update({"F": 0.3, "L": 1.0, "R": 3.0}, 0.0).nominal == "R"
    with pytest.raises(ValidationError, match=r"escape_back_m=4\.8"):
        PlannerConfig(mission=MissionSection(escape_back_m=4.8))


def test_back_off_stops_when_the_way_behind_closes() -> None:
    """The back-off runs only while the sonar behind reads at least escape_back_m: with an
    obstacle behind, the escape turns in place instead of reversing into it."""
    cfg = PlannerConfig(
        mission=MissionSection(escape_back_m=0.6, escape_hold_s=0.0, escape_release_s=0.0)
    )
    m = Mission(cfg)
    seq = [(2.0, "B"), (1.0, "B"), (0.65, "B"), (0.55, "R"), (0.8, "B"), (None, "B")]
    got = [
        m.update({"F": 0.5, "B": b, "L": 1.0, "R": 3.0}, 0.02 * i).nominal
        for i, (b, _) in enumerate(seq)
    ]
    assert got == [n for _, n in seq]
    # nominal B backs off forward: the front sonar is the way behind
    m = Mission(cfg)
    m.set_nominal("B")
    assert m.update({"B": 0.4, "F": 0.3, "L": 3.0, "R": 1.0}, 0.0).nominal == "L"
    assert m.update({"B": 0.4, "F": 2.0, "L": 3.0, "R": 1.0}, 0.02).nominal == "F"


def test_return_phase_lasts_until_return_until_q() -> None:
    """After an escape the return phase (return_beta) holds until the mission's task has
    probability return_until_q; then the chain's beta takes over. A higher threshold drains
    the escape's turn from the second place faster."""
    hz = 50

    def run(until: float) -> tuple[float, float]:
        cfg = PlannerConfig(
            mission=MissionSection(escape_hold_s=0.0, escape_release_s=0.0, return_until_q=until)
        )
        m = Mission(cfg)
        t_end = math.nan
        for n in range(20 * hz):
            t = n / hz
            out = m.update({"F": 1.0 if t < 3.0 else None, "R": 3.0}, t)
            if t > 3.0 and out.phase == "mission" and math.isnan(t_end):
                t_end = t
                assert out.q[1] >= until - 0.01  # checked on the previous q
        return t_end, float(m.predictor.prob("L"))  # L is freer (no echo): the turn

    t5, r5 = run(0.5)
    t9, r9 = run(0.9)
    assert 3.0 < t5 < t9 < 8.0
    # 3 s later, the turn left in second place is smaller with the higher threshold
    assert r9 < r5
    with pytest.raises(ValidationError, match="return_until_q"):
        MissionSection(return_until_q=1.0)
