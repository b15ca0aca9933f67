"""Speed of the headless batch simulator (services/sim/batch.py) against real time.

Per course (``--seeds``, default the issue's 1000, 2000 and 2001), one process: the whole
control path (sensor models, estimator, the planner service's ``plan``, arbitration, the
device's PWM mapping, the plant at the device's physics rate, 200 Hz) for ``--duration``
simulated s, run the way ``auv eval`` runs a course (robot configuration
config/auv0.toml, the course's seed as the sensor-noise seed), best of ``--repeat`` runs.
It prints the wall and CPU time and the speed-up over real time per seed, then with
``--profile`` the share of each stage in one extra cProfile run of the first seed
(cumulative and overlapping; cProfile inflates many small calls).

    .venv/bin/python bench/batch_sim.py [--seeds 1000 2000 2001] [--repeat 3] [--duration 120]
    .venv/bin/python bench/batch_sim.py --seeds 2000 --rate 50 --profile

Goal (issue 6): >= 100x real time for one course on this machine (2 shared cores): the
figure is only meaningful on an otherwise idle machine (compare the CPU column under load).
What the simulator computes must not change with its speed: bench/batch_identity.py.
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

SEEDS = (1000, 2000, 2001)


def _cfg(rate_hz: float) -> RobotConfig:
    cfg = robot_config()  # config/auv0.toml: the robot's default (tuned) settings
    dev = cfg.sim.device.model_copy(update={"physics_rate_hz": rate_hz})
    return cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"device": dev})})


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--rate", type=float, default=200.0, help="physics rate (Hz)")
    ap.add_argument("--profile", action="store_true", help="stage shares (cProfile)")
    args = ap.parse_args()
    cfg = _cfg(args.rate)
    print(
        f"{args.duration:.0f} s simulated per course, physics {args.rate:.0f} Hz, "
        f"best of {args.repeat}"
    )
    print(f"{'seed':>6} {'wall s':>7} {'x real':>7} {'CPU s':>7} {'x CPU':>7}")
    worst = float("inf")
    for seed in args.seeds:
        world = generate_course(seed)
        best_wall, best_cpu = float("inf"), float("inf")
        for _ in range(args.repeat):
            c0 = time.process_time()
            r = run_course(
                world, PlannerController(cfg.planner), cfg, duration_s=args.duration, seed=seed
            )
            best_cpu = min(best_cpu, time.process_time() - c0)
            best_wall = min(best_wall, r.wall_s)
        worst = min(worst, args.duration / best_wall)
        print(
            f"{seed:>6} {best_wall:7.2f} {args.duration / best_wall:6.0f}x "
            f"{best_cpu:7.2f} {args.duration / best_cpu:6.0f}x"
        )
    print(f"slowest course: {worst:.0f}x real time (goal >= 100x)")
    if not args.profile:
        return
    seed = args.seeds[0]
    prof = cProfile.Profile()
    prof.enable()
    run_course(
        generate_course(seed),
        PlannerController(cfg.planner),
        cfg,
        duration_s=args.duration,
        seed=seed,
    )
    prof.disable()
    st = pstats.Stats(prof)
    total = st.total_tt  # type: ignore[attr-defined]
    stages = {  # (file, function) of each stage's entry point
        "sonars + cone casts": ("services/sim/sensors.py", "advance_sonars"),
        "  cone casts": ("services/sim/world.py", "cone_cast"),
        "plant step": ("services/sim/physics.py", "step"),
        "sensor frame": ("services/sim/sensors.py", "frame"),
        "estimator": ("services/sensing/estimator.py", "update"),
        "planner plan": ("services/planner/service.py", "plan"),
        "arbitrate": ("services/actuation/arbitration.py", "arbitrate"),
    }
    print(f"share of the profiled run of seed {seed} (cumulative):")
    for label, (path, fn) in stages.items():
        cum = sum(
            v[3]
            for k, v in st.stats.items()  # type: ignore[attr-defined]
            if k[2] == fn and k[0].endswith(path)
        )
        print(f"  {label:20s} {100 * cum / total:5.1f} %")


if __name__ == "__main__":
    main()
