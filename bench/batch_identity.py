"""Identity check of the batch simulator: a change to its code must not change what it
computes (issue 6: speed-ups only).

``--record DIR`` runs the courses the way ``auv eval`` does (``run_course(generate_course(seed),
PlannerController(robot_config().planner), robot_config(), duration_s=120, seed=seed)``)
and stores every per-frame array, the contacts, the metrics and the final plant state;
``--check DIR`` runs them again and compares: arrays and the final state bit for bit, the
metrics exactly (``speedup``, a wall-clock figure, excluded). Exit status 1 on any difference.

    .venv/bin/python bench/batch_identity.py --record /tmp/batch-ref     # before a change
    .venv/bin/python bench/batch_identity.py --check /tmp/batch-ref      # after it

Not a timed test: it takes ~2 s per course.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.sim.batch import PlannerController, RunResult, run_course
from services.sim.evaluate import course_metrics, robot_config
from services.sim.world import generate_course

SEEDS = (1000, 2000, 2001, 2010)
ARRAYS = ("t", "x", "y", "z", "yaw", "clearance", "depth_est", "task", "nominal", "escape")


def _run(seed: int, duration_s: float) -> dict[str, Any]:
    cfg = robot_config()
    r: RunResult = run_course(
        generate_course(seed), PlannerController(cfg.planner), cfg, duration_s=duration_s, seed=seed
    )
    metrics = dataclasses.asdict(course_metrics(r))
    metrics.pop("speedup")
    fs = r.final_state
    return {
        "arrays": {k: np.asarray(getattr(r, k)).copy() for k in ARRAYS},
        "contacts": list(r.contacts),
        "metrics": metrics,
        "final_state": tuple(fs) if fs is not None else None,
        "speedup": r.speedup,
    }


def _same(a: Any, b: Any) -> bool:
    """Exact equality that treats NaN as equal to NaN and tells -0.0 from 0.0 apart only
    through the arrays' bytes."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b)


def _compare(seed: int, ref: dict[str, Any], new: dict[str, Any]) -> list[str]:
    bad = []
    for k in ARRAYS:
        ra, na = ref["arrays"][k], new["arrays"][k]
        if ra.shape != na.shape or ra.tobytes() != na.tobytes():
            diff = (
                float(np.max(np.abs(ra.astype(float) - na.astype(float))))
                if ra.shape == na.shape
                else math.nan
            )
            bad.append(f"seed {seed}: array {k} differs (max |diff| {diff:.3g})")
    if not _same(ref["contacts"], new["contacts"]):
        bad.append(f"seed {seed}: contacts differ")
    for k, v in ref["metrics"].items():
        if not _same(v, new["metrics"][k]):
            bad.append(f"seed {seed}: metric {k}: {v!r} -> {new['metrics'][k]!r}")
    if not _same(ref["final_state"], new["final_state"]):
        bad.append(f"seed {seed}: final state {ref['final_state']} -> {new['final_state']}")
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--record", type=Path, metavar="DIR")
    mode.add_argument("--check", type=Path, metavar="DIR")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args()
    failures: list[str] = []
    for seed in args.seeds:
        new = _run(seed, args.duration)
        m = new["metrics"]
        summary = (
            f"seed {seed}: success {m['success']} contact {m['contact']} "
            f"path {m['path_m']:.3f} m min clearance {m['min_clearance_m']:.4f} m "
            f"manoeuvres {m['manoeuvres']} ({new['speedup']:.0f}x)"
        )
        path = (args.record or args.check) / f"seed{seed}-{args.duration:g}s.pkl"
        if args.record is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(pickle.dumps(new))
            print(f"recorded {summary}")
            continue
        ref = pickle.loads(path.read_bytes())
        bad = _compare(seed, ref, new)
        failures += bad
        print(f"{'IDENTICAL' if not bad else 'DIFFERENT'} {summary}")
        for line in bad:
            print("  " + line)
    if args.check is not None:
        print("all identical" if not failures else f"{len(failures)} difference(s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
