"""Occupancy grid maps, timed grid paths and static distance fields.

Requires: numpy, and either a floor layout as plain boxes ``(x_min_m, y_min_m, x_max_m, y_max_m)``
(``GridMap.from_boxes``), a character map (``GridMap.from_rows``) or a boolean array.
Provides: ``GridMap`` (occupancy, world <-> cell conversion, cached adjacency without corner
cutting), ``TimedPath`` (one cell per long-term step ΔT, JSON-friendly), ``DistanceFields``
(reverse BFS step distances per goal, the exact heuristic of the planners and the MAPF lower
bound) and ``boxes_from_obstacles`` (duck-typed adapter for scenario boxes).

Conventions: a cell is ``(ix, iy)``: column, row. ``occupied[iy, ix]`` is True for a blocked cell.
Cell ``(ix, iy)`` has its centre at ``origin + ((ix + 0.5) r, (iy + 0.5) r)`` with r the resolution.
Internally cells are numbered ``id = iy * width + ix``.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fabcore.errors import GoalBlocked

Cell = tuple[int, int]
Box = tuple[float, float, float, float]
Connectivity = Literal[4, 8]

_ORTHO: tuple[Cell, ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
_DIAG: tuple[Cell, ...] = ((1, 1), (-1, 1), (-1, -1), (1, -1))


class _HasExtent(Protocol):
    @property
    def x_min_m(self) -> float: ...
    @property
    def x_max_m(self) -> float: ...
    @property
    def y_min_m(self) -> float: ...
    @property
    def y_max_m(self) -> float: ...


def boxes_from_obstacles(obstacles: Iterable[_HasExtent]) -> list[Box]:
    """Plain ``(x_min_m, y_min_m, x_max_m, y_max_m)`` tuples from objects with those four attributes.

    Works with the scenario's walls, machines and stations without importing the scenario models.
    """
    return [(float(o.x_min_m), float(o.y_min_m), float(o.x_max_m), float(o.y_max_m)) for o in obstacles]


@dataclass(frozen=True, kw_only=True)
class InflationParams:
    """How a floor layout becomes a grid.

    A cell is blocked when its centre is closer than ``robot_radius_m + margin_m`` to a box
    (or to the floor's edge, if ``block_floor_edges``). Cells blocked only because of the margin
    may be cleared to connect a docking pose; cells closer than ``robot_radius_m`` never are.
    """

    resolution_m: float = 0.1
    robot_radius_m: float = 0.15
    margin_m: float = 0.05
    block_floor_edges: bool = True

    def __post_init__(self) -> None:
        if not self.resolution_m > 0.0:
            raise ValueError("resolution_m must be positive")
        if self.robot_radius_m < 0.0 or self.margin_m < 0.0:
            raise ValueError("robot_radius_m and margin_m must not be negative")


class GridMap:
    """A 2-D occupancy grid. Treat instances as immutable: adjacency is cached per connectivity."""

    def __init__(
        self,
        occupied: ArrayLike,
        *,
        resolution_m: float = 1.0,
        origin_m: tuple[float, float] = (0.0, 0.0),
        cleared_cells: Sequence[Cell] = (),
    ) -> None:
        occ = np.array(occupied, dtype=bool, copy=True)
        if occ.ndim != 2 or occ.shape[0] == 0 or occ.shape[1] == 0:
            raise ValueError(f"occupancy must be a non-empty 2-D array, got shape {occ.shape}")
        if not resolution_m > 0.0:
            raise ValueError("resolution_m must be positive")
        occ.setflags(write=False)
        self.occupied: NDArray[np.bool_] = occ
        self.height: int = int(occ.shape[0])
        self.width: int = int(occ.shape[1])
        self.n_cells: int = self.height * self.width
        self.resolution_m: float = float(resolution_m)
        self.origin_m: tuple[float, float] = (float(origin_m[0]), float(origin_m[1]))
        #: Cells that inflation blocked but ``from_boxes`` cleared to connect a docking pose.
        self.cleared_cells: tuple[Cell, ...] = tuple(cleared_cells)
        self._free_flat: list[bool] = (~occ).ravel().tolist()
        self._adjacency: dict[int, list[list[int]]] = {}
        self._components: dict[int, list[int]] = {}
        self._blocked_sum: NDArray[np.int64] | None = None

    # construction ------------------------------------------------------------------------
    @classmethod
    def from_rows(cls, rows: Sequence[str], *, blocked_chars: str = "@OTSW#", resolution_m: float = 1.0,
                  origin_m: tuple[float, float] = (0.0, 0.0)) -> GridMap:
        """A grid from equal-length strings; ``rows[iy][ix]`` is cell ``(ix, iy)``."""
        if not rows or any(len(r) != len(rows[0]) for r in rows):
            raise ValueError("rows must be non-empty and of equal length")
        occ = np.array([[ch in blocked_chars for ch in row] for row in rows], dtype=bool)
        return cls(occ, resolution_m=resolution_m, origin_m=origin_m)

    @classmethod
    def from_boxes(
        cls,
        boxes: Iterable[Box],
        *,
        floor_width_m: float,
        floor_height_m: float,
        params: InflationParams,
        docks: Sequence[tuple[float, float]] = (),
    ) -> GridMap:
        """A grid of the floor with every box inflated by the robot radius plus the margin.

        Each dock ``(x_m, y_m)`` is made reachable: its cell must be free and connected to the
        largest free region. If the margin blocks it, the shortest corridor through margin-only
        cells is cleared (listed in ``cleared_cells``). Raises ``GoalBlocked`` naming the dock
        when it is within ``robot_radius_m`` of an obstacle or cannot be connected.
        """
        res = params.resolution_m
        width = max(1, math.ceil(floor_width_m / res - 1e-9))
        height = max(1, math.ceil(floor_height_m / res - 1e-9))
        cx = (np.arange(width) + 0.5) * res
        cy = (np.arange(height) + 0.5) * res
        xx, yy = np.meshgrid(cx, cy)  # shape (height, width)
        r_soft = params.robot_radius_m + params.margin_m
        r_hard = params.robot_radius_m
        soft = np.zeros((height, width), dtype=bool)
        hard = np.zeros((height, width), dtype=bool)
        for x_min, y_min, x_max, y_max in boxes:
            dx = np.maximum(np.maximum(x_min - xx, xx - x_max), 0.0)
            dy = np.maximum(np.maximum(y_min - yy, yy - y_max), 0.0)
            d2 = dx * dx + dy * dy
            soft |= d2 < r_soft * r_soft
            hard |= d2 < r_hard * r_hard
        if params.block_floor_edges:
            edge = np.minimum(np.minimum(xx, floor_width_m - xx), np.minimum(yy, floor_height_m - yy))
            soft |= edge < r_soft
            hard |= edge < r_hard
        occ = soft.copy()
        cleared: list[Cell] = []
        if docks:
            grid = cls(occ, resolution_m=res)
            dock_cells = []
            for k, (x_m, y_m) in enumerate(docks):
                c = grid.world_to_cell(x_m, y_m)
                if not grid.in_bounds(c):
                    raise GoalBlocked(f"dock {k} at ({x_m:.3f}, {y_m:.3f}) m lies outside the floor")
                if hard[c[1], c[0]]:
                    raise GoalBlocked(
                        f"dock {k} at ({x_m:.3f}, {y_m:.3f}) m is closer than the robot radius "
                        f"{r_hard:.3f} m to an obstacle or the floor edge"
                    )
                dock_cells.append(c)
            cleared = _connect_docks(occ, hard, dock_cells, docks)
        return cls(occ, resolution_m=res, cleared_cells=cleared)

    # geometry ------------------------------------------------------------------------------
    def in_bounds(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.width and 0 <= cell[1] < self.height

    def is_free(self, cell: Cell) -> bool:
        """True if the cell is inside the grid and not blocked."""
        return self.in_bounds(cell) and not bool(self.occupied[cell[1], cell[0]])

    def is_free_xy_many(self, xs_m: NDArray[np.float64], ys_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``is_free(world_to_cell(x, y))`` of many points at once."""
        r = self.resolution_m
        cx = np.floor((np.asarray(xs_m, dtype=float) - self.origin_m[0]) / r).astype(np.int64)
        cy = np.floor((np.asarray(ys_m, dtype=float) - self.origin_m[1]) / r).astype(np.int64)
        inside = (cx >= 0) & (cx < self.width) & (cy >= 0) & (cy < self.height)
        out = np.zeros(cx.shape, dtype=bool)
        out[inside] = ~self.occupied[cy[inside], cx[inside]]
        return out

    def is_free_rect_xy(self, x0_m: float, x1_m: float, y0_m: float, y1_m: float) -> bool:
        """True if every cell that ``[x0, x1] x [y0, y1]`` touches is inside the grid and free: the same answer as
        ``is_free_xy_many`` of samples of the rectangle spaced less than a cell apart, ends included, in O(1)
        (a summed-area table of the blocked cells, built at the first call)."""
        r, (ox, oy) = self.resolution_m, self.origin_m
        cx0, cx1 = math.floor((x0_m - ox) / r), math.floor((x1_m - ox) / r)
        cy0, cy1 = math.floor((y0_m - oy) / r), math.floor((y1_m - oy) / r)
        if cx0 > cx1:
            cx0, cx1 = cx1, cx0
        if cy0 > cy1:
            cy0, cy1 = cy1, cy0
        if cx0 < 0 or cy0 < 0 or cx1 >= self.width or cy1 >= self.height:
            return False
        s = self._blocked_sum
        if s is None:
            s = np.zeros((self.height + 1, self.width + 1), dtype=np.int64)
            s[1:, 1:] = self.occupied.astype(np.int64).cumsum(axis=0).cumsum(axis=1)
            self._blocked_sum = s
        return int(s[cy1 + 1, cx1 + 1] - s[cy0, cx1 + 1] - s[cy1 + 1, cx0] + s[cy0, cx0]) == 0

    def cell_id(self, cell: Cell) -> int:
        return cell[1] * self.width + cell[0]

    def cell_of(self, cell_id: int) -> Cell:
        return (cell_id % self.width, cell_id // self.width)

    def cell_to_world(self, cell: Cell) -> tuple[float, float]:
        """Centre of a cell in metres."""
        r = self.resolution_m
        return (self.origin_m[0] + (cell[0] + 0.5) * r, self.origin_m[1] + (cell[1] + 0.5) * r)

    def world_to_cell(self, x_m: float, y_m: float) -> Cell:
        """The cell containing a point (may be out of bounds: check with ``in_bounds``)."""
        r = self.resolution_m
        return (math.floor((x_m - self.origin_m[0]) / r), math.floor((y_m - self.origin_m[1]) / r))

    def free_cells(self) -> list[Cell]:
        ys, xs = np.nonzero(~self.occupied)
        return [(int(x), int(y)) for x, y in zip(xs, ys, strict=True)]

    # graph -------------------------------------------------------------------------------
    def adjacency(self, connectivity: Connectivity) -> list[list[int]]:
        """Neighbour ids of each cell id (empty for blocked cells). 8-connected moves never cut
        a corner: a diagonal step needs both orthogonal cells free."""
        if connectivity not in (4, 8):
            raise ValueError("connectivity must be 4 or 8")
        cached = self._adjacency.get(connectivity)
        if cached is not None:
            return cached
        w, h, free = self.width, self.height, self._free_flat
        adj: list[list[int]] = [[] for _ in range(self.n_cells)]
        for iy in range(h):
            for ix in range(w):
                u = iy * w + ix
                if not free[u]:
                    continue
                nb = adj[u]
                for dx, dy in _ORTHO:
                    x, y = ix + dx, iy + dy
                    if 0 <= x < w and 0 <= y < h and free[y * w + x]:
                        nb.append(y * w + x)
                if connectivity == 8:
                    for dx, dy in _DIAG:
                        x, y = ix + dx, iy + dy
                        if (0 <= x < w and 0 <= y < h and free[y * w + x]
                                and free[iy * w + x] and free[y * w + ix]):
                            nb.append(y * w + x)
        self._adjacency[connectivity] = adj
        return adj

    def components(self, connectivity: Connectivity) -> list[int]:
        """Connected-component label per cell id (-1 for blocked cells)."""
        cached = self._components.get(connectivity)
        if cached is not None:
            return cached
        adj = self.adjacency(connectivity)
        label = [-1] * self.n_cells
        free = self._free_flat
        k = 0
        for s in range(self.n_cells):
            if not free[s] or label[s] >= 0:
                continue
            label[s] = k
            stack = [s]
            while stack:
                u = stack.pop()
                for v in adj[u]:
                    if label[v] < 0:
                        label[v] = k
                        stack.append(v)
            k += 1
        self._components[connectivity] = label
        return label

    def bfs_steps(self, source: Cell, connectivity: Connectivity) -> list[int]:
        """Steps from ``source`` to every cell id (-1 where unreachable or blocked)."""
        adj = self.adjacency(connectivity)
        dist = [-1] * self.n_cells
        s = self.cell_id(source)
        if not self.is_free(source):
            return dist
        dist[s] = 0
        frontier = [s]
        d = 0
        while frontier:
            d += 1
            nxt: list[int] = []
            push = nxt.append
            for u in frontier:
                for v in adj[u]:
                    if dist[v] < 0:
                        dist[v] = d
                        push(v)
            frontier = nxt
        return dist


class DistanceFields:
    """Reverse BFS step distances to goals on one grid, computed once per goal and cached.

    Requires a grid and a connectivity. Provides ``to(goal) -> list[int]`` indexed by cell id,
    -1 where the goal cannot be reached. The steps are exact for unit-time moves, hence the
    heuristic of space-time planning and, with 4-connectivity, the MAPF sum-of-costs lower bound.
    """

    def __init__(self, grid: GridMap, connectivity: Connectivity) -> None:
        self.grid = grid
        self.connectivity: Connectivity = connectivity
        self._cache: dict[int, list[int]] = {}

    def to(self, goal: Cell) -> list[int]:
        gid = self.grid.cell_id(goal)
        d = self._cache.get(gid)
        if d is None:
            d = self.grid.bfs_steps(goal, self.connectivity)
            self._cache[gid] = d
        return d

    def steps(self, start: Cell, goal: Cell) -> int:
        """Shortest number of steps, -1 if unreachable."""
        if not self.grid.is_free(start):
            return -1
        return self.to(goal)[self.grid.cell_id(start)]


@dataclass(frozen=True)
class TimedPath:
    """A grid path with one cell per long-term step: ``cells[k]`` is occupied at time ``k * dt_s``.

    After its last cell the robot is parked there. Serialisable with ``to_json`` / ``from_json``.
    """

    cells: tuple[Cell, ...]
    dt_s: float = 1.0
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if not self.cells:
            raise ValueError("a timed path needs at least one cell")
        object.__setattr__(self, "cells", tuple((int(c[0]), int(c[1])) for c in self.cells))

    @property
    def start(self) -> Cell:
        return self.cells[0]

    @property
    def goal(self) -> Cell:
        return self.cells[-1]

    @property
    def cost_steps(self) -> int:
        """Steps until the goal is reached for good (waits included, the parked tail excluded)."""
        k = len(self.cells) - 1
        while k > 0 and self.cells[k - 1] == self.cells[-1]:
            k -= 1
        return k

    @property
    def duration_s(self) -> float:
        return (len(self.cells) - 1) * self.dt_s

    def at(self, k: int) -> Cell:
        """Cell at step k (the start before 0, the goal after the end)."""
        if k <= 0:
            return self.cells[0]
        return self.cells[k] if k < len(self.cells) else self.cells[-1]

    def length_cells(self) -> float:
        """Geometric length in cells (diagonal steps count √2)."""
        total = 0.0
        for (x0, y0), (x1, y1) in itertools.pairwise(self.cells):
            total += math.hypot(x1 - x0, y1 - y0)
        return total

    def waypoints(self, grid: GridMap, *, t0_s: float = 0.0) -> list[tuple[float, float, float]]:
        """World waypoints ``(x_m, y_m, t_s)``: r_i(k) at t0 + k ΔT, the trajectory optimiser's input."""
        out = []
        for k, c in enumerate(self.cells):
            x, y = grid.cell_to_world(c)
            out.append((x, y, t0_s + k * self.dt_s))
        return out

    def to_json(self) -> dict[str, Any]:
        return {"cells": [[x, y] for x, y in self.cells], "dt_s": self.dt_s}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TimedPath:
        return cls(tuple((int(c[0]), int(c[1])) for c in data["cells"]), float(data["dt_s"]))


def _connect_docks(occ: NDArray[np.bool_], hard: NDArray[np.bool_], docks: list[Cell],
                   docks_m: Sequence[tuple[float, float]]) -> list[Cell]:
    """Clear margin-only cells so that every dock joins the largest free region (0-1 BFS).

    Mutates ``occ``; returns the cleared cells.
    """
    h, w = occ.shape
    cleared: list[Cell] = []
    for k, dock in enumerate(docks):
        grid = GridMap(occ)
        labels = grid.components(4)
        counts: dict[int, int] = {}
        for lab in labels:
            if lab >= 0:
                counts[lab] = counts.get(lab, 0) + 1
        main = max(counts, key=lambda lab: counts[lab]) if counts else -1
        did = grid.cell_id(dock)
        if main >= 0 and labels[did] == main:
            continue
        # 0-1 BFS from the dock: entering a blocked-but-soft cell costs 1, a free cell 0.
        inf = 1 << 30
        cost = [inf] * (h * w)
        parent = [-1] * (h * w)
        cost[did] = 1 if occ[dock[1], dock[0]] else 0
        dq: deque[int] = deque([did])
        target = -1
        while dq:
            u = dq.popleft()
            if labels[u] == main:
                target = u
                break
            ux, uy = u % w, u // w
            for dx, dy in _ORTHO:
                x, y = ux + dx, uy + dy
                if not (0 <= x < w and 0 <= y < h) or hard[y, x]:
                    continue
                v = y * w + x
                step = 1 if occ[y, x] else 0
                if cost[u] + step < cost[v]:
                    cost[v] = cost[u] + step
                    parent[v] = u
                    if step:
                        dq.append(v)
                    else:
                        dq.appendleft(v)
        if target < 0:
            x_m, y_m = docks_m[k]
            raise GoalBlocked(
                f"dock {k} at ({x_m:.3f}, {y_m:.3f}) m cannot be connected to the free floor "
                "without passing closer than the robot radius to an obstacle"
            )
        v = target
        while v >= 0:
            x, y = v % w, v // w
            if occ[y, x]:
                occ[y, x] = False
                cleared.append((x, y))
            v = parent[v]
    return cleared
