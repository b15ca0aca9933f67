"""Speed of the headless batch simulator (services/sim/batch.py) against real time.

One course, one process: the whole control path (sensor models, estimator, the planner
service's ``plan``, arbitration, the device's PWM mapping, the plant) for 120 simulated s
at the device's physics rate (200 Hz) and at 50 Hz, best of ``--repeat`` runs, with the
wall and CPU time and the share of each stage (cProfile, one extra run).

    .venv/bin/python bench/batch_sim.py [--seed 1000] [--repeat 3] [--duration 120]

Goal (issue 6): >= 100x real time for one course on this machine (2 shared cores).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

from services.config import RobotConfig
from services.sim.batch import PlannerController, run_course
from services.sim.evaluate import robot_config
from services.sim.world import generate_course


def _cfg(rate_hz: float) -> RobotConfig:
    cfg = robot_config()  # config/auv0.toml: the robot's default (tuned) settings
    dev = cfg.sim.device.model_copy(update={"physics_rate_hz": rate_hz})
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"device": dev})})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args()
    world = generate_course(args.seed)
    planner = robot_config().planner
    for rate in (200.0, 50.0):
        cfg = _cfg(rate)
        best_wall, best_cpu = float("inf"), float("inf")
        for _ in range(args.repeat):
            c0 = time.process_time()
            r = run_course(world, PlannerController(planner), cfg, duration_s=args.duration)
            best_cpu = min(best_cpu, time.process_time() - c0)
            best_wall = min(best_wall, r.wall_s)
        print(
            f"physics {rate:.0f} Hz: {args.duration:.0f} s simulated in {best_wall:.2f} s wall "
            f"({args.duration / best_wall:.0f}x real time), {best_cpu:.2f} s CPU "
            f"({args.duration / best_cpu:.0f}x)"
        )
    prof = cProfile.Profile()
    prof.enable()
    run_course(world, PlannerController(planner), _cfg(200.0), duration_s=args.duration)
    prof.disable()
    st = pstats.Stats(prof)
    total = st.total_tt  # type: ignore[attr-defined]
    stages = {
        "sonar cone casts": "cone_cast",
        "plant step": "step",
        "estimator": "update",
        "planner plan": "plan",
        "arbitrate": "arbitrate",
        "sensor frame": "frame",
    }
    print("share of the profiled run (cumulative, overlapping):")
    for label, fn in stages.items():
        cum = sum(
            v[3]
            for k, v in st.stats.items()  # type: ignore[attr-defined]
            if k[2] == fn
        )
        print(f"  {label:18s} {100 * cum / total:5.1f} %")


if __name__ == "__main__":
    main()
