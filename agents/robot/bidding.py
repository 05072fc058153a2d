"""A robot's prices for transport tasks, through ``agents.allocation.marginal_cost``.

Requires: the scenario (docks, desired speed), the robot's spec (cost per metre), ``RobotParams`` and
a grid distance function (the navigator's shortest path on the floor). Provides ``Pricer.quote``: the
bid for appending a task to what the robot holds — the paper's robot cost (grid distance from where
its queue ends via the pick-up to the drop-off, × cost per metre) plus ``queue_price_per_s`` × the
time the part would wait behind the robot's queue — or the reason for not bidding. The function is
the one ``bench/auction.py`` measures, so the benchmark and the cell cannot price differently.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

from agents.allocation import RobotSpec, RouteState, TransportTask, marginal_distance_m, queue_time_s, swap_gain
from agents.allocation import marginal_cost as allocation_marginal_cost
from agents.robot.params import RobotParams
from bus.messages import Improve, TaskRecord
from fabcore.scenario import Robot, Scenario

XY = tuple[float, float]


@dataclass(frozen=True, kw_only=True)
class Quote:
    """A bid (``cost`` set) or a refusal (``reason`` set); ``from_xy``: where my route reaches the task. In a swap
    round also ``gain`` (what the cell saves) and ``release`` (the task I give back in a swap)."""

    cost: float | None = None
    completion_s: float | None = None
    to_pickup_m: float = 0.0
    carry_m: float = 0.0
    queue_s: float = 0.0
    from_xy: XY | None = None
    reason: str = ""
    gain: float | None = None
    release: str | None = None


class Pricer:
    """Prices transport tasks for one robot (see the module docstring)."""

    def __init__(self, scenario: Scenario, spec: Robot, *, params: RobotParams,
                 distance_m: Callable[[XY, XY], float]) -> None:
        self.scenario = scenario
        self.spec = spec
        self.params = params
        self.speed_mps = scenario.motion.v_desired_mps
        self._distance_m = lru_cache(maxsize=4096)(distance_m)

    def task_of(self, rec: TaskRecord) -> TransportTask:
        src, dst = self.scenario.dock(rec.source or ""), self.scenario.dock(rec.target or "")
        return TransportTask(task_id=rec.task_id, pickup_x_m=src.x_m, pickup_y_m=src.y_m,
                             dropoff_x_m=dst.x_m, dropoff_y_m=dst.y_m)

    def route(self, here_xy: XY, held: Sequence[TaskRecord]) -> RouteState:
        robot = RobotSpec(robot_id=self.spec.id, x_m=here_xy[0], y_m=here_xy[1], speed_mps=self.speed_mps,
                          cost_per_m=self.spec.cost_per_m)
        return RouteState(robot=robot, tasks=tuple(self.task_of(t) for t in held))

    def quote(self, rec: TaskRecord, *, here_xy: XY, held: Sequence[TaskRecord], now_s: float) -> Quote:
        """The bid for ``rec`` by a robot at ``here_xy`` holding ``held`` (current task first)."""
        if rec.kind != "transport" or rec.source is None or rec.target is None:
            return Quote(reason="not a transport task")
        if len(held) >= self.params.max_queue:
            return Quote(reason="queue full")
        route, task = self.route(here_xy, held), self.task_of(rec)
        d = self._distance_m
        cost = allocation_marginal_cost(route, task, d, queue_price_per_s=self.params.queue_price_per_s,
                                        handling_s=self.params.handling_s)
        queue_s = queue_time_s(route, d, handling_s=self.params.handling_s)
        carry_m = d(task.pickup, task.dropoff)
        extra_m = marginal_distance_m(route, task, d)
        return Quote(cost=cost, to_pickup_m=extra_m - carry_m, carry_m=carry_m, queue_s=queue_s, from_xy=route.end,
                     completion_s=now_s + queue_s + extra_m / self.speed_mps + 2 * self.params.handling_s)

    def offer(self, rec: TaskRecord, improve: Improve, *, here_xy: XY, held: Sequence[TaskRecord],
              releasable: TaskRecord | None, now_s: float) -> Quote:
        """My offer in a swap round for ``rec``, awarded to ``improve.holder``: with my queue full, to take it in
        place of ``releasable`` — the last task I hold, not picked up — and give that one back
        (``agents.allocation.swap_gain``); else the reason for none (with room I bid in the auction, and the
        holder's bid was lower)."""
        if improve.holder == self.spec.id:
            return Quote(reason="the holder")
        if rec.task_id in {t.task_id for t in held}:
            return Quote(reason="mine already")
        if len(held) < self.params.max_queue:
            return Quote(reason="room in my queue: I bid in the auction")
        if releasable is None or held[-1].task_id != releasable.task_id or releasable.kind != "transport":
            return Quote(reason="queue full, and nothing to give back")
        base = list(held[:-1])
        q_task = self.quote(rec, here_xy=here_xy, held=base, now_s=now_s)
        q_mine = self.quote(releasable, here_xy=here_xy, held=base, now_s=now_s)
        if q_task.cost is None or q_mine.cost is None:
            return Quote(reason=q_task.reason or q_mine.reason)
        gain = swap_gain(holder_from=(improve.from_x_m, improve.from_y_m), holder_cost_per_m=improve.cost_per_m,
                         task=self.task_of(rec), mine=self.task_of(releasable), my_cost_task=q_task.cost,
                         my_cost_mine=q_mine.cost, distance_fn=self._distance_m)
        if not math.isfinite(gain):
            return Quote(reason="cannot reach it")
        return replace(q_task, gain=gain, release=releasable.task_id)
