"""Every Zenoh key expression of the stack, built from one robot-id prefix.

All keys live under ``auv/<robot>/``. Services never spell a key literally: they ask a
:class:`Keys` built from the robot id in the configuration.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")

SERVICE_NAMES = ("bridge", "sensing", "planner", "actuation", "dashboard", "sim")


@dataclass(frozen=True, slots=True)
class Keys:
    """Key expressions of one robot."""

    robot: str = "auv0"

    def __post_init__(self) -> None:
        if not ROBOT_ID_RE.match(self.robot):
            raise ValueError(
                f"robot id {self.robot!r} is not a valid key chunk "
                "(1-32 of letters, digits, '_' and '-')"
            )

    @property
    def prefix(self) -> str:
        return f"auv/{self.robot}"

    @property
    def sensors(self) -> str:
        """Raw SENSORS frames as the bridge received them (:class:`SensorFrame`)."""
        return f"{self.prefix}/bridge/sensors"

    @property
    def bridge_status(self) -> str:
        """Link state and counters of the bridge (:class:`BridgeStatus`)."""
        return f"{self.prefix}/bridge/status"

    @property
    def motors_out(self) -> str:
        """MOTORS frames as the bridge really wrote them (:class:`MotorsSent`)."""
        return f"{self.prefix}/bridge/motors"

    @property
    def state(self) -> str:
        """Estimated state (:class:`EstimatedState`)."""
        return f"{self.prefix}/sensing/state"

    @property
    def prediction(self) -> str:
        """The chain's state probabilities (:class:`Prediction`)."""
        return f"{self.prefix}/planner/prediction"

    @property
    def planner_command(self) -> str:
        """The fuzzy controller's three speeds (:class:`PlannerCommand`)."""
        return f"{self.prefix}/planner/command"

    @property
    def mission(self) -> str:
        """Nominal task and mode requests (:class:`MissionRequest`)."""
        return f"{self.prefix}/planner/mission"

    @property
    def actuation_command(self) -> str:
        """What actuation really sent (:class:`ActuationCommand`)."""
        return f"{self.prefix}/actuation/command"

    @property
    def teleop(self) -> str:
        """Operator override (:class:`TeleopCommand`)."""
        return f"{self.prefix}/teleop"

    @property
    def estop(self) -> str:
        """Emergency-stop requests and the latched state (:class:`EstopState`)."""
        return f"{self.prefix}/estop"

    @property
    def estop_request(self) -> str:
        """Engage / clear requests for the e-stop (:class:`EstopRequest`)."""
        return f"{self.prefix}/estop/request"

    @property
    def sim_truth(self) -> str:
        """Simulation only: ground truth (:class:`SimTruth`)."""
        return f"{self.prefix}/sim/truth"

    def health(self, service: str) -> str:
        """Liveliness token of one running service."""
        if service not in SERVICE_NAMES:
            raise ValueError(f"unknown service {service!r}; expected one of {SERVICE_NAMES}")
        return f"{self.prefix}/health/{service}"

    @property
    def health_all(self) -> str:
        return f"{self.prefix}/health/*"
