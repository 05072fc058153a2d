import json

import pytest

from bus.messages import EVENT_ADAPTER, ContactEvent, Posture, TaskRecord, decode, encode, model_for
from fabcore.errors import PayloadError
from fabcore.scenario import Scenario


def posture() -> Posture:
    return Posture(robot_id="R1", k=3, t_s=0.3, x_m=1.0, y_m=2.0, yaw_rad=0.1, v_mps=0.2, omega_radps=0.0)


def test_roundtrip_carries_the_schema_version() -> None:
    raw = encode(posture())
    assert json.loads(raw)["schema_version"] == 1
    assert decode("k", raw, Posture) == posture()


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", "not JSON"),
        (b'{"schema_version": 2, "robot_id": "R1"}', "schema_version"),
        (b'{"schema_version": 1, "robot_id": "R1", "k": "three"}', "Posture"),
        (b'{"schema_version":1,"robot_id":"R1","k":0,"t_s":0,"x_m":NaN,"y_m":0,"yaw_rad":0,'
         b'"v_mps":0,"omega_radps":0}', "x_m"),
        (encode(posture())[:-1] + b',"extra": 1}', "extra"),
    ],
)
def test_invalid_payloads_raise_payload_error_naming_key_and_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(PayloadError) as info:
        decode("fab/demo/robot/R1/posture", payload, Posture)
    assert info.value.key == "fab/demo/robot/R1/posture"
    assert reason in str(info.value)


def test_models_are_frozen() -> None:
    p = posture()
    with pytest.raises(Exception, match="frozen"):
        p.x_m = 3.0  # type: ignore[misc]


def test_event_union_is_tagged_by_kind() -> None:
    ev = EVENT_ADAPTER.validate_json(b'{"kind":"contact","a":"R1","b":"M3","t_s":1.0,"x_m":0,"y_m":0}')
    assert isinstance(ev, ContactEvent)


def test_model_for_stored_keys() -> None:
    assert model_for("robot", "posture") is Posture
    assert model_for("task", None) is TaskRecord
    assert model_for("scenario", None) is Scenario
    assert model_for("events", None) is None
