"""Focused robot behaviour on the in-process tier: docks are mutexes, robots park when idle."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from agents.robot.params import RobotParams
from fabcore.scenario import Scenario, load_scenario
from tests.cell.conftest import assert_cell_ok, run_cell

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def one_mill() -> Scenario:
    """The paper's floor with M3 unable to mill: both parts must go through M2's one dock, at about the same
    time (the two robots pick them up together)."""
    scen = load_scenario(ROOT / "scenarios" / "paper.toml")
    machines = [m.model_copy(update={"capabilities": {"drill": 12.0}}) if m.id == "M3" else m
                for m in scen.machines]
    return scen.model_copy(update={"machines": machines})


@pytest.mark.timeout(660)
def test_a_dock_holds_one_robot_at_a_time_and_idle_robots_park(one_mill: Scenario) -> None:
    res = run_cell(one_mill, linger_s=30.0)
    assert_cell_ok(res)
    mills = [t for t in res.tasks.values() if t.kind == "process"]
    assert {t.assignee for t in mills} == {"M2"}, "both parts went through M2"
    # The dock mutex: never two robots at M2's dock (nor any other) at once.
    assert res.dock_crowd["M2"] == 1, res.dock_crowd
    assert max(res.dock_crowd.values()) <= 1, res.dock_crowd
    # Idle robots go back to their parking spots (their starts).
    tol = 2 * RobotParams().arrive_tol_m
    for r in one_mill.robots:
        p = res.final_postures[r.id]
        assert math.hypot(p.x_m - r.start.x_m, p.y_m - r.start.y_m) < tol, (r.id, p)


@pytest.fixture(scope="module")
def parked_at_the_mill(one_mill: Scenario) -> Scenario:
    """``one_mill`` with a third robot whose parking spot (its start) is 0.6 m in front of M2's dock: valid
    (a warning: a parked robot makes the dock busy), and a deadlock without the stall detector — the robots
    carrying parts to M2 wait for R3, which waits for work."""
    r3 = one_mill.robots[0].model_copy(update={"id": "R3", "start": one_mill.robots[0].start.model_copy(
        update={"x_m": 4.4, "y_m": 3.0, "yaw_rad": 0.0})})
    return one_mill.model_copy(update={"robots": [*one_mill.robots, r3]})


@pytest.mark.timeout(660)
def test_an_idle_robot_someone_waits_for_moves_off(parked_at_the_mill: Scenario) -> None:
    res = run_cell(parked_at_the_mill)
    assert_cell_ok(res)
    stalls = res.agent_events("stall")
    moved = [e for e in stalls if e.detail.get("robot_id") == "R3"
             and str(e.detail.get("action", "")).startswith("idle, moved to")]
    assert moved, [e.model_dump() for e in stalls]
    assert "waits for R3 (M2's dock)" in str(moved[0].detail["graph"]), moved[0].detail
    # It reserved the spot it moved to on the blackboard first (spot/<id>), as every robot does with the spot it
    # parks on: no two robots head for one spot (assert_cell_ok checks one holder per spot over the events).
    claims = [e for e in res.agent_events("spot_claimed") if e.detail.get("robot_id") == "R3"]
    assert claims and claims[0].t_s <= moved[0].t_s, [e.model_dump() for e in claims]
    assert str(claims[0].detail["place_id"]) in str(moved[0].detail["action"]), (claims[0].detail, moved[0].detail)
    assert res.agent_events("stall_unresolved") == []
