"""The run checker (deploy/invariants.py) catches what it names, and accepts a legitimately replaced robot."""

from __future__ import annotations

from pathlib import Path

import pytest

from bus.messages import OrderState, TaskRecord
from deploy.invariants import check_run
from fabcore.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


def move(task_id: str, part: int, src: str, dst: str, history: list[tuple[float, str, str | None]],
         status: str = "delivered") -> TaskRecord:
    return TaskRecord(task_id=task_id, kind="transport", order_id="O1", part=part, status=status,  # type: ignore[arg-type]
                      source=src, target=dst, assignee=history[-1][2], history=history)


def proc(task_id: str, part: int, machine: str, step: str = "mill") -> TaskRecord:
    return TaskRecord(task_id=task_id, kind="process", order_id="O1", part=part, step=step, status="done",
                      assignee=machine, history=[(0.0, "open", None), (1.0, "awarded", machine),
                                                 (5.0, "processing", machine), (9.0, "done", machine)])


def good_run(scenario: Scenario) -> tuple[dict[str, TaskRecord], dict[str, OrderState]]:
    o = scenario.orders[0]
    tasks = {}
    for part in range(o.quantity):
        m = "M2" if part == 0 else "M3"
        src = o.input_of(part)
        tasks[f"p{part}-move"] = move(f"p{part}-move", part, src, m, [
            (0.0, "open", None), (1.0, "awarded", "R1"), (2.0, "picked_up", "R1"), (4.0, "delivered", "R1")])
        tasks[f"p{part}-proc"] = proc(f"p{part}-proc", part, m)
        tasks[f"p{part}-out"] = move(f"p{part}-out", part, m, o.output, [
            (10.0, "open", None), (11.0, "awarded", "R2"), (12.0, "picked_up", "R2"), (14.0, "delivered", "R2")])
    orders = {o.id: OrderState(order_id=o.id, status="done", quantity=o.quantity, budget=o.budget, t_s=15.0)}
    return tasks, orders


def test_a_clean_run_passes(scenario: Scenario) -> None:
    assert check_run(scenario, *good_run(scenario)) == []


def test_a_replaced_robot_is_accepted_but_a_second_carrier_under_one_award_is_not(scenario: Scenario) -> None:
    tasks, orders = good_run(scenario)
    t = tasks["p0-move"]
    replaced = t.model_copy(update={"history": [
        (0.0, "open", None), (1.0, "awarded", "R1"), (2.0, "picked_up", "R1"), (3.0, "open", None),
        (3.5, "awarded", "R2"), (4.0, "picked_up", "R2"), (6.0, "delivered", "R2")], "assignee": "R2"})
    assert check_run(scenario, {**tasks, "p0-move": replaced}, orders) == []
    late = replaced.model_copy(update={"history": [*replaced.history[:-1], (6.0, "delivered", "R1")]})
    bad = check_run(scenario, {**tasks, "p0-move": late}, orders)
    assert any("delivered by R1" in b and "while awarded to R2" in b for b in bad), bad


def test_unfinished_tasks_time_travel_wrong_machines_and_broken_chains_are_named(scenario: Scenario) -> None:
    tasks, orders = good_run(scenario)
    open_task = tasks["p0-out"].model_copy(update={"status": "picked_up"})
    back = tasks["p1-move"].model_copy(update={"history": [
        (5.0, "open", None), (1.0, "awarded", "R1"), (6.0, "picked_up", "R1"), (7.0, "delivered", "R1")]})
    wrong = proc("p1-proc", 1, "M1", step="drill") if "drill" not in scenario.machine("M1").capabilities else None
    teleport = tasks["p1-out"].model_copy(update={"source": "M1"})
    broken = {**tasks, "p0-out": open_task, "p1-move": back, "p1-out": teleport}
    if wrong is not None:
        broken["p1-proc"] = wrong
    bad = check_run(scenario, broken, {**orders, "O1": orders["O1"].model_copy(update={"status": "failed"})})
    text = "\n".join(bad)
    assert "order O1: failed" in text
    assert "task p0-out: ended picked_up" in text
    assert "task p1-move: history goes back in time" in text
    assert "task p1-out: picks part O1/1 up at M1" in text
    if wrong is not None:
        assert "task p1-proc: step drill given to M1" in text


def test_dock_claims_one_holder_at_a_time() -> None:
    from bus.messages import AgentEvent
    from deploy.invariants import check_dock_claims

    def ev(t: float, what: str, robot: str, place: str = "M1") -> AgentEvent:
        return AgentEvent(source=f"robot-{robot}", t_s=t, what=what, detail={"robot_id": robot, "place_id": place})

    ok = [ev(1.0, "dock_claimed", "R1"), ev(5.0, "dock_claimed", "R2"), ev(5.0, "dock_released", "R1"),
          ev(9.0, "dock_taken_over", "R3"), ev(12.0, "dock_released", "R3")]
    assert check_dock_claims(ok) == []  # the release and the claim at t=5 arrived out of order
    bad = [ev(1.0, "dock_claimed", "R1"), ev(3.0, "dock_claimed", "R2"), ev(5.0, "dock_released", "R1")]
    assert check_dock_claims(bad) == ["M1's dock claimed by R2 at t=3.0 s while R1 held it",
                                      "M1's dock released by R1 at t=5.0 s, but R2 held it"]
    # Parking and holding spots are held the same way, apart from the docks (a dock and a spot may share an id).
    spots = [ev(1.0, "spot_claimed", "R1", "hold-1-2"), ev(2.0, "dock_claimed", "R2", "hold-1-2"),
             ev(3.0, "spot_claimed", "R2", "hold-1-2"), ev(4.0, "spot_released", "R1", "hold-1-2")]
    assert check_dock_claims(spots) == ["spot hold-1-2 claimed by R2 at t=3.0 s while R1 held it",
                                        "spot hold-1-2 released by R1 at t=4.0 s, but R2 held it"]
