"""Bus message schemas: pinned, round-tripped, and strict about what they accept."""

from __future__ import annotations

import json

import msgspec
import pytest

from services.common import messages as m
from services.common.keys import Keys
from tests.vectors.make_message_schemas import OUT, message_types, schemas

EXAMPLES: dict[str, m.Message] = {
    "SensorFrame": m.SensorFrame(
        seq=7,
        t_ms=140,
        rx_ns=5,
        sonar_mm=[250, 65535, 1000, 2000, 400, 300],
        sonar_age_ms=[1, 2, 3, 4, 5, 6],
        accel_raw=[0, 0, 16384],
        gyro_raw=[1, -1, 0],
        pressure_raw=101325,
        encoders=[10, -5, 0],
        flags=0,
    ),
    "EstimatedState": m.EstimatedState(
        seq=7,
        t_ms=140,
        t_s=0.14,
        ranges_m=[0.25, None, 1.0, 2.0, 0.4, 0.3],
        depth_m=0.4,
        attitude_rad=[0.0, 0.01, 0.2],
        rates_rad_s=[0.0, 0.0, 0.1],
        ang_accel_rad_s2=[0.0, 0.0, 0.0],
        surge_m_s=0.2,
        motor_speed_rad_s=[20.0, 0.0, 0.0],
        obstacles_body_m=[[0.5, 0.0, 0.0]],
    ),
    "Prediction": m.Prediction(
        seq=7,
        t_ms=140,
        q=[0.0, 0.9, 0.1, 0, 0, 0, 0],
        most="F",
        second="B",
        nominal="F",
        mode="auto",
    ),
    "PlannerCommand": m.PlannerCommand(seq=7, t_ms=140, thrust=20.0, steer=0.0, ballast=0.0),
    "ActuationCommand": m.ActuationCommand(
        seq=7, t_ms=140, thrust=20.0, steer=0.0, ballast=0.0, pwm=[170, 0, 0], source="auto"
    ),
    "MotorsSent": m.MotorsSent(motor_seq=1, ref_seq=7, pwm=[170, 0, 0], tx_ns=9),
    "TeleopCommand": m.TeleopCommand(
        client="op", seq=1, thrust=5.0, steer=0.0, ballast=0.0, stamp_ns=1
    ),
    "EstopRequest": m.EstopRequest(engage=True, reason="test"),
    "EstopState": m.EstopState(engaged=True, source="operator"),
    "MissionRequest": m.MissionRequest(nominal="L", mode="hold"),
    "BridgeStatus": m.BridgeStatus(connected=True, port="/dev/ttyUSB0"),
    "SimTruth": m.SimTruth(
        t_s=1.0,
        position_m=[0, 0, -0.4],
        attitude_rad=[0, 0, 0],
        velocity_m_s=[0.2, 0, 0],
        depth_m=0.4,
        contact=False,
    ),
}


def test_schemas_are_pinned() -> None:
    """A schema change must be deliberate: regenerate with make_message_schemas.py."""
    assert json.loads(OUT.read_text()) == json.loads(json.dumps(schemas(), sort_keys=True))


def test_every_message_has_an_example() -> None:
    assert {t.__name__ for t in message_types()} == set(EXAMPLES)


@pytest.mark.parametrize("kind", message_types(), ids=lambda t: t.__name__)
def test_round_trip(kind: type[m.Message]) -> None:
    msg = EXAMPLES[kind.__name__]
    assert m.decode(m.encode(msg), kind) == msg


def test_unknown_and_missing_fields_are_named() -> None:
    with pytest.raises(msgspec.ValidationError, match="unknown field `speed`"):
        m.decode(b'{"engage": true, "speed": 1}', m.EstopRequest)
    with pytest.raises(msgspec.ValidationError, match="missing required field `engage`"):
        m.decode(b"{}", m.EstopRequest)
    with pytest.raises(msgspec.ValidationError, match=r"\$\.most"):
        m.decode(
            m.encode(EXAMPLES["Prediction"]).replace(b'"most":"F"', b'"most":"X"'), m.Prediction
        )


def test_keys_live_under_the_robot_prefix() -> None:
    k = Keys("auv7")
    keys = [
        getattr(k, n) for n in dir(Keys) if isinstance(getattr(Keys, n), property) and n != "prefix"
    ]
    assert all(key.startswith("auv/auv7/") for key in keys)
    assert len(set(keys)) == len(keys)
    assert k.state == "auv/auv7/sensing/state" and k.health("planner") == "auv/auv7/health/planner"
    with pytest.raises(ValueError, match="robot id"):
        Keys("a/b")
    with pytest.raises(ValueError, match="unknown service"):
        k.health("nope")
