"""Multi-robot grid path planning: the paper's blackboard replanning and space-time prioritized planning.

Requires: a ``GridMap``, start and goal cells, and the paths of higher-priority robots (decentralized
use: read them from the blackboard) or all robots' starts and goals (centralized drivers).

Provides:

- ``SpaceTimePlanner.plan_against(higher, start, goal)``: one robot's shortest path in space-time
  against a reservation table of all higher-priority paths (``reservations()``): no vertex, swap or
  diagonal-cross conflict, no cell within ``clearance_m`` of another robot, waiting allowed, robots
  parked at their goals. Raises ``StartBlocked``, ``GoalBlocked`` or ``NoPathFound``; it proves "no
  path" fast: static reachability first, goals taken by parked robots, goals sealed off by parked
  robots; ``max_expansions`` bounds the search. Two searches with the same semantics and the same
  (optimal) arrival times, chosen by ``SpaceTimeParams.search``:
  ``"sipp"`` (default): safe-interval path planning (``sipp.py``), one state per cell and safe
  interval, exact distance-field heuristic from a batched numpy BFS;
  ``"time_expanded"`` (the former planner, the benchmark's baseline): ``TimeExpandedPlanner``, A*
  over (cell, step) against ``Reservations``; once every higher-priority robot is parked the
  remaining search is static (time is collapsed), so its search space is finite too.
- ``plan_all``: the centralized driver looping over robots by priority, with seeded restarts that
  move a failed robot to the front.
- ``plan_paper``: the paper's method. Every robot plans its individual optimal path (A*); groups of
  robots that meet (same cell at the same step, a swap, or closer than delta) are found; the robot
  that started first (ties random, seeded) keeps its path, the others replan with the meeting
  cell blocked for them; repeated until no meeting can be removed this way. What is left is
  reported (``MapfResult.conflicts``) for the motion layers.
"""

from __future__ import annotations

import heapq
import math
import random
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from agents.robot.navigation.astar import AStarParams, GridPlanner
from agents.robot.navigation.distfield import BatchDistanceFields
from agents.robot.navigation.grid import Cell, Connectivity, DistanceFields, GridMap, TimedPath
from agents.robot.navigation.sipp import Reservation, SafeIntervalTable, SippPlanner, sealed_off
from agents.robot.navigation.validate import Conflict, find_conflicts
from fabcore.errors import GoalBlocked, NoPathFound, PlanningError, StartBlocked

_NEVER = 1 << 60


@dataclass(frozen=True, kw_only=True)
class SpaceTimeParams:
    """Tuning of the space-time search.

    ``search``: ``"sipp"`` (safe intervals, the default) or ``"time_expanded"`` (A* over (cell,
    step), the former planner). ``max_expansions`` bounds one search (then ``NoPathFound``); a
    search still running after ``proof_after_expansions`` first checks whether parked robots seal
    the goal off for good.
    ``clearance_m``: cells whose centre is closer than this to a higher-priority robot's cell are
    reserved with it (0: the cell only; use the safe distance δ for real robots).
    ``weight`` w >= 1 (sipp only): bounded-suboptimal SIPP, ordered by arrival + w x distance with
    re-expansion, so a robot's arrival is at most w times its earliest (1, the default: the earliest).
    """

    connectivity: Connectivity = 4
    dt_s: float = 0.5
    horizon_steps: int = 2000
    max_expansions: int = 40_000
    proof_after_expansions: int = 2_000
    clearance_m: float = 0.0
    search: Literal["sipp", "time_expanded"] = "sipp"
    weight: float = 1.0

    def __post_init__(self) -> None:
        if not self.weight >= 1.0:
            raise ValueError("weight must be at least 1")
        if self.weight != 1.0 and self.search != "sipp":
            raise ValueError("a weight other than 1 needs the sipp search")
        if self.search not in ("sipp", "time_expanded"):
            raise ValueError("search must be 'sipp' or 'time_expanded'")
        if self.connectivity not in (4, 8):
            raise ValueError("connectivity must be 4 or 8")
        if not self.dt_s > 0.0 or self.horizon_steps < 1 or self.max_expansions < 1:
            raise ValueError("dt_s, horizon_steps and max_expansions must be positive")
        if self.clearance_m < 0.0:
            raise ValueError("clearance_m must not be negative")


def _disk_offsets(radius_cells: float) -> list[tuple[int, int]]:
    """Offsets of cells whose centre is closer than ``radius_cells`` (always includes (0, 0))."""
    r = math.ceil(radius_cells)
    out = [(0, 0)]
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if (dx or dy) and dx * dx + dy * dy < radius_cells * radius_cells:
                out.append((dx, dy))
    return out


class Reservations:
    """Space-time reservation table of higher-priority paths on one grid.

    Keys are integers: a vertex ``t * n + cell``, a forbidden move ``(t * n + from) * n + to``
    (from step t to t+1), with n the number of cells. A path's robot is parked at its goal from
    its arrival on: ``park_from[cell]`` is the first step from which the cell is taken for good.
    """

    def __init__(self, grid: GridMap, *, clearance_m: float = 0.0) -> None:
        self.grid = grid
        self.n = grid.n_cells
        self.offsets = _disk_offsets(clearance_m / grid.resolution_m)
        self.vertex: set[int] = set()
        self.moves: set[int] = set()
        self.park_from: list[int] = [_NEVER] * self.n
        self.last_visit: dict[int, int] = {}
        #: From this step on only parked robots remain: the reservations no longer change.
        self.t_static = 0
        self.n_paths = 0

    def _footprint(self, cell: Cell) -> list[int]:
        w, h = self.grid.width, self.grid.height
        x, y = cell
        return [(y + dy) * w + (x + dx) for dx, dy in self.offsets
                if 0 <= x + dx < w and 0 <= y + dy < h]

    def add(self, path: TimedPath | Sequence[Cell], *, start_step: int = 0) -> None:
        """Reserve a path whose first cell is occupied at planner step ``start_step``.

        A negative ``start_step`` means the path started earlier (its past is dropped); before a
        positive one the robot waits at its first cell.
        """
        cells = list(path.cells if isinstance(path, TimedPath) else path)
        if not cells:
            raise ValueError("empty path")
        if start_step > 0:
            cells = [cells[0]] * start_step + cells
        elif start_step < 0:
            cells = cells[-start_step:] or [cells[-1]]
        arrive = len(cells) - 1
        while arrive > 0 and cells[arrive - 1] == cells[-1]:
            arrive -= 1
        n, w = self.n, self.grid.width
        vertex, moves, last = self.vertex, self.moves, self.last_visit
        for t in range(arrive):
            for c in self._footprint(cells[t]):
                vertex.add(t * n + c)
                if last.get(c, -1) < t:
                    last[c] = t
        for t in range(arrive):
            (x0, y0), (x1, y1) = cells[t], cells[t + 1]
            a, b = y0 * w + x0, y1 * w + x1
            if a == b:
                continue
            moves.add((t * n + b) * n + a)  # swap
            if x0 != x1 and y0 != y1:  # the crossing diagonal
                c, d = y0 * w + x1, y1 * w + x0
                moves.add((t * n + c) * n + d)
                moves.add((t * n + d) * n + c)
        for c in self._footprint(cells[-1]):
            if arrive < self.park_from[c]:
                self.park_from[c] = arrive
        self.t_static = max(self.t_static, arrive)
        self.n_paths += 1


class TimeExpandedPlanner:
    """Space-time A* over (cell, step) (unit-time steps, waiting allowed) against ``Reservations``."""

    def __init__(self, grid: GridMap, *, params: SpaceTimeParams,
                 distances: DistanceFields | None = None) -> None:
        if distances is not None and (distances.grid is not grid
                                      or distances.connectivity != params.connectivity):
            raise ValueError("distances must belong to the same grid and connectivity")
        self.grid = grid
        self.params = params
        self.distances = distances or DistanceFields(grid, params.connectivity)
        adj = grid.adjacency(params.connectivity)
        self._succ: list[list[int]] = [[*nb, u] for u, nb in enumerate(adj)]  # moves, then wait
        self.expansions = 0  # of the last call, for diagnostics

    def reservations(self, paths: Sequence[TimedPath | Sequence[Cell]] = (),
                     start_steps: Sequence[int] | None = None) -> Reservations:
        """A reservation table (with this planner's clearance) holding ``paths``."""
        res = Reservations(self.grid, clearance_m=self.params.clearance_m)
        for k, p in enumerate(paths):
            res.add(p, start_step=0 if start_steps is None else start_steps[k])
        return res

    def plan_against(self, higher: Reservations | Sequence[TimedPath], start: Cell, goal: Cell) -> TimedPath:
        """Earliest-arrival path from ``start`` (at step 0) to ``goal``, conflict-free against ``higher``.

        The robot parks at the goal: the goal is only entered for good once no higher-priority
        robot passes it any more.
        """
        res = higher if isinstance(higher, Reservations) else self.reservations(higher)
        grid, p = self.grid, self.params
        if not grid.is_free(start):
            raise StartBlocked(f"start cell {start} is an obstacle or outside the grid")
        if not grid.is_free(goal):
            raise GoalBlocked(f"goal cell {goal} is an obstacle or outside the grid")
        n = grid.n_cells
        s, g = grid.cell_id(start), grid.cell_id(goal)
        park = res.park_from
        vertex, moves = res.vertex, res.moves
        if s in vertex or park[s] <= 0:
            raise StartBlocked(f"start cell {start} is taken by a higher-priority robot at step 0")
        dist = self.distances.to(goal)
        if dist[s] < 0:
            raise NoPathFound(f"goal {goal} is not reachable from {start} at all")
        if park[g] < _NEVER:
            raise NoPathFound(f"goal {goal} is taken for good by a higher-priority robot from step {park[g]}")
        earliest = res.last_visit.get(g, -1) + 1
        horizon = p.horizon_steps
        if max(dist[s], earliest) > horizon:
            raise NoPathFound(f"goal {goal} cannot be reached within the horizon of {horizon} steps")
        t_static = res.t_static
        succ = self._succ
        max_exp = p.max_expansions
        proof_at = p.proof_after_expansions
        h0 = max(dist[s], earliest)
        heap: list[tuple[int, int, int, int]] = [(h0, h0, 0, s)]
        best: dict[int, int] = {s: 0}  # state key -> earliest step it was generated at
        parent: dict[int, int] = {s: -1}
        closed: set[int] = set()
        expansions = 0
        pop, push = heapq.heappop, heapq.heappush
        goal_key = -1
        goal_t = -1
        while heap:
            _, _, t, u = pop(heap)
            ku = (t if t < t_static else t_static) * n + u
            if ku in closed:
                continue
            closed.add(ku)
            if u == g and t >= earliest:
                goal_key, goal_t = ku, t
                break
            expansions += 1
            if expansions == proof_at and self._sealed_off(res, s, g):
                self.expansions = expansions
                raise NoPathFound(
                    f"goal {goal} is sealed off by parked higher-priority robots before {start} can reach it")
            if expansions > max_exp:
                self.expansions = expansions
                raise NoPathFound(
                    f"no path from {start} to {goal} found within {max_exp} expansions (search limit)")
            t1 = t + 1
            if t1 > horizon:
                continue
            tk1 = t1 if t1 < t_static else t_static
            vbase = t1 * n
            mbase = (t * n + u) * n
            kbase = tk1 * n
            for v in succ[u]:
                if park[v] <= t1 or vbase + v in vertex:
                    continue
                if v != u and mbase + v in moves:
                    continue
                kv = kbase + v
                if kv in closed or best.get(kv, _NEVER) <= t1:
                    continue
                best[kv] = t1
                parent[kv] = ku
                hv = dist[v]
                if t1 + hv < earliest:
                    hv = earliest - t1
                push(heap, (t1 + hv, hv, t1, v))
        self.expansions = expansions
        if goal_key < 0:
            raise NoPathFound(
                f"no path from {start} to {goal} within the horizon of {horizon} steps "
                f"(search exhausted after {expansions} expansions)")
        ids = [goal_key]
        while True:
            k = parent[ids[-1]]
            if k < 0:
                break
            ids.append(k)
        ids.reverse()
        assert len(ids) == goal_t + 1
        return TimedPath(tuple(grid.cell_of(k % n) for k in ids), p.dt_s)


    def _sealed_off(self, res: Reservations, s: int, g: int) -> bool:
        return sealed_off(self.grid, self.grid.adjacency(self.params.connectivity), res.park_from, s, g,
                          self.params.connectivity)


Table = Reservations | SafeIntervalTable


class SpaceTimePlanner:
    """One robot's space-time search against the higher-priority robots' reservations.

    Requires a grid and ``SpaceTimeParams`` (optionally the distance fields to share between
    planners of the same grid and connectivity). Provides ``reservations(paths, start_steps)``, a
    table of the kind the chosen search uses, and ``plan_against(table_or_paths, start, goal)``.
    """

    def __init__(self, grid: GridMap, *, params: SpaceTimeParams,
                 distances: DistanceFields | None = None) -> None:
        if distances is not None and (distances.grid is not grid
                                      or distances.connectivity != params.connectivity):
            raise ValueError("distances must belong to the same grid and connectivity")
        self.grid = grid
        self.params = params
        self.distances = distances or BatchDistanceFields(grid, params.connectivity)
        self._sipp: SippPlanner | None = None
        self._te: TimeExpandedPlanner | None = None
        if params.search == "sipp":
            self._sipp = SippPlanner(grid, params=params, distances=self.distances)
        else:
            self._te = TimeExpandedPlanner(grid, params=params, distances=self.distances)

    @property
    def expansions(self) -> int:
        """Expansions of the last ``plan_against`` call (diagnostics)."""
        return self._sipp.expansions if self._sipp is not None else self._engine_te().expansions

    def _engine_te(self) -> TimeExpandedPlanner:
        assert self._te is not None
        return self._te

    def reservations(self, paths: Sequence[TimedPath | Sequence[Cell]] = (),
                     start_steps: Sequence[int] | None = None) -> Table:
        """A reservation table (with this planner's clearance) holding ``paths``; ``start_steps[k]``
        is the step at which ``paths[k]`` occupies its first cell (negative: it started earlier)."""
        if self._sipp is not None:
            return self._sipp.table(paths, start_steps)
        return self._engine_te().reservations(paths, start_steps)

    def plan_against(self, higher: Table | Sequence[TimedPath], start: Cell, goal: Cell) -> TimedPath:
        """Earliest-arrival path from ``start`` (at step 0) to ``goal``, conflict-free against ``higher``.

        The robot parks at the goal: the goal is only entered for good once no higher-priority
        robot passes it any more.
        """
        if not isinstance(higher, Reservations | SafeIntervalTable):
            higher = self.reservations(higher)
        if self._sipp is not None:
            if not isinstance(higher, SafeIntervalTable):
                raise TypeError("the sipp search needs a SafeIntervalTable (use reservations())")
            return self._sipp.plan_against(higher, start, goal)
        if not isinstance(higher, Reservations):
            raise TypeError("the time-expanded search needs Reservations (use reservations())")
        return self._engine_te().plan_against(higher, start, goal)


def plan_against(
    grid: GridMap,
    higher_priority_paths: Sequence[TimedPath],
    start: Cell,
    goal: Cell,
    *,
    params: SpaceTimeParams,
    start_steps: Sequence[int] | None = None,
) -> TimedPath:
    """One robot's decentralized step: plan against the higher-priority paths read from the blackboard.

    ``start_steps[k]``: planner step at which ``higher_priority_paths[k].cells[0]`` is occupied
    (negative if that path started earlier). Publish the returned path.
    """
    planner = SpaceTimePlanner(grid, params=params)
    return planner.plan_against(planner.reservations(higher_priority_paths, start_steps), start, goal)


@dataclass(frozen=True)
class MapfResult:
    """Paths of all robots (``None`` where a robot got none), the priority order used (after
    repairs: the order in which the final paths were made), the robots that failed, and the
    conflicts left (validated; empty when none)."""

    method: str
    paths: tuple[TimedPath | None, ...]
    order: tuple[int, ...]
    failed: tuple[int, ...]
    conflicts: tuple[Conflict, ...] = ()
    attempts: int = 1
    notes: tuple[str, ...] = field(default=(), compare=False)

    @property
    def success(self) -> bool:
        return not self.failed and not self.conflicts

    @property
    def sum_of_costs(self) -> int:
        return sum(p.cost_steps for p in self.paths if p is not None)


@dataclass(frozen=True, kw_only=True)
class PrioritizedParams:
    """Centralized prioritized planning.

    ``order``: ``given`` (index order = who started first), ``random`` (seeded), ``shortest_first``
    or ``longest_first`` (by static distance, ties by index).
    ``strategy`` on a robot that cannot be planned:
    ``"repair"`` (default; needs the ``sipp`` search): the robots whose parked goals block it
    (sealing its goal or start off, taking its goal, or parked on its shortest routes) are taken
    out, it is planned, and they are planned again against everybody, at most ``repairs`` times
    per attempt; a robot that still fails starts a new attempt as under ``"restart"``.
    ``"restart"`` (the former behaviour): plan everybody again with the failed robot moved to the
    front (every 4th attempt the others are shuffled, seeded), at most ``restarts`` times.
    """

    spacetime: SpaceTimeParams = field(default_factory=SpaceTimeParams)
    order: Literal["given", "random", "shortest_first", "longest_first"] = "given"
    restarts: int = 10
    strategy: Literal["repair", "restart"] = "repair"
    repairs: int = 100
    seed: int = 0

    def __post_init__(self) -> None:
        if self.strategy == "repair" and self.spacetime.search != "sipp":
            raise ValueError("strategy 'repair' needs the sipp search (use strategy='restart')")
        if self.restarts < 0 or self.repairs < 0:
            raise ValueError("restarts and repairs must not be negative")


def plan_all(
    grid: GridMap,
    starts: Sequence[Cell],
    goals: Sequence[Cell],
    *,
    params: PrioritizedParams,
    distances: DistanceFields | None = None,
) -> MapfResult:
    """Space-time prioritized planning for all robots; each plans against all before it (with
    ``strategy="repair"``: against all others planned so far).

    Failure is an outcome, not an exception: a robot that cannot be planned in the final attempt
    gets ``None``, is listed in ``failed`` (the reason in ``notes``) and is treated as parked at its
    start (that is where it physically stays).
    """
    if len(starts) != len(goals):
        raise ValueError("starts and goals differ in length")
    planner = SpaceTimePlanner(grid, params=params.spacetime, distances=distances)
    dist = planner.distances
    if isinstance(dist, BatchDistanceFields):
        dist.prefetch(goals)
    m = len(starts)
    rng = random.Random(params.seed)
    order = list(range(m))
    if params.order == "random":
        rng.shuffle(order)
    elif params.order in ("shortest_first", "longest_first"):
        sign = 1 if params.order == "shortest_first" else -1
        order.sort(key=lambda i: (sign * dist.steps(starts[i], goals[i]), i))
    hopeless: set[int] = set()
    notes: list[str] = []
    for i in range(m):
        try:
            if not grid.is_free(starts[i]):
                raise StartBlocked(f"start cell {starts[i]} is an obstacle or outside the grid")
            if not grid.is_free(goals[i]):
                raise GoalBlocked(f"goal cell {goals[i]} is an obstacle or outside the grid")
            if dist.steps(starts[i], goals[i]) < 0:
                raise NoPathFound(f"goal {goals[i]} is not reachable from {starts[i]} at all")
        except PlanningError as e:
            hopeless.add(i)
            notes.append(f"robot {i}: {e}")
    repair = params.strategy == "repair"
    attempts = 0
    repairs_done = 0
    while True:
        attempts += 1
        last = attempts > params.restarts
        if repair:
            paths, failed, planned, n_rep, why = _plan_repairing(
                planner, starts, goals, order, hopeless, budget=params.repairs)
            repairs_done += n_rep
            if last:
                notes.extend(f"robot {i}: {why[i]}" for i in failed if i not in hopeless)
        else:
            paths, failed = _plan_in_order(planner, starts, goals, order, hopeless, last, notes)
            planned = [i for i in order if paths[i] is not None]
        culprits = [i for i in failed if i not in hopeless]
        if last or not culprits:
            if repairs_done:
                notes.append(f"{repairs_done} repairs")
            return MapfResult("spacetime", tuple(paths), tuple(planned if repair else order),
                              tuple(sorted(failed)), attempts=attempts, notes=tuple(notes))
        culprit = culprits[0]
        rest = [i for i in order if i != culprit]
        if attempts % 4 == 0:
            rng.shuffle(rest)
        order = [culprit, *rest]


def _plan_in_order(planner: SpaceTimePlanner, starts: Sequence[Cell], goals: Sequence[Cell],
                   order: Sequence[int], hopeless: set[int], last: bool,
                   notes: list[str]) -> tuple[list[TimedPath | None], list[int]]:
    """One attempt of plain prioritized planning; stops at the first failure unless ``last``."""
    grid = planner.grid
    res = planner.reservations()
    paths: list[TimedPath | None] = [None] * len(starts)
    failed: list[int] = []
    for i in order:
        if i in hopeless:
            failed.append(i)
            res.add((starts[i],))
            continue
        try:
            path = planner.plan_against(res, starts[i], goals[i])
        except PlanningError as e:
            failed.append(i)
            if not last:
                break
            notes.append(f"robot {i}: {e}")
            if grid.is_free(starts[i]):
                res.add((starts[i],))
            continue
        paths[i] = path
        res.add(path)
    return paths, failed


def _plan_repairing(
    planner: SpaceTimePlanner, starts: Sequence[Cell], goals: Sequence[Cell], order: Sequence[int],
    hopeless: set[int], *, budget: int,
) -> tuple[list[TimedPath | None], list[int], list[int], int, dict[int, str]]:
    """One attempt of prioritized planning with repairs: a robot that fails is planned again after
    the robots that block it are taken out; they are planned again next, against everybody.

    Returns the paths, the robots that failed, the robots in the order their paths were made, the
    number of repairs and each failure's reason.
    """
    grid = planner.grid
    tab = planner.reservations()
    assert isinstance(tab, SafeIntervalTable)
    m = len(starts)
    paths: list[TimedPath | None] = [None] * m
    recs: dict[int, Reservation] = {}
    why: dict[int, str] = {}
    failed: list[int] = []
    # robots that cannot move stay where they are: everybody avoids them
    for i in sorted(hopeless):
        failed.append(i)
        why[i] = "hopeless"
        if grid.is_free(starts[i]):
            tab.add((starts[i],), owner=i)
    queue = deque(i for i in order if i not in hopeless)
    planned: list[int] = []
    repairs = 0
    tries: dict[int, int] = {}
    while queue:
        i = queue.popleft()
        try:
            path = planner.plan_against(tab, starts[i], goals[i])
        except PlanningError as e:
            why[i] = str(e)
            blockers = [b for b in _blockers(planner, tab, starts[i], goals[i]) if b in recs]
            tries[i] = tries.get(i, 0) + 1
            if blockers and repairs < budget and tries[i] <= 3:
                repairs += 1
                for b in blockers:
                    tab.remove(recs.pop(b))
                    paths[b] = None
                    if b in planned:
                        planned.remove(b)
                    if b in failed:
                        failed.remove(b)
                queue.extendleft(reversed([i, *sorted(blockers, key=order.index)]))
                continue
            failed.append(i)
            if grid.is_free(starts[i]):
                recs[i] = tab.add((starts[i],), owner=i)
            continue
        paths[i] = path
        recs[i] = tab.add(path, owner=i)
        planned.append(i)
    return paths, failed, planned, repairs, why


def _blockers(planner: SpaceTimePlanner, tab: SafeIntervalTable, start: Cell, goal: Cell) -> set[int]:
    """The robots to blame when one cannot get from ``start`` to ``goal``: those parked on the
    route that crosses the fewest parked cells (then the shortest), the goal included; if that
    route crosses none, those that pass through ``start`` (the robot cannot get out of their way).
    """
    grid = planner.grid
    park, owner = tab.park_from, tab.park_owner
    s, g = grid.cell_id(start), grid.cell_id(goal)
    adj = grid.adjacency(planner.params.connectivity)
    penalty = grid.n_cells + 1  # one parked cell costs more than any detour
    cost = {s: 0}
    prev = {s: -1}
    heap = [(0, s)]
    while heap:
        c, u = heapq.heappop(heap)
        if u == g:
            break
        if c != cost[u]:
            continue
        for v in adj[u]:
            cv = c + 1 + (penalty if park[v] < _NEVER else 0)
            if cv < cost.get(v, _NEVER):
                cost[v] = cv
                prev[v] = u
                heapq.heappush(heap, (cv, v))
    out: set[int] = set()
    u = g if g in prev else -1
    while u >= 0:
        if park[u] < _NEVER and owner[u] >= 0:
            out.add(owner[u])
        u = prev[u]
    if not out:
        out = {o for _, _, o in tab.runs_at(s) if o >= 0}
    return out


# the paper's method -------------------------------------------------------------------------


def priority_order(start_times_s: Sequence[float], *, seed: int) -> list[int]:
    """Robot indices from highest to lowest priority: who started first; ties broken at random."""
    rng = random.Random(seed)
    keys = [(t, rng.random(), i) for i, t in enumerate(start_times_s)]
    return [i for _, _, i in sorted(keys)]


@dataclass(frozen=True)
class MeetingGroup:
    """Robots that can meet at a step: at one cell (vertex), or pairwise (swap/cross/distance)."""

    step: int
    kind: str
    cells: frozenset[Cell]
    robots: frozenset[int]


def meeting_groups(conflicts: Sequence[Conflict]) -> list[MeetingGroup]:
    """Group conflicts: all robots in the same cell at the same step form one group."""
    vertex: dict[tuple[int, Cell], set[int]] = {}
    out: list[MeetingGroup] = []
    for c in conflicts:
        if c.kind == "vertex":
            vertex.setdefault((c.step, c.cells[0]), set()).update(c.agents)
        else:
            out.append(MeetingGroup(c.step, c.kind, frozenset(c.cells), frozenset(c.agents)))
    out.extend(MeetingGroup(k, "vertex", frozenset([cell]), frozenset(r)) for (k, cell), r in vertex.items())
    out.sort(key=lambda gr: (gr.step, sorted(gr.robots)))
    return out


@dataclass(frozen=True, kw_only=True)
class PaperParams:
    """The paper's method. ``delta_m``: robots closer than this at a step meet (0: cells only).
    ``leave_pairwise``: leave meetings of exactly two robots to the motion layers from the start
    (the paper's last stage); otherwise those are replanned too where possible."""

    astar: AStarParams = field(default_factory=AStarParams)
    delta_m: float = 0.0
    seed: int = 0
    max_rounds: int = 50
    leave_pairwise: bool = False


def plan_paper(
    grid: GridMap,
    starts: Sequence[Cell],
    goals: Sequence[Cell],
    *,
    params: PaperParams,
    start_times_s: Sequence[float] | None = None,
    distances: DistanceFields | None = None,
) -> MapfResult:
    """The paper's blackboard replanning (centralized loop over what each robot would do)."""
    if len(starts) != len(goals):
        raise ValueError("starts and goals differ in length")
    m = len(starts)
    order = priority_order(start_times_s if start_times_s is not None else [0.0] * m, seed=params.seed)
    rank = {r: k for k, r in enumerate(order)}
    planner = GridPlanner(grid, params=params.astar)
    if distances is None and params.astar.connectivity == 4:
        distances = DistanceFields(grid, 4)
    steps_to = (lambda goal: distances.to(goal)) if distances is not None else (lambda goal: None)
    paths: list[TimedPath | None] = [None] * m
    failed: list[int] = []
    notes: list[str] = []
    for i in range(m):
        try:
            paths[i] = planner.plan(starts[i], goals[i], steps_to_goal=steps_to(goals[i]))
        except PlanningError as e:
            failed.append(i)
            notes.append(f"robot {i}: {e}")
    # a robot without a path stays where it is
    eff: list[TimedPath | None] = [p if p is not None or not grid.is_free(starts[i])
                                   else TimedPath((starts[i],), params.astar.dt_s)
                                   for i, p in enumerate(paths)]
    blocked: list[set[Cell]] = [set() for _ in range(m)]
    hopeless: list[set[Cell]] = [set() for _ in range(m)]
    rounds = 0
    conflicts: list[Conflict] = []
    for rounds in range(1, params.max_rounds + 1):  # noqa: B007
        conflicts = find_conflicts(eff, delta_m=params.delta_m, resolution_m=grid.resolution_m)
        groups = meeting_groups(conflicts)
        if params.leave_pairwise:
            groups = [gr for gr in groups if len(gr.robots) > 2]
        new_block: dict[int, set[Cell]] = {}
        for gr in groups:
            top = min(gr.robots, key=lambda r: rank[r])
            for r in gr.robots:
                if r == top or paths[r] is None:
                    continue
                cand = {c for c in gr.cells if c != starts[r] and c != goals[r]}
                cand -= blocked[r] | hopeless[r]
                if cand:
                    new_block.setdefault(r, set()).update(cand)
        if not new_block:
            break
        for r in sorted(new_block, key=lambda r: rank[r]):
            trial = blocked[r] | new_block[r]
            try:
                p = planner.plan(starts[r], goals[r], blocked=trial, steps_to_goal=steps_to(goals[r]))
            except PlanningError:
                hopeless[r] |= new_block[r]
                continue
            blocked[r] = trial
            paths[r] = eff[r] = p
    conflicts = find_conflicts(eff, delta_m=params.delta_m, resolution_m=grid.resolution_m)
    notes.append(f"{rounds} rounds")
    return MapfResult("paper", tuple(paths), tuple(order), tuple(failed), tuple(conflicts),
                      attempts=rounds, notes=tuple(notes))
