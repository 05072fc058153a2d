"""Multi-robot planning: space-time prioritized planning (SIPP and the time-expanded search), the
batched distance fields and the paper's method."""

from __future__ import annotations

import itertools
import math
import random
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from agents.robot.navigation.astar import AStarParams, GridPlanner
from agents.robot.navigation.distfield import BatchDistanceFields, bfs_distances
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
from agents.robot.navigation.sipp import INF, SafeIntervalTable
from agents.robot.navigation.validate import find_conflicts
from fabcore.errors import GoalBlocked, NoPathFound, PlanningError, StartBlocked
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


def independent_conflicts(paths: list[TimedPath | None]) -> list[str]:
    """Vertex, swap and crossing-diagonal conflicts, recomputed here without the validator: robots
    stand at their first cell before and at their last cell after their path."""
    cells = [list(p.cells) for p in paths if p is not None]
    horizon = max((len(c) for c in cells), default=0)
    out: list[str] = []

    def at(c: list[Cell], k: int) -> Cell:
        return c[min(k, len(c) - 1)]

    for k in range(horizon):
        seen: dict[Cell, int] = {}
        for i, c in enumerate(cells):
            here = at(c, k)
            if here in seen:
                out.append(f"vertex {seen[here]}/{i} at {here} step {k}")
            seen[here] = i
        for i, ci in enumerate(cells):
            a0, a1 = at(ci, k), at(ci, k + 1)
            if a0 == a1:
                continue
            for j in range(i + 1, len(cells)):
                b0, b1 = at(cells[j], k), at(cells[j], k + 1)
                if (a0, a1) == (b1, b0):
                    out.append(f"swap {i}/{j} step {k}")
                diag = a0[0] != a1[0] and a0[1] != a1[1]
                if diag and {b0, b1} == {(a1[0], a0[1]), (a0[0], a1[1])}:
                    out.append(f"cross {i}/{j} step {k}")
    return out


def check_path(g: GridMap, path: TimedPath, start: Cell, goal: Cell, connectivity: int) -> None:
    assert path.cells[0] == start and path.cells[-1] == goal
    for (x0, y0), (x1, y1) in itertools.pairwise(path.cells):
        assert g.is_free((x1, y1))
        assert max(abs(x1 - x0), abs(y1 - y0)) <= 1
        if connectivity == 4:
            assert abs(x1 - x0) + abs(y1 - y0) <= 1


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("connectivity", [4, 8])
@pytest.mark.parametrize("search", ["sipp", "time_expanded"])
def test_spacetime_has_zero_conflicts_on_random_instances(seed: int, connectivity: Literal[4, 8],
                                                          search: Literal["sipp", "time_expanded"]) -> None:
    g, starts, goals = random_instance(seed, 16, 25, 0.15)
    params = PrioritizedParams(spacetime=SpaceTimeParams(connectivity=connectivity, search=search),
                               order="shortest_first", seed=seed,
                               strategy="repair" if search == "sipp" else "restart")
    res = plan_all(g, starts, goals, params=params)
    assert res.failed == ()
    for p, s, t in zip(res.paths, starts, goals, strict=True):
        assert p is not None
        check_path(g, p, s, t, connectivity)
    assert independent_conflicts(list(res.paths)) == []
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


# SIPP, the batched distance fields, repairs --------------------------------------------------


def test_the_navigator_default_is_sipp() -> None:
    """``Navigator`` builds ``SpaceTimePlanner(grid, params=SpaceTimeParams(...))`` and calls
    ``reservations(paths, start_steps=...)`` then ``plan_against``: by default that is SIPP."""
    g = GridMap.from_rows(["....", "...."])
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4, dt_s=0.5, horizon_steps=100, clearance_m=0.4))
    res = st.reservations([TimedPath(((0, 0), (1, 0)))], start_steps=[-1])
    assert isinstance(res, SafeIntervalTable)
    path = st.plan_against(res, (0, 1), (3, 1))
    assert path.cells[-1] == (3, 1) and path.dt_s == 0.5


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("connectivity", [4, 8])
def test_single_agent_cost_is_the_bfs_distance(seed: int, connectivity: Literal[4, 8]) -> None:
    g, starts, goals = random_instance(seed, 24, 12, 0.25)
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=connectivity))
    for s, t in zip(starts, goals, strict=True):
        path = st.plan_against(st.reservations(), s, t)
        check_path(g, path, s, t, connectivity)
        assert path.cost_steps == len(path.cells) - 1 == g.bfs_steps(t, connectivity)[g.cell_id(s)]


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize(("connectivity", "clearance_m"), [(4, 0.0), (8, 0.0), (4, 1.5), (8, 1.2)])
def test_sipp_arrives_as_early_as_the_time_expanded_search(seed: int, connectivity: Literal[4, 8],
                                                           clearance_m: float) -> None:
    """Both searches are exact for the earliest arrival with parking: on the same higher-priority
    paths (some started earlier, some later) they agree on the arrival step, or both fail."""
    g, starts, goals = random_instance(100 + seed, 14, 9, 0.15)
    te = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=connectivity, clearance_m=clearance_m,
                                                    search="time_expanded", max_expansions=10**6))
    si = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=connectivity, clearance_m=clearance_m))
    rng = random.Random(seed)
    higher: list[TimedPath] = []
    offsets: list[int] = []
    agreed = 0
    for s, t in zip(starts, goals, strict=True):
        off = rng.randint(-3, 3)
        outcomes: list[int | str] = []
        for planner in (te, si):
            try:
                p = planner.plan_against(planner.reservations(higher, offsets), s, t)
            except PlanningError as e:
                outcomes.append(type(e).__name__)
                continue
            check_path(g, p, s, t, connectivity)
            outcomes.append(p.cost_steps)
            sipp_path = p
        assert outcomes[0] == outcomes[1], (s, t, outcomes)
        if isinstance(outcomes[1], int):
            agreed += 1
            # the SIPP path is conflict-free against the higher-priority paths (shifted by their
            # start steps), also by the centre distance its clearance promises
            shifted = [TimedPath(tuple([h.cells[0]] * o + list(h.cells))) if o >= 0
                       else TimedPath(h.cells[-o:] or h.cells[-1:]) for h, o in zip(higher, offsets, strict=True)]
            me = len(shifted)
            found = find_conflicts([*shifted, sipp_path], delta_m=clearance_m, resolution_m=g.resolution_m)
            assert [c for c in found if me in c.agents] == []
            for h in shifted:
                assert independent_conflicts([h, sipp_path]) == []
            higher.append(sipp_path)
            offsets.append(off)
    assert agreed >= 3


def test_waits_while_a_higher_priority_robot_holds_the_corridor() -> None:
    # a one-lane corridor with a bay: the higher-priority robot waits at the far end, then comes
    # towards us and turns into the bay (its goal); we can pass only once it is in
    g = GridMap.from_rows(["@@@@.@@", ".......", "@@@@@@@"])
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    high = TimedPath(((6, 1), (6, 1), (6, 1), (6, 1), (5, 1), (4, 1), (4, 0)))
    low = st.plan_against(st.reservations([high]), (0, 1), (6, 1))
    assert low.cost_steps == 8  # 6 steps without the other robot: 2 steps of waiting
    waits = sum(1 for a, b in itertools.pairwise(low.cells) if a == b)
    assert waits == 2 and low.at(6) == (4, 1)  # it enters the junction right after the other left it
    assert independent_conflicts([high, low]) == []
    assert find_conflicts([high, low]) == []
    # and it waits in the corridor for one that crosses in front of it
    cross = GridMap.from_rows(["@@.@@", ".....", "@@.@@"])
    st2 = SpaceTimePlanner(cross, params=SpaceTimeParams(connectivity=4))
    passing = TimedPath(((2, 0), (2, 1), (2, 2)))
    mine = st2.plan_against(st2.reservations([passing]), (1, 1), (4, 1))
    assert mine.cost_steps == 4  # one step of waiting before the crossing
    assert mine.at(1) == (1, 1) and independent_conflicts([passing, mine]) == []


def test_a_swap_is_refused() -> None:
    g = GridMap.from_rows(["...."])
    st = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    other = TimedPath(((2, 0), (1, 0), (0, 0)))  # comes towards us, parks at (0, 0)
    with pytest.raises(NoPathFound):  # no way past it in a single lane, and our goal is taken
        st.plan_against(st.reservations([other]), (1, 0), (0, 0))
    # a single lane: it can only dodge to the right and wait, never swap
    other2 = TimedPath(((0, 0), (1, 0), (2, 0)))
    mine = st.plan_against(st.reservations([other2]), (1, 0), (3, 0))
    assert independent_conflicts([other2, mine]) == []
    assert mine.cells[1] != (0, 0)


def test_failure_is_an_outcome_of_plan_all_not_an_exception() -> None:
    # robot 1's goal is walled in: plan_all reports it and plans the others
    g = GridMap.from_rows(["..@.....", "..@.....", "@@@.....", "........"])
    starts = [(3, 0), (1, 1), (0, 3)]
    goals = [(7, 3), (5, 1), (7, 0)]
    res = plan_all(g, starts, goals, params=PrioritizedParams(order="given"))
    assert res.failed == (1,) and res.paths[1] is None and not res.success
    assert res.paths[0] is not None and res.paths[2] is not None
    assert any("robot 1" in n and "not reachable" in n for n in res.notes)
    # one robot's search reports a typed error
    st = SpaceTimePlanner(g, params=SpaceTimeParams())
    with pytest.raises(NoPathFound):
        st.plan_against(st.reservations(), (1, 1), (5, 1))


def test_repair_plans_a_robot_whose_goal_a_parked_robot_seals_off() -> None:
    # a dead-end bay: robot 0 parks in its mouth first (given order), robot 1's goal is deeper in
    g = GridMap.from_rows(["@@@@@@", "......", "@@@@.@", "@@@@.@"])
    starts = [(5, 1), (0, 1)]
    goals = [(4, 2), (4, 3)]
    params = SpaceTimeParams(connectivity=4)
    plain = plan_all(g, starts, goals, params=PrioritizedParams(spacetime=params, order="given",
                                                                strategy="restart", restarts=0))
    assert not plain.success and plain.failed == (1,)
    fixed = plan_all(g, starts, goals, params=PrioritizedParams(spacetime=params, order="given", restarts=0))
    assert fixed.success and fixed.attempts == 1
    assert any(n.endswith("repairs") for n in fixed.notes)
    assert independent_conflicts(list(fixed.paths)) == []
    assert fixed.order == (1, 0)  # robot 1 planned ahead of the robot that sealed it off


def test_safe_interval_table_add_and_remove() -> None:
    g = GridMap.from_rows(["......", "......"])
    for clearance in (0.0, 1.5):
        tab = SafeIntervalTable(g, clearance_m=clearance)
        a = tab.add(TimedPath(((0, 0), (1, 0), (2, 0), (2, 0), (3, 0))), owner=0)
        before = [tab.safe_intervals(c) for c in g.free_cells()]
        park = list(tab.park_from)
        moves = dict(tab.moves)
        b = tab.add(TimedPath(((5, 1), (4, 1), (3, 1), (3, 0))), start_step=2, owner=1)
        assert tab.park_owner[g.cell_id((3, 0))] == 0  # robot 0 parks there first (step 4 < 5)
        if clearance == 0.0:
            # robot 1 waits at (5, 1) for steps 0..2, is in (4, 1) at step 3 and (3, 1) at step 4
            assert tab.safe_intervals((5, 1)) == [(3, INF)]
            assert tab.safe_intervals((4, 1)) == [(0, 2), (4, INF)]
            assert tab.safe_intervals((3, 0)) == [(0, 3)]
        tab.remove(b)
        assert [tab.safe_intervals(c) for c in g.free_cells()] == before
        assert tab.park_from == park and tab.moves == moves
        with pytest.raises(ValueError):
            tab.remove(b)
        tab.remove(a)
        assert all(tab.safe_intervals(c) == [(0, INF)] for c in g.free_cells()) and not tab.moves


@pytest.mark.parametrize("connectivity", [4, 8])
def test_batched_distance_fields_equal_the_plain_bfs(connectivity: Literal[4, 8]) -> None:
    rng = np.random.default_rng(5)
    g = GridMap(rng.random((23, 37)) < 0.3)
    cells = g.free_cells()
    goals = [cells[int(i)] for i in rng.choice(len(cells), 150, replace=False)]  # three 64-bit words
    goals.append((0, 0) if not g.is_free((0, 0)) else next(c for c in [(x, y) for y in range(23) for x in range(37)]
                                                            if not g.is_free(c)))  # a blocked goal
    d = bfs_distances(g, goals, connectivity)
    for i, goal in enumerate(goals):
        assert d[i].tolist() == g.bfs_steps(goal, connectivity), goal
    fields = BatchDistanceFields(g, connectivity)
    fields.prefetch(goals[:5])
    assert fields.to(goals[3]) == g.bfs_steps(goals[3], connectivity)
    assert list(fields.field(goals[2])) == g.bfs_steps(goals[2], connectivity)
    assert fields.steps(goals[0], goals[1]) == g.bfs_steps(goals[1], connectivity)[g.cell_id(goals[0])]
    assert fields.to(goals[40]) == g.bfs_steps(goals[40], connectivity)  # not prefetched: plain BFS


def test_batched_distance_fields_beyond_255_steps() -> None:
    # a serpentine: distances up to several hundred steps (the 16-bit table)
    rows = []
    for y in range(21):
        if y % 2 == 0:
            rows.append("." * 31)
        else:
            rows.append(("@" * 30 + ".") if y % 4 == 1 else ("." + "@" * 30))
    g = GridMap.from_rows(rows)
    goals = [(0, 0), (30, 20), (15, 10)]
    d = bfs_distances(g, goals, 4)
    assert int(d.max()) > 255
    for i, goal in enumerate(goals):
        assert d[i].tolist() == g.bfs_steps(goal, 4)


@pytest.mark.slow
def test_warehouse_200_agents_conflict_free_and_near_the_lower_bound() -> None:
    """The bench's instance family at full size (timing is the benchmark's job, not this test's)."""
    path = Path("/work/shared/bench-data/mapf/warehouse-10-20-10-2-1.map")
    if not path.exists():
        pytest.skip("MovingAI bench data not available")
    from agents.robot.navigation.movingai import load_map

    g = load_map(path)
    labels = g.components(4)
    main = max(set(labels) - {-1}, key=labels.count)
    cells = [g.cell_of(i) for i, lab in enumerate(labels) if lab == main]
    r = random.Random(0)
    starts, goals = r.sample(cells, 200), r.sample(cells, 200)
    dist = BatchDistanceFields(g, 4)
    res = plan_all(g, starts, goals, params=PrioritizedParams(
        spacetime=SpaceTimeParams(connectivity=4, dt_s=1.0), order="shortest_first"), distances=dist)
    assert res.success
    assert find_conflicts(res.paths) == []
    lb = sum(dist.steps(s, t) for s, t in zip(starts, goals, strict=True))
    assert lb <= res.sum_of_costs <= 1.1 * lb


@pytest.mark.parametrize("seed", range(4))
def test_weighted_sipp_stays_within_its_bound(seed: int) -> None:
    g, starts, goals = random_instance(200 + seed, 16, 30, 0.15)
    exact = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4))
    loose = SpaceTimePlanner(g, params=SpaceTimeParams(connectivity=4, weight=1.5))
    higher: list[TimedPath] = []
    for s, t in zip(starts, goals, strict=True):
        try:
            best = exact.plan_against(exact.reservations(higher), s, t)
        except PlanningError:
            continue
        mine = loose.plan_against(loose.reservations(higher), s, t)
        check_path(g, mine, s, t, 4)
        assert best.cost_steps <= mine.cost_steps <= 1.5 * best.cost_steps
        for h in higher:
            assert independent_conflicts([h, mine]) == []
        higher.append(best)
    assert len(higher) >= 10
    with pytest.raises(ValueError):
        SpaceTimeParams(weight=0.9)


@pytest.mark.parametrize("seed", range(3))
def test_repairs_keep_dense_instances_conflict_free(seed: int) -> None:
    g, starts, goals = random_instance(300 + seed, 18, 70, 0.2)
    res = plan_all(g, starts, goals, params=PrioritizedParams(order="shortest_first", seed=seed))
    planned = [p for p in res.paths if p is not None]
    assert len(planned) + len(res.failed) == 70 and len(planned) >= 60
    assert independent_conflicts(list(res.paths)) == []
    for i in res.failed:  # a robot without a path stays at its start: nobody runs into it
        assert res.paths[i] is None
        assert all(p.at(k) != starts[i] for p in planned for k in range(len(p.cells)))
    for p, s, t in zip(res.paths, starts, goals, strict=True):
        if p is not None:
            check_path(g, p, s, t, 4)


def test_the_navigator_plans_its_grid_path_with_sipp(monkeypatch: pytest.MonkeyPatch) -> None:
    from agents.robot.navigation import sipp
    from agents.robot.navigator import Navigator, OtherPath

    calls: list[int] = []
    original = sipp.SippPlanner.plan_against

    def counting(self: sipp.SippPlanner, tab: SafeIntervalTable, start: Cell, goal: Cell) -> TimedPath:
        calls.append(1)
        return original(self, tab, start, goal)

    monkeypatch.setattr(sipp.SippPlanner, "plan_against", counting)
    sc = load_scenario(REPO / "scenarios" / "paper.toml")
    r1, r2 = sc.robots[0], sc.robots[1]
    nav1, nav2 = Navigator(sc, r1.id), Navigator(sc, r2.id)
    m2, m3 = sc.machine("M2").dock, sc.machine("M3").dock
    first = nav2.plan_leg(start_xy_m=(r2.start.x_m, r2.start.y_m), goal_xy_m=(m2.x_m, m2.y_m), t0_s=0.0)
    other = OtherPath(robot_id=r2.id, t0_s=0.0, dt_s=first.path.dt_s, cells=first.path.cells,
                      trajectory_xy_m=first.trajectory_xy_m, trajectory_t0_s=0.0)
    second = nav1.plan_leg(start_xy_m=(r1.start.x_m, r1.start.y_m), goal_xy_m=(m3.x_m, m3.y_m), t0_s=0.0,
                           higher=[other])
    assert len(calls) == 2
    assert f"space-time, clearance {sc.delta_m:.2f} m" in second.note
    assert second.path.cells[-1] == nav1.grid.world_to_cell(m3.x_m, m3.y_m)
    assert find_conflicts([first.path, second.path], delta_m=sc.delta_m, resolution_m=nav1.grid.resolution_m) == []


def test_repair_needs_the_sipp_search() -> None:
    with pytest.raises(ValueError, match="repair"):
        PrioritizedParams(spacetime=SpaceTimeParams(search="time_expanded"))
    PrioritizedParams(spacetime=SpaceTimeParams(search="time_expanded"), strategy="restart")
    with pytest.raises(ValueError):
        SpaceTimeParams(search="time_expanded", weight=1.2)


def test_a_path_keeps_off_where_a_higher_priority_robots_path_ends() -> None:
    """cell.toml: R1 heads from the middle of the floor to M2's dock; R4 then plans from M3's dock to M1's, along
    the row of docks. Its path keeps δ from M2's dock for the whole leg, not only from R1's planned arrival (a
    robot passing a dock met the one heading there head-on, real processes); alone, it would pass over the dock."""
    from agents.robot.navigator import Navigator, OtherPath

    sc = load_scenario(REPO / "scenarios" / "cell.toml")
    nav1, nav4 = Navigator(sc, "R1"), Navigator(sc, "R4")
    m1, m2, m3 = (sc.machine(m).dock for m in ("M1", "M2", "M3"))
    first = nav1.plan_leg(start_xy_m=(5.0, 4.5), goal_xy_m=(m2.x_m, m2.y_m), t0_s=0.0)
    other = OtherPath(robot_id="R1", t0_s=0.0, dt_s=first.path.dt_s, cells=first.path.cells,
                      trajectory_xy_m=first.trajectory_xy_m, trajectory_t0_s=0.0)
    g = nav4.grid

    def closest_to_m2_m(cells: tuple[Cell, ...]) -> float:
        return min(math.hypot(g.cell_to_world(c)[0] - m2.x_m, g.cell_to_world(c)[1] - m2.y_m) for c in cells)

    alone = nav4.plan_leg(start_xy_m=(m3.x_m, m3.y_m), goal_xy_m=(m1.x_m, m1.y_m), t0_s=0.0)
    assert closest_to_m2_m(alone.path.cells) < sc.delta_m  # the shortest way passes over M2's dock
    after = nav4.plan_leg(start_xy_m=(m3.x_m, m3.y_m), goal_xy_m=(m1.x_m, m1.y_m), t0_s=0.0, higher=[other])
    assert "clear of higher-priority path ends" in after.note
    assert closest_to_m2_m(after.path.cells) >= sc.delta_m - g.resolution_m
    assert after.path.cells[-1] == g.world_to_cell(m1.x_m, m1.y_m)
    assert find_conflicts([first.path, after.path], delta_m=sc.delta_m, resolution_m=g.resolution_m) == []


def test_a_goal_beside_a_higher_priority_robots_path_end_is_still_planned() -> None:
    """When keeping off a path end leaves no way (I stand within δ of it: my start is sealed off), the plain
    space-time plan stands."""
    from agents.robot.navigator import Navigator, OtherPath

    sc = load_scenario(REPO / "scenarios" / "cell.toml")
    nav1, nav4 = Navigator(sc, "R1"), Navigator(sc, "R4")
    m2 = sc.machine("M2").dock
    first = nav1.plan_leg(start_xy_m=(5.0, 4.5), goal_xy_m=(m2.x_m, m2.y_m - 0.5), t0_s=0.0)
    other = OtherPath(robot_id="R1", t0_s=0.0, dt_s=first.path.dt_s, cells=first.path.cells)
    after = nav4.plan_leg(start_xy_m=(m2.x_m + 0.25, m2.y_m - 0.5), goal_xy_m=(8.5, 4.0), t0_s=0.0, higher=[other])
    assert "clear of higher-priority path ends" not in after.note and "space-time" in after.note
    assert after.path.cells[-1] == nav4.grid.world_to_cell(8.5, 4.0)
