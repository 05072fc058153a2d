"""Safe-interval path planning (SIPP) against higher-priority robots.

Requires: a ``GridMap``, start and goal cells and the timed paths of the higher-priority robots
(one cell per step on a common clock; a robot parks at its last cell for good).

Provides:

- ``SafeIntervalTable``: the reservation table as safe intervals per cell. A higher-priority
  path reserves its cells (with a disk of ``clearance_m`` around them) at the steps it occupies
  them, forbids the reverse of each of its moves at that step (swap) and, for a diagonal move,
  the crossing diagonal; from its arrival on its goal's disk is taken for good. What is left of
  a cell's time line is a sorted list of disjoint safe intervals ``[lo, hi]`` (``hi`` may be
  ``INF``). ``add`` returns a ``Reservation`` that ``remove`` takes out again (the repairs of
  ``mapf.plan_all``); ``park_owner`` says who parks where.
- ``SippPlanner.plan_against(table, start, goal)``: the earliest-arrival path (unit-time moves,
  waiting allowed) that parks at the goal, conflict-free against the table: the same semantics
  as the time-expanded search in ``mapf.py`` (vertex, swap and diagonal-cross conflicts), but a
  search state is a (cell, safe interval) pair reached at its earliest time, so waiting costs no
  expansions and the search space is finite without a horizon. Optimal for the arrival time
  (``weight`` > 1: within that factor); the heuristic is the exact static step distance to the
  goal (a ``distfield.BatchDistanceFields`` row). A step straight on (same f as the state being
  expanded, which is the queue's minimum) is expanded next without going through the queue.
  Swaps are only looked up where one is possible: entering a cell as its safe interval opens
  while leaving one as its interval closes. Raises ``StartBlocked``,
  ``GoalBlocked`` or ``NoPathFound`` (static reachability, a goal taken for good, the horizon, a
  goal sealed off by parked robots, and ``max_expansions`` are checked, as in ``mapf.py``).
- ``sealed_off``: the sound proof that parked robots seal a goal off (shared with ``mapf.py``).

Pure Python on the grid's adjacency (no bus, no asyncio); the heuristic comes from ``distfield``.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from agents.robot.navigation.distfield import BatchDistanceFields
from agents.robot.navigation.grid import Cell, DistanceFields, GridMap, TimedPath
from fabcore.errors import GoalBlocked, NoPathFound, StartBlocked

if TYPE_CHECKING:
    from agents.robot.navigation.mapf import SpaceTimeParams

#: An unbounded end of a safe interval (a parked robot takes a cell for good).
INF = 1 << 60
_ALWAYS_LO = [0]
_ALWAYS_HI = [INF]


def disk_offsets(radius_cells: float) -> list[tuple[int, int]]:
    """Offsets of cells whose centre is closer than ``radius_cells`` (always includes (0, 0))."""
    r = math.ceil(radius_cells)
    out = [(0, 0)]
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if (dx or dy) and dx * dx + dy * dy < radius_cells * radius_cells:
                out.append((dx, dy))
    return out


# the reservation table ---------------------------------------------------------------------


@dataclass(frozen=True)
class Reservation:
    """What one ``SafeIntervalTable.add`` reserved: (cell, first, last) step ranges and move keys."""

    owner: int
    blocked: tuple[tuple[int, int, int], ...]
    moves: tuple[int, ...]


class SafeIntervalTable:
    """Safe intervals per cell and forbidden moves of the higher-priority paths on one grid.

    ``lo[c]``, ``hi[c]``: the safe intervals of cell id ``c`` (``None``: always safe). A forbidden
    move is the integer ``(t * n + a) * n + b`` (from cell a at step t to b at t + 1), n the
    number of cells. ``park_from[c]``: first step from which ``c`` is taken for good, by the path
    ``park_owner[c]`` (the ``owner`` given to ``add``). ``t_static``: from this step on only parked
    robots remain.
    """

    def __init__(self, grid: GridMap, *, clearance_m: float = 0.0) -> None:
        self.grid = grid
        self.n = grid.n_cells
        self.offsets = disk_offsets(clearance_m / grid.resolution_m)
        self.lo: list[list[int] | None] = [None] * self.n
        self.hi: list[list[int] | None] = [None] * self.n
        self.moves: dict[int, int] = {}  # forbidden move -> how many paths forbid it
        self.park_from: list[int] = [INF] * self.n
        self.park_owner: list[int] = [-1] * self.n
        self.t_static = 0
        self.n_paths = 0
        self._runs: dict[int, list[tuple[int, int, int]]] = {}  # cell -> (first, last, owner) reserved

    def _footprint(self, x: int, y: int) -> list[int]:
        w, h = self.grid.width, self.grid.height
        return [(y + dy) * w + (x + dx) for dx, dy in self.offsets
                if 0 <= x + dx < w and 0 <= y + dy < h]

    def block(self, c: int, a: int, b: int) -> None:
        """Remove the steps ``a..b`` (inclusive; ``b`` may be ``INF``) from cell ``c``'s safe intervals."""
        los = self.lo[c]
        his = self.hi[c]
        if los is None or his is None:
            if a > 0:
                self.lo[c], self.hi[c] = ([0, b + 1], [a - 1, INF]) if b < INF else ([0], [a - 1])
            else:
                self.lo[c], self.hi[c] = ([b + 1], [INF]) if b < INF else ([], [])
            return
        i = bisect_left(his, a)  # first interval that ends at or after a
        nl = len(los)
        if i == nl:
            return
        lo_i, hi_i = los[i], his[i]
        if b < hi_i:  # the common cases: [a, b] within interval i, or cutting its start
            if lo_i < a:
                los.insert(i + 1, b + 1)
                his.insert(i, a - 1)
            elif lo_i <= b:
                los[i] = b + 1
            return
        j = i
        while j < nl and los[j] <= b:
            j += 1
        if i == j:
            return
        new_lo: list[int] = []
        new_hi: list[int] = []
        if lo_i < a:
            new_lo.append(lo_i)
            new_hi.append(a - 1)
        if his[j - 1] > b:
            new_lo.append(b + 1)
            new_hi.append(his[j - 1])
        los[i:j] = new_lo
        his[i:j] = new_hi

    def add(self, path: TimedPath | Sequence[Cell], *, start_step: int = 0, owner: int = -1) -> Reservation:
        """Reserve a path whose first cell is occupied at planner step ``start_step``.

        A negative ``start_step`` means the path started earlier (its past is dropped); before a
        positive one the robot waits at its first cell. ``owner`` labels the parked cells. The
        returned record takes the path out again (``remove``).
        """
        log, keys = self._ranges(path, start_step, owner)
        block = self.block
        runs = self._runs
        for c, a, b in log:
            block(c, a, b)
            lst = runs.get(c)
            if lst is None:
                runs[c] = [(a, b, owner)]
            else:
                lst.append((a, b, owner))
        self.n_paths += 1
        return Reservation(owner=owner, blocked=tuple(log), moves=tuple(keys))

    def remove(self, rec: Reservation) -> None:
        """Take a path added with ``add`` out of the table (its cells' safe intervals are rebuilt
        from what the other paths reserve)."""
        moves = self.moves
        for key in rec.moves:
            k = moves.get(key, 0)
            if k <= 1:
                moves.pop(key, None)
            else:
                moves[key] = k - 1
        touched: set[int] = set()
        for c, a, b in rec.blocked:
            lst = self._runs.get(c)
            if lst is None or (a, b, rec.owner) not in lst:
                raise ValueError("this reservation is not in the table")
            lst.remove((a, b, rec.owner))
            touched.add(c)
        for c in touched:
            self._rebuild(c)
        self.n_paths -= 1

    def runs_at(self, c: int) -> list[tuple[int, int, int]]:
        """The (first, last, owner) step ranges reserved on cell id ``c``."""
        return list(self._runs.get(c, ()))

    def _rebuild(self, c: int) -> None:
        self.lo[c] = self.hi[c] = None
        self.park_from[c], self.park_owner[c] = INF, -1
        for a, b, owner in sorted(self._runs.get(c, ())):
            self.block(c, a, b)
            if b >= INF and a < self.park_from[c]:
                self.park_from[c], self.park_owner[c] = a, owner

    def _ranges(self, path: TimedPath | Sequence[Cell], start_step: int,
                owner: int) -> tuple[list[tuple[int, int, int]], list[int]]:
        """The (cell, first, last) step ranges a path reserves and its forbidden-move keys; sets
        ``park_from``/``park_owner`` and ``t_static``."""
        if isinstance(path, TimedPath):
            cells = list(path.cells)
        else:
            cells = [(int(x), int(y)) for x, y in path]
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
        ids = [y * w + x for x, y in cells]
        goal_id = ids[-1]
        log: list[tuple[int, int, int]] = []
        if len(self.offsets) == 1:
            # runs of steps in one cell (the last one, at the goal, then for good)
            t0 = 0
            for t in range(1, arrive + 1):
                if ids[t] != ids[t0]:
                    log.append((ids[t0], t0, t - 1))
                    t0 = t
            if t0 < arrive:
                log.append((goal_id, t0, arrive - 1))
            log.append((goal_id, arrive, INF))  # (a range of its own: ``park_from`` is rebuilt from it)
            goal_fp = [goal_id]
        else:
            runs: dict[int, list[int]] = {}  # footprint cell -> [first, last] of its current run
            for t in range(arrive):
                for c in self._footprint(*cells[t]):
                    r = runs.get(c)
                    if r is None:
                        runs[c] = [t, t]
                    elif r[1] >= t - 1:
                        r[1] = t
                    else:
                        log.append((c, r[0], r[1]))
                        r[0] = r[1] = t
            goal_fp = self._footprint(*cells[-1])
            for c in goal_fp:
                r = runs.pop(c, None)
                if r is not None:
                    log.append((c, r[0], r[1]))
                log.append((c, arrive, INF))
            log.extend((c, r[0], r[1]) for c, r in runs.items())
        moves = self.moves
        nn = n * n
        keys: list[int] = []
        for t in range(arrive):
            a, b = ids[t], ids[t + 1]
            if a == b:
                continue
            keys.append(t * nn + b * n + a)  # the swap
            d = b - a
            if d != 1 and d != -1 and d != w and d != -w:  # a diagonal move: the crossing diagonal
                (x0, y0), (x1, y1) = cells[t], cells[t + 1]
                c1, c2 = y0 * w + x1, y1 * w + x0
                keys.append(t * nn + c1 * n + c2)
                keys.append(t * nn + c2 * n + c1)
        for key in keys:
            moves[key] = moves.get(key, 0) + 1
        park, owners = self.park_from, self.park_owner
        for c in goal_fp:
            if arrive < park[c]:
                park[c] = arrive
                owners[c] = owner
        if arrive > self.t_static:
            self.t_static = arrive  # (kept on remove: an upper bound is all the search needs)
        return log, keys

    def safe_intervals(self, cell: Cell) -> list[tuple[int, int]]:
        """The safe intervals ``(lo, hi)`` of a cell (``hi`` may be ``INF``)."""
        c = self.grid.cell_id(cell)
        los, his = self.lo[c], self.hi[c]
        if los is None or his is None:
            return [(0, INF)]
        return list(zip(los, his, strict=True))


def sealed_off(grid: GridMap, adjacency: list[list[int]], park_from: Sequence[int], s: int, g: int,
               connectivity: int) -> bool:
    """True if the goal's region among never-parked cells can only be entered through parked
    cells that the robot cannot reach before they are parked (a sound proof of no path)."""
    region = {g}
    stack = [g]
    while stack:
        u = stack.pop()
        for v in adjacency[u]:
            if v not in region and park_from[v] >= INF:
                region.add(v)
                stack.append(v)
    if s in region:
        return False
    from_start = grid.bfs_steps(grid.cell_of(s), 4 if connectivity == 4 else 8)
    for c in range(grid.n_cells):
        if park_from[c] < INF and 0 <= from_start[c] < park_from[c] and any(v in region for v in adjacency[c]):
            return False
    return True


# the search --------------------------------------------------------------------------------


class SippPlanner:
    """Safe-interval A* against a ``SafeIntervalTable``; ``params`` as for ``SpaceTimePlanner``."""

    def __init__(self, grid: GridMap, *, params: SpaceTimeParams, distances: DistanceFields) -> None:
        self.grid = grid
        self.params = params
        self.distances = distances
        self._adj = grid.adjacency(params.connectivity)
        # neighbours by kind: orthogonal moves, and diagonal ones (8-connected only)
        self._ortho: list[list[int]] = self._adj
        self._diag: list[list[int]] = []
        if params.connectivity == 8:
            w = grid.width
            self._ortho = [[v for v in nb if abs(v - u) == 1 or abs(v - u) == w] for u, nb in enumerate(self._adj)]
            self._diag = [[v for v in nb if abs(v - u) != 1 and abs(v - u) != w] for u, nb in enumerate(self._adj)]
        self.expansions = 0  # of the last call, for diagnostics

    def table(self, paths: Sequence[TimedPath | Sequence[Cell]] = (),
              start_steps: Sequence[int] | None = None) -> SafeIntervalTable:
        tab = SafeIntervalTable(self.grid, clearance_m=self.params.clearance_m)
        for k, p in enumerate(paths):
            tab.add(p, start_step=0 if start_steps is None else start_steps[k])
        return tab

    def plan_against(self, tab: SafeIntervalTable, start: Cell, goal: Cell) -> TimedPath:
        """Earliest-arrival path from ``start`` (at step 0) that parks at ``goal``."""
        grid, p = self.grid, self.params
        if not grid.is_free(start):
            raise StartBlocked(f"start cell {start} is an obstacle or outside the grid")
        if not grid.is_free(goal):
            raise GoalBlocked(f"goal cell {goal} is an obstacle or outside the grid")
        n = grid.n_cells
        s, g = grid.cell_id(start), grid.cell_id(goal)
        lo_tab, hi_tab = tab.lo, tab.hi
        park = tab.park_from
        los_s = lo_tab[s]
        if los_s is not None and (not los_s or los_s[0] != 0):
            raise StartBlocked(f"start cell {start} is taken by a higher-priority robot at step 0")
        df = self.distances
        dist = df.field(goal) if isinstance(df, BatchDistanceFields) else df.to(goal)
        if dist[s] < 0:
            raise NoPathFound(f"goal {goal} is not reachable from {start} at all")
        if park[g] < INF:
            raise NoPathFound(f"goal {goal} is taken for good by a higher-priority robot from step {park[g]}")
        los_g = lo_tab[g]
        earliest = los_g[-1] if los_g else 0  # the goal's last interval is the unbounded one
        horizon = p.horizon_steps
        if max(dist[s], earliest) > horizon:
            raise NoPathFound(f"goal {goal} cannot be reached within the horizon of {horizon} steps")
        ortho, diag = self._ortho, self._diag
        moves = tab.moves
        t_moves = tab.t_static  # no forbidden move departs at or after this step
        max_exp, proof_at = p.max_expansions, p.proof_after_expansions
        goal_j = len(los_g) - 1 if los_g else 0
        # A state is (cell u, index j of its safe interval): key (j << shift) | u. best[key] is its
        # earliest arrival t, stored as -1 - t once the state is expanded. A queue entry is
        # (F, f, h, key): h the static distance, f = t + h, F = max(f, earliest) (the goal can be
        # kept from ``earliest`` on).
        # F orders the search; f, strict in t where F ties, makes the first pop of a state its
        # earliest arrival; a small h (deeper states) breaks the remaining ties.
        shift = n.bit_length()
        mask = (1 << shift) - 1
        eight = p.connectivity == 8
        nn = n * n
        h_s = dist[s]
        wf = p.weight
        weighted = wf != 1.0
        heap: list[tuple[float, int, int, int]] = [(max(wf * h_s, earliest), h_s, h_s, s)]
        best: dict[int, int] = {s: 0}
        parent: dict[int, int] = {s: -1}
        pop, push = heapq.heappop, heapq.heappush
        expansions = 0
        goal_key = -1
        goal_ku = (goal_j << shift) | g
        stack: list[tuple[float, int, int, int]] = []  # entries as good as the queue's best: no queueing
        while stack or heap:
            big_f, f, hd, ku = stack.pop() if stack else pop(heap)
            t = f - hd
            if best[ku] != t:  # expanded already, or a stale entry (a better one is queued)
                continue
            if ku == goal_ku:
                goal_key = ku
                break
            best[ku] = -1 - t
            expansions += 1
            if expansions == proof_at and sealed_off(grid, self._adj, park, s, g, p.connectivity):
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
            u = ku & mask
            his_u = hi_tab[u]
            t_leave = his_u[ku >> shift] + 1 if his_u is not None else INF  # u's interval ends before
            t_last = t_leave if t_leave <= horizon else horizon  # latest arrival at a neighbour
            mbase = u * n
            for v in ortho[u]:
                los_v = lo_tab[v]
                if los_v is None:  # v is always safe (so nobody can swap with us there)
                    old = best.get(v)
                    if old is not None and (old <= t1 if old >= 0 else -1 - old <= t1):
                        continue
                    best[v] = t1
                    parent[v] = ku
                    hv = dist[v]
                    fv = t1 + hv
                    if fv == f:  # a step straight on (f is the queue's minimum): expand it next
                        stack.append((big_f, fv, hv, v))
                    else:
                        ff = t1 + wf * hv if weighted else fv
                        push(heap, (ff if ff > earliest else earliest, fv, hv, v))
                    continue
                his_v = hi_tab[v]
                k = bisect_left(his_v, t1)  # type: ignore[arg-type]  # (lo and hi are None together)
                nv = len(los_v)
                while k < nv:
                    lo_k = los_v[k]
                    if lo_k > t_last:
                        break
                    a = t1 if lo_k < t1 else lo_k
                    # a swap needs the other robot in v just before a and in u at a: only possible
                    # when we enter v as its interval opens and leave u as ours closes
                    if a == lo_k and a == t_leave and ((a - 1) * nn + mbase + v) in moves:
                        k += 1
                        continue
                    kv = (k << shift) | v
                    old = best.get(kv)
                    if old is None or (a < old if old >= 0 else a < -1 - old):
                        best[kv] = a
                        parent[kv] = ku
                        hv = dist[v]
                        fv = a + hv
                        if fv == f:
                            stack.append((big_f, fv, hv, kv))
                        else:
                            ff = a + wf * hv if weighted else fv
                            push(heap, (ff if ff > earliest else earliest, fv, hv, kv))
                    k += 1
            if not eight:
                continue
            for v in diag[u]:  # diagonal moves: also check the crossing diagonal at every step
                los_v = lo_tab[v]
                his_v = hi_tab[v]
                if los_v is None or his_v is None:
                    los_v, his_v = _ALWAYS_LO, _ALWAYS_HI
                k = bisect_left(his_v, t1)
                nv = len(los_v)
                while k < nv and los_v[k] <= t_last:
                    a = t1 if los_v[k] < t1 else los_v[k]
                    end = his_v[k] if his_v[k] < t_last else t_last
                    while a <= end and a - 1 < t_moves and ((a - 1) * nn + mbase + v) in moves:
                        a += 1
                    if a <= end:
                        kv = (k << shift) | v
                        old = best.get(kv)
                        if old is None or (a < old if old >= 0 else a < -1 - old):
                            best[kv] = a
                            parent[kv] = ku
                            hv = dist[v]
                            fv = a + hv
                            ff = a + wf * hv if weighted else fv
                            push(heap, (ff if ff > earliest else earliest, fv, hv, kv))
                    k += 1
        self.expansions = expansions
        if goal_key < 0:
            raise NoPathFound(
                f"no path from {start} to {goal} within the horizon of {horizon} steps "
                f"(search exhausted after {expansions} expansions)")
        chain = [goal_key]
        while True:
            k = parent[chain[-1]]
            if k < 0:
                break
            chain.append(k)
        chain.reverse()
        cells: list[Cell] = []
        w = grid.width
        for i, key in enumerate(chain):
            c = key & mask
            t_in = best[key] if best[key] >= 0 else -1 - best[key]
            if i + 1 < len(chain):
                nxt = chain[i + 1]
                t_out = (best[nxt] if best[nxt] >= 0 else -1 - best[nxt]) - 1  # wait, then move on
            else:
                t_out = t_in
            cells.extend([(c % w, c // w)] * (t_out - t_in + 1))
        return TimedPath(tuple(cells), p.dt_s)
