"""Loader for MovingAI benchmark files (``.map`` grids and ``.scen`` agent lists).

Requires: the files of the MovingAI MAPF benchmark (Sturtevant 2012; Stern et al. 2019).
``.map``: ``type octile``, ``height H``, ``width W``, ``map``, then H rows where ``.`` and ``G`` are
free and ``@ O T S W`` blocked. ``.scen``: ``version 1`` then
``bucket map width height start_x start_y goal_x goal_y optimal_length`` per agent.
Provides: ``load_map`` -> ``GridMap`` (cell ``(x, y)`` = column, row of the file) and
``load_scen`` -> list of ``ScenAgent``; the first k entries are the k-agent instance.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.robot.navigation.grid import Cell, GridMap

_FREE = frozenset(".G")
_BLOCKED = frozenset("@OTSW")


@dataclass(frozen=True)
class ScenAgent:
    """One line of a ``.scen`` file."""

    bucket: int
    map_name: str
    width: int
    height: int
    start: Cell
    goal: Cell
    optimal_length: float


def parse_map(text: str, *, source: str = "<text>") -> GridMap:
    """A grid from the text of a ``.map`` file. Raises ``ValueError`` naming the source on bad input."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line:
            continue
        if line == "map":
            break
        key, _, value = line.partition(" ")
        header[key] = value.strip()
    else:
        raise ValueError(f"{source}: no 'map' line")
    try:
        height, width = int(header["height"]), int(header["width"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"{source}: missing or bad height/width header") from e
    rows = [ln.rstrip("\r\n") for ln in lines[i:i + height]]
    if len(rows) != height or any(len(r) < width for r in rows):
        raise ValueError(f"{source}: expected {height} rows of {width} characters")
    occ = np.zeros((height, width), dtype=bool)
    for y, row in enumerate(rows):
        for x, ch in enumerate(row[:width]):
            if ch in _BLOCKED:
                occ[y, x] = True
            elif ch not in _FREE:
                raise ValueError(f"{source}: unknown terrain {ch!r} at row {y}, column {x}")
    return GridMap(occ, resolution_m=1.0)


def load_map(path: str | Path) -> GridMap:
    p = Path(path)
    return parse_map(p.read_text(), source=str(p))


def parse_scen(text: str, *, source: str = "<text>") -> list[ScenAgent]:
    """Agents of a ``.scen`` file, in file order."""
    out: list[ScenAgent] = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("version"):
            continue
        f = s.split()
        if len(f) != 9:
            raise ValueError(f"{source}:{n}: expected 9 fields, got {len(f)}")
        try:
            out.append(ScenAgent(
                bucket=int(f[0]), map_name=f[1], width=int(f[2]), height=int(f[3]),
                start=(int(f[4]), int(f[5])), goal=(int(f[6]), int(f[7])), optimal_length=float(f[8]),
            ))
        except ValueError as e:
            raise ValueError(f"{source}:{n}: {e}") from e
    return out


def load_scen(path: str | Path) -> list[ScenAgent]:
    p = Path(path)
    return parse_scen(p.read_text(), source=str(p))
