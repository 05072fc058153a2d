"""The robot's planning pipeline for one leg: grid path → long-term trajectory → NMPC path.

Requires: the scenario (layout, limits, δ) and, per leg, the other robots' published paths and
trajectories (already decoded: plain arrays). Provides ``Navigator``:

- the inflated grid map of the floor (docks and robot start poses kept reachable);
- ``plan_leg``: space-time prioritized planning against the higher-priority robots' timed paths
  (aligned in time) with robots that stand still (idle, dead) as obstacles, then the long-term
  optimisation (paper Eq. 1-4) against their trajectories, inside free-space corridors; if the
  optimiser fails the grid path is used (and said so in the result);
- ``grid_distance_m``: shortest-path length on the grid (the robot's bids use it).

No zenoh and no asyncio here: the robot agent calls it off the event loop.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from agents.robot.navigation.astar import AStarParams, GridPlanner
from agents.robot.navigation.grid import Cell, GridMap, InflationParams, TimedPath, boxes_from_obstacles
from agents.robot.navigation.mapf import SpaceTimeParams, SpaceTimePlanner
from agents.robot.navigation.trajopt import TrajectoryOptimizer, TrajOptParams, corridor_boxes
from fabcore.errors import ControlError, GoalBlocked, NoPathFound, PlanningError, StartBlocked
from fabcore.scenario import Machine, Scenario, Station


@dataclass(frozen=True, kw_only=True)
class OtherPath:
    """A higher-priority robot's timed path: cells from ``t0_s`` at step ``dt_s``, and its trajectory."""

    robot_id: str
    t0_s: float
    dt_s: float
    cells: tuple[Cell, ...]
    trajectory_xy_m: np.ndarray | None = None
    trajectory_t0_s: float | None = None


@dataclass(frozen=True, kw_only=True)
class LegPlan:
    path: TimedPath
    t0_s: float
    waypoints_xy_m: np.ndarray  # what the NMPC follows (trajectory, or the grid path)
    trajectory_xy_m: np.ndarray | None
    trajectory_v_mps: np.ndarray | None
    note: str
    plan_s: float
    trajopt_s: float


class Navigator:
    def __init__(self, scenario: Scenario, robot_id: str) -> None:
        self.scenario = scenario
        self.robot_id = robot_id
        pl = scenario.planning
        places: list[Machine | Station] = [*scenario.machines, *scenario.stations]
        docks = [(d.dock.x_m, d.dock.y_m) for d in places]
        docks += [(r.start.x_m, r.start.y_m) for r in scenario.robots]
        self.grid = GridMap.from_boxes(
            boxes_from_obstacles(scenario.obstacles()),
            floor_width_m=scenario.floor.width_m, floor_height_m=scenario.floor.height_m,
            params=InflationParams(resolution_m=pl.grid_resolution_m,
                                   robot_radius_m=scenario.robot_body.chassis_radius_m,
                                   margin_m=pl.inflation_margin_m),
            docks=docks,
        )
        self.dt_s = pl.dt_long_s
        self.st_params = SpaceTimeParams(connectivity=4, dt_s=self.dt_s, horizon_steps=pl.horizon_steps,
                                         clearance_m=scenario.delta_m)
        self.astar = GridPlanner(self.grid, params=AStarParams(connectivity=8, dt_s=self.dt_s))
        self.trajopt = TrajectoryOptimizer(params=TrajOptParams.from_scenario(scenario, robot_id))

    # --- helpers --------------------------------------------------------------------
    def cell_of(self, x_m: float, y_m: float, grid: GridMap | None = None) -> Cell:
        """The free cell nearest to a point (a robot pushed off its path may stand in an inflated cell)."""
        g = grid or self.grid
        c = g.world_to_cell(x_m, y_m)
        if g.is_free(c):
            return c
        best: tuple[float, Cell] | None = None
        for r in range(1, 6):
            for dx in range(-r, r + 1):
                for dy in range(-r, r + 1):
                    cc = (c[0] + dx, c[1] + dy)
                    if g.is_free(cc):
                        cx, cy = g.cell_to_world(cc)
                        d = math.hypot(cx - x_m, cy - y_m)
                        if best is None or d < best[0]:
                            best = (d, cc)
            if best is not None:
                return best[1]
        return c

    def is_free_xy(self, x_m: float, y_m: float) -> bool:
        return self.grid.is_free(self.grid.world_to_cell(x_m, y_m))

    def grid_distance_m(self, a_xy_m: tuple[float, float], b_xy_m: tuple[float, float]) -> float:
        """Length of the 8-connected shortest path (Euclidean if none: bids stay finite)."""
        try:
            p = self.astar.plan(self.cell_of(*a_xy_m), self.cell_of(*b_xy_m))
        except PlanningError:
            return math.hypot(b_xy_m[0] - a_xy_m[0], b_xy_m[1] - a_xy_m[1])
        pts = np.array([self.grid.cell_to_world(c) for c in p.cells])
        if len(pts) < 2:
            return math.hypot(b_xy_m[0] - a_xy_m[0], b_xy_m[1] - a_xy_m[1])
        return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))

    def _grid_with(self, blocked_xy_m: Sequence[tuple[float, float]], keep: Sequence[Cell]) -> GridMap:
        if not blocked_xy_m:
            return self.grid
        occ = self.grid.occupied.copy()
        reach = math.ceil(self.scenario.delta_m / self.grid.resolution_m)
        keep_set = set(keep)
        for x, y in blocked_xy_m:
            cx, cy = self.grid.world_to_cell(x, y)
            for dx in range(-reach, reach + 1):
                for dy in range(-reach, reach + 1):
                    c = (cx + dx, cy + dy)
                    if c in keep_set or not self.grid.in_bounds(c):
                        continue
                    wx, wy = self.grid.cell_to_world(c)
                    if math.hypot(wx - x, wy - y) < self.scenario.delta_m:
                        occ[c[1], c[0]] = True
        return GridMap(occ, resolution_m=self.grid.resolution_m, origin_m=self.grid.origin_m)

    def _space_time_path(self, grid: GridMap, paths: list[TimedPath], offsets: list[int], start: Cell,
                         goal: Cell) -> tuple[TimedPath, str] | None:
        """Space-time path with δ clearance; else against the bare cells (standing within δ of a
        higher-priority path already, the δ plan cannot leave its start); None if neither exists."""
        for clearance in (self.st_params.clearance_m, 0.0):
            planner = SpaceTimePlanner(grid, params=replace(self.st_params, clearance_m=clearance))
            try:
                res = planner.reservations(paths, start_steps=offsets)
                return planner.plan_against(res, start, goal), f"space-time, clearance {clearance:.2f} m"
            except (NoPathFound, StartBlocked):  # StartBlocked: my start is reserved at step 0
                continue
        return None

    def _grid_path(self, grid: GridMap, paths: list[TimedPath], offsets: list[int], start: Cell,
                   goal: Cell) -> tuple[TimedPath, str]:
        """``_space_time_path``; else — a higher-priority robot planned through where this one stands, or
        parks on its way for good — the static shortest path, and the NMPC keeps δ from the moving robots."""
        found = self._space_time_path(grid, paths, offsets, start, goal)
        if found is not None:
            return found
        static = GridPlanner(grid, params=AStarParams(connectivity=4, dt_s=self.dt_s))
        return static.plan(start, goal), "static shortest path"

    # --- one leg --------------------------------------------------------------------
    def plan_leg(
        self,
        *,
        start_xy_m: tuple[float, float],
        goal_xy_m: tuple[float, float],
        t0_s: float,
        higher: Sequence[OtherPath] = (),
        static_robots_xy_m: Sequence[tuple[float, float]] = (),
    ) -> LegPlan:
        import time

        t_a = time.perf_counter()
        goal_cell = self.grid.world_to_cell(*goal_xy_m)
        start_cell = self.cell_of(*start_xy_m)
        grid = self._grid_with(static_robots_xy_m, keep=[start_cell])
        if not grid.is_free(goal_cell):
            raise GoalBlocked(f"goal {goal_xy_m} is occupied by a robot standing there")
        for o in higher:
            # A dock is a mutex: a higher-priority robot whose path ends there holds it until it leaves.
            ex, ey = grid.cell_to_world(o.cells[-1])
            gx, gy = grid.cell_to_world(goal_cell)
            if math.hypot(ex - gx, ey - gy) < self.scenario.delta_m:
                raise GoalBlocked(f"goal {goal_xy_m} is reserved by higher-priority robot {o.robot_id}",
                                  blocker=o.robot_id)
        paths = [TimedPath(cells=o.cells, dt_s=o.dt_s) for o in higher]
        offsets = [round((o.t0_s - t0_s) / self.dt_s) for o in higher]
        found = None
        ends = [grid.cell_to_world(o.cells[-1]) for o in higher if o.cells]
        if ends:
            # Where a higher-priority robot's path ends (a dock it claimed, its parking spot) is no thoroughfare
            # from now on, not only from its planned arrival: timed paths drift from the motion, and a robot
            # passing a dock met the one heading there head-on in the lane in front of the machines, squeezed
            # into a machine (cell.toml, real processes). Only if that leaves no path, the plain plan.
            clear = self._grid_with([*static_robots_xy_m, *ends], keep=[start_cell])
            if clear.is_free(goal_cell):
                found = self._space_time_path(clear, paths, offsets, start_cell, goal_cell)
                if found is not None:
                    found = (found[0], f"{found[1]}, clear of higher-priority path ends")
        path, how = found if found is not None else self._grid_path(grid, paths, offsets, start_cell, goal_cell)
        t_b = time.perf_counter()
        pts = np.array([grid.cell_to_world(c) for c in path.cells], dtype=float)
        pts[0] = start_xy_m
        pts[-1] = goal_xy_m
        steps = len(path.cells) - 1
        note = f"trajectory optimised ({how})"
        traj_xy: np.ndarray | None = None
        traj_v: np.ndarray | None = None
        follow = pts
        if steps >= 1:
            others = []
            for o in higher:
                if o.trajectory_xy_m is None or o.trajectory_t0_s is None:
                    continue
                shift = round((t0_s - o.trajectory_t0_s) / self.dt_s)
                tr = np.asarray(o.trajectory_xy_m, float)
                others.append(tr[min(max(shift, 0), len(tr) - 1):] if shift >= 0 else
                              np.vstack([np.repeat(tr[:1], -shift, axis=0), tr]))
            try:
                boxes = corridor_boxes(pts, self.is_free_xy, max_half_width_m=0.6,
                                       resolution_m=self.grid.resolution_m / 2, free_rect=self.grid.is_free_rect_xy)
                traj = self.trajopt.optimise(start_xy_m=start_xy_m, goal_xy_m=goal_xy_m, path_xy_m=pts,
                                             steps=steps, higher=others, boxes=boxes,
                                             slots=len(others))
                traj_xy, traj_v = traj.waypoints_xy_m, traj.velocities_mps
                follow = traj_xy
            except ControlError as err:
                note = f"trajectory optimisation failed ({err}); following the grid path"
        t_c = time.perf_counter()
        if np.linalg.norm(follow[-1] - np.asarray(goal_xy_m)) > 1e-3:
            follow = np.vstack([follow, np.asarray(goal_xy_m, dtype=float)])  # the NMPC's path ends at the dock
        follow = _dedupe(follow)
        return LegPlan(path=path, t0_s=t0_s, waypoints_xy_m=follow, trajectory_xy_m=traj_xy,
                       trajectory_v_mps=traj_v, note=note, plan_s=t_b - t_a, trajopt_s=t_c - t_b)


def _dedupe(pts: np.ndarray, eps_m: float = 1e-3) -> np.ndarray:
    out = [pts[0]]
    for p in pts[1:]:
        if np.linalg.norm(p - out[-1]) > eps_m:
            out.append(p)
    if len(out) == 1:
        out.append(pts[-1] + np.array([1e-3, 0.0]))
    return np.asarray(out)
