"""bus.authz: rights per role, payloads that name another id than their key, rate-limited logging."""

from __future__ import annotations

import logging

import pytest

from bus.authz import Principal, RateLimitedLog, may_write_acked, payload_matches_key, rights_for, stored_selectors
from bus.keyexpr import includes, intersects
from bus.keys import Keys
from bus.messages import (
    AgentEvent,
    AwardReply,
    BidReply,
    Clock,
    ContactEvent,
    MachineState,
    OrderState,
    PathMsg,
    Posture,
    Priority,
    RobotCmd,
    RobotState,
    TaskRecord,
)
from fabcore.errors import KeyExprError

K = Keys("demo")


def posture(robot_id: str) -> Posture:
    return Posture(robot_id=robot_id, k=0, x_m=0.0, y_m=0.0, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0, t_s=0.0)


def task(task_id: str = "T1", *, order_id: str = "O1", kind: str = "transport", assignee: str | None = None,
         status: str = "open") -> TaskRecord:
    return TaskRecord(task_id=task_id, kind=kind, order_id=order_id, part=0, status=status,  # type: ignore[arg-type]
                      assignee=assignee)


def path(robot_id: str, priority_robot: str) -> PathMsg:
    return PathMsg(robot_id=robot_id, priority=Priority(started_s=0.0, tiebreak=0.5, robot_id=priority_robot),
                   t0_s=0.0, dt_s=1.0, resolution_m=0.1, cells=[], waypoints_m=[])


# --- payload_matches_key ----------------------------------------------------------------------------
def test_payload_naming_its_keys_id_matches() -> None:
    assert payload_matches_key(K.posture("R1"), posture("R1")) is None
    r2_cmd = RobotCmd(robot_id="R2", k=1, v_mps=0.0, omega_radps=0.0, active=True)
    assert payload_matches_key(K.cmd("R2"), r2_cmd) is None
    assert payload_matches_key(K.path("R1"), path("R1", "R1")) is None
    assert payload_matches_key(K.state("machine", "M1"),
                               MachineState(machine_id="M1", status="idle", t_s=0.0)) is None
    assert payload_matches_key(K.state("order", "O1"),
                               OrderState(order_id="O1", status="running", quantity=1, budget=1.0, t_s=0.0)) is None
    assert payload_matches_key(K.task("T1"), task("T1")) is None
    assert payload_matches_key(K.bid("robot", "R1"), BidReply(auction_id="a", bidder="R1", cost=1.0)) is None
    assert payload_matches_key(K.award("machine", "M1"), AwardReply(auction_id="a", bidder="M1", accepted=True)) is None
    assert payload_matches_key(K.events("robot-R1"), AgentEvent(source="robot-R1", t_s=0.0, what="x")) is None
    assert payload_matches_key(K.events("plant"), ContactEvent(a="R1", b="M1", t_s=0.0, x_m=0.0, y_m=0.0)) is None
    assert payload_matches_key(K.clock(), Clock(k=1, t_s=0.1, mode="lockstep")) is None


@pytest.mark.parametrize(("key", "msg", "field"), [
    (K.posture("R2"), posture("R1"), "robot_id"),  # a posture naming R1 under R2's key (the issue's forgery)
    (K.cmd("R1"), RobotCmd(robot_id="R2", k=1, v_mps=0.0, omega_radps=0.0, active=True), "robot_id"),
    (K.path("R1"), path("R1", "R2"), "priority.robot_id"),
    (K.state("robot", "R1"), RobotState(robot_id="R2", status="idle", t_s=0.0), "robot_id"),
    (K.state("machine", "M1"), MachineState(machine_id="M2", status="idle", t_s=0.0), "machine_id"),
    (K.state("order", "O1"), OrderState(order_id="O2", status="running", quantity=1, budget=1.0, t_s=0.0), "order_id"),
    (K.task("T1"), task("T2"), "task_id"),
    (K.bid("robot", "R1"), BidReply(auction_id="a", bidder="R2", cost=0.0), "bidder"),
    (K.award("robot", "R1"), AwardReply(auction_id="a", bidder="R2", accepted=True), "bidder"),
    (K.events("robot-R1"), AgentEvent(source="robot-R2", t_s=0.0, what="x"), "source"),
])
def test_payload_naming_another_id_is_refused_with_the_field(key: str, msg: object, field: str) -> None:
    reason = payload_matches_key(key, msg)  # type: ignore[arg-type]
    assert reason is not None and field in reason


def test_contacts_come_from_the_plant_only_and_models_must_fit_the_key() -> None:
    contact = ContactEvent(a="R1", b="M1", t_s=0.0, x_m=0.0, y_m=0.0)
    assert payload_matches_key(K.events("robot-R1"), contact) == "contact events come from the plant only"
    assert payload_matches_key(K.state("machine", "R1"), RobotState(robot_id="R1", status="idle", t_s=0.0))
    assert "unknown robot key leaf" in (payload_matches_key("fab/demo/robot/R1/secret", posture("R1")) or "")
    assert payload_matches_key("nothing", posture("R1")) is not None


# --- principals and rights ---------------------------------------------------------------------------
def test_usernames_round_trip() -> None:
    for p in (Principal("robot", "R1"), Principal("plant", "plant"), Principal("router", "infra"),
              Principal("blackboard", "bb")):
        assert Principal.parse(p.username) == p
    assert Principal("plant", "plant").username == "plant"
    with pytest.raises(KeyExprError):
        Principal.parse("admin")
    with pytest.raises(KeyExprError):
        Principal.parse("robot")  # a robot needs an id


def _may_put(p: Principal, key: str) -> bool:
    return any(includes(e, key) for e in rights_for(p, K).put)


def test_robots_put_only_their_own_keys_and_only_the_plant_puts_postures() -> None:
    r1, r2 = Principal("robot", "R1"), Principal("robot", "R2")
    for leaf in ("cmd", "path", "trajectory", "prediction", "state"):
        assert _may_put(r1, K.robot("R1", leaf))
        assert not _may_put(r1, K.robot("R2", leaf))
    assert _may_put(r1, K.events("robot-R1")) and not _may_put(r1, K.events("plant"))
    everyone = [r1, r2, Principal("machine", "M1"), Principal("order", "O1"), Principal("blackboard", "bb"),
                Principal("launcher", "launcher"), Principal("viewer", "viewer")]
    for p in everyone:
        assert not _may_put(p, K.posture("R1")), p
        assert not _may_put(p, K.clock()), p
    plant = Principal("plant", "plant")
    assert _may_put(plant, K.posture("R1")) and _may_put(plant, K.clock()) and _may_put(plant, K.events("plant"))
    assert not _may_put(plant, K.cmd("R1"))
    assert rights_for(Principal("viewer", "viewer"), K).put == ()
    # Nobody but the blackboard declares its storage queryables; bidders only their own.
    assert rights_for(r1, K).declare_queryable == (K.bid("robot", "R1"), K.award("robot", "R1"))
    bb = rights_for(Principal("blackboard", "bb"), K)
    assert K.everything() in bb.declare_queryable and K.all_blackboard_puts() in bb.declare_queryable
    # Acknowledged puts: each principal queries its own writer key only (the blackboard then knows who writes).
    assert K.blackboard_put("robot-R1") in rights_for(r1, K).query
    assert not any(includes(q, K.blackboard_put("robot-R2")) or includes(q, K.blackboard_put())
                   for q in rights_for(r1, K).query)
    # Its own liveliness token and its own holds of the lock-step clock (agents/base.py Hold), nobody else's.
    assert rights_for(r1, K).liveliness_token == (K.alive("robot", "R1"), "fab/demo/hold/robot/R1/*")


def test_only_orders_query_bids_and_awards_and_no_read_query_reaches_a_bidder() -> None:
    award = K.award("robot", "R2")
    for p in (Principal("robot", "R1"), Principal("machine", "M1"), Principal("viewer", "viewer"),
              Principal("plant", "plant"), Principal("launcher", "launcher")):
        r = rights_for(p, K)
        assert not any(includes(q, award) or includes(q, K.all_bids("robot")) for q in (*r.query, *r.read_queries)), p
    order = rights_for(Principal("order", "O1"), K)
    assert any(includes(q, award) for q in order.query) and any(includes(q, K.all_bids("machine")) for q in order.query)
    # A read query (every role has them) never intersects a negotiation queryable: zenoh would route it there.
    for q in stored_selectors(K):
        assert not intersects(q, K.all_bids("robot")) and not intersects(q, f"{K.prefix}/machine/*/award"), q


def test_acknowledged_writes_by_role() -> None:
    o1, r1, m1 = Principal("order", "O1"), Principal("robot", "R1"), Principal("machine", "M1")
    launcher = Principal("launcher", "launcher")
    assert may_write_acked(o1, K, K.task("T1"), task("T1", order_id="O1"), None) is None
    assert "order O1" in (may_write_acked(o1, K, K.task("T1"), task("T1", order_id="O2"), None) or "")
    assert may_write_acked(o1, K, K.task("T1"), task("T1", order_id="O1"), task("T1", order_id="O2")) is not None
    held = task("T1", assignee="R1", status="awarded")
    assert may_write_acked(r1, K, K.task("T1"), task("T1", assignee="R1", status="picked_up"), held) is None
    other = task("T1", assignee="R2", status="awarded")
    assert "awards to it" in (may_write_acked(r1, K, K.task("T1"), task("T1", assignee="R1"), other) or "")
    assert may_write_acked(r1, K, K.task("T1"), task("T1", assignee="R1"), None) is not None  # no award stored
    assert "transport" in (may_write_acked(r1, K, K.task("T1"), task("T1", kind="process", assignee="R1"),
                                           task("T1", kind="process", assignee="R1")) or "")
    proc = task("T1", kind="process", assignee="M1", status="awarded")
    assert may_write_acked(m1, K, K.task("T1"), task("T1", kind="process", assignee="M1", status="processing"),
                           proc) is None
    order_state = OrderState(order_id="O1", status="done", quantity=1, budget=1.0, t_s=0.0)
    assert may_write_acked(o1, K, K.state("order", "O1"), order_state, None) is None
    assert may_write_acked(o1, K, K.state("order", "O2"), order_state, None) is not None
    assert may_write_acked(r1, K, K.state("order", "O1"), order_state, None) is not None
    assert "task_id" in (may_write_acked(o1, K, K.task("T9"), task("T1"), None) or "")
    assert may_write_acked(launcher, K, K.task("T1"), task("T1"), None) is not None
    assert may_write_acked(Principal("viewer", "viewer"), K, K.task("T1"), task("T1"), None) is not None


# --- RateLimitedLog ----------------------------------------------------------------------------------
class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_one_line_per_key_per_interval_with_the_count_held_back(caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    rl = RateLimitedLog(logging.getLogger("t.rl"), interval_s=10.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="t.rl"):
        for i in range(1000):
            rl.log("fab/demo/robot/R1/posture", "dropped %s: %d", "posture", i)
        rl.log("fab/demo/robot/R2/posture", "dropped R2")
        assert [r.getMessage() for r in caplog.records] == ["dropped posture: 0", "dropped R2"]
        assert rl.held("fab/demo/robot/R1/posture") == 999
        clock.t = 10.0
        assert rl.log("fab/demo/robot/R1/posture", "dropped again")
        assert caplog.records[-1].getMessage() == "dropped again (+999 more since the last line of this key)"
        rl.log("fab/demo/robot/R1/posture", "held")
        rl.flush()
        assert caplog.records[-1].getMessage() == "fab/demo/robot/R1/posture: 1 more like this, the last: held"
    assert rl.total == 1003 and rl.emitted == 4


def test_group_table_is_bounded() -> None:
    clock = FakeClock()
    rl = RateLimitedLog(logging.getLogger("t.rl2"), interval_s=1.0, clock=clock, max_groups=8)
    for i in range(100):
        clock.t = i * 0.01
        rl.log(f"k{i}", "x")
    assert len(rl._buckets) <= 8
