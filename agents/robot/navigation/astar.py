"""Single-robot A* on a grid map.

Requires: a ``GridMap``; tuning in ``AStarParams``.
Provides: ``GridPlanner.plan(start, goal)`` -> ``TimedPath`` (one cell per long-term step ΔT,
the trajectory optimiser's input), shortest in geometric length: orthogonal steps cost 1,
diagonal steps √2 (8-connected, never cutting a corner). Heuristic: Manhattan (4-connected) or
octile (8-connected), optionally tightened by an exact step-distance field. Raises
``StartBlocked``, ``GoalBlocked`` or ``NoPathFound``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Collection
from dataclasses import dataclass

from agents.robot.navigation.grid import Cell, Connectivity, GridMap, TimedPath
from fabcore.errors import GoalBlocked, NoPathFound, StartBlocked

_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True, kw_only=True)
class AStarParams:
    connectivity: Connectivity = 8
    dt_s: float = 0.5

    def __post_init__(self) -> None:
        if self.connectivity not in (4, 8):
            raise ValueError("connectivity must be 4 or 8")
        if not self.dt_s > 0.0:
            raise ValueError("dt_s must be positive")


class GridPlanner:
    """A* for one robot on a static grid (plus optional extra blocked cells)."""

    def __init__(self, grid: GridMap, *, params: AStarParams) -> None:
        self.grid = grid
        self.params = params
        self.expansions = 0  # of the last call, for diagnostics

    def plan_world(self, start_xy_m: tuple[float, float], goal_xy_m: tuple[float, float], *,
                   blocked: Collection[Cell] = ()) -> TimedPath:
        """``plan`` with start and goal in metres (snapped to their cells)."""
        g = self.grid
        return self.plan(g.world_to_cell(*start_xy_m), g.world_to_cell(*goal_xy_m), blocked=blocked)

    def plan(self, start: Cell, goal: Cell, *, blocked: Collection[Cell] = (),
             steps_to_goal: list[int] | None = None) -> TimedPath:
        """Shortest path from ``start`` to ``goal`` avoiding obstacles and ``blocked`` cells.

        ``blocked`` never applies to the start cell. ``steps_to_goal`` (by cell id, -1 unreachable,
        e.g. ``DistanceFields.to(goal)``) sharpens the heuristic and proves unreachability at once.
        """
        grid = self.grid
        if not grid.is_free(start):
            raise StartBlocked(f"start cell {start} is an obstacle or outside the grid")
        if not grid.is_free(goal):
            raise GoalBlocked(f"goal cell {goal} is an obstacle or outside the grid")
        if goal in blocked and goal != start:
            raise GoalBlocked(f"goal cell {goal} is blocked for this robot")
        w = grid.width
        s, gid = grid.cell_id(start), grid.cell_id(goal)
        if steps_to_goal is not None and steps_to_goal[s] < 0:
            raise NoPathFound(f"goal {goal} is not connected to start {start}")
        eight = self.params.connectivity == 8
        gx, gy = goal
        blocked_ids = {grid.cell_id(c) for c in blocked if grid.in_bounds(c)}
        blocked_ids.discard(s)
        adj = grid.adjacency(self.params.connectivity)

        def h(v: int) -> float:
            dx, dy = abs(v % w - gx), abs(v // w - gy)
            if eight:
                est = max(dx, dy) + (_SQRT2 - 1.0) * min(dx, dy)
            else:
                est = float(dx + dy)
            if steps_to_goal is not None:
                est = max(est, float(steps_to_goal[v]))
            return est

        inf = math.inf
        gbest: dict[int, float] = {s: 0.0}
        parent: dict[int, int] = {s: -1}
        closed: set[int] = set()
        heap: list[tuple[float, float, int]] = [(h(s), 0.0, s)]
        expansions = 0
        while heap:
            _, neg_g, u = heapq.heappop(heap)
            if u in closed:
                continue
            closed.add(u)
            expansions += 1
            if u == gid:
                break
            gu = -neg_g
            ux, uy = u % w, u // w
            for v in adj[u]:
                if v in closed or v in blocked_ids:
                    continue
                diag = (v % w != ux) and (v // w != uy)
                gv = gu + (_SQRT2 if diag else 1.0)
                if gv < gbest.get(v, inf) - 1e-12:
                    gbest[v] = gv
                    parent[v] = u
                    heapq.heappush(heap, (gv + h(v), -gv, v))
        self.expansions = expansions
        if gid not in closed:
            raise NoPathFound(f"no path from {start} to {goal}")
        ids = [gid]
        while parent[ids[-1]] >= 0:
            ids.append(parent[ids[-1]])
        ids.reverse()
        return TimedPath(tuple(grid.cell_of(i) for i in ids), self.params.dt_s)
