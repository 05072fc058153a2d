import pytest

from bus.keys import Keys
from fabcore.errors import KeyExprError


def test_keys_are_built_under_the_site() -> None:
    k = Keys("demo")
    assert k.posture("R1") == "fab/demo/robot/R1/posture"
    assert k.state("machine", "M2") == "fab/demo/machine/M2/state"
    assert k.task("t-1") == "fab/demo/task/t-1"
    assert k.alive("robot", "R1") == "fab/demo/alive/robot/R1"
    assert k.all_robots("prediction") == "fab/demo/robot/*/prediction"
    assert k.blackboard_put() == "fab/demo/@blackboard/put"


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
