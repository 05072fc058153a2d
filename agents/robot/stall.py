"""The stall detector: who waits for whom, for what — and who gives way.

A robot whose goal (a dock, a parking spot) is taken by another robot publishes that in its ``RobotState``
(``waiting_for``: the robot in the way, ``waiting_on``: the place, ``waiting_since_s``: simulated time). Every
robot follows the others' states, so each one can build the whole cell's wait-for graph from the blackboard
alone (no coordinator, nothing that dies with a process). Pure functions here; ``agents/robot/agent.py``
acts on them:

- a robot that has waited ``StallParams.stall_s`` for the same place looks at the chain of waits starting at
  itself. A cycle through it (R3 waits for R2 at M2's dock, R2 waits for R3 at its parking spot) is a
  deadlock: the robot of the cycle that started waiting last (``vacating``: the one that came last gives way,
  as on the grid, where the robot that started first keeps its path) claims a free parking spot on the
  blackboard (``free_spots``, nearest first; a spot is a reserved resource like a dock) and drives there, then
  tries again; the others keep waiting;
- an idle robot that someone has waited for ``StallParams.nudge_s`` claims a free parking spot away from the
  waiter's goal and moves off to it (a robot parked too close to a dock no longer blocks it for good);
- a robot still waiting after ``StallParams.give_up_s`` (or in a cycle that nobody can resolve: no free
  spot) emits ``stall_unresolved`` naming the chain and gives the leg up: the run fails at once with the
  cycle in its events, never a silent stall.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from bus.messages import RobotState

XY = tuple[float, float]


@dataclass(frozen=True, kw_only=True)
class StallParams:
    """Spans in simulated seconds."""

    stall_s: float = 20.0  # waiting this long for the same place: look for a cycle, give way if it is mine
    nudge_s: float = 5.0  # an idle robot someone waits this long for moves off
    give_up_s: float = 240.0  # waiting this long in all: the stall is unresolved, the leg is given up
    check_every_s: float = 1.0  # how often an idle robot looks whether someone waits for it


@dataclass(frozen=True, kw_only=True)
class Wait:
    """One edge of the wait-for graph: ``robot_id`` waits for ``blocker`` to leave ``what``."""

    robot_id: str
    blocker: str
    what: str
    since_s: float
    goal_xy_m: XY | None = None


def wait_for_graph(states: Iterable[RobotState]) -> dict[str, Wait]:
    """The edges the robots' published states give (a robot waits for one robot at a time)."""
    out: dict[str, Wait] = {}
    for s in states:
        if s.waiting_for is not None and s.waiting_for != s.robot_id:
            out[s.robot_id] = Wait(robot_id=s.robot_id, blocker=s.waiting_for, what=s.waiting_on,
                                   since_s=s.waiting_since_s if s.waiting_since_s is not None else s.t_s,
                                   goal_xy_m=s.waiting_goal_m)
    return out


def chain_from(graph: Mapping[str, Wait], start: str) -> list[str]:
    """The robots met following the waits from ``start`` (``start`` first), up to the first repeat or a robot
    that waits for nobody."""
    seen: list[str] = [start]
    at = start
    while at in graph:
        nxt = graph[at].blocker
        if nxt in seen:
            seen.append(nxt)  # the repeat closes the chain: the cycle starts at its first occurrence
            break
        seen.append(nxt)
        at = nxt
    return seen


def cycle_through(graph: Mapping[str, Wait], robot_id: str) -> list[str] | None:
    """The wait cycle that ``robot_id`` is part of (each robot once, starting at ``robot_id``), else None."""
    chain = chain_from(graph, robot_id)
    if len(chain) >= 2 and chain[-1] == robot_id:
        return chain[:-1]
    return None


def vacating(graph: Mapping[str, Wait], cycle: Iterable[str]) -> str:
    """The robot of the cycle that gives way: the one that started waiting last (ties: the greatest id)."""
    return max(cycle, key=lambda r: (graph[r].since_s, r))


def describe(graph: Mapping[str, Wait], robots: Iterable[str]) -> str:
    """'R3 waits for R2 (M2's dock); R2 waits for R3 (R2's parking spot)'."""
    return "; ".join(f"{r} waits for {graph[r].blocker} ({graph[r].what})" for r in robots if r in graph)


def waiting_for_me(graph: Mapping[str, Wait], me: str, *, now_s: float, for_s: float) -> list[Wait]:
    """The robots that have waited at least ``for_s`` for ``me``."""
    return sorted((w for w in graph.values() if w.blocker == me and now_s - w.since_s >= for_s),
                  key=lambda w: (w.since_s, w.robot_id))


def free_spots(spots: Mapping[str, XY], *, here_xy: XY, occupied_xy: Iterable[XY], clear_m: float,
               avoid_xy: Iterable[XY] = ()) -> list[tuple[str, XY]]:
    """The parking spots (id -> position), nearest first, with no robot within ``clear_m`` of them (but me) and
    more than ``clear_m`` from every point of ``avoid_xy`` (the goals the others wait for); not the one I stand
    on. Free to the eye: the robot then claims one on the blackboard (agents/robot/docks.py) before it goes."""
    occupied = [o for o in occupied_xy if math.dist(o, here_xy) > 1e-9]
    avoid = list(avoid_xy)
    out: list[tuple[float, str, XY]] = []
    for name, xy in spots.items():
        if any(math.dist(xy, o) <= clear_m for o in occupied) or any(math.dist(xy, a) <= clear_m for a in avoid):
            continue
        d = math.dist(xy, here_xy)
        if d <= clear_m:
            continue  # where I stand already: moving there frees nothing
        out.append((d, name, xy))
    return [(name, xy) for _, name, xy in sorted(out)]


def free_spot(spots: Mapping[str, XY], *, here_xy: XY, occupied_xy: Iterable[XY], clear_m: float,
              avoid_xy: Iterable[XY] = ()) -> tuple[str, XY] | None:
    """The nearest of ``free_spots``; None: none is free."""
    got = free_spots(spots, here_xy=here_xy, occupied_xy=occupied_xy, clear_m=clear_m, avoid_xy=avoid_xy)
    return got[0] if got else None


def parking_spot_id(robot_id: str) -> str:
    """The id of a robot's own parking spot (its start): ``park-<robot id>``."""
    return f"park-{robot_id}"


def spot_name(spot_id: str, xy: XY) -> str:
    """'R1's parking spot (park-R1)' for ``park-R1``, 'holding spot hold-3-4 (1.40, 1.80)' for a holding spot."""
    if spot_id.startswith("park-"):
        return f"{spot_id[len('park-'):]}'s parking spot ({spot_id})"
    return f"holding spot {spot_id} ({xy[0]:.2f}, {xy[1]:.2f})"


def holding_spots(width_m: float, height_m: float, *, is_free: Callable[[float, float], bool],
                  keep_away_xy: Iterable[XY], keep_away_m: float, step_m: float = 0.4) -> dict[str, XY]:
    """Spots on the free floor where a robot can wait out of the way: a lattice of ``step_m`` (from half a step
    off the walls) of free points at least ``keep_away_m`` from every point of ``keep_away_xy`` (the docks), by
    id ``hold-<i>-<j>`` (the lattice indices)."""
    away = list(keep_away_xy)
    out: dict[str, XY] = {}
    nx, ny = int(width_m / step_m), int(height_m / step_m)
    for i in range(nx):
        for j in range(ny):
            xy = ((i + 0.5) * step_m, (j + 0.5) * step_m)
            if is_free(*xy) and all(math.dist(xy, a) >= keep_away_m for a in away):
                out[f"hold-{i}-{j}"] = xy
    return out
