"""Multi-robot planning: space-time prioritized planning and the paper's method."""

from __future__ import annotations

import itertools
import random
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from agents.robot.navigation.astar import AStarParams, GridPlanner
from agents.robot.navigation.grid import Cell, GridMap, InflationParams, TimedPath, boxes_from_obstacles
from agents.robot.navigation.mapf import (
    PaperParams,
    PrioritizedParams,
    SpaceTimeParams,
    SpaceTimePlanner,
    plan_against,
    plan_all,
    plan_paper,
    priority_order,
)
from agents.robot.navigation.validate import find_conflicts
from fabcore.errors import GoalBlocked, NoPathFound, StartBlocked
from fabcore.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]


def random_instance(seed: int, size: int, agents: int,
                    density: float) -> tuple[GridMap, list[Cell], list[Cell]]:
    rng = np.random.default_rng(seed)
    g = GridMap(rng.random((size, size)) < density)
    labels = g.components(4)
    main = max(set(labels) - {-1}, key=labels.count)
    cells = [g.cell_of(i) for i, lab in enumerate(labels) if lab == main]
    r = random.Random(seed)
    return g, r.sample(cells, agents), r.sample(cells, agents)


def check_path(g: GridMap, path: TimedPath, start: Cell, goal: Cell, connectivity: int) -> None:
    assert path.cells[0] == start and path.cells[-1] == goal
    for (x0, y0), (x1, y1) in itertools.pairwise(path.cells):
        assert g.is_free((x1, y1))
        assert max(abs(x1 - x0), abs(y1 - y0)) <= 1
        if connectivity == 4:
            assert abs(x1 - x0) + abs(y1 - y0) <= 1


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("connectivity", [4, 8])
def test_spacetime_has_zero_conflicts_on_random_instances(seed: int, connectivity: Literal[4, 8]) -> None:
    g, starts, goals = random_instance(seed, 16, 25, 0.15)
    params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=connectivity), order="shortest_first",
                               seed=seed)
    res = plan_all(g, starts, goals, params=params)
    assert res.failed == ()
    for p, s, t in zip(res.paths, starts, goals, strict=True):
        assert p is not None
        check_path(g, p, s, t, connectivity)
    assert find_conflicts(res.paths) == []
    lb = sum(len(GridPlanner(g, params=AStarParams(connectivity=4)).plan(s, t).cells) - 1
             for s, t in zip(starts, goals, strict=True)) if connectivity == 4 else 0
    assert res.sum_of_costs >= lb


def test_clearance_keeps_robots_delta_apart() -> None:
    g, starts, goals = random_instance(7, 20, 8, 0.05)
    params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=8, clearance_m=2.5), order="given")
    res = plan_all(g, starts[:1] + starts[1:], goals, params=params)
    planned = [p for p in res.paths if p is not None]
    assert len(planned) >= 6
    assert find_conflicts(planned, delta_m=2.5, resolution_m=1.0) == []


def test_lower_priority_robot_gives_way_in_a_corridor() -> None:
    # a corridor with one passing bay above (4, 1)
    g = GridMap.from_rows(["@@@@.@@", "......."])
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    high = st.plan_against(st.reservations(), (0, 1), (6, 1))
    assert high.cost_steps == 6
    low = st.plan_against([high], (6, 1), (0, 1))
    assert (4, 0) in low.cells
    assert find_conflicts([high, low]) == []
    assert low.cost_steps > 6


def test_decentralized_equals_centralized() -> None:
    g, starts, goals = random_instance(11, 12, 6, 0.1)
    params = SpaceTimeParams(connectivity=4)
    published: list[TimedPath] = []
    for s, t in zip(starts, goals, strict=True):
        published.append(plan_against(g, published, s, t, params=params))
    central = plan_all(g, starts, goals,
                       params=PrioritizedParams(spacetime=params, order="given", restarts=0))
    assert list(central.paths) == published


def test_reservations_with_time_offset() -> None:
    g = GridMap(np.zeros((1, 6), dtype=bool))
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    # the other robot started 2 steps ago at (0, 0) and is now at (2, 0), heading for (5, 0)
    other = TimedPath(((0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (5, 0)))
    res = st.reservations([other], start_steps=[-2])
    assert res.t_static == 3
    with pytest.raises(NoPathFound, match="taken for good"):
        st.plan_against(res, (0, 0), (5, 0))
    mine = st.plan_against(res, (0, 0), (1, 0))
    assert mine.cells == ((0, 0), (1, 0))


def test_typed_errors_and_fast_proofs() -> None:
    g = GridMap.from_rows(["...@..", "...@..", "......", "@@@@@@", "......"])
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    with pytest.raises(StartBlocked):
        st.plan_against([], (3, 0), (0, 0))
    with pytest.raises(GoalBlocked):
        st.plan_against([], (0, 0), (3, 1))
    with pytest.raises(NoPathFound, match="not reachable"):  # other side of the wall
        st.plan_against([], (0, 0), (0, 4))
    assert st.expansions == 0
    parked = TimedPath(((5, 2), (5, 1), (5, 0)))
    with pytest.raises(NoPathFound, match="taken for good"):  # goal taken by a parked robot
        st.plan_against([parked], (0, 0), (5, 0))
    with pytest.raises(StartBlocked, match="step 0"):
        st.plan_against([parked], (5, 2), (0, 0))
    short = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4, horizon_steps=3))
    with pytest.raises(NoPathFound, match="horizon"):
        short.plan_against([], (0, 0), (5, 0))


def test_sealed_off_goal_is_proved_without_exhausting_the_search() -> None:
    # goal (6, 6) inside a ring whose only entrance (6, 4) is taken by a parked robot at step 1;
    # another robot keeps the reservation table changing for a long time.
    occ = np.zeros((40, 40), dtype=bool)
    for x in range(4, 9):
        for y in range(4, 9):
            if max(abs(x - 6), abs(y - 6)) == 2:
                occ[y, x] = True
    occ[4, 6] = False
    g = GridMap(occ)
    params = SpaceTimeParams(connectivity=4, proof_after_expansions=500, max_expansions=10**7)
    st = SpaceTimePlanner(g, params=params)
    blocker = TimedPath(((6, 3), (6, 4)))
    walker = TimedPath(tuple([(x, 39) for x in range(40)] + [(39, y) for y in range(38, -1, -1)]))
    with pytest.raises(NoPathFound, match="sealed off"):
        st.plan_against([blocker, walker], (30, 30), (6, 6))
    assert st.expansions <= 500


def test_search_is_bounded_by_max_expansions() -> None:
    g = GridMap(np.zeros((30, 30), dtype=bool))
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4, max_expansions=5))
    with pytest.raises(NoPathFound, match="search limit"):
        st.plan_against([], (0, 0), (29, 29))


def test_plan_all_reports_hopeless_robots_and_plans_the_rest() -> None:
    g = GridMap.from_rows(["......", "...@..", "......"])
    starts = [(0, 0), (5, 2), (0, 2)]
    goals = [(5, 0), (3, 1), (5, 2)]  # robot 1's goal is an obstacle; robot 2 ends on robot 1's start
    res = plan_all(g, starts, goals, params=PrioritizedParams(restarts=3))
    assert 1 in res.failed and res.paths[1] is None and res.paths[0] is not None
    assert any("robot 1" in n for n in res.notes)
    assert not res.success


def test_priority_order_start_time_then_seeded_random() -> None:
    assert priority_order([3.0, 1.0, 2.0], seed=0) == [1, 2, 0]
    ties = [priority_order([0.0] * 6, seed=s) for s in range(5)]
    assert ties[0] == priority_order([0.0] * 6, seed=0)
    assert len({tuple(t) for t in ties}) > 1


def paper_scene() -> tuple[GridMap, list[Cell], list[Cell]]:
    sc = load_scenario(REPO / "scenarios" / "paper.toml")
    p = InflationParams(resolution_m=sc.planning.grid_resolution_m,
                        robot_radius_m=sc.robot_body.chassis_radius_m,
                        margin_m=sc.planning.inflation_margin_m)
    docks = [(m.dock.x_m, m.dock.y_m) for m in sc.machines] + [(s.dock.x_m, s.dock.y_m) for s in sc.stations]
    g = GridMap.from_boxes(boxes_from_obstacles(sc.obstacles()), floor_width_m=sc.floor.width_m,
                           floor_height_m=sc.floor.height_m, params=p, docks=docks)
    starts = [g.world_to_cell(r.start.x_m, r.start.y_m) for r in sc.robots]
    # robot 1 (index 0) goes to M3 bottom right, robot 2 (index 1) to M2 top right: their routes cross
    goals = [g.world_to_cell(sc.machine("M3").dock.x_m, sc.machine("M3").dock.y_m),
             g.world_to_cell(sc.machine("M2").dock.x_m, sc.machine("M2").dock.y_m)]
    return g, starts, goals


def test_paper_method_resolves_the_crossing_of_the_paper_scene() -> None:
    g, starts, goals = paper_scene()
    astar = AStarParams(connectivity=8, dt_s=0.5)
    individual = [GridPlanner(g, params=astar).plan(s, t) for s, t in zip(starts, goals, strict=True)]
    assert find_conflicts(individual, delta_m=0.4, resolution_m=g.resolution_m)  # they do meet
    res = plan_paper(g, starts, goals, params=PaperParams(astar=astar, delta_m=0.4, seed=0),
                     start_times_s=[1.0, 0.0])  # robot 2 started first
    assert res.order == (1, 0)
    assert res.paths[1] == individual[1]          # robot 2 keeps its path
    assert res.paths[0] != individual[0]          # robot 1 replans
    assert res.paths[0] is not None and res.paths[0].goal == goals[0]
    assert res.conflicts == ()
    assert find_conflicts(res.paths, delta_m=0.4, resolution_m=g.resolution_m) == []


def test_paper_method_leaves_pairwise_meetings_to_the_motion_layers() -> None:
    g, starts, goals = paper_scene()
    params = PaperParams(astar=AStarParams(connectivity=8), delta_m=0.4, leave_pairwise=True)
    res = plan_paper(g, starts, goals, params=params, start_times_s=[1.0, 0.0])
    assert len(res.conflicts) > 0 and not res.success
    assert res.conflicts == tuple(find_conflicts(res.paths, delta_m=0.4, resolution_m=g.resolution_m))


def test_paper_method_reports_conflicts_it_cannot_remove() -> None:
    # a one-lane corridor: blocking cells cannot separate two robots driving head-on
    g = GridMap.from_rows(["......"])
    res = plan_paper(g, [(0, 0), (5, 0)], [(5, 0), (0, 0)],
                     params=PaperParams(astar=AStarParams(connectivity=4)))
    assert res.failed == () and len(res.conflicts) > 0
    assert {c.kind for c in res.conflicts} <= {"vertex", "swap"}
