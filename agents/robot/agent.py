"""The robot agent: bids for transport tasks, then plans and drives them, leg by leg.

Requires: an ``AgentContext`` for a robot of the scenario (bus, blackboard, scenario, the plant's
clock), and a ``Drivetrain`` (default: the plant over the bus). Provides:

- bids and awards (``robot/<id>/bid``, ``robot/<id>/award``), priced by ``bidding.Pricer``;
- task execution: for each task held, a leg to the pick-up, loading, a leg to the drop-off,
  unloading; to its parking spot when idle. Each leg: a space-time grid path against the
  higher-priority robots' paths (``robot/<id>/path``), the long-term trajectory
  (``robot/<id>/trajectory``), then ``leg.drive`` — the steps-A-F loop with the NMPC
  (``robot/<id>/prediction``, ``robot/<id>/cmd``);
- exactly-once: every step of a task record through the blackboard's acknowledged put, and a task
  is executed only while the stored record names this robot; ``robot/<id>/state``.

What it knows of the other robots lives in ``world.World``, fed here from the bus.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import random
from collections.abc import AsyncIterator, Callable
from typing import Literal, TypeVar

import numpy as np
from pydantic import BaseModel

from agents.base import AgentContext, Hold
from agents.protocol import Bidder
from agents.robot.bidding import Pricer
from agents.robot.docks import UNKNOWN_HOLDER, DockClaims
from agents.robot.drivetrain import BusDrivetrain, Drivetrain, Pallet
from agents.robot.leg import Leg, LegOutcome, back_out_waypoints, drive
from agents.robot.navigation.nmpc import Nmpc, NmpcParams, NmpcResult, NmpcStatus
from agents.robot.navigation.unicycle import UnicycleModel
from agents.robot.navigator import LegPlan, Navigator
from agents.robot.params import RobotParams
from agents.robot.stall import (
    StallParams,
    Wait,
    chain_from,
    cycle_through,
    describe,
    free_spots,
    holding_spots,
    parking_spot_id,
    spot_name,
    vacating,
    wait_for_graph,
    waiting_for_me,
)
from agents.robot.world import PlanInputs, World
from bus.keys import Key
from bus.messages import (
    Announce,
    AwardMsg,
    AwardReply,
    BidReply,
    PathMsg,
    Posture,
    PredictionMsg,
    Priority,
    RobotState,
    RobotStatus,
    TaskRecord,
    TaskStatus,
    TrajectoryMsg,
)
from bus.protocol import Mode, Subscription
from bus.samples import Received
from fabcore.errors import BlackboardError, BlackboardUnavailable, BusTimeout, GoalBlocked, PlanningError
from fabcore.scenario import Machine, Robot, Station

log = logging.getLogger("microfab.robot")
M = TypeVar("M", bound=BaseModel)
_HOLD_SERIAL = itertools.count()  # the serials of this process's pallet and join holds (Keys.pallet_hold, join_hold)

XY = tuple[float, float]
PATH_RESYNC_S = 2.0  # wall time between re-reads of the stored paths (RobotAgent._resync_paths)
LegPurpose = Literal["to_pickup", "to_dropoff", "parking"]


class RobotAgent:
    """One transport robot (see the module docstring)."""

    def __init__(self, ctx: AgentContext, spec: Robot, *, params: RobotParams | None = None,
                 drivetrain: Drivetrain | None = None, nmpc: Nmpc | None = None,
                 stall: StallParams | None = None) -> None:
        self.ctx = ctx
        self.spec = spec
        self.rid = spec.id
        self.params = params or RobotParams.from_scenario(ctx.scenario)
        self.keys = ctx.bus.keys
        self.nav = Navigator(ctx.scenario, self.rid)
        self.nmpc = nmpc or Nmpc(UnicycleModel(), params=NmpcParams.from_scenario(
            ctx.scenario, self.rid, max_neighbours=self.params.max_neighbours))
        keep = self.nmpc.params.delta_m + self.nmpc.params.safety_margin_m
        self.world = World(self.rid, ctx.scenario, params=self.params, keep_m=keep)
        self.drivetrain = drivetrain or BusDrivetrain(ctx.bus, self.rid)
        # My posture of a tick comes before the plant's clock sample of it: my time is the tick I act in.
        self.drivetrain.on_posture = lambda p: ctx.clock.advance(p.k, p.t_s)
        self.pricer = Pricer(ctx.scenario, spec, params=self.params, distance_m=self.nav.grid_distance_m)
        self.tiebreak = random.Random(f"{ctx.settings.seed}-{self.rid}").random()
        self.park_xy_m: XY = (spec.start.x_m, spec.start.y_m)
        # Where a robot may stand out of the way, by spot id: every robot's parking spot (its start: park-<id>),
        # then holding spots on the free floor well away from the docks (hold-<i>-<j>). Each is a reservation on
        # the blackboard (spot/<id>), claimed before the robot drives there.
        places: list[Machine | Station] = [*ctx.scenario.machines, *ctx.scenario.stations]
        docks = [(pl.dock.x_m, pl.dock.y_m) for pl in places]
        self.spots: dict[str, XY] = {parking_spot_id(r.id): (r.start.x_m, r.start.y_m)
                                     for r in ctx.scenario.robots}
        self.spots.update(holding_spots(ctx.scenario.floor.width_m, ctx.scenario.floor.height_m,
                                        is_free=self.nav.is_free_xy, keep_away_m=self.params.dock_clear_m + 0.25,
                                        keep_away_xy=docks + list(self.spots.values())))
        self.stall = stall or StallParams()
        self.docks = DockClaims(ctx, self.rid, alive=lambda r: r in self.world.alive,
                                grace_s=ctx.scenario.auction.robot_lost_grace_s)
        self.spot_claims = DockClaims(ctx, self.rid, alive=lambda r: r in self.world.alive,
                                      grace_s=ctx.scenario.auction.robot_lost_grace_s, kind="spot")
        self.waiting: Wait | None = None  # the robot standing at my goal, while I wait for it
        # Taken when an idle robot accepts an award (while the order's negotiation still holds the clock) and
        # given back once the leg's own hold is taken: from the award to driving, no simulated time passes.
        self._award_hold = ctx.holder("award")
        self._turn_pending = False  # a turn request of mine holds the clock (``_awaiting_turn``)
        self._still_since_s: float | None = None  # the tick the last leg ended (handling counts from it)
        self.queue: list[TaskRecord] = []
        self.current: TaskRecord | None = None
        # Crash-only caches of where a part physically is, for a task re-awarded to me after I was fenced off it
        # (not known after a restart): the task whose part is on board; the one whose part I put down at its target.
        self.on_board: str | None = None
        self.put_down: str | None = None
        self._fenced_off: set[str] = set()  # tasks this robot was fenced off (a re-award is taken up again)
        self._not_mine: set[str] = set()  # held tasks whose record names another now (or that I gave back)
        self.status: RobotStatus = "idle"
        self.leg: Leg | None = None
        self.solve_ms: list[float] = []
        self.failure = ""  # why the last leg was given up
        self._queue_changed = asyncio.Event()

    # --- bidding ------------------------------------------------------------------------
    def _held(self) -> list[TaskRecord]:
        return ([self.current] if self.current else []) + self.queue

    def _here(self) -> XY:
        p = self.drivetrain.posture
        return (p.x_m, p.y_m) if p is not None else self.park_xy_m

    def _releasable(self, *, besides: str | None = None) -> TaskRecord | None:
        """The task I could give back in a swap: the last I hold (not counting ``besides``, the task a swap award
        brings, which the blackboard may have brought in already), while its part is not on me and I am not
        loading it (a queued task, or the current one on the way to its pick-up)."""
        held = [t for t in self._held() if t.task_id != besides]
        if not held:
            return None
        last = held[-1]
        if last.status != "awarded" or last.task_id in (self.on_board, self.put_down):
            return None
        if last is self.current and (self.status == "loading" or self.on_board is not None):
            return None
        return last

    async def on_bid(self, ann: Announce) -> BidReply:
        if ann.improve is not None:
            q = await asyncio.to_thread(self.pricer.offer, ann.task, ann.improve, here_xy=self._here(),
                                        held=self._held(), releasable=self._releasable(), now_s=self.ctx.clock.now_s)
        else:
            q = await asyncio.to_thread(self.pricer.quote, ann.task, here_xy=self._here(), held=self._held(),
                                        now_s=self.ctx.clock.now_s)
        if q.cost is None:
            # A full queue with a task I could give back: the order holds a swap round for the task, and asks me.
            swappable = {"releasable": 1.0} if ann.improve is None and self._releasable() is not None else {}
            return BidReply(auction_id=ann.auction_id, bidder=self.rid, reason=q.reason, detail=swappable)
        detail = {"to_pickup_m": q.to_pickup_m, "carry_m": q.carry_m, "queue_s": q.queue_s}
        if q.from_xy is not None:
            detail.update(from_x_m=q.from_xy[0], from_y_m=q.from_xy[1])
        return BidReply(auction_id=ann.auction_id, bidder=self.rid, cost=q.cost, completion_s=q.completion_s,
                        detail=detail, gain=q.gain, release=q.release)

    def _drop(self, task_id: str, why: str) -> None:
        """``task_id`` is no longer mine (its record names another, or I gave it back): out of my queue, the way
        to its pick-up aborted, and no leg for it starts (``_not_mine``); an idle robot's award hold goes."""
        self._not_mine.add(task_id)
        before = len(self.queue)
        self.queue = [t for t in self.queue if t.task_id != task_id]
        if len(self.queue) != before:
            log.warning("%s: %s %s; dropped from my queue", self.rid, task_id, why)
            self.publish_state()
        if self.current is None and not self.queue:
            self._award_hold.release()
        leg = self.leg
        if (self.current is not None and self.current.task_id == task_id and leg is not None
                and leg.purpose == "to_pickup" and not leg.aborted):
            log.warning("%s: %s %s; aborting the way to its pick-up", self.rid, task_id, why)
            leg.abort()

    async def _give_back(self, task_id: str, for_task: str) -> str:
        """Give ``task_id`` back (a swap: its order auctions it again) — "" when done, else why not. Marked not
        mine before the first await, so that a leg of mine cannot start loading its part meanwhile."""
        rel = self._releasable(besides=for_task)
        if rel is None or rel.task_id != task_id:
            return f"{task_id} is not mine to give back now"
        self._not_mine.add(task_id)
        try:
            with self.ctx.hold("read"):
                got = await self._mine(task_id)
            if got is None or got.v.status != "awarded":
                self._not_mine.discard(task_id)
                return f"{task_id} is no longer awarded to me"
            rec = got.v.transition("open", t_s=self.ctx.clock.now_s, assignee=None, price=None,
                                   reason=f"{self.rid} gave it back for {for_task} (a swap)")
            async with self.ctx.handing_off(self.keys.seen("order", rec.order_id, task_id, "open")):
                with self.ctx.hold("record"):
                    await self.ctx.bb.put_acked(self.keys.task(task_id), rec, expect=got.timestamp or "any")
        except (BlackboardError, BusTimeout) as err:
            self._not_mine.discard(task_id)
            if task_id not in {t.task_id for t in self._held()}:
                await self._take_up_again(task_id)
            return f"could not give {task_id} back: {err}"
        self._drop(task_id, f"given back for {for_task}")
        self.ctx.emit("gave_back", robot_id=self.rid, task_id=task_id, for_task=for_task)
        return ""

    async def on_award(self, award: AwardMsg) -> AwardReply:
        tid = award.task.task_id
        if award.revoked:
            # A swap round gave the task to another robot: not mine (the record says so too; this says it before
            # the order lets the clock go).
            if award.task.assignee != self.rid:
                self._drop(tid, f"was re-awarded to {award.task.assignee} in a swap round")
            return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=True)
        # Not counting the task itself: the robot may have taken it from the blackboard already (the order
        # stores the award before it sends it); nor the one I give back for it.
        others = [t for t in self._held() if t.task_id not in (tid, award.release)]
        if len(others) >= self.params.max_queue:
            return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=False, reason="queue full")
        if award.release is not None and award.release != tid:
            why = await self._give_back(award.release, tid)
            if why:
                return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=False, reason=why)
        self._not_mine.discard(tid)
        if award.task.task_id not in {t.task_id for t in self._held()}:
            if self.current is None and not self.queue and self.leg is None and not self._turn_pending:
                self._award_hold.acquire()
            self.queue.append(award.task)
            self._queue_changed.set()
            leg = self.leg
            if self.current is None and leg is not None and leg.purpose == "parking" and leg.task_id is None:
                # Work before parking: the way to a parking spot (idle, or moving off for a waiter) ends here.
                log.info("%s: %s won on the way to park; going for it from here", self.rid, award.task.task_id)
                leg.abort()
        self.publish_state()
        log.info("%s: won %s (%s -> %s) at %.2f", self.rid, award.task.task_id, award.task.source,
                 award.task.target, award.cost)
        return AwardReply(auction_id=award.auction_id, bidder=self.rid, accepted=True)

    # --- the bus view of the others ---------------------------------------------------------
    async def _follow(self, key: Key[M], note: Callable[[Received[M]], None], *, mode: Mode) -> None:
        """Note every sample under ``key`` as it comes, and whatever has arrived before a decision of mine
        (``World.take_arrived``: the NMPC's inputs at a tick, planning in a turn) — whichever task of the loop
        would have got there first, so that what I decide on does not depend on the machine's load. Postures and
        Q* are taken by tick, so none may be skipped (``fifo``); of paths, trajectories and states the newest."""
        sub = self.ctx.bus.subscribe(key, mode=mode)
        self.world.add_source(lambda: _drain(sub, note))
        async for r in sub:
            note(r)

    async def _follow_postures(self) -> None:
        def note(r: Received[Posture]) -> None:
            if r.key == self.keys.posture(r.v.robot_id):
                self.world.note_posture(r.v)

        await self._follow(self.keys.all_robots("posture"), note, mode="fifo")

    async def _follow_paths(self) -> None:
        await self._follow(self.keys.all_robots("path"), lambda r: self.world.note_path(r.v), mode="latest")

    async def _resync_paths(self) -> None:
        """The stored paths again every ``PATH_RESYNC_S`` of wall time: the subscription is a cache that a cut
        can leave stale (a robot that went idle while I was cut off still looked moving, and every tick of mine
        waited a second for its prediction). Only a strictly newer path (by its ``t0_s``) replaces a known one:
        a stored answer older than what the subscription brought meanwhile must not make a moving robot look
        idle."""
        while True:
            await asyncio.sleep(PATH_RESYNC_S)  # wall time: how fast a missed update is healed, not cell time
            try:
                stored = await self.ctx.bb.get_many(self.keys.all_robots("path"))
            except (BlackboardError, BusTimeout) as err:  # no blackboard now: the next round heals it
                log.debug("%s: re-reading the paths: %s", self.rid, err)
                continue
            for r in stored.values():
                known = self.world.paths.get(r.v.robot_id)
                if r.key == self.keys.path(r.v.robot_id) and (known is None or r.v.t0_s > known.t0_s):
                    self.world.note_path(r.v)

    async def _follow_trajectories(self) -> None:
        await self._follow(self.keys.all_robots("trajectory"), lambda r: self.world.note_trajectory(r.v),
                           mode="latest")

    async def _follow_predictions(self) -> None:
        await self._follow(self.keys.all_robots("prediction"), lambda r: self.world.note_prediction(r.v),
                           mode="fifo")

    async def _follow_states(self) -> None:
        def note(r: Received[RobotState]) -> None:
            if r.key == self.keys.state("robot", r.v.robot_id):
                self.world.note_state(r.v)

        await self._follow(self.keys.all_states("robot"), note, mode="latest")

    async def _follow_alive(self) -> None:
        async for key, alive in self.ctx.bus.watch_alive(self.keys.all_alive("robot")):
            self.world.note_alive(key.rsplit("/", 1)[-1], alive)

    async def _follow_tasks(self) -> None:
        """Exactly-once: drop a queued task, or abort the way to a pick-up, once its record names another."""
        async for r in self.ctx.bus.subscribe(self.keys.all_tasks(), mode="fifo"):
            rec = r.v
            if rec.kind != "transport":
                continue
            if rec.assignee == self.rid:
                if rec.status == "awarded" and rec.task_id not in {t.task_id for t in self._held()}:
                    # The record is the truth, the award message a hint (an order that died between storing
                    # the award and sending it): a task stored as mine is mine.
                    log.info("%s: %s is awarded to me on the blackboard; taking it", self.rid, rec.task_id)
                    if rec.task_id in self._fenced_off:
                        self.ctx.emit("taken_up_again", robot_id=self.rid, task_id=rec.task_id, status=rec.status)
                    if self.current is None and not self.queue and self.leg is None and not self._turn_pending:
                        # As ``on_award`` does: the record usually comes in before the award message, and then
                        # the award takes nothing up — without this hold a tick could pass (on a loaded machine)
                        # before my leg's own hold is taken.
                        self._award_hold.acquire()
                    self._not_mine.discard(rec.task_id)
                    self.queue.append(rec)
                    self._queue_changed.set()
                    self.publish_state()
                continue
            if rec.task_id in {t.task_id for t in self._held()}:
                self._drop(rec.task_id, f"was re-awarded ({rec.assignee})")

    # --- publishing -------------------------------------------------------------------------
    def _priority(self) -> Priority:
        return Priority(started_s=self.ctx.clock.now_s, tiebreak=self.tiebreak, robot_id=self.rid)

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
        p = self.drivetrain.posture
        if p is None:
            return
        c = self.nav.cell_of(p.x_m, p.y_m)
        g = self.nav.grid
        self.ctx.bb.put(self.keys.path(self.rid), PathMsg(
            robot_id=self.rid, priority=self._priority(), task_id="idle", t0_s=self.ctx.clock.now_s,
            dt_s=self.nav.dt_s, resolution_m=g.resolution_m, cells=[c], waypoints_m=[g.cell_to_world(c)]))

    def _publish_prediction(self, q: PredictionMsg) -> None:
        self.ctx.bus.put(self.keys.prediction(self.rid), q, block=True)

    def _on_result(self, p: Posture, res: NmpcResult) -> None:
        self.solve_ms.append(res.solve_time_s * 1e3)
        if res.status is NmpcStatus.FAILED_BRAKING:
            self.ctx.emit("solver_failure", robot_id=self.rid, status=res.solver_status, message=res.message)

    def publish_state(self) -> None:
        self.ctx.bb.put(self.keys.state("robot", self.rid), RobotState(
            robot_id=self.rid, status=self.status, task_id=self.current.task_id if self.current else None,
            queue=[t.task_id for t in self.queue], t_s=self.ctx.clock.now_s, odometer_m=self.drivetrain.odometer_m,
            waiting_for=w.blocker if (w := self.waiting) else None, waiting_on=w.what if w else "",
            waiting_goal_m=w.goal_xy_m if w else None, waiting_since_s=w.since_s if w else None))

    # --- legs ---------------------------------------------------------------------------------
    def _on_a_dock(self) -> bool:
        p = self.drivetrain.posture
        if p is None:
            return False
        places: list[Machine | Station] = [*self.ctx.scenario.machines, *self.ctx.scenario.stations]
        return any(math.hypot(d.dock.x_m - p.x_m, d.dock.y_m - p.y_m) < 2 * self.params.arrive_tol_m for d in places)

    def _near(self, xy: XY, radius_m: float) -> bool:
        here = self._here()
        return math.hypot(xy[0] - here[0], xy[1] - here[1]) < radius_m

    def _place_id_at(self, xy: XY) -> str | None:
        """The machine or station whose dock is at ``xy``, if any."""
        places: list[Machine | Station] = [*self.ctx.scenario.machines, *self.ctx.scenario.stations]
        return next((pl.id for pl in places if math.hypot(pl.dock.x_m - xy[0], pl.dock.y_m - xy[1]) < 1e-6), None)

    def _spot_id_at(self, xy: XY) -> str | None:
        """The parking or holding spot at ``xy``, if any."""
        return next((sid for sid, sxy in self.spots.items() if math.hypot(sxy[0] - xy[0], sxy[1] - xy[1]) < 1e-6),
                    None)

    def _claims_for(self, goal_xy: XY, purpose: LegPurpose) -> tuple[DockClaims, str] | None:
        """The reservation a leg to ``goal_xy`` needs: its dock (pick-up, drop-off) or its spot (parking)."""
        if purpose in ("to_pickup", "to_dropoff"):
            place = self._place_id_at(goal_xy)
            return (self.docks, place) if place is not None else None
        spot = self._spot_id_at(goal_xy)
        return (self.spot_claims, spot) if spot is not None else None

    async def _plan(self, goal_xy: XY, prio: Priority, purpose: LegPurpose = "parking",
                    task_id: str | None = None) -> LegPlan:
        self.world.take_arrived()  # the others' postures and paths as the cell stands at this turn
        busy = self.world.busy_goal(goal_xy)
        if busy is not None:
            raise GoalBlocked(f"goal {goal_xy} is busy: robot {busy} is within {self.params.dock_clear_m} m of it",
                              blocker=busy)
        reservation = self._claims_for(goal_xy, purpose)
        if reservation is not None:
            claims, place = reservation
            holder = await claims.claim(place, task_id)
            if holder is not None:
                who = holder or "(unknown: no blackboard answered)"
                raise GoalBlocked(f"{claims.what(place)} is reserved by robot {who} on the blackboard",
                                  blocker=holder or None)
        inputs = self.world.plan_inputs(prio)
        try:
            return await self._plan_path(goal_xy, inputs)
        except PlanningError:
            if reservation is not None:  # not held while I cannot use it: whoever can may go first
                await reservation[0].release(reservation[1])
            raise

    async def _plan_path(self, goal_xy: XY, inputs: PlanInputs) -> LegPlan:
        return await asyncio.to_thread(self.nav.plan_leg, start_xy_m=self._here(), goal_xy_m=goal_xy,
                                       t0_s=self.ctx.clock.now_s, higher=inputs.higher,
                                       static_robots_xy_m=inputs.static_robots_xy_m)

    async def _plan_with_retries(self, goal_xy: XY, purpose: LegPurpose, task_id: str | None,
                                 prio: Priority, hold: Hold) -> LegPlan | None:
        """A plan for the leg, retried while the goal is busy or no path exists yet; None: given up (the
        reason in ``self.failure``). A goal blocked by a robot that is not alive (a dead robot's body) is given
        up after ``dead_block_s`` of simulated time — long enough for a restarted robot to come back.

        Each attempt holds the lock-step clock (``hold``: planning takes no simulated time); a plan is returned
        with the hold still held (the caller releases it once the robot has joined the lock-step), a failed
        attempt releases it before waiting."""
        dead_since: float | None = None
        for attempt in range(1, self.params.max_plan_attempts + 1):
            if purpose == "parking" and task_id is None and self.queue and self.current is None:
                log.info("%s: work arrived while I waited to park; going for it", self.rid)
                return None  # idle parking is not worth a wait once there is work
            try:
                # A negotiation of its own (the plant's turns): the robots planning in one tick claim their docks
                # and lay their paths one after another in a fixed order, so which of two gets a dock first, and
                # whose path the other plans around, does not depend on which process got there first.
                async with self.ctx.turn("plan", idle=self._awaiting_turn):
                    hold.acquire()
                    self._award_hold.release()
                    plan = await self._plan(goal_xy, prio, purpose, task_id)
                self._set_waiting(None)
                return plan
            except PlanningError as err:
                hold.release()
                if isinstance(err, GoalBlocked):
                    verdict = await self._on_blocked(goal_xy, purpose, task_id, err.blocker)
                    if verdict == "given_up":
                        break
                    if verdict == "vacated":
                        continue
                else:
                    self._set_waiting(None)
                if attempt == 1 or attempt % 10 == 0:
                    log.warning("%s: no path to %s yet (%s); retrying", self.rid, goal_xy, err)
                dead = self.world.dead_near(goal_xy)
                if dead is None:
                    dead_since = None
                elif dead_since is None:
                    dead_since = self.ctx.clock.now_s
                elif self.ctx.clock.now_s - dead_since >= self.params.dead_block_s:
                    self.failure = (f"goal {self._place_at(goal_xy)} is blocked by robot {dead}, which stands there "
                                    f"without liveliness for {self.params.dead_block_s:.0f} s")
                    break
                if (isinstance(err, GoalBlocked) and attempt == self.params.give_way_after and purpose != "parking"
                        and (self._on_a_dock() or self._near(goal_xy, self.params.wait_away_m))):
                    # The dock I want is taken and I stand on a dock someone may want, or close to the one I
                    # want (in the way of whoever leaves it): clear the area (go to my parking spot), then
                    # try again — this breaks dock-swap and dock-approach deadlocks.
                    log.info("%s: giving way: leaving the dock for my parking spot", self.rid)
                    await self.drive_to(self.park_xy_m, "parking", task_id)
                    self.status = purpose
                await self.ctx.clock.sleep(self.params.replan_pause_s)
        else:
            self.failure = f"no path to {self._place_at(goal_xy)} after {self.params.max_plan_attempts} attempts"
        log.error("%s: giving the leg to %s up: %s", self.rid, goal_xy, self.failure)
        self.ctx.emit("leg_failed", robot_id=self.rid, purpose=purpose, task_id=task_id or "", reason=self.failure)
        return None

    # --- the stall detector (agents/robot/stall.py) ---------------------------------------------
    def _set_waiting(self, wait: Wait | None) -> None:
        before = self.waiting
        self.waiting = wait
        if (before is None) != (wait is None) or (before and wait and before.blocker != wait.blocker):
            self.publish_state()

    def _wait_graph(self) -> dict[str, Wait]:
        graph = wait_for_graph(s for r, s in self.world.states.items() if r in self.world.alive)
        if self.waiting is not None:
            graph[self.rid] = self.waiting
        return graph

    async def _on_blocked(self, goal_xy: XY, purpose: LegPurpose, task_id: str | None,
                          blocker: str | None) -> str:
        """My goal is taken by another robot (``blocker``: standing there, or holding it with its path): note whom
        I wait for, and act on a stall. Returns "wait" (try again later), "vacated" (I gave way: try again now)
        or "given_up" (``self.failure`` says why)."""
        blocker = blocker or self.world.busy_goal(goal_xy)
        now = self.ctx.clock.now_s
        if blocker is None:
            return "wait"
        if blocker not in self.world.alive:
            # Out of sight: its claim is taken over after the grace (wall time: a network matter), its body on
            # the goal gives the leg up after `dead_block_s` (`_plan_with_retries`) — not a stall to give up on
            # in simulated time (at 30x, 240 s of it pass inside an 8-s grace).
            self._set_waiting(None)
            return "wait"
        if self.waiting is None or self.waiting.blocker != blocker or self.waiting.goal_xy_m != goal_xy:
            since = self.waiting.since_s if self.waiting is not None and self.waiting.goal_xy_m == goal_xy else now
            self._set_waiting(Wait(robot_id=self.rid, blocker=blocker, what=self._place_at(goal_xy), since_s=since,
                                   goal_xy_m=goal_xy))
        wait = self.waiting
        assert wait is not None
        graph = self._wait_graph()
        if now - wait.since_s >= self.stall.give_up_s:
            self.failure = (f"stall unresolved after {self.stall.give_up_s:.0f} s: "
                            f"{describe(graph, chain_from(graph, self.rid))}")
            self.ctx.emit("stall_unresolved", robot_id=self.rid, task_id=task_id or "", graph=self.failure)
            self._set_waiting(None)
            return "given_up"
        cycle = cycle_through(graph, self.rid)
        if cycle is None or now - wait.since_s < self.stall.stall_s or vacating(graph, cycle) != self.rid:
            return "wait"
        text = describe(graph, cycle)
        spot, unknown = await self._claim_free_spot(graph, task_id)
        if spot is None and unknown:
            return "wait"  # no blackboard answered: no spot can be reserved now; try again later
        if spot is None:
            self.failure = f"deadlock and no free parking spot to give way to: {text}"
            log.error("%s: %s", self.rid, self.failure)
            self.ctx.emit("stall_unresolved", robot_id=self.rid, task_id=task_id or "", graph=text)
            self._set_waiting(None)
            return "given_up"
        name = spot_name(*spot)
        log.warning("%s: stall for %.0f s: %s; I started waiting last: giving way to %s", self.rid,
                    now - wait.since_s, text, name)
        self.ctx.emit("stall", robot_id=self.rid, task_id=task_id or "", graph=text, action=f"vacate to {name}")
        self._set_waiting(None)
        await self.drive_to(spot[1], "parking", task_id)
        self.status = purpose
        return "vacated"

    async def _claim_free_spot(self, graph: dict[str, Wait],
                               task_id: str | None) -> tuple[tuple[str, XY] | None, bool]:
        """Claim the nearest spot that is free to the eye (``free_spots``: no robot near it, away from the goals
        the others wait for) and not reserved by another robot: (the spot or None if there is none, whether no
        blackboard answered for some spot — nothing could be reserved now)."""
        avoid = [w.goal_xy_m for w in graph.values() if w.goal_xy_m is not None]
        unknown = False
        for sid, xy in free_spots(self.spots, here_xy=self._here(), clear_m=self.params.dock_clear_m,
                                  occupied_xy=self._others_xy(), avoid_xy=avoid):
            holder = await self.spot_claims.claim(sid, task_id)
            if holder is None:
                return (sid, xy), False
            unknown = unknown or holder == UNKNOWN_HOLDER
        return None, unknown

    def _others_xy(self) -> list[XY]:
        return [(p.x_m, p.y_m) for r, p in self.world.postures.items() if r != self.rid and r in self.world.alive]

    async def _make_way(self) -> bool:
        """Idle: if someone has waited ``nudge_s`` for me, move to a free spot away from their goals. True if
        I moved."""
        graph = self._wait_graph()
        waiters = waiting_for_me(graph, self.rid, now_s=self.ctx.clock.now_s, for_s=self.stall.nudge_s)
        if not waiters:
            return False
        spot, unknown = await self._claim_free_spot(graph, None)
        text = describe(graph, [w.robot_id for w in waiters])
        if spot is None:
            log.warning("%s: %s, but no parking spot is free to move to%s", self.rid, text,
                        " (no blackboard answered)" if unknown else "")
            return False
        name = spot_name(*spot)
        log.info("%s: %s: moving off to %s", self.rid, text, name)
        self.ctx.emit("stall", robot_id=self.rid, task_id="", graph=text, action=f"idle, moved to {name}")
        await self.drive_to(spot[1], "parking", None)
        return True

    async def _wait_for_work(self) -> None:
        """Until the queue holds a task, making way every ``check_every_s`` (simulated) for robots that wait
        for me."""
        while not self.queue:
            woken = asyncio.ensure_future(self._queue_changed.wait())
            tick = asyncio.ensure_future(self.ctx.clock.sleep(self.stall.check_every_s))
            try:
                await asyncio.wait({woken, tick}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                woken.cancel()
                tick.cancel()
            self._queue_changed.clear()
            if not self.queue and await self._make_way():
                self.status = "idle"
                self._publish_idle_path()
                self.publish_state()

    def _place_at(self, xy: XY) -> str:
        """The id of the machine or station whose dock is at ``xy`` (else the coordinates)."""
        places: list[Machine | Station] = [*self.ctx.scenario.machines, *self.ctx.scenario.stations]
        for pl in places:
            if math.hypot(pl.dock.x_m - xy[0], pl.dock.y_m - xy[1]) < 1e-6:
                return f"{pl.id}'s dock"
        return f"({xy[0]:.2f}, {xy[1]:.2f})"

    async def drive_to(self, goal_xy: XY, purpose: LegPurpose, task_id: str | None, *, then: Pallet = "keep",
                       priority: Priority | None = None) -> LegOutcome | None:
        """Plan and drive one leg; replans (keeping its priority) when stuck. None: no path (given up)."""
        prio = priority or self._priority()
        self.status = purpose
        self.publish_state()
        hold = self.ctx.holder("leg")  # from planning until the robot is in the lock-step: no simulated time
        reservation = self._claims_for(goal_xy, purpose)
        outcome: LegOutcome | None = None
        try:
            for claims in (self.docks, self.spot_claims):
                keep = reservation[1] if reservation is not None and reservation[0] is claims else None
                if set(claims.held) - {keep}:
                    # Leaving a dock or a spot gives its claim back (the body check guards it while I back out).
                    with self.ctx.hold("docks"):
                        await claims.release_all(keep=keep)
            outcome = await self._drive_to(goal_xy, purpose, task_id, then=then, prio=prio, hold=hold)
            return outcome
        finally:
            hold.release()
            me = asyncio.current_task()
            stopping = me is not None and me.cancelling() > 0
            if reservation is not None and outcome in (None, LegOutcome.ABORTED) and not stopping:
                # Given up or aborted: not mine to hold. (Not when the process stops: crash-only, the claim stays
                # on the blackboard for a restart to adopt, or for the others to take over after the grace.)
                await reservation[0].release(reservation[1])

    async def _drive_to(self, goal_xy: XY, purpose: LegPurpose, task_id: str | None, *, then: Pallet,
                        prio: Priority, hold: Hold) -> LegOutcome | None:
        stuck = 0
        while True:
            if purpose == "to_pickup" and task_id in self._not_mine:
                return LegOutcome.ABORTED  # re-awarded (a swap round) before the leg started
            plan = await self._plan_with_retries(goal_xy, purpose, task_id, prio, hold)
            if plan is None:
                return None
            if purpose == "to_pickup" and task_id in self._not_mine:
                return LegOutcome.ABORTED
            if not plan.note.startswith("trajectory optimised"):
                self.ctx.emit("trajopt_fallback", robot_id=self.rid, note=plan.note)
            self._publish_plan(plan, prio, task_id)
            start = self.drivetrain.posture
            waypoints = plan.waypoints_xy_m
            if start is not None and self._on_a_dock():
                waypoints = back_out_waypoints(start, waypoints, back_out_m=self.params.back_out_m,
                                               is_free=self.nav.is_free_xy)
            self.leg = Leg(self.nmpc, robot_id=self.rid, goal_xy_m=goal_xy, waypoints_xy_m=np.asarray(waypoints),
                           priority=prio, params=self.params, start=start, purpose=purpose, task_id=task_id)
            self.ctx.emit("leg_start", robot_id=self.rid, purpose=purpose, task_id=task_id or "",
                          plan_ms=plan.plan_s * 1e3, trajopt_ms=plan.trajopt_s * 1e3, steps=len(plan.path.cells))
            try:
                outcome = await drive(self.leg, drivetrain=self.drivetrain, world=self.world,
                                      publish=self._publish_prediction, on_result=self._on_result,
                                      then=then, joined=lambda k: self._joined(hold, k),
                                      leaving=self._leaving_lockstep)
            finally:
                self.leg = None
                self._publish_idle_path()  # standing still until the next leg: an obstacle for the others
            if outcome is LegOutcome.STUCK:
                # No progress for a while (blocked by others, or wedged): replan from here, keeping the priority.
                self.ctx.emit("leg_stuck", robot_id=self.rid, purpose=purpose, task_id=task_id or "")
                stuck += 1
                if purpose == "parking" and stuck >= self.params.max_parking_stuck:
                    # A spot to wait on is not worth a livelock: wait where I am (an obstacle the others plan
                    # around, nudged off by the stall detector if someone needs the place).
                    self.failure = (f"no progress towards {self._place_at(goal_xy)} in {stuck} tries of "
                                    f"{self.params.stuck_s:.0f} s")
                    log.warning("%s: giving the parking leg up: %s; waiting here", self.rid, self.failure)
                    self.ctx.emit("leg_failed", robot_id=self.rid, purpose=purpose, task_id=task_id or "",
                                  reason=self.failure)
                    return None
                log.warning("%s: no progress on the way to %s for %.0f s; replanning", self.rid, goal_xy,
                            self.params.stuck_s)
                await self.ctx.clock.sleep(self.params.replan_pause_s)
                continue
            if outcome is LegOutcome.ARRIVED:
                self.ctx.emit("leg_end", robot_id=self.rid, purpose=purpose, task_id=task_id or "")
            return outcome

    # --- tasks ---------------------------------------------------------------------------------
    async def _read_task(self, task_id: str) -> Received[TaskRecord] | None:
        """The stored record (with its version), waiting out a blackboard that does not answer: a record
        that cannot be read is unknown, never "not mine"."""
        key = self.keys.task(task_id)
        delay_s = 0.1
        while True:
            try:
                return await self.ctx.bb.get(key)
            except BlackboardUnavailable as err:
                log.warning("%s: cannot read %s (%s); retrying", self.rid, task_id, err)
                await asyncio.sleep(delay_s)  # the blackboard's absence is a wall-clock matter
                delay_s = min(2 * delay_s, 2.0)

    async def _mine(self, task_id: str) -> Received[TaskRecord] | None:
        """The stored record and its version if it still names this robot and is unfinished, else None."""
        got = await self._read_task(task_id)
        if got is not None and got.v.assignee == self.rid and got.v.status in ("awarded", "picked_up"):
            return got
        return None

    async def _record(self, held: Received[TaskRecord], status: TaskStatus,
                      reason: str = "") -> Received[TaskRecord]:
        """Move the record on, only if it is still the version this robot read (fencing): ``StaleWrite`` if
        someone — the order, re-awarding it — wrote it since."""
        rec = held.v.transition(status, t_s=self.ctx.clock.now_s, assignee=self.rid, reason=reason)
        while True:
            try:
                with self.ctx.hold("record"):  # the cell waits for this write: it takes no simulated time
                    version = await self.ctx.bb.put_acked(self.keys.task(rec.task_id), rec,
                                                          expect=held.timestamp or "any")
                return Received(held.key, rec, version)
            except BusTimeout as err:  # no blackboard answered for the put's whole deadline: keep trying
                log.warning("%s: recording %s %s: %s; trying again", self.rid, rec.task_id, status, err)

    def _fenced(self, task_id: str, err: BlackboardError, *, carrying: bool) -> None:
        self._fenced_off.add(task_id)
        p = self.drivetrain.posture
        where = (round(p.x_m, 3), round(p.y_m, 3)) if p is not None else None
        log.warning("%s: fenced off %s (%s); I stop working on it%s", self.rid, task_id, err,
                    f", its part is on me at {where}" if carrying else "")
        self.ctx.emit("fenced", robot_id=self.rid, task_id=task_id, carrying=carrying,
                      x_m=where[0] if where else None, y_m=where[1] if where else None)

    @contextlib.asynccontextmanager
    async def _awaiting_turn(self) -> AsyncIterator[None]:
        """While my turn request holds the clock: nothing else of mine does (the plant grants only once every hold
        alive is a request), so the award hold and the bridge go, and an award meanwhile takes none."""
        self._award_hold.release()
        self.ctx.clock.release_bridge()
        self._turn_pending = True
        try:
            yield
        finally:
            self._turn_pending = False

    def _joined(self, planning: Hold, k: int) -> None:
        """In the lock-step wait from tick ``k``: a join hold (``Keys.join_hold``) before the planning hold goes,
        so that the plant knows to wait for me even if that release reaches it before my join command."""
        join = Hold(self.ctx.bus, "robot", self.rid, "", key=self.keys.join_hold(self.rid, k, next(_HOLD_SERIAL)))
        join.acquire()
        planning.release()
        join.release()

    def _leaving_lockstep(self, last: Posture) -> str | None:
        """A leg ends at ``last``: the clock is bridged to whatever comes next (loading, a record, the next
        leg), and handling counts from this tick — the same tick on an idle and on a loaded machine. Returns the
        bridge's key, for the leg's last commands to name (``RobotCmd.after_hold``)."""
        self._still_since_s = last.t_s
        return self.ctx.clock.bridge()

    async def _hold(self, pallet: Literal["attach", "detach"]) -> None:
        """Load or unload: stand still (out of the lock-step wait) for ``handling_s`` from the end of the leg."""
        p = self.drivetrain.posture
        # The action is a hold of its own as well as a command (``Keys.pallet_hold``): the plant may take in the
        # alarm below and the release of the hold before before the command, and would step without the action.
        # The hold goes one loop pass later (``Hold.release``), after the alarm is declared.
        action = Hold(self.ctx.bus, "robot", self.rid, "", on_acquired=self.ctx.clock.release_bridge,
                      key=self.keys.pallet_hold(self.rid, pallet, next(_HOLD_SERIAL)))
        action.acquire()
        try:
            if p is not None:
                (self.drivetrain.attach_pallet if pallet == "attach" else self.drivetrain.detach_pallet)(p.k)
            since = self._still_since_s if self._still_since_s is not None else self.ctx.clock.now_s
        finally:
            action.release()
        await self.ctx.clock.sleep_until(since + self.params.handling_s)

    async def _idle(self, parked: bool) -> bool:
        """Go to the parking spot unless already parked; then wait for a task. Returns parked."""
        here, park = self._here(), self.park_xy_m
        if not parked and math.hypot(here[0] - park[0], here[1] - park[1]) > self.params.arrive_tol_m:
            await self.drive_to(self.park_xy_m, "parking", None)
        self.status = "idle"
        self._publish_idle_path()
        self.publish_state()
        self._queue_changed.clear()
        await self._wait_for_work()
        return True

    async def _carry(self, task: TaskRecord) -> None:
        """Execute one transport task while its stored record names this robot (exactly-once, fenced)."""
        with self.ctx.hold("read"):
            held = await self._mine(task.task_id)
        if held is None:
            self._award_hold.release()
            log.warning("%s: %s is no longer mine; skipping", self.rid, task.task_id)
            return
        src = self.ctx.scenario.dock(task.source or "")
        dst = self.ctx.scenario.dock(task.target or "")
        try:
            if self.put_down == task.task_id:  # re-awarded to me after I had put its part down at the target
                if held.v.status == "awarded":
                    held = await self._record(held, "picked_up", reason="the part was already delivered")
                await self._record(held, "delivered", reason="the part was already delivered")
                self.put_down = None
                return
            if held.v.status == "awarded" and self.on_board == task.task_id:
                # Re-awarded to me (after I was fenced off it) with its part still on me: no pick-up to drive to.
                held = await self._record(held, "picked_up", reason="the part was already on board")
            if held.v.status == "awarded":
                outcome = await self.drive_to((src.x_m, src.y_m), "to_pickup", task.task_id)
                if outcome is None:
                    await self._record(held, "failed", reason=f"{self.rid}: {self.failure}")
                    return
                if outcome is LegOutcome.ABORTED:
                    return
                with self.ctx.hold("read"):
                    held_now = await self._mine(task.task_id)
                if held_now is None or task.task_id in self._not_mine:
                    log.warning("%s: %s was reassigned while I drove to it; dropping it", self.rid, task.task_id)
                    return
                self.status = "loading"
                self.publish_state()
                await self._hold("attach")
                self.on_board = task.task_id
                held = await self._record(held_now, "picked_up")
            outcome = await self.drive_to((dst.x_m, dst.y_m), "to_dropoff", task.task_id)
            if outcome is None:
                await self._record(held, "failed", reason=f"{self.rid}: {self.failure}")
                return
            self.status = "unloading"
            self.publish_state()
            await self._hold("detach")
            self.on_board, self.put_down = None, task.task_id
            await self._record(held, "delivered")
            self.put_down = None
        except BlackboardUnavailable:  # no answer (not a refusal): the caller's retry
            raise
        except BlackboardError as err:  # StaleWrite (fenced off by a newer version) or refused: never a crash
            p = self.drivetrain.posture
            self._fenced(task.task_id, err, carrying=bool(p is not None and p.carrying))
            await self._take_up_again(task.task_id)

    async def _take_up_again(self, task_id: str) -> None:
        """After being fenced off a task: if the newer version awards it to me again (the order took it over
        while I was out of its sight and re-auctioned it, and I won), it goes back to the head of my queue. A
        re-award that lands later comes through ``_follow_tasks`` (by then the task is no longer current)."""
        with self.ctx.hold("read"):
            got = await self._mine(task_id)
        if got is not None and task_id not in {t.task_id for t in self.queue}:
            log.info("%s: %s is awarded to me again (%s); taking it up again", self.rid, task_id, got.v.status)
            self.ctx.emit("taken_up_again", robot_id=self.rid, task_id=task_id, status=got.v.status)
            self._not_mine.discard(task_id)
            self.queue.insert(0, got.v)
            self._queue_changed.set()

    async def _resume(self) -> None:
        """Crash-only: the transport tasks the blackboard says this robot holds become its queue again (a
        part already picked up first)."""
        while True:
            try:
                stored = await self.ctx.bb.get_many(self.keys.all_tasks())
                break
            except BlackboardUnavailable:
                await asyncio.sleep(0.5)
        mine = [r.v for r in stored.values() if r.v.kind == "transport" and r.v.assignee == self.rid
                and r.v.status in ("awarded", "picked_up")]
        mine.sort(key=lambda t: (t.status != "picked_up", t.history[-1][0] if t.history else 0.0))
        known = {t.task_id for t in self._held()}
        for t in mine:
            if t.task_id not in known:
                log.info("%s: resuming %s (%s) from the blackboard", self.rid, t.task_id, t.status)
                self.queue.append(t)
        if mine:
            self._queue_changed.set()

    async def execute(self) -> None:
        await self.ctx.clock.wait_started()
        while self.drivetrain.posture is None:
            await self.ctx.clock.wait_tick()
        self._publish_idle_path()
        await self.docks.adopt()
        await self.spot_claims.adopt()
        await self._resume()
        # A robot (re)starting on a dock — e.g. restarted after a crash — clears it first.
        parked = not self._on_a_dock()
        while True:
            if not self.queue:
                parked = await self._idle(parked)
            self.current = self.queue.pop(0)
            parked = False
            try:
                await self._carry(self.current)
            finally:
                self._award_hold.release()
                self.current = None
                self.publish_state()

    async def run(self) -> None:
        Bidder(self.ctx.bus, kind="robot", agent_id=self.rid, on_bid=self.on_bid, on_award=self.on_award).serve()
        self.publish_state()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.drivetrain.run())
            tg.create_task(self._follow_postures())
            tg.create_task(self._follow_paths())
            tg.create_task(self._resync_paths())
            tg.create_task(self._follow_trajectories())
            tg.create_task(self._follow_predictions())
            tg.create_task(self._follow_alive())
            tg.create_task(self._follow_states())
            tg.create_task(self._follow_tasks())
            tg.create_task(self.execute())


def _drain(sub: Subscription[M], note: Callable[[Received[M]], None]) -> None:
    """Note every sample already in ``sub``'s inbox, without awaiting."""
    while (r := sub.pop_nowait()) is not None:
        note(r)
