"""Exact step-distance fields to many goals at once: a bit-parallel breadth-first search in numpy.

Requires: a ``GridMap`` and goal cells. Provides:

- ``bfs_distances(grid, goals, connectivity)``: the step distance of every cell to each goal,
  shape ``(len(goals), grid.n_cells)``, ``-1`` where a goal cannot be reached (blocked cells
  included); 8-connected moves never cut a corner (as ``GridMap.adjacency``).
- ``BatchDistanceFields``: a ``DistanceFields`` (same ``to``/``steps`` API) filled in batches by
  ``prefetch(goals)``; ``field(goal)`` returns the row as a cheap int32 view (what the SIPP
  search indexes). A single goal that was not prefetched is computed by the plain BFS.

How: one bit per goal, 64 goals per machine word. The frontier of every goal is advanced at once
by OR-ing the padded grid shifted by the neighbour offsets; the level at which a cell is first
reached is accumulated in binary bit planes (plane k holds bit k of the distance), unpacked once
at the end. Each level costs a handful of whole-array word operations, whatever the number of
goals up to 64 per word.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from agents.robot.navigation.grid import Cell, DistanceFields, GridMap

_ALL = np.uint64(0xFFFF_FFFF_FFFF_FFFF)


class _Batch:
    """The distances of one batched BFS: ``table[row, i]`` for goal i, in the padded row space
    (``rows[cell_id]``), ``sentinel`` where unreachable or blocked."""

    def __init__(self, table: NDArray[np.uint8] | NDArray[np.uint16], rows: NDArray[np.int64],
                 sentinel: int, n_goals: int) -> None:
        self.table = table
        self.rows = rows
        self.sentinel = sentinel
        self.n_goals = n_goals
        self._by_goal: NDArray[np.int32] | None = None

    def field(self, i: int) -> NDArray[np.int32]:
        """Goal i's distances by cell id, int32, -1 where unreachable (a row of one table made
        for all goals of the batch at the first call)."""
        if self._by_goal is None:
            by_goal = self.table[self.rows, : self.n_goals].T.astype(np.int32)
            by_goal[by_goal == self.sentinel] = -1
            self._by_goal = by_goal
        row: NDArray[np.int32] = self._by_goal[i]
        return row


def _bit_bfs(grid: GridMap, goals: Sequence[Cell], connectivity: int) -> _Batch:
    if connectivity not in (4, 8):
        raise ValueError("connectivity must be 4 or 8")
    h, w = grid.height, grid.width
    n_goals = len(goals)
    words = max(1, (n_goals + 63) // 64)
    wp = w + 2  # one blocked column left and right, one blocked row above and below
    n_pad = (h + 2) * wp
    blocked = np.ones((h + 2, wp), dtype=bool)
    blocked[1:-1, 1:-1] = grid.occupied
    flat_blocked = blocked.ravel()
    lo, hi = wp + 1, n_pad - wp - 1  # the range that holds every real cell
    m = hi - lo
    allowed = np.zeros((m, words), dtype=np.uint64)  # free and not reached yet, per goal bit
    allowed[~flat_blocked[lo:hi]] = _ALL
    front = np.zeros((n_pad, words), dtype=np.uint64)
    back = np.zeros((n_pad, words), dtype=np.uint64)
    odd_goals = np.zeros(words, dtype=np.uint64)  # goals on cells with x + y odd
    for i, c in enumerate(goals):
        if not grid.is_free(c):
            continue
        p = (c[1] + 1) * wp + c[0] + 1
        bit = np.uint64(1 << (i % 64))
        front[p, i // 64] |= bit
        allowed[p - lo, i // 64] &= ~bit
        if (c[0] + c[1]) % 2:
            odd_goals[i // 64] |= bit
    shifts = [1, -1, wp, -wp]
    diag: list[tuple[int, NDArray[np.uint64]]] = []
    if connectivity == 8:
        free_w: NDArray[np.uint64] = np.where(flat_blocked, np.uint64(0), _ALL).astype(np.uint64)
        for dx in (1, -1):
            for dy in (1, -1):
                # v is reached from u = v - (dx, dy) if (v.x - dx, v.y) and (v.x, v.y - dy) are free
                corner = free_w[lo - dx:hi - dx] & free_w[lo - dy * wp:hi - dy * wp]
                diag.append((dx + dy * wp, corner[:, None]))
    # Bit k of a cell's distance d is the parity of #{m >= 1 : d >= m 2^k}, i.e. of the number of
    # levels L = m 2^k - 1 after which the cell was still unreached: XOR those "unreached" sets.
    # On a 4-connected grid bit 0 is the parity of the Manhattan distance (the grid is bipartite).
    k_first = 1 if connectivity == 4 else 0
    planes: list[NDArray[np.uint64]] = [np.zeros((m, words), dtype=np.uint64)]
    if connectivity == 8:
        planes[0] ^= allowed  # level 0
    level = 0
    while True:
        level += 1
        nb = back[lo:hi]
        np.bitwise_or(front[lo - shifts[0]:hi - shifts[0]], front[lo - shifts[1]:hi - shifts[1]], out=nb)
        for s in shifts[2:]:
            nb |= front[lo - s:hi - s]
        for s, corner in diag:
            nb |= front[lo - s:hi - s] & corner
        nb &= allowed
        if level % 4 == 0 and not nb.any():
            break  # (the levels since the last check reached nothing either)
        allowed ^= nb
        k = k_first
        while (level + 1) % (1 << k) == 0:
            while k >= len(planes):
                planes.append(np.zeros((m, words), dtype=np.uint64))
            planes[k] ^= allowed
            k += 1
        front, back = back, front
    if connectivity == 4:
        ys, xs = np.divmod(np.arange(lo, hi), wp)
        par = (xs + ys) % 2 == 0  # padded coordinates: parity of (x + 1) + (y + 1) = parity of x + y
        planes[0] = np.where(par[:, None], odd_goals[None, :], ~odd_goals[None, :])
    n_groups = max(1, -(-len(planes) // 8))
    zero = np.zeros((m, words), dtype=np.uint64)
    planes += [zero] * (8 * n_groups - len(planes))
    groups: list[NDArray[np.uint8]] = []
    for k0 in range(0, 8 * n_groups, 8):
        # 8 planes -> one uint64 per (cell, byte of goals): byte k = plane k; an 8x8 bit transpose
        # makes byte j the 8 distance bits of goal 8 q + j
        x = np.stack([p.view(np.uint8) for p in planes[k0:k0 + 8]], axis=-1).view(np.uint64)[..., 0]
        groups.append(_transpose8(np.ascontiguousarray(x)).view(np.uint8).reshape(m, words * 64))
    unreached = np.unpackbits(allowed.view(np.uint8), axis=1, bitorder="little")
    unreached[flat_blocked[lo:hi]] = 1
    table: NDArray[np.uint8] | NDArray[np.uint16]
    if n_groups == 1 and level < 255:
        table = groups[0]
        sentinel = 255
        unreached *= np.uint8(255)
        table |= unreached
    else:
        if level >= 65535:
            raise ValueError("grid too large for the batched BFS (distances beyond 65534 steps)")
        t16 = np.zeros((m, words * 64), dtype=np.uint16)
        for g, part in enumerate(groups[:2]):
            t16 |= part.astype(np.uint16) << np.uint16(8 * g)
        sentinel = 65535
        t16[unreached.astype(bool)] = sentinel
        table = t16
    ys, xs = np.divmod(np.arange(grid.n_cells), w)
    rows = (ys + 1) * wp + xs + 1 - lo
    return _Batch(table, rows, sentinel, n_goals)


def bfs_distances(grid: GridMap, goals: Sequence[Cell], connectivity: int) -> NDArray[np.int32]:
    """Step distances to each goal, shape ``(len(goals), grid.n_cells)``; -1 where unreachable."""
    out = np.full((len(goals), grid.n_cells), -1, dtype=np.int32)
    if not goals:
        return out
    batch = _bit_bfs(grid, goals, connectivity)
    for i, c in enumerate(goals):
        if grid.is_free(c):
            out[i] = batch.field(i)
    return out


def _transpose8(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Transpose the 8x8 bit matrix in each word, (byte i, bit j) -> (byte j, bit i), in place."""
    t = np.empty_like(x)
    for shift, mask in ((7, 0x00AA00AA00AA00AA), (14, 0x0000CCCC0000CCCC), (28, 0x00000000F0F0F0F0)):
        sh = np.uint64(shift)
        np.right_shift(x, sh, out=t)
        t ^= x
        t &= np.uint64(mask)
        x ^= t
        t <<= sh
        x ^= t
    return x


class BatchDistanceFields(DistanceFields):
    """``DistanceFields`` computed in batches (``prefetch``); single goals by the plain BFS."""

    def __init__(self, grid: GridMap, connectivity: int) -> None:
        super().__init__(grid, 4 if connectivity == 4 else 8)
        self._where: dict[int, tuple[_Batch, int]] = {}
        self._rows: dict[int, NDArray[np.int32]] = {}

    def prefetch(self, goals: Iterable[Cell]) -> None:
        """Compute the fields of all free ``goals`` not known yet, in one batched BFS."""
        todo: list[Cell] = []
        seen: set[int] = set()
        for c in goals:
            if not self.grid.is_free(c):
                continue
            gid = self.grid.cell_id(c)
            if gid not in self._where and gid not in self._cache and gid not in seen:
                seen.add(gid)
                todo.append(c)
        if not todo:
            return
        batch = _bit_bfs(self.grid, todo, self.connectivity)
        for i, c in enumerate(todo):
            self._where[self.grid.cell_id(c)] = (batch, i)

    def _row(self, gid: int) -> NDArray[np.int32] | None:
        row = self._rows.get(gid)
        if row is None:
            where = self._where.get(gid)
            if where is None:
                return None
            row = where[0].field(where[1])
            self._rows[gid] = row
        return row

    def field(self, goal: Cell) -> Sequence[int]:
        """Steps from every cell id to ``goal`` (-1: unreachable); a prefetched goal as an int32 view."""
        row = self._row(self.grid.cell_id(goal)) if self.grid.in_bounds(goal) else None
        if row is not None:
            return row.data  # a memoryview: indexing it gives Python ints, fast
        return self.to(goal)

    def steps(self, start: Cell, goal: Cell) -> int:
        """Shortest number of steps, -1 if unreachable."""
        if not self.grid.is_free(start) or not self.grid.in_bounds(goal):
            return -1
        return self.field(goal)[self.grid.cell_id(start)]

    def to(self, goal: Cell) -> list[int]:
        gid = self.grid.cell_id(goal)
        if gid not in self._cache and self.grid.in_bounds(goal):
            row = self._row(gid)
            if row is not None:
                self._cache[gid] = row.tolist()
        return super().to(goal)
