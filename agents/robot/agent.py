"""The robot agent: bids for transport tasks, then plans and drives them.

Requires: an ``AgentContext`` for a robot of the scenario, the plant (postures, clock) and the
blackboard. Provides:

- bids (``robot/<id>/bid``): the marginal cost of appending the task to what the robot already
  holds — travel from where its queue ends to the pick-up plus pick-up to drop-off, on the grid,
  times ``cost_per_m`` (the paper: robot costs); awards accepted while the queue has room;
- execution, leg by leg (to pick-up, to drop-off, to its parking spot when idle):
  1. a space-time grid path against the higher-priority robots' paths on the blackboard
     (priority = the leg that started first, ties by a seeded random draw), robots standing
     still as obstacles; published on ``robot/<id>/path``;
  2. the long-term trajectory (Eq. 1-4) against their trajectories; ``robot/<id>/trajectory``;
  3. the NMPC (Eq. 5-13) every plant tick against the predictions of the higher-priority robots
     within its radius (for the same tick: the paper's steps A-F, the lower robot waits for the
     higher one's Q* of this tick); ``robot/<id>/prediction`` and ``robot/<id>/cmd``;
- pick-up/drop-off at the docking poses (pallet attach/detach through the plant), each step of
  the task record through the blackboard's acknowledged put; it executes a task only while the
  stored record names it (exactly-once);
- ``robot/<id>/state``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
from dataclasses import dataclass, field

import numpy as np

from agents.base import AgentContext
from agents.protocol import Bidder
from agents.robot.navigation.nmpc import NeighbourPrediction, Nmpc, NmpcParams, NmpcResult, NmpcStatus
from agents.robot.navigation.unicycle import UnicycleModel
from agents.robot.navigator import LegPlan, Navigator, OtherPath
from bus.messages import (
    PREDICTION_STANDING_STILL,
    Announce,
    AwardMsg,
    AwardReply,
    BidReply,
    PathMsg,
    Posture,
    PredictionMsg,
    Priority,
    RobotCmd,
    RobotState,
    TaskRecord,
    TrajectoryMsg,
)
from fabcore.errors import GoalBlocked, PlanningError
from fabcore.scenario import Robot

log = logging.getLogger("microfab.robot")

ARRIVE_TOL_M = 0.12
HANDLING_S = 1.0
REPLAN_PAUSE_S = 1.0
MAX_PLAN_ATTEMPTS = 600
QUEUE_PRICE_PER_S = 0.1
BACK_OUT_M = 0.35
STUCK_S = 15.0
SAFETY_RING_M = 0.8
DOCK_CLEAR_M = 0.8
OBSTACLE_CLEARANCE_M = 0.04
OBSTACLE_RADIUS_M = 0.6
PROGRESS_M = 0.1
GIVE_WAY_AFTER = 2
WAIT_AWAY_M = 1.2
SLOW_V_MPS = 0.02


class LegStuck(Exception):
    """The robot made no progress on its leg for STUCK_S simulated seconds."""


class LegAborted(Exception):
    """The leg's task is no longer this robot's (re-awarded elsewhere)."""


@dataclass
class Leg:
    goal_xy_m: tuple[float, float]
    purpose: str  # to_pickup | to_dropoff | parking
    task_id: str | None
    priority: Priority
    plan: LegPlan
    done: asyncio.Future[None]


@dataclass
class RobotAgent:
    ctx: AgentContext
    spec: Robot
    max_queue: int = 2
    queue: list[TaskRecord] = field(default_factory=list)
    current: TaskRecord | None = None
    status: str = "idle"
    leg: Leg | None = None
    posture: Posture | None = None
    odometer_m: float = 0.0
    solve_ms: list[float] = field(default_factory=list)
    _queue_changed: asyncio.Event = field(default_factory=asyncio.Event)
    _postures: dict[str, Posture] = field(default_factory=dict)
    _paths: dict[str, PathMsg] = field(default_factory=dict)
    _trajectories: dict[str, TrajectoryMsg] = field(default_factory=dict)
    _predictions: dict[str, PredictionMsg] = field(default_factory=dict)
    _wait_set_changed: asyncio.Event = field(default_factory=asyncio.Event)
    _alive: set[str] = field(default_factory=set)
    _active_sent: bool = False
    _pallet: str = "keep"

    def __post_init__(self) -> None:
        self.rid = self.spec.id
        self.nav = Navigator(self.ctx.scenario, self.rid)
        self.keys = self.ctx.bus.keys
        self.rng = random.Random(f"{self.ctx.settings.seed}-{self.rid}")
        self.tiebreak = self.rng.random()
        self.nmpc = Nmpc(UnicycleModel(), params=NmpcParams.from_scenario(self.ctx.scenario, self.rid,
                                                                          max_neighbours=3))
        self.park_xy_m = (self.spec.start.x_m, self.spec.start.y_m)

    # --- bidding --------------------------------------------------------------------
    def _queue_end_xy(self) -> tuple[float, float]:
        tasks = ([self.current] if self.current else []) + self.queue
        if tasks:
            d = self.ctx.scenario.dock(tasks[-1].target or "")
            return (d.x_m, d.y_m)
        if self.posture is not None:
            return (self.posture.x_m, self.posture.y_m)
        return self.park_xy_m

    def _busy_s(self, v_mps: float) -> float:
        """A rough estimate of the time until this robot's queue is done (straight-line legs)."""
        tasks = ([self.current] if self.current else []) + self.queue
        if not tasks:
            return 0.0
        here = (self.posture.x_m, self.posture.y_m) if self.posture else self.park_xy_m
        total = 0.0
        for t in tasks:
            a, b = self.ctx.scenario.dock(t.source or ""), self.ctx.scenario.dock(t.target or "")
            total += math.hypot(a.x_m - here[0], a.y_m - here[1]) + math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
            here = (b.x_m, b.y_m)
        return total / v_mps + 2 * HANDLING_S * len(tasks)

    async def on_bid(self, ann: Announce) -> BidReply:
        t = ann.task
        if t.kind != "transport" or t.source is None or t.target is None:
            return BidReply(auction_id=ann.auction_id, bidder=self.rid, reason="not a transport task")
        if len(self.queue) + (1 if self.current else 0) >= self.max_queue:
            return BidReply(auction_id=ann.auction_id, bidder=self.rid, reason="queue full")
        src, dst = self.ctx.scenario.dock(t.source), self.ctx.scenario.dock(t.target)
        start = self._queue_end_xy()
        d1 = await asyncio.to_thread(self.nav.grid_distance_m, start, (src.x_m, src.y_m))
        d2 = await asyncio.to_thread(self.nav.grid_distance_m, (src.x_m, src.y_m), (dst.x_m, dst.y_m))
        v = self.ctx.scenario.motion.v_desired_mps
        busy_s = self._busy_s(v)
        # The paper's robot cost (distance × cost per metre) plus a small price for the time the part
        # waits behind this robot's queue, so that work spreads over idle robots.
        cost = (d1 + d2) * self.spec.cost_per_m + QUEUE_PRICE_PER_S * busy_s
        return BidReply(auction_id=ann.auction_id, bidder=self.rid, cost=cost,
                        completion_s=self.ctx.clock.now_s + busy_s + (d1 + d2) / v + 2 * HANDLING_S,
                        detail={"to_pickup_m": d1, "carry_m": d2, "queue_s": busy_s})

    async def on_award(self, award: AwardMsg) -> AwardReply:
        if len(self.queue) + (1 if self.current else 0) >= self.max_queue:
            return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=False, reason="queue full")
        self.queue.append(award.task)
        self._queue_changed.set()
        self.publish_state()
        log.info("%s: won %s (%s -> %s) at %.2f", self.rid, award.task.task_id, award.task.source,
                 award.task.target, award.cost)
        return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=True)

    # --- the blackboard view of the others ------------------------------------------
    async def _follow_postures(self) -> None:
        async for r in self.ctx.bus.subscribe(self.keys.all_robots("posture"), Posture, mode="latest"):
            p = r.v
            if p.robot_id == self.rid:
                if self.posture is not None:
                    self.odometer_m += math.hypot(p.x_m - self.posture.x_m, p.y_m - self.posture.y_m)
                self.posture = p
                self._on_tick(p)
            else:
                self._postures[p.robot_id] = p

    async def _follow(self, leaf: str, model: type, into: dict) -> None:  # type: ignore[type-arg]
        async for r in self.ctx.bus.subscribe(self.keys.all_robots(leaf), model, mode="latest"):
            v = r.v
            if v.robot_id != self.rid:
                into[v.robot_id] = v
                if leaf in ("prediction", "path"):
                    # A new Q*, or a robot whose leg ended (idle path) or began: whoever waits for the
                    # higher-priority predictions of this tick re-checks whom it still waits for.
                    self._wait_set_changed.set()

    async def _follow_tasks(self) -> None:
        """Exactly-once: drop a queued task, or abort the way to a pick-up, once its record names another."""
        async for r in self.ctx.bus.subscribe(self.keys.all_tasks(), TaskRecord, mode="fifo"):
            rec = r.v
            if rec.assignee == self.rid or rec.kind != "transport":
                continue
            before = len(self.queue)
            self.queue = [t for t in self.queue if t.task_id != rec.task_id]
            if len(self.queue) != before:
                log.warning("%s: %s was re-awarded (%s); dropped from my queue", self.rid, rec.task_id, rec.assignee)
                self.publish_state()
            leg = self.leg
            if (self.current is not None and self.current.task_id == rec.task_id and leg is not None
                    and leg.purpose == "to_pickup" and not leg.done.done()):
                log.warning("%s: %s was re-awarded (%s); aborting the way to its pick-up", self.rid, rec.task_id,
                            rec.assignee)
                leg.done.set_exception(LegAborted())

    async def _follow_alive(self) -> None:
        async for key, alive in self.ctx.bus.watch_alive(self.keys.all_alive("robot")):
            rid = key.rsplit("/", 1)[-1]
            (self._alive.add if alive else self._alive.discard)(rid)
            self._wait_set_changed.set()  # a robot gone is no longer waited for

    def _is_moving(self, rid: str) -> bool:
        """A robot counts as moving if it is alive and its published path is for an unfinished leg."""
        p = self._paths.get(rid)
        return rid in self._alive and p is not None and p.task_id != "idle"

    def _higher(self, me: Priority) -> list[str]:
        return [rid for rid, p in self._paths.items() if self._is_moving(rid) and p.priority.key() < me.key()]

    # --- planning -------------------------------------------------------------------
    def _priority(self) -> Priority:
        return Priority(started_s=self.ctx.clock.now_s, tiebreak=self.tiebreak, robot_id=self.rid)

    async def _plan(self, goal_xy: tuple[float, float], prio: Priority) -> LegPlan:
        assert self.posture is not None
        for rid, q in self._postures.items():
            # A dock someone stands at or is just leaving is busy: heading for it would corner the robot
            # that leaves (the NMPC avoids robots, not machines). Wait until it is clear.
            if rid in self._alive and math.hypot(q.x_m - goal_xy[0], q.y_m - goal_xy[1]) < DOCK_CLEAR_M:
                raise GoalBlocked(f"goal {goal_xy} is busy: robot {rid} is within {DOCK_CLEAR_M} m of it")
        higher = []
        for rid in self._higher(prio):
            p = self._paths[rid]
            tr = self._trajectories.get(rid)
            higher.append(OtherPath(robot_id=rid, t0_s=p.t0_s, dt_s=p.dt_s, cells=tuple(p.cells),
                                    trajectory_xy_m=np.asarray(tr.points_m) if tr else None,
                                    trajectory_t0_s=tr.t0_s if tr else None))
        # Robots standing still (idle, handling a part, or dead) are obstacles — also on my goal: then the
        # plan fails and is retried until the dock is free.
        static = [(q.x_m, q.y_m) for rid, q in self._postures.items() if not self._is_moving(rid)]
        start = (self.posture.x_m, self.posture.y_m)
        return await asyncio.to_thread(self.nav.plan_leg, start_xy_m=start, goal_xy_m=goal_xy,
                                       t0_s=self.ctx.clock.now_s, higher=higher, static_robots_xy_m=static)

    def _publish_plan(self, plan: LegPlan, prio: Priority, task_id: str | None) -> None:
        g = self.nav.grid
        self.ctx.bb.put(self.keys.path(self.rid), PathMsg(
            robot_id=self.rid, priority=prio, task_id=task_id, t0_s=plan.t0_s, dt_s=plan.path.dt_s,
            resolution_m=g.resolution_m, cells=list(plan.path.cells),
            waypoints_m=[g.cell_to_world(c) for c in plan.path.cells]))
        if plan.trajectory_xy_m is not None and plan.trajectory_v_mps is not None:
            self.ctx.bb.put(self.keys.trajectory(self.rid), TrajectoryMsg(
                robot_id=self.rid, priority=prio, t0_s=plan.t0_s, dt_s=plan.path.dt_s,
                points_m=[(float(x), float(y)) for x, y in plan.trajectory_xy_m],
                velocities_mps=[(float(x), float(y)) for x, y in plan.trajectory_v_mps]))

    def _publish_idle_path(self) -> None:
        if self.posture is None:
            return
        c = self.nav.cell_of(self.posture.x_m, self.posture.y_m)
        g = self.nav.grid
        self.ctx.bb.put(self.keys.path(self.rid), PathMsg(
            robot_id=self.rid, priority=self._priority(), task_id="idle", t0_s=self.ctx.clock.now_s,
            dt_s=self.nav.dt_s, resolution_m=g.resolution_m, cells=[c], waypoints_m=[g.cell_to_world(c)]))

    def _near(self, xy: tuple[float, float], radius_m: float) -> bool:
        assert self.posture is not None
        return math.hypot(xy[0] - self.posture.x_m, xy[1] - self.posture.y_m) < radius_m

    def _on_a_dock(self) -> bool:
        assert self.posture is not None
        return any(math.hypot(d.dock.x_m - self.posture.x_m, d.dock.y_m - self.posture.y_m) < 2 * ARRIVE_TOL_M
                   for d in [*self.ctx.scenario.machines, *self.ctx.scenario.stations])

    def _backing_out(self, waypoints: np.ndarray) -> np.ndarray:
        """Leaving a dock (facing its machine) the robot first backs out straight, as a real one would: the
        NMPC knows robots, not machines, and a forward arc out of a dock would graze the machine."""
        assert self.posture is not None
        p = self.posture
        if not self._on_a_dock():
            return waypoints
        here = np.array([p.x_m, p.y_m])
        back = here - BACK_OUT_M * np.array([math.cos(p.yaw_rad), math.sin(p.yaw_rad)])
        if not self.nav.is_free_xy(float(back[0]), float(back[1])):
            return waypoints
        rest = np.asarray(waypoints, dtype=float)
        j = int(np.argmin(np.linalg.norm(rest - back, axis=1)))
        tail = rest[j + 1:] if j + 1 < len(rest) else rest[-1:]
        return np.vstack([here, back, tail])

    async def drive_to(self, goal_xy: tuple[float, float], purpose: str, task_id: str | None, *,
                       priority: Priority | None = None) -> None:
        prio = priority or self._priority()
        self.status = purpose
        self.publish_state()
        for attempt in range(1, MAX_PLAN_ATTEMPTS + 1):
            try:
                plan = await self._plan(goal_xy, prio)
                break
            except PlanningError as err:
                if attempt == 1 or attempt % 10 == 0:
                    log.warning("%s: no path to %s yet (%s); retrying", self.rid, goal_xy, err)
                if (isinstance(err, GoalBlocked) and attempt == GIVE_WAY_AFTER and purpose != "parking"
                        and (self._on_a_dock() or self._near(goal_xy, WAIT_AWAY_M))):
                    # The dock I want is taken and I stand on a dock someone may want, or close to the one I
                    # want (in the way of whoever leaves it): clear the area (go to my parking spot), then
                    # try again — this breaks dock-swap and dock-approach deadlocks.
                    log.info("%s: giving way: leaving the dock for my parking spot", self.rid)
                    await self.drive_to(self.park_xy_m, "parking", task_id)
                    self.status = purpose
                await self.ctx.clock.sleep(REPLAN_PAUSE_S)
        else:
            raise PlanningError(f"{self.rid}: no path to {goal_xy} after {MAX_PLAN_ATTEMPTS} attempts")
        if not plan.note.startswith("trajectory optimised"):
            self.ctx.emit("trajopt_fallback", robot_id=self.rid, note=plan.note)
        self._publish_plan(plan, prio, task_id)
        self.nmpc.set_path(self._backing_out(plan.waypoints_xy_m))
        self.nmpc.reset(v_mps=0.0)  # the leg's first tick commands a stand-still (joining the lock-step)
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.leg = Leg(goal_xy_m=goal_xy, purpose=purpose, task_id=task_id, priority=prio, plan=plan, done=done)
        if self.posture is not None:
            # My path is out from this tick on, but this tick I stood still without a solve: say so, or a
            # lower-priority robot that already sees the path waits for a Q* of this tick that never comes.
            self._publish_standing_still(self.posture, self.leg)
        self._progress = (self.ctx.clock.now_s, self.posture.x_m if self.posture else 0.0,
                          self.posture.y_m if self.posture else 0.0)
        self.ctx.emit("leg_start", robot_id=self.rid, purpose=purpose, task_id=task_id or "",
                      plan_ms=plan.plan_s * 1e3, trajopt_ms=plan.trajopt_s * 1e3, steps=len(plan.path.cells))
        try:
            await done
        except LegStuck:
            # No progress for a while (blocked by others, or wedged): replan from here, keeping the priority.
            self.leg = None
            self._publish_idle_path()
            self.ctx.emit("leg_stuck", robot_id=self.rid, purpose=purpose, task_id=task_id or "")
            log.warning("%s: no progress on the way to %s for %.0f s; replanning", self.rid, goal_xy, STUCK_S)
            await self.ctx.clock.sleep(REPLAN_PAUSE_S)
            await self.drive_to(goal_xy, purpose, task_id, priority=prio)
            return
        except LegAborted:
            self.leg = None
            self._publish_idle_path()
            raise
        self.leg = None
        self._publish_idle_path()  # standing still until the next leg: an obstacle for the others
        self.ctx.emit("leg_end", robot_id=self.rid, purpose=purpose, task_id=task_id or "")

    # --- the control loop: one NMPC step per plant tick ---------------------------------
    def _on_tick(self, p: Posture) -> None:
        if self._tick_task is not None and not self._tick_task.done():
            # Still computing the previous tick (real-time mode, or the plant ran on while this robot was
            # not in its wait set): keep the newest posture and answer it as soon as the tick is done, so
            # that no tick the plant waits for is left unanswered.
            self._skipped_ticks += 1
            self._pending = p
            return
        self._tick_task = asyncio.get_running_loop().create_task(self._tick(p))
        self._tick_task.add_done_callback(self._tick_done)

    def _tick_done(self, t: asyncio.Task[None]) -> None:
        if not t.cancelled() and t.exception() is not None:
            log.error("%s: control tick failed: %r", self.rid, t.exception())
        pending, self._pending = self._pending, None
        if pending is not None and not t.cancelled():
            self._on_tick(pending)

    def _publish_standing_still(self, p: Posture, leg: Leg) -> None:
        """A Q* of "here" for tick ``p.k``, for a tick this robot stands still without a solve."""
        self._publish_prediction(p, leg, [(p.x_m, p.y_m, p.yaw_rad)] * (self.nmpc.params.horizon_steps + 1),
                                 solve_ms=0.0, status=PREDICTION_STANDING_STILL)

    def _publish_prediction(self, p: Posture, leg: Leg, states: list[tuple[float, float, float]], *,
                            solve_ms: float, status: str) -> None:
        """This tick's Q* (x, y, yaw over the horizon), for the lower-priority robots nearby."""
        self.ctx.bus.put(self.keys.prediction(self.rid), block=True, msg=PredictionMsg(
            robot_id=self.rid, priority=leg.priority, k=p.k, t0_s=p.t_s, dtau_s=self.nmpc.params.dtau_s,
            states=states, solve_ms=solve_ms, solver_status=status))

    _tick_task: asyncio.Task[None] | None = None
    _skipped_ticks: int = 0
    _progress: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _pending: Posture | None = None

    def _neighbours(self, k: int, me: Priority) -> list[NeighbourPrediction]:
        assert self.posture is not None
        out = []
        radius = self.ctx.scenario.motion.neighbour_radius_m
        higher = set(self._higher(me))
        for rid, q in self._postures.items():
            if math.hypot(q.x_m - self.posture.x_m, q.y_m - self.posture.y_m) > radius:
                continue
            pred = self._predictions.get(rid)
            if rid in higher and pred is not None:
                # Aligned with this tick: skip what is already past; a prediction made for a later tick
                # (this robot is catching up after joining) is used from its start.
                xy = np.asarray([s[:2] for s in pred.states], dtype=float)[max(k - pred.k, 0):]
                if len(xy) == 0:
                    xy = np.asarray([[q.x_m, q.y_m]])
                out.append(NeighbourPrediction(robot_id=rid, xy_m=xy))
            elif not self._is_moving(rid):
                out.append(NeighbourPrediction(robot_id=rid, xy_m=np.asarray([[q.x_m, q.y_m]])))
            elif math.hypot(q.x_m - self.posture.x_m, q.y_m - self.posture.y_m) < SAFETY_RING_M:
                # Beyond the paper: a lower-priority robot this close may not be able to get out of my way
                # within its acceleration limits (e.g. when I back out of a dock towards it), so I do not
                # drive into where it stands either.
                out.append(NeighbourPrediction(robot_id=rid, xy_m=np.asarray([[q.x_m, q.y_m]])))
        out.extend(self._obstacle_points())
        return out

    def _obstacle_points(self) -> list[NeighbourPrediction]:
        """Machines, stations and walls near the robot as static 'neighbours' for the NMPC: the point of each
        box nearest to the robot, moved into the box so that keeping δ + margin from it keeps the chassis
        OBSTACLE_CLEARANCE_M off the box's edge (docks stay reachable). Beyond the paper: its NMPC only
        knew the other robot; without this a robot giving way can be pushed into a machine."""
        assert self.posture is not None
        x, y = self.posture.x_m, self.posture.y_m
        keep = self.nmpc.params.delta_m + self.nmpc.params.safety_margin_m
        inset = keep - self.ctx.scenario.robot_body.chassis_radius_m - OBSTACLE_CLEARANCE_M
        out = []
        for b in self.ctx.scenario.obstacles():
            px, py = min(max(x, b.x_min_m), b.x_max_m), min(max(y, b.y_min_m), b.y_max_m)
            d = math.hypot(px - x, py - y)
            if d > OBSTACLE_RADIUS_M or d < 1e-9:
                continue
            ux, uy = (px - x) / d, (py - y) / d
            out.append(NeighbourPrediction(robot_id=f"box:{b.id}",  # type: ignore[attr-defined]
                                           xy_m=np.asarray([[px + inset * ux, py + inset * uy]])))
        return out

    async def _await_higher_predictions(self, k: int, me: Priority) -> list[str]:
        """Steps C-E: wait (bounded) for this tick's Q* of the higher-priority robots nearby; returns
        those still missing when the bound ran out (empty when all arrived)."""
        assert self.posture is not None
        radius = self.ctx.scenario.motion.neighbour_radius_m
        loop = asyncio.get_running_loop()
        t_end = loop.time() + 1.0
        while True:
            missing = [rid for rid in self._higher(me)
                       if rid in self._postures
                       and math.hypot(self._postures[rid].x_m - self.posture.x_m,
                                      self._postures[rid].y_m - self.posture.y_m) <= radius
                       and (self._predictions.get(rid) is None or self._predictions[rid].k < k)]
            if not missing or loop.time() >= t_end:
                return missing
            self._wait_set_changed.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(t_end):  # not wait_for: see bus/runtime.py, cancel-safe waits
                    await self._wait_set_changed.wait()

    async def _tick(self, p: Posture) -> None:
        t0 = asyncio.get_running_loop().time()
        try:
            await self._tick_inner(p)
        finally:
            took = asyncio.get_running_loop().time() - t0
            if took > 1.0:
                log.warning("%s: tick %d took %.2f s of wall time", self.rid, p.k, took)

    async def _tick_inner(self, p: Posture) -> None:
        leg = self.leg
        pallet, self._pallet = self._pallet, "keep"
        if leg is None:
            if self._active_sent or pallet != "keep":
                self.ctx.bus.put(self.keys.cmd(self.rid), RobotCmd(robot_id=self.rid, k=p.k, v_mps=0.0,
                                                                   omega_radps=0.0, pallet=pallet, active=False),
                                 block=True)
                self._active_sent = False
            return
        if not self._active_sent:
            # Join the lock-step wait set first, standing still for this tick: from the next tick on the
            # plant waits for every command of this leg, so each command lasts exactly one tick. My path
            # is already out, so lower-priority robots nearby wait for my Q* of this tick: it is "here".
            self._publish_standing_still(p, leg)
            self.ctx.bus.put(self.keys.cmd(self.rid), RobotCmd(robot_id=self.rid, k=p.k, v_mps=0.0, omega_radps=0.0,
                                                               pallet=pallet, active=True), block=True)
            self._active_sent = True
            return
        t_wait = asyncio.get_running_loop().time()
        missing = await self._await_higher_predictions(p.k, leg.priority)
        waited = asyncio.get_running_loop().time() - t_wait
        if missing:
            last = {rid: (self._predictions[rid].k if rid in self._predictions else None) for rid in missing}
            log.warning("%s: waited %.2f s at k=%d; no Q* of this tick from %s (their last: %s); going on "
                        "with what I have", self.rid, waited, p.k, missing, last)
        nbs = self._neighbours(p.k, leg.priority)
        res: NmpcResult = await asyncio.to_thread(self.nmpc.step, p.x_m, p.y_m, p.yaw_rad, neighbours=nbs)
        self.solve_ms.append(res.solve_time_s * 1e3)
        if res.status is NmpcStatus.FAILED_BRAKING:
            self.ctx.emit("solver_failure", robot_id=self.rid, status=res.solver_status, message=res.message)
        self._publish_prediction(p, leg, [(float(s[0]), float(s[1]), float(s[2])) for s in res.predicted_states],
                                 solve_ms=res.solve_time_s * 1e3, status=res.status.value)
        t_prog, x_prog, y_prog = self._progress
        if math.hypot(p.x_m - x_prog, p.y_m - y_prog) > PROGRESS_M:
            self._progress = (p.t_s, p.x_m, p.y_m)
        elif p.t_s - t_prog > STUCK_S and not leg.done.done():
            leg.done.set_exception(LegStuck())
        dist_goal = math.hypot(p.x_m - leg.goal_xy_m[0], p.y_m - leg.goal_xy_m[1])
        arrived = dist_goal < ARRIVE_TOL_M and abs(p.v_mps) < 0.05 and abs(res.v_mps) < 0.05
        v, om = (0.0, 0.0) if arrived else (res.v_mps, res.omega_radps)
        if arrived:
            self.nmpc.reset()
        else:
            self.nmpc.note_applied(v, om)
        self.ctx.bus.put(self.keys.cmd(self.rid), RobotCmd(robot_id=self.rid, k=p.k, v_mps=v, omega_radps=om,
                                                           pallet=pallet, active=True), block=True)
        self._active_sent = True
        if arrived and not leg.done.done():
            leg.done.set_result(None)

    async def _hold(self, duration_s: float, pallet: str) -> None:
        """Stand still for ``duration_s`` (out of the lock-step wait) and attach/detach the pallet."""
        self._pallet = pallet
        await self.ctx.clock.sleep(duration_s)

    # --- tasks ----------------------------------------------------------------------
    async def _record(self, task: TaskRecord, status: str) -> TaskRecord:
        rec = task.model_copy(update={"status": status, "assignee": self.rid,
                                      "history": [*task.history, (self.ctx.clock.now_s, status, self.rid)]})
        await self.ctx.bb.put_acked(self.keys.task(task.task_id), rec)
        return rec

    async def _still_mine(self, task: TaskRecord) -> TaskRecord | None:
        """The stored record if it still names this robot (exactly-once), else None."""
        got = await self.ctx.bb.get(self.keys.task(task.task_id), TaskRecord)
        if got is not None and got.v.assignee == self.rid and got.v.status in ("awarded", "picked_up"):
            return got.v
        return None

    async def execute(self) -> None:
        await self.ctx.clock.wait_started()
        while self.posture is None:
            await self.ctx.clock.wait_tick()
        self._publish_idle_path()
        # A robot (re)starting on a dock — e.g. restarted after a crash — clears it first.
        parked = not self._on_a_dock()
        while True:
            if not self.queue:
                if not parked and math.hypot(self.posture.x_m - self.park_xy_m[0],
                                             self.posture.y_m - self.park_xy_m[1]) > ARRIVE_TOL_M:
                    await self.drive_to(self.park_xy_m, "parking", None)
                parked = True
                self.status = "idle"
                self._publish_idle_path()
                self.publish_state()
                self._queue_changed.clear()
                while not self.queue:
                    await self._queue_changed.wait()
                    self._queue_changed.clear()
            task = self.queue.pop(0)
            self.current = task
            parked = False
            if not await self._still_mine(task):
                log.warning("%s: %s is no longer mine; skipping", self.rid, task.task_id)
                self.current = None
                continue
            src = self.ctx.scenario.dock(task.source or "")
            dst = self.ctx.scenario.dock(task.target or "")
            try:
                await self.drive_to((src.x_m, src.y_m), "to_pickup", task.task_id)
            except LegAborted:
                self.current = None
                continue
            stored = await self._still_mine(task)
            if stored is None:
                log.warning("%s: %s was reassigned while I drove to it; dropping it", self.rid, task.task_id)
                self.current = None
                continue
            task = stored
            self.status = "loading"
            self.publish_state()
            await self._hold(HANDLING_S, "attach")
            task = await self._record(task, "picked_up")
            await self.drive_to((dst.x_m, dst.y_m), "to_dropoff", task.task_id)
            self.status = "unloading"
            self.publish_state()
            await self._hold(HANDLING_S, "detach")
            await self._record(task, "delivered")
            self.current = None
            self.publish_state()

    def publish_state(self) -> None:
        self.ctx.bb.put(self.keys.state("robot", self.rid), RobotState(
            robot_id=self.rid, status=self.status, task_id=self.current.task_id if self.current else None,  # type: ignore[arg-type]
            queue=[t.task_id for t in self.queue], t_s=self.ctx.clock.now_s, odometer_m=self.odometer_m))

    async def run(self) -> None:
        Bidder(self.ctx.bus, kind="robot", agent_id=self.rid, on_bid=self.on_bid, on_award=self.on_award).serve()
        self.publish_state()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._follow_postures())
                tg.create_task(self._follow("path", PathMsg, self._paths))
                tg.create_task(self._follow("trajectory", TrajectoryMsg, self._trajectories))
                tg.create_task(self._follow("prediction", PredictionMsg, self._predictions))
                tg.create_task(self._follow_alive())
                tg.create_task(self._follow_tasks())
                tg.create_task(self.execute())
        finally:
            # A control tick in flight must not outlive the agent: its put would meet a closed session.
            tick, self._pending = self._tick_task, None
            if tick is not None and not tick.done():
                tick.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await tick

