"""A*: optimal against BFS / Dijkstra on random grids, valid moves, timestamps, typed errors."""

from __future__ import annotations

import heapq
import itertools
import math
import random

import numpy as np
import pytest

from agents.robot.navigation.astar import AStarParams, GridPlanner
from agents.robot.navigation.grid import Cell, DistanceFields, GridMap
from fabcore.errors import GoalBlocked, NoPathFound, StartBlocked


def random_grid(seed: int, size: int = 14, density: float = 0.25) -> GridMap:
    rng = np.random.default_rng(seed)
    return GridMap(rng.random((size, size)) < density)


def dijkstra_octile(g: GridMap, start: Cell, goal: Cell) -> float:
    adj = g.adjacency(8)
    dist = {g.cell_id(start): 0.0}
    heap = [(0.0, g.cell_id(start))]
    while heap:
        d, u = heapq.heappop(heap)
        if u == g.cell_id(goal):
            return d
        if d > dist[u]:
            continue
        ux, uy = g.cell_of(u)
        for v in adj[u]:
            vx, vy = g.cell_of(v)
            nd = d + math.hypot(vx - ux, vy - uy)
            if nd < dist.get(v, math.inf) - 1e-12:
                dist[v] = nd
                heapq.heappush(heap, (nd, v))
    return math.inf


def check_moves(g: GridMap, cells: tuple[Cell, ...], connectivity: int) -> None:
    for (x0, y0), (x1, y1) in itertools.pairwise(cells):
        assert g.is_free((x1, y1))
        dx, dy = abs(x1 - x0), abs(y1 - y0)
        assert max(dx, dy) == 1 and (connectivity == 8 or dx + dy == 1)
        if dx and dy:  # no corner cutting
            assert g.is_free((x1, y0)) and g.is_free((x0, y1))


@pytest.mark.parametrize("seed", range(8))
def test_optimal_against_bfs_and_dijkstra(seed: int) -> None:
    g = random_grid(seed)
    rng = random.Random(seed)
    free = g.free_cells()
    p4 = GridPlanner(g, params=AStarParams(connectivity=4, dt_s=0.5))
    p8 = GridPlanner(g, params=AStarParams(connectivity=8, dt_s=0.5))
    checked = 0
    for _ in range(25):
        s, t = rng.sample(free, 2)
        bfs = g.bfs_steps(t, 4)[g.cell_id(s)]
        if bfs < 0:
            with pytest.raises(NoPathFound):
                p4.plan(s, t)
            continue
        path = p4.plan(s, t)
        assert path.cells[0] == s and path.cells[-1] == t
        assert len(path.cells) - 1 == bfs
        check_moves(g, path.cells, 4)
        path8 = p8.plan(s, t)
        assert path8.length_cells() == pytest.approx(dijkstra_octile(g, s, t))
        check_moves(g, path8.cells, 8)
        checked += 1
    assert checked > 5


def test_exact_heuristic_keeps_optimality() -> None:
    g = random_grid(3, size=20)
    d = DistanceFields(g, 4)
    pl = GridPlanner(g, params=AStarParams(connectivity=4))
    rng = random.Random(1)
    for _ in range(20):
        s, t = rng.sample(g.free_cells(), 2)
        if d.steps(s, t) < 0:
            continue
        assert len(pl.plan(s, t, steps_to_goal=d.to(t)).cells) - 1 == d.steps(s, t)


def test_waypoints_are_time_stamped_at_dt() -> None:
    g = GridMap(np.zeros((5, 5), dtype=bool), resolution_m=0.1)
    path = GridPlanner(g, params=AStarParams(connectivity=8, dt_s=0.5)).plan_world((0.05, 0.05), (0.45, 0.25))
    wp = path.waypoints(g)
    assert [t for _, _, t in wp] == pytest.approx([0.5 * k for k in range(len(wp))])
    assert wp[0][:2] == pytest.approx((0.05, 0.05)) and wp[-1][:2] == pytest.approx((0.45, 0.25))
    assert len(wp) == 5  # 2 diagonal + 2 straight steps


def test_blocked_cells_are_avoided() -> None:
    g = GridMap(np.zeros((3, 5), dtype=bool))
    pl = GridPlanner(g, params=AStarParams(connectivity=4))
    path = pl.plan((0, 1), (4, 1), blocked={(2, 1)})
    assert (2, 1) not in path.cells and len(path.cells) == 7


def test_typed_errors() -> None:
    g = GridMap.from_rows(["..@..", "..@..", "..@.."])
    pl = GridPlanner(g, params=AStarParams(connectivity=8))
    with pytest.raises(StartBlocked):
        pl.plan((2, 0), (0, 0))
    with pytest.raises(StartBlocked):
        pl.plan((9, 0), (0, 0))
    with pytest.raises(GoalBlocked):
        pl.plan((0, 0), (2, 1))
    with pytest.raises(GoalBlocked):
        pl.plan((0, 0), (1, 1), blocked={(1, 1)})
    with pytest.raises(NoPathFound):
        pl.plan((0, 0), (4, 2))
