"""What a robot knows of the others: postures, paths, trajectories, predictions, presence.

Requires: the robot's id, the scenario (its boxes) and ``RobotParams``; the owner feeds it with
``note_*`` (the agent from its bus subscriptions; a test directly). Provides, for one robot:

- who is *moving* (alive, and its published path is for an unfinished leg) and who ranks higher
  (``Priority.key``: the leg that started first, then the tie-break);
- the inputs of grid planning: the higher-priority robots' timed paths and trajectories, and the
  robots standing still (idle, handling a part, dead) as obstacles; whether a goal dock is busy;
- steps C-E of the paper: which higher-priority robots nearby have not yet published their Q* for
  tick ``k`` (``missing_predictions``), ``wait_changed`` to sleep until that may have changed, and
  the NMPC's neighbour list (their Q* aligned with tick ``k``; robots standing still; lower-priority
  robots too close to get out of the way, along their own Q* of the tick before; the nearest point of each box
  nearby) — chosen by tick, not by what came in last, so the same run gives the same inputs on any machine
  (``prediction_of``, ``posture_before``, ``take_arrived``).

No bus here: the world is a cache the owner keeps current.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents.robot.navigation.nmpc import NeighbourPrediction
from agents.robot.navigator import OtherPath
from agents.robot.params import RobotParams
from bus.messages import PathMsg, Posture, PredictionMsg, Priority, RobotState, TrajectoryMsg
from fabcore.scenario import Box, Scenario

XY = tuple[float, float]
PREDICTION_HISTORY = 4  # ticks of Q* kept per robot (the NMPC reads this tick's or the one before)


@dataclass(frozen=True, kw_only=True)
class PlanInputs:
    """What grid planning of one leg needs to know of the others."""

    higher: tuple[OtherPath, ...]
    static_robots_xy_m: tuple[XY, ...]


class World:
    """One robot's view of the other robots (see the module docstring)."""

    def __init__(self, robot_id: str, scenario: Scenario, *, params: RobotParams, keep_m: float) -> None:
        """``keep_m``: the centre distance the NMPC keeps from a neighbour (δ + its safety margin)."""
        self.me = robot_id
        self.params = params
        self.keep_m = keep_m
        self.chassis_radius_m = scenario.robot_body.chassis_radius_m
        self.boxes: tuple[Box, ...] = tuple(scenario.obstacles())
        self.postures: dict[str, Posture] = {}
        self.paths: dict[str, PathMsg] = {}
        self.trajectories: dict[str, TrajectoryMsg] = {}
        self.predictions: dict[str, PredictionMsg] = {}  # the newest of each robot
        self._preds_by_k: dict[str, dict[int, PredictionMsg]] = {}  # the last PREDICTION_HISTORY ticks' of each
        self._earlier_postures: dict[str, Posture] = {}  # each robot's posture before its newest
        self._sources: list[Callable[[], None]] = []
        self.alive: set[str] = set()
        self.states: dict[str, RobotState] = {}  # the others' published states (the wait-for graph's edges)
        self._changed = asyncio.Event()

    # --- feeding ----------------------------------------------------------------------
    def add_source(self, take: Callable[[], None]) -> None:
        """``take`` notes every sample that has arrived and not been noted yet (a subscription's inbox, emptied
        without awaiting): ``take_arrived`` calls it."""
        self._sources.append(take)

    def take_arrived(self) -> None:
        """Note everything that has arrived before a tick's decision (the plant does the same with commands):
        a Q* already in the inbox counts, whichever task of the loop would have noted it first."""
        for take in self._sources:
            take()

    def note_posture(self, p: Posture) -> None:
        if p.robot_id != self.me:
            old = self.postures.get(p.robot_id)
            if old is not None and old.k < p.k:
                self._earlier_postures[p.robot_id] = old
            self.postures[p.robot_id] = p

    def note_path(self, p: PathMsg) -> None:
        if p.robot_id != self.me:
            self.paths[p.robot_id] = p
            self._changed.set()  # a leg began or ended: whom I wait for may change

    def note_trajectory(self, t: TrajectoryMsg) -> None:
        if t.robot_id != self.me:
            self.trajectories[t.robot_id] = t

    def note_prediction(self, q: PredictionMsg) -> None:
        if q.robot_id != self.me:
            self.predictions[q.robot_id] = q
            by_k = self._preds_by_k.setdefault(q.robot_id, {})
            by_k[q.k] = q
            for old in [k for k in by_k if k <= q.k - PREDICTION_HISTORY or k > q.k]:  # a restart begins anew
                del by_k[old]
            self._changed.set()

    def prediction_of(self, rid: str, k: int) -> PredictionMsg | None:
        """``rid``'s Q* of tick ``k``, else its newest of an earlier tick, else its newest: what a robot avoids
        at tick ``k`` does not depend on whether a later Q* has already come in (a deterministic run)."""
        by_k = self._preds_by_k.get(rid, {})
        if k in by_k:
            return by_k[k]
        earlier = [j for j in by_k if j < k]
        return by_k[max(earlier)] if earlier else self.predictions.get(rid)

    def posture_before(self, rid: str, k: int) -> Posture | None:
        """``rid``'s newest posture of a tick before ``k``: the plant published all of those before my own of
        tick ``k``, so every robot sees the same ones at tick ``k`` (of tick ``k`` itself some may still be on
        their way); its newest if it has none that old."""
        q = self.postures.get(rid)
        if q is not None and q.k >= k:
            earlier = self._earlier_postures.get(rid)
            if earlier is not None and earlier.k < k:
                return earlier
        return q

    def note_state(self, st: RobotState) -> None:
        if st.robot_id != self.me:
            self.states[st.robot_id] = st

    def note_alive(self, robot_id: str, alive: bool) -> None:
        if robot_id == self.me:
            return
        if alive:
            self.alive.add(robot_id)
        else:
            self.alive.discard(robot_id)
        self._changed.set()  # a robot gone is no longer waited for

    async def wait_changed(self, deadline: float) -> None:
        """Sleep until a path, prediction or presence changes, or the loop time ``deadline``."""
        self._changed.clear()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout_at(deadline):  # not wait_for: see bus/runtime.py, cancel-safe waits
                await self._changed.wait()

    # --- who ----------------------------------------------------------------------------
    def is_moving(self, rid: str) -> bool:
        """Alive, and its published path is for an unfinished leg."""
        p = self.paths.get(rid)
        return rid in self.alive and p is not None and p.task_id != "idle"

    def higher(self, me: Priority) -> list[str]:
        return [rid for rid, p in self.paths.items() if self.is_moving(rid) and p.priority.key() < me.key()]

    def _within(self, rid: str, xy: XY, radius_m: float) -> bool:
        q = self.postures.get(rid)
        return q is not None and math.hypot(q.x_m - xy[0], q.y_m - xy[1]) <= radius_m

    # --- planning -------------------------------------------------------------------------
    def busy_goal(self, goal_xy: XY) -> str | None:
        """A robot standing at (or just leaving) the goal dock: heading there would corner it."""
        for rid in sorted(self.postures):
            if rid in self.alive and self._within(rid, goal_xy, self.params.dock_clear_m):
                return rid
        return None

    def dead_near(self, goal_xy: XY) -> str | None:
        """A robot without liveliness whose last posture is at the goal (a dead robot's body on a dock)."""
        for rid in sorted(self.postures):
            if rid not in self.alive and self._within(rid, goal_xy, self.params.dock_clear_m):
                return rid
        return None

    def plan_inputs(self, me: Priority) -> PlanInputs:
        higher = []
        for rid in self.higher(me):
            p = self.paths[rid]
            tr = self.trajectories.get(rid)
            higher.append(OtherPath(robot_id=rid, t0_s=p.t0_s, dt_s=p.dt_s, cells=tuple(p.cells),
                                    trajectory_xy_m=np.asarray(tr.points_m) if tr else None,
                                    trajectory_t0_s=tr.t0_s if tr else None))
        static = tuple((q.x_m, q.y_m) for rid, q in sorted(self.postures.items()) if not self.is_moving(rid))
        return PlanInputs(higher=tuple(higher), static_robots_xy_m=static)

    # --- steps C-E ------------------------------------------------------------------------
    def missing_predictions(self, k: int, me: Priority, xy: XY) -> list[str]:
        """Higher-priority robots within the neighbour radius without a Q* for tick ``k`` yet."""
        return [rid for rid in self.higher(me)
                if self._within(rid, xy, self.params.neighbour_radius_m)
                and (rid not in self.predictions or self.predictions[rid].k < k)]

    def neighbours(self, k: int, me: Priority, xy: XY, *, k_higher: int | None = None) -> list[NeighbourPrediction]:
        """The NMPC's neighbours at tick ``k`` for a robot at ``xy`` with priority ``me``: a higher-priority robot
        along its Q* of tick ``k_higher`` (``k``: the paper's same tick; ``k - 1``: the previous one), a lower one
        in the ring along its Q* of tick ``k - 1`` at the newest, anyone where it stood before tick ``k`` — the
        same inputs however fast the others' samples came in. Who is higher and driving is read from the Q* of
        that tick itself (its priority), not from the published path: a leg that ends in tick ``k`` publishes its
        idle path after its Q* of ``k``, and whether that path has arrived when I solve tick ``k`` depends on the
        machine's load (the Q* before it has, whenever the path has: one session's samples arrive in order)."""
        out = []
        higher = set(self.higher(me))
        k_higher = k if k_higher is None else k_higher
        for rid in sorted(self.postures):
            q = self.posture_before(rid, k)
            assert q is not None
            dist = math.hypot(q.x_m - xy[0], q.y_m - xy[1])
            if dist > self.params.neighbour_radius_m:
                continue
            here = np.asarray([[q.x_m, q.y_m]])
            exact = self._preds_by_k.get(rid, {}).get(k_higher)
            if exact is not None and exact.priority.key() < me.key():
                out.append(NeighbourPrediction(robot_id=rid, xy_m=_from_tick(exact, k, here)))
            elif rid in higher and (pred := self.prediction_of(rid, k_higher)) is not None:
                # Driving with a higher priority and its Q* of that tick missing (it came too late): its newest.
                out.append(NeighbourPrediction(robot_id=rid, xy_m=_from_tick(pred, k, here)))
            elif (prev := self._preds_by_k.get(rid, {}).get(k - 1)) is not None:
                # It drove in tick k-1 (its Q* of that tick is in: it came before this tick's posture), whether or
                # not the idle path of a leg that ended since has arrived: higher then, along it; lower, along it
                # inside the ring, else it avoids me.
                if prev.priority.key() < me.key() or dist < self.params.safety_ring_m:
                    out.append(NeighbourPrediction(robot_id=rid, xy_m=_from_tick(prev, k, here)))
            elif not self.is_moving(rid):
                out.append(NeighbourPrediction(robot_id=rid, xy_m=here))
            elif dist < self.params.safety_ring_m:
                # Beyond the paper: a lower-priority robot this close may not get out of my way within its
                # acceleration limits, so I do not drive into where it is going either — along its own latest
                # Q* (of tick k-1 at best: it solves after me), or where it stands when that Q* is missing or
                # stale. (Avoiding only where it stands pinned a higher-priority robot beside a lower one that
                # was fleeing its predicted turn: both ran side by side below δ, CI seed 183621.)
                pred = self.prediction_of(rid, k - 1)
                fresh = pred is not None and k - self.params.ring_prediction_max_age_ticks <= pred.k <= k
                out.append(NeighbourPrediction(robot_id=rid, xy_m=_from_tick(pred, k, here) if pred and fresh
                                               else here))
        out.extend(self.box_points(xy))
        return out

    def box_points(self, xy: XY) -> list[NeighbourPrediction]:
        """Machines, stations and walls near ``xy`` as static NMPC neighbours: the point of each box nearest
        to the robot, moved into the box so that keeping ``keep_m`` from it keeps the chassis
        ``obstacle_clearance_m`` off the box's edge (docks stay reachable), with the box itself (the NMPC takes
        the point nearest to each stage of its own prediction). Beyond the paper: its NMPC only
        knew the other robot; without this a robot giving way can be pushed into a machine."""
        x, y = xy
        inset = self.keep_m - self.chassis_radius_m - self.params.obstacle_clearance_m
        out = []
        for b in self.boxes:
            px, py = min(max(x, b.x_min_m), b.x_max_m), min(max(y, b.y_min_m), b.y_max_m)
            d = math.hypot(px - x, py - y)
            if d > self.params.obstacle_radius_m or d < 1e-9:
                continue
            ux, uy = (px - x) / d, (py - y) / d
            box_id = getattr(b, "id", "wall")
            out.append(NeighbourPrediction(robot_id=f"box:{box_id}",
                                           xy_m=np.asarray([[px + inset * ux, py + inset * uy]]),
                                           box_rect_m=(b.x_min_m, b.y_min_m, b.x_max_m, b.y_max_m),
                                           box_inset_m=inset))
        return out


def _from_tick(pred: PredictionMsg, k: int, here: np.ndarray) -> np.ndarray:
    """``pred``'s positions aligned with tick ``k``: what is already past skipped; a prediction made for a later
    tick (this robot catching up after joining) used from its start; ``here`` if nothing is left."""
    pts = np.asarray([s[:2] for s in pred.states], dtype=float)[max(k - pred.k, 0):]
    return pts if len(pts) else here
