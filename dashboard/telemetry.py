"""What the dashboard knows: the latest message of each stream, health, a short history.

Pure: the async shell hands in each message with the host monotonic time (ns) at which it
was taken off the bus, and asks for JSON-ready views. Nothing here reads a clock.

- ``update(stream, msg, now_ns)`` keeps the latest message of a stream and its arrival.
- ``tick(now_ns)`` (once per refresh, at ``rate_hz``) appends one row to the motor history
  (planner command and actuation's real command, rad/s; None where the stream is silent
  or older than ``stale_s``) and extends the trail of the path.
- ``status``, ``state``, ``frame`` and ``history`` are the views the API serves.

Pose of the robot: simulation ground truth (:class:`SimTruth`) while it is fresh, else the
estimate (:class:`EstimatedState`: attitude and depth measured, x and y dead-reckoned from
surge speed and yaw, marked ``"estimate"``).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import msgspec

from dashboard.geometry import body_to_world, dead_reckon, rpy_to_wxyz
from services.common.keys import SERVICE_NAMES
from services.common.messages import (
    STATES,
    ActuationCommand,
    BridgeStatus,
    EstimatedState,
    EstopState,
    Message,
    PlannerCommand,
    Prediction,
    SimTruth,
)

STREAMS: dict[str, type[Message]] = {
    "state": EstimatedState,
    "prediction": Prediction,
    "planner": PlannerCommand,
    "actuation": ActuationCommand,
    "estop": EstopState,
    "bridge": BridgeStatus,
    "truth": SimTruth,
}
"""Stream name (as in the API's JSON) -> message type."""

MOTORS = ("thrust", "steer", "ballast")


@dataclass(frozen=True, slots=True)
class Pose:
    """Robot pose in the world frame: position (m, z up), attitude (roll, pitch, yaw rad)."""

    position: tuple[float, float, float]
    rpy: tuple[float, float, float]
    source: str
    """``"truth"`` (simulation) or ``"estimate"`` (sensing, x/y dead-reckoned)."""


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


class Telemetry:
    """Latest messages, liveliness and the recent history seen by the dashboard."""

    def __init__(
        self,
        *,
        rate_hz: float = 20.0,
        history_s: float = 30.0,
        trail_points: int = 600,
        stale_s: float = 1.0,
        obstacle_points: int = 600,
    ) -> None:
        self.rate_hz = rate_hz
        self.stale_ns = int(stale_s * 1e9)
        self.latest: dict[str, Message] = {}
        self.rx_ns: dict[str, int] = {}
        self.counts: dict[str, int] = dict.fromkeys(STREAMS, 0)
        self.health: dict[str, bool] = dict.fromkeys(SERVICE_NAMES, False)
        rows = max(2, math.ceil(history_s * rate_hz))
        self.history_rows: collections.deque[list[float | None]] = collections.deque(maxlen=rows)
        self.trail: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=trail_points
        )
        self.obstacles_world: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=obstacle_points
        )
        self._dr_position = (0.0, 0.0, 0.0)
        self._dr_t_s: float | None = None

    # ----------------------------------------------------------------- inputs
    def update(self, stream: str, msg: Message, now_ns: int) -> None:
        """Keep ``msg`` as the latest of ``stream``, received at ``now_ns`` (host monotonic)."""
        if stream not in STREAMS:
            raise KeyError(f"unknown stream {stream!r}; expected one of {list(STREAMS)}")
        self.latest[stream] = msg
        self.rx_ns[stream] = now_ns
        self.counts[stream] += 1
        if isinstance(msg, EstimatedState):
            self._on_state(msg, now_ns)

    def set_health(self, service: str, alive: bool) -> None:
        """Record a liveliness change of ``service``."""
        self.health[service] = alive

    def _on_state(self, msg: EstimatedState, now_ns: int) -> None:
        yaw = msg.attitude_rad[2] if len(msg.attitude_rad) == 3 else 0.0
        if self._dr_t_s is not None:
            dt = min(max(msg.t_s - self._dr_t_s, 0.0), 1.0)
            self._dr_position = dead_reckon(self._dr_position, yaw, msg.surge_m_s, msg.depth_m, dt)
        else:
            self._dr_position = (0.0, 0.0, -msg.depth_m)
        self._dr_t_s = msg.t_s
        pose = self.pose(now_ns)
        if pose is not None and msg.obstacles_body_m:
            pts = body_to_world(msg.obstacles_body_m, pose.position, rpy_to_wxyz(*pose.rpy))
            self.obstacles_world.extend((float(p[0]), float(p[1]), float(p[2])) for p in pts)

    # ---------------------------------------------------------------- queries
    def fresh(self, stream: str, now_ns: int) -> Message | None:
        """The latest message of ``stream`` if it is younger than ``stale_s``, else None."""
        msg = self.latest.get(stream)
        if msg is None or now_ns - self.rx_ns[stream] > self.stale_ns:
            return None
        return msg

    def age_s(self, stream: str, now_ns: int) -> float | None:
        """Seconds since ``stream`` last delivered, None if it never did."""
        if stream not in self.rx_ns:
            return None
        return (now_ns - self.rx_ns[stream]) / 1e9

    def pose(self, now_ns: int) -> Pose | None:
        """The pose to draw: fresh ground truth, else the estimate, else None."""
        truth = self.fresh("truth", now_ns)
        if isinstance(truth, SimTruth) and len(truth.position_m) == 3:
            p, a = truth.position_m, truth.attitude_rad
            return Pose((p[0], p[1], p[2]), (a[0], a[1], a[2]), "truth")
        state = self.latest.get("state")
        if isinstance(state, EstimatedState) and len(state.attitude_rad) == 3:
            a = state.attitude_rad
            return Pose(self._dr_position, (a[0], a[1], a[2]), "estimate")
        return None

    def tick(self, now_ns: int) -> None:
        """Append one history row and extend the trail (call once per refresh)."""
        row: list[float | None] = [now_ns / 1e9]
        for stream in ("planner", "actuation"):
            msg = self.fresh(stream, now_ns)
            for m in MOTORS:
                row.append(_finite_or_none(float(getattr(msg, m))) if msg is not None else None)
        self.history_rows.append(row)
        pose = self.pose(now_ns)
        if pose is not None and (not self.trail or math.dist(self.trail[-1], pose.position) > 0.01):
            self.trail.append(pose.position)

    # ------------------------------------------------------------------ views
    def status(self, now_ns: int) -> dict[str, Any]:
        """Health, mode, e-stop, command source, bridge counters, depth and speed."""
        pred = self.fresh("prediction", now_ns)
        plan = self.fresh("planner", now_ns)
        act = self.fresh("actuation", now_ns)
        est = self.latest.get("estop")
        state = self.fresh("state", now_ns)
        bridge = self.latest.get("bridge")
        mode = None
        if isinstance(pred, Prediction):
            mode = pred.mode
        elif isinstance(plan, PlannerCommand):
            mode = plan.mode
        estop: dict[str, Any] = {"known": False, "engaged": None, "source": "", "reason": ""}
        if isinstance(est, EstopState):
            estop = {
                "known": True,
                "engaged": est.engaged,
                "source": est.source,
                "reason": est.reason,
                "age_s": self.age_s("estop", now_ns),
            }
        return {
            "health": dict(self.health),
            "mode": mode,
            "nominal": pred.nominal if isinstance(pred, Prediction) else None,
            "estop": estop,
            "source": act.source if isinstance(act, ActuationCommand) else None,
            "reason": act.reason if isinstance(act, ActuationCommand) else "",
            "bridge": msgspec.to_builtins(bridge) if isinstance(bridge, BridgeStatus) else None,
            "depth_m": state.depth_m if isinstance(state, EstimatedState) else None,
            "surge_m_s": state.surge_m_s if isinstance(state, EstimatedState) else None,
            "ages_s": {s: self.age_s(s, now_ns) for s in STREAMS},
            "counts": dict(self.counts),
        }

    def state(self) -> dict[str, Any]:
        """The latest message of each stream as JSON-ready dicts (None when never seen)."""
        return {
            s: (msgspec.to_builtins(self.latest[s]) if s in self.latest else None) for s in STREAMS
        }

    def frame(self, now_ns: int) -> dict[str, Any]:
        """One WebSocket telemetry frame: status, chain, motors, pose, ranges."""
        pred = self.fresh("prediction", now_ns)
        state = self.fresh("state", now_ns)
        pose = self.pose(now_ns)
        chain = None
        if isinstance(pred, Prediction):
            chain = {
                "q": dict(zip(STATES, pred.q, strict=False)),
                "most": pred.most,
                "second": pred.second,
                "nominal": pred.nominal,
                "escape": pred.escape,
            }
        return {
            "type": "frame",
            "t_s": now_ns / 1e9,
            "status": self.status(now_ns),
            "chain": chain,
            "motors": self.history_rows[-1] if self.history_rows else None,
            "ranges_m": state.ranges_m if isinstance(state, EstimatedState) else None,
            "pose": (
                {"position_m": pose.position, "rpy_rad": pose.rpy, "source": pose.source}
                if pose is not None
                else None
            ),
        }

    def history(self) -> dict[str, Any]:
        """The motor history: ``columns`` names and ``rows`` (t_s, then six rad/s values)."""
        return {
            "type": "history",
            "columns": ["t_s", *(f"{s}_{m}" for s in ("planner", "actuation") for m in MOTORS)],
            "rows": list(self.history_rows),
        }
