"""Evaluation harness: controllers against the simulated robot on many courses, headless.

``auv eval`` (:func:`add_eval_parser`) runs each controller on the same courses with the
batch simulator (services/sim/batch.py: the services' own estimator, planner and
arbitration code), prints a table and writes a report folder. Courses are world files
(docs/simulator.md), given as files or generated from seeds (:func:`generate_course`).

Controllers (:data:`CONTROLLERS`): ``tuned`` (the planner with the robot configuration's
``[planner]`` section: ``--config``, by default ``config/auv0.toml``, the robot's default
file, which holds the tuned settings), ``planner`` (the planner with the code's built-in
defaults, untuned), ``reactive`` and ``source`` (the baselines of services/sim/baselines.py).
The robot configuration also gives the sensing, actuation and simulator settings of every
run.

Metrics of one run (:func:`course_metrics`; t in s, lengths in m):

- contact: any hull contact with a wall, the bottom, an obstacle (the physics' push-out),
  or the surface from below: the hull's top breaching the surface after it has once been
  fully submerged (the generated courses start submerged, so any breach counts there; a
  world that starts afloat counts only breaches after the first dive);
- minimum clearance: the smallest gap between the hull and any wall, the bottom, an
  obstacle or (once submerged) the surface;
- path length: the 3D length of the true hull-centre track;
- time in each state: the time the controller's most likely task was S, F, B, L, R, D, U;
- stuck time: time during which the robot moved less than ``STUCK_DISTANCE_M`` over the
  preceding ``STUCK_WINDOW_S`` (counted from the end of the first window);
- avoidance manoeuvres: episodes of at least ``MANOEUVRE_MIN_S`` during which the
  controller's task differs from the mission's ("F") or it reports an escape; episodes
  less than ``MANOEUVRE_MIN_S`` apart are one;
- success: no contact and a path of at least ``SUCCESS_PATH_M`` (8 m) in the run (120 s).

Summary per controller: success rate, the clearance distribution, mean path and stuck
time, the failures by kind, and the speed-up over real time.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.common.messages import STATES
from services.common.settings import ConfigError
from services.config import RobotConfig, load_config
from services.planner.config import PlannerConfig
from services.sim.baselines import ReactiveController, source_chain
from services.sim.batch import Controller, PlannerController, RunResult, run_course
from services.sim.world import World, generate_course, load_world

__all__ = [
    "CONTROLLERS",
    "ROBOT_CONFIG",
    "CourseMetrics",
    "CourseSpec",
    "Summary",
    "add_eval_parser",
    "course_metrics",
    "evaluate",
    "summarize",
    "tuned_planner_config",
]

SUCCESS_PATH_M = 8.0
STUCK_WINDOW_S = 5.0
STUCK_DISTANCE_M = 0.25
MANOEUVRE_MIN_S = 0.5
TRACK_STEP = 10
"""Keep every TRACK_STEP-th frame of a run's track for the report (5 Hz at 50 Hz)."""

ROBOT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "auv0.toml"
"""The robot's default configuration file (``auv up`` loads it); it holds the tuned
planner settings."""


def robot_config(path: Path = ROBOT_CONFIG) -> RobotConfig:
    """The robot configuration in ``path`` (no environment overrides)."""
    return load_config(path, env={})


def tuned_planner_config(path: Path = ROBOT_CONFIG) -> PlannerConfig:
    """The planner section of the robot configuration (the tuned settings)."""
    return robot_config(path).planner


# ------------------------------------------------------------------------ courses
@dataclass(frozen=True, slots=True)
class CourseSpec:
    """A course: a world file, or the seed of a generated course."""

    seed: int | None = None
    path: str | None = None

    def world(self) -> World:
        """Load or generate the world."""
        if self.path is not None:
            return load_world(self.path)
        assert self.seed is not None
        return generate_course(self.seed)

    @property
    def label(self) -> str:
        return Path(self.path).stem if self.path is not None else f"course-{self.seed}"


# ------------------------------------------------------------------------ metrics
@dataclass(slots=True)
class CourseMetrics:
    """Metrics of one controller on one course (module docstring; m, s)."""

    course: str
    controller: str
    duration_s: float
    contact: bool
    first_contact_s: float | None
    contact_with: list[str]
    min_clearance_m: float
    path_m: float
    time_in_state_s: dict[str, float]
    stuck_s: float
    manoeuvres: int
    success: bool
    failure: str
    """'' on success, else 'contact: <surface kind>' or 'short path'."""
    speedup: float
    track: list[list[float]] = field(default_factory=list)
    """Every TRACK_STEP-th (t, x, y, z) of the run (s, m; world frame, z up)."""
    pool: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _kind(name: str) -> str:
    if name.startswith("wall"):
        return "wall"
    if name in ("bottom", "surface"):
        return name
    for k in ("pillar", "box", "buoy"):
        if name.startswith(k):
            return k
    return "obstacle"


def _episodes(flags: np.ndarray, dt: float, min_s: float) -> int:
    """Runs of True lasting >= min_s, runs separated by < min_s merged into one."""
    idx = np.flatnonzero(flags)
    if idx.size == 0:
        return 0
    gap = math.ceil(min_s / dt)
    breaks = np.flatnonzero(np.diff(idx) > gap)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]]))
    return int(np.sum((ends - starts + 1) * dt >= min_s - 1e-9))


def course_metrics(r: RunResult, nominal: str = "F") -> CourseMetrics:
    """The metrics of one run (module docstring)."""
    n = r.t.size
    dt = float(r.t[1] - r.t[0]) if n > 1 else 0.02
    pos = np.stack([r.x, r.y, r.z], axis=1) if n else np.zeros((0, 3))
    path = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))) if n > 1 else 0.0
    tis = {s: float(np.sum(r.task == i) * dt) for i, s in enumerate(STATES)}
    w = round(STUCK_WINDOW_S / dt)
    stuck = 0.0
    if n > w:
        disp = np.linalg.norm(pos[w:] - pos[:-w], axis=1)
        stuck = float(np.sum(disp < STUCK_DISTANCE_M) * dt)
    off = (r.task != STATES.index(nominal)) | r.escape
    manoeuvres = _episodes(off, dt, MANOEUVRE_MIN_S)
    names = sorted({c for _, c in r.contacts})
    contact = bool(r.contacts)
    failure = ""
    if contact:
        first = min(r.contacts)
        failure = f"contact: {_kind(first[1])}"
    elif path < SUCCESS_PATH_M:
        failure = "short path"
    track = [
        [round(float(r.t[i]), 2), round(float(r.x[i]), 3), round(float(r.y[i]), 3),
         round(float(r.z[i]), 3)]
        for i in range(0, n, TRACK_STEP)
    ]  # fmt: skip
    return CourseMetrics(
        course=r.course,
        controller=r.controller,
        duration_s=r.duration_s,
        contact=contact,
        first_contact_s=min(r.contacts)[0] if contact else None,
        contact_with=names,
        min_clearance_m=float(np.min(r.clearance)) if n else math.inf,
        path_m=path,
        time_in_state_s=tis,
        stuck_s=stuck,
        manoeuvres=manoeuvres,
        success=not failure,
        failure=failure,
        speedup=r.speedup,
        track=track,
        pool=r.pool,
    )


# -------------------------------------------------------------------- controllers
ControllerBuilder = Callable[[PlannerConfig], Controller]

CONTROLLERS: dict[str, ControllerBuilder] = {
    "tuned": lambda p: PlannerController(p, "tuned"),
    "planner": lambda p: PlannerController(PlannerConfig(), "planner"),
    "reactive": lambda p: ReactiveController(),
    "source": lambda p: source_chain("source"),
}
"""Controller builders by name; each gets the robot configuration's planner section."""


@dataclass(frozen=True, slots=True)
class _Job:
    course: CourseSpec
    controller: str
    cfg: RobotConfig
    planner: PlannerConfig | None
    duration_s: float
    seed: int


def _run_job(job: _Job) -> CourseMetrics:
    world = job.course.world()
    if job.planner is not None:
        ctl: Controller = PlannerController(job.planner, job.controller)
    else:
        ctl = CONTROLLERS[job.controller](job.cfg.planner)
    r = run_course(world, ctl, job.cfg, duration_s=job.duration_s, seed=job.seed)
    r.course = job.course.label
    return course_metrics(r)


def evaluate(
    courses: Sequence[CourseSpec],
    controllers: Sequence[str | tuple[str, PlannerConfig]],
    cfg: RobotConfig | None = None,
    *,
    duration_s: float = 120.0,
    jobs: int = 1,
    progress: Callable[[CourseMetrics], None] | None = None,
) -> list[CourseMetrics]:
    """Run every controller on every course; at most 2 worker processes (``jobs``).

    A controller is a name of :data:`CONTROLLERS` or (label, planner settings). The sensor
    noise seed of a run is the course's seed (0 for a file), the same for every
    controller. Results come back in (course, controller) order; ``progress`` is called
    as each run finishes.
    """
    cfg = RobotConfig() if cfg is None else cfg
    todo: list[_Job] = []
    for c in courses:
        for ctl in controllers:
            name, pc = (ctl, None) if isinstance(ctl, str) else ctl
            if pc is None and name not in CONTROLLERS:
                raise ValueError(f"controller {name!r} is not one of {sorted(CONTROLLERS)}")
            todo.append(_Job(c, name, cfg, pc, duration_s, c.seed or 0))
    out: list[CourseMetrics | None] = [None] * len(todo)
    jobs = max(1, min(int(jobs), 2))
    if jobs == 1:
        for i, j in enumerate(todo):
            out[i] = _run_job(j)
            if progress is not None:
                progress(out[i])  # type: ignore[arg-type]
    else:
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futs = {pool.submit(_run_job, j): i for i, j in enumerate(todo)}
            for f in cf.as_completed(futs):
                m = f.result()
                out[futs[f]] = m
                if progress is not None:
                    progress(m)
    return [m for m in out if m is not None]


# ------------------------------------------------------------------------ summary
@dataclass(slots=True)
class Summary:
    """Per-controller summary of a set of runs (m, s)."""

    controller: str
    runs: int
    successes: int
    contacts: int
    clearance_quantiles_m: tuple[float, float, float, float]
    """Minimum clearance per course: 0th, 10th, 50th, 90th percentile (m)."""
    mean_path_m: float
    mean_stuck_s: float
    mean_manoeuvres: float
    failures: dict[str, int]
    speedup_median: float

    @property
    def success_rate(self) -> float:
        return self.successes / self.runs if self.runs else 0.0


def summarize(metrics: Iterable[CourseMetrics]) -> list[Summary]:
    """One :class:`Summary` per controller, in first-seen order."""
    groups: dict[str, list[CourseMetrics]] = {}
    for m in metrics:
        groups.setdefault(m.controller, []).append(m)
    out = []
    for name, ms in groups.items():
        clr = np.array([m.min_clearance_m for m in ms])
        q = np.quantile(clr, [0.0, 0.1, 0.5, 0.9]) if clr.size else np.zeros(4)
        fails: dict[str, int] = {}
        for m in ms:
            if m.failure:
                fails[m.failure] = fails.get(m.failure, 0) + 1
        out.append(
            Summary(
                controller=name,
                runs=len(ms),
                successes=sum(m.success for m in ms),
                contacts=sum(m.contact for m in ms),
                clearance_quantiles_m=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                mean_path_m=float(np.mean([m.path_m for m in ms])),
                mean_stuck_s=float(np.mean([m.stuck_s for m in ms])),
                mean_manoeuvres=float(np.mean([m.manoeuvres for m in ms])),
                failures=dict(sorted(fails.items())),
                speedup_median=float(np.median([m.speedup for m in ms])),
            )
        )
    return out


def table(summaries: Sequence[Summary]) -> Any:
    """A rich Table of the summaries."""
    from rich.table import Table

    t = Table(title="auv eval: success = no contact and >= 8 m in the run")
    for col in (
        "controller",
        "success",
        "contact",
        "clearance m p0/p10/p50",
        "path m",
        "stuck s",
        "manoeuvres",
        "failures",
        "x real time",
    ):
        t.add_column(col, overflow="fold")
    for s in summaries:
        q = s.clearance_quantiles_m
        t.add_row(
            s.controller,
            f"{s.successes}/{s.runs} ({100 * s.success_rate:.0f}%)",
            str(s.contacts),
            f"{q[0]:.2f}/{q[1]:.2f}/{q[2]:.2f}",
            f"{s.mean_path_m:.1f}",
            f"{s.mean_stuck_s:.1f}",
            f"{s.mean_manoeuvres:.1f}",
            ", ".join(f"{k} {v}" for k, v in s.failures.items()) or "-",
            f"{s.speedup_median:.0f}x",
        )
    return t


# ------------------------------------------------------------------------- report
def write_report(
    folder: Path, metrics: Sequence[CourseMetrics], summaries: Sequence[Summary], command: str
) -> Path:
    """Write ``metrics.json``, ``summary.json``, the plots (PNG) and ``index.html`` into
    ``folder``; returns the HTML page's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(
        json.dumps([dataclasses.asdict(m) for m in metrics], indent=1)
    )
    (folder / "summary.json").write_text(
        json.dumps(
            [{**dataclasses.asdict(s), "success_rate": s.success_rate} for s in summaries],
            indent=1,
        )
    )
    names = [s.controller for s in summaries]

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(names, [100 * s.success_rate for s in summaries], color="tab:blue")
    for i, s in enumerate(summaries):
        ax.text(i, 100 * s.success_rate + 1, f"{100 * s.success_rate:.0f}%", ha="center")
    ax.set_ylim(0, 110)
    ax.set_ylabel("success (%)")
    ax.set_title(f"success per controller ({summaries[0].runs if summaries else 0} courses)")
    fig.tight_layout()
    fig.savefig(folder / "success.png", dpi=100)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = [float(b) for b in np.linspace(-0.05, 1.5, 32)]
    for name in names:
        v = [min(m.min_clearance_m, 1.5) for m in metrics if m.controller == name]
        ax.hist(v, bins=bins, histtype="step", label=name, linewidth=1.5)
    ax.set_xlabel("minimum clearance per course (m)")
    ax.set_ylabel("courses")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "clearance.png", dpi=100)
    plt.close(fig)

    courses = list(dict.fromkeys(m.course for m in metrics))[:4]
    trajs = []
    for k, course in enumerate(courses):
        spec = _course_world(course)
        fig, ax = plt.subplots(figsize=(7, 3.8))
        if spec is not None:
            _draw_world(ax, spec)
        for m in metrics:
            if m.course != course or not m.track:
                continue
            tr = np.array(m.track)
            style = "-" if m.success else "--"
            ax.plot(tr[:, 1], tr[:, 2], style, label=f"{m.controller} ({m.failure or 'ok'})")
        ax.set_aspect("equal")
        ax.set_title(f"{course}: tracks seen from above")
        ax.legend(fontsize=7, loc="upper right")
        fig.tight_layout()
        fname = f"track{k}.png"
        fig.savefig(folder / fname, dpi=100)
        plt.close(fig)
        trajs.append(fname)

    rows = "".join(
        f"<tr><td>{s.controller}</td><td>{s.successes}/{s.runs} "
        f"({100 * s.success_rate:.1f}%)</td><td>{s.contacts}</td>"
        f"<td>{'/'.join(f'{v:.2f}' for v in s.clearance_quantiles_m)}</td>"
        f"<td>{s.mean_path_m:.1f}</td><td>{s.mean_stuck_s:.1f}</td>"
        f"<td>{s.mean_manoeuvres:.1f}</td>"
        f"<td>{', '.join(f'{k}: {v}' for k, v in s.failures.items()) or '-'}</td>"
        f"<td>{s.speedup_median:.0f}x</td></tr>"
        for s in summaries
    )
    imgs = "".join(f'<img src="{f}">' for f in ["success.png", "clearance.png", *trajs])
    html = f"""<!doctype html><html><head><meta charset="utf-8"><title>auv eval</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{padding:2px 8px;border:1px solid #ccc}}
table{{border-collapse:collapse}}img{{display:block;margin:1em 0}}</style></head><body>
<h1>auv eval</h1><p><code>{command}</code></p>
<p>Success: no contact (walls, bottom, obstacles, the surface from below) and at least
{SUCCESS_PATH_M:g} m travelled. Clearance quantiles: 0th/10th/50th/90th percentile of the
per-course minimum (m).</p>
<table><tr><th>controller</th><th>success</th><th>contact</th><th>min clearance</th>
<th>mean path (m)</th><th>mean stuck (s)</th><th>manoeuvres</th><th>failures</th>
<th>speed-up</th></tr>{rows}</table>{imgs}
<p>Per-run metrics: <a href="metrics.json">metrics.json</a>.</p></body></html>"""
    page = folder / "index.html"
    page.write_text(html)
    return page


def _course_world(label: str) -> World | None:
    if label.startswith("course-"):
        try:
            return generate_course(int(label.removeprefix("course-")))
        except ValueError:
            return None
    return None


def _draw_world(ax: Any, w: World) -> None:
    import matplotlib.patches as mp

    p = w.spec.pool
    ax.add_patch(mp.Rectangle((-p.length / 2, -p.width / 2), p.length, p.width, fill=False, lw=2))
    for c in w.spec.cylinder:
        ax.add_patch(mp.Circle(c.center, c.radius, color="0.4"))
    for s in w.spec.sphere:
        ax.add_patch(mp.Circle(s.center[:2], s.radius, color="tab:orange", alpha=0.6))
    for b in w.spec.box:
        ang = math.radians(b.yaw_deg)
        hx, hy = b.size[0] / 2, b.size[1] / 2
        cx, cy = b.center[0], b.center[1]
        corner = (
            cx - hx * math.cos(ang) + hy * math.sin(ang),
            cy - hx * math.sin(ang) - hy * math.cos(ang),
        )
        ax.add_patch(
            mp.Rectangle(corner, b.size[0], b.size[1], angle=b.yaw_deg, color="tab:green",
                         alpha=0.5)
        )  # fmt: skip
    ax.set_xlim(-p.length / 2 - 0.3, p.length / 2 + 0.3)
    ax.set_ylim(-p.width / 2 - 0.3, p.width / 2 + 0.3)


# ------------------------------------------------------------------------- tuning
TUNE_BASE: dict[str, Any] = {
    "chain": {"lam": {"D": 0.01, "U": 0.01}},
    "mission": {
        "echo_hold_s": 0.3,
        "escape_back_m": 0.6,
        "escape_vertical_m": 0.3,
        "escape_side_blocked_m": 1.0,
        "escape_front_stuck_m": 1.0,
    },
}
"""Settings every tuning candidate shares: the bottom and surface must not drive the chain
(lambda_D = lambda_U = 0.01/m), lost echoes are held for 0.3 s, a front under 0.6 m backs
off first, the bottom/surface push starts at 0.3 m (the earlier rounds' choices) and a
side is re-picked mid-escape only under 1 m and a boxed-in escape (latched 20 s) blocks
only under 1 m (both chosen on the selection seeds after the tuning seeds tied,
docs/evaluation.md "Fourth round")."""

TUNED_RULES = ROBOT_CONFIG.parent / "rules-auv0.toml"
"""The tuned rule base (yaw sets scaled, counter-steer rules) that config/auv0.toml names."""

TUNE_GRID: dict[str, tuple[Any, ...]] = {
    "mission.return_until_q": (0.5, 0.8),
    "depth_hold.enabled": (False, True),
    "fuzzy.rules": (None, str(TUNED_RULES)),
}
"""The search space of ``auv eval --tune`` (every combination is tried, ranked by
:func:`rank`); ``chain.lam_horizontal`` would set lambda of F, B, L, R (1/m). A rules
value is a rule-base file (None: the SPEC's 21 rules)."""


def _label(v: Any) -> str:
    if isinstance(v, str):
        return Path(v).name
    if v is None or isinstance(v, bool):
        return str(v)
    return f"{v:g}"


def _toml_ready(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without its None values (TOML has no null; a key left out is its default)."""
    return {k: _toml_ready(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}


def tune_candidates() -> list[tuple[str, dict[str, Any]]]:
    """Every combination of :data:`TUNE_GRID` on top of :data:`TUNE_BASE`, as (label,
    planner-section dict)."""
    import itertools

    keys = list(TUNE_GRID)
    out = []
    for values in itertools.product(*(TUNE_GRID[k] for k in keys)):
        d: dict[str, Any] = json.loads(json.dumps(TUNE_BASE))
        for k, v in zip(keys, values, strict=True):
            sec, key = k.split(".")
            if key == "lam_horizontal":
                d.setdefault(sec, {}).setdefault("lam", {}).update(dict.fromkeys("FBLR", v))
            else:
                d.setdefault(sec, {})[key] = v
        label = " ".join(
            f"{sec if key == 'enabled' else key}={_label(v)}"
            for (sec, key), v in zip((k.split(".") for k in keys), values, strict=True)
        )
        out.append((label, d))
    return out


def rank(summaries: Sequence[Summary]) -> list[Summary]:
    """Best first: most successes, then the larger 10th-percentile clearance, then the
    longer mean path."""
    return sorted(
        summaries,
        key=lambda s: (-s.successes, -s.clearance_quantiles_m[1], -s.mean_path_m),
    )


# ---------------------------------------------------------------------------- CLI
def add_eval_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``auv eval`` on the ``auv`` command's subparsers."""
    ev = subparsers.add_parser(
        "eval", help="evaluate the planner and baselines on seeded courses, headless"
    )
    ev.add_argument("--courses", type=int, default=20, help="number of generated courses")
    ev.add_argument("--seed", type=int, default=1000, help="seed of the first course")
    ev.add_argument("--world", action="append", default=[], help="a world file (repeatable)")
    ev.add_argument("--duration", type=float, default=120.0, help="simulated s per run")
    ev.add_argument("--jobs", type=int, default=1, help="worker processes (at most 2)")
    ev.add_argument(
        "--controllers",
        default="tuned,reactive,source",
        help=f"comma-separated, of {','.join(CONTROLLERS)}",
    )
    ev.add_argument(
        "--config",
        type=Path,
        default=ROBOT_CONFIG,
        help="robot configuration TOML (default: config/auv0.toml, the tuned settings)",
    )
    ev.add_argument("--out", type=Path, default=None, help="report folder")
    ev.add_argument(
        "--tune",
        action="store_true",
        help="search TUNE_GRID for the planner on these courses and print the best settings "
        "(with --select, the best on the selection sets among the top candidates)",
    )
    ev.add_argument(
        "--select",
        default="",
        help="with --tune: comma-separated first seeds of selection sets; the candidates "
        "within --select-within successes of the best are run on them and ranked again",
    )
    ev.add_argument("--select-courses", type=int, default=100, help="courses per selection set")
    ev.add_argument(
        "--select-within",
        type=int,
        default=1,
        help="tuning successes below the best that still go to the selection",
    )
    ev.set_defaults(func=cmd_eval)
    return ev


def cmd_eval(args: argparse.Namespace) -> int:
    """Run ``auv eval``."""
    from rich.console import Console
    from rich.progress import Progress

    console = Console()
    if not console.is_terminal:  # a log file: wide enough for the table
        console = Console(width=200)
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"auv eval: configuration error:\n{exc}", file=sys.stderr)
        return 2
    names: list[str | tuple[str, PlannerConfig]]
    cands = tune_candidates() if args.tune else []
    if args.tune:
        names = [(lab, PlannerConfig.model_validate(d)) for lab, d in cands]
    else:
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    bad = [n for n in names if isinstance(n, str) and n not in CONTROLLERS]
    if bad:
        print(
            f"auv eval: unknown controller(s) {bad}; known: {sorted(CONTROLLERS)}", file=sys.stderr
        )
        return 2
    courses = [CourseSpec(path=str(p)) for p in args.world]
    courses += [CourseSpec(seed=args.seed + i) for i in range(args.courses)]
    t0 = time.perf_counter()

    def run(
        label: str, cs: list[CourseSpec], ns: Sequence[str | tuple[str, PlannerConfig]]
    ) -> list[CourseMetrics]:
        with Progress(console=console, transient=False) as bar:
            task = bar.add_task(label, total=len(cs) * len(ns))
            return evaluate(
                cs,
                ns,
                cfg,
                duration_s=args.duration,
                jobs=args.jobs,
                progress=lambda m: bar.advance(task),
            )

    metrics = run(f"{len(courses)} courses x {len(names)} controllers", courses, names)
    wall = time.perf_counter() - t0
    sums = summarize(metrics)
    n_runs, sim_s = len(metrics), sum(m.duration_s for m in metrics)
    if args.tune:
        sums = rank(sums)
        console.print(table(sums))
        sel = [int(x) for x in args.select.split(",") if x.strip()]
        if sel:
            floor = sums[0].successes - args.select_within
            keep = [x.controller for x in sums if x.successes >= floor]
            picked = [n for n in names if isinstance(n, tuple) and n[0] in keep]
            sel_courses = [
                CourseSpec(seed=s0 + i) for s0 in sel for i in range(args.select_courses)
            ]
            console.print(
                f"selection: {len(picked)} candidate(s) within {args.select_within} of the "
                f"best, on {len(sel_courses)} courses (seeds {', '.join(map(str, sel))}.., "
                f"{args.select_courses} each)",
                markup=False,
            )
            sel_metrics = run("selection", sel_courses, picked)
            n_runs += len(sel_metrics)
            sim_s += sum(m.duration_s for m in sel_metrics)
            wall = time.perf_counter() - t0
            metrics = sel_metrics  # the report shows the selection
            sums = rank(summarize(sel_metrics))
            console.print(table(sums))
        best = dict(cands)[sums[0].controller]
        import tomli_w

        console.print("best settings (the [planner] of config/auv0.toml):", markup=False)
        shown = _toml_ready(best)
        rules = shown.get("fuzzy", {}).get("rules")
        if rules is not None and Path(rules).parent == ROBOT_CONFIG.parent:
            shown["fuzzy"]["rules"] = Path(rules).name  # relative to the robot file
        console.print(tomli_w.dumps({"planner": shown}), markup=False)
    else:
        console.print(table(sums))
    console.print(
        f"{n_runs} runs, {sim_s:.0f} s simulated in {wall:.1f} s wall "
        f"({sim_s / wall:.0f}x real time over {max(1, min(args.jobs, 2))} worker(s))"
    )
    if args.out is not None:
        cmd = "auv " + " ".join(sys.argv[1:]) if sys.argv[1:] else "auv eval"
        page = write_report(args.out, metrics, sums, cmd)
        console.print(f"report: {page}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.sim.evaluate``: the same as ``auv eval``."""
    parser = argparse.ArgumentParser(prog="auv")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_eval_parser(sub)
    args = parser.parse_args(["eval", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
