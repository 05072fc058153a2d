"""The validator catches hand-made conflicts of every kind and nothing else."""

from __future__ import annotations

from agents.robot.navigation.grid import TimedPath
from agents.robot.navigation.validate import count_conflicts, find_conflicts


def test_vertex_conflict() -> None:
    c = find_conflicts([[(0, 0), (1, 0), (2, 0)], [(1, 1), (1, 0), (1, 1)]])
    assert [(x.kind, x.agents, x.step, x.cells[0]) for x in c] == [("vertex", (0, 1), 1, (1, 0))]


def test_swap_conflict() -> None:
    c = find_conflicts([[(0, 0), (1, 0)], [(1, 0), (0, 0)]])
    assert [(x.kind, x.agents, x.step) for x in c] == [("swap", (0, 1), 0)]


def test_diagonal_cross_conflict() -> None:
    c = find_conflicts([[(0, 0), (1, 1)], [(1, 0), (0, 1)]])
    assert [(x.kind, x.step) for x in c] == [("cross", 0)]


def test_distance_below_delta() -> None:
    paths = [TimedPath(((0, 0), (1, 0), (2, 0))), TimedPath(((0, 5), (1, 2), (2, 2)))]
    assert find_conflicts(paths) == []
    c = find_conflicts(paths, delta_m=0.25, resolution_m=0.1)  # 2.5 cells
    assert [(x.kind, x.step) for x in c] == [("distance", 1), ("distance", 2)]


def test_parked_robot_conflicts_after_its_path_ends() -> None:
    # robot 0 parks at (2, 0) at step 2; robot 1 passes there at step 3
    c = find_conflicts([[(0, 0), (1, 0), (2, 0)], [(2, 3), (2, 2), (2, 1), (2, 0), (3, 0)]])
    assert [(x.kind, x.step) for x in c] == [("vertex", 3)]


def test_following_and_missing_paths_are_fine() -> None:
    paths = [[(0, 0), (1, 0), (2, 0)], [(1, 0), (2, 0), (3, 0)], None]
    assert count_conflicts(paths)["total"] == 0
    assert count_conflicts([[(0, 0)], [(0, 0)]]) == {"vertex": 1, "swap": 0, "cross": 0, "distance": 0,
                                                     "total": 1}
