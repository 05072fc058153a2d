"""One leg's controller (agents/robot/leg.py): arrival, stuck, abort, and the steps-A-F loop against a
scripted neighbour on the in-process floor."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

from agents.robot.drivetrain import KinematicBodies, SimFloor
from agents.robot.leg import Leg, LegOutcome, back_out_waypoints, drive
from agents.robot.navigation.nmpc import Nmpc, NmpcParams
from agents.robot.navigation.unicycle import UnicycleModel
from agents.robot.params import RobotParams
from agents.robot.world import World
from bus.messages import PathMsg, Posture, PredictionMsg, Priority
from fabcore.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]
HIGH = Priority(started_s=0.0, tiebreak=0.1, robot_id="R2")
LOW = Priority(started_s=5.0, tiebreak=0.1, robot_id="R1")


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


@pytest.fixture(scope="module")
def nmpc(scenario: Scenario) -> Nmpc:
    return Nmpc(UnicycleModel(), params=NmpcParams.from_scenario(scenario, "R1", max_neighbours=3))


def posture(x: float, y: float, *, k: int = 0, t: float = 0.0, v: float = 0.0, rid: str = "R1") -> Posture:
    return Posture(robot_id=rid, k=k, t_s=t, x_m=x, y_m=y, yaw_rad=0.0, v_mps=v, omega_radps=0.0)


def test_leg_arrives_only_when_close_and_slow(nmpc: Nmpc) -> None:
    params = RobotParams()
    way = np.array([[1.0, 1.0], [2.0, 1.0]])
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(2.0, 1.0), waypoints_xy_m=way, priority=LOW, params=params,
              start=posture(1.0, 1.0))
    far = posture(1.0, 1.0)
    assert leg.decide(far, leg.solve(far, [])).outcome is None
    # At rest just short of the goal: arrived, commanded to stand still.
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(2.0, 1.0), waypoints_xy_m=way, priority=LOW, params=params,
              start=posture(1.0, 1.0))
    near = posture(2.0 - params.arrive_tol_m / 2, 1.0, k=50, t=5.0)
    d = leg.decide(near, leg.solve(near, []))
    assert d.outcome is LegOutcome.ARRIVED and (d.v_mps, d.omega_radps) == (0.0, 0.0)
    # As close, but still fast: not yet.
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(2.0, 1.0), waypoints_xy_m=way, priority=LOW, params=params,
              start=posture(1.0, 1.0))
    fast = posture(2.0 - params.arrive_tol_m / 2, 1.0, k=50, t=5.0, v=0.3)
    assert leg.decide(fast, leg.solve(fast, [])).outcome is None


def test_leg_is_stuck_after_stuck_s_without_progress(nmpc: Nmpc) -> None:
    params = RobotParams(stuck_s=3.0)
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(4.0, 1.0), waypoints_xy_m=np.array([[1.0, 1.0], [4.0, 1.0]]),
              priority=LOW, params=params, start=posture(1.0, 1.0))
    outcomes = []
    for k in range(40):  # the robot does not move (say, pinned), for 4 s of simulated time
        p = posture(1.0, 1.0, k=k, t=0.1 * k)
        outcomes.append(leg.decide(p, leg.solve(p, [])).outcome)
    first = outcomes.index(LegOutcome.STUCK)
    assert 30 <= first <= 32, first
    assert all(o is None for o in outcomes[:first])


def test_back_out_reverses_straight_from_a_dock() -> None:
    p = Posture(robot_id="R1", k=0, t_s=0.0, x_m=2.0, y_m=1.0, yaw_rad=math.pi / 2, v_mps=0.0, omega_radps=0.0)
    way = np.array([[2.0, 1.0], [2.0, 0.8], [3.0, 0.5]])
    out = back_out_waypoints(p, way, back_out_m=0.35, is_free=lambda x, y: True)
    np.testing.assert_allclose(out[1], [2.0, 0.65])
    assert back_out_waypoints(p, way, back_out_m=0.35, is_free=lambda x, y: False) is way


def _world(scenario: Scenario, nmpc: Nmpc, rid: str) -> World:
    return World(rid, scenario, params=RobotParams(), keep_m=nmpc.params.delta_m + nmpc.params.safety_margin_m)


def test_drive_keeps_delta_from_a_scripted_higher_priority_neighbour(scenario: Scenario, nmpc: Nmpc) -> None:
    """R2 (higher priority, scripted: straight across at 0.3 m/s, publishing its Q* every tick) crosses R1's
    path; R1's leg, run by ``drive`` on the in-process floor, keeps δ and still arrives."""
    bodies = KinematicBodies(UnicycleModel(), {"R1": (1.0, 2.0, 0.0), "R2": (2.5, 0.6, math.pi / 2)})
    floor = SimFloor(bodies, ["R1", "R2"], period_s=0.1)
    world = _world(scenario, nmpc, "R1")
    world.note_alive("R2", True)
    world.note_path(PathMsg(robot_id="R2", priority=HIGH, task_id="T", t0_s=0.0, dt_s=0.5, resolution_m=0.1,
                            cells=[(25, 6)], waypoints_m=[(2.5, 3.4)]))
    sep: list[float] = []

    def script(k: int, t: float, ps: dict[str, Posture]) -> None:  # the neighbour: posture + Q* each tick
        world.note_posture(ps["R2"])
        q = ps["R2"]
        world.note_prediction(PredictionMsg(
            robot_id="R2", priority=HIGH, k=k, t0_s=t, dtau_s=0.1,
            states=[(q.x_m, min(q.y_m + 0.03 * i, 3.4), math.pi / 2) for i in range(31)]))
        bodies.set_command("R2", 0.3 if q.y_m < 3.4 else 0.0, 0.0)
        sep.append(math.hypot(ps["R1"].x_m - q.x_m, ps["R1"].y_m - q.y_m))

    floor.add_listener(script)  # type: ignore[arg-type]
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(4.0, 2.0), waypoints_xy_m=np.array([[1.0, 2.0], [4.0, 2.0]]),
              priority=LOW, params=RobotParams(), start=floor.posture("R1"))
    sent: list[PredictionMsg] = []

    async def go() -> LegOutcome:
        dt = floor.drivetrain("R1")
        task = asyncio.create_task(drive(leg, drivetrain=dt, world=world, publish=sent.append))
        await floor.run(stop=task.done, max_ticks=400, wait_for=["R1"])
        return await task

    outcome = asyncio.run(go())
    assert outcome is LegOutcome.ARRIVED
    assert min(sep) >= scenario.delta_m, min(sep)
    assert math.hypot(floor.posture("R1").x_m - 4.0, floor.posture("R1").y_m - 2.0) < RobotParams().arrive_tol_m
    assert sent and all(q.robot_id == "R1" and q.priority == LOW for q in sent)
    assert [q.k for q in sent] == sorted(q.k for q in sent)  # one Q* per tick, in order


def test_abort_ends_the_leg_at_the_next_tick_and_leaves_the_lockstep(scenario: Scenario, nmpc: Nmpc) -> None:
    bodies = KinematicBodies(UnicycleModel(), {"R1": (1.0, 2.0, 0.0)})
    floor = SimFloor(bodies, ["R1"], period_s=0.1)
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(4.0, 2.0), waypoints_xy_m=np.array([[1.0, 2.0], [4.0, 2.0]]),
              priority=LOW, params=RobotParams(), start=floor.posture("R1"))

    async def go() -> tuple[LegOutcome, int]:
        dt = floor.drivetrain("R1")
        task = asyncio.create_task(drive(leg, drivetrain=dt, world=_world(scenario, nmpc, "R1"),
                                         publish=lambda q: None))
        floor.add_listener(lambda k, t, ps: leg.abort() if k == 10 else None)
        ticks = await floor.run(stop=task.done, max_ticks=100, wait_for=["R1"])
        return await task, ticks

    outcome, ticks = asyncio.run(go())
    assert outcome is LegOutcome.ABORTED
    assert ticks <= 12
    assert "R1" not in floor._joined  # it left the wait set: the clock does not wait for it


def test_a_command_the_wheels_did_not_follow_is_not_the_base_of_the_next(nmpc: Nmpc) -> None:
    """From rest, each tick's command is at most a_x·Δτ from the speed the wheels really have: a command that
    was not applied (the robot still stands) does not let the next one jump two steps."""
    params = RobotParams()
    step = nmpc.params.a_x_max_mps2 * nmpc.params.dtau_s
    way = np.array([[1.0, 1.0], [3.0, 1.0]])
    leg = Leg(nmpc, robot_id="R1", goal_xy_m=(3.0, 1.0), waypoints_xy_m=way, priority=LOW, params=params,
              start=posture(1.0, 1.0))
    p0 = posture(1.0, 1.0, k=1, t=0.1)
    d0 = leg.decide(p0, leg.solve(p0, []))
    assert 0.0 < d0.v_mps <= step + 1e-9
    # The first command was lost: the robot still stands at the next tick.
    p1 = posture(1.0, 1.0, k=4, t=0.4)
    d1 = leg.decide(p1, leg.solve(p1, []))
    assert d1.v_mps <= step + 1e-9, (d1.v_mps, step)
    # Applied as commanded: the next one builds on it (one more step).
    p2 = posture(1.0 + d1.v_mps * 0.1, 1.0, k=5, t=0.5, v=d1.v_mps)
    d2 = leg.decide(p2, leg.solve(p2, []))
    assert d1.v_mps < d2.v_mps <= d1.v_mps + step + 1e-9
