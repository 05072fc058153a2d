"""Six robots cross the middle of an open floor at once (each to the antipode of its start on a circle), steps
A-F with the cell's parameters, on the kinematic unicycle and on the MuJoCo plant: δ holds between every pair
although six robots meet where the NMPC has three neighbour slots (given to the nearest by predicted distance),
every robot arrives (none braking on a solver failure, none locked up in the middle), and the limits hold — in
both prediction modes (``RobotParams.predictions``: the paper's same-tick sequence, and the previous tick's Q*
shifted one step). Both used to fall short here: the previous-tick mode came to 0.393 m, and in three of the four
cases the six locked up in the middle (every leg stuck) while each higher-priority robot avoided a lower one only
where it stood; avoiding it along its own latest Q* inside ``safety_ring_m`` fixed both."""

from __future__ import annotations

import asyncio
import dataclasses
import math
from typing import Literal

import numpy as np
import pytest

from agents.robot.drivetrain import Bodies, KinematicBodies, SimBodies, SimFloor
from agents.robot.leg import Leg
from agents.robot.navigation.nmpc import Nmpc, NmpcParams
from agents.robot.navigation.unicycle import UnicycleModel
from agents.robot.params import RobotParams
from agents.robot.simrun import LegRunLog, run_legs
from bus.messages import Priority
from fabcore.scenario import Scenario, parse_scenario
from tests.integration.test_fig5 import check_commanded_limits

N_ROBOTS = 6
RADIUS_M = 1.6
CENTRE = (4.0, 4.0)
Predictions = Literal["previous_tick", "same_tick"]


def crossing() -> tuple[Scenario, dict[str, tuple[float, float, float]], dict[str, np.ndarray]]:
    starts, routes = {}, {}
    for i in range(N_ROBOTS):
        a = 2 * math.pi * i / N_ROBOTS
        x, y = CENTRE[0] + RADIUS_M * math.cos(a), CENTRE[1] + RADIUS_M * math.sin(a)
        gx, gy = CENTRE[0] - RADIUS_M * math.cos(a), CENTRE[1] - RADIUS_M * math.sin(a)
        rid = f"R{i + 1}"
        starts[rid] = (x, y, math.atan2(gy - y, gx - x))
        routes[rid] = np.array([[x, y], [gx, gy]])
    scenario = parse_scenario({
        "name": "crossing", "floor": {"width_m": 8.0, "height_m": 8.0},
        "robots": [{"id": rid, "start": {"x_m": x, "y_m": y, "yaw_rad": th}} for rid, (x, y, th) in starts.items()],
    })
    return scenario, starts, routes


def run_crossing(bodies_of: str, predictions: Predictions) -> tuple[Scenario, LegRunLog, Bodies]:
    scenario, starts, routes = crossing()
    params = dataclasses.replace(RobotParams.from_scenario(scenario), predictions=predictions)
    bodies: Bodies
    if bodies_of == "mujoco":
        from plant.sim import PlantSim

        bodies = SimBodies(PlantSim(scenario))
    else:
        bodies = KinematicBodies(UnicycleModel(), starts, substeps=10)
    floor = SimFloor(bodies, list(starts), period_s=scenario.motion.dtau_s)
    legs = []
    for i, rid in enumerate(starts):
        nmpc = Nmpc(UnicycleModel(),
                    params=NmpcParams.from_scenario(scenario, rid, max_neighbours=params.max_neighbours))
        goal = (float(routes[rid][-1][0]), float(routes[rid][-1][1]))
        legs.append(Leg(nmpc, robot_id=rid, goal_xy_m=goal, waypoints_xy_m=routes[rid],
                        priority=Priority(started_s=float(i), tiebreak=0.5, robot_id=rid), params=params,
                        start=floor.posture(rid)))
    log = asyncio.run(run_legs(floor, legs, scenario=scenario, params=params, max_ticks=900))
    return scenario, log, bodies


@pytest.mark.slow
@pytest.mark.parametrize(("bodies_of", "predictions"), [
    ("kinematic", "same_tick"), ("mujoco", "same_tick"), ("kinematic", "previous_tick"), ("mujoco", "previous_tick"),
])
def test_six_robots_cross_the_middle_keeping_delta(bodies_of: str, predictions: Predictions) -> None:
    scenario, log, bodies = run_crossing(bodies_of, predictions)
    pairs = {f"{a}-{b}": float(np.min(log.distance_m(a, b))) for i, a in enumerate(log.ids) for b in log.ids[i + 1:]}
    worst = min(pairs, key=lambda p: pairs[p])
    assert pairs[worst] >= scenario.delta_m, f"{worst} came to {pairs[worst]:.3f} m (δ {scenario.delta_m} m)"
    outcomes = {rid: o.value for rid, o in log.outcomes.items()}
    assert len(outcomes) == N_ROBOTS and set(outcomes.values()) == {"arrived"}, outcomes
    check_commanded_limits(log, scenario)
    if isinstance(bodies, SimBodies):
        assert bodies.contacts == []
