"""Planner benchmark: one control cycle = Markov chain step + fuzzy evaluation.

Usage (from the repository root)::

    .venv/bin/python bench/planner.py            # ~1 minute
    .venv/bin/python bench/planner.py --quick    # fewer samples, ~20 s

Each cycle takes a new random, realistic sonar reading (six ranges in 0.05-5 m, 15 % of
them "no echo"), steps ``MarkovPredictor`` (rate-independent form, dt = 20 ms, beta 0.05)
and evaluates ``FuzzyController`` on the new q with random v, depth, yaw and pitch rates.
Cycles are timed one by one with ``time.perf_counter_ns`` (the timer's own cost, measured
and printed, is NOT subtracted); the median and p99 are printed for both defuzzification
methods. In the same run the same rule base is evaluated by scikit-fuzzy's
ControlSystemSimulation (tests/test_fuzzy_peer.py's translation) and by pyfuzzylite (through
bench/fuzzylite_peer.py in the separate venv of bench/peers_setup.sh; skipped with a clear
line if that venv is absent), with the speed ratios and the largest output difference to
our centroid method. Goals: full cycle <= 10 us median (inverse); >= 250x faster than
pyfuzzylite per evaluation. Finally a cProfile of many cycles shows where the time goes.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import random
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.planner.fuzzy import DEFAULT_RULES, FuzzyController, load_rule_base  # noqa: E402
from services.planner.hmc import MarkovPredictor  # noqa: E402

SONARS = ("F", "B", "L", "R", "D", "U")
DT = 0.02  # s, 50 Hz control rate
PEERS_VENV = Path(os.environ.get("AUV_PEERS_VENV", Path.home() / ".cache/auv-stack/fuzzylite-venv"))

Outputs = list[tuple[float, float, float]]
Reading = tuple[dict[str, float | None], float, float, float, float]


def readings(n: int, seed: int) -> list[Reading]:
    """n random sonar readings (m; None = no echo) with v, depth, yaw and pitch rates."""
    rng = random.Random(seed)
    out: list[Reading] = []
    for _ in range(n):
        ranges = {k: (None if rng.random() < 0.15 else rng.uniform(0.05, 5.0)) for k in SONARS}
        out.append(
            (
                ranges,
                rng.uniform(-0.4, 0.4),  # v, m/s
                rng.uniform(0.0, 2.0),  # depth, m
                rng.uniform(-0.8, 0.8),  # yaw rate, rad/s
                rng.uniform(-0.8, 0.8),  # pitch rate, rad/s
            )
        )
    return out


def pct(xs: list[int], p: float) -> float:
    """p-th percentile (nearest rank) of nanosecond samples, in us."""
    s = sorted(xs)
    return s[min(len(s) - 1, int(p / 100.0 * len(s)))] / 1000.0


def time_cycles(
    fc: FuzzyController, data: list[Reading], reps: int
) -> tuple[list[int], list[int], list[int]]:
    """Per-cycle ns of (chain + fuzzy), of the chain alone and of the fuzzy part alone."""
    mp = MarkovPredictor(beta=0.05, T=1.0)
    clock = time.perf_counter_ns
    step, evaluate = mp.step, fc.evaluate
    full, chain, fuzzy = [], [], []
    for _ in range(reps):
        for ranges, v, h, y, p in data:
            t0 = clock()
            q = step(ranges, dt=DT)
            t1 = clock()
            evaluate(q, v, h, y, p)
            t2 = clock()
            chain.append(t1 - t0)
            fuzzy.append(t2 - t1)
        for ranges, v, h, y, p in data:
            t0 = clock()
            evaluate(step(ranges, dt=DT), v, h, y, p)
            full.append(clock() - t0)
    return full, chain, fuzzy


def timer_overhead(n: int = 200_000) -> float:
    clock = time.perf_counter_ns
    xs = []
    for _ in range(n):
        t0 = clock()
        xs.append(clock() - t0)
    return statistics.median(xs) / 1000.0


def cases_for_peers(data: list[Reading], n: int) -> list[list[float]]:
    """[q0..q6, v, depth, yaw, pitch] rows: q from the chain driven by the readings."""
    mp = MarkovPredictor(beta=0.05, T=1.0)
    rows = []
    for ranges, v, h, y, p in data[:n]:
        q = mp.step(ranges, dt=DT).tolist()
        rows.append([*q, v, h, y, p])
    return rows


def run_skfuzzy(
    rows: list[list[float]],
) -> tuple[list[int], list[tuple[float, float, float]]] | str:
    try:
        from tests.test_fuzzy_peer import SkfuzzyPeer
    except ImportError as exc:  # scikit-fuzzy (or networkx/packaging) missing
        return f"scikit-fuzzy peer skipped: {exc}"
    names = ("v", "depth", "yaw_rate", "pitch_rate")
    peer = SkfuzzyPeer(load_rule_base(DEFAULT_RULES), out_points=2001)
    ns: list[int] = []
    outs: Outputs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # skfuzzy's own np.maximum call
        for row in rows:
            x = dict(zip(names, row[7:], strict=True))
            t0 = time.perf_counter_ns()
            out = peer.evaluate(row[:7], x)
            ns.append(time.perf_counter_ns() - t0)
            outs.append(out)
    return ns, outs


def run_fuzzylite(rows: list[list[float]]) -> tuple[list[int], list[tuple[float, ...]], str] | str:
    py = PEERS_VENV / "bin" / "python"
    if not py.exists():
        return f"pyfuzzylite peer SKIPPED: no venv at {PEERS_VENV} (run: bash bench/peers_setup.sh)"
    req = json.dumps({"rules": str(DEFAULT_RULES), "resolution": 2000, "cases": rows})
    proc = subprocess.run(
        [str(py), str(ROOT / "bench" / "fuzzylite_peer.py")],
        input=req,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    if proc.returncode != 0:
        return f"pyfuzzylite peer FAILED (exit {proc.returncode}): {proc.stderr.strip()[-400:]}"
    res = json.loads(proc.stdout)
    # The first calls warm pyfuzzylite's caches: drop 10 % like our own warm-up.
    k = max(1, len(rows) // 10)
    return res["eval_ns"][k:], [tuple(o) for o in res["outputs"]], res["version"]


def max_diff(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    return max(abs(x - y) for ra, rb in zip(a, b, strict=True) for x, y in zip(ra, rb, strict=True))


def profile_cycles(fc: FuzzyController, data: list[Reading]) -> str:
    mp = MarkovPredictor(beta=0.05, T=1.0)
    prof = cProfile.Profile()
    prof.enable()
    for ranges, v, h, y, p in data:
        fc.evaluate(mp.step(ranges, dt=DT), v, h, y, p)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(10)
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if "ncalls" in ln)
    return "\n".join(lines[start : start + 11])


def section(fn: Callable[[], Any], label: str) -> Any:
    t0 = time.perf_counter()
    out = fn()
    print(f"  ({label}: {time.perf_counter() - t0:.1f} s)", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer samples (~20 s)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    n_inv, n_cen, n_sk, n_fl = (
        (20_000, 2_000, 30, 300) if args.quick else (100_000, 10_000, 150, 1_500)
    )
    data = readings(n_inv, args.seed)
    inv = FuzzyController.default(method="inverse")
    cen = FuzzyController.default(method="centroid")
    print(f"planner cycle benchmark: python {sys.version.split()[0]}, seed {args.seed}")
    print(f"timer overhead (perf_counter_ns pair, included below): {timer_overhead():.3f} us")

    # Warm-up, then the measured runs.
    time_cycles(inv, data[:2000], 1)
    full_i, chain_i, fuzzy_i = section(lambda: time_cycles(inv, data, 1), "inverse")
    full_c, _, fuzzy_c = section(lambda: time_cycles(cen, data[:n_cen], 1), "centroid")
    print()
    print("                          median us    p99 us")
    for label, xs in (
        ("cycle, inverse", full_i),
        ("cycle, centroid", full_c),
        ("  chain step alone", chain_i),
        ("  fuzzy inverse alone", fuzzy_i),
        ("  fuzzy centroid alone", fuzzy_c),
    ):
        print(f"{label:<26}{pct(xs, 50):>9.2f} {pct(xs, 99):>9.2f}")
    med_cycle = pct(full_i, 50)
    verdict = "MET" if med_cycle <= 10.0 else "MISSED"
    print(f"goal: cycle (inverse) <= 10 us median: {med_cycle:.2f} us -> {verdict}")

    rows = cases_for_peers(data, max(n_sk, n_fl))
    ours_cen = [cen.evaluate(r[:7], *r[7:]) for r in rows]
    ours_inv_us = pct(fuzzy_i, 50)
    ours_cen_us = pct(fuzzy_c, 50)
    print()
    print("peers, same rule base (centroid, 2000-2001 points), per evaluation:")
    sk = section(lambda: run_skfuzzy(rows[:n_sk]), "scikit-fuzzy")
    if isinstance(sk, str):
        print("  " + sk)
    else:
        ns, outs = sk
        med = pct(ns, 50)
        print(
            f"  scikit-fuzzy ControlSystemSimulation: median {med / 1000:.2f} ms over {len(ns)}; "
            f"{med / ours_inv_us:,.0f}x ours inverse, {med / ours_cen_us:,.0f}x ours centroid; "
            f"max |diff| to our centroid {max_diff(outs, ours_cen[: len(outs)]):.2e} rad/s"
        )
    fl = section(lambda: run_fuzzylite(rows[:n_fl]), "pyfuzzylite")
    if isinstance(fl, str):
        print("  " + fl)
    else:
        ns, outs, version = fl
        med = pct(ns, 50)
        ratio = med / ours_inv_us
        print(
            f"  pyfuzzylite {version}: median {med / 1000:.2f} ms over {len(ns)}; "
            f"{ratio:,.0f}x ours inverse, {med / ours_cen_us:,.0f}x ours centroid; "
            f"max |diff| to our centroid {max_diff(outs, ours_cen[: len(outs)]):.2e} rad/s"
        )
        print(
            f"goal: >= 250x faster than pyfuzzylite per evaluation (inverse): {ratio:,.0f}x -> "
            f"{'MET' if ratio >= 250 else 'MISSED'}"
        )

    print()
    print(f"profile of {min(20_000, n_inv)} cycles (inverse), top functions by own time:")
    print(profile_cycles(inv, data[: min(20_000, n_inv)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
