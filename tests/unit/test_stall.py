"""The wait-for graph and the stall detector's choices (agents/robot/stall.py)."""

from __future__ import annotations

import pytest

from agents.robot.stall import (
    chain_from,
    cycle_through,
    describe,
    free_spot,
    free_spots,
    holding_spots,
    vacating,
    wait_for_graph,
    waiting_for_me,
)
from bus.messages import RobotState


def state(rid: str, blocker: str | None = None, *, what: str = "", since_s: float = 0.0,
          goal: tuple[float, float] | None = None) -> RobotState:
    return RobotState(robot_id=rid, status="to_dropoff" if blocker else "idle", t_s=100.0, waiting_for=blocker,
                      waiting_on=what, waiting_since_s=since_s if blocker else None, waiting_goal_m=goal)


def test_a_two_robot_deadlock_is_a_cycle_and_the_later_waiter_gives_way() -> None:
    g = wait_for_graph([state("R3", "R2", what="M2's dock", since_s=10.0, goal=(2.0, 1.0)),
                        state("R2", "R3", what="R2's parking spot", since_s=14.0, goal=(1.0, 2.0)),
                        state("R1")])
    assert set(g) == {"R3", "R2"}
    assert cycle_through(g, "R3") == ["R3", "R2"] and cycle_through(g, "R2") == ["R2", "R3"]
    assert cycle_through(g, "R1") is None
    assert vacating(g, ["R3", "R2"]) == "R2"  # it started waiting last
    assert describe(g, ["R3", "R2"]) == "R3 waits for R2 (M2's dock); R2 waits for R3 (R2's parking spot)"


def test_a_chain_to_a_robot_that_waits_for_nobody_is_not_a_cycle() -> None:
    g = wait_for_graph([state("R1", "R2", since_s=1.0), state("R2", "R3", since_s=2.0), state("R3")])
    assert chain_from(g, "R1") == ["R1", "R2", "R3"]
    assert cycle_through(g, "R1") is None
    # A cycle further down the chain does not include R1: not R1's to resolve.
    g = wait_for_graph([state("R1", "R2"), state("R2", "R3"), state("R3", "R2")])
    assert chain_from(g, "R1") == ["R1", "R2", "R3", "R2"]
    assert cycle_through(g, "R1") is None and cycle_through(g, "R2") == ["R2", "R3"]


def test_three_robots_in_a_ring_and_ties_broken_by_id() -> None:
    g = wait_for_graph([state("A", "B", since_s=5.0), state("B", "C", since_s=5.0), state("C", "A", since_s=5.0)])
    assert cycle_through(g, "B") == ["B", "C", "A"]
    assert vacating(g, ["A", "B", "C"]) == "C"


def test_who_waits_for_me_and_for_how_long() -> None:
    g = wait_for_graph([state("R1", "R3", since_s=90.0), state("R2", "R3", since_s=99.0), state("R4", "R1")])
    assert [w.robot_id for w in waiting_for_me(g, "R3", now_s=100.0, for_s=5.0)] == ["R1"]
    assert [w.robot_id for w in waiting_for_me(g, "R3", now_s=100.0, for_s=0.0)] == ["R1", "R2"]


def test_a_free_spot_is_clear_of_robots_and_of_the_goals_waited_for() -> None:
    spots = {"A": (0.0, 0.0), "B": (5.0, 0.0), "C": (2.0, 0.0), "D": (9.0, 0.0)}
    here = (1.0, 0.0)
    # C is nearest but taken by a robot; A is within reach of a goal someone waits for; B is next.
    got = free_spot(spots, here_xy=here, occupied_xy=[(2.1, 0.0), here], clear_m=0.8, avoid_xy=[(0.3, 0.0)])
    assert got == ("B", (5.0, 0.0))
    # All the free ones, nearest first (the robot claims them in this order until one is its own).
    assert free_spots(spots, here_xy=here, occupied_xy=[(2.1, 0.0), here], clear_m=0.8,
                      avoid_xy=[(0.3, 0.0)]) == [("B", (5.0, 0.0)), ("D", (9.0, 0.0))]
    # Where I stand frees nothing; with every other spot taken there is none.
    assert free_spot({"A": here, "B": (5.0, 0.0)}, here_xy=here, occupied_xy=[(5.0, 0.5)], clear_m=0.8) is None


def test_holding_spots_lie_on_the_free_floor_away_from_the_docks() -> None:
    def free(x: float, y: float) -> bool:
        return not (1.0 <= x <= 2.0)  # a wall across the floor

    spots = holding_spots(3.0, 1.2, is_free=free, keep_away_xy=[(2.7, 0.3)], keep_away_m=0.5, step_m=0.6)
    got = sorted((round(x, 6), round(y, 6)) for x, y in spots.values())
    assert got == [(0.3, 0.3), (0.3, 0.9), (0.9, 0.3), (0.9, 0.9), (2.1, 0.3), (2.1, 0.9), (2.7, 0.9)]
    # Each by the id its blackboard reservation goes under (spot/hold-<i>-<j>): the lattice indices.
    assert spots["hold-4-1"] == pytest.approx((2.7, 0.9)) and "hold-4-0" not in spots
