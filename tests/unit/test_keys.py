import pickle
from typing import assert_type

import pytest

from blackboard.client import Blackboard
from bus.keys import STORED_ROBOT_LEAVES, Key, Keys, check_value, key_model, resolve_model
from bus.messages import (
    KEY_SPECS,
    AwardReply,
    BidReply,
    BlackboardAck,
    BlackboardStats,
    Clock,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    PredictionMsg,
    RobotCmd,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
    model_for,
)
from bus.protocol import MessageBus, Subscription
from bus.samples import Received
from fabcore.errors import KeyExprError
from fabcore.scenario import Scenario


def test_keys_are_built_under_the_site() -> None:
    k = Keys("demo")
    assert k.posture("R1") == "fab/demo/robot/R1/posture"
    assert k.state("machine", "M2") == "fab/demo/machine/M2/state"
    assert k.task("t-1") == "fab/demo/task/t-1"
    assert k.alive("robot", "R1") == "fab/demo/alive/robot/R1"
    assert k.all_robots("prediction") == "fab/demo/robot/*/prediction"
    assert k.blackboard_put() == "fab/demo/@blackboard/put"
    assert k.blackboard_put("robot-R1") == "fab/demo/@blackboard/put/robot-R1"
    assert k.parse(k.blackboard_put("robot-R1")).entity == "robot-R1"


@pytest.mark.parametrize("bad", ["", "a/b", "x*", "R 1", "a" * 65, "é"])
def test_invalid_ids_are_refused_with_the_reason(bad: str) -> None:
    with pytest.raises(KeyExprError, match="robot id"):
        Keys("demo").posture(bad)


def test_unknown_leaf_and_kind_are_refused() -> None:
    k = Keys("demo")
    with pytest.raises(KeyExprError, match="leaf"):
        k.robot("R1", "speed")
    with pytest.raises(KeyExprError, match="kind"):
        k.alive("drone", "D1")


def test_parse_roundtrip_and_errors() -> None:
    k = Keys("demo")
    p = k.parse(k.prediction("R2"))
    assert (p.kind, p.entity, p.leaf) == ("robot", "R2", "prediction")
    assert k.parse(k.scenario()).kind == "scenario"
    assert k.parse(k.task("T7")).entity == "T7"
    with pytest.raises(KeyExprError, match="wildcard"):
        k.parse("fab/demo/robot/*/posture")
    with pytest.raises(KeyExprError, match="not under"):
        k.parse("fab/other/scenario")
    with pytest.raises(KeyExprError, match="unknown key"):
        k.parse("fab/demo/robot/R1")


def test_stored_keys_follow_the_design_table() -> None:
    k = Keys("demo")
    stored = [k.scenario(), k.posture("R1"), k.path("R1"), k.trajectory("R1"), k.prediction("R1"),
              k.state("robot", "R1"), k.state("machine", "M1"), k.state("order", "O1"), k.task("T1")]
    streams = [k.clock(), k.cmd("R1"), k.events("plant"), k.bid("robot", "R1")]
    assert all(k.is_stored(s) for s in stored)
    assert not any(k.is_stored(s) for s in streams)


def test_typed_keys_carry_their_model_and_keep_their_string_value() -> None:
    k = Keys("demo")
    cases = [
        (k.scenario(), "fab/demo/scenario", Scenario), (k.clock(), "fab/demo/clock", Clock),
        (k.posture("R1"), "fab/demo/robot/R1/posture", Posture), (k.cmd("R1"), "fab/demo/robot/R1/cmd", RobotCmd),
        (k.path("R1"), "fab/demo/robot/R1/path", PathMsg),
        (k.trajectory("R1"), "fab/demo/robot/R1/trajectory", TrajectoryMsg),
        (k.prediction("R1"), "fab/demo/robot/R1/prediction", PredictionMsg),
        (k.state("robot", "R1"), "fab/demo/robot/R1/state", RobotState),
        (k.state("machine", "M1"), "fab/demo/machine/M1/state", MachineState),
        (k.state("order", "O1"), "fab/demo/order/O1/state", OrderState),
        (k.task("T1"), "fab/demo/task/T1", TaskRecord),
        (k.bid("robot", "R1"), "fab/demo/robot/R1/bid", BidReply),
        (k.award("machine", "M1"), "fab/demo/machine/M1/award", AwardReply),
        (k.blackboard_put(), "fab/demo/@blackboard/put", BlackboardAck),
        (k.blackboard_stats(), "fab/demo/@blackboard/stats", BlackboardStats),
        (k.all_robots("posture"), "fab/demo/robot/*/posture", Posture),
        (k.all_robots("prediction"), "fab/demo/robot/*/prediction", PredictionMsg),
        (k.all_bids("machine"), "fab/demo/machine/*/bid", BidReply),
        (k.all_states("order"), "fab/demo/order/*/state", OrderState),
        (k.all_tasks(), "fab/demo/task/*", TaskRecord),
    ]
    for key, value, model in cases:
        assert isinstance(key, Key) and key == value and hash(key) == hash(value) and key.model is model, value
        assert type(str(key)) is str and key_model(str(key)) is None  # str(): the plain, untyped key
        concrete = "*" not in key
        assert not concrete or k.model_for(key) is model  # the typed key and the table agree
    restored = pickle.loads(pickle.dumps(k.task("T1")))
    assert restored == "fab/demo/task/T1" and restored.model is TaskRecord
    # keys of several models or none stay plain strings
    for plain in (k.events("plant"), k.alive("robot", "R1"), k.everything(), k.all_events(), k.all_alive(),
                  k.robot("R1", "posture")):
        assert type(plain) is str


def test_model_for_and_is_stored_come_from_one_table() -> None:
    k = Keys("demo")
    for (kind, leaf), spec in KEY_SPECS.items():
        key = {
            ("scenario", None): k.scenario(), ("clock", None): k.clock(), ("turn", None): k.turn(),
            ("task", None): k.task("T1"),
            ("dock", None): k.dock("M1"), ("spot", None): k.spot("park-R1"),
            ("blackboard", "put"): k.blackboard_put(), ("blackboard", "stats"): k.blackboard_stats(),
        }.get((kind, leaf)) or f"fab/demo/{kind}/X1/{leaf}"
        assert k.model_for(key) is spec.model and k.is_stored(key) == spec.stored, key
        assert model_for(kind, leaf) is spec.model
    assert k.model_for(k.events("plant")) is None and not k.is_stored(k.alive("robot", "R1"))
    assert STORED_ROBOT_LEAVES == {"posture", "path", "trajectory", "prediction", "state"}


def test_resolve_model_takes_the_keys_model_and_refuses_a_different_one() -> None:
    k = Keys("demo")
    assert resolve_model(k.posture("R1"), None) is Posture
    assert resolve_model(k.posture("R1"), Posture) is Posture
    assert resolve_model("fab/demo/robot/R1/posture", RobotCmd) is RobotCmd  # a plain key: the caller decides
    with pytest.raises(TypeError, match=r"holds Posture values, not RobotCmd"):
        resolve_model(k.posture("R1"), RobotCmd)
    with pytest.raises(TypeError, match="carries no model"):
        resolve_model(k.events("plant"), None)
    check_value(k.posture("R1"), b"anything: receivers validate bytes")
    check_value(str(k.posture("R1")), RobotCmd(robot_id="R1", k=0, v_mps=0.0, omega_radps=0.0, active=True))
    with pytest.raises(TypeError, match="RobotCmd"):
        check_value(k.posture("R1"), RobotCmd(robot_id="R1", k=0, v_mps=0.0, omega_radps=0.0, active=True))


def test_bid_and_award_keys_refuse_other_kinds() -> None:
    with pytest.raises(KeyExprError, match="kind"):
        Keys("demo").bid("order", "O1")  # type: ignore[arg-type]


async def _typed_by_the_key(bus: MessageBus, bb: Blackboard) -> None:
    """Never run: ``mypy tests/unit/test_keys.py`` checks that the key's model types what subscribe, query,
    get and watch return."""
    k = bus.keys
    assert_type(bus.subscribe(k.posture("R1")), Subscription[Posture])
    assert_type(await bus.subscribe(k.all_robots("prediction")).next(1.0), Received[PredictionMsg])
    assert_type(bus.subscribe(k.all_robots("path"), PathMsg), Subscription[PathMsg])
    assert_type(await bus.query(k.all_bids("robot")), list[Received[BidReply]])
    assert_type(await bb.get(k.task("T1")), Received[TaskRecord] | None)
    assert_type(await bb.get_many(k.all_states("machine")), dict[str, Received[MachineState]])
    assert_type(await bb.get(k.scenario()), Received[Scenario] | None)
    async for r in bb.watch(k.all_tasks()):
        assert_type(r, Received[TaskRecord])
