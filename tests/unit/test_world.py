"""A robot's view of the others (agents/robot/world.py) and its prices (agents/robot/bidding.py)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from agents.allocation import RobotSpec, RouteState, TransportTask, euclidean, marginal_cost
from agents.robot.bidding import Pricer
from agents.robot.params import RobotParams
from agents.robot.world import World
from bus.messages import PathMsg, Posture, PredictionMsg, Priority, TaskRecord
from fabcore.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


def prio(rid: str, t: float) -> Priority:
    return Priority(started_s=t, tiebreak=0.5, robot_id=rid)


def posture(rid: str, x: float, y: float, k: int = 0) -> Posture:
    return Posture(robot_id=rid, k=k, t_s=0.1 * k, x_m=x, y_m=y, yaw_rad=0.0, v_mps=0.0, omega_radps=0.0)


def path(rid: str, p: Priority, task_id: str = "T") -> PathMsg:
    return PathMsg(robot_id=rid, priority=p, task_id=task_id, t0_s=0.0, dt_s=0.5, resolution_m=0.1,
                   cells=[(10, 10), (11, 10)], waypoints_m=[(1.0, 1.0), (1.1, 1.0)])


def world(scenario: Scenario, **kw: float) -> World:
    return World("R1", scenario, params=RobotParams(**kw), keep_m=0.45)  # type: ignore[arg-type]


def test_higher_priority_needs_a_live_robot_on_an_unfinished_leg(scenario: Scenario) -> None:
    w = world(scenario)
    me = prio("R1", 5.0)
    w.note_path(path("R2", prio("R2", 1.0)))
    w.note_path(path("R3", prio("R3", 9.0)))
    assert w.higher(me) == []  # nobody is alive yet
    w.note_alive("R2", True)
    w.note_alive("R3", True)
    assert w.higher(me) == ["R2"]
    w.note_path(path("R2", prio("R2", 1.0), task_id="idle"))
    assert w.higher(me) == []  # its leg ended: an obstacle, not a priority


def test_missing_predictions_and_neighbours_for_a_tick(scenario: Scenario) -> None:
    w = world(scenario, neighbour_radius_m=2.0)
    me = prio("R1", 5.0)
    for rid, x in (("R2", 1.5), ("R3", 4.9)):
        w.note_alive(rid, True)
        w.note_path(path(rid, prio(rid, 1.0)))
        w.note_posture(posture(rid, x, 2.0, k=7))
    here = (1.0, 2.0)
    assert w.missing_predictions(7, me, here) == ["R2"]  # R3 is beyond the radius
    w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=6, t0_s=0.6, dtau_s=0.1,
                                    states=[(1.5 + 0.01 * i, 2.0, 0.0) for i in range(31)]))
    assert w.missing_predictions(7, me, here) == ["R2"]  # only the previous tick's
    w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=7, t0_s=0.7, dtau_s=0.1,
                                    states=[(1.5 + 0.01 * i, 2.0, 0.0) for i in range(31)]))
    assert w.missing_predictions(7, me, here) == []
    robots = [n for n in w.neighbours(7, me, here) if not n.robot_id.startswith("box:")]
    assert [n.robot_id for n in robots] == ["R2"] and len(robots[0].xy_m) == 31


def test_a_lower_priority_robot_in_the_ring_is_avoided_along_its_own_latest_prediction(scenario: Scenario) -> None:
    w = world(scenario, neighbour_radius_m=2.0, safety_ring_m=0.8, ring_prediction_max_age_ticks=2)
    me = prio("R1", 1.0)  # R1 ranks first: R2 and R3 are lower
    for rid, x in (("R2", 1.5), ("R3", 2.5)):
        w.note_alive(rid, True)
        w.note_path(path(rid, prio(rid, 5.0)))
        w.note_posture(posture(rid, x, 2.0, k=10))
    here = (1.0, 2.0)

    def robots(k: int) -> dict[str, int]:
        return {n.robot_id: len(n.xy_m) for n in w.neighbours(k, me, here) if not n.robot_id.startswith("box:")}

    assert robots(10) == {"R2": 1}  # inside the ring without a Q*: where it stands; R3 (1.5 m) is not avoided
    w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 5.0), k=9, t0_s=0.9, dtau_s=0.1,
                                    states=[(1.5, 2.0 + 0.05 * i, 0.0) for i in range(31)]))
    got = next(n for n in w.neighbours(10, me, here) if n.robot_id == "R2")
    assert len(got.xy_m) == 30 and got.xy_m[0][1] == pytest.approx(2.05)  # its tick-9 Q*, from tick 10 on
    assert robots(12) == {"R2": 1}  # three ticks old: stale, back to where it stands


def test_wait_changed_wakes_on_a_prediction(scenario: Scenario) -> None:
    w = world(scenario)

    async def go() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        loop.call_later(0.05, w.note_prediction, PredictionMsg(
            robot_id="R2", priority=prio("R2", 1.0), k=1, t0_s=0.1, dtau_s=0.1, states=[(0.0, 0.0, 0.0)]))
        await w.wait_changed(t0 + 5.0)
        return loop.time() - t0

    assert asyncio.run(go()) < 1.0


def test_a_robot_at_a_dock_makes_it_busy(scenario: Scenario) -> None:
    w = world(scenario)
    dock = scenario.dock("M2")
    w.note_posture(posture("R2", dock.x_m + 0.3, dock.y_m))
    assert w.busy_goal((dock.x_m, dock.y_m)) is None  # a dead robot's body is a planning obstacle instead
    w.note_alive("R2", True)
    assert w.busy_goal((dock.x_m, dock.y_m)) == "R2"


def test_robot_bids_are_the_allocation_price(scenario: Scenario) -> None:
    """The bid equals ``agents.allocation.marginal_cost`` — the function bench/auction.py measures."""
    params = RobotParams()
    spec = scenario.robot("R1")
    pricer = Pricer(scenario, spec, params=params, distance_m=euclidean)
    held = [TaskRecord(task_id="A", kind="transport", order_id="O1", part=0, status="awarded", source="IN1",
                       target="M2")]
    rec = TaskRecord(task_id="B", kind="transport", order_id="O1", part=1, status="open", source="IN2", target="M3")
    q = pricer.quote(rec, here_xy=(1.0, 1.0), held=held, now_s=10.0)
    robot = RobotSpec(robot_id="R1", x_m=1.0, y_m=1.0, speed_mps=scenario.motion.v_desired_mps,
                      cost_per_m=spec.cost_per_m)
    route = RouteState(robot=robot, tasks=(pricer.task_of(held[0]),))
    task = pricer.task_of(rec)
    assert q.cost == pytest.approx(marginal_cost(route, task, euclidean, queue_price_per_s=params.queue_price_per_s,
                                                 handling_s=params.handling_s))
    assert q.cost > marginal_cost(route, task, euclidean)  # the queue ahead is priced
    assert isinstance(task, TransportTask)
    full = pricer.quote(rec, here_xy=(1.0, 1.0), held=held * params.max_queue, now_s=10.0)
    assert full.cost is None and full.reason == "queue full"
    proc = rec.model_copy(update={"kind": "process"})
    assert pricer.quote(proc, here_xy=(1.0, 1.0), held=[], now_s=0.0).reason == "not a transport task"


def test_the_nmpc_inputs_are_chosen_by_tick_not_by_what_came_in_last(scenario: Scenario) -> None:
    """A higher-priority robot's Q* of the tick asked for even when its next one is already in; a posture of a
    tick before this one even when this tick's is in: the same inputs however fast the others' samples came."""
    w = world(scenario, neighbour_radius_m=2.0)
    me = prio("R1", 5.0)
    w.note_alive("R2", True)
    w.note_path(path("R2", prio("R2", 1.0)))
    w.note_posture(posture("R2", 1.5, 2.0, k=9))
    w.note_posture(posture("R2", 1.6, 2.0, k=10))
    for k, y in ((9, 2.0), (10, 3.0)):
        w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=k, t0_s=k / 10, dtau_s=0.1,
                                        states=[(1.5, y, 0.0)] * 31))
    here = (1.0, 2.0)
    got = next(n for n in w.neighbours(10, me, here, k_higher=9) if n.robot_id == "R2")
    assert got.xy_m[0][1] == 2.0 and len(got.xy_m) == 30  # its Q* of tick 9, aligned with tick 10
    got = next(n for n in w.neighbours(10, me, here, k_higher=10) if n.robot_id == "R2")
    assert got.xy_m[0][1] == 3.0  # the paper's same tick
    assert w.posture_before("R2", 10).x_m == 1.5 and w.posture_before("R2", 11).x_m == 1.6
    assert w.prediction_of("R2", 8).k == 10  # nothing that old: its newest
    w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=3, t0_s=0.3, dtau_s=0.1,
                                    states=[(1.5, 2.0, 0.0)] * 31))
    assert w.prediction_of("R2", 9).k == 3  # restarted at tick 3: what it said before is gone


def test_take_arrived_notes_what_waits_in_the_inboxes(scenario: Scenario) -> None:
    w = world(scenario)
    inbox = [PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=4, t0_s=0.4, dtau_s=0.1,
                           states=[(0.0, 0.0, 0.0)])]

    def take() -> None:
        while inbox:
            w.note_prediction(inbox.pop())

    w.add_source(take)
    assert "R2" not in w.predictions
    w.take_arrived()
    assert w.predictions["R2"].k == 4 and not inbox


def test_a_leg_that_ended_is_still_avoided_along_its_last_predictions_whenever_its_idle_path_arrives(
        scenario: Scenario) -> None:
    """R2 ends its leg in tick 10: it published its Q* of 10, then its idle path. My solve of tick 10 (the previous
    tick's Q*, 9) and of 11 (10) must not depend on whether that path has arrived yet (the machine's load): the Q*
    of the tick itself says who was driving, with which priority; from tick 12 on R2 stands where it stands."""
    me = prio("R1", 5.0)
    here = (1.0, 2.0)

    def seen(idle_path_arrived: bool) -> list[list[tuple[float, float]]]:
        w = world(scenario, neighbour_radius_m=2.0)
        w.note_alive("R2", True)
        w.note_path(path("R2", prio("R2", 1.0)))
        for k in (9, 10):
            w.note_posture(posture("R2", 1.5, 2.0, k=k))
            w.note_prediction(PredictionMsg(robot_id="R2", priority=prio("R2", 1.0), k=k, t0_s=k / 10, dtau_s=0.1,
                                            states=[(1.5, 2.0 + 0.1 * k, 0.0)] * 31))
        if idle_path_arrived:
            w.note_path(path("R2", prio("R2", 1.0), task_id="idle"))
        out = []
        for k in (10, 11):
            got = next(n for n in w.neighbours(k, me, here, k_higher=k - 1) if n.robot_id == "R2")
            out.append([tuple(map(float, xy)) for xy in got.xy_m])
        w.note_path(path("R2", prio("R2", 1.0), task_id="idle"))
        w.note_posture(posture("R2", 1.5, 2.0, k=11))
        got = next(n for n in w.neighbours(12, me, here, k_higher=11) if n.robot_id == "R2")
        out.append([tuple(map(float, xy)) for xy in got.xy_m])
        return out

    late, early = seen(False), seen(True)
    assert late == early
    assert late[0][0] == (1.5, 2.9) and late[1][0] == (1.5, 3.0) and len(late[0]) == 30  # Q* of 9, then of 10
    assert late[2] == [(1.5, 2.0)]  # no Q* of 11: standing where it stands


def test_a_lower_priority_robot_that_drove_last_tick_is_seen_the_same_whenever_its_idle_path_arrives(
        scenario: Scenario) -> None:
    """Inside the ring, a lower-priority robot whose leg ended in tick 10 is avoided along its Q* of 10 at tick 11
    whether or not its idle path has come in; beyond the ring it is not avoided either way (it avoids me)."""
    me = prio("R1", 1.0)
    here = (1.0, 2.0)

    def seen(idle_path_arrived: bool) -> dict[str, list[tuple[float, float]]]:
        w = world(scenario, neighbour_radius_m=2.0, safety_ring_m=0.8)
        for rid, x in (("R2", 1.5), ("R3", 2.5)):
            w.note_alive(rid, True)
            w.note_path(path(rid, prio(rid, 5.0)))
            w.note_posture(posture(rid, x, 2.0, k=10))
            w.note_prediction(PredictionMsg(robot_id=rid, priority=prio(rid, 5.0), k=10, t0_s=1.0, dtau_s=0.1,
                                            states=[(x, 2.0 + 0.01 * i, 0.0) for i in range(31)]))
            if idle_path_arrived:
                w.note_path(path(rid, prio(rid, 5.0), task_id="idle"))
        return {n.robot_id: [tuple(map(float, xy)) for xy in n.xy_m] for n in w.neighbours(11, me, here)
                if not n.robot_id.startswith("box:")}

    late, early = seen(False), seen(True)
    assert late == early
    assert list(late) == ["R2"] and len(late["R2"]) == 30
