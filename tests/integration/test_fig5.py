"""The paper's Figure 5 scene with steps A-F: robot 2 keeps its path, robot 1 gives way.

Two robots' ``Leg`` controllers run the cell's own steps-A-F loop (``agents.robot.leg.drive``, through
``agents.robot.simrun.run_legs``) with the cell's parameters (3 neighbour slots, machines as NMPC
obstacles) on an in-process lock-step floor: the kinematic unicycle (the NMPC's own model, and with 10
Euler sub-steps as a model mismatch) and the MuJoCo plant (``plant.sim.PlantSim``, differential drive
with castor). Each runs with both NMPC modes (``RobotParams.nmpc_mode``): the full solve and the
real-time iteration (one QP per tick, full-solve fallback) must give the same result: limits, δ, robot 1
gives way and returns to its path. And with both ways of reading the higher-priority robot's prediction
(``RobotParams.predictions``): its Q* of the previous tick shifted by one step (the default: robots solve in
parallel) and the paper's strict same-tick sequence.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from agents.robot.drivetrain import Bodies, KinematicBodies, SimBodies, SimFloor
from agents.robot.leg import Leg
from agents.robot.navigation.nmpc import Nmpc, NmpcParams, NmpcStatus
from agents.robot.navigation.unicycle import UnicycleModel
from agents.robot.params import RobotParams
from agents.robot.simrun import LegRunLog, run_legs
from bus.messages import Priority
from fabcore.scenario import Pose2D, Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]
EPS = 1e-6
# Measured on MuJoCo (velocity-servoed wheels, castor): tolerances on the plant's own v, ω estimates.
MEASURED_V_TOL_MPS = 0.02
MEASURED_OMEGA_TOL_RADPS = 0.05
MEASURED_AX_TOL_MPS2 = 0.1
MEASURED_AY_TOL_MPS2 = 0.05


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load_scenario(ROOT / "scenarios" / "paper.toml")


# The Figure-5 crossing: robot 2 from (1.0, 0.7) to M2's dock, robot 1 from (1.0, 3.3) to M3's dock.
FIG5_STARTS = {"R2": (1.0, 0.7), "R1": (1.0, 3.3)}
FIG5_GOALS = {"R2": "M2", "R1": "M3"}
# Robot 2 started first: it has the higher priority (the paper's Eq. 12 / 13).
PRIORITY = {"R2": Priority(started_s=0.0, tiebreak=0.5, robot_id="R2"),
            "R1": Priority(started_s=1.0, tiebreak=0.5, robot_id="R1")}


def straight_paths(scenario: Scenario) -> dict[str, np.ndarray]:
    """Straight routes (the grid planner's are nearly straight here)."""
    out = {}
    for rid, start in FIG5_STARTS.items():
        d = scenario.dock(FIG5_GOALS[rid])
        out[rid] = np.array([start, (d.x_m, d.y_m)])
    return out


def fig5_scenario(scenario: Scenario) -> Scenario:
    """The scenario with the robots parked at the Figure-5 starts (for the MuJoCo plant)."""
    robots = [
        r.model_copy(update={"start": Pose2D(x_m=FIG5_STARTS[r.id][0], y_m=FIG5_STARTS[r.id][1], yaw_rad=0.0)})
        for r in scenario.robots
    ]
    return scenario.model_copy(update={"robots": robots})


Mode = Literal["full", "rti"]
MODES: tuple[Mode, ...] = ("full", "rti")
Predictions = Literal["previous_tick", "same_tick"]
PREDICTIONS: tuple[Predictions, ...] = ("previous_tick", "same_tick")


def run_fig5(scenario: Scenario, bodies: Bodies, routes: dict[str, np.ndarray], mode: Mode = "full",
             predictions: Predictions = "previous_tick") -> LegRunLog:
    params = dataclasses.replace(RobotParams.from_scenario(scenario), nmpc_mode=mode, predictions=predictions)
    model = UnicycleModel()
    floor = SimFloor(bodies, list(FIG5_STARTS), period_s=scenario.motion.dtau_s)
    legs = []
    for rid in ("R2", "R1"):
        nmpc = Nmpc(model, params=NmpcParams.from_scenario(scenario, rid, max_neighbours=params.max_neighbours))
        goal = (float(routes[rid][-1][0]), float(routes[rid][-1][1]))
        legs.append(Leg(nmpc, robot_id=rid, goal_xy_m=goal, waypoints_xy_m=routes[rid], priority=PRIORITY[rid],
                        params=params, start=floor.posture(rid)))
    return asyncio.run(run_legs(floor, legs, scenario=scenario, params=params, max_ticks=400))


def kinematic(substeps: int) -> KinematicBodies:
    starts = {rid: (x, y, 0.0) for rid, (x, y) in FIG5_STARTS.items()}
    return KinematicBodies(UnicycleModel(), starts, substeps=substeps)


def check_limits(log: LegRunLog, scenario: Scenario) -> None:
    assert log.min_separation_m() >= scenario.delta_m, f"R12 fell to {log.min_separation_m():.3f} m"
    assert log.reached == {"R2": True, "R1": True}
    check_commanded_limits(log, scenario)
    assert all(r.status is not NmpcStatus.FAILED_BRAKING for rid in log.ids for r in log.results[rid])


def check_commanded_limits(log: LegRunLog, scenario: Scenario) -> None:
    """Every robot's commands within v, ω and their a_x, a_y within the limits."""
    for rid in log.ids:
        lim = scenario.robot(rid).limits
        cmd = log.commands(rid)
        a_x, a_y = log.accelerations(rid)
        assert np.max(np.abs(cmd[:, 0])) <= lim.v_max_mps + EPS
        assert np.max(np.abs(cmd[:, 1])) <= lim.omega_max_radps + EPS
        assert np.max(np.abs(a_x)) <= lim.a_x_max_mps2 + EPS
        assert np.max(np.abs(a_y)) <= lim.a_y_max_mps2 + EPS


def check_mode(log: LegRunLog, mode: Mode) -> None:
    """The mode asked for is the one that drove: in RTI mode most ticks are real-time iterations."""
    for rid in log.ids:
        res = log.results[rid]
        rti = sum(r.mode == "rti" for r in res)
        if mode == "full":
            assert rti == 0 and all(not r.rti_fallback for r in res)
        else:
            assert rti >= 0.8 * len(res), f"{rid}: only {rti} of {len(res)} ticks were real-time iterations"
            assert all(r.rti_fallback for r in res if r.mode == "full")


def check_paper_result(log: LegRunLog, scenario: Scenario) -> None:
    check_limits(log, scenario)
    # Robot 2 keeps its path; robot 1 returns to its path after robot 2 has passed.
    d2 = log.lateral_offsets("R2")
    d1 = log.lateral_offsets("R1")
    assert np.max(np.abs(d2)) < 0.06
    assert abs(d1[-1]) < 0.02 and abs(d2[-1]) < 0.02
    # Robot 1 gave way: it is the one that is late (robot 2 arrives first).
    arrive = {
        rid: next(i for i, xy in enumerate(log.xy_m[rid]) if np.linalg.norm(xy - log.paths[rid][-1]) < 0.1)
        for rid in log.ids
    }
    assert arrive["R2"] < arrive["R1"]


@pytest.mark.parametrize("predictions", PREDICTIONS)
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("substeps", [1, 10])
def test_fig5_on_the_kinematic_plant(scenario: Scenario, substeps: int, mode: Mode, predictions: Predictions) -> None:
    log = run_fig5(scenario, kinematic(substeps), straight_paths(scenario), mode, predictions)
    check_paper_result(log, scenario)
    check_mode(log, mode)


@pytest.mark.parametrize("predictions", PREDICTIONS)
@pytest.mark.parametrize("mode", MODES)
def test_fig5_on_the_mujoco_plant(scenario: Scenario, mode: Mode, predictions: Predictions) -> None:
    from plant.sim import PlantSim

    bodies = SimBodies(PlantSim(fig5_scenario(scenario)))
    log = run_fig5(scenario, bodies, straight_paths(scenario), mode, predictions)
    check_paper_result(log, scenario)
    check_mode(log, mode)
    assert bodies.contacts == []
    for rid in log.ids:
        lim = scenario.robot(rid).limits
        v = np.array(log.measured_v[rid])
        om = np.array(log.measured_omega[rid])
        assert np.max(np.abs(v)) <= lim.v_max_mps + MEASURED_V_TOL_MPS
        assert np.max(np.abs(om)) <= lim.omega_max_radps + MEASURED_OMEGA_TOL_RADPS
        assert np.max(np.abs(np.diff(v))) / log.dtau_s <= lim.a_x_max_mps2 + MEASURED_AX_TOL_MPS2
        assert np.max(np.abs(v * om)) <= lim.a_y_max_mps2 + MEASURED_AY_TOL_MPS2


@pytest.mark.parametrize("mode", MODES)
def test_fig5_with_grid_like_paths_and_corners(scenario: Scenario, mode: Mode) -> None:
    """The same crossing with grid-planner-like polylines (corners at 45°) and a sub-stepped plant."""
    routes = {
        "R2": np.array([[1.0, 0.7], [2.0, 0.7], [3.0, 1.7], [4.2, 1.7], [5.0, 3.0]]),
        "R1": np.array([[1.0, 3.3], [2.2, 3.3], [3.4, 2.0], [4.0, 1.0], [5.0, 1.0]]),
    }
    log = run_fig5(scenario, kinematic(10), routes, mode)
    check_limits(log, scenario)
    check_mode(log, mode)
    for rid in log.ids:
        assert np.max(np.abs(log.lateral_offsets(rid))) < 0.15
        assert abs(log.lateral_offsets(rid)[-1]) < 0.02


def test_fig5_plots_are_written(scenario: Scenario, tmp_path: Path) -> None:
    from deploy.motion import motion_trace
    from deploy.plots import write_motion_plots

    log = run_fig5(scenario, kinematic(1), straight_paths(scenario))
    files = write_motion_plots(motion_trace(log, scenario), tmp_path)
    assert [f.name for f in files] == ["fig5_trajectories.png", "fig5_distance.png", "fig5_inputs.png"]
    assert all(f.stat().st_size > 10_000 for f in files)
