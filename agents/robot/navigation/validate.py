"""Conflict checks for a set of timed grid paths.

Requires: one path per robot, each a ``TimedPath`` or a sequence of cells ``(x, y)``, one per step
on a common clock (step 0 = now). A robot is at its first cell before and parked at its last cell
after its path.
Provides: ``find_conflicts`` listing every conflict per robot pair and step:

- ``vertex``: two robots in the same cell at the same step,
- ``swap``: two robots exchange their cells between step k and k+1,
- ``cross``: two diagonal moves that cross each other between k and k+1 (8-connected only),
- ``distance``: cell centres closer than ``delta_m`` at a step (without being a vertex conflict).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from agents.robot.navigation.grid import Cell, TimedPath

ConflictKind = Literal["vertex", "swap", "cross", "distance"]


@dataclass(frozen=True)
class Conflict:
    """``agents[0] < agents[1]``; ``step`` is k (for swap/cross: the move from k to k+1)."""

    kind: ConflictKind
    agents: tuple[int, int]
    step: int
    cells: tuple[Cell, Cell]


def _as_cells(p: TimedPath | Sequence[Cell] | None) -> list[Cell] | None:
    if p is None:
        return None
    cells = p.cells if isinstance(p, TimedPath) else p
    return [(int(c[0]), int(c[1])) for c in cells]


def find_conflicts(
    paths: Sequence[TimedPath | Sequence[Cell] | None],
    *,
    delta_m: float = 0.0,
    resolution_m: float = 1.0,
    max_conflicts: int | None = None,
) -> list[Conflict]:
    """Every conflict among ``paths`` (``None`` entries are skipped), sorted by step.

    ``delta_m`` is the safe centre distance; cells are ``resolution_m`` apart. Stops after
    ``max_conflicts`` if given.
    """
    cells = [_as_cells(p) for p in paths]
    idx = [i for i, c in enumerate(cells) if c]
    out: list[Conflict] = []
    if len(idx) < 2:
        return out
    horizon = max(len(cells[i]) for i in idx)  # type: ignore[arg-type]

    def at(i: int, k: int) -> Cell:
        c = cells[i]
        assert c is not None
        return c[k] if k < len(c) else c[-1]

    def full() -> bool:
        return max_conflicts is not None and len(out) >= max_conflicts

    for k in range(horizon):
        occ: dict[Cell, int] = {}
        for i in idx:
            c = at(i, k)
            j = occ.get(c)
            if j is None:
                occ[c] = i
            else:
                out.append(Conflict("vertex", (min(i, j), max(i, j)), k, (c, c)))
                if full():
                    return out
        if k + 1 >= horizon:
            break
        moves: dict[tuple[Cell, Cell], int] = {}
        for i in idx:
            a, b = at(i, k), at(i, k + 1)
            if a != b:
                moves[(a, b)] = i
        for (a, b), i in moves.items():
            j = moves.get((b, a))
            if j is not None and i < j:
                out.append(Conflict("swap", (i, j), k, (a, b)))
                if full():
                    return out
            if a[0] != b[0] and a[1] != b[1]:  # diagonal: the crossing diagonal of the same square
                c1, c2 = (b[0], a[1]), (a[0], b[1])
                for m in ((c1, c2), (c2, c1)):
                    j = moves.get(m)
                    if j is not None and i < j:
                        out.append(Conflict("cross", (i, j), k, (a, b)))
                        if full():
                            return out
    if delta_m > 0.0:
        r = delta_m / resolution_m
        pos = np.empty((horizon, len(idx), 2), dtype=float)
        for n, i in enumerate(idx):
            arr = np.asarray(cells[i], dtype=float)
            pos[: len(arr), n] = arr
            pos[len(arr):, n] = arr[-1]
        iu, ju = np.triu_indices(len(idx), k=1)
        chunk = max(1, 2_000_000 // max(1, len(iu)))
        for k0 in range(0, horizon, chunk):
            p = pos[k0:k0 + chunk]
            d = p[:, iu, :] - p[:, ju, :]
            d2 = np.einsum("kpc,kpc->kp", d, d)
            ks, ps = np.nonzero((d2 < r * r) & (d2 > 0.0))
            for k, pi in zip(ks.tolist(), ps.tolist(), strict=True):
                i, j = idx[iu[pi]], idx[ju[pi]]
                out.append(Conflict("distance", (i, j), k0 + k, (at(i, k0 + k), at(j, k0 + k))))
                if full():
                    return sorted(out, key=lambda c: c.step)
    out.sort(key=lambda c: c.step)
    return out


def count_conflicts(paths: Sequence[TimedPath | Sequence[Cell] | None], *, delta_m: float = 0.0,
                    resolution_m: float = 1.0) -> dict[str, int]:
    """Number of conflicts of each kind plus ``total``."""
    counts = {"vertex": 0, "swap": 0, "cross": 0, "distance": 0}
    for c in find_conflicts(paths, delta_m=delta_m, resolution_m=resolution_m):
        counts[c.kind] += 1
    counts["total"] = sum(counts.values())
    return counts
