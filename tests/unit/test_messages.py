import json
import math
from typing import get_args

import pytest

from bus.messages import (
    EVENT_ADAPTER,
    TASK_TRANSITIONS,
    ContactEvent,
    MachineState,
    MachineStatus,
    OrderState,
    OrderStatus,
    Posture,
    RobotState,
    RobotStatus,
    TaskRecord,
    TaskStatus,
    decode,
    encode,
    model_for,
)
from fabcore.errors import IllegalTransition, PayloadError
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


def transport(**kw: object) -> TaskRecord:
    return TaskRecord.model_validate({"task_id": "T1", "kind": "transport", "order_id": "O1", "part": 0,
                                      "status": "open", "history": [(0.0, "open", None)], **kw})


def test_a_transport_task_walks_its_lifecycle_with_one_history_entry_per_step() -> None:
    rec = transport()
    awarded = rec.transition("awarded", t_s=1.0, assignee="R1", price=4.5, round=1)
    picked = awarded.transition("picked_up", t_s=2.0, assignee="R1")
    delivered = picked.transition("delivered", t_s=3.5, assignee="R1")
    assert (delivered.status, delivered.assignee, delivered.price, delivered.round) == ("delivered", "R1", 4.5, 1)
    assert delivered.history == [(0.0, "open", None), (1.0, "awarded", "R1"), (2.0, "picked_up", "R1"),
                                 (3.5, "delivered", "R1")]
    assert rec.status == "open" and rec.history == [(0.0, "open", None)]  # a copy: the original is unchanged
    assert decode("k", encode(delivered), TaskRecord) == delivered


def test_a_declined_or_lost_task_is_reopened_without_assignee_and_price() -> None:
    awarded = transport().transition("awarded", t_s=1.0, assignee="R1", price=4.5, round=1)
    reopened = awarded.transition("open", t_s=2.0, assignee=None, price=None, reason="R1 declined")
    assert (reopened.status, reopened.assignee, reopened.price, reopened.round) == ("open", None, None, 1)
    assert reopened.reason == "R1 declined" and reopened.history[-1] == (2.0, "open", None)
    lost = awarded.transition("picked_up", t_s=2.0, assignee="R1").transition(
        "open", t_s=3.0, assignee=None, price=None, reason="robot R1 lost")
    assert lost.status == "open" and lost.transition("awarded", t_s=4.0, assignee="R2").assignee == "R2"
    # the order re-writes its pre-award copy after a declined award: open -> open
    assert transport().transition("open", t_s=1.0, assignee=None, round=1).round == 1


def test_a_process_task_is_processed_and_done_by_its_machine() -> None:
    rec = TaskRecord(task_id="P1", kind="process", order_id="O1", part=0, step="mill", status="open")
    done = (rec.transition("awarded", t_s=1.0, assignee="M1", price=2.0)
            .transition("processing", t_s=5.0, assignee="M1")
            .transition("done", t_s=9.0, assignee="M1"))
    assert [h[1] for h in done.history] == ["awarded", "processing", "done"] and done.assignee == "M1"


@pytest.mark.parametrize(
    ("steps", "status", "assignee", "reason"),
    [
        ([], "picked_up", "R1", "may be followed by"),  # open -> picked_up skips the award
        ([], "delivered", "R1", "may be followed by"),
        ([("awarded", "R1")], "processing", "R1", "transport task has no status 'processing'"),
        ([("awarded", "R1")], "picked_up", "R2", "only the holder 'R1'"),
        ([("awarded", "R1")], "picked_up", None, "only the holder"),
        ([], "awarded", None, "names its assignee"),
        ([("awarded", "R1")], "open", "R1", "no assignee"),
        ([("awarded", "R1"), ("picked_up", "R1"), ("delivered", "R1")], "open", None, "is final"),
        ([("failed", None)], "open", None, "is final"),
    ],
)
def test_an_illegal_transition_is_refused_with_a_typed_error(
    steps: list[tuple[TaskStatus, str | None]], status: TaskStatus, assignee: str | None, reason: str
) -> None:
    rec = transport()
    for s, who in steps:
        rec = rec.transition(s, t_s=1.0, assignee=who)
    with pytest.raises(IllegalTransition, match=reason) as info:
        rec.transition(status, t_s=2.0, assignee=assignee)
    assert (info.value.task_id, info.value.from_status, info.value.to_status) == ("T1", rec.status, status)


def test_a_transition_validates_the_copy_like_a_received_record() -> None:
    with pytest.raises(IllegalTransition, match="price"):
        transport().transition("awarded", t_s=1.0, assignee="R1", price=math.nan)
    with pytest.raises(IllegalTransition, match="history"):
        transport().transition("awarded", t_s=math.inf, assignee="R1")


def test_every_status_of_every_lifecycle_has_a_row_and_the_literals_match_the_models() -> None:
    assert set(TASK_TRANSITIONS) == set(get_args(TaskStatus))
    assert all(set(nxt) <= set(get_args(TaskStatus)) for nxt in TASK_TRANSITIONS.values())
    assert set(get_args(RobotStatus)) == set(get_args(RobotState.model_fields["status"].annotation))
    assert set(get_args(MachineStatus)) == set(get_args(MachineState.model_fields["status"].annotation))
    assert set(get_args(OrderStatus)) == set(get_args(OrderState.model_fields["status"].annotation))
    status: OrderStatus = "done"
    assert OrderState(order_id="O1", status=status, quantity=1, budget=1.0, t_s=0.0).status == "done"
