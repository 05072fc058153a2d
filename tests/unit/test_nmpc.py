"""NMPC (Eq. 5-13): path following with corners, limits, neighbours, soft collisions, failure handling."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.robot.navigation.nmpc import NeighbourPrediction, Nmpc, NmpcParams, NmpcStatus
from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import ControlError
from fabcore.scenario import load_scenario

EPS = 1e-6
SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def model() -> UnicycleModel:
    return UnicycleModel()


def _check_limits(cmds: np.ndarray, p: NmpcParams) -> None:
    c = np.vstack([[0.0, 0.0], cmds])
    assert np.max(np.abs(c[:, 0])) <= p.v_max_mps + EPS
    assert np.max(np.abs(c[:, 1])) <= p.omega_max_radps + EPS
    assert np.max(np.abs(np.diff(c[:, 0]))) / p.dtau_s <= p.a_x_max_mps2 + EPS
    assert np.max(np.abs(np.diff(c[:, 1]))) / p.dtau_s <= p.omega_dot_max_radps2 + EPS
    assert np.max(np.abs(c[:, 0] * c[:, 1])) <= p.a_y_max_mps2 + EPS


def test_params_from_scenario() -> None:
    sc = load_scenario(SCENARIO)
    p = NmpcParams.from_scenario(sc, "R1", max_neighbours=3)
    assert (p.horizon_steps, p.dtau_s, p.v_max_mps, p.a_y_max_mps2) == (30, 0.1, 0.5, 0.5)
    assert p.delta_m == 0.4 and p.max_neighbours == 3 and p.solver == "fatrop"


def test_follows_a_path_with_corners_to_the_goal(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    path = np.array([[0.5, 0.5], [2.5, 0.5], [2.5, 2.0], [1.0, 3.0]])
    c.set_path(path)
    q = np.array([0.5, 0.5, 0.0, 0.0, 0.0])
    cmds, ds, segs = [], [], []
    r = None
    for _ in range(250):
        r = c.step(q[0], q[1], q[2])
        assert r.ok and r.solver == "fatrop" and r.solve_time_s > 0
        assert r.predicted_states.shape == (p.horizon_steps + 1, 5)
        assert r.predicted_inputs.shape == (p.horizon_steps, 2)
        cmds.append((r.v_mps, r.omega_radps))
        ds.append(r.d_m)
        segs.append(r.segment_index)
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
    assert r is not None
    _check_limits(np.array(cmds), p)
    assert segs == sorted(segs) and segs[-1] == 2  # segments switch forward only
    assert np.linalg.norm(q[:2] - path[-1]) < 0.05
    assert max(abs(d) for d in ds) < 0.25  # corners are cut a little, within the a_y limit
    assert abs(ds[-1]) < 0.01
    # The robot drives forward along the path (projected speed, not |v|): it never turned around.
    assert min(v for v, _ in cmds) > -EPS


def test_gives_way_to_a_crossing_neighbour(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    c.set_path([[1.0, 3.3], [5.0, 1.0]])
    q = np.array([1.0, 3.3, 0.0, 0.0, 0.0])
    d = np.array([4.0, 2.3])
    length = float(np.linalg.norm(d))
    d /= length

    def other(t: float) -> np.ndarray:
        return np.array([1.0, 0.7]) + min(0.4 * t, length) * d

    dmin = math.inf
    for k in range(160):
        t = k * p.dtau_s
        pred = np.array([other(t + p.dtau_s * j) for j in range(p.horizon_steps + 1)])
        r = c.step(q[0], q[1], q[2], neighbours=[NeighbourPrediction(robot_id="R2", xy_m=pred)])
        assert r.ok
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
        dmin = min(dmin, float(np.linalg.norm(q[:2] - other(t + p.dtau_s))))
    assert dmin >= p.delta_m
    assert np.linalg.norm(q[:2] - (5.0, 1.0)) < 0.05


def test_neighbours_outside_the_radius_are_ignored_and_nearest_are_used(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1, neighbour_radius_m=2.0)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    far = NeighbourPrediction(robot_id="far", xy_m=np.array([[0.0, 2.5]]))
    near = NeighbourPrediction(robot_id="near", xy_m=np.array([[1.5, 1.0]]))
    nearer = NeighbourPrediction(robot_id="nearer", xy_m=np.array([[1.0, 1.0]]))
    assert c.step(0.0, 0.0, 0.0, neighbours=[far]).neighbours_used == ()
    assert c.step(0.0, 0.0, 0.0, neighbours=[far, near, nearer]).neighbours_used == ("nearer",)


def test_overlapping_neighbour_uses_the_slack_instead_of_failing(model: UnicycleModel) -> None:
    """A model mismatch leaves the robot inside δ: the softened constraint keeps the problem feasible."""
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    blocker = NeighbourPrediction(robot_id="R2", xy_m=np.array([[0.2, 0.0]]))
    r = c.step(0.0, 0.0, 0.0, neighbours=[blocker])
    assert r.status in (NmpcStatus.OK_SLACK, NmpcStatus.OK)
    assert r.ok and r.slack_max_m2 > 0.0
    assert r.v_mps <= EPS  # it does not push towards the neighbour


def test_ipopt_backend_solves_the_same_problem(model: UnicycleModel) -> None:
    c = Nmpc(model, params=NmpcParams(max_neighbours=1, solver="ipopt"))
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    r = c.step(0.0, 0.0, 0.0)
    assert r.status is NmpcStatus.OK and r.solver == "ipopt"
    assert 0.0 < r.v_mps <= 0.05 + EPS


def test_primary_failure_falls_back_to_ipopt(model: UnicycleModel) -> None:
    c = Nmpc(model, params=NmpcParams(max_neighbours=1, max_iter=1, fallback_ipopt=True))
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    r = c.step(0.0, 0.3, 1.0)
    assert r.status is NmpcStatus.OK_FALLBACK and r.solver == "ipopt"
    assert "fatrop" in r.message


def test_solver_failure_returns_typed_status_and_brakes_within_limits(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1, max_iter=1, fallback_ipopt=False)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    c.note_applied(0.4, 1.0)
    r = c.step(0.0, 0.3, 1.0)
    assert r.status is NmpcStatus.FAILED_BRAKING and not r.ok
    assert r.solver_status != "SOLVER_RET_SUCCESS"
    assert abs(r.v_mps - (0.4 - p.a_x_max_mps2 * p.dtau_s)) < 1e-12
    assert abs(r.omega_radps - (1.0 - p.omega_dot_max_radps2 * p.dtau_s)) < 1e-12
    # The braking prediction decelerates to a stop within a_x.
    v = np.concatenate([[0.4], r.predicted_inputs[:, 0]])
    assert np.all(np.abs(np.diff(v)) <= p.a_x_max_mps2 * p.dtau_s + 1e-12) and v[-1] == 0.0
    # Repeated failures keep braking; never an exception.
    for _ in range(8):
        r = c.step(0.0, 0.3, 1.0)
        assert r.status is NmpcStatus.FAILED_BRAKING
    assert r.v_mps == 0.0


def test_non_finite_posture_brakes_instead_of_raising(model: UnicycleModel) -> None:
    c = Nmpc(model, params=NmpcParams(max_neighbours=1))
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    c.note_applied(0.3, 0.0)
    r = c.step(float("nan"), 0.0, 0.0)
    assert r.status is NmpcStatus.FAILED_BRAKING
    assert abs(r.v_mps - 0.25) < 1e-12


def test_navigation_imports_no_bus_no_asyncio_no_pydantic() -> None:
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import agents.robot.navigation.nmpc, agents.robot.navigation.trajopt, agents.robot.navigation.mapf\n"
        "bad = [m for m in ('zenoh', 'asyncio', 'pydantic', 'fabcore.scenario', 'plant') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_late_prediction_is_shifted(model: UnicycleModel) -> None:
    """A prediction made 5 ticks ago: its 6th point is the neighbour's position now."""
    c = Nmpc(model, params=NmpcParams(max_neighbours=1))
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    xy = np.array([[10.0 - 0.1 * k, 0.0] for k in range(31)])
    xy[5:] = [[0.5, 0.0]]  # from now on it stands 0.5 m ahead
    late = NeighbourPrediction(robot_id="R2", xy_m=xy, shift_steps=5)
    r = c.step(0.0, 0.0, 0.0, neighbours=[late])
    assert r.neighbours_used == ("R2",)
    assert np.min(np.linalg.norm(r.predicted_states[1:, :2] - [0.5, 0.0], axis=1)) >= 0.45 - 1e-3


# ---------------------------------------------------------------- real-time iteration (mode="rti")


def _crossing(t: float) -> np.ndarray:
    """Robot 2 of Figure 5, crossing (1.0, 3.3) -> (5.0, 1.0) from (1.0, 0.7) at 0.4 m/s."""
    d = np.array([4.0, 2.3])
    length = float(np.linalg.norm(d))
    return np.array([1.0, 0.7]) + min(0.4 * t, length) * d / length


def test_rti_follows_a_path_with_corners_within_the_limits(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1, mode="rti")
    c = Nmpc(model, params=p)
    path = np.array([[0.5, 0.5], [2.5, 0.5], [2.5, 2.0], [1.0, 3.0]])
    c.set_path(path)
    q = np.array([0.5, 0.5, 0.0, 0.0, 0.0])
    cmds, segs, results = [], [], []
    for _ in range(250):
        r = c.step(q[0], q[1], q[2])
        assert r.ok
        results.append(r)
        cmds.append((r.v_mps, r.omega_radps))
        segs.append(r.segment_index)
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
    _check_limits(np.array(cmds), p)
    assert segs == sorted(segs) and segs[-1] == 2
    assert np.linalg.norm(q[:2] - path[-1]) < 0.05
    # The first tick has nothing to linearise at: solved in full, and says why.
    assert results[0].mode == "full" and results[0].rti_fallback == "no previous solution"
    rti = [r for r in results if r.mode == "rti"]
    assert len(rti) >= 0.9 * len(results)
    assert all(r.iterations == 1 and r.solver == "rti-hpipm" and r.status is NmpcStatus.OK for r in rti)
    assert all(r.predicted_states.shape == (p.horizon_steps + 1, 5) for r in rti)
    # Its predicted inputs keep the limits too (a_y up to the tolerance that triggers the fallback).
    for r in rti:
        u = r.predicted_inputs
        assert np.max(np.abs(u[:, 0])) <= p.v_max_mps + 1e-6
        assert np.max(np.abs(u[:, 1])) <= p.omega_max_radps + 1e-6
        assert np.max(np.abs(u[:, 0] * u[:, 1])) <= p.a_y_max_mps2 + p.rti_ay_tol_mps2


def test_rti_keeps_delta_from_a_crossing_neighbour(model: UnicycleModel) -> None:
    p = NmpcParams(max_neighbours=1, mode="rti")
    c = Nmpc(model, params=p)
    c.set_path([[1.0, 3.3], [5.0, 1.0]])
    q = np.array([1.0, 3.3, 0.0, 0.0, 0.0])
    dmin = math.inf
    cmds, modes = [], []
    for k in range(160):
        t = k * p.dtau_s
        pred = np.array([_crossing(t + p.dtau_s * j) for j in range(p.horizon_steps + 1)])
        r = c.step(q[0], q[1], q[2], neighbours=[NeighbourPrediction(robot_id="R2", xy_m=pred)])
        assert r.ok
        modes.append(r.mode)
        cmds.append((r.v_mps, r.omega_radps))
        if r.mode == "rti":
            # An accepted iteration's prediction (the model's rollout) keeps δ plus the stated clearance.
            gap = np.linalg.norm(r.predicted_states[1:, :2] - pred[1:], axis=1)
            assert np.min(gap) >= p.delta_m + p.rti_min_clearance_m - 1e-9
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
        dmin = min(dmin, float(np.linalg.norm(q[:2] - _crossing(t + p.dtau_s))))
    assert dmin >= p.delta_m
    assert np.linalg.norm(q[:2] - (5.0, 1.0)) < 0.05
    assert modes.count("rti") >= 0.8 * len(modes)
    _check_limits(np.array(cmds), p)


def test_rti_falls_back_to_the_full_solve_when_the_qp_fails(model: UnicycleModel) -> None:
    """A QP stopped after one interior-point iteration is unfinished: where its solution does not meet its own
    constraints (a turn, a neighbour crossing the path), the tick is solved in full instead; the robot drives on
    within its limits and clear of the neighbour."""
    p = NmpcParams(max_neighbours=1, mode="rti", rti_qp_options=(("hpipm", {"mode": "speed_abs", "iter_max": 1}),))
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    cmds, fallbacks, dmin = [], 0, math.inf
    for k in range(60):
        t_s = k * p.dtau_s
        crossing = np.array([[1.2, -1.0 + 0.25 * (t_s + j * p.dtau_s)] for j in range(31)])
        r = c.step(q[0], q[1], q[2], neighbours=[NeighbourPrediction(robot_id="R2", xy_m=crossing)])
        assert r.ok, r.message
        if r.mode == "full" and k > 0:
            assert r.rti_fallback.startswith("qp failed") and r.solver == "fatrop", r.rti_fallback
            assert "rti fallback: qp failed" in r.message
            fallbacks += 1
        cmds.append((r.v_mps, r.omega_radps))
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
        dmin = min(dmin, float(np.hypot(*(q[:2] - crossing[1]))))
    assert fallbacks >= 30, fallbacks  # most one-iteration QPs leave their constraints unmet
    _check_limits(np.array(cmds), p)
    assert dmin >= p.delta_m, dmin
    assert q[0] > 1.0  # it drove on


def test_rti_falls_back_when_a_neighbour_appears_inside_delta(model: UnicycleModel) -> None:
    """Linearised at a plan made without it, a neighbour that appears closer than δ + margin makes the QP
    infeasible without slack: the tick is solved in full, which keeps the problem feasible with the slack
    and does not push towards the neighbour."""
    p = NmpcParams(max_neighbours=1, mode="rti")
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(15):
        r = c.step(q[0], q[1], q[2])
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
    assert r.mode == "rti" and r.v_mps > 0.1
    v_before = r.v_mps
    blocker = NeighbourPrediction(robot_id="R2", xy_m=np.array([[q[0] + 0.3, q[1]]]))
    r = c.step(q[0], q[1], q[2], neighbours=[blocker])
    # Without a collision slack (the RTI's QP has none: an accepted iteration needs none) the linearised
    # constraint cannot hold: the QP's solution violates it, and the full solve uses the slack.
    assert r.mode == "full" and r.rti_fallback.startswith("qp failed (its solution violates"), r.rti_fallback
    assert r.status is NmpcStatus.OK_SLACK and r.slack_max_m2 > 0.0
    assert r.v_mps < v_before - 0.5 * p.a_x_max_mps2 * p.dtau_s  # it brakes, within a_x


def test_mode_is_chosen_per_controller_or_per_step(model: UnicycleModel) -> None:
    c = Nmpc(model, params=NmpcParams(max_neighbours=1))  # mode "full"
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    assert c.step(0.0, 0.0, 0.0).mode == "full"
    r = c.step(0.0, 0.0, 0.0, mode="rti")  # built on first use, linearised at the previous solution
    assert r.mode == "rti" and r.ok
    assert c.step(0.0, 0.0, 0.0, mode="full").mode == "full"
    with pytest.raises(ControlError):
        c.step(0.0, 0.0, 0.0, mode="fast")  # type: ignore[arg-type]
    with pytest.raises(ControlError):
        NmpcParams(mode="fast")  # type: ignore[arg-type]
    with pytest.raises(ControlError):
        NmpcParams(rti_min_clearance_m=0.1, safety_margin_m=0.05)


def test_slots_are_chosen_stage_by_stage_when_neighbours_outnumber_them(model: UnicycleModel) -> None:
    """One slot, two neighbours: the early stages' slot holds the one near the start of the horizon, the late
    stages' the one near its end (one slot for the whole horizon would leave one of them unseen)."""
    c = Nmpc(model, params=NmpcParams(max_neighbours=1))
    c.set_path([[0.0, 0.0], [4.0, 0.0]])
    n = c.horizon_steps
    est = np.column_stack([np.linspace(0.0, 1.5, n + 1), np.zeros(n + 1)])  # driving east at 0.5 m/s
    early = NeighbourPrediction(robot_id="early", xy_m=np.array([[0.3, 0.6]]))
    late = NeighbourPrediction(robot_id="late", xy_m=np.array([[1.4, 0.6]]))
    pr = c.prepare(0.0, 0.0, 0.0, neighbours=[early, late], slot_ref_xy_m=est)
    assert set(pr.neighbours_used) == {"early", "late"}
    assert np.allclose(pr.nb_xy[0, 0], (0.3, 0.6)) and np.allclose(pr.nb_xy[0, n - 1], (1.4, 0.6))
    assert pr.cand_in_slot is not None and pr.cand_in_slot.any(axis=1).all()


def _drive(c: Nmpc, nbs: list[NeighbourPrediction], ticks: int) -> tuple[dict[str, float], list[Any]]:
    x, y, th = 0.0, 0.0, 0.0
    dmin = {nb.robot_id: math.inf for nb in nbs}
    results = []
    for _ in range(ticks):
        r = c.step(x, y, th, neighbours=nbs)
        results.append(r)
        x, y, th = (float(v) for v in r.predicted_states[1, :3])
        for nb in nbs:
            dmin[nb.robot_id] = min(dmin[nb.robot_id], math.hypot(x - nb.xy_m[0, 0], y - nb.xy_m[0, 1]))
    return dmin, results


def test_a_neighbour_without_a_slot_is_kept_beyond_delta(model: UnicycleModel) -> None:
    """One slot, a neighbour on the path and one beside the way around it: the first solution of some tick
    swerves towards the one without a slot, the slots are chosen again along it, and neither comes within δ."""
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    nbs = [NeighbourPrediction(robot_id="A", xy_m=np.array([[1.2, 0.02]])),
           NeighbourPrediction(robot_id="B", xy_m=np.array([[1.2, -0.75]]))]
    dmin, results = _drive(c, nbs, 80)
    assert any(r.slots_rechosen for r in results)
    assert min(dmin.values()) >= p.delta_m, dmin
    assert all(r.unseen_min_m >= p.delta_m - 1e-3 for r in results if r.ok)


def test_more_neighbours_within_delta_than_slots_brake(model: UnicycleModel) -> None:
    """One slot, three neighbours around the way ahead: every choice of the slot gives a solution that runs into
    one without a slot, so the robot brakes (typed status, the reason names them) and comes within δ of none."""
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    nbs = [NeighbourPrediction(robot_id=rid, xy_m=np.array([xy]))
           for rid, xy in (("A", (0.75, 0.0)), ("B", (0.45, 0.55)), ("C", (0.45, -0.55)))]
    dmin, results = _drive(c, nbs, 20)
    assert results[0].status is NmpcStatus.FAILED_BRAKING and "neighbours within reach for 1 slots" in \
        results[0].message
    assert min(dmin.values()) >= p.delta_m, dmin
    three = Nmpc(model, params=NmpcParams(max_neighbours=3))
    three.set_path([[0.0, 0.0], [3.0, 0.0]])
    r = three.step(0.0, 0.0, 0.0, neighbours=nbs)
    assert r.ok and not r.slots_rechosen and r.unseen_min_m == math.inf  # every neighbour has a slot


def _squeeze(model: UnicycleModel, p: NmpcParams, *, box: bool, v_other_mps: float, y0_other_m: float,
             ticks: int = 40) -> tuple[float, float]:
    """A robot at rest beside a wall (its edge at y = 0.5, δ + margin = 0.45 away) and a robot that does not see
    it driving at it from the other side (along x = 0, up to y = -0.05): keeping δ + margin from both is
    impossible for a while. ``box``: the wall's slot is a box slot (else a robot slot, i.e. one slack for both,
    as before the box slack). Returns the least distance to the wall's edge and to the robot."""
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    d_wall, d_robot = math.inf, math.inf
    for k in range(ticks):
        ys = [min(y0_other_m + v_other_mps * (k + j) * p.dtau_s, -0.05) for j in range(p.horizon_steps + 1)]
        other = np.array([[0.0, y] for y in ys])
        wall = NeighbourPrediction(robot_id="box:wall", xy_m=np.array([[q[0], 0.5]]),
                                   box_rect_m=(-10.0, 0.5, 10.0, 1.0) if box else None)
        r = c.step(q[0], q[1], q[2], neighbours=[NeighbourPrediction(robot_id="R2", xy_m=other), wall])
        assert r.ok, r.message
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
        d_wall = min(d_wall, 0.5 - float(q[1]))
        d_robot = min(d_robot, float(np.hypot(*(q[:2] - other[1]))))
    return d_wall, d_robot


def test_a_robot_squeezed_against_a_wall_keeps_the_walls_clearance(model: UnicycleModel) -> None:
    """The box slot's slack costs more than the robot slot's: squeezed between both, the robot gives up clearance
    to the robot (which a real one also keeps), not to the wall. With one slack for both it fled into the wall."""
    p = NmpcParams(max_neighbours=2)
    keep = p.delta_m + p.safety_margin_m
    d_wall, d_robot = _squeeze(model, p, box=True, v_other_mps=0.5, y0_other_m=-0.6)
    assert d_wall >= keep - 0.005, (d_wall, d_robot)
    d_wall_shared, d_robot_shared = _squeeze(model, p, box=False, v_other_mps=0.5, y0_other_m=-0.6)
    assert d_wall_shared < keep - 0.1, (d_wall_shared, d_robot_shared)
    assert d_robot >= d_robot_shared - 0.05, (d_robot, d_robot_shared)  # and the robot's clearance barely pays


def test_box_points_are_taken_per_stage_along_the_prediction(model: UnicycleModel) -> None:
    """A box given with its rectangle: each stage's slot holds the box's point nearest to where the robot
    expects to be at that stage (moved the inset into the box), not the point nearest to where it is now."""
    p = NmpcParams(max_neighbours=1)
    c = Nmpc(model, params=p)
    c.set_path([[0.0, 0.0], [3.0, 0.0]])
    wall = NeighbourPrediction(robot_id="box:wall", xy_m=np.array([[0.0, 0.6]]),
                               box_rect_m=(-1.0, 0.6, 5.0, 1.0), box_inset_m=0.05)
    q = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(15):  # driving along +x: the shifted prediction is ahead
        r = c.step(q[0], q[1], q[2], neighbours=[wall])
        q = model.step_np(q, np.array([r.v_mps, r.omega_radps]), 0.0, p.dtau_s)
    pr = c.prepare(q[0], q[1], q[2], neighbours=[wall])
    ahead = r.predicted_states[2:, 0]
    assert np.all(pr.nb_box[0] == 1.0)
    assert np.allclose(pr.nb_xy[0, :-1, 1], 0.65) and np.all(np.diff(pr.nb_xy[0, :, 0]) >= -1e-12)
    assert np.allclose(pr.nb_xy[0, :-1, 0], ahead, atol=1e-6)
    assert pr.nb_xy[0, -1, 0] > q[0] + 0.5  # the last stage's point is well ahead of the robot
