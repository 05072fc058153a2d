"""Long-term trajectory optimisation (Eq. 1-4): limits, yielding to higher priority, corridors, failures."""

from __future__ import annotations

import numpy as np
import pytest

from agents.robot.navigation.trajopt import (
    TrajectoryOptimizer,
    TrajOptParams,
    corridor_boxes,
    resample_path,
)
from agents.robot.navigation.unicycle import UnicycleModel
from fabcore.errors import SolverFailed

K = 30
TOL = 1e-5


@pytest.fixture(scope="module")
def opt() -> TrajectoryOptimizer:
    return TrajectoryOptimizer(params=TrajOptParams(dt_long_s=0.5, v_max_mps=0.5, delta_m=0.4))


def _line(a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    return np.array([a, b], dtype=float)


def _check_structure(t, start, params: TrajOptParams) -> None:
    r, v = t.waypoints_xy_m, t.velocities_mps
    assert r.shape == (K + 1, 2) and v.shape == (K, 2)
    np.testing.assert_allclose(r[0], start, atol=1e-9)
    np.testing.assert_allclose(r[1:], r[:-1] + params.dt_long_s * v, atol=1e-7)  # Eq. 1
    assert np.max(np.linalg.norm(v, axis=1)) <= params.v_max_mps + TOL


def test_three_robots_lower_priorities_yield(opt: TrajectoryOptimizer) -> None:
    """A, B, C all cross (2, 2) at the same time on their grid paths; B yields to A, C to A and B."""
    p = opt.params
    a = opt.optimise(start_xy_m=(0.0, 2.0), goal_xy_m=(4.0, 2.0), path_xy_m=_line((0, 2), (4, 2)), steps=K)
    b_alone = opt.optimise(
        start_xy_m=(2.0, 0.0), goal_xy_m=(2.0, 4.0), path_xy_m=_line((2, 0), (2, 4)), steps=K
    )
    b = opt.optimise(
        start_xy_m=(2.0, 0.0), goal_xy_m=(2.0, 4.0), path_xy_m=_line((2, 0), (2, 4)), steps=K,
        higher=[a.waypoints_xy_m],
    )
    c = opt.optimise(
        start_xy_m=(0.6, 0.6), goal_xy_m=(3.4, 3.4), path_xy_m=_line((0.6, 0.6), (3.4, 3.4)), steps=K,
        higher=[a.waypoints_xy_m, b.waypoints_xy_m],
    )
    for t, start in ((a, (0, 2)), (b, (2, 0)), (c, (0.6, 0.6))):
        _check_structure(t, start, p)
    # Without the constraint B would hit A; with it, both lower robots keep δ (Eq. 3).
    assert b_alone.min_clearance_m([a.waypoints_xy_m]) < p.delta_m / 2
    assert b.min_clearance_m([a.waypoints_xy_m]) >= p.delta_m - TOL
    assert c.min_clearance_m([a.waypoints_xy_m, b.waypoints_xy_m]) >= p.delta_m - TOL
    # ... and still reach their destinations.
    for t, goal in ((a, (4, 2)), (b, (2, 4)), (c, (3.4, 3.4))):
        assert np.linalg.norm(t.waypoints_xy_m[-1] - goal) < 0.02
    # The unicycle can track the result (the shared model used as a check).
    assert c.check_with_model(UnicycleModel(), omega_max_radps=1.5) < 0.05


def test_shorter_higher_priority_trajectory_is_held_at_its_end(opt: TrajectoryOptimizer) -> None:
    """A parked robot (a 1-point trajectory) on the straight line must be driven around."""
    parked = np.array([[2.0, 2.0]])
    t = opt.optimise(start_xy_m=(0.0, 2.05), goal_xy_m=(4.0, 2.05), path_xy_m=_line((0, 2.05), (4, 2.05)),
                     steps=K, higher=[parked])
    assert t.min_clearance_m([parked]) >= opt.params.delta_m - TOL
    assert np.linalg.norm(t.waypoints_xy_m[-1] - (4.0, 2.05)) < 0.02


def test_corridor_boxes_keep_the_trajectory_in_free_space(opt: TrajectoryOptimizer) -> None:
    """A wall below the straight line: the corridor boxes keep a detour around a parked robot above it."""

    def is_free(x: float, y: float) -> bool:
        in_floor = 0.0 <= x <= 6.0 and 0.0 <= y <= 4.0
        return in_floor and not (0.5 <= x <= 3.5 and y <= 1.8)

    path = _line((0.0, 2.0), (4.0, 2.0))
    warm = resample_path(path, K)
    lo, hi = corridor_boxes(warm, is_free, max_half_width_m=1.0, resolution_m=0.05)
    assert np.all(lo <= warm + 1e-12) and np.all(warm <= hi + 1e-12)
    parked = np.array([[2.0, 2.0]])
    t = opt.optimise(start_xy_m=(0.0, 2.0), goal_xy_m=(4.0, 2.0), path_xy_m=path, steps=K,
                     higher=[parked], boxes=(lo, hi))
    r = t.waypoints_xy_m
    assert np.all(r >= lo - TOL) and np.all(r <= hi + TOL)
    assert all(is_free(x, y) for x, y in r)
    assert t.min_clearance_m([parked]) >= opt.params.delta_m - TOL
    assert np.all(r[:, 1] > 2.0 - TOL) or np.all(r[:, 1] >= 1.8 - TOL)


def test_corridor_boxes_on_a_grid_are_the_same_with_the_vectorised_free_test() -> None:
    """``free_many`` (the grid's numpy test of many points) gives the very boxes the point-by-point test gives, on
    a random grid map with its edges, for points inside, on obstacles and outside the floor."""
    from agents.robot.navigation.grid import GridMap

    rng = np.random.default_rng(7)
    occ = rng.random((40, 60)) < 0.15
    grid = GridMap(occ, resolution_m=0.1)
    pts = rng.uniform([-0.3, -0.3], [6.3, 4.3], size=(80, 2))

    def is_free(x: float, y: float) -> bool:
        return grid.is_free(grid.world_to_cell(x, y))

    xs, ys = pts[:, 0], pts[:, 1]
    assert list(grid.is_free_xy_many(xs, ys)) == [is_free(x, y) for x, y in pts]
    lo_a, hi_a = corridor_boxes(pts, is_free, max_half_width_m=0.6, resolution_m=0.05)
    lo_b, hi_b = corridor_boxes(pts, is_free, max_half_width_m=0.6, resolution_m=0.05, free_many=grid.is_free_xy_many)
    assert np.array_equal(lo_a, lo_b) and np.array_equal(hi_a, hi_b)
    assert np.any(hi_a - lo_a > 0.2)  # boxes did grow: the comparison means something
    # The whole-edge test (a summed-area table, what the navigator uses) gives the same boxes again.
    lo_c, hi_c = corridor_boxes(pts, is_free, max_half_width_m=0.6, resolution_m=0.05, free_rect=grid.is_free_rect_xy)
    assert np.array_equal(lo_a, lo_c) and np.array_equal(hi_a, hi_c)
    for seed in range(20):  # and on denser maps with an origin off zero
        g = np.random.default_rng(seed)
        grid2 = GridMap(g.random((30, 30)) < 0.3, resolution_m=0.1, origin_m=(-1.0, 0.5))
        p2 = g.uniform([-1.2, 0.3], [2.2, 3.7], size=(40, 2))

        def free2(x: float, y: float, grid2: GridMap = grid2) -> bool:
            return grid2.is_free(grid2.world_to_cell(x, y))

        a = corridor_boxes(p2, free2, max_half_width_m=0.6, resolution_m=0.05)
        c = corridor_boxes(p2, free2, max_half_width_m=0.6, resolution_m=0.05, free_rect=grid2.is_free_rect_xy)
        assert np.array_equal(a[0], c[0]) and np.array_equal(a[1], c[1]), seed


def test_solver_is_built_once_per_horizon_and_slot_count(opt: TrajectoryOptimizer) -> None:
    opt.optimise(start_xy_m=(0, 0), goal_xy_m=(1, 0), path_xy_m=_line((0, 0), (1, 0)), steps=10, slots=2)
    n = len(opt._solvers)
    opt.optimise(start_xy_m=(0, 1), goal_xy_m=(1, 1), path_xy_m=_line((0, 1), (1, 1)), steps=10, slots=2,
                 higher=[np.array([[5.0, 5.0]])])
    assert len(opt._solvers) == n


def test_infeasible_boxes_raise_solver_failed() -> None:
    opt = TrajectoryOptimizer(params=TrajOptParams(max_iter=50))
    n = 5
    lo = np.full((n + 1, 2), -10.0)
    hi = np.full((n + 1, 2), 10.0)
    lo[1] = hi[1] = [5.0, 5.0]  # one step of 0.5 s cannot go 5 m at 0.5 m/s
    with pytest.raises(SolverFailed):
        opt.optimise(start_xy_m=(0, 0), goal_xy_m=(1, 0), path_xy_m=_line((0, 0), (1, 0)), steps=n,
                     boxes=(lo, hi))


def test_timed_grid_path_with_a_wait_is_the_warm_start(opt: TrajectoryOptimizer) -> None:
    """A grid path with one point per step (here waiting 4 steps) warm-starts the solver as it is."""
    n = 10
    pts = np.array([[0.0, 0.0]] * 5 + [[0.25 * k, 0.0] for k in range(1, 7)])
    assert len(pts) == n + 1
    t = opt.optimise(start_xy_m=(0.0, 0.0), goal_xy_m=(1.5, 0.0), path_xy_m=pts, steps=n)
    assert np.linalg.norm(t.waypoints_xy_m[-1] - (1.5, 0.0)) < 0.05
    assert np.max(np.linalg.norm(t.velocities_mps, axis=1)) <= opt.params.v_max_mps + TOL
